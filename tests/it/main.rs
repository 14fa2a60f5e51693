//! The integration suite: one binary, one module per verb or concern, driving the
//! real `gse` binary and comparing with independent references (numpy, byte-level
//! safetensors builders in `common`).
mod common;

mod adapter_rules;
mod budget;
mod digests;
mod extract;
mod forward;
mod hostile;
mod hub;
mod hub_cache;
mod import;
mod init;
mod inputs;
mod kinds;
mod layers;
mod merge;
mod moe;
mod no_base;
mod original;
mod page_cache;
mod pissa;
mod plan;
mod reading;
mod readme;
mod reliability;
mod report;
mod serve;
mod shard;
mod snapshots;
mod staging;
mod synth;
mod torch;
mod train;
mod verify;
mod vllm;
mod wheel;
mod writers;
