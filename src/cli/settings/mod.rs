//! Flags resolved into settings, in one place (as uv's `settings.rs` and ripgrep's
//! `hiargs`): every verb hands its clap arguments here and gets back the plain values
//! the library takes ([`Context`], [`AdapterSpec`], [`Routing`], …), with the checks
//! that need more than one flag or the model's config. What clap can check (ranges,
//! flags that require or exclude each other) is declared in `super::args`.
//!
//! One file per concern: `init` (init, its parts, extract), `export` (merge, export,
//! check, routing), `train`, `inputs` (budget, synth, import); what several share
//! (the global [`Context`], the SVD options, the target rule) is here.

use std::path::Path;

use crate::cli::MethodArg;
use crate::cli::{
    AblationArg, ActionHeadArg, AdapterDtypeArg, BaseDtypeArg, BudgetArgs, CheckArgs,
    ConventionArg, ExportArgs, ExtractArgs, GlobalArgs, ImportArgs, ImportFormatArg, InitArgs,
    MergeArgs, MergeDtypeArg, OutputFormat, RoutingArg, ScaleArg, ScalingArg, Simd, SvdArg,
    SynthArgs, TrainArgs,
};
use crate::error::{Error, Result};
use crate::export::extract::RankRule;
use crate::export::{Format, Options as ExportOptions};
use crate::gse::adapter::{
    AdapterConfig, AdapterDtype, AdapterSpec, BaseDtype, Convention, FileLayout, Init,
    SpecializedScaling,
};
use crate::gse::init::InitSettings;
use crate::gse::layout::ExpertLayout;
use crate::gse::original::OriginalRecord;
use crate::gse::routing::{Routing, RoutingStats};
use crate::io::checkpoint::Checkpoint;
use crate::io::dtype::FloatDtype;
use crate::lab;
use crate::model::plan::{Plan, TargetRule};
use crate::model::synth::{read_config, Scale, SynthPlan};
use crate::svd::{SvdMethod, SvdOptions};
use crate::util::progress::Reporter;

mod export;
mod init;
mod inputs;
mod train;

pub use export::*;
pub use init::*;
pub use inputs::*;
pub use train::*;

/// Settings every verb shares, resolved from the global flags.
#[derive(Debug, Clone, Copy)]
pub struct Context {
    pub threads: usize,
    pub seed: u64,
    pub json: bool,
    pub reporter: Reporter,
}

impl Context {
    pub fn from_global(g: &GlobalArgs) -> Self {
        let json = g.output_format == OutputFormat::Json;
        if let Some(s) = g.simd {
            use crate::util::simd::{set_ceiling, Level};
            set_ceiling(match s {
                Simd::Baseline => Level::Baseline,
                Simd::Avx2 => Level::Avx2,
                Simd::Avx512 => Level::Avx512,
            });
        }
        let threads = g.threads.unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        });
        Context {
            threads,
            seed: g.seed,
            json,
            reporter: Reporter::new(g.quiet, g.verbose, g.no_progress, json),
        }
    }
}

impl Context {
    /// How a hub id on the command line is opened: `--revision`, `--offline`, and
    /// progress bars as the global flags say.
    pub fn hub(&self, revision: Option<&str>, offline: bool) -> crate::io::hub::Options {
        crate::io::hub::Options {
            revision: revision.map(str::to_string),
            offline,
            reporter: self.reporter,
        }
    }
}

fn positive(flag: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::Usage(format!(
            "`{flag}` {v} must be a positive number"
        )))
    }
}

/// The target rule of `--rank`, `--target` and `--exclude`.
impl From<&crate::cli::TargetArgs> for TargetRule {
    fn from(a: &crate::cli::TargetArgs) -> Self {
        TargetRule {
            rank: a.rank,
            include: a.targets.clone(),
            exclude: a.excludes.clone(),
            include_routers: a.include_routers,
            moe_experts: a.moe_experts,
        }
    }
}

/// `--svd` and `--svd-tol` (in (0, 1), relative to σ₁) as the SVD's options.
fn svd_options(svd: SvdArg, tol: f64) -> Result<SvdOptions> {
    if !(tol.is_finite() && tol > 0.0 && tol < 1.0) {
        return Err(Error::Usage(format!(
            "`--svd-tol` {tol} must be a number between 0 and 1 (relative to σ₁)"
        )));
    }
    Ok(SvdOptions {
        method: match svd {
            SvdArg::Truncated => SvdMethod::Truncated,
            SvdArg::Exact => SvdMethod::Exact,
        },
        tol,
        ..SvdOptions::default()
    })
}

#[cfg(test)]
mod tests;
