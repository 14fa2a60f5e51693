//! `gse budget`, `gse synth` and `gse import`: which input, read how.

use super::*;

/// What `gse budget` counts: a config file, or a checkpoint (directory, file, hub id).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum BudgetInput {
    Config(std::path::PathBuf),
    Checkpoint(String),
}

/// `gse budget`'s flags resolved.
#[derive(Clone, Debug)]
pub struct BudgetRequest {
    pub input: BudgetInput,
    pub layout: ExpertLayout,
    /// The OFT action head's action dimension, when one is counted.
    pub action_dim: Option<usize>,
}

/// A path to a `.json` file is a config; anything else is a checkpoint.
fn is_config_path(spec: &str) -> bool {
    Path::new(spec)
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"))
}

/// Resolves `gse budget`'s flags: the input, the expert layout, the action head, the
/// gate.
pub fn budget(args: &BudgetArgs) -> Result<BudgetRequest> {
    if let Some(x) = args.max_trainable_percent {
        if !x.is_finite() || x < 0.0 {
            return Err(Error::Usage(format!(
                "`--max-trainable-percent` must be a percentage ≥ 0, got {x}"
            )));
        }
    }
    let e = &args.experts;
    let layout = ExpertLayout::new(args.targets.rank, e.experts, e.generalized, e.top_k())?;
    let input = if is_config_path(&args.model) {
        if args.revision.is_some() {
            return Err(Error::Usage(format!(
                "`--revision` applies to hub ids, not to the config file `{}`",
                args.model
            )));
        }
        BudgetInput::Config(args.model.clone().into())
    } else {
        BudgetInput::Checkpoint(args.model.clone())
    };
    Ok(BudgetRequest {
        input,
        layout,
        action_dim: (args.action_head == ActionHeadArg::Oft).then_some(args.action_dim),
    })
}

/// `gse synth`'s flags resolved: the plan of the checkpoint to write, and where its
/// config came from (the built-in size's name, or the config file's path).
pub fn synth(args: &SynthArgs, seed: u64) -> Result<(SynthPlan, String)> {
    let (config, source, default_scale) = match &args.config {
        Some(p) => (read_config(p)?, p.display().to_string(), Scale::Tiny),
        None => {
            let (_, size, text) = crate::model::family::size(&args.model).ok_or_else(|| {
                Error::Usage(format!(
                    "unknown built-in model `{}` (known: {})",
                    args.model,
                    crate::model::family::size_names().join(", ")
                ))
            })?;
            let config = serde_json::from_str(text).map_err(|e| {
                Error::Usage(format!("internal: built-in config `{}`: {e}", args.model))
            })?;
            (config, args.model.clone(), size.scale)
        }
    };
    let scale = match args.scale {
        Some(ScaleArg::Tiny) => Scale::Tiny,
        Some(ScaleArg::Full) => Scale::Full,
        None => default_scale,
    };
    let plan =
        SynthPlan::new(&config, scale, args.dtype.into(), args.shards, seed).map_err(|reason| {
            Error::BadConfig {
                path: source.clone().into(),
                reason,
            }
        })?;
    Ok((plan, source))
}

/// `gse import`'s input: a safetensors file (a `torch.save` file is refused with the
/// conversion to run), and a valid `--prefix`.
pub fn import_file(args: &ImportArgs) -> Result<&Path> {
    let ImportFormatArg::VlaGse = args.format;
    crate::export::vla_gse::check_prefix(&args.prefix)?;
    let ext = args.file.extension().and_then(|e| e.to_str()).unwrap_or("");
    if matches!(ext, "pt" | "pth" | "bin" | "ckpt") {
        return Err(Error::Usage(format!(
            "`{}` is a torch.save file; gse reads safetensors\nhint: python -c \"from gse_torch.vla_gse import pt_to_safetensors; pt_to_safetensors('{}', 'ckpt.safetensors')\" (drops the alias keys), then import ckpt.safetensors",
            args.file.display(),
            args.file.display()
        )));
    }
    Ok(&args.file)
}
