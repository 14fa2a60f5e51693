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
//! (`p` = 8, or 16 for a tolerance below 1e-6: `OVERSAMPLE`)
//! and the projection `H = Uᵀ A V₁..ⱼ` (jb × jb) such that
//!   `A V₁..ⱼ = U H` and `Aᵀ U = V₁..ⱼ Hᵀ + V_{j+1} L E_jᵀ`,
//! where `L` (b × b) is the R factor of the last V remainder (`R_j` is that of U_j).
//! One step costs two passes over `W` (one f32 product `A·V_pending`, one `Aᵀ·U_j`, b
//! columns each, the f64 vectors rounded to f32, in `kernel`'s fixed FMA chains);
//! everything else is f64. The start `V₁` is the leading b-dimensional subspace of 3b
//! sampled columns of `A`, whose product `A·V₁` costs no pass (`lanczos::sampled_start`;
//! a seeded Gaussian block below 2^20 elements or a tolerance of 1e-6). Orthogonalization
//! subtracts the coupling the recurrence already knows (`Lᵀ` resp. `Rᵀ`), then one
//! block classical Gram–Schmidt sweep against the whole basis (more while a sweep
//! removes over half a column, Kahan–Parlett), then Cholesky QR, a second time when the
//! first leaves the block's condition above 100 (Householder QR when it is
//! ill-conditioned). Rayleigh–Ritz on the rectangular projection
//! `K = Uᵀ A [V₁..ⱼ V_{j+1}] = [H | E_j Lᵀ]` (its leading k triplets `K ≈ X Θ Yᵀ` from
//! the leading k eigenpairs of `K Kᵀ` in f64 (`eigh`: tridiagonal bisection and
//! inverse iteration from order 64), or its dense SVD when `θ_k < 10⁻²θ₁`; `K`
//! uses the pending block too: half a step better than `H` alone) gives Ritz triplets
//! `(θᵢ, U xᵢ, V yᵢ)` with `Aᵀ uᵢ = θᵢ vᵢ` and `‖A vᵢ − θᵢ uᵢ‖ = ‖R_{j+1} y_{i,j+1}‖`,
//! estimated with the last `‖R_j‖₂` (measured 1.1–2× above the truth). Once the
//! estimates are ≤ tol·θ₁ for all k triplets the certificate is computed, and the
//! iteration resumes (aiming 10× lower) if it fails. Half a step earlier, after the
//! U-side pass, the square `H` gives triplets with `A vᵢ = θᵢ uᵢ` and an `Aᵀ` residual
//! `‖L_j x_{i,j}‖` estimated with the previous `‖L‖₂`; on the step after a whole-step
//! estimate within 10³·tol, when that estimate is ≤ 8·tol (`HALF_TRY`), they are
//! certified at once, and when they pass the step's V-side pass is never taken (on
//! matrices of at least 2^22 elements, `HALF_MIN_ELEMENTS`; on the 4B's largest
//! targets mostly in 10 passes instead of 11). When the basis is full (10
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
//! seed ⇒ bit-identical output on a given CPU (faer, which does the f64 work, picks
//! SIMD kernels at run time; the f32 products are the same at every `--simd` level);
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
/// Block width is `rank + OVERSAMPLE`, or `rank + OVERSAMPLE_TIGHT` when the
/// tolerance is below [`TIGHT_TOL`]. Measured on the full-size 4B at `--svd-tol 1e-5`
/// (docs/PERFORMANCE.md): oversampling 4, 8, 12, 16 take 14.0, 12.1, 12.0, 12.0 passes
/// on average and 45.6, 42.5, 49.1, 56 worker-seconds; near the f32 floor a wider block
/// keeps the Ritz vectors accurate enough (`tighter_tolerance_costs_more_passes`: a
/// 1e-7 certificate that 16 reaches in 12 passes stalls at 1.02e-7 after 64 with 8).
const OVERSAMPLE: usize = 8;
const OVERSAMPLE_TIGHT: usize = 16;
const TIGHT_TOL: f64 = 1e-6;
/// Largest Krylov basis, in blocks of width b, before a thick restart.
const MAX_BASIS_BLOCKS: usize = 10;
/// A block column whose remainder is below this fraction of ‖A‖ (estimated) is
/// treated as deficient and replaced by a random orthonormal direction. It is far
/// below the f32 rounding level of the products, so no information is lost.
const DEFICIENT: f64 = 1e-9;
/// Passes one certificate costs (one read of `W`, both products).
const CERTIFICATE_PASSES: usize = 2;
/// Passes one Lanczos step costs.
const STEP_PASSES: usize = 2;
/// At a tolerance of at least [`TIGHT_TOL`], on a matrix of at least
/// [`START_MIN_ELEMENTS`], the block iteration starts from the
/// leading `b`-dimensional subspace of `START_SAMPLES·b` sampled columns
/// (`lanczos::sampled_start`), whose product costs no pass. Measured on the full-size 4B
/// at `--svd-tol 1e-5` (docs/PERFORMANCE.md): every target then certifies in 11
/// passes, where the Gaussian start took 12 on 344 and 14 on 12; `b` sampled columns
/// used as they are left 44 targets at 13, 2b rotated 5. Below `TIGHT_TOL` the start
/// stays Gaussian: the sampled one puts products of size σ₁ into the first block,
/// whose f32 rounding lifts the leading triplet's floor (1.0e-7 after 63 passes where
/// the Gaussian start certifies 1e-7 in 12: `tighter_tolerance_costs_more_passes`).
const START_SAMPLES: usize = 3;
/// Below this many elements the pass the sampled start saves costs less than the start
/// itself (a 1024×1024 pass at 24 columns is about 0.4 ms, the start's 72×72
/// eigendecomposition and its gathers about 0.35), and the start stays Gaussian.
const START_MIN_ELEMENTS: usize = 1 << 20;
/// Adjacent columns sampled together for the start (one cache line's worth of a
/// row-major row in two groups), when the matrix has at least 4·START_SAMPLES·b
/// columns.
const START_GROUP: usize = 16;
/// The half-step stop: after the U-side pass of a step, the square projection's Ritz
/// triplets are certified at once, saving the step's V-side pass, when their estimate
/// (`lanczos::Lanczos::ritz_leading`, with the previous step's `‖L‖₂`) is within
/// `HALF_TRY`·tol. That estimate ran 6–11× above the certificate at the step that
/// stops (the full-size 4B's 356 targets at `--svd-tol 1e-5`, docs/PERFORMANCE.md): at
/// 8, 280 of 282 tries certified; a failed try costs one certificate, and no more are
/// tried on that matrix.
const HALF_TRY: f64 = 8.0;
/// Half-step stops are tried only on the step after a whole step's estimate within
/// `HALF_AHEAD`·tol: each try costs a Rayleigh–Ritz (about 1.1 ms at 120 × 120), and a
/// whole step took the estimate down 172–1136× on the 4B, where it was at most 397×
/// the tolerance one step before the stop (docs/PERFORMANCE.md).
const HALF_AHEAD: f64 = 1e3;
/// Below this many elements no half-step stop is tried: a try's Rayleigh–Ritz (about
/// 1.1 ms at 120 × 120, its eigendecomposition 0.94 ms) costs more than the pass it
/// saves (about 0.3 ns an element at 24 columns: 1.3 ms at 2^22), so the iteration
/// stops after whole steps only.
const HALF_MIN_ELEMENTS: usize = 1 << 22;
/// Below `θ_r = EIGH_FLOOR·θ₁` a projection's Ritz triplets come from its SVD instead
/// of the eigendecomposition of its square (`lanczos::leading_by_eigh`).
const EIGH_FLOOR: f64 = 1e-2;

