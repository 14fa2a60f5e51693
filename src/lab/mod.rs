//! The reference training run: a small model built from real checkpoint targets, a
//! synthetic multi-skill control task, the variants compared at one parameter
//! budget, the training loop, the Theorem-1 gradient probe, and the logs.
//!
//! Model (f64 throughout, batch `[T, H]` row-major): `K` text MLP blocks of a
//! checkpoint, each `h ← h + down(silu(gate(n)) ⊙ up(n))` with
//! `n = RMSNorm(h) ⊙ w_norm` (`post_attention_layernorm`, frozen, `rms_norm_eps` of
//! the config), every projection a [`GseLayer`]; then an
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
use crate::gse::kernels::{axpy, matmul_acc_dytx, matmul_acc_dyw, matmul_xwt};
use crate::gse::layer::{Expert, GseLayer, LayerGrads, TokenRouting};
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

mod backbone;
mod budget;
mod config;
mod data;
mod eval;
mod files;
mod head;
mod init;
mod logs;
mod model;
mod probe;
mod training;
mod variants;

pub use backbone::*;
pub use budget::*;
pub use config::*;
pub use data::*;
pub use eval::*;
pub use files::*;
pub use head::*;
pub use init::*;
pub use logs::*;
pub use model::*;
pub use probe::*;
pub use training::*;
pub use variants::*;

#[cfg(test)]
mod tests;
