//! The Qwen3-VL tensor layout derived from a `config.json`.
//!
//! Names and shapes follow transformers' `modeling_qwen3_vl.py` (and
//! `modeling_qwen3_vl_moe.py` for `qwen3_vl_moe`), in the order the modules are
//! declared: the vision tower (`model.visual.*`: patch embed, position embed,
//! `depth` blocks, merger, deepstack mergers), then the language model
//! (`model.language_model.*`), then `lm_head.weight` unless embeddings are tied.
//! Shapes are PyTorch's: a linear weight is `[out, in]`.
//!
//! Vision block: `attn.qkv [3h, h]`, `attn.proj [h, h]`, `mlp.linear_fc1 [I, h]`,
//! `mlp.linear_fc2 [h, I]` (all with bias). Mergers act on `h·s²` features (s the
//! spatial merge size): `linear_fc1 [h·s², h·s²]`, `linear_fc2 [out_hidden, h·s²]`;
//! the main merger normalizes before the shuffle (`norm [h]`), the deepstack mergers
//! after it (`norm [h·s²]`). Text layer: `q_proj [heads·d, H]`, `k_proj`/`v_proj
//! [kv·d, H]`, `o_proj [H, heads·d]`, `q_norm`/`k_norm [d]`, and either a dense MLP
//! (`gate_proj`/`up_proj [I, H]`, `down_proj [H, I]`) or, for MoE layers, a router
//! `mlp.gate [experts, H]` plus fused expert tensors `mlp.experts.gate_up_proj
//! [experts, H, 2·I_moe]` and `mlp.experts.down_proj [experts, I_moe, H]`.
//!
//! The five official configs are embedded (`--model qwen3-vl-4b`), so no file
//! outside the binary is needed.

use safetensors::Dtype;
use serde_json::Value;

use super::family::{Family, FusedExperts, Side};
use crate::io::TensorMeta;

/// The Qwen3-VL family (dense and MoE): module kinds by path prefix.
pub const FAMILY: Family = Family {
    name: "qwen3-vl",
    model_types: &["qwen3_vl", "qwen3_vl_moe"],
    kinds: &[
        ("model.language_model.layers.{i}.", "text."),
        ("model.language_model.", "text."),
        ("model.visual.blocks.{i}.", "vision."),
        (
            "model.visual.deepstack_merger_list.{i}.",
            "vision.deepstack.",
        ),
        ("model.visual.", "vision."),
    ],
    // transformers 5 (`Qwen3VLMoeTextExperts`) holds `gate_up_proj [E, 2I, H]` and
    // `down_proj [E, H, I]` and applies `F.linear(x, W[e])`; the released checkpoints
    // store both transposed, `[E, H, 2I]` and `[E, I, H]`, and `conversion_mapping.py`
    // transposes them at load when the shape is not already the parameter's.
    fused_experts: &[
        FusedExperts {
            suffix: "mlp.experts.gate_up_proj",
            router: "mlp.gate.weight",
            hidden: Side::In,
        },
        FusedExperts {
            suffix: "mlp.experts.down_proj",
            router: "mlp.gate.weight",
            hidden: Side::Out,
        },
    ],
};

/// An embedded official config: (short name, hub id, config.json text).
pub const BUILTIN_CONFIGS: &[(&str, &str, &str)] = &[
    (
        "qwen3-vl-2b",
        "Qwen/Qwen3-VL-2B-Instruct",
        include_str!("../../fixtures/configs/Qwen3-VL-2B-Instruct/config.json"),
    ),
    (
        "qwen3-vl-4b",
        "Qwen/Qwen3-VL-4B-Instruct",
        include_str!("../../fixtures/configs/Qwen3-VL-4B-Instruct/config.json"),
    ),
    (
        "qwen3-vl-8b",
        "Qwen/Qwen3-VL-8B-Instruct",
        include_str!("../../fixtures/configs/Qwen3-VL-8B-Instruct/config.json"),
    ),
    (
        "qwen3-vl-32b",
        "Qwen/Qwen3-VL-32B-Instruct",
        include_str!("../../fixtures/configs/Qwen3-VL-32B-Instruct/config.json"),
    ),
    (
        "qwen3-vl-30b-a3b",
        "Qwen/Qwen3-VL-30B-A3B-Instruct",
        include_str!("../../fixtures/configs/Qwen3-VL-30B-A3B-Instruct/config.json"),
    ),
];

