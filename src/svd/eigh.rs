//! The leading eigenpairs of a small symmetric matrix (the Rayleigh–Ritz projections
//! and the sampled start's Gram matrix, c ≤ 10·b): Householder tridiagonalization
//! (faer), the `r` largest eigenvalues of the tridiagonal by bisection on Sturm counts
//! (eight at a time, one vector lane each, [`crate::util::simd::dispatch`]ed), their
//! eigenvectors by inverse iteration (Gram–Schmidt within clusters), and the
//! Householder reflectors applied to those `r` vectors only. faer's decomposition
//! finds all `c` eigenpairs by the implicit QR algorithm: at c = 120 it took 0.85 ms,
//! 0.57 of them for the eigenvalues alone, mostly in the QR sweeps' Givens rotations;
//! this route 0.39 ms for 16 eigenpairs (docs/PERFORMANCE.md). Every result is checked
//! on `g` itself (residuals and orthogonality), with faer's full decomposition as the
//! fallback; the same IEEE operations at every `--simd` level, so the same bits.

use super::*;

/// The order from which the tridiagonal route is taken: below it faer's QR is as
/// fast (c = 48: 0.136 against 0.133 ms for 16 eigenpairs; c = 24: 0.039 against
/// 0.063; c = 72: 0.256 against 0.188; c = 120: 0.78 against 0.39, AMD EPYC Zen 5).
const TRIDIAGONAL_MIN: usize = 64;

/// Bisection lanes: eigenvalues bisected together, one f64 vector of them.
const LANES: usize = 8;

/// Bisection steps at most (each halves an interval of width ≤ 6 + ε).
const MAX_BISECTIONS: usize = 128;

/// Inverse iteration steps per eigenvector. The shift is an eigenvalue to about
/// `u·‖T‖`, so one solve already magnifies the wanted direction by about `gap/(u‖T‖)`;
/// the second and third make it stable within clusters.
const INVERSE_STEPS: usize = 3;

/// Eigenvalues closer than this (relative to ‖T‖) are one cluster: each new vector of
/// a cluster is orthogonalized against the cluster's earlier ones (LAPACK `dstein`'s
/// 10⁻³).
const CLUSTER: f64 = 1e-3;

/// The accepted residual `‖g xᵢ − λᵢ xᵢ‖` and departure from orthonormality, in units
/// of `c·u·‖g‖` resp. `c·u`: QR-based decompositions reach about `√c·u`; a result
/// above this goes to faer's full decomposition instead.
const ACCEPT: f64 = 64.0;

