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
//! where `L` (b × b) is the R factor of the last step's remainder. One step costs two
//! passes over `W` (one f32 GEMM `A·V_j`, one `Aᵀ·U_j`, blocks of b columns); the
//! orthogonalization (block classical Gram–Schmidt twice, then Householder QR) is in
//! f64. Rayleigh–Ritz on the small `H = X Θ Yᵀ` (dense f64 SVD) gives Ritz triplets
//! `(θᵢ, U xᵢ, V yᵢ)` whose first residual is zero and second is `‖L x_{i,last}‖`;
//! when those estimates are below `tol/2` for all k triplets the certificate is
//! computed, and iteration resumes if it fails. When the basis is full the leading
//! Ritz vectors are kept (thick restart) and the pending block `V_{j+1}` continues.
//! Deficient blocks (exact rank deficiency, `W = 0`) are completed with seeded random
//! orthonormal columns, so zero singular values come with an orthonormal completion.
//!
//! Invariants: total passes ≤ `max_passes` (certificate included, 2 passes, one read
//! of `W` for both products); single-threaded (`Par::Seq`); same input, options and
//! seed ⇒ bit-identical output; each triplet is sign-normalized so that the entry of
//! largest |value| of `uᵢ` is positive (first such entry on ties), `vᵢ` flipped with it.
//! `SvdMethod::Exact`, and matrices too small for the block iteration
//! (min(m, n) < 3b), use faer's dense thin SVD in f64 on the converted matrix.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::matmul::matmul;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, Conj, Mat, MatMut, MatRef, Par};

use crate::rng::Rng;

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

/// Dense thin SVD in f64 (`Par::Seq`): singular values (non-increasing), U, V.
fn dense_svd(a: MatRef<'_, f64>) -> Result<(Vec<f64>, Mat<f64>, Mat<f64>), SvdError> {
    use faer::linalg::svd::{svd as faer_svd, svd_scratch, ComputeSvdVectors};
    let (m, n) = a.shape();
    let size = m.min(n);
    let mut s = faer::diag::Diag::<f64>::zeros(size);
    let mut u = Mat::<f64>::zeros(m, size);
    let mut v = Mat::<f64>::zeros(n, size);
    let req = svd_scratch::<f64>(
        m,
        n,
        ComputeSvdVectors::Thin,
        ComputeSvdVectors::Thin,
        PAR,
        Default::default(),
    );
    let mut buf = MemBuffer::new(req);
    faer_svd(
        a,
        s.as_mut(),
        Some(u.as_mut()),
        Some(v.as_mut()),
        PAR,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|_| SvdError::NoConvergence)?;
    let s = s.column_vector().iter().copied().collect();
    Ok((s, u, v))
}

/// The exact engine on the tall orientation `a` (m ≥ n); `w` is the caller's matrix
/// (for error positions).
fn exact(a: MatRef<'_, f32>, w: MatRef<'_, f32>, k: usize) -> Result<Svd, SvdError> {
    check_finite(w)?;
    let a64 = Mat::<f64>::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)] as f64);
    let (s, u, v) = dense_svd(a64.as_ref())?;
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
        for i in 0..m {
            for (j, &s) in pt.col_as_slice(i).iter().enumerate() {
                finite &= s.is_finite();
                let d = s as f64;
                p[(i, j)] = d;
                sq[j] += d * d;
            }
        }
    } else {
        let mut p32 = Mat::<f32>::zeros(m, w);
        matmul(p32.as_mut(), Accum::Replace, a, x32.as_ref(), 1.0f32, PAR);
        for j in 0..w {
            for (d, &s) in p.col_as_slice_mut(j).iter_mut().zip(p32.col_as_slice(j)) {
                finite &= s.is_finite();
                *d = s as f64;
                sq[j] += *d * *d;
            }
        }
    }
    if !finite {
        return None;
    }
    Some((p, sq.iter().copied().fold(0.0f64, f64::max).sqrt()))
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