/// Which engine [`svd`] runs (`svd.method` of `adapter_config.json`: `truncated`,
/// `exact`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SvdMethod {
    /// Block Lanczos (Golub–Kahan) on f32 products, certified to `tol`.
    Truncated,
    /// Dense thin SVD in f64 of the whole converted matrix (slow; for checking).
    Exact,
}

/// What [`svd`] computes and how hard it may work.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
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
    let b = block_width(k, m.min(n), opts.tol);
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
            let sampled = opts.tol >= TIGHT_TOL && m * n >= START_MIN_ELEMENTS;
            let half = m * n >= HALF_MIN_ELEMENTS;
            let mut engine = Lanczos::new(a, b, sampled, half, Rng::new(opts.seed));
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

/// The SVD of a matrix given as a product of factors, `W = L Rᵀ` (`L` m × q, `R`
/// n × q), in f64 and exact up to its rounding: thin Householder QR of both factors
/// (`L = Q_L T_L`, `R = Q_R T_R`), the dense SVD of the q × q core
/// `T_L T_Rᵀ = U' Σ V'ᵀ`, then `U = Q_L U'`, `V = Q_R V'`; O((m + n)·q²), no pass over a
/// dense `W`. When `q > min(m, n)` the product is formed (it is then small) and its
/// dense SVD taken. Returns all `min(q, m, n)` triplets, σ non-increasing, residuals
/// `max(‖W vᵢ − σᵢ uᵢ‖, ‖Wᵀ uᵢ − σᵢ vᵢ‖)/σ₁` evaluated through the factors.
pub fn product_svd(l: MatRef<'_, f64>, r: MatRef<'_, f64>) -> Result<Svd, SvdError> {
    let (m, q) = l.shape();
    let n = r.nrows();
    assert_eq!(r.ncols(), q, "factors of different inner size");
    for (which, f) in [(0, l), (1, r)] {
        for j in 0..f.ncols() {
            for i in 0..f.nrows() {
                if !f[(i, j)].is_finite() {
                    let (row, col) = if which == 0 { (i, j) } else { (j, i) };
                    return Err(SvdError::NonFinite { row, col });
                }
            }
        }
    }
    let (s, u, v) = if q == 0 {
        (Vec::new(), Mat::zeros(m, 0), Mat::zeros(n, 0))
    } else if q <= m.min(n) {
        let (ql, tl) = thin_qr(l);
        let (qr_, tr) = thin_qr(r);
        let mut core = Mat::<f64>::zeros(q, q);
        matmul(
            core.as_mut(),
            Accum::Replace,
            tl.as_ref(),
            tr.transpose(),
            1.0,
            PAR,
        );
        let DenseSvd { s, u: cu, v: cv } = dense_svd(core.as_ref(), true, true)?;
        let (cu, cv) = (
            cu.unwrap_or_else(|| Mat::zeros(q, q)),
            cv.unwrap_or_else(|| Mat::zeros(q, q)),
        );
        let mut u = Mat::<f64>::zeros(m, q);
        let mut v = Mat::<f64>::zeros(n, q);
        matmul(
            u.as_mut(),
            Accum::Replace,
            ql.as_ref(),
            cu.as_ref(),
            1.0,
            PAR,
        );
        matmul(
            v.as_mut(),
            Accum::Replace,
            qr_.as_ref(),
            cv.as_ref(),
            1.0,
            PAR,
        );
        (s, u, v)
    } else {
        let mut w = Mat::<f64>::zeros(m, n);
        matmul(w.as_mut(), Accum::Replace, l, r.transpose(), 1.0, PAR);
        let DenseSvd { s, u, v } = dense_svd(w.as_ref(), true, true)?;
        let k = s.len();
        (
            s,
            u.unwrap_or_else(|| Mat::zeros(m, k)),
            v.unwrap_or_else(|| Mat::zeros(n, k)),
        )
    };
    let (mut u, mut v) = (u, v);
    normalize_signs(u.as_mut(), v.as_mut());
    // Residuals through the factors: W v = L (Rᵀ v), Wᵀ u = R (Lᵀ u).
    let k = s.len();
    let s1 = s.first().copied().unwrap_or(0.0);
    let mut t = Mat::<f64>::zeros(q, k);
    let mut wv = Mat::<f64>::zeros(m, k);
    let mut wtu = Mat::<f64>::zeros(n, k);
    matmul(
        t.as_mut(),
        Accum::Replace,
        r.transpose(),
        v.as_ref(),
        1.0,
        PAR,
    );
    matmul(wv.as_mut(), Accum::Replace, l, t.as_ref(), 1.0, PAR);
    matmul(
        t.as_mut(),
        Accum::Replace,
        l.transpose(),
        u.as_ref(),
        1.0,
        PAR,
    );
    matmul(wtu.as_mut(), Accum::Replace, r, t.as_ref(), 1.0, PAR);
    let residuals = (0..k)
        .map(|c| {
            let a: f64 = (0..m)
                .map(|i| (wv[(i, c)] - s[c] * u[(i, c)]).powi(2))
                .sum::<f64>()
                .sqrt();
            let b: f64 = (0..n)
                .map(|j| (wtu[(j, c)] - s[c] * v[(j, c)]).powi(2))
                .sum::<f64>()
                .sqrt();
            let e = a.max(b);
            if s1 > 0.0 {
                e / s1
            } else if e == 0.0 {
                0.0
            } else {
                f64::INFINITY
            }
        })
        .collect();
    Ok(Svd {
        s,
        u,
        v,
        residuals,
        passes: 0,
        converged: true,
    })
}

