//! `gse verify`: open the adapter directory, its `base/` and the original checkpoint,
//! run every check (`crate::verify`), print the report; exit 1 when a check fails.

use std::collections::BTreeMap;

use super::{print_json, thousands, Context, Outcome};
use crate::cli::VerifyArgs;
use crate::gse::adapter::Adapter;
use crate::gse::backbone::Backbone;
use crate::io::checkpoint::Checkpoint;
use crate::verify::{Failure, Report, VerifyOptions};

pub fn run(ctx: &Context, args: VerifyArgs) -> crate::Result<Outcome> {
    let adapter = Adapter::open(&args.dir)?;
    let hub = ctx.hub(args.revision.as_deref(), args.offline);
    let original = Checkpoint::open_with(&args.original, &hub)?;
    // A directory without `base/` rebuilds W̃0 from the model it is verified against
    // (its own map of it: the backbone owns what it reads).
    let given = adapter
        .config
        .original
        .is_some()
        .then(|| Checkpoint::open_with(&args.original, &hub))
        .transpose()?;
    let base = Backbone::open(&adapter, given, &hub)?;
    if adapter.config.base_model != args.original {
        ctx.reporter.debug(&format!(
            "note: adapter_config.json names `{}` as its base model; checking against `{}`",
            adapter.config.base_model, args.original
        ));
    }
    let report = crate::verify::run(
        &adapter,
        &base,
        &original,
        &args.original,
        &VerifyOptions {
            strict: args.strict,
            threads: ctx.threads,
        },
        &ctx.reporter,
    )?;
    for w in &report.warnings {
        ctx.reporter.warn(w);
    }
    if ctx.json {
        print_json(&serde_json::to_value(&report).unwrap_or_default());
    } else {
        print_text(&report);
    }
    Ok(if report.ok {
        Outcome::Ok
    } else {
        Outcome::CheckFailed
    })
}

fn print_text(r: &Report) {
    // One line per failing target, then one per failure outside any target.
    let mut by_target: BTreeMap<&str, Vec<&Failure>> = BTreeMap::new();
    let mut other: Vec<&Failure> = Vec::new();
    for f in &r.failures {
        match &f.target {
            Some(t) => by_target.entry(t).or_default().push(f),
            None => other.push(f),
        }
    }
    for t in &r.per_target {
        if let Some(fs) = by_target.remove(t.module.as_str()) {
            let parts: Vec<String> = fs
                .iter()
                .map(|f| format!("{} `{}`: {}", f.check, f.tensor, f.message))
                .collect();
            println!("FAIL {}: {}", t.module, parts.join("; "));
        }
    }
    for (t, fs) in by_target {
        let parts: Vec<String> = fs
            .iter()
            .map(|f| format!("{} `{}`: {}", f.check, f.tensor, f.message))
            .collect();
        println!("FAIL {t}: {}", parts.join("; "));
    }
    for f in other {
        println!(
            "FAIL {} `{}` ({}): {}",
            f.check, f.tensor, f.file, f.message
        );
    }
    if let Some(g) = &r.reference_gap {
        println!(
            "reference convention: W0 − E[W_eq] = (1 − 1/E)·(1/ρ)·Σ_i U_i Σ_i V_iᵀ (G = 1, ρ = {}), by target kind:",
            g.rho
        );
        let w = g.by_kind.iter().map(|k| k.kind.len()).max().unwrap_or(0);
        for k in &g.by_kind {
            println!(
                "  {:<w$}  ×{:<3}  ‖gap‖_F/‖W0‖_F {:.3e} (max {:.3e})  max |gap| {:.3e}",
                k.kind, k.targets, k.rel_fro, k.max_rel_fro, k.max_abs
            );
        }
    }
    let status = if r.ok {
        "ok".to_string()
    } else {
        format!(
            "FAILED ({} failure{})",
            r.failures.len(),
            if r.failures.len() == 1 { "" } else { "s" }
        )
    };
    println!(
        "verify `{}` against `{}` ({} convention, {}): {} targets, {} tensors: {status}",
        r.dir,
        r.base_model,
        r.convention,
        if r.at_init { "at init" } else { "trained" },
        r.targets,
        r.tensors
    );
    if let (Some(rel), Some(abs), Some(ratio)) =
        (r.max_rel_error, r.max_abs_error, r.max_storage_ratio)
    {
        let what = if r.reference_gap.is_some() {
            "E[W_eq] − W0 (gap included)"
        } else {
            "E[W_eq] = W0"
        };
        println!(
            "  {what}: max abs error {abs:.3e}, max relative Frobenius error {rel:.3e} (`{}`); storage rounding within ½ulp(W̃0): worst ratio {ratio:.3}",
            r.worst_target.as_deref().unwrap_or("")
        );
    } else if !r.at_init {
        println!(
            "  trained adapter: invariant, rounding, scale-rule and SVD certificate checks skipped"
        );
    }
    if let (Some(res), Some(b)) = (r.max_svd_residual, r.svd_residual_bound) {
        println!("  SVD certificate: worst residual {res:.3e} (bound {b:.3e})");
    }
    println!(
        "  parameters: {} in the adapter, {} by `gse budget`; untouched tensors: {}/{} byte-identical",
        thousands(r.params.counted),
        r.params.budget.map(thousands).unwrap_or_else(|| "n/a".into()),
        r.untouched.identical,
        r.untouched.tensors
    );
    println!(
        "  read {:.1} MB in {:.2} s ({:.0} MB/s)",
        r.bytes_read as f64 / 1e6,
        r.seconds,
        r.read_mb_per_s
    );
}
