//! Truncated singular value decomposition of one target weight, with a certificate.
//!
//! Owns the top-`k` singular triplets of one f32 weight `W` (m × n = out × in, any
//! strides; usually a row-major view `MatRef::from_row_major_slice(&buf, m, n)`):
//! `W ≈ U_k Σ_k V_kᵀ` with `s` (k, non-increasing, ≥ 0), `u` (m × k) and `v` (n × k)
//! in f64 with orthonormal columns, and the certificate that proves them:
//! `residualᵢ = max(‖W vᵢ − σᵢ uᵢ‖₂, ‖Wᵀ uᵢ − σᵢ vᵢ‖₂) / σ₁`, always recomputed from `W`
//! with f64 accumulation ([`residuals`]), never taken from the iteration's estimates.
//!
//! Truncated engine: block Golub–Kahan–Lanczos bidiagonalization with full
//! re-orthogonalization and thick restarts. Working on the tall orientation `A`
//! (`A = W` if m ≥ n, else `Wᵀ`; m ≥ n below) with block width `b = k + p`, it keeps
//! orthonormal bases `U = [U₁ … U_j]` (m × jb) and `V = [V₁ … V_j V_{j+1}]` (n × (j+1)b)
//! and the projection `H = Uᵀ A V₁..ⱼ` (jb × jb) such that
//!   `A V₁..ⱼ = U H` and `Aᵀ U = V₁..ⱼ Hᵀ + V_{j+1} L E_jᵀ`,
//! where `L` (b × b) is the R factor of the last V remainder (`R_j` is that of U_j).
//! One step costs two passes over `W` (one f32 GEMM `A·V_pending`, one `Aᵀ·U_j`, b
//! columns each, the f64 vectors rounded to f32); everything else is f64. Orthogonalization
//! subtracts the coupling the recurrence already knows (`Lᵀ` resp. `Rᵀ`), then one
//! block classical Gram–Schmidt sweep against the whole basis (more while a sweep
//! removes over half a column, Kahan–Parlett), then CholeskyQR2 (Householder QR when
//! the block is ill-conditioned). Rayleigh–Ritz on the rectangular projection
//! `K = Uᵀ A [V₁..ⱼ V_{j+1}] = [H | E_j Lᵀ]` (dense f64 SVD `K = X Θ Yᵀ`, which uses the
//! pending block too: half a step better than `H` alone) gives Ritz triplets
//! `(θᵢ, U xᵢ, V yᵢ)` with `Aᵀ uᵢ = θᵢ vᵢ` and `‖A vᵢ − θᵢ uᵢ‖ = ‖R_{j+1} y_{i,j+1}‖`,
//! estimated with the last `‖R_j‖₂` (measured 1.1–2× above the truth). Once the
//! estimates are ≤ tol·θ₁ for all k triplets the certificate is computed, and the
//! iteration resumes (aiming 10× lower) if it fails. When the basis is full (10
//! blocks, or n columns) the leading b Ritz triplets of `H` are kept (thick restart:
//! `A V_r = U_r Θ_r`, `Aᵀ U_r = V_r Θ_r + V_{j+1} L X_{last,r}`) and the pending
//! block continues the recurrence.
//! Deficient blocks (exact rank deficiency, `W = 0`) are completed with seeded random
//! orthonormal columns, so zero singular values come with an orthonormal completion.
//! Accuracy floor: the f32 products leave residuals of about 1e-7 (relative to σ₁) on
//! typical weights, more when ‖W‖_F ≫ σ₁, so a `tol` much below 1e-6 may be
//! unreachable (the result then says `converged: false` after `max_passes`).
//!
//! Invariants: total passes ≤ `max_passes` (certificate included, 2 passes, one read
//! of `W` for both products); single-threaded (`Par::Seq`); same input, options and
//! seed ⇒ bit-identical output on a given CPU (faer picks SIMD kernels at run time);
//! each triplet is sign-normalized so that the entry of largest |value| of `uᵢ` is
//! positive (first such entry on ties), `vᵢ` flipped with it. `SvdMethod::Exact`, and
//! matrices too small for the block iteration (min(m, n) < 3b), use faer's dense thin
//! SVD in f64 on the converted matrix.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::matmul::matmul;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, Conj, Mat, MatMut, MatRef, Par};

use crate::util::rng::Rng;

const PAR: Par = Par::Seq;
/// Block width is `rank + OVERSAMPLE`.
const OVERSAMPLE: usize = 16;
/// Largest Krylov basis, in blocks of width b, before a thick restart.
const MAX_BASIS_BLOCKS: usize = 10;
/// A block column whose remainder is below this fraction of ‖A‖ (estimated) is
/// treated as deficient and replaced by a random orthonormal direction. It is far
/// below the f32 rounding level of the products, so no information is lost.
const DEFICIENT: f64 = 1e-9;
/// f64 elements of `W` converted at a time by [`residuals`].
const RESIDUAL_BLOCK_ELEMS: usize = 1 << 18;
/// Passes one certificate costs (one read of `W`, both products).
const CERTIFICATE_PASSES: usize = 2;
/// Passes one Lanczos step costs.
const STEP_PASSES: usize = 2;

/// Which engine [`svd`] runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SvdMethod {
    /// Block Lanczos (Golub–Kahan) on f32 products, certified to `tol`.
    Truncated,
    /// Dense thin SVD in f64 of the whole converted matrix (slow; for checking).
    Exact,
}

/// What [`svd`] computes and how hard it may work.
#[derive(Clone, Debug)]
pub struct SvdOptions {
    /// Number of triplets wanted (k).
    pub rank: usize,
    /// Certificate tolerance: every residual relative to σ₁ must be ≤ `tol`.
    pub tol: f64,
    /// Hard bound on the passes over `W` (one pass = one block product with `W` or
    /// `Wᵀ`; the certificate counts 2). At least 4 for the truncated engine.
    pub max_passes: usize,
    /// Seed of the starting block; the caller derives it from `--seed` and the tensor name.
    pub seed: u64,
    /// Engine.
    pub method: SvdMethod,
}

impl Default for SvdOptions {
    fn default() -> Self {
        SvdOptions {
            rank: 16,
            tol: 1e-5,
            max_passes: 64,
            seed: 0,
            method: SvdMethod::Truncated,
        }
    }
}

/// The top-k singular triplets of `W` and their certificate.
#[derive(Clone, Debug)]
pub struct Svd {
    /// k singular values, non-increasing.
    pub s: Vec<f64>,
    /// m × k left singular vectors (orthonormal columns).
    pub u: Mat<f64>,
    /// n × k right singular vectors (orthonormal columns).
    pub v: Mat<f64>,
    /// Per triplet `max(‖W vᵢ − σᵢ uᵢ‖₂, ‖Wᵀ uᵢ − σᵢ vᵢ‖₂) / σ₁` (0 when `W = 0`).
    pub residuals: Vec<f64>,
    /// Passes over `W` used, certificates included (the exact engine reports 2, its
    /// certificate).
    pub passes: usize,
    /// All residuals ≤ `tol`.
    pub converged: bool,
}

