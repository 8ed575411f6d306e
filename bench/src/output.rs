//! Tables as CSV and as typed columns, and files written atomically.

use serde::Serialize;

use crate::error::HarnessError;

/// Where a run writes what differs from run to run (`RUN.md`, `timing_*.csv`,
/// `train_report.json` with its epoch times): `OUT/run/`, kept out of version control, so that
/// rerunning command 1 changes nothing committed unless the results change.
pub fn run_dir(out: &std::path::Path) -> std::path::PathBuf {
    out.join("run")
}

/// Checks that `name` (a `--label`, say) is a plain file-name part: letters, digits, `-`, `_`
/// and `.`, not starting with `.` (so no `..`, no separator, no hidden file), 1 to 64 bytes.
pub fn check_name(what: &str, name: &str) -> Result<(), HarnessError> {
    let plain = !name.is_empty()
        && name.len() <= 64
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if plain {
        Ok(())
    } else {
        Err(HarnessError::NotAName {
            what: what.to_string(),
            name: name.to_string(),
        })
    }
}

/// `path` made absolute and resolved as far as it exists: the file itself if it exists, else
/// its resolved folder joined with its name (two spellings of one file compare equal).
fn resolved(path: &std::path::Path) -> std::path::PathBuf {
    if let Ok(p) = path.canonicalize() {
        return p;
    }
    match (path.parent(), path.file_name()) {
        (Some(parent), Some(name)) => {
            let parent = if parent.as_os_str().is_empty() {
                std::path::Path::new(".")
            } else {
                parent
            };
            parent
                .canonicalize()
                .map_or_else(|_| path.to_path_buf(), |p| p.join(name))
        }
        _ => path.to_path_buf(),
    }
}

/// Refuses a run whose `outputs` would replace one of its `inputs` or each other (the same
/// file however spelt): an output must never replace an input, and two outputs of one run in
/// one file keep only the last.
pub fn check_outputs_spare_inputs(
    inputs: &[&std::path::Path],
    outputs: &[std::path::PathBuf],
) -> Result<(), HarnessError> {
    let inputs: Vec<_> = inputs.iter().map(|p| (resolved(p), p.display().to_string())).collect();
    let mut seen: Vec<(std::path::PathBuf, String)> = Vec::new();
    for output in outputs {
        let at = resolved(output);
        if let Some((_, input)) = inputs.iter().chain(&seen).find(|(p, _)| *p == at) {
            return Err(HarnessError::OverwritesInput {
                output: output.display().to_string(),
                input: input.clone(),
            });
        }
        seen.push((at, output.display().to_string()));
    }
    Ok(())
}

/// One column of a table, typed from its CSV text: what Python receives as a numpy array (or
/// a list of strings).
#[derive(Clone, Debug, PartialEq)]
pub enum Column {
    /// Every value `true` or `false`.
    Bool(Vec<bool>),
    /// Every value an integer.
    Int(Vec<i64>),
    /// Every value an integer >= 0, some beyond `i64` (seeds >= 2^63).
    UInt(Vec<u64>),
    /// Every value a number (`NaN` and `inf` included).
    Float(Vec<f64>),
    /// Anything else.
    Text(Vec<String>),
}

/// Rows read back from CSV text written by [`to_csv`] (`NaN` and `inf` included).
pub fn from_csv<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<Vec<T>, csv::Error> {
    csv::Reader::from_reader(bytes).deserialize().collect()
}

/// The columns of `rows` as their CSV serialisation names and types them (every value `true`
/// or `false`: booleans; integers: integers; numbers, `NaN` and `inf` included: floats; numbers
/// and empty cells (an `Option<f64>`): floats with `NaN` for the empty ones; else text), so every field of a row type reaches Python without a list to keep in step.
pub fn columns<T: Serialize>(rows: &[T]) -> Result<Vec<(String, Column)>, csv::Error> {
    let bytes = to_csv(rows)?;
    let mut reader = csv::Reader::from_reader(bytes.as_slice());
    let header: Vec<String> = reader.headers()?.iter().map(str::to_string).collect();
    let records: Vec<csv::StringRecord> = reader.records().collect::<Result<_, _>>()?;
    let field = |i: usize| records.iter().map(move |r| &r[i]);
    Ok(header
        .into_iter()
        .enumerate()
        .map(|(i, name)| {
            let column = if field(i).all(|v| v == "true" || v == "false") && !records.is_empty() {
                Column::Bool(field(i).map(|v| v == "true").collect())
            } else if let Ok(v) = field(i).map(str::parse::<i64>).collect::<Result<Vec<_>, _>>() {
                Column::Int(v)
            } else if let Ok(v) = field(i).map(str::parse::<u64>).collect::<Result<Vec<_>, _>>() {
                Column::UInt(v)
            } else if let Ok(v) = field(i).map(str::parse::<f64>).collect::<Result<Vec<_>, _>>() {
                Column::Float(v)
            } else if let Some(v) = optional_numbers(field(i)) {
                Column::Float(v)
            } else {
                Column::Text(field(i).map(str::to_string).collect())
            };
            (name, column)
        })
        .collect())
}

