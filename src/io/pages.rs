//! Page-cache and mapping advice for the memory-mapped checkpoints: what keeps a
//! streaming pass's resident set at the tensors in flight and the page cache as gse
//! found it (`release`, chunk by chunk with `release_range`), and lets the kernel read
//! the next tensor ahead (`prefetch`).
//!
//! A page of an input that was not in the page cache when gse mapped the file
//! (`Residency`) is evicted again once it has been read (`posix_fadvise(DONTNEED)`):
//! a pass reads each input once, and a page cache full of other data (the usual state
//! after a download or a conversion) would otherwise reclaim one of its pages for
//! each page gse reads, which is what bounded the reads: 4.5 GB in 4.5 s of system
//! time buffered, 1.6 s with eviction behind the reader (docs/PERFORMANCE.md). Pages
//! that were cached stay cached, so a warm model stays warm for the next command.
//! Two gse runs reading one model at once (`--shard` on one machine) may evict pages
//! the other is about to read; that costs a second read from disk, nothing else.
//! All of it is advisory: gse never writes to its inputs, so a page dropped here is
//! read back unchanged by a later access.

/// Which pages of a mapped file were in the page cache when gse mapped it, one bit a
/// page (`mincore`); all of them where that cannot be told, so that nothing is evicted.
#[derive(Debug, Default)]
struct Residency {
    /// Bit `p` set: page `p` was not cached.
    uncached: Vec<u64>,
    /// Whether `mincore` told (else every page counts as cached, and as possibly
    /// uncached for read-ahead).
    known: bool,
}

impl Residency {
    /// The residency of the pages of `map`, a mapping of a whole file from offset 0.
    fn of(map: &[u8]) -> Residency {
        #[cfg(unix)]
        {
            let page = page_size();
            let pages = map.len().div_ceil(page);
            let mut uncached = vec![0u64; pages.div_ceil(64)];
            // 256 MiB of mapping per call, so the vector stays small.
            const STEP: usize = 1 << 16;
            let mut vec = vec![0u8; STEP.min(pages)];
            for p0 in (0..pages).step_by(STEP) {
                let n = STEP.min(pages - p0);
                let len = (n * page).min(map.len() - p0 * page);
                // SAFETY: the range lies inside `map`, which starts page-aligned (a
                // mapping), and `vec` holds one byte for each of its `n` pages.
                let rc = unsafe {
                    libc::mincore(
                        map.as_ptr().add(p0 * page) as *mut libc::c_void,
                        len,
                        vec.as_mut_ptr(),
                    )
                };
                if rc != 0 {
                    return Residency::default();
                }
                for (k, &v) in vec[..n].iter().enumerate() {
                    if v & 1 == 0 {
                        let p = p0 + k;
                        uncached[p / 64] |= 1 << (p % 64);
                    }
                }
            }
            Residency {
                uncached,
                known: true,
            }
        }
        #[cfg(not(unix))]
        {
            let _ = map;
            Residency::default()
        }
    }

    /// The bytes of `bytes` on pages that were not cached (`page` bytes a page), as
    /// maximal runs clipped to `bytes`.
    fn uncached_bytes(
        &self,
        bytes: std::ops::Range<usize>,
        page: usize,
    ) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        let pages = bytes.start / page..bytes.end.div_ceil(page);
        self.uncached_runs(pages)
            .map(move |r| (r.start * page).max(bytes.start)..(r.end * page).min(bytes.end))
    }

    fn was_cached(&self, page: usize) -> bool {
        self.uncached
            .get(page / 64)
            .is_none_or(|w| w & (1 << (page % 64)) == 0)
    }

    /// The runs of pages in `pages` that were not cached.
    fn uncached_runs(
        &self,
        pages: std::ops::Range<usize>,
    ) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        let mut p = pages.start;
        std::iter::from_fn(move || {
            while p < pages.end && self.was_cached(p) {
                p += 1;
            }
            let start = p;
            while p < pages.end && !self.was_cached(p) {
                p += 1;
            }
            (start < p).then_some(start..p)
        })
    }
}

