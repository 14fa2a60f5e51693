//! Flags resolved into settings, in one place (as uv's `settings.rs` and ripgrep's
//! `hiargs`): every verb hands its clap arguments here and gets back the plain values
//! the library takes ([`Context`], [`AdapterSpec`], [`Routing`], …), with the checks
//! that need more than one flag or the model's config. What clap can check (ranges,
//! flags that require or exclude each other) is declared in [`super::args`].

use std::path::Path;

use crate::cli::{
    AblationArg, AdapterDtypeArg, BaseDtypeArg, ConventionArg, ExportArgs, GlobalArgs, InitArgs,
    MergeArgs, MergeDtypeArg, OutputFormat, RoutingArg, ScalingArg, Simd, SvdArg, TrainArgs,
};
use crate::error::{Error, Result};
use crate::export::{Format, Options as ExportOptions};
use crate::gse::adapter::{AdapterConfig, AdapterSpec, Convention, Init, SpecializedScaling};
use crate::gse::layout::ExpertLayout;
use crate::gse::routing::{Routing, RoutingStats};
use crate::io::dtype::FloatDtype;
use crate::lab;
use crate::svd::{SvdMethod, SvdOptions};
use crate::util::progress::Reporter;

/// Settings every verb shares, resolved from the global flags.
#[derive(Debug, Clone, Copy)]
pub struct Context {
    pub threads: usize,
    pub seed: u64,
    pub json: bool,
    pub reporter: Reporter,
}

impl Context {
    pub fn from_global(g: &GlobalArgs) -> Self {
        let json = g.output_format == OutputFormat::Json;
        if let Some(s) = g.simd {
            use crate::util::simd::{set_ceiling, Level};
            set_ceiling(match s {
                Simd::Baseline => Level::Baseline,
                Simd::Avx2 => Level::Avx2,
                Simd::Avx512 => Level::Avx512,
            });
        }
        let threads = g.threads.unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        });
        Context {
            threads,
            seed: g.seed,
            json,
            reporter: Reporter::new(g.quiet, g.verbose, g.no_progress, json),
        }
    }
}

impl Context {
    /// How a hub id on the command line is opened: `--revision`, `--offline`, and
    /// progress bars as the global flags say.
    pub fn hub(&self, revision: Option<&str>, offline: bool) -> crate::io::hub::Options {
        crate::io::hub::Options {
            revision: revision.map(str::to_string),
            offline,
            reporter: self.reporter,
        }
    }
}

/// The expert layout of `gse init`'s flags, ablations applied (`no-generalized`: every
/// expert specialized; `no-specialized`: every expert generalized, nothing routed).
pub fn init_layout(args: &InitArgs) -> Result<ExpertLayout> {
    let generalized = match args.ablation {
        Some(AblationArg::NoGeneralized) => 0,
        Some(AblationArg::NoSpecialized) => args.experts.experts,
        _ => args.experts.generalized,
    };
    let top_k = if generalized == args.experts.experts {
        0
    } else {
        args.experts.top_k
    };
    ExpertLayout::new(args.targets.rank, args.experts.experts, generalized, top_k)
}

