//! Embeds a hash of the simulator's, predictor's, policies' and harness's source (and of
//! `Cargo.lock`) as `CONFMERGE_CODE_HASH`, so that cached sweep cells made by other code are
//! never reused: a change in any policy's code changes the cache key.

use std::path::{Path, PathBuf};

/// The crates whose code an episode's result depends on, relative to the workspace root.
const SOURCES: [&str; 5] = ["env/src", "predict/src", "baselines/src", "bench/src", "Cargo.lock"];

fn collect(path: &Path, out: &mut Vec<PathBuf>) {
    if path.is_dir() {
        if let Ok(entries) = std::fs::read_dir(path) {
            for entry in entries.flatten() {
                collect(&entry.path(), out);
            }
        }
    } else if path.is_file() {
        out.push(path.to_path_buf());
    }
}

fn main() {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("set by cargo"));
    let root = manifest.parent().expect("bench/ lives in the workspace").to_path_buf();
    let mut files = Vec::new();
    for source in SOURCES {
        let path = root.join(source);
        println!("cargo:rerun-if-changed={}", path.display());
        collect(&path, &mut files);
    }
    files.sort();
    // FNV-1a over each file's path (relative to the root) and contents.
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    let mut feed = |bytes: &[u8]| {
        for &b in bytes {
            hash ^= u64::from(b);
            hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for file in &files {
        let rel = file.strip_prefix(&root).unwrap_or(file);
        feed(rel.to_string_lossy().as_bytes());
        feed(&[0]);
        feed(&std::fs::read(file).unwrap_or_default());
        feed(&[0]);
    }
    println!("cargo:rustc-env=CONFMERGE_CODE_HASH={hash:016x}");
}
