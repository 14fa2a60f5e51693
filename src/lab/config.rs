//! Settings (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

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

/// The task's fixed definition (see `crate::lab`, `docs/training.md`): within-skill
/// variation as strong as the skill identity (noise 1), block outputs as strong as
/// the residual stream, a rank-2 hidden change per skill and target of half W0's σ₁.
pub const NOISE: f64 = 1.0;
pub const RESIDUAL_RATIO: f64 = 1.0;
pub const TEACHER_RANK: usize = 2;
pub const TEACHER_STRENGTH: f64 = 0.5;
pub const CHUNK: usize = 4;
pub const ACTION_DIM: usize = 7;
pub const CLIP_NORM: f64 = 1.0;
pub const WEIGHT_DECAY_HEAD: f64 = 0.01;
pub const LORA_SCALE: f64 = 2.0;
