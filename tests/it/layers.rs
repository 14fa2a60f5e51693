//! The layering of `src/` (docs/ARCHITECTURE.md), checked on the parsed sources
//! (`syn`) with the compiler's name resolution, so that no spelling of a path hides an
//! edge:
//!
//! - every path in a file of layer L (`use` trees with nested groups, renames and
//!   globs, paths in expressions, types, patterns and trait impls, and paths written
//!   inside macro invocations such as `format!`) is resolved as rustc resolves it:
//!   from `crate::`, `super::` or `self::`, or from a name in scope (defined, imported
//!   by name, or brought by a glob import: `use super::*` in a child sees what its
//!   parent defines and imports, a parent's `use child::*` or `pub use child::*` what
//!   the child shows it), following re-exports to the module that defines the item;
//!   a local binding (a `let`, a parameter, a pattern's name) shadows the names in
//!   scope where rustc would. Every module the path resolves to or through must be of
//!   layer L or of a lower rank;
//! - a verb in `src/commands/` never names another verb;
//! - at every level of the module tree, the modules that share a parent form no
//!   circle: an edge between two modules is counted between the children of their
//!   nearest common ancestor that contain them (a module and its own submodules are
//!   one unit, so a parent that re-exports its children is no circle, but a child that
//!   uses a sibling's item through the parent's glob has an edge to that sibling).
//!
//! Not resolved: methods called with `.` (they need types), and `macro_rules!`
//! macros by their textual scope. A new top-level module must be given a rank here.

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
    ("serve", 4),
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

type ModPath = Vec<String>;

/// What one module's namespace holds, as written: the names it defines, the names it
/// imports one by one, and the modules it imports with a glob. Each carries the
/// module its visibility reaches (`[]`: the whole crate; private: the module itself).
#[derive(Default)]
struct Names {
    /// Items defined here (submodules included): name → reach.
    defs: BTreeMap<String, ModPath>,
    /// `use P::name` and `use P::x as name`: (name, P::x as written, reach).
    imports: Vec<(String, Vec<String>, ModPath)>,
    /// `use P::*`: (P as written, reach).
    globs: Vec<(Vec<String>, ModPath)>,
}

/// The module a visibility written in `here` reaches.
fn reach(vis: &syn::Visibility, here: &[String]) -> ModPath {
    match vis {
        syn::Visibility::Public(_) => Vec::new(),
        syn::Visibility::Inherited => here.to_vec(),
        syn::Visibility::Restricted(r) => {
            let segs: Vec<String> = r
                .path
                .segments
                .iter()
                .map(|s| s.ident.to_string())
                .collect();
            match segs.first().map(String::as_str) {
                Some("crate") => segs[1..].to_vec(),
                Some("self") => here.to_vec(),
                Some("super") => {
                    let up = segs.iter().take_while(|s| *s == "super").count();
                    let mut base = here[..here.len().saturating_sub(up)].to_vec();
                    base.extend(segs[up..].iter().cloned());
                    base
                }
                _ => Vec::new(),
            }
        }
    }
}

/// Fills [`Names`] for every module of a file, inline `mod` blocks included. A `use`
/// inside a function body counts as one of its module (a name it brings is in scope
/// somewhere in that module).
struct NameCollector<'a> {
    here: ModPath,
    names: &'a mut BTreeMap<ModPath, Names>,
}

