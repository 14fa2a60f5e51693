//! The files of a safetensors checkpoint directory as Hugging Face writes them: the
//! single-file name, the shard index `model.safetensors.index.json` and its parser.
//! Both the checkpoint reader ([`crate::io::checkpoint`]) and the hub downloader
//! ([`crate::io::hub`]) read indexes through here, so neither depends on the other
//! for it.
//!
//! The parser keeps what later stages rely on: every `weight_map` value is a plain
//! file name inside the directory, no tensor is listed twice (serde would keep the
//! last of two equal keys silently), the map is not empty.

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{Error, Result};

pub const INDEX_FILE: &str = "model.safetensors.index.json";
pub const SINGLE_FILE: &str = "model.safetensors";

/// The first bytes of a Git LFS pointer file (a clone without `git lfs pull`).
pub(crate) const LFS_MAGIC: &[u8] = b"version https://git-lfs.github.com/spec/";

/// A parsed `model.safetensors.index.json`.
pub struct Index {
    pub weight_map: BTreeMap<String, String>,
    pub metadata: serde_json::Map<String, serde_json::Value>,
    order: Vec<String>,
}

impl Index {
    /// Shard file names in first-appearance order of the (sorted) weight map, which for
    /// HF's `model-0000k-of-0000n` names is shard-number order.
    pub fn shard_order(&self) -> &[String] {
        &self.order
    }
}

pub fn read_index(path: &Path) -> Result<Index> {
    let bad = |reason: String| Error::BadIndex {
        path: path.to_path_buf(),
        reason,
    };
    let text = crate::io::file::read_capped(path, crate::io::file::INDEX_CAP)?;
    if text.starts_with(LFS_MAGIC) {
        return Err(Error::LfsPointer {
            path: path.to_path_buf(),
        });
    }
    // Parse weight_map by hand from the raw JSON so that a key given twice is caught
    // (serde_json would silently keep the last one).
    let v: serde_json::Value =
        serde_json::from_slice(&text).map_err(|e| bad(format!("invalid JSON: {e}")))?;
    let obj = v
        .as_object()
        .ok_or_else(|| bad("not a JSON object".into()))?;
    let wm = obj
        .get("weight_map")
        .and_then(|w| w.as_object())
        .ok_or_else(|| bad("no `weight_map` object".into()))?;
    let mut weight_map = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    for (k, f) in wm {
        let f = f
            .as_str()
            .ok_or_else(|| bad(format!("`weight_map` entry `{k}` is not a file name")))?;
        if f.contains('/') || f.contains('\\') || f == ".." {
            return Err(bad(format!(
                "`weight_map` entry `{k}` names `{f}` outside the directory"
            )));
        }
        if !order.iter().any(|o| o == f) {
            order.push(f.to_string());
        }
        weight_map.insert(k.clone(), f.to_string());
    }
    if wm.is_empty() {
        return Err(bad(
            "`weight_map` is empty: it names no tensor and no shard".into(),
        ));
    }
    if let Some(dup) = duplicate_key_in(&text, wm.len()) {
        return Err(bad(format!("tensor `{dup}` appears twice in `weight_map`")));
    }
    order.sort();
    let metadata = obj
        .get("metadata")
        .and_then(|m| m.as_object())
        .cloned()
        .unwrap_or_default();
    Ok(Index {
        weight_map,
        metadata,
        order,
    })
}

/// The keys of a JSON object in document order, repeats included (serde_json's own
/// maps keep only the last of two equal keys).
pub(crate) struct JsonKeys(pub(crate) Vec<String>);

impl<'de> serde::Deserialize<'de> for JsonKeys {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        use serde::de::{MapAccess, Visitor};
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = JsonKeys;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a map")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut m: A,
            ) -> std::result::Result<JsonKeys, A::Error> {
                let mut keys = Vec::new();
                while let Some((k, _)) = m.next_entry::<String, serde::de::IgnoredAny>()? {
                    keys.push(k);
                }
                Ok(JsonKeys(keys))
            }
        }
        d.deserialize_map(V)
    }
}

pub(crate) fn first_repeat(keys: Vec<String>) -> Option<String> {
    let mut seen = std::collections::HashSet::new();
    keys.into_iter().find(|k| !seen.insert(k.clone()))
}

/// Finds a key repeated inside the `weight_map` object of raw index JSON.
fn duplicate_key_in(text: &[u8], unique: usize) -> Option<String> {
    #[derive(serde::Deserialize)]
    struct Top {
        weight_map: JsonKeys,
    }
    let top: Top = serde_json::from_slice(text).ok()?;
    if top.weight_map.0.len() == unique {
        return None;
    }
    first_repeat(top.weight_map.0)
}
