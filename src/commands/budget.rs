//! `gse budget`: the parameter budget of GSE experts (and an optional OpenVLA-OFT
//! action head) on a checkpoint, counted from its safetensors headers, or on a
//! Qwen3-VL `config.json`, counted from the layout the config implies; with
//! `--max-trainable-percent` it is a CI gate (exit 1 when over).

use std::path::Path;

use serde_json::{json, Value};

use super::{print_json, thousands, Context, Outcome};
use crate::cli::{ActionHeadArg, BudgetArgs};
use crate::error::{Error, Result};
use crate::gse::budget::{Budget, OftActionHead};
use crate::gse::layout::ExpertLayout;
use crate::io::checkpoint::Checkpoint;
use crate::io::TensorMeta;
use crate::model::plan::{Plan, TargetRule};

/// What the shapes were read from.
enum Source {
    /// A checkpoint's headers.
    Checkpoint { tensors: usize },
    /// A Qwen3-VL config.json.
    Config { model_type: String },
}

struct Loaded {
    metas: Vec<TensorMeta>,
    source: Source,
    /// The language model's hidden size `H`, read only when an action head needs it.
    hidden_size: Option<usize>,
}

/// A path to a `.json` file is a config; anything else is a checkpoint.
fn is_config_path(spec: &str) -> bool {
    Path::new(spec)
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"))
}

fn load(ctx: &Context, args: &BudgetArgs, want_hidden: bool) -> Result<Loaded> {
    if is_config_path(&args.model) {
        let path = Path::new(&args.model);
        if args.revision.is_some() {
            return Err(Error::Usage(format!(
                "`--revision` applies to hub ids, not to the config file `{}`",
                path.display()
            )));
        }
        let cfg = crate::model::synth::read_config(path)?;
        let bad = |reason: String| {
            Error::BadConfig {
            path: path.to_path_buf(),
            reason: format!(
                "{reason}; point `gse budget` at the checkpoint instead (a model directory, \
                 `.safetensors` file or hub id): its safetensors headers give the shapes of any architecture"
            ),
        }
        };
        let layout = crate::model::family::of_config(&cfg)
            .and_then(|f| {
                crate::model::layout::Layout::new(f, &cfg, crate::model::layout::Scale::Full)
            })
            .map_err(bad)?;
        let metas = layout.tensors(safetensors::Dtype::BF16).map_err(bad)?;
        let model_type = cfg
            .get("model_type")
            .and_then(Value::as_str)
            .unwrap_or_default()
            .to_string();
        return Ok(Loaded {
            metas,
            source: Source::Config { model_type },
            hidden_size: Some(config_hidden_size(&cfg, path)?),
        });
    }
    let ck = Checkpoint::open_with(
        &args.model,
        &ctx.hub(args.revision.as_deref(), args.offline),
    )?;
    let hidden_size = if want_hidden {
        Some(checkpoint_hidden_size(&ck)?)
    } else {
        None
    };
    Ok(Loaded {
        metas: ck.metas(),
        source: Source::Checkpoint {
            tensors: ck.tensors.len(),
        },
        hidden_size,
    })
}

/// `H` of a config, for an action head (`crate::model::config::hidden_size`).
fn config_hidden_size(cfg: &Value, path: &Path) -> Result<usize> {
    crate::model::config::hidden_size(cfg).map_err(|why| Error::BadConfig {
        path: path.to_path_buf(),
        reason: format!("`--action-head oft` needs the language model's hidden size, but {why}"),
    })
}

/// `H` from the checkpoint's config.json ([`config_hidden_size`]), checked against its
/// embedding.
fn checkpoint_hidden_size(ck: &Checkpoint) -> Result<usize> {
    let Some(cfg) = ck.config()? else {
        let why = match ck.source {
            crate::io::checkpoint::Source::File(_) => {
                "is a bare safetensors file (pass the model directory that holds its config.json)"
            }
            _ => "has no config.json",
        };
        return Err(Error::Usage(format!(
            "`--action-head oft` needs the language model's hidden size, but `{}` {why}",
            ck.display_path().display()
        )));
    };
    let hidden = config_hidden_size(&cfg, &ck.dir.join("config.json"))?;
    // The head is sized from the config: it must describe these tensors.
    if let Some(t) = ck
        .tensors
        .iter()
        .find(|t| t.name.ends_with("embed_tokens.weight") && t.shape.len() == 2)
    {
        if t.shape[1] != hidden {
            return Err(Error::BadConfig {
                path: ck.dir.join("config.json"),
                reason: format!(
                    "hidden size {hidden} disagrees with the checkpoint: `{}` is {:?}, so the OFT head cannot be sized",
                    t.name, t.shape
                ),
            });
        }
    }
    Ok(hidden)
}

