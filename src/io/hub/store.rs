//! The cache's files, written so that a shared cache cannot be turned against the run:
//! directories created one real component at a time, partial blobs opened for
//! appending, huggingface_hub's locks, renames that never replace, relative snapshot
//! links and atomically written refs (formats/hub-cache.md).

use std::fs::File;
use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::io::AsRawFd;
use std::path::Path;

use crate::error::{Error, IoContext, Result};
use crate::io::file::is_regular;

/// Creates (or checks) the directory `dir`, which lies under the cache root `root`,
/// one component at a time: every component below `root` must be a real directory,
/// never a symbolic link or anything else, so that a shared cache with a planted link
/// (`models--org--m/blobs` → elsewhere) cannot make a run (as root) write outside it.
/// The root itself may be a link (a cache moved to another disk).
pub(super) fn real_dir(root: &Path, dir: &Path) -> Result<()> {
    let rel = dir.strip_prefix(root).map_err(|_| Error::UnsafeCachePath {
        path: dir.to_path_buf(),
        kind: "outside the cache root",
    })?;
    let mut at = root.to_path_buf();
    if !root.as_os_str().is_empty() {
        std::fs::create_dir_all(root).at("create directory", root)?;
    }
    for c in rel.components() {
        at.push(c);
        match std::fs::symlink_metadata(&at) {
            Ok(md) if md.file_type().is_dir() => {}
            Ok(md) => {
                return Err(Error::UnsafeCachePath {
                    path: at,
                    kind: crate::io::file::kind_of(&md),
                })
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                match std::fs::create_dir(&at) {
                    Ok(()) => {}
                    // Created by another process meanwhile: checked again below.
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                    Err(e) => return Err(Error::io("create directory", &at, e)),
                }
                let md = std::fs::symlink_metadata(&at).at("stat", &at)?;
                if !md.file_type().is_dir() {
                    return Err(Error::UnsafeCachePath {
                        path: at,
                        kind: crate::io::file::kind_of(&md),
                    });
                }
            }
            Err(e) => return Err(Error::io("stat", &at, e)),
        }
    }
    Ok(())
}

/// Opens `<blob>.incomplete` for appending: `(file, created by this run)`.
pub(super) fn open_part(part: &Path) -> Result<(File, bool)> {
    let open = |create_new: bool| {
        std::fs::OpenOptions::new()
            .write(true)
            .create_new(create_new)
            .mode(0o644)
            .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_NOCTTY)
            .open(part)
    };
    let (file, created) = match open(true) {
        Ok(f) => (f, true),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            (open(false).at("open", part)?, false)
        }
        Err(e) => return Err(write_error(part, e, 0)),
    };
    let md = file.metadata().at("stat", part)?;
    if !md.is_file() {
        return Err(Error::NotRegular {
            path: part.to_path_buf(),
            kind: crate::io::file::kind_of(&md),
        });
    }
    Ok((file, created))
}

/// A write error, `ENOSPC`/`EDQUOT` named as a full disk.
pub(super) fn write_error(path: &Path, e: std::io::Error, needed: u64) -> Error {
    match e.raw_os_error() {
        Some(libc::ENOSPC) | Some(libc::EDQUOT) => Error::DiskFull {
            path: path.to_path_buf(),
            needed,
            available: free_space(path.parent().unwrap_or(path)).unwrap_or(0),
        },
        _ => Error::io("write", path, e),
    }
}

/// Bytes available to an unprivileged user on the filesystem of `dir`.
pub(super) fn free_space(dir: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    // SAFETY: statvfs fills the zeroed struct; `c` is a valid NUL-terminated path.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    (rc == 0).then(|| (st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

/// Fails before a download that cannot fit.
pub(super) fn check_space(part: &Path, needed: u64) -> Result<()> {
    match free_space(part.parent().unwrap_or(part)) {
        Some(available) if available < needed => Err(Error::DiskFull {
            path: part.to_path_buf(),
            needed,
            available,
        }),
        _ => Ok(()),
    }
}

/// huggingface_hub's lock of one blob, `.locks/models--org--name/<etag>.lock`, taken
/// with `flock` (what its `filelock` uses), waiting for a holder to finish.
pub(super) fn lock(dir: &Path, etag: &str) -> Result<File> {
    let path = dir.join(format!("{etag}.lock"));
    let f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o644)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_NOCTTY)
        .open(&path)
        .at("create lock file", &path)?;
    loop {
        // SAFETY: a valid open descriptor.
        if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) } == 0 {
            return Ok(f);
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(Error::io("lock", &path, e));
        }
    }
}

/// Renames `from` to `to` unless `to` exists; a blob another process completed in the
/// meantime wins, and this run's own partial file is then removed.
pub(super) fn rename_noreplace(from: &Path, to: &Path) -> Result<()> {
    let Err(e) = crate::io::file::renameat2(from, to, libc::RENAME_NOREPLACE) else {
        return Ok(());
    };
    match e.raw_os_error() {
        Some(libc::EEXIST) if is_regular(to)? => {
            std::fs::remove_file(from).at("remove", from)?;
            Ok(())
        }
        // No renameat2 on this filesystem: a hard link never replaces either.
        Some(libc::EINVAL) | Some(libc::ENOSYS) | Some(libc::EOPNOTSUPP) => {
            match std::fs::hard_link(from, to) {
                Ok(()) => std::fs::remove_file(from).at("remove", from),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && is_regular(to)? => {
                    std::fs::remove_file(from).at("remove", from)
                }
                Err(e) => Err(Error::io("rename into place", to, e)),
            }
        }
        _ => Err(Error::io("rename into place", to, e)),
    }
}

