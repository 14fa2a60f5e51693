//! What a model looks like: the tensor layout of a family from its `config.json`,
//! the kind of each module, the target plan, synthesized checkpoints, and the module
//! folders a mirror of the model carries.
pub mod family;
pub mod modules;
pub mod pass;
pub mod plan;
pub mod qwen3_vl;
pub mod synth;
