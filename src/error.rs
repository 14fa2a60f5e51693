//! The library's error type.
//!
//! Every variant that concerns a file carries its `path`, and every variant that
//! concerns a tensor carries its name, so that a message always says where the
//! problem is. Messages follow the house style: lowercase, no trailing period,
//! names in backticks; hints are separate (see [`Error::hint`]).

use std::path::{Path, PathBuf};

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("cannot {action} `{path}`")]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("`{path}` not found")]
    NotFound { path: PathBuf },

    #[error("`{path}` is a Git LFS pointer file, not tensor data")]
    LfsPointer { path: PathBuf },

    #[error("`{path}` is not a valid safetensors file: {reason}")]
    BadSafetensors { path: PathBuf, reason: String },

    #[error("`{path}` is not a valid checkpoint index: {reason}")]
    BadIndex { path: PathBuf, reason: String },

    #[error("shard `{shard}` named by `{index}` is missing")]
    MissingShard { index: PathBuf, shard: PathBuf },

    #[error("tensor `{tensor}` is stored twice: in `{first}` and in `{second}`")]
    DuplicateTensor {
        tensor: String,
        first: PathBuf,
        second: PathBuf,
    },

    #[error(
        "tensor `{tensor}` is listed in `{index}` for `{shard}` but that shard does not hold it"
    )]
    IndexMismatch {
        tensor: String,
        index: PathBuf,
        shard: PathBuf,
    },

    #[error("tensor `{tensor}` not found in `{path}`")]
    TensorNotFound { tensor: String, path: PathBuf },

    #[error("tensor `{tensor}` in `{path}` has dtype {dtype}, expected {expected}")]
    UnsupportedDtype {
        tensor: String,
        path: PathBuf,
        dtype: String,
        expected: &'static str,
    },

    #[error("tensor `{tensor}` in `{path}`: {reason}")]
    Mismatch {
        tensor: String,
        path: PathBuf,
        reason: String,
    },

    #[error("tensor `{tensor}` in `{path}` has shape {got:?}, expected {expected:?}")]
    Shape {
        tensor: String,
        path: PathBuf,
        expected: Vec<usize>,
        got: Vec<usize>,
    },

    #[error("tensor `{tensor}` in `{path}` holds a non-finite value ({value}) at element {index}")]
    NonFinite {
        tensor: String,
        path: PathBuf,
        index: usize,
        value: f32,
    },

    #[error("`{path}`: {reason}")]
    BadConfig { path: PathBuf, reason: String },

    #[error("model `{id}` (revision `{revision}`) is not in the local Hugging Face cache: looked in `{looked}`")]
    HubMiss {
        id: String,
        revision: String,
        looked: PathBuf,
    },

    #[error("cannot reach the Hugging Face hub at `{endpoint}` (`{url}`): {reason}")]
    HubUnreachable {
        endpoint: String,
        url: String,
        reason: String,
    },

    #[error("model `{id}` was not found on `{endpoint}`")]
    HubRepoNotFound { id: String, endpoint: String },

    #[error("model `{id}` is gated: the hub answered {status}{}", if message.is_empty() { String::new() } else { format!(" ({message})") })]
    HubGated {
        id: String,
        status: u16,
        has_token: bool,
        message: String,
    },

    #[error("model `{id}` has no revision `{revision}` (no such branch, tag or commit)")]
    HubRevisionNotFound { id: String, revision: String },

    #[error("model `{id}` at commit `{revision}` has no file `{file}`")]
    HubEntryNotFound {
        id: String,
        revision: String,
        file: String,
    },

    #[error("model `{id}` at revision `{revision}` has neither `model.safetensors.index.json` nor `model.safetensors`")]
    HubNoWeights { id: String, revision: String },

    #[error("the hub answered {status} to `{url}`{}", if message.is_empty() { String::new() } else { format!(": {message}") })]
    HubStatus {
        url: String,
        status: u16,
        message: String,
    },

    #[error("unexpected answer from the hub to `{url}`: {reason}")]
    HubBadResponse { url: String, reason: String },

    #[error("download of `{file}` stopped at {done} of {size} bytes: {reason}")]
    HubInterrupted {
        file: String,
        path: PathBuf,
        done: u64,
        size: u64,
        reason: String,
    },

    #[error("`{file}` downloaded into `{path}` has sha256 {actual}, but the hub says {expected}")]
    HashMismatch {
        file: String,
        path: PathBuf,
        expected: String,
        actual: String,
        /// The partial file was there before this run (resumed), so it was kept.
        kept: bool,
    },

    #[error("not enough space for `{path}`: {needed} more bytes needed, {available} available")]
    DiskFull {
        path: PathBuf,
        needed: u64,
        available: u64,
    },

    #[error("invalid regular expression `{pattern}`")]
    Regex {
        pattern: String,
        #[source]
        source: regex::Error,
    },

    #[error("refusing to write into `{out}`: it is {relation} the input `{input}`")]
    OutputOverlapsInput {
        out: PathBuf,
        input: PathBuf,
        relation: &'static str,
    },

    #[error("`{path}` is {kind}, not a regular file")]
    NotRegular { path: PathBuf, kind: &'static str },

    #[error("refusing to replace `{path}`: {reason}")]
    NotGseOutput { path: PathBuf, reason: String },

    #[error("`{path}` is {size} bytes, more than the {cap} bytes gse reads from such a file")]
    TooLarge { path: PathBuf, size: u64, cap: u64 },

    #[error("`{out}` is being written by another gse run ({holder}): `{lock}` is locked")]
    Locked {
        out: PathBuf,
        lock: PathBuf,
        holder: String,
    },

    #[error("refusing to write into the Hugging Face cache through `{path}`: it is {kind}, not a directory")]
    UnsafeCachePath { path: PathBuf, kind: &'static str },

    #[error("hub reference `{path}` is invalid: {reason}")]
    BadRef { path: PathBuf, reason: String },

    #[error("`{path}` is not the checkpoint `{config}` was initialized from: {reason}")]
    NotTheOriginal {
        path: PathBuf,
        config: PathBuf,
        reason: String,
    },

    #[error("{0}")]
    Usage(String),

    #[error("tensor `{tensor}`: {reason}")]
    Numeric { tensor: String, reason: String },

    #[error("tensor `{tensor}`: SVD failed: {reason}")]
    Svd { tensor: String, reason: String },
}

impl Error {
    pub fn io(action: &'static str, path: impl AsRef<Path>, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound && action == "open" {
            return Error::NotFound {
                path: path.as_ref().to_path_buf(),
            };
        }
        Error::Io {
            action,
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    pub fn bad_safetensors(path: impl AsRef<Path>, reason: impl Into<String>) -> Self {
        Error::BadSafetensors {
            path: path.as_ref().to_path_buf(),
            reason: reason.into(),
        }
    }

    /// A short suggestion printed after the error chain, when one helps.
    pub fn hint(&self) -> Option<String> {
        match self {
            Error::LfsPointer { .. } => Some(
                "the weights were not downloaded; run `git lfs pull` in the model repository".into(),
            ),
            Error::HubMiss { id, .. } => Some(format!(
                "in offline mode (`--offline` or HF_HUB_OFFLINE) nothing is downloaded: run without it to download, \
                 or fill the cache first (e.g. `huggingface-cli download {id}`), or pass a local directory"
            )),
            Error::HubUnreachable { .. } => Some(
                "check the network, a proxy (HTTPS_PROXY) or HF_ENDPOINT; a model already in the local cache \
                 is used without any request, and `--offline` (or HF_HUB_OFFLINE=1) never touches the network"
                    .into(),
            ),
            Error::HubRepoNotFound { .. } => Some(
                "check the id (`org/name`); a private repository also needs a token in HF_TOKEN".into(),
            ),
            Error::HubGated { id, has_token: false, .. } => Some(format!(
                "request access on the model's page (https://huggingface.co/{id}), create a read token at \
                 https://huggingface.co/settings/tokens and set HF_TOKEN (or run `huggingface-cli login`)"
            )),
            Error::HubGated { id, has_token: true, .. } => Some(format!(
                "the token (HF_TOKEN or the token file) was refused: check that it is valid and that access to \
                 `{id}` was granted on https://huggingface.co/{id}"
            )),
            Error::HubRevisionNotFound { .. } => Some(
                "`--revision` takes a branch, a tag or a full 40-hex commit hash of the repository".into(),
            ),
            Error::HubInterrupted { path, .. } => Some(format!(
                "run the command again: the download resumes from `{}`",
                path.display()
            )),
            Error::HashMismatch { path, kept: true, .. } => Some(format!(
                "the partial file was there before this run; remove `{}` to download the file again",
                path.display()
            )),
            Error::HashMismatch { kept: false, .. } => {
                Some("the corrupted download was removed; run the command again".into())
            }
            Error::DiskFull { .. } => Some(
                "free space in the cache or point HF_HUB_CACHE (or HF_HOME) at a larger disk; \
                 a partial download resumes where it stopped"
                    .into(),
            ),
            Error::NotFound { .. } => None,
            Error::NotGseOutput { .. } => Some(
                "`--force` only replaces an output that gse wrote (a directory holding a `.gse-output` marker, or a safetensors file whose header names gse); remove it yourself or choose another `--out`".into(),
            ),
            Error::Locked { .. } => Some(
                "wait for that run to finish or stop it; a lock is released when its process ends".into(),
            ),
            Error::Io { action: "lock", .. } => Some(
                "the output's filesystem refused a lock (e.g. NFS without a working lock service); write the output on a filesystem with locks (docs/RELIABILITY.md)".into(),
            ),
            Error::UnsafeCachePath { .. } => Some(
                "every folder under the cache root must be a real directory (the root itself may be a link); remove the link, or point HF_HUB_CACHE at a cache of your own".into(),
            ),
            Error::NotRegular { .. } => {
                Some("gse reads only regular files (not FIFOs, devices or sockets)".into())
            }
            Error::OutputOverlapsInput { .. } => {
                Some("choose an output directory outside the input".into())
            }
            _ => None,
        }
    }
}

/// Extension to attach a path to `std::io::Result`s.
pub trait IoContext<T> {
    fn at(self, action: &'static str, path: impl AsRef<Path>) -> Result<T>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn at(self, action: &'static str, path: impl AsRef<Path>) -> Result<T> {
        self.map_err(|e| Error::io(action, path, e))
    }
}
