//! What a model looks like: the tensor layout of a family from its `config.json`,
//! the kind of each module, the target plan, synthesized checkpoints (with their tokenizer and processor
//! files), and the module
//! folders a mirror of the model carries.
pub mod config;
pub mod expr;
pub mod family;
pub mod layout;
pub mod modules;
pub mod pass;
pub mod plan;
pub mod synth;
pub mod tokenizer;