/// Why [`svd`] refused or failed.
#[derive(Debug, thiserror::Error)]
pub enum SvdError {
    #[error("rank {rank} exceeds min(m, n) of a {m}×{n} matrix")]
    RankTooLarge { rank: usize, m: usize, n: usize },
    #[error("non-finite value at row {row}, column {col}")]
    NonFinite { row: usize, col: usize },
    #[error("`max_passes` is {max_passes}, the truncated svd needs at least {min}")]
    TooFewPasses { max_passes: usize, min: usize },
    #[error("`tol` must be finite and non-negative, got {tol}")]
    InvalidTolerance { tol: f64 },
    #[error(
        "f32 products overflowed although every entry is finite (largest |entry| {max_abs:e})"
    )]
    Overflow { max_abs: f32 },
    #[error("the dense svd did not converge")]
    NoConvergence,
}

/// Top-`opts.rank` singular triplets of `w` (m × n), certified; see the module doc.
pub fn svd(w: MatRef<'_, f32>, opts: &SvdOptions) -> Result<Svd, SvdError> {
    let (m, n) = w.shape();
    let k = opts.rank;
    if k > m.min(n) {
        return Err(SvdError::RankTooLarge { rank: k, m, n });
    }
    if !(opts.tol.is_finite() && opts.tol >= 0.0) {
        return Err(SvdError::InvalidTolerance { tol: opts.tol });
    }
    let b = block_width(k, m.min(n));
    let lanczos = opts.method == SvdMethod::Truncated && b.is_some();
    if lanczos && opts.max_passes < STEP_PASSES + CERTIFICATE_PASSES {
        return Err(SvdError::TooFewPasses {
            max_passes: opts.max_passes,
            min: STEP_PASSES + CERTIFICATE_PASSES,
        });
    }
    if k == 0 {
        check_finite(w)?;
        return Ok(Svd {
            s: Vec::new(),
            u: Mat::zeros(m, 0),
            v: Mat::zeros(n, 0),
            residuals: Vec::new(),
            passes: 0,
            converged: true,
        });
    }

    // Tall orientation: a = w or wᵀ with a.nrows() ≥ a.ncols().
    let tall = m >= n;
    let a = if tall { w } else { w.transpose() };
    let mut out = match b {
        Some(b) if lanczos => {
            let mut engine = Lanczos::new(a, b, Rng::new(opts.seed));
            engine.run(w, k, opts)?
        }
        _ => exact(a, w, k)?,
    };
    if !tall {
        core::mem::swap(&mut out.u, &mut out.v);
    }
    normalize_signs(out.u.as_mut(), out.v.as_mut());
    out.converged = out.residuals.iter().all(|&r| r <= opts.tol);
    Ok(out)
}

/// Certificate residuals of given triplets: `max(‖W vᵢ − sᵢ uᵢ‖₂, ‖Wᵀ uᵢ − sᵢ vᵢ‖₂) / σ₁`
/// with `σ₁ = maxᵢ sᵢ`, accumulated in f64 (W's f32 entries are exact in f64) in one
/// read of `W` (row or column blocks, whichever is contiguous). When `σ₁ = 0` a zero
/// residual is reported as 0 and a non-zero one as +∞. NaN in `W` gives NaN.
///
/// # Panics
/// If `u` is not m × k, `v` not n × k, with `k = s.len()`.
pub fn residuals(
    w: MatRef<'_, f32>,
    s: &[f64],
    u: MatRef<'_, f64>,
    v: MatRef<'_, f64>,
) -> Vec<f64> {
    let (m, n) = w.shape();
    let k = s.len();
    assert!(
        u.nrows() == m && u.ncols() == k && v.nrows() == n && v.ncols() == k,
        "residuals: u must be {m}×{k} and v {n}×{k}, got {}×{} and {}×{}",
        u.nrows(),
        u.ncols(),
        v.nrows(),
        v.ncols()
    );
    // Both residuals are symmetric under (W, u, v) → (Wᵀ, v, u): read along the
    // contiguous direction.
    if w.row_stride().unsigned_abs() == 1 && w.col_stride().unsigned_abs() != 1 {
        residuals_by_rows(w.transpose(), s, v, u)
    } else {
        residuals_by_rows(w, s, u, v)
    }
}

fn residuals_by_rows(
    a: MatRef<'_, f32>,
    s: &[f64],
    u: MatRef<'_, f64>,
    v: MatRef<'_, f64>,
) -> Vec<f64> {
    let (m, n) = a.shape();
    let k = s.len();
    let sigma1 = s.iter().copied().fold(0.0f64, f64::max);
    if k == 0 {
        return Vec::new();
    }
    let rb = (RESIDUAL_BLOCK_ELEMS / n.max(1)).clamp(1, m.max(1));
    // bt holds a block of rows of A, transposed (n × rb, column-major = A's rows).
    let mut bt = Mat::<f64>::zeros(n, rb);
    let mut av = Mat::<f64>::zeros(rb, k);
    let mut atu = Mat::<f64>::zeros(n, k);
    let mut left = vec![0.0f64; k];
    let mut r0 = 0;
    while r0 < m {
        let h = rb.min(m - r0);
        for ii in 0..h {
            let dst = bt.col_as_slice_mut(ii);
            let row = a.row(r0 + ii);
            match row.try_as_row_major() {
                Some(row) => {
                    for (d, &x) in dst.iter_mut().zip(row.as_slice()) {
                        *d = x as f64;
                    }
                }
                None => {
                    for (j, d) in dst.iter_mut().enumerate() {
                        *d = row[j] as f64;
                    }
                }
            }
        }
        let blk = bt.as_ref().subcols(0, h);
        let mut avh = av.as_mut().subrows_mut(0, h);
        matmul(avh.rb_mut(), Accum::Replace, blk.transpose(), v, 1.0, PAR);
        for i in 0..k {
            let ucol = u.col(i);
            let mut acc = 0.0;
            for ii in 0..h {
                let d = avh[(ii, i)] - s[i] * ucol[r0 + ii];
                acc += d * d;
            }
            left[i] += acc;
        }
        matmul(atu.as_mut(), Accum::Add, blk, u.subrows(r0, h), 1.0, PAR);
        r0 += h;
    }
    (0..k)
        .map(|i| {
            let vcol = v.col(i);
            let mut right = 0.0;
            for j in 0..n {
                let d = atu[(j, i)] - s[i] * vcol[j];
                right += d * d;
            }
            let abs = left[i].sqrt().max(right.sqrt());
            if abs.is_nan() {
                f64::NAN
            } else if sigma1 > 0.0 {
                abs / sigma1
            } else if abs == 0.0 {
                0.0
            } else {
                f64::INFINITY
            }
        })
        .collect()
}

/// Block width for rank k on a matrix whose small side is `small`, or `None` when the
/// block iteration has no room (a restarted basis needs 3 blocks) and the dense SVD
/// is used instead.
fn block_width(k: usize, small: usize) -> Option<usize> {
    let b = k + OVERSAMPLE;
    (k > 0 && 3 * b <= small).then_some(b)
}

/// First non-finite entry of `w`, scanning in memory order.
fn find_non_finite(w: MatRef<'_, f32>) -> Option<(usize, usize)> {
    let (m, n) = w.shape();
    if w.row_stride().unsigned_abs() == 1 {
        for j in 0..n {
            let col = w.col(j);
            for i in 0..m {
                if !col[i].is_finite() {
                    return Some((i, j));
                }
            }
        }
    } else {
        for i in 0..m {
            let row = w.row(i);
            for j in 0..n {
                if !row[j].is_finite() {
                    return Some((i, j));
                }
            }
        }
    }
    None
}

