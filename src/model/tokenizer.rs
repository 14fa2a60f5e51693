//! The tokenizer, chat template and processor files of a synthesized checkpoint
//! (formats/synth.md, "Tokenizer and processor"), so that transformers' `AutoTokenizer`
//! and `AutoProcessor`, and vLLM, load a synth directory like a released model's.
//!
//! The tokenizer is generic, the same for every family: a `tokenizers` WordLevel model
//! over exactly the config's vocabulary (the variable `tiny.token_ids.vocab` names),
//! split on whitespace. Id `i` is the word `t{i}`, except the special tokens: every id
//! that a token-id key of the family (`tiny.token_ids`: `keys` in `sections`) holds in
//! the written config is a special token, named by the family's processor
//! (`processor.tokens`: `image_token_id` → `<|image_pad|>`, what transformers' processor
//! class looks up) or else after its key (`bos_token_id` → `<|bos|>`); and `<unk>` takes
//! the lowest id no special token holds. So `"t17 t42"` encodes to `[17, 42]` and
//! decodes back, and a token id in the config is the id of its token.
//!
//! A family with a `processor` also gets its preprocessor files, written from the
//! family file with every `"$(EXPR)"` string replaced by the expression's value over
//! the family's variables at the scale written (`$(patch)` is the written
//! `patch_size`), and a chat template whose multimodal content parts are that
//! processor's token sequences. Everything here is a function of the family file and
//! the written config: the output is deterministic, with fixed key order.

use std::collections::BTreeMap;

use serde_json::{json, Map, Value as Json};

use crate::model::expr::{Expr, Scope, Value};
use crate::model::family::{Family, Processor};
use crate::model::layout::Layout;

/// The unknown token's string.
pub const UNK: &str = "<unk>";

/// The files `gse synth` writes itself, which a processor file may not be.
const OWN_FILES: &[&str] = &[
    "config.json",
    "generation_config.json",
    "tokenizer.json",
    "tokenizer_config.json",
    "chat_template.jinja",
];

/// The vocabulary of a synthesized tokenizer: its size and special tokens.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Vocabulary {
    /// The config's vocabulary size: ids `0..size`.
    pub size: u64,
    /// Every special token, `<unk>` included, by id.
    pub specials: BTreeMap<u64, String>,
    /// The id of `<unk>`.
    pub unk: u64,
    /// The strings of the config's `bos_token_id`, `eos_token_id` and `pad_token_id`
    /// (the first section that holds one; the first id of a list).
    pub bos: Option<String>,
    pub eos: Option<String>,
    pub pad: Option<String>,
}

/// A token id the config holds at a token-id key.
struct Held<'a> {
    /// Where: `text_config.bos_token_id`.
    path: String,
    /// The key without its section: `bos_token_id`.
    key: &'a str,
    id: u64,
}

/// The token string a key gives when the processor names none: the key without its
/// `_token_id` / `_token_index` / `_id` / `_index` ending, in `<|…|>`.
fn generic_string(key: &str) -> String {
    let stem = ["_token_id", "_token_index", "_id", "_index"]
        .iter()
        .find_map(|s| key.strip_suffix(s))
        .unwrap_or(key);
    format!("<|{stem}|>")
}

/// Whether `s` is an ordinary word of the vocabulary (`t` and digits).
fn is_ordinary(s: &str) -> bool {
    s.strip_prefix('t')
        .is_some_and(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
}

fn at_path<'a>(cfg: &'a Json, path: &str) -> Option<&'a Json> {
    path.split('.').try_fold(cfg, |v, k| v.get(k))
}

