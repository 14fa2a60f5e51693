//! What the user typed: the clap definitions of every verb (doc comments are the
//! help text). Ranges and flag dependencies are checked here by clap (exit 2);
//! [`super::settings`] resolves the rest. Nothing here computes anything.

use std::path::PathBuf;

use clap::builder::RangedU64ValueParser;
use clap::{Args, Parser, Subcommand, ValueEnum};

/// A count that must be at least 1.
fn positive() -> RangedU64ValueParser<usize> {
    RangedU64ValueParser::<usize>::new().range(1..)
}

#[derive(Debug, Parser)]
#[command(name = "gse", version, about = "Offline, verified VLA-GSE initialization and checkpoint surgery", long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    #[command(flatten)]
    pub global: GlobalArgs,
}

/// The flags of every verb, shown under their own heading after each verb's own.
#[derive(Debug, Args, Clone)]
#[command(next_help_heading = "Global options")]
pub struct GlobalArgs {
    /// Print nothing but the requested data and errors
    #[arg(short, long, global = true)]
    pub quiet: bool,
    /// Print more about what is being done
    #[arg(short, long, global = true)]
    pub verbose: bool,
    /// Worker threads (default: the number of CPUs); outputs do not depend on it
    #[arg(long, global = true, value_name = "N", value_parser = positive())]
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
    /// Widest vector instructions gse's own loops may use (default: the widest the CPU has; the SVD's block products keep AVX2 under `baseline`); outputs do not depend on it
    #[arg(long, global = true, value_enum, value_name = "LEVEL")]
    pub simd: Option<Simd>,
}

/// `--simd`: a ceiling on [`crate::util::simd::Level`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Simd {
    Baseline,
    Avx2,
    Avx512,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OutputFormat {
    Text,
    Json,
}

/// A checkpoint on the command line.
#[derive(Debug, Args, Clone)]
pub struct ModelArgs {
    /// Model directory, `.safetensors` file, or hub id (`org/name`): from the local Hugging Face cache, downloaded into it when missing
    #[arg(value_name = "MODEL")]
    pub model: String,
    /// Revision of a hub id (branch, tag or commit)
    #[arg(long, value_name = "REV")]
    pub revision: Option<String>,
    /// Never use the network: a hub id must be in the local cache (as HF_HUB_OFFLINE=1)
    #[arg(long)]
    pub offline: bool,
}

/// Which weights get experts.
#[derive(Debug, Args, Clone)]
pub struct TargetArgs {
    /// Total rank r per target (G·r_g + E·d); weights with min(out, in) < r are skipped
    #[arg(long, default_value_t = 16, value_name = "R", value_parser = positive())]
    pub rank: usize,
    /// Keep only modules whose path matches REGEX (repeatable)
    #[arg(long = "target", value_name = "REGEX")]
    pub targets: Vec<String>,
    /// Drop modules whose path matches REGEX (repeatable)
    #[arg(long = "exclude", value_name = "REGEX")]
    pub excludes: Vec<String>,
    /// Also adapt MoE routers (`mlp.gate`), which PEFT's all-linear leaves out (in
    /// transformers 5.x they are not nn.Linear; a LoRA export skips them)
    #[arg(long)]
    pub include_routers: bool,
    /// Also adapt every expert of the fused MoE expert tensors (`mlp.experts.gate_up_proj`,
    /// `mlp.experts.down_proj`): each expert's matrix is a target `….experts.<proj>.<e>`
    #[arg(long)]
    pub moe_experts: bool,
}