fn check_finite(w: MatRef<'_, f32>) -> Result<(), SvdError> {
    match find_non_finite(w) {
        Some((row, col)) => Err(SvdError::NonFinite { row, col }),
        None => Ok(()),
    }
}

/// The error for a product that came out non-finite.
fn product_failure(w: MatRef<'_, f32>) -> SvdError {
    match find_non_finite(w) {
        Some((row, col)) => SvdError::NonFinite { row, col },
        None => {
            let mut max_abs = 0.0f32;
            for j in 0..w.ncols() {
                for i in 0..w.nrows() {
                    max_abs = max_abs.max(w[(i, j)].abs());
                }
            }
            SvdError::Overflow { max_abs }
        }
    }
}

/// Make the entry of largest |value| of each column of `u` positive, flipping `v` with it.
fn normalize_signs(mut u: MatMut<'_, f64>, mut v: MatMut<'_, f64>) {
    for i in 0..u.ncols() {
        let mut best = 0.0f64;
        let mut sign = 1.0f64;
        for r in 0..u.nrows() {
            let x = u[(r, i)];
            if x.abs() > best {
                best = x.abs();
                sign = if x < 0.0 { -1.0 } else { 1.0 };
            }
        }
        if sign < 0.0 {
            for r in 0..u.nrows() {
                u[(r, i)] = -u[(r, i)];
            }
            for r in 0..v.nrows() {
                v[(r, i)] = -v[(r, i)];
            }
        }
    }
}

/// Singular values (non-increasing) and the thin left / right vectors asked for.
struct DenseSvd {
    s: Vec<f64>,
    u: Option<Mat<f64>>,
    v: Option<Mat<f64>>,
}

/// Dense thin SVD in f64 (`Par::Seq`).
fn dense_svd(a: MatRef<'_, f64>, with_u: bool, with_v: bool) -> Result<DenseSvd, SvdError> {
    use faer::linalg::svd::{svd as faer_svd, svd_scratch, ComputeSvdVectors};
    let (m, n) = a.shape();
    let size = m.min(n);
    let mut s = faer::diag::Diag::<f64>::zeros(size);
    let mut u = with_u.then(|| Mat::<f64>::zeros(m, size));
    let mut v = with_v.then(|| Mat::<f64>::zeros(n, size));
    let compute = |yes: bool| {
        if yes {
            ComputeSvdVectors::Thin
        } else {
            ComputeSvdVectors::No
        }
    };
    let req = svd_scratch::<f64>(
        m,
        n,
        compute(with_u),
        compute(with_v),
        PAR,
        Default::default(),
    );
    let mut buf = MemBuffer::new(req);
    faer_svd(
        a,
        s.as_mut(),
        u.as_mut().map(|u| u.as_mut()),
        v.as_mut().map(|v| v.as_mut()),
        PAR,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|_| SvdError::NoConvergence)?;
    let s = s.column_vector().iter().copied().collect();
    Ok(DenseSvd { s, u, v })
}

/// The exact engine on the tall orientation `a` (m ≥ n); `w` is the caller's matrix
/// (for error positions).
fn exact(a: MatRef<'_, f32>, w: MatRef<'_, f32>, k: usize) -> Result<Svd, SvdError> {
    check_finite(w)?;
    let a64 = Mat::<f64>::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)] as f64);
    let DenseSvd { s, u, v } = dense_svd(a64.as_ref(), true, true)?;
    let (u, v) = (u.expect("asked for u"), v.expect("asked for v"));
    drop(a64);
    let s: Vec<f64> = s[..k].to_vec();
    let u = u.subcols(0, k).to_owned();
    let v = v.subcols(0, k).to_owned();
    let residuals = residuals(a, &s, u.as_ref(), v.as_ref());
    Ok(Svd {
        s,
        u,
        v,
        residuals,
        passes: CERTIFICATE_PASSES,
        converged: false,
    })
}

/// `a · x` as an f32 GEMM (x rounded to f32), returned in f64, with its largest column norm.
fn product(a: MatRef<'_, f32>, x: MatRef<'_, f64>) -> Option<(Mat<f64>, f64)> {
    let (m, w) = (a.nrows(), x.ncols());
    let x32 = Mat::<f32>::from_fn(x.nrows(), w, |i, j| x[(i, j)] as f32);
    let mut p = Mat::<f64>::zeros(m, w);
    let mut sq = vec![0.0f64; w];
    let mut finite = true;
    if a.col_stride().unsigned_abs() == 1 {
        // Rows of `a` are contiguous: a row-major destination lets the GEMM stream
        // `a` as dot products without packing it (measured 1.7× faster at b = 32).
        let mut pt = Mat::<f32>::zeros(w, m);
        matmul(
            pt.as_mut().transpose_mut(),
            Accum::Replace,
            a,
            x32.as_ref(),
            1.0f32,
            PAR,
        );
        // Blocked transpose into the column-major f64 result.
        const CHUNK: usize = 64;
        let mut i0 = 0;
        while i0 < m {
            let h = CHUNK.min(m - i0);
            for (j, sqj) in sq.iter_mut().enumerate() {
                let dst = &mut p.col_as_slice_mut(j)[i0..i0 + h];
                let mut acc = 0.0f64;
                for (ii, d) in dst.iter_mut().enumerate() {
                    let s = pt.col_as_slice(i0 + ii)[j];
                    finite &= s.is_finite();
                    *d = s as f64;
                    acc += *d * *d;
                }
                *sqj += acc;
            }
            i0 += h;
        }
    } else {
        let mut p32 = Mat::<f32>::zeros(m, w);
        matmul(p32.as_mut(), Accum::Replace, a, x32.as_ref(), 1.0f32, PAR);
        for (j, sqj) in sq.iter_mut().enumerate() {
            for (d, &s) in p.col_as_slice_mut(j).iter_mut().zip(p32.col_as_slice(j)) {
                finite &= s.is_finite();
                *d = s as f64;
                *sqj += *d * *d;
            }
        }
    }
    if !finite {
        return None;
    }
    Some((p, sq.iter().copied().fold(0.0f64, f64::max).sqrt()))
}

/// ‖a[:, j]‖₂ by a plain sum of squares (f64 holds any f32-range value squared).
fn col_norm(a: MatRef<'_, f64>, j: usize) -> f64 {
    let col = a.col(j);
    match col.try_as_col_major() {
        Some(c) => c.as_slice().iter().map(|x| x * x).sum::<f64>().sqrt(),
        None => (0..col.nrows())
            .map(|i| col[i] * col[i])
            .sum::<f64>()
            .sqrt(),
    }
}

/// Cholesky QR, twice (CholeskyQR2): GEMM-shaped, and as accurate as Householder
/// when cond(a) ≲ 1e6; `None` when the Gram matrix is too ill-conditioned for that
/// (the caller falls back to Householder).
fn chol_qr2(a: MatRef<'_, f64>) -> Option<(Mat<f64>, Mat<f64>)> {
    let w = a.ncols();
    // Pivot floors: R_jj ≥ 1e-6·max‖a_j‖ in the first pass (orthogonality after it
    // ≈ u·cond² ≤ 1e-4), ≥ 0.1 in the second (then ≈ u·100).
    let (q1, r1) = chol_qr_once(a, 1e-12)?;
    let (q2, r2) = chol_qr_once(q1.as_ref(), 1e-2)?;
    let mut r = Mat::<f64>::zeros(w, w);
    matmul(
        r.as_mut(),
        Accum::Replace,
        r2.as_ref(),
        r1.as_ref(),
        1.0,
        PAR,
    );
    Some((q2, r))
}

