//! `gse merge`, `gse export` and `gse check`: the format, its options, the routing, the
//! serving runtime.

use super::*;

/// How `--routing` (and `--stats FILE`) weight the routed experts of `cfg`'s adapter.
pub fn routing(arg: RoutingArg, stats: Option<&Path>, cfg: &AdapterConfig) -> Result<Routing> {
    match (arg, stats) {
        (RoutingArg::Stats, Some(path)) => {
            if cfg.num_specialized_experts == 0 {
                return Err(Error::Usage(
                    "`--routing stats`: the adapter has no specialized experts to weight".into(),
                ));
            }
            Ok(Routing::Stats(RoutingStats::load(path, cfg)?))
        }
        (RoutingArg::Stats, None) => Err(Error::Usage(
            "`--routing stats` needs `--stats FILE` (module path → E routing weights)".into(),
        )),
        (_, Some(_)) => Err(Error::Usage(
            "`--stats FILE` is only read with `--routing stats`".into(),
        )),
        (RoutingArg::Uniform, None) => Ok(Routing::Uniform),
        (RoutingArg::GeneralizedOnly, None) => Ok(Routing::GeneralizedOnly),
    }
}

/// The storage dtype of merged target weights (`None`: each keeps its `DIR/base` dtype).
pub fn merge_dtype(arg: MergeDtypeArg) -> Option<FloatDtype> {
    match arg {
        MergeDtypeArg::Same => None,
        MergeDtypeArg::F32 => Some(FloatDtype::F32),
        MergeDtypeArg::Bf16 => Some(FloatDtype::Bf16),
    }
}

/// An export, from `gse export` or `gse merge` flags: the format (from the
/// registry, `crate::export::FORMATS`), its options, and how to weight routed experts.
#[derive(Clone, Debug)]
pub struct ExportRequest<'a> {
    pub dir: &'a Path,
    pub out: &'a Path,
    pub force: bool,
    pub format: &'static dyn Format,
    pub options: ExportOptions,
    pub routing: RoutingArg,
    pub stats: Option<&'a Path>,
}

/// The registered format `name` (clap has checked it is one).
fn format_named(name: &str) -> Result<&'static dyn Format> {
    crate::export::lookup(name).ok_or_else(|| {
        Error::Usage(format!(
            "unknown format `{name}` (known: {})",
            crate::export::FORMATS
                .iter()
                .map(|f| f.name())
                .collect::<Vec<_>>()
                .join(", ")
        ))
    })
}

impl<'a> ExportRequest<'a> {
    /// `gse merge`: the dense format, or `--to-lora R` as `--format peft-lora --rank R`.
    pub fn from_merge(a: &'a MergeArgs) -> Result<Self> {
        let name = if a.to_lora.is_some() {
            "peft-lora"
        } else {
            "dense"
        };
        Ok(ExportRequest {
            dir: &a.dir,
            out: &a.out,
            force: a.force,
            format: format_named(name)?,
            options: ExportOptions {
                rank: a.to_lora,
                dtype: merge_dtype(a.dtype),
                original: a.original.clone(),
                init: a.init.clone(),
                base_model_name: a.base_model_name.clone(),
                prefix: None,
                modules: None,
                runtime: None,
            },
            routing: a.routing,
            stats: a.stats.as_deref(),
        })
    }

    /// `gse export --format F`.
    pub fn from_export(a: &'a ExportArgs) -> Result<Self> {
        Ok(ExportRequest {
            dir: &a.dir,
            out: &a.out,
            force: a.force,
            format: format_named(&a.format)?,
            options: ExportOptions {
                rank: a.rank,
                dtype: a.dtype.and_then(merge_dtype),
                original: a.original.clone(),
                init: a.init.clone(),
                base_model_name: a.base_model_name.clone(),
                prefix: a.prefix.clone(),
                modules: a.modules.clone(),
                runtime: a.runtime.as_deref().map(runtime_named).transpose()?,
            },
            routing: a.routing,
            stats: a.stats.as_deref(),
        })
    }
}

/// The serving runtime `--for` names (clap checks the value; this names the list).
fn runtime_named(name: &str) -> Result<&'static crate::serve::Runtime> {
    crate::serve::lookup(name).ok_or_else(|| {
        let names: Vec<&str> = crate::serve::RUNTIMES.iter().map(|r| r.name).collect();
        Error::Usage(format!(
            "`--for {name}`: not a runtime gse knows ({})",
            names.join(", ")
        ))
    })
}

/// What `gse check` replays: the adapter, the runtime, the model it is served on
/// (`None`: the adapter's `base_model_name_or_path`) and how the server is started.
pub struct CheckRequest<'a> {
    pub dir: &'a Path,
    pub runtime: &'static crate::serve::Runtime,
    pub model: Option<&'a str>,
    pub engine: crate::serve::Engine,
    pub revision: Option<&'a str>,
    pub offline: bool,
}

/// `gse check`: a `--max-lora-rank` the runtime does not accept is a usage error.
pub fn check(a: &CheckArgs) -> Result<CheckRequest<'_>> {
    let runtime = runtime_named(&a.runtime)?;
    if let Some(m) = a.max_lora_rank {
        if !runtime.max_ranks.contains(&m) {
            return Err(Error::Usage(format!(
                "`--max-lora-rank {m}`: {} accepts only {:?}",
                runtime.release, runtime.max_ranks
            )));
        }
    }
    Ok(CheckRequest {
        dir: &a.dir,
        runtime,
        model: a.model.as_deref(),
        engine: crate::serve::Engine {
            tower: a.tower_connector_lora,
            language_only: a.language_model_only,
            max_lora_rank: a.max_lora_rank,
        },
        revision: a.revision.as_deref(),
        offline: a.offline,
    })
}
