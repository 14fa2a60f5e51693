//! `gse verify` (in progress: replaced by its implementation before landing).

use super::{Context, Outcome};
use crate::cli::VerifyArgs;

pub fn run(_ctx: &Context, _args: VerifyArgs) -> crate::Result<Outcome> {
    Err(crate::Error::Usage("`gse verify` is being built".into()))
}
