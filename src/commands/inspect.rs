//! `gse inspect`: tensors, dtypes, checkpoint files, totals and the target plan
//! (headers only).

use std::collections::BTreeMap;

use serde_json::json;

use super::{human_bytes, print_json, thousands, Context, Outcome};
use crate::cli::InspectArgs;
use crate::io::checkpoint::Checkpoint;
use crate::io::dtype::dtype_name;
use crate::model::plan::{fold_indices, Plan, TargetRule};

/// Rows folded by layer index: (pattern, shape, dtype) → count, in first-seen order.
fn fold<'a>(
    items: impl Iterator<Item = (&'a str, String, String)>,
) -> Vec<(String, String, String, usize)> {
    let mut order: Vec<(String, String, String)> = Vec::new();
    let mut count: BTreeMap<(String, String, String), usize> = BTreeMap::new();
    for (name, shape, dtype) in items {
        let key = (fold_indices(name), shape, dtype);
        let c = count.entry(key.clone()).or_insert(0);
        if *c == 0 {
            order.push(key);
        }
        *c += 1;
    }
    order
        .into_iter()
        .map(|k| {
            let c = count[&k];
            (k.0, k.1, k.2, c)
        })
        .collect()
}

fn shape_str(shape: &[usize]) -> String {
    format!(
        "[{}]",
        shape
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    )
}

pub fn run(ctx: &Context, args: InspectArgs) -> crate::Result<Outcome> {
    let ck = Checkpoint::open_with(
        &args.model.model,
        &ctx.hub(args.model.revision.as_deref(), args.model.offline),
    )?;
    let plan = Plan::resolve(&ck.metas(), &TargetRule::from(&args.targets))?;
    let mut dtypes: BTreeMap<String, usize> = BTreeMap::new();
    for t in &ck.tensors {
        *dtypes.entry(dtype_name(t.dtype)).or_default() += 1;
    }
    let target_params: u64 = plan
        .targets
        .iter()
        .map(|t| (t.shape[0] * t.shape[1]) as u64)
        .sum();
    if ctx.json {
        let tensors: Vec<_> = ck
            .tensors
            .iter()
            .map(|t| json!({"name": t.name, "dtype": dtype_name(t.dtype), "shape": t.shape, "file": ck.shards[t.shard].file_name}))
            .collect();
        let shards: Vec<_> = ck
            .shards
            .iter()
            .map(
                |s| json!({"file": s.file_name, "tensors": s.tensors.len(), "bytes": s.file_len()}),
            )
            .collect();
        let targets: Vec<_> = plan
            .targets
            .iter()
            .map(|t| json!({"name": t.name, "shape": t.shape, "dtype": t.dtype.name(), "kind": t.kind}))
            .collect();
        print_json(&json!({
            "schema": 1,
            "model": args.model.model,
            "dir": ck.dir,
            "sharded": ck.index.is_some(),
            "shards": shards,
            "num_tensors": ck.tensors.len(),
            "total_params": ck.total_params(),
            "total_bytes": ck.total_bytes(),
            "dtypes": dtypes,
            "rank": args.targets.rank,
            "num_targets": plan.targets.len(),
            "target_params": target_params,
            "tensors": tensors,
            "targets": targets,
            "skipped": plan.skipped,
        }));
        return Ok(Outcome::Ok);
    }
    println!(
        "{}: {} tensors, {} parameters, {} in {} file{}",
        args.model.model,
        ck.tensors.len(),
        thousands(ck.total_params()),
        human_bytes(ck.total_bytes()),
        ck.shards.len(),
        if ck.shards.len() == 1 { "" } else { "s" }
    );
    for s in &ck.shards {
        println!(
            "  {}  {} tensors  {}",
            s.file_name,
            s.tensors.len(),
            human_bytes(s.file_len() as u64)
        );
    }
    println!(
        "dtypes: {}",
        dtypes
            .iter()
            .map(|(d, n)| format!("{d} ×{n}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!();
    println!("tensors:");
    if args.all_tensors {
        for t in &ck.tensors {
            println!(
                "  {}  {}  {}",
                t.name,
                shape_str(&t.shape),
                dtype_name(t.dtype)
            );
        }
    } else {
        let rows = fold(
            ck.tensors
                .iter()
                .map(|t| (t.name.as_str(), shape_str(&t.shape), dtype_name(t.dtype))),
        );
        print_rows(&rows);
    }
    println!();
    println!(
        "targets: {} (rank {}, {} parameters in target weights)",
        plan.targets.len(),
        args.targets.rank,
        thousands(target_params)
    );
    let rows = fold(plan.targets.iter().map(|t| {
        (
            t.module.as_str(),
            shape_str(&t.shape),
            t.dtype.name().to_string(),
        )
    }));
    print_rows(&rows);
    if !plan.skipped.is_empty() {
        println!();
        println!("skipped linear weights: {}", plan.skipped.len());
        for s in &plan.skipped {
            println!("  {}  {}  {}", s.name, shape_str(&s.shape), s.reason);
        }
    }
    Ok(Outcome::Ok)
}

fn print_rows(rows: &[(String, String, String, usize)]) {
    let w = rows.iter().map(|r| r.0.len()).max().unwrap_or(0);
    for (p, shape, dtype, n) in rows {
        let count = format!("×{n}");
        println!("  {p:<w$}  {count:>4}  {shape:<14} {dtype}");
    }
}
