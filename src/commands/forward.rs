//! `gse forward` (in progress: replaced by its implementation before landing).

use super::{Context, Outcome};
use crate::cli::ForwardArgs;

pub fn run(_ctx: &Context, _args: ForwardArgs) -> crate::Result<Outcome> {
    Err(crate::Error::Usage("`gse forward` is being built".into()))
}
