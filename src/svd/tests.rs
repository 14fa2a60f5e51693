//! Tests of the SVD engines against exact references on tall, wide, square and
//! rank-deficient seeded matrices.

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
    // σᵢ ∝ i^-0.1 over the whole spectrum: slow decay, the basis (capped at n)
    // fills before convergence, so this goes through thick restarts.
    let n = 200;
    let sig: Vec<f64> = (1..=n).map(|i| (i as f64).powf(-0.1)).collect();
    let buf = spectral(n, n, &sig, 0.0, 3);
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

/// A projection of the Lanczos shape, c × (c + 24): upper-banded, its scale decaying
/// down the rows as `[H | E Lᵀ]`'s does, times `tail` from row `r` on.
fn projection(c: usize, r: usize, tail: f64, rng: &mut Rng) -> Mat<f64> {
    Mat::<f64>::from_fn(c, c + 24, |i, j| {
        let scale = if i >= r { tail } else { 1.0 };
        if j + 24 >= i {
            scale * rng.normal() / (1.0 + i as f64)
        } else {
            0.0
        }
    })
}

/// The leading triplets of a projection from the eigendecomposition of its square
/// against faer's SVD of it: the same singular values to 1e-13 of θ₁, the same vectors
/// up to sign, `Y` orthonormal and `K Y = X Θ`.
#[test]
fn the_squared_projection_gives_its_leading_singular_triplets() {
    let mut rng = Rng::new(7);
    for c in [24usize, 72, 120] {
        let r = 16;
        let k = projection(c, c, 1.0, &mut rng);
        let (theta, x, y) = leading_by_eigh(k.as_ref(), r).expect("θ_r well above the floor");
        let d = dense_svd(k.as_ref(), true, true).unwrap();
        let (dx, dy) = (d.u.unwrap(), d.v.unwrap());
        for i in 0..r {
            assert!(
                (theta[i] - d.s[i]).abs() <= 1e-13 * d.s[0],
                "{c}: θ{i} {} against {}",
                theta[i],
                d.s[i]
            );
            let dot = |a: MatRef<'_, f64>, b: MatRef<'_, f64>| -> f64 {
                (0..a.nrows())
                    .map(|l| a[(l, i)] * b[(l, i)])
                    .sum::<f64>()
                    .abs()
            };
            assert!(
                (dot(x.as_ref(), dx.as_ref()) - 1.0).abs() < 1e-9,
                "{c}: x{i}"
            );
            assert!(
                (dot(y.as_ref(), dy.as_ref()) - 1.0).abs() < 1e-9,
                "{c}: y{i}"
            );
        }
        let mut g = Mat::<f64>::zeros(r, r);
        matmul(
            g.as_mut(),
            Accum::Replace,
            y.transpose(),
            y.as_ref(),
            1.0,
            PAR,
        );
        let mut ky = Mat::<f64>::zeros(c, r);
        matmul(
            ky.as_mut(),
            Accum::Replace,
            k.as_ref(),
            y.as_ref(),
            1.0,
            PAR,
        );
        for j in 0..r {
            for i in 0..r {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((g[(i, j)] - want).abs() < 1e-12, "{c}: YᵀY[{i}, {j}]");
            }
            for i in 0..c {
                let e = ky[(i, j)] - x[(i, j)] * theta[j];
                assert!(e.abs() < 1e-13 * theta[0], "{c}: (KY − XΘ)[{i}, {j}]");
            }
        }
    }
}

/// Below the floor (θ_r ≤ 1e-2·θ₁) the squared problem is refused, for the SVD.
#[test]
fn a_projection_with_a_small_leading_triplet_is_left_to_the_svd() {
    let mut rng = Rng::new(8);
    // Rows from 8 on scaled by 1e-4: θ₉ … are at most ~1e-4 of θ₁ (rows 0–7 give
    // the first 8 singular values, the others come from the scaled rows).
    let k = projection(72, 8, 1e-4, &mut rng);
    let d = dense_svd(k.as_ref(), false, false).unwrap();
    assert!(
        d.s[15] < 1e-2 * d.s[0],
        "the construction: θ₁₆/θ₁ = {}",
        d.s[15] / d.s[0]
    );
    assert!(leading_by_eigh(k.as_ref(), 16).is_none());
    assert!(
        leading_by_eigh(k.as_ref(), 8).is_some(),
        "the first 8 are above the floor"
    );
}

/// `Q₁ diag(s) Q₂ᵀ` (m × w) with singular values from 1 down to `1/cond`, geometric.
fn conditioned(m: usize, w: usize, cond: f64, seed: u64) -> Mat<f64> {
    let mut rng = Rng::new(seed);
    let (q1, q2) = (orthonormal(m, w, &mut rng), orthonormal(w, w, &mut rng));
    let mut a = Mat::<f64>::zeros(m, w);
    let s = Mat::<f64>::from_fn(w, w, |i, j| {
        q2[(j, i)] * cond.powf(-(i as f64) / (w - 1) as f64)
    });
    matmul(
        a.as_mut(),
        Accum::Replace,
        q1.as_ref(),
        s.as_ref(),
        1.0,
        PAR,
    );
    a
}

