//! The one staging mechanism every output goes through, a directory or a single
//! file, and who may replace what.
//!
//! Atomicity: an output is built under a temporary name beside it,
//! `.<name>.gse-partial.<pid>` (this run's own: a directory created with `mkdir`, a
//! file created `O_EXCL | O_NOFOLLOW`, so nothing planted at that name is ever
//! opened), and renamed into place only when complete ([`Staging::commit`]); a failed
//! or interrupted run leaves no half-written result under the final name, and a later
//! run (holding the lock) clears stale staging. An output that is an input, inside
//! one, or contains one is refused ([`refuse_overlap`]); verbs name every input they
//! read, the original an adapter-only directory records included.
//!
//! Ownership: `--force` replaces only an output gse wrote. A directory carries a
//! [`MARKER_FILE`] (`.gse-output`, JSON `{format, format_version, verb}`,
//! deterministic); a single file is a safetensors file whose `__metadata__` says gse
//! wrote it ([`FILE_MARKERS`]). A symlink, a FIFO, a device node or a socket at the
//! output path is never replaced, moved or deleted, nor is a directory where a file
//! goes or a file where a directory goes. One run at a time builds an output:
//! [`Staging::new`] takes the destination's lock (`crate::io::lock`), and the staging
//! is registered with `crate::io::guard` so a SIGINT/SIGTERM/SIGHUP/SIGBUS removes it.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::error::{Error, IoContext, Result};
use crate::io::checkpoint::file_name_of;
use crate::io::guard;
use crate::io::lock::DestLock;
use crate::io::writer::write_json;

/// What an output is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Output {
    /// A directory (a checkpoint, an adapter, a run's files).
    Directory,
    /// One file (a safetensors file: `gse forward`, `gse export --format vla-gse`).
    File,
}

/// An output being built under a temporary name.
///
/// Holds the destination's [`DestLock`] from [`new`](Self::new) to the end of the
/// run; the staging (`.NAME.gse-partial.PID`) is this run's own. A staging directory
/// carries the [`MARKER_FILE`] from its creation, so whatever is committed says gse
/// wrote it; a staged file is handed to its writer open ([`Staging::take_file`]),
/// and the writer puts a marker of [`FILE_MARKERS`] into its header.
#[derive(Debug)]
pub struct Staging {
    kind: Output,
    final_path: PathBuf,
    tmp_path: PathBuf,
    /// The staged file, created by this run, until its writer takes it.
    file: Option<File>,
    force: bool,
    committed: bool,
    _cleanup: guard::CleanupToken,
    _lock: DestLock,
}

/// The marker file in every output directory gse writes: `--force` replaces only a
/// directory that holds one (see [`marker_json`]).
pub const MARKER_FILE: &str = ".gse-output";
/// `format_version` of the marker; readers accept any version of the `gse-output` format.
pub const MARKER_VERSION: u64 = 1;

static VERB: OnceLock<String> = OnceLock::new();

/// Names the verb recorded in output markers (the binary sets it once; library
/// callers that do not get `gse`).
pub fn set_verb(verb: &str) {
    let _ = VERB.set(verb.to_string());
}

/// The marker's content: deterministic (no pid, time or host), so outputs stay
/// byte-identical across runs.
pub fn marker_json() -> serde_json::Value {
    serde_json::json!({
        "format": "gse-output",
        "format_version": MARKER_VERSION,
        "verb": VERB.get().map(String::as_str).unwrap_or("gse"),
    })
}

/// The largest marker file read: a marker is a few dozen bytes.
const MAX_MARKER: u64 = 4096;

