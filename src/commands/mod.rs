//! One module per verb, holding only orchestration: resolve what the user typed
//! (`crate::cli::settings`), run the library, print the report. Verbs never call each
//! other; what two verbs share is here.

use std::path::{Path, PathBuf};

use crate::cli::settings::{self, ExportRequest};
use crate::cli::{Cli, Command};
use crate::export::Source;
use crate::gse::adapter::Adapter;
use crate::gse::backbone::Backbone;
use crate::io::checkpoint::Checkpoint;
use crate::io::staging::Staging;

pub use crate::cli::settings::Context;

pub mod budget;
pub mod check;
pub mod export;
pub mod extract;
pub mod forward;
pub mod import;
pub mod init;
pub mod inspect;
pub mod join;
pub mod merge;
pub mod report;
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
        Command::Check(a) => check::run(&ctx, a),
        Command::Join(a) => join::run(&ctx, a),
        Command::Import(a) => import::run(&ctx, a),
        Command::Forward(a) => forward::run(&ctx, a),
        Command::Extract(a) => extract::run(&ctx, a),
        Command::Report(a) => report::run(&ctx, a),
        Command::Train(a) => train::run(&ctx, a),
    }
}

/// What `init --part` and `extract --part` print for the part they wrote: its index,
/// plan digest and targets (`done` is the verb's past, "initialized", "extracted").
pub struct PartWritten<'a> {
    pub done: &'a str,
    pub out: &'a Path,
    pub index: usize,
    pub shards: usize,
    pub plan: &'a str,
    pub targets: usize,
    pub plan_targets: usize,
}

pub fn report_part(ctx: &Context, p: &PartWritten) {
    if ctx.json {
        print_json(&serde_json::json!({
            "schema": 1,
            "out": p.out,
            "shard": p.index,
            "shards": p.shards,
            "plan": p.plan,
            "targets": p.targets,
        }));
    } else {
        ctx.reporter.info(&format!(
            "{} part {}/{} ({} of {} targets) of plan {} into `{}`; `gse join` assembles the {} parts",
            p.done,
            p.index,
            p.shards,
            p.targets,
            p.plan_targets,
            p.plan,
            p.out.display(),
            p.shards
        ));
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

/// Writes an adapter in an export format: the shared orchestration of `gse export`
/// and `gse merge` (open the adapter, its routing and its backbone, then
/// `crate::export::run`: prepare, stage, write, commit), and the report.
pub fn export_with(ctx: &Context, req: ExportRequest) -> crate::Result<Outcome> {
    let adapter = Adapter::open_with(req.dir, req.options.init.as_deref())?;
    let routing = settings::routing(req.routing, req.stats, &adapter.config)?;
    if let crate::gse::routing::Routing::Stats(stats) = &routing {
        let missing = stats.missing(&adapter.config);
        if let Some(first) = missing.first() {
            ctx.reporter.warn(&format!(
                "note: `--stats` has no routing weights for {} of {} targets (e.g. `{first}`: no training forward reached them); their specialized experts are weighted uniformly (1/E)",
                missing.len(),
                adapter.config.target_modules.len()
            ));
        }
    }
    let hub = ctx.hub(None, false);
    let given = req
        .options
        .original
        .as_deref()
        .map(|spec| Checkpoint::open_with(spec, &hub))
        .transpose()?;
    let backbone = Backbone::open(&adapter, given, &hub)?;
    let src = Source {
        adapter: &adapter,
        backbone: &backbone,
        routing,
        hub,
    };
    let (_, written) = crate::export::run(
        req.format,
        &src,
        &req.options,
        req.out,
        req.force,
        ctx.threads,
        &ctx.reporter,
    )?;
    if ctx.json {
        print_json(&serde_json::Value::Object(written.json));
    } else {
        // Per-target rows are a report, not requested data: `-q` leaves them out.
        if !ctx.reporter.quiet {
            for row in &written.rows {
                println!("{row}");
            }
        }
        ctx.reporter.info(&written.summary);
    }
    Ok(Outcome::Ok)
}

/// Prints a JSON report (pretty, newline-terminated) on stdout.
pub fn print_json(v: &serde_json::Value) {
    println!("{}", serde_json::to_string_pretty(v).unwrap_or_default());
}

pub use crate::util::progress::{human_bytes, thousands};