/// One Cholesky QR pass: `aᵀa = RᵀR`, `Q = a R⁻¹`; `None` when a pivot R_jj² falls
/// below `min_pivot · max_j ‖a_j‖²`.
fn chol_qr_once(a: MatRef<'_, f64>, min_pivot: f64) -> Option<(Mat<f64>, Mat<f64>)> {
    let (m, w) = a.shape();
    let mut g = Mat::<f64>::zeros(w, w);
    matmul(g.as_mut(), Accum::Replace, a.transpose(), a, 1.0, PAR);
    let gmax = (0..w).map(|j| g[(j, j)]).fold(0.0f64, f64::max);
    if !(gmax > 0.0 && gmax.is_finite()) {
        return None;
    }
    let mut r = Mat::<f64>::zeros(w, w);
    for j in 0..w {
        for i in 0..j {
            let mut x = g[(i, j)];
            for l in 0..i {
                x -= r[(l, i)] * r[(l, j)];
            }
            r[(i, j)] = x / r[(i, i)];
        }
        let mut d = g[(j, j)];
        for l in 0..j {
            d -= r[(l, j)] * r[(l, j)];
        }
        if d.is_nan() || d <= min_pivot * gmax {
            return None;
        }
        r[(j, j)] = d.sqrt();
    }
    // R⁻¹ by back substitution, column by column (upper triangular).
    let mut rinv = Mat::<f64>::zeros(w, w);
    for j in 0..w {
        rinv[(j, j)] = 1.0 / r[(j, j)];
        for i in (0..j).rev() {
            let mut x = 0.0;
            for l in i + 1..=j {
                x += r[(i, l)] * rinv[(l, j)];
            }
            rinv[(i, j)] = -x / r[(i, i)];
        }
    }
    let mut q = Mat::<f64>::zeros(m, w);
    matmul(q.as_mut(), Accum::Replace, a, rinv.as_ref(), 1.0, PAR);
    Some((q, r))
}

/// Thin Householder QR (`Par::Seq`) of `a` (m × w, m ≥ w): (Q m × w, R w × w).
fn thin_qr(a: MatRef<'_, f64>) -> (Mat<f64>, Mat<f64>) {
    use faer::linalg::householder::{
        apply_block_householder_sequence_on_the_left_in_place_scratch as apply_scratch,
        apply_block_householder_sequence_on_the_left_in_place_with_conj as apply,
    };
    use faer::linalg::qr::no_pivoting::factor::{
        qr_in_place, qr_in_place_scratch, recommended_block_size,
    };
    let (m, w) = a.shape();
    let mut qr = a.to_owned();
    let bs = recommended_block_size::<f64>(m, w);
    let mut coeff = Mat::<f64>::zeros(bs, w);
    let mut buf = MemBuffer::new(qr_in_place_scratch::<f64>(
        m,
        w,
        bs,
        PAR,
        Default::default(),
    ));
    qr_in_place(
        qr.as_mut(),
        coeff.as_mut(),
        PAR,
        MemStack::new(&mut buf),
        Default::default(),
    );
    let mut r = Mat::<f64>::zeros(w, w);
    for j in 0..w {
        for i in 0..=j {
            r[(i, j)] = qr[(i, j)];
            qr[(i, j)] = if i == j { 1.0 } else { 0.0 };
        }
    }
    let mut q = Mat::<f64>::zeros(m, w);
    for j in 0..w {
        q[(j, j)] = 1.0;
    }
    let mut buf = MemBuffer::new(apply_scratch::<f64>(m, bs, w));
    apply(
        qr.as_ref(),
        coeff.as_ref(),
        Conj::No,
        q.as_mut(),
        PAR,
        MemStack::new(&mut buf),
    );
    (q, r)
}

