//! The reference training run: a small model built from real checkpoint targets, a
//! synthetic multi-skill control task, the variants compared at one parameter
//! budget, the training loop, the Theorem-1 gradient probe, and the logs.
//!
//! Model (f64 throughout, batch `[T, H]` row-major): `K` text MLP blocks of a
//! checkpoint, each `h ← h + down(silu(gate(n)) ⊙ up(n))` with
//! `n = RMSNorm(h) ⊙ w_norm` (`post_attention_layernorm`, frozen, `rms_norm_eps` of
//! the config), every projection a [`GseLayer`](crate::gse::layer::GseLayer); then an
//! OpenVLA-OFT MLP action head on `H` (`h = 2H`): `LayerNorm → Linear(H, h) → ReLU →
//! 2 × [LayerNorm → Linear(h, h) → ReLU → +residual] → LayerNorm → Linear(h, A)`
//! with `A = chunk · action_dim`, LayerNorm ε = 1e-5, PyTorch's default init
//! (`U(±1/√fan_in)` weights and biases, LayerNorm γ = 1, β = 0). Loss
//! `L = mean|â − a| + α Σ_layers L_bal`.
//!
//! Task ("multi-skill control", [`Dataset`]): skill `c` of `C`, input
//! `x = scale · (μ_c + noise · ξ)` with `μ_c, ξ ~ N(0, I_H)`; target `a = head₀(h_K)`
//! of a teacher that is the frozen model (W0 everywhere, the head at its seeded
//! init, which is also where the student's head starts) with, on every target, a
//! hidden rank-`q` change per skill `ΔW_c = γ σ₁(W0) U_c V_cᵀ` (`U_c [m, q]`,
//! `V_c [n, q]` Gaussian with columns of expected unit norm). `scale` makes the
//! input RMS `residual_ratio` times the RMS of the first frozen MLP block's output,
//! so the blocks (and their adaptation) matter next to the residual stream.
//!
//! Variants, all at the trainable budget of GSE (`Σ_t r(m+n) + E·n` over the
//! targets; the head is the same for all): [`Variant`]. Every random draw comes from
//! [`Rng::for_tensor`] with the run's seed, and every reduction runs in a fixed order,
//! so results depend on the seed only, never on threads.

// Index loops below mirror the formulas (several arrays share one index).
#![allow(clippy::needless_range_loop)]

pub mod optim;
pub mod plot;

use std::collections::BTreeMap;

use faer::MatRef;
use serde::Serialize;
use serde_json::{json, Value};

use crate::error::{Error, Result};
use crate::gse::adapter::Convention;
use crate::gse::factors::{
    no_svd_experts, router, svd_experts, Rounding, Spectrum, STREAM_NO_SVD_B, STREAM_ROUTER,
    STREAM_SVD,
};
use crate::gse::layer::{
    axpy, matmul_acc_dytx, matmul_acc_dyw, matmul_xwt, Expert, GseLayer, LayerGrads, Routing,
};
use crate::gse::layout::ExpertLayout;
use crate::gse::scales::{noise_floor_per_rank, trace_inverse};
use crate::io::checkpoint::Checkpoint;
use crate::lab::optim::{clip_factor, global_norm, AdamW, GroupSettings, Schedule};
use crate::svd::SvdOptions;
use crate::util::rng::Rng;

/// LayerNorm ε of the head (PyTorch's default).
pub const LN_EPS: f64 = 1e-5;
/// Tokens per forward pass when evaluating a split.
const EVAL_BATCH: usize = 256;

// ---------------------------------------------------------------------------
// Variants

/// What is compared. Budgets are matched to GSE's (see [`plan_layers`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    Gse,
    Lora,
    Pissa,
    LoraMoe,
    NoSvd,
    NoGeneralized,
    NoSpecialized,
    ConstantScaling,
    Alpha0,
    HeadOnly,
}

impl Variant {
    /// The variants compared at GSE's budget (what runs by default).
    pub const DEFAULT: [Variant; 9] = [
        Variant::Gse,
        Variant::Lora,
        Variant::Pissa,
        Variant::LoraMoe,
        Variant::NoSvd,
        Variant::NoGeneralized,
        Variant::NoSpecialized,
        Variant::ConstantScaling,
        Variant::Alpha0,
    ];

    /// Every variant: the compared ones and the `head-only` control.
    pub const ALL: [Variant; 10] = [
        Variant::Gse,
        Variant::Lora,
        Variant::Pissa,
        Variant::LoraMoe,
        Variant::NoSvd,
        Variant::NoGeneralized,
        Variant::NoSpecialized,
        Variant::ConstantScaling,
        Variant::Alpha0,
        Variant::HeadOnly,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Variant::Gse => "gse",
            Variant::Lora => "lora",
            Variant::Pissa => "pissa",
            Variant::LoraMoe => "lora-moe",
            Variant::NoSvd => "no-svd",
            Variant::NoGeneralized => "no-generalized",
            Variant::NoSpecialized => "no-specialized",
            Variant::ConstantScaling => "constant-scaling",
            Variant::Alpha0 => "alpha-0",
            Variant::HeadOnly => "head-only",
        }
    }

    pub fn parse(s: &str) -> Option<Variant> {
        Variant::ALL.iter().copied().find(|v| v.name() == s)
    }

    pub fn description(self) -> &'static str {
        match self {
            Variant::Gse => "GSE as the paper: SVD init, G generalized + E routed experts, trace-inverse scales, W̃0 = W0 − W_res",
            Variant::Lora => "LoRA: one always-on expert, A ~ U(±1/√n), B = 0, scale = lora_scale, W0 untouched",
            Variant::Pissa => "PiSSA-style: one always-on expert from the top-r SVD (scale 1), residual base W0 − U_rΣ_rV_rᵀ",
            Variant::LoraMoe => "routed LoRA-MoE: E routed experts, zero-init (A ~ U(±1/√n), B = 0), top-k, W0 untouched",
            Variant::NoSvd => "ablation w/o SVD init: B ~ N(0, router_std²), A = 0, W0 untouched, constant scales",
            Variant::NoGeneralized => "ablation w/o generalized experts: all G+E experts routed (SVD init)",
            Variant::NoSpecialized => "ablation w/o specialized experts: all G+E experts always on, no router (SVD init)",
            Variant::ConstantScaling => "ablation w/o gradient scaling: constant specialized scales s_base",
            Variant::Alpha0 => "ablation α = 0: GSE without the load-balancing loss",
            Variant::HeadOnly => "control, not budget-matched: no adapters, only the action head trains",
        }
    }

    /// Whether the trained layers fit the gse adapter format (uniform ranks), so the
    /// run saves them as an adapter directory.
    pub fn gse_format(self) -> bool {
        matches!(
            self,
            Variant::Gse | Variant::NoSvd | Variant::ConstantScaling | Variant::Alpha0
        )
    }
}

// ---------------------------------------------------------------------------
// Settings

/// The expert layout of GSE that every budget is matched to.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct GseShape {
    pub rank: usize,
    pub experts: usize,
    pub generalized: usize,
    pub top_k: usize,
    pub s_g: f64,
    pub s_base: f64,
    pub router_std: f64,
    /// Scale of the zero-init LoRA experts (`lora_alpha / r`).
    pub lora_scale: f64,
}

impl GseShape {
    /// The expert layout of `gse init` this shape describes (checked by the verb with
    /// [`ExpertLayout::new`]).
    pub fn layout(&self) -> ExpertLayout {
        ExpertLayout {
            rank: self.rank,
            num_experts: self.experts,
            num_generalized: self.generalized,
            num_specialized: self.experts - self.generalized,
            generalized_rank: self.rank / self.experts,
            specialized_rank: self.rank / self.experts,
            top_k: self.top_k,
        }
    }
    pub fn specialized(&self) -> usize {
        self.layout().num_specialized
    }
    pub fn expert_rank(&self) -> usize {
        self.layout().specialized_rank
    }
}

/// The synthetic task's definition (everything else is derived from the seed).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DataSpec {
    pub seed: u64,
    pub skills: usize,
    pub train: usize,
    pub heldout: usize,
    pub noise: f64,
    pub residual_ratio: f64,
    pub teacher_rank: usize,
    pub teacher_strength: f64,
    pub chunk: usize,
    pub action_dim: usize,
}

impl DataSpec {
    pub fn outputs(&self) -> usize {
        self.chunk * self.action_dim
    }
}

/// Settings of a training run.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrainConfig {
    pub seed: u64,
    pub steps: usize,
    pub batch_size: usize,
    pub warmup_steps: usize,
    pub adapter: GroupSettings,
    pub head: GroupSettings,
    pub clip_norm: f64,
    pub alpha: f64,
    pub eval_every: usize,
    pub shape: GseShape,
    pub data: DataSpec,
}

// ---------------------------------------------------------------------------
// The frozen backbone taken from a checkpoint

/// One target weight `W0` `[m, n]`, as read (f32).
#[derive(Clone, Debug)]
pub struct TargetWeight {
    pub module: String,
    pub m: usize,
    pub n: usize,
    pub w0: Vec<f32>,
}

/// One MLP block of the checkpoint: norm weight, ε, gate/up/down.
#[derive(Clone, Debug)]
pub struct FrozenBlock {
    pub prefix: String,
    pub norm: Vec<f64>,
    pub eps: f64,
    pub proj: [TargetWeight; 3],
}

#[derive(Clone, Debug)]
pub struct Backbone {
    pub hidden: usize,
    pub intermediate: usize,
    pub blocks: Vec<FrozenBlock>,
}

impl Backbone {
    /// The first `k` text MLP blocks of `ck` (`model.language_model.layers.{i}` or
    /// `model.layers.{i}`: `post_attention_layernorm`, `mlp.{gate,up,down}_proj`).
    pub fn from_checkpoint(ck: &Checkpoint, k: usize) -> Result<Backbone> {
        if k == 0 {
            return Err(Error::Usage("`--blocks` must be at least 1".into()));
        }
        let root = ["model.language_model.layers", "model.layers"]
            .into_iter()
            .find(|r| ck.get(&format!("{r}.0.mlp.gate_proj.weight")).is_some())
            .ok_or_else(|| Error::TensorNotFound {
                tensor: "model.language_model.layers.0.mlp.gate_proj.weight".into(),
                path: ck.display_path(),
            })?;
        let cfg = ck.config()?;
        let eps = cfg
            .as_ref()
            .and_then(|c| {
                c.get("text_config")
                    .and_then(|t| t.get("rms_norm_eps"))
                    .or_else(|| c.get("rms_norm_eps"))
                    .and_then(Value::as_f64)
            })
            .unwrap_or(1e-6);
        let mut blocks = Vec::with_capacity(k);
        let (mut hidden, mut inter) = (0, 0);
        for l in 0..k {
            let prefix = format!("{root}.{l}");
            let read = |name: &str, want: &[usize]| -> Result<Vec<f32>> {
                let t = ck.require(name)?;
                if !want.is_empty() && t.shape != want {
                    return Err(Error::Shape {
                        tensor: name.to_string(),
                        path: ck.shard_path(t).to_path_buf(),
                        expected: want.to_vec(),
                        got: t.shape.clone(),
                    });
                }
                ck.read_f32_finite(t)
            };
            let gname = format!("{prefix}.mlp.gate_proj.weight");
            let gt = ck.require(&gname)?;
            if gt.shape.len() != 2 {
                return Err(Error::Shape {
                    tensor: gname,
                    path: ck.shard_path(gt).to_path_buf(),
                    expected: vec![inter.max(1), hidden.max(1)],
                    got: gt.shape.clone(),
                });
            }
            let (i_, h_) = (gt.shape[0], gt.shape[1]);
            if l == 0 {
                hidden = h_;
                inter = i_;
            }
            let (hh, ii) = (hidden, inter);
            let weight = |leaf: &str, m: usize, n: usize| -> Result<TargetWeight> {
                let module = format!("{prefix}.mlp.{leaf}");
                let w0 = read(&format!("{module}.weight"), &[m, n])?;
                Ok(TargetWeight { module, m, n, w0 })
            };
            let proj = [
                weight("gate_proj", ii, hh)?,
                weight("up_proj", ii, hh)?,
                weight("down_proj", hh, ii)?,
            ];
            let norm = read(&format!("{prefix}.post_attention_layernorm.weight"), &[hh])?;
            blocks.push(FrozenBlock {
                prefix,
                norm: norm.iter().map(|&x| x as f64).collect(),
                eps,
                proj,
            });
        }
        Ok(Backbone {
            hidden,
            intermediate: inter,
            blocks,
        })
    }

