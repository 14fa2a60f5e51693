//! The experts of one target at initialization: factors from the SVD slices (or the
//! no-SVD ablation's random ones) and the router, with the storage rounding as a
//! parameter. `gse init` rounds to the adapter dtype; the reference lab keeps f64.
//!
//! Shapes: `W0 = U Σ Vᵀ` is `[m, n]`; expert `e` with slice `(c0, q)` and scale `s_e`
//! stores `A_e [q, n]` and `B_e [m, q]`, row-major:
//!
//! `B_e[i, c] = f_c · U[i, c0 + c]`, `A_e[c, j] = f_c · V[j, c0 + c]`,
//! `f_c = √(max(σ_{c0+c}, 0) / (s_e · ρ))`,
//!
//! so `s_e · B_e A_e = U_e Σ_e V_eᵀ / ρ` (`ρ = 1` for the paper convention). Without an
//! SVD: `B ~ N(0, std²)`, `A = 0`. Router `W_z [E, n]`: `N(0, std²)` (paper) or
//! `U(±1/√n)` (reference). Each value is computed in f64 and rounded once.
//!
//! Random streams are [`Rng::for_tensor`] of the run's seed, the tensor name `P.weight`
//! and the purpose ([`STREAM_SVD`], [`STREAM_ROUTER`], [`STREAM_NO_SVD_B`]), so a
//! target's init does not depend on which other targets are processed or on threads.

use faer::MatRef;

use crate::gse::adapter::Convention;
use crate::gse::layer::Expert;
use crate::io::dtype::FloatDtype;
use crate::util::rng::Rng;

/// Purpose of the random stream that starts a target's truncated SVD.
pub const STREAM_SVD: &str = "svd";
/// Purpose of the router's random stream.
pub const STREAM_ROUTER: &str = "router";
/// Purpose of the no-SVD ablation's `B` stream.
pub const STREAM_NO_SVD_B: &str = "no-svd-B";

/// How computed values are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rounding {
    /// Kept in f64 (the reference lab).
    Exact,
    /// Rounded once, to nearest-even, to a storage dtype (`gse init`).
    To(FloatDtype),
}

impl Rounding {
    pub fn apply(self, x: f64) -> f64 {
        match self {
            Rounding::Exact => x,
            Rounding::To(dt) => dt.round_f64(x) as f64,
        }
    }
}

/// The singular triplets an init starts from: `u [m, r]`, `v [n, r]`, `sigma [r]`.
pub struct Spectrum<'a> {
    pub sigma: &'a [f64],
    pub u: MatRef<'a, f64>,
    pub v: MatRef<'a, f64>,
}

/// Experts from the SVD slices `slices` (`(c0, rank)`, generalized first) with scales
/// `scales` (one per slice) and the reference convention's `rho` (1 for the paper's).
pub fn svd_experts(
    svd: &Spectrum,
    slices: &[(usize, usize)],
    scales: &[f64],
    rho: f64,
    rounding: Rounding,
) -> Vec<Expert> {
    let (m, n) = (svd.u.nrows(), svd.v.nrows());
    slices
        .iter()
        .zip(scales)
        .map(|(&(c0, rk), &se)| {
            let mut a = vec![0f64; rk * n];
            let mut b = vec![0f64; m * rk];
            for c in 0..rk {
                let f = (svd.sigma[c0 + c].max(0.0) / (se * rho)).sqrt();
                for j in 0..n {
                    a[c * n + j] = rounding.apply(f * svd.v[(j, c0 + c)]);
                }
                for i in 0..m {
                    b[i * rk + c] = rounding.apply(f * svd.u[(i, c0 + c)]);
                }
            }
            Expert {
                rank: rk,
                a,
                b,
                scale: se,
            }
        })
        .collect()
}

/// OLoRA's one expert of an `[m, n]` target `w0`: `B = Q[:, :r]`, `A = R[:r]` of its
/// Householder QR (PEFT's `olora_init`, whose residual `W0 − s·B·A` takes the scale
/// as it is, without dividing the factors by it), rounded once.
pub fn qr_experts(w0: MatRef<'_, f32>, rank: usize, scale: f64, rounding: Rounding) -> Vec<Expert> {
    let (m, n) = w0.shape();
    let (q, r) = crate::svd::householder::leading_qr(w0, rank);
    let a = (0..rank * n)
        .map(|k| rounding.apply(r[(k / n, k % n)]))
        .collect();
    let b = (0..m * rank)
        .map(|k| rounding.apply(q[(k / rank, k % rank)]))
        .collect();
    vec![Expert { rank, a, b, scale }]
}

/// The no-SVD ablation's experts of an `[m, n]` target: `B ~ N(0, std²)` drawn from
/// `rng` expert by expert, `A = 0`.
pub fn no_svd_experts(
    m: usize,
    n: usize,
    ranks: &[usize],
    scales: &[f64],
    std: f64,
    rng: &mut Rng,
    rounding: Rounding,
) -> Vec<Expert> {
    ranks
        .iter()
        .zip(scales)
        .map(|(&rk, &se)| Expert {
            rank: rk,
            a: vec![0.0; rk * n],
            b: (0..m * rk)
                .map(|_| rounding.apply(std * rng.normal()))
                .collect(),
            scale: se,
        })
        .collect()
}

/// The router `W_z [e, n]` of a target, row-major.
pub fn router(
    e: usize,
    n: usize,
    convention: Convention,
    std: f64,
    rng: &mut Rng,
    rounding: Rounding,
) -> Vec<f64> {
    let bound = 1.0 / (n as f64).sqrt();
    (0..e * n)
        .map(|_| {
            rounding.apply(match convention {
                Convention::Paper => std * rng.normal(),
                Convention::Reference => rng.uniform_in(-bound, bound),
            })
        })
        .collect()
}
