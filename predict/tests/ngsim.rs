//! The NGSIM loader: units and column names, masks, leader speed, and malformed files.

use confmerge_predict::ngsim::*;
use confmerge_predict::PredictError;
use std::path::PathBuf;

const HEADER: &str = "Vehicle_ID,Frame_ID,Total_Frames,Global_Time,local_x(m),local_y(m),v_Vel(m),v_Acc(m),H_v_Vel(m),H_v_Acc(m),Space_Headway(m),Time_Headway";

fn write(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("confmerge-ngsim-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// Vehicle 1 drives at 20 m/s from 90 m behind a leader 30 m ahead also at 20 m/s; vehicle 2
/// (columns in another order) has no leader.
fn synthetic() -> String {
    let mut s = String::from(HEADER);
    s.push('\n');
    for k in 0..50 {
        let y = 90.0 + 2.0 * k as f64;
        s.push_str(&format!("1,{},60,{},5.0,{y},20.0,0.0,,,30.0,1.5\n", 100 + k, 100 * k));
    }
    for k in 0..10 {
        let y = 95.0 + 1.0 * k as f64;
        s.push_str(&format!("2,{},10,{},5.0,{y},10.0,0.0,,,0.0,0.0\n", 300 + k, 100 * k));
    }
    s
}

#[test]
fn reads_units_masks_and_leader_speed() {
    let data = load_ngsim(&write("ok.csv", &synthetic())).unwrap();
    assert_eq!(data.candidates, NGSIM_POINTS.to_vec());
    assert_eq!(data.trajectories.len(), 2);
    let t = &data.trajectories[0];
    // Arrival at 100 m: 10 m at 20 m/s = 0.5 s; at 150 m: 3.0 s. Passed points are masked.
    assert!((t.targets[0] - 0.5).abs() < 1e-5, "{}", t.targets[0]);
    assert!((t.targets[1] - 3.0).abs() < 1e-5);
    assert!(t.targets[2].is_nan(), "200 m is never reached in the file");
    let k = 6; // after 0.6 s the vehicle has passed 100 m
    assert!(t.targets[k * 10].is_nan());
    assert!((t.targets[k * 10 + 1] - 2.4).abs() < 1e-5);
    // Observation: leader 30 m ahead at 20 m/s (derived), no follower, no CAV.
    let o = t.obs[10];
    assert_eq!(o[2], 110.0);
    assert_eq!(o[0], 140.0);
    assert!((o[1] - 20.0).abs() < 1e-4, "leader speed {}", o[1]);
    assert_eq!(o[4], 110.0 - 250.0);
    assert_eq!(o[6], 110.0 + 250.0);
    // Vehicle 2: no leader, so the missing convention.
    let o = data.trajectories[1].obs[0];
    assert_eq!((o[0], o[1]), (95.0 + 250.0, 10.0));
}

#[test]
fn columns_are_found_by_name() {
    let reordered: String = synthetic()
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            format!("{},{},{},{},{},{}\n", f[6], f[10], f[3], f[0], f[5], f[1])
        })
        .collect();
    let a = load_ngsim(&write("a.csv", &synthetic())).unwrap();
    let b = load_ngsim(&write("b.csv", &reordered)).unwrap();
    assert_eq!(a.trajectories.len(), b.trajectories.len());
    assert_eq!(a.trajectories[0].targets.len(), b.trajectories[0].targets.len());
}

