//! Sweeps: the cells of policies x eps, run in parallel over seeds, cached on disk by a key that covers everything an episode depends on.

use rayon::prelude::*;
use std::path::{Path, PathBuf};

use confmerge_baselines::{check_eps, policy_spec};

use crate::episode::{run_episode, EpisodeRow, TimingRow};
use crate::error::HarnessError;
use crate::output::{create_dir, to_csv, write_csv, write_file};
use crate::toolbox::Toolbox;

/// One cell of a sweep.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    /// Registry name of the policy.
    pub policy: String,
    /// Miscoverage (`NaN` for policies without one).
    pub eps: f64,
}

/// The cells for `policies x eps` (policies without a bound once, with `eps = NaN`).
pub fn cells(policies: &[String], eps: &[f64]) -> Vec<Cell> {
    let mut out = Vec::new();
    for p in policies {
        if Toolbox::uses_eps(p) {
            for &e in eps {
                out.push(Cell {
                    policy: p.clone(),
                    eps: e,
                });
            }
        } else {
            out.push(Cell {
                policy: p.clone(),
                eps: f64::NAN,
            });
        }
    }
    out
}

/// Runs `seeds` episodes of one cell in parallel (same seeds for every policy); those of a
/// policy that learns across episodes ([`confmerge_baselines::MergePolicy::learns`]) one after another in the order
/// given, with one policy, so that what it learns does not depend on the thread count.
pub fn run_cell(tools: &Toolbox, cell: &Cell, seeds: &[u64]) -> Result<Vec<(EpisodeRow, TimingRow)>, HarnessError> {
    let eps = (!cell.eps.is_nan()).then_some(cell.eps);
    run_policy_episodes(&tools.config, cell.eps, seeds, &|| {
        tools.policy_with(&cell.policy, eps, &[])
    })
}

/// Runs episode `seeds` of the policies `make` builds, as [`run_cell`] runs a registry's cell
/// (in parallel, one policy per worker; a policy that learns runs every seed in order), with
/// `eps` in the rows: the way in for a policy of one's own (a crate of its own that implements
/// [`MergePolicy`](confmerge_baselines::MergePolicy)). `make` is called once up front, so a
/// policy that cannot be built fails before any episode runs.
pub fn run_policy_episodes(
    cfg: &confmerge_env::ScenarioConfig,
    eps: f64,
    seeds: &[u64],
    make: &(dyn Fn() -> Result<Box<dyn confmerge_baselines::MergePolicy>, HarnessError> + Sync),
) -> Result<Vec<(EpisodeRow, TimingRow)>, HarnessError> {
    let mut first = make()?;
    if first.learns() {
        return seeds
            .iter()
            .map(|&seed| run_episode(cfg, first.as_mut(), eps, seed, &mut []))
            .collect();
    }
    seeds
        .par_iter()
        .map_init(make, |policy, &seed| match policy {
            Ok(policy) => run_episode(cfg, policy.as_mut(), eps, seed, &mut []),
            // Built once above; a factory that fails only on a later call is reported too.
            Err(e) => Err(HarnessError::Study(format!("cannot build the policy again: {e}"))),
        })
        .collect()
}

/// Most worker threads the harness starts (`RAYON_NUM_THREADS`).
pub const MAX_THREADS: usize = 1024;

/// Checks `RAYON_NUM_THREADS` before rayon's pool starts: 20,000 threads used to exhaust the
/// stacks and hang. An unparsable value is left to rayon (which ignores it).
pub fn check_threads() -> Result<(), HarnessError> {
    if let Some(threads) = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
    {
        if threads > MAX_THREADS {
            return Err(HarnessError::TooManyThreads {
                threads,
                limit: MAX_THREADS,
            });
        }
    }
    Ok(())
}

/// Most seeds per sweep cell (a count from an input never allocates terabytes).
pub const MAX_SEEDS: usize = 10_000_000;

