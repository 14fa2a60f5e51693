//! `gse merge`: resolve the routing and output dtype, then fold the experts into a
//! mirror of `DIR/base` (`crate::export::dense::merge_checkpoint`) or export the change as a
//! PEFT LoRA adapter (`crate::export::peft_lora::export_lora`), staged and committed atomically.

use serde_json::json;

use super::{human_bytes, print_json, Context, Outcome};
use crate::cli::{MergeArgs, MergeDtypeArg, RoutingArg};
use crate::error::Error;
use crate::export::dense::MergeSettings;
use crate::export::peft_lora::LoraSettings;
use crate::gse::adapter::{Adapter, Convention, BASE_DIR};
use crate::gse::routing::{Routing, RoutingStats};
use crate::io::checkpoint::Checkpoint;
use crate::io::dtype::FloatDtype;
use crate::io::writer::Staging;

/// Certificate tolerance of the SVD of ΔW in a LoRA export.
const LORA_SVD_TOL: f64 = 1e-5;

pub fn run(ctx: &Context, args: MergeArgs) -> crate::Result<Outcome> {
    let adapter = Adapter::open(&args.dir)?;
    let cfg = &adapter.config;
    let routing = match (args.routing, &args.stats) {
        (RoutingArg::Stats, Some(path)) => {
            if cfg.num_specialized_experts == 0 {
                return Err(Error::Usage(
                    "`--routing stats`: the adapter has no specialized experts to weight".into(),
                ));
            }
            Routing::Stats(RoutingStats::load(path, cfg)?)
        }
        (RoutingArg::Stats, None) => {
            return Err(Error::Usage(
                "`--routing stats` needs `--stats FILE` (module path → E routing weights)".into(),
            ))
        }
        (_, Some(_)) => {
            return Err(Error::Usage(
                "`--stats FILE` is only read with `--routing stats`".into(),
            ))
        }
        (RoutingArg::Uniform, None) => Routing::Uniform,
        (RoutingArg::GeneralizedOnly, None) => Routing::GeneralizedOnly,
    };
    if args.base_model.is_some() && args.to_lora.is_none() {
        return Err(Error::Usage(
            "`--base-model` is only used by `--to-lora` (a merged checkpoint is built from `DIR/base`)".into(),
        ));
    }
    let base_dir = args.dir.join(BASE_DIR);
    if !base_dir.is_dir() {
        return Err(Error::NotFound { path: base_dir });
    }
    let base = Checkpoint::open(&base_dir.to_string_lossy(), None)?;

    // What a merge of routed experts means, said once.
    let (g, e) = (cfg.num_generalized_experts, cfg.num_specialized_experts);
    if e > 0 {
        let how = match &routing {
            Routing::Uniform => format!("each specialized expert weighted 1/E = 1/{e}"),
            Routing::Stats(_) => {
                "specialized experts weighted by the mean routing weights of the stats file".into()
            }
            Routing::GeneralizedOnly => "specialized experts dropped".into(),
        };
        ctx.reporter.info(&format!(
            "note: merging routed experts is exact only in expectation: the router picks top-{} of {e} experts per input, \
             while the merged weight is the fixed W̃0 + (1/G)·Σ_g s_g B_g A_g + Σ_i ω_i s_i B_i A_i ({how}, G = {g})",
            cfg.top_k
        ));
    }
    if cfg.convention == Convention::Reference {
        ctx.reporter.info(
            "note: convention `reference`: the expected weight folded here differs from W0 at init by the gap \
             (1 − 1/E)·(1/ρ)·Σ_i U_i Σ_i V_iᵀ that `gse verify` reports",
        );
    }

    if let Some(rank) = args.to_lora {
        if rank == 0 {
            return Err(Error::Usage("`--to-lora` RANK must be at least 1".into()));
        }
        let spec = args
            .base_model
            .clone()
            .unwrap_or_else(|| cfg.base_model.clone());
        let original = Checkpoint::open(&spec, None)?;
        let orig_path = original.display_path();
        let staging = Staging::new(
            &args.out,
            &[&args.dir, &base_dir, &orig_path, &original.dir],
            args.force,
        )?;
        let set = LoraSettings {
            routing,
            rank,
            seed: ctx.seed,
            base_model_name: &spec,
            svd_tol: LORA_SVD_TOL,
        };
        let summary = crate::export::peft_lora::export_lora(
            &adapter,
            &base,
            &original,
            &set,
            staging.path(),
            ctx.threads,
            &ctx.reporter,
        )?;
        let out = staging.commit()?;
        if ctx.json {
            print_json(&json!({
                "schema": 1,
                "mode": "lora",
                "out": out,
                "routing": set.routing.name(),
                "base_model": spec,
                "summary": summary,
            }));
        } else {
            let w = summary
                .targets
                .iter()
                .map(|t| t.module.len())
                .max()
                .unwrap_or(0);
            for t in &summary.targets {
                println!(
                    "{:<w$}  [{}, {}]  rank {:>3}  ‖ΔW − BA‖/‖ΔW‖ {:.3e}  ‖ΔW − BA‖/‖W0‖ {:.3e}",
                    t.module, t.shape[0], t.shape[1], t.kept_rank, t.rel_error, t.rel_error_to_w0
                );
            }
            ctx.reporter.info(&format!(
                "exported {} targets as a PEFT LoRA adapter of rank {rank} into `{}` ({}) in {:.1} s; worst relative error {:.3e}",
                summary.targets.len(),
                out.display(),
                human_bytes(summary.bytes_written),
                summary.wall_seconds,
                summary.max_rel_error
            ));
        }
        return Ok(Outcome::Ok);
    }

    let dtype = match args.dtype {
        MergeDtypeArg::Same => None,
        MergeDtypeArg::F32 => Some(FloatDtype::F32),
        MergeDtypeArg::Bf16 => Some(FloatDtype::Bf16),
    };
    let staging = Staging::new(&args.out, &[&args.dir, &base_dir], args.force)?;
    let set = MergeSettings { routing, dtype };
    let summary = crate::export::dense::merge_checkpoint(
        &adapter,
        &base,
        &set,
        staging.path(),
        ctx.threads,
        &ctx.reporter,
    )?;
    let out = staging.commit()?;
    if ctx.json {
        print_json(&json!({
            "schema": 1,
            "mode": "checkpoint",
            "out": out,
            "routing": set.routing.name(),
            "dtype": dtype.map(|d| d.name()).unwrap_or("same"),
            "summary": summary,
        }));
    } else {
        ctx.reporter.info(&format!(
            "merged {} targets ({} tensors) into `{}` (routing {}, dtype {}): wrote {} in {:.1} s",
            summary.targets,
            summary.tensors,
            out.display(),
            set.routing.name(),
            dtype.map(|d| d.name()).unwrap_or("same"),
            human_bytes(summary.bytes_written),
            summary.wall_seconds
        ));
    }
    Ok(Outcome::Ok)
}