    pub fn targets(&self) -> impl Iterator<Item = &TargetWeight> {
        self.blocks.iter().flat_map(|b| b.proj.iter())
    }
}

// ---------------------------------------------------------------------------
// Per-target layouts and budgets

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

// ---------------------------------------------------------------------------
// Initialization of one layer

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

// ---------------------------------------------------------------------------
// The action head

#[derive(Clone, Debug, PartialEq)]
pub struct LayerNorm {
    pub gamma: Vec<f64>,
    pub beta: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Linear {
    pub inp: usize,
    pub out: usize,
    /// `[out, inp]`.
    pub w: Vec<f64>,
    pub b: Vec<f64>,
}

/// OpenVLA-OFT's MLP action head (also used, zeroed, as its own gradient).
#[derive(Clone, Debug, PartialEq)]
pub struct Head {
    pub ln_in: LayerNorm,
    pub fc_in: Linear,
    pub blocks: Vec<(LayerNorm, Linear)>,
    pub ln_out: LayerNorm,
    pub fc_out: Linear,
}

impl LayerNorm {
    fn new(d: usize) -> Self {
        LayerNorm {
            gamma: vec![1.0; d],
            beta: vec![0.0; d],
        }
    }
}

impl Linear {
    /// PyTorch's default init: weight and bias `U(±1/√inp)`.
    fn init(inp: usize, out: usize, seed: u64, name: &str) -> Self {
        let bound = 1.0 / (inp as f64).sqrt();
        let mut rw = Rng::for_tensor(seed, &format!("{name}.weight"), "head");
        let mut rb = Rng::for_tensor(seed, &format!("{name}.bias"), "head");
        Linear {
            inp,
            out,
            w: (0..inp * out)
                .map(|_| rw.uniform_in(-bound, bound))
                .collect(),
            b: (0..out).map(|_| rb.uniform_in(-bound, bound)).collect(),
        }
    }
}

/// Row-wise LayerNorm forward: returns `(y, x̂, 1/σ)`.
fn ln_forward(ln: &LayerNorm, x: &[f64], t: usize) -> LnCache {
    let d = ln.gamma.len();
    let mut y = vec![0.0; t * d];
    let mut xhat = vec![0.0; t * d];
    let mut inv = vec![0.0; t];
    for r in 0..t {
        let row = &x[r * d..(r + 1) * d];
        let mean = row.iter().sum::<f64>() / d as f64;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / d as f64;
        let iv = 1.0 / (var + LN_EPS).sqrt();
        inv[r] = iv;
        for j in 0..d {
            let xh = (row[j] - mean) * iv;
            xhat[r * d + j] = xh;
            y[r * d + j] = ln.gamma[j] * xh + ln.beta[j];
        }
    }
    (y, xhat, inv)
}

/// LayerNorm backward: accumulates `∂γ`, `∂β` into `g`, returns `∂x`.
fn ln_backward(
    ln: &LayerNorm,
    g: &mut LayerNorm,
    xhat: &[f64],
    inv: &[f64],
    dy: &[f64],
    t: usize,
) -> Vec<f64> {
    let d = ln.gamma.len();
    let mut dx = vec![0.0; t * d];
    let mut dxh = vec![0.0; d];
    for r in 0..t {
        let (xh, dyr) = (&xhat[r * d..(r + 1) * d], &dy[r * d..(r + 1) * d]);
        for j in 0..d {
            g.gamma[j] += dyr[j] * xh[j];
            g.beta[j] += dyr[j];
            dxh[j] = dyr[j] * ln.gamma[j];
        }
        let m1 = dxh.iter().sum::<f64>() / d as f64;
        let m2 = dxh.iter().zip(xh).map(|(a, b)| a * b).sum::<f64>() / d as f64;
        for j in 0..d {
            dx[r * d + j] = inv[r] * (dxh[j] - m1 - xh[j] * m2);
        }
    }
    dx
}

fn linear_forward(l: &Linear, x: &[f64], t: usize) -> Vec<f64> {
    let mut y = vec![0.0; t * l.out];
    matmul_xwt(x, &l.w, t, l.inp, l.out, &mut y);
    for row in y.chunks_exact_mut(l.out) {
        row.iter_mut().zip(&l.b).for_each(|(o, b)| *o += b);
    }
    y
}

fn linear_backward(l: &Linear, g: &mut Linear, x: &[f64], dy: &[f64], t: usize) -> Vec<f64> {
    matmul_acc_dytx(dy, x, t, l.out, l.inp, &mut g.w);
    for row in dy.chunks_exact(l.out) {
        g.b.iter_mut().zip(row).for_each(|(gb, d)| *gb += d);
    }
    let mut dx = vec![0.0; t * l.inp];
    matmul_acc_dyw(dy, &l.w, t, l.out, l.inp, &mut dx);
    dx
}

/// A LayerNorm's forward: `(y, x̂, 1/σ)`.
type LnCache = (Vec<f64>, Vec<f64>, Vec<f64>);

struct HeadCache {
    ln_in: LnCache,
    z1: Vec<f64>,
    /// Per residual block: its LayerNorm and the pre-ReLU output of its Linear.
    blocks: Vec<(LnCache, Vec<f64>)>,
    ln_out: LnCache,
}

/// What [`Model::backward_observed`] hands over per layer: index, layer, cache, `∂L/∂y`.
pub type LayerObserver<'a> = dyn FnMut(usize, &GseLayer, &crate::gse::layer::Cache, &[f64]) + 'a;

impl Head {
    /// The head on hidden size `hidden` (`h = 2·hidden`), `outputs` actions, seeded.
    pub fn init(hidden: usize, outputs: usize, seed: u64) -> Head {
        let h = 2 * hidden;
        Head {
            ln_in: LayerNorm::new(hidden),
            fc_in: Linear::init(hidden, h, seed, "head.fc_in"),
            blocks: (0..2)
                .map(|i| {
                    (
                        LayerNorm::new(h),
                        Linear::init(h, h, seed, &format!("head.blocks.{i}.fc")),
                    )
                })
                .collect(),
            ln_out: LayerNorm::new(h),
            fc_out: Linear::init(h, outputs, seed, "head.fc_out"),
        }
    }

    pub fn zeros_like(&self) -> Head {
        let mut z = self.clone();
        for t in z.tensors_mut() {
            t.iter_mut().for_each(|x| *x = 0.0);
        }
        z
    }

    pub fn tensors(&self) -> Vec<&[f64]> {
        let mut v: Vec<&[f64]> = vec![
            &self.ln_in.gamma,
            &self.ln_in.beta,
            &self.fc_in.w,
            &self.fc_in.b,
        ];
        for (ln, fc) in &self.blocks {
            v.extend([&ln.gamma[..], &ln.beta, &fc.w, &fc.b]);
        }
        v.extend([
            &self.ln_out.gamma[..],
            &self.ln_out.beta,
            &self.fc_out.w,
            &self.fc_out.b,
        ]);
        v
    }

    pub fn tensors_mut(&mut self) -> Vec<&mut [f64]> {
        let mut v: Vec<&mut [f64]> = vec![
            &mut self.ln_in.gamma,
            &mut self.ln_in.beta,
            &mut self.fc_in.w,
            &mut self.fc_in.b,
        ];
        for (ln, fc) in &mut self.blocks {
            v.push(&mut ln.gamma);
            v.push(&mut ln.beta);
            v.push(&mut fc.w);
            v.push(&mut fc.b);
        }
        v.push(&mut self.ln_out.gamma);
        v.push(&mut self.ln_out.beta);
        v.push(&mut self.fc_out.w);
        v.push(&mut self.fc_out.b);
        v
    }

    pub fn params(&self) -> u64 {
        self.tensors().iter().map(|t| t.len() as u64).sum()
    }

    fn forward(&self, x: &[f64], t: usize) -> (Vec<f64>, HeadCache) {
        let ln_in = ln_forward(&self.ln_in, x, t);
        let z1 = linear_forward(&self.fc_in, &ln_in.0, t);
        let mut r = z1.iter().map(|v| v.max(0.0)).collect::<Vec<_>>();
        let mut blocks = Vec::with_capacity(self.blocks.len());
        for (ln, fc) in &self.blocks {
            let lc = ln_forward(ln, &r, t);
            let z = linear_forward(fc, &lc.0, t);
            let next: Vec<f64> = r.iter().zip(&z).map(|(a, b)| a + b.max(0.0)).collect();
            r = next;
            blocks.push((lc, z));
        }
        let ln_out = ln_forward(&self.ln_out, &r, t);
        let out = linear_forward(&self.fc_out, &ln_out.0, t);
        (
            out,
            HeadCache {
                ln_in,
                z1,
                blocks,
                ln_out,
            },
        )
    }

    fn backward(&self, c: &HeadCache, dout: &[f64], t: usize, g: &mut Head) -> Vec<f64> {
        let dno = linear_backward(&self.fc_out, &mut g.fc_out, &c.ln_out.0, dout, t);
        let mut dr = ln_backward(
            &self.ln_out,
            &mut g.ln_out,
            &c.ln_out.1,
            &c.ln_out.2,
            &dno,
            t,
        );
        for (bi, (ln, fc)) in self.blocks.iter().enumerate().rev() {
            let ((ly, lxh, linv), z) = &c.blocks[bi];
            let dz: Vec<f64> = dr
                .iter()
                .zip(z)
                .map(|(d, z)| if *z > 0.0 { *d } else { 0.0 })
                .collect();
            let (gln, gfc) = &mut g.blocks[bi];
            let dly = linear_backward(fc, gfc, ly, &dz, t);
            let dx = ln_backward(ln, gln, lxh, linv, &dly, t);
            dr.iter_mut().zip(&dx).for_each(|(a, b)| *a += b);
        }
        let dz1: Vec<f64> = dr
            .iter()
            .zip(&c.z1)
            .map(|(d, z)| if *z > 0.0 { *d } else { 0.0 })
            .collect();
        let da0 = linear_backward(&self.fc_in, &mut g.fc_in, &c.ln_in.0, &dz1, t);
        ln_backward(&self.ln_in, &mut g.ln_in, &c.ln_in.1, &c.ln_in.2, &da0, t)
    }
}

// ---------------------------------------------------------------------------
// The model

#[derive(Clone, Debug)]
pub struct Block {
    pub norm: Vec<f64>,
    pub eps: f64,
    /// gate, up, down.
    pub proj: [GseLayer; 3],
}

#[derive(Clone, Debug)]
pub struct Model {
    pub blocks: Vec<Block>,
    pub head: Head,
}

/// Gradients of a model: one [`LayerGrads`] per projection (block order, gate/up/down), the head's.
#[derive(Clone, Debug)]
pub struct ModelGrads {
    pub layers: Vec<LayerGrads>,
    pub head: Head,
}

impl ModelGrads {
    pub fn tensors(&self) -> Vec<&[f64]> {
        let mut v: Vec<&[f64]> = self.layers.iter().flat_map(|l| l.tensors()).collect();
        v.extend(self.head.tensors());
        v
    }
    pub fn zero(&mut self) {
        self.layers.iter_mut().for_each(LayerGrads::zero);
        for t in self.head.tensors_mut() {
            t.iter_mut().for_each(|x| *x = 0.0);
        }
    }
}

struct BlockCache {
    h: Vec<f64>,
    inv_rms: Vec<f64>,
    gate: Vec<f64>,
    up: Vec<f64>,
    caches: [crate::gse::layer::Cache; 3],
}

/// A forward pass: predictions and what the backward pass needs.
pub struct Forward {
    pub out: Vec<f64>,
    blocks: Vec<BlockCache>,
    head: HeadCache,
    tokens: usize,
}

impl Forward {
    /// The routing of every layer (block order, gate/up/down).
    pub fn routings(&self) -> impl Iterator<Item = &Routing> {
        self.blocks
            .iter()
            .flat_map(|b| b.caches.iter().map(|c| &c.routing))
    }
    /// `Σ_layers L_bal`.
    pub fn aux(&self) -> f64 {
        self.routings().fold(0.0, |a, r| a + r.l_bal)
    }
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

impl Model {
    pub fn frozen(backbone: &Backbone, head: Head) -> Model {
        Model {
            blocks: backbone
                .blocks
                .iter()
                .map(|b| Block {
                    norm: b.norm.clone(),
                    eps: b.eps,
                    proj: [
                        frozen_layer(&b.proj[0]),
                        frozen_layer(&b.proj[1]),
                        frozen_layer(&b.proj[2]),
                    ],
                })
                .collect(),
            head,
        }
    }