/// Remove from `p` its components along the orthonormal `basis` by block classical
/// Gram–Schmidt, adding the coefficients to `coeff` (basis.ncols() × w). `known`
/// (row offset, block) is a coupling `basis[:, off..]ᵀ p` known from the recurrence;
/// it is subtracted first and then one full sweep suffices, otherwise two. A further
/// sweep (at most 3 in all) follows any sweep that removed more than half of a
/// column's norm ("twice is enough", Kahan–Parlett).
fn project_out(
    basis: MatRef<'_, f64>,
    mut p: MatMut<'_, f64>,
    coeff: &mut Mat<f64>,
    known: Option<(usize, MatRef<'_, f64>)>,
) {
    let (c, w) = (basis.ncols(), p.ncols());
    if c == 0 {
        return;
    }
    let mut sweeps = 2;
    if let Some((off, kn)) = known {
        let rows = kn.nrows();
        matmul(
            p.rb_mut(),
            Accum::Add,
            basis.subcols(off, rows),
            kn,
            -1.0,
            PAR,
        );
        let mut dst = coeff.as_mut().subrows_mut(off, rows);
        dst += kn;
        sweeps = 1;
    }
    let norms = |p: MatRef<'_, f64>| (0..w).map(|j| col_norm(p, j)).collect::<Vec<_>>();
    let mut before = norms(p.rb());
    let mut cj = Mat::<f64>::zeros(c, w);
    for sweep in 1..=3 {
        matmul(
            cj.as_mut(),
            Accum::Replace,
            basis.transpose(),
            p.rb(),
            1.0,
            PAR,
        );
        matmul(p.rb_mut(), Accum::Add, basis, cj.as_ref(), -1.0, PAR);
        *coeff += &cj;
        let after = norms(p.rb());
        let dropped = before.iter().zip(&after).any(|(&b0, &a0)| a0 < 0.5 * b0);
        if sweep >= sweeps && !dropped {
            break;
        }
        before = after;
    }
}

/// Orthonormalize the block `p` against the orthonormal `basis` and within itself:
/// on return `p` holds Q with `p_original = basis·C + Q·R` (up to `thr` per column)
/// and `[basis Q]` orthonormal; returns (C, R). Columns whose remainder is ≤ `thr`
/// are replaced by random orthonormal directions (their row of R is zero).
fn orthonormalize(
    basis: MatRef<'_, f64>,
    p: &mut Mat<f64>,
    known: Option<(usize, MatRef<'_, f64>)>,
    thr: f64,
    rng: &mut Rng,
) -> (Mat<f64>, Mat<f64>) {
    let w = p.ncols();
    let mut coeff = Mat::<f64>::zeros(basis.ncols(), w);
    project_out(basis, p.as_mut(), &mut coeff, known);
    let (q, r) = chol_qr2(p.as_ref()).unwrap_or_else(|| thin_qr(p.as_ref()));
    if (0..w).all(|j| r[(j, j)].abs() > thr) {
        *p = q;
        return (coeff, r);
    }
    // Rare path (a deficient block, e.g. W = 0 or exactly low rank): column-wise
    // Gram–Schmidt, twice, with random replacement of the deficient columns.
    let mut r = Mat::<f64>::zeros(w, w);
    for j in 0..w {
        for _ in 0..2 {
            let (done, mut rest) = p.as_mut().split_at_col_mut(j);
            let mut col = rest.rb_mut().subcols_mut(0, 1);
            let c = project_out_once(basis, col.rb_mut());
            for (i, ci) in c.iter().enumerate() {
                coeff[(i, j)] += ci;
            }
            let d = project_out_once(done.rb(), col.rb_mut());
            for (i, di) in d.iter().enumerate() {
                r[(i, j)] += di;
            }
        }
        let nrm = p.col(j).norm_l2();
        if nrm > thr {
            r[(j, j)] = nrm;
        } else {
            // A random direction keeps at least ~1/√2 of its norm after projection
            // on a basis this small relative to the dimension; retry a few times.
            for _ in 0..8 {
                for x in p.col_as_slice_mut(j).iter_mut() {
                    *x = rng.normal();
                }
                let n0 = p.col(j).norm_l2();
                for _ in 0..2 {
                    let (done, mut rest) = p.as_mut().split_at_col_mut(j);
                    let mut col = rest.rb_mut().subcols_mut(0, 1);
                    project_out_once(basis, col.rb_mut());
                    project_out_once(done.rb(), col.rb_mut());
                }
                if p.col(j).norm_l2() > 1e-3 * n0 {
                    break;
                }
            }
        }
        let inv = 1.0 / p.col(j).norm_l2();
        p.col_as_slice_mut(j).iter_mut().for_each(|x| *x *= inv);
    }
    (coeff, r)
}

/// One classical Gram–Schmidt sweep of the column `x` against the orthonormal `basis`;
/// returns the coefficients.
fn project_out_once(basis: MatRef<'_, f64>, mut x: MatMut<'_, f64>) -> Vec<f64> {
    let c_len = basis.ncols();
    if c_len == 0 {
        return Vec::new();
    }
    let mut c = Mat::<f64>::zeros(c_len, 1);
    matmul(
        c.as_mut(),
        Accum::Replace,
        basis.transpose(),
        x.rb(),
        1.0,
        PAR,
    );
    matmul(x.rb_mut(), Accum::Add, basis, c.as_ref(), -1.0, PAR);
    (0..c_len).map(|i| c[(i, 0)]).collect()
}

/// Ritz triplets of a projection `X Θ Yᵀ`: `(θᵢ, U xᵢ, V[:, ..v_cols] yᵢ)`.
struct Ritz {
    theta: Vec<f64>,
    /// Left vectors, only when the Ritz vectors are to be formed.
    x: Option<Mat<f64>>,
    y: Mat<f64>,
    /// Columns of V the right vectors refer to.
    v_cols: usize,
    /// Estimated residual of each triplet (absolute).
    est: Vec<f64>,
}

/// Block Golub–Kahan–Lanczos state on the tall orientation `a` (m ≥ n).
struct Lanczos<'a> {
    a: MatRef<'a, f32>,
    b: usize,
    cap: usize,
    /// m × cap, the first `cu` columns in use.
    u: Mat<f64>,
    /// n × cap, the first `cu + b` columns in use (the pending block last).
    v: Mat<f64>,
    /// cap × cap, `Uᵀ A V` on the first cu × cu.
    h: Mat<f64>,
    cu: usize,
    /// R factor of the last V remainder (b × b): `Aᵀ U_last = … + V_pending L`.
    tail: Mat<f64>,
    /// `Uᵀ A V_pending` (row offset into U, block), known from the recurrence.
    coupling: (usize, Mat<f64>),
    /// ‖R‖₂ of the last U-side step, a proxy for the next one.
    r_norm: f64,
    passes: usize,
    /// Running estimate of ‖A‖ (largest product column norm seen).
    scale: f64,
    rng: Rng,
}

impl<'a> Lanczos<'a> {
    fn new(a: MatRef<'a, f32>, b: usize, mut rng: Rng) -> Self {
        let (m, n) = a.shape();
        let cap = (MAX_BASIS_BLOCKS * b).min(n);
        let mut start = Mat::<f64>::from_fn(n, b, |_, _| rng.normal());
        let empty = Mat::<f64>::zeros(n, 0);
        orthonormalize(empty.as_ref(), &mut start, None, 0.0, &mut rng);
        let mut v = Mat::<f64>::zeros(n, cap);
        v.as_mut().subcols_mut(0, b).copy_from(&start);
        Lanczos {
            a,
            b,
            cap,
            u: Mat::zeros(m, cap),
            v,
            h: Mat::zeros(cap, cap),
            cu: 0,
            tail: Mat::zeros(b, b),
            coupling: (0, Mat::zeros(0, b)),
            r_norm: 0.0,
            passes: 0,
            scale: 0.0,
            rng,
        }
    }

    /// One block step: U_j from A V_pending, the next V_pending from Aᵀ U_j. Two passes.
    fn step(&mut self) -> Option<()> {
        let (b, cu) = (self.b, self.cu);
        debug_assert!(cu + 2 * b <= self.cap);
        let (mut p, pn) = product(self.a, self.v.as_ref().subcols(cu, b))?;
        self.passes += 1;
        self.scale = self.scale.max(pn);
        let (off, ref cpl) = self.coupling;
        let known = (cpl.nrows() > 0).then(|| (off, cpl.as_ref()));
        let thr = DEFICIENT * self.scale;
        let (coeff, r) = orthonormalize(
            self.u.as_ref().subcols(0, cu),
            &mut p,
            known,
            thr,
            &mut self.rng,
        );
        self.h
            .as_mut()
            .submatrix_mut(0, cu, cu, b)
            .copy_from(&coeff);
        self.h.as_mut().submatrix_mut(cu, cu, b, b).copy_from(&r);
        self.u.as_mut().subcols_mut(cu, b).copy_from(&p);
        self.cu = cu + b;
        self.r_norm = dense_svd(r.as_ref(), false, false).map_or(f64::INFINITY, |d| d.s[0]);

        let (mut z, zn) = product(self.a.transpose(), self.u.as_ref().subcols(cu, b))?;
        self.passes += 1;
        self.scale = self.scale.max(zn);
        // U_jᵀ A V = [0 … 0 R]: the only known coupling is Rᵀ on the pending block.
        let rt = r.transpose().to_owned();
        let thr = DEFICIENT * self.scale;
        let (_, l) = orthonormalize(
            self.v.as_ref().subcols(0, cu + b),
            &mut z,
            Some((cu, rt.as_ref())),
            thr,
            &mut self.rng,
        );
        self.v.as_mut().subcols_mut(cu + b, b).copy_from(&z);
        self.coupling = (cu, l.transpose().to_owned());
        self.tail = l;
        Some(())
    }

    /// Rayleigh–Ritz on the square `H = Uᵀ A V[:, ..cu]`; these triplets satisfy
    /// `A vᵢ = θᵢ uᵢ`, as a thick restart needs.
    fn ritz_square(&self) -> Result<Ritz, SvdError> {
        let c = self.cu;
        let d = dense_svd(self.h.as_ref().submatrix(0, 0, c, c), true, true)?;
        let (theta, x, y) = (d.s, d.u, d.v.expect("asked for v"));
        Ok(Ritz {
            theta,
            x,
            y,
            v_cols: c,
            est: Vec::new(),
        })
    }

    /// Rayleigh–Ritz on the rectangular `K = Uᵀ A V = [H | coupling]` (cu × (cu + b)),
    /// which also uses the pending block: `Aᵀ uᵢ = θᵢ vᵢ` exactly and
    /// `A vᵢ − θᵢ uᵢ = (I − UUᵀ) A V_pending y_{i,pending}`, estimated by
    /// `‖R_last‖₂ ‖y_{i,pending}‖` (the next R is not known before the next pass).
    fn ritz_rect(&self, with_x: bool) -> Result<Ritz, SvdError> {
        let (b, c) = (self.b, self.cu);
        let mut k = Mat::<f64>::zeros(c, c + b);
        k.as_mut()
            .submatrix_mut(0, 0, c, c)
            .copy_from(self.h.as_ref().submatrix(0, 0, c, c));
        let (off, ref cpl) = self.coupling;
        k.as_mut()
            .submatrix_mut(off, c, cpl.nrows(), b)
            .copy_from(cpl);
        let d = dense_svd(k.as_ref(), with_x, true)?;
        let (theta, x, y) = (d.s, d.u, d.v.expect("asked for v"));
        let est = (0..c)
            .map(|i| self.r_norm * col_norm(y.as_ref().subrows(c, b), i))
            .collect();
        Ok(Ritz {
            theta,
            x,
            y,
            v_cols: c + b,
            est,
        })
    }

    /// The leading `r` Ritz vectors: (U X_r, V Y_r).
    fn vectors(&self, ritz: &Ritz, r: usize) -> (Mat<f64>, Mat<f64>) {
        let mut u = Mat::<f64>::zeros(self.u.nrows(), r);
        let mut v = Mat::<f64>::zeros(self.v.nrows(), r);
        let ub = self.u.as_ref().subcols(0, self.cu);
        let vb = self.v.as_ref().subcols(0, ritz.v_cols);
        matmul(
            u.as_mut(),
            Accum::Replace,
            ub,
            ritz.x
                .as_ref()
                .expect("left Ritz vectors computed")
                .subcols(0, r),
            1.0,
            PAR,
        );
        matmul(
            v.as_mut(),
            Accum::Replace,
            vb,
            ritz.y.as_ref().subcols(0, r),
            1.0,
            PAR,
        );
        (u, v)
    }

    /// Thick restart: keep the leading `r` square Ritz triplets and the pending block.
    /// Then `A V_r = U_r Θ_r` and `Aᵀ U_r = V_r Θ_r + V_pending L X_{last,r}`.
    fn restart(&mut self, r: usize) -> Result<(), SvdError> {
        let (b, c) = (self.b, self.cu);
        let ritz = self.ritz_square()?;
        let (u, v) = self.vectors(&ritz, r);
        let pending = self.v.as_ref().subcols(c, b).to_owned();
        self.u.as_mut().subcols_mut(0, r).copy_from(&u);
        self.v.as_mut().subcols_mut(0, r).copy_from(&v);
        self.v.as_mut().subcols_mut(r, b).copy_from(&pending);
        self.h.as_mut().submatrix_mut(0, 0, c, c).fill(0.0);
        for i in 0..r {
            self.h[(i, i)] = ritz.theta[i];
        }
        let mut lx = Mat::<f64>::zeros(b, r);
        let x = ritz.x.as_ref().expect("square Ritz has left vectors");
        let last = x.as_ref().submatrix(c - b, 0, b, r);
        matmul(
            lx.as_mut(),
            Accum::Replace,
            self.tail.as_ref(),
            last,
            1.0,
            PAR,
        );
        self.coupling = (0, lx.transpose().to_owned());
        self.cu = r;
        Ok(())
    }

    fn run(&mut self, w: MatRef<'_, f32>, k: usize, opts: &SvdOptions) -> Result<Svd, SvdError> {
        let b = self.b;
        let mut target = opts.tol;
        loop {
            if self.step().is_none() {
                return Err(product_failure(w));
            }
            let rz = self.ritz_rect(false)?;
            let theta1 = rz.theta[0];
            let est_max = rz.est[..k].iter().copied().fold(0.0f64, f64::max);
            let est_rel = if theta1 > 0.0 { est_max / theta1 } else { 0.0 };
            let can_step = self.passes + STEP_PASSES + CERTIFICATE_PASSES <= opts.max_passes;
            if est_rel <= target || !can_step {
                let rz = self.ritz_rect(true)?;
                let (u, v) = self.vectors(&rz, k);
                let s = rz.theta[..k].to_vec();
                let res = residuals(self.a, &s, u.as_ref(), v.as_ref());
                self.passes += CERTIFICATE_PASSES;
                let ok = res.iter().all(|&r| r <= opts.tol);
                let can_step = self.passes + STEP_PASSES + CERTIFICATE_PASSES <= opts.max_passes;
                if ok || !can_step {
                    return Ok(Svd {
                        s,
                        u,
                        v,
                        residuals: res,
                        passes: self.passes,
                        converged: ok,
                    });
                }
                // The estimate was optimistic (or the f32 floor is near): aim lower.
                target = target.min(est_rel) * 0.1;
            }
            if self.cu + 2 * b > self.cap {
                self.restart(b)?;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPS32: f64 = f32::EPSILON as f64;

    /// Orthonormal m × r (QR of a seeded Gaussian).
    fn orthonormal(m: usize, r: usize, rng: &mut Rng) -> Mat<f64> {
        let g = Mat::<f64>::from_fn(m, r, |_, _| rng.normal());
        let (q, _) = thin_qr(g.as_ref());
        q
    }

    /// Row-major f32 buffer of `U diag(sig) Vᵀ + noise·G` (m × n).
    fn spectral(m: usize, n: usize, sig: &[f64], noise: f64, seed: u64) -> Vec<f32> {
        let mut rng = Rng::new(seed);
        let r = sig.len();
        let u = orthonormal(m, r, &mut rng);
        let v = orthonormal(n, r, &mut rng);
        let mut us = u.clone();
        for j in 0..r {
            for i in 0..m {
                us[(i, j)] *= sig[j];
            }
        }
        let mut w = Mat::<f64>::zeros(m, n);
        matmul(
            w.as_mut(),
            Accum::Replace,
            us.as_ref(),
            v.transpose(),
            1.0,
            PAR,
        );
        let mut buf = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                buf[i * n + j] = (w[(i, j)] + noise * rng.normal()) as f32;
            }
        }
        buf
    }

    fn power_law(r: usize, c: f64) -> Vec<f64> {
        (1..=r).map(|i| c * (i as f64).powf(-0.5)).collect()
    }

    fn gaussian(m: usize, n: usize, seed: u64) -> Vec<f32> {
        let mut rng = Rng::new(seed);
        (0..m * n).map(|_| rng.normal() as f32).collect()
    }

    fn opts(rank: usize) -> SvdOptions {
        SvdOptions {
            rank,
            seed: 42,
            ..SvdOptions::default()
        }
    }

    fn max_ortho_err(q: MatRef<'_, f64>) -> f64 {
        let k = q.ncols();
        let mut g = Mat::<f64>::zeros(k, k);
        matmul(g.as_mut(), Accum::Replace, q.transpose(), q, 1.0, PAR);
        let mut e = 0.0f64;
        for i in 0..k {
            for j in 0..k {
                let t = if i == j { 1.0 } else { 0.0 };
                e = e.max((g[(i, j)] - t).abs());
            }
        }
        e
    }

    /// Everything a certified result must satisfy, whatever the matrix.
    fn check_invariants(w: MatRef<'_, f32>, r: &Svd, o: &SvdOptions) {
        let k = o.rank;
        assert_eq!(r.s.len(), k);
        assert_eq!((r.u.nrows(), r.u.ncols()), (w.nrows(), k));
        assert_eq!((r.v.nrows(), r.v.ncols()), (w.ncols(), k));
        assert!(
            r.s.windows(2).all(|p| p[0] >= p[1]),
            "s not sorted: {:?}",
            r.s
        );
        assert!(r.s.iter().all(|&x| x >= 0.0));
        assert!(max_ortho_err(r.u.as_ref()) < 1e-10);
        assert!(max_ortho_err(r.v.as_ref()) < 1e-10);
        if o.method == SvdMethod::Truncated {
            assert!(
                r.passes <= o.max_passes,
                "{} passes > {}",
                r.passes,
                o.max_passes
            );
        }
        // The reported certificate is the one `residuals` recomputes.
        let again = residuals(w, &r.s, r.u.as_ref(), r.v.as_ref());
        for (a, b) in again.iter().zip(&r.residuals) {
            assert!((a - b).abs() <= 1e-12, "{a} vs {b}");
        }
        assert_eq!(r.converged, r.residuals.iter().all(|&x| x <= o.tol));
        // Sign convention: the entry of largest |value| of each uᵢ is positive.
        for i in 0..k {
            let col = r.u.col(i);
            let mut best = 0.0f64;
            let mut val = 0.0f64;
            for x in col.iter() {
                if x.abs() > best {
                    best = x.abs();
                    val = *x;
                }
            }
            assert!(val >= 0.0);
        }
    }

    /// Truncated and exact agree: every σᵢ within 2·tol·σ₁ (a residual ε bounds the
    /// distance of a Ritz value to the spectrum by √2·ε), plus the f32 noise floor.
    fn check_against_exact(w: MatRef<'_, f32>, o: &SvdOptions) -> Svd {
        let t = svd(w, o).unwrap();
        check_invariants(w, &t, o);
        assert!(t.converged, "not converged: {:?}", t.residuals);
        let eo = SvdOptions {
            method: SvdMethod::Exact,
            ..o.clone()
        };
        let e = svd(w, &eo).unwrap();
        check_invariants(w, &e, &eo);
        assert!(
            e.residuals.iter().all(|&x| x < 1e-12),
            "exact residuals {:?}",
            e.residuals
        );
        for i in 0..o.rank {
            let d = (t.s[i] - e.s[i]).abs() / e.s[0];
            assert!(
                d <= 2.0 * o.tol + 10.0 * EPS32,
                "σ{} {} vs exact {} ({d:e})",
                i + 1,
                t.s[i],
                e.s[i]
            );
        }
        t
    }

    #[test]
    fn tall_decaying_plus_noise_matches_exact() {
        let (m, n) = (300, 160);
        let buf = spectral(m, n, &power_law(64, 3.0), 1e-3, 1);
        let w = MatRef::from_row_major_slice(&buf, m, n);
        let t = check_against_exact(w, &opts(16));
        assert!(t.passes > 2, "the block iteration ran");
    }

    #[test]
    fn wide_exponential_decay_matches_exact() {
        let (m, n) = (128, 320);
        let sig: Vec<f64> = (0..64).map(|i| (-(i as f64) / 8.0).exp()).collect();
        let buf = spectral(m, n, &sig, 1e-4, 2);
        check_against_exact(MatRef::from_row_major_slice(&buf, m, n), &opts(16));
    }

    #[test]
    fn square_full_power_law_needs_restart_and_matches_exact() {
        // σᵢ ∝ i^-0.5 over the whole spectrum: slow decay, the basis (capped at n)
        // fills before convergence, so this goes through thick restarts.
        let n = 200;
        let buf = spectral(n, n, &power_law(n, 1.0), 0.0, 3);
        let w = MatRef::from_row_major_slice(&buf, n, n);
        let t = check_against_exact(w, &opts(16));
        // The basis holds n columns: (n − b)/b steps fit before the first restart.
        let b = 16 + OVERSAMPLE;
        let before_restart = STEP_PASSES * ((n - b) / b) + CERTIFICATE_PASSES;
        assert!(t.passes > before_restart, "{} passes: no restart", t.passes);
    }

    #[test]
    fn column_major_view_matches_row_major() {
        let (m, n) = (240, 120);
        let buf = spectral(m, n, &power_law(40, 1.0), 1e-3, 4);
        let row = MatRef::from_row_major_slice(&buf, m, n);
        let col = row.to_owned();
        let o = opts(12);
        let a = svd(row, &o).unwrap();
        let b = svd(col.as_ref(), &o).unwrap();
        check_invariants(col.as_ref(), &b, &o);
        assert!(a.converged && b.converged);
        for i in 0..12 {
            assert!((a.s[i] - b.s[i]).abs() <= 2.0 * o.tol * a.s[0]);
        }
    }

    #[test]
    fn rank_deficient_has_zero_tail_and_orthonormal_completion() {
        let (m, n) = (200, 120);
        let sig = [5.0, 4.0, 3.0, 2.0, 1.0];
        let buf = spectral(m, n, &sig, 0.0, 5);
        let w = MatRef::from_row_major_slice(&buf, m, n);
        let o = opts(16);
        let t = svd(w, &o).unwrap();
        check_invariants(w, &t, &o);
        assert!(t.converged, "{:?}", t.residuals);
        for (i, &s) in sig.iter().enumerate() {
            // W is rounded to f32: its singular values move by ≲ ‖E‖₂ ≤ ‖E‖_F ≈ u·‖W‖_F.
            assert!(
                (t.s[i] - s).abs() <= 1e-5 * sig[0],
                "σ{} = {}",
                i + 1,
                t.s[i]
            );
        }
        for i in sig.len()..16 {
            assert!(
                t.s[i] <= 100.0 * EPS32 * sig[0],
                "σ{} = {} should be ~0",
                i + 1,
                t.s[i]
            );
        }
    }

    #[test]
    fn exactly_low_rank_with_zero_columns_matches_exact() {
        // W = [G 0] with G 220 × 40: rank 40 < the Krylov basis, and W's zero
        // columns make some products exactly zero (deficient blocks).
        let (m, n, r) = (220, 150, 40);
        let g = gaussian(m, r, 13);
        let mut buf = vec![0f32; m * n];
        for i in 0..m {
            buf[i * n..i * n + r].copy_from_slice(&g[i * r..(i + 1) * r]);
        }
        let w = MatRef::from_row_major_slice(&buf, m, n);
        check_against_exact(w, &opts(16));
    }

    #[test]
    fn overflowing_products_are_an_error() {
        let buf = vec![1e38f32; 150 * 100];
        let w = MatRef::from_row_major_slice(&buf, 150, 100);
        assert!(matches!(svd(w, &opts(8)), Err(SvdError::Overflow { .. })));
    }

    #[test]
    fn zero_matrix_is_certified() {
        let (m, n) = (150, 100);
        let buf = vec![0f32; m * n];
        let w = MatRef::from_row_major_slice(&buf, m, n);
        for method in [SvdMethod::Truncated, SvdMethod::Exact] {
            let o = SvdOptions { method, ..opts(8) };
            let t = svd(w, &o).unwrap();
            check_invariants(w, &t, &o);
            assert!(t.converged);
            assert!(t.s.iter().all(|&s| s == 0.0));
            assert!(t.residuals.iter().all(|&r| r == 0.0));
        }
    }

    #[test]
    fn flat_gaussian_stops_within_the_pass_bound() {
        let (m, n) = (300, 200);
        let buf = gaussian(m, n, 6);
        let w = MatRef::from_row_major_slice(&buf, m, n);
        for max_passes in [4, 5, 20] {
            let o = SvdOptions {
                max_passes,
                tol: 1e-9,
                ..opts(16)
            };
            let t = svd(w, &o).unwrap();
            check_invariants(w, &t, &o);
            // A flat spectrum cannot be resolved to 1e-9 in so few passes; the result
            // is still a set of orthonormal Ritz triplets with honest residuals.
            assert!(!t.converged);
            assert!(t.residuals.iter().any(|&r| r > o.tol));
        }
    }

    #[test]
    fn deterministic_for_a_seed() {
        let (m, n) = (260, 130);
        let buf = spectral(m, n, &power_law(64, 2.0), 1e-3, 7);
        let w = MatRef::from_row_major_slice(&buf, m, n);
        let o = opts(16);
        let a = svd(w, &o).unwrap();
        let b = svd(w, &o).unwrap();
        let bits = |r: &Svd| {
            let mut v: Vec<u64> =
                r.s.iter()
                    .chain(&r.residuals)
                    .map(|x| x.to_bits())
                    .collect();
            for j in 0..r.u.ncols() {
                v.extend(r.u.col(j).iter().map(|x| x.to_bits()));
                v.extend(r.v.col(j).iter().map(|x| x.to_bits()));
            }
            v.push(r.passes as u64);
            v
        };
        assert_eq!(bits(&a), bits(&b));
        // Another seed gives the same triplets up to the certified tolerance.
        let c = svd(
            w,
            &SvdOptions {
                seed: 43,
                ..o.clone()
            },
        )
        .unwrap();
        for i in 0..16 {
            assert!((a.s[i] - c.s[i]).abs() <= 2.0 * o.tol * a.s[0]);
        }
    }

    #[test]
    fn small_matrix_uses_the_dense_path() {
        let (m, n) = (20, 12);
        let buf = gaussian(m, n, 8);
        let w = MatRef::from_row_major_slice(&buf, m, n);
        let o = opts(4);
        let t = svd(w, &o).unwrap();
        check_invariants(w, &t, &o);
        assert!(t.converged);
        assert_eq!(t.passes, CERTIFICATE_PASSES);
        // Full rank: k = min(m, n) works too.
        let t = svd(w, &opts(12)).unwrap();
        check_invariants(w, &t, &opts(12));
    }

    #[test]
    fn rank_above_min_dim_is_an_error() {
        let buf = vec![1f32; 10 * 6];
        let w = MatRef::from_row_major_slice(&buf, 10, 6);
        match svd(w, &opts(7)) {
            Err(SvdError::RankTooLarge {
                rank: 7,
                m: 10,
                n: 6,
            }) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn non_finite_input_is_an_error_with_its_position() {
        let (m, n) = (150, 100);
        for (bad, method) in [
            (f32::NAN, SvdMethod::Truncated),
            (f32::INFINITY, SvdMethod::Truncated),
            (f32::NAN, SvdMethod::Exact),
        ] {
            let mut buf = gaussian(m, n, 9);
            buf[17 * n + 33] = bad;
            let w = MatRef::from_row_major_slice(&buf, m, n);
            match svd(w, &SvdOptions { method, ..opts(8) }) {
                Err(SvdError::NonFinite { row: 17, col: 33 }) => {}
                other => panic!("{other:?}"),
            }
            // Same position through a wide (transposed) view.
            match svd(w.transpose(), &SvdOptions { method, ..opts(8) }) {
                Err(SvdError::NonFinite { row: 33, col: 17 }) => {}
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn invalid_options_are_errors() {
        let buf = gaussian(150, 100, 10);
        let w = MatRef::from_row_major_slice(&buf, 150, 100);
        assert!(matches!(
            svd(
                w,
                &SvdOptions {
                    max_passes: 3,
                    ..opts(8)
                }
            ),
            Err(SvdError::TooFewPasses {
                max_passes: 3,
                min: 4
            })
        ));
        assert!(matches!(
            svd(
                w,
                &SvdOptions {
                    tol: f64::NAN,
                    ..opts(8)
                }
            ),
            Err(SvdError::InvalidTolerance { .. })
        ));
        let t = svd(w, &opts(0)).unwrap();
        assert!(t.s.is_empty() && t.converged && t.u.ncols() == 0);
    }

    #[test]
    fn residuals_detect_wrong_factors_in_any_layout() {
        let (m, n) = (90, 70);
        let buf = spectral(m, n, &power_law(30, 1.0), 1e-3, 11);
        let w = MatRef::from_row_major_slice(&buf, m, n);
        let o = SvdOptions {
            method: SvdMethod::Exact,
            ..opts(6)
        };
        let e = svd(w, &o).unwrap();
        let col = w.to_owned();
        for view in [w, col.as_ref()] {
            let r = residuals(view, &e.s, e.u.as_ref(), e.v.as_ref());
            assert!(r.iter().all(|&x| x < 1e-13), "{r:?}");
            // Wide orientation: (Wᵀ, v, u) has the same residuals.
            let rt = residuals(view.transpose(), &e.s, e.v.as_ref(), e.u.as_ref());
            for (a, b) in r.iter().zip(&rt) {
                assert!((a - b).abs() < 1e-14);
            }
        }
        // A perturbed singular value shows up in its own residual only.
        let mut s = e.s.clone();
        s[2] *= 1.0 + 1e-4;
        let r = residuals(w, &s, e.u.as_ref(), e.v.as_ref());
        let expect = 1e-4 * e.s[2] / e.s[0];
        assert!(
            (r[2] - expect).abs() < 1e-3 * expect,
            "{} vs {expect}",
            r[2]
        );
        assert!(r[0] < 1e-13 && r[1] < 1e-13);
        // Zero claimed spectrum of a non-zero matrix is infinitely wrong.
        let z = vec![0.0; 6];
        assert!(residuals(w, &z, e.u.as_ref(), e.v.as_ref())
            .iter()
            .all(|r| r.is_infinite()));
    }

    #[test]
    fn tighter_tolerance_costs_more_passes() {
        let (m, n) = (300, 160);
        let buf = spectral(m, n, &power_law(64, 1.0), 1e-3, 12);
        let w = MatRef::from_row_major_slice(&buf, m, n);
        let loose = svd(
            w,
            &SvdOptions {
                tol: 1e-3,
                ..opts(16)
            },
        )
        .unwrap();
        let tight = svd(
            w,
            &SvdOptions {
                tol: 1e-7,
                ..opts(16)
            },
        )
        .unwrap();
        assert!(loose.converged && tight.converged);
        assert!(loose.passes < tight.passes);
        assert!(tight.residuals.iter().all(|&r| r <= 1e-7));
    }
}
