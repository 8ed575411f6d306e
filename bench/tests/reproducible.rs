//! `reproduce` writes byte-identical tables on one and on two threads (timing files aside).

use confmerge_bench::*;
use confmerge_env::ScenarioConfig;
use confmerge_predict::{SplitSizes, TrainConfig};
use std::path::Path;

fn tiny(out: &Path) -> ReproduceConfig {
    ReproduceConfig {
        splits: SplitSizes {
            train: 120,
            calibration: 60,
            test: 20,
            seed: 4,
        },
        train: TrainConfig {
            max_epochs: 2,
            progress: false,
            ..TrainConfig::default()
        },
        seeds: 8,
        risk_episodes: 10,
        ngsim: None,
        ..ReproduceConfig::full(out.to_path_buf())
    }
}

fn deterministic_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        // Everything that varies between runs is in `run/`, a folder: every file here must match.
        .filter(|p| p.is_file())
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().to_string(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    files.sort();
    files
}

#[test]
fn one_and_two_threads_write_identical_files() {
    let base = std::env::temp_dir().join(format!("confmerge-repro-{}", std::process::id()));
    let run = |threads: usize| {
        let out = base.join(format!("t{threads}"));
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| reproduce(&tiny(&out), &ScenarioConfig::default()))
            .unwrap();
        deterministic_files(&out)
    };
    let one = run(1);
    let two = run(2);
    let names: Vec<&str> = one.iter().map(|(n, _)| n.as_str()).collect();
    for expected in [
        "episodes.csv",
        "summary.csv",
        "coverage.csv",
        "model.json",
        "calibration.bin",
        "coverage_vs_t.png",
    ] {
        assert!(names.contains(&expected), "{expected} missing from {names:?}");
    }
    assert_eq!(one.len(), two.len());
    // Every plan executed as planned: no episode crossed its target without merging.
    let episodes = &one.iter().find(|(n, _)| n == "episodes.csv").unwrap().1;
    let mut reader = csv::Reader::from_reader(episodes.as_slice());
    let rows: Vec<EpisodeRow> = reader.deserialize().map(|r| r.unwrap()).collect();
    assert!(!rows.is_empty());
    let missed: Vec<(String, u64)> = rows
        .iter()
        .filter(|r| r.missed_candidates > 0)
        .map(|r| (r.policy.clone(), r.seed))
        .collect();
    assert!(missed.is_empty(), "missed planned candidates in {missed:?}");
    for ((n1, b1), (n2, b2)) in one.iter().zip(&two) {
        assert_eq!(n1, n2);
        assert!(b1 == b2, "{n1} differs between 1 and 2 threads");
    }
    // Each stage run alone, from the files the run left, writes what the whole run wrote.
    let out = base.join("t1");
    for stage in confmerge_bench::reproduce::STAGES {
        confmerge_bench::reproduce::reproduce_stage(&tiny(&out), &ScenarioConfig::default(), stage.name).unwrap();
        for ((n1, b1), (n2, b2)) in one.iter().zip(&deterministic_files(&out)) {
            assert_eq!(n1, n2);
            assert!(b1 == b2, "{n1} differs after the stage {} ran alone", stage.name);
        }
    }
    let err = confmerge_bench::reproduce::reproduce_stage(&tiny(&out), &ScenarioConfig::default(), "nope")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no stage `nope`") && err.contains("figures") && err.contains("tables"),
        "{err}"
    );
    std::fs::remove_dir_all(&base).unwrap();
}

