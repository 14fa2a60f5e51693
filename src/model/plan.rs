//! Target selection: which 2-D weights get GSE experts, resolved into a [`Plan`].
//!
//! The default rule is PEFT's `all-linear`: every 2-D floating-point tensor named
//! `*.weight`, except embeddings (`embed` in the module path, which also catches
//! Qwen3-VL's `pos_embed` and `patch_embed`) and the output head (`lm_head`), and
//! except tensors with `min(out, in) < rank`. `--target REGEX` narrows that set (a
//! module path must match one of them), `--exclude REGEX` removes from it; both are
//! searched (unanchored) in the module path, i.e. the tensor name without `.weight`.
//! A weight is `[out, in]` = `[m, n]`, PyTorch `nn.Linear` order.
//!
//! The plan is a plain value: what the user typed has been resolved into target
//! names, shapes, dtypes and module kinds, and tests inspect it directly.

use regex::Regex;

use crate::error::{Error, Result};
use crate::io::dtype::FloatDtype;
use crate::io::TensorMeta;

/// What the user asked for, before resolution.
#[derive(Clone, Debug, Default)]
pub struct TargetRule {
    pub rank: usize,
    pub include: Vec<String>,
    pub exclude: Vec<String>,
    /// Also take MoE routers ([`is_moe_router`]); PEFT's `all-linear` does not.
    pub include_routers: bool,
}

/// One target weight `P.weight` of shape `[out, in]`.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Target {
    /// Tensor name, `P.weight`.
    pub name: String,
    /// Module path `P`.
    pub module: String,
    /// `[out, in]`.
    pub shape: [usize; 2],
    pub dtype: FloatDtype,
    /// Module kind such as `text.mlp.down_proj` or `vision.deepstack.linear_fc2`.
    pub kind: String,
    /// Module path with layer indices folded, `model.language_model.layers.{i}.mlp.down_proj`.
    pub pattern: String,
}

impl Target {
    pub fn out_features(&self) -> usize {
        self.shape[0]
    }
    pub fn in_features(&self) -> usize {
        self.shape[1]
    }
}

/// A linear weight the default rule would take but the rank excludes.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Skipped {
    pub name: String,
    pub shape: [usize; 2],
    pub reason: String,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Plan {
    pub targets: Vec<Target>,
    pub skipped: Vec<Skipped>,
}

fn compile(patterns: &[String]) -> Result<Vec<Regex>> {
    patterns
        .iter()
        .map(|p| {
            Regex::new(p).map_err(|source| Error::Regex {
                pattern: p.clone(),
                source,
            })
        })
        .collect()
}

/// Whether PEFT's `all-linear` rule takes this tensor (before the rank check).
pub fn is_linear_weight(t: &TensorMeta) -> bool {
    let Some(module) = t.name.strip_suffix(".weight") else {
        return false;
    };
    t.shape.len() == 2
        && FloatDtype::from_safetensors(t.dtype).is_some()
        && !module.contains("embed")
        && !module.split('.').any(|c| c == "lm_head")
}

/// Whether this 2-D weight is an MoE router (`….mlp.gate.weight`, the `gate` of a
/// sparse block). In transformers 5.x the Qwen3-VL-MoE router is a
/// `Qwen3VLMoeTextTopKRouter`, not an `nn.Linear`: PEFT's `all-linear` does not select
/// it and a LoRA on it does not load, so the plan leaves routers out unless
/// [`TargetRule::include_routers`] (`--include-routers`).
pub fn is_moe_router(t: &TensorMeta) -> bool {
    t.name
        .strip_suffix(".weight")
        .and_then(|m| m.rsplit('.').next())
        == Some("gate")
}

