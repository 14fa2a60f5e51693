//! Page-cache and mapping advice for the memory-mapped checkpoints: what keeps a
//! streaming pass's resident set at the tensors in flight (`release`, chunk by chunk
//! with `release_range`) and lets the kernel read the next tensor ahead (`prefetch`).
//! All of it is advisory: gse never writes to its inputs, so a page dropped here is
//! faulted back unchanged by a later read.

use crate::io::checkpoint::{Checkpoint, TensorInfo};

impl Checkpoint {
    /// Tells the kernel that the pages wholly inside this tensor's bytes are no longer
    /// needed, so the resident set of a streaming pass stays at the tensors in flight
    /// instead of growing to the whole file. Purely advisory: the map is a private
    /// read-only file mapping, so a later read faults the same bytes back in from disk.
    pub fn release(&self, t: &TensorInfo) {
        self.release_range(t, 0..t.range.len());
    }

    /// [`Checkpoint::release`] of the bytes `part` of `t`'s data (offsets within it),
    /// so a pass over a large tensor (the 778 MB embedding of a 4B) can drop what it
    /// has read chunk by chunk ([`CHUNK`]).
    pub fn release_range(&self, t: &TensorInfo, part: std::ops::Range<usize>) {
        #[cfg(unix)]
        {
            let page = page_size();
            let (lo, hi) = (
                t.range.start + part.start,
                t.range.start + part.end.min(t.range.len()),
            );
            let start = lo.div_ceil(page) * page;
            let end = hi / page * page;
            if end > start {
                let mmap = &self.shards[t.shard].mmap;
                // SAFETY: MADV_DONTNEED on a read-only, file-backed private mapping only
                // drops clean page-cache mappings; contents read afterwards are unchanged
                // (gse never writes to its inputs).
                let _ = unsafe {
                    mmap.unchecked_advise_range(
                        memmap2::UncheckedAdvice::DontNeed,
                        start,
                        end - start,
                    )
                };
            }
        }
        #[cfg(not(unix))]
        let _ = (t, part);
    }
}

/// Bytes per step of a chunked pass over one tensor ([`Checkpoint::release_range`]).
pub const CHUNK: usize = 64 << 20;

impl Checkpoint {
    /// Asks the kernel to read `t` ahead (`MADV_WILLNEED`), so a pass that is about to
    /// need it finds it in the page cache instead of faulting it in synchronously.
    /// Purely advisory.
    pub fn prefetch(&self, t: &TensorInfo) {
        if t.range.is_empty() {
            return;
        }
        let _ = self.shards[t.shard].mmap.advise_range(
            memmap2::Advice::WillNeed,
            t.range.start,
            t.range.len(),
        );
    }
}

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
