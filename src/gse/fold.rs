//! The sum of a target's experts, `Σ_e c_e · s_e · B_e A_e`, and the two things built
//! from it: the adjusted backbone `W̃0 = round(W0 − W_res)` that init writes, and the
//! folded weight `W̃0 + Σ_e ω_e s_e B_e A_e` that merge, export and verify compute.
//!
//! One product order serves all of them: the stacked factors `Aᵀ` (`n × r'`) and
//! `(c·s·B)ᵀ` (`r' × m`) of the experts with a non-zero coefficient (`c·s` first, then
//! `·B`, in f64 from the stored values), multiplied by faer over blocks of rows
//! ([`rows_per_block`], about 8 MB of f64 whatever the weight's size), then added to
//! or subtracted from the base weight in f64 and rounded once. So verify recomputes
//! exactly the f64 values init rounded.

use faer::{Accum, Mat, MatMut, Par};

use crate::error::{Error, Result};
use crate::gse::adapter::{AdapterConfig, TargetFactors};
use crate::io::checkpoint::{Checkpoint, TensorInfo};
use crate::io::dtype::FloatDtype;

/// Σ_e coef_e · s_e · B_e A_e of one target, held as the stacked factors
/// `Aᵀ` (n × r') and `(coef·s·B)ᵀ` (r' × m) of the experts with a non-zero coefficient.
pub struct ExpertSum {
    m: usize,
    n: usize,
    at: Mat<f64>,
    bwt: Mat<f64>,
}

impl ExpertSum {
    /// `coef` has one entry per expert (generalized first, then specialized).
    pub fn new(cfg: &AdapterConfig, f: &TargetFactors, coef: &[f64]) -> ExpertSum {
        let (m, n) = (f.m, f.n);
        let used: Vec<usize> = (0..coef.len()).filter(|&e| coef[e] != 0.0).collect();
        let layout = cfg.layout();
        let r: usize = used.iter().map(|&e| layout.slice(e).1).sum();
        let mut at = Mat::<f64>::zeros(n, r);
        let mut bwt = Mat::<f64>::zeros(r, m);
        let mut col = 0;
        for &e in &used {
            let (a, b, s) = f.expert(cfg, e);
            let rk = layout.slice(e).1;
            // (coef·s) first, then ·B.
            let w = coef[e] * s as f64;
            for c in 0..rk {
                for j in 0..n {
                    at[(j, col)] = a[c * n + j] as f64;
                }
                for i in 0..m {
                    bwt[(col, i)] = w * b[i * rk + c] as f64;
                }
                col += 1;
            }
        }
        ExpertSum { m, n, at, bwt }
    }

    /// The stacked factors: `Aᵀ` (n × r') and `(coef·s·B)ᵀ` (r' × m); the sum is
    /// `((coef·s·B)ᵀ)ᵀ · (Aᵀ)ᵀ`.
    pub fn factors(&self) -> (faer::MatRef<'_, f64>, faer::MatRef<'_, f64>) {
        (self.at.as_ref(), self.bwt.as_ref())
    }

    /// Rank of the stacked product (0 when every coefficient is zero).
    pub fn rank(&self) -> usize {
        self.at.ncols()
    }

    /// Rows `r0 .. r0 + nr` of the sum, row-major, into `out` (`nr·n` values).
    pub fn rows(&self, r0: usize, nr: usize, out: &mut [f64]) {
        assert!(r0 + nr <= self.m && out.len() == nr * self.n);
        if self.rank() == 0 {
            out.fill(0.0);
            return;
        }
        // Column-major n × nr is row-major nr × n.
        let dst = MatMut::from_column_major_slice_mut(out, self.n, nr);
        faer::linalg::matmul::matmul(
            dst,
            Accum::Replace,
            self.at.as_ref(),
            self.bwt.as_ref().subcols(r0, nr),
            1.0,
            Par::Seq,
        );
    }
}

/// Rows per block so that a block of f64 is about 8 MB (`2^20` values).
pub fn rows_per_block(m: usize, n: usize) -> usize {
    (1usize << 20).div_ceil(n.max(1)).clamp(1, m.max(1))
}

