//! The env step's speed beside highway-env's `merge-v0` measured in the same run (DESIGN.md §7).
//! This machine's speed swings by 2x between phases, so a ratio is only meaningful between
//! figures measured side by side: `confmerge env-speed` alternates rounds of both.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use confmerge_env::{MergeEnv, BENCH_ACTION};

/// Throughput of one timed round.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpeedRound {
    /// Environment steps per second.
    pub steps_per_s: f64,
    /// Simulated vehicle-seconds per second: every vehicle moved `dt` per step.
    pub vehicle_s_per_s: f64,
}

/// Our env for about `seconds`: constant action, resets when an episode ends (the loop of
/// `cargo bench -p confmerge-env --bench env_step`), in chunks of 1000 steps.
pub fn env_round(env: &mut MergeEnv, seed: &mut u64, seconds: f64) -> SpeedRound {
    let dt = env.config().dt;
    let (mut steps, mut vehicle_steps) = (0u64, 0u64);
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        vehicle_steps += env
            .run_constant_action(std::hint::black_box(&BENCH_ACTION), seed, 1000)
            .expect("a valid constant action");
        steps += 1000;
    }
    let elapsed = start.elapsed().as_secs_f64();
    SpeedRound {
        steps_per_s: steps as f64 / elapsed,
        vehicle_s_per_s: vehicle_steps as f64 * dt / elapsed,
    }
}

/// Time a peer round may take beyond its `seconds` (Python start-up and highway-env's import
/// take a few seconds), s; a peer still running then is killed and the round is an error.
pub const PEER_ALLOWANCE_S: f64 = 120.0;

/// One round of the Python peer `script` (bench/peers/highway_env_merge.py) for `seconds`,
/// run by `python`; it prints `<steps/s> <vehicle-s/s>` with `--quiet`. A peer that has not
/// finished after `seconds` + [`PEER_ALLOWANCE_S`] is killed (a hung peer never hangs the
/// bench).
pub fn peer_round(python: &Path, script: &Path, seconds: f64) -> Result<SpeedRound, String> {
    peer_round_within(python, script, seconds, seconds + PEER_ALLOWANCE_S)
}