pub fn run(ctx: &Context, args: BudgetArgs) -> Result<Outcome> {
    if let Some(x) = args.max_trainable_percent {
        if !x.is_finite() || x < 0.0 {
            return Err(Error::Usage(format!(
                "`--max-trainable-percent` must be a percentage ≥ 0, got {x}"
            )));
        }
    }
    let e = &args.experts;
    let layout = ExpertLayout::new(args.targets.rank, e.experts, e.generalized, e.top_k)?;
    let want_head = args.action_head == ActionHeadArg::Oft;
    if want_head && args.action_dim == 0 {
        return Err(Error::Usage("`--action-dim` must be at least 1".into()));
    }
    let loaded = load(ctx, &args, want_head)?;
    let plan = Plan::resolve(&loaded.metas, &TargetRule::from(&args.targets))?;
    let head = match (args.action_head, loaded.hidden_size) {
        (ActionHeadArg::Oft, Some(hidden_size)) => Some(OftActionHead {
            hidden_size,
            action_dim: args.action_dim,
        }),
        _ => None,
    };
    let base_params = loaded.metas.iter().map(TensorMeta::numel).sum();
    let budget = Budget::new(base_params, &plan, layout, head)?;
    if ctx.json {
        print_json(&report_json(&args, &loaded.source, &budget));
    } else {
        print_text(&args, &loaded.source, &budget);
    }
    if let Some(max) = args.max_trainable_percent {
        if budget.exceeds(max) {
            eprintln!(
                "budget exceeded: trainable parameters are {:.4}% of all parameters, over `--max-trainable-percent` {max} ({} of {})",
                budget.trainable_percent(),
                thousands(budget.trainable_params),
                thousands(budget.total_params)
            );
            return Ok(Outcome::CheckFailed);
        }
    }
    Ok(Outcome::Ok)
}

/// The JSON report (`formats/budget-json.md`).
fn report_json(args: &BudgetArgs, source: &Source, b: &Budget) -> Value {
    let head = b.action_head.map(|h| {
        json!({
            "kind": "oft",
            "hidden_size": h.hidden_size,
            "head_hidden": h.head_hidden(),
            "blocks": OftActionHead::BLOCKS,
            "action_dim": h.action_dim,
        })
    });
    let lora = b.comparable_lora().map(|c| {
        json!({
            "rank": c.rank,
            "exact": c.exact,
            "params": c.params,
            "params_per_rank": b.lora_params_per_rank,
            "rounding": "nearest, halves up",
        })
    });
    json!({
        "schema": 1,
        "model": args.model,
        "source": match source {
            Source::Checkpoint { .. } => "checkpoint",
            Source::Config { .. } => "config",
        },
        "expert_layout": b.layout,
        "base_params": b.base_params,
        "targets": b.targets,
        "skipped": b.skipped,
        "generalized_experts": b.generalized_experts,
        "specialized_experts": b.specialized_experts,
        "adapter_params": b.adapter_params,
        "router_params": b.router_params,
        "gse_params": b.gse_params,
        "action_head": head,
        "action_head_params": b.action_head_params,
        "trainable_params": b.trainable_params,
        "frozen_params": b.frozen_params,
        "total_params": b.total_params,
        "trainable_percent": b.trainable_percent(),
        "comparable_lora": lora,
        "max_trainable_percent": args.max_trainable_percent,
        "within_budget": args.max_trainable_percent.map(|x| !b.exceeds(x)),
        "by_kind": b.by_kind,
    })
}

/// `4437815808` → `4,437.82M`.
fn millions(n: u64) -> String {
    let s = format!("{:.2}", n as f64 / 1e6);
    let (int, frac) = s.split_once('.').unwrap_or((&s, "00"));
    let int: u64 = int.parse().unwrap_or(0);
    format!("{}.{frac}M", thousands(int))
}

