//! `gse extract BASE TUNED`: a known low-rank change is recovered to the SVD
//! certificate's tolerance, ranks by `--energy` are the ones worked by hand, changed
//! tensors that are no target are listed or carried, and bad pairs exit 2 naming the
//! tensor with nothing written.
//!
//! The reference is tests/reference/extract_reference.py: it writes TUNED (each tuned
//! target gets Δ = Q₁ diag(4, 2, 1) Q₂ᵀ, the final norm +0.5) and measures the
//! extracted factors against numpy's dense SVD of ΔW in f64.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use serde_json::Value;

use crate::common::*;

/// The modules of [`FIXTURE_TARGETS`] in the tiny synth.
const TUNED: &[&str] = &[
    "model.language_model.layers.0.self_attn.q_proj",
    "model.language_model.layers.0.self_attn.k_proj",
    "model.language_model.layers.0.mlp.down_proj",
    "model.visual.blocks.0.attn.qkv",
    "model.visual.merger.linear_fc1",
];

fn reference(args: &[&str]) -> Value {
    reference_json("extract_reference.py", args)
}

/// A tiny f32 synth (one file) and its tuned copy, built once.
fn pair() -> &'static (PathBuf, PathBuf) {
    static PAIR: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    PAIR.get_or_init(|| {
        let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("extract-pair");
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let base = root.join("base");
        synth(&base, "f32", 1, 7, 2);
        let tuned = root.join("tuned");
        let mut args = vec!["tune", s(&base), s(&tuned)];
        args.extend(TUNED);
        reference(&args);
        (base, tuned)
    })
}

fn extract(out: &Path, extra: &[&str]) -> Run {
    let (base, tuned) = pair();
    let mut args = vec!["extract", s(base), s(tuned), "--out", s(out)];
    args.extend(extra);
    gse(out.parent().unwrap(), &args)
}