impl NameCollector<'_> {
    fn define(&mut self, ident: &syn::Ident, vis: &syn::Visibility) {
        let scope = reach(vis, &self.here);
        let defs = &mut self.names.entry(self.here.clone()).or_default().defs;
        let e = defs
            .entry(ident.to_string())
            .or_insert_with(|| scope.clone());
        if scope.len() < e.len() {
            *e = scope; // the widest of the namespaces that share the name
        }
    }

    fn use_tree(&mut self, prefix: &mut Vec<String>, tree: &syn::UseTree, scope: &ModPath) {
        let here = self.names.entry(self.here.clone()).or_default();
        match tree {
            syn::UseTree::Path(p) => {
                prefix.push(p.ident.to_string());
                self.use_tree(prefix, &p.tree, scope);
                prefix.pop();
            }
            syn::UseTree::Name(n) if n.ident == "self" => {
                if let Some(last) = prefix.last() {
                    here.imports
                        .push((last.clone(), prefix.clone(), scope.clone()));
                }
            }
            syn::UseTree::Name(n) => {
                let mut path = prefix.clone();
                path.push(n.ident.to_string());
                here.imports
                    .push((n.ident.to_string(), path, scope.clone()));
            }
            syn::UseTree::Rename(r) => {
                let mut path = prefix.clone();
                if r.ident != "self" {
                    path.push(r.ident.to_string());
                }
                here.imports
                    .push((r.rename.to_string(), path, scope.clone()));
            }
            syn::UseTree::Glob(_) => here.globs.push((prefix.clone(), scope.clone())),
            syn::UseTree::Group(g) => {
                for t in &g.items {
                    self.use_tree(prefix, t, scope);
                }
            }
        }
    }
}

impl<'ast> Visit<'ast> for NameCollector<'_> {
    fn visit_item(&mut self, it: &'ast syn::Item) {
        match it {
            syn::Item::Const(i) => self.define(&i.ident, &i.vis),
            syn::Item::Enum(i) => self.define(&i.ident, &i.vis),
            syn::Item::Fn(i) => self.define(&i.sig.ident, &i.vis),
            syn::Item::Mod(i) => self.define(&i.ident, &i.vis),
            syn::Item::Static(i) => self.define(&i.ident, &i.vis),
            syn::Item::Struct(i) => self.define(&i.ident, &i.vis),
            syn::Item::Trait(i) => self.define(&i.ident, &i.vis),
            syn::Item::TraitAlias(i) => self.define(&i.ident, &i.vis),
            syn::Item::Type(i) => self.define(&i.ident, &i.vis),
            syn::Item::Union(i) => self.define(&i.ident, &i.vis),
            syn::Item::Use(u) if u.leading_colon.is_none() => {
                let scope = reach(&u.vis, &self.here);
                self.use_tree(&mut Vec::new(), &u.tree, &scope);
            }
            _ => {}
        }
        syn::visit::visit_item(self, it);
    }

    fn visit_item_mod(&mut self, m: &'ast syn::ItemMod) {
        self.here.push(m.ident.to_string());
        self.names.entry(self.here.clone()).or_default();
        syn::visit::visit_item_mod(self, m);
        self.here.pop();
    }
}

/// One meaning of a path: the absolute path of what it names (its module's path, then
/// the item and whatever follows it), and the modules its resolution went through
/// (a re-exporting module, the source of a glob).
#[derive(Clone, Debug)]
struct Meaning {
    path: ModPath,
    via: Vec<ModPath>,
}

/// Name resolution over the whole crate.
struct Resolver {
    modules: BTreeSet<ModPath>,
    names: BTreeMap<ModPath, Names>,
}

impl Resolver {
    /// What `name` means in module `m` for code in module `from`: an item `m` defines
    /// or imports by name (visible to `from`), else what the globs of `m` bring (each
    /// the items of its module visible to `m`). `stack`: lookups in progress (globs
    /// may run in a circle: a parent's `pub use child::*`, the child's `use super::*`).
    fn lookup(
        &self,
        m: &[String],
        name: &str,
        from: &[String],
        stack: &mut BTreeSet<(ModPath, String)>,
    ) -> Vec<Meaning> {
        let Some(ns) = self.names.get(m) else {
            return Vec::new();
        };
        let key = (m.to_vec(), name.to_string());
        if !stack.insert(key.clone()) {
            return Vec::new();
        }
        let seen = |scope: &ModPath| from.starts_with(scope);
        let mut out = Vec::new();
        if ns.defs.get(name).is_some_and(seen) {
            let mut path = m.to_vec();
            path.push(name.to_string());
            out.push(Meaning {
                path,
                via: Vec::new(),
            });
        }
        for (n, segs, scope) in &ns.imports {
            if n == name && seen(scope) {
                out.extend(self.resolve(m, segs, stack));
            }
        }
        // A name defined or imported by name shadows what a glob brings.
        if out.is_empty() {
            for (segs, scope) in &ns.globs {
                if !seen(scope) {
                    continue;
                }
                for g in self.resolve(m, segs, stack) {
                    if !self.modules.contains(&g.path) {
                        continue; // `use Enum::*`
                    }
                    for mut r in self.lookup(&g.path, name, m, stack) {
                        r.via.extend(g.via.iter().cloned());
                        r.via.push(g.path.clone());
                        out.push(r);
                    }
                }
            }
        }
        stack.remove(&key);
        out
    }

