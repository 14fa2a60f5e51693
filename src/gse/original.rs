//! The record of an adapter-only directory's original checkpoint (`gse init
//! --no-base`, formats/gse-adapter.md "Adapter-only directories"): what
//! `adapter_config.json` keeps under `original`, and the hash of one tensor.

use serde::{Deserialize, Serialize};

use crate::io::checkpoint::{Checkpoint, TensorInfo};

/// The checkpoint an adapter without `base/` was initialized from
/// (formats/gse-adapter.md, "Adapter-only directories").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OriginalRecord {
    /// A hub id, or the absolute path of a directory or `.safetensors` file.
    pub source: String,
    /// The commit a hub id resolved to; `None` for a path.
    pub revision: Option<String>,
    /// The hash of `tensors`: always [`HASH`].
    pub hash: String,
    /// Targets that init planned but kept unchanged (σ₁ too small): like the targets,
    /// they are stored in the base dtype.
    pub skipped: Vec<String>,
    /// Hash of every tensor's stored bytes (little-endian, as in the file), by tensor
    /// name, in storage order: 64 hex digits each.
    pub tensors: serde_json::Map<String, serde_json::Value>,
    /// Hash of the `adapter_model.safetensors` init wrote (the initial factors, which
    /// define `W̃0`): a trained directory's `init_adapter_model.safetensors` must match.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_adapter: Option<String>,
}

impl OriginalRecord {
    /// The record of an original named `source` (at `revision`), before its tensors
    /// are hashed: the init's writer fills `tensors` and `skipped` as it streams.
    pub fn new(source: String, revision: Option<String>) -> OriginalRecord {
        OriginalRecord {
            source,
            revision,
            hash: HASH.into(),
            skipped: Vec::new(),
            tensors: Default::default(),
            init_adapter: None,
        }
    }
}

/// The hash an [`OriginalRecord`] uses.
pub const HASH: &str = "blake3";

/// BLAKE3 of tensor `t`'s stored bytes, as 64 lowercase hex digits: what
/// `original.tensors` records. Hashed 64 MiB at a time, each chunk unmapped once read
/// (the 778 MB embedding of a 4B is never mapped whole) but left in the page cache:
/// the caller reads the tensor again and releases it.
pub fn tensor_hash(ck: &Checkpoint, t: &TensorInfo) -> String {
    let raw = ck.bytes(t);
    let mut hasher = blake3::Hasher::new();
    for start in (0..raw.len()).step_by(crate::io::pages::CHUNK) {
        let end = (start + crate::io::pages::CHUNK).min(raw.len());
        hasher.update(&raw[start..end]);
        ck.unmap_range(t, start..end);
    }
    hasher.finalize().to_hex().to_string()
}

/// BLAKE3 of a whole regular file, read 64 KiB at a time, as 64 lowercase hex digits.
pub fn file_hash(path: &std::path::Path) -> crate::error::Result<String> {
    use crate::error::IoContext;
    let mut f = crate::io::file::open_regular(path)?;
    let mut hasher = blake3::Hasher::new();
    // `update_reader`'s buffer is wide enough for BLAKE3's AVX-512 path; `io::copy`'s
    // 8 KiB was not (the crate's documentation).
    hasher.update_reader(&mut f).at("read", path)?;
    Ok(hasher.finalize().to_hex().to_string())
}