    pub fn layers(&self) -> impl Iterator<Item = &GseLayer> {
        self.blocks.iter().flat_map(|b| b.proj.iter())
    }

    pub fn layers_mut(&mut self) -> impl Iterator<Item = &mut GseLayer> {
        self.blocks.iter_mut().flat_map(|b| b.proj.iter_mut())
    }

    pub fn zero_grads(&self) -> ModelGrads {
        ModelGrads {
            layers: self.layers().map(GseLayer::zero_grads).collect(),
            head: self.head.zeros_like(),
        }
    }

    /// Every trainable tensor and its group (0: adapters and routers, 1: head), in
    /// the order of [`ModelGrads::tensors`].
    pub fn params_mut(&mut self) -> (Vec<&mut [f64]>, Vec<usize>) {
        let mut p: Vec<&mut [f64]> = Vec::new();
        let mut g = Vec::new();
        for b in &mut self.blocks {
            for l in b.proj.iter_mut() {
                for t in l.params_mut() {
                    p.push(t);
                    g.push(0);
                }
            }
        }
        for t in self.head.tensors_mut() {
            p.push(t);
            g.push(1);
        }
        (p, g)
    }

    /// Adapter and router parameters (the budgeted ones).
    pub fn adapter_params(&self) -> (u64, u64) {
        let mut a = 0;
        let mut r = 0;
        for l in self.layers() {
            r += l.router.len() as u64;
            a += l.trainable_params() - l.router.len() as u64;
        }
        (a, r)
    }

    /// The final hidden state `h_K` and the block caches.
    fn backbone_forward(&self, x: &[f64], t: usize) -> (Vec<f64>, Vec<BlockCache>) {
        let mut h = x.to_vec();
        let mut caches = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            let d = b.norm.len();
            let mut nrm = vec![0.0; t * d];
            let mut inv_rms = vec![0.0; t];
            for r in 0..t {
                let row = &h[r * d..(r + 1) * d];
                let ms = row.iter().map(|v| v * v).sum::<f64>() / d as f64;
                let iv = 1.0 / (ms + b.eps).sqrt();
                inv_rms[r] = iv;
                for j in 0..d {
                    nrm[r * d + j] = row[j] * iv * b.norm[j];
                }
            }
            let (gate, cg) = b.proj[0].forward(&nrm, t);
            let (up, cu) = b.proj[1].forward(&nrm, t);
            let act: Vec<f64> = gate
                .iter()
                .zip(&up)
                .map(|(g, u)| g * sigmoid(*g) * u)
                .collect();
            let (o, cd) = b.proj[2].forward(&act, t);
            let next: Vec<f64> = h.iter().zip(&o).map(|(a, b)| a + b).collect();
            caches.push(BlockCache {
                h: std::mem::replace(&mut h, next),
                inv_rms,
                gate,
                up,
                caches: [cg, cu, cd],
            });
        }
        (h, caches)
    }

    pub fn forward(&self, x: &[f64], t: usize) -> Forward {
        let (h, blocks) = self.backbone_forward(x, t);
        let (out, head) = self.head.forward(&h, t);
        Forward {
            out,
            blocks,
            head,
            tokens: t,
        }
    }

    /// Backward pass for `∂L/∂out = dout` and `∂L/∂L_bal = alpha` on every layer;
    /// accumulates into `g`.
    pub fn backward(&self, fw: &Forward, dout: &[f64], alpha: f64, g: &mut ModelGrads) {
        self.backward_observed(fw, dout, alpha, g, &mut |_, _, _, _| {});
    }