/// What `gse init`'s flags ask for, given the model's `config.json` (for the router's
/// default std, its `initializer_range`).
pub fn init_spec(
    args: &InitArgs,
    model_config: Option<&serde_json::Value>,
    seed: u64,
) -> Result<AdapterSpec> {
    let layout = init_layout(args)?;
    let initializer_range = match (args.router_std, model_config) {
        // `--router-std` wins: the config's value is not read.
        (None, Some(cfg)) => crate::model::config::initializer_range(cfg).map_err(|reason| {
            Error::Usage(format!(
                "the model's config.json: {reason}; pass `--router-std X` to set the router's init std"
            ))
        })?,
        _ => None,
    };
    let router_std = args.router_std.or(initializer_range).unwrap_or(0.02);
    // Values stored as f32 (the router, the scales) must be normal f32 numbers, and a
    // std beyond 1000 overflows the factors of the no-svd ablation long before use.
    if !(router_std.is_finite() && (0.0..=1e3).contains(&router_std)) {
        return Err(Error::Usage(format!(
            "`--router-std` {router_std} must be a finite number from 0 to 1000"
        )));
    }
    let normal = f64::from(f32::MIN_POSITIVE);
    for (flag, v) in [("--s-g", args.s_g), ("--s-base", args.s_base)] {
        if !(v.is_finite() && (normal..=1e30).contains(&v)) {
            return Err(Error::Usage(format!(
                "`{flag}` {v} must be a positive number from {normal:e} (the smallest normal f32) to 1e30"
            )));
        }
    }
    if !(args.svd_tol.is_finite() && args.svd_tol > 0.0 && args.svd_tol < 1.0) {
        return Err(Error::Usage(format!(
            "`--svd-tol` {} must be a number between 0 and 1 (relative to σ₁)",
            args.svd_tol
        )));
    }
    if args.gradient_scale_balancing && args.convention == ConventionArg::Paper {
        return Err(Error::Usage(
            "`--gradient-scale-balancing` applies to `--convention reference` only; the paper convention balances \
             with `--specialized-scaling trace-inverse` (its default)"
                .into(),
        ));
    }
    let convention = match args.convention {
        ConventionArg::Paper => Convention::Paper,
        ConventionArg::Reference => Convention::Reference,
    };
    let specialized_scaling = match (
        convention,
        args.specialized_scaling,
        args.gradient_scale_balancing,
    ) {
        // Without an SVD there is no spectrum to balance: the no-svd ablation's
        // specialized scales are the convention's constant ones.
        (Convention::Paper, _, _) if args.ablation == Some(AblationArg::NoSvd) => {
            SpecializedScaling::Constant
        }
        (Convention::Reference, _, _) if args.ablation == Some(AblationArg::NoSvd) => {
            SpecializedScaling::Sqrt3EtaNOverR
        }
        (Convention::Paper, ScalingArg::TraceInverse, _) => SpecializedScaling::TraceInverse,
        (Convention::Paper, ScalingArg::Constant, _) => SpecializedScaling::Constant,
        (Convention::Reference, _, true) => SpecializedScaling::TraceInverse,
        (Convention::Reference, _, false) => SpecializedScaling::Sqrt3EtaNOverR,
    };
    let method = match args.svd {
        SvdArg::Truncated => SvdMethod::Truncated,
        SvdArg::Exact => SvdMethod::Exact,
    };
    let spec = AdapterSpec {
        convention,
        init: if args.ablation == Some(AblationArg::NoSvd) {
            Init::NoSvd
        } else {
            Init::Svd
        },
        layout,
        s_g: args.s_g,
        s_base: args.s_base,
        specialized_scaling,
        router_std,
        adapter_dtype: match args.adapter_dtype {
            AdapterDtypeArg::F32 => FloatDtype::F32,
            AdapterDtypeArg::Bf16 => FloatDtype::Bf16,
        },
        base_dtype: (args.base_dtype == BaseDtypeArg::F32).then_some(FloatDtype::F32),
        svd: SvdOptions {
            method,
            tol: args.svd_tol,
            ..SvdOptions::default()
        },
        seed,
        base_model: args.model.model.clone(),
    };
    Ok(spec)
}

/// How `--routing` (and `--stats FILE`) weight the routed experts of `cfg`'s adapter.
pub fn routing(arg: RoutingArg, stats: Option<&Path>, cfg: &AdapterConfig) -> Result<Routing> {
    match (arg, stats) {
        (RoutingArg::Stats, Some(path)) => {
            if cfg.num_specialized_experts == 0 {
                return Err(Error::Usage(
                    "`--routing stats`: the adapter has no specialized experts to weight".into(),
                ));
            }
            Ok(Routing::Stats(RoutingStats::load(path, cfg)?))
        }
        (RoutingArg::Stats, None) => Err(Error::Usage(
            "`--routing stats` needs `--stats FILE` (module path → E routing weights)".into(),
        )),
        (_, Some(_)) => Err(Error::Usage(
            "`--stats FILE` is only read with `--routing stats`".into(),
        )),
        (RoutingArg::Uniform, None) => Ok(Routing::Uniform),
        (RoutingArg::GeneralizedOnly, None) => Ok(Routing::GeneralizedOnly),
    }
}

