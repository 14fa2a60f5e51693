//! `gse init`'s flags (the expert layout, the adapter spec, `--part`) and `gse extract`'s.

use super::*;

/// The expert layout of `gse init`'s flags, ablations applied (`no-generalized`: every
/// expert specialized; `no-specialized`: every expert generalized, nothing routed).
pub fn init_layout(args: &InitArgs) -> Result<ExpertLayout> {
    let generalized = match args.ablation {
        Some(AblationArg::NoGeneralized) => 0,
        Some(AblationArg::NoSpecialized) => args.experts.experts,
        _ => args.experts.generalized,
    };
    let top_k = if generalized == args.experts.experts {
        // Nothing is routed: a `--top-k` given with it is a contradiction, not dropped.
        if let Some(k) = args.experts.top_k {
            return Err(Error::Usage(format!(
                "`--top-k {k}` routes specialized experts, but {} has none",
                if args.ablation == Some(AblationArg::NoSpecialized) {
                    "`--ablation no-specialized`"
                } else {
                    "`--generalized` = `--experts`"
                }
            )));
        }
        0
    } else {
        args.experts.top_k()
    };
    ExpertLayout::new(args.targets.rank, args.experts.experts, generalized, top_k)
}

/// What `gse init`'s flags ask for, given the model's `config.json` (for the router's
/// default std, its `initializer_range`).
pub fn init_spec(
    args: &InitArgs,
    model_config: Option<&serde_json::Value>,
    seed: u64,
) -> Result<AdapterSpec> {
    match args.method {
        MethodArg::Gse => {}
        MethodArg::Pissa => return plain_lora_spec(args, seed, "pissa", Init::Svd),
        MethodArg::Olora => return plain_lora_spec(args, seed, "olora", Init::Qr),
    }
    if let Some(a) = args.alpha {
        return Err(Error::Usage(format!(
            "`--alpha {a}` is the LoRA α of `--method pissa|olora`; GSE's scales are `--s-g` and `--s-base`"
        )));
    }
    let layout = init_layout(args)?;
    let initializer_range = match (args.router_std, model_config) {
        // `--router-std` wins: the config's value is not read.
        (None, Some(cfg)) => crate::model::config::initializer_range(cfg).map_err(|reason| {
            Error::Usage(format!(
                "the model's config.json: {reason}; pass `--router-std X` to set the router's init std"
            ))
        })?,
        _ => None,
    };
    let router_std = args.router_std.or(initializer_range).unwrap_or(0.02);
    // Values stored as f32 (the router, the scales) must be normal f32 numbers, and a
    // std beyond 1000 overflows the factors of the no-svd ablation long before use.
    if !(router_std.is_finite() && (0.0..=1e3).contains(&router_std)) {
        return Err(Error::Usage(format!(
            "`--router-std` {router_std} must be a finite number from 0 to 1000"
        )));
    }
    let normal = f64::from(f32::MIN_POSITIVE);
    for (flag, v) in [("--s-g", args.s_g), ("--s-base", args.s_base)] {
        if !(v.is_finite() && (normal..=1e30).contains(&v)) {
            return Err(Error::Usage(format!(
                "`{flag}` {v} must be a positive number from {normal:e} (the smallest normal f32) to 1e30"
            )));
        }
    }
    let svd = svd_options(args.svd, args.svd_tol)?;
    if args.gradient_scale_balancing && args.convention == ConventionArg::Paper {
        return Err(Error::Usage(
            "`--gradient-scale-balancing` applies to `--convention reference` only; the paper convention balances \
             with `--specialized-scaling trace-inverse` (its default)"
                .into(),
        ));
    }
    let convention = match args.convention {
        ConventionArg::Paper => Convention::Paper,
        ConventionArg::Reference => Convention::Reference,
    };
    let specialized_scaling = match (
        convention,
        args.specialized_scaling,
        args.gradient_scale_balancing,
    ) {
        // Without an SVD there is no spectrum to balance: the no-svd ablation's
        // specialized scales are the convention's constant ones.
        (Convention::Paper, _, _) if args.ablation == Some(AblationArg::NoSvd) => {
            SpecializedScaling::Constant
        }
        (Convention::Reference, _, _) if args.ablation == Some(AblationArg::NoSvd) => {
            SpecializedScaling::Sqrt3EtaNOverR
        }
        (Convention::Paper, ScalingArg::TraceInverse, _) => SpecializedScaling::TraceInverse,
        (Convention::Paper, ScalingArg::Constant, _) => SpecializedScaling::Constant,
        (Convention::Reference, _, true) => SpecializedScaling::TraceInverse,
        (Convention::Reference, _, false) => SpecializedScaling::Sqrt3EtaNOverR,
    };
    let spec = AdapterSpec {
        convention,
        init: if args.ablation == Some(AblationArg::NoSvd) {
            Init::NoSvd
        } else {
            Init::Svd
        },
        layout,
        s_g: args.s_g,
        s_base: args.s_base,
        specialized_scaling,
        router_std,
        adapter_dtype: match args.adapter_dtype {
            AdapterDtypeArg::F32 => AdapterDtype::F32,
            AdapterDtypeArg::Bf16 => AdapterDtype::Bf16,
        },
        base_dtype: match args.base_dtype {
            BaseDtypeArg::Same => BaseDtype::Same,
            BaseDtypeArg::F32 => BaseDtype::F32,
        },
        svd,
        seed,
        base_model: args.model.model.clone(),
        file_layout: FileLayout::Gse,
    };
    Ok(spec)
}