    /// [`backward`](Self::backward), handing `observe(layer index, layer, cache, ∂L/∂y)`
    /// every layer's output gradient on the way.
    pub fn backward_observed(
        &self,
        fw: &Forward,
        dout: &[f64],
        alpha: f64,
        g: &mut ModelGrads,
        observe: &mut LayerObserver<'_>,
    ) {
        let t = fw.tokens;
        let mut dh = self.head.backward(&fw.head, dout, t, &mut g.head);
        for (bi, b) in self.blocks.iter().enumerate().rev() {
            let c = &fw.blocks[bi];
            let d = b.norm.len();
            let (lg, rest) = g.layers[3 * bi..3 * bi + 3].split_at_mut(1);
            let (lu, ld) = rest.split_at_mut(1);
            observe(3 * bi + 2, &b.proj[2], &c.caches[2], &dh);
            let da = b.proj[2].backward(&c.caches[2], &dh, alpha, &mut ld[0]);
            let mut dgate = vec![0.0; da.len()];
            let mut dup = vec![0.0; da.len()];
            for i in 0..da.len() {
                let (gv, uv) = (c.gate[i], c.up[i]);
                let s = sigmoid(gv);
                dup[i] = da[i] * gv * s;
                dgate[i] = da[i] * uv * s * (1.0 + gv * (1.0 - s));
            }
            observe(3 * bi, &b.proj[0], &c.caches[0], &dgate);
            observe(3 * bi + 1, &b.proj[1], &c.caches[1], &dup);
            let mut dn = b.proj[0].backward(&c.caches[0], &dgate, alpha, &mut lg[0]);
            let dn2 = b.proj[1].backward(&c.caches[1], &dup, alpha, &mut lu[0]);
            dn.iter_mut().zip(&dn2).for_each(|(a, b)| *a += b);
            // RMSNorm: ∂h_k = w_k ∂n_k / r − h_k / (H r³) Σ_j w_j ∂n_j h_j.
            for r in 0..t {
                let h = &c.h[r * d..(r + 1) * d];
                let iv = c.inv_rms[r];
                let dnr = &dn[r * d..(r + 1) * d];
                let s: f64 = (0..d).map(|j| b.norm[j] * dnr[j] * h[j]).sum();
                let k = s * iv * iv * iv / d as f64;
                for j in 0..d {
                    dh[r * d + j] += b.norm[j] * dnr[j] * iv - h[j] * k;
                }
            }
        }
    }
}

/// `mean |p − a|` and its gradient `sign(p − a) / len`.
pub fn l1_loss(pred: &[f64], target: &[f64]) -> (f64, Vec<f64>) {
    let len = pred.len().max(1) as f64;
    let mut loss = 0.0;
    let grad = pred
        .iter()
        .zip(target)
        .map(|(p, a)| {
            let d = p - a;
            loss += d.abs();
            if d > 0.0 {
                1.0 / len
            } else if d < 0.0 {
                -1.0 / len
            } else {
                0.0
            }
        })
        .collect();
    (loss / len, grad)
}

// ---------------------------------------------------------------------------
// Variant models

/// A variant's model at init, its layer plans, budget and the kept singular values.
pub struct VariantModel {
    pub model: Model,
    pub plans: Vec<LayerPlan>,
    pub budget: ParamBudget,
    pub sigma: Vec<Vec<f64>>,
}

pub fn build_variant(
    backbone: &Backbone,
    variant: Variant,
    shape: &GseShape,
    head: &Head,
    seed: u64,
) -> Result<VariantModel> {
    let dims: Vec<(usize, usize)> = backbone.targets().map(|t| (t.m, t.n)).collect();
    let (plans, matched_by) = plan_layers(variant, shape, &dims)?;
    let mut sigma = Vec::new();
    let mut layers = Vec::new();
    for (t, plan) in backbone.targets().zip(&plans) {
        let il = init_layer(t, plan, shape.router_std, seed)?;
        sigma.push(il.sigma);
        layers.push(il.layer);
    }
    let mut it = layers.into_iter();
    let blocks = backbone
        .blocks
        .iter()
        .map(|b| {
            let mut next = || it.next().expect("three layers per block");
            Block {
                norm: b.norm.clone(),
                eps: b.eps,
                proj: [next(), next(), next()],
            }
        })
        .collect();
    let model = Model {
        blocks,
        head: head.clone(),
    };
    let (adapter, router) = model.adapter_params();
    let gse: u64 = dims
        .iter()
        .map(|&(m, n)| (shape.rank * (m + n) + shape.specialized() * n) as u64)
        .sum();
    let budget = ParamBudget {
        adapter,
        router,
        head: head.params(),
        trainable: adapter + router + head.params(),
        vs_gse_percent: 100.0 * ((adapter + router) as f64 / gse as f64 - 1.0),
        matched_by,
        ranks: plans.iter().map(LayerPlan::total_rank).collect(),
    };
    Ok(VariantModel {
        model,
        plans,
        budget,
        sigma,
    })
}

// ---------------------------------------------------------------------------
// The data set

/// One split: inputs `[N, H]`, actions `[N, A]`, skill ids.
#[derive(Clone, Debug, PartialEq)]
pub struct Split {
    pub x: Vec<f64>,
    pub actions: Vec<f64>,
    pub skill: Vec<usize>,
    pub len: usize,
}

/// The hidden per-skill change of one target: `ΔW_c = delta_scale · U_c V_cᵀ`.
#[derive(Clone, Debug, PartialEq)]
pub struct TeacherDelta {
    pub module: String,
    pub sigma1: f64,
    pub delta_scale: f64,
    /// Per skill `U_c` `[m, q]`.
    pub u: Vec<Vec<f64>>,
    /// Per skill `V_c` `[n, q]`.
    pub v: Vec<Vec<f64>>,
}

#[derive(Clone, Debug)]
pub struct Dataset {
    pub spec: DataSpec,
    pub hidden: usize,
    pub input_scale: f64,
    /// `RMS(x) / RMS(o(x))` on the training inputs at `input_scale` (RMSNorm's ε makes
    /// it differ from `residual_ratio` when `mean(x²)` is not ≫ ε).
    pub actual_ratio: f64,
    /// `μ_c` `[C, H]` (before `scale`).
    pub means: Vec<f64>,
    pub deltas: Vec<TeacherDelta>,
    pub train: Split,
    pub heldout: Split,
    /// L1 of the frozen model (no adaptation) on each split.
    pub frozen_l1: (f64, f64),
    /// Held-out L1 of predicting the training mean action.
    pub mean_action_l1: f64,
}

/// Predictions of `model` on a split, in batches.
fn predict(model: &Model, x: &[f64], len: usize, hidden: usize) -> Vec<f64> {
    let mut out = Vec::new();
    let mut s = 0;
    while s < len {
        let e = (s + EVAL_BATCH).min(len);
        out.extend(model.forward(&x[s * hidden..e * hidden], e - s).out);
        s = e;
    }
    out
}

impl Dataset {
    pub fn generate(backbone: &Backbone, head: &Head, spec: DataSpec) -> Result<Dataset> {
        let hd = backbone.hidden;
        if spec.skills == 0 || spec.train == 0 || spec.heldout == 0 {
            return Err(Error::Usage(
                "the data set needs at least one skill, one training and one held-out sample"
                    .into(),
            ));
        }
        let mut mr = Rng::for_tensor(spec.seed, "skill_means", "data");
        let means: Vec<f64> = (0..spec.skills * hd).map(|_| mr.normal()).collect();
        let draw = |name: &str, len: usize| -> (Vec<f64>, Vec<usize>) {
            let mut r = Rng::for_tensor(spec.seed, name, "data");
            let mut z = Vec::with_capacity(len * hd);
            let mut skill = Vec::with_capacity(len);
            for _ in 0..len {
                let c = ((r.uniform() * spec.skills as f64) as usize).min(spec.skills - 1);
                skill.push(c);
                for j in 0..hd {
                    z.push(means[c * hd + j] + spec.noise * r.normal());
                }
            }
            (z, skill)
        };
        let (mut ztr, str_) = draw("train", spec.train);
        let (mut zho, sho) = draw("heldout", spec.heldout);

        let mut model = Model::frozen(backbone, head.clone());
        // scale = residual_ratio · RMS(o(z)) / RMS(z), o the first frozen block's MLP
        // output, evaluated on the unscaled z (mean z² ≈ 1 + noise² ≫ ε, where RMSNorm
        // makes o independent of the input's scale). At the resulting scale ε may not be
        // negligible, so the actual ratio RMS(x) / RMS(o(x)) is measured and reported.
        let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
        let first = Model {
            blocks: vec![model.blocks[0].clone()],
            head: head.clone(),
        };
        let block_out = |x: &[f64]| -> Vec<f64> {
            let (h1, _) = first.backbone_forward(x, x.len() / hd);
            h1.iter().zip(x).map(|(a, b)| a - b).collect()
        };
        let input_scale = spec.residual_ratio * rms(&block_out(&ztr)) / rms(&ztr);
        if !(input_scale.is_finite() && input_scale > 0.0) {
            return Err(Error::Numeric {
                tensor: backbone.blocks[0].proj[2].module.clone(),
                reason: "the first MLP block's output is zero, so the input scale is undefined"
                    .into(),
            });
        }
        ztr.iter_mut().for_each(|v| *v *= input_scale);
        zho.iter_mut().for_each(|v| *v *= input_scale);
        let actual_ratio = rms(&ztr) / rms(&block_out(&ztr));

        // Teacher changes.
        let q = spec.teacher_rank;
        let mut deltas = Vec::new();
        for t in backbone.targets() {
            let name = format!("{}.weight", t.module);
            let opts = SvdOptions {
                rank: 1,
                seed: Rng::for_tensor(spec.seed, &name, "teacher-svd").next_u64(),
                ..SvdOptions::default()
            };
            let s1 = crate::svd::svd(MatRef::from_row_major_slice(&t.w0, t.m, t.n), &opts)
                .map_err(|e| Error::Svd {
                    tensor: name.clone(),
                    reason: e.to_string(),
                })?
                .s[0];
            let mut r = Rng::for_tensor(spec.seed, &name, "teacher");
            let (mut us, mut vs) = (Vec::new(), Vec::new());
            for _ in 0..spec.skills {
                let (um, vn) = (1.0 / (t.m as f64).sqrt(), 1.0 / (t.n as f64).sqrt());
                us.push((0..t.m * q).map(|_| um * r.normal()).collect::<Vec<_>>());
                vs.push((0..t.n * q).map(|_| vn * r.normal()).collect::<Vec<_>>());
            }
            deltas.push(TeacherDelta {
                module: t.module.clone(),
                sigma1: s1,
                delta_scale: spec.teacher_strength * s1,
                u: us,
                v: vs,
            });
        }
        let outputs = spec.outputs();
        let teach = |z: &[f64], skill: &[usize], len: usize, model: &mut Model| -> Vec<f64> {
            let mut actions = vec![0.0; len * outputs];
            for c in 0..spec.skills {
                for (layer, d) in model.layers_mut().zip(&deltas) {
                    let (m, n) = (layer.m, layer.n);
                    let mut a = vec![0.0; q * n];
                    for j in 0..n {
                        for k in 0..q {
                            a[k * n + j] = d.v[c][j * q + k];
                        }
                    }
                    layer.generalized = vec![Expert {
                        rank: q,
                        a,
                        b: d.u[c].iter().map(|v| v * d.delta_scale).collect(),
                        scale: 1.0,
                    }];
                    debug_assert_eq!(d.u[c].len(), m * q);
                }
                let idx: Vec<usize> = (0..len).filter(|&i| skill[i] == c).collect();
                let xs: Vec<f64> = idx
                    .iter()
                    .flat_map(|&i| z[i * hd..(i + 1) * hd].iter().copied())
                    .collect();
                let pred = predict(model, &xs, idx.len(), hd);
                for (k, &i) in idx.iter().enumerate() {
                    actions[i * outputs..(i + 1) * outputs]
                        .copy_from_slice(&pred[k * outputs..(k + 1) * outputs]);
                }
            }
            for layer in model.layers_mut() {
                layer.generalized.clear();
            }
            actions
        };
        let atr = teach(&ztr, &str_, spec.train, &mut model);
        let aho = teach(&zho, &sho, spec.heldout, &mut model);
        let frozen_tr = l1_loss(&predict(&model, &ztr, spec.train, hd), &atr).0;
        let frozen_ho = l1_loss(&predict(&model, &zho, spec.heldout, hd), &aho).0;
        let mut mean = vec![0.0; outputs];
        for row in atr.chunks_exact(outputs) {
            axpy(1.0 / spec.train as f64, row, &mut mean);
        }
        let mean_pred: Vec<f64> = (0..spec.heldout)
            .flat_map(|_| mean.iter().copied())
            .collect();
        let mean_action_l1 = l1_loss(&mean_pred, &aho).0;
        Ok(Dataset {
            spec,
            hidden: hd,
            input_scale,
            actual_ratio,
            means,
            deltas,
            train: Split {
                x: ztr,
                actions: atr,
                skill: str_,
                len: spec.train,
            },
            heldout: Split {
                x: zho,
                actions: aho,
                skill: sho,
                len: spec.heldout,
            },
            frozen_l1: (frozen_tr, frozen_ho),
            mean_action_l1,
        })
    }
}

// ---------------------------------------------------------------------------
// Evaluation and routing statistics

/// Routing over a whole split, per layer.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LayerRouting {
    pub module: String,
    /// `f_i / k`: the share of top-k picks (sums to 1).
    pub utilization: Vec<f64>,
    /// `P_i`: the mean softmax probability (sums to 1).
    pub p_mean: Vec<f64>,
    /// The mean renormalized top-k weight `E_x[w_i(x)]` (sums to 1): what folding needs.
    pub w_mean: Vec<f64>,
    pub l_bal: f64,
    /// Per skill `c`, the share of its top-k picks that go to expert `i` (`[C][E]`).
    pub skill_utilization: Vec<Vec<f64>>,
    /// Mutual information (bits) between a sample's skill and the experts it picks:
    /// `Σ p(c,i) log₂(p(c,i) / (p(c) p(i)))` over top-k picks; 0 when routing ignores
    /// the skill, at most `log₂ C`.
    pub skill_mi_bits: f64,
}