/// The storage dtype of merged target weights (`None`: each keeps its `DIR/base` dtype).
pub fn merge_dtype(arg: MergeDtypeArg) -> Option<FloatDtype> {
    match arg {
        MergeDtypeArg::Same => None,
        MergeDtypeArg::F32 => Some(FloatDtype::F32),
        MergeDtypeArg::Bf16 => Some(FloatDtype::Bf16),
    }
}

/// An export, from `gse export` or `gse merge` flags: the format (from the
/// registry, `crate::export::FORMATS`), its options, and how to weight routed experts.
#[derive(Clone, Debug)]
pub struct ExportRequest<'a> {
    pub dir: &'a Path,
    pub out: &'a Path,
    pub force: bool,
    pub format: &'static dyn Format,
    pub options: ExportOptions,
    pub routing: RoutingArg,
    pub stats: Option<&'a Path>,
}

/// The registered format `name` (clap has checked it is one).
fn format_named(name: &str) -> Result<&'static dyn Format> {
    crate::export::lookup(name).ok_or_else(|| {
        Error::Usage(format!(
            "unknown format `{name}` (known: {})",
            crate::export::FORMATS
                .iter()
                .map(|f| f.name())
                .collect::<Vec<_>>()
                .join(", ")
        ))
    })
}

impl<'a> ExportRequest<'a> {
    /// `gse merge`: the dense format, or `--to-lora R` as `--format peft-lora --rank R`.
    pub fn from_merge(a: &'a MergeArgs) -> Result<Self> {
        let name = if a.to_lora.is_some() {
            "peft-lora"
        } else {
            "dense"
        };
        Ok(ExportRequest {
            dir: &a.dir,
            out: &a.out,
            force: a.force,
            format: format_named(name)?,
            options: ExportOptions {
                rank: a.to_lora,
                dtype: merge_dtype(a.dtype),
                original: a.original.clone(),
                init: a.init.clone(),
                base_model_name: a.base_model_name.clone(),
                prefix: None,
            },
            routing: a.routing,
            stats: a.stats.as_deref(),
        })
    }

    /// `gse export --format F`.
    pub fn from_export(a: &'a ExportArgs) -> Result<Self> {
        Ok(ExportRequest {
            dir: &a.dir,
            out: &a.out,
            force: a.force,
            format: format_named(&a.format)?,
            options: ExportOptions {
                rank: a.rank,
                dtype: a.dtype.and_then(merge_dtype),
                original: a.original.clone(),
                init: a.init.clone(),
                base_model_name: a.base_model_name.clone(),
                prefix: a.prefix.clone(),
            },
            routing: a.routing,
            stats: a.stats.as_deref(),
        })
    }
}

fn positive(flag: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::Usage(format!(
            "`{flag}` {v} must be a positive number"
        )))
    }
}

/// The variants `gse train` runs (default: all but `head-only`) and the GSE layout
/// every variant's budget is matched to.
pub fn train_plan(args: &TrainArgs) -> Result<(Vec<lab::Variant>, ExpertLayout)> {
    positive("--lr-adapter", args.lr_adapter)?;
    positive("--lr-head", args.lr_head)?;
    if !(args.alpha.is_finite() && args.alpha >= 0.0) {
        return Err(Error::Usage(format!(
            "`--alpha` {} must be a finite non-negative number",
            args.alpha
        )));
    }
    let mut variants: Vec<lab::Variant> = Vec::new();
    for name in &args.variants {
        let v = lab::Variant::parse(name).ok_or_else(|| {
            Error::Usage(format!(
                "unknown variant `{name}` (known: {})",
                lab::Variant::ALL.map(lab::Variant::name).join(", ")
            ))
        })?;
        if !variants.contains(&v) {
            variants.push(v);
        }
    }
    if variants.is_empty() {
        variants = lab::Variant::DEFAULT.to_vec();
    }
    let layout = ExpertLayout::new(
        args.rank,
        args.experts.experts,
        args.experts.generalized,
        args.experts.top_k,
    )?;
    Ok((variants, layout))
}