/// The expert layout: r = G·r_g + E·d.
#[derive(Debug, Args, Clone)]
pub struct ExpertArgs {
    /// Total number of experts, generalized plus specialized
    #[arg(long, default_value_t = 8, value_name = "N", value_parser = positive())]
    pub experts: usize,
    /// Number of generalized (always-on) experts G
    #[arg(long, default_value_t = 1, value_name = "G")]
    pub generalized: usize,
    /// Specialized experts routed per token (default 2; none without specialized experts)
    #[arg(long, value_name = "K")]
    pub top_k: Option<usize>,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// List a checkpoint's tensors, files, parameter totals and target plan
    Inspect(InspectArgs),
    /// Build a checkpoint of a known model family with real tensor names and shapes and generated weights
    Synth(SynthArgs),
    /// Report parameter budgets from a checkpoint or a config.json (a CI gate with --max-trainable-percent)
    Budget(BudgetArgs),
    /// Initialize GSE experts from a truncated SVD of every target and write the adjusted backbone
    Init(InitArgs),
    /// Check an adapter directory against its original checkpoint numerically (exit 1 on a violation)
    Verify(VerifyArgs),
    /// Fold the experts back into a dense checkpoint (`--to-lora R`: `gse export --format peft-lora`)
    Merge(MergeArgs),
    /// Write an adapter in another format, one of the `--format` values (a dense checkpoint, a PEFT LoRA adapter, …)
    Export(ExportArgs),
    /// Replay a serving runtime's loading of a PEFT LoRA adapter: list every tensor it would ignore or refuse (exit 1 if any)
    Check(CheckArgs),
    /// Assemble the parts of a split `gse init --part I/N` or `gse extract --part I/N` into one directory
    Join(JoinArgs),
    /// Read a trained checkpoint of another format (the public VLA-GSE code's) back into a gse adapter directory
    Import(ImportArgs),
    /// Run one target's GSE layer on a batch of inputs and write golden vectors
    Forward(ForwardArgs),
    /// Extract a PEFT LoRA adapter from a base model and its full fine-tune (ΔW's certified truncated SVD)
    Extract(ExtractArgs),
    /// Write one self-contained HTML page of an adapter: spectra, expert energy, scales, certificates, timings, routing
    Report(ReportArgs),
    /// Reference training run of GSE and baselines on a synthetic multi-skill task
    Train(TrainArgs),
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

impl ExpertArgs {
    /// `--top-k`, or its default of 2.
    pub fn top_k(&self) -> usize {
        self.top_k.unwrap_or(2)
    }
}

impl From<FloatDtypeArg> for crate::io::dtype::FloatDtype {
    fn from(d: FloatDtypeArg) -> Self {
        match d {
            FloatDtypeArg::Bf16 => crate::io::dtype::FloatDtype::Bf16,
            FloatDtypeArg::F16 => crate::io::dtype::FloatDtype::F16,
            FloatDtypeArg::F32 => crate::io::dtype::FloatDtype::F32,
        }
    }
}

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// A built-in config: the name of a size of a family file (`gse synth --model x` lists them)
    #[arg(
        long,
        value_name = "NAME",
        conflicts_with = "config",
        default_value = crate::model::family::DEFAULT_SIZE
    )]
    pub model: String,
    /// A config.json of a known family (by its model_type) instead of a built-in one
    #[arg(long, value_name = "CONFIG.json")]
    pub config: Option<PathBuf>,
    /// Output directory (created; must not exist unless empty or --force)
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// tiny: same names and structure, few MB; full: the config's real sizes (default: tiny, but full for a built-in size that is already small, such as qwen3-vl-vllm-tiny)
    #[arg(long, value_enum)]
    pub scale: Option<ScaleArg>,
    /// Storage dtype of every tensor
    #[arg(long, value_enum, default_value_t = FloatDtypeArg::Bf16)]
    pub dtype: FloatDtypeArg,
    /// Number of checkpoint files (1 writes model.safetensors without an index)
    #[arg(long = "files", default_value_t = 1, value_name = "N", value_parser = positive(), alias = "shards")]
    pub shards: usize,
    /// Replace an existing output directory
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ActionHeadArg {
    None,
    Oft,
}

