//! Offline resolution of hub ids (`Qwen/Qwen3-VL-4B-Instruct`) in the local Hugging
//! Face cache, through hf-hub's synchronous `Cache` API.
//!
//! Cache root: `HF_HUB_CACHE`, else `HF_HOME/hub`, else `~/.cache/huggingface/hub`.
//! Layout: `models--org--name/refs/<revision>` holds a commit sha, and the files live
//! in `models--org--name/snapshots/<sha>/`. A revision that is itself a commit sha
//! names its snapshot directly. gse never downloads anything.

use std::path::PathBuf;

use hf_hub::{Cache, Repo, RepoType};

use crate::error::{Error, Result};

/// `org/name` with no path separators beyond the one slash and no leading dot.
pub fn looks_like_hub_id(s: &str) -> bool {
    let mut parts = s.split('/');
    match (parts.next(), parts.next(), parts.next()) {
        (Some(org), Some(name), None) => {
            let ok = |p: &str| {
                !p.is_empty()
                    && !p.starts_with('.')
                    && p.chars()
                        .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
            };
            ok(org) && ok(name)
        }
        _ => false,
    }
}

pub fn cache_root() -> PathBuf {
    if let Some(p) = std::env::var_os("HF_HUB_CACHE").filter(|p| !p.is_empty()) {
        return PathBuf::from(p);
    }
    if let Some(p) = std::env::var_os("HF_HOME").filter(|p| !p.is_empty()) {
        return PathBuf::from(p).join("hub");
    }
    let home = std::env::var_os("HOME")
        .map(PathBuf::from)
        .unwrap_or_default();
    home.join(".cache").join("huggingface").join("hub")
}

/// The snapshot directory of `id` at `revision`.
pub fn resolve(id: &str, revision: &str) -> Result<PathBuf> {
    let root = cache_root();
    let repo = Repo::with_revision(id.to_string(), RepoType::Model, revision.to_string());
    let repo_dir = root.join(repo.folder_name());
    let cache = Cache::new(root.clone()).repo(repo);
    // hf-hub finds files through refs/<revision>; every HF checkpoint directory has a config.json
    // or one of the weight files.
    for probe in [
        "config.json",
        crate::io::checkpoint::INDEX_FILE,
        crate::io::checkpoint::SINGLE_FILE,
    ] {
        if let Some(p) = cache.get(probe) {
            if let Some(dir) = p.parent() {
                return Ok(dir.to_path_buf());
            }
        }
    }
    // A commit sha as revision, or a ref file with a trailing newline.
    let ref_file = repo_dir.join("refs").join(revision);
    let sha = std::fs::read_to_string(&ref_file)
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| revision.to_string());
    let snapshot = repo_dir.join("snapshots").join(&sha);
    if snapshot.is_dir() {
        return Ok(snapshot);
    }
    Err(Error::HubMiss {
        id: id.to_string(),
        revision: revision.to_string(),
        looked: if ref_file.is_file() {
            snapshot
        } else {
            ref_file
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hub_id_shapes() {
        assert!(looks_like_hub_id("Qwen/Qwen3-VL-4B-Instruct"));
        assert!(!looks_like_hub_id("./model"));
        assert!(!looks_like_hub_id("a/b/c"));
        assert!(!looks_like_hub_id("model.safetensors"));
        assert!(!looks_like_hub_id("../x"));
    }
}