/// max |QᵀQ − I| and max |Q R − a|.
fn qr_errors(a: MatRef<'_, f64>, q: MatRef<'_, f64>, r: MatRef<'_, f64>) -> (f64, f64) {
    let w = a.ncols();
    let mut g = Mat::<f64>::zeros(w, w);
    matmul(g.as_mut(), Accum::Replace, q.transpose(), q, 1.0, PAR);
    let mut qr = Mat::<f64>::zeros(a.nrows(), w);
    matmul(qr.as_mut(), Accum::Replace, q, r, 1.0, PAR);
    let orth = (0..w)
        .flat_map(|i| (0..w).map(move |j| (i, j)))
        .map(|(i, j)| (g[(i, j)] - if i == j { 1.0 } else { 0.0 }).abs())
        .fold(0.0f64, f64::max);
    let fit = (0..w)
        .flat_map(|j| (0..a.nrows()).map(move |i| (i, j)))
        .map(|(i, j)| (qr[(i, j)] - a[(i, j)]).abs())
        .fold(0.0f64, f64::max);
    (orth, fit)
}

/// Cholesky QR as the Lanczos blocks take it (`chol_qr_into`), into a fresh Q.
fn chol_qr(a: MatRef<'_, f64>) -> Option<(Mat<f64>, Mat<f64>)> {
    let mut q = Mat::<f64>::zeros(a.nrows(), a.ncols());
    let r = chol_qr_into(a, q.as_mut())?;
    Some((q, r))
}

/// One Cholesky QR pass alone: `Q = a R⁻¹` with its R and R⁻¹.
#[allow(clippy::type_complexity)]
fn chol_qr_once(a: MatRef<'_, f64>, min_pivot: f64) -> Option<(Mat<f64>, Mat<f64>, Mat<f64>)> {
    let (r, rinv) = chol_factor(a, min_pivot)?;
    let mut q = Mat::<f64>::zeros(a.nrows(), a.ncols());
    matmul(q.as_mut(), Accum::Replace, a, rinv.as_ref(), 1.0, PAR);
    Some((q, r, rinv))
}

#[test]
fn a_well_conditioned_block_takes_one_cholesky_pass() {
    // cond 10, singular values 1 … 0.1 geometric: ‖R‖_F ‖R⁻¹‖_F = √(Σ sᵢ²) √(Σ sᵢ⁻²)
    // = 2.338 · 23.38 = 54.7 (worked in Python), under the bound of 100.
    let a = conditioned(2000, 24, 10.0, 5);
    let (q, r) = chol_qr(a.as_ref()).expect("well conditioned");
    let (q1, r1, _) = chol_qr_once(a.as_ref(), 1e-12).expect("well conditioned");
    assert!(q == q1 && r == r1, "a second pass was taken");
    let (orth, fit) = qr_errors(a.as_ref(), q.as_ref(), r.as_ref());
    // One pass: ‖QᵀQ − I‖ ≈ u·cond² ≈ 1e-14.
    assert!(
        orth < 1e-13 && fit < 1e-14,
        "orthogonality {orth:e}, fit {fit:e}"
    );
}

#[test]
fn an_ill_conditioned_block_takes_a_second_cholesky_pass() {
    // ‖R‖_F ‖R⁻¹‖_F = 1.257 · 1.257e5 = 1.58e5 (as above), over the bound.
    let a = conditioned(2000, 24, 1e5, 6);
    let (q1, r1, _) = chol_qr_once(a.as_ref(), 1e-12).expect("cond 1e5 passes the floor");
    // One pass alone leaves u·cond² ≈ 1e-6: what the second pass is for.
    let (orth1, _) = qr_errors(a.as_ref(), q1.as_ref(), r1.as_ref());
    assert!(orth1 > 1e-10, "one pass already orthonormal to {orth1:e}");
    let (q, r) = chol_qr(a.as_ref()).expect("cond 1e5 passes the floor");
    let (orth, fit) = qr_errors(a.as_ref(), q.as_ref(), r.as_ref());
    assert!(
        orth < 1e-14 && fit < 1e-14,
        "orthogonality {orth:e}, fit {fit:e}"
    );
}