/// Certificate residuals of given triplets: `max(‖W vᵢ − sᵢ uᵢ‖₂, ‖Wᵀ uᵢ − sᵢ vᵢ‖₂) / σ₁`
/// with `σ₁ = maxᵢ sᵢ`, the products accumulated in f64 (W's f32 entries are exact in
/// f64; `kernel`'s fixed FMA chains, the same bits at every `--simd` level). When
/// `σ₁ = 0` a zero residual is reported as 0 and a non-zero one as +∞. NaN in `W` gives
/// NaN.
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
    if k == 0 {
        return Vec::new();
    }
    if m == 0 || n == 0 {
        return vec![0.0; k];
    }
    // Both residuals are symmetric under (W, u, v) → (Wᵀ, v, u): work on whichever
    // orientation is packed row-major.
    match kernel::packed(w) {
        (a, false) => residuals_packed(&a, m, n, s, u, v),
        (a, true) => residuals_packed(&a, n, m, s, v, u),
    }
}

/// [`residuals`] of a packed row-major m × n `a`: `A·V` and `Aᵀ·U` ([`kernel::both`]).
fn residuals_packed(
    a: &[f32],
    m: usize,
    n: usize,
    s: &[f64],
    u: MatRef<'_, f64>,
    v: MatRef<'_, f64>,
) -> Vec<f64> {
    let k = s.len();
    let sigma1 = s.iter().copied().fold(0.0f64, f64::max);
    let ld = kernel::stride::<f64>(k);
    // The triplets' vectors row-major with the kernels' stride, 0 beyond k.
    let block = |x: MatRef<'_, f64>| -> Vec<f64> {
        let mut b = vec![0.0f64; x.nrows() * ld];
        kernel::block_rows(x, ld, |v| v, &mut b);
        b
    };
    let (ub, vb) = (block(u), block(v));
    let mut av = vec![0.0f64; m * ld];
    let mut atu = vec![0.0f64; n * ld];
    kernel::both(a, m, n, &vb, &ub, k, ld, &mut av, &mut atu);
    // ‖P[:, i] − sᵢ X[:, i]‖² for a product P and its vectors X, row by row.
    let misfit = |p: &[f64], x: &[f64]| -> Vec<f64> {
        let mut sq = vec![0.0f64; k];
        for (pr, xr) in p.chunks_exact(ld).zip(x.chunks_exact(ld)) {
            for (i, q) in sq.iter_mut().enumerate() {
                let d = pr[i] - s[i] * xr[i];
                *q += d * d;
            }
        }
        sq
    };
    let (left, right) = (misfit(&av, &ub), misfit(&atu, &vb));
    left.iter()
        .zip(&right)
        .map(|(&l, &r)| {
            let abs = l.sqrt().max(r.sqrt());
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
fn block_width(k: usize, small: usize, tol: f64) -> Option<usize> {
    let b = k + if tol < TIGHT_TOL {
        OVERSAMPLE_TIGHT
    } else {
        OVERSAMPLE
    };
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

mod dense;
mod eigh;
pub mod householder;
mod kernel;
mod lanczos;
mod qr;
#[cfg(test)]
mod tests;

use dense::*;
use eigh::*;
use lanczos::*;
use qr::*;
