//! Writing an adapter in other formats: one file per format behind one trait, and
//! the one orchestration every format runs through.
//!
//! - [`dense`]: the experts folded into a dense checkpoint (`gse merge`,
//!   `gse export --format dense`);
//! - [`peft_lora`]: the change `ΔW` against the original weights as a PEFT LoRA adapter
//!   (`gse export --format peft-lora --rank R`, alias `gse merge --to-lora R`);
//! - [`vla_gse`]: the state dict of the public VLA-GSE code (`gse export --format
//!   vla-gse`), and its reader (`gse import --format vla-gse`).
//!
//! A format is a [`Format`]: its name and help (the CLI's `--format` values come from
//! [`FORMATS`]), whether it writes a directory or one file, the options it reads, and
//! [`Format::prepare`], which opens what it needs beyond the adapter and returns a
//! [`Job`]. [`run`] is the same for every format: prepare → stage (every input,
//! the original an adapter-only directory records included, is refused as an output;
//! `crate::io::staging`) → write → commit → report ([`Written`]). A new format is one
//! file here, declared (`pub mod`) and listed in [`FORMATS`] in this one
//! (docs/ARCHITECTURE.md, "Where to add things").

use std::fs::File;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::gse::adapter::Adapter;
use crate::gse::backbone::Backbone;
use crate::gse::routing::Routing;
use crate::io::dtype::FloatDtype;
use crate::io::staging::{Output, Staging};
use crate::util::progress::Reporter;

pub mod dense;
pub mod extract;
mod lora_layout;
pub mod peft_lora;
mod serving;
pub mod vla_gse;

/// Every output format, in the order `--help` lists them.
pub const FORMATS: &[&dyn Format] = &[&dense::Dense, &peft_lora::PeftLora, &vla_gse::VlaGse];

/// The format named `name`.
pub fn lookup(name: &str) -> Option<&'static dyn Format> {
    FORMATS.iter().copied().find(|f| f.name() == name)
}

/// What every format reads: an adapter directory, its backbone (`base/`, or rebuilt
/// from the recorded original) and how its routed experts are weighted when folded.
pub struct Source<'a> {
    pub adapter: &'a Adapter,
    pub backbone: &'a Backbone,
    pub routing: Routing,
    /// How a hub id is opened (`--revision`, `--offline`, progress).
    pub hub: crate::io::hub::Options,
}

impl Source<'_> {
    /// The paths this source reads, which no output may overlap: the adapter
    /// directory, its backbone and, for an adapter-only directory, the original.
    pub fn inputs(&self) -> Vec<PathBuf> {
        let mut out = vec![self.adapter.dir.clone(), self.backbone.dir()];
        out.extend(self.backbone.original_dir());
        out
    }
}

/// An option of `gse export` that some format reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Opt {
    /// `--rank R`.
    Rank,
    /// `--dtype D`.
    Dtype,
    /// `--init INIT`.
    Init,
    /// `--base-model-name NAME`.
    BaseModelName,
    /// `--prefix P`.
    Prefix,
    /// `--routing` and `--stats`: the format folds routed experts.
    Routing,
    /// `--modules KINDS`.
    Modules,
    /// `--for RUNTIME`.
    Runtime,
}

impl Opt {
    /// The flag as the user types it.
    pub fn flag(self) -> &'static str {
        match self {
            Opt::Rank => "--rank",
            Opt::Dtype => "--dtype",
            Opt::Init => "--init",
            Opt::BaseModelName => "--base-model-name",
            Opt::Prefix => "--prefix",
            Opt::Routing => "--routing",
            Opt::Modules => "--modules",
            Opt::Runtime => "--for",
        }
    }
}

/// The options of the command line, each `None` unless given.
#[derive(Clone, Debug, Default)]
pub struct Options {
    pub rank: Option<usize>,
    /// The merged weights' dtype (`None`: each keeps its dtype in the backbone).
    pub dtype: Option<FloatDtype>,
    /// The original checkpoint (default: the one the adapter's config records); every
    /// format reads it, to rebuild an adapter-only directory's backbone from it.
    pub original: Option<String>,
    /// The `gse init` directory whose factors are the initial ones.
    pub init: Option<PathBuf>,
    pub base_model_name: Option<String>,
    pub prefix: Option<String>,
    /// The module kinds (or kind prefixes) whose targets an export keeps.
    pub modules: Option<Vec<String>>,
    /// The serving runtime an export is written for (`--for`).
    pub runtime: Option<&'static crate::serve::Runtime>,
}

impl Options {
    /// The format options that are given (`original` is every format's).
    pub fn given(&self) -> Vec<Opt> {
        let mut out = Vec::new();
        let pairs = [
            (self.rank.is_some(), Opt::Rank),
            (self.dtype.is_some(), Opt::Dtype),
            (self.init.is_some(), Opt::Init),
            (self.base_model_name.is_some(), Opt::BaseModelName),
            (self.prefix.is_some(), Opt::Prefix),
            (self.modules.is_some(), Opt::Modules),
            (self.runtime.is_some(), Opt::Runtime),
        ];
        for (given, opt) in pairs {
            if given {
                out.push(opt);
            }
        }
        out
    }
}

/// Where a job writes: the staging directory, or the staged file (open, empty) with
/// the path messages name.
pub enum Dest<'a> {
    Dir(&'a Path),
    File { path: &'a Path, file: File },
}

impl Dest<'_> {
    /// The staging directory; a format that writes a directory is always given one.
    pub fn dir(&self) -> Result<&Path> {
        match self {
            Dest::Dir(p) => Ok(p),
            Dest::File { path, .. } => Err(Error::Usage(format!(
                "internal: `{}` is a staged file, not a directory",
                path.display()
            ))),
        }
    }

    /// The staged file; a format that writes one file is always given one.
    pub fn file(self) -> Result<(PathBuf, File)> {
        match self {
            Dest::File { path, file } => Ok((path.to_path_buf(), file)),
            Dest::Dir(p) => Err(Error::Usage(format!(
                "internal: `{}` is a staging directory, not a file",
                p.display()
            ))),
        }
    }
}

