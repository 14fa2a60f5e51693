//! The GSE method itself, shared by every verb. From the bottom up:
//!
//! - [`layout`]: how a rank splits into generalized and specialized experts, and the
//!   spectrum slice each expert owns;
//! - [`scales`]: the expert scales and the weights of experts in `W_res` and `E[W_eq]`;
//! - [`adapter`]: the adapter format (`adapter_config.json`, the key scheme), its reader;
//!   [`original`]: the record of an adapter-only directory's original checkpoint;
//! - [`factors`]: one target's experts from its SVD, with the storage rounding as a
//!   parameter (init rounds, the lab keeps f64);
//! - [`fold`]: `Σ_e c_e s_e B_e A_e`, the backbone `W̃0` init writes and the folded
//!   weight merge and verify compute, in one product order; [`exact`]: the exact
//!   rounding of `W̃0` that makes it independent of that order; [`backbone`]: the
//!   `W̃0` a verb reads, from `base/` or rebuilt from the recorded original;
//! - [`routing`]: expert weights of a fold, `routing_stats.json`;
//! - [`layer`]: the GSE layer's forward and backward pass;
//! - [`init`]: the streaming init over a checkpoint; [`shard`]: the same init split
//!   over many machines and joined; [`budget`]: parameter counts.
pub mod adapter;
pub mod backbone;
pub mod budget;
pub mod exact;
pub mod factors;
pub mod fold;
pub mod init;
pub mod kernels;
pub mod layer;
pub mod layout;
pub mod original;
pub mod peft;
pub mod routing;
pub mod scales;
pub mod shard;
