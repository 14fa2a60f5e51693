//! `gse synth`: a checkpoint of a known model family with real names and shapes,
//! generated weights.

use serde_json::json;

use super::{human_bytes, print_json, Context, Outcome};
use crate::cli::settings;
use crate::cli::SynthArgs;

pub fn run(ctx: &Context, args: SynthArgs) -> crate::Result<Outcome> {
    let (plan, source) = settings::synth(&args, ctx.seed)?;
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
