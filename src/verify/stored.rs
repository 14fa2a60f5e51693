//! A target's stored `W̃0`, fed row block by row block to the checks that read it
//! ([`super::target`], [`super::invariant`]).

use super::*;

/// A target's `W̃0` as stored, `[m, n]` row-major in the backbone's dtype.
pub(super) enum StoredWt<'a> {
    /// Bytes at hand: a rebuilt backbone's, or a transposed expert gathered.
    Bytes(&'a [u8]),
    /// Bytes `part` of tensor `t` of `base/`, read with `pread` as they are checked
    /// (each byte is read once: cheaper than faulting the mapped pages in and
    /// unmapping them, [`Checkpoint::read_chunks`]).
    Read {
        ck: &'a Checkpoint,
        t: &'a TensorInfo,
        part: std::ops::Range<usize>,
    },
}

impl StoredWt<'_> {
    /// Feeds the rows in blocks of `rows` (`row_bytes` bytes each; the last block
    /// shorter) to `f(first row, bytes)`, in order.
    pub(super) fn rows(
        &self,
        rows: usize,
        row_bytes: usize,
        mut f: impl FnMut(usize, &[u8]),
    ) -> Result<()> {
        let block = (rows * row_bytes).max(1);
        let mut r0 = 0;
        let mut feed = |b: &[u8]| {
            f(r0, b);
            r0 += rows;
        };
        match self {
            StoredWt::Bytes(b) => {
                b.chunks(block).for_each(&mut feed);
                Ok(())
            }
            StoredWt::Read { ck, t, part } => {
                ck.read_chunks(t, part.clone(), block, |b| -> Result<()> {
                    feed(b);
                    Ok(())
                })
            }
        }
    }
}
