//! A family's tensor layout from a `config.json` (formats/family.md): the family's
//! variables read from the config (transformers' defaults where a key is absent,
//! bounds checked), scaled to the tiny synthesized size when asked, and its tensor
//! templates expanded into the checkpoint's tensor list, in module declaration order.
//! Shapes are PyTorch's: a linear weight is `[out, in]`.
//!
//! Reading is strict, as a corrupted or hostile config must be an error and not a
//! layout of 10¹² layers: a count of the wrong JSON type, out of its bounds, or a
//! list entry out of range is a message naming the key.

use std::collections::HashMap;

use safetensors::Dtype;
use serde_json::Value as Json;

use crate::io::TensorMeta;
use crate::model::expr::{Expr, Scope, Value};
use crate::model::family::{Entry, Family, VarType, Variable};

/// The largest integer a variable may hold unless its `max` says otherwise.
const DEFAULT_MAX: i64 = 1 << 40;

pub use crate::model::family::Scale;

/// A family's dimensions resolved for one config at one scale.
#[derive(Clone, Debug)]
pub struct Layout {
    pub family: &'static Family,
    pub scale: Scale,
    /// The variables at full scale.
    pub full: HashMap<String, Value>,
    /// The variables at this scale.
    pub values: HashMap<String, Value>,
}

fn at_path<'a>(cfg: &'a Json, path: &str) -> Option<&'a Json> {
    path.split('.').try_fold(cfg, |v, k| v.get(k))
}

fn eval_text(
    text: &str,
    values: &HashMap<String, Value>,
    full: &HashMap<String, Value>,
) -> Result<Value, String> {
    Expr::parse(text)?.eval(&Scope { values, full })
}

/// A literal or an expression (a JSON string) of a family file.
fn eval_json(
    v: &Json,
    values: &HashMap<String, Value>,
    full: &HashMap<String, Value>,
) -> Result<Value, String> {
    match v {
        Json::String(s) => eval_text(s, values, full),
        Json::Bool(b) => Ok(Value::Bool(*b)),
        Json::Number(n) => n
            .as_i64()
            .map(Value::Int)
            .ok_or_else(|| format!("{n} is not an integer")),
        Json::Array(a) => a
            .iter()
            .map(|x| {
                x.as_i64()
                    .ok_or_else(|| format!("list entry {x} is not an integer"))
            })
            .collect::<Result<Vec<_>, _>>()
            .map(Value::List),
        other => Err(format!("{other} is not a value")),
    }
}

/// Reads variable `v` from `cfg` (earlier variables in `values`).
fn read(v: &Variable, cfg: &Json, values: &HashMap<String, Value>) -> Result<Value, String> {
    if let Some(e) = &v.expr {
        return eval_text(e, values, values).map_err(|e| format!("`{}`: {e}", v.var));
    }
    let keys = v
        .key
        .as_ref()
        .ok_or_else(|| format!("variable `{}` has neither a key nor an expression", v.var))?;
    let found = keys
        .all()
        .into_iter()
        .find_map(|k| at_path(cfg, k).filter(|x| !x.is_null()).map(|x| (k, x)));
    let Some((key, raw)) = found else {
        return match &v.default {
            Some(d) => {
                eval_json(d, values, values).map_err(|e| format!("default of `{}`: {e}", v.var))
            }
            None => Err(format!("`{}` is missing", keys.all()[0])),
        };
    };
    match v.kind {
        VarType::Bool => raw
            .as_bool()
            .map(Value::Bool)
            .ok_or_else(|| format!("`{key}` is {raw}, not true or false")),
        VarType::Int => {
            let x = raw
                .as_u64()
                .and_then(|x| i64::try_from(x).ok())
                .ok_or_else(|| format!("`{key}` is {raw}, not a non-negative integer"))?;
            let (min, max) = (v.min.unwrap_or(1), v.max.unwrap_or(DEFAULT_MAX));
            if x < min {
                return Err(if min == 1 {
                    format!("`{key}` must be at least 1")
                } else {
                    format!("`{key}` = {x} must be at least {min}")
                });
            }
            if x > max {
                return Err(format!("`{key}` = {x} is out of range (at most {max})"));
            }
            Ok(Value::Int(x))
        }
        VarType::List => {
            let below = match &v.below {
                Some(b) => match eval_text(b, values, values)? {
                    Value::Int(n) => n,
                    other => return Err(format!("`below` of `{}` is {}", v.var, other.kind())),
                },
                None => i64::MAX,
            };
            let items = raw
                .as_array()
                .ok_or_else(|| format!("`{key}` is {raw}, not a list"))?;
            items
                .iter()
                .map(|x| {
                    x.as_u64()
                        .and_then(|x| i64::try_from(x).ok())
                        .filter(|&x| x < below)
                        .ok_or_else(|| format!("`{key}` entry {x} is not an index below {below}"))
                })
                .collect::<Result<Vec<_>, _>>()
                .map(Value::List)
        }
    }
}