    /// The meanings of a path written in module `at`; none for a path that does not
    /// start at the crate or at a name in scope (`std::…`, a local, an external crate).
    fn resolve(
        &self,
        at: &[String],
        segs: &[String],
        stack: &mut BTreeSet<(ModPath, String)>,
    ) -> Vec<Meaning> {
        let Some(first) = segs.first() else {
            return Vec::new();
        };
        let start = |path: ModPath| {
            vec![Meaning {
                path,
                via: Vec::new(),
            }]
        };
        let (mut now, rest) = match first.as_str() {
            "crate" => (start(Vec::new()), &segs[1..]),
            "self" => (start(at.to_vec()), &segs[1..]),
            "super" => {
                let up = segs.iter().take_while(|s| *s == "super").count();
                if up > at.len() {
                    return Vec::new();
                }
                (start(at[..at.len() - up].to_vec()), &segs[up..])
            }
            _ => (self.lookup(at, first, at, stack), &segs[1..]),
        };
        for seg in rest {
            let mut next = Vec::new();
            for cur in now {
                let found = if self.modules.contains(&cur.path) {
                    self.lookup(&cur.path, seg, at, stack)
                } else {
                    Vec::new() // an enum's variant, an associated item
                };
                if found.is_empty() {
                    let mut path = cur.path;
                    path.push(seg.clone());
                    next.push(Meaning { path, via: cur.via });
                    continue;
                }
                for f in found {
                    let mut via = cur.via.clone();
                    via.push(cur.path.clone());
                    via.extend(f.via);
                    next.push(Meaning { path: f.path, via });
                }
            }
            now = next;
        }
        now
    }
}

/// The names a pattern binds (an identifier pattern in lower case: `FOO` or `Unit`
/// in a pattern is a constant or a unit struct, a path).
fn bindings(p: &syn::Pat, out: &mut BTreeSet<String>) {
    struct B<'a>(&'a mut BTreeSet<String>);
    impl<'ast> Visit<'ast> for B<'_> {
        fn visit_pat_ident(&mut self, i: &'ast syn::PatIdent) {
            let s = i.ident.to_string();
            if s.starts_with(|c: char| c.is_lowercase() || c == '_') {
                self.0.insert(s);
            }
            syn::visit::visit_pat_ident(self, i);
        }
        fn visit_type(&mut self, _: &'ast syn::Type) {}
        fn visit_expr(&mut self, _: &'ast syn::Expr) {}
    }
    B(out).visit_pat(p);
}

/// Every path a file mentions, with the module it is written in. A path is resolved
/// as the compiler would: its first segment is `crate`, `super`, `self` or a name in
/// scope (defined, imported by name, or brought by a glob import), except a local
/// binding (a `let`, a parameter, a closure's or a pattern's name) in scope there.
struct Collector {
    /// The module being visited (inline `mod x { … }` blocks push onto it).
    here: Vec<String>,
    /// Lexical scopes of local bindings inside the function being visited.
    scopes: Vec<BTreeSet<String>>,
    /// `(from module, path as written)`.
    found: Vec<(ModPath, Vec<String>)>,
}

impl Collector {
    fn local(&self, name: &str) -> bool {
        self.scopes.iter().any(|s| s.contains(name))
    }