impl Vocabulary {
    /// The vocabulary of `family`'s checkpoint with the written `config` (`layout`
    /// at the scale written); `None` for a family whose file names no token-id keys
    /// (`tiny.token_ids`), which gets no tokenizer.
    pub fn new(layout: &Layout, config: &Json) -> Result<Option<Vocabulary>, String> {
        let family = layout.family;
        let Some(ids) = &family.tiny.token_ids else {
            return Ok(None);
        };
        let size = match layout.int(&ids.vocab) {
            Some(v) if v >= 1 => v as u64,
            _ => {
                return Err(format!(
                    "family `{}`: `tiny.token_ids.vocab` names `{}`, which is not a positive integer variable",
                    family.name, ids.vocab
                ))
            }
        };
        let empty = Processor {
            class: String::new(),
            tokens: BTreeMap::new(),
            chat: BTreeMap::new(),
            files: Map::new(),
        };
        let processor = family.processor.as_ref().unwrap_or(&empty);
        check_processor(family, processor)?;

        // Every id a token-id key holds, in section then key order; ids outside the
        // vocabulary (a negative pad id, an id the config keeps from a larger
        // vocabulary) name no token.
        let mut held = Vec::new();
        for section in &ids.sections {
            for key in &ids.keys {
                let path = if section.is_empty() {
                    key.clone()
                } else {
                    format!("{section}.{key}")
                };
                let items = match at_path(config, &path) {
                    Some(Json::Array(a)) => a.clone(),
                    Some(v) => vec![v.clone()],
                    None => Vec::new(),
                };
                for id in items.iter().filter_map(Json::as_u64).filter(|&i| i < size) {
                    held.push(Held {
                        path: path.clone(),
                        key,
                        id,
                    });
                }
            }
        }

        // The processor's strings first (it looks them up), then the generic ones.
        let mut specials: BTreeMap<u64, String> = BTreeMap::new();
        let mut named: BTreeMap<u64, &str> = BTreeMap::new();
        for h in &held {
            let Some(s) = processor.tokens.get(h.key) else {
                continue;
            };
            match specials.get(&h.id) {
                Some(old) if old != s => {
                    return Err(format!(
                        "`{}` = {} is also `{}`, and the processor `{}` names that token `{old}` and this one `{s}`",
                        h.path, h.id, named[&h.id], processor.class
                    ))
                }
                Some(_) => {}
                None => {
                    if let Some((other, _)) = specials.iter().find(|(_, v)| *v == s) {
                        return Err(format!(
                            "`{}` = {} and `{}` = {other} are different ids, and the processor `{}` looks up one token `{s}`",
                            named[other], *other, h.path, processor.class
                        ));
                    }
                    specials.insert(h.id, s.clone());
                    named.insert(h.id, &h.path);
                }
            }
        }
        for h in &held {
            if specials.contains_key(&h.id) {
                continue;
            }
            let mut s = generic_string(h.key);
            if specials.values().any(|v| *v == s) {
                s = format!("{}_{}|>", s.trim_end_matches("|>"), h.id);
                if specials.values().any(|v| *v == s) {
                    return Err(format!(
                        "`{}` = {}: its token `{s}` is taken by another id",
                        h.path, h.id
                    ));
                }
            }
            specials.insert(h.id, s);
            named.insert(h.id, &h.path);
        }
        for (key, s) in &processor.tokens {
            if !held.iter().any(|h| h.key == key) {
                return Err(format!(
                    "the config holds no `{key}` inside the vocabulary of {size}, and the processor `{}` needs its token `{s}`",
                    processor.class
                ));
            }
        }
        let unk = (0..size)
            .find(|i| !specials.contains_key(i))
            .ok_or_else(|| {
                format!("every id of the vocabulary of {size} is a special token: none is left for `{UNK}`")
            })?;
        specials.insert(unk, UNK.to_string());
        let role = |key: &str| {
            held.iter()
                .find(|h| h.key == key)
                .map(|h| specials[&h.id].clone())
        };
        Ok(Some(Vocabulary {
            size,
            unk,
            bos: role("bos_token_id"),
            eos: role("eos_token_id"),
            pad: role("pad_token_id"),
            specials,
        }))
    }

    /// The string of token `id`.
    pub fn token(&self, id: u64) -> String {
        match self.specials.get(&id) {
            Some(s) => s.clone(),
            None => format!("t{id}"),
        }
    }

    /// `tokenizer.json` in the `tokenizers` library's format (as its
    /// `Tokenizer.save` writes a WordLevel model with a WhitespaceSplit pre-tokenizer).
    pub fn tokenizer_json(&self) -> Json {
        let added: Vec<Json> = self
            .specials
            .iter()
            .map(|(id, s)| {
                json!({"id": id, "content": s, "single_word": false, "lstrip": false,
                       "rstrip": false, "normalized": false, "special": true})
            })
            .collect();
        let vocab: Map<String, Json> = (0..self.size).map(|i| (self.token(i), i.into())).collect();
        json!({
            "version": "1.0",
            "truncation": null,
            "padding": null,
            "added_tokens": added,
            "normalizer": null,
            "pre_tokenizer": {"type": "WhitespaceSplit"},
            "post_processor": null,
            "decoder": null,
            "model": {"type": "WordLevel", "vocab": vocab, "unk_token": UNK},
        })
    }

