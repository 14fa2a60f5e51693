//! What a model looks like: the tensor layout of a family from its `config.json`,
//! the kind of each module, the target plan, and synthesized checkpoints.
pub mod family;
pub mod plan;
pub mod qwen3_vl;
pub mod synth;
