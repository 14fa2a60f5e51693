//! Per-target layouts and budgets (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

/// How one layer's experts are initialized.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum InitRule {
    /// The paper's: factors from the SVD slices, `W̃0 = W0 − W_res`.
    Svd { s_g: f64, spec: SpecScale },
    /// `B ~ N(0, router_std²)`, `A = 0`, W0 untouched (the `no-svd` ablation of `gse init`).
    NoSvd { s_g: f64, s_base: f64 },
    /// LoRA's: `A ~ U(±1/√n)`, `B = 0`, W0 untouched.
    LoraZero { scale: f64 },
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(tag = "rule", rename_all = "kebab-case")]
pub enum SpecScale {
    /// `s_i = s_base · C / Tr(Σ_i)`, `C` the mean trace (Theorem 1).
    TraceInverse {
        s_base: f64,
    },
    Constant {
        s_base: f64,
    },
}

/// The experts of one target.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LayerPlan {
    pub gen_ranks: Vec<usize>,
    pub spec_ranks: Vec<usize>,
    pub top_k: usize,
    pub init: InitRule,
}

impl LayerPlan {
    pub fn params(&self, m: usize, n: usize) -> u64 {
        let r: usize = self.gen_ranks.iter().chain(&self.spec_ranks).sum();
        (r * (m + n) + self.spec_ranks.len() * n) as u64
    }
    pub fn total_rank(&self) -> usize {
        self.gen_ranks.iter().chain(&self.spec_ranks).sum()
    }
}

/// `r` split over `c` experts, the remainder to the lowest indices.
pub fn split_rank(r: usize, c: usize) -> Vec<usize> {
    (0..c).map(|i| r / c + usize::from(i < r % c)).collect()
}

/// Total ranks per target so that `Σ r_t (m_t+n_t) + Σ fixed_t` is as close as one
/// rank step allows to `Σ goal_t`: each target starts at `⌊(goal_t − fixed_t)/(m_t+n_t)⌋`,
/// then targets in decreasing order of the dropped fraction get one more rank while
/// that brings the total closer.
pub fn match_ranks(
    dims: &[(usize, usize)],
    goal: &[u64],
    fixed: &[u64],
    min_rank: usize,
) -> Vec<usize> {
    let mut ranks = Vec::with_capacity(dims.len());
    let mut frac = Vec::with_capacity(dims.len());
    let mut deficit: i64 = 0;
    for (t, &(m, n)) in dims.iter().enumerate() {
        let per = (m + n) as f64;
        let x = (goal[t] as f64 - fixed[t] as f64) / per;
        let cap = m.min(n);
        let r = (x.floor().max(0.0) as usize).clamp(min_rank.min(cap), cap);
        frac.push((x - r as f64, t));
        deficit += goal[t] as i64 - fixed[t] as i64 - (r * (m + n)) as i64;
        ranks.push(r);
    }
    frac.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    for &(_, t) in &frac {
        let (m, n) = dims[t];
        let step = (m + n) as i64;
        if ranks[t] < m.min(n) && 2 * deficit >= step {
            ranks[t] += 1;
            deficit -= step;
        }
    }
    ranks
}

/// Trainable parameters of one variant and how they were matched.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ParamBudget {
    pub adapter: u64,
    pub router: u64,
    pub head: u64,
    pub trainable: u64,
    /// `(adapter + router) / GSE's − 1`, in percent.
    pub vs_gse_percent: f64,
    pub matched_by: String,
    /// Total rank per target.
    pub ranks: Vec<usize>,
}

