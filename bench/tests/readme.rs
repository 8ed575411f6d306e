//! The README and the documentation pages (`docs/*.md`) quote their result tables verbatim from
//! files in `results/`, each between `<!-- results/NAME -->` and `<!-- end results/NAME -->`,
//! so that no number there drifts from the committed results.

/// The README and every page of `docs/`, with their paths.
fn pages(root: &std::path::Path) -> Vec<(String, String)> {
    let mut pages = vec![(
        "README.md".to_string(),
        std::fs::read_to_string(root.join("README.md")).unwrap(),
    )];
    let mut dirs = vec![root.join("docs")];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                dirs.push(path);
            } else if path.extension().is_some_and(|e| e == "md") {
                let name = path.strip_prefix(root).unwrap().display().to_string();
                pages.push((name, std::fs::read_to_string(&path).unwrap()));
            }
        }
    }
    pages.sort();
    pages
}

#[test]
fn quoted_tables_are_the_committed_results() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let mut checked = Vec::new();
    for (page, text) in pages(root) {
        let mut rest = text.as_str();
        while let Some(at) = rest.find("<!-- results/") {
            let open_end = rest[at..].find(" -->\n").expect("marker closes") + at;
            let name = &rest[at + "<!-- ".len()..open_end];
            let body_start = open_end + " -->\n".len();
            let close = format!("<!-- end {name} -->");
            let body_end = rest[body_start..]
                .find(&close)
                .unwrap_or_else(|| panic!("{page} does not close the block of {name}"))
                + body_start;
            let file = std::fs::read_to_string(root.join(name)).unwrap_or_else(|e| panic!("{page}: {name}: {e}"));
            assert_eq!(
                &rest[body_start..body_end],
                file,
                "{page}'s block differs from {name}: paste the file between the markers"
            );
            checked.push((page.clone(), name.to_string()));
            rest = &rest[body_end + close.len()..];
        }
    }
    for (page, expected) in [
        ("README.md", "results/headline.md"),
        ("docs/results.md", "results/summary.md"),
        ("docs/results.md", "results/open_loop.md"),
        ("docs/scenarios.md", "results/scenarios.md"),
        ("docs/shield.md", "results/shield.md"),
        ("docs/highway-env.md", "results/highway/highway.md"),
    ] {
        assert!(
            checked.iter().any(|(p, c)| p == page && c == expected),
            "{page} quotes no {expected}"
        );
    }
}

/// The Python wheel embeds `results/calibration.bin` as its reference: it must read, be made
/// for the committed model with the platoon maxima the joint bound needs, stay a few MB, and
/// the embedded toolbox must be the one loaded from files.
#[test]
fn the_embedded_reference_is_the_committed_calibration() {
    use confmerge_baselines::CalibrationTable;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let results = root.join("results");
    let bin = std::fs::read(results.join("calibration.bin")).unwrap();
    let table = CalibrationTable::from_compact(&bin).unwrap();
    assert!(table.episodes() > 0, "no platoon maxima: rerun command 1");
    assert!(bin.len() < 8 << 20, "calibration.bin is {} bytes", bin.len());
    let model = std::fs::read_to_string(results.join("model.json")).unwrap();
    let cfg = confmerge_env::ScenarioConfig::default();
    let embedded = confmerge_bench::Toolbox::from_embedded(cfg.clone(), &model, &bin, false).unwrap();
    let loaded = confmerge_bench::Toolbox::load(cfg, &results).unwrap();
    assert_eq!(
        embedded.fingerprint(),
        loaded.fingerprint(),
        "the same inputs, the same sweep cells"
    );
}

/// `results/MANIFEST.md` names the version that made the results, which is this version, and
/// lists every result file as it is: a file edited, added or left stale by a code change
/// without rerunning command 1 fails here.
#[test]
fn the_manifest_names_this_version_and_every_result_as_it_is() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let results = root.join("results");
    let committed = std::fs::read_to_string(results.join(confmerge_bench::output::MANIFEST))
        .expect("results/MANIFEST.md: run command 1");
    assert!(
        committed.contains(&format!("confmerge {} ", env!("CARGO_PKG_VERSION"))),
        "the results were made by another version: rerun command 1"
    );
    assert_eq!(
        confmerge_bench::output::manifest(&results).unwrap(),
        committed,
        "results/ differs from its manifest: rerun command 1"
    );
    use confmerge_bench::output::manifest_skips;
    for skipped in [
        "run/RUN.md",
        "cells/x.csv",
        "scenarios/dense/calibration.bin",
        "highway/highway.md",
        "agents.md",
        "MANIFEST.md",
        "a.csv.tmp",
    ] {
        assert!(manifest_skips(skipped), "{skipped}");
    }
    for kept in [
        "summary.md",
        "scenarios/dense/summary.csv",
        "calibration.bin",
        "model.json",
    ] {
        assert!(!manifest_skips(kept), "{kept}");
    }
}