impl Layout {
    /// Resolves `family`'s variables from `cfg` at `scale`.
    pub fn new(family: &'static Family, cfg: &Json, scale: Scale) -> Result<Layout, String> {
        if !cfg.is_object() {
            return Err("not a JSON object".into());
        }
        let mut full = HashMap::new();
        for v in &family.config {
            let value = read(v, cfg, &full)?;
            full.insert(v.var.clone(), value);
        }
        let mut values = full.clone();
        if scale == Scale::Tiny {
            // In file order: a name is the tiny value of a variable before it (or its
            // full value when it has none), `full(x)` the full one.
            for v in &family.config {
                if let Some(t) = &v.tiny {
                    let x = eval_json(t, &values, &full)
                        .map_err(|e| format!("tiny `{}`: {e}", v.var))?;
                    values.insert(v.var.clone(), x);
                } else if let Some(e) = &v.expr {
                    let x =
                        eval_text(e, &values, &full).map_err(|e| format!("`{}`: {e}", v.var))?;
                    values.insert(v.var.clone(), x);
                }
            }
        }
        Ok(Layout {
            family,
            scale,
            full,
            values,
        })
    }

    /// An integer variable at this scale.
    pub fn int(&self, name: &str) -> Option<i64> {
        match self.values.get(name) {
            Some(Value::Int(x)) => Some(*x),
            _ => None,
        }
    }

    /// Every tensor, in module declaration order, in `dtype`.
    pub fn tensors(&self, dtype: Dtype) -> Result<Vec<TensorMeta>, String> {
        let mut out = Vec::new();
        let mut scope = self.values.clone();
        expand(
            &self.family.tensors,
            &mut scope,
            &self.full,
            dtype,
            &mut out,
        )?;
        Ok(out)
    }

    /// `cfg` with this layout's tiny values written back at their keys, the
    /// multimodal rotary sections refitted and token ids renumbered into the shrunk
    /// vocabulary (for a tiny checkpoint's `config.json`).
    pub fn apply_to_config(&self, cfg: &Json) -> Json {
        let mut cfg = cfg.clone();
        for v in &self.family.config {
            let (Some(_), Some(keys)) = (&v.tiny, &v.key) else {
                continue;
            };
            let Some(x) = self.values.get(&v.var) else {
                continue;
            };
            let all = keys.all();
            let key = all
                .iter()
                .find(|k| at_path(&cfg, k).is_some())
                .copied()
                .unwrap_or(all[0]);
            set_path(&mut cfg, key, to_json(x));
        }
        let rw = &self.family.tiny;
        if let Some(m) = &rw.mrope_section {
            if let Ok(Value::Int(sum)) = eval_text(&m.sum, &self.values, &self.full) {
                for k in &m.keys {
                    if let Some(sec) = at_path_mut(&mut cfg, k) {
                        fit_sections(sec, sum.max(0) as usize);
                    }
                }
            }
        }
        if let Some(t) = &rw.token_ids {
            let (old, new) = (self.full.get(&t.vocab), self.values.get(&t.vocab));
            if let (Some(Value::Int(old)), Some(Value::Int(new))) = (old, new) {
                for section in &t.sections {
                    for key in &t.keys {
                        let path = if section.is_empty() {
                            key.clone()
                        } else {
                            format!("{section}.{key}")
                        };
                        if let Some(v) = at_path_mut(&mut cfg, &path) {
                            *v = shift_id(v, *old as u64, *new as u64);
                        }
                    }
                }
            }
        }
        cfg
    }
}