/// `snapshots/<commit>/<file>` → `../../blobs/<etag>` (one more `../` per folder).
pub(super) fn link(root: &Path, snapshot: &Path, file: &str, etag: &str) -> Result<()> {
    let entry = snapshot.join(file);
    if let Some(parent) = entry.parent() {
        real_dir(root, parent)?;
    }
    let up = "../".repeat(2 + file.matches('/').count());
    let target = format!("{up}blobs/{etag}");
    match std::os::unix::fs::symlink(&target, &entry) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            if is_regular(&entry)? {
                Ok(())
            } else {
                Err(Error::BadRef {
                    path: entry,
                    reason: "it exists but leads to no file; remove it to download the file again"
                        .into(),
                })
            }
        }
        Err(e) => Err(Error::io("create symlink", &entry, e)),
    }
}

/// `refs/<revision>` := `commit`, atomically (a temporary file renamed over it).
pub(super) fn write_ref(root: &Path, repo_dir: &Path, revision: &str, commit: &str) -> Result<()> {
    let path = repo_dir.join("refs").join(revision);
    match std::fs::symlink_metadata(&path) {
        Ok(md) if md.is_file() => {
            let now = crate::io::file::read_text_capped(&path, crate::io::file::REF_CAP)?;
            if now.trim() == commit {
                return Ok(());
            }
        }
        Ok(md) => {
            return Err(Error::BadRef {
                path,
                reason: format!("it is {}, not a file", crate::io::file::kind_of(&md)),
            })
        }
        Err(_) => {}
    }
    let dir = path.parent().unwrap_or(repo_dir);
    real_dir(root, dir)?;
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let tmp = dir.join(format!(".{name}.gse-{}.tmp", std::process::id()));
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .custom_flags(libc::O_NOFOLLOW)
        .open(&tmp)
        .map_err(|e| write_error(&tmp, e, commit.len() as u64))?;
    f.write_all(commit.as_bytes())
        .and_then(|()| f.sync_all())
        .map_err(|e| write_error(&tmp, e, commit.len() as u64))?;
    std::fs::rename(&tmp, &path).at("rename into place", &path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_folder_under_the_cache_root_must_be_a_real_directory() {
        let d = tempfile::tempdir().unwrap();
        let (root, elsewhere) = (d.path().join("hub"), d.path().join("elsewhere"));
        std::fs::create_dir_all(&elsewhere).unwrap();
        real_dir(&root, &root.join("models--a--b/blobs")).unwrap();
        assert!(root.join("models--a--b/blobs").is_dir());
        std::os::unix::fs::symlink(&elsewhere, root.join("models--a--b/refs")).unwrap();
        let e = real_dir(&root, &root.join("models--a--b/refs/pr")).unwrap_err();
        assert!(matches!(e, Error::UnsafeCachePath { .. }), "{e}");
        assert!(e.to_string().contains("models--a--b/refs`"), "{e}");
        assert_eq!(std::fs::read_dir(&elsewhere).unwrap().count(), 0);
        // The root itself may be a link.
        let linked = d.path().join("linked");
        std::os::unix::fs::symlink(&root, &linked).unwrap();
        real_dir(&linked, &linked.join("models--a--b/snapshots")).unwrap();
        assert!(real_dir(&root, &d.path().join("x")).is_err());
    }

    #[test]
    fn a_full_disk_is_named_as_such() {
        let p = Path::new("/cache/blobs/x.incomplete");
        let e = write_error(p, std::io::Error::from_raw_os_error(libc::ENOSPC), 42);
        assert!(matches!(e, Error::DiskFull { needed: 42, .. }), "{e}");
        assert!(e
            .to_string()
            .contains("not enough space for `/cache/blobs/x.incomplete`"));
        let e = write_error(p, std::io::Error::from_raw_os_error(libc::EACCES), 42);
        assert!(matches!(e, Error::Io { .. }), "{e}");
    }

    #[test]
    fn links_are_relative_and_never_replace() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path();
        let repo = d.path().join("models--a--b");
        let snap = repo.join("snapshots").join("c".repeat(40));
        std::fs::create_dir_all(repo.join("blobs")).unwrap();
        std::fs::create_dir_all(&snap).unwrap();
        std::fs::write(repo.join("blobs/e1"), b"one").unwrap();
        link(root, &snap, "sub/f.json", "e1").unwrap();
        assert_eq!(
            std::fs::read_link(snap.join("sub/f.json")).unwrap(),
            Path::new("../../../blobs/e1")
        );
        assert_eq!(std::fs::read(snap.join("sub/f.json")).unwrap(), b"one");
        // An existing entry is kept as it is.
        link(root, &snap, "sub/f.json", "other").unwrap();
        assert_eq!(
            std::fs::read_link(snap.join("sub/f.json")).unwrap(),
            Path::new("../../../blobs/e1")
        );
        // refs: written, rewritten when the branch moved, no temporary left.
        write_ref(root, &repo, "refs/pr/1", &"a".repeat(40)).unwrap();
        write_ref(root, &repo, "refs/pr/1", &"b".repeat(40)).unwrap();
        assert_eq!(
            std::fs::read_to_string(repo.join("refs/refs/pr/1")).unwrap(),
            "b".repeat(40)
        );
        assert_eq!(
            std::fs::read_dir(repo.join("refs/refs/pr"))
                .unwrap()
                .count(),
            1
        );
    }
}