pub fn builtin_config(name: &str) -> Option<&'static str> {
    let key = name.to_ascii_lowercase();
    BUILTIN_CONFIGS
        .iter()
        .find(|(short, id, _)| *short == key || id.to_ascii_lowercase() == key)
        .map(|(_, _, text)| *text)
}

/// `initializer_range` of a config (top level, else `text_config`), any architecture.
/// A value that is present but not a finite number ≥ 0 is an error message naming the
/// field.
pub fn initializer_range(cfg: &Value) -> Result<Option<f64>, String> {
    if !cfg.is_object() {
        return Err("not a JSON object".into());
    }
    let (key, v) = match cfg.get("initializer_range") {
        Some(v) => ("initializer_range", v),
        None => match cfg
            .get("text_config")
            .and_then(|t| t.get("initializer_range"))
        {
            Some(v) => ("text_config.initializer_range", v),
            None => return Ok(None),
        },
    };
    match v.as_f64() {
        Some(x) if (0.0..=1e3).contains(&x) => Ok(Some(x)),
        _ => Err(format!(
            "`{key}` is {v}, not a standard deviation (a finite number from 0 to 1000)"
        )),
    }
}

/// The dimensions of a Qwen3-VL model that determine its tensor shapes.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Dims {
    pub moe: bool,
    pub tie_word_embeddings: bool,
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    pub num_experts: usize,
    pub moe_intermediate_size: usize,
    /// Layers with a dense MLP in an MoE model.
    pub mlp_only_layers: Vec<usize>,
    pub decoder_sparse_step: usize,
    pub vision_depth: usize,
    pub vision_hidden_size: usize,
    pub vision_intermediate_size: usize,
    pub vision_out_hidden_size: usize,
    pub in_channels: usize,
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub spatial_merge_size: usize,
    pub num_position_embeddings: usize,
    pub deepstack_visual_indexes: Vec<usize>,
    pub initializer_range: Option<f64>,
}

/// The fields of a Qwen3-VL `config.json` that determine its tensor shapes, as
/// transformers writes them (`Qwen3VLConfig`, `Qwen3VLMoeConfig`). Unknown fields are
/// ignored; a field of the wrong JSON type is an error.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(default)]
struct RawConfig {
    model_type: Option<String>,
    tie_word_embeddings: Option<bool>,
    initializer_range: Option<f64>,
    text_config: Option<RawText>,
    vision_config: Option<RawVision>,
}

#[derive(Debug, Default, serde::Deserialize)]
#[serde(default)]
struct RawText {
    vocab_size: Option<Value>,
    hidden_size: Option<Value>,
    intermediate_size: Option<Value>,
    num_hidden_layers: Option<Value>,
    num_attention_heads: Option<Value>,
    num_key_value_heads: Option<Value>,
    head_dim: Option<Value>,
    num_experts: Option<Value>,
    moe_intermediate_size: Option<Value>,
    mlp_only_layers: Vec<Value>,
    decoder_sparse_step: Option<Value>,
    tie_word_embeddings: Option<bool>,
    initializer_range: Option<f64>,
}

#[derive(Debug, Default, serde::Deserialize)]
#[serde(default)]
struct RawVision {
    depth: Option<Value>,
    hidden_size: Option<Value>,
    intermediate_size: Option<Value>,
    out_hidden_size: Option<Value>,
    in_channels: Option<Value>,
    patch_size: Option<Value>,
    temporal_patch_size: Option<Value>,
    spatial_merge_size: Option<Value>,
    num_position_embeddings: Option<Value>,
    deepstack_visual_indexes: Vec<Value>,
}