/// Why `dir` is not a directory gse wrote, or `None` when it holds a valid marker: a
/// regular file (not a symbolic link to one elsewhere) of at most [`MAX_MARKER`]
/// bytes holding a gse output marker.
fn marker_problem(dir: &Path) -> Option<String> {
    let p = dir.join(MARKER_FILE);
    match std::fs::symlink_metadata(&p) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Some(format!(
            "it is a non-empty directory without a `{MARKER_FILE}` marker, so gse did not write it"
        ))
        }
        Err(e) => return Some(format!("its marker is unreadable: {e}")),
        Ok(md) if !md.is_file() => {
            return Some(format!(
                "its `{MARKER_FILE}` is {}, not the marker file gse writes",
                crate::io::file::kind_of(&md)
            ))
        }
        Ok(md) if md.len() > MAX_MARKER => {
            return Some(format!(
                "its `{MARKER_FILE}` is {} bytes, not a gse output marker (at most {MAX_MARKER})",
                md.len()
            ))
        }
        Ok(_) => {}
    }
    let text = match crate::io::file::read_capped(&p, MAX_MARKER) {
        Ok(t) => t,
        Err(e) => return Some(format!("its marker is unreadable: {e}")),
    };
    let v: serde_json::Value = serde_json::from_slice(&text).unwrap_or_default();
    let ok = v.get("format").and_then(|f| f.as_str()) == Some("gse-output")
        && v.get("format_version").and_then(|f| f.as_u64()).is_some();
    (!ok).then(|| format!("its `{MARKER_FILE}` is not a gse output marker"))
}

/// The `__metadata__` entries that mark a safetensors file as written by gse, one of
/// which a single-file output carries: `format: gse-forward` (`gse forward`'s golden
/// vectors), or `exported_by: gse VERSION` (an export). `--force` replaces only a file
/// that carries one (the value of `exported_by` is matched as a prefix).
pub const FILE_MARKERS: &[(&str, &str)] = &[("format", "gse-forward"), ("exported_by", "gse ")];

/// The marker of a text output (`gse report`'s HTML): its second line, right after the
/// doctype.
pub const TEXT_MARKER: &str = "<!DOCTYPE html>\n<!-- gse-output: ";

/// The most header bytes read to look for a file marker (the safetensors crate's own
/// limit on a header).
const MAX_HEADER: u64 = 100_000_000;

/// Why the regular file `path` is not a file gse wrote, or `None` when its safetensors
/// header carries one of [`FILE_MARKERS`].
fn file_marker_problem(path: &Path) -> Option<String> {
    use std::io::Read;
    let not_gse = || {
        Some(
            "it is a file without a gse marker (in its safetensors header, or a report's first line), so gse did not write it"
                .to_string(),
        )
    };
    let mut f = match crate::io::file::open_regular(path) {
        Ok(f) => f,
        Err(e) => return Some(format!("it cannot be read: {e}")),
    };
    let mut len = [0u8; 8];
    if f.read_exact(&mut len).is_err() {
        return not_gse();
    }
    // A text output says so in its first bytes.
    let mut head = len.to_vec();
    if (&mut f).take(64).read_to_end(&mut head).is_ok() && head.starts_with(TEXT_MARKER.as_bytes())
    {
        return None;
    }
    let mut f = match crate::io::file::open_regular(path) {
        Ok(f) => f,
        Err(e) => return Some(format!("it cannot be read: {e}")),
    };
    if f.read_exact(&mut len).is_err() {
        return not_gse();
    }
    let n = u64::from_le_bytes(len);
    if n > MAX_HEADER {
        return not_gse();
    }
    let mut header = Vec::new();
    if (&mut f).take(n).read_to_end(&mut header).is_err() || header.len() as u64 != n {
        return not_gse();
    }
    let v: serde_json::Value = serde_json::from_slice(&header).unwrap_or_default();
    let meta = v.get("__metadata__").and_then(|m| m.as_object());
    let marked = FILE_MARKERS.iter().any(|(k, want)| {
        meta.and_then(|m| m.get(*k))
            .and_then(|x| x.as_str())
            .is_some_and(|x| x.starts_with(want))
    });
    if marked {
        None
    } else {
        not_gse()
    }
}

