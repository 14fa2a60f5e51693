//! The layering of `src/` (docs/ARCHITECTURE.md), checked on the parsed sources
//! (`syn`), so that no spelling of a path hides an edge:
//!
//! - every path in a file of layer L (`use` trees with nested groups, renames and
//!   globs, paths in expressions, types, patterns and trait impls, and paths written
//!   inside macro invocations such as `format!`) that resolves, through `crate::`,
//!   `super::` or `self::`, to a module of another top-level layer names a layer of
//!   a lower rank;
//! - a verb in `src/commands/` never names another verb;
//! - at every level of the module tree, the modules that share a parent form no
//!   circle: an edge between two modules is counted between the children of their
//!   nearest common ancestor that contain them (a module and its own submodules are
//!   one unit, so a parent that re-exports its children is no circle).
//!
//! A new top-level module must be given a rank here.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use proc_macro2::{TokenStream, TokenTree};
use syn::visit::Visit;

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
    ("report", 5),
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

/// The module path of a source file: `src/a/b.rs` and `src/a/b/mod.rs` are `a::b`.
fn module_of(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().unwrap();
    let stem = last.trim_end_matches(".rs");
    if stem != "mod" && stem != "lib" {
        parts.push(stem.to_string());
    }
    parts
}

/// Every path a file mentions that starts at the crate, resolved to an absolute path
/// (leading `crate`, `super` and `self` resolved against the module it is written
/// in), with the module it is written in.
struct Collector {
    /// The module being visited (inline `mod x { … }` blocks push onto it).
    here: Vec<String>,
    /// `(from module, absolute path)`.
    found: Vec<(Vec<String>, Vec<String>)>,
}

impl Collector {
    /// Resolves a path written in the current module; `None` for a path that does not
    /// start at the crate (`std::…`, a local name, an external crate).
    fn resolve(&self, segs: &[String]) -> Option<Vec<String>> {
        let mut base = self.here.clone();
        let mut rest = segs;
        match segs.first().map(String::as_str) {
            Some("crate") => {
                base.clear();
                rest = &segs[1..];
            }
            Some("self") => rest = &segs[1..],
            Some("super") => {
                while rest.first().map(String::as_str) == Some("super") {
                    base.pop()?;
                    rest = &rest[1..];
                }
            }
            _ => return None,
        }
        base.extend(rest.iter().cloned());
        Some(base)
    }

    fn add(&mut self, segs: &[String]) {
        if let Some(p) = self.resolve(segs) {
            self.found.push((self.here.clone(), p));
        }
    }

    /// Every path of a `use` tree, groups and nesting expanded.
    fn use_tree(&mut self, prefix: &mut Vec<String>, tree: &syn::UseTree) {
        match tree {
            syn::UseTree::Path(p) => {
                prefix.push(p.ident.to_string());
                self.use_tree(prefix, &p.tree);
                prefix.pop();
            }
            syn::UseTree::Name(n) => {
                prefix.push(n.ident.to_string());
                self.add(&prefix.clone());
                prefix.pop();
            }
            syn::UseTree::Rename(r) => {
                prefix.push(r.ident.to_string());
                self.add(&prefix.clone());
                prefix.pop();
            }
            syn::UseTree::Glob(_) => self.add(&prefix.clone()),
            syn::UseTree::Group(g) => {
                for t in &g.items {
                    self.use_tree(prefix, t);
                }
            }
        }
    }

    /// Paths written in a macro's tokens: `crate :: a :: b`, `super :: …`, `self :: …`.
    fn tokens(&mut self, ts: TokenStream) {
        let toks: Vec<TokenTree> = ts.into_iter().collect();
        let is_colon =
            |t: Option<&TokenTree>| matches!(t, Some(TokenTree::Punct(p)) if p.as_char() == ':');
        let mut i = 0;
        while i < toks.len() {
            if let TokenTree::Group(g) = &toks[i] {
                self.tokens(g.stream());
                i += 1;
                continue;
            }
            let start = matches!(&toks[i], TokenTree::Ident(id)
                if ["crate", "super", "self"].contains(&id.to_string().as_str()));
            if !start {
                i += 1;
                continue;
            }
            let mut segs = vec![toks[i].to_string()];
            let mut j = i + 1;
            // `:: ident` repeated (a `::` is two `:` punctuation tokens).
            while is_colon(toks.get(j)) && is_colon(toks.get(j + 1)) {
                match toks.get(j + 2) {
                    Some(TokenTree::Ident(id)) => {
                        segs.push(id.to_string());
                        j += 3;
                    }
                    _ => break,
                }
            }
            if segs.len() > 1 {
                self.add(&segs);
            }
            i = j;
        }
    }
}

