//! The layering of `src/` (docs/ARCHITECTURE.md), checked from the source text:
//! every `crate::MODULE` path in a file of layer L names a layer below L or L itself,
//! never one beside or above it, and a verb in `src/commands/` never names another
//! verb. A new top-level module must be given a rank here.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// Top-level modules by rank; a module may use only lower ranks (and itself).
const RANKS: &[(&str, u32)] = &[
    ("error", 0),
    ("util", 1),
    ("io", 2),
    ("model", 3),
    ("svd", 3),
    ("gse", 4),
    ("verify", 5),
    ("export", 5),
    ("lab", 5),
    ("cli", 6),
    ("commands", 7),
];

fn rank(module: &str) -> Option<u32> {
    RANKS.iter().find(|(m, _)| *m == module).map(|(_, r)| *r)
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The `crate::a::b` paths of a source text, as (a, b), `use crate::{a, b}` groups included.
fn crate_paths(text: &str) -> BTreeSet<(String, String)> {
    let mut out = BTreeSet::new();
    let ident = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect()
    };
    for (i, _) in text.match_indices("crate::") {
        let rest = &text[i + 7..];
        if let Some(group) = rest.strip_prefix('{') {
            let body = &group[..group.find('}').unwrap_or(group.len())];
            for item in body.split(',') {
                let item = item.trim();
                let a = ident(item);
                let b = item
                    .strip_prefix(&a)
                    .and_then(|r| r.strip_prefix("::"))
                    .map(ident);
                out.insert((a, b.unwrap_or_default()));
            }
        } else {
            let a = ident(rest);
            let b = rest[a.len()..]
                .strip_prefix("::")
                .map(ident)
                .unwrap_or_default();
            out.insert((a, b));
        }
    }
    out
}

#[test]
fn layers_only_use_layers_below() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut bad = Vec::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let top = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let top = top.trim_end_matches(".rs").to_string();
        if top == "lib" || top == "main" {
            continue;
        }
        let own =
            rank(&top).unwrap_or_else(|| panic!("`src/{}` has no rank in RANKS", rel.display()));
        // Code only: doc links and comments name other layers without depending on them.
        let text: String = std::fs::read_to_string(f)
            .unwrap()
            .lines()
            .filter(|l| !l.trim_start().starts_with("//"))
            .collect::<Vec<_>>()
            .join("\n");
        for (a, b) in crate_paths(&text) {
            if a == "Error" || a == "Result" || a == top {
                // The crate root re-exports `error::{Error, Result}`; a layer may use itself.
                if a == "commands"
                    && top == "commands"
                    && rel.parent() == Some(Path::new("commands"))
                {
                    let verb = rel.file_stem().unwrap().to_string_lossy();
                    let shared = [
                        "Context",
                        "Outcome",
                        "print_json",
                        "human_bytes",
                        "thousands",
                        "staged",
                        "export_with",
                    ];
                    if verb != "mod" && !shared.contains(&b.as_str()) && b != verb {
                        bad.push(format!(
                            "src/{}: verb `{verb}` uses verb `{b}`",
                            rel.display()
                        ));
                    }
                }
                continue;
            }
            match rank(&a) {
                Some(r) if r < own => {}
                _ => bad.push(format!(
                    "src/{}: layer `{top}` uses `crate::{a}`",
                    rel.display()
                )),
            }
        }
    }
    assert!(
        bad.is_empty(),
        "upward or sideways edges:\n{}",
        bad.join("\n")
    );
}

#[test]
fn the_checker_sees_groups_and_inline_paths() {
    let p = crate_paths("use crate::{io::dtype, model};\nlet x = crate::gse::layer::f();");
    let want: BTreeSet<(String, String)> = [("io", "dtype"), ("model", ""), ("gse", "layer")]
        .iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect();
    assert_eq!(p, want);
}
