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
    /// Expert weights stored fused, one 3-D tensor `[experts, ·, ·]` per block, in the
    /// order the model's module defines them (PEFT nests its wrappers in that order).
    pub fused_experts: &'static [FusedExperts],
}

/// One fused expert parameter of a family (see [`crate::model::plan::Slot::Expert`]).
#[derive(Debug)]
pub struct FusedExperts {
    /// The end of the tensor's name, `mlp.experts.gate_up_proj`.
    pub suffix: &'static str,
    /// What replaces `suffix` to name the block's router `[experts, hidden]`, whose
    /// second dimension is the hidden size: `mlp.gate.weight`.
    pub router: &'static str,
    /// Which side of each expert's `[out, in]` matrix is the hidden size.
    pub hidden: Side,
}

/// A side of an `[out, in]` matrix.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    Out,
    In,
}

/// The position of a fused expert tensor's parameter in its family's list (the order
/// transformers' module defines them); 0 for any other name.
pub fn definition_rank(tensor: &str) -> usize {
    FAMILIES
        .iter()
        .flat_map(|f| f.fused_experts.iter())
        .position(|x| fused_experts(tensor).is_some_and(|f| std::ptr::eq(f, x)))
        .unwrap_or(0)
}

/// The fused expert parameter a tensor name ends with, in any known family.
pub fn fused_experts(tensor: &str) -> Option<&'static FusedExperts> {
    FAMILIES
        .iter()
        .flat_map(|f| f.fused_experts.iter())
        .find(|x| {
            tensor
                .strip_suffix(x.suffix)
                .is_some_and(|p| p.is_empty() || p.ends_with('.'))
        })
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
/// any other path keeps its folded pattern with the `{i}` components dropped. An
/// expert of a fused tensor (`….mlp.experts.down_proj.7`) is of its tensor's kind.
pub fn module_kind(module: &str) -> String {
    let folded = fold_indices(module);
    let folded = folded.strip_suffix(".{i}").unwrap_or(&folded);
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
