//! `gse merge`: the experts folded into a dense checkpoint mirroring `DIR/base`
//! (`crate::export::dense`). `--to-lora R` is kept as an alias of
//! `gse export --format peft-lora --rank R`, with a note on stderr.

use super::{export_with, Context, Outcome};
use crate::cli::settings::ExportRequest;
use crate::cli::MergeArgs;

pub fn run(ctx: &Context, args: MergeArgs) -> crate::Result<Outcome> {
    if let Some(rank) = args.to_lora {
        ctx.reporter.info(&format!(
            "note: `gse merge --to-lora {rank}` is `gse export --format peft-lora --rank {rank}`"
        ));
    }
    export_with(ctx, ExportRequest::from_merge(&args)?)
}