/// Upper bounds on what a config may ask for, far above every published model
/// (Qwen3-VL-235B: 94 layers, hidden 4096, 128 experts, vocabulary 151,936), so a
/// corrupted or hostile config is an error instead of a layout of 10¹² layers.
const MAX_LAYERS: u64 = 4096;
const MAX_WIDTH: u64 = 1 << 20;
const MAX_VOCAB: u64 = 1 << 24;
const MAX_EXPERTS: u64 = 1 << 16;

/// `section.key`, required, an integer from 1 to `max`.
fn count(v: Option<Value>, section: &str, key: &str, max: u64) -> Result<usize, String> {
    let Some(v) = v else {
        return Err(format!("`{section}.{key}` is missing"));
    };
    match v.as_u64() {
        None => Err(format!(
            "`{section}.{key}` is {v}, not a non-negative integer"
        )),
        Some(0) => Err(format!("`{section}.{key}` must be at least 1")),
        Some(x) if x > max => Err(format!(
            "`{section}.{key}` = {x} is out of range (at most {max})"
        )),
        Some(x) => Ok(x as usize),
    }
}

impl Dims {
    /// Reads the dimensions from a parsed config.json of model_type `qwen3_vl` or
    /// `qwen3_vl_moe`; any other model type, a missing or out-of-range count, or a
    /// field of the wrong type is an error message.
    pub fn from_config(cfg: &Value) -> Result<Dims, String> {
        if !cfg.is_object() {
            return Err("not a JSON object".into());
        }
        let raw: RawConfig = serde_json::from_value(cfg.clone()).map_err(|e| e.to_string())?;
        let model_type = raw.model_type.as_deref().unwrap_or("");
        let moe = match model_type {
            "qwen3_vl" => false,
            "qwen3_vl_moe" => true,
            other => {
                return Err(format!(
                    "model_type `{other}` is not supported here (only `qwen3_vl` and `qwen3_vl_moe` configs can be expanded into a tensor layout)"
                ))
            }
        };
        let text = raw.text_config.ok_or("`text_config` is missing")?;
        let vision = raw.vision_config.ok_or("`vision_config` is missing")?;
        let t = |v: Option<Value>, k: &str, max: u64| count(v, "text_config", k, max);
        let v = |x: Option<Value>, k: &str, max: u64| count(x, "vision_config", k, max);
        let hidden = t(text.hidden_size, "hidden_size", MAX_WIDTH)?;
        let heads = t(text.num_attention_heads, "num_attention_heads", MAX_WIDTH)?;
        let head_dim = match text.head_dim {
            Some(_) => t(text.head_dim, "head_dim", MAX_WIDTH)?,
            None => (hidden / heads).max(1),
        };
        let layers = t(text.num_hidden_layers, "num_hidden_layers", MAX_LAYERS)?;
        let index_list = |xs: &[Value], what: &str, below: usize| -> Result<Vec<usize>, String> {
            xs.iter()
                .map(|x| {
                    x.as_u64()
                        .and_then(|x| usize::try_from(x).ok())
                        .filter(|&x| x < below)
                        .ok_or_else(|| format!("`{what}` entry {x} is not an index below {below}"))
                })
                .collect()
        };
        let depth = v(vision.depth, "depth", MAX_LAYERS)?;
        Ok(Dims {
            moe,
            tie_word_embeddings: raw
                .tie_word_embeddings
                .or(text.tie_word_embeddings)
                .unwrap_or(false),
            vocab_size: t(text.vocab_size, "vocab_size", MAX_VOCAB)?,
            hidden_size: hidden,
            intermediate_size: t(text.intermediate_size, "intermediate_size", MAX_WIDTH)?,
            num_hidden_layers: layers,
            num_attention_heads: heads,
            num_key_value_heads: t(text.num_key_value_heads, "num_key_value_heads", MAX_WIDTH)?,
            head_dim,
            num_experts: if moe {
                t(text.num_experts, "num_experts", MAX_EXPERTS)?
            } else {
                0
            },
            moe_intermediate_size: if moe {
                t(
                    text.moe_intermediate_size,
                    "moe_intermediate_size",
                    MAX_WIDTH,
                )?
            } else {
                0
            },
            mlp_only_layers: index_list(
                &text.mlp_only_layers,
                "text_config.mlp_only_layers",
                layers,
            )?,
            decoder_sparse_step: if moe {
                match text.decoder_sparse_step {
                    Some(_) => t(text.decoder_sparse_step, "decoder_sparse_step", MAX_LAYERS)?,
                    None => 1,
                }
            } else {
                1
            },
            vision_depth: depth,
            vision_hidden_size: v(vision.hidden_size, "hidden_size", MAX_WIDTH)?,
            vision_intermediate_size: v(vision.intermediate_size, "intermediate_size", MAX_WIDTH)?,
            vision_out_hidden_size: v(vision.out_hidden_size, "out_hidden_size", MAX_WIDTH)?,
            in_channels: match vision.in_channels {
                Some(_) => v(vision.in_channels, "in_channels", 64)?,
                None => 3,
            },
            patch_size: v(vision.patch_size, "patch_size", 1024)?,
            temporal_patch_size: v(vision.temporal_patch_size, "temporal_patch_size", 1024)?,
            spatial_merge_size: v(vision.spatial_merge_size, "spatial_merge_size", 64)?,
            num_position_embeddings: v(
                vision.num_position_embeddings,
                "num_position_embeddings",
                MAX_VOCAB,
            )?,
            deepstack_visual_indexes: index_list(
                &vision.deepstack_visual_indexes,
                "vision_config.deepstack_visual_indexes",
                depth,
            )?,
            initializer_range: text.initializer_range.or(raw.initializer_range),
        })
    }

