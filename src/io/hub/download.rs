//! Downloads of what a checkpoint needs from the hub into the standard cache layout
//! (formats/hub-cache.md), so that transformers and `huggingface-cli` see the same
//! files and later runs make no request.
//!
//! One run resolves the revision to one commit (the model info's `sha`, checked
//! against every file's `X-Repo-Commit`) and fetches, of that commit's files:
//! `config.json`, the index and the shards it names (or `model.safetensors`), the
//! top-level files a model directory's writers carry (tokenizer, processor, chat
//! template…, not other weight formats) and the module folders `modules.json` names.
//! Files already in the snapshot are not asked for.
//!
//! A file is written as `blobs/<etag>.incomplete` (huggingface_hub's name: either
//! tool resumes the other's partial file with a `Range` request), under
//! huggingface_hub's lock `.locks/models--org--name/<etag>.lock`; it becomes
//! `blobs/<etag>` only once its size, and for LFS files its sha256 (`X-Linked-Etag`),
//! match, by a rename that never replaces an existing blob. The snapshot entry is a
//! relative symlink to the blob; `refs/<revision>` is written last, atomically.
//! Nothing gse did not create is deleted: a corrupted partial file is removed only
//! when this run created it.

use std::collections::BTreeSet;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::client::{Client, Target};
use super::store::{
    check_space, link, lock, open_part, real_dir, rename_noreplace, write_error, write_ref,
};
use super::{cache_root, folder_name, is_commit_hash, valid_revision, Options};
use crate::error::{Error, IoContext, Result};
use crate::io::file::is_regular;
use crate::io::index::{read_index, INDEX_FILE, SINGLE_FILE};

/// Connection losses tolerated per file in one run; each retry resumes with `Range`.
const ATTEMPTS: usize = 4;

/// The most shard files an index may name for a download (no published model uses
/// more than a few hundred); each costs two requests.
pub const MAX_INDEX_FILES: usize = 2048;

/// The largest file size a hub may announce (1 TiB; the largest published shards are
/// tens of GB). More is an error naming the file, not a request for that much space.
pub const MAX_FILE_BYTES: u64 = 1 << 40;

/// The slowest transfer a download accepts: at least this many bytes in every
/// [`RateFloor::window`] of a file's body, else the attempt counts as a lost
/// connection (resumed, then failed naming the file). A broken proxy that dribbles a
/// byte every few seconds never trips the per-read timeout; this ends it.
/// `GSE_HUB_MIN_RATE` (bytes per second, default 10,240; 0 turns it off) and
/// `GSE_HUB_RATE_WINDOW` (seconds, default 60) set it (formats/hub-cache.md).
#[derive(Clone, Copy, Debug)]
struct RateFloor {
    bytes_per_sec: u64,
    window: std::time::Duration,
}

impl RateFloor {
    fn from_env() -> RateFloor {
        let num = |k: &str, d: u64| {
            std::env::var(k)
                .ok()
                .and_then(|v| v.trim().parse::<u64>().ok())
                .unwrap_or(d)
        };
        RateFloor {
            bytes_per_sec: num("GSE_HUB_MIN_RATE", 10 << 10),
            window: std::time::Duration::from_secs(num("GSE_HUB_RATE_WINDOW", 60).max(1)),
        }
    }
}

/// Extensions of weight formats gse neither reads nor writes: never downloaded.
const OTHER_WEIGHTS: &[&str] = &[
    ".bin",
    ".pt",
    ".pth",
    ".ckpt",
    ".h5",
    ".msgpack",
    ".onnx",
    ".onnx_data",
    ".gguf",
    ".ot",
    ".tflite",
    ".npz",
    ".pkl",
    ".mlmodel",
    ".safetensors",
];

/// Whether a top-level repository file is one a model directory's writers carry.
pub fn is_carried(name: &str) -> bool {
    !name.contains('/')
        && !name.starts_with('.')
        && name != INDEX_FILE
        && !OTHER_WEIGHTS.iter().any(|ext| name.ends_with(ext))
}