/// The spec of `--method pissa|olora`: one generalized expert of rank R and no
/// specialized ones, convention `paper`, `s_g = α/R`, factors in f32, stored in PEFT's
/// LoRA layout. PiSSA is then exactly GSE's generalized expert (`B = U·(Σ/s)^{1/2}`,
/// `A = (Σ/s)^{1/2}·Vᵀ`, residual `W − s·B·A`: PEFT's `pissa_init`); OLoRA takes
/// `B = Q[:, :R]`, `A = R[:R]` (PEFT's `olora_init`). Flags of GSE's method are refused.
fn plain_lora_spec(args: &InitArgs, seed: u64, method: &str, init: Init) -> Result<AdapterSpec> {
    let gse_only = [
        (
            "--convention reference",
            args.convention != ConventionArg::Paper,
        ),
        ("--ablation", args.ablation.is_some()),
        ("--router-std", args.router_std.is_some()),
        ("--gradient-scale-balancing", args.gradient_scale_balancing),
        ("--top-k", args.experts.top_k.is_some()),
        ("--experts", args.experts.experts != 8),
        ("--generalized", args.experts.generalized != 1),
        ("--s-g", args.s_g != 2.0),
        ("--s-base", args.s_base != 2.0),
        (
            "--specialized-scaling",
            args.specialized_scaling != ScalingArg::TraceInverse,
        ),
        ("--part", args.shard.is_some()),
        (
            "--adapter-dtype bf16",
            args.adapter_dtype != AdapterDtypeArg::F32,
        ),
        // PEFT's plain LoRA of a fused expert tensor is a `ParamWrapper` at one rank
        // for all experts (formats/peft-lora.md), not one LoRA per expert.
        ("--moe-experts", args.targets.moe_experts),
        ("--include-routers", args.targets.include_routers),
    ];
    if let Some((flag, _)) = gse_only.iter().find(|(_, given)| *given) {
        return Err(Error::Usage(format!(
            "`{flag}` does not apply to `--method {method}` (a plain LoRA: rank `--rank`, scaling `--alpha`/R){}",
            if *flag == "--part" {
                "; a PiSSA/OLoRA init is not split into parts yet"
            } else {
                ""
            }
        )));
    }
    let r = args.targets.rank;
    let alpha = args.alpha.unwrap_or(r as f64);
    let s_g = alpha / r as f64;
    let normal = f64::from(f32::MIN_POSITIVE);
    if !(alpha.is_finite() && (normal..=1e30).contains(&s_g)) {
        return Err(Error::Usage(format!(
            "`--alpha {alpha}` must be positive, with α/R from {normal:e} to 1e30"
        )));
    }
    Ok(AdapterSpec {
        convention: Convention::Paper,
        init,
        layout: ExpertLayout::new(r, 1, 1, 0)?,
        s_g,
        s_base: 2.0,
        specialized_scaling: SpecializedScaling::Constant,
        router_std: 0.0,
        adapter_dtype: AdapterDtype::F32,
        base_dtype: match args.base_dtype {
            BaseDtypeArg::Same => BaseDtype::Same,
            BaseDtypeArg::F32 => BaseDtype::F32,
        },
        svd: svd_options(args.svd, args.svd_tol)?,
        seed,
        base_model: args.model.model.clone(),
        file_layout: FileLayout::PeftLora,
    })
}

