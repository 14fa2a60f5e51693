//! `gse train` (in progress: replaced by its implementation before landing).

use super::{Context, Outcome};
use crate::cli::TrainArgs;

pub fn run(_ctx: &Context, _args: TrainArgs) -> crate::Result<Outcome> {
    Err(crate::Error::Usage("`gse train` is being built".into()))
}
