//! Expert scales, and the weight of each expert in the residual and in the expected
//! equivalent weight (docs/gse-math.md).
//!
//! Scales `s_e` (generalized first):
//! - convention `paper`: `s_g` for every generalized expert; specialized
//!   `s_i = s_base · C / Tr(Σ_i)` with `C = (1/E) Σ_j Tr(Σ_j)` (`trace-inverse`, the
//!   gradient-scale balancing of Theorem 1; only with an SVD) or `s_base` (`constant`);
//! - convention `reference` (the public PyTorch code): `√(3ηn/r_e)`, or trace-inverse
//!   specialized scales with `--gradient-scale-balancing`.
//!
//! A trace at or below the noise floor `max(m, n)·ε_f32·σ₁·rank_i` makes the
//! trace-inverse scale undefined: the caller decides what that means (init skips the
//! target, verify reports it, the lab refuses the layer).

use crate::gse::adapter::{AdapterConfig, Convention, Init, SpecializedScaling};

/// `max(m, n)·ε_f32·σ₁`: the noise floor of one singular component of an `[m, n]`
/// weight whose top singular value is `sigma1`; a slice of rank `q` has `q` times it.
pub fn noise_floor_per_rank(m: usize, n: usize, sigma1: f64) -> f64 {
    (m.max(n) as f64) * f64::from(f32::EPSILON) * sigma1
}

/// Trace-inverse scales of the specialized slices `spec` (`(first component, rank)`)
/// of `sigma`: `s_base · C / Tr(Σ_i)`, `C` the mean trace. Errors when a trace is at
/// the noise floor `floor_per_rank · rank_i`.
pub fn trace_inverse(
    sigma: &[f64],
    spec: &[(usize, usize)],
    s_base: f64,
    floor_per_rank: f64,
) -> Result<Vec<f64>, String> {
    let traces: Vec<f64> = spec
        .iter()
        .map(|&(c0, rk)| sigma[c0..c0 + rk].iter().sum())
        .collect();
    let c = traces.iter().sum::<f64>() / spec.len().max(1) as f64;
    let mut out = Vec::with_capacity(spec.len());
    for (i, (t, &(_, rk))) in traces.iter().zip(spec).enumerate() {
        let floor = floor_per_rank * rk as f64;
        if *t <= floor {
            return Err(format!(
                "rank-deficient: Tr(Σ_{}) = {t:.3e} is at the noise floor {floor:.3e}, so the trace-inverse scale is undefined",
                i + 1
            ));
        }
        out.push(s_base * c / t);
    }
    Ok(out)
}

/// Scales of all experts of an adapter (generalized, then specialized) from the kept
/// singular values of a target with `n` inputs. Errors when a trace-inverse scale
/// would divide by a trace at the noise floor.
pub fn scales(
    cfg: &AdapterConfig,
    sigma: &[f64],
    n: usize,
    floor_per_rank: f64,
) -> Result<Vec<f64>, String> {
    let layout = cfg.layout();
    let (g, e) = (layout.num_generalized, layout.num_specialized);
    let (rg, d) = (layout.generalized_rank, layout.specialized_rank);
    let spec: Vec<(usize, usize)> = (g..g + e).map(|i| layout.slice(i)).collect();
    let mut s = Vec::with_capacity(g + e);
    match cfg.convention {
        Convention::Paper => {
            s.extend(std::iter::repeat_n(cfg.s_g, g));
            match cfg.specialized_scaling {
                SpecializedScaling::TraceInverse if cfg.init == Init::Svd => {
                    s.extend(trace_inverse(sigma, &spec, cfg.s_base, floor_per_rank)?)
                }
                _ => s.extend(std::iter::repeat_n(cfg.s_base, e)),
            }
        }
        Convention::Reference => {
            let eta = cfg.eta.unwrap_or(1.0);
            s.extend(std::iter::repeat_n(
                (3.0 * eta * n as f64 / rg as f64).sqrt(),
                g,
            ));
            match cfg.specialized_scaling {
                SpecializedScaling::TraceInverse => {
                    s.extend(trace_inverse(sigma, &spec, cfg.s_base, floor_per_rank)?)
                }
                _ => s.extend(std::iter::repeat_n(
                    (3.0 * eta * n as f64 / d as f64).sqrt(),
                    e,
                )),
            }
        }
    }
    Ok(s)
}

/// Weight `c_e` of expert e in the residual `W_res = Σ_e c_e s_e B_e A_e` that init
/// subtracts from W0: `1/G` or `1/E` (`paper`), `init_cof` (`reference`).
pub fn residual_weight(cfg: &AdapterConfig, e: usize) -> f64 {
    match cfg.convention {
        Convention::Paper => expected_weight(cfg, e),
        Convention::Reference => cfg.init_cof.unwrap_or(1.0),
    }
}

/// Expected weight `w_e` of expert e in the forward pass under symmetric routing:
/// `1/G` (generalized, always on, averaged) or `1/E` (specialized), both conventions.
pub fn expected_weight(cfg: &AdapterConfig, e: usize) -> f64 {
    let (g, ne) = (cfg.num_generalized_experts, cfg.num_specialized_experts);
    if e < g {
        1.0 / g as f64
    } else {
        1.0 / ne as f64
    }
}