    fn add(&mut self, segs: &[String]) {
        if segs.len() == 1 && self.local(&segs[0]) {
            return;
        }
        if segs.first().is_some_and(|s| s != "Self") {
            self.found.push((self.here.clone(), segs.to_vec()));
        }
    }

    fn bind(&mut self, p: &syn::Pat) {
        let mut b = BTreeSet::new();
        bindings(p, &mut b);
        self.scopes.last_mut().expect("a scope").extend(b);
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
                if n.ident == "self" {
                    prefix.pop();
                    self.add(&prefix.clone());
                    prefix.push("self".into());
                } else {
                    self.add(&prefix.clone());
                }
                prefix.pop();
            }
            syn::UseTree::Rename(r) => {
                if r.ident != "self" {
                    prefix.push(r.ident.to_string());
                    self.add(&prefix.clone());
                    prefix.pop();
                } else {
                    self.add(&prefix.clone());
                }
            }
            syn::UseTree::Glob(_) => self.add(&prefix.clone()),
            syn::UseTree::Group(g) => {
                for t in &g.items {
                    self.use_tree(prefix, t);
                }
            }
        }
    }

    /// Paths written in a macro's tokens: `a :: b :: c` and single names, unless one
    /// follows a `.` (a method or field), is followed by a lone `:` (a field) or is a
    /// local binding.
    fn tokens(&mut self, ts: TokenStream) {
        let toks: Vec<TokenTree> = ts.into_iter().collect();
        let punct = |t: Option<&TokenTree>, c: char| matches!(t, Some(TokenTree::Punct(p)) if p.as_char() == c);
        let mut i = 0;
        while i < toks.len() {
            if let TokenTree::Group(g) = &toks[i] {
                self.tokens(g.stream());
                i += 1;
                continue;
            }
            let TokenTree::Ident(id) = &toks[i] else {
                i += 1;
                continue;
            };
            let after_dot = i > 0 && punct(toks.get(i - 1), '.');
            let after_colons = i > 1 && punct(toks.get(i - 1), ':') && punct(toks.get(i - 2), ':');
            let mut segs = vec![id.to_string()];
            let mut j = i + 1;
            // `:: ident` repeated (a `::` is two `:` punctuation tokens).
            while punct(toks.get(j), ':') && punct(toks.get(j + 1), ':') {
                match toks.get(j + 2) {
                    Some(TokenTree::Ident(id)) => {
                        segs.push(id.to_string());
                        j += 3;
                    }
                    _ => break,
                }
            }
            let field = punct(toks.get(j), ':') && !punct(toks.get(j + 1), ':');
            if !after_dot && !after_colons && !field {
                self.add(&segs);
            }
            i = j;
        }
    }

    /// Visits a function in a fresh set of scopes: its generics and parameters bound.
    fn function(&mut self, sig: &syn::Signature, body: &syn::Block) {
        let outer = std::mem::replace(&mut self.scopes, vec![BTreeSet::new()]);
        for g in &sig.generics.params {
            if let syn::GenericParam::Type(t) = g {
                self.scopes[0].insert(t.ident.to_string());
            }
        }
        self.visit_generics(&sig.generics);
        for arg in &sig.inputs {
            if let syn::FnArg::Typed(t) = arg {
                self.bind(&t.pat);
                self.visit_pat(&t.pat);
                self.visit_type(&t.ty);
            }
        }
        self.visit_return_type(&sig.output);
        self.visit_block(body);
        self.scopes = outer;
    }
}

impl<'ast> Visit<'ast> for Collector {
    fn visit_item_use(&mut self, u: &'ast syn::ItemUse) {
        if u.leading_colon.is_none() {
            self.use_tree(&mut Vec::new(), &u.tree);
        }
    }