/// The eigenvalues (ascending) and eigenvectors of the symmetric `g` (faer's
/// self-adjoint decomposition), or `None` when it fails.
pub(super) fn sym_eigh(g: MatRef<'_, f64>) -> Option<(Vec<f64>, Mat<f64>)> {
    use faer::linalg::evd::{self_adjoint_evd, self_adjoint_evd_scratch, ComputeEigenvectors};
    let c = g.nrows();
    let mut lambda = faer::diag::Diag::<f64>::zeros(c);
    let mut e = Mat::<f64>::zeros(c, c);
    let mut buf = MemBuffer::new(self_adjoint_evd_scratch::<f64>(
        c,
        ComputeEigenvectors::Yes,
        PAR,
        Default::default(),
    ));
    self_adjoint_evd(
        g,
        lambda.as_mut(),
        Some(e.as_mut()),
        PAR,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .ok()?;
    Some((lambda.column_vector().iter().copied().collect(), e))
}

/// The `r` largest eigenvalues of the symmetric `g` (c × c, its lower triangle read),
/// largest first, and their orthonormal eigenvectors (c × r); `None` when `g` is not
/// finite or faer's decomposition fails.
pub(super) fn leading_eigh(g: MatRef<'_, f64>, r: usize) -> Option<(Vec<f64>, Mat<f64>)> {
    let c = g.nrows();
    assert!(
        g.ncols() == c && r <= c,
        "leading_eigh: {r} eigenpairs of a {}×{} matrix",
        c,
        g.ncols()
    );
    if c >= TRIDIAGONAL_MIN {
        if let Some(found) = tridiagonal_route(g, r) {
            return Some(found);
        }
    }
    let (lambda, e) = sym_eigh(g)?;
    let x = Mat::<f64>::from_fn(c, r, |i, j| e[(i, c - 1 - j)]);
    Some(((0..r).map(|j| lambda[c - 1 - j]).collect(), x))
}

/// [`leading_eigh`] by the tridiagonal, or `None` when its result fails the check.
fn tridiagonal_route(g: MatRef<'_, f64>, r: usize) -> Option<(Vec<f64>, Mat<f64>)> {
    use faer::linalg::evd::tridiag::{tridiag_in_place, tridiag_in_place_scratch};
    use faer::linalg::householder::{
        apply_block_householder_sequence_on_the_left_in_place_scratch as apply_scratch,
        apply_block_householder_sequence_on_the_left_in_place_with_conj as apply,
    };
    let c = g.nrows();
    if c < 2 || r == 0 {
        return None;
    }
    let mut trid = Mat::<f64>::zeros(c, c);
    trid.copy_from_triangular_lower(g);
    let bs = faer::linalg::qr::no_pivoting::factor::recommended_block_size::<f64>(c, c);
    let mut house = Mat::<f64>::zeros(bs, c - 1);
    let mut buf = MemBuffer::new(
        tridiag_in_place_scratch::<f64>(c, PAR, Default::default()).or(apply_scratch::<f64>(
            c - 1,
            bs,
            r,
        )),
    );
    tridiag_in_place(
        trid.as_mut(),
        house.as_mut(),
        PAR,
        MemStack::new(&mut buf),
        Default::default(),
    );
    let d: Vec<f64> = (0..c).map(|i| trid[(i, i)]).collect();
    let e: Vec<f64> = (0..c - 1).map(|i| trid[(i + 1, i)]).collect();
    // Scaled to ‖T‖_max = 1, so that neither the Sturm recurrence nor the inverse
    // iteration's growth (about 1/u) can overflow.
    let scale = d.iter().chain(&e).fold(0.0f64, |a, &x| a.max(x.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let d: Vec<f64> = d.iter().map(|&x| x / scale).collect();
    let e: Vec<f64> = e.iter().map(|&x| x / scale).collect();
    let lambda = largest_eigenvalues(&d, &e, r);
    let mut x = Mat::<f64>::zeros(c, r);
    eigenvectors(&d, &e, &lambda, x.as_mut());
    apply(
        trid.as_ref().submatrix(1, 0, c - 1, c - 1),
        house.as_ref(),
        Conj::No,
        x.as_mut().subrows_mut(1, c - 1),
        PAR,
        MemStack::new(&mut buf),
    );
    let lambda: Vec<f64> = lambda.iter().map(|&l| l * scale).collect();
    accepted(g, &lambda, x.as_ref()).then_some((lambda, x))
}

/// Whether `(lambda, x)` are eigenpairs of the symmetric `g` to [`ACCEPT`]: each
/// residual `‖g xᵢ − λᵢ xᵢ‖ ≤ ACCEPT·c·u·‖g‖_F` and `|XᵀX − I| ≤ ACCEPT·c·u` entrywise.
fn accepted(g: MatRef<'_, f64>, lambda: &[f64], x: MatRef<'_, f64>) -> bool {
    let (c, r) = x.shape();
    // g's lower triangle holds it; the upper one may not.
    let full = Mat::<f64>::from_fn(c, c, |i, j| if i >= j { g[(i, j)] } else { g[(j, i)] });
    let mut gx = Mat::<f64>::zeros(c, r);
    matmul(gx.as_mut(), Accum::Replace, full.as_ref(), x, 1.0, PAR);
    let bound = ACCEPT * c as f64 * f64::EPSILON;
    let norm = full.norm_l2();
    let residual_ok = (0..r).all(|j| {
        let res = (0..c)
            .map(|i| (gx[(i, j)] - lambda[j] * x[(i, j)]).powi(2))
            .sum::<f64>()
            .sqrt();
        res <= bound * norm
    });
    let mut xtx = Mat::<f64>::zeros(r, r);
    matmul(xtx.as_mut(), Accum::Replace, x.transpose(), x, 1.0, PAR);
    let ortho_ok =
        (0..r).all(|j| (0..r).all(|i| (xtx[(i, j)] - f64::from(u8::from(i == j))).abs() <= bound));
    residual_ok && ortho_ok
}

/// The number of eigenvalues below each `x[l]` of the symmetric tridiagonal `(d, e)`
/// (‖T‖_max = 1), by the signs of the LDLᵀ pivots of `T − x I` (Sturm), a pivot
/// smaller than `PIVMIN` in magnitude taken as `−PIVMIN` (LAPACK `dstebz`).
#[inline(always)]
fn sturm_counts(d: &[f64], e2: &[f64], x: &[f64; LANES]) -> [usize; LANES] {
    const PIVMIN: f64 = f64::MIN_POSITIVE / f64::EPSILON;
    let mut count = [0usize; LANES];
    let mut q = [0.0f64; LANES];
    for (i, &di) in d.iter().enumerate() {
        for l in 0..LANES {
            let next = if i == 0 {
                di - x[l]
            } else {
                (di - x[l]) - e2[i - 1] / q[l]
            };
            q[l] = if next.abs() < PIVMIN { -PIVMIN } else { next };
            count[l] += usize::from(q[l] < 0.0);
        }
    }
    count
}

/// The `r` largest eigenvalues of the symmetric tridiagonal `(d, e)` (‖T‖_max = 1),
/// largest first, each bisected on Sturm counts from the Gershgorin interval until
/// its interval is within two ulps of 1 (the eigenvalues of T are defined to about
/// u·‖T‖ anyway).
fn largest_eigenvalues(d: &[f64], e: &[f64], r: usize) -> Vec<f64> {
    let c = d.len();
    let e2: Vec<f64> = e.iter().map(|x| x * x).collect();
    let radius = |i: usize| {
        let below = if i > 0 { e[i - 1].abs() } else { 0.0 };
        let above = if i + 1 < c { e[i].abs() } else { 0.0 };
        below + above
    };
    let lo0 = (0..c)
        .map(|i| d[i] - radius(i))
        .fold(f64::INFINITY, f64::min);
    let hi0 = (0..c)
        .map(|i| d[i] + radius(i))
        .fold(f64::NEG_INFINITY, f64::max);
    // Widened by a little more than the rounding of the counts' recurrence.
    let pad = 4.0 * c as f64 * f64::EPSILON;
    let (lo0, hi0) = (lo0 - pad, hi0 + pad);
    let tol = 2.0 * f64::EPSILON;
    let mut out = Vec::with_capacity(r);
    crate::util::simd::dispatch(
        #[inline(always)]
        || {
            for first in (0..r).step_by(LANES) {
                // Lane l bisects the eigenvalue of ascending index `c − 1 − (first + l)`: the
                // count below `lo` stays ≤ that index, the count below `hi` above it. Lanes
                // past r repeat the last wanted eigenvalue.
                let index: [usize; LANES] = std::array::from_fn(|l| c - 1 - (first + l).min(r - 1));
                let (mut lo, mut hi) = ([lo0; LANES], [hi0; LANES]);
                // About 53 halvings of a width of at most 6 (‖T‖_max = 1); the cap only
                // guarantees the end.
                for _ in 0..MAX_BISECTIONS {
                    if (0..LANES).all(|l| hi[l] - lo[l] <= tol) {
                        break;
                    }
                    let mid: [f64; LANES] = std::array::from_fn(|l| 0.5 * (lo[l] + hi[l]));
                    let below = sturm_counts(d, &e2, &mid);
                    for l in 0..LANES {
                        if below[l] > index[l] {
                            hi[l] = mid[l];
                        } else {
                            lo[l] = mid[l];
                        }
                    }
                }
                out.extend((0..LANES.min(r - first)).map(|l| 0.5 * (lo[l] + hi[l])));
            }
        },
    );
    out
}

/// Eigenvectors of the symmetric tridiagonal `(d, e)` (‖T‖_max = 1) for the
/// eigenvalues `lambda` (non-increasing), into the columns of `x`: [`INVERSE_STEPS`]
/// solves with `T − λI` (LU with partial pivoting) from a fixed pseudo-random start,
/// each iterate orthogonalized against the earlier vectors of its cluster
/// ([`CLUSTER`]) and normalized. A shift equal to the one before it is moved down by
/// 10·u so that the cluster's factorizations differ (LAPACK `dstein`).
fn eigenvectors(d: &[f64], e: &[f64], lambda: &[f64], mut x: MatMut<'_, f64>) {
    let c = d.len();
    let mut cluster_start = 0;
    let mut prev_shift = f64::INFINITY;
    for (j, &l) in lambda.iter().enumerate() {
        if j > 0 && lambda[j - 1] - l > CLUSTER {
            cluster_start = j;
        }
        let shift = if prev_shift - l < 10.0 * f64::EPSILON {
            prev_shift - 10.0 * f64::EPSILON
        } else {
            l
        };
        prev_shift = shift;
        let lu = TridiagonalLu::new(d, e, shift);
        // A fixed start with no structure of its own (a multiplicative hash of i and j).
        let mut z: Vec<f64> = (0..c)
            .map(|i| {
                let h = ((i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ (j as u64 + 1).wrapping_mul(0xC2B2_AE3D_27D4_EB4F))
                .wrapping_mul(0x1656_67B1_9E37_79F9);
                (h >> 11) as f64 / (1u64 << 53) as f64 - 0.5
            })
            .collect();
        for _ in 0..INVERSE_STEPS {
            lu.solve(&mut z);
            for p in cluster_start..j {
                let dot: f64 = (0..c).map(|i| x[(i, p)] * z[i]).sum();
                for (i, zi) in z.iter_mut().enumerate() {
                    *zi -= dot * x[(i, p)];
                }
            }
            let norm = z.iter().map(|v| v * v).sum::<f64>().sqrt();
            z.iter_mut().for_each(|v| *v /= norm);
        }
        for (i, &v) in z.iter().enumerate() {
            x[(i, j)] = v;
        }
    }
}

/// `T − σI = P L U` of a symmetric tridiagonal `T = (d, e)` by Gaussian elimination
/// with partial pivoting (LAPACK `dgttrf`): `U` has two superdiagonals; a pivot
/// smaller than u·‖T‖ in magnitude is raised to it (LAPACK `dlagts`), as the shift is
/// an eigenvalue and `U`'s last pivot is then about zero.
struct TridiagonalLu {
    /// Multipliers of L.
    l: Vec<f64>,
    /// U's diagonal and its two superdiagonals.
    u0: Vec<f64>,
    u1: Vec<f64>,
    u2: Vec<f64>,
    /// Whether rows i and i + 1 were swapped at step i.
    swap: Vec<bool>,
}

impl TridiagonalLu {
    fn new(d: &[f64], e: &[f64], shift: f64) -> Self {
        let c = d.len();
        let mut u0: Vec<f64> = d.iter().map(|&x| x - shift).collect();
        let mut u1: Vec<f64> = e.to_vec();
        let mut u2 = vec![0.0; c - 2];
        let mut l = vec![0.0; c - 1];
        let mut swap = vec![false; c - 1];
        let floor = f64::EPSILON;
        for i in 0..c - 1 {
            let sub = e[i];
            if u0[i].abs() >= sub.abs() {
                let p = if u0[i].abs() < floor {
                    floor.copysign(u0[i])
                } else {
                    u0[i]
                };
                u0[i] = p;
                l[i] = sub / p;
                u0[i + 1] -= l[i] * u1[i];
            } else {
                // Row i + 1 (sub, u0[i+1], u1[i+1]) becomes the pivot row.
                swap[i] = true;
                let f = u0[i] / sub;
                l[i] = f;
                u0[i] = if sub.abs() < floor {
                    floor.copysign(sub)
                } else {
                    sub
                };
                let t = u1[i];
                u1[i] = u0[i + 1];
                u0[i + 1] = t - f * u0[i + 1];
                if i + 2 < c {
                    u2[i] = u1[i + 1];
                    u1[i + 1] *= -f;
                }
            }
        }
        if u0[c - 1].abs() < floor {
            u0[c - 1] = floor.copysign(u0[c - 1]);
        }
        TridiagonalLu {
            l,
            u0,
            u1,
            u2,
            swap,
        }
    }

    /// `b ← (T − σI)⁻¹ b`.
    fn solve(&self, b: &mut [f64]) {
        let c = b.len();
        for i in 0..c - 1 {
            if self.swap[i] {
                let t = b[i];
                b[i] = b[i + 1];
                b[i + 1] = t - self.l[i] * b[i + 1];
            } else {
                b[i + 1] -= self.l[i] * b[i];
            }
        }
        // c ≥ 2 (`tridiagonal_route`).
        b[c - 1] /= self.u0[c - 1];
        b[c - 2] = (b[c - 2] - self.u1[c - 2] * b[c - 1]) / self.u0[c - 2];
        for i in (0..c - 2).rev() {
            b[i] = (b[i] - self.u1[i] * b[i + 1] - self.u2[i] * b[i + 2]) / self.u0[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `Q diag(lambda) Qᵀ` for a seeded orthonormal Q (Householder QR of a Gaussian).
    fn with_spectrum(lambda: &[f64], seed: u64) -> Mat<f64> {
        let c = lambda.len();
        let mut rng = Rng::new(seed);
        let g = Mat::<f64>::from_fn(c, c, |_, _| rng.normal());
        let (q, _) = thin_qr(g.as_ref());
        let ql = Mat::<f64>::from_fn(c, c, |i, j| q[(i, j)] * lambda[j]);
        let mut a = Mat::<f64>::zeros(c, c);
        matmul(
            a.as_mut(),
            Accum::Replace,
            ql.as_ref(),
            q.transpose(),
            1.0,
            PAR,
        );
        a
    }

    /// The largest `|XᵀX − I|` entry.
    fn ortho_err(x: MatRef<'_, f64>) -> f64 {
        let r = x.ncols();
        let xtx = x.transpose() * x;
        (0..r)
            .flat_map(|i| (0..r).map(move |j| (i, j)))
            .map(|(i, j)| (xtx[(i, j)] - f64::from(u8::from(i == j))).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn the_path_laplacian_has_its_closed_form_eigenpairs() {
        // tridiag(−1, 2, −1) of order c: λ_k = 2 − 2 cos(kπ/(c+1)) with eigenvector
        // sin(ikπ/(c+1)), k = 1..c (the discrete sine transform). The largest is k = c.
        let c = 40;
        let g = Mat::<f64>::from_fn(c, c, |i, j| match i.abs_diff(j) {
            0 => 2.0,
            1 => -1.0,
            _ => 0.0,
        });
        let r = 12;
        let (lambda, x) = tridiagonal_route(g.as_ref(), r).expect("accepted");
        let h = std::f64::consts::PI / (c + 1) as f64;
        for (j, &l) in lambda.iter().enumerate() {
            let k = (c - j) as f64;
            let want = 2.0 - 2.0 * (k * h).cos();
            assert!((l - want).abs() < 4.0 * f64::EPSILON, "λ_{j} {l} vs {want}");
            let s: Vec<f64> = (1..=c).map(|i| (i as f64 * k * h).sin()).collect();
            let norm = s.iter().map(|v| v * v).sum::<f64>().sqrt();
            let dot: f64 = (0..c).map(|i| x[(i, j)] * s[i] / norm).sum();
            assert!(
                (dot.abs() - 1.0).abs() < 1e-13,
                "vector {j}: |cos| = {}",
                dot.abs()
            );
        }
        assert!(ortho_err(x.as_ref()) < 1e-14);
    }

    #[test]
    fn random_spectra_match_faers_full_decomposition() {
        for (c, r, seed) in [
            (24, 16, 1),
            (48, 16, 2),
            (72, 24, 3),
            (120, 16, 4),
            (97, 9, 5),
        ] {
            let mut rng = Rng::new(seed + 100);
            // Distinct eigenvalues over six decades, some negative (a Gram matrix has
            // none, but the routine is for any symmetric matrix).
            let spec: Vec<f64> = (0..c)
                .map(|i| {
                    10f64.powf(rng.uniform_in(-6.0, 0.0)) * if i % 7 == 3 { -1.0 } else { 1.0 }
                })
                .collect();
            let g = with_spectrum(&spec, seed);
            let (lambda, x) = tridiagonal_route(g.as_ref(), r).expect("accepted");
            let (all, e) = sym_eigh(g.as_ref()).expect("faer");
            for j in 0..r {
                let want = all[c - 1 - j];
                assert!(
                    (lambda[j] - want).abs() < 1e-14,
                    "c {c} λ_{j}: {} vs {want}",
                    lambda[j]
                );
                let dot: f64 = (0..c).map(|i| x[(i, j)] * e[(i, c - 1 - j)]).sum();
                // Both are unit vectors of an eigenvalue isolated by at least ~1e-8, so
                // they agree to about u·‖G‖/gap.
                assert!(
                    (dot.abs() - 1.0).abs() < 1e-7,
                    "c {c} vector {j}: |cos| {}",
                    dot.abs()
                );
            }
            assert!(ortho_err(x.as_ref()) < 1e-13, "c {c}");
        }
    }

    #[test]
    fn repeated_and_clustered_eigenvalues_get_an_orthonormal_basis() {
        // Eigenvalues 5 (three times), 3 (twice), 3 ± 1e-12, then 1, 0.5, …: the
        // repeated ones are the hard case for inverse iteration (one shift, several
        // vectors), which the cluster's Gram–Schmidt and shifted factorizations serve.
        let mut spec = vec![5.0, 5.0, 5.0, 3.0, 3.0, 3.0 + 1e-12, 3.0 - 1e-12];
        spec.extend((0..33).map(|i| 1.0 / (1.0 + i as f64)));
        let c = spec.len();
        let g = with_spectrum(&spec, 9);
        let r = 9;
        let (lambda, x) = tridiagonal_route(g.as_ref(), r).expect("accepted");
        let want = [5.0, 5.0, 5.0, 3.0 + 1e-12, 3.0, 3.0, 3.0 - 1e-12, 1.0, 0.5];
        for (j, (&l, &w)) in lambda.iter().zip(&want).enumerate() {
            assert!((l - w).abs() < 1e-13, "λ_{j} {l} vs {w}");
        }
        assert!(ortho_err(x.as_ref()) < 1e-13);
        // The first three span the 5-eigenspace: ‖(G − 5I) X[:, 0..3]‖ small.
        let gx = &g * x.as_ref();
        for j in 0..r {
            let res: f64 = (0..c)
                .map(|i| (gx[(i, j)] - lambda[j] * x[(i, j)]).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(res < 1e-13, "residual {j}: {res}");
        }
    }

    #[test]
    fn a_diagonal_matrix_gives_coordinate_vectors() {
        // Already tridiagonal with e = 0: every pivot of T − λI but one is a
        // difference of distinct entries, and the zero one is raised to u.
        let d = [0.25, 4.0, 1.0, 2.0, 0.5, 3.0];
        let g = Mat::<f64>::from_fn(6, 6, |i, j| if i == j { d[i] } else { 0.0 });
        let (lambda, x) = tridiagonal_route(g.as_ref(), 3).expect("accepted");
        // Bisected on T/4 to an interval of 2u: within 4·2u of the true values.
        for (l, w) in lambda.iter().zip([4.0, 3.0, 2.0]) {
            assert!((l - w).abs() <= 8.0 * f64::EPSILON, "{l} vs {w}");
        }
        for (j, at) in [1, 5, 3].into_iter().enumerate() {
            assert!((x[(at, j)].abs() - 1.0).abs() < 1e-15, "column {j}");
        }
    }

    #[test]
    fn a_result_off_its_matrix_is_rejected() {
        let g = with_spectrum(&[3.0, 2.0, 1.0, 0.5], 3);
        let (lambda, x) = tridiagonal_route(g.as_ref(), 2).expect("accepted");
        assert!(accepted(g.as_ref(), &lambda, x.as_ref()));
        // An eigenvalue moved by 1e-9 (far above 64·c·u·‖g‖ ≈ 1.7e-13): rejected.
        let moved = [lambda[0] + 1e-9, lambda[1]];
        assert!(!accepted(g.as_ref(), &moved, x.as_ref()));
        // Vectors no longer orthogonal: rejected.
        let mut skew = x.clone();
        for i in 0..4 {
            skew[(i, 1)] += 1e-9 * x[(i, 0)];
        }
        assert!(!accepted(g.as_ref(), &lambda, skew.as_ref()));
    }
}