fn json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn a_known_low_rank_change_is_recovered() {
    let dir = tmp();
    let out = dir.path().join("lora");
    let targets = target_args();
    let mut args: Vec<&str> = vec!["--rank", "3"];
    args.extend(targets.iter().map(String::as_str));
    let run = extract(&out, &args);
    let stderr = run.stderr.clone();
    run.ok();
    // The norm changed and is no target: named in a warning and the report.
    assert!(
        stderr.contains("model.language_model.norm.weight") && stderr.contains("--modules-to-save"),
        "{stderr}"
    );
    let cfg = json(&out.join("adapter_config.json"));
    assert_eq!(cfg["peft_type"], "LORA");
    assert_eq!(cfg["r"], 3);
    assert_eq!(cfg["lora_alpha"], 3);
    assert_eq!(cfg["init_lora_weights"], true);
    assert_eq!(cfg["rank_pattern"], serde_json::json!({}));
    assert!(cfg["modules_to_save"].is_null());
    let mut modules: Vec<&str> = cfg["target_modules"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    modules.sort();
    let mut want = TUNED.to_vec();
    want.sort();
    assert_eq!(modules, want);
    let report = json(&out.join("extract_report.json"));
    assert_eq!(
        report["summary"]["other_changed"],
        serde_json::json!(["model.language_model.norm.weight"])
    );
    let (base, tuned) = pair();
    let refs = reference(&["check", s(base), s(tuned), s(&out), "3"]);
    for t in report["summary"]["targets"].as_array().unwrap() {
        let module = t["module"].as_str().unwrap();
        let r = &refs[module];
        assert_eq!(t["rank"], 3, "{module}");
        // The stored factors hold ΔW's best rank-3 approximation: what is left is
        // ΔW's f32 rounding noise (Eckart–Young, numpy) plus the factors' rounding.
        let ey = r["eckart_young"].as_f64().unwrap();
        let rel = r["rel_error"].as_f64().unwrap();
        assert!(rel <= ey + 1e-6, "{module}: {rel} vs Eckart–Young {ey}");
        assert!(r["to_best"].as_f64().unwrap() <= 1e-5, "{module}: {r}");
        // gse's own measurement agrees with numpy's.
        let mine = t["rel_error"].as_f64().unwrap();
        assert!(
            (mine - rel).abs() <= 1e-9 + 1e-6 * rel,
            "{module}: {mine} vs {rel}"
        );
        // σ = 4, 2, 1 (Δ by construction), within the certificate (1e-5·σ₁).
        let sig = t["singular_values"].as_array().unwrap();
        for (i, want) in [4.0, 2.0, 1.0].iter().enumerate() {
            let got = sig[i].as_f64().unwrap();
            let np = r["sigma"][i].as_f64().unwrap();
            assert!(
                (got - np).abs() <= 4e-5,
                "{module} σ{i}: {got} vs numpy {np}"
            );
            assert!((got - want).abs() <= 1e-4, "{module} σ{i}: {got} vs {want}");
        }
        assert!(t["svd_converged"].as_bool().unwrap());
    }
}

#[test]
fn energy_picks_the_ranks_worked_by_hand() {
    // σ² = 16, 4, 1 of ‖Δ‖² = 21: 16/21 = 0.762, 20/21 = 0.952, 21/21 = 1.
    let targets = target_args();
    for (share, want) in [("0.7", 1), ("0.9", 2), ("0.99", 3)] {
        let dir = tmp();
        let out = dir.path().join("lora");
        let mut args: Vec<&str> = vec!["-q", "--energy", share];
        args.extend(targets.iter().map(String::as_str));
        extract(&out, &args).ok();
        let cfg = json(&out.join("adapter_config.json"));
        assert_eq!(cfg["r"], want, "--energy {share}");
        assert_eq!(
            cfg["rank_pattern"],
            serde_json::json!({}),
            "--energy {share}"
        );
    }
    // --max-rank caps it.
    let dir = tmp();
    let out = dir.path().join("lora");
    let mut args: Vec<&str> = vec!["-q", "--energy", "0.99", "--max-rank", "2"];
    args.extend(targets.iter().map(String::as_str));
    extract(&out, &args).ok();
    assert_eq!(json(&out.join("adapter_config.json"))["r"], 2);
    // A share outside (0, 1] is a usage error.
    let bad = dir.path().join("bad");
    let err = extract(&bad, &["--energy", "1.5"]).fails();
    assert!(err.contains("--energy"), "{err}");
    assert!(!bad.exists());
}

#[test]
fn every_linear_weight_unchanged_ones_left_out_and_modules_carried() {
    let dir = tmp();
    let out = dir.path().join("lora");
    extract(&out, &["-q", "--rank", "4", "--modules-to-save"]).ok();
    let cfg = json(&out.join("adapter_config.json"));
    assert_eq!(
        cfg["modules_to_save"],
        serde_json::json!(["model.language_model.norm"])
    );
    assert_eq!(cfg["target_modules"].as_array().unwrap().len(), TUNED.len());
    let report = json(&out.join("extract_report.json"));
    assert!(!report["summary"]["unchanged"]
        .as_array()
        .unwrap()
        .is_empty());
    // The carried module is TUNED's, byte for byte.
    let (_, tuned) = pair();
    let ad = gse::io::checkpoint::Checkpoint::open(s(&out.join("adapter_model.safetensors")), None)
        .unwrap();
    let tk = gse::io::checkpoint::Checkpoint::open(s(tuned), None).unwrap();
    let key = "base_model.model.model.language_model.norm.weight";
    let carried = ad.require(key).unwrap();
    let want = tk.require("model.language_model.norm.weight").unwrap();
    assert_eq!(ad.bytes(carried), tk.bytes(want));
}

#[test]
fn same_output_whatever_the_thread_count() {
    let dir = tmp();
    let mut files = Vec::new();
    for threads in ["1", "2"] {
        let out = dir.path().join(format!("lora{threads}"));
        extract(&out, &["-q", "--rank", "5", "--threads", threads]).ok();
        files.push(std::fs::read(out.join("adapter_model.safetensors")).unwrap());
    }
    assert!(files[0] == files[1]);
}

#[test]
fn bad_pairs_exit_2_naming_the_tensor_and_write_nothing() {
    let (base, tuned) = pair();
    let dir = tmp();
    let tensor = "model.language_model.layers.0.mlp.up_proj.weight";
    for kind in ["shape", "missing", "extra", "dtype"] {
        let bad = dir.path().join(format!("tuned-{kind}"));
        reference(&["variant", s(tuned), s(&bad), kind, tensor]);
        let out = dir.path().join(format!("out-{kind}"));
        let err = gse(
            dir.path(),
            &["extract", s(base), s(&bad), "--out", s(&out), "--rank", "2"],
        )
        .fails();
        let named = if kind == "extra" {
            format!("{tensor}_extra")
        } else {
            tensor.to_string()
        };
        assert!(err.contains(&named), "{kind}: {err}");
        assert!(!out.exists(), "{kind}: an output was left");
        assert!(leftovers(dir.path()).is_empty(), "{kind}");
    }
    // A pair with no change at all.
    let out = dir.path().join("same");
    let err = gse(
        dir.path(),
        &["extract", s(base), s(base), "--out", s(&out), "--rank", "2"],
    )
    .fails();
    assert!(err.contains("no change to extract"), "{err}");
    assert!(!out.exists());
}
