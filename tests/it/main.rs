//! The integration suite: one binary, one module per verb or concern, driving the
//! real `gse` binary and comparing with independent references (numpy, byte-level
//! safetensors builders in `common`).
mod common;

mod adapter_rules;
mod budget;
mod digests;
mod forward;
mod foundation;
mod hostile;
mod hub;
mod init;
mod layers;
mod merge;
mod moe;
mod no_base;
mod page_cache;
mod reliability;
mod shard;
mod staging;
mod torch;
mod train;
mod verify;
