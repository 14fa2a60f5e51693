//! Page-cache and mapping advice for the memory-mapped checkpoints: what keeps a
//! streaming pass's resident set at the tensors in flight and the page cache as gse
//! found it (`release`, chunk by chunk with `release_range`), and lets the kernel read
//! the next tensor ahead (`prefetch`).
//!
//! A page of an input that was not in the page cache before gse read the file
//! (`Residency`: its first 16 MiB recorded when it is mapped, the rest at the first
//! access to its data) is evicted again once it has been read (`posix_fadvise(DONTNEED)`):
//! a pass reads each input once, and a page cache full of other data (the usual state
//! after a download or a conversion) would otherwise reclaim one of its pages for
//! each page gse reads, which is what bounded the reads: 4.5 GB in 4.5 s of system
//! time buffered, 1.6 s with eviction behind the reader (docs/PERFORMANCE.md). Pages
//! that were cached stay cached, so a warm model stays warm for the next command.
//! Two gse runs reading one model at once (`--shard` on one machine) may evict pages
//! the other is about to read; that costs a second read from disk, nothing else.
//! All of it is advisory: gse never writes to its inputs, so a page dropped here is
//! read back unchanged by a later access.

/// Which pages of a mapped file were in the page cache before gse read them, one bit a
/// page (`cachestat` and `mincore`); all of them where that cannot be told, so that
/// nothing is evicted.
#[derive(Debug, Default)]
struct Residency {
    /// Bit `p` set: page `p` was not cached.
    uncached: Vec<u64>,
    /// Whether `mincore` told (else every page counts as cached, and as possibly
    /// uncached for read-ahead).
    known: bool,
}

