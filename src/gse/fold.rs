//! The sum of a target's experts, `Σ_e c_e · s_e · B_e A_e`, and the two things built
//! from it: the adjusted backbone `W̃0 = round(W0 − W_res)` that init writes, and the
//! folded weight `W̃0 + Σ_e ω_e s_e B_e A_e` that merge, export and verify compute.
//!
//! One product order serves all of them: the stacked factors `Aᵀ` (`n × r'`) and
//! `(c·s·B)ᵀ` (`r' × m`) of the experts with a non-zero coefficient (`c·s` first, then
//! `·B`, in f64 from the stored values), multiplied by faer over blocks of rows
//! ([`rows_per_block`], about 512 KB of f64 whatever the weight's size), then added to
//! or subtracted from the base weight in f64 and rounded once. So verify recomputes
//! exactly the f64 values init rounded.

use faer::{Accum, Mat, MatMut, Par};

use crate::error::{Error, Result};
use crate::gse::adapter::{AdapterConfig, TargetFactors};
use crate::gse::exact::{certain, error_bound, RowTest};
use crate::io::dtype::FloatDtype;
use crate::util::simd::dispatch;

/// Σ_e coef_e · s_e · B_e A_e of one target, held as the stacked factors
/// `Aᵀ` (n × r') and `(coef·s·B)ᵀ` (r' × m) of the experts with a non-zero coefficient.
pub struct ExpertSum {
    m: usize,
    n: usize,
    at: Mat<f64>,
    bwt: Mat<f64>,
    /// Per stacked column k: `w_k = fl(coef·s)`, the stored `B[:, k]` (`bt`, `r' × m`),
    /// and `max_j |A[k, j]|`: what the exact rounding of W̃0 needs (`crate::gse::exact`).
    w: Vec<f64>,
    bt: Vec<f32>,
    amax: Vec<f64>,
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
        let (mut ws, mut bt, mut amax) = (Vec::with_capacity(r), vec![0f32; r * m], Vec::new());
        let mut col = 0;
        for &e in &used {
            let (a, b, s) = f.expert(cfg, e);
            let rk = layout.slice(e).1;
            // (coef·s) first, then ·B.
            let w = coef[e] * s as f64;
            for c in 0..rk {
                let mut mx = 0f64;
                for j in 0..n {
                    at[(j, col)] = a[c * n + j] as f64;
                    mx = mx.max((a[c * n + j] as f64).abs());
                }
                for i in 0..m {
                    bwt[(col, i)] = w * b[i * rk + c] as f64;
                    bt[col * m + i] = b[i * rk + c];
                }
                ws.push(w);
                amax.push(mx);
                col += 1;
            }
        }
        ExpertSum {
            m,
            n,
            at,
            bwt,
            w: ws,
            bt,
            amax,
        }
    }

    /// Per row i of `r0 .. r0 + nr`: `Σ_k |fl(w_k b_ik)|·max_j |a_kj|·(1 + 2⁻⁵²)`, an upper
    /// bound of `Σ_k |w_k b_ik a_kj|` for every column j.
    fn row_bounds(&self, r0: usize, nr: usize, out: &mut Vec<f64>) {
        out.clear();
        out.extend((r0..r0 + nr).map(|i| {
            let s: f64 = (0..self.rank())
                .map(|k| self.bwt[(k, i)].abs() * self.amax[k])
                .sum();
            s * (1.0 + f64::EPSILON) * (1.0 + f64::EPSILON)
        }));
    }

    /// Absolute error the products may lose to underflow: every one of the
    /// `2r' + 1` operations of an element errs by at most 2⁻¹⁰⁷⁵ times a factor below
    /// `1 + max |A|`.
    fn underflow_bound(&self) -> f64 {
        let amax = self.amax.iter().copied().fold(0.0, f64::max);
        (2 * self.rank() + 3) as f64 * 2f64.powi(-1070) * (1.0 + amax)
    }

    /// `W0_ij − Σ_k w_k b_ik a_kj`, exactly, rounded to odd in f64.
    fn exact_entry(&self, i: usize, j: usize, w0: f32) -> f64 {
        let mut s = crate::gse::exact::ExactSum::default();
        s.add_f64(w0 as f64);
        for k in 0..self.rank() {
            s.add_product(
                -1.0,
                self.w[k],
                self.bt[k * self.m + i],
                self.at[(j, k)] as f32,
            );
        }
        s.round_to_odd()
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

/// The backbone of one target exactly as init writes it: [`backbone`] of `w0` with the
/// experts of `f` weighted by their residual weights, `W̃0 = RN_dt(W0 − W_res)`. Init
/// and every rebuild of an adapter without `base/` call this one function.
pub fn adjusted(
    cfg: &AdapterConfig,
    f: &TargetFactors,
    w0: &[f32],
    dt: FloatDtype,
) -> std::result::Result<Vec<u8>, String> {
    let coef: Vec<f64> = (0..cfg.num_experts)
        .map(|e| crate::gse::scales::residual_weight(cfg, e))
        .collect();
    backbone(w0, &ExpertSum::new(cfg, f, &coef), dt)
}

/// Rows per block so that a block of f64 is about 512 KB (`2^16` values), which stays in
/// a core's L2 cache while it is filled, checked and rounded (8 MB blocks did not).
pub fn rows_per_block(m: usize, n: usize) -> usize {
    (1usize << 16).div_ceil(n.max(1)).clamp(1, m.max(1))
}

/// `W̃0 = RN_dt(W0 − Σ_e c_e s_e B_e A_e)` of one target (`w0` `[m, n]` row-major
/// f32), encoded in `dt`: the backbone init writes, with `c_e` = the residual weights.
/// The rounding is of the exact value (`crate::gse::exact`): the f64 product where it
/// certainly rounds the same, an exact sum elsewhere. A value beyond `dt`'s range is
/// an error giving its element index (the caller names the tensor), never an infinity
/// written into a checkpoint.
pub fn backbone(
    w0: &[f32],
    sum: &ExpertSum,
    dt: FloatDtype,
) -> std::result::Result<Vec<u8>, String> {
    let (m, n) = (sum.m, sum.n);
    let rows = rows_per_block(m, n);
    let max = dt.max_finite();
    let mut buf = vec![0f64; rows * n];
    let mut bounds = Vec::with_capacity(rows);
    let mut out = Vec::with_capacity(m * n * dt.size());
    let (r, tiny) = (sum.rank(), sum.underflow_bound());
    let mut r0 = 0;
    while r0 < m {
        let nr = rows.min(m - r0);
        let blk = &mut buf[..nr * n];
        sum.rows(r0, nr, blk);
        sum.row_bounds(r0, nr, &mut bounds);
        // One dispatched loop (util::simd): the passes run in the widest vectors.
        dispatch(
            #[inline(always)]
            || {
                for (i, (row, w0row)) in blk
                    .chunks_exact_mut(n)
                    .zip(w0[r0 * n..(r0 + nr) * n].chunks_exact(n))
                    .enumerate()
                {
                    // x̂ = W0 − W_res, then the one-compare test on every element (passes that
                    // vectorize); only the rare elements it leaves go through `certain` and,
                    // failing that, the exact sum.
                    for (x, &w) in row.iter_mut().zip(w0row) {
                        *x = w as f64 - *x;
                    }
                    if r == 0 {
                        continue;
                    }
                    let ri = bounds[i];
                    let fast = RowTest::new(dt, r, ri, tiny);
                    let left = row
                        .iter()
                        .fold(0usize, |a, &xh| a + !fast.certain(xh) as usize);
                    if left == 0 {
                        continue;
                    }
                    for (j, x) in row.iter_mut().enumerate() {
                        let xh = *x;
                        if !fast.certain(xh) && !certain(dt, xh, error_bound(xh, r, ri, tiny)) {
                            *x = sum.exact_entry(r0 + i, j, w0row[j]);
                        }
                    }
                }
            },
        );
        let out_of_range = |x: &f64| x.is_nan() | (x.abs() > max);
        if dispatch(
            #[inline(always)]
            || blk.iter().fold(false, |a, x| a | out_of_range(x)),
        ) {
            let k = blk.iter().position(out_of_range).unwrap_or(0);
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

/// `W̃0 + Σ ω s B A` of one target (`W̃0` the bytes of `tensor` in `file`, stored in
/// `bdt`), row block by row block, handed to `each` in f64 (`(first row, rows, values)`).
pub fn fold_blocks(
    (bytes, bdt): (&[u8], FloatDtype),
    (tensor, file): (&str, &std::path::Path),
    sum: &ExpertSum,
    m: usize,
    n: usize,
    mut each: impl FnMut(usize, usize, &[f64]) -> Result<()>,
) -> Result<()> {
    let rows = rows_per_block(m, n);
    let mut wt = vec![0f32; rows * n];
    let mut buf = vec![0f64; rows * n];
    let mut r0 = 0;
    while r0 < m {
        let nr = rows.min(m - r0);
        let (wt, blk) = (&mut wt[..nr * n], &mut buf[..nr * n]);
        bdt.decode_into(&bytes[r0 * n * bdt.size()..(r0 + nr) * n * bdt.size()], wt);
        // All finite (a pass that vectorizes), else the first that is not.
        if !dispatch(
            #[inline(always)]
            || wt.iter().fold(true, |a, x| a & x.is_finite()),
        ) {
            let i = wt.iter().position(|x| !x.is_finite()).unwrap_or(0);
            return Err(Error::NonFinite {
                tensor: tensor.to_string(),
                path: file.to_path_buf(),
                index: r0 * n + i,
                value: wt[i],
            });
        }
        sum.rows(r0, nr, blk);
        dispatch(
            #[inline(always)]
            || {
                for (x, w) in blk.iter_mut().zip(wt.iter()) {
                    *x += *w as f64;
                }
            },
        );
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

    fn one_by_one(cfg: &AdapterConfig, a: f32, b: f32, s: f32) -> TargetFactors {
        TargetFactors {
            module: "a".into(),
            m: 1,
            n: 1,
            gen_a: vec![a],
            gen_b: vec![b],
            spec_a: vec![0.0],
            spec_b: vec![0.0],
            router: vec![0.0; cfg.num_specialized_experts],
            scaling: vec![s, 1.0],
            sigma: vec![0.0; 2],
        }
    }

    #[test]
    fn backbone_rounds_the_exact_value_where_f64_lands_on_a_midpoint() {
        let c = cfg(1, 1, 1);
        // W0 = 1 + 2⁻⁸ is the bf16 midpoint between 1 and 1 + 2⁻⁷. The expert gives
        // s·b·a = 1·(−2⁻³⁰)·2⁻³⁰ = −2⁻⁶⁰, so x = W0 + 2⁻⁶⁰, just above the midpoint:
        // RN_bf16(x) = 1 + 2⁻⁷ = 0x3F81. In f64, 1 + 2⁻⁸ + 2⁻⁶⁰ is 1 + 2⁻⁸ (the
        // midpoint), whose nearest-even rounding is 1.0 = 0x3F80: the old answer.
        let f = one_by_one(&c, 2f32.powi(-30), -(2f32.powi(-30)), 1.0);
        let sum = ExpertSum::new(&c, &f, &[1.0, 0.0]);
        let w0 = [1.0f32 + 2f32.powi(-8)];
        let out = backbone(&w0, &sum, FloatDtype::Bf16).unwrap();
        assert_eq!(out, 0x3F81u16.to_le_bytes());
        // The same expert with the opposite sign: x = W0 − 2⁻⁶⁰ rounds down to 1.0.
        let f = one_by_one(&c, 2f32.powi(-30), 2f32.powi(-30), 1.0);
        let sum = ExpertSum::new(&c, &f, &[1.0, 0.0]);
        assert_eq!(
            backbone(&w0, &sum, FloatDtype::Bf16).unwrap(),
            0x3F80u16.to_le_bytes()
        );
    }

    #[test]
    fn backbone_rounds_the_exact_value_of_a_sum_f64_cannot_hold() {
        // f32 base, G = 1, E = 1 with both experts weighted 1 (coefficients 1, 1):
        // s_g·b·a = −2⁻²⁴ and s_1·b·a = −2⁻⁸⁰, so x = 1 + 2⁻²⁴ + 2⁻⁸⁰, above the f32
        // midpoint 1 + 2⁻²⁴: RN_f32(x) = 1 + 2⁻²³. The f64 sum −2⁻²⁴ − 2⁻⁸⁰ rounds to
        // −2⁻²⁴, and 1 + 2⁻²⁴ would round to even, 1.0.
        let c = cfg(1, 1, 1);
        let mut f = one_by_one(&c, 2f32.powi(-12), -(2f32.powi(-12)), 1.0);
        f.spec_a = vec![2f32.powi(-40)];
        f.spec_b = vec![-(2f32.powi(-40))];
        let sum = ExpertSum::new(&c, &f, &[1.0, 1.0]);
        let out = backbone(&[1.0], &sum, FloatDtype::F32).unwrap();
        assert_eq!(out, (1.0f32 + 2f32.powi(-23)).to_le_bytes());
        // An exact zero stays +0; a tiny negative remainder is −0 (RN of a negative).
        let f = one_by_one(&c, 1.0, 0.5, 1.0);
        let sum = ExpertSum::new(&c, &f, &[1.0, 0.0]);
        assert_eq!(backbone(&[0.5], &sum, FloatDtype::Bf16).unwrap(), [0, 0]);
        let f = one_by_one(&c, 2f32.powi(-100), 2f32.powi(-100), 1.0);
        let sum = ExpertSum::new(&c, &f, &[1.0, 0.0]);
        assert_eq!(
            backbone(&[0.0], &sum, FloatDtype::Bf16).unwrap(),
            0x8000u16.to_le_bytes()
        );
    }
}
