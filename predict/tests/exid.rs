//! The exiD (levelX) loader on small files in that format, written by the test.

use confmerge_predict::exid::*;
use confmerge_predict::PredictError;
use std::path::PathBuf;

const TRACKS_HEADER: &str = "recordingId,trackId,frame,trackLifetime,xCenter,yCenter,heading,width,length,xVelocity,yVelocity,xAcceleration,yAcceleration,lonVelocity,latVelocity,lonAcceleration,latAcceleration,traveledDistance,latLaneCenterOffset,laneWidth,laneletId,laneChange,lonLaneletPos,laneletLength,leadDHW,leadDV,leadTHW,leadTTC,leadId,rearId,leftLeadId,leftRearId,leftAlongsideId,rightLeadId,rightRearId,rightAlongsideId";

/// Road along +x (heading 0). Track 1 leads track 2 on lanelet 10 (30 m apart, 20 m/s);
/// track 3 drives on the merging lane (lanelet 20) and is left out.
fn write_recording(tracks_header: &str, corrupt_row: Option<usize>) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "confmerge-exid-{}-{}",
        std::process::id(),
        corrupt_row.unwrap_or(0)
    ));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("00_recordingMeta.csv"),
        "recordingId,locationId,frameRate,speedLimit\n0,2,25,33.33\n",
    )
    .unwrap();
    std::fs::write(dir.join("00_tracksMeta.csv"), "recordingId,trackId,initialFrame,finalFrame,numFrames,width,length,class\n0,1,0,99,100,2,5,car\n0,2,0,99,100,2,5,car\n0,3,0,99,100,2,5,truck\n").unwrap();
    let mut s = format!("{tracks_header}\n");
    let mut n = 0;
    for id in 1..=3 {
        for f in 0..100 {
            let x0 = match id {
                1 => 40.0,
                2 => 10.0,
                _ => 20.0,
            };
            let x = x0 + 20.0 * f as f64 / 25.0;
            let (lane, lead, rear) = match id {
                1 => ("10;11", -1, 2),
                2 => ("10", 1, -1),
                _ => ("20", -1, -1),
            };
            let x_text = if corrupt_row == Some(n) {
                "oops".to_string()
            } else {
                format!("{x}")
            };
            s.push_str(&format!("0,{id},{f},{f},{x_text},5.0,0.0,2,5,20,0,0,0,20.0,0,0,0,0,0,3.5,{lane},0,0,100,30,0,1.5,999,{lead},{rear},-1,-1,-1,-1,-1,-1\n"));
            n += 1;
        }
    }
    std::fs::write(dir.join("00_tracks.csv"), s).unwrap();
    dir.join("00")
}

fn opts() -> ExidOptions {
    ExidOptions {
        lanelets: vec![10],
        heading_deg: None,
        points: vec![50.0, 60.0],
    }
}

#[test]
fn loads_the_lane_next_to_the_merge_with_neighbours() {
    let data = load_exid(&write_recording(TRACKS_HEADER, None), &opts()).unwrap();
    assert!((data.dt - 0.04).abs() < 1e-12, "frame rate from the recording meta");
    assert_eq!(data.trajectories.len(), 2, "the merging-lane truck is left out");
    let lead = &data.trajectories[0];
    let follow = &data.trajectories[1];
    assert_eq!((lead.vehicle, follow.vehicle), (1, 2));
    // Positions are shifted so that the smallest kept one (track 2 at x = 10) is 0.
    let o = follow.obs[0];
    assert_eq!(o[2], 0.0);
    assert_eq!((o[0], o[1]), (30.0, 20.0), "leader 30 m ahead at 20 m/s");
    assert_eq!(o[4], -250.0, "no follower: missing convention");
    assert_eq!(lead.obs[0][4], 0.0, "track 1's follower is track 2");
    // Track 2 reaches 50 m after 2.5 s and 60 m after 3.0 s.
    assert!((follow.targets[0] - 2.5).abs() < 1e-5 && (follow.targets[1] - 3.0).abs() < 1e-5);
    // Masked after passing: at 2.6 s (frame 65) the 50 m point is behind.
    assert!(follow.targets[65 * 2].is_nan());
}

