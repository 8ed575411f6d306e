//! The comparison face of `cargo bench`: the policy table (coverage, violation, collision,
//! merge time, success) of every scenario and the shift case, on a fixed small seed set, from
//! quickly trained models (one per scenario).

use confmerge_bench::*;

fn main() {
    // `cargo bench` passes `--bench`; a plain run works too.
    let out = std::env::temp_dir().join(format!("confmerge-compare-{}", std::process::id()));
    let mut cfg = ReproduceConfig::quick(out.clone());
    cfg.seeds = 200;
    cfg.train.progress = false;
    cfg.ngsim = None;
    let output = reproduce_suite(&cfg).expect("comparison run");
    println!("\nPolicy comparison, 200 fixed seeds per cell (seeds 10000000..10000199), quick models:\n");
    println!("{}", output.markdown);
    let _ = std::fs::remove_dir_all(out);
}