#[derive(Debug, Args)]
pub struct BudgetArgs {
    /// Checkpoint (directory, file or hub id) or a config.json of a known family
    #[arg(value_name = "MODEL|CONFIG.json")]
    pub model: String,
    /// Revision of a hub id (branch, tag or commit)
    #[arg(long, value_name = "REV")]
    pub revision: Option<String>,
    /// Never use the network: a hub id must be in the local cache (as HF_HUB_OFFLINE=1)
    #[arg(long)]
    pub offline: bool,
    #[command(flatten)]
    pub targets: TargetArgs,
    #[command(flatten)]
    pub experts: ExpertArgs,
    /// Count an OpenVLA-OFT MLP action head as trainable
    #[arg(long, value_enum, default_value_t = ActionHeadArg::None)]
    pub action_head: ActionHeadArg,
    /// Action dimension of the head
    #[arg(long, default_value_t = 7, value_name = "A", value_parser = positive())]
    pub action_dim: usize,
    /// Exit 1 when trainable parameters exceed X percent of all parameters
    #[arg(long, value_name = "X")]
    pub max_trainable_percent: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ConventionArg {
    Paper,
    Reference,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ScalingArg {
    TraceInverse,
    Constant,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Generalized and specialized experts (VLA-GSE)
    Gse,
    /// PEFT's `init_lora_weights="pissa"`
    Pissa,
    /// PEFT's `init_lora_weights="olora"`
    Olora,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SvdArg {
    Truncated,
    Exact,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AdapterDtypeArg {
    F32,
    Bf16,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BaseDtypeArg {
    Same,
    F32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AblationArg {
    /// B Gaussian, A zero (LoRA-style), W0 untouched
    NoSvd,
    /// The generalized expert becomes one more specialized expert
    NoGeneralized,
    /// All experts generalized (always on)
    NoSpecialized,
}

#[derive(Debug, Args)]
pub struct InitArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Output directory: adapter_config.json, adapter_model.safetensors, base/, init_report.json
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    #[command(flatten)]
    pub targets: TargetArgs,
    #[command(flatten)]
    pub experts: ExpertArgs,
    /// paper: the paper's scales and E[W_eq] = W0; reference: the public PyTorch code's defaults
    #[arg(long, value_enum, default_value_t = ConventionArg::Paper)]
    pub convention: ConventionArg,
    /// Scale s_g of every generalized expert (paper convention)
    #[arg(long, default_value_t = 2.0, value_name = "S")]
    pub s_g: f64,
    /// Base s_base of the specialized scales (paper convention)
    #[arg(long, default_value_t = 2.0, value_name = "S")]
    pub s_base: f64,
    /// Specialized scales: trace-inverse gradient balancing (Theorem 1) or constant s_base
    #[arg(long, value_enum, default_value_t = ScalingArg::TraceInverse)]
    pub specialized_scaling: ScalingArg,
    /// Router init std (default: the config's initializer_range, else 0.02)
    #[arg(long, value_name = "X")]
    pub router_std: Option<f64>,
    /// Reference convention only: replace the specialized sqrt(3ηn/r) scales by the trace-inverse rule
    #[arg(long)]
    pub gradient_scale_balancing: bool,
    /// Truncated (certified Krylov) or exact (dense f64) SVD
    #[arg(long, value_enum, default_value_t = SvdArg::Truncated)]
    pub svd: SvdArg,
    /// Certificate tolerance: residuals of every triplet relative to σ₁
    #[arg(long, default_value_t = 1e-5, value_name = "T")]
    pub svd_tol: f64,
    /// Storage dtype of the expert factors and router
    #[arg(long, value_enum, default_value_t = AdapterDtypeArg::F32)]
    pub adapter_dtype: AdapterDtypeArg,
    /// Storage dtype of the adjusted backbone W̃0: the input's, or f32
    #[arg(long, value_enum, default_value_t = BaseDtypeArg::Same)]
    pub base_dtype: BaseDtypeArg,
    /// One of the paper's ablations
    #[arg(long, value_enum, value_name = "ABLATION")]
    pub ablation: Option<AblationArg>,
    /// Initialize only part I of N of the work (0-based; `env/N` takes I from a
    /// Kubernetes Indexed Job or a SLURM array; N at most the number of targets) into a
    /// part directory that `gse join` assembles
    #[arg(long = "part", value_name = "I/N", alias = "shard")]
    pub shard: Option<String>,
    /// What to initialize: GSE experts, or a plain PEFT LoRA adapter by PiSSA (the top-R
    /// singular triplets) or OLoRA (the leading R columns of a QR), with `base/` the
    /// residual `W − (α/R)·B·A` (formats/pissa.md)
    #[arg(long, value_enum, default_value_t = MethodArg::Gse)]
    pub method: MethodArg,
    /// LoRA α of `--method pissa|olora`: the scaling is α/R (default R, scaling 1)
    #[arg(long, value_name = "A")]
    pub alpha: Option<f64>,
    /// Write the adapter without `base/`: `adapter_config.json` records MODEL (hub id or
    /// absolute path) and a hash of each tensor, and verify, merge, export and gse_torch
    /// rebuild W̃0 from it, byte for byte as init would have written it
    #[arg(long)]
    pub no_base: bool,
    /// Replace an existing output directory
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct VerifyArgs {
    /// Adapter directory written by `gse init` or `gse train`
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// The original checkpoint the adapter was made from
    #[arg(long, value_name = "MODEL", alias = "base-model")]
    pub original: String,
    /// Revision of a hub id (branch, tag or commit)
    #[arg(long, value_name = "REV")]
    pub revision: Option<String>,
    /// Never use the network: a hub id must be in the local cache (as HF_HUB_OFFLINE=1)
    #[arg(long)]
    pub offline: bool,
    /// Treat the reference convention's expected-weight gap as a failure
    #[arg(long)]
    pub strict: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RoutingArg {
    /// Every specialized expert weighted 1/E: the expected equivalent weight
    Uniform,
    /// Per-target expert weights from --stats FILE
    Stats,
    /// Generalized experts only
    GeneralizedOnly,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MergeDtypeArg {
    Same,
    F32,
    Bf16,
}

#[derive(Debug, Args)]
pub struct MergeArgs {
    /// Adapter directory written by `gse init` or `gse train`
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// Output directory (a complete checkpoint, or a PEFT LoRA adapter with --to-lora)
    #[arg(long, value_name = "OUT")]
    pub out: PathBuf,
    /// How the routed experts are weighted when folded
    #[arg(long, value_enum, default_value_t = RoutingArg::Uniform)]
    pub routing: RoutingArg,
    /// Routing statistics (JSON: module path → E weights summing to 1) for --routing stats
    #[arg(long, value_name = "FILE", required_if_eq("routing", "stats"))]
    pub stats: Option<PathBuf>,
    /// Storage dtype of the merged checkpoint (same: the targets' dtype in DIR/base, a wider W̃0 rounded to the dtype config.json declares; f32/bf16: every float tensor, config.json updated)
    #[arg(long, value_enum, default_value_t = MergeDtypeArg::Same, conflicts_with = "to_lora")]
    pub dtype: MergeDtypeArg,
    /// Export ΔW (the experts' change since init, rank ≤ 2r) as a PEFT LoRA adapter of this rank on the original model
    /// (the same as `gse export --format peft-lora --rank RANK`)
    #[arg(long, value_name = "RANK", value_parser = positive())]
    pub to_lora: Option<usize>,
    /// The original checkpoint (default: `base_model` of adapter_config.json)
    #[arg(long, value_name = "MODEL", requires = "to_lora", alias = "base-model")]
    pub original: Option<String>,
    /// Initial factors for the LoRA export's ΔW (a `gse init` directory; default: the
    /// trained directory's init_adapter_model.safetensors, or the adapter's own at init)
    #[arg(long, value_name = "INIT", requires = "to_lora")]
    pub init: Option<PathBuf>,
    /// `base_model_name_or_path` written into the LoRA adapter_config.json (default:
    /// the hub id when the original model was one, else its absolute path)
    #[arg(long, value_name = "NAME", requires = "to_lora")]
    pub base_model_name: Option<String>,
    /// Replace an existing output directory
    #[arg(long)]
    pub force: bool,
}

/// The `--format` values of `gse export`: the names of `crate::export::FORMATS`,
/// each with its one-line help.
fn runtimes() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(
        crate::serve::RUNTIMES
            .iter()
            .map(|r| clap::builder::PossibleValue::new(r.name).help(r.release)),
    )
}

fn export_formats() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(
        crate::export::FORMATS
            .iter()
            .map(|f| clap::builder::PossibleValue::new(f.name()).help(f.about())),
    )
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ImportFormatArg {
    /// A safetensors state dict in the public VLA-GSE code's layout (formats/vla-gse.md)
    VlaGse,
}

#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The trained checkpoint (safetensors; convert a `.pt` with `gse_torch.vla_gse.pt_to_safetensors`)
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    /// Input format
    #[arg(long, value_enum, value_name = "FORMAT")]
    pub format: ImportFormatArg,
    /// The `gse init` directory the training started from (config, key layout, base/)
    #[arg(long, value_name = "ADAPTER")]
    pub init: PathBuf,
    /// Key prefix before the module paths (default `model.`, as `get_gse_model` names them;
    /// the VLA training checkpoints use `qwen_vl_interface.model.`)
    #[arg(long, value_name = "P", default_value = "model.")]
    pub prefix: String,
    /// Output adapter directory
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Replace an existing output directory
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Adapter directory written by `gse init` or `gse train`
    #[arg(value_name = "ADAPTER")]
    pub dir: PathBuf,
    /// Output format
    #[arg(long, value_name = "FORMAT", value_parser = export_formats())]
    pub format: String,
    /// Output directory (or file, for a format that writes one file)
    #[arg(long, value_name = "OUT")]
    pub out: PathBuf,
    /// LoRA rank R (peft-lora)
    #[arg(long, value_name = "R", value_parser = positive())]
    pub rank: Option<usize>,
    /// How the routed experts are weighted when folded
    #[arg(long, value_enum, default_value_t = RoutingArg::Uniform)]
    pub routing: RoutingArg,
    /// Routing statistics (JSON: module path → E weights summing to 1) for --routing stats
    #[arg(long, value_name = "FILE", required_if_eq("routing", "stats"))]
    pub stats: Option<PathBuf>,
    /// Storage dtype of the merged target weights (dense; default: same)
    #[arg(long, value_enum)]
    pub dtype: Option<MergeDtypeArg>,
    /// The original checkpoint (default: the one adapter_config.json records); an
    /// adapter-only directory's backbone is rebuilt from it
    #[arg(long, value_name = "MODEL", alias = "base-model")]
    pub original: Option<String>,
    /// Initial factors for the LoRA export's ΔW (a `gse init` directory; default: the
    /// trained directory's init_adapter_model.safetensors, or the adapter's own at init)
    #[arg(long, value_name = "INIT")]
    pub init: Option<PathBuf>,
    /// `base_model_name_or_path` written into the LoRA adapter_config.json (default:
    /// the hub id when the original model was one, else its absolute path)
    #[arg(long, value_name = "NAME")]
    pub base_model_name: Option<String>,
    /// Key prefix before the module paths (vla-gse; default `model.`, as `get_gse_model` names them)
    #[arg(long, value_name = "P")]
    pub prefix: Option<String>,
    /// Targets to keep, by module kind (peft-lora; comma-separated kinds or kind
    /// prefixes as `gse budget` names them, `language` for `text`, `all`; default all):
    /// `--modules language` leaves the vision tower out
    #[arg(long, value_name = "KINDS", value_delimiter = ',')]
    pub modules: Option<Vec<String>>,
    /// Write for a serving runtime (peft-lora): only targets it applies, named as it maps
    /// them, the others named on stderr; prints the server options the adapter needs
    #[arg(long = "for", value_name = "RUNTIME", value_parser = runtimes())]
    pub runtime: Option<String>,
    /// Replace an existing output that gse wrote
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// A PEFT LoRA adapter directory (adapter_config.json, adapter_model.safetensors)
    #[arg(value_name = "ADAPTER")]
    pub dir: PathBuf,
    /// The serving runtime whose loading is replayed
    #[arg(long = "for", value_name = "RUNTIME", value_parser = runtimes(), default_value = "vllm")]
    pub runtime: String,
    /// The model it is served on: a checkpoint directory or file, a hub id, or its
    /// config.json (default: the adapter's base_model_name_or_path)
    #[arg(long, value_name = "MODEL")]
    pub model: Option<String>,
    /// The server runs with tower and connector LoRA enabled (vLLM:
    /// --enable-tower-connector-lora)
    #[arg(long, conflicts_with = "language_model_only")]
    pub tower_connector_lora: bool,
    /// The server builds the language model only (vLLM: --language-model-only)
    #[arg(long)]
    pub language_model_only: bool,
    /// The server's --max-lora-rank (default: the smallest that holds the adapter)
    #[arg(long, value_name = "N", value_parser = positive())]
    pub max_lora_rank: Option<usize>,
    /// Revision of a hub id (branch, tag or commit)
    #[arg(long, value_name = "REV")]
    pub revision: Option<String>,
    /// Never use the network: a hub id must be in the local cache (as HF_HUB_OFFLINE=1)
    #[arg(long)]
    pub offline: bool,
}

#[derive(Debug, Args)]
pub struct JoinArgs {
    /// The part directories (one per `gse init --part I/N`), in any order
    #[arg(value_name = "PART", required = true)]
    pub parts: Vec<PathBuf>,
    /// Output directory: exactly what one `gse init` or `gse extract` run writes
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Replace an existing output directory
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct ForwardArgs {
    /// Adapter directory written by `gse init` or `gse train`
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// Module path P of the target (`P.weight`)
    #[arg(long, value_name = "P")]
    pub module: String,
    /// safetensors file holding one f32 tensor [..., n] (any leading dimensions, as nn.Linear)
    #[arg(long, value_name = "X.safetensors")]
    pub input: PathBuf,
    /// Output safetensors file (y, topk_indices, topk_weights, f, P, l_bal)
    #[arg(long, value_name = "Y.safetensors")]
    pub out: PathBuf,
    /// Replace an existing output file
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
#[command(group = clap::ArgGroup::new("how").required(true).args(["rank", "energy"]))]
pub struct ExtractArgs {
    /// The base model (directory, `.safetensors` file or hub id)
    #[arg(value_name = "BASE")]
    pub base: String,
    /// Its full fine-tune: the same tensors, shapes and dtypes
    #[arg(value_name = "TUNED")]
    pub tuned: String,
    /// Output directory: a PEFT LoRA adapter (adapter_config.json, adapter_model.safetensors)
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// LoRA rank R of every target (less where ΔW's spectrum ends first)
    #[arg(long, value_name = "R", value_parser = positive())]
    pub rank: Option<usize>,
    /// Per target, the fewest triplets holding this share of ‖ΔW‖²_F (0 < E ≤ 1)
    #[arg(long, value_name = "E")]
    pub energy: Option<f64>,
    /// With --energy: at most this rank per target
    #[arg(long, value_name = "R", requires = "energy", value_parser = positive())]
    pub max_rank: Option<usize>,
    /// Keep only modules whose path matches REGEX (repeatable; default all-linear)
    #[arg(long = "target", value_name = "REGEX")]
    pub targets: Vec<String>,
    /// Drop modules whose path matches REGEX (repeatable)
    #[arg(long = "exclude", value_name = "REGEX")]
    pub excludes: Vec<String>,
    /// Also extract the fused MoE expert tensors (PEFT `target_parameters`)
    #[arg(long)]
    pub moe_experts: bool,
    /// Carry the modules of changed tensors that are no target (norms, embeddings) whole
    /// from TUNED (PEFT `modules_to_save`); without it they are listed and left out
    #[arg(long)]
    pub modules_to_save: bool,
    /// Extract only part I of N of the targets (0-based; `env/N` takes I from a
    /// Kubernetes Indexed Job or a SLURM array; N at most the number of targets) into a
    /// part directory that `gse join` assembles
    #[arg(long = "part", value_name = "I/N", alias = "shard")]
    pub shard: Option<String>,
    /// Truncated (certified Krylov) or exact (dense f64) SVD
    #[arg(long, value_enum, default_value_t = SvdArg::Truncated)]
    pub svd: SvdArg,
    /// Certificate tolerance: residuals of every triplet relative to σ₁
    #[arg(long, default_value_t = 1e-5, value_name = "T")]
    pub svd_tol: f64,
    /// `base_model_name_or_path` written into adapter_config.json (default: the hub id
    /// when BASE was one, else its absolute path)
    #[arg(long, value_name = "NAME")]
    pub base_model_name: Option<String>,
    /// Never use the network: hub ids must be in the local cache (as HF_HUB_OFFLINE=1)
    #[arg(long)]
    pub offline: bool,
    /// Replace an existing output directory that gse wrote
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Adapter directory written by `gse init`, `gse join`, `gse import` or gse_torch
    #[arg(value_name = "ADAPTER")]
    pub dir: PathBuf,
    /// Output HTML file (self-contained: no network needed to view it)
    #[arg(long, value_name = "FILE.html")]
    pub out: PathBuf,
    /// Replace an existing report that gse wrote
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Checkpoint to take the MLP blocks from (default: a synthesized tiny Qwen3-VL-4B, f32, written to OUT/model)
    #[arg(long, value_name = "MODEL")]
    pub model: Option<String>,
    /// Revision of a hub id (branch, tag or commit)
    #[arg(long, value_name = "REV")]
    pub revision: Option<String>,
    /// Never use the network: a hub id must be in the local cache (as HF_HUB_OFFLINE=1)
    #[arg(long)]
    pub offline: bool,
    /// Output directory: log, plot, data set, trained adapters, routing stats
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Variants to run (repeatable; default: all but head-only): gse, lora, pissa, lora-moe, no-svd, no-generalized, no-specialized, constant-scaling, alpha-0, head-only (a control without adapters)
    #[arg(long = "variant", value_name = "NAME")]
    pub variants: Vec<String>,
    /// Number of text MLP blocks in the model (the first K layers)
    #[arg(long, default_value_t = 2, value_name = "K", value_parser = positive())]
    pub blocks: usize,
    /// Total rank r per target of GSE (G·r_g + E·d); every variant is matched to its budget
    #[arg(long, default_value_t = 16, value_name = "R")]
    pub rank: usize,
    #[command(flatten)]
    pub experts: ExpertArgs,
    /// Training steps per variant
    #[arg(long, default_value_t = 2000, value_name = "N", value_parser = positive())]
    pub steps: usize,
    /// Samples per training batch
    #[arg(long, default_value_t = 64, value_name = "B", value_parser = positive())]
    pub batch_size: usize,
    /// Peak learning rate of the adapters and routers (the paper: 1e-5 over a long run)
    #[arg(long, default_value_t = 1e-3, value_name = "LR")]
    pub lr_adapter: f64,
    /// Peak learning rate of the action head (the paper: 1e-4 over a long run)
    #[arg(long, default_value_t = 1e-3, value_name = "LR")]
    pub lr_head: f64,
    /// Weight α of the load-balancing loss Σ L_bal
    #[arg(long, default_value_t = 0.01, value_name = "A")]
    pub alpha: f64,
    /// Evaluate on the held-out split every N steps
    #[arg(long, default_value_t = 25, value_name = "N", value_parser = positive())]
    pub eval_every: usize,
    /// Skills (input clusters) of the synthetic task
    #[arg(long, default_value_t = 4, value_name = "C", value_parser = positive())]
    pub skills: usize,
    /// Training samples
    #[arg(long, default_value_t = 16384, value_name = "N", value_parser = positive())]
    pub train_samples: usize,
    /// Held-out samples
    #[arg(long, default_value_t = 1024, value_name = "N", value_parser = positive())]
    pub heldout_samples: usize,
    /// Measure Theorem 1 instead of training: per-expert gradient norms at init under trace-inverse and constant scaling
    #[arg(long)]
    pub probe_gradients: bool,
    /// Batches the gradient probe averages over
    #[arg(long, default_value_t = 16, value_name = "N", value_parser = positive())]
    pub probe_batches: usize,
    /// Replace an existing output directory
    #[arg(long)]
    pub force: bool,
}