/// Refuses `out` unless it is absent or, for a directory, empty, or (with `force`) an
/// output of the same kind gse wrote. Symlinks, FIFOs, devices and sockets are never
/// replaced, nor is a directory where a file goes or a file where a directory goes.
fn check_destination(kind: Output, out: &Path, shown: &Path, force: bool) -> Result<()> {
    let md = match std::fs::symlink_metadata(out) {
        Ok(md) => md,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(Error::io("stat", shown, e)),
    };
    let ft = md.file_type();
    let what = crate::io::file::kind_of(&md);
    match kind {
        Output::Directory if ft.is_file() => Err(Error::Usage(format!(
            "output `{}` exists and is a file, not a directory",
            shown.display()
        ))),
        Output::File if ft.is_dir() => Err(Error::Usage(format!(
            "output `{}` exists and is a directory, not a file",
            shown.display()
        ))),
        _ if !ft.is_dir() && !ft.is_file() => Err(Error::NotGseOutput {
            path: shown.to_path_buf(),
            reason: format!(
                "it is {what}, not {} gse wrote",
                match kind {
                    Output::Directory => "a directory",
                    Output::File => "a file",
                }
            ),
        }),
        Output::File => {
            if !force {
                return Err(Error::Usage(format!(
                    "output `{}` exists (pass `--force` to replace it)",
                    shown.display()
                )));
            }
            match file_marker_problem(out) {
                None => Ok(()),
                Some(reason) => Err(Error::NotGseOutput {
                    path: shown.to_path_buf(),
                    reason,
                }),
            }
        }
        Output::Directory => {
            let nonempty = std::fs::read_dir(out)
                .at("read directory", shown)?
                .next()
                .is_some();
            if !nonempty {
                return Ok(());
            }
            if !force {
                return Err(Error::Usage(format!(
                    "output directory `{}` exists and is not empty (pass `--force` to replace it)",
                    shown.display()
                )));
            }
            match marker_problem(out) {
                None => Ok(()),
                Some(reason) => Err(Error::NotGseOutput {
                    path: shown.to_path_buf(),
                    reason,
                }),
            }
        }
    }
}

/// `name` is `.OUT.gse-partial` or `.OUT.gse-partial.N` (or the same with `gse-old`):
/// a staging name of a run of gse for `OUT`.
fn is_staging_name(name: &str, out_name: &str) -> bool {
    ["gse-partial", "gse-old"].iter().any(|kind| {
        name.strip_prefix(&format!(".{out_name}.{kind}"))
            .is_some_and(|rest| {
                rest.is_empty()
                    || rest
                        .strip_prefix('.')
                        .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
            })
    })
}

/// Removes staging left by dead runs for `out_name` in `parent`; only a run holding
/// the destination's lock calls it, so no live run's staging can be among them.
fn reclaim_stale(parent: &Path, out_name: &str) -> Result<()> {
    for e in std::fs::read_dir(parent).at("read directory", parent)? {
        let e = e.at("read directory", parent)?;
        let name = e.file_name().to_string_lossy().into_owned();
        if !is_staging_name(&name, out_name) {
            continue;
        }
        let p = e.path();
        let md = std::fs::symlink_metadata(&p).at("stat", &p)?;
        if md.is_dir() {
            std::fs::remove_dir_all(&p).at("remove stale staging directory", &p)?;
        } else {
            // A file or symlink under a staging name: remove the name, never a target.
            std::fs::remove_file(&p).at("remove stale staging file", &p)?;
        }
    }
    Ok(())
}

/// `renameat2(from, to, flags)`: `Ok(false)` where the filesystem (or kernel) does
/// not support the flag, so the caller falls back to a plain rename.
fn rename2(from: &Path, to: &Path, flags: libc::c_uint) -> Result<bool> {
    let Err(e) = crate::io::file::renameat2(from, to, flags) else {
        return Ok(true);
    };
    match e.raw_os_error() {
        // No raw error: a path renameat2 cannot take; the plain rename decides.
        None => Ok(false),
        Some(libc::EINVAL) | Some(libc::ENOSYS) | Some(libc::EOPNOTSUPP) => Ok(false),
        Some(libc::EEXIST) => Err(Error::Usage(format!(
            "output `{}` appeared while this run was writing it; nothing was replaced",
            to.display()
        ))),
        _ => Err(Error::io("rename into place", to, e)),
    }
}

/// Renames `from` onto `to` atomically exchanging the two (both exist), so `to` is
/// at every instant either the old or the new output. `Ok(false)` where the
/// filesystem cannot exchange.
fn exchange(from: &Path, to: &Path) -> Result<bool> {
    rename2(from, to, libc::RENAME_EXCHANGE)
}

/// Syncs a directory so a rename in it survives a crash (best effort: not every
/// filesystem supports it).
fn sync_dir(dir: &Path) {
    if let Ok(f) = File::open(dir) {
        let _ = f.sync_all();
    }
}