fn to_json(v: &Value) -> Json {
    match v {
        Value::Int(x) => Json::from(*x),
        Value::Bool(b) => Json::from(*b),
        Value::List(l) => Json::from(l.clone()),
    }
}

fn at_path_mut<'a>(cfg: &'a mut Json, path: &str) -> Option<&'a mut Json> {
    path.split('.').try_fold(cfg, |v, k| v.get_mut(k))
}

/// Sets `path` in `cfg`, inserting the last key into its (existing) parent object.
fn set_path(cfg: &mut Json, path: &str, value: Json) {
    let (parent, last) = match path.rsplit_once('.') {
        Some((p, l)) => (at_path_mut(cfg, p), l),
        None => (Some(cfg), path),
    };
    if let Some(o) = parent.and_then(Json::as_object_mut) {
        o.insert(last.to_string(), value);
    }
}

fn expand(
    entries: &[Entry],
    scope: &mut HashMap<String, Value>,
    full: &HashMap<String, Value>,
    dtype: Dtype,
    out: &mut Vec<TensorMeta>,
) -> Result<(), String> {
    for e in entries {
        match e {
            Entry::Tensor { name, shape } => {
                let name = fill(name, scope)?;
                let shape = shape
                    .iter()
                    .map(|d| match eval_json(d, scope, full)? {
                        Value::Int(x) if x >= 0 => Ok(x as usize),
                        other => Err(format!("a dimension of `{name}` is {other:?}")),
                    })
                    .collect::<Result<Vec<_>, String>>()?;
                out.push(TensorMeta { name, dtype, shape });
            }
            Entry::For {
                var,
                count,
                tensors,
            } => {
                let n = match eval_text(count, scope, full)? {
                    Value::Int(n) => n,
                    other => return Err(format!("`{count}` is {}, not a count", other.kind())),
                };
                let saved = scope.get(var).cloned();
                for i in 0..n.max(0) {
                    scope.insert(var.clone(), Value::Int(i));
                    expand(tensors, scope, full, dtype, out)?;
                }
                match saved {
                    Some(v) => scope.insert(var.clone(), v),
                    None => scope.remove(var),
                };
            }
            Entry::If {
                cond,
                tensors,
                otherwise,
            } => match eval_text(cond, scope, full)? {
                Value::Bool(true) => expand(tensors, scope, full, dtype, out)?,
                Value::Bool(false) => expand(otherwise, scope, full, dtype, out)?,
                other => return Err(format!("`{cond}` is {}, not a condition", other.kind())),
            },
        }
    }
    Ok(())
}