/// Mutual information (bits) of a joint count table `[C][E]`.
fn mutual_information(joint: &[Vec<f64>]) -> f64 {
    let total: f64 = joint.iter().flatten().sum();
    if total <= 0.0 {
        return 0.0;
    }
    let e = joint.first().map_or(0, Vec::len);
    let pc: Vec<f64> = joint
        .iter()
        .map(|r| r.iter().sum::<f64>() / total)
        .collect();
    let pi: Vec<f64> = (0..e)
        .map(|i| joint.iter().map(|r| r[i]).sum::<f64>() / total)
        .collect();
    let mut mi = 0.0;
    for (c, row) in joint.iter().enumerate() {
        for (i, &n) in row.iter().enumerate() {
            if n > 0.0 {
                let p = n / total;
                mi += p * (p / (pc[c] * pi[i])).log2();
            }
        }
    }
    mi.max(0.0)
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Eval {
    pub l1: f64,
    /// `Σ_layers L_bal` over the whole split.
    pub aux: f64,
    pub routing: Vec<LayerRouting>,
}

pub fn evaluate(model: &Model, split: &Split, hidden: usize) -> Eval {
    let layers: Vec<&GseLayer> = model.layers().collect();
    let mut counts: Vec<Vec<f64>> = layers
        .iter()
        .map(|l| vec![0.0; l.specialized.len()])
        .collect();
    let mut psum = counts.clone();
    let mut wsum = counts.clone();
    let skills = split.skill.iter().copied().max().map_or(0, |c| c + 1);
    let mut joint: Vec<Vec<Vec<f64>>> = counts
        .iter()
        .map(|c| vec![vec![0.0; c.len()]; skills])
        .collect();
    let mut l1sum = 0.0;
    let mut s = 0;
    while s < split.len {
        let e = (s + EVAL_BATCH).min(split.len);
        let t = e - s;
        let fw = model.forward(&split.x[s * hidden..e * hidden], t);
        let outs = fw.out.len() / t.max(1);
        let (l1, _) = l1_loss(&fw.out, &split.actions[s * outs..e * outs]);
        l1sum += l1 * t as f64;
        for (li, r) in fw.routings().enumerate() {
            for i in 0..r.experts {
                counts[li][i] += r.f[i] * t as f64;
                psum[li][i] += r.p_mean[i] * t as f64;
            }
            for (q, &i) in r.topk.iter().enumerate() {
                wsum[li][i] += r.weights[q];
                let sample = s + q / r.top_k.max(1);
                joint[li][split.skill[sample]][i] += 1.0;
            }
        }
        s = e;
    }
    let nn = split.len as f64;
    let mut aux = 0.0;
    let routing = layers
        .iter()
        .enumerate()
        .map(|(li, l)| {
            let ne = l.specialized.len();
            let k = l.top_k.max(1) as f64;
            let f: Vec<f64> = counts[li].iter().map(|c| c / nn).collect();
            let p: Vec<f64> = psum[li].iter().map(|c| c / nn).collect();
            let l_bal = if ne == 0 {
                0.0
            } else {
                ne as f64 * f.iter().zip(&p).map(|(a, b)| a * b).sum::<f64>()
            };
            aux += l_bal;
            LayerRouting {
                module: l.module.clone(),
                utilization: f.iter().map(|x| x / k).collect(),
                p_mean: p,
                w_mean: wsum[li].iter().map(|c| c / nn).collect(),
                l_bal,
                skill_mi_bits: mutual_information(&joint[li]),
                skill_utilization: joint[li]
                    .iter()
                    .filter(|_| ne > 0)
                    .map(|row| {
                        let t: f64 = row.iter().sum();
                        row.iter()
                            .map(|x| if t > 0.0 { x / t } else { 0.0 })
                            .collect()
                    })
                    .collect(),
            }
        })
        .collect();
    Eval {
        l1: l1sum / nn,
        aux,
        routing,
    }
}

// ---------------------------------------------------------------------------
// Training

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StepLog {
    pub step: usize,
    pub lr_adapter: f64,
    pub lr_head: f64,
    pub train_l1: f64,
    pub aux_loss: f64,
    pub grad_norm: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalLog {
    pub step: usize,
    pub heldout_l1: f64,
    pub heldout_aux: f64,
    /// Module → `f_i / k` on the held-out split.
    pub utilization: BTreeMap<String, Vec<f64>>,
    /// Module → skill/expert mutual information (bits) on the held-out split.
    pub skill_mi_bits: BTreeMap<String, f64>,
}

pub struct VariantRun {
    pub variant: Variant,
    pub alpha: f64,
    pub budget: ParamBudget,
    pub plans: Vec<LayerPlan>,
    pub sigma: Vec<Vec<f64>>,
    pub steps: Vec<StepLog>,
    pub evals: Vec<EvalLog>,
    /// Routing on the training split after the last step.
    pub final_train: Eval,
    pub model: Model,
    pub seconds: f64,
}

impl VariantRun {
    pub fn final_heldout(&self) -> f64 {
        self.evals.last().map_or(f64::NAN, |e| e.heldout_l1)
    }
    pub fn best_heldout(&self) -> f64 {
        self.evals
            .iter()
            .map(|e| e.heldout_l1)
            .fold(f64::INFINITY, f64::min)
    }
}

/// Shuffled epochs over `len` samples (Fisher–Yates from one stream), `batch` at a
/// time; the same sequence for every variant.
pub struct Batches {
    rng: Rng,
    order: Vec<usize>,
    pos: usize,
    batch: usize,
}

impl Batches {
    pub fn new(seed: u64, len: usize, batch: usize) -> Batches {
        Batches {
            rng: Rng::for_tensor(seed, "train", "batches"),
            order: (0..len).collect(),
            pos: len,
            batch: batch.min(len).max(1),
        }
    }
    pub fn next_batch(&mut self) -> &[usize] {
        if self.pos + self.batch > self.order.len() {
            for i in (1..self.order.len()).rev() {
                let j = (self.rng.uniform() * (i + 1) as f64) as usize;
                self.order.swap(i, j.min(i));
            }
            self.pos = 0;
        }
        let s = self.pos;
        self.pos += self.batch;
        &self.order[s..s + self.batch]
    }
}

fn gather(split: &Split, idx: &[usize], hidden: usize, outputs: usize) -> (Vec<f64>, Vec<f64>) {
    let mut x = Vec::with_capacity(idx.len() * hidden);
    let mut a = Vec::with_capacity(idx.len() * outputs);
    for &i in idx {
        x.extend_from_slice(&split.x[i * hidden..(i + 1) * hidden]);
        a.extend_from_slice(&split.actions[i * outputs..(i + 1) * outputs]);
    }
    (x, a)
}

fn eval_log(step: usize, e: &Eval) -> EvalLog {
    EvalLog {
        step,
        heldout_l1: e.l1,
        heldout_aux: e.aux,
        utilization: e
            .routing
            .iter()
            .filter(|r| !r.utilization.is_empty())
            .map(|r| (r.module.clone(), r.utilization.clone()))
            .collect(),
        skill_mi_bits: e
            .routing
            .iter()
            .filter(|r| !r.utilization.is_empty())
            .map(|r| (r.module.clone(), r.skill_mi_bits))
            .collect(),
    }
}

/// Trains one variant and evaluates it on the held-out split every `eval_every`
/// steps (and at steps 0 and N).
pub fn train_variant(
    backbone: &Backbone,
    data: &Dataset,
    cfg: &TrainConfig,
    variant: Variant,
    head: &Head,
) -> Result<VariantRun> {
    let start = std::time::Instant::now();
    let vm = build_variant(backbone, variant, &cfg.shape, head, cfg.seed)?;
    let mut model = vm.model;
    let alpha = if variant == Variant::Alpha0 {
        0.0
    } else {
        cfg.alpha
    };
    let (hd, outs) = (data.hidden, data.spec.outputs());
    let mut opt = AdamW::new(vec![cfg.adapter, cfg.head]);
    let sched = Schedule {
        warmup: cfg.warmup_steps,
        total: cfg.steps,
    };
    let mut batches = Batches::new(cfg.seed, data.train.len, cfg.batch_size);
    let mut grads = model.zero_grads();
    let mut steps = Vec::with_capacity(cfg.steps);
    let mut evals = vec![eval_log(0, &evaluate(&model, &data.heldout, hd))];
    for step in 1..=cfg.steps {
        let idx = batches.next_batch().to_vec();
        let (x, a) = gather(&data.train, &idx, hd, outs);
        let t = idx.len();
        grads.zero();
        let fw = model.forward(&x, t);
        let (l1, dout) = l1_loss(&fw.out, &a);
        model.backward(&fw, &dout, alpha, &mut grads);
        let aux = fw.aux();
        drop(fw);
        let gt = grads.tensors();
        let norm = global_norm(&gt);
        if !(norm.is_finite() && l1.is_finite()) {
            return Err(Error::Numeric {
                tensor: format!("variant `{}`", variant.name()),
                reason: format!(
                    "training diverged at step {step} (loss {l1}, gradient norm {norm})"
                ),
            });
        }
        let factor = sched.factor(step);
        let (mut params, groups) = model.params_mut();
        opt.step(
            &mut params,
            &groups,
            &gt,
            factor,
            clip_factor(norm, cfg.clip_norm),
        );
        steps.push(StepLog {
            step,
            lr_adapter: cfg.adapter.lr * factor,
            lr_head: cfg.head.lr * factor,
            train_l1: l1,
            aux_loss: aux,
            grad_norm: norm,
        });
        if step % cfg.eval_every.max(1) == 0 || step == cfg.steps {
            evals.push(eval_log(step, &evaluate(&model, &data.heldout, hd)));
        }
    }
    let final_train = evaluate(&model, &data.train, hd);
    Ok(VariantRun {
        variant,
        alpha,
        budget: vm.budget,
        plans: vm.plans,
        sigma: vm.sigma,
        steps,
        evals,
        final_train,
        model,
        seconds: start.elapsed().as_secs_f64(),
    })
}

// ---------------------------------------------------------------------------
// Theorem 1: the gradient probe

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProbeTarget {
    pub module: String,
    pub shape: [usize; 2],
    /// `Tr(Σ_i)` of each specialized expert's slice.
    pub traces: Vec<f64>,
    pub scales: Vec<f64>,
    /// `s_i Tr(Σ_i)`: proportional to `E‖g_Aⁱ‖²` (and `E‖g_Bⁱ‖²`) under Theorem 1's
    /// assumptions (balanced routing, isotropic `G_L`, `G_R`).
    pub predicted: Vec<f64>,
    pub predicted_spread: f64,
    /// Per sample (Theorem 1's setting): the mean over tokens of `‖g_Aⁱ‖²` and
    /// `‖g_Bⁱ‖²` of each token's own gradient.
    pub sample_a: Vec<f64>,
    pub sample_b: Vec<f64>,
    pub sample_spread_a: Option<f64>,
    pub sample_spread_b: Option<f64>,
    /// Theorem 1's formula with its expectations measured instead of assumed:
    /// `ρ_w,i · s_i Tr(Σ_i U_iᵀ G_L U_i)` (A) and `ρ_w,i · s_i Tr(Σ_i V_iᵀ G_R V_i)` (B)
    /// with `ρ_w,i = mean_t w_ti²` and `G_L`, `G_R` the measured per-sample second
    /// moments; it differs from `sample_*` only by the correlation between routing and
    /// gradients that the theorem neglects.
    pub theorem_a: Vec<f64>,
    pub theorem_b: Vec<f64>,
    pub theorem_spread_a: Option<f64>,
    pub theorem_spread_b: Option<f64>,
    /// `ρ_w,i` and its spread (balanced routing makes it 1).
    pub rho_w: Vec<f64>,
    pub rho_w_spread: Option<f64>,
    /// Spread of `Tr(Σ_i U_iᵀ G_L U_i) / Tr(Σ_i)` (and of the `G_R` analogue) over the
    /// experts: 1 for isotropic gradients, the theorem's other assumption.
    pub anisotropy_l: Option<f64>,
    pub anisotropy_r: Option<f64>,
    /// Mean over batches of `‖g_Aⁱ‖²_F` and `‖g_Bⁱ‖²_F` of the batch gradient.
    pub grad_a_sq: Vec<f64>,
    pub grad_b_sq: Vec<f64>,
    /// max / min over the experts (`None` when an expert got no gradient at all).
    pub spread_a: Option<f64>,
    pub spread_b: Option<f64>,
    /// `f_i / k` over the probed tokens.
    pub utilization: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProbeRun {
    pub scaling: String,
    pub batches: usize,
    pub batch_size: usize,
    pub targets: Vec<ProbeTarget>,
    /// Geometric mean over the targets of the spreads.
    pub geomean_spread_a: Option<f64>,
    pub geomean_spread_b: Option<f64>,
    pub max_spread_a: Option<f64>,
    pub max_spread_b: Option<f64>,
}

fn spread(v: &[f64]) -> Option<f64> {
    let mx = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mn = v.iter().copied().fold(f64::INFINITY, f64::min);
    (mn > 0.0 && mx.is_finite()).then(|| mx / mn)
}

fn geomean(v: &[Option<f64>]) -> Option<f64> {
    let xs: Option<Vec<f64>> = v.iter().copied().collect();
    let xs = xs?;
    (!xs.is_empty()).then(|| (xs.iter().map(|x| x.ln()).sum::<f64>() / xs.len() as f64).exp())
}

/// Per specialized expert, the mean over `batches` training batches of `‖g_Aⁱ‖²_F`
/// and `‖g_Bⁱ‖²_F` of the task loss (L1 only) at init, for the GSE variant with
/// trace-inverse (`constant = false`) or constant specialized scales.
pub fn probe_gradients(
    backbone: &Backbone,
    data: &Dataset,
    cfg: &TrainConfig,
    head: &Head,
    constant: bool,
    batches: usize,
) -> Result<ProbeRun> {
    let variant = if constant {
        Variant::ConstantScaling
    } else {
        Variant::Gse
    };
    let vm = build_variant(backbone, variant, &cfg.shape, head, cfg.seed)?;
    let model = vm.model;
    let (hd, outs) = (data.hidden, data.spec.outputs());
    let bs = cfg.batch_size.min(data.train.len).max(1);
    let layers: Vec<&GseLayer> = model.layers().collect();
    let mut ga: Vec<Vec<f64>> = layers
        .iter()
        .map(|l| vec![0.0; l.specialized.len()])
        .collect();
    let mut gb = ga.clone();
    let mut picks = ga.clone();
    let mut sa = ga.clone();
    let mut sb = ga.clone();
    let mut ua = ga.clone();
    let mut ub = ga.clone();
    let mut rho = ga.clone();
    let mut grads = model.zero_grads();
    let mut tokens = 0usize;
    for b in 0..batches {
        let idx: Vec<usize> = (0..bs).map(|i| (b * bs + i) % data.train.len).collect();
        let (x, a) = gather(&data.train, &idx, hd, outs);
        grads.zero();
        let fw = model.forward(&x, bs);
        let (_, dout) = l1_loss(&fw.out, &a);
        let nb = batches as f64;
        model.backward_observed(&fw, &dout, 0.0, &mut grads, &mut |li, layer, cache, dy| {
            let st = layer.per_sample_terms(cache, dy);
            for i in 0..st.w_sq.len() {
                sa[li][i] += st.routed_a[i] / nb;
                sb[li][i] += st.routed_b[i] / nb;
                ua[li][i] += st.unrouted_a[i] / nb;
                ub[li][i] += st.unrouted_b[i] / nb;
                rho[li][i] += st.w_sq[i] / nb;
            }
        });
        for (li, r) in fw.routings().enumerate() {
            for i in 0..r.experts {
                picks[li][i] += r.f[i] * bs as f64;
            }
        }
        tokens += bs;
        for (li, lg) in grads.layers.iter().enumerate() {
            for (i, eg) in lg.specialized.iter().enumerate() {
                ga[li][i] += eg.a.iter().map(|x| x * x).sum::<f64>() / batches as f64;
                gb[li][i] += eg.b.iter().map(|x| x * x).sum::<f64>() / batches as f64;
            }
        }
    }
    let mut targets = Vec::new();
    for (li, l) in layers.iter().enumerate() {
        let plan = &vm.plans[li];
        let g = plan.gen_ranks.len();
        let sig = &vm.sigma[li];
        let mut off: usize = plan.gen_ranks.iter().sum();
        let traces: Vec<f64> = plan
            .spec_ranks
            .iter()
            .map(|&r| {
                let t = sig[off..off + r].iter().sum();
                off += r;
                t
            })
            .collect();
        let _ = g;
        let scales: Vec<f64> = l.specialized.iter().map(|e| e.scale).collect();
        let predicted: Vec<f64> = traces.iter().zip(&scales).map(|(t, s)| t * s).collect();
        let k = l.top_k.max(1) as f64;
        let th_a: Vec<f64> = rho[li].iter().zip(&ua[li]).map(|(r, t)| r * t).collect();
        let th_b: Vec<f64> = rho[li].iter().zip(&ub[li]).map(|(r, t)| r * t).collect();
        // At init the unrouted term is s_i Tr(Σ_i U_iᵀ G_L U_i); dividing by s_i Tr(Σ_i)
        // leaves G_L's Rayleigh-like quotient on the slice (constant when isotropic).
        let aniso = |t: &[f64]| -> Option<f64> {
            spread(
                &t.iter()
                    .zip(&predicted)
                    .map(|(t, p)| t / p)
                    .collect::<Vec<_>>(),
            )
        };
        let (anisotropy_l, anisotropy_r) = (aniso(&ua[li]), aniso(&ub[li]));
        targets.push(ProbeTarget {
            module: l.module.clone(),
            shape: [l.m, l.n],
            predicted_spread: spread(&predicted).unwrap_or(f64::NAN),
            traces,
            scales,
            predicted,
            spread_a: spread(&ga[li]),
            spread_b: spread(&gb[li]),
            grad_a_sq: ga[li].clone(),
            grad_b_sq: gb[li].clone(),
            sample_spread_a: spread(&sa[li]),
            sample_spread_b: spread(&sb[li]),
            sample_a: sa[li].clone(),
            sample_b: sb[li].clone(),
            theorem_spread_a: spread(&th_a),
            theorem_spread_b: spread(&th_b),
            theorem_a: th_a,
            theorem_b: th_b,
            rho_w_spread: spread(&rho[li]),
            rho_w: rho[li].clone(),
            anisotropy_l,
            anisotropy_r,
            utilization: picks[li].iter().map(|c| c / (tokens as f64 * k)).collect(),
        });
    }
    let sa: Vec<Option<f64>> = targets.iter().map(|t| t.spread_a).collect();
    let sb: Vec<Option<f64>> = targets.iter().map(|t| t.spread_b).collect();
    let max = |v: &[Option<f64>]| -> Option<f64> {
        let xs: Option<Vec<f64>> = v.iter().copied().collect();
        xs.map(|x| x.into_iter().fold(f64::NEG_INFINITY, f64::max))
    };
    Ok(ProbeRun {
        scaling: if constant {
            "constant"
        } else {
            "trace-inverse"
        }
        .into(),
        batches,
        batch_size: bs,
        geomean_spread_a: geomean(&sa),
        geomean_spread_b: geomean(&sb),
        max_spread_a: max(&sa),
        max_spread_b: max(&sb),
        targets,
    })
}

// ---------------------------------------------------------------------------
// Logs

/// `train_log.json`: configuration, data set summary, and per variant its budget,
/// per-step training log, held-out evaluations and final routing.
pub fn log_json(cfg: &TrainConfig, model: &str, data: &Dataset, runs: &[VariantRun]) -> Value {
    json!({
        "schema": 1,
        "model": model,
        "config": cfg,
        "schedule": "linear warmup over warmup_steps, then cosine decay to 0 at the last step",
        "dataset": {
            "definition": "dataset.json",
            "frozen_model_train_l1": data.frozen_l1.0,
            "frozen_model_heldout_l1": data.frozen_l1.1,
            "mean_action_heldout_l1": data.mean_action_l1,
        },
        "variants": runs.iter().map(|r| json!({
            "name": r.variant.name(),
            "description": r.variant.description(),
            "alpha": r.alpha,
            "budget": r.budget,
            "layers": r.model.layers().zip(&r.plans).map(|(l, p)| json!({
                "module": l.module,
                "shape": [l.m, l.n],
                "generalized_ranks": p.gen_ranks,
                "specialized_ranks": p.spec_ranks,
                "top_k": l.top_k,
                "init": p.init,
            })).collect::<Vec<_>>(),
            "initial_heldout_l1": r.evals.first().map(|e| e.heldout_l1),
            "final_heldout_l1": r.final_heldout(),
            "best_heldout_l1": r.best_heldout(),
            "final_train_l1": r.final_train.l1,
            "steps": r.steps,
            "evals": r.evals,
            "final_train_routing": r.final_train.routing,
            "seconds": r.seconds,
        })).collect::<Vec<_>>(),
    })
}

fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.9e}")
    } else {
        String::new()
    }
}

