//! The lock on an output destination: `.NAME.gse-lock` beside `NAME`, held with
//! `flock(LOCK_EX | LOCK_NB)` for the whole run.
//!
//! One run at a time builds a given output: a second run fails at once, naming the
//! holder (the lock file holds `pid P on host H` as text, for that message only). A
//! lock is released by the kernel when its process ends, however it ends, so a
//! killed run never leaves a lock that blocks the next one; only the holder of the
//! lock may reclaim stale staging directories. The file is unlinked by its holder
//! before the lock is released; a run that locked a file which has since been
//! unlinked (its inode is no longer the one at the path) retries on the new file, so
//! two runs can never both believe they hold it. On NFS, Linux implements `flock` with
//! POSIX byte-range locks through the lock manager, so the lock holds across hosts
//! when `lockd`/NFSv4 locking works; a mount with `nolock` makes it local to one
//! host. A filesystem that refuses locks (`ENOLCK`, `EOPNOTSUPP`) makes the run fail
//! with that error rather than run unlocked (docs/RELIABILITY.md).

use std::fs::File;
use std::io::{Read, Seek, Write};
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};

use crate::error::{Error, IoContext, Result};
use crate::io::guard;

/// A held destination lock; dropping it unlinks the file and releases the lock.
#[derive(Debug)]
pub struct DestLock {
    path: PathBuf,
    _file: File,
    _token: guard::CleanupToken,
}

/// `.NAME.gse-lock` beside `out`.
pub fn lock_path(out: &Path) -> Option<PathBuf> {
    let name = out.file_name()?.to_string_lossy().into_owned();
    Some(out.with_file_name(format!(".{name}.gse-lock")))
}

fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most buf.len() bytes into buf.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    if rc != 0 {
        return "unknown".into();
    }
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

impl DestLock {
    /// Takes the lock of `out` (named in messages) at `lock`, or fails at once.
    pub fn acquire(out: &Path, lock: &Path) -> Result<DestLock> {
        loop {
            let open = |create_new: bool| {
                std::fs::OpenOptions::new()
                    .read(true)
                    .write(true)
                    .create_new(create_new)
                    .mode(0o644)
                    .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_NOCTTY)
                    .open(lock)
            };
            // Knowing whether this run created the file lets a failure remove it again.
            let (opened, created) = match open(true) {
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => (open(false), false),
                other => (other, true),
            };
            let mut file = opened.map_err(|e| match std::fs::symlink_metadata(lock) {
                Ok(md) if !md.is_file() => Error::NotRegular {
                    path: lock.to_path_buf(),
                    kind: crate::io::file::kind_of(&md),
                },
                _ => Error::io("create lock file", lock, e),
            })?;
            let md = file.metadata().at("stat", lock)?;
            if !md.is_file() {
                return Err(Error::NotRegular {
                    path: lock.to_path_buf(),
                    kind: crate::io::file::kind_of(&md),
                });
            }
            // SAFETY: flock on a descriptor we own.
            if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
                let e = std::io::Error::last_os_error();
                if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                    let mut text = String::new();
                    let _ = (&file).take(512).read_to_string(&mut text);
                    // The file is anyone's to write: show it without control characters.
                    let text: String = text
                        .trim()
                        .chars()
                        .map(|c| if c.is_control() { '?' } else { c })
                        .collect();
                    let holder = match text.as_str() {
                        "" => "a run that is just starting".to_string(),
                        t => t.to_string(),
                    };
                    return Err(Error::Locked {
                        out: out.to_path_buf(),
                        lock: lock.to_path_buf(),
                        holder,
                    });
                }
                if created {
                    let _ = std::fs::remove_file(lock);
                }
                return Err(Error::io("lock", lock, e));
            }
            // The holder we waited on may have unlinked this file just before releasing
            // it: then the lock that counts is on whatever file is at the path now.
            match std::fs::symlink_metadata(lock) {
                Ok(now) if now.dev() == md.dev() && now.ino() == md.ino() => {}
                _ => continue,
            }
            let token = guard::register_file(lock);
            file.set_len(0).at("write", lock)?;
            file.rewind().at("write", lock)?;
            let text = format!("pid {} on host {}\n", std::process::id(), host_name());
            file.write_all(text.as_bytes()).at("write", lock)?;
            return Ok(DestLock {
                path: lock.to_path_buf(),
                _file: file,
                _token: token,
            });
        }
    }
}

impl Drop for DestLock {
    fn drop(&mut self) {
        // Unlinked while still held; the descriptor closes (and unlocks) after this.
        let _ = std::fs::remove_file(&self.path);
    }
}
