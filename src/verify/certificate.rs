//! The SVD certificate recomputed from the stored factors (module header of
//! [`super`]): σ̂, û, v̂ recovered from `s·ρ·‖B_c‖·‖A_c‖`, residuals against W0, and
//! the tensor to blame when a component fails.

use super::*;

/// The SVD certificate of the stored triplets. Returns the certificate, the
/// recovered σ̂, and whether the stored singular values match the certified ones.
pub(super) fn certificate(
    cx: &Cx,
    t: &Target,
    f: &TargetFactors,
    w0: &[f32],
    fails: &mut Vec<Failure>,
) -> (Certificate, Vec<f64>, bool) {
    let cfg = cx.cfg;
    let (m, n) = (t.shape[0], t.shape[1]);
    let module = t.module.as_str();
    let keys = Keys::of(module, cfg);
    let r = cfg.rank;
    let rho = match cfg.convention {
        Convention::Paper => 1.0,
        Convention::Reference => cfg.rho.unwrap_or(1.0),
    };
    let mut u = Mat::<f64>::zeros(m, r);
    let mut v = Mat::<f64>::zeros(n, r);
    let mut sh = vec![0f64; r];
    let mut norms = vec![(0f64, 0f64, 0f64, 0usize); r]; // (‖A_c‖, ‖B_c‖, s, expert)
    for e in 0..cfg.num_experts {
        let (a, b, s) = f.expert(cfg, e);
        let (c0, rk) = cfg.layout().slice(e);
        for c in 0..rk {
            let k = c0 + c;
            let nb = (0..m)
                .map(|i| (b[i * rk + c] as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            let na = (0..n)
                .map(|j| (a[c * n + j] as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            sh[k] = s as f64 * rho * nb * na;
            norms[k] = (na, nb, s as f64, e);
            if nb > 0.0 {
                for i in 0..m {
                    u[(i, k)] = b[i * rk + c] as f64 / nb;
                }
            }
            if na > 0.0 {
                for j in 0..n {
                    v[(j, k)] = a[c * n + j] as f64 / na;
                }
            }
        }
    }
    let w = MatRef::from_row_major_slice(w0, m, n);
    let res = crate::svd::residuals(w, &sh, u.as_ref(), v.as_ref());
    let ua = cfg.adapter_dtype.dtype().unit_roundoff();
    let bound = cfg.svd.tol + 8.0 * ua;
    let cert = Certificate {
        max_residual: res.iter().copied().fold(0.0, f64::max),
        bound,
    };
    let s1 = sh
        .iter()
        .copied()
        .chain(f.sigma.iter().map(|&x| x as f64))
        .fold(0.0, f64::max);
    let ok: Vec<bool> = res.iter().map(|&x| x <= bound).collect();
    let mut blamed: HashSet<(String, usize)> = HashSet::new();
    for k in (0..r).filter(|&k| !ok[k]) {
        let (na, nb, s, e) = norms[k];
        let c = k - cfg.layout().slice(e).0;
        let (ka, kb) = if e < cfg.num_generalized_experts {
            (&keys.gen_a, &keys.gen_b)
        } else {
            (&keys.spec_a, &keys.spec_b)
        };
        let uk: Vec<f64> = (0..m).map(|i| u[(i, k)]).collect();
        let vk: Vec<f64> = (0..n).map(|j| v[(j, k)]).collect();
        let scale2 = (s1 * s1).max(f64::MIN_POSITIVE);
        let r_b = direction_residual(w0, m, n, &uk, true) / scale2;
        let r_a = direction_residual(w0, m, n, &vk, false) / scale2;
        let dir_bound = 4.0 * bound;
        let what = format!(
            "{} component {c} (σ_{}): certificate residual {:.3e} > bound {:.3e}",
            expert_label(cfg, e),
            k + 1,
            res[k],
            bound
        );
        let mut blame = |tensor: &str, check: Check, why: String| {
            if blamed.insert((tensor.to_string(), e)) {
                fails.push(fail(
                    check,
                    tensor,
                    &cx.adapter_file,
                    Some(module),
                    format!("{what}: {why}"),
                ));
            }
        };
        if r_a > dir_bound || r_b > dir_bound || r_a.is_nan() || r_b.is_nan() {
            if r_a > dir_bound || r_a.is_nan() {
                blame(
                    ka,
                    Check::SvdCertificate,
                    format!("row {c} of `lora_A` is not a right singular vector of W0 (direction residual {r_a:.3e} > {dir_bound:.3e})"),
                );
            }
            if r_b > dir_bound || r_b.is_nan() {
                blame(
                    kb,
                    Check::SvdCertificate,
                    format!("column {c} of `lora_B` is not a left singular vector of W0 (direction residual {r_b:.3e} > {dir_bound:.3e})"),
                );
            }
            continue;
        }
        // Directions are singular vectors: the magnitude is off.
        let rq = rayleigh(w0, m, n, &uk, &vk);
        let (a2, b2) = (s * rho * na * na, s * rho * nb * nb);
        if (a2 - b2).abs() > (6.0 * ua + 1e-9) * a2.max(b2) {
            let (tensor, val) = if (a2 - rq).abs() >= (b2 - rq).abs() {
                (ka, a2)
            } else {
                (kb, b2)
            };
            blame(
                tensor,
                Check::FactorNorm,
                format!(
                    "s·ρ·‖·‖² of the factor is {val:.6e}, but uᵀ W0 v = {rq:.6e} (‖A_c‖ ≠ ‖B_c‖)"
                ),
            );
        } else {
            blame(
                &keys.scaling,
                Check::SvdCertificate,
                format!(
                    "recovered σ = s·ρ·‖B_c‖·‖A_c‖ = {:.6e}, but uᵀ W0 v = {rq:.6e}: the scale s = {s} does not match its factors",
                    sh[k]
                ),
            );
        }
    }
    // PEFT's layout stores no singular values: the recovered ones are the reference.
    if f.sigma.is_empty() {
        return (cert, sh, false);
    }
    // Certified components must match the stored singular values.
    let tol_rel = 4.0 * ua + 4.0 * f64::from(f32::EPSILON) / 2.0;
    let mut sigma_ok = true;
    for k in (0..r).filter(|&k| ok[k]) {
        let stored = f.sigma[k] as f64;
        if (stored - sh[k]).abs() > tol_rel * sh[k] + f64::from(f32::EPSILON) / 2.0 * s1 {
            if sigma_ok {
                fails.push(fail(
                    Check::SingularValues,
                    keys.sigma.as_str(),
                    &cx.adapter_file,
                    Some(module),
                    format!(
                        "σ_{} stored as {stored:.6e}, but the certified factors give s·ρ·‖B‖·‖A‖ = {:.6e}",
                        k + 1,
                        sh[k]
                    ),
                ));
            }
            sigma_ok = false;
        }
    }
    (cert, sh, sigma_ok)
}

/// `ulp(x)` (spacing from |x| to the next larger value) of a value `x` that is
/// exactly representable in `dt`: a bit increment for f32 and bf16 (bf16 is the top
/// half of an f32), [`FloatDtype::ulp`] otherwise.
#[inline]
pub(super) fn stored_ulp(dt: FloatDtype, x: f32) -> f64 {
    let step = match dt {
        FloatDtype::F32 => 1,
        FloatDtype::Bf16 => 1 << 16,
        FloatDtype::F16 => return dt.ulp(x),
    };
    let a = x.abs();
    f32::from_bits(a.to_bits() + step) as f64 - a as f64
}

/// `‖W Wᵀ x − λ x‖` with `λ = ‖Wᵀ x‖²` (`left`), or `‖Wᵀ W x − λ x‖` with
/// `λ = ‖W x‖²`: zero iff the unit vector `x` is a singular vector on its own.
pub(super) fn direction_residual(w: &[f32], m: usize, n: usize, x: &[f64], left: bool) -> f64 {
    let mut y = vec![0f64; if left { n } else { m }];
    let mut z = vec![0f64; x.len()];
    if left {
        for i in 0..m {
            let row = &w[i * n..(i + 1) * n];
            for (yj, &wij) in y.iter_mut().zip(row) {
                *yj += wij as f64 * x[i];
            }
        }
        for i in 0..m {
            let row = &w[i * n..(i + 1) * n];
            z[i] = row.iter().zip(&y).map(|(&a, b)| a as f64 * b).sum();
        }
    } else {
        for i in 0..m {
            let row = &w[i * n..(i + 1) * n];
            y[i] = row.iter().zip(x).map(|(&a, b)| a as f64 * b).sum();
        }
        for i in 0..m {
            let row = &w[i * n..(i + 1) * n];
            for (zj, &wij) in z.iter_mut().zip(row) {
                *zj += wij as f64 * y[i];
            }
        }
    }
    let lambda: f64 = y.iter().map(|a| a * a).sum();
    z.iter()
        .zip(x)
        .map(|(a, b)| (a - lambda * b).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// `uᵀ W v`.
pub(super) fn rayleigh(w: &[f32], m: usize, n: usize, u: &[f64], v: &[f64]) -> f64 {
    (0..m)
        .map(|i| {
            u[i] * w[i * n..(i + 1) * n]
                .iter()
                .zip(v)
                .map(|(&a, b)| a as f64 * b)
                .sum::<f64>()
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stored_ulp_is_the_spacing_above() {
        // ulp(1) = 2^-23 (f32), 2^-7 (bf16); at 2^k the spacing above is the binade's.
        assert_eq!(stored_ulp(FloatDtype::F32, 1.0), 2f64.powi(-23));
        assert_eq!(stored_ulp(FloatDtype::Bf16, -1.0), 2f64.powi(-7));
        assert_eq!(stored_ulp(FloatDtype::Bf16, 0.75), 2f64.powi(-8));
        // 0: the smallest subnormal, 2^-149 (f32) and 2^-133 (bf16).
        assert_eq!(stored_ulp(FloatDtype::F32, 0.0), 2f64.powi(-149));
        assert_eq!(stored_ulp(FloatDtype::Bf16, 0.0), 2f64.powi(-133));
        // It agrees with the general definition on stored values.
        for x in [3.0f32, -0.015625, 1.5e-3, 7.0e5] {
            let b = FloatDtype::Bf16.round_f64(x as f64);
            assert_eq!(stored_ulp(FloatDtype::Bf16, b), FloatDtype::Bf16.ulp(b));
            assert_eq!(stored_ulp(FloatDtype::F32, x), FloatDtype::F32.ulp(x));
        }
    }
}