/// Which part of how many a `--part` value names: `I/N` (0-based `I`), or `env/N`
/// with the index from the scheduler's environment: a Kubernetes Indexed Job's
/// `JOB_COMPLETION_INDEX`, else a SLURM array's `SLURM_ARRAY_TASK_ID` minus
/// `SLURM_ARRAY_TASK_MIN` (checked against `SLURM_ARRAY_TASK_COUNT` when set). `N` is
/// at most `targets`, the plan's targets (every part holds at least one), which is
/// checked before anything is sized by `N`.
pub fn shard(
    value: &str,
    targets: usize,
    env: impl Fn(&str) -> Option<String>,
) -> Result<(usize, usize)> {
    let bad = |why: String| Error::Usage(format!("`--part {value}`: {why}"));
    let (i, n) = value
        .split_once('/')
        .ok_or_else(|| bad("expected I/N (0-based I) or env/N".into()))?;
    let n: usize = n
        .parse()
        .ok()
        .filter(|&n| n >= 1)
        .ok_or_else(|| bad(format!("N `{n}` is not a count ≥ 1")))?;
    if n > targets {
        return Err(bad(format!(
            "N = {n} is more than the {targets} targets of the plan (each part holds at least one)"
        )));
    }
    let num = |k: &str| -> Result<Option<usize>> {
        match env(k) {
            None => Ok(None),
            Some(v) => v
                .trim()
                .parse()
                .map(Some)
                .map_err(|_| bad(format!("`{k}` = `{v}` is not a non-negative integer"))),
        }
    };
    let i = if i == "env" {
        if let Some(i) = num("JOB_COMPLETION_INDEX")? {
            i
        } else if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let i = id.checked_sub(min).ok_or_else(|| {
                bad(format!(
                    "SLURM_ARRAY_TASK_ID {id} is below SLURM_ARRAY_TASK_MIN {min}"
                ))
            })?;
            if let Some(count) = num("SLURM_ARRAY_TASK_COUNT")? {
                if count != n {
                    return Err(bad(format!(
                        "the SLURM array has {count} tasks (SLURM_ARRAY_TASK_COUNT), not N = {n}"
                    )));
                }
            }
            i
        } else {
            return Err(bad(
                "neither JOB_COMPLETION_INDEX (a Kubernetes Indexed Job) nor SLURM_ARRAY_TASK_ID (a SLURM job array) is set"
                    .into(),
            ));
        }
    } else {
        i.parse()
            .map_err(|_| bad(format!("I `{i}` is not a non-negative integer")))?
    };
    if i >= n {
        return Err(bad(format!("part index {i} is not below N = {n}")));
    }
    Ok((i, n))
}

/// `gse init`'s flags resolved against the checkpoint.
pub struct InitRequest {
    pub settings: InitSettings,
    pub rule: TargetRule,
    /// The targets (at least one).
    pub plan: Plan,
    /// `--part I/N` (formerly `--shard`): this run's part `I` of `N`.
    pub part: Option<(usize, usize)>,
}