/// `W̃0 = round_dt(W0 − Σ_e c_e s_e B_e A_e)` of one target (`w0` `[m, n]` row-major
/// f32), encoded in `dt`: the backbone init writes, with `c_e` = the residual weights.
/// A value beyond `dt`'s range is an error giving its element index (the caller names
/// the tensor), never an infinity written into a checkpoint.
pub fn backbone(
    w0: &[f32],
    sum: &ExpertSum,
    dt: FloatDtype,
) -> std::result::Result<Vec<u8>, String> {
    let (m, n) = (sum.m, sum.n);
    let rows = rows_per_block(m, n);
    let max = dt.max_finite();
    let mut buf = vec![0f64; rows * n];
    let mut out = Vec::with_capacity(m * n * dt.size());
    let mut r0 = 0;
    while r0 < m {
        let nr = rows.min(m - r0);
        let blk = &mut buf[..nr * n];
        sum.rows(r0, nr, blk);
        for (x, w) in blk.iter_mut().zip(&w0[r0 * n..(r0 + nr) * n]) {
            *x = *w as f64 - *x;
        }
        if let Some(k) = blk.iter().position(|x| x.is_nan() || x.abs() > max) {
            return Err(format!(
                "W̃0 element {} is {:e}, beyond the range of {dt}",
                r0 * n + k,
                blk[k]
            ));
        }
        dt.encode_f64_into(blk, &mut out);
        r0 += nr;
    }
    Ok(out)
}

/// `W̃0 + Σ ω s B A` of one target, row block by row block, handed to `each` in f64
/// (`(first row, rows, values)`).
pub fn fold_blocks(
    base: &Checkpoint,
    tb: &TensorInfo,
    sum: &ExpertSum,
    m: usize,
    n: usize,
    mut each: impl FnMut(usize, usize, &[f64]) -> Result<()>,
) -> Result<()> {
    let bdt = base.float_dtype(tb)?;
    let bytes = base.bytes(tb);
    let rows = rows_per_block(m, n);
    let mut wt = vec![0f32; rows * n];
    let mut buf = vec![0f64; rows * n];
    let mut r0 = 0;
    while r0 < m {
        let nr = rows.min(m - r0);
        let (wt, blk) = (&mut wt[..nr * n], &mut buf[..nr * n]);
        bdt.decode_into(&bytes[r0 * n * bdt.size()..(r0 + nr) * n * bdt.size()], wt);
        if let Some((i, x)) = wt.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(Error::NonFinite {
                tensor: tb.name.clone(),
                path: base.shard_path(tb).to_path_buf(),
                index: r0 * n + i,
                value: *x,
            });
        }
        sum.rows(r0, nr, blk);
        for (x, w) in blk.iter_mut().zip(wt.iter()) {
            *x += *w as f64;
        }
        each(r0, nr, blk)?;
        r0 += nr;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gse::adapter::test_config as cfg;

    #[test]
    fn expert_sum_matches_a_hand_product() {
        // G = 1, E = 1, d = 1 on a 2 × 3 target: s_0 B_0 A_0 with B_0 = [1, 2]ᵀ,
        // A_0 = [1, 0, -1], s_0 = 2 and s_1 B_1 A_1 with B_1 = [0, 1]ᵀ, A_1 = [3, 3, 3],
        // s_1 = 0.5. Coefficients (1, 2): row 0 = 2·[1, 0, -1] = [2, 0, -2];
        // row 1 = 2·2·[1, 0, -1] + 2·0.5·[3, 3, 3] = [7, 3, -1].
        let c = cfg(1, 1, 1);
        let f = TargetFactors {
            module: "a".into(),
            m: 2,
            n: 3,
            gen_a: vec![1.0, 0.0, -1.0],
            gen_b: vec![1.0, 2.0],
            spec_a: vec![3.0, 3.0, 3.0],
            spec_b: vec![0.0, 1.0],
            router: vec![0.0; 3],
            scaling: vec![2.0, 0.5],
            sigma: vec![0.0; 2],
        };
        let s = ExpertSum::new(&c, &f, &[1.0, 2.0]);
        let mut out = vec![0.0; 6];
        s.rows(0, 2, &mut out);
        assert_eq!(out, vec![2.0, 0.0, -2.0, 7.0, 3.0, -1.0]);
        let mut row1 = vec![0.0; 3];
        s.rows(1, 1, &mut row1);
        assert_eq!(row1, vec![7.0, 3.0, -1.0]);
        // A zero coefficient drops the expert: only 2·s_0 B_0 A_0 remains.
        let s = ExpertSum::new(&c, &f, &[2.0, 0.0]);
        assert_eq!(s.rank(), 1);
        s.rows(0, 2, &mut out);
        assert_eq!(out, vec![4.0, 0.0, -4.0, 8.0, 0.0, -8.0]);
    }
}