    /// The same structure (layer counts, heads ratio, deepstack count, tying, MoE)
    /// with every width shrunk so a checkpoint is a few MB, and every linear weight
    /// keeps `min(out, in) ≥ 16` so the default rank-16 plan has the same targets.
    pub fn tiny(&self) -> Dims {
        let heads = 4;
        let kv = (heads * self.num_key_value_heads / self.num_attention_heads.max(1)).max(1);
        Dims {
            vocab_size: 512,
            hidden_size: 64,
            intermediate_size: 128,
            num_attention_heads: heads,
            num_key_value_heads: kv,
            head_dim: 16,
            num_experts: if self.moe { 16 } else { 0 },
            moe_intermediate_size: if self.moe { 32 } else { 0 },
            vision_hidden_size: 32,
            vision_intermediate_size: 64,
            vision_out_hidden_size: 64,
            patch_size: 4,
            num_position_embeddings: 64,
            ..self.clone()
        }
    }

    fn is_moe_layer(&self, layer: usize) -> bool {
        self.moe
            && !self.mlp_only_layers.contains(&layer)
            && self.decoder_sparse_step > 0
            && (layer + 1) % self.decoder_sparse_step == 0
    }

    /// Every tensor of the checkpoint, in module declaration order, with `dtype`.
    pub fn layout(&self, dtype: Dtype) -> Vec<TensorMeta> {
        let mut out = Vec::new();
        let mut push =
            |name: String, shape: Vec<usize>| out.push(TensorMeta { name, dtype, shape });
        let (h, vi) = (self.vision_hidden_size, self.vision_intermediate_size);
        let merged = h * self.spatial_merge_size * self.spatial_merge_size;
        let vis = "model.visual";
        push(
            format!("{vis}.patch_embed.proj.weight"),
            vec![
                h,
                self.in_channels,
                self.temporal_patch_size,
                self.patch_size,
                self.patch_size,
            ],
        );
        push(format!("{vis}.patch_embed.proj.bias"), vec![h]);
        push(
            format!("{vis}.pos_embed.weight"),
            vec![self.num_position_embeddings, h],
        );
        for i in 0..self.vision_depth {
            let b = format!("{vis}.blocks.{i}");
            for n in ["norm1", "norm2"] {
                push(format!("{b}.{n}.weight"), vec![h]);
                push(format!("{b}.{n}.bias"), vec![h]);
            }
            for (name, o, inp) in [
                ("attn.qkv", 3 * h, h),
                ("attn.proj", h, h),
                ("mlp.linear_fc1", vi, h),
                ("mlp.linear_fc2", h, vi),
            ] {
                push(format!("{b}.{name}.weight"), vec![o, inp]);
                push(format!("{b}.{name}.bias"), vec![o]);
            }
        }
        let merger = |out: &mut dyn FnMut(String, Vec<usize>), p: String, norm: usize| {
            out(format!("{p}.norm.weight"), vec![norm]);
            out(format!("{p}.norm.bias"), vec![norm]);
            out(format!("{p}.linear_fc1.weight"), vec![merged, merged]);
            out(format!("{p}.linear_fc1.bias"), vec![merged]);
            out(
                format!("{p}.linear_fc2.weight"),
                vec![self.vision_out_hidden_size, merged],
            );
            out(
                format!("{p}.linear_fc2.bias"),
                vec![self.vision_out_hidden_size],
            );
        };
        merger(&mut push, format!("{vis}.merger"), h);
        for j in 0..self.deepstack_visual_indexes.len() {
            merger(
                &mut push,
                format!("{vis}.deepstack_merger_list.{j}"),
                merged,
            );
        }
        let hs = self.hidden_size;
        let lm = "model.language_model";
        push(
            format!("{lm}.embed_tokens.weight"),
            vec![self.vocab_size, hs],
        );
        let (q, kv) = (
            self.num_attention_heads * self.head_dim,
            self.num_key_value_heads * self.head_dim,
        );
        for i in 0..self.num_hidden_layers {
            let l = format!("{lm}.layers.{i}");
            push(format!("{l}.input_layernorm.weight"), vec![hs]);
            push(format!("{l}.self_attn.q_proj.weight"), vec![q, hs]);
            push(format!("{l}.self_attn.k_proj.weight"), vec![kv, hs]);
            push(format!("{l}.self_attn.v_proj.weight"), vec![kv, hs]);
            push(format!("{l}.self_attn.o_proj.weight"), vec![hs, q]);
            push(format!("{l}.self_attn.q_norm.weight"), vec![self.head_dim]);
            push(format!("{l}.self_attn.k_norm.weight"), vec![self.head_dim]);
            if self.is_moe_layer(i) {
                let (e, mi) = (self.num_experts, self.moe_intermediate_size);
                push(format!("{l}.mlp.gate.weight"), vec![e, hs]);
                push(format!("{l}.mlp.experts.gate_up_proj"), vec![e, hs, 2 * mi]);
                push(format!("{l}.mlp.experts.down_proj"), vec![e, mi, hs]);
            } else {
                let mi = self.intermediate_size;
                push(format!("{l}.mlp.gate_proj.weight"), vec![mi, hs]);
                push(format!("{l}.mlp.up_proj.weight"), vec![mi, hs]);
                push(format!("{l}.mlp.down_proj.weight"), vec![hs, mi]);
            }
            push(format!("{l}.post_attention_layernorm.weight"), vec![hs]);
        }
        push(format!("{lm}.norm.weight"), vec![hs]);
        if !self.tie_word_embeddings {
            push("lm_head.weight".to_string(), vec![self.vocab_size, hs]);
        }
        out
    }

