//! The env's speed against highway-env's `merge-v0` in the same run, in the bench profile
//! (`confmerge env-speed` is the same comparison in the release profile users run): rounds of
//! our env on the benchmark scenario (inflow on, every episode merging) alternate with rounds
//! of `bench/peers/highway_env_merge.py`, and the median of the per-round ratios is printed.
//! The peer runs with `CONFMERGE_PEER_PYTHON` or the Python `scripts/peer-venv` installs;
//! without either only our env is timed.

// A harness-less bench: `main` is the benchmark.
#![allow(missing_docs)]

use std::path::Path;

use confmerge_bench::speed::{compare_with_peer, peer_python};

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let script = root.join("bench/peers/highway_env_merge.py");
    let python = peer_python(&root);
    let rounds = 5;
    let cmp = match compare_with_peer(rounds, 3.0, python.as_deref().map(|p| (p, script.as_path()))) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("the highway-env peer failed ({e}); timing our env alone");
            compare_with_peer(rounds, 3.0, None).expect("our env runs")
        }
    };
    println!(
        "env vs highway-env: confmerge median {:.0} vehicle-s/s (bench profile, inflow, merging episodes)",
        cmp.our_median()
    );
    match (cmp.their_median(), cmp.ratio()) {
        (Some(theirs), Some(ratio)) => {
            println!("env vs highway-env: highway-env merge-v0 median {theirs:.1} vehicle-s/s; median ratio {ratio:.0}x")
        }
        _ => println!(
            "env vs highway-env: no peer (set CONFMERGE_PEER_PYTHON to a Python with highway-env, or run scripts/peer-venv)"
        ),
    }
}
