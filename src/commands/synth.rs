//! `gse synth`: a checkpoint of a known model family with real names and shapes,
//! generated weights.

use serde_json::json;

use super::{human_bytes, print_json, Context, Outcome};
use crate::cli::{ScaleArg, SynthArgs};
use crate::error::Error;
use crate::model::synth::{read_config, Scale, SynthPlan};

pub fn run(ctx: &Context, args: SynthArgs) -> crate::Result<Outcome> {
    let (config, source) = match &args.config {
        Some(p) => (read_config(p)?, p.display().to_string()),
        None => {
            let (_, _, text) = crate::model::family::size(&args.model).ok_or_else(|| {
                Error::Usage(format!(
                    "unknown built-in model `{}` (known: {})",
                    args.model,
                    crate::model::family::size_names().join(", ")
                ))
            })?;
            (
                serde_json::from_str(text).map_err(|e| Error::Usage(e.to_string()))?,
                args.model.clone(),
            )
        }
    };
    let scale = match args.scale {
        ScaleArg::Tiny => Scale::Tiny,
        ScaleArg::Full => Scale::Full,
    };
    let plan = SynthPlan::new(&config, scale, args.dtype.into(), args.shards, ctx.seed).map_err(
        |reason| Error::BadConfig {
            path: source.clone().into(),
            reason,
        },
    )?;
    let start = std::time::Instant::now();
    let bytes =
        crate::model::synth::write(&plan, &args.out, ctx.threads, args.force, &ctx.reporter)?;
    let params: u64 = plan.layout.iter().map(|t| t.numel()).sum();
    if ctx.json {
        print_json(&json!({
            "schema": 1,
            "out": args.out,
            "config": source,
            "tensors": plan.layout.len(),
            "params": params,
            "bytes": bytes,
            "shards": plan.shards,
            "dtype": plan.dtype.name(),
            "seconds": start.elapsed().as_secs_f64(),
        }));
    } else {
        ctx.reporter.info(&format!(
            "wrote {} ({} tensors, {} parameters, {}) in {:.1} s",
            args.out.display(),
            plan.layout.len(),
            params,
            human_bytes(bytes),
            start.elapsed().as_secs_f64()
        ));
    }
    Ok(Outcome::Ok)
}