/// Downloads into the cache what a checkpoint of `id` at `revision` needs, and
/// returns its snapshot directory.
pub fn download(id: &str, revision: &str, opts: &Options) -> Result<PathBuf> {
    let client = Client::from_env()?;
    let info = client.model_info(id, revision)?;
    let info_url = format!("{}/api/models/{id}/revision/{revision}", client.endpoint);
    let bad = |reason: String| Error::HubBadResponse {
        url: info_url.clone(),
        reason,
    };
    let commit = info
        .get("sha")
        .and_then(|v| v.as_str())
        .filter(|s| is_commit_hash(s))
        .ok_or_else(|| bad("no 40-hex commit `sha`".into()))?
        .to_ascii_lowercase();
    let files: BTreeSet<String> = info
        .get("siblings")
        .and_then(|v| v.as_array())
        .ok_or_else(|| bad("no `siblings` list".into()))?
        .iter()
        .filter_map(|s| s.get("rfilename").and_then(|n| n.as_str()))
        // A name that would leave the snapshot is never written.
        .filter(|n| valid_revision(n))
        .map(str::to_string)
        .collect();

    let root = cache_root();
    let folder = folder_name(id);
    let repo_dir = root.join(&folder);
    // Created with its first file: a failed lookup leaves no empty snapshot.
    let snapshot = repo_dir.join("snapshots").join(&commit);
    // Every folder the download writes into must be a real directory: checked (and
    // created) before anything is fetched, and again where each file goes.
    for dir in [
        root.join(".locks"),
        repo_dir.clone(),
        repo_dir.join("snapshots"),
    ] {
        real_dir(&root, &dir)?;
    }
    if std::fs::symlink_metadata(&snapshot).is_ok() {
        real_dir(&root, &snapshot)?;
    }
    let dl = Downloader {
        root: &root,
        client: &client,
        id,
        commit: &commit,
        locks: root.join(".locks").join(&folder),
        blobs: repo_dir.join("blobs"),
        snapshot: snapshot.clone(),
        opts,
    };
    opts.reporter.info(&format!(
        "fetching `{id}` (revision `{revision}`, commit {commit}) from {} into `{}`",
        client.endpoint,
        snapshot.display()
    ));

    if files.contains("config.json") {
        dl.ensure("config.json")?;
    }
    let shards: Vec<String> = if files.contains(INDEX_FILE) {
        dl.ensure(INDEX_FILE)?;
        let index_path = snapshot.join(INDEX_FILE);
        let index = read_index(&index_path)?;
        if index.shard_order().len() > MAX_INDEX_FILES {
            return Err(Error::BadIndex {
                path: index_path,
                reason: format!(
                    "it names {} shard files, more than the {MAX_INDEX_FILES} gse downloads",
                    index.shard_order().len()
                ),
            });
        }
        for shard in index.shard_order() {
            if !valid_revision(shard) {
                return Err(Error::BadIndex {
                    path: index_path,
                    reason: format!("shard name `{shard}` leaves the model directory"),
                });
            }
        }
        index.shard_order().to_vec()
    } else if files.contains(SINGLE_FILE) {
        vec![SINGLE_FILE.to_string()]
    } else {
        return Err(Error::HubNoWeights {
            id: id.to_string(),
            revision: revision.to_string(),
        });
    };
    for name in files.iter().filter(|n| is_carried(n)) {
        dl.ensure(name)?;
    }
    if files.contains("modules.json") {
        for folder in module_folders(&snapshot.join("modules.json"))? {
            let prefix = format!("{folder}/");
            for name in files.iter().filter(|n| n.starts_with(&prefix)) {
                dl.ensure(name)?;
            }
        }
    }
    for shard in &shards {
        dl.ensure(shard)?;
    }
    if revision != commit && !revision.eq_ignore_ascii_case(&commit) {
        write_ref(&root, &repo_dir, revision, &commit)?;
    }
    Ok(snapshot)
}

/// The `path` entries of a `modules.json` that stay inside the model directory.
fn module_folders(path: &Path) -> Result<Vec<String>> {
    let text = crate::io::file::read_text_capped(path, crate::io::file::JSON_CAP)?;
    let Ok(serde_json::Value::Array(items)) = serde_json::from_str(&text) else {
        return Ok(Vec::new());
    };
    Ok(items
        .iter()
        .filter_map(|m| m.get("path").and_then(|p| p.as_str()))
        .filter(|p| valid_revision(p))
        .map(str::to_string)
        .collect())
}

/// A file's metadata from its `HEAD`.
struct Meta {
    etag: String,
    size: u64,
    /// The LFS sha256 (`X-Linked-Etag`), for files stored in LFS.
    sha256: Option<String>,
}

