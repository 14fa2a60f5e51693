//! Orthonormalization: Cholesky QR (twice when needed) with a Householder fallback,
//! and projection against a basis (twice, for stability).

use super::*;
use crate::util::sumsq::sum_of_squares;

/// ‖a[:, j]‖₂ by a sum of squares (f64 holds any f32-range value squared), in
/// [`sum_of_squares`]' sixteen lanes when the column is contiguous: one chain of adds
/// waited an add's latency per element (2 % of a whole `init`'s samples, in the
/// Gram–Schmidt sweeps' norms).
pub(super) fn col_norm(a: MatRef<'_, f64>, j: usize) -> f64 {
    let col = a.col(j);
    match col.try_as_col_major() {
        Some(c) => sum_of_squares(c.as_slice()).sqrt(),
        None => (0..col.nrows())
            .map(|i| col[i] * col[i])
            .sum::<f64>()
            .sqrt(),
    }
}

/// A first Cholesky QR pass is kept alone when `‖R‖_F ‖R⁻¹‖_F`, an upper bound on
/// cond₂(a), is at most this: its Q is then orthonormal to about u·cond² ≤ 1e-12, far
/// below the 1e-7 of the f32 products the Lanczos blocks come from, and a second pass
/// would only cost time (4·m·w² flops). On the full-size 4B every block of every target
/// is below it (3,940 of 3,940 below 100; docs/PERFORMANCE.md).
const ONE_PASS_COND: f64 = 100.0;

/// Cholesky QR of `a`, twice when the first pass may have left Q visibly
/// non-orthogonal (CholeskyQR2, [`ONE_PASS_COND`]): GEMM-shaped, and as accurate as
/// Householder when cond(a) ≲ 1e6. Q is written into `q` (the shape of `a`) and R
/// returned; `None`, with `q` as it was, when the Gram matrix is too ill-conditioned
/// for that (the caller falls back to Householder).
pub(super) fn chol_qr_into(a: MatRef<'_, f64>, q: MatMut<'_, f64>) -> Option<Mat<f64>> {
    let (m, w) = a.shape();
    // Pivot floors: R_jj ≥ 1e-6·max‖a_j‖ in the first pass (orthogonality after it
    // ≈ u·cond² ≤ 1e-4), ≥ 0.1 in the second (then ≈ u·100).
    let (r1, rinv1) = chol_factor(a, 1e-12)?;
    if r1.norm_l2() * rinv1.norm_l2() <= ONE_PASS_COND {
        matmul(q, Accum::Replace, a, rinv1.as_ref(), 1.0, PAR);
        return Some(r1);
    }
    let mut q1 = Mat::<f64>::zeros(m, w);
    matmul(q1.as_mut(), Accum::Replace, a, rinv1.as_ref(), 1.0, PAR);
    let (r2, rinv2) = chol_factor(q1.as_ref(), 1e-2)?;
    matmul(q, Accum::Replace, q1.as_ref(), rinv2.as_ref(), 1.0, PAR);
    let mut r = Mat::<f64>::zeros(w, w);
    matmul(
        r.as_mut(),
        Accum::Replace,
        r2.as_ref(),
        r1.as_ref(),
        1.0,
        PAR,
    );
    Some(r)
}

/// The factor of one Cholesky QR pass: R with `aᵀa = RᵀR`, and `R⁻¹`; `None` when a
/// pivot R_jj² falls below `min_pivot · max_j ‖a_j‖²`.
pub(super) fn chol_factor(a: MatRef<'_, f64>, min_pivot: f64) -> Option<(Mat<f64>, Mat<f64>)> {
    let w = a.ncols();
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
    Some((r, rinv))
}

/// Thin Householder QR (`Par::Seq`) of `a` (m × w, m ≥ w): (Q m × w, R w × w).
pub(super) fn thin_qr(a: MatRef<'_, f64>) -> (Mat<f64>, Mat<f64>) {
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
pub(super) fn project_out(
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

/// Orthonormalize the block `p` (w columns) against the orthonormal first `at`
/// columns of `basis` and within itself, into `basis`'s columns `at .. at + w`
/// (appended where `basis` has fewer): `p_original = basis[:, ..at]·C + Q·R` (up to
/// `thr` per column) with `[basis[:, ..at] Q]` orthonormal; returns (C, R) and leaves
/// `p` as scratch. Q goes straight into the basis: a copy of each block into it was
/// 1.2 % of an adapter-only init of the 4B (docs/PERFORMANCE.md). Columns whose
/// remainder is ≤ `thr` are replaced by random orthonormal directions (their row of
/// R is zero).
pub(super) fn orthonormalize(
    basis: &mut Mat<f64>,
    at: usize,
    p: &mut Mat<f64>,
    known: Option<(usize, MatRef<'_, f64>)>,
    thr: f64,
    rng: &mut Rng,
) -> (Mat<f64>, Mat<f64>) {
    let (rows, w) = p.shape();
    assert!(
        basis.nrows() == rows && basis.ncols() >= at,
        "orthonormalize: {rows} rows into a basis of {:?} at column {at}",
        basis.shape()
    );
    if basis.ncols() < at + w {
        basis.resize_with(rows, at + w, |_, _| 0.0);
    }
    let (done, rest) = basis.as_mut().split_at_col_mut(at);
    let (done, mut q) = (done.rb(), rest.subcols_mut(0, w));
    let mut coeff = Mat::<f64>::zeros(at, w);
    project_out(done, p.as_mut(), &mut coeff, known);
    let r = match chol_qr_into(p.as_ref(), q.rb_mut()) {
        Some(r) => r,
        None => {
            let (qh, r) = thin_qr(p.as_ref());
            q.copy_from(&qh);
            r
        }
    };
    if (0..w).all(|j| r[(j, j)].abs() > thr) {
        return (coeff, r);
    }
    // Rare path (a deficient block, e.g. W = 0 or exactly low rank): column-wise
    // Gram–Schmidt, twice, with random replacement of the deficient columns.
    let mut r = Mat::<f64>::zeros(w, w);
    for j in 0..w {
        for _ in 0..2 {
            let (cols_done, mut cols_rest) = p.as_mut().split_at_col_mut(j);
            let mut col = cols_rest.rb_mut().subcols_mut(0, 1);
            let c = project_out_once(done, col.rb_mut());
            for (i, ci) in c.iter().enumerate() {
                coeff[(i, j)] += ci;
            }
            let d = project_out_once(cols_done.rb(), col.rb_mut());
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
                    let (cols_done, mut cols_rest) = p.as_mut().split_at_col_mut(j);
                    let mut col = cols_rest.rb_mut().subcols_mut(0, 1);
                    project_out_once(done, col.rb_mut());
                    project_out_once(cols_done.rb(), col.rb_mut());
                }
                if p.col(j).norm_l2() > 1e-3 * n0 {
                    break;
                }
            }
        }
        let inv = 1.0 / p.col(j).norm_l2();
        p.col_as_slice_mut(j).iter_mut().for_each(|x| *x *= inv);
    }
    q.copy_from(&*p);
    (coeff, r)
}

/// One classical Gram–Schmidt sweep of the column `x` against the orthonormal `basis`;
/// returns the coefficients.
pub(super) fn project_out_once(basis: MatRef<'_, f64>, mut x: MatMut<'_, f64>) -> Vec<f64> {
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