impl<'ast> Visit<'ast> for Collector {
    fn visit_item_use(&mut self, u: &'ast syn::ItemUse) {
        self.use_tree(&mut Vec::new(), &u.tree);
    }

    fn visit_path(&mut self, p: &'ast syn::Path) {
        let segs: Vec<String> = p.segments.iter().map(|s| s.ident.to_string()).collect();
        self.add(&segs);
        syn::visit::visit_path(self, p);
    }

    fn visit_macro(&mut self, m: &'ast syn::Macro) {
        self.tokens(m.tokens.clone());
        syn::visit::visit_macro(self, m);
    }

    fn visit_item_mod(&mut self, m: &'ast syn::ItemMod) {
        if m.content.is_some() {
            self.here.push(m.ident.to_string());
            syn::visit::visit_item_mod(self, m);
            self.here.pop();
        }
    }
}

/// Every module of the crate (files and inline `mod` blocks) and every edge between
/// two of them: `(from, to)`, `to` the longest module prefix of a resolved path.
struct Crate {
    modules: BTreeSet<Vec<String>>,
    edges: BTreeSet<(Vec<String>, Vec<String>)>,
    /// Where each file module is written, for messages.
    files: BTreeMap<Vec<String>, String>,
}

fn inline_modules(items: &[syn::Item], here: &[String], out: &mut BTreeSet<Vec<String>>) {
    for it in items {
        if let syn::Item::Mod(m) = it {
            if let Some((_, inner)) = &m.content {
                let mut p = here.to_vec();
                p.push(m.ident.to_string());
                inline_modules(inner, &p, out);
                out.insert(p);
            }
        }
    }
}

fn parse_crate(src: &Path) -> Crate {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    files.sort();
    let mut modules = BTreeSet::new();
    let mut parsed = Vec::new();
    let mut shown = BTreeMap::new();
    for f in &files {
        let rel = f.strip_prefix(src).unwrap().to_path_buf();
        if rel == Path::new("main.rs") {
            continue;
        }
        let text = std::fs::read_to_string(f).unwrap();
        let file = syn::parse_file(&text).unwrap_or_else(|e| panic!("src/{}: {e}", rel.display()));
        let m = module_of(&rel);
        inline_modules(&file.items, &m, &mut modules);
        modules.insert(m.clone());
        shown.insert(m.clone(), format!("src/{}", rel.display()));
        parsed.push((m, file));
    }
    let mut edges = BTreeSet::new();
    for (m, file) in &parsed {
        let mut c = Collector {
            here: m.clone(),
            found: Vec::new(),
        };
        c.visit_file(file);
        for (from, path) in c.found {
            let to = (1..=path.len())
                .rev()
                .map(|k| path[..k].to_vec())
                .find(|p| modules.contains(p))
                .unwrap_or_default();
            if to != from {
                edges.insert((from, to));
            }
        }
    }
    Crate {
        modules,
        edges,
        files: shown,
    }
}

fn show(m: &[String]) -> String {
    if m.is_empty() {
        "crate".into()
    } else {
        m.join("::")
    }
}

fn file_of<'a>(c: &'a Crate, m: &[String]) -> &'a str {
    (0..=m.len())
        .rev()
        .find_map(|k| c.files.get(&m[..k]))
        .map(String::as_str)
        .unwrap_or("src")
}

/// Layer and verb violations.
fn layer_violations(c: &Crate) -> Vec<String> {
    let mut bad = Vec::new();
    for (from, to) in &c.edges {
        let (Some(ft), Some(tt)) = (from.first(), to.first()) else {
            // The crate root re-exports `error::{Error, Result}`: a path to the root
            // is one to `error`.
            continue;
        };
        if ft == tt {
            if ft == "commands" && from.len() >= 2 && to.len() >= 2 && from[1] != to[1] {
                bad.push(format!(
                    "{}: verb `{}` uses verb `{}`",
                    file_of(c, from),
                    from[1],
                    to[1]
                ));
            }
            continue;
        }
        let own = rank(ft).unwrap_or_else(|| panic!("`{}` has no rank in RANKS", show(from)));
        match rank(tt) {
            Some(r) if r < own => {}
            _ => bad.push(format!(
                "{}: layer `{ft}` uses `crate::{}`",
                file_of(c, from),
                show(to)
            )),
        }
    }
    bad
}

type Graph = BTreeMap<Vec<String>, BTreeSet<Vec<String>>>;

