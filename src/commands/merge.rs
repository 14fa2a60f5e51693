//! `gse merge` (in progress: replaced by its implementation before landing).

use super::{Context, Outcome};
use crate::cli::MergeArgs;

pub fn run(_ctx: &Context, _args: MergeArgs) -> crate::Result<Outcome> {
    Err(crate::Error::Usage("`gse merge` is being built".into()))
}