fn absolute(p: &Path) -> PathBuf {
    let abs = if p.is_absolute() {
        p.to_path_buf()
    } else {
        std::env::current_dir().unwrap_or_default().join(p)
    };
    // Canonicalize the longest existing ancestor so symlinks cannot hide an overlap.
    let mut existing = abs.clone();
    let mut rest = Vec::new();
    while !existing.exists() {
        match (existing.components().next_back(), existing.parent()) {
            (Some(last), Some(parent)) => {
                rest.push(last.as_os_str().to_os_string());
                existing = parent.to_path_buf();
            }
            _ => break,
        }
    }
    let mut out = std::fs::canonicalize(&existing).unwrap_or(existing);
    // The components left are not on disk (no symlinks among them), so `..` is lexical:
    // `missing/../in/x` must not slip past the overlap check as a path outside `in`.
    for c in rest.into_iter().rev() {
        if c == ".." {
            out.pop();
        } else if c != "." {
            out.push(c);
        }
    }
    out
}

/// Refuses an output path that is one of `inputs`, lies inside one, or contains one
/// (symlinks and `..` resolved through the longest existing ancestor).
pub fn refuse_overlap(out: &Path, inputs: &[&Path]) -> Result<()> {
    let out_abs = absolute(out);
    for input in inputs {
        let in_abs = absolute(input);
        let relation = if out_abs == in_abs {
            Some("the same path as")
        } else if out_abs.starts_with(&in_abs) {
            Some("inside")
        } else if in_abs.starts_with(&out_abs) {
            Some("a parent of")
        } else {
            None
        };
        if let Some(relation) = relation {
            return Err(Error::OutputOverlapsInput {
                out: out.to_path_buf(),
                input: input.to_path_buf(),
                relation,
            });
        }
    }
    Ok(())
}

impl Staging {
    /// Prepares to build the directory `out` ([`Staging::create`]).
    pub fn new(out: &Path, inputs: &[&Path], force: bool) -> Result<Self> {
        Self::create(Output::Directory, out, inputs, force)
    }

    /// Prepares to build the single file `out` ([`Staging::create`]); the staged
    /// file comes open, empty, for the writer.
    pub fn file(out: &Path, inputs: &[&Path], force: bool) -> Result<(Self, File)> {
        let mut staging = Self::create(Output::File, out, inputs, force)?;
        match staging.file.take() {
            Some(f) => Ok((staging, f)),
            None => Err(Error::io(
                "create",
                staging.path(),
                std::io::Error::other("the staged file was not created"),
            )),
        }
    }

    /// Prepares to build `out`, a directory or a file. `inputs` are the paths (files
    /// or directories) this run reads; `out` may not be one of them, lie inside one,
    /// or contain one. An existing `out` (a non-empty one, for a directory) is
    /// replaced only with `force`, and only when gse wrote it; anything else there is
    /// refused before any work starts. Takes the destination's lock (a concurrent run
    /// for the same `out` fails here), clears staging left by dead runs, and creates
    /// this run's own: a directory holding the marker, or an empty file.
    pub fn create(kind: Output, out: &Path, inputs: &[&Path], force: bool) -> Result<Self> {
        refuse_overlap(out, inputs)?;
        check_destination(kind, out, out, force)?;
        let out_abs = absolute(out);
        let parent = out_abs.parent().map(Path::to_path_buf).unwrap_or_default();
        let what = match kind {
            Output::Directory => "directory",
            Output::File => "file",
        };
        let name = out_abs
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .ok_or_else(|| Error::Usage(format!("`{}` is not a {what} name", out.display())))?;
        std::fs::create_dir_all(&parent).at("create directory", &parent)?;
        let lock_file = parent.join(format!(".{name}.gse-lock"));
        let lock = DestLock::acquire(out, &lock_file)?;
        // Under the lock: what is there now is what gets replaced.
        check_destination(kind, &out_abs, out, force)?;
        reclaim_stale(&parent, &name)?;
        let tmp_path = parent.join(format!(".{name}.gse-partial.{}", std::process::id()));
        // Registered before it exists, so a signal between the two leaves nothing: the
        // name is this run's alone (pid-named, cleared of dead runs' staging above,
        // under the lock), and removing a name that is not there yet does nothing.
        let (file, cleanup) = match kind {
            Output::Directory => {
                let cleanup = guard::register_tree(&tmp_path);
                std::fs::create_dir(&tmp_path).at("create directory", &tmp_path)?;
                (None, cleanup)
            }
            Output::File => {
                let cleanup = guard::register_file(&tmp_path);
                let f = crate::io::file::create_new(&tmp_path).at("create", &tmp_path)?;
                (Some(f), cleanup)
            }
        };
        let staging = Staging {
            kind,
            final_path: out_abs,
            tmp_path,
            file,
            force,
            committed: false,
            _cleanup: cleanup,
            _lock: lock,
        };
        if kind == Output::Directory {
            write_json(&staging.tmp_path.join(MARKER_FILE), &marker_json())?;
        }
        Ok(staging)
    }