/// A tensor-name template with every `{var}` replaced by its integer value.
fn fill(template: &str, scope: &HashMap<String, Value>) -> Result<String, String> {
    let mut out = String::with_capacity(template.len());
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("`{template}`: `{{` without `}}`"))?;
        let var = &rest[open + 1..open + close];
        match scope.get(var) {
            Some(Value::Int(x)) => out.push_str(&x.to_string()),
            _ => return Err(format!("`{template}`: `{var}` is not an integer in scope")),
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// A token id (or a list of them) of a vocabulary of `old_vocab` renumbered into the
/// last ids of one of `vocab`: ids keep their distance from the end, so special
/// tokens stay inside the shrunk vocabulary; ids already below `vocab` stay.
fn shift_id(v: &Json, old_vocab: u64, vocab: u64) -> Json {
    if let Json::Array(a) = v {
        return Json::Array(a.iter().map(|x| shift_id(x, old_vocab, vocab)).collect());
    }
    match v.as_u64() {
        Some(id) if id >= vocab && id < old_vocab => Json::from(id - (old_vocab - vocab)),
        _ => v.clone(),
    }
}

/// Rescales a rotary `mrope_section` list so that it sums to `half`, as transformers'
/// multimodal rotary embedding requires: each section scaled, rounded down, the
/// remainder given to the first (temporal) section. `[24, 20, 20]` at head_dim 128
/// becomes `[4, 2, 2]` at 16.
fn fit_sections(sec: &mut Json, half: usize) {
    let Some(items) = sec.as_array() else {
        return;
    };
    let old: Vec<usize> = items
        .iter()
        .filter_map(Json::as_u64)
        .map(|x| x as usize)
        .collect();
    let total: usize = old.iter().sum();
    if old.len() != items.len() || total == 0 || total == half {
        return;
    }
    let mut new: Vec<usize> = old.iter().map(|&x| x * half / total).collect();
    let rest = half - new.iter().sum::<usize>();
    new[0] += rest;
    *sec = new.into_iter().map(Json::from).collect();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::family::{families, of_config, size};

    #[test]
    fn every_family_and_size_resolves_at_both_scales() {
        for f in families() {
            assert!(!f.sizes.is_empty(), "{}", f.name);
            for s in &f.sizes {
                let text = f
                    .config_of(s)
                    .unwrap_or_else(|| panic!("no fixture for {}", s.name));
                let cfg: Json = serde_json::from_str(text).unwrap();
                assert!(std::ptr::eq(of_config(&cfg).unwrap(), f), "{}", s.name);
                for scale in [Scale::Full, Scale::Tiny] {
                    let l =
                        Layout::new(f, &cfg, scale).unwrap_or_else(|e| panic!("{}: {e}", s.name));
                    let ts = l.tensors(Dtype::BF16).unwrap();
                    let mut names: Vec<&str> = ts.iter().map(|t| t.name.as_str()).collect();
                    let n = names.len();
                    names.sort();
                    names.dedup();
                    assert_eq!(names.len(), n, "{}: a tensor name repeats", s.name);
                }
            }
        }
    }

    #[test]
    fn qwen3_vl_4b_by_hand() {
        // Qwen3-VL-4B-Instruct: 36 text layers, hidden 2560, 32 heads of 128, 8 KV
        // heads, intermediate 9728, vocab 151,936, tied embeddings; 24 vision blocks of
        // 1024 (MLP 4096), out 2560, merge 2, 3 deepstack mergers.
        let (f, _, text) = size("qwen3-vl-4b").unwrap();
        let cfg: Json = serde_json::from_str(text).unwrap();
        let ts = Layout::new(f, &cfg, Scale::Full)
            .unwrap()
            .tensors(Dtype::BF16)
            .unwrap();
        let get = |n: &str| ts.iter().find(|t| t.name == n).map(|t| t.shape.clone());
        let l = "model.language_model.layers.35";
        assert_eq!(
            get(&format!("{l}.self_attn.q_proj.weight")),
            Some(vec![4096, 2560])
        );
        assert_eq!(
            get(&format!("{l}.self_attn.k_proj.weight")),
            Some(vec![1024, 2560])
        );
        assert_eq!(
            get(&format!("{l}.mlp.down_proj.weight")),
            Some(vec![2560, 9728])
        );
        assert_eq!(
            get("model.language_model.layers.36.mlp.down_proj.weight"),
            None
        );
        assert_eq!(
            get("model.visual.deepstack_merger_list.2.linear_fc1.weight"),
            Some(vec![4096, 4096])
        );
        assert_eq!(
            get("model.visual.merger.linear_fc2.weight"),
            Some(vec![2560, 4096])
        );
        assert_eq!(get("lm_head.weight"), None);
        // 5 + 24·12 vision + 6·4 mergers + 1 + 36·11 text + 1 = 713 tensors.
        assert_eq!(ts.len(), 3 + 24 * 12 + 6 * 4 + 1 + 36 * 11 + 1);
    }

    /// The throwaway family of docs/ARCHITECTURE.md ("Walkthrough"), parsed from the
    /// doc itself: a family file is data, so the one in the walkthrough expands as the
    /// doc says without any code.
    #[test]
    fn the_architecture_walkthrough_family_expands() {
        let doc = include_str!("../../docs/ARCHITECTURE.md");
        let start = doc
            .find("```json\n{\n  \"format\": \"gse-family\"")
            .unwrap()
            + 8;
        let end = start + doc[start..].find("```").unwrap();
        let family: &'static Family =
            Box::leak(Box::new(serde_json::from_str(&doc[start..end]).unwrap()));
        let cfg = serde_json::json!({"model_type": "tinyllama", "hidden_size": 64,
            "num_hidden_layers": 2, "vocab_size": 512, "intermediate_size": 128});
        let ts = Layout::new(family, &cfg, Scale::Full)
            .unwrap()
            .tensors(Dtype::BF16)
            .unwrap();
        let got: Vec<(&str, &[usize])> =
            ts.iter().map(|t| (t.name.as_str(), &t.shape[..])).collect();
        assert_eq!(
            got,
            [
                ("model.embed_tokens.weight", &[512, 64][..]),
                ("model.layers.0.mlp.up_proj.weight", &[128, 64]),
                ("model.layers.0.mlp.down_proj.weight", &[64, 128]),
                ("model.layers.1.mlp.up_proj.weight", &[128, 64]),
                ("model.layers.1.mlp.down_proj.weight", &[64, 128]),
            ]
        );
    }

    #[test]
    fn bad_configs_name_the_key() {
        let (f, _, text) = size("qwen3-vl-4b").unwrap();
        let cfg: Json = serde_json::from_str(text).unwrap();
        let with = |path: &str, v: Json| {
            let mut c = cfg.clone();
            set_path(&mut c, path, v);
            Layout::new(f, &c, Scale::Full)
                .and_then(|l| l.tensors(Dtype::BF16))
                .unwrap_err()
        };
        assert!(
            with("text_config.num_hidden_layers", Json::from(1u64 << 40)).contains("out of range")
        );
        assert!(
            with("text_config.hidden_size", Json::from(-3)).contains("not a non-negative integer")
        );
        assert!(with("text_config.hidden_size", Json::from(0)).contains("at least 1"));
        assert!(with(
            "vision_config.deepstack_visual_indexes",
            Json::from(vec![99])
        )
        .contains("entry 99 is not an index below 24"));
        let mut c = cfg.clone();
        c["text_config"]
            .as_object_mut()
            .unwrap()
            .remove("vocab_size");
        assert!(Layout::new(f, &c, Scale::Full)
            .unwrap_err()
            .contains("`text_config.vocab_size` is missing"));
        let llama = serde_json::json!({"model_type": "no-such-model"});
        assert!(of_config(&llama).unwrap_err().contains("no-such-model"));
    }

    #[test]
    fn sections_and_ids_by_hand() {
        let mut s = Json::from(vec![24, 20, 20]);
        fit_sections(&mut s, 8);
        // 24·8/64 = 3, 20·8/64 = 2 (2.5 rounded down) twice: 7, the remaining 1 to the first.
        assert_eq!(s, Json::from(vec![4, 2, 2]));
        // 151,936 → 512: id 151,655 keeps its distance 281 from the end: 231.
        assert_eq!(
            shift_id(&Json::from(151_655), 151_936, 512),
            Json::from(231)
        );
        assert_eq!(shift_id(&Json::from(7), 151_936, 512), Json::from(7));
    }
}
