//! Opening input files: the one place every reader goes through.
//!
//! Invariant: gse reads only regular files. A FIFO, a device node or a socket given
//! as a shard, a config, an index or a `--stats` file is an error naming it and
//! saying what it is, and it is detected *before* any blocking open: the path is
//! `stat`ed first (opening some devices has side effects), then opened with
//! `O_NONBLOCK | O_NOCTTY` (a FIFO swapped in between cannot block the open) and
//! `fstat`ed again, so what is read is the regular file that was checked.

use std::fs::{File, Metadata};
use std::io::Read;
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
use std::path::Path;

use crate::error::{Error, IoContext, Result};

/// What a file is, in words, for messages ("a FIFO (named pipe)").
pub fn kind_of(md: &Metadata) -> &'static str {
    let ft = md.file_type();
    if ft.is_file() {
        "a regular file"
    } else if ft.is_dir() {
        "a directory"
    } else if ft.is_symlink() {
        "a symbolic link"
    } else if ft.is_fifo() {
        "a FIFO (named pipe)"
    } else if ft.is_char_device() {
        "a character device"
    } else if ft.is_block_device() {
        "a block device"
    } else if ft.is_socket() {
        "a socket"
    } else {
        "a special file"
    }
}

fn not_regular(path: &Path, md: &Metadata) -> Error {
    Error::NotRegular {
        path: path.to_path_buf(),
        kind: kind_of(md),
    }
}

/// `Ok(true)` for a regular file (symlinks followed), `Ok(false)` when nothing is
/// there, an error naming it for anything else (directory, FIFO, device, socket).
pub fn is_regular(path: &Path) -> Result<bool> {
    match std::fs::metadata(path) {
        Ok(md) if md.is_file() => Ok(true),
        Ok(md) => Err(not_regular(path, &md)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(Error::io("stat", path, e)),
    }
}

/// Opens a regular file for reading without ever blocking on a special file.
pub fn open_regular(path: &Path) -> Result<File> {
    let md = std::fs::metadata(path).at("open", path)?;
    if !md.is_file() {
        return Err(not_regular(path, &md));
    }
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
        .open(path)
        .at("open", path)?;
    let md = f.metadata().at("stat", path)?;
    if !md.is_file() {
        return Err(not_regular(path, &md));
    }
    Ok(f)
}

/// The whole of a regular file (see [`open_regular`]).
pub fn read(path: &Path) -> Result<Vec<u8>> {
    let mut f = open_regular(path)?;
    let mut v = Vec::new();
    f.read_to_end(&mut v).at("read", path)?;
    Ok(v)
}

/// The whole of a regular UTF-8 text file (see [`open_regular`]).
pub fn read_to_string(path: &Path) -> Result<String> {
    let mut f = open_regular(path)?;
    let mut s = String::new();
    f.read_to_string(&mut s).at("read", path)?;
    Ok(s)
}

/// Creates, or truncates, an output file for writing; never through a symbolic link
/// (`O_NOFOLLOW`), so a link planted at an output name is an error, not a way to make
/// a run as root write elsewhere. Every file gse writes is created here or by
/// [`create_new`], inside a staging directory of its own run or as a staged file.
pub fn create_output(path: &Path) -> std::io::Result<File> {
    std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o644)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NOCTTY | libc::O_CLOEXEC)
        .open(path)
}

/// Creates a new file that must not exist yet (`O_EXCL | O_NOFOLLOW`): nothing at the
/// path, not even a dangling symbolic link, is opened or replaced.
pub fn create_new(path: &Path) -> std::io::Result<File> {
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o644)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NOCTTY | libc::O_CLOEXEC)
        .open(path)
}

/// The most bytes gse reads of a JSON file it is given or finds (`config.json`,
/// `adapter_config.json`, `routing_stats.json`, `--stats`, a part's `shard.json`,
/// `modules.json`): far above what any of them holds (an adapter-only config of a
/// large MoE with its tensor hashes is a few MB).
pub const JSON_CAP: u64 = 64 << 20;
/// The most bytes of a shard index (`model.safetensors.index.json`).
pub const INDEX_CAP: u64 = 256 << 20;
/// The most bytes of a hub ref (a 40-hex commit hash and a newline).
pub const REF_CAP: u64 = 4096;

/// [`read_capped`] as UTF-8 text.
pub fn read_text_capped(path: &Path, cap: u64) -> Result<String> {
    String::from_utf8(read_capped(path, cap)?).map_err(|e| {
        Error::io(
            "read",
            path,
            std::io::Error::new(std::io::ErrorKind::InvalidData, e),
        )
    })
}

/// Whether two regular files hold the same bytes, read 1 MiB at a time (never whole).
pub fn same_contents(a: &Path, b: &Path) -> Result<bool> {
    let (mut fa, mut fb) = (open_regular(a)?, open_regular(b)?);
    if fa.metadata().at("stat", a)?.len() != fb.metadata().at("stat", b)?.len() {
        return Ok(false);
    }
    let (mut ba, mut bb) = (vec![0u8; 1 << 20], vec![0u8; 1 << 20]);
    loop {
        let n = read_full(&mut fa, &mut ba).at("read", a)?;
        let m = read_full(&mut fb, &mut bb).at("read", b)?;
        if n != m || ba[..n] != bb[..m] {
            return Ok(false);
        }
        if n == 0 {
            return Ok(true);
        }
    }
}

/// Reads until `buf` is full or the file ends.
fn read_full(f: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// The whole of a regular file of at most `cap` bytes (see [`open_regular`]): a
/// larger one is an error naming it and its size, found before anything is read, so
/// a huge or sparse file given where a small JSON file belongs costs nothing.
pub fn read_capped(path: &Path, cap: u64) -> Result<Vec<u8>> {
    let f = open_regular(path)?;
    let len = f.metadata().at("stat", path)?.len();
    if len > cap {
        return Err(Error::TooLarge {
            path: path.to_path_buf(),
            size: len,
            cap,
        });
    }
    let mut v = Vec::with_capacity(len as usize);
    // A file that grows after the check is still read only up to the cap (and one
    // byte more, to tell that it did).
    f.take(cap + 1).read_to_end(&mut v).at("read", path)?;
    if v.len() as u64 > cap {
        return Err(Error::TooLarge {
            path: path.to_path_buf(),
            size: v.len() as u64,
            cap,
        });
    }
    Ok(v)
}

/// `renameat2(from, to, flags)` (`RENAME_NOREPLACE`, `RENAME_EXCHANGE`), the raw call:
/// the caller decides what `EEXIST` and an unsupported flag (`EINVAL`, `ENOSYS`,
/// `EOPNOTSUPP`) mean. A path holding a NUL byte is `InvalidInput`.
pub fn renameat2(from: &Path, to: &Path, flags: libc::c_uint) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| std::ffi::CString::new(p.as_os_str().as_bytes());
    let (Ok(a), Ok(b)) = (c(from), c(to)) else {
        return Err(std::io::Error::from(std::io::ErrorKind::InvalidInput));
    };
    // SAFETY: two valid NUL-terminated paths.
    let rc = unsafe {
        libc::syscall(
            libc::SYS_renameat2,
            libc::AT_FDCWD,
            a.as_ptr(),
            libc::AT_FDCWD,
            b.as_ptr(),
            flags,
        )
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}
