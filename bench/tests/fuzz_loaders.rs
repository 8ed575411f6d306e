//! Every loader and the environment's step/reset boundary under arbitrary bytes and structured
//! mutations of valid inputs: errors, never panics. CI runs a few hundred cases per target; the
//! documented long run is
//!
//! ```text
//! CONFMERGE_FUZZ_CASES=100000 cargo test --release -p confmerge-bench --test fuzz_loaders
//! ```
//!
//! (proptest counts the cases; a panic fails the test with the input that caused it).

use confmerge_baselines::CalibrationTable;
use confmerge_bench::Toolbox;
use confmerge_env::{MergeEnv, ScenarioConfig, VecMergeEnv};
use confmerge_predict::exid::{load_exid, ExidOptions};
use confmerge_predict::ngsim::load_ngsim;
use confmerge_predict::{Layout, LstmPredictor, Normalisation};
use proptest::prelude::*;
use std::path::PathBuf;

fn cases() -> u32 {
    std::env::var("CONFMERGE_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300)
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("confmerge-fuzz-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Tokens that break numbers in interesting ways.
const TOKENS: [&str; 12] = [
    "1e39",
    "-1",
    "1e308",
    "NaN",
    "-0",
    "18446744073709551616",
    "",
    "null",
    "\"x\"",
    "1e-320",
    "[",
    "}",
];

/// A structured mutation: (kind, position, byte, length).
type Mutation = (u8, u32, u8, u16);

fn mutate(seed: &[u8], mutations: &[Mutation]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for &(kind, pos, byte, len) in mutations {
        if b.is_empty() {
            b.push(byte);
            continue;
        }
        let at = pos as usize % b.len();
        let len = (len as usize % 64).min(b.len() - at);
        match kind % 5 {
            0 => b[at] = byte,
            1 => {
                b.drain(at..at + len);
            }
            2 => b.insert(at, byte),
            3 => {
                let piece: Vec<u8> = b[at..at + len].to_vec();
                b.splice(at..at, piece);
            }
            _ => {
                // Replace the number that starts at or after `at` with a token.
                if let Some(start) = (at..b.len()).find(|&i| b[i].is_ascii_digit()) {
                    let end = (start..b.len())
                        .find(|&i| !(b[i].is_ascii_digit() || b[i] == b'.' || b[i] == b'e' || b[i] == b'-'))
                        .unwrap_or(b.len());
                    let token = TOKENS[byte as usize % TOKENS.len()].as_bytes();
                    b.splice(start..end, token.iter().copied());
                }
            }
        }
    }
    b
}

fn input() -> impl Strategy<Value = (bool, Vec<u8>, Vec<Mutation>)> {
    (
        any::<bool>(),
        prop::collection::vec(any::<u8>(), 0..400),
        prop::collection::vec(any::<Mutation>(), 1..8),
    )
}

/// The seed itself or, one time in two, arbitrary bytes; then the mutations.
fn fuzzed(seed: &[u8], (raw, bytes, mutations): &(bool, Vec<u8>, Vec<Mutation>)) -> Vec<u8> {
    if *raw {
        mutate(bytes, mutations)
    } else {
        mutate(seed, mutations)
    }
}

fn small_model() -> LstmPredictor {
    let layout = Layout::new(10);
    LstmPredictor {
        layout,
        params: (0..layout.total).map(|i| (i % 7) as f32 * 0.01).collect(),
        norm: Normalisation {
            input_mean: [0.0; 8],
            input_std: [1.0; 8],
            target_scale: 10.0,
        },
        scenario: Some(confmerge_env::ScenarioStamp::of(&ScenarioConfig::default())),
    }
}

fn small_calibration(model: &LstmPredictor) -> CalibrationTable {
    let (steps, l) = (3, 10);
    let residuals = [0.1f32, -0.5, 1.25, -3.0].map(|r| vec![r; steps * l]).to_vec();
    let maxima = vec![vec![0.5f32; steps * l], vec![2.0; steps * l]];
    let mut table = CalibrationTable::new(l, 0, residuals, maxima).unwrap();
    table.scenario = Some(confmerge_env::ScenarioStamp::of(&ScenarioConfig::default()));
    table.model = Some(model.fingerprint());
    table
}

/// Two vehicles in NGSIM's columns; vehicle 1 passes the first arrival points (100 m, 150 m).
fn ngsim_seed() -> String {
    let mut s = String::from("Vehicle_ID,Frame_ID,Total_Frames,Global_Time,local_x(m),local_y(m),v_Vel(m),v_Acc(m),H_v_Vel(m),H_v_Acc(m),Space_Headway(m),Time_Headway\n");
    for k in 0..40 {
        s.push_str(&format!(
            "1,{},40,{},5.0,{},20.0,0.0,,,30.0,1.5\n",
            100 + k,
            100 * k,
            90.0 + 2.0 * k as f64
        ));
    }
    for k in 0..10 {
        s.push_str(&format!(
            "2,{},10,{},5.0,{},10.0,0.0,,,0.0,0.0\n",
            300 + k,
            100 * k,
            95.0 + k as f64
        ));
    }
    s
}

const EXID_TRACKS: &str = "recordingId,trackId,frame,xCenter,yCenter,heading,xVelocity,yVelocity,lonVelocity,laneletId,leadId,rearId\n\
0,1,0,10.0,5.0,0.0,20,0,20.0,10,-1,-1\n0,1,1,10.8,5.0,0.0,20,0,20.0,10,-1,-1\n0,1,2,11.6,5.0,0.0,20,0,20.0,10;11,-1,-1\n";

/// An exiD recording with `tracks` in the scratch folder `name` (one per test: the tests run in
/// parallel and must not write each other's files).
fn exid_dir(name: &str, tracks: &[u8]) -> PathBuf {
    let dir = scratch(name);
    std::fs::write(
        dir.join("00_recordingMeta.csv"),
        "recordingId,locationId,frameRate,speedLimit\n0,2,25,33.33\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("00_tracksMeta.csv"),
        "recordingId,trackId,initialFrame,finalFrame,numFrames,width,length,class\n0,1,0,2,3,2,5,car\n",
    )
    .unwrap();
    std::fs::write(dir.join("00_tracks.csv"), tracks).unwrap();
    dir.join("00")
}

fn exid_options() -> ExidOptions {
    ExidOptions {
        lanelets: vec![10],
        heading_deg: None,
        points: vec![0.5, 1.2],
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn scenario_configs_from_toml_and_json(case in input()) {
        let json = serde_json::to_string(&ScenarioConfig::default()).unwrap();
        let toml = "dt = 0.1\ntime_limit = 60.0\nhdv_count_max = 5\nfirst_candidate = 200.0\n";
        let j = fuzzed(json.as_bytes(), &case);
        let t = fuzzed(toml.as_bytes(), &case);
        if let Ok(cfg) = ScenarioConfig::from_json_str(&String::from_utf8_lossy(&j)) {
            // Whatever parses and validates must run.
            let mut env = MergeEnv::new(cfg).unwrap();
            env.reset(1);
            for _ in 0..5 {
                if env.step(&[0.0, 0.0]).map(|o| o.terminated || o.truncated).unwrap_or(true) {
                    break;
                }
            }
        }
        let _ = ScenarioConfig::from_toml_str(&String::from_utf8_lossy(&t));
    }

    #[test]
    fn model_files(case in input()) {
        let text = small_model().to_json();
        let bytes = fuzzed(text.as_bytes(), &case);
        if let Ok(model) = LstmPredictor::from_json(&String::from_utf8_lossy(&bytes), "fuzz") {
            prop_assert!(model.params.iter().all(|p| p.is_finite()));
            prop_assert!(model.norm.target_scale.is_finite() && model.norm.target_scale > 0.0);
        }
    }

    #[test]
    fn calibration_files_through_the_toolbox(case in input()) {
        let dir = scratch("calibration");
        let model = small_model();
        model.save(&dir.join("model.json")).unwrap();
        let bytes = small_calibration(&model).to_compact();
        std::fs::write(dir.join("calibration.bin"), fuzzed(&bytes, &case)).unwrap();
        if let Ok(tools) = Toolbox::load(ScenarioConfig::default(), &dir) {
            // What loads must build every policy.
            for name in confmerge_baselines::policy_names() {
                prop_assert!(tools.policy(name, 0.1).is_ok());
            }
        }
    }

    /// The compact calibration the Python package embeds, through the same checks.
    #[test]
    fn compact_calibrations_through_the_toolbox(case in input()) {
        let model = small_model();
        let bytes = fuzzed(&small_calibration(&model).to_compact(), &case);
        if let Ok(tools) = Toolbox::from_embedded(ScenarioConfig::default(), &model.to_json(), &bytes, false) {
            for name in confmerge_baselines::policy_names() {
                prop_assert!(tools.policy(name, 0.1).is_ok());
            }
        }
    }

    #[test]
    fn ngsim_files(case in input()) {
        let path = scratch("ngsim").join("us101.csv");
        std::fs::write(&path, fuzzed(ngsim_seed().as_bytes(), &case)).unwrap();
        let _ = load_ngsim(&path);
    }

    #[test]
    fn exid_tracks(case in input()) {
        let _ = load_exid(&exid_dir("exid", &fuzzed(EXID_TRACKS.as_bytes(), &case)), &exid_options());
    }

    /// Data set files (another simulator's recordings for `coverage --dataset`): what loads
    /// trains without a panic's worth of bad shapes.
    #[test]
    fn dataset_files(case in input()) {
        let path = scratch("dataset").join("data.json");
        std::fs::write(&path, fuzzed(&dataset_seed(), &case)).unwrap();
        if let Ok(data) = confmerge_predict::Dataset::load(&path) {
            prop_assert!(data.validate().is_ok());
        }
    }

    /// The boundary another simulator reports through (`ExternalEpisode`, Python's
    /// `confmerge.highway`): any numbers and lengths, in any order of calls.
    #[test]
    fn external_episode_reports(values in prop::collection::vec(any::<u64>(), 0..60), cut in 0usize..8) {
        let x: Vec<f64> = values.iter().map(|&b| f64::from_bits(b)).collect();
        let get = |i: usize| x.get(i).copied().unwrap_or(1.0);
        let split = cut.min(x.len());
        let cfg = ScenarioConfig::default();
        let started = confmerge_bench::ExternalEpisode::with_behaviour(cfg, 1, (get(0), get(1)), (&x[..split], &x[..split]));
        if let Ok(mut episode) = started {
            for chunk in x.chunks(4) {
                let _ = episode.command();
                let n = chunk.len().min(cut);
                let _ = episode.advance((chunk[0], get(2)), (&chunk[..n], &chunk[..n]), chunk[0].is_sign_negative());
            }
        }
    }

    /// The Python `step`/`reset` boundary, in Rust: any action values (NaN, infinities, out of
    /// range), any lengths and seeds, on the single and the vector env.
    #[test]
    fn env_step_and_reset(actions in prop::collection::vec(any::<u64>(), 0..40), seed in any::<u64>(), reset_first in any::<bool>()) {
        let mut env = MergeEnv::new(ScenarioConfig::default()).unwrap();
        let mut vec = VecMergeEnv::new(ScenarioConfig::default(), 2).unwrap();
        if reset_first {
            env.reset(seed);
            let _ = vec.reset(&[seed, seed ^ 1]);
        }
        let values: Vec<f64> = actions.iter().map(|&b| f64::from_bits(b)).collect();
        for chunk in values.chunks(3) {
            let _ = env.step(&chunk[..chunk.len().min(2)]);
            let _ = env.step(chunk);
            let _ = vec.step(chunk, Some(&[seed, seed]));
            let _ = vec.step(&[chunk[0], 0.0, 0.0, chunk[chunk.len() - 1]], None);
            if env.is_done() {
                env.reset(seed);
            }
        }
    }
}

/// A small valid data set file's bytes: two episodes of our world (made once; the tests run in
/// parallel, so nothing shared is written to disk).
fn dataset_seed() -> Vec<u8> {
    static SEED: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    SEED.get_or_init(|| {
        let data = confmerge_predict::collect_dataset(&ScenarioConfig::default(), 0..2).unwrap();
        serde_json::to_vec(&data).unwrap()
    })
    .clone()
}

/// The seeds the mutations start from are valid inputs, so the fuzzing reaches past the parsers.
#[test]
fn seeds_are_valid_inputs() {
    let model = small_model();
    assert!(LstmPredictor::from_json(&model.to_json(), "seed").is_ok());
    let dir = scratch("seed-calibration");
    model.save(&dir.join("model.json")).unwrap();
    std::fs::write(dir.join("calibration.bin"), small_calibration(&model).to_compact()).unwrap();
    Toolbox::load(ScenarioConfig::default(), &dir).unwrap();
    let compact = small_calibration(&model).to_compact();
    Toolbox::from_embedded(ScenarioConfig::default(), &model.to_json(), &compact, false).unwrap();
    let path = scratch("seed-ngsim").join("us101.csv");
    std::fs::write(&path, ngsim_seed()).unwrap();
    let ngsim = load_ngsim(&path);
    assert!(ngsim.is_ok(), "{ngsim:?}");
    let exid = load_exid(&exid_dir("seed-exid", EXID_TRACKS.as_bytes()), &exid_options());
    assert!(exid.is_ok(), "{exid:?}");
    let path = scratch("seed-dataset").join("data.json");
    std::fs::write(&path, dataset_seed()).unwrap();
    assert!(confmerge_predict::Dataset::load(&path).is_ok());
    assert!(
        ScenarioConfig::from_toml_str("dt = 0.1\ntime_limit = 60.0\nhdv_count_max = 5\nfirst_candidate = 200.0\n")
            .is_ok()
    );
}