/// `train_log.csv`: `variant,step,lr_adapter,lr_head,train_l1,aux_loss,grad_norm,heldout_l1`;
/// step 0 carries only the held-out L1 at init, held-out cells are empty between evaluations.
pub fn log_csv(runs: &[VariantRun]) -> String {
    let mut s =
        String::from("variant,step,lr_adapter,lr_head,train_l1,aux_loss,grad_norm,heldout_l1\n");
    for r in runs {
        let ho: BTreeMap<usize, f64> = r.evals.iter().map(|e| (e.step, e.heldout_l1)).collect();
        if let Some(h) = ho.get(&0) {
            s += &format!("{},0,,,,,,{}\n", r.variant.name(), num(*h));
        }
        for st in &r.steps {
            s += &format!(
                "{},{},{},{},{},{},{},{}\n",
                r.variant.name(),
                st.step,
                num(st.lr_adapter),
                num(st.lr_head),
                num(st.train_l1),
                num(st.aux_loss),
                num(st.grad_norm),
                ho.get(&st.step).map(|h| num(*h)).unwrap_or_default()
            );
        }
    }
    s
}

/// `curves.svg`: training L1 (mean over each evaluation interval) and held-out L1.
pub fn plot_svg(runs: &[VariantRun], data: &Dataset) -> String {
    use crate::lab::plot::{render, Panel, Series};
    let train = runs
        .iter()
        .map(|r| {
            let mut pts = Vec::new();
            let mut prev = 0;
            for e in r.evals.iter().skip(1) {
                let win: Vec<f64> = r.steps[prev..e.step].iter().map(|s| s.train_l1).collect();
                if !win.is_empty() {
                    pts.push((e.step as f64, win.iter().sum::<f64>() / win.len() as f64));
                }
                prev = e.step;
            }
            Series {
                name: r.variant.name().into(),
                points: pts,
            }
        })
        .collect();
    let mut held: Vec<Series> = runs
        .iter()
        .map(|r| Series {
            name: r.variant.name().into(),
            points: r
                .evals
                .iter()
                .map(|e| (e.step as f64, e.heldout_l1))
                .collect(),
        })
        .collect();
    if let Some(last) = runs.iter().map(|r| r.steps.len()).max() {
        held.push(Series {
            name: "frozen model (no adaptation)".into(),
            points: vec![(0.0, data.frozen_l1.1), (last as f64, data.frozen_l1.1)],
        });
    }
    render(
        "gse train: multi-skill control, equal trainable budget",
        &[
            Panel {
                title: "training L1 (mean over each evaluation interval)".into(),
                x_label: "step".into(),
                y_label: "L1".into(),
                log_y: true,
                series: train,
            },
            Panel {
                title: "held-out L1".into(),
                x_label: "step".into(),
                y_label: "L1".into(),
                log_y: true,
                series: held,
            },
        ],
    )
}

// ---------------------------------------------------------------------------
// Files

fn f32_bytes(v: impl IntoIterator<Item = f64>) -> Vec<u8> {
    v.into_iter()
        .flat_map(|x| (x as f32).to_le_bytes())
        .collect()
}

/// `dataset.json` (the definition) and `dataset.safetensors` (the samples, the
/// skill means and the teacher's hidden changes, rounded to f32; training uses the
/// f64 values the definition generates).
pub fn write_dataset(
    dir: &std::path::Path,
    data: &Dataset,
    backbone: &Backbone,
    model: &str,
) -> Result<()> {
    use safetensors::Dtype;
    let spec = &data.spec;
    let (hd, outs, q) = (data.hidden, spec.outputs(), spec.teacher_rank);
    let mut tensors = Vec::new();
    for (name, split) in [("train", &data.train), ("heldout", &data.heldout)] {
        tensors.push((
            format!("{name}.inputs"),
            Dtype::F32,
            vec![split.len, hd],
            f32_bytes(split.x.iter().copied()),
        ));
        tensors.push((
            format!("{name}.actions"),
            Dtype::F32,
            vec![split.len, outs],
            f32_bytes(split.actions.iter().copied()),
        ));
        tensors.push((
            format!("{name}.skill"),
            Dtype::I64,
            vec![split.len],
            split
                .skill
                .iter()
                .flat_map(|&c| (c as i64).to_le_bytes())
                .collect(),
        ));
    }
    tensors.push((
        "skill_means".into(),
        Dtype::F32,
        vec![spec.skills, hd],
        f32_bytes(data.means.iter().copied()),
    ));
    let mut targets = serde_json::Map::new();
    for (d, t) in data.deltas.iter().zip(backbone.targets()) {
        tensors.push((
            format!("teacher.{}.u", d.module),
            Dtype::F32,
            vec![spec.skills, t.m, q],
            f32_bytes(d.u.iter().flatten().copied()),
        ));
        tensors.push((
            format!("teacher.{}.v", d.module),
            Dtype::F32,
            vec![spec.skills, t.n, q],
            f32_bytes(d.v.iter().flatten().copied()),
        ));
        targets.insert(
            d.module.clone(),
            json!({"shape": [t.m, t.n], "sigma1": d.sigma1, "delta_scale": d.delta_scale}),
        );
    }
    let tensors: Vec<_> = tensors
        .into_iter()
        .map(|(name, dtype, shape, bytes)| (crate::io::TensorMeta { name, dtype, shape }, bytes))
        .collect();
    crate::io::writer::write_safetensors(
        &dir.join("dataset.safetensors"),
        Some(
            [("format".to_string(), "gse-dataset".to_string())]
                .into_iter()
                .collect(),
        ),
        &tensors,
    )?;
    let def = json!({
        "schema": 1,
        "kind": "multi-skill-control",
        "model": model,
        "blocks": backbone.blocks.iter().map(|b| b.prefix.clone()).collect::<Vec<_>>(),
        "hidden_size": hd,
        "spec": spec,
        "inputs": {
            "definition": "x = scale · (μ_c + noise · ξ); skill c uniform over the skills, μ_c and ξ ~ N(0, I_H)",
            "scale": data.input_scale,
            "scale_definition": "scale = residual_ratio · RMS(o(z)) / RMS(z) over the training inputs z = μ_c + noise·ξ, o = the first frozen MLP block's output (on z, where RMSNorm's ε is negligible)",
            "actual_ratio": data.actual_ratio,
            "actual_ratio_definition": "RMS(x) / RMS(o(x)) on the training inputs x: differs from residual_ratio where mean(x²) is comparable to RMSNorm's ε",
        },
        "teacher": {
            "definition": "a = head₀(h_K) of the frozen model (W0 in every target, the OFT head at its seeded init) with W0 + ΔW_c in every target for a sample of skill c",
            "delta": "ΔW_c = delta_scale · U_c V_cᵀ, U_c [m, q] ~ N(0, 1/m), V_c [n, q] ~ N(0, 1/n), delta_scale = teacher_strength · σ₁(W0)",
            "rank": q,
            "targets": targets,
        },
        "actions": {"chunk": spec.chunk, "action_dim": spec.action_dim, "outputs": outs},
        "reference_l1": {
            "frozen_model_train": data.frozen_l1.0,
            "frozen_model_heldout": data.frozen_l1.1,
            "mean_action_heldout": data.mean_action_l1,
        },
        "random_streams": "Rng::for_tensor(seed, NAME, PURPOSE): skill means (`skill_means`, `data`), samples (`train` / `heldout`, `data`), teacher changes (`P.weight`, `teacher`), σ₁ start (`P.weight`, `teacher-svd`), head (`head.*`, `head`), batches (`train`, `batches`)",
        "tensors": {
            "file": "dataset.safetensors",
            "{split}.inputs": "[N, H] F32",
            "{split}.actions": "[N, chunk·action_dim] F32",
            "{split}.skill": "[N] I64",
            "skill_means": "[C, H] F32 (μ_c, before scale)",
            "teacher.{P}.u": "[C, m, q] F32",
            "teacher.{P}.v": "[C, n, q] F32",
        },
    });
    crate::io::writer::write_json(&dir.join("dataset.json"), &def)
}