    /// Writes these dimensions back into a copy of `cfg` (for a tiny checkpoint's config.json).
    pub fn apply_to_config(&self, cfg: &Value) -> Value {
        let old_vocab = cfg
            .get("text_config")
            .and_then(|t| t.get("vocab_size"))
            .and_then(Value::as_u64)
            .map_or(self.vocab_size, |v| v as usize);
        let mut cfg = cfg.clone();
        let set = |obj: &mut Value, k: &str, v: usize| {
            if let Some(o) = obj.as_object_mut() {
                o.insert(k.to_string(), Value::from(v));
            }
        };
        if let Some(t) = cfg.get_mut("text_config") {
            set(t, "vocab_size", self.vocab_size);
            set(t, "hidden_size", self.hidden_size);
            set(t, "intermediate_size", self.intermediate_size);
            set(t, "num_attention_heads", self.num_attention_heads);
            set(t, "num_key_value_heads", self.num_key_value_heads);
            set(t, "head_dim", self.head_dim);
            if self.moe {
                set(t, "num_experts", self.num_experts);
                set(t, "moe_intermediate_size", self.moe_intermediate_size);
                set(t, "num_experts_per_tok", 2);
            }
        }
        if let Some(v) = cfg.get_mut("vision_config") {
            // Vision heads of width 16 (transformers' vision rotary needs an even
            // head_dim ≥ 4; the real towers use 64 or 72).
            set(v, "num_heads", (self.vision_hidden_size / 16).max(1));
            set(v, "hidden_size", self.vision_hidden_size);
            set(v, "intermediate_size", self.vision_intermediate_size);
            set(v, "out_hidden_size", self.vision_out_hidden_size);
            set(v, "patch_size", self.patch_size);
            set(v, "num_position_embeddings", self.num_position_embeddings);
        }
        if let Some(t) = cfg.get_mut("text_config") {
            fit_mrope_section(t, self.head_dim);
        }
        // Special tokens (bos/eos, image/video, vision start/end) keep their distance
        // from the end of the vocabulary, so they lie inside the shrunk one.
        for key in SPECIAL_TOKEN_KEYS {
            if let Some(v) = cfg.get_mut(*key) {
                *v = shift_id(v, old_vocab, self.vocab_size);
            }
            if let Some(v) = cfg.get_mut("text_config").and_then(|t| t.get_mut(*key)) {
                *v = shift_id(v, old_vocab, self.vocab_size);
            }
        }
        cfg
    }
}