/// The episode seeds `first..first + count`, refused when `count` exceeds [`MAX_SEEDS`] or the
/// range would pass `u64::MAX` (it would wrap around and come back empty).
pub fn seed_range(first: u64, count: u64) -> Result<std::ops::Range<u64>, HarnessError> {
    if count > MAX_SEEDS as u64 {
        return Err(HarnessError::TooManySeeds {
            seeds: usize::try_from(count).unwrap_or(usize::MAX),
            limit: MAX_SEEDS,
        });
    }
    let end = first.checked_add(count).ok_or_else(|| {
        HarnessError::Study(format!(
            "seeds {first} onwards: {count} episodes pass the largest seed {}",
            u64::MAX
        ))
    })?;
    Ok(first..end)
}

/// Checks a sweep's inputs before anything runs: known policy names, valid eps, no duplicate
/// (a repeated cell would count its episodes twice), and at most [`MAX_SEEDS`] seeds.
pub fn check_sweep(policies: &[String], eps: &[f64], seeds: usize) -> Result<(), HarnessError> {
    for (i, p) in policies.iter().enumerate() {
        policy_spec(p)?;
        if policies[..i].contains(p) {
            return Err(HarnessError::Duplicate(format!("policy `{p}`")));
        }
    }
    for (i, &e) in eps.iter().enumerate() {
        check_eps(e)?;
        if eps[..i].contains(&e) {
            return Err(HarnessError::Duplicate(format!("eps {e}")));
        }
    }
    if seeds > MAX_SEEDS {
        return Err(HarnessError::TooManySeeds {
            seeds,
            limit: MAX_SEEDS,
        });
    }
    Ok(())
}

/// Runs every cell of `policies x eps` on `seeds` (no cache), checking every name and eps
/// before running anything: the sweep behind `confmerge.sweep` in Python.
pub fn sweep_episodes(
    tools: &Toolbox,
    policies: &[String],
    eps: &[f64],
    seeds: &[u64],
) -> Result<Vec<EpisodeRow>, HarnessError> {
    check_sweep(policies, eps, seeds.len())?;
    let all = cells(policies, eps);
    for cell in &all {
        tools.policy_with(&cell.policy, (!cell.eps.is_nan()).then_some(cell.eps), &[])?;
    }
    let mut rows = Vec::new();
    for cell in &all {
        rows.extend(run_cell(tools, cell, seeds)?.into_iter().map(|(r, _)| r));
    }
    Ok(rows)
}

/// The file a finished sweep cell is cached in: under the toolbox's fingerprint (model,
/// calibration, scenario, code), named by the policy, eps, first seed and seed count, so a
/// cell is reused only for exactly the episodes it holds.
pub fn cell_path(out: &Path, fingerprint: &str, cell: &Cell, seeds: &[u64]) -> PathBuf {
    // An eps with many digits (5e-324 prints 325 of them) takes its exponent form, so the
    // name stays within file-name limits.
    let eps = match format!("{}", cell.eps) {
        _ if cell.eps.is_nan() => String::new(), // a policy without eps: no `epsNaN` in the name
        short if short.len() <= 24 => format!("_eps{short}"),
        _ => format!("_eps{:e}", cell.eps),
    };
    out.join("cells").join(fingerprint).join(format!(
        "{}{}_s{}_n{}.csv",
        cell.policy,
        eps,
        seeds.first().copied().unwrap_or(0),
        seeds.len()
    ))
}

/// Runs the closed-loop sweep, resuming from finished cells cached by [`cell_path`].
pub fn sweep(
    tools: &Toolbox,
    policies: &[String],
    eps: &[f64],
    seeds: usize,
    out: &Path,
) -> Result<(Vec<EpisodeRow>, Vec<TimingRow>), HarnessError> {
    sweep_reporting(tools, policies, eps, SWEEP_SEED_BASE, seeds, out, &mut |_, _| {})
}

