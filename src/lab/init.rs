//! Initialization of one layer (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

/// A layer at init and the singular values its SVD kept (zeros without SVD).
pub struct InitLayer {
    pub layer: GseLayer,
    pub sigma: Vec<f64>,
}

/// Initializes the layer of target `t` by `plan` (the maths of `crate::gse::init`, with
/// per-expert ranks): the same random streams as `gse init` (`svd`, `router`,
/// `no-svd-B` of `P.weight`), factors and `W̃0` in f64.
pub fn init_layer(
    t: &TargetWeight,
    plan: &LayerPlan,
    router_std: f64,
    seed: u64,
) -> Result<InitLayer> {
    let (m, n) = (t.m, t.n);
    let name = format!("{}.weight", t.module);
    let ranks: Vec<usize> = plan
        .gen_ranks
        .iter()
        .chain(&plan.spec_ranks)
        .copied()
        .collect();
    let (g, e) = (plan.gen_ranks.len(), plan.spec_ranks.len());
    let r: usize = ranks.iter().sum();
    if r > m.min(n) || ranks.contains(&0) {
        return Err(Error::Usage(format!(
            "`{name}` of shape [{m}, {n}] cannot hold experts of ranks {ranks:?}"
        )));
    }
    let mut base: Vec<f64> = t.w0.iter().map(|&x| x as f64).collect();
    let mut sigma = vec![0.0; r];
    let mut experts: Vec<Expert> = Vec::with_capacity(g + e);
    let slices: Vec<(usize, usize)> = ranks
        .iter()
        .scan(0, |acc, &rk| {
            let o = *acc;
            *acc += rk;
            Some((o, rk))
        })
        .collect();
    match plan.init {
        InitRule::Svd { s_g, spec } => {
            let opts = SvdOptions {
                rank: r,
                seed: Rng::for_tensor(seed, &name, STREAM_SVD).next_u64(),
                ..SvdOptions::default()
            };
            let w = MatRef::from_row_major_slice(&t.w0, m, n);
            let svd = crate::svd::svd(w, &opts).map_err(|err| Error::Svd {
                tensor: name.clone(),
                reason: err.to_string(),
            })?;
            sigma = svd.s.clone();
            let mut scales = vec![s_g; g];
            match spec {
                SpecScale::Constant { s_base } => scales.extend(std::iter::repeat_n(s_base, e)),
                SpecScale::TraceInverse { s_base } => {
                    let floor = noise_floor_per_rank(m, n, sigma.first().copied().unwrap_or(0.0));
                    let spec_scales =
                        trace_inverse(&sigma, &slices[g..], s_base, floor).map_err(|reason| {
                            Error::Numeric {
                                tensor: name.clone(),
                                reason,
                            }
                        })?;
                    scales.extend(spec_scales);
                }
            }
            let spectrum = Spectrum {
                sigma: &sigma,
                u: svd.u.as_ref(),
                v: svd.v.as_ref(),
            };
            experts = svd_experts(&spectrum, &slices, &scales, 1.0, Rounding::Exact);
            // W̃0 −= ω s B A with ω = 1/G (generalized) or 1/E (specialized), in f64,
            // expert by expert (the lab keeps W̃0 unrounded).
            for (ei, ex) in experts.iter().enumerate() {
                let omega = if ei < g {
                    1.0 / g as f64
                } else {
                    1.0 / e as f64
                };
                let rk = ex.rank;
                for i in 0..m {
                    let row = &mut base[i * n..(i + 1) * n];
                    for c in 0..rk {
                        axpy(
                            -omega * ex.scale * ex.b[i * rk + c],
                            &ex.a[c * n..(c + 1) * n],
                            row,
                        );
                    }
                }
            }
        }
        InitRule::NoSvd { s_g, s_base } => {
            let mut brng = Rng::for_tensor(seed, &name, STREAM_NO_SVD_B);
            let scales: Vec<f64> = (0..g + e)
                .map(|ei| if ei < g { s_g } else { s_base })
                .collect();
            experts = no_svd_experts(
                m,
                n,
                &ranks,
                &scales,
                router_std,
                &mut brng,
                Rounding::Exact,
            );
        }
        InitRule::LoraZero { scale } => {
            let mut arng = Rng::for_tensor(seed, &name, "lora-A");
            let bound = 1.0 / (n as f64).sqrt();
            for &rk in &ranks {
                let a: Vec<f64> = (0..rk * n)
                    .map(|_| arng.uniform_in(-bound, bound))
                    .collect();
                experts.push(Expert {
                    rank: rk,
                    a,
                    b: vec![0.0; m * rk],
                    scale,
                });
            }
        }
    }
    let mut rng = Rng::for_tensor(seed, &name, STREAM_ROUTER);
    let router = router(
        e,
        n,
        Convention::Paper,
        router_std,
        &mut rng,
        Rounding::Exact,
    );
    let specialized = experts.split_off(g);
    Ok(InitLayer {
        layer: GseLayer {
            module: t.module.clone(),
            m,
            n,
            base,
            bias: None,
            generalized: experts,
            specialized,
            router,
            top_k: if e > 0 { plan.top_k } else { 0 },
        },
        sigma,
    })
}

/// A layer that is `W0` alone (no experts): the frozen model and the teacher.
pub fn frozen_layer(t: &TargetWeight) -> GseLayer {
    GseLayer {
        module: t.module.clone(),
        m: t.m,
        n: t.n,
        base: t.w0.iter().map(|&x| x as f64).collect(),
        bias: None,
        generalized: Vec::new(),
        specialized: Vec::new(),
        router: Vec::new(),
        top_k: 0,
    }
}
