//! `gse extract BASE TUNED --out DIR`: the flags resolved (`cli::settings::extract`),
//! the extraction (`crate::export::extract`) into a staging directory, committed,
//! reported.

use serde_json::json;

use super::{human_bytes, print_json, staged, Context, Outcome};
use crate::cli::settings;
use crate::cli::ExtractArgs;
use crate::export::extract::{extract, ExtractSettings};
use crate::io::checkpoint::Checkpoint;

pub fn run(ctx: &Context, args: ExtractArgs) -> crate::Result<Outcome> {
    let hub = ctx.hub(None, args.offline);
    let base = Checkpoint::open_with(&args.base, &hub)?;
    let tuned = Checkpoint::open_with(&args.tuned, &hub)?;
    let req = settings::extract(&args, &base)?;
    let name = match &args.base_model_name {
        Some(n) => n.clone(),
        None => base.provenance()?.0,
    };
    let model_config = base.config()?;
    let set = ExtractSettings {
        rank: req.rank,
        svd: req.svd,
        seed: ctx.seed,
        modules_to_save: args.modules_to_save,
        base_model_name: &name,
        model_config: model_config.as_ref(),
        exported_by: format!(
            "gse {} extract --{}",
            env!("CARGO_PKG_VERSION"),
            match req.rank {
                crate::export::extract::RankRule::Fixed(r) => format!("rank {r}"),
                crate::export::extract::RankRule::Energy { share, .. } => format!("energy {share}"),
            }
        ),
    };
    let inputs = [
        base.display_path(),
        base.dir.clone(),
        tuned.display_path(),
        tuned.dir.clone(),
    ];
    let refs: Vec<&std::path::Path> = inputs.iter().map(|p| p.as_path()).collect();
    let (out, summary) = staged(&args.out, &refs, args.force, |dir| {
        extract(
            &base,
            &tuned,
            &req.plan,
            &set,
            dir,
            ctx.threads,
            &ctx.reporter,
        )
    })?;
    if ctx.json {
        print_json(&json!({"schema": 1, "out": out, "summary": summary}));
        return Ok(Outcome::Ok);
    }
    let w = summary
        .targets
        .iter()
        .map(|t| t.module.len())
        .max()
        .unwrap_or(0);
    // Per-target rows are a report, not requested data: `-q` leaves them out.
    if !ctx.reporter.quiet {
        for t in &summary.targets {
            println!(
                "{:<w$}  [{}, {}]  rank {:>4}  energy {:.6}  ‖ΔW − BA‖/‖ΔW‖ {:.3e}",
                t.module, t.shape[0], t.shape[1], t.rank, t.energy, t.rel_error
            );
        }
    }
    ctx.reporter.info(&format!(
        "extracted {} changed targets ({} unchanged) as a PEFT LoRA adapter of rank {} into `{}` ({}) in {:.1} s; worst ‖ΔW − BA‖/‖ΔW‖ {:.3e}{}",
        summary.targets.len(),
        summary.unchanged.len(),
        summary.rank,
        out.display(),
        human_bytes(summary.bytes_written),
        summary.wall_seconds,
        summary.max_rel_error,
        if summary.modules_to_save.is_empty() {
            String::new()
        } else {
            format!("; {} modules carried whole", summary.modules_to_save.len())
        }
    ));
    Ok(Outcome::Ok)
}