/// [`sweep`], calling `progress(cell, episodes)` as each cell starts (0) and finishes (its
/// episode count), for a progress bar. The cells of a policy that learns run on a thread of
/// their own beside the others (so even `RAYON_NUM_THREADS=1` runs two threads then, with the
/// same rows); they are reported when the other cells are done.
pub fn sweep_reporting(
    tools: &Toolbox,
    policies: &[String],
    eps: &[f64],
    first_seed: u64,
    seeds: usize,
    out: &Path,
    progress: &mut dyn FnMut(&Cell, usize),
) -> Result<(Vec<EpisodeRow>, Vec<TimingRow>), HarnessError> {
    check_sweep(policies, eps, seeds)?;
    let seed_list: Vec<u64> = seed_range(first_seed, seeds as u64)?.collect();
    let fingerprint = tools.fingerprint();
    create_dir(&out.join("cells").join(&fingerprint))?;
    let _lock = OutputLock::take(out)?;
    check_settings(out, policies, eps, first_seed, seeds)?;
    let all = cells(policies, eps);
    // The timing of a cached cell is the one measured when it ran (kept beside it).
    let mut done: Vec<Option<CellRun>> = all
        .iter()
        .map(|cell| {
            let path = cell_path(out, &fingerprint, cell, &seed_list);
            read_cell(&path, &fingerprint, cell, &seed_list)
                .and_then(|rows| Some((rows, read_timing(&path, cell, &seed_list)?)))
        })
        .collect();
    // A cell whose policy learns runs its episodes one after another; on a thread of its own,
    // beside the other cells (each parallel over its seeds), no core idles for it.
    let mut serial = Vec::new();
    for (i, cell) in all.iter().enumerate() {
        let eps = (!cell.eps.is_nan()).then_some(cell.eps);
        if done[i].is_none() && tools.policy_with(&cell.policy, eps, &[])?.learns() {
            serial.push(i);
        }
    }
    let run_and_keep = |cell: &Cell| -> Result<CellRun, HarnessError> {
        let path = cell_path(out, &fingerprint, cell, &seed_list);
        let (rows, times): (Vec<_>, Vec<_>) = run_cell(tools, cell, &seed_list)?.into_iter().unzip();
        write_csv(&timing_path(&path), &times)?;
        write_cell(&path, &fingerprint, &rows)?;
        Ok((
            rows,
            times
                .into_iter()
                .map(|t| TimingRow { from_cache: false, ..t })
                .collect(),
        ))
    };
    // Set when another cell fails, so that the learning thread stops after its current cell
    // (its finished cells are kept, as the others' are) instead of running the rest first.
    let failed = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|scope| -> Result<(), HarnessError> {
        let learning = scope.spawn(|| {
            serial
                .iter()
                .take_while(|_| !failed.load(std::sync::atomic::Ordering::Relaxed))
                .map(|&i| Ok((i, run_and_keep(&all[i])?)))
                .collect::<Result<Vec<_>, HarnessError>>()
        });
        for (i, cell) in all.iter().enumerate().filter(|(i, _)| !serial.contains(i)) {
            progress(cell, 0);
            if done[i].is_none() {
                match run_and_keep(cell) {
                    Ok(run) => done[i] = Some(run),
                    Err(e) => {
                        failed.store(true, std::sync::atomic::Ordering::Relaxed);
                        return Err(e);
                    }
                }
            }
            progress(cell, seeds);
        }
        let learned = learning
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))?;
        for (i, run) in learned {
            progress(&all[i], 0);
            done[i] = Some(run);
            progress(&all[i], seeds);
        }
        Ok(())
    })?;
    let (mut episodes, mut timings) = (Vec::new(), Vec::new());
    for (rows, times) in done.into_iter().map(|run| run.expect("every cell was read or run")) {
        episodes.extend(rows);
        timings.extend(times);
    }
    Ok((episodes, timings))
}

/// A cell's episode rows and their timings.
type CellRun = (Vec<EpisodeRow>, Vec<TimingRow>);

/// `<cell>.timing.csv`: the timing rows of a cell, measured when it ran.
fn timing_path(path: &Path) -> std::path::PathBuf {
    path.with_extension("timing.csv")
}

/// The timing rows kept beside a cached cell, if they are whole: one readable row per episode
/// of `cell` on `seeds`, in order. A damaged timing file makes the cell run again (its
/// episodes come out the same; their timing is measured anew) rather than lose its rows from
/// `timing_episodes.csv` without a word.
fn read_timing(path: &Path, cell: &Cell, seeds: &[u64]) -> Option<Vec<TimingRow>> {
    let mut reader = csv::Reader::from_path(timing_path(path)).ok()?;
    let rows: Vec<TimingRow> = reader.deserialize().collect::<Result<_, _>>().ok()?;
    let matches = rows.len() == seeds.len()
        && rows.iter().zip(seeds).all(|(row, &seed)| {
            row.seed == seed && row.policy == cell.policy && row.eps.to_bits() == cell.eps.to_bits()
        });
    matches.then(|| rows.into_iter().map(|t| TimingRow { from_cache: true, ..t }).collect())
}

