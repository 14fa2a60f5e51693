//! The integration suite: one binary, one module per verb or concern, driving the
//! real `gse` binary and comparing with independent references (numpy, byte-level
//! safetensors builders in `common`).
mod common;

mod budget;
mod digests;
mod forward;
mod foundation;
mod init;
mod layers;
mod merge;
mod torch;
mod train;
mod verify;
