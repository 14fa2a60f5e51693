//! The one streaming pass over a checkpoint that `init` (whole, or one part of a
//! sharded run, and `join`), the dense export and `verify` run: the pieces of a
//! checkpoint in storage order ([`crate::model::plan::Plan::pieces`]) through the
//! ordered worker pool ([`crate::util::pipeline`]) under a window in bytes
//! ([`window`]); a window ahead of the workers each piece's bytes are read ahead in
//! every checkpoint the pass reads ([`Reader::prefetch`]), and once a piece's result
//! has been written they are released ([`Reader::release`]), so memory holds the
//! pieces in flight and the page cache is left as it was found (`crate::io::pages`).
//! Results reach the sink in storage order, whatever the number of workers.

use crate::error::Result;
use crate::io::checkpoint::Checkpoint;
use crate::model::plan::Piece;
use crate::util::pipeline::{ordered_map_in, Window};

/// A checkpoint a pass reads, as seen from the pieces of the checkpoint the pass is
/// over.
pub trait Reader: Sync {
    /// Asks for piece `p`'s bytes ahead of use.
    fn prefetch(&self, p: &Piece);
    /// Drops piece `p`'s pages once its result is written.
    fn release(&self, p: &Piece);
}

/// The checkpoint whose pieces the pass is over.
impl Reader for Checkpoint {
    fn prefetch(&self, p: &Piece) {
        Checkpoint::prefetch(self, &self.tensors[p.tensor], p.bytes.clone());
    }
    fn release(&self, p: &Piece) {
        self.release_range(&self.tensors[p.tensor], p.bytes.clone());
    }
}

/// A second checkpoint with the tensor names of the one the pieces are of (`verify`'s
/// backbone beside the original): a piece names the same elements of the tensor of
/// that name, in its own dtype.
pub struct Beside<'a> {
    pub pieces_of: &'a Checkpoint,
    pub other: &'a Checkpoint,
}

impl Beside<'_> {
    fn range(
        &self,
        p: &Piece,
    ) -> Option<(&crate::io::checkpoint::TensorInfo, std::ops::Range<usize>)> {
        let from = &self.pieces_of.tensors[p.tensor];
        let t = self.other.get(&from.name)?;
        let size = crate::io::dtype::dtype_bytes(t.dtype).unwrap_or(1);
        let e = p.elements(from);
        Some((t, e.start * size..e.end * size))
    }
}

impl Reader for Beside<'_> {
    fn prefetch(&self, p: &Piece) {
        if let Some((t, r)) = self.range(p) {
            self.other.prefetch(t, r);
        }
    }
    fn release(&self, p: &Piece) {
        if let Some((t, r)) = self.range(p) {
            self.other.release_range(t, r);
        }
    }
}

/// Runs `work` over `items` on `threads` workers and feeds `sink` in storage order
/// (module docs); `readers` are the checkpoints whose bytes the pieces name.
pub fn run<R, W, S>(
    items: &[Piece],
    threads: usize,
    readers: &[&dyn Reader],
    work: W,
    mut sink: S,
) -> Result<()>
where
    R: Send,
    W: Fn(&Piece) -> Result<R> + Sync,
    S: FnMut(&Piece, R) -> Result<()>,
{
    let window = window(items, threads);
    ordered_map_in(
        items,
        threads,
        &window,
        |k, p| {
            // A window ahead of the workers, the disk reads what they take next.
            for q in &items[window.ahead(k)] {
                for r in readers {
                    r.prefetch(q);
                }
            }
            work(p)
        },
        |_, p, result| {
            sink(p, result)?;
            for r in readers {
                r.release(p);
            }
            Ok(())
        },
    )
}

/// The pool window of a streaming pass over `items` on `workers` workers
/// ([`Window`]): a piece weighs its bytes, and beyond one
/// piece per worker the pieces in flight hold at most twice the largest target
/// piece per worker, and never less than [`MIN_WINDOW`]. Counting pieces instead
/// stalled the workers behind each large target while the norms between them took
/// slots (4B `full` init, window of 4 pieces: workers waiting 18 % of the time).
/// The same window's weight is how far ahead the pass reads
/// ([`Window::ahead`]).
pub fn window(items: &[Piece], workers: usize) -> Window {
    let largest = items
        .iter()
        .filter(|p| p.target.is_some())
        .map(|p| p.bytes.len() as u64)
        .max()
        .unwrap_or(0);
    let cap = (2 * workers.max(1) as u64 * largest).max(MIN_WINDOW);
    Window::weighted(items.iter().map(|p| p.bytes.len() as u64), cap)
}

/// The smallest window of [`window`], in bytes.
pub const MIN_WINDOW: u64 = 256 << 20;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_weighs_bytes_and_holds_two_largest_targets_per_worker() {
        let piece = |tensor, len: usize, target| Piece {
            tensor,
            bytes: 0..len,
            target,
        };
        let (kib, mib) = (1usize << 10, 1usize << 20);
        // Untouched 1 GiB, targets of 100 and 300 MiB, a 4 KiB norm, untouched 800 and
        // 1 MiB: pieces start at 0, 1024, 1124, 1124 MiB + 4 KiB, 1424 MiB + 4 KiB and
        // 2224 MiB + 4 KiB.
        let items = vec![
            piece(0, 1024 * mib, None),
            piece(1, 100 * mib, Some(0)),
            piece(2, 4 * kib, None),
            piece(3, 300 * mib, Some(1)),
            piece(4, 800 * mib, None),
            piece(5, mib, None),
        ];
        // 2 workers: 2·2·300 MiB = 1,200 MiB, so piece 0 names the starts in
        // [1024, 2224) MiB: pieces 1–4 (a window from the largest piece, 4 GiB, would
        // name 5 too; from the first target, 400 MiB, not 4).
        assert_eq!(window(&items, 2).ahead(0), 1..5);
        // One worker and 1 MiB targets: the floor of 256 MiB. Pieces start at 0, 1,
        // 2 and 102 MiB; piece 0 names [1, 257) MiB: 1–3 (without the floor, a 2 MiB
        // window, only 1–2).
        let small = vec![
            piece(0, mib, Some(0)),
            piece(1, mib, None),
            piece(2, 100 * mib, None),
            piece(3, mib, None),
        ];
        assert_eq!(window(&small, 1).ahead(0), 1..4);
    }
}