/// A sweep's settings, kept in `OUT/cells/sweep.json`: a later sweep into the same folder with
/// other settings would overwrite its tables, so it is refused. (New inputs with the same
/// settings, a retrained model say, are the same study made again and go ahead; their cells are
/// keyed apart.)
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct SweepSettings {
    policies: Vec<String>,
    eps: Vec<f64>,
    /// The first seed; absent in records written before it was a setting, whose sweeps all
    /// started at [`SWEEP_SEED_BASE`].
    #[serde(default = "sweep_seed_base")]
    first_seed: u64,
    seeds: usize,
}

fn sweep_seed_base() -> u64 {
    SWEEP_SEED_BASE
}

/// Forgets which sweep `out` holds (its `cells/sweep.json`), so that a sweep of other settings
/// may write there: for a reproduction, which owns its output folder and rewrites every table
/// (after an upgrade its policies may differ from the last run's). The cached cells stay, each
/// reusable only under its own fingerprint.
pub fn forget_settings(out: &Path) -> Result<(), HarnessError> {
    match std::fs::remove_file(out.join("cells").join("sweep.json")) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(HarnessError::Write {
            path: out.join("cells").join("sweep.json").display().to_string(),
            source: e,
        }),
        _ => Ok(()),
    }
}

fn check_settings(
    out: &Path,
    policies: &[String],
    eps: &[f64],
    first_seed: u64,
    seeds: usize,
) -> Result<(), HarnessError> {
    let path = out.join("cells").join("sweep.json");
    let mine = SweepSettings {
        policies: policies.to_vec(),
        eps: eps.to_vec(),
        first_seed,
        seeds,
    };
    if let Ok(text) = std::fs::read_to_string(&path) {
        match serde_json::from_str::<SweepSettings>(&text) {
            Ok(theirs) if theirs == mine => return Ok(()),
            Ok(theirs) => {
                return Err(HarnessError::OtherSweep {
                    out: out.display().to_string(),
                    theirs: format!(
                        "policies {:?}, eps {:?}, {} seeds from {}",
                        theirs.policies, theirs.eps, theirs.seeds, theirs.first_seed
                    ),
                    mine: format!(
                        "policies {:?}, eps {:?}, {} seeds from {}",
                        mine.policies, mine.eps, mine.seeds, mine.first_seed
                    ),
                })
            }
            // An unreadable record is replaced (the cells themselves are checked one by one).
            Err(_) => {}
        }
    }
    write_file(
        &path,
        serde_json::to_string_pretty(&mine).expect("serialises").as_bytes(),
    )
}

/// `OUT/cells/.sweep.lock` while a sweep writes into `OUT`: a second sweep into the same folder is
/// refused while the first runs. The file names the owner's process; a lock whose process is
/// gone (a killed sweep) is taken over, so an interrupted sweep still resumes.
#[derive(Debug)]
struct OutputLock {
    path: std::path::PathBuf,
}

impl OutputLock {
    fn take(out: &Path) -> Result<Self, HarnessError> {
        let path = out.join("cells").join(".sweep.lock");
        let me = std::process::id().to_string();
        let write_err = |source| HarnessError::Write {
            path: path.display().to_string(),
            source,
        };
        // The lock appears with its owner already written: a file with the PID, then a hard
        // link to the lock's name (which fails if the lock exists).
        let mine = out.join("cells").join(format!(".sweep.lock.{me}"));
        if let Err(source) = std::fs::write(&mine, &me) {
            // A full disk may leave the file half written: not left behind.
            let _ = std::fs::remove_file(&mine);
            return Err(write_err(source));
        }
        let result = (|| {
            for _ in 0..2 {
                match std::fs::hard_link(&mine, &path) {
                    Ok(()) => return Ok(Self { path: path.clone() }),
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                        // Unreadable (released between the link and the read, say): try again.
                        let Ok(owner) = std::fs::read_to_string(&path) else {
                            continue;
                        };
                        if owner_alive(owner.trim()) {
                            return Err(HarnessError::Locked {
                                out: out.display().to_string(),
                                owner: owner.trim().to_string(),
                                lock: path.display().to_string(),
                            });
                        }
                        // A lock left by a process that is gone (a killed sweep): taken over.
                        let _ = std::fs::remove_file(&path);
                    }
                    Err(source) => return Err(write_err(source)),
                }
            }
            Err(HarnessError::Locked {
                out: out.display().to_string(),
                owner: "unknown".into(),
                lock: path.display().to_string(),
            })
        })();
        let _ = std::fs::remove_file(&mine);
        if result.is_ok() {
            remove_stale_lock_files(&out.join("cells"));
        }
        result
    }
}

