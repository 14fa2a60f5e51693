//! Large sequential output files, written around the page cache where the
//! filesystem allows it.
//!
//! A [`Sink`] collects bytes in one 8 MiB buffer aligned to 4 KiB and hands it to the
//! kernel in whole buffers through `O_DIRECT`: the device reads the buffer itself, so
//! a 9 GB `base/` costs no copy into the page cache, no dirty pages and no page
//! allocation, and it does not push other programs' cached data out. On the 4B that
//! copy was the largest single item of an init's profile (19 % of its CPU samples,
//! docs/PERFORMANCE.md). The last, partial buffer is written buffered (direct I/O
//! needs whole blocks), and [`Sink::finish`] syncs the file.
//!
//! A filesystem without direct I/O (tmpfs, some FUSE and network filesystems) refuses
//! the flag or the first write with `EINVAL`; the sink then writes buffered, which is
//! correct everywhere. Either way the bytes on disk are the same.

use std::fs::File;
use std::io::{self, Write};
use std::path::Path;

/// Alignment of buffer addresses, file offsets and lengths for direct writes (the
/// largest logical block size of common devices).
const ALIGN: usize = 4096;
/// Buffer size: one write syscall per 8 MiB (measured 1.4–2.1 GB/s direct on the
/// project machine's disk at 4–16 MiB).
const CAP: usize = 8 << 20;

/// A file written front to back; see the module documentation.
pub struct Sink {
    file: File,
    /// `CAP + ALIGN` bytes; the buffer is `buf[start..start + CAP]`, 4 KiB-aligned.
    buf: Vec<u8>,
    start: usize,
    len: usize,
    direct: bool,
}

impl Sink {
    /// Creates (or truncates) `path` for writing.
    pub fn create(path: &Path) -> io::Result<Sink> {
        Self::with_mode(crate::io::file::create_output(path)?, true)
    }

    /// A sink writing into `file`, an output file opened for writing at offset 0
    /// (a staged file, `crate::io::staging`).
    pub fn on(file: File) -> io::Result<Sink> {
        Self::with_mode(file, true)
    }

    /// A sink that never uses direct I/O (for tests of the fallback).
    #[cfg(test)]
    fn buffered_only(path: &Path) -> io::Result<Sink> {
        Self::with_mode(crate::io::file::create_output(path)?, false)
    }

    fn with_mode(file: File, want_direct: bool) -> io::Result<Sink> {
        let direct = want_direct && set_direct(&file, true).is_ok();
        let buf = vec![0u8; CAP + ALIGN];
        let start = buf.as_ptr().align_offset(ALIGN);
        Ok(Sink {
            file,
            buf,
            start,
            len: 0,
            direct,
        })
    }

    /// Whether the next full buffer goes out through direct I/O.
    pub fn is_direct(&self) -> bool {
        self.direct
    }

    /// Writes the buffered bytes, switching to buffered I/O for good when they (or a
    /// short write) would leave the file offset off a block boundary, or when the
    /// filesystem refuses a direct write.
    fn drain(&mut self) -> io::Result<()> {
        let (s, n) = (self.start, self.len);
        if self.direct && n % ALIGN != 0 {
            self.buffered()?;
        }
        let mut done = 0;
        while done < n {
            match self.file.write(&self.buf[s + done..s + n]) {
                Ok(0) => return Err(io::ErrorKind::WriteZero.into()),
                Ok(k) => {
                    done += k;
                    if self.direct && done % ALIGN != 0 {
                        self.buffered()?;
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) if self.direct && e.raw_os_error() == Some(libc::EINVAL) => {
                    self.buffered()?
                }
                Err(e) => return Err(e),
            }
        }
        self.len = 0;
        Ok(())
    }

    fn buffered(&mut self) -> io::Result<()> {
        set_direct(&self.file, false)?;
        self.direct = false;
        Ok(())
    }

    /// Writes what is left and syncs the file to disk.
    pub fn finish(mut self) -> io::Result<()> {
        self.drain()?;
        self.file.sync_all()
    }
}

impl Write for Sink {
    fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
        let k = bytes.len().min(CAP - self.len);
        let at = self.start + self.len;
        self.buf[at..at + k].copy_from_slice(&bytes[..k]);
        self.len += k;
        if self.len == CAP {
            self.drain()?;
        }
        Ok(k)
    }

    /// Writes everything buffered (the rest of the file then goes out buffered,
    /// unless the flushed length was whole blocks).
    fn flush(&mut self) -> io::Result<()> {
        self.drain()
    }
}

/// Sets or clears `O_DIRECT` on an open file (Linux allows both through `F_SETFL`).
#[cfg(target_os = "linux")]
fn set_direct(file: &File, on: bool) -> io::Result<()> {
    use std::os::fd::AsRawFd;
    let fd = file.as_raw_fd();
    // SAFETY: fcntl on a descriptor this sink owns; F_GETFL/F_SETFL touch only its
    // status flags.
    unsafe {
        let flags = libc::fcntl(fd, libc::F_GETFL);
        if flags < 0 {
            return Err(io::Error::last_os_error());
        }
        let flags = if on {
            flags | libc::O_DIRECT
        } else {
            flags & !libc::O_DIRECT
        };
        if libc::fcntl(fd, libc::F_SETFL, flags) < 0 {
            return Err(io::Error::last_os_error());
        }
    }
    Ok(())
}

#[cfg(not(target_os = "linux"))]
fn set_direct(_file: &File, on: bool) -> io::Result<()> {
    if on {
        Err(io::ErrorKind::Unsupported.into())
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bytes that differ at every position (a repeat would hide misplaced blocks).
    fn pattern(n: usize) -> Vec<u8> {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        (0..n)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 56) as u8
            })
            .collect()
    }

    /// Writes `data` in pieces of the given sizes (cycled) and reads the file back.
    fn round_trip(make: fn(&Path) -> io::Result<Sink>, data: &[u8], pieces: &[usize]) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        let mut sink = make(&path).unwrap();
        let mut at = 0;
        for &p in pieces.iter().cycle() {
            if at == data.len() {
                break;
            }
            let end = (at + p).min(data.len());
            sink.write_all(&data[at..end]).unwrap();
            at = end;
        }
        sink.finish().unwrap();
        let back = std::fs::read(&path).unwrap();
        assert_eq!(back.len(), data.len());
        assert!(back == data, "file content differs");
    }

    #[test]
    fn any_length_in_any_pieces_reads_back() {
        // Lengths around the buffer and block boundaries: empty, under one block, one
        // byte past a whole buffer, and 2.5 buffers plus an odd tail.
        for n in [0, 1, 4095, 4096, CAP - 1, CAP, CAP + 1, 5 * CAP / 2 + 4097] {
            let data = pattern(n);
            for pieces in [&[n.max(1)][..], &[8, 1_000_003, 4096, 3][..]] {
                round_trip(Sink::create, &data, pieces);
                round_trip(Sink::buffered_only, &data, pieces);
            }
        }
    }

    #[test]
    fn flush_mid_file_falls_back_and_stays_correct() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        let data = pattern(3 * CAP + 12_345);
        let mut sink = Sink::create(&path).unwrap();
        sink.write_all(&data[..100]).unwrap();
        sink.flush().unwrap();
        assert!(!sink.is_direct(), "an unaligned flush must end direct I/O");
        sink.write_all(&data[100..]).unwrap();
        sink.finish().unwrap();
        assert!(std::fs::read(&path).unwrap() == data);
    }
}
