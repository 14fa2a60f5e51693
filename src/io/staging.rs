//! The staging directory that makes a whole output appear at once, and who may
//! replace what.
//!
//! Atomicity: every output directory is built inside a staging directory
//! `.<name>.gse-partial.<pid>` beside it and renamed into place only when every file
//! is complete ([`Staging::commit`]); a failed or interrupted run leaves no
//! half-written result under the final name, and a later run (holding the lock)
//! clears stale staging. An output that is the input, inside it, or contains it is
//! refused.
//!
//! Ownership: every output directory carries a [`MARKER_FILE`] (`.gse-output`, JSON
//! `{format, format_version, verb}`, deterministic), and `--force` replaces only a
//! directory that holds one; a symlink, file, FIFO, device node or socket at the
//! output path is never replaced, moved or deleted. One run at a time builds an
//! output: [`Staging::new`] takes the destination's lock (`crate::io::lock`), and
//! staging is registered with `crate::io::guard` so a SIGINT/SIGTERM/SIGBUS removes
//! it.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::error::{Error, IoContext, Result};
use crate::io::checkpoint::file_name_of;
use crate::io::guard;
use crate::io::lock::DestLock;
use crate::io::writer::write_json;

/// A directory being built under a temporary name.
///
/// Holds the destination's [`DestLock`] from [`new`](Self::new) to the end of the
/// run; the staging directory is this run's own (`.NAME.gse-partial.PID`) and carries
/// the [`MARKER_FILE`] from its creation, so whatever is committed says gse wrote it.
#[derive(Debug)]
pub struct Staging {
    final_dir: PathBuf,
    tmp_dir: PathBuf,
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

/// Why `dir` is not a directory gse wrote, or `None` when it holds a valid marker.
fn marker_problem(dir: &Path) -> Option<String> {
    let p = dir.join(MARKER_FILE);
    let text = match crate::io::file::read(&p) {
        Ok(t) => t,
        Err(Error::NotFound { .. }) => {
            return Some(format!(
            "it is a non-empty directory without a `{MARKER_FILE}` marker, so gse did not write it"
        ))
        }
        Err(e) => return Some(format!("its marker is unreadable: {e}")),
    };
    let v: serde_json::Value = serde_json::from_slice(&text).unwrap_or_default();
    let ok = v.get("format").and_then(|f| f.as_str()) == Some("gse-output")
        && v.get("format_version").and_then(|f| f.as_u64()).is_some();
    (!ok).then(|| format!("its `{MARKER_FILE}` is not a gse output marker"))
}

/// Refuses `out` unless it is absent, an empty directory, or (with `force`) a
/// directory gse wrote. Symlinks, files, FIFOs, devices and sockets are never replaced.
fn check_destination(out: &Path, shown: &Path, force: bool) -> Result<()> {
    let md = match std::fs::symlink_metadata(out) {
        Ok(md) => md,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(Error::io("stat", shown, e)),
    };
    let ft = md.file_type();
    if ft.is_file() {
        return Err(Error::Usage(format!(
            "output `{}` exists and is a file, not a directory",
            shown.display()
        )));
    }
    if !ft.is_dir() {
        return Err(Error::NotGseOutput {
            path: shown.to_path_buf(),
            reason: format!(
                "it is {}, not a directory gse wrote",
                crate::io::file::kind_of(&md)
            ),
        });
    }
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

/// Renames `from` onto `to` atomically exchanging the two (both exist), so `to` is
/// at every instant either the old or the new tree. `Ok(false)` where the filesystem
/// cannot exchange.
fn exchange(from: &Path, to: &Path) -> Result<bool> {
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| std::ffi::CString::new(p.as_os_str().as_bytes()).ok();
    let (Some(a), Some(b)) = (c(from), c(to)) else {
        return Ok(false);
    };
    // SAFETY: two valid NUL-terminated paths.
    let rc = unsafe {
        libc::syscall(
            libc::SYS_renameat2,
            libc::AT_FDCWD,
            a.as_ptr(),
            libc::AT_FDCWD,
            b.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    match e.raw_os_error() {
        Some(libc::EINVAL) | Some(libc::ENOSYS) | Some(libc::EOPNOTSUPP) => Ok(false),
        _ => Err(Error::io("rename into place", to, e)),
    }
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
    /// Prepares to build `out`. `inputs` are the paths (files or directories) this
    /// run reads; `out` may not be one of them, lie inside one, or contain one.
    /// An existing non-empty `out` is replaced only with `force`, and only when gse
    /// wrote it (it holds [`MARKER_FILE`]); anything else there is refused before any
    /// work starts. Takes the destination's lock (a concurrent run for the same `out`
    /// fails here), clears staging left by dead runs, and creates this run's own.
    pub fn new(out: &Path, inputs: &[&Path], force: bool) -> Result<Self> {
        refuse_overlap(out, inputs)?;
        check_destination(out, out, force)?;
        let out_abs = absolute(out);
        let parent = out_abs.parent().map(Path::to_path_buf).unwrap_or_default();
        let name = out_abs
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .ok_or_else(|| Error::Usage(format!("`{}` is not a directory name", out.display())))?;
        std::fs::create_dir_all(&parent).at("create directory", &parent)?;
        let lock_file = parent.join(format!(".{name}.gse-lock"));
        let lock = DestLock::acquire(out, &lock_file)?;
        // Under the lock: what is there now is what gets replaced.
        check_destination(&out_abs, out, force)?;
        reclaim_stale(&parent, &name)?;
        let tmp_dir = parent.join(format!(".{name}.gse-partial.{}", std::process::id()));
        std::fs::create_dir(&tmp_dir).at("create directory", &tmp_dir)?;
        let cleanup = guard::register_tree(&tmp_dir);
        let staging = Staging {
            final_dir: out_abs,
            tmp_dir,
            force,
            committed: false,
            _cleanup: cleanup,
            _lock: lock,
        };
        write_json(&staging.tmp_dir.join(MARKER_FILE), &marker_json())?;
        Ok(staging)
    }

    /// Where files are written until [`commit`](Self::commit).
    pub fn path(&self) -> &Path {
        &self.tmp_dir
    }

    pub fn final_path(&self) -> &Path {
        &self.final_dir
    }

    /// Renames the staging directory into place (replacing an old output when forced:
    /// the two are exchanged atomically where the filesystem can, so the output is
    /// always either the old one or the new one).
    pub fn commit(mut self) -> Result<PathBuf> {
        // Under the lock nothing gse does changes it; anything else may have.
        check_destination(&self.final_dir, &self.final_dir, self.force)?;
        match std::fs::symlink_metadata(&self.final_dir) {
            Err(_) => {}
            Ok(_) if !self.force => {
                // Only an empty directory can be here (checked above).
                std::fs::remove_dir(&self.final_dir).at("replace", &self.final_dir)?;
            }
            Ok(_) => {
                if exchange(&self.tmp_dir, &self.final_dir)? {
                    self.committed = true;
                    sync_dir(self.final_dir.parent().unwrap_or(Path::new("/")));
                    // The staging name now holds the old output.
                    std::fs::remove_dir_all(&self.tmp_dir).at("remove", &self.tmp_dir)?;
                    return Ok(self.final_dir.clone());
                }
                let name = file_name_of(&self.final_dir);
                let old = self
                    .final_dir
                    .with_file_name(format!(".{name}.gse-old.{}", std::process::id()));
                let _old_cleanup = guard::register_tree(&old);
                std::fs::rename(&self.final_dir, &old).at("move aside", &self.final_dir)?;
                if let Err(e) = std::fs::rename(&self.tmp_dir, &self.final_dir) {
                    // Put the old output back rather than leave OUT absent.
                    let _ = std::fs::rename(&old, &self.final_dir);
                    return Err(Error::io("rename into place", &self.final_dir, e));
                }
                self.committed = true;
                sync_dir(self.final_dir.parent().unwrap_or(Path::new("/")));
                std::fs::remove_dir_all(&old).at("remove", &old)?;
                return Ok(self.final_dir.clone());
            }
        }
        std::fs::rename(&self.tmp_dir, &self.final_dir).at("rename into place", &self.final_dir)?;
        self.committed = true;
        sync_dir(self.final_dir.parent().unwrap_or(Path::new("/")));
        Ok(self.final_dir.clone())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.tmp_dir);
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