impl Plan {
    /// Resolves `rule` against `tensors` (in storage order; the plan keeps that order).
    pub fn resolve<'a>(
        tensors: impl IntoIterator<Item = &'a TensorMeta>,
        rule: &TargetRule,
    ) -> Result<Plan> {
        let include = compile(&rule.include)?;
        let exclude = compile(&rule.exclude)?;
        let mut plan = Plan::default();
        for t in tensors {
            if !is_linear_weight(t) || (is_moe_router(t) && !rule.include_routers) {
                continue;
            }
            let module = t.name.strip_suffix(".weight").unwrap_or(&t.name);
            if !include.is_empty() && !include.iter().any(|r| r.is_match(module)) {
                continue;
            }
            if exclude.iter().any(|r| r.is_match(module)) {
                continue;
            }
            let shape = [t.shape[0], t.shape[1]];
            if shape[0].min(shape[1]) < rule.rank {
                let reason = format!(
                    "min(out, in) = {} < rank {}",
                    shape[0].min(shape[1]),
                    rule.rank
                );
                if !include.is_empty() {
                    return Err(Error::Usage(format!(
                        "`--target` selects `{}` of shape [{}, {}], but {reason}",
                        t.name, shape[0], shape[1]
                    )));
                }
                plan.skipped.push(Skipped {
                    name: t.name.clone(),
                    shape,
                    reason,
                });
                continue;
            }
            let dtype = FloatDtype::from_safetensors(t.dtype).unwrap_or(FloatDtype::F32);
            plan.targets.push(Target {
                name: t.name.clone(),
                module: module.to_string(),
                shape,
                dtype,
                kind: module_kind(module),
                pattern: fold_indices(module),
            });
        }
        Ok(plan)
    }

    pub fn get(&self, name: &str) -> Option<&Target> {
        self.targets.iter().find(|t| t.name == name)
    }
}

pub use super::family::{fold_indices, module_kind};

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::Dtype;

    fn t(name: &str, shape: &[usize]) -> TensorMeta {
        TensorMeta {
            name: name.into(),
            dtype: Dtype::BF16,
            shape: shape.to_vec(),
        }
    }

    #[test]
    fn kinds() {
        assert_eq!(
            module_kind("model.language_model.layers.3.mlp.down_proj"),
            "text.mlp.down_proj"
        );
        assert_eq!(
            module_kind("model.visual.blocks.0.attn.qkv"),
            "vision.attn.qkv"
        );
        assert_eq!(
            module_kind("model.visual.deepstack_merger_list.2.linear_fc2"),
            "vision.deepstack.linear_fc2"
        );
        assert_eq!(
            module_kind("model.visual.merger.linear_fc1"),
            "vision.merger.linear_fc1"
        );
        assert_eq!(module_kind("encoder.layer.4.dense"), "encoder.layer.dense");
    }

    #[test]
    fn default_rule_and_filters() {
        let ts = vec![
            t("model.language_model.embed_tokens.weight", &[100, 32]),
            t(
                "model.language_model.layers.0.mlp.up_proj.weight",
                &[64, 32],
            ),
            t("model.language_model.layers.0.mlp.up_proj.bias", &[64]),
            t(
                "model.language_model.layers.0.self_attn.k_proj.weight",
                &[8, 32],
            ),
            t("model.visual.patch_embed.proj.weight", &[32, 3, 2, 4, 4]),
            t("lm_head.weight", &[100, 32]),
            TensorMeta {
                name: "x.weight".into(),
                dtype: Dtype::I8,
                shape: vec![64, 64],
            },
        ];
        let rule = TargetRule {
            rank: 16,
            ..Default::default()
        };
        let p = Plan::resolve(&ts, &rule).unwrap();
        assert_eq!(p.targets.len(), 1);
        assert_eq!(p.targets[0].shape, [64, 32]);
        assert_eq!(p.skipped.len(), 1);
        let narrowed = Plan::resolve(
            &ts,
            &TargetRule {
                rank: 16,
                exclude: vec!["mlp".into()],
                ..Default::default()
            },
        )
        .unwrap();
        assert!(narrowed.targets.is_empty());
        // An explicit --target whose shape is below the rank is an error, not a skip.
        let err = Plan::resolve(
            &ts,
            &TargetRule {
                rank: 16,
                include: vec!["k_proj".into()],
                ..Default::default()
            },
        );
        assert!(err.is_err());
        assert!(Plan::resolve(
            &ts,
            &TargetRule {
                rank: 16,
                include: vec!["(".into()],
                ..Default::default()
            }
        )
        .is_err());
    }
}