/// Circles among sibling modules: every edge lifted to the children of the nearest
/// common ancestor, then a depth-first search for a back edge.
fn circles(c: &Crate) -> Vec<String> {
    let mut sib: Graph = BTreeMap::new();
    for (from, to) in &c.edges {
        let common = from.iter().zip(to).take_while(|(a, b)| a == b).count();
        if common == from.len() || common == to.len() {
            continue; // one contains the other
        }
        let (a, b) = (from[..=common].to_vec(), to[..=common].to_vec());
        sib.entry(a).or_default().insert(b);
    }
    fn dfs(
        m: &Vec<String>,
        sib: &Graph,
        state: &mut BTreeMap<Vec<String>, u8>,
        stack: &mut Vec<Vec<String>>,
        out: &mut Vec<String>,
    ) {
        // 1: on the stack, 2: done.
        state.insert(m.clone(), 1);
        stack.push(m.clone());
        for n in sib.get(m).into_iter().flatten() {
            match state.get(n).copied().unwrap_or(0) {
                0 => dfs(n, sib, state, stack, out),
                1 => {
                    let at = stack.iter().position(|x| x == n).unwrap_or(0);
                    let mut ring: Vec<String> = stack[at..].iter().map(|x| show(x)).collect();
                    ring.push(show(n));
                    out.push(ring.join(" → "));
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(m.clone(), 2);
    }
    let mut out = Vec::new();
    let mut state = BTreeMap::new();
    for m in sib.keys() {
        if state.get(m).copied().unwrap_or(0) == 0 {
            dfs(m, &sib, &mut state, &mut Vec::new(), &mut out);
        }
    }
    out
}

#[test]
fn layers_only_use_layers_below_and_siblings_form_no_circle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let c = parse_crate(&src);
    let bad = layer_violations(&c);
    assert!(
        bad.is_empty(),
        "upward or sideways edges:\n{}",
        bad.join("\n")
    );
    let rings = circles(&c);
    assert!(rings.is_empty(), "import circles:\n{}", rings.join("\n"));
    // The checker sees the crate: every layer, and edges between layers.
    for (m, _) in RANKS {
        assert!(c.modules.contains(&vec![m.to_string()]), "no module `{m}`");
    }
    assert!(c.edges.len() > 100, "only {} edges found", c.edges.len());
}

/// Writes a throwaway source tree and checks it.
fn check(files: &[(&str, &str)]) -> (Vec<String>, Vec<String>) {
    let dir = crate::common::tmp();
    for (path, text) in files {
        crate::common::write(&dir.path().join(path), text);
    }
    let c = parse_crate(dir.path());
    (layer_violations(&c), circles(&c))
}

/// What the old text scan missed, and what the old tree held (two circles through
/// `io::checkpoint`, one between `model::family` and `model::qwen3_vl`).
#[test]
fn the_checker_sees_super_nested_groups_macros_impls_and_circles() {
    // `super::` from a verb to another verb, through the commands module.
    let (bad, _) = check(&[
        ("commands/mod.rs", "pub mod a; pub mod b;"),
        ("commands/a.rs", "use super::b::run; pub fn go() { run() }"),
        ("commands/b.rs", "pub fn run() {}"),
    ]);
    assert_eq!(
        bad,
        ["src/commands/a.rs: verb `a` uses verb `b`"],
        "{bad:?}"
    );
    // A nested group whose first `}` closes before the upward edge.
    let (bad, _) = check(&[
        ("io/mod.rs", "pub mod x;"),
        ("io/x.rs", "use crate::{util::{a, b}, gse::Thing};"),
        ("util/mod.rs", ""),
        ("gse/mod.rs", ""),
    ]);
    assert!(
        bad.iter().any(|b| b.contains("uses `crate::gse`")),
        "{bad:?}"
    );
    // An upward path inside a macro, and in a trait impl.
    let (bad, _) = check(&[
        (
            "io/mod.rs",
            r#"pub fn f() { let _ = format!("{}", crate::cli::NAME); }"#,
        ),
        ("svd/mod.rs", "impl crate::commands::Verb for X {}"),
        ("cli/mod.rs", ""),
        ("commands/mod.rs", ""),
    ]);
    assert!(
        bad.iter()
            .any(|b| b.contains("src/io/mod.rs") && b.contains("crate::cli")),
        "{bad:?}"
    );
    assert!(
        bad.iter()
            .any(|b| b.contains("src/svd/mod.rs") && b.contains("crate::commands")),
        "{bad:?}"
    );
    // A circle between siblings, but none between a parent and its children.
    let (bad, rings) = check(&[
        ("io/mod.rs", "pub mod a; pub mod b; pub use a::A;"),
        ("io/a.rs", "use super::b::B; pub struct A;"),
        ("io/b.rs", "use crate::io::a::A; pub struct B;"),
    ]);
    assert!(bad.is_empty(), "{bad:?}");
    assert_eq!(rings, ["io::a → io::b → io::a"], "{rings:?}");
}
