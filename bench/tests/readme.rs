//! The README quotes the closed-loop tables verbatim from `results/summary.md`, between markers,
//! so that no number there drifts from the committed results.

#[test]
fn readme_closed_loop_tables_are_results_summary_md() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let summary = std::fs::read_to_string(root.join("results/summary.md")).unwrap();
    let begin = "<!-- results/summary.md -->\n";
    let end = "<!-- end results/summary.md -->";
    let start = readme.find(begin).expect("README marks the summary block") + begin.len();
    let stop = readme[start..].find(end).expect("README closes the summary block") + start;
    assert_eq!(
        &readme[start..stop],
        summary,
        "README's closed-loop tables differ from results/summary.md: paste the file between the markers"
    );
}