/// Removes the `.sweep.lock.<pid>` files of processes that are gone (a sweep killed between
/// writing its file and linking it), so none stays behind for good.
fn remove_stale_lock_files(cells: &Path) {
    let Ok(entries) = std::fs::read_dir(cells) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(pid) = name.to_str().and_then(|n| n.strip_prefix(".sweep.lock.")) else {
            continue;
        };
        if !owner_alive(pid) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// Whether the process that wrote a lock still runs. Our own process counts as running (a
/// second sweep into the same folder from another thread waits its turn); where processes
/// cannot be looked up (no `/proc`), every owner counts as running and the message says which
/// file to remove. A lock whose content is no process number (empty, damaged, foreign) is
/// stale: a sweep writes its number before the lock appears.
fn owner_alive(owner: &str) -> bool {
    let Ok(pid) = owner.parse::<u32>() else {
        return false;
    };
    if pid == std::process::id() || !Path::new("/proc/self").exists() {
        return true;
    }
    Path::new(&format!("/proc/{pid}")).exists()
}

impl Drop for OutputLock {
    fn drop(&mut self) {
        // Only our own lock.
        if std::fs::read_to_string(&self.path).is_ok_and(|o| o.trim() == std::process::id().to_string()) {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// The checksum file beside a cached cell (`<cell>.csv.fnv`): the fingerprint of the inputs the
/// cell was computed from (model, calibration, scenario, code) and FNV-1a of that fingerprint
/// followed by the cell's bytes, so that a cell is tied to its inputs by its content, not only
/// by the folder it sits in.
fn checksum_path(path: &Path) -> std::path::PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".fnv");
    name.into()
}

fn cell_checksum(fingerprint: &str, bytes: &[u8]) -> String {
    confmerge_env::fnv1a_hex(fingerprint.bytes().chain([b'\n']).chain(bytes.iter().copied()))
}

/// Writes a finished cell and then its checksum file (a cell without one is recomputed).
pub(crate) fn write_cell(path: &Path, fingerprint: &str, rows: &[EpisodeRow]) -> Result<(), HarnessError> {
    let bytes = to_csv(rows).map_err(|e| HarnessError::Write {
        path: path.display().to_string(),
        source: e.into(),
    })?;
    write_file(path, &bytes)?;
    let record = format!("{fingerprint} {}", cell_checksum(fingerprint, &bytes));
    write_file(&checksum_path(path), record.as_bytes())
}

/// A cached cell's rows, if it was computed from the inputs with `fingerprint`, its checksum
/// matches and it holds exactly the episodes of `cell` on `seeds`, in order (a cut, edited,
/// moved or foreign file is recomputed, not trusted).
pub(crate) fn read_cell(path: &Path, fingerprint: &str, cell: &Cell, seeds: &[u64]) -> Option<Vec<EpisodeRow>> {
    let bytes = std::fs::read(path).ok()?;
    let record = std::fs::read_to_string(checksum_path(path)).ok()?;
    let (made_from, sum) = record.trim().split_once(' ')?;
    if made_from != fingerprint || cell_checksum(fingerprint, &bytes) != sum {
        return None;
    }
    let rows: Vec<EpisodeRow> = crate::output::from_csv(&bytes).ok()?;
    let matches = rows.len() == seeds.len()
        && rows.iter().zip(seeds).all(|(row, &seed)| {
            row.seed == seed && row.policy == cell.policy && row.eps.to_bits() == cell.eps.to_bits()
        });
    matches.then_some(rows)
}

/// The sweep's seeds are `SWEEP_SEED_BASE + i`, far from the data-collection episodes' seeds.
pub const SWEEP_SEED_BASE: u64 = 10_000_000;
