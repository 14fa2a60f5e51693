//! Hub ids (`Qwen/Qwen3-VL-4B-Instruct`): resolution in the local Hugging Face cache,
//! and downloads into it of what is missing ([`download`], over [`client`]).
//!
//! Cache root: `HF_HUB_CACHE`, else `HF_HOME/hub`, else `~/.cache/huggingface/hub`.
//! Layout (formats/hub-cache.md): `models--org--name/refs/<revision>` holds a commit
//! sha, and the files live in `models--org--name/snapshots/<sha>/`. A revision that is
//! itself a commit sha names its snapshot directly.
//!
//! A snapshot that already holds the weights a checkpoint needs is used without any
//! request; only a missing file sends gse to the network, and never in offline mode
//! (`--offline`, `HF_HUB_OFFLINE`).
//!
//! Containment: a ref is trusted only as a 40-hex commit hash, and the snapshot it
//! names must canonicalize to a path inside the cache root.

pub mod client;
pub mod download;
mod store;

use std::path::PathBuf;

use crate::error::{Error, Result};
use crate::io::file::is_regular;
use crate::io::index::{read_index, INDEX_FILE, SINGLE_FILE};
use crate::util::progress::Reporter;

/// How a hub id is opened: its revision, whether the network may be used, where
/// progress goes.
#[derive(Clone, Debug, Default)]
pub struct Options {
    /// Branch, tag or commit (default `main`).
    pub revision: Option<String>,
    /// Never touch the network (`--offline`); `HF_HUB_OFFLINE` counts too.
    pub offline: bool,
    pub reporter: Reporter,
}

impl Options {
    pub fn revision(&self) -> &str {
        self.revision.as_deref().unwrap_or("main")
    }
    /// `--offline` or `HF_HUB_OFFLINE`.
    pub fn is_offline(&self) -> bool {
        self.offline || client::offline_from_env()
    }
}

/// `models--org--name`: huggingface_hub's folder of a model repository.
pub fn folder_name(id: &str) -> String {
    format!("models--{}", id.replace('/', "--"))
}

/// The snapshot directory of `id`, downloading what a checkpoint needs when it is not
/// all in the cache yet (and the network may be used).
pub fn snapshot(id: &str, opts: &Options) -> Result<PathBuf> {
    let revision = opts.revision();
    check_ref_name(revision)?;
    let offline = opts.is_offline();
    match resolve(id, revision) {
        Ok(snap) if offline || has_weights(&snap)? => Ok(snap),
        Err(Error::HubMiss { .. }) if !offline => download::download(id, revision, opts),
        Ok(_) => download::download(id, revision, opts),
        Err(e) => Err(e),
    }
}

/// Whether `dir` holds the weights [`crate::io::checkpoint::Checkpoint`] reads: the
/// index and every shard it names, or `model.safetensors`.
fn has_weights(dir: &std::path::Path) -> Result<bool> {
    let index = dir.join(INDEX_FILE);
    if is_regular(&index)? {
        let index = read_index(&index)?;
        for shard in index.shard_order() {
            if !valid_revision(shard) || !is_regular(&dir.join(shard))? {
                return Ok(false);
            }
        }
        return Ok(true);
    }
    is_regular(&dir.join(SINGLE_FILE))
}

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

/// 40 lowercase or uppercase hex digits: a Git commit hash.
pub fn is_commit_hash(s: &str) -> bool {
    s.len() == 40 && s.bytes().all(|b| b.is_ascii_hexdigit())
}

/// A revision names a file under `refs/` (and a file name one under a snapshot):
/// relative, no `.`/`..`/empty components.
pub(crate) fn valid_revision(rev: &str) -> bool {
    !rev.is_empty()
        && !rev.starts_with('/')
        && !rev.contains('\\')
        && !rev.contains('\0')
        && rev
            .split('/')
            .all(|c| !c.is_empty() && c != "." && c != "..")
}