/// The training run's configuration: the flags, the lab's fixed task definition
/// (`crate::lab::NOISE` …), the router std of the checkpoint and its hidden size.
pub fn train_config(
    args: &TrainArgs,
    seed: u64,
    layout: &ExpertLayout,
    router_std: f64,
    hidden: usize,
) -> lab::TrainConfig {
    let (train, heldout) = if args.probe_gradients {
        (args.probe_batches * args.batch_size, args.batch_size)
    } else {
        (args.train_samples, args.heldout_samples)
    };
    let data = lab::DataSpec {
        seed,
        skills: args.skills,
        train,
        heldout,
        noise: lab::NOISE,
        residual_ratio: lab::RESIDUAL_RATIO,
        teacher_rank: lab::TEACHER_RANK.min(hidden),
        teacher_strength: lab::TEACHER_STRENGTH,
        chunk: lab::CHUNK,
        action_dim: lab::ACTION_DIM,
    };
    lab::TrainConfig {
        seed,
        steps: args.steps,
        batch_size: args.batch_size,
        warmup_steps: (args.steps / 20).max(1),
        adapter: lab::optim::GroupSettings {
            lr: args.lr_adapter,
            weight_decay: 0.0,
        },
        head: lab::optim::GroupSettings {
            lr: args.lr_head,
            weight_decay: lab::WEIGHT_DECAY_HEAD,
        },
        clip_norm: lab::CLIP_NORM,
        alpha: args.alpha,
        eval_every: args.eval_every,
        shape: lab::GseShape {
            rank: layout.rank,
            experts: layout.num_experts,
            generalized: layout.num_generalized,
            top_k: layout.top_k,
            s_g: 2.0,
            s_base: 2.0,
            router_std,
            lora_scale: lab::LORA_SCALE,
        },
        data,
    }
}

/// The target rule of `--rank`, `--target` and `--exclude`.
impl From<&crate::cli::TargetArgs> for crate::model::plan::TargetRule {
    fn from(a: &crate::cli::TargetArgs) -> Self {
        crate::model::plan::TargetRule {
            rank: a.rank,
            include: a.targets.clone(),
            exclude: a.excludes.clone(),
            include_routers: a.include_routers,
            moe_experts: a.moe_experts,
        }
    }
}

/// Which shard of how many a `--shard` value names: `I/N` (0-based `I`), or `env/N`
/// with the index from the scheduler's environment: a Kubernetes Indexed Job's
/// `JOB_COMPLETION_INDEX`, else a SLURM array's `SLURM_ARRAY_TASK_ID` minus
/// `SLURM_ARRAY_TASK_MIN` (checked against `SLURM_ARRAY_TASK_COUNT` when set).
pub fn shard(value: &str, env: impl Fn(&str) -> Option<String>) -> Result<(usize, usize)> {
    let bad = |why: String| Error::Usage(format!("`--shard {value}`: {why}"));
    let (i, n) = value
        .split_once('/')
        .ok_or_else(|| bad("expected I/N (0-based I) or env/N".into()))?;
    let n: usize = n
        .parse()
        .ok()
        .filter(|&n| n >= 1)
        .ok_or_else(|| bad(format!("N `{n}` is not a count ≥ 1")))?;
    let num = |k: &str| -> Result<Option<usize>> {
        match env(k) {
            None => Ok(None),
            Some(v) => v
                .trim()
                .parse()
                .map(Some)
                .map_err(|_| bad(format!("`{k}` = `{v}` is not a non-negative integer"))),
        }
    };
    let i = if i == "env" {
        if let Some(i) = num("JOB_COMPLETION_INDEX")? {
            i
        } else if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let i = id.checked_sub(min).ok_or_else(|| {
                bad(format!(
                    "SLURM_ARRAY_TASK_ID {id} is below SLURM_ARRAY_TASK_MIN {min}"
                ))
            })?;
            if let Some(count) = num("SLURM_ARRAY_TASK_COUNT")? {
                if count != n {
                    return Err(bad(format!(
                        "the SLURM array has {count} tasks (SLURM_ARRAY_TASK_COUNT), not N = {n}"
                    )));
                }
            }
            i
        } else {
            return Err(bad(
                "neither JOB_COMPLETION_INDEX (a Kubernetes Indexed Job) nor SLURM_ARRAY_TASK_ID (a SLURM job array) is set"
                    .into(),
            ));
        }
    } else {
        i.parse()
            .map_err(|_| bad(format!("I `{i}` is not a non-negative integer")))?
    };
    if i >= n {
        return Err(bad(format!("shard index {i} is not below N = {n}")));
    }
    Ok((i, n))
}
