//! gse: offline, verified VLA-GSE initialization and checkpoint surgery.
pub mod budget;
pub mod checkpoint;
pub mod dtype;
pub mod error;
pub mod hub;
pub mod plan;
pub mod qwen3vl;
pub mod rng;
pub mod svd;

pub use error::{Error, Result};
pub mod adapter;
pub mod cli;
pub mod commands;
pub mod init;
pub mod layer;
pub mod merge;
pub mod optim;
pub mod pipeline;
pub mod plot;
pub mod progress;
pub mod synth;
pub mod train;
pub mod verify;
pub mod writer;