/// Remove from `p` its components along the orthonormal `basis` (block CGS, twice),
/// returning the coefficients `basisᵀ p_original`.
fn project_out(basis: MatRef<'_, f64>, mut p: MatMut<'_, f64>) -> Mat<f64> {
    let mut coeff = Mat::<f64>::zeros(basis.ncols(), p.ncols());
    if basis.ncols() == 0 {
        return coeff;
    }
    let mut c = Mat::<f64>::zeros(basis.ncols(), p.ncols());
    for _ in 0..2 {
        matmul(
            c.as_mut(),
            Accum::Replace,
            basis.transpose(),
            p.rb(),
            1.0,
            PAR,
        );
        matmul(p.rb_mut(), Accum::Add, basis, c.as_ref(), -1.0, PAR);
        coeff += &c;
    }
    coeff
}

/// Orthonormalize the block `p` against the orthonormal `basis` and within itself:
/// on return `p` holds Q with `p_original = basis·C + Q·R` (up to `thr` per column),
/// `[basis Q]` orthonormal. Columns whose remainder is ≤ `thr` are replaced by random
/// orthonormal directions (their row of R is zero).
fn orthonormalize(
    basis: MatRef<'_, f64>,
    p: &mut Mat<f64>,
    thr: f64,
    rng: &mut Rng,
) -> (Mat<f64>, Mat<f64>) {
    let mut coeff = project_out(basis, p.as_mut());
    let (q, r) = thin_qr(p.as_ref());
    let w = p.ncols();
    let ok = (0..w).all(|j| r[(j, j)].abs() > thr);
    if ok {
        *p = q;
        return (coeff, r);
    }
    // Rare path (exactly deficient block): column-wise Gram–Schmidt with replacement.
    let mut r = Mat::<f64>::zeros(w, w);
    for j in 0..w {
        for _ in 0..2 {
            let (done, mut rest) = p.as_mut().split_at_col_mut(j);
            let mut col = rest.rb_mut().subcols_mut(0, 1);
            let c = project_out_once(basis, col.rb_mut());
            for i in 0..basis.ncols() {
                coeff[(i, j)] += c[i];
            }
            let d = project_out_once(done.rb(), col.rb_mut());
            for i in 0..j {
                r[(i, j)] += d[i];
            }
        }
        let nrm = p.col(j).norm_l2();
        if nrm > thr {
            r[(j, j)] = nrm;
            let inv = 1.0 / nrm;
            p.col_as_slice_mut(j).iter_mut().for_each(|x| *x *= inv);
        } else {
            loop {
                for x in p.col_as_slice_mut(j).iter_mut() {
                    *x = rng.normal();
                }
                for _ in 0..2 {
                    let (done, mut rest) = p.as_mut().split_at_col_mut(j);
                    let mut col = rest.rb_mut().subcols_mut(0, 1);
                    project_out_once(basis, col.rb_mut());
                    project_out_once(done.rb(), col.rb_mut());
                }
                let nrm = p.col(j).norm_l2();
                if nrm > 1e-3 {
                    let inv = 1.0 / nrm;
                    p.col_as_slice_mut(j).iter_mut().for_each(|x| *x *= inv);
                    break;
                }
            }
        }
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

/// Ritz decomposition of the current projection.
struct Ritz {
    theta: Vec<f64>,
    x: Mat<f64>,
    y: Mat<f64>,
    /// Residual estimates ‖L x_{i,last}‖ (absolute).
    est: Vec<f64>,
}

/// Block Golub–Kahan–Lanczos state on the tall orientation `a` (m ≥ n).
struct Lanczos<'a> {
    a: MatRef<'a, f32>,
    b: usize,
    cap: usize,
    u: Mat<f64>,
    v: Mat<f64>,
    h: Mat<f64>,
    /// Columns of u in use; v has `cu + b` (the pending block last).
    cu: usize,
    /// R factor of the last V remainder (b × b).
    tail: Mat<f64>,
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
        orthonormalize(Mat::<f64>::zeros(n, 0).as_ref(), &mut start, 0.0, &mut rng);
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
            passes: 0,
            scale: 0.0,
            rng,
        }
    }

    /// One block step: U_{j} from A V_j, V_{j+1} from Aᵀ U_j. Two passes.
    fn step(&mut self) -> Option<()> {
        let (b, cu) = (self.b, self.cu);
        debug_assert!(cu + 2 * b <= self.cap);
        let (mut p, pn) = product(self.a, self.v.as_ref().subcols(cu, b))?;
        self.passes += 1;
        self.scale = self.scale.max(pn);
        let thr = DEFICIENT * self.scale;
        let (coeff, r) = orthonormalize(self.u.as_ref().subcols(0, cu), &mut p, thr, &mut self.rng);
        self.h
            .as_mut()
            .submatrix_mut(0, cu, cu, b)
            .copy_from(&coeff);
        self.h.as_mut().submatrix_mut(cu, cu, b, b).copy_from(&r);
        self.u.as_mut().subcols_mut(cu, b).copy_from(&p);
        self.cu = cu + b;

        let (mut z, zn) = product(self.a.transpose(), self.u.as_ref().subcols(cu, b))?;
        self.passes += 1;
        self.scale = self.scale.max(zn);
        let thr = DEFICIENT * self.scale;
        let (_, l) = orthonormalize(
            self.v.as_ref().subcols(0, cu + b),
            &mut z,
            thr,
            &mut self.rng,
        );
        self.v.as_mut().subcols_mut(cu + b, b).copy_from(&z);
        self.tail = l;
        Some(())
    }

    fn ritz(&self) -> Result<Ritz, SvdError> {
        let c = self.cu;
        let (theta, x, y) = dense_svd(self.h.as_ref().submatrix(0, 0, c, c))?;
        let last = x.as_ref().subrows(c - self.b, self.b);
        let mut lx = Mat::<f64>::zeros(self.b, c);
        matmul(
            lx.as_mut(),
            Accum::Replace,
            self.tail.as_ref(),
            last,
            1.0,
            PAR,
        );
        let est = (0..c).map(|i| lx.col(i).norm_l2()).collect();
        Ok(Ritz { theta, x, y, est })
    }

    /// The leading `r` Ritz vectors: (U X_r, V Y_r).
    fn vectors(&self, ritz: &Ritz, r: usize) -> (Mat<f64>, Mat<f64>) {
        let c = self.cu;
        let mut u = Mat::<f64>::zeros(self.u.nrows(), r);
        let mut v = Mat::<f64>::zeros(self.v.nrows(), r);
        matmul(
            u.as_mut(),
            Accum::Replace,
            self.u.as_ref().subcols(0, c),
            ritz.x.as_ref().subcols(0, r),
            1.0,
            PAR,
        );
        matmul(
            v.as_mut(),
            Accum::Replace,
            self.v.as_ref().subcols(0, c),
            ritz.y.as_ref().subcols(0, r),
            1.0,
            PAR,
        );
        (u, v)
    }

    /// Thick restart: keep the leading `r` Ritz triplets and the pending block.
    fn restart(&mut self, ritz: &Ritz, r: usize) {
        let (b, c) = (self.b, self.cu);
        let (u, v) = self.vectors(ritz, r);
        let pending = self.v.as_ref().subcols(c, b).to_owned();
        self.u.as_mut().subcols_mut(0, r).copy_from(&u);
        self.v.as_mut().subcols_mut(0, r).copy_from(&v);
        self.v.as_mut().subcols_mut(r, b).copy_from(&pending);
        self.h.as_mut().submatrix_mut(0, 0, c, c).fill(0.0);
        for i in 0..r {
            self.h[(i, i)] = ritz.theta[i];
        }
        self.cu = r;
    }

    fn run(&mut self, w: MatRef<'_, f32>, k: usize, opts: &SvdOptions) -> Result<Svd, SvdError> {
        let b = self.b;
        let keep = b;
        let mut tol_inner = 0.5 * opts.tol;
        let mut ritz: Option<Ritz> = None;
        loop {
            if self.cu + 2 * b > self.cap {
                let rz = ritz.as_ref().expect("a full basis has Ritz vectors");
                self.restart(rz, keep);
            }
            if self.step().is_none() {
                return Err(product_failure(w));
            }
            let rz = self.ritz()?;
            let theta1 = rz.theta[0];
            let est_max = rz.est[..k].iter().copied().fold(0.0f64, f64::max);
            let est_rel = if theta1 > 0.0 { est_max / theta1 } else { 0.0 };
            let can_step = self.passes + STEP_PASSES + CERTIFICATE_PASSES <= opts.max_passes;
            if est_rel <= tol_inner || !can_step {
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
                tol_inner = tol_inner.min(est_rel) * 0.1;
            }
            ritz = Some(rz);
        }
    }
}
