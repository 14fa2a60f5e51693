//! gse: offline, verified VLA-GSE initialization and checkpoint surgery.
//!
//! The modules are layers; each uses only the ones listed before it
//! (`docs/ARCHITECTURE.md`, kept so by `tests/it/layers.rs`):
//!
//! - [`error`], [`util`]: the error type, seeded random streams, the ordered worker
//!   pool, progress reporting;
//! - [`io`]: dtypes, checkpoint reading (mmap, shards, hub cache), safetensors writing
//!   and staged output directories;
//! - [`model`]: what a model family looks like (the Qwen3-VL layout from a config,
//!   module kinds), the target plan, synthesized checkpoints;
//! - [`svd`]: the certified truncated SVD;
//! - [`gse`]: the method itself: expert layout, scales, factors, the expected weight,
//!   the layer's forward/backward, the adapter format, the init run, budgets;
//!   [`serve`]: what a serving runtime (vLLM) does with a PEFT LoRA adapter;
//! - [`verify`], [`export`], [`lab`], [`report`]: checking an adapter, writing it in
//!   other formats (dense merge, PEFT LoRA), the reference training run, the HTML report;
//! - [`cli`], [`commands`]: what the user typed, resolved into settings, and one
//!   orchestration module per verb.
pub mod error;
pub mod util;

pub mod io;
pub mod model;
pub mod svd;

pub mod gse;
pub mod serve;

pub mod export;
pub mod lab;
pub mod report;
pub mod verify;

pub mod cli;
pub mod commands;

pub use error::{Error, Result};
