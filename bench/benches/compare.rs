//! The comparison face of `cargo bench`: the policy table (coverage, violation, collision,
//! merge time, success) on a fixed small seed set, from a quickly trained model.

use confmerge_bench::*;
use confmerge_env::ScenarioConfig;

fn main() {
    // `cargo bench` passes `--bench`; a plain run works too.
    let out = std::env::temp_dir().join(format!("confmerge-compare-{}", std::process::id()));
    let mut cfg = ReproduceConfig::quick(out.clone());
    cfg.seeds = 200;
    cfg.train.progress = false;
    let output = reproduce(&cfg, &ScenarioConfig::default()).expect("comparison run");
    println!("\nPolicy comparison, 200 fixed seeds per cell (seeds 10000000..10000199), quick model:\n");
    println!("{}", output.markdown);
    let _ = std::fs::remove_dir_all(out);
}
