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

/// One round of the Python peer `script` (bench/peers/highway_env_merge.py) for `seconds`,
/// run by `python`; it prints `<steps/s> <vehicle-s/s>` with `--quiet`.
pub fn peer_round(python: &Path, script: &Path, seconds: f64) -> Result<SpeedRound, String> {
    let out = Command::new(python)
        .arg(script)
        .args(["--rounds", "1", "--quiet", "--seconds", &seconds.to_string()])
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_round_of_our_env_counts_six_vehicles_per_step() {
        let mut env = MergeEnv::new(confmerge_env::bench_scenario()).unwrap();
        let mut seed = 0;
        let r = env_round(&mut env, &mut seed, 0.05);
        assert!(r.steps_per_s > 0.0);
        let per_step = r.vehicle_s_per_s / r.steps_per_s;
        assert!((per_step - 0.6).abs() < 1e-9, "{per_step} vehicle-seconds per step");
        assert!(seed > 0, "episodes ended and reset");
    }

    #[test]
    fn a_missing_peer_is_a_clear_error() {
        let e = peer_round(Path::new("/nonexistent/python"), Path::new("x.py"), 0.1).unwrap_err();
        assert!(e.contains("cannot run"), "{e}");
    }
}