/// Config keys (top level or in `text_config`) that hold token ids.
const SPECIAL_TOKEN_KEYS: &[&str] = &[
    "bos_token_id",
    "eos_token_id",
    "pad_token_id",
    "image_token_id",
    "video_token_id",
    "vision_start_token_id",
    "vision_end_token_id",
];

/// A token id (or a list of them) of a vocabulary of `old_vocab` renumbered into the
/// last ids of one of `vocab`; ids already below `vocab` stay.
fn shift_id(v: &Value, old_vocab: usize, vocab: usize) -> Value {
    if let Value::Array(a) = v {
        return Value::Array(a.iter().map(|x| shift_id(x, old_vocab, vocab)).collect());
    }
    match v.as_u64() {
        Some(id) if id as usize >= vocab && (id as usize) < old_vocab => {
            Value::from(id as usize - (old_vocab - vocab))
        }
        _ => v.clone(),
    }
}

/// Rescales `rope_scaling.mrope_section` (or `rope_parameters.mrope_section`) of a
/// text config so that it sums to `head_dim / 2`, as transformers' multimodal rotary
/// embedding requires: each section scaled, rounded down, the remainder given to the
/// first (temporal) section. `[24, 20, 20]` at head_dim 128 becomes `[4, 2, 2]` at 16.
fn fit_mrope_section(text: &mut Value, head_dim: usize) {
    let half = head_dim / 2;
    for key in ["rope_scaling", "rope_parameters"] {
        let Some(sec) = text
            .get_mut(key)
            .and_then(|r| r.get_mut("mrope_section"))
            .and_then(Value::as_array_mut)
        else {
            continue;
        };
        let old: Vec<usize> = sec
            .iter()
            .filter_map(Value::as_u64)
            .map(|x| x as usize)
            .collect();
        let total: usize = old.iter().sum();
        if old.len() != sec.len() || total == 0 || total == half {
            continue;
        }
        let mut new: Vec<usize> = old.iter().map(|&x| x * half / total).collect();
        let rest = half - new.iter().sum::<usize>();
        new[0] += rest;
        *sec = new.into_iter().map(Value::from).collect();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn other_model_types_are_rejected() {
        let cfg: Value = serde_json::json!({"model_type": "llama"});
        assert!(Dims::from_config(&cfg).unwrap_err().contains("llama"));
    }
}
