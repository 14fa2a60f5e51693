//! What the user typed: the clap definitions of every verb (doc comments are the
//! help text). Commands in `crate::commands` resolve these into plans; nothing here
//! computes anything.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

#[derive(Debug, Parser)]
#[command(name = "gse", version, about = "Offline, verified VLA-GSE initialization and checkpoint surgery", long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    #[command(flatten)]
    pub global: GlobalArgs,
}

#[derive(Debug, Args, Clone)]
pub struct GlobalArgs {
    /// Print nothing but the requested data and errors
    #[arg(short, long, global = true)]
    pub quiet: bool,
    /// Print more about what is being done
    #[arg(short, long, global = true)]
    pub verbose: bool,
    /// Worker threads (default: the number of CPUs); outputs do not depend on it
    #[arg(long, global = true, value_name = "N")]
    pub threads: Option<usize>,
    /// Seed of every random draw (mixed with each tensor's name)
    #[arg(long, global = true, default_value_t = 0, value_name = "S")]
    pub seed: u64,
    /// Never show a progress bar
    #[arg(long, global = true)]
    pub no_progress: bool,
    /// Format of reports on stdout
    #[arg(long, global = true, value_enum, default_value_t = OutputFormat::Text)]
    pub output_format: OutputFormat,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OutputFormat {
    Text,
    Json,
}

/// A checkpoint on the command line.
#[derive(Debug, Args, Clone)]
pub struct ModelArgs {
    /// Model directory, `.safetensors` file, or hub id (`org/name`) in the local Hugging Face cache
    #[arg(value_name = "MODEL")]
    pub model: String,
    /// Revision of a hub id (branch, tag or commit) in the local cache
    #[arg(long, value_name = "REV")]
    pub revision: Option<String>,
}

/// Which weights get experts.
#[derive(Debug, Args, Clone)]
pub struct TargetArgs {
    /// Total rank r per target (G·r_g + E·d); weights with min(out, in) < r are skipped
    #[arg(long, default_value_t = 16, value_name = "R")]
    pub rank: usize,
    /// Keep only modules whose path matches REGEX (repeatable)
    #[arg(long = "target", value_name = "REGEX")]
    pub targets: Vec<String>,
    /// Drop modules whose path matches REGEX (repeatable)
    #[arg(long = "exclude", value_name = "REGEX")]
    pub excludes: Vec<String>,
}

/// The expert layout: r = G·r_g + E·d.
#[derive(Debug, Args, Clone)]
pub struct ExpertArgs {
    /// Total number of experts, generalized plus specialized
    #[arg(long, default_value_t = 8, value_name = "N")]
    pub experts: usize,
    /// Number of generalized (always-on) experts G
    #[arg(long, default_value_t = 1, value_name = "G")]
    pub generalized: usize,
    /// Specialized experts routed per token
    #[arg(long, default_value_t = 2, value_name = "K")]
    pub top_k: usize,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// List a checkpoint's tensors, shards, parameter totals and target plan
    Inspect(InspectArgs),
    /// Build a Qwen3-VL checkpoint with real tensor names and shapes and generated weights
    Synth(SynthArgs),
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    #[command(flatten)]
    pub targets: TargetArgs,
    /// In text output, list every tensor instead of folding layer indices
    #[arg(long)]
    pub all_tensors: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScaleArg {
    Tiny,
    Full,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FloatDtypeArg {
    Bf16,
    F16,
    F32,
}

impl From<FloatDtypeArg> for crate::dtype::FloatDtype {
    fn from(d: FloatDtypeArg) -> Self {
        match d {
            FloatDtypeArg::Bf16 => crate::dtype::FloatDtype::Bf16,
            FloatDtypeArg::F16 => crate::dtype::FloatDtype::F16,
            FloatDtypeArg::F32 => crate::dtype::FloatDtype::F32,
        }
    }
}

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// A built-in config: qwen3-vl-2b, qwen3-vl-4b, qwen3-vl-8b, qwen3-vl-32b, qwen3-vl-30b-a3b
    #[arg(
        long,
        value_name = "NAME",
        conflicts_with = "config",
        default_value = "qwen3-vl-4b"
    )]
    pub model: String,
    /// A Qwen3-VL config.json (model_type qwen3_vl or qwen3_vl_moe) instead of a built-in one
    #[arg(long, value_name = "CONFIG.json")]
    pub config: Option<PathBuf>,
    /// Output directory (created; must not exist unless empty or --force)
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// tiny: same names and structure, few MB; full: the config's real sizes
    #[arg(long, value_enum, default_value_t = ScaleArg::Tiny)]
    pub scale: ScaleArg,
    /// Storage dtype of every tensor
    #[arg(long, value_enum, default_value_t = FloatDtypeArg::Bf16)]
    pub dtype: FloatDtypeArg,
    /// Number of shard files (1 writes model.safetensors without an index)
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub shards: usize,
    /// Replace an existing output directory
    #[arg(long)]
    pub force: bool,
}
