//! The leading `r` columns of a Householder QR, `W = Q R`: `Q_r = Q[:, :r]` (m × r,
//! orthonormal) and `R_r = R[:r, :]` (r × n, upper trapezoidal), in f64 — what OLoRA
//! initializes from (`torch.linalg.qr(W)` truncated, PEFT's `olora_init`).
//!
//! Only the first `r` reflectors are formed, as LAPACK's `dgeqrf` forms them
//! (`dlarfg`: `β = −sign(α)·‖x‖`, `τ = (β − α)/β`, `v = x/(α − β)` with `v₀ = 1`; no
//! reflection, `τ = 0`, when the column below the diagonal is already zero), so the
//! signs are the ones torch and numpy get; cost `≈ 2·m·n·r + 2·m·r²` flops.

use faer::{Mat, MatRef};

/// `(Q_r, R_r)` of `w` (m × n) for `r ≤ min(m, n)`.
pub fn leading_qr(w: MatRef<'_, f32>, r: usize) -> (Mat<f64>, Mat<f64>) {
    let (m, n) = w.shape();
    assert!(r <= m.min(n), "rank {r} exceeds min({m}, {n})");
    let mut a = Mat::<f64>::from_fn(m, n, |i, j| f64::from(w[(i, j)]));
    let mut vs: Vec<Vec<f64>> = Vec::with_capacity(r);
    let mut taus = Vec::with_capacity(r);
    for j in 0..r {
        let alpha = a[(j, j)];
        let xnorm = (j + 1..m)
            .map(|i| a[(i, j)] * a[(i, j)])
            .sum::<f64>()
            .sqrt();
        let mut v = vec![0f64; m - j];
        v[0] = 1.0;
        if xnorm == 0.0 {
            vs.push(v);
            taus.push(0.0);
            continue;
        }
        let beta = -alpha.signum() * alpha.hypot(xnorm);
        let tau = (beta - alpha) / beta;
        let scale = 1.0 / (alpha - beta);
        for i in j + 1..m {
            v[i - j] = a[(i, j)] * scale;
        }
        a[(j, j)] = beta;
        for i in j + 1..m {
            a[(i, j)] = 0.0;
        }
        // H = I − τ v vᵀ on the columns right of j.
        for c in j + 1..n {
            let dot: f64 = (j..m).map(|i| v[i - j] * a[(i, c)]).sum();
            let f = tau * dot;
            if f != 0.0 {
                for i in j..m {
                    a[(i, c)] -= f * v[i - j];
                }
            }
        }
        vs.push(v);
        taus.push(tau);
    }
    let rr = Mat::<f64>::from_fn(r, n, |i, c| if c >= i { a[(i, c)] } else { 0.0 });
    // Q_r = H₀ H₁ … H_{r−1} I[:, :r], applied from the last reflector on.
    let mut q = Mat::<f64>::from_fn(m, r, |i, c| if i == c { 1.0 } else { 0.0 });
    for j in (0..r).rev() {
        let (v, tau) = (&vs[j], taus[j]);
        if tau == 0.0 {
            continue;
        }
        for c in 0..r {
            let dot: f64 = (j..m).map(|i| v[i - j] * q[(i, c)]).sum();
            let f = tau * dot;
            if f != 0.0 {
                for i in j..m {
                    q[(i, c)] -= f * v[i - j];
                }
            }
        }
    }
    (q, rr)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hand_worked_qr() {
        // W = [[3, 1], [4, 2]]: x = (3, 4), ‖x‖ = 5, β = −5, so R₀ = (−5, −(3·1 + 4·2)/5)
        // = (−5, −2.2) and Q[:, 0] = −(3, 4)/5.
        let w = [3f32, 1.0, 4.0, 2.0];
        let (q, r) = leading_qr(MatRef::from_row_major_slice(&w, 2, 2), 1);
        assert!((r[(0, 0)] + 5.0).abs() < 1e-15 && (r[(0, 1)] + 2.2).abs() < 1e-15);
        assert!((q[(0, 0)] + 0.6).abs() < 1e-15 && (q[(1, 0)] + 0.8).abs() < 1e-15);
    }

    #[test]
    fn the_full_factorization_rebuilds_w() {
        let (m, n) = (7, 5);
        let w: Vec<f32> = (0..m * n)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 3.0)
            .collect();
        let wr = MatRef::from_row_major_slice(&w, m, n);
        let (q, r) = leading_qr(wr, n);
        let qr = &q * &r;
        let qtq = q.transpose() * &q;
        for i in 0..m {
            for j in 0..n {
                assert!((qr[(i, j)] - f64::from(w[i * n + j])).abs() < 1e-13);
            }
        }
        for i in 0..n {
            for j in 0..n {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((qtq[(i, j)] - want).abs() < 1e-14);
            }
        }
    }
}