/// A read-only, private memory map of a whole input file with its descriptor and
/// the residency of its pages when it was mapped: what the advice below acts on.
/// Offsets are absolute byte offsets in the file.
pub(crate) struct MappedFile {
    pub(crate) mmap: memmap2::Mmap,
    file: std::fs::File,
    residency: Residency,
}

impl MappedFile {
    /// Maps `file` whole, records which of its pages are cached (before anything is
    /// read: that is what [`MappedFile::release`] restores) and tells the kernel the
    /// file is read front to back.
    ///
    /// # Safety
    /// As [`memmap2::Mmap::map`]: the file must not be truncated or written while
    /// mapped. gse never writes to its inputs, and a concurrent external truncation
    /// faults with SIGBUS, which `crate::io::guard` turns into an error naming the file
    /// once the caller registers the map.
    pub(crate) unsafe fn map(file: std::fs::File) -> std::io::Result<MappedFile> {
        // SAFETY: the caller's contract (see above).
        let mmap = unsafe { memmap2::Mmap::map(&file) }?;
        let residency = Residency::of(&mmap);
        #[cfg(unix)]
        let _ = mmap.advise(memmap2::Advice::Sequential);
        Ok(MappedFile {
            mmap,
            file,
            residency,
        })
    }

    /// Reads the bytes at `offset` into `buf` with `pread` (`read_exact_at`): the
    /// same bytes as the map's, without mapping them (no page faults, nothing to unmap
    /// after). A file that ends before `offset + buf.len()` is an `UnexpectedEof`.
    pub(crate) fn read_at(&self, buf: &mut [u8], offset: usize) -> std::io::Result<()> {
        use std::os::unix::fs::FileExt;
        self.file.read_exact_at(buf, offset as u64)
    }

    /// Tells the kernel that the bytes `range` are no longer needed, so the resident
    /// set of a streaming pass stays at the tensors in flight instead of growing to
    /// the whole file, and the pages the pass brought into the page cache leave it
    /// again (see the module's text). Only pages wholly inside `range` are touched.
    /// Purely advisory: a later read brings back the same bytes from disk.
    pub(crate) fn release(&self, range: std::ops::Range<usize>) {
        self.advise_done(range, true);
    }

    /// Unmaps the pages wholly inside `range` but keeps them in the page cache, for a
    /// pass that reads the same bytes again soon (a hash before the tensor's use).
    pub(crate) fn unmap(&self, range: std::ops::Range<usize>) {
        self.advise_done(range, false);
    }

    fn advise_done(&self, range: std::ops::Range<usize>, evict: bool) {
        #[cfg(unix)]
        {
            let page = page_size();
            let (lo, hi) = (range.start, range.end.min(self.mmap.len()));
            let (first, end) = (lo.div_ceil(page), hi / page);
            if end > first {
                // SAFETY: MADV_DONTNEED on a read-only, file-backed private mapping only
                // drops clean page-cache mappings; contents read afterwards are unchanged
                // (gse never writes to its inputs).
                let _ = unsafe {
                    self.mmap.unchecked_advise_range(
                        memmap2::UncheckedAdvice::DontNeed,
                        first * page,
                        (end - first) * page,
                    )
                };
                if evict {
                    use std::os::fd::AsRawFd;
                    for run in self.residency.uncached_runs(first..end) {
                        // SAFETY: plain advice on an open descriptor; unmapped clean
                        // pages of a file gse only reads are dropped, nothing else.
                        unsafe {
                            libc::posix_fadvise(
                                self.file.as_raw_fd(),
                                (run.start * page) as libc::off_t,
                                (run.len() * page) as libc::off_t,
                                libc::POSIX_FADV_DONTNEED,
                            )
                        };
                    }
                }
            }
        }
        #[cfg(not(unix))]
        let _ = (range, evict);
    }