    /// Where the output is written until [`commit`](Self::commit): the staging
    /// directory, or the staged file.
    pub fn path(&self) -> &Path {
        &self.tmp_path
    }

    pub fn final_path(&self) -> &Path {
        &self.final_path
    }

    pub fn kind(&self) -> Output {
        self.kind
    }

    /// The staged file, open for writing (once; `None` for a directory).
    pub fn take_file(&mut self) -> Option<File> {
        self.file.take()
    }

    /// Renames the staging into place, replacing an old output when forced: the two
    /// are exchanged atomically where the filesystem can, so the output is always
    /// either the old one or the new one. What the exchange moved out is checked
    /// again, and put back when it is no longer what gse may replace.
    pub fn commit(mut self) -> Result<PathBuf> {
        drop(self.file.take());
        let (kind, dest, tmp) = (self.kind, self.final_path.clone(), self.tmp_path.clone());
        // Under the lock nothing gse does changes it; anything else may have.
        check_destination(kind, &dest, &dest, self.force)?;
        let parent = dest.parent().unwrap_or(Path::new("/")).to_path_buf();
        let exists = std::fs::symlink_metadata(&dest).is_ok();
        if !exists {
            if !rename2(&tmp, &dest, libc::RENAME_NOREPLACE)? {
                std::fs::rename(&tmp, &dest).at("rename into place", &dest)?;
            }
        } else if kind == Output::Directory && !self.force {
            // Only an empty directory can be here (checked above).
            std::fs::remove_dir(&dest).at("replace", &dest)?;
            std::fs::rename(&tmp, &dest).at("rename into place", &dest)?;
        } else if exchange(&tmp, &dest)? {
            // The staging name now holds what was at `dest`: it must still be an
            // output gse wrote (something may have been swapped in since the check).
            if let Err(e) = check_destination(kind, &tmp, &dest, true) {
                let _ = exchange(&tmp, &dest);
                return Err(e);
            }
            self.committed = true;
            sync_dir(&parent);
            match kind {
                Output::Directory => std::fs::remove_dir_all(&tmp).at("remove", &tmp)?,
                Output::File => std::fs::remove_file(&tmp).at("remove", &tmp)?,
            }
            return Ok(dest);
        } else if kind == Output::File {
            // A regular file gse wrote (checked above): rename replaces it atomically.
            std::fs::rename(&tmp, &dest).at("rename into place", &dest)?;
        } else {
            let name = file_name_of(&dest);
            let old = dest.with_file_name(format!(".{name}.gse-old.{}", std::process::id()));
            let _old_cleanup = guard::register_tree(&old);
            std::fs::rename(&dest, &old).at("move aside", &dest)?;
            if let Err(e) = std::fs::rename(&tmp, &dest) {
                // Put the old output back rather than leave OUT absent.
                let _ = std::fs::rename(&old, &dest);
                return Err(Error::io("rename into place", &dest, e));
            }
            self.committed = true;
            sync_dir(&parent);
            std::fs::remove_dir_all(&old).at("remove", &old)?;
            return Ok(dest);
        }
        self.committed = true;
        sync_dir(&parent);
        Ok(dest)
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            drop(self.file.take());
            let _ = match self.kind {
                Output::Directory => std::fs::remove_dir_all(&self.tmp_path),
                Output::File => std::fs::remove_file(&self.tmp_path),
            };
        }
        // Then the fields: the cleanup registration, and last the lock.
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn staging_names_are_recognised_exactly() {
        for n in [
            ".out.gse-partial",
            ".out.gse-partial.12",
            ".out.gse-old.7",
            ".out.gse-old",
        ] {
            assert!(is_staging_name(n, "out"), "{n}");
        }
        for n in [
            ".out.gse-partial.x",
            ".out.gse-partial.",
            ".outx.gse-partial",
            "out",
            ".out.gse-lock",
        ] {
            assert!(!is_staging_name(n, "out"), "{n}");
        }
    }
}
