//! Flags resolved into settings, in one place (as uv's `settings.rs` and ripgrep's
//! `hiargs`): every verb hands its clap arguments here and gets back the plain values
//! the library takes ([`Context`], [`AdapterSpec`], [`Routing`], …), with the checks
//! that need more than one flag or the model's config. What clap can check (ranges,
//! flags that require or exclude each other) is declared in [`super::args`].

use std::path::Path;

use crate::cli::{
    AblationArg, AdapterDtypeArg, BaseDtypeArg, ConventionArg, ExportArgs, ExportFormatArg,
    GlobalArgs, InitArgs, MergeArgs, MergeDtypeArg, OutputFormat, RoutingArg, ScalingArg, SvdArg,
};
use crate::error::{Error, Result};
use crate::export::Format;
use crate::gse::adapter::{AdapterConfig, AdapterSpec, Convention, Init, SpecializedScaling};
use crate::gse::layout::ExpertLayout;
use crate::gse::routing::{Routing, RoutingStats};
use crate::io::dtype::FloatDtype;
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
    let initializer_range = model_config.and_then(crate::model::qwen3_vl::initializer_range);
    let router_std = args.router_std.or(initializer_range).unwrap_or(0.02);
    if !(router_std.is_finite() && router_std >= 0.0) {
        return Err(Error::Usage(format!(
            "`--router-std` {router_std} must be a finite non-negative number"
        )));
    }
    for (flag, v) in [
        ("--s-g", args.s_g),
        ("--s-base", args.s_base),
        ("--svd-tol", args.svd_tol),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Error::Usage(format!(
                "`{flag}` {v} must be a positive number"
            )));
        }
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

/// An export, from `gse export` or `gse merge` flags.
#[derive(Clone, Copy, Debug)]
pub struct ExportRequest<'a> {
    pub dir: &'a Path,
    pub out: &'a Path,
    pub force: bool,
    pub format: Format,
    /// LoRA rank (peft-lora).
    pub rank: Option<usize>,
    pub routing: RoutingArg,
    pub stats: Option<&'a Path>,
    /// Merged weights' dtype (dense).
    pub dtype: Option<FloatDtype>,
    /// The original checkpoint (peft-lora).
    pub base_model: Option<&'a str>,
    /// Initial factors (peft-lora).
    pub init: Option<&'a Path>,
    /// `base_model_name_or_path` (peft-lora).
    pub base_model_name: Option<&'a str>,
    /// Key prefix (vla-gse).
    pub prefix: &'a str,
}

impl<'a> From<&'a MergeArgs> for ExportRequest<'a> {
    fn from(a: &'a MergeArgs) -> Self {
        ExportRequest {
            dir: &a.dir,
            out: &a.out,
            force: a.force,
            format: if a.to_lora.is_some() {
                Format::PeftLora
            } else {
                Format::Dense
            },
            rank: a.to_lora,
            routing: a.routing,
            stats: a.stats.as_deref(),
            dtype: merge_dtype(a.dtype),
            base_model: a.base_model.as_deref(),
            init: a.init.as_deref(),
            base_model_name: a.base_model_name.as_deref(),
            prefix: "model.",
        }
    }
}

impl<'a> From<&'a ExportArgs> for ExportRequest<'a> {
    fn from(a: &'a ExportArgs) -> Self {
        ExportRequest {
            dir: &a.dir,
            out: &a.out,
            force: a.force,
            format: match a.format {
                ExportFormatArg::Dense => Format::Dense,
                ExportFormatArg::PeftLora => Format::PeftLora,
                ExportFormatArg::VlaGse => Format::VlaGse,
            },
            rank: a.rank,
            routing: a.routing,
            stats: a.stats.as_deref(),
            dtype: merge_dtype(a.dtype),
            base_model: a.base_model.as_deref(),
            init: a.init.as_deref(),
            base_model_name: a.base_model_name.as_deref(),
            prefix: &a.prefix,
        }
    }
}