/// The layer plans of a variant for `dims` (`[m, n]` per target, in model order),
/// with budgets matched to GSE's `r(m+n) + E·n` per target.
pub fn plan_layers(
    variant: Variant,
    shape: &GseShape,
    dims: &[(usize, usize)],
) -> Result<(Vec<LayerPlan>, String)> {
    let (g, e, d, k) = (
        shape.generalized,
        shape.specialized(),
        shape.expert_rank(),
        shape.top_k,
    );
    let gse_goal: Vec<u64> = dims
        .iter()
        .map(|&(m, n)| (shape.rank * (m + n) + e * n) as u64)
        .collect();
    let zeros = vec![0u64; dims.len()];
    let trace = SpecScale::TraceInverse {
        s_base: shape.s_base,
    };
    let svd = |spec| InitRule::Svd {
        s_g: shape.s_g,
        spec,
    };
    let same = |init: InitRule| -> Vec<LayerPlan> {
        dims.iter()
            .map(|_| LayerPlan {
                gen_ranks: vec![d; g],
                spec_ranks: vec![d; e],
                top_k: k,
                init,
            })
            .collect()
    };
    let n_all = shape.experts;
    Ok(match variant {
        Variant::Gse | Variant::Alpha0 => (same(svd(trace)), "the GSE layout itself".into()),
        Variant::ConstantScaling => (
            same(svd(SpecScale::Constant {
                s_base: shape.s_base,
            })),
            "the GSE layout (only the specialized scales differ)".into(),
        ),
        Variant::NoSvd => (
            same(InitRule::NoSvd {
                s_g: shape.s_g,
                s_base: shape.s_base,
            }),
            "the GSE layout (only the init differs)".into(),
        ),
        Variant::Lora | Variant::Pissa => {
            let ranks = match_ranks(dims, &gse_goal, &zeros, 1);
            let init = if variant == Variant::Lora {
                InitRule::LoraZero {
                    scale: shape.lora_scale,
                }
            } else {
                InitRule::Svd {
                    s_g: 1.0,
                    spec: trace,
                }
            };
            (
                ranks
                    .iter()
                    .map(|&r| LayerPlan {
                        gen_ranks: vec![r],
                        spec_ranks: vec![],
                        top_k: 0,
                        init,
                    })
                    .collect(),
                "rank r_t per target with Σ r_t(m+n) nearest to GSE's Σ r(m+n) + E·n".into(),
            )
        }
        Variant::LoraMoe => {
            if e == 0 {
                return Err(Error::Usage(
                    "variant `lora-moe` needs specialized experts (`--generalized` < `--experts`)"
                        .into(),
                ));
            }
            let init = InitRule::LoraZero {
                scale: shape.lora_scale,
            };
            (
                dims.iter()
                    .map(|_| LayerPlan {
                        gen_ranks: vec![],
                        spec_ranks: split_rank(shape.rank, e),
                        top_k: k,
                        init,
                    })
                    .collect(),
                format!(
                    "E = {e} routed experts sharing GSE's total rank {} (remainder to the lowest indices): exactly r(m+n) + E·n",
                    shape.rank
                ),
            )
        }
        Variant::NoGeneralized => {
            let fixed: Vec<u64> = dims.iter().map(|&(_, n)| (n_all * n) as u64).collect();
            let ranks = match_ranks(dims, &gse_goal, &fixed, n_all);
            let top = k.max(1).min(n_all);
            (
                ranks
                    .iter()
                    .map(|&r| LayerPlan {
                        gen_ranks: vec![],
                        spec_ranks: split_rank(r, n_all),
                        top_k: top,
                        init: svd(trace),
                    })
                    .collect(),
                format!(
                    "{n_all} routed experts (router {n_all}·n): total rank r_t per target with Σ r_t(m+n) + {n_all}·n nearest to GSE's"
                ),
            )
        }
        Variant::HeadOnly => (
            dims.iter()
                .map(|_| LayerPlan {
                    gen_ranks: vec![],
                    spec_ranks: vec![],
                    top_k: 0,
                    init: InitRule::LoraZero {
                        scale: shape.lora_scale,
                    },
                })
                .collect(),
            "control: no adapter parameters (not matched)".into(),
        ),
        Variant::NoSpecialized => {
            let ranks = match_ranks(dims, &gse_goal, &zeros, n_all);
            (
                ranks
                    .iter()
                    .map(|&r| LayerPlan {
                        gen_ranks: split_rank(r, n_all),
                        spec_ranks: vec![],
                        top_k: 0,
                        init: svd(trace),
                    })
                    .collect(),
                format!(
                    "{n_all} always-on experts, no router: total rank r_t per target with Σ r_t(m+n) nearest to GSE's"
                ),
            )
        }
    })
}