struct Downloader<'a> {
    /// The cache root: every folder below it is checked ([`real_dir`]).
    root: &'a Path,
    client: &'a Client,
    id: &'a str,
    commit: &'a str,
    locks: PathBuf,
    blobs: PathBuf,
    snapshot: PathBuf,
    opts: &'a Options,
}

impl Downloader<'_> {
    fn target<'f>(&'f self, file: &'f str) -> Target<'f> {
        Target {
            id: self.id,
            revision: self.commit,
            file: Some(file),
        }
    }

    /// `file` in the snapshot: already there, or downloaded (or its blob linked).
    fn ensure(&self, file: &str) -> Result<()> {
        let entry = self.snapshot.join(file);
        if is_regular(&entry)? {
            return Ok(());
        }
        let target = self.target(file);
        let meta = self.meta(&target)?;
        let blob = self.blobs.join(&meta.etag);
        if !is_regular(&blob)? {
            real_dir(self.root, &self.blobs)?;
            real_dir(self.root, &self.locks)?;
            let _lock = lock(&self.locks, &meta.etag)?;
            // Another process may have finished it while this one waited.
            if !is_regular(&blob)? {
                self.fetch(&target, &meta, &blob)?;
            }
        }
        link(self.root, &self.snapshot, file, &meta.etag)
    }

    fn meta(&self, target: &Target) -> Result<Meta> {
        let reply = self.client.head_file(target)?;
        let bad = |reason: &str| Error::HubBadResponse {
            url: reply.url.clone(),
            reason: reason.to_string(),
        };
        if let Some(c) = reply.header("x-repo-commit") {
            if !c.trim().eq_ignore_ascii_case(self.commit) {
                return Err(bad(&format!(
                    "the file is served from commit `{}`, not `{}`",
                    c.trim(),
                    self.commit
                )));
            }
        }
        let sha256 = reply
            .etag("x-linked-etag")
            .filter(|e| e.len() == 64 && e.bytes().all(|b| b.is_ascii_hexdigit()))
            .map(|e| e.to_ascii_lowercase());
        let etag = sha256
            .clone()
            .or_else(|| reply.etag("etag"))
            .ok_or_else(|| bad("no ETag"))?;
        if etag.len() > 128
            || !etag
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        {
            return Err(bad("an ETag that is not a plain hash"));
        }
        let size = reply
            .number("x-linked-size")
            .or_else(|| reply.number("content-length"))
            .ok_or_else(|| bad("no size (X-Linked-Size or Content-Length)"))?;
        if size > MAX_FILE_BYTES {
            return Err(bad(&format!(
                "it announces {size} bytes for `{}`, more than any model file gse downloads ({MAX_FILE_BYTES} bytes, 1 TiB)",
                target.file.unwrap_or_default()
            )));
        }
        Ok(Meta { etag, size, sha256 })
    }

    /// Downloads the blob `blob` through `<blob>.incomplete`, resuming a partial file.
    fn fetch(&self, target: &Target, meta: &Meta, blob: &Path) -> Result<()> {
        let file = target.file.unwrap_or_default();
        let part = blob.with_file_name(format!("{}.incomplete", meta.etag));
        let (mut out, created) = open_part(&part)?;
        let mut done = out.metadata().at("stat", &part)?.len();
        if done > meta.size {
            return Err(Error::HubBadResponse {
                url: part.display().to_string(),
                reason: format!(
                    "the partial file holds {done} bytes, more than the {} of `{file}`; remove it to download again",
                    meta.size
                ),
            });
        }
        let mut hasher = Sha256::new();
        if meta.sha256.is_some() && done > 0 {
            let mut prefix = crate::io::file::open_regular(&part)?;
            let n = std::io::copy(&mut (&mut prefix).take(done), &mut hasher).at("read", &part)?;
            if n != done {
                return Err(Error::io(
                    "read",
                    &part,
                    std::io::Error::from(std::io::ErrorKind::UnexpectedEof),
                ));
            }
        }
        out.seek(SeekFrom::End(0)).at("seek", &part)?;
        check_space(&part, meta.size - done)?;

        let bar = self.opts.reporter.bytes_bar(meta.size, short(file));
        bar.set_position(done);
        let url = format!(
            "{}/{}/resolve/{}/{}",
            self.client.endpoint,
            self.id,
            self.commit,
            super::client::quote(file, true)
        );
        let mut buf = vec![0u8; 1 << 20];
        let floor = RateFloor::from_env();
        let mut attempt = 0;
        while done < meta.size {
            attempt += 1;
            let interrupted = |done: u64, reason: String| Error::HubInterrupted {
                file: file.to_string(),
                path: part.clone(),
                done,
                size: meta.size,
                reason,
            };
            let reply = match self.client.get_file(&url, done, target) {
                Ok(r) => r,
                Err(Error::HubUnreachable { reason, .. }) if attempt < ATTEMPTS => {
                    self.opts
                        .reporter
                        .debug(&format!("retrying `{file}`: {reason}"));
                    continue;
                }
                Err(Error::HubUnreachable { reason, .. }) => return Err(interrupted(done, reason)),
                Err(e) => return Err(e),
            };
            match reply.status {
                206 => {
                    let range = reply.header("content-range").unwrap_or_default();
                    if !range.starts_with(&format!("bytes {done}-")) {
                        return Err(Error::HubBadResponse {
                            url: reply.url.clone(),
                            reason: format!(
                                "asked for bytes {done}- and got `Content-Range: {range}`"
                            ),
                        });
                    }
                }
                200 if done > 0 => {
                    // The server ignored the range: start over.
                    out.set_len(0).at("truncate", &part)?;
                    out.seek(SeekFrom::Start(0)).at("seek", &part)?;
                    hasher = Sha256::new();
                    done = 0;
                    bar.set_position(0);
                }
                200 => {}
                status => {
                    return Err(Error::HubStatus {
                        url: reply.url.clone(),
                        status,
                        message: format!("asked for bytes {done}- of {}", meta.size),
                    })
                }
            }
            let mut body = reply.body.into_reader();
            // Bytes received since the current rate window began.
            let (mut since, mut got) = (std::time::Instant::now(), 0u64);
            let failure = loop {
                match body.read(&mut buf) {
                    Ok(0) => break None,
                    Ok(n) => {
                        got += n as u64;
                        if since.elapsed() >= floor.window {
                            let want = floor.bytes_per_sec * floor.window.as_secs();
                            if got < want {
                                break Some(format!(
                                    "{got} bytes in {} s, below the minimum of {} bytes per second (GSE_HUB_MIN_RATE)",
                                    since.elapsed().as_secs(),
                                    floor.bytes_per_sec
                                ));
                            }
                            (since, got) = (std::time::Instant::now(), 0);
                        }
                        if done + n as u64 > meta.size {
                            return Err(Error::HubBadResponse {
                                url: url.clone(),
                                reason: format!("more than the {} bytes announced", meta.size),
                            });
                        }
                        out.write_all(&buf[..n])
                            .map_err(|e| write_error(&part, e, meta.size - done))?;
                        if meta.sha256.is_some() {
                            hasher.update(&buf[..n]);
                        }
                        done += n as u64;
                        bar.set_position(done);
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(e) => break Some(e.to_string()),
                }
            };
            if done < meta.size {
                let reason = failure.unwrap_or_else(|| "the connection closed early".into());
                if attempt >= ATTEMPTS {
                    return Err(interrupted(done, reason));
                }
                self.opts
                    .reporter
                    .debug(&format!("resuming `{file}` at byte {done}: {reason}"));
            }
        }
        out.sync_all()
            .map_err(|e| write_error(&part, e, meta.size - done))?;
        drop(out);
        bar.finish_and_clear();
        if let Some(expected) = &meta.sha256 {
            let actual = hex(&hasher.finalize());
            if &actual != expected {
                if created {
                    std::fs::remove_file(&part).at("remove", &part)?;
                }
                return Err(Error::HashMismatch {
                    file: file.to_string(),
                    path: part,
                    expected: expected.clone(),
                    actual,
                    kept: !created,
                });
            }
        }
        rename_noreplace(&part, blob)
    }
}

/// The last path component, for a progress bar's label.
fn short(file: &str) -> &str {
    file.rsplit('/').next().unwrap_or(file)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn carried_files_are_the_small_top_level_ones() {
        for yes in [
            "config.json",
            "tokenizer.json",
            "chat_template.json",
            "README.md",
            "generation_config.json",
            "modules.json",
        ] {
            assert!(is_carried(yes), "{yes}");
        }
        for no in [
            INDEX_FILE,
            "model-00001-of-00002.safetensors",
            "pytorch_model.bin",
            "onnx/model.onnx",
            "1_Pooling/config.json",
            ".gitattributes",
            "model.gguf",
        ] {
            assert!(!is_carried(no), "{no}");
        }
    }
}