/// [`peer_round`] with its time limit, s.
fn peer_round_within(python: &Path, script: &Path, seconds: f64, limit: f64) -> Result<SpeedRound, String> {
    use std::io::Read;
    let limit_span = std::time::Duration::try_from_secs_f64(limit)
        .ok()
        .filter(|d| !d.is_zero())
        .ok_or_else(|| format!("a peer round's time limit must be a positive number of seconds, got {limit}"))?;
    let mut child = Command::new(python)
        .arg(script)
        .args(["--rounds", "1", "--quiet", "--seconds", &seconds.to_string()])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    // The pipes are drained while the peer runs, so a chatty peer never blocks on a full pipe.
    let drain = |pipe: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut bytes = Vec::new();
            if let Some(mut pipe) = pipe {
                let _ = pipe.read_to_end(&mut bytes);
            }
            bytes
        })
    };
    let stdout = drain(child.stdout.take().map(|p| Box::new(p) as Box<dyn Read + Send>));
    let stderr = drain(child.stderr.take().map(|p| Box::new(p) as Box<dyn Read + Send>));
    let now = std::time::Instant::now();
    let deadline = now
        .checked_add(limit_span)
        .unwrap_or(now + std::time::Duration::from_secs(MAX_ROUND_SECONDS as u64));
    let status = loop {
        match child
            .try_wait()
            .map_err(|e| format!("waiting for {}: {e}", python.display()))?
        {
            Some(status) => break status,
            None if std::time::Instant::now() >= deadline => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!(
                    "{} {} did not finish a {seconds} s round within {limit} s: killed",
                    python.display(),
                    script.display()
                ));
            }
            None => std::thread::sleep(std::time::Duration::from_millis(20)),
        }
    };
    let out = std::process::Output {
        status,
        stdout: stdout.join().unwrap_or_default(),
        stderr: stderr.join().unwrap_or_default(),
    };
    if !out.status.success() {
        return Err(format!(
            "{} {} failed: {}",
            python.display(),
            script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let numbers: Vec<f64> = text.split_whitespace().filter_map(|w| w.parse().ok()).collect();
    match numbers[..] {
        [steps_per_s, vehicle_s_per_s] => Ok(SpeedRound {
            steps_per_s,
            vehicle_s_per_s,
        }),
        _ => Err(format!("unexpected peer output: {text:?}")),
    }
}

/// Most rounds of a comparison.
pub const MAX_ROUNDS: usize = 1000;
/// Longest round, s.
pub const MAX_ROUND_SECONDS: f64 = 600.0;

/// Medians of a side-by-side comparison.
#[derive(Clone, Debug, PartialEq)]
pub struct Comparison {
    /// Our rounds.
    pub ours: Vec<SpeedRound>,
    /// The peer's rounds, one after each of ours (empty without a peer).
    pub theirs: Vec<SpeedRound>,
}

impl Comparison {
    /// Median of our vehicle-seconds per second.
    pub fn our_median(&self) -> f64 {
        crate::stats::median(&self.ours.iter().map(|r| r.vehicle_s_per_s).collect::<Vec<_>>())
    }

    /// Median of the peer's vehicle-seconds per second, if it ran.
    pub fn their_median(&self) -> Option<f64> {
        (!self.theirs.is_empty())
            .then(|| crate::stats::median(&self.theirs.iter().map(|r| r.vehicle_s_per_s).collect::<Vec<_>>()))
    }

    /// The median of the per-round ratios (each of ours over the peer's round after it), if
    /// the peer ran: rounds side by side see the same phase of a noisy machine.
    pub fn ratio(&self) -> Option<f64> {
        (!self.theirs.is_empty()).then(|| {
            let ratios: Vec<f64> = self
                .ours
                .iter()
                .zip(&self.theirs)
                .map(|(a, b)| a.vehicle_s_per_s / b.vehicle_s_per_s)
                .collect();
            crate::stats::median(&ratios)
        })
    }
}

/// Alternates `rounds` rounds of our env on [`confmerge_env::bench_scenario`] (inflow on,
/// merging episodes) with rounds of the peer (when `peer` names a Python and the script),
/// `seconds` each, printing each round as it ends.
pub fn compare_with_peer(rounds: usize, seconds: f64, peer: Option<(&Path, &Path)>) -> Result<Comparison, String> {
    if rounds == 0 || rounds > MAX_ROUNDS {
        return Err(format!("rounds must be in 1..={MAX_ROUNDS}, got {rounds}"));
    }
    if !(seconds > 0.0 && seconds <= MAX_ROUND_SECONDS) {
        return Err(format!(
            "seconds per round must lie in (0, {MAX_ROUND_SECONDS}], got {seconds}"
        ));
    }
    let mut env = MergeEnv::new(confmerge_env::bench_scenario()).map_err(|e| e.to_string())?;
    let mut seed = 0;
    let mut cmp = Comparison {
        ours: Vec::new(),
        theirs: Vec::new(),
    };
    for round in 1..=rounds {
        let r = env_round(&mut env, &mut seed, seconds);
        print!(
            "round {round}: confmerge {:.0} steps/s, {:.0} vehicle-s/s ({:.2} vehicles per step)",
            r.steps_per_s,
            r.vehicle_s_per_s,
            r.vehicle_s_per_s / r.steps_per_s / env.config().dt
        );
        cmp.ours.push(r);
        if let Some((python, script)) = peer {
            let p = peer_round(python, script, seconds)?;
            print!(
                "; highway-env {:.1} steps/s, {:.1} vehicle-s/s",
                p.steps_per_s, p.vehicle_s_per_s
            );
            cmp.theirs.push(p);
        }
        println!();
    }
    Ok(cmp)
}

/// The Python to run the highway-env peer with: `CONFMERGE_PEER_PYTHON`, else the one
/// `scripts/peer-venv` makes (`.peer-venv/bin/python` under `root`) if it exists.
pub fn peer_python(root: &Path) -> Option<std::path::PathBuf> {
    if let Some(p) = std::env::var_os("CONFMERGE_PEER_PYTHON") {
        return Some(p.into());
    }
    let venv = root.join(".peer-venv/bin/python");
    venv.exists().then_some(venv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_round_of_our_env_counts_every_vehicle_and_merges() {
        let mut env = MergeEnv::new(confmerge_env::bench_scenario()).unwrap();
        let mut seed = 0;
        let r = env_round(&mut env, &mut seed, 0.05);
        assert!(r.steps_per_s > 0.0);
        // 1 CAV + 5 HDVs at reset, more as the inflow brings them.
        let per_step = r.vehicle_s_per_s / r.steps_per_s / 0.1;
        assert!(per_step > 6.0 && per_step < 20.0, "{per_step} vehicles per step");
        assert!(seed > 0, "episodes ended and reset");
        // The benchmark's episodes merge.
        env.reset(1);
        while !env.is_done() {
            env.step(&BENCH_ACTION).unwrap();
        }
        assert!(env.world().merge_record().is_some());
    }

    #[test]
    fn comparison_settings_out_of_range_are_clear_errors() {
        for (rounds, seconds) in [(0, 1.0), (1001, 1.0), (1, 0.0), (1, -1.0), (1, f64::NAN), (1, 1e300)] {
            let e = compare_with_peer(rounds, seconds, None).unwrap_err();
            assert!(e.contains("must"), "{rounds} {seconds}: {e}");
        }
    }

    #[test]
    fn a_peer_that_never_answers_is_killed_at_its_limit() {
        let dir = std::env::temp_dir().join(format!("confmerge-peer-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let script = dir.join("silent.sh");
        std::fs::write(&script, "exec sleep 600\n").unwrap();
        let e = peer_round_within(Path::new("/bin/sh"), &script, 0.1, 0.3).unwrap_err();
        assert!(e.contains("did not finish") && e.contains("killed"), "{e}");
        for bad in [f64::NAN, -1.0, 0.0] {
            let e = peer_round_within(Path::new("/bin/sh"), &script, 0.1, bad).unwrap_err();
            assert!(e.contains("time limit"), "{e}");
        }
        // A peer that answers in time is read as before.
        std::fs::write(&script, "echo 100 250\n").unwrap();
        let round = peer_round_within(Path::new("/bin/sh"), &script, 0.1, 30.0).unwrap();
        assert_eq!((round.steps_per_s, round.vehicle_s_per_s), (100.0, 250.0));
    }

    #[test]
    fn a_missing_peer_is_a_clear_error() {
        let e = peer_round(Path::new("/nonexistent/python"), Path::new("x.py"), 0.1).unwrap_err();
        assert!(e.contains("cannot run"), "{e}");
    }
}
