//! One module per verb, holding only orchestration: resolve what the user typed
//! (`crate::cli::settings`), run the library, print the report. Verbs never call each
//! other; what two verbs share is here.

use std::path::{Path, PathBuf};

use serde_json::json;

use crate::cli::settings::{self, ExportRequest};
use crate::cli::{Cli, Command};
use crate::error::Error;
use crate::export::dense::MergeSettings;
use crate::export::peft_lora::LoraSettings;
use crate::export::Format;
use crate::gse::adapter::{Adapter, Convention};
use crate::gse::backbone::Backbone;
use crate::gse::routing::Routing;
use crate::io::checkpoint::Checkpoint;
use crate::io::staging::Staging;

pub use crate::cli::settings::Context;

pub mod budget;
pub mod export;
pub mod forward;
pub mod import;
pub mod init;
pub mod inspect;
pub mod join;
pub mod merge;
pub mod synth;
pub mod train;
pub mod verify;

/// How a successful run ended: the verb worked, or a check it ran failed (exit 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Ok,
    CheckFailed,
}

pub fn run(cli: Cli) -> crate::Result<Outcome> {
    let ctx = Context::from_global(&cli.global);
    match cli.command {
        Command::Inspect(a) => inspect::run(&ctx, a),
        Command::Synth(a) => synth::run(&ctx, a),
        Command::Budget(a) => budget::run(&ctx, a),
        Command::Init(a) => init::run(&ctx, a),
        Command::Verify(a) => verify::run(&ctx, a),
        Command::Merge(a) => merge::run(&ctx, a),
        Command::Export(a) => export::run(&ctx, a),
        Command::Join(a) => join::run(&ctx, a),
        Command::Import(a) => import::run(&ctx, a),
        Command::Forward(a) => forward::run(&ctx, a),
        Command::Train(a) => train::run(&ctx, a),
    }
}

/// Builds an output directory atomically: `build` writes into a staging directory
/// beside `out` (refused when it overlaps `inputs`; an existing `out` is replaced only
/// with `force`), which is renamed to `out` once `build` succeeded.
pub fn staged<T>(
    out: &Path,
    inputs: &[&Path],
    force: bool,
    build: impl FnOnce(&Path) -> crate::Result<T>,
) -> crate::Result<(PathBuf, T)> {
    let staging = Staging::new(out, inputs, force)?;
    let value = build(staging.path())?;
    Ok((staging.commit()?, value))
}

/// Certificate tolerance of the SVD of ΔW in a LoRA export.
const LORA_SVD_TOL: f64 = 1e-5;

/// Writes an adapter in an export format: the shared orchestration of `gse export`
/// and `gse merge` (open the adapter and its backbone, say what a merge of routed
/// experts means, stage, run the format's writer, commit, report).
pub fn export_with(ctx: &Context, req: ExportRequest) -> crate::Result<Outcome> {
    let adapter = Adapter::open(req.dir)?;
    let cfg = &adapter.config;
    let routing = settings::routing(req.routing, req.stats, cfg)?;
    let hub = ctx.hub(None, false);
    let given = req
        .base_model
        .map(|spec| Checkpoint::open_with(spec, &hub))
        .transpose()?;
    let backbone = Backbone::open(&adapter, given, &hub)?;
    let base = backbone.tensors();
    let base_dir = backbone.dir();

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

    if req.format == Format::VlaGse {
        crate::io::staging::refuse_overlap(req.out, &[req.dir, &base_dir])?;
        if req.out.exists() && !req.force {
            return Err(Error::Usage(format!(
                "`{}` exists (pass `--force` to replace it)",
                req.out.display()
            )));
        }
        let (keys, bytes) =
            crate::export::vla_gse::export_vla_gse(&adapter, &backbone, req.prefix, req.out)?;
        if ctx.json {
            print_json(&json!({
                "schema": 1,
                "mode": "file",
                "format": req.format.name(),
                "out": req.out,
                "prefix": req.prefix,
                "targets": cfg.target_modules.len(),
                "keys": keys,
                "bytes_written": bytes,
            }));
        } else {
            ctx.reporter.info(&format!(
                "wrote {} targets as {keys} VLA-GSE state-dict keys (prefix `{}`) into `{}` ({})",
                cfg.target_modules.len(),
                req.prefix,
                req.out.display(),
                human_bytes(bytes)
            ));
        }
        return Ok(Outcome::Ok);
    }

    if req.format == Format::PeftLora {
        let rank = req
            .rank
            .ok_or_else(|| Error::Usage("`--format peft-lora` needs `--rank R`".into()))?;
        let spec = req
            .base_model
            .map(str::to_string)
            .unwrap_or_else(|| cfg.base_model.clone());
        let original = Checkpoint::open(&spec, None)?;
        let orig_path = original.display_path();
        let name = match req.base_model_name {
            Some(n) => n.to_string(),
            None => original.provenance()?.0,
        };
        let model_config = original.config()?;
        let initial = adapter.initial(req.init)?;
        let routing_name = routing.name();
        let set = LoraSettings {
            routing,
            rank,
            base_model_name: &name,
            model_config: model_config.as_ref(),
            init: initial.as_ref().unwrap_or(&adapter),
            exported_by: format!(
                "gse {} export --format peft-lora --rank {rank} --routing {routing_name}",
                env!("CARGO_PKG_VERSION")
            ),
            svd_tol: LORA_SVD_TOL,
        };
        let init_path = set.init.tensors.display_path();
        let inputs: [&Path; 5] = [req.dir, &base_dir, &orig_path, &original.dir, &init_path];
        let (out, summary) = staged(req.out, &inputs, req.force, |dir| {
            crate::export::peft_lora::export_lora(
                &adapter,
                base,
                &original,
                &set,
                dir,
                ctx.threads,
                &ctx.reporter,
            )
        })?;
        if ctx.json {
            print_json(&json!({
                "schema": 1,
                "mode": "lora",
                "format": req.format.name(),
                "out": out,
                "routing": set.routing.name(),
                "base_model": spec,
                "base_model_name_or_path": name,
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

    let dtype = req.dtype;
    let set = MergeSettings { routing, dtype };
    let (out, summary) = staged(req.out, &[req.dir, &base_dir], req.force, |dir| {
        crate::export::dense::merge_checkpoint(
            &adapter,
            &backbone,
            &set,
            dir,
            ctx.threads,
            &ctx.reporter,
        )
    })?;
    if ctx.json {
        print_json(&json!({
            "schema": 1,
            "mode": "checkpoint",
            "format": req.format.name(),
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

/// Prints a JSON report (pretty, newline-terminated) on stdout.
pub fn print_json(v: &serde_json::Value) {
    println!("{}", serde_json::to_string_pretty(v).unwrap_or_default());
}

/// `1234567` → `1,234,567`.
pub fn thousands(n: u64) -> String {
    indicatif::HumanCount(n).to_string()
}

/// Bytes in SI units (GB = 10⁹), as model cards state sizes.
pub fn human_bytes(n: u64) -> String {
    let f = n as f64;
    if f >= 1e9 {
        format!("{:.2} GB", f / 1e9)
    } else if f >= 1e6 {
        format!("{:.2} MB", f / 1e6)
    } else if f >= 1e3 {
        format!("{:.1} kB", f / 1e3)
    } else {
        format!("{n} B")
    }
}