#[test]
fn the_sampled_start_is_orthonormal_on_adjacent_sampled_columns_and_brings_its_product() {
    // 200 × 1000 (n ≥ 4c: groups of START_GROUP) and 200 × 150 (single columns), the
    // matrix row-major and column-major: the same draws, so the same start.
    let b = 24;
    let c = START_SAMPLES * b;
    for (m, n) in [(200, 1000), (200, 150)] {
        let buf = gaussian(m, n, 17);
        let row_major = MatRef::from_row_major_slice(&buf, m, n);
        let col_buf: Vec<f32> = (0..n)
            .flat_map(|j| (0..m).map(move |i| (i, j)))
            .map(|(i, j)| buf[i * n + j])
            .collect();
        let col_major = MatRef::from_column_major_slice(&col_buf, m, n);
        let (s1, p1) = lanczos::sampled_start(row_major, b, &mut Rng::new(3));
        let (s2, p2) = lanczos::sampled_start(col_major, b, &mut Rng::new(3));
        assert!(max_ortho_err(s1.as_ref()) < 1e-13);
        // The rows the start uses: c of them, in aligned groups when n ≥ 4c.
        let used: Vec<usize> = (0..n)
            .filter(|&r| (0..b).any(|j| s1[(r, j)] != 0.0))
            .collect();
        assert_eq!(used.len(), c.min(n), "{m}×{n}");
        if n >= 4 * c {
            for g in used.chunks(START_GROUP) {
                assert_eq!(g[0] % START_GROUP, 0, "{m}×{n}: group at {}", g[0]);
                assert!(g.windows(2).all(|w| w[1] == w[0] + 1));
            }
        }
        for j in 0..b {
            for r in 0..n {
                assert_eq!(s1[(r, j)].to_bits(), s2[(r, j)].to_bits());
            }
            // Its product against a · V₁ in f64 by plain loops: f32 rounding of the
            // start and of c-term sums, far below 1e-5 of the column.
            let exact: Vec<f64> = (0..m)
                .map(|i| {
                    (0..n)
                        .map(|r| f64::from(buf[i * n + r]) * s1[(r, j)])
                        .sum::<f64>()
                })
                .collect();
            let norm = exact.iter().map(|x| x * x).sum::<f64>().sqrt();
            for (got, name) in [(&p1, "row-major"), (&p2, "column-major")] {
                let err = (0..m)
                    .map(|i| (got[(i, j)] - exact[i]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                assert!(err < 1e-5 * norm, "{m}×{n} {name}: column {j} off by {err}");
            }
        }
    }
}

#[test]
fn a_matrix_of_low_rank_is_certified_in_three_passes_and_the_certificate() {
    // Rank 8, k = 4 (b = 12), 1200 × 1000 (above START_MIN_ELEMENTS): the free first
    // product A V₁ already spans A's column
    // space (V₁ is 12-dimensional, generic against the row space), pass 1 (Aᵀ U₁)
    // its row space; step 2's A V₂ (pass 2) leaves nothing (‖R₂‖ ≈ 0, the estimate
    // 0), Aᵀ U₂ is pass 3, then the certificate's 2: 5 in all, where the Gaussian
    // start (below TIGHT_TOL, or below START_MIN_ELEMENTS) needs one more, for the
    // first product.
    let (m, n) = (1200, 1000);
    let buf = spectral(m, n, &power_law(8, 3.0), 0.0, 23);
    let w = MatRef::from_row_major_slice(&buf, m, n);
    let o = SvdOptions {
        tol: 1e-5,
        ..opts(4)
    };
    let r = svd(w, &o).unwrap();
    check_invariants(w, &r, &o);
    assert_eq!(r.passes, 5, "residuals {:?}", r.residuals);
    let g = svd(
        w,
        &SvdOptions {
            tol: 0.99 * TIGHT_TOL,
            ..o.clone()
        },
    )
    .unwrap();
    assert_eq!(g.passes, 6, "residuals {:?}", g.residuals);
    let (m, n) = (400, 300);
    assert!(m * n < START_MIN_ELEMENTS);
    let buf = spectral(m, n, &power_law(8, 3.0), 0.0, 23);
    let w = MatRef::from_row_major_slice(&buf, m, n);
    let small = svd(w, &o).unwrap();
    check_invariants(w, &small, &o);
    assert_eq!(small.passes, 6, "residuals {:?}", small.residuals);
}

#[test]
fn a_half_step_stop_leaves_out_the_last_v_side_pass() {
    // At 2^22 elements and tol ≥ TIGHT_TOL the start is sampled and its product free:
    // a run that stops after a whole step j has taken 2j − 1 passes and the
    // certificate's 2, an odd count, and one that stops after the U-side half of step
    // j (the square projection certified, Aᵀ·U_j never formed) 2j − 2 and 2, an even
    // one. On this slowly decaying spectrum (σᵢ ∝ i^(-1/2), 300 of them, noise 1e-3)
    // the half-step stop certifies.
    let (m, n) = (4096, 1024);
    // HALF_MIN_ELEMENTS (2^22) is above START_MIN_ELEMENTS (2^20).
    assert!(m * n >= HALF_MIN_ELEMENTS);
    let buf = spectral(m, n, &power_law(300, 1.0), 1e-3, 4);
    let w = MatRef::from_row_major_slice(&buf, m, n);
    let o = opts(16);
    assert!(o.tol >= TIGHT_TOL);
    let t = check_against_exact(w, &o);
    assert_eq!(t.passes % 2, 0, "{} passes: a whole-step stop", t.passes);
}