/// A column of numbers and empty cells (an `Option<f64>` field) as numbers with `NaN` for the
/// empty ones; `None` unless at least one cell holds a number.
fn optional_numbers<'a>(values: impl Iterator<Item = &'a str>) -> Option<Vec<f64>> {
    let mut any = false;
    let out = values
        .map(|v| match v {
            "" => Some(f64::NAN),
            text => {
                any = true;
                text.parse::<f64>().ok()
            }
        })
        .collect::<Option<Vec<f64>>>()?;
    any.then_some(out)
}

/// Rows as CSV with a header row.
pub fn to_csv<T: Serialize>(rows: &[T]) -> Result<Vec<u8>, csv::Error> {
    let mut w = csv::Writer::from_writer(Vec::new());
    for r in rows {
        w.serialize(r)?;
    }
    w.into_inner().map_err(|e| e.into_error().into())
}

/// Writes CSV rows atomically.
pub fn write_csv<T: Serialize>(path: &std::path::Path, rows: &[T]) -> Result<(), HarnessError> {
    let bytes = to_csv(rows).map_err(|e| HarnessError::Write {
        path: path.display().to_string(),
        source: e.into(),
    })?;
    write_file(path, &bytes)
}

/// Creates an output folder (and its parents).
pub fn create_dir(path: &std::path::Path) -> Result<(), HarnessError> {
    std::fs::create_dir_all(path).map_err(|source| HarnessError::Write {
        path: path.display().to_string(),
        source,
    })
}

/// Writes `bytes` to `path` atomically (a temporary file, then a rename).
pub fn write_file(path: &std::path::Path, bytes: &[u8]) -> Result<(), HarnessError> {
    confmerge_env::write_atomic(path, bytes).map_err(|source| HarnessError::Write {
        path: path.display().to_string(),
        source,
    })
}

/// The file listing a run folder's results and the version that made them (see [`manifest`]).
pub const MANIFEST: &str = "MANIFEST.md";

/// What [`manifest`] leaves out of a run folder, by path relative to it: what differs between
/// runs or is a cache (`run/`, `cells/`), what other commands write there (`highway/` by
/// `scripts/highway-study`, `agents.md` by `examples/agents.py`, `quick/` by `reproduce
/// --quick`), the per-scenario calibration files (large, and not committed), and the
/// manifest itself.
pub fn manifest_skips(relative: &str) -> bool {
    let parts: Vec<&str> = relative.split('/').collect();
    let name = parts.last().copied().unwrap_or("");
    parts
        .iter()
        .any(|p| matches!(*p, "run" | "cells" | "highway" | "quick") || p.starts_with('.'))
        || matches!(relative, "agents.md" | MANIFEST)
        || (parts.first() == Some(&"scenarios") && name.starts_with("calibration."))
        || name.ends_with(".tmp")
}

/// `MANIFEST.md` of the run folder `out`: the version of confmerge that wrote it, then every
/// result file (those [`manifest_skips`] leaves aside excepted) with its size and FNV-1a, in
/// path order, so that a result names the version that made it and a changed or stale file is
/// found by comparing (`readme.rs` tests the committed one).
pub fn manifest(out: &std::path::Path) -> Result<String, HarnessError> {
    fn walk(dir: &std::path::Path, root: &std::path::Path, files: &mut Vec<String>) -> std::io::Result<()> {
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            let relative = path
                .strip_prefix(root)
                .expect("under the root")
                .to_string_lossy()
                .replace('\\', "/");
            if manifest_skips(&relative) {
                continue;
            }
            if path.is_dir() {
                walk(&path, root, files)?;
            } else {
                files.push(relative);
            }
        }
        Ok(())
    }
    let read_err = |source| HarnessError::Write {
        path: out.display().to_string(),
        source,
    };
    let mut files = Vec::new();
    walk(out, out, &mut files).map_err(read_err)?;
    files.sort();
    let mut text = format!(
        "# What made these files\n\nconfmerge {} (`confmerge reproduce`), the same version as the crates and the Python package. \
         Every result file of this folder with its size and FNV-1a 64 (what differs between runs, in `run/`, is left out).\n\n\
         | file | bytes | fnv1a |\n|---|---:|---|\n",
        env!("CARGO_PKG_VERSION")
    );
    for file in &files {
        let bytes = std::fs::read(out.join(file)).map_err(read_err)?;
        text.push_str(&format!(
            "| {file} | {} | {} |\n",
            bytes.len(),
            confmerge_env::fnv1a_hex(bytes.iter().copied())
        ));
    }
    Ok(text)
}
