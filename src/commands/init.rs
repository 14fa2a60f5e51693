//! `gse init`: resolve the flags into an adapter config and a target plan, run the
//! streaming initialization into a staging directory, commit it, report.

use serde_json::json;

use super::{human_bytes, print_json, Context, Outcome};
use crate::cli::{
    AblationArg, AdapterDtypeArg, BaseDtypeArg, ConventionArg, InitArgs, ScalingArg, SvdArg,
};
use crate::error::Error;
use crate::gse::adapter::{AdapterSpec, Convention, Init, SpecializedScaling};
use crate::gse::init::InitSettings;
use crate::gse::layout::ExpertLayout;
use crate::io::checkpoint::Checkpoint;
use crate::io::dtype::FloatDtype;
use crate::io::writer::Staging;
use crate::model::plan::{Plan, TargetRule};
use crate::svd::{SvdMethod, SvdOptions};

pub fn run(ctx: &Context, args: InitArgs) -> crate::Result<Outcome> {
    let ck = Checkpoint::open(&args.model.model, args.model.revision.as_deref())?;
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
    let layout = ExpertLayout::new(args.targets.rank, args.experts.experts, generalized, top_k)?;
    let plan = Plan::resolve(&ck.metas(), &TargetRule::from(&args.targets))?;
    if plan.targets.is_empty() {
        return Err(Error::Usage(format!(
            "no target weights in `{}` (rank {}, {} linear weights skipped)",
            args.model.model,
            args.targets.rank,
            plan.skipped.len()
        )));
    }
    let config_json = ck.config()?;
    let initializer_range = config_json
        .as_ref()
        .and_then(crate::model::qwen3_vl::initializer_range);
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
        seed: ctx.seed,
        base_model: args.model.model.clone(),
    };
    let settings = InitSettings::new(&spec);
    let input_path = ck.display_path();
    let staging = Staging::new(&args.out, &[&input_path, &ck.dir], args.force)?;
    ctx.reporter.debug(&format!(
        "init: {} targets, {} threads, staging in `{}`",
        plan.targets.len(),
        ctx.threads,
        staging.path().display()
    ));
    let (summary, config) = crate::gse::init::run(
        &ck,
        &plan,
        &settings,
        staging.path(),
        ctx.threads,
        &ctx.reporter,
    )?;
    let out = staging.commit()?;
    if ctx.json {
        print_json(&json!({
            "schema": 1,
            "out": out,
            "convention": config.convention,
            "summary": summary,
        }));
    } else {
        let st = &summary.stage_seconds;
        ctx.reporter.info(&format!(
            "initialized {} targets ({} skipped) into `{}` in {:.1} s: read {}, wrote {}",
            summary.targets,
            summary.skipped,
            out.display(),
            summary.wall_seconds,
            human_bytes(summary.bytes_read),
            human_bytes(summary.bytes_written),
        ));
        ctx.reporter.info(&format!(
            "worst SVD certificate residual {:.2e} (`{}`), {} target(s) above --svd-tol {:.0e}; worker seconds: decode {:.1}, svd {:.1}, factors {:.1}, backbone {:.1}; write {:.1}",
            summary.worst_residual,
            summary.worst_residual_tensor,
            summary.not_converged,
            settings.svd.tol,
            st.decode,
            st.svd,
            st.factors,
            st.backbone,
            st.write
        ));
    }
    Ok(Outcome::Ok)
}