/// Writes a trained variant of the gse layout as an adapter directory `dir`
/// (`formats/routing-stats.md`, "A trained adapter directory"):
/// `adapter_config.json` (`at_init: false`, `base_dtype` `f32`),
/// `adapter_model.safetensors` (the keys and shapes of `gse init`, F32), `base/` (a
/// mirror of `ck`, the checkpoint the model was built from, with the frozen `W̃0` of
/// the trained targets in F32 under their names `P.weight` and every other tensor
/// and file unchanged) and `routing_stats.json` (module → `E_x[w_i(x)]` on the
/// training split, summing to 1).
pub fn write_adapter(
    dir: &std::path::Path,
    run: &VariantRun,
    cfg: &TrainConfig,
    ck: &Checkpoint,
    base_model: &str,
) -> Result<()> {
    use crate::gse::adapter::{AdapterConfig, AdapterSpec, Init, SpecializedScaling};
    use safetensors::Dtype;
    let sh = &cfg.shape;
    let (g, e) = (sh.generalized, sh.specialized());
    let d = sh.expert_rank();
    for l in run.model.layers() {
        let uniform = l.generalized.len() == g
            && l.specialized.len() == e
            && l.generalized
                .iter()
                .chain(&l.specialized)
                .all(|x| x.rank == d);
        if !uniform {
            return Err(Error::Usage(format!(
                "variant `{}` does not have the gse adapter layout, so it cannot be saved as one",
                run.variant.name()
            )));
        }
    }
    std::fs::create_dir_all(dir.join(crate::gse::adapter::BASE_DIR))
        .map_err(|err| Error::io("create directory", dir, err))?;
    let (init, scaling) = match run.plans.first().map(|p| p.init) {
        Some(InitRule::NoSvd { .. }) => (Init::NoSvd, SpecializedScaling::Constant),
        Some(InitRule::Svd {
            spec: SpecScale::Constant { .. },
            ..
        }) => (Init::Svd, SpecializedScaling::Constant),
        _ => (Init::Svd, SpecializedScaling::TraceInverse),
    };
    let spec = AdapterSpec {
        convention: Convention::Paper,
        init,
        layout: sh.layout(),
        s_g: sh.s_g,
        s_base: sh.s_base,
        specialized_scaling: scaling,
        router_std: sh.router_std,
        adapter_dtype: crate::io::dtype::FloatDtype::F32,
        base_dtype: Some(crate::io::dtype::FloatDtype::F32),
        svd: SvdOptions::default(),
        seed: cfg.seed,
        base_model: base_model.to_string(),
    };
    let targets = run.model.layers().map(|l| l.module.clone()).collect();
    let config = AdapterConfig::new(&spec, targets, false);
    let mut tensors = Vec::new();
    let mut base: std::collections::HashMap<String, Vec<u8>> = std::collections::HashMap::new();
    let f32s = |v: &mut dyn Iterator<Item = f64>| -> Vec<f32> { v.map(|x| x as f32).collect() };
    for (l, sigma) in run.model.layers().zip(&run.sigma) {
        let factors = crate::gse::adapter::TargetFactors {
            module: l.module.clone(),
            m: l.m,
            n: l.n,
            gen_a: f32s(&mut l.generalized.iter().flat_map(|x| x.a.iter().copied())),
            gen_b: f32s(&mut l.generalized.iter().flat_map(|x| x.b.iter().copied())),
            spec_a: f32s(&mut l.specialized.iter().flat_map(|x| x.a.iter().copied())),
            spec_b: f32s(&mut l.specialized.iter().flat_map(|x| x.b.iter().copied())),
            router: f32s(&mut l.router.iter().copied()),
            scaling: f32s(&mut l.generalized.iter().chain(&l.specialized).map(|x| x.scale)),
            sigma: f32s(&mut sigma.iter().copied()),
        };
        tensors.extend(factors.encode(&config));
        base.insert(
            format!("{}.weight", l.module),
            f32_bytes(l.base.iter().copied()),
        );
    }
    crate::io::writer::write_safetensors(
        &dir.join(crate::gse::adapter::MODEL_FILE),
        Some(crate::gse::adapter::file_metadata()),
        &tensors,
    )?;
    crate::io::writer::write_mirror(
        ck,
        &dir.join(crate::gse::adapter::BASE_DIR),
        |t| {
            if base.contains_key(&t.name) {
                Dtype::F32
            } else {
                t.dtype
            }
        },
        |t| {
            Ok(match base.get(&t.name) {
                Some(b) => std::borrow::Cow::Owned(b.clone()),
                None => std::borrow::Cow::Borrowed(ck.bytes(t)),
            })
        },
    )?;
    crate::io::writer::write_json(
        &dir.join(crate::gse::adapter::CONFIG_FILE),
        &serde_json::to_value(&config).unwrap_or_default(),
    )?;
    let stats: serde_json::Map<String, Value> = run
        .final_train
        .routing
        .iter()
        .filter(|r| !r.w_mean.is_empty())
        .map(|r| (r.module.clone(), json!(r.w_mean)))
        .collect();
    crate::io::writer::write_json(
        &dir.join(crate::gse::routing::ROUTING_STATS_FILE),
        &Value::Object(stats),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tw(module: &str, m: usize, n: usize, seed: u64) -> TargetWeight {
        let mut r = Rng::new(seed);
        TargetWeight {
            module: module.into(),
            m,
            n,
            w0: crate::model::synth::spectral_matrix(m, n, &mut r),
        }
    }

    fn tiny_backbone(h: usize, i: usize, k: usize) -> Backbone {
        let mut r = Rng::new(77);
        Backbone {
            hidden: h,
            intermediate: i,
            blocks: (0..k)
                .map(|l| FrozenBlock {
                    prefix: format!("b.{l}"),
                    norm: (0..h).map(|_| 1.0 + 0.1 * r.normal()).collect(),
                    eps: 1e-6,
                    proj: [
                        tw(&format!("b.{l}.gate_proj"), i, h, 10 * l as u64 + 1),
                        tw(&format!("b.{l}.up_proj"), i, h, 10 * l as u64 + 2),
                        tw(&format!("b.{l}.down_proj"), h, i, 10 * l as u64 + 3),
                    ],
                })
                .collect(),
        }
    }

    fn shape() -> GseShape {
        GseShape {
            rank: 8,
            experts: 4,
            generalized: 1,
            top_k: 2,
            s_g: 2.0,
            s_base: 2.0,
            router_std: 0.02,
            lora_scale: 2.0,
        }
    }

    /// Central differences of the full loss (L1 + α Σ L_bal) for every trainable
    /// tensor of the model: every expert factor, every router, every head tensor,
    /// through SiLU gating, RMSNorm, residuals, LayerNorm and ReLU.
    #[test]
    fn model_gradients_match_central_differences() {
        let bb = tiny_backbone(8, 12, 2);
        let mut sh = shape();
        sh.router_std = 1.0; // well-separated logits: ±h never changes a top-k set
        let head = Head::init(8, 6, 3);
        let mut vm = build_variant(&bb, Variant::Gse, &sh, &head, 5).unwrap();
        // Move every factor off its init (B of no expert is then special).
        let mut r = Rng::new(4);
        for l in vm.model.layers_mut() {
            for t in l.params_mut() {
                t.iter_mut().for_each(|x| *x += 0.3 * r.normal());
            }
        }
        let model = vm.model;
        let t = 24;
        let x: Vec<f64> = (0..t * 8).map(|_| r.normal()).collect();
        let a: Vec<f64> = (0..t * 6).map(|_| r.normal()).collect();
        let alpha = 0.37;
        let loss = |m: &Model| {
            let fw = m.forward(&x, t);
            let topk: Vec<Vec<usize>> = fw.routings().map(|r| r.topk.clone()).collect();
            (l1_loss(&fw.out, &a).0 + alpha * fw.aux(), topk)
        };
        let fw = model.forward(&x, t);
        let (_, dout) = l1_loss(&fw.out, &a);
        let mut g = model.zero_grads();
        model.backward(&fw, &dout, alpha, &mut g);
        let (_, topk0) = loss(&model);
        let an: Vec<Vec<f64>> = g.tensors().iter().map(|s| s.to_vec()).collect();
        let h = 1e-5;
        let mut worst = 0.0f64;
        for (p, an) in an.iter().enumerate() {
            let mut fd = vec![0.0; an.len()];
            for idx in 0..an.len() {
                let mut mp = model.clone();
                mp.params_mut().0[p][idx] += h;
                let mut mm = model.clone();
                mm.params_mut().0[p][idx] -= h;
                let (lp, tp) = loss(&mp);
                let (lm, tm) = loss(&mm);
                assert!(tp == topk0 && tm == topk0, "top-k changed under ±h");
                fd[idx] = (lp - lm) / (2.0 * h);
            }
            let num: f64 = fd.iter().zip(an).map(|(a, b)| (a - b).powi(2)).sum();
            let den: f64 = an.iter().map(|a| a * a).sum();
            assert!(
                den > 0.0,
                "tensor {p} has a zero gradient: the check would be vacuous"
            );
            let rel = (num / den).sqrt();
            worst = worst.max(rel);
            assert!(rel < 1e-6, "tensor {p}: relative error {rel:.2e}");
        }
        eprintln!(
            "worst relative error over {} tensors: {worst:.2e}",
            an.len()
        );
        assert!(worst < 1e-6);
    }

    /// The general init reproduces `gse init`'s `init_target` on the GSE layout:
    /// same factors and W̃0 up to init's f32 rounding.
    #[test]
    fn init_layer_matches_init_target() {
        use crate::gse::adapter::{AdapterSpec, Init, SpecializedScaling};
        use crate::gse::init::{init_target, InitSettings};
        for (init, rule) in [
            (
                Init::Svd,
                InitRule::Svd {
                    s_g: 2.0,
                    spec: SpecScale::TraceInverse { s_base: 2.0 },
                },
            ),
            (
                Init::NoSvd,
                InitRule::NoSvd {
                    s_g: 2.0,
                    s_base: 2.0,
                },
            ),
        ] {
            let t = tw("m.mlp.up_proj", 40, 24, 8);
            let spec = AdapterSpec {
                convention: Convention::Paper,
                init,
                layout: ExpertLayout::new(8, 4, 1, 2).unwrap(),
                s_g: 2.0,
                s_base: 2.0,
                specialized_scaling: SpecializedScaling::TraceInverse,
                router_std: 0.02,
                adapter_dtype: crate::io::dtype::FloatDtype::F32,
                base_dtype: Some(crate::io::dtype::FloatDtype::F32),
                svd: SvdOptions::default(),
                seed: 3,
                base_model: "x".into(),
            };
            let set = InitSettings::new(&spec);
            let target = crate::model::plan::Target {
                name: "m.mlp.up_proj.weight".into(),
                module: "m.mlp.up_proj".into(),
                shape: [40, 24],
                dtype: crate::io::dtype::FloatDtype::F32,
                kind: "k".into(),
                pattern: "p".into(),
            };
            let out = init_target(&set, &target, &t.w0, 0.0).unwrap();
            let plan = LayerPlan {
                gen_ranks: vec![2],
                spec_ranks: vec![2, 2, 2],
                top_k: 2,
                init: rule,
            };
            let mine = init_layer(&t, &plan, 0.02, 3).unwrap().layer;
            let dec = |name: &str| -> Vec<f64> {
                let (_, bytes) = out
                    .adapter
                    .iter()
                    .find(|(m, _)| m.name.ends_with(name))
                    .unwrap();
                crate::io::dtype::FloatDtype::F32
                    .decode(bytes)
                    .iter()
                    .map(|&x| x as f64)
                    .collect()
            };
            let close = |a: &[f64], b: &[f64], what: &str| {
                let scale = b.iter().fold(0f64, |m, x| m.max(x.abs())).max(1e-30);
                for (x, y) in a.iter().zip(b) {
                    // f32 rounding of init's stored values: half an ulp, relative 2^-24.
                    assert!(
                        (x - y).abs() <= 4.0 * 2f64.powi(-24) * scale,
                        "{what}: {x} vs {y}"
                    );
                }
                assert_eq!(a.len(), b.len(), "{what}");
            };
            let cat = |v: &[Expert], f: fn(&Expert) -> &Vec<f64>| -> Vec<f64> {
                v.iter().flat_map(|e| f(e).iter().copied()).collect()
            };
            close(
                &cat(&mine.generalized, |e| &e.a),
                &dec("generalized.lora_A"),
                "gen A",
            );
            close(
                &cat(&mine.generalized, |e| &e.b),
                &dec("generalized.lora_B"),
                "gen B",
            );
            close(
                &cat(&mine.specialized, |e| &e.a),
                &dec("specialized.lora_A"),
                "spec A",
            );
            close(
                &cat(&mine.specialized, |e| &e.b),
                &dec("specialized.lora_B"),
                "spec B",
            );
            close(&mine.router, &dec("router.weight"), "router");
            let scales: Vec<f64> = mine
                .generalized
                .iter()
                .chain(&mine.specialized)
                .map(|e| e.scale)
                .collect();
            close(&scales, &dec("gse.scaling"), "scales");
            let base: Vec<f64> = match &out.base {
                Some(b) => crate::io::dtype::FloatDtype::F32
                    .decode(b)
                    .iter()
                    .map(|&x| x as f64)
                    .collect(),
                None => t.w0.iter().map(|&x| x as f64).collect(),
            };
            close(&mine.base, &base, "W̃0");
        }
    }

    /// At init, W̃0 + (1/G)Σ W_g + (1/E)Σ W_s = W0 for every SVD-initialized layout
    /// (the expectation rule), and zero-init layouts leave W0 and add nothing.
    #[test]
    fn expected_weight_is_w0_at_init() {
        let bb = tiny_backbone(16, 24, 1);
        let head = Head::init(16, 4, 1);
        for v in Variant::ALL {
            let vm = build_variant(&bb, v, &shape(), &head, 2).unwrap();
            for (l, tgt) in vm.model.layers().zip(bb.targets()) {
                let (m, n) = (l.m, l.n);
                let mut w = l.base.clone();
                let (g, e) = (l.generalized.len() as f64, l.specialized.len() as f64);
                for (ex, c) in l
                    .generalized
                    .iter()
                    .map(|x| (x, 1.0 / g))
                    .chain(l.specialized.iter().map(|x| (x, 1.0 / e)))
                {
                    for i in 0..m {
                        for j in 0..n {
                            for q in 0..ex.rank {
                                w[i * n + j] +=
                                    c * ex.scale * ex.b[i * ex.rank + q] * ex.a[q * n + j];
                            }
                        }
                    }
                }
                let wmax = tgt.w0.iter().fold(0f64, |a, b| a.max(b.abs() as f64));
                for (x, y) in w.iter().zip(&tgt.w0) {
                    assert!(
                        (x - *y as f64).abs() <= 1e-12 * wmax,
                        "{}: {x} vs {y}",
                        v.name()
                    );
                }
            }
        }
    }

    #[test]
    fn budgets_match_within_one_percent() {
        // The default tiny Qwen3-VL MLP: gate/up [128, 64], down [64, 128], 2 blocks.
        let dims = [
            (128, 64),
            (128, 64),
            (64, 128),
            (128, 64),
            (128, 64),
            (64, 128),
        ];
        let sh = GseShape {
            rank: 16,
            experts: 8,
            ..shape()
        };
        // GSE: Σ r(m+n) + E·n = 4·(16·192 + 7·64) + 2·(16·192 + 7·128) = 22016.
        let gse = 4 * (16 * 192 + 7 * 64) + 2 * (16 * 192 + 7 * 128);
        assert_eq!(gse, 22016);
        for v in Variant::DEFAULT {
            let (plans, _) = plan_layers(v, &sh, &dims).unwrap();
            let p: u64 = plans
                .iter()
                .zip(&dims)
                .map(|(p, &(m, n))| p.params(m, n))
                .sum();
            let rel = (p as f64 / gse as f64 - 1.0).abs();
            assert!(rel <= 0.01, "{}: {p} vs {gse}", v.name());
        }
        // LoRA-MoE spends exactly GSE's budget: 7 experts of ranks 3,3,2,2,2,2,2.
        let (plans, _) = plan_layers(Variant::LoraMoe, &sh, &dims).unwrap();
        assert_eq!(plans[0].spec_ranks, vec![3, 3, 2, 2, 2, 2, 2]);
        // LoRA: gate/up get 18 or 19, down 21 (Σ r(m+n) = 22080, +0.29%).
        let (plans, _) = plan_layers(Variant::Lora, &sh, &dims).unwrap();
        let total: usize = plans.iter().map(|p| p.total_rank() * 192).sum();
        assert_eq!(total, 22080);
    }

    #[test]
    fn mutual_information_by_hand() {
        // Independent: p(c,i) = p(c)p(i) → 0 bits.
        assert!(mutual_information(&[vec![1.0, 3.0], vec![2.0, 6.0]]).abs() < 1e-15);
        // Each of 2 skills always to its own expert: H(skill) = 1 bit.
        assert!((mutual_information(&[vec![5.0, 0.0], vec![0.0, 5.0]]) - 1.0).abs() < 1e-15);
        // 4 skills → 4 experts one to one: 2 bits.
        let eye: Vec<Vec<f64>> = (0..4)
            .map(|c| (0..4).map(|i| f64::from(u8::from(c == i))).collect())
            .collect();
        assert!((mutual_information(&eye) - 2.0).abs() < 1e-15);
    }

    /// The inputs satisfy their definition: scale = residual_ratio · RMS(o(z)) / RMS(z)
    /// on the unscaled z = x / scale, and the reported actual ratio is RMS(x)/RMS(o(x)).
    #[test]
    fn input_scale_follows_its_definition() {
        let bb = tiny_backbone(16, 24, 2);
        let head = Head::init(16, 6, 9);
        let spec = DataSpec {
            seed: 1,
            skills: 3,
            train: 64,
            heldout: 8,
            noise: 1.0,
            residual_ratio: 0.7,
            teacher_rank: 2,
            teacher_strength: 0.5,
            chunk: 2,
            action_dim: 3,
        };
        let data = Dataset::generate(&bb, &head, spec).unwrap();
        let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        let first = Model {
            blocks: vec![Model::frozen(&bb, head.clone()).blocks[0].clone()],
            head,
        };
        let out = |x: &[f64]| -> Vec<f64> {
            let (h1, _) = first.backbone_forward(x, 64);
            h1.iter().zip(x).map(|(a, b)| a - b).collect()
        };
        let z: Vec<f64> = data.train.x.iter().map(|v| v / data.input_scale).collect();
        let want = 0.7 * rms(&out(&z)) / rms(&z);
        assert!((data.input_scale - want).abs() <= 1e-9 * want);
        let actual = rms(&data.train.x) / rms(&out(&data.train.x));
        assert!((data.actual_ratio - actual).abs() <= 1e-9 * actual);
    }

    #[test]
    fn split_and_batches() {
        assert_eq!(split_rank(16, 7), vec![3, 3, 2, 2, 2, 2, 2]);
        assert_eq!(split_rank(15, 8), vec![2, 2, 2, 2, 2, 2, 2, 1]);
        let mut b = Batches::new(1, 10, 4);
        let mut seen: Vec<usize> = b.next_batch().to_vec();
        seen.extend_from_slice(b.next_batch());
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), 8, "one epoch draws without replacement");
    }

    #[test]
    fn training_is_deterministic_and_learns() {
        let bb = tiny_backbone(16, 24, 1);
        let head = Head::init(16, 6, 9);
        let spec = DataSpec {
            seed: 4,
            skills: 3,
            train: 96,
            heldout: 48,
            noise: 0.5,
            residual_ratio: 1.0,
            teacher_rank: 2,
            teacher_strength: 1.0,
            chunk: 2,
            action_dim: 3,
        };
        let data = Dataset::generate(&bb, &head, spec).unwrap();
        let cfg = TrainConfig {
            seed: 4,
            steps: 30,
            batch_size: 16,
            warmup_steps: 3,
            adapter: GroupSettings {
                lr: 3e-3,
                weight_decay: 0.0,
            },
            head: GroupSettings {
                lr: 1e-3,
                weight_decay: 0.0,
            },
            clip_norm: 1.0,
            alpha: 0.01,
            eval_every: 10,
            shape: shape(),
            data: spec,
        };
        let a = train_variant(&bb, &data, &cfg, Variant::Gse, &head).unwrap();
        let b = train_variant(&bb, &data, &cfg, Variant::Gse, &head).unwrap();
        assert_eq!(a.steps, b.steps);
        assert_eq!(a.evals, b.evals);
        let first = a.evals.first().unwrap().heldout_l1;
        assert!(
            a.final_heldout() < first,
            "{} !< {first}",
            a.final_heldout()
        );
        // Routing statistics over a split: each sums to 1.
        for r in &a.final_train.routing {
            for v in [&r.utilization, &r.p_mean, &r.w_mean] {
                assert!((v.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            }
        }
    }
}
