//! Embeds the model-family files (`python/gse_torch/families/*.json`, shared with
//! gse_torch) and the published configs they name (`fixtures/configs/*/config.json`)
//! into the binary: `$OUT_DIR/embedded.rs` lists both, sorted by name, so a new family
//! is one data file and one fixtures folder and no Rust source names it
//! (`src/model/family.rs`, formats/family.md).

use std::fmt::Write;
use std::path::{Path, PathBuf};

/// `(name, path)` of the entries of `dir` that `pick` keeps, sorted by name.
fn entries(
    dir: &Path,
    pick: impl Fn(&Path) -> Option<(String, PathBuf)>,
) -> Vec<(String, PathBuf)> {
    println!("cargo:rerun-if-changed={}", dir.display());
    let mut items: Vec<(String, PathBuf)> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", dir.display()))
        .filter_map(|e| pick(&e.ok()?.path()))
        .collect();
    items.sort();
    items
}

fn table(out: &mut String, doc: &str, name: &str, items: &[(String, PathBuf)]) {
    writeln!(out, "/// {doc}\npub const {name}: &[(&str, &str)] = &[").unwrap();
    for (key, path) in items {
        println!("cargo:rerun-if-changed={}", path.display());
        writeln!(
            out,
            "    ({key:?}, include_str!({:?})),",
            path.display().to_string()
        )
        .unwrap();
    }
    out.push_str("];\n");
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let families = entries(&root.join("python/gse_torch/families"), |p| {
        let name = p.file_name()?.to_string_lossy().into_owned();
        (p.extension()? == "json").then(|| (name, p.to_path_buf()))
    });
    let fixtures = entries(&root.join("fixtures/configs"), |p| {
        let cfg = p.join("config.json");
        cfg.is_file().then(|| {
            (
                p.file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned(),
                cfg,
            )
        })
    });
    let mut out = String::new();
    table(
        &mut out,
        "`(file name, text)` of every family file.",
        "FAMILIES",
        &families,
    );
    table(
        &mut out,
        "`(fixture folder, config.json text)` of every published config.",
        "FIXTURES",
        &fixtures,
    );
    let dest = Path::new(&std::env::var("OUT_DIR").unwrap()).join("embedded.rs");
    std::fs::write(&dest, out).unwrap_or_else(|e| panic!("cannot write {}: {e}", dest.display()));
}