    fn visit_path(&mut self, p: &'ast syn::Path) {
        if p.leading_colon.is_none() {
            let segs: Vec<String> = p.segments.iter().map(|s| s.ident.to_string()).collect();
            self.add(&segs);
        }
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

    fn visit_item_fn(&mut self, f: &'ast syn::ItemFn) {
        for a in &f.attrs {
            self.visit_attribute(a);
        }
        self.function(&f.sig, &f.block);
    }

    fn visit_impl_item_fn(&mut self, f: &'ast syn::ImplItemFn) {
        for a in &f.attrs {
            self.visit_attribute(a);
        }
        self.function(&f.sig, &f.block);
    }

    fn visit_trait_item_fn(&mut self, f: &'ast syn::TraitItemFn) {
        match &f.default {
            Some(body) => self.function(&f.sig, body),
            None => syn::visit::visit_trait_item_fn(self, f),
        }
    }

    fn visit_block(&mut self, b: &'ast syn::Block) {
        self.scopes.push(BTreeSet::new());
        syn::visit::visit_block(self, b);
        self.scopes.pop();
    }

    /// `let P = E else { … };`: `E` and the `else` do not see `P`'s names.
    fn visit_local(&mut self, l: &'ast syn::Local) {
        if let Some(init) = &l.init {
            self.visit_expr(&init.expr);
            if let Some((_, e)) = &init.diverge {
                self.visit_expr(e);
            }
        }
        self.visit_pat(&l.pat);
        if !self.scopes.is_empty() {
            self.bind(&l.pat);
        }
    }

    fn visit_expr_let(&mut self, l: &'ast syn::ExprLet) {
        self.visit_expr(&l.expr);
        self.visit_pat(&l.pat);
        if !self.scopes.is_empty() {
            self.bind(&l.pat);
        }
    }

    fn visit_expr_if(&mut self, e: &'ast syn::ExprIf) {
        self.scopes.push(BTreeSet::new());
        self.visit_expr(&e.cond);
        self.visit_block(&e.then_branch);
        self.scopes.pop();
        if let Some((_, els)) = &e.else_branch {
            self.visit_expr(els);
        }
    }

    fn visit_expr_while(&mut self, e: &'ast syn::ExprWhile) {
        self.scopes.push(BTreeSet::new());
        self.visit_expr(&e.cond);
        self.visit_block(&e.body);
        self.scopes.pop();
    }

    fn visit_expr_for_loop(&mut self, e: &'ast syn::ExprForLoop) {
        self.visit_expr(&e.expr);
        self.scopes.push(BTreeSet::new());
        self.visit_pat(&e.pat);
        self.bind(&e.pat);
        self.visit_block(&e.body);
        self.scopes.pop();
    }

    fn visit_arm(&mut self, a: &'ast syn::Arm) {
        self.scopes.push(BTreeSet::new());
        self.visit_pat(&a.pat);
        self.bind(&a.pat);
        if let Some((_, g)) = &a.guard {
            self.visit_expr(g);
        }
        self.visit_expr(&a.body);
        self.scopes.pop();
    }

    fn visit_expr_closure(&mut self, c: &'ast syn::ExprClosure) {
        self.scopes.push(BTreeSet::new());
        for p in &c.inputs {
            self.visit_pat(p);
            self.bind(p);
        }
        self.visit_return_type(&c.output);
        self.visit_expr(&c.body);
        self.scopes.pop();
    }
}

/// Every module of the crate (files and inline `mod` blocks) and every edge between
/// two of them: `(from, to)`, `to` the module of what a path names or one its
/// resolution goes through.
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
    let mut names = BTreeMap::new();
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
        names.entry(m.clone()).or_default();
        NameCollector {
            here: m.clone(),
            names: &mut names,
        }
        .visit_file(&file);
        parsed.push((m, file));
    }
    let r = Resolver { modules, names };
    let mut edges = BTreeSet::new();
    for (m, file) in &parsed {
        let mut c = Collector {
            here: m.clone(),
            scopes: Vec::new(),
            found: Vec::new(),
        };
        c.visit_file(file);
        for (from, segs) in c.found {
            for meaning in r.resolve(&from, &segs, &mut BTreeSet::new()) {
                let to = (1..=meaning.path.len())
                    .rev()
                    .map(|k| meaning.path[..k].to_vec())
                    .find(|p| r.modules.contains(p))
                    .unwrap_or_default();
                for to in meaning.via.into_iter().chain([to]) {
                    if to != from {
                        edges.insert((from.clone(), to));
                    }
                }
            }
        }
    }
    Crate {
        modules: r.modules,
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
/// `io::checkpoint`, one between `model::family` and `model::qwen3_vl`; through glob
/// imports, `verify::target` with `verify::invariant` and `verify::certificate`, and
/// `lab::budget` with `lab::variants`).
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
    // Siblings that see each other through the parent's private globs, as verify's
    // checks did: `use super::*` in a child brings what the parent imports.
    let (_, rings) = check(&[
        ("verify/mod.rs", "mod a; mod b; use a::*; use b::*;"),
        ("verify/a.rs", "use super::*; pub(super) fn fa() { fb() }"),
        (
            "verify/b.rs",
            r#"use super::*; pub(super) fn fb() { let _ = format!("{}", fa()); }"#,
        ),
    ]);
    assert_eq!(rings, ["verify::a → verify::b → verify::a"], "{rings:?}");
    // Through the parent's `pub use child::*`, as the lab's files did: a type in a
    // signature one way, an enum's variant in a pattern the other.
    let (_, rings) = check(&[
        ("lab/mod.rs", "mod a; mod b; pub use a::*; pub use b::*;"),
        (
            "lab/a.rs",
            "use super::*; pub enum V { X } pub fn plan(v: V) -> Option<Plan> { None }",
        ),
        (
            "lab/b.rs",
            "use super::*; pub struct Plan; pub fn go(v: V) { match v { V::X => {} } }",
        ),
    ]);
    assert_eq!(rings, ["lab::a → lab::b → lab::a"], "{rings:?}");
    // A local binding (a parameter, a closure's, a `let`, read in a macro) shadows
    // the names in scope: `b` names no item of `a`, though `a` uses `b`.
    let (_, rings) = check(&[
        ("io/mod.rs", "mod a; mod b; use a::*; use b::*;"),
        (
            "io/a.rs",
            "use super::*; pub(super) fn fa() -> u8 { fb(0) }",
        ),
        (
            "io/b.rs",
            r#"use super::*;
               pub(super) fn fb(fa: u8) -> u8 { let x = |fa: u8| fa; x(fa) }
               pub(super) fn fc() { let fa = 1; let _ = format!("{}", fa); }"#,
        ),
    ]);
    assert!(rings.is_empty(), "{rings:?}");
    // A name the module defines shadows the glob's, and an item private to a sibling
    // is not brought by the parent's glob: `a` names no item of `b`, though `b` uses
    // `a`.
    let (_, rings) = check(&[
        ("io/mod.rs", "mod a; mod b; use a::*; use b::*;"),
        (
            "io/a.rs",
            "use super::*; pub(super) fn fa() { helper(); hidden(); } fn helper() {}",
        ),
        (
            "io/b.rs",
            "use super::*; pub(super) fn helper() {} fn hidden() {} pub(super) fn fb() { fa() }",
        ),
    ]);
    assert!(rings.is_empty(), "{rings:?}");
    // A binding is in scope only after its `let`: `let fa = fa();` calls the item.
    let (_, rings) = check(&[
        ("io/mod.rs", "mod a; mod b; use a::*; use b::*;"),
        ("io/a.rs", "use super::*; pub(super) fn fa() -> u8 { fb() }"),
        (
            "io/b.rs",
            "use super::*; pub(super) fn fb() -> u8 { let fa = fa(); fa }",
        ),
    ]);
    assert_eq!(rings, ["io::a → io::b → io::a"], "{rings:?}");
    // A path through the parent's re-export by name reaches the module that defines
    // the item.
    let (_, rings) = check(&[
        ("io/mod.rs", "pub mod a; pub mod b; pub use b::B;"),
        ("io/a.rs", "pub struct A; pub fn f(_: crate::io::B) {}"),
        ("io/b.rs", "pub struct B; pub fn g(_: super::a::A) {}"),
    ]);
    assert_eq!(rings, ["io::a → io::b → io::a"], "{rings:?}");
}
