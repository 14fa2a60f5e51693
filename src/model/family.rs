//! Model families as data: which `model_type`s a family covers, and how its module
//! paths group into module kinds (`text.mlp.down_proj`, `vision.attn.qkv`, …) for
//! budgets and verify's per-kind reports. A new family is one more [`Family`] value
//! (beside its layout, as [`super::qwen3_vl`]), not new code paths.

/// One model family.
#[derive(Debug)]
pub struct Family {
    pub name: &'static str,
    /// `model_type` values of its `config.json`.
    pub model_types: &'static [&'static str],
    /// `(folded module-path prefix, kind prefix)`, most specific first: a module whose
    /// path (layer indices folded to `{i}`) starts with the first is of kind
    /// `kind prefix + rest of the path`.
    pub kinds: &'static [(&'static str, &'static str)],
}

/// Every family gse knows.
pub const FAMILIES: &[&Family] = &[&super::qwen3_vl::FAMILY];

/// Replaces every purely numeric path component by `{i}`.
pub fn fold_indices(path: &str) -> String {
    path.split('.')
        .map(|c| {
            if !c.is_empty() && c.bytes().all(|b| b.is_ascii_digit()) {
                "{i}"
            } else {
                c
            }
        })
        .collect::<Vec<_>>()
        .join(".")
}

/// The kind of a module, for grouping: a known family's prefix is named by its table;
/// any other path keeps its folded pattern with the `{i}` components dropped.
pub fn module_kind(module: &str) -> String {
    let folded = fold_indices(module);
    for family in FAMILIES {
        for (p, k) in family.kinds {
            if let Some(rest) = folded.strip_prefix(p) {
                return format!("{k}{rest}");
            }
        }
    }
    folded
        .split('.')
        .filter(|c| *c != "{i}")
        .collect::<Vec<_>>()
        .join(".")
}
