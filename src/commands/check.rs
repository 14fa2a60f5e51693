//! `gse check ADAPTER --for vllm`: replay how a serving runtime loads a PEFT LoRA
//! adapter (`crate::serve`) against the model it is served on, list every tensor it
//! would ignore or refuse; exit 1 if any.

use std::path::Path;

use serde_json::json;

use super::{print_json, Context, Outcome};
use crate::cli::settings::{self, CheckRequest};
use crate::cli::CheckArgs;
use crate::error::Error;
use crate::io::checkpoint::Checkpoint;
use crate::io::TensorMeta;
use crate::model::synth::read_config;
use crate::serve::{Group, Report, Verdict};

pub fn run(ctx: &Context, args: CheckArgs) -> crate::Result<Outcome> {
    let req = settings::check(&args)?;
    let config_path = req.dir.join("adapter_config.json");
    let config = read_config(&config_path)?;
    let weights = req.dir.join("adapter_model.safetensors");
    if !weights.exists() && req.dir.join("adapter_model.bin").exists() {
        return Err(Error::Usage(format!(
            "`{}`: gse reads adapters stored as adapter_model.safetensors, this one has adapter_model.bin",
            req.dir.display()
        )));
    }
    let adapter = Checkpoint::open_with(&weights.to_string_lossy(), &ctx.hub(None, true))?;
    let spec = match (
        req.model,
        config
            .get("base_model_name_or_path")
            .and_then(|v| v.as_str()),
    ) {
        (Some(m), _) => m.to_string(),
        (None, Some(m)) if !m.is_empty() => m.to_string(),
        _ => {
            return Err(Error::Usage(format!(
            "`{}` names no base_model_name_or_path: give the model it is served on with `--model`",
            config_path.display()
        )))
        }
    };
    let (model_config, model) = served_model(ctx, &req, &spec)?;
    let serving = req
        .runtime
        .serving(&model_config)
        .map_err(|e| Error::Usage(format!("`{spec}`: {e}")))?;
    let report = crate::serve::check(
        req.runtime,
        serving,
        &model,
        &config,
        &adapter.metas(),
        &req.engine,
    );
    if ctx.json {
        let mut v = serde_json::to_value(&report).unwrap_or_default();
        if let Some(o) = v.as_object_mut() {
            o.insert("schema".into(), json!(1));
            o.insert("adapter".into(), json!(req.dir));
            o.insert("model".into(), json!(spec));
            o.insert("ok".into(), json!(report.ok()));
            o.insert(
                "server_options".into(),
                json!(server_options(&req, &report)),
            );
        }
        print_json(&v);
    } else {
        print_text(&req, &spec, &report);
    }
    Ok(if report.ok() {
        Outcome::Ok
    } else {
        Outcome::CheckFailed
    })
}

/// The `config.json` and the tensors (names as stored) of the model `spec`: a
/// checkpoint, or a config.json whose family's layout gives them.
fn served_model(
    ctx: &Context,
    req: &CheckRequest,
    spec: &str,
) -> crate::Result<(serde_json::Value, Vec<TensorMeta>)> {
    let path = Path::new(spec);
    if spec.ends_with(".json") && path.is_file() {
        let cfg = read_config(path)?;
        let family = crate::model::family::of_config(&cfg)
            .map_err(|e| Error::Usage(format!("`{spec}`: {e}")))?;
        let tensors =
            crate::model::layout::Layout::new(family, &cfg, crate::model::layout::Scale::Full)
                .and_then(|l| l.tensors(safetensors::Dtype::BF16))
                .map_err(|e| Error::Usage(format!("`{spec}`: {e}")))?;
        return Ok((cfg, tensors));
    }
    let ck = Checkpoint::open_with(spec, &ctx.hub(req.revision, req.offline))?;
    let cfg = ck.config()?.ok_or_else(|| {
        Error::Usage(format!(
            "`{spec}` has no config.json: its model family (and so the runtime's names) is unknown"
        ))
    })?;
    Ok((cfg, ck.metas()))
}

/// The server options the adapter needs, as far as the report shows.
fn server_options(req: &CheckRequest, r: &Report) -> Vec<String> {
    let rt = req.runtime;
    let mut out = vec![rt.lora_option.to_string()];
    if let Some(m) = req.engine.max_lora_rank.or(r.max_lora_rank) {
        out.push(format!("{} {m}", rt.rank_option));
    }
    if r.applied_in(Group::Tower) + r.applied_in(Group::Connector) > 0 {
        out.push(rt.tower_option.to_string());
    }
    if req.engine.language_only {
        out.push(rt.language_only_option.to_string());
    }
    out
}

fn print_text(req: &CheckRequest, spec: &str, r: &Report) {
    let applied = r
        .tensors
        .iter()
        .filter(|f| f.verdict == Verdict::Applied)
        .count();
    println!(
        "{} ({}): {} of {} tensors of `{}` applied on `{spec}` (language {}, tower {}, connector {}); rules: {}",
        r.runtime,
        r.release,
        applied,
        r.tensors.len(),
        req.dir.display(),
        r.applied_in(Group::Language),
        r.applied_in(Group::Tower),
        r.applied_in(Group::Connector),
        r.source
    );
    for why in &r.refusals {
        println!("refused: {why}");
    }
    for ((kind, why), fs) in r.by_reason() {
        let word = match kind {
            0 => "refused (the whole adapter)",
            1 => "ignored",
            _ => "not known to apply",
        };
        println!("{word}: {} tensors: {why}", fs.len());
        // One line per module: its factors' tensor names folded into one.
        let mut modules: Vec<(String, Vec<&str>)> = Vec::new();
        for f in fs {
            let m = f.module.clone().unwrap_or_default();
            match modules.iter_mut().find(|(k, _)| *k == m && !m.is_empty()) {
                Some((_, ts)) => ts.push(&f.tensor),
                None => modules.push((m, vec![&f.tensor])),
            }
        }
        for (m, ts) in modules {
            let names = match ts.as_slice() {
                [a, b] if a.replace(".lora_A.", ".lora_B.") == *b => {
                    a.replace(".lora_A.", ".lora_{A,B}.")
                }
                _ => ts.join(", "),
            };
            if m.is_empty() {
                println!("  {names}");
            } else {
                println!("  {names}  ->  {m}");
            }
        }
    }
    let verdict = if r.ok() {
        "ok: every tensor is applied"
    } else if r.refused() {
        "FAILED: the runtime refuses this adapter"
    } else {
        "FAILED: some tensors would change nothing"
    };
    println!(
        "{verdict}; server options: {}",
        server_options(req, r).join(" ")
    );
}