    /// `tokenizer_config.json`: transformers' fast tokenizer over `tokenizer.json`,
    /// its role tokens, `model_max_length` (the config's `max_position_embeddings`,
    /// when it has one) and the processor class.
    pub fn tokenizer_config(&self, max_length: Option<u64>, processor: Option<&str>) -> Json {
        let mut o = Map::new();
        o.insert("tokenizer_class".into(), "PreTrainedTokenizerFast".into());
        for (name, v) in [
            ("bos_token", &self.bos),
            ("eos_token", &self.eos),
            ("pad_token", &self.pad),
        ] {
            if let Some(s) = v {
                o.insert(name.into(), s.clone().into());
            }
        }
        o.insert("unk_token".into(), UNK.into());
        if let Some(n) = max_length {
            o.insert("model_max_length".into(), n.into());
        }
        o.insert("clean_up_tokenization_spaces".into(), false.into());
        if let Some(c) = processor {
            o.insert("processor_class".into(), c.into());
        }
        Json::Object(o)
    }

    /// The chat template: each message is `BOS content EOS` (the tokens that exist),
    /// content a string or a list of parts; a text part is its text, a part of a type
    /// in `parts` its token strings, any other type an error. Roles are not rendered
    /// (the vocabulary has no words for them).
    pub fn chat_template(&self, parts: &[(String, String)]) -> String {
        let open = self.bos.as_ref().map_or(String::new(), |b| format!("{b} "));
        let close = self
            .eos
            .as_ref()
            .map_or(" ".to_string(), |e| format!(" {e} "));
        let mut t = String::from(
            "{#- written by gse synth: messages over the special tokens of a synthesized tokenizer -#}\n",
        );
        t += "{%- for message in messages -%}\n";
        t += &format!("{{{{- {} -}}}}\n", jinja_str(&open));
        t += "{%- if message['content'] is string -%}\n{{- message['content'] -}}\n";
        t += "{%- else -%}\n{%- for part in message['content'] -%}\n";
        t += "{%- if not loop.first -%}{{- ' ' -}}{%- endif -%}\n";
        t += "{%- if part['type'] == 'text' -%}\n{{- part['text'] -}}\n";
        for (kind, tokens) in parts {
            t += &format!(
                "{{%- elif part['type'] == {} -%}}\n{{{{- {} -}}}}\n",
                jinja_str(kind),
                jinja_str(tokens)
            );
        }
        t += "{%- else -%}\n{{- raise_exception('a synthesized tokenizer has no content part of type ' ~ part['type']) -}}\n";
        t += "{%- endif -%}\n{%- endfor -%}\n{%- endif -%}\n";
        t += &format!("{{{{- {} -}}}}\n", jinja_str(&close));
        t += "{%- endfor -%}\n";
        t += &format!(
            "{{%- if add_generation_prompt -%}}\n{{{{- {} -}}}}\n{{%- endif -%}}\n",
            jinja_str(&open)
        );
        t
    }
}

/// A Jinja string literal of `s`.
fn jinja_str(s: &str) -> String {
    format!("'{}'", s.replace('\\', "\\\\").replace('\'', "\\'"))
}