impl Residency {
    /// The residency of the pages `pages` of `map`, a mapping of the whole file `file`
    /// from offset 0 (bits outside `pages` stay clear). Each 2 MiB is first counted by
    /// `cachestat` (Linux 6.5), 2.5 times faster than `mincore` page by page (0.094
    /// against 0.239 s for the 4B's 8.9 GB, docs/PERFORMANCE.md); only a range neither
    /// wholly cached nor wholly uncached is asked of `mincore`. Unknown (nothing
    /// evicted) when `mincore` fails.
    #[cfg_attr(not(unix), allow(unused_variables))]
    fn of(map: &[u8], file: &std::fs::File, pages: std::ops::Range<usize>) -> Residency {
        #[cfg(unix)]
        {
            let page = page_size();
            let total = map.len().div_ceil(page);
            let pages = pages.start.min(total)..pages.end.min(total);
            let mut uncached = vec![0u64; total.div_ceil(64)];
            let mut mark = |p: usize| uncached[p / 64] |= 1 << (p % 64);
            let counted = (COUNT_BYTES / page).max(1);
            let mut vec = vec![0u8; counted];
            // After a first refusal, `mincore` alone.
            let mut counting = true;
            for p0 in pages.clone().step_by(counted) {
                let n = counted.min(pages.end - p0);
                let len = (n * page).min(map.len() - p0 * page);
                let cached = counting
                    .then(|| cached_pages(file, p0 * page, len))
                    .flatten();
                counting &= cached.is_some();
                match cached {
                    Some(c) if c >= n => {}
                    Some(0) => (p0..p0 + n).for_each(&mut mark),
                    _ => {
                        // SAFETY: the range lies inside `map`, which starts page-aligned
                        // (a mapping), and `vec` holds one byte for each of its `n` pages.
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
                        (p0..p0 + n)
                            .filter(|p| vec[p - p0] & 1 == 0)
                            .for_each(&mut mark);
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
            Residency::default()
        }
    }

    /// `self` with the bits of the pages `pages` taken from `from`.
    fn with_pages_of(mut self, from: &Residency, pages: std::ops::Range<usize>) -> Residency {
        if !(self.known && from.known) {
            return Residency::default();
        }
        for p in pages {
            let (w, b) = (p / 64, 1u64 << (p % 64));
            if let (Some(dst), Some(&src)) = (self.uncached.get_mut(w), from.uncached.get(w)) {
                *dst = (*dst & !b) | (src & b);
            }
        }
        self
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
/// the residency of its pages before gse read them: what the advice below acts on.
/// Offsets are absolute byte offsets in the file.
pub(crate) struct MappedFile {
    mmap: memmap2::Mmap,
    file: std::fs::File,
    /// The residency of the first [`HEAD_BYTES`], taken when the file was mapped
    /// (before its header was read, and the kernel's read-ahead with it).
    head: Residency,
    /// The whole file's, taken at the first access to its data
    /// ([`MappedFile::data`], [`MappedFile::read_at`], the advice), with the first
    /// [`HEAD_BYTES`] from `head`. A command that reads only headers (`budget`,
    /// `inspect`) never takes it: 0.24 s for the 4B's 8.9 GB.
    residency: std::sync::OnceLock<Residency>,
}

impl MappedFile {
    /// Maps `file` whole, records which of its first pages are cached (before
    /// anything is read: that is what [`MappedFile::release`] restores, the rest is
    /// recorded before the first access to the data) and tells the kernel the file is
    /// read front to back.
    ///
    /// # Safety
    /// As [`memmap2::Mmap::map`]: the file must not be truncated or written while
    /// mapped. gse never writes to its inputs, and a concurrent external truncation
    /// faults with SIGBUS, which `crate::io::guard` turns into an error naming the file
    /// once the caller registers the map.
    pub(crate) unsafe fn map(file: std::fs::File) -> std::io::Result<MappedFile> {
        // SAFETY: the caller's contract (see above).
        let mmap = unsafe { memmap2::Mmap::map(&file) }?;
        let head = Residency::of(&mmap, &file, 0..head_pages());
        #[cfg(unix)]
        let _ = mmap.advise(memmap2::Advice::Sequential);
        Ok(MappedFile {
            mmap,
            file,
            head,
            residency: std::sync::OnceLock::new(),
        })
    }

    /// The mapped file's length in bytes.
    pub(crate) fn len(&self) -> usize {
        self.mmap.len()
    }

    /// The whole map, for reading the file's header without recording the residency
    /// of the rest (the first [`HEAD_BYTES`] were recorded when it was mapped).
    pub(crate) fn for_header(&self) -> &[u8] {
        &self.mmap
    }

    /// The mapped bytes `range` of the file's data.
    pub(crate) fn data(&self, range: std::ops::Range<usize>) -> &[u8] {
        self.residency();
        &self.mmap[range]
    }

    /// The residency before gse read the data, taken the first time it is asked for.
    fn residency(&self) -> &Residency {
        self.residency.get_or_init(|| {
            let pages = self.mmap.len().div_ceil(page_size());
            let head = head_pages().min(pages);
            Residency::of(&self.mmap, &self.file, head..pages).with_pages_of(&self.head, 0..head)
        })
    }

    /// Reads the bytes at `offset` into `buf` with `pread` (`read_exact_at`): the
    /// same bytes as the map's, without mapping them (no page faults, nothing to unmap
    /// after). A file that ends before `offset + buf.len()` is an `UnexpectedEof`.
    pub(crate) fn read_at(&self, buf: &mut [u8], offset: usize) -> std::io::Result<()> {
        use std::os::unix::fs::FileExt;
        self.residency();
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
                    for run in self.residency().uncached_runs(first..end) {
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
    /// Pages that were cached before gse read the file are not asked for: asking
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
        let residency = self.residency();
        if !residency.known {
            return ask(range.start, end);
        }
        #[cfg(unix)]
        for r in residency.uncached_bytes(range.start..end, page_size()) {
            ask(r.start, r.end);
        }
    }
}

/// Bytes of a file whose residency is recorded when it is mapped, before its header is
/// read: the header and what the kernel reads ahead of it (its read-ahead window is
/// 128 KiB by default, a few MiB on some devices).
const HEAD_BYTES: usize = 16 << 20;

/// Bytes per `cachestat` count in `Residency::of`.
const COUNT_BYTES: usize = 2 << 20;

fn head_pages() -> usize {
    HEAD_BYTES.div_ceil(page_size())
}

/// The cached pages of the bytes `off .. off + len` of `file` (`cachestat(2)`, Linux
/// 6.5 and later), or `None` where the kernel has no such call or a sandbox refuses
/// it (then `mincore` answers alone).
fn cached_pages(file: &std::fs::File, off: usize, len: usize) -> Option<usize> {
    #[cfg(all(target_os = "linux", target_arch = "x86_64"))]
    {
        use std::os::fd::AsRawFd;
        #[repr(C)]
        struct Range {
            off: u64,
            len: u64,
        }
        #[repr(C)]
        #[derive(Default)]
        struct Stat {
            nr_cache: u64,
            nr_dirty: u64,
            nr_writeback: u64,
            nr_evicted: u64,
            nr_recently_evicted: u64,
        }
        /// `__NR_cachestat`, the same on every architecture (the unified table).
        const SYS_CACHESTAT: libc::c_long = 451;
        let range = Range {
            off: off as u64,
            len: len as u64,
        };
        let mut stat = Stat::default();
        // SAFETY: both pointers are to live, properly laid out structs for the duration
        // of the call; the kernel only writes `stat`.
        let rc = unsafe {
            libc::syscall(
                SYS_CACHESTAT,
                file.as_raw_fd(),
                &range as *const Range,
                &mut stat as *mut Stat,
                0u32,
            )
        };
        (rc == 0).then_some(stat.nr_cache as usize)
    }
    #[cfg(not(all(target_os = "linux", target_arch = "x86_64")))]
    {
        let _ = (file, off, len);
        None
    }
}

/// Bytes per step of a chunked pass over one tensor (`Checkpoint::release_range`).
pub const CHUNK: usize = 64 << 20;

/// Bytes per read-ahead request (`MappedFile::prefetch`): the kernel's default
/// read-ahead size, so that a device with default settings reads each request whole.
pub const AHEAD_STEP: usize = 128 << 10;

/// The OS page size (4 KiB on x86-64, 16 or 64 KiB on some ARM kernels), for the
/// page-aligned ranges of `madvise`.
#[cfg(not(unix))]
fn page_size() -> usize {
    4096
}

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
    use super::*;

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

    #[test]
    fn the_head_snapshot_overrides_its_pages_only() {
        // The late snapshot has pages 0, 3 and 70 uncached, the early one pages 1 and
        // 70: taking pages 0..2 from the early one gives 1, 3 and 70.
        let late = Residency {
            uncached: vec![0b1001, 1 << 6],
            known: true,
        };
        let early = Residency {
            uncached: vec![0b10, 1 << 6],
            known: true,
        };
        let r = late.with_pages_of(&early, 0..2);
        assert_eq!(r.uncached, vec![0b1010, 1 << 6]);
        // Unknown either way: unknown (nothing evicted).
        assert!(!Residency::default().with_pages_of(&early, 0..2).known);
    }

    /// `cachestat`'s counts and `mincore`'s pages agree: a 6 MiB file (three counted
    /// ranges) with its first 2 MiB dropped from the page cache, single pages of the
    /// next 2 MiB read back (without read-ahead) and the rest cached again, against
    /// `mincore` alone.
    #[cfg(target_os = "linux")]
    #[test]
    fn counted_and_paged_residency_agree() {
        use std::io::Write;
        use std::os::fd::AsRawFd;
        use std::os::unix::fs::FileExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pages.bin");
        let mut f = std::fs::File::create(&path).unwrap();
        f.write_all(&vec![1u8; 6 << 20]).unwrap();
        f.sync_all().unwrap();
        drop(f);
        let file = std::fs::File::open(&path).unwrap();
        let advise = |off: usize, len: usize, what: libc::c_int| {
            // SAFETY: advice on an open descriptor.
            unsafe { libc::posix_fadvise(file.as_raw_fd(), off as i64, len as i64, what) };
        };
        advise(0, 6 << 20, libc::POSIX_FADV_DONTNEED);
        advise(0, 6 << 20, libc::POSIX_FADV_RANDOM);
        let mut page = [0u8; 4096];
        for k in (0..32).step_by(2) {
            file.read_exact_at(&mut page, ((2 << 20) + k * (64 << 10)) as u64)
                .unwrap();
        }
        let mut rest = vec![0u8; 2 << 20];
        file.read_exact_at(&mut rest, 4 << 20).unwrap();
        // SAFETY: a test file nobody else writes.
        let map = unsafe { memmap2::Mmap::map(&file) }.unwrap();
        let pages = map.len().div_ceil(page_size());
        let got = Residency::of(&map, &file, 0..pages);
        let mut vec = vec![0u8; pages];
        // SAFETY: the whole mapping, one byte a page.
        let rc = unsafe {
            libc::mincore(
                map.as_ptr() as *mut libc::c_void,
                map.len(),
                vec.as_mut_ptr(),
            )
        };
        assert_eq!(rc, 0);
        assert!(got.known);
        for (p, &v) in vec.iter().enumerate() {
            assert_eq!(got.was_cached(p), v & 1 == 1, "page {p}");
        }
        // The file was laid out as intended (or the comparison proves little).
        assert!(!got.was_cached(0) && got.was_cached(pages - 1));
        assert!((pages / 3..2 * pages / 3).any(|p| got.was_cached(p)));
        assert!((pages / 3..2 * pages / 3).any(|p| !got.was_cached(p)));
    }

    /// A map records the residency of its data at the first access, not when it is
    /// opened (a command that reads only headers never pays for it).
    #[test]
    fn the_data_residency_is_taken_at_the_first_access() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lazy.bin");
        std::fs::write(&path, vec![2u8; 1 << 16]).unwrap();
        // SAFETY: a test file nobody else writes.
        let m = unsafe { MappedFile::map(std::fs::File::open(&path).unwrap()) }.unwrap();
        assert_eq!(m.for_header()[0], 2);
        assert!(m.residency.get().is_none());
        assert_eq!(m.data(10..12), &[2, 2]);
        assert!(m.residency.get().is_some());
    }
}