    /// Asks the kernel to read the bytes `range` ahead (`MADV_WILLNEED`), so a pass
    /// that is about to need them finds them in the page cache instead of faulting
    /// them in synchronously. Linux reads at most the larger of the device's
    /// read-ahead size and its largest request per call (`force_page_cache_ra`; the
    /// read-ahead is 128 KiB by default) and drops the rest of a longer range, so the
    /// range is asked for [`AHEAD_STEP`] at a time. Purely advisory.
    /// Pages that were cached when the file was mapped are not asked for: asking
    /// walks the page cache for nothing (2.9 % of the samples of a `verify` with
    /// every input cached). Pages evicted since then are read when touched.
    pub(crate) fn prefetch(&self, range: std::ops::Range<usize>) {
        let end = range.end.min(self.mmap.len());
        if range.start >= end {
            return;
        }
        let ask = |lo: usize, hi: usize| {
            let mut at = lo;
            while at < hi {
                let len = AHEAD_STEP.min(hi - at);
                let _ = self.mmap.advise_range(memmap2::Advice::WillNeed, at, len);
                at += len;
            }
        };
        if !self.residency.known {
            return ask(range.start, end);
        }
        #[cfg(unix)]
        for r in self.residency.uncached_bytes(range.start..end, page_size()) {
            ask(r.start, r.end);
        }
    }
}

/// Bytes per step of a chunked pass over one tensor (`Checkpoint::release_range`).
pub const CHUNK: usize = 64 << 20;

/// Bytes per read-ahead request (`MappedFile::prefetch`): the kernel's default
/// read-ahead size, so that a device with default settings reads each request whole.
pub const AHEAD_STEP: usize = 128 << 10;

/// The OS page size (4 KiB on x86-64, 16 or 64 KiB on some ARM kernels), for the
/// page-aligned ranges of `madvise`.
#[cfg(unix)]
fn page_size() -> usize {
    static PAGE: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *PAGE.get_or_init(|| {
        // SAFETY: sysconf has no preconditions; a failure returns -1.
        let p = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
        usize::try_from(p)
            .ok()
            .filter(|&p| p.is_power_of_two())
            .unwrap_or(4096)
    })
}

#[cfg(test)]
mod tests {
    use super::Residency;

    #[test]
    fn read_ahead_asks_for_the_bytes_of_uncached_pages_only() {
        // Pages 1–2 and 5 uncached, 4096-byte pages: bytes 4096..12288 and
        // 20480..24576, clipped to the range asked for.
        let r = Residency {
            uncached: vec![0b100110],
            known: true,
        };
        assert_eq!(
            r.uncached_bytes(5000..22000, 4096).collect::<Vec<_>>(),
            vec![5000..12288, 20480..22000]
        );
        assert_eq!(r.uncached_bytes(12288..20480, 4096).count(), 0);
        assert_eq!(
            r.uncached_bytes(0..30000, 4096).collect::<Vec<_>>(),
            vec![4096..12288, 20480..24576]
        );
    }

    #[test]
    fn uncached_runs_are_the_maximal_runs_of_set_bits() {
        // Pages 1–2, 64–65 and 127 uncached (bits worked by hand).
        let r = Residency {
            uncached: vec![0b110, 0b11 | 1 << 63],
            known: true,
        };
        assert_eq!(
            r.uncached_runs(0..128).collect::<Vec<_>>(),
            vec![1..3, 64..66, 127..128]
        );
        assert_eq!(
            r.uncached_runs(2..65).collect::<Vec<_>>(),
            vec![2..3, 64..65]
        );
        assert_eq!(r.uncached_runs(3..64).count(), 0);
        // Beyond the snapshot (or with none) every page counts as cached.
        assert_eq!(r.uncached_runs(128..200).count(), 0);
        assert_eq!(Residency::default().uncached_runs(0..10).count(), 0);
    }
}