#[test]
fn malformed_files_name_file_and_line() {
    let missing = synthetic().replacen("v_Vel(m)", "speed", 1);
    match load_ngsim(&write("missing.csv", &missing)) {
        Err(PredictError::DataFormat { line: 1, reason, path }) => {
            assert!(reason.contains("v_Vel(m)") && path.ends_with("missing.csv"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
    let mut bad = synthetic();
    bad = bad.replacen("1,105,60,500,5.0,100", "1,105,60,500,5.0,abc", 1);
    match load_ngsim(&write("bad.csv", &bad)) {
        Err(PredictError::DataFormat { line: 7, reason, .. }) => assert!(reason.contains("local_y(m)"), "{reason}"),
        other => panic!("{other:?}"),
    }
    let back = synthetic().replacen("1,103,", "1,101,", 1);
    match load_ngsim(&write("frames.csv", &back)) {
        Err(PredictError::DataFormat { line: 5, reason, .. }) => {
            assert!(reason.contains("does not increase"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
    let truncated = &synthetic()[..synthetic().len() - 20];
    assert!(matches!(
        load_ngsim(&write("trunc.csv", truncated)),
        Err(PredictError::DataFormat { .. })
    ));
    // Ids and frames are whole numbers in range: -1 and -2 used to merge into one track, and a
    // Frame_ID of -1e19 wrapped.
    for (from, to, what) in [
        ("2,300,", "-1,300,", "Vehicle_ID"),
        ("1,100,", "1.5,100,", "Vehicle_ID"),
        ("1,100,", "1,-1e19,", "Frame_ID"),
        ("1,100,", "1,1e300,", "Frame_ID"),
    ] {
        let text = synthetic().replacen(from, to, 1);
        match load_ngsim(&write("ids.csv", &text)) {
            Err(PredictError::DataFormat { reason, .. }) => {
                assert!(reason.contains(what) && reason.contains("whole number"), "{reason}")
            }
            other => panic!("{to}: {other:?}"),
        }
    }
    // Global_Time must advance 100 ms per frame: a recording at another rate is refused.
    let slow = synthetic().replacen("1,101,60,100,", "1,101,60,200,", 1);
    match load_ngsim(&write("time.csv", &slow)) {
        Err(PredictError::DataFormat { reason, .. }) => assert!(reason.contains("Global_Time"), "{reason}"),
        other => panic!("{other:?}"),
    }
    // Global_Time is required (the time base is checked against it), a column may not
    // repeat, and a negative speed or headway names its column.
    let no_time = synthetic().replacen("Global_Time", "Time", 1);
    match load_ngsim(&write("notime.csv", &no_time)) {
        Err(PredictError::DataFormat { line: 1, reason, .. }) => assert!(reason.contains("`Global_Time`"), "{reason}"),
        other => panic!("{other:?}"),
    }
    let repeated = synthetic().replacen("Total_Frames", "local_y(m)", 1);
    match load_ngsim(&write("repeated.csv", &repeated)) {
        Err(PredictError::DataFormat { line: 1, reason, .. }) => {
            assert!(reason.contains("`local_y(m)` appears twice"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
    for (from, to, what) in [
        (
            "1,100,60,0,5.0,90,20.0,",
            "1,100,60,0,5.0,90,-20.0,",
            "`v_Vel(m)` is negative: -20",
        ),
        (
            "1,100,60,0,5.0,90,20.0,0.0,,,30.0,",
            "1,100,60,0,5.0,90,20.0,0.0,,,-3.0,",
            "`Space_Headway(m)` is negative: -3",
        ),
    ] {
        let text = synthetic().replacen(from, to, 1);
        match load_ngsim(&write("negative.csv", &text)) {
            Err(PredictError::DataFormat { line: 2, reason, .. }) => assert!(reason.contains(what), "{reason}"),
            other => panic!("{to}: {other:?}"),
        }
    }
    // A file without line breaks is refused after one line's worth, not read into memory.
    match load_ngsim(std::path::Path::new("/dev/zero")) {
        Err(PredictError::DataFormat { reason, .. }) => assert!(reason.contains("longer than"), "{reason}"),
        other => panic!("{other:?}"),
    }
    let regrouped = format!("{}\n{}", synthetic().trim_end(), "1,999,60,0,5.0,300,20,0,,,0,0");
    match load_ngsim(&write("regroup.csv", &regrouped)) {
        Err(PredictError::DataFormat { reason, .. }) => assert!(reason.contains("grouped"), "{reason}"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn the_shared_us101_sample_loads() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/ngsim-us101/ngsim-us101-sample.csv");
    if !path.exists() {
        eprintln!(
            "skipped: {} is not there (the shared data folder sits beside the checkout)",
            path.display()
        );
        return;
    }
    let data = load_ngsim(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(data.trajectories.len(), 300);
    data.validate().unwrap();
    // Every vehicle crosses the whole section: at its first frame every point ahead of it has
    // an arrival time.
    for t in &data.trajectories {
        let ahead = NGSIM_POINTS.iter().filter(|&&c| c > t.obs[0][2] as f64).count();
        let known = t.targets[..10].iter().filter(|v| !v.is_nan()).count();
        assert_eq!(known, ahead, "vehicle {}", t.vehicle);
    }
    let first = &data.trajectories[0];
    assert!(first.obs[0][2] >= 0.0 && first.obs[0][2] <= 640.0);
}

/// A leader change (the headway drops from 30 m to 10 m when another vehicle cuts in) is not a
/// speed: the leader's speed stays at its true 20 m/s on both sides of the change.
#[test]
fn a_leader_change_keeps_plausible_leader_speeds() {
    let mut s = String::from(HEADER);
    s.push('\n');
    for k in 0..50 {
        let y = 90.0 + 2.0 * k as f64;
        let gap = if k < 25 { 30.0 } else { 10.0 };
        s.push_str(&format!("1,{},50,{},5.0,{y},20.0,0.0,,,{gap},1.5\n", 100 + k, 100 * k));
    }
    let data = load_ngsim(&write("leader-change.csv", &s)).unwrap();
    let t = &data.trajectories[0];
    for (k, o) in t.obs.iter().enumerate() {
        assert!((o[1] - 20.0).abs() < 0.5, "step {k}: leader speed {}", o[1]);
    }
    assert!(t.obs.len() > 27, "the trajectory runs past the change");
    assert!(
        (t.obs[27][0] - t.obs[27][2] - 10.0).abs() < 1e-4,
        "the new leader's gap"
    );
}