/// A revision must be a Git ref name or a commit hash before it names a file under
/// `refs/` or goes into a URL or a message: no control characters (a CR/LF would be
/// written into a ref file and echoed raw), no spaces or `~^:?*[\`, no `..` or `@{`,
/// no component starting with `.` or ending in `.lock` (git check-ref-format).
pub fn check_ref_name(rev: &str) -> Result<()> {
    let bad = |why: &str| {
        Err(Error::Usage(format!(
            "`--revision {}` is not a branch, tag or commit name: {why}",
            rev.escape_debug()
        )))
    };
    if rev.is_empty() || rev.len() > 255 {
        return bad("it must be 1 to 255 characters");
    }
    if let Some(c) = rev
        .chars()
        .find(|c| c.is_control() || c.is_whitespace() || "~^:?*[\\".contains(*c))
    {
        return bad(&format!("it holds `{}`", c.escape_debug()));
    }
    if rev.contains("..") || rev.contains("@{") || rev.contains("//") {
        return bad("it holds `..`, `@{` or `//`");
    }
    if rev.starts_with('/') || rev.ends_with('/') || rev.ends_with('.') {
        return bad("it starts or ends with `/`, or ends with `.`");
    }
    if rev
        .split('/')
        .any(|c| c.starts_with('.') || c.ends_with(".lock"))
    {
        return bad("a component starts with `.` or ends with `.lock`");
    }
    Ok(())
}

/// The snapshot directory of `id` at `revision`.
///
/// `refs/<revision>` must hold a 40-hex commit hash (a trailing newline is allowed),
/// or the revision must itself be one; the snapshot must resolve, symlinks followed,
/// to a directory inside the cache root. A ref that names anything else is an error:
/// it must never lead gse to read a directory outside the cache.
pub fn resolve(id: &str, revision: &str) -> Result<PathBuf> {
    let root = cache_root();
    let repo_dir = root.join(folder_name(id));
    let ref_file = repo_dir.join("refs").join(revision);
    if !valid_revision(revision) {
        return Err(Error::BadRef {
            path: ref_file,
            reason: format!("revision `{revision}` is not a ref name or commit hash"),
        });
    }
    let sha = if crate::io::file::is_regular(&ref_file)? {
        let text = crate::io::file::read_text_capped(&ref_file, crate::io::file::REF_CAP)?;
        let sha = text.trim();
        if !is_commit_hash(sha) {
            let shown: String = sha.chars().take(80).collect();
            return Err(Error::BadRef {
                path: ref_file,
                reason: format!("it holds `{shown}`, not a 40-hex commit hash"),
            });
        }
        sha.to_string()
    } else if is_commit_hash(revision) {
        // The hub names commits in lowercase, and so does the snapshot directory.
        revision.to_ascii_lowercase()
    } else {
        return Err(Error::HubMiss {
            id: id.to_string(),
            revision: revision.to_string(),
            looked: ref_file,
        });
    };
    let snapshot = repo_dir.join("snapshots").join(&sha);
    if !snapshot.is_dir() {
        return Err(Error::HubMiss {
            id: id.to_string(),
            revision: revision.to_string(),
            looked: snapshot,
        });
    }
    let canon_root = std::fs::canonicalize(&root).map_err(|e| Error::io("resolve", &root, e))?;
    let canon = std::fs::canonicalize(&snapshot).map_err(|e| Error::io("resolve", &snapshot, e))?;
    if !canon.starts_with(&canon_root) {
        return Err(Error::BadRef {
            path: snapshot,
            reason: format!(
                "the snapshot resolves to `{}`, outside the cache `{}`",
                canon.display(),
                canon_root.display()
            ),
        });
    }
    Ok(snapshot)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hub_id_shapes() {
        assert!(looks_like_hub_id("Qwen/Qwen3-VL-4B-Instruct"));
        for ok in ["main", "v1.0", "refs/pr/1", &"a".repeat(40)] {
            assert!(check_ref_name(ok).is_ok(), "{ok}");
        }
        for bad in [
            "main\r\nx",
            "a b",
            "a..b",
            "a/.x",
            "x.lock",
            "a~1",
            "/a",
            "a/",
            "",
        ] {
            let e = check_ref_name(bad).unwrap_err().to_string();
            assert!(!e.contains('\n') && !e.contains('\r'), "{e:?}");
        }
        assert!(!looks_like_hub_id("./model"));
        assert!(!looks_like_hub_id("a/b/c"));
        assert!(!looks_like_hub_id("model.safetensors"));
        assert!(!looks_like_hub_id("../x"));
    }

    #[test]
    fn revisions_and_hashes() {
        assert!(is_commit_hash(&"ab".repeat(20)));
        assert!(!is_commit_hash("../../../../etc"));
        assert!(valid_revision("main") && valid_revision("refs/pr/1"));
        for bad in ["", "..", "../x", "a/../b", "/abs", "a//b", "./a"] {
            assert!(!valid_revision(bad), "{bad}");
        }
    }
}
