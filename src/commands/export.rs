//! `gse export ADAPTER --format FORMAT --out OUT`: an adapter written in another format
//! (`crate::export`): `dense` (as `gse merge`) or `peft-lora` (`--rank R`).

use super::{export_with, Context, Outcome};
use crate::cli::settings::ExportRequest;
use crate::cli::ExportArgs;

pub fn run(ctx: &Context, args: ExportArgs) -> crate::Result<Outcome> {
    export_with(ctx, ExportRequest::from_export(&args)?)
}