/// Resolves `gse init`'s flags against `ck`: the spec (with the config's router std),
/// the target plan (an error when it holds no target), the adapter-only record of
/// `--no-base` (the original's provenance; its hashes are taken as it streams), and
/// the part of a sharded run (`env` reads the scheduler's variables).
pub fn init(
    args: &InitArgs,
    ck: &Checkpoint,
    seed: u64,
    env: impl Fn(&str) -> Option<String>,
) -> Result<InitRequest> {
    let spec = init_spec(args, ck.config()?.as_ref(), seed)?;
    let rule = TargetRule::from(&args.targets);
    let plan = Plan::resolve(&ck.metas(), &rule)?;
    if plan.targets.is_empty() {
        return Err(Error::Usage(format!(
            "no target weights in `{}` (rank {}, {} linear weights skipped)",
            args.model.model,
            args.targets.rank,
            plan.skipped.len()
        )));
    }
    let mut settings = InitSettings::new(&spec);
    if spec.file_layout == FileLayout::PeftLora {
        let model_config = ck.config()?;
        // PEFT names each LoRA by its module path: the family's prefix table is
        // recorded when it renames a target, so every reader keys the directory as it
        // was written (a checkpoint named by its module paths records none).
        let prefixes = crate::model::family::module_prefixes(model_config.as_ref());
        if plan
            .targets
            .iter()
            .any(|t| crate::model::family::module_path(prefixes, &t.module) != t.module.as_str())
        {
            settings.config.module_prefixes = prefixes.to_vec();
        }
        settings.peft = Some(crate::gse::init::PeftInit {
            alpha: args.alpha.unwrap_or(args.targets.rank as f64),
            base_model_name: ck.provenance()?.0,
            model_config,
        });
    }
    if args.no_base {
        let (source, revision) = ck.provenance()?;
        settings.config.original = Some(OriginalRecord::new(source, revision));
    }
    let part = args
        .shard
        .as_deref()
        .map(|v| shard(v, plan.targets.len(), env))
        .transpose()?;
    Ok(InitRequest {
        settings,
        rule,
        plan,
        part,
    })
}

/// `gse extract`'s flags resolved against BASE.
pub struct ExtractRequest {
    pub rank: RankRule,
    pub svd: SvdOptions,
    pub rule: TargetRule,
    /// The targets (at least one), resolved on BASE.
    pub plan: Plan,
    /// `--part I/N` (`--shard`): this run's part `I` of `N`, as for init ([`shard`]).
    pub part: Option<(usize, usize)>,
}

/// Resolves `gse extract`'s flags: the rank rule (`--rank R`, or `--energy E` with
/// `0 < E ≤ 1` and an optional `--max-rank`), the SVD options, and the target plan on
/// `base` (every linear weight, whatever its size: a target's rank is capped at
/// `min(out, in)`; an error when it holds none), and the part of a sharded run
/// (`env` reads the scheduler's variables).
pub fn extract(
    args: &ExtractArgs,
    base: &Checkpoint,
    env: impl Fn(&str) -> Option<String>,
) -> Result<ExtractRequest> {
    let rank = match (args.rank, args.energy) {
        (Some(r), None) => RankRule::Fixed(r),
        (None, Some(e)) if e > 0.0 && e <= 1.0 => RankRule::Energy {
            share: e,
            max: args.max_rank,
        },
        (None, Some(e)) => {
            return Err(Error::Usage(format!(
                "`--energy {e}`: expected a share of ‖ΔW‖² in (0, 1]"
            )))
        }
        _ => {
            return Err(Error::Usage(
                "give one of `--rank R` and `--energy E`".into(),
            ))
        }
    };
    let svd = svd_options(args.svd, args.svd_tol)?;
    let rule = TargetRule {
        rank: 0,
        include: args.targets.clone(),
        exclude: args.excludes.clone(),
        include_routers: false,
        moe_experts: args.moe_experts,
    };
    let plan = Plan::resolve(&base.metas(), &rule)?;
    if plan.targets.is_empty() {
        return Err(Error::Usage(format!(
            "no target weights in `{}` ({} linear weights skipped)",
            args.base,
            plan.skipped.len()
        )));
    }
    let part = args
        .shard
        .as_deref()
        .map(|v| shard(v, plan.targets.len(), env))
        .transpose()?;
    Ok(ExtractRequest {
        rank,
        svd,
        rule,
        plan,
        part,
    })
}
