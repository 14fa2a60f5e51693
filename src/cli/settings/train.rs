//! `gse train`'s flags: the variants and the run's config.

use super::*;

/// The variants `gse train` runs (default: all but `head-only`) and the GSE layout
/// every variant's budget is matched to.
pub fn train_plan(args: &TrainArgs) -> Result<(Vec<lab::Variant>, ExpertLayout)> {
    positive("--lr-adapter", args.lr_adapter)?;
    positive("--lr-head", args.lr_head)?;
    if !(args.alpha.is_finite() && args.alpha >= 0.0) {
        return Err(Error::Usage(format!(
            "`--alpha` {} must be a finite non-negative number",
            args.alpha
        )));
    }
    let mut variants: Vec<lab::Variant> = Vec::new();
    for name in &args.variants {
        let v = lab::Variant::parse(name).ok_or_else(|| {
            Error::Usage(format!(
                "unknown variant `{name}` (known: {})",
                lab::Variant::ALL.map(lab::Variant::name).join(", ")
            ))
        })?;
        if !variants.contains(&v) {
            variants.push(v);
        }
    }
    if variants.is_empty() {
        variants = lab::Variant::DEFAULT.to_vec();
    }
    let layout = ExpertLayout::new(
        args.rank,
        args.experts.experts,
        args.experts.generalized,
        args.experts.top_k(),
    )?;
    for v in &variants {
        v.fits(&layout)?;
    }
    Ok((variants, layout))
}

/// The training run's configuration: the flags, the lab's fixed task definition
/// (`crate::lab::NOISE` …), the router std of the checkpoint and its hidden size.
pub fn train_config(
    args: &TrainArgs,
    seed: u64,
    layout: &ExpertLayout,
    router_std: f64,
    hidden: usize,
) -> lab::TrainConfig {
    let (train, heldout) = if args.probe_gradients {
        (args.probe_batches * args.batch_size, args.batch_size)
    } else {
        (args.train_samples, args.heldout_samples)
    };
    let data = lab::DataSpec {
        seed,
        skills: args.skills,
        train,
        heldout,
        noise: lab::NOISE,
        residual_ratio: lab::RESIDUAL_RATIO,
        teacher_rank: lab::TEACHER_RANK.min(hidden),
        teacher_strength: lab::TEACHER_STRENGTH,
        chunk: lab::CHUNK,
        action_dim: lab::ACTION_DIM,
    };
    lab::TrainConfig {
        seed,
        steps: args.steps,
        batch_size: args.batch_size,
        warmup_steps: (args.steps / 20).max(1),
        adapter: lab::optim::GroupSettings {
            lr: args.lr_adapter,
            weight_decay: 0.0,
        },
        head: lab::optim::GroupSettings {
            lr: args.lr_head,
            weight_decay: lab::WEIGHT_DECAY_HEAD,
        },
        clip_norm: lab::CLIP_NORM,
        alpha: args.alpha,
        eval_every: args.eval_every,
        shape: lab::GseShape {
            rank: layout.rank,
            experts: layout.num_experts,
            generalized: layout.num_generalized,
            top_k: layout.top_k,
            s_g: 2.0,
            s_base: 2.0,
            router_std,
            lora_scale: lab::LORA_SCALE,
        },
        data,
    }
}