/// Refuses a processor entry that cannot describe a tokenizer: keys that are no
/// token-id keys, token strings that are no single special word or collide, file
/// names that are not plain JSON file names of their own.
fn check_processor(family: &Family, p: &Processor) -> Result<(), String> {
    let at = |what: &str| format!("family `{}`: `processor.{what}`", family.name);
    let keys: &[String] = family.tiny.token_ids.as_ref().map_or(&[], |t| &t.keys);
    let known = |k: &str| keys.iter().any(|x| x == k);
    for (key, s) in &p.tokens {
        if !known(key) {
            return Err(format!(
                "{} names `{key}`, which is not a key of `tiny.token_ids`",
                at("tokens")
            ));
        }
        if s.is_empty() || s.chars().any(char::is_whitespace) || s == UNK || is_ordinary(s) {
            return Err(format!(
                "{}: `{key}`'s token `{s}` must be one word that is neither `{UNK}` nor an ordinary `t<id>`",
                at("tokens")
            ));
        }
        if let Some((other, _)) = p.tokens.iter().find(|(k, v)| *v == s && *k != key) {
            return Err(format!(
                "{} gives `{key}` and `{other}` the same token `{s}`",
                at("tokens")
            ));
        }
    }
    for (kind, ks) in &p.chat {
        if ks.is_empty() {
            return Err(format!("{}: part `{kind}` names no keys", at("chat")));
        }
        if let Some(k) = ks.iter().find(|k| !known(k)) {
            return Err(format!(
                "{}: part `{kind}` names `{k}`, which is not a key of `tiny.token_ids`",
                at("chat")
            ));
        }
    }
    for name in p.files.keys() {
        let plain = !name.is_empty()
            && !name.starts_with('.')
            && !name.contains(['/', '\\'])
            && name.ends_with(".json");
        if !plain || OWN_FILES.contains(&name.as_str()) || name.ends_with(".safetensors.index.json")
        {
            return Err(format!(
                "{} names `{name}`: a processor file is a plain `.json` file name that gse synth does not write itself",
                at("files")
            ));
        }
    }
    Ok(())
}

/// `v` with every `"$(EXPR)"` string replaced by the expression's value in `scope`;
/// `path` names where `v` is, for errors.
fn fill(v: &Json, scope: &Scope, path: &str) -> Result<Json, String> {
    Ok(match v {
        Json::String(s) if s.starts_with("$(") => {
            let e = s
                .strip_prefix("$(")
                .and_then(|r| r.strip_suffix(')'))
                .ok_or_else(|| {
                    format!("`{path}`: `{s}` starts with `$(` but is not one `$(EXPR)`")
                })?;
            match Expr::parse(e)
                .and_then(|x| x.eval(scope))
                .map_err(|err| format!("`{path}`: {err}"))?
            {
                Value::Int(x) => x.into(),
                Value::Bool(b) => b.into(),
                Value::List(l) => l.into(),
            }
        }
        Json::Array(a) => a
            .iter()
            .enumerate()
            .map(|(i, x)| fill(x, scope, &format!("{path}[{i}]")))
            .collect::<Result<Vec<_>, _>>()?
            .into(),
        Json::Object(o) => {
            let mut out = Map::new();
            for (k, x) in o {
                out.insert(k.clone(), fill(x, scope, &format!("{path}.{k}"))?);
            }
            Json::Object(out)
        }
        other => other.clone(),
    })
}

fn pretty(v: &Json) -> String {
    let mut s = serde_json::to_string_pretty(v).unwrap_or_default();
    s.push('\n');
    s
}

