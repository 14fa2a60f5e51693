//! The target plan of Qwen3-VL-4B, at full size from its config and tiny from a
//! synthesized checkpoint, against the real checkpoint's tensor list
//! (fixtures/configs/Qwen3-VL-4B-Instruct/tensors.tsv) and the kinds worked by hand.

use crate::common::*;
use crate::kinds::*;
use gse::io::checkpoint::Checkpoint;
use gse::model::plan::{Plan, TargetRule};
use safetensors::Dtype;
use serde_json::Value;

// ---------------------------------------------------------------------------------
// The target plan.

#[test]
fn full_size_qwen3_vl_4b_plan_has_356_targets() {
    let cfg: Value = serde_json::from_str(
        &std::fs::read_to_string(manifest(
            "fixtures/configs/Qwen3-VL-4B-Instruct/config.json",
        ))
        .unwrap(),
    )
    .unwrap();
    let layout = crate::common::config_layout(&cfg, Dtype::BF16);
    let tsv = tsv_rows();
    let got: Vec<(&str, &[usize])> = layout
        .iter()
        .map(|t| (t.name.as_str(), &t.shape[..]))
        .collect();
    let want: Vec<(&str, &[usize])> = tsv.iter().map(|r| (r.0.as_str(), &r.1[..])).collect();
    assert_eq!(got, want, "layout equals the real checkpoint's tensor list");

    let plan = Plan::resolve(
        &layout,
        &TargetRule {
            rank: 16,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(plan.targets.len(), 36 * 7 + 24 * 4 + 2 + 3 * 2);
    assert!(plan.skipped.is_empty());
    let got: Vec<(&str, Vec<usize>)> = plan
        .targets
        .iter()
        .map(|t| (t.name.as_str(), t.shape.to_vec()))
        .collect();
    let want: Vec<(&str, Vec<usize>)> = tsv
        .iter()
        .filter(|r| r.2 == "linear")
        .map(|r| (r.0.as_str(), r.1.clone()))
        .collect();
    assert_eq!(got, want, "targets are exactly the tsv's linear rows");
    check_kinds(
        plan.targets
            .iter()
            .map(|t| (t.name.as_str(), t.kind.as_str(), t.shape)),
        false,
    );
    for t in &plan.targets {
        assert_eq!(t.dtype, gse::io::dtype::FloatDtype::Bf16);
        assert_eq!(format!("{}.weight", t.module), t.name);
        assert_eq!(
            t.pattern,
            t.module
                .split('.')
                .map(|c| if c.parse::<usize>().is_ok() { "{i}" } else { c })
                .collect::<Vec<_>>()
                .join(".")
        );
    }
    // Rank 1025 drops every vision block linear (min(out, in) = 1024) and the k/v
    // projections (1024 × 2560): 24·4 + 36·2 = 168 skipped, 356 − 168 = 188 kept.
    let plan = Plan::resolve(
        &layout,
        &TargetRule {
            rank: 1025,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!((plan.targets.len(), plan.skipped.len()), (188, 168));
    assert!(plan
        .skipped
        .iter()
        .all(|s| s.reason == "min(out, in) = 1024 < rank 1025"));
}

#[test]
fn tiny_plan_and_target_exclude_narrowing() {
    let tmp = tmp();
    let t = tmp.path();
    let dir = t.join("tiny");
    synth(&dir, "bf16", 3, 0, 2);
    let ck = Checkpoint::open(s(&dir), None).unwrap();
    let metas = ck.metas();
    let resolve = |rank: usize, include: &[&str], exclude: &[&str]| {
        Plan::resolve(
            &metas,
            &TargetRule {
                rank,
                include: include.iter().map(|s| s.to_string()).collect(),
                exclude: exclude.iter().map(|s| s.to_string()).collect(),
                include_routers: false,
                moe_experts: false,
            },
        )
    };
    let plan = resolve(16, &[], &[]).unwrap();
    let linear: Vec<String> = tsv_rows()
        .into_iter()
        .filter(|r| r.2 == "linear")
        .map(|r| r.0)
        .collect();
    let names: Vec<&String> = plan.targets.iter().map(|t| &t.name).collect();
    assert_eq!(names.len(), 356);
    assert!(names.iter().zip(&linear).all(|(a, b)| *a == b));
    check_kinds(
        plan.targets
            .iter()
            .map(|t| (t.name.as_str(), t.kind.as_str(), t.shape)),
        true,
    );

    let count = |inc: &[&str], exc: &[&str]| resolve(16, inc, exc).unwrap().targets.len();
    assert_eq!(count(&[r"mlp\.down_proj$"], &[]), 36);
    assert_eq!(count(&[], &[r"^model\.visual\."]), 36 * 7);
    assert_eq!(count(&["visual"], &["deepstack"]), 24 * 4 + 2);
    assert_eq!(
        count(&[r"self_attn\.(q|k)_proj", "merger"], &[]),
        36 * 2 + 2 + 6
    );
    // Unanchored search in the module path (without `.weight`).
    assert_eq!(count(&["weight"], &[]), 0);
    assert!(resolve(16, &[r"mlp\.down_proj$"], &[])
        .unwrap()
        .targets
        .iter()
        .all(|t| t.kind == "text.mlp.down_proj"));
    // Rank 32 skips the k/v projections [16, 64] (36·2 = 72), keeps 356 − 72 = 284.
    let p = resolve(32, &[], &[]).unwrap();
    assert_eq!((p.targets.len(), p.skipped.len()), (284, 72));
    assert!(p
        .skipped
        .iter()
        .all(|s| s.shape == [16, 64] && s.reason == "min(out, in) = 16 < rank 32"));

    // The same through the binary.
    let json = |args: &[&str]| -> Value {
        let mut a = vec!["inspect", "tiny", "--output-format", "json"];
        a.extend_from_slice(args);
        serde_json::from_str(&gse(t, &a).ok()).unwrap()
    };
    let v = json(&["--target", "visual", "--exclude", "deepstack"]);
    assert_eq!(v["num_targets"], 98);
    assert!(v["targets"].as_array().unwrap().iter().all(|x| {
        let n = x["name"].as_str().unwrap();
        n.contains("visual") && !n.contains("deepstack")
    }));
    let v = json(&["--rank", "32"]);
    assert_eq!(
        (
            v["num_targets"].as_u64(),
            v["skipped"].as_array().unwrap().len()
        ),
        (Some(284), 72)
    );
    // An explicit target below the rank is an error naming it; so is a bad regex.
    let stderr = gse(
        t,
        &["inspect", "tiny", "--target", "k_proj", "--rank", "32"],
    )
    .fails();
    assert!(
        stderr.contains("k_proj.weight") && stderr.contains("rank 32"),
        "{stderr}"
    );
    let stderr = gse(t, &["inspect", "tiny", "--target", "("]).fails();
    assert!(
        stderr.contains("invalid regular expression `(`"),
        "{stderr}"
    );
}

/// The 4B layout derived from the config must equal the checked list of the real
/// checkpoint's tensors, and its published parameter total (configs/README.md).
#[test]
fn layout_4b_matches_tensors_tsv() {
    let cfg = crate::common::builtin_config("qwen3-vl-4b");
    let layout = crate::common::config_layout(&cfg, Dtype::BF16);
    let got: Vec<(String, Vec<usize>)> = layout
        .iter()
        .map(|t| (t.name.clone(), t.shape.clone()))
        .collect();
    let want: Vec<(String, Vec<usize>)> = tsv_rows().into_iter().map(|r| (r.0, r.1)).collect();
    assert_eq!(got, want);
    assert_eq!(layout.iter().map(|t| t.numel()).sum::<u64>(), 4_437_815_808);
}