/// What a job wrote, for the report: the JSON object of `--output-format json`
/// (formats/reports-json.md; `out` is added by [`run`]), the rows printed on stdout
/// and the summary line printed on stderr in text mode.
#[derive(Clone, Debug, Default)]
pub struct Written {
    pub json: serde_json::Map<String, serde_json::Value>,
    pub rows: Vec<String>,
    pub summary: String,
}

/// One output format (module docs).
pub trait Format: Sync {
    /// The `--format` value.
    fn name(&self) -> &'static str;
    /// One line for `--help`.
    fn about(&self) -> &'static str;
    /// A directory or one file.
    fn output(&self) -> Output;
    /// The options it reads ([`Opt`]); [`run`] refuses any other given option.
    fn reads(&self) -> &'static [Opt];
    /// Checks the options and opens what the format needs beyond `src`.
    fn prepare<'a>(&self, src: &'a Source<'a>, opts: &'a Options) -> Result<Box<dyn Job + 'a>>;
}

impl std::fmt::Debug for dyn Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Format({})", self.name())
    }
}

/// A prepared export (see [`Format::prepare`]).
pub trait Job {
    /// The paths it reads beyond [`Source::inputs`], which no output may overlap.
    fn inputs(&self) -> Vec<PathBuf>;
    /// Writes the output into `dest`; `out` is where it will be once committed (for
    /// messages).
    fn write(
        &mut self,
        dest: Dest<'_>,
        out: &Path,
        threads: usize,
        rep: &Reporter,
    ) -> Result<Written>;
}

/// What a fold of `src`'s routed experts means, said once before a format that folds
/// them ([`Opt::Routing`]) runs: the routing is input-dependent, so a fold is exact
/// only in expectation; under the reference convention the expected weight misses W0.
pub fn fold_notes(src: &Source) -> Vec<String> {
    use crate::gse::adapter::Convention;
    let cfg = &src.adapter.config;
    let mut out = Vec::new();
    let (g, e) = (cfg.num_generalized_experts, cfg.num_specialized_experts);
    if e > 0 {
        let how = match &src.routing {
            Routing::Uniform => format!("each specialized expert weighted 1/E = 1/{e}"),
            Routing::Stats(_) => {
                "specialized experts weighted by the mean routing weights of the stats file".into()
            }
            Routing::GeneralizedOnly => "specialized experts dropped".into(),
        };
        out.push(format!(
            "note: merging routed experts is exact only in expectation: the router picks top-{} of {e} experts per input, \
             while the merged weight is the fixed W̃0 + (1/G)·Σ_g s_g B_g A_g + Σ_i ω_i s_i B_i A_i ({how}, G = {g})",
            cfg.top_k
        ));
    }
    if cfg.convention == Convention::Reference {
        out.push(
            "note: convention `reference`: the expected weight folded here differs from W0 at init by the gap \
             (1 − 1/E)·(1/ρ)·Σ_i U_i Σ_i V_iᵀ that `gse verify` reports"
                .into(),
        );
    }
    out
}

/// A given option that `format` does not read, as a usage error.
fn refuse_unread(format: &dyn Format, opts: &Options) -> Result<()> {
    match opts
        .given()
        .into_iter()
        .find(|o| !format.reads().contains(o))
    {
        None => Ok(()),
        Some(o) => {
            let takes: Vec<String> = FORMATS
                .iter()
                .filter(|f| f.reads().contains(&o))
                .map(|f| format!("`{}`", f.name()))
                .collect();
            Err(Error::Usage(format!(
                "`{}` is not read by `--format {}` (only by {})",
                o.flag(),
                format.name(),
                takes.join(", ")
            )))
        }
    }
}

/// Exports `src` as `format` into `out`: prepare, stage (an existing `out` replaced
/// only with `force`, and only when gse wrote it), write, commit. Returns the
/// committed path and what was written, `json` with `format` and `out` added.
pub fn run(
    format: &dyn Format,
    src: &Source,
    opts: &Options,
    out: &Path,
    force: bool,
    threads: usize,
    rep: &Reporter,
) -> Result<(PathBuf, Written)> {
    refuse_unread(format, opts)?;
    if format.reads().contains(&Opt::Routing) {
        for note in fold_notes(src) {
            rep.info(&note);
        }
    }
    let mut job = format.prepare(src, opts)?;
    let inputs: Vec<PathBuf> = src.inputs().into_iter().chain(job.inputs()).collect();
    let refs: Vec<&Path> = inputs.iter().map(PathBuf::as_path).collect();
    let mut staging = Staging::create(format.output(), out, &refs, force)?;
    let dest = match staging.take_file() {
        Some(file) => Dest::File {
            path: staging.path(),
            file,
        },
        None => Dest::Dir(staging.path()),
    };
    let final_path = staging.final_path().to_path_buf();
    let mut written = job.write(dest, &final_path, threads, rep)?;
    drop(job);
    // Every byte of a recorded original that went into the output matched its hash.
    src.backbone.finish()?;
    let committed = staging.commit()?;
    let mut json = serde_json::Map::new();
    json.insert("schema".into(), 1.into());
    json.insert("format".into(), format.name().into());
    json.insert(
        "out".into(),
        committed.to_string_lossy().into_owned().into(),
    );
    json.append(&mut written.json);
    written.json = json;
    Ok((committed, written))
}

#[cfg(test)]
mod tests;