/// The tokenizer and processor files of a checkpoint with the written `config`
/// (`layout` at the scale written): `(file name, text)`, in the order written. None
/// for a family with no token-id keys.
pub fn files(layout: &Layout, config: &Json) -> Result<Vec<(String, String)>, String> {
    let Some(vocab) = Vocabulary::new(layout, config)? else {
        return Ok(Vec::new());
    };
    let family = layout.family;
    let sections: &[String] = family.tiny.token_ids.as_ref().map_or(&[], |t| &t.sections);
    let max_length = sections.iter().find_map(|s| {
        let path = if s.is_empty() {
            "max_position_embeddings".to_string()
        } else {
            format!("{s}.max_position_embeddings")
        };
        at_path(config, &path).and_then(Json::as_u64)
    });
    let processor = family.processor.as_ref();
    // The token ids are those of the written config, which every key of a part holds
    // (`Vocabulary::new` refuses a processor token the config lacks; a part's keys
    // need not be processor tokens).
    let mut parts = Vec::new();
    for (kind, keys) in processor.map(|p| &p.chat).into_iter().flatten() {
        let mut s = String::new();
        for key in keys {
            let id = sections
                .iter()
                .map(|sec| {
                    if sec.is_empty() {
                        key.clone()
                    } else {
                        format!("{sec}.{key}")
                    }
                })
                .find_map(|p| at_path(config, &p).and_then(Json::as_u64))
                .filter(|&id| id < vocab.size)
                .ok_or_else(|| {
                    format!(
                        "the config holds no `{key}` inside the vocabulary of {}, and the chat template's `{kind}` part needs its token",
                        vocab.size
                    )
                })?;
            s += &vocab.token(id);
        }
        parts.push((kind.clone(), s));
    }
    let mut out = vec![
        (
            "tokenizer.json".to_string(),
            pretty(&vocab.tokenizer_json()),
        ),
        (
            "tokenizer_config.json".to_string(),
            pretty(&vocab.tokenizer_config(max_length, processor.map(|p| p.class.as_str()))),
        ),
        (
            "chat_template.jinja".to_string(),
            vocab.chat_template(&parts),
        ),
    ];
    if let Some(p) = processor {
        let scope = Scope {
            values: &layout.values,
            full: &layout.full,
        };
        for (name, v) in &p.files {
            let filled = fill(v, &scope, name)
                .map_err(|e| format!("family `{}`: `processor.files`: {e}", family.name))?;
            out.push((name.clone(), pretty(&filled)));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::family::{families, size};
    use crate::model::layout::Scale;

    fn written(name: &str, scale: Scale) -> (Layout, Json) {
        let (f, _, text) = size(name).unwrap();
        let cfg: Json = serde_json::from_str(text).unwrap();
        let l = Layout::new(f, &cfg, scale).unwrap();
        let cfg = match scale {
            Scale::Tiny => l.apply_to_config(&cfg),
            Scale::Full => cfg,
        };
        (l, cfg)
    }

    #[test]
    fn every_size_gets_its_files_at_both_scales() {
        for f in families() {
            for s in &f.sizes {
                for scale in [Scale::Full, Scale::Tiny] {
                    let (l, cfg) = written(&s.name, scale);
                    let files = files(&l, &cfg).unwrap_or_else(|e| panic!("{}: {e}", s.name));
                    let names: Vec<&str> = files.iter().map(|(n, _)| n.as_str()).collect();
                    assert_eq!(
                        &names[..3],
                        [
                            "tokenizer.json",
                            "tokenizer_config.json",
                            "chat_template.jinja"
                        ],
                        "{}",
                        s.name
                    );
                    let extra = f.processor.as_ref().map_or(0, |p| p.files.len());
                    assert_eq!(names.len(), 3 + extra, "{}", s.name);
                }
            }
        }
    }

    #[test]
    fn the_tiny_4b_vocabulary_by_hand() {
        // Tiny Qwen3-VL-4B: vocabulary 512, bos 219, eos 221 (text_config), vision
        // start/end 228/229, image/video 231/232 (formats/synth.md); 0 is free.
        let (l, cfg) = written("qwen3-vl-4b", Scale::Tiny);
        let v = Vocabulary::new(&l, &cfg).unwrap().unwrap();
        assert_eq!(v.size, 512);
        let want: BTreeMap<u64, String> = [
            (0, "<unk>"),
            (219, "<|bos|>"),
            (221, "<|eos|>"),
            (228, "<|vision_start|>"),
            (229, "<|vision_end|>"),
            (231, "<|image_pad|>"),
            (232, "<|video_pad|>"),
        ]
        .into_iter()
        .map(|(i, s)| (i, s.to_string()))
        .collect();
        assert_eq!(v.specials, want);
        assert_eq!(
            (v.bos.as_deref(), v.eos.as_deref(), v.pad.as_deref()),
            (Some("<|bos|>"), Some("<|eos|>"), None)
        );
        assert_eq!(v.token(17), "t17");
        let t = v.chat_template(&[(
            "image".into(),
            "<|vision_start|><|image_pad|><|vision_end|>".into(),
        )]);
        assert!(t.contains("{%- elif part['type'] == 'image' -%}\n{{- '<|vision_start|><|image_pad|><|vision_end|>' -}}"), "{t}");
        assert!(
            t.contains("{{- '<|bos|> ' -}}") && t.contains("{{- ' <|eos|> ' -}}"),
            "{t}"
        );
    }

    #[test]
    fn ids_out_of_the_vocabulary_and_shared_ids() {
        // SmolVLM2-500M's top-level pad id 128002 lies beyond its vocabulary (49280,
        // tiny 512): no token; `text_config.pad_token_id` 2 is the pad token.
        let (l, cfg) = written("smolvlm2-500m", Scale::Tiny);
        let v = Vocabulary::new(&l, &cfg).unwrap().unwrap();
        assert_eq!(v.pad.as_deref(), Some("<|pad|>"));
        assert_eq!(v.specials.get(&2).map(String::as_str), Some("<|pad|>"));
        assert!(v.specials.keys().all(|&i| i < 512));
        // The same key at two ids gets a second, numbered string.
        let (l, mut cfg) = written("qwen3-vl-4b", Scale::Tiny);
        cfg["bos_token_id"] = 7.into();
        let v = Vocabulary::new(&l, &cfg).unwrap().unwrap();
        assert_eq!(v.specials[&7], "<|bos|>");
        assert_eq!(v.specials[&219], "<|bos_219|>");
        assert_eq!(v.bos.as_deref(), Some("<|bos|>"));
        // Two processor tokens at one id cannot both be looked up.
        let (l, mut cfg) = written("qwen3-vl-4b", Scale::Tiny);
        cfg["video_token_id"] = cfg["image_token_id"].clone();
        let e = Vocabulary::new(&l, &cfg).unwrap_err();
        assert!(
            e.contains("`video_token_id` = 231 is also `image_token_id`"),
            "{e}"
        );
        // A processor token the config lacks.
        let (l, mut cfg) = written("qwen3-vl-4b", Scale::Tiny);
        cfg.as_object_mut().unwrap().remove("image_token_id");
        let e = Vocabulary::new(&l, &cfg).unwrap_err();
        assert!(
            e.contains("no `image_token_id`") && e.contains("<|image_pad|>"),
            "{e}"
        );
    }

    #[test]
    fn fill_replaces_whole_expression_strings_only() {
        let values: std::collections::HashMap<String, Value> = [
            ("patch".to_string(), Value::Int(16)),
            ("merge".to_string(), Value::Int(2)),
        ]
        .into();
        let scope = Scope {
            values: &values,
            full: &values,
        };
        let v =
            json!({"a": "$(patch * merge)", "b": ["x", "$(merge)"], "c": "$ (patch)", "d": 0.5});
        assert_eq!(
            fill(&v, &scope, "f.json").unwrap(),
            json!({"a": 32, "b": ["x", 2], "c": "$ (patch)", "d": 0.5})
        );
        let e = fill(&json!({"s": {"x": "$(patch) px"}}), &scope, "f.json").unwrap_err();
        assert!(
            e.contains("`f.json.s.x`") && e.contains("not one `$(EXPR)`"),
            "{e}"
        );
        let e = fill(&json!(["$(nope)"]), &scope, "f.json").unwrap_err();
        assert!(
            e.contains("`f.json[0]`") && e.contains("`nope` is not defined"),
            "{e}"
        );
    }

    #[test]
    fn bad_processor_entries_name_the_key() {
        let (f, _, _) = size("qwen3-vl-4b").unwrap();
        let p = |tokens: &[(&str, &str)], chat: &[(&str, &[&str])], file: &str| Processor {
            class: "P".into(),
            tokens: tokens
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
            chat: chat
                .iter()
                .map(|(k, v)| (k.to_string(), v.iter().map(|s| s.to_string()).collect()))
                .collect(),
            files: [(file.to_string(), json!({}))].into_iter().collect(),
        };
        let ok = "preprocessor_config.json";
        assert!(check_processor(f, &p(&[], &[], ok)).is_ok());
        let e = check_processor(f, &p(&[("nope_id", "<x>")], &[], ok)).unwrap_err();
        assert!(e.contains("`processor.tokens` names `nope_id`"), "{e}");
        let e = check_processor(f, &p(&[("image_token_id", "t5")], &[], ok)).unwrap_err();
        assert!(e.contains("`image_token_id`'s token `t5`"), "{e}");
        let e = check_processor(
            f,
            &p(
                &[("image_token_id", "<x>"), ("video_token_id", "<x>")],
                &[],
                ok,
            ),
        )
        .unwrap_err();
        assert!(e.contains("the same token `<x>`"), "{e}");
        let e = check_processor(f, &p(&[], &[("image", &["nope"])], ok)).unwrap_err();
        assert!(e.contains("part `image` names `nope`"), "{e}");
        for bad in ["tokenizer.json", "../x.json", "x.txt", ".x.json"] {
            let e = check_processor(f, &p(&[], &[], bad)).unwrap_err();
            assert!(e.contains(&format!("names `{bad}`")), "{e}");
        }
    }
}
