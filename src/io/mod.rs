//! Bytes on disk: float dtypes and their exact conversions, reading checkpoints
//! (memory-mapped safetensors, shards, the Hugging Face cache) and writing them
//! (streaming safetensors writers over [`sink::Sink`], which bypasses the page
//! cache, staged output directories, their locks and the signal-time cleanup). Every input file is opened through [`file::open_regular`].
pub mod checkpoint;
pub mod dtype;
pub mod file;
pub mod guard;
pub mod hub;
pub mod index;
pub mod lock;
pub mod pages;
pub mod sink;
pub mod staging;
pub mod writer;

/// The tensors a plan is made from: name, dtype, shape. Checkpoints and
/// config-derived layouts both provide it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorMeta {
    pub name: String,
    pub dtype: safetensors::Dtype,
    pub shape: Vec<usize>,
}

impl TensorMeta {
    pub fn numel(&self) -> u64 {
        self.shape.iter().map(|&d| d as u64).product()
    }
}