fn print_text(args: &BudgetArgs, source: &Source, b: &Budget) {
    let l = &b.layout;
    let what = match source {
        Source::Checkpoint { tensors } => {
            format!("checkpoint, shapes from the safetensors headers of {tensors} tensors")
        }
        Source::Config { model_type } => {
            format!("config.json of model_type `{model_type}`, shapes derived from the config")
        }
    };
    println!(
        "{}: {what}; {} parameters",
        args.model,
        thousands(b.base_params)
    );
    println!(
        "experts per target: rank {} = {} generalized × rank {} + {} specialized × rank {}, top-{} routing",
        l.rank, l.num_generalized, l.generalized_rank, l.num_specialized, l.specialized_rank, l.top_k
    );
    println!(
        "targets: {} ({} linear weights skipped: min(out, in) < {})",
        b.targets, b.skipped, l.rank
    );
    println!();
    let header = [
        "kind",
        "targets",
        "shape",
        "adapter",
        "router",
        "GSE",
        "experts G + E",
    ];
    let mut rows: Vec<[String; 7]> = b
        .by_kind
        .iter()
        .map(|r| {
            [
                r.kind.clone(),
                r.targets.to_string(),
                format!("[{}, {}]", r.shape[0], r.shape[1]),
                thousands(r.adapter_params),
                thousands(r.router_params),
                thousands(r.gse_params),
                format!(
                    "{} + {}",
                    thousands(r.generalized_experts),
                    thousands(r.specialized_experts)
                ),
            ]
        })
        .collect();
    rows.push([
        "total".into(),
        b.targets.to_string(),
        String::new(),
        thousands(b.adapter_params),
        thousands(b.router_params),
        thousands(b.gse_params),
        format!(
            "{} + {}",
            thousands(b.generalized_experts),
            thousands(b.specialized_experts)
        ),
    ]);
    let mut width = header.map(str::len);
    for row in &rows {
        for (w, cell) in width.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    let line = |cells: [&str; 7]| {
        let mut s = String::new();
        for (i, cell) in cells.iter().enumerate() {
            let w = width[i];
            let cell = match i {
                0 | 2 => format!("{cell:<w$}"),
                _ => format!("{cell:>w$}"),
            };
            if i > 0 {
                s.push_str("  ");
            }
            s.push_str(&cell);
        }
        println!("{}", s.trim_end());
    };
    line(header);
    for row in &rows {
        line(row.each_ref().map(String::as_str));
    }
    println!();
    println!(
        "experts: {} generalized, {} specialized",
        thousands(b.generalized_experts),
        thousands(b.specialized_experts)
    );
    println!(
        "GSE params: {} (adapter {} + router {})",
        thousands(b.gse_params),
        thousands(b.adapter_params),
        thousands(b.router_params)
    );
    match b.action_head {
        Some(h) => println!(
            "action head params: {} (OpenVLA-OFT MLP: H = {}, h = {}, {} residual blocks, action dim {})",
            thousands(b.action_head_params),
            h.hidden_size,
            h.head_hidden(),
            OftActionHead::BLOCKS,
            h.action_dim
        ),
        None => println!("action head params: 0 (none; `--action-head oft` counts an OpenVLA-OFT head)"),
    }
    println!(
        "trainable params: {} || all params: {} || trainable%: {:.4}",
        thousands(b.trainable_params),
        thousands(b.total_params),
        b.trainable_percent()
    );
    println!(
        "frozen params: {} (the base model)",
        thousands(b.frozen_params)
    );
    println!(
        "in millions: GSE {}, action head {}, trainable {} ({:.2}%), frozen {}, total {}",
        millions(b.gse_params),
        millions(b.action_head_params),
        millions(b.trainable_params),
        b.trainable_percent(),
        millions(b.frozen_params),
        millions(b.total_params)
    );
    match b.comparable_lora() {
        Some(c) => println!(
            "comparable LoRA rank: {} (GSE params {} / {} per LoRA rank on these targets = {:.3}, rounded to the nearest integer, halves up; LoRA r={} spends {})",
            c.rank,
            thousands(b.gse_params),
            thousands(b.lora_params_per_rank),
            c.exact,
            c.rank,
            thousands(c.params)
        ),
        None => println!("comparable LoRA rank: none (no targets)"),
    }
    if let Some(max) = args.max_trainable_percent {
        println!(
            "gate: trainable {:.4}% {} `--max-trainable-percent` {max}",
            b.trainable_percent(),
            if b.exceeds(max) { ">" } else { "≤" }
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn millions_rounds_and_groups() {
        assert_eq!(millions(4_437_815_808), "4,437.82M");
        assert_eq!(millions(48_414_720), "48.41M");
        assert_eq!(millions(0), "0.00M");
    }

    #[test]
    fn config_paths() {
        assert!(is_config_path("a/config.json"));
        assert!(is_config_path("X.JSON"));
        assert!(!is_config_path("Qwen/Qwen3-VL-4B-Instruct"));
        assert!(!is_config_path("model.safetensors"));
    }
}
