//! Bad input to the `confmerge` command: a clear message, a non-zero exit, nothing half-written.

use std::path::Path;
use std::process::Command;

use confmerge_env::ScenarioConfig;

fn run_confmerge(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_confmerge"))
        .args(args)
        .output()
        .unwrap()
}

/// Runs `confmerge args`: whether it succeeded and its standard error.
fn confmerge(args: &[&str]) -> (bool, String) {
    let out = run_confmerge(args);
    (out.status.success(), String::from_utf8_lossy(&out.stderr).to_string())
}

/// Runs `confmerge args`: whether it succeeded and its standard output.
fn confmerge_stdout(args: &[&str]) -> (bool, String) {
    let out = run_confmerge(args);
    (out.status.success(), String::from_utf8_lossy(&out.stdout).to_string())
}

/// A quick reproduction shared by the tests of this file (made once).
fn model_dir() -> std::path::PathBuf {
    static MADE: std::sync::Once = std::sync::Once::new();
    let dir = std::env::temp_dir().join(format!("confmerge-cli-{}", std::process::id()));
    MADE.call_once(|| {
        let (ok, err) = confmerge(&[
            "reproduce",
            "--quick",
            "--scenario",
            "paper",
            "--out",
            dir.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
    });
    dir
}

fn no_temporary_files(dir: &Path) {
    for e in std::fs::read_dir(dir).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().to_string();
        assert!(!name.ends_with(".tmp"), "left a temporary file {name}");
    }
}

#[test]
fn bad_input_is_a_clear_error_with_nonzero_exit() {
    let dir = model_dir();
    let d = dir.to_str().unwrap();
    let out = dir.join("sweep-out");
    let o = out.to_str().unwrap();

    let (ok, err) = confmerge(&[
        "sweep",
        "--policies",
        "conformal,telepathy",
        "--seeds",
        "2",
        "--model-dir",
        d,
        "--out",
        o,
    ]);
    assert!(!ok && err.contains("unknown policy `telepathy`"), "{err}");
    let (ok, err) = confmerge(&["sweep", "--eps", "1.5", "--seeds", "2", "--model-dir", d, "--out", o]);
    assert!(!ok && err.contains("eps must lie in (0, 1)"), "{err}");

    let missing = dir.join("nowhere");
    let (ok, err) = confmerge(&[
        "sweep",
        "--seeds",
        "2",
        "--model-dir",
        missing.to_str().unwrap(),
        "--out",
        o,
    ]);
    assert!(!ok && err.contains("model.json"), "{err}");

    let corrupt = dir.join("corrupt");
    std::fs::create_dir_all(&corrupt).unwrap();
    let text = std::fs::read_to_string(dir.join("model.json")).unwrap();
    std::fs::write(corrupt.join("model.json"), &text[..text.len() / 3]).unwrap();
    std::fs::copy(dir.join("calibration.bin"), corrupt.join("calibration.bin")).unwrap();
    let (ok, err) = confmerge(&[
        "sweep",
        "--seeds",
        "2",
        "--model-dir",
        corrupt.to_str().unwrap(),
        "--out",
        o,
    ]);
    assert!(!ok && err.contains("truncated or corrupted"), "{err}");

    let blocker = dir.join("a-file");
    std::fs::write(&blocker, b"x").unwrap();
    let unwritable = blocker.join("sub");
    let (ok, err) = confmerge(&[
        "sweep",
        "--seeds",
        "2",
        "--model-dir",
        d,
        "--out",
        unwritable.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("cannot write"), "{err}");

    let (ok, err) = confmerge(&["--config", "/nonexistent.toml", "sweep", "--model-dir", d, "--out", o]);
    assert!(!ok && err.contains("nonexistent.toml"), "{err}");
    // A folder without a model: the message says which command makes one.
    let (ok, err) = confmerge(&["sweep", "--model-dir", "/nonexistent", "--out", o]);
    assert!(!ok && err.contains("confmerge reproduce --out /nonexistent"), "{err}");

    // Inputs that used to count a cell twice, abort on an allocation or hang.
    let (ok, err) = confmerge(&[
        "sweep",
        "--eps",
        "0.1,0.1",
        "--seeds",
        "2",
        "--model-dir",
        d,
        "--out",
        o,
    ]);
    assert!(!ok && err.contains("eps 0.1 is given twice"), "{err}");
    for seeds in ["99999999999999", "18446744073709551615"] {
        let (ok, err) = confmerge(&["sweep", "--seeds", seeds, "--model-dir", d, "--out", o]);
        assert!(!ok && err.contains("exceed the limit of 10000000"), "{seeds}: {err}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_confmerge"))
        .args(["sweep", "--seeds", "2", "--model-dir", d, "--out", o])
        .env("RAYON_NUM_THREADS", "20000")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("limit of 1024 threads"), "{err}");
    let (ok, err) = confmerge(&["sweep", "--scenario", "rush", "--model-dir", d, "--out", o]);
    assert!(!ok && err.contains("unknown scenario `rush`"), "{err}");
    let (ok, err) = confmerge(&[
        "sweep",
        "--scenario",
        "peak",
        "--seeds",
        "2",
        "--model-dir",
        d,
        "--out",
        o,
    ]);
    assert!(!ok && err.contains("pass --shift"), "{err}");
    no_temporary_files(&dir);
}

#[test]
fn simulate_writes_a_recording() {
    let dir = model_dir();
    let csv = dir.join("episode.csv");
    let (ok, err) = confmerge(&[
        "simulate",
        "--seed",
        "3",
        "--policy",
        "oracle",
        "--model-dir",
        dir.to_str().unwrap(),
        "--out",
        csv.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.starts_with("step,time,vehicle,kind,lane,position,speed,accel,mode,altruism\n"));
    assert!(text.lines().count() > 50);
    let plans = std::fs::read_to_string(dir.join("episode_plans.csv")).unwrap();
    assert!(
        plans.starts_with("step,time,feasible,candidate,merge_time,merge_speed\n"),
        "{plans}"
    );
}

#[test]
fn simulate_writes_a_video_and_refuses_what_it_cannot_write() {
    let dir = model_dir();
    let gif = dir.join("episode.gif");
    let csv = dir.join("with-video.csv");
    let args = |video: &str, size: &str| {
        let d = dir.to_str().unwrap().to_string();
        vec![
            "simulate".to_string(),
            "--seed".into(),
            "3".into(),
            "--model-dir".into(),
            d,
            "--video".into(),
            video.to_string(),
            "--size".into(),
            size.to_string(),
            "--fps".into(),
            "5".into(),
        ]
    };
    let run = |a: Vec<String>| confmerge(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let mut with_csv = args(gif.to_str().unwrap(), "320x120");
    let png = dir.join("frame.png");
    with_csv.extend(["--out".to_string(), csv.to_str().unwrap().to_string()]);
    with_csv.extend([
        "--frame".to_string(),
        png.to_str().unwrap().to_string(),
        "--frame-at".into(),
        "2.5".into(),
    ]);
    let (ok, err) = run(with_csv);
    assert!(ok, "{err}");
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG\r\n\x1a\n"));
    let bytes = std::fs::read(&gif).unwrap();
    assert!(bytes.starts_with(b"GIF89a") && bytes.ends_with(&[0x3b]), "a whole GIF");
    let frames: usize = err
        .split_whitespace()
        .find_map(|w| w.strip_prefix('(').and_then(|n| n.parse().ok()))
        .unwrap();
    let steps = std::fs::read_to_string(&csv)
        .unwrap()
        .lines()
        .filter(|l| l.contains(",cav,"))
        .count();
    // A frame every other step at 5 fps (dt 0.1 s), the first and the last state included.
    assert!(
        frames == steps.div_ceil(2) || frames == steps.div_ceil(2) + 1,
        "{frames} frames for {steps} states"
    );
    for (video, size, message) in [
        ("episode.mp4", "320x120", "not a .gif"),
        ("episode.gif", "5x5", "render size"),
        ("episode.gif", "wide", "WIDTHxHEIGHT"),
    ] {
        let (ok, err) = run(args(dir.join(video).to_str().unwrap(), size));
        assert!(!ok && err.contains(message), "{video} {size}: {err}");
    }
    assert!(!dir.join("episode.mp4").exists());
    no_temporary_files(&dir);
}

#[test]
fn config_defaults_prints_a_config_that_reads_back_and_the_examples_are_valid() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for scenario in ["paper", "inflow"] {
        let (ok, text) = confmerge_stdout(&["config", "--defaults", "--scenario", scenario]);
        assert!(ok, "{text}");
        let preset = confmerge_env::preset(scenario).unwrap();
        assert_eq!(ScenarioConfig::from_toml_str(&text).unwrap(), (preset.build)());
        assert!(text.contains("# Upstream inflow"), "documented keys");
    }
    // examples/defaults.toml is the output of `confmerge config --defaults`, kept current.
    let (_, text) = confmerge_stdout(&["config", "--defaults"]);
    let committed = std::fs::read_to_string(root.join("examples/defaults.toml")).unwrap();
    assert_eq!(
        committed, text,
        "examples/defaults.toml is stale: confmerge config --defaults > examples/defaults.toml"
    );
    let mut examples = 0;
    for entry in std::fs::read_dir(root.join("examples")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            ScenarioConfig::from_path(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            examples += 1;
        }
    }
    assert!(examples >= 4, "{examples} examples");
}

/// Counts and seeds that overflow: a clear error before anything is allocated or written
/// (hardening round two: `collect --episodes 2^64-1` panicked, `--episodes 2^32` aborted, and
/// `--first-seed 2^64-1 --episodes 1` wrapped around to an empty data set); a parameter given
/// twice and a config with a repeated key are refused.
#[test]
fn overflowing_counts_and_repeated_names_are_refused() {
    let dir = std::env::temp_dir().join(format!("confmerge-overflow-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("data.json");
    let o = out.to_str().unwrap();
    let models = model_dir();
    let m = models.to_str().unwrap();
    for (args, expected) in [
        (
            vec!["collect", "--out", o, "--episodes", "18446744073709551615"],
            "exceed the limit",
        ),
        (
            vec!["collect", "--out", o, "--episodes", "4294967296"],
            "exceed the limit",
        ),
        (
            vec![
                "collect",
                "--out",
                o,
                "--first-seed",
                "18446744073709551615",
                "--episodes",
                "1",
            ],
            "pass the largest seed",
        ),
        (
            vec![
                "simulate",
                "--model-dir",
                m,
                "--policy",
                "conformal",
                "--param",
                "gate=1",
                "--param",
                "gate=0",
            ],
            "given twice",
        ),
    ] {
        let (ok, err) = confmerge(&args);
        assert!(!ok && err.contains(expected), "{args:?}: {err}");
    }
    assert!(!out.exists(), "nothing written");
    let config = dir.join("twice.json");
    std::fs::write(&config, "{\"dt\": 0.1, \"dt\": 0.2}").unwrap();
    let (ok, err) = confmerge(&["simulate", "--config", config.to_str().unwrap()]);
    assert!(
        !ok && err.contains("given twice") && err.contains("twice.json"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// An output never replaces an input or another output, and a label is a name, not a path
/// (hardening round two: `coverage --dataset D/model.json --toolbox --out D` overwrote the data
/// set with the model, `--label ../escaped` wrote into the parent of `--out`, and
/// `simulate --video same.gif --frame same.gif` left a PNG named .gif).
#[test]
fn outputs_never_replace_inputs() {
    let dir = std::env::temp_dir().join(format!("confmerge-inputs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let d = dir.to_str().unwrap();
    let data = dir.join("model.json");
    let (ok, err) = confmerge(&["collect", "--out", data.to_str().unwrap(), "--episodes", "4"]);
    assert!(ok, "{err}");
    let before = std::fs::read(&data).unwrap();
    let x_model = dir.join("x_model.json");
    std::fs::copy(&data, &x_model).unwrap();
    for (args, expected) in [
        (
            vec!["coverage", "--dataset", data.to_str().unwrap(), "--toolbox", "--out", d],
            "would overwrite",
        ),
        (
            vec![
                "coverage",
                "--dataset",
                x_model.to_str().unwrap(),
                "--label",
                "x",
                "--out",
                d,
            ],
            "would overwrite",
        ),
        (
            vec![
                "coverage",
                "--dataset",
                data.to_str().unwrap(),
                "--test",
                data.to_str().unwrap(),
                "--label",
                "y",
                "--out",
                d,
            ],
            "is the training file",
        ),
        (
            vec![
                "coverage",
                "--dataset",
                data.to_str().unwrap(),
                "--label",
                "../escaped",
                "--out",
                d,
            ],
            "plain name",
        ),
        (
            vec!["simulate", "--video", "/tmp/same.gif", "--frame", "/tmp/same.gif"],
            "would overwrite",
        ),
    ] {
        let (ok, err) = confmerge(&args);
        assert!(!ok && err.contains(expected), "{args:?}: {err}");
    }
    assert_eq!(std::fs::read(&data).unwrap(), before, "the data set is untouched");
    assert!(!dir.parent().unwrap().join("escaped_coverage.csv").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `risk --param` and `--first-seed`: the calibrated planner's parameters are checked before
/// any episode runs (`margin_scale` is the calibration's to choose), the test seeds may not be
/// calibration seeds, and a sweep from `--first-seed` runs those seeds and keeps its cache apart.
#[test]
fn risk_and_sweep_take_their_seeds_and_the_planner_parameters() {
    let dir = model_dir();
    let d = dir.to_str().unwrap();
    let out = dir.join("risk-seeds");
    let o = out.to_str().unwrap();
    for (args, expected) in [
        (
            vec!["risk", "--model-dir", d, "--out", o, "--param", "margin_scale=0.5"],
            "what the risk calibration chooses",
        ),
        (
            vec!["risk", "--model-dir", d, "--out", o, "--param", "merge_speed_margin=-1"],
            "finite speed >= 0 m/s, got -1",
        ),
        (
            vec!["risk", "--model-dir", d, "--out", o, "--param", "slot_width=1"],
            "no parameter `slot_width`",
        ),
        (
            vec![
                "risk",
                "--model-dir",
                d,
                "--out",
                o,
                "--first-seed",
                "20000100",
                "--seeds",
                "5",
            ],
            "test seed 20000100 is a calibration seed",
        ),
        (
            vec![
                "risk",
                "--model-dir",
                d,
                "--out",
                o,
                "--first-seed",
                "18446744073709551615",
            ],
            "pass the largest seed",
        ),
    ] {
        let (ok, err) = confmerge(&args);
        assert!(!ok && err.contains(expected), "{args:?}: {err}");
    }
    assert!(!out.exists(), "refused before anything is written");
    let sweep = |first: &str| {
        let (ok, err) = confmerge(&[
            "sweep",
            "--model-dir",
            d,
            "--out",
            o,
            "--policies",
            "naive",
            "--seeds",
            "3",
            "--first-seed",
            first,
        ]);
        assert!(ok, "{err}");
        let text = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
        text.lines()
            .skip(1)
            .map(|l| l.split(',').nth(2).unwrap().to_string())
            .collect::<Vec<_>>()
    };
    assert_eq!(sweep("30000000"), ["30000000", "30000001", "30000002"]);
    // Another first seed in the same folder is another sweep: refused, not mixed.
    let (ok, err) = confmerge(&[
        "sweep",
        "--model-dir",
        d,
        "--out",
        o,
        "--policies",
        "naive",
        "--seeds",
        "3",
    ]);
    assert!(!ok && err.contains("3 seeds from 30000000"), "{err}");
    // The risk files name the calibrated planner's parameters.
    let risk_out = dir.join("risk-params");
    let (ok, err) = confmerge(&[
        "risk",
        "--model-dir",
        d,
        "--out",
        risk_out.to_str().unwrap(),
        "--eps",
        "0.1",
        "--episodes",
        "4",
        "--seeds",
        "2",
        "--first-seed",
        "30000000",
        "--param",
        "merge_speed_margin=0",
    ]);
    assert!(ok, "{err}");
    let risk = std::fs::read_to_string(risk_out.join("risk.md")).unwrap();
    assert!(
        risk.starts_with("The calibrated planner: `conformal-rss` with `merge_speed_margin=0`"),
        "{risk}"
    );
    std::fs::remove_dir_all(&out).unwrap();
    std::fs::remove_dir_all(&risk_out).unwrap();
}
