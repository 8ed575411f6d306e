//! Extracts the doc comment of every `ScenarioConfig` field from `src/config.rs` into
//! `$OUT_DIR/config_docs.rs`, so that `confmerge config --defaults` comments each key with the
//! very text of its documentation (one source for rustdoc and the printed config).

use std::fmt::Write as _;

fn main() {
    println!("cargo:rerun-if-changed=src/config.rs");
    let source = std::fs::read_to_string("src/config.rs").expect("src/config.rs");
    let start = source
        .find("pub struct ScenarioConfig {")
        .expect("ScenarioConfig in src/config.rs");
    let body = &source[start..];
    let body = &body[..body.find("\n}").expect("end of ScenarioConfig")];
    let mut out = String::from("/// Each field of `ScenarioConfig` with its doc comment, in declaration order.\n");
    out.push_str("pub const CONFIG_DOCS: &[(&str, &str)] = &[\n");
    let mut doc: Vec<String> = Vec::new();
    for line in body.lines().skip(1) {
        let line = line.trim();
        if let Some(text) = line.strip_prefix("///") {
            doc.push(text.trim().to_string());
        } else if let Some(field) = line.strip_prefix("pub ") {
            let name = field.split(':').next().expect("a field").trim();
            writeln!(out, "    ({name:?}, {:?}),", doc.join(" ")).expect("write");
            doc.clear();
        } else if line.is_empty() {
            doc.clear();
        }
    }
    out.push_str("];\n");
    let path = std::path::Path::new(&std::env::var("OUT_DIR").expect("OUT_DIR")).join("config_docs.rs");
    std::fs::write(path, out).expect("write config_docs.rs");
}
