//! A target's stored `W̃0`, fed row block by row block to the checks that read it
//! ([`super::target`], [`super::invariant`]).

use std::ops::ControlFlow;

use crate::error::Error;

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
    /// shorter) to `f(first row, bytes)`, in order, until `f` breaks: the blocks after
    /// that are not read.
    pub(super) fn rows(
        &self,
        rows: usize,
        row_bytes: usize,
        mut f: impl FnMut(usize, &[u8]) -> ControlFlow<()>,
    ) -> Result<()> {
        let block = (rows * row_bytes).max(1);
        let mut r0 = 0;
        let mut feed = |b: &[u8]| {
            let flow = f(r0, b);
            r0 += rows;
            flow
        };
        match self {
            StoredWt::Bytes(b) => {
                for c in b.chunks(block) {
                    if feed(c).is_break() {
                        break;
                    }
                }
                Ok(())
            }
            StoredWt::Read { ck, t, part } => {
                match ck.read_chunks(t, part.clone(), block, |b| match feed(b) {
                    ControlFlow::Continue(()) => Ok(()),
                    ControlFlow::Break(()) => Err(Stop::Done),
                }) {
                    Ok(()) | Err(Stop::Done) => Ok(()),
                    Err(Stop::Failed(e)) => Err(e),
                }
            }
        }
    }
}

/// How a read of [`StoredWt::rows`] ended early: the caller had what it needed, or an
/// error.
enum Stop {
    Done,
    Failed(Error),
}

impl From<Error> for Stop {
    fn from(e: Error) -> Self {
        Stop::Failed(e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 10 × 4 f32 tensor `w` (row r holds r) in a safetensors file of its own.
    fn one_tensor(dir: &std::path::Path) -> std::path::PathBuf {
        let data: Vec<u8> = (0..40u32)
            .flat_map(|k| ((k / 4) as f32).to_le_bytes())
            .collect();
        let view = safetensors::tensor::TensorView::new(Dtype::F32, vec![10, 4], &data).unwrap();
        let path = dir.join("model.safetensors");
        safetensors::serialize_to_file([("w", view)], None, &path).unwrap();
        path
    }

    /// Feeds blocks of 3 rows until the block holding row 4, then breaks: the rows
    /// seen, by first row.
    fn until_row_4(wt: &StoredWt<'_>) -> Result<Vec<usize>> {
        let mut seen = Vec::new();
        wt.rows(3, 16, |r0, bytes| {
            seen.push(r0);
            let has_4 = bytes
                .chunks_exact(16)
                .any(|row| f32::from_le_bytes(row[..4].try_into().unwrap()) == 4.0);
            if has_4 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })?;
        Ok(seen)
    }

    #[test]
    fn a_break_stops_the_rows_and_nothing_after_it_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = one_tensor(dir.path());
        let ck = Checkpoint::open(&path.to_string_lossy(), None).unwrap();
        let t = ck.require("w").unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let start = bytes.len() - 160;
        assert_eq!(
            until_row_4(&StoredWt::Bytes(&bytes[start..])).unwrap(),
            [0, 3]
        );
        // Rows 0–8 of 10 on disk: reading the last block would fail on the short file,
        // so the break must also stop the reads (blocks 0–2 and 3–5 only).
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len((start + 9 * 16) as u64)
            .unwrap();
        let read = StoredWt::Read {
            ck: &ck,
            t,
            part: 0..160,
        };
        assert_eq!(until_row_4(&read).unwrap(), [0, 3]);
        // Without a break the same read meets the end of the file, naming the tensor.
        let all = read.rows(3, 16, |_, _| ControlFlow::Continue(()));
        let err = all.unwrap_err();
        let mut msg = err.to_string();
        let mut source = std::error::Error::source(&err);
        while let Some(e) = source {
            msg += &format!(": {e}");
            source = e.source();
        }
        assert!(
            msg.contains("ends before byte") && msg.contains("tensor `w`"),
            "{msg}"
        );
    }
}