#[test]
fn missing_columns_and_malformed_rows_are_errors() {
    let no_lead = TRACKS_HEADER.replace("leadId", "lead");
    match load_exid(&write_recording(&no_lead, Some(usize::MAX)), &opts()) {
        Err(PredictError::DataFormat { line: 1, reason, .. }) => assert!(reason.contains("leadId"), "{reason}"),
        other => panic!("{other:?}"),
    }
    match load_exid(&write_recording(TRACKS_HEADER, Some(7)), &opts()) {
        Err(PredictError::DataFormat { line: 9, reason, .. }) => assert!(reason.contains("xCenter"), "{reason}"),
        other => panic!("{other:?}"),
    }
    let prefix = write_recording(TRACKS_HEADER, None);
    let none = ExidOptions {
        lanelets: vec![99],
        ..opts()
    };
    assert!(matches!(load_exid(&prefix, &none), Err(PredictError::EmptyDataset(_))));
    assert!(
        load_exid(&prefix.with_file_name("17"), &opts()).is_err(),
        "missing files"
    );
}

#[test]
fn ids_and_frames_must_be_whole_numbers_in_range() {
    // Rewrites one value of the first track row (0-based column `col`) and loads the result.
    let load_with = |case: usize, col: usize, value: &str| {
        // A folder of its own (the tests run in parallel): "corrupt" a row past the end.
        let prefix = write_recording(TRACKS_HEADER, Some(1_000_000 + case));
        let path = prefix.with_file_name("00_tracks.csv");
        let text = std::fs::read_to_string(&path).unwrap();
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        let mut fields: Vec<String> = lines[1].split(',').map(String::from).collect();
        fields[col] = value.to_string();
        lines[1] = fields.join(",");
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
        load_exid(&prefix, &opts())
    };
    let header: Vec<&str> = TRACKS_HEADER.split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    for (case, (name, value)) in [
        ("trackId", "1.5"),
        ("trackId", "-1"),
        ("frame", "-1e19"),
        ("frame", "1e300"),
        ("leadId", "-2"),
        ("rearId", "0.25"),
        ("laneletId", "10.5"),
    ]
    .into_iter()
    .enumerate()
    {
        match load_with(case, col(name), value) {
            Err(PredictError::DataFormat { line: 2, reason, .. }) => {
                assert!(reason.contains(name), "{name} = {value}: {reason}")
            }
            other => panic!("{name} = {value}: {other:?}"),
        }
    }
    assert!(load_with(99, col("leadId"), "-1").is_ok(), "-1 is exiD's 'none'");
}

/// The same recording rotated by 35°: positions are projected on the road direction (given, or
/// estimated from the headings), so the data set equals the unrotated one.
#[test]
fn a_rotated_road_projects_to_the_same_data() {
    // A folder of its own (the row index past the end corrupts nothing): the file is rewritten.
    let prefix = write_recording(TRACKS_HEADER, Some(usize::MAX - 1));
    let straight = load_exid(&prefix, &opts()).unwrap();
    let path = prefix.with_file_name("00_tracks.csv");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (cx, cy, ch, cvx, cvy) = (
        col("xCenter"),
        col("yCenter"),
        col("heading"),
        col("xVelocity"),
        col("yVelocity"),
    );
    let theta = 35.0f64.to_radians();
    let rotate = |x: f64, y: f64| (x * theta.cos() - y * theta.sin(), x * theta.sin() + y * theta.cos());
    let mut out = format!("{}\n", header.join(","));
    for line in lines {
        let mut f: Vec<String> = line.split(',').map(str::to_string).collect();
        let num = |s: &str| s.parse::<f64>().unwrap();
        let (x, y) = rotate(num(&f[cx]), num(&f[cy]));
        let (vx, vy) = rotate(num(&f[cvx]), num(&f[cvy]));
        f[cx] = format!("{x}");
        f[cy] = format!("{y}");
        f[cvx] = format!("{vx}");
        f[cvy] = format!("{vy}");
        f[ch] = format!("{}", num(&f[ch]) + 35.0);
        out.push_str(&f.join(","));
        out.push('\n');
    }
    std::fs::write(&path, out).unwrap();
    for heading_deg in [None, Some(35.0)] {
        let rotated = load_exid(&prefix, &ExidOptions { heading_deg, ..opts() }).unwrap();
        assert_eq!(rotated.trajectories.len(), straight.trajectories.len());
        for (a, b) in rotated.trajectories.iter().zip(&straight.trajectories) {
            for (oa, ob) in a.obs.iter().zip(&b.obs) {
                for (x, y) in oa.iter().zip(ob) {
                    assert!((x - y).abs() < 1e-3, "heading {heading_deg:?}: {x} vs {y}");
                }
            }
            for (x, y) in a.targets.iter().zip(&b.targets) {
                assert!((x.is_nan() && y.is_nan()) || (x - y).abs() < 1e-3, "{x} vs {y}");
            }
        }
    }
}
