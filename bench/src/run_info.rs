//! `RUN.md`: how a run was made (metadata, not compared between runs).

use std::path::Path;

/// `RUN.md`: the command, the git revision and the machine of a run (metadata; not compared
/// between runs).
pub fn run_info(out: &Path) -> String {
    let command: Vec<String> = std::env::args().collect();
    let git = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map_or("unknown".to_string(), |o| {
            String::from_utf8_lossy(&o.stdout).trim().to_string()
        });
    let dirty = std::process::Command::new("git")
        .args(["status", "--porcelain", "--untracked-files=no", "--", "."])
        .arg(format!(":(exclude){}", out.display()))
        .output()
        .ok()
        .is_some_and(|o| !o.stdout.is_empty());
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let threads = rayon::current_num_threads();
    format!(
        "# How these results were made\n\n- command: `{}`\n- git revision: `{git}`{}\n- machine: {cpu}, {cores} cores, {threads} rayon threads, {} {}\n\nEvery file of the run folder but this `run/` is deterministic for this revision; `run/` holds what differs between runs (this file, timing_*.csv, train_report.json with its epoch times) and is not committed.\n",
        command.join(" "),
        if dirty { " (with uncommitted changes)" } else { "" },
        std::env::consts::OS,
        std::env::consts::ARCH
    )
}

/// The process's peak resident memory so far, MB (Linux's `VmHWM`; `None` elsewhere).
pub fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}