#[test]
fn an_interrupted_sweep_resumes_from_finished_cells_of_the_same_inputs_only() {
    let out = std::env::temp_dir().join(format!("confmerge-resume-{}", std::process::id()));
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    pool.install(|| reproduce(&tiny(&out), &ScenarioConfig::default()))
        .unwrap();
    let tools = Toolbox::load(ScenarioConfig::default(), &out).unwrap();
    assert_eq!(tools.shift, None);
    // A model knows its scenario: another one is an error naming both, unless asked for.
    let peak = (confmerge_env::preset("peak").unwrap().build)();
    let err = Toolbox::load(peak.clone(), &out).unwrap_err().to_string();
    assert!(err.contains("made for scenario paper") && err.contains("peak"), "{err}");
    let shifted = Toolbox::load_for(peak, &out, true).unwrap();
    assert!(shifted
        .shift
        .as_deref()
        .is_some_and(|s| s.contains("deployed in scenario peak")));
    // Every changed byte of the calibration is caught, in its header or its values.
    let bytes = std::fs::read(out.join("calibration.bin")).unwrap();
    let flipped = out.join("flipped");
    std::fs::create_dir_all(&flipped).unwrap();
    std::fs::copy(out.join("model.json"), flipped.join("model.json")).unwrap();
    let mut state = 12345u64;
    for k in 0..25 {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        // Alternately in the first 2 kB (magic, length, JSON header) and anywhere.
        let span = if k % 2 == 0 { bytes.len().min(2048) } else { bytes.len() };
        let at = (state >> 33) as usize % span;
        let mut changed = bytes.clone();
        changed[at] ^= 1 << (k % 8);
        std::fs::write(flipped.join("calibration.bin"), &changed).unwrap();
        assert!(
            Toolbox::load(ScenarioConfig::default(), &flipped).is_err(),
            "a changed byte at {at} was accepted"
        );
    }
    // A calibration of another model is refused even in a shift study.
    let other = out.join("other-model");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(out.join("calibration.bin"), other.join("calibration.bin")).unwrap();
    let mut model = confmerge_predict::LstmPredictor::load(&out.join("model.json")).unwrap();
    model.params[0] += 1.0;
    model.save(&other.join("model.json")).unwrap();
    let err = Toolbox::load_for(ScenarioConfig::default(), &other, true)
        .unwrap_err()
        .to_string();
    assert!(err.contains("scores the predictions of model"), "{err}");
    let policies = vec!["naive".to_string(), "conformal".to_string()];
    let sweep_dir = out.join("sweep");
    let (first, timings) = sweep(&tools, &policies, &[0.1], 6, &sweep_dir).unwrap();
    // The model and calibration read back from their files give the episodes reproduce ran
    // with them in memory, bit for bit (JSON floats parse exactly: serde_json float_roundtrip).
    let mut reader = csv::Reader::from_path(out.join("episodes.csv")).unwrap();
    let in_memory: Vec<EpisodeRow> = reader
        .deserialize()
        .map(|r| r.unwrap())
        .filter(|r: &EpisodeRow| {
            policies.contains(&r.policy) && (r.eps == 0.1 || r.eps.is_nan()) && r.seed < SWEEP_SEED_BASE + 6
        })
        .collect();
    let sorted = |rows: &[EpisodeRow]| {
        let mut v = rows.to_vec();
        v.sort_by(|a, b| (&a.policy, a.seed).cmp(&(&b.policy, b.seed)));
        String::from_utf8(to_csv(&v).unwrap()).unwrap()
    };
    assert!(
        sorted(&in_memory) == sorted(&first),
        "files read back give the episodes run from memory"
    );
    assert_eq!(timings.len(), 12, "everything computed the first time");
    let (again, timings) = sweep(&tools, &policies, &[0.1], 6, &sweep_dir).unwrap();
    let computed = |t: &[TimingRow]| t.iter().filter(|r| !r.from_cache).count();
    assert_eq!(computed(&timings), 0, "finished cells are read back, not recomputed");
    assert_eq!(
        timings.len(),
        12,
        "and their timings with them (timing files accumulate)"
    );
    assert_eq!(
        to_csv(&first).unwrap(),
        to_csv(&again).unwrap(),
        "the same rows (compared as CSV: NaN equals NaN)"
    );
    // A cached cell with an edited value (same rows, still valid CSV) is recomputed, not trusted.
    let naive = cells(&policies, &[0.1])[0].clone();
    let seeds6: Vec<u64> = (0..6).map(|s| SWEEP_SEED_BASE + s).collect();
    let cached = cell_path(&sweep_dir, &tools.fingerprint(), &naive, &seeds6);
    let text = std::fs::read_to_string(&cached).unwrap();
    let edited = text.replacen(",true,", ",false,", 1);
    assert_ne!(edited, text);
    std::fs::write(&cached, edited).unwrap();
    let (third, timings) = sweep(&tools, &policies, &[0.1], 6, &sweep_dir).unwrap();
    assert_eq!(computed(&timings), 6, "the edited cell alone is recomputed");
    assert_eq!(to_csv(&first).unwrap(), to_csv(&third).unwrap());
    // A damaged timing file (a cut row) makes its cell run again rather than drop its rows.
    let timing = cached.with_extension("timing.csv");
    let text = std::fs::read_to_string(&timing).unwrap();
    std::fs::write(&timing, &text[..text.len() - 9]).unwrap();
    let (fourth, timings) = sweep(&tools, &policies, &[0.1], 6, &sweep_dir).unwrap();
    assert_eq!(
        computed(&timings),
        6,
        "the cell of the damaged timing file alone is recomputed"
    );
    assert_eq!(timings.len(), 12, "no timing row is lost");
    assert_eq!(to_csv(&first).unwrap(), to_csv(&fourth).unwrap());
    // A cell copied into the folder of other inputs, checksum file and all, is not taken for
    // theirs: its checksum file names the inputs it was computed from.
    let other_inputs = Toolbox {
        config: ScenarioConfig {
            delta: 1.25,
            ..ScenarioConfig::default()
        },
        ..tools.clone()
    };
    let with_fnv = |p: &std::path::Path| {
        let mut s = p.as_os_str().to_owned();
        s.push(".fnv");
        std::path::PathBuf::from(s)
    };
    let record = std::fs::read_to_string(with_fnv(&cached)).unwrap();
    assert!(record.starts_with(&tools.fingerprint()), "{record}");
    let copied = cell_path(&sweep_dir, &other_inputs.fingerprint(), &naive, &seeds6);
    std::fs::create_dir_all(copied.parent().unwrap()).unwrap();
    std::fs::copy(&cached, &copied).unwrap();
    std::fs::copy(with_fnv(&cached), with_fnv(&copied)).unwrap();
    let (_, timings) = sweep(&other_inputs, &policies, &[0.1], 6, &sweep_dir).unwrap();
    assert_eq!(computed(&timings), 12, "the copied cell is recomputed, not reused");
    // Other inputs (a different scenario) never reuse those cells.
    let other = Toolbox {
        config: ScenarioConfig {
            delta: 1.5,
            ..ScenarioConfig::default()
        },
        ..tools.clone()
    };
    let (_, timings) = sweep(&other, &policies, &[0.1], 6, &sweep_dir).unwrap();
    assert_eq!(computed(&timings), 12);
    // Other settings into the same folder would overwrite its tables: refused with a message;
    // in their own folder, other seeds (one more) are other cells.
    let err = sweep(&tools, &policies, &[0.1], 7, &sweep_dir).unwrap_err().to_string();
    assert!(err.contains("holds a sweep with other settings"), "{err}");
    let (_, timings) = sweep(&tools, &policies, &[0.1], 7, &out.join("sweep7")).unwrap();
    assert_eq!(computed(&timings), 14);
    // While a sweep writes a folder, another is refused (a live process holds the lock);
    // the lock of a process that is gone is taken over.
    std::fs::write(sweep_dir.join("cells/.sweep.lock"), "1").unwrap();
    let err = sweep(&tools, &policies, &[0.1], 6, &sweep_dir).unwrap_err().to_string();
    assert!(err.contains("being written by another sweep"), "{err}");
    assert!(err.contains(".sweep.lock"), "the message names the lock file: {err}");
    // A gone process's lock, and an empty, damaged or foreign one (no process number), are stale.
    for stale in ["4294967295", "", "garbage", "\u{0}\u{1}"] {
        std::fs::write(sweep_dir.join("cells/.sweep.lock"), stale).unwrap();
        assert!(
            sweep(&tools, &policies, &[0.1], 6, &sweep_dir).is_ok(),
            "a stale lock {stale:?} is taken over"
        );
    }
    assert!(!sweep_dir.join("cells/.sweep.lock").exists(), "released at the end");
    // The file a killed sweep wrote before linking it as the lock does not stay for good.
    std::fs::write(sweep_dir.join("cells/.sweep.lock.4294967295"), "4294967295").unwrap();
    sweep(&tools, &policies, &[0.1], 6, &sweep_dir).unwrap();
    assert!(
        !sweep_dir.join("cells/.sweep.lock.4294967295").exists(),
        "a gone process's file is removed"
    );
    // The cache key covers the code: other code, another folder of cells.
    assert_ne!(
        tools.fingerprint(),
        tools.fingerprint_with_code("0.1.0+0000000000000000")
    );
    assert_eq!(tools.fingerprint(), tools.fingerprint_with_code(CODE_VERSION));
    let cell = &cells(&policies, &[0.1])[0];
    let seeds: Vec<u64> = (0..6).map(|s| SWEEP_SEED_BASE + s).collect();
    let path = |fp: &str, seeds: &[u64]| cell_path(&sweep_dir, fp, cell, seeds);
    assert_ne!(
        path(&tools.fingerprint(), &seeds),
        path(&tools.fingerprint_with_code("old"), &seeds)
    );
    let shifted: Vec<u64> = seeds.iter().map(|s| s + 1).collect();
    assert_ne!(
        path(&tools.fingerprint(), &seeds),
        path(&tools.fingerprint(), &shifted),
        "seed base in the key"
    );
    std::fs::remove_dir_all(&out).unwrap();
}
