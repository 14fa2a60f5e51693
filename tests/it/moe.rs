//! MoE experts as targets (`--moe-experts`): every expert of a fused expert tensor
//! (`mlp.experts.gate_up_proj [E, ·, ·]`, `mlp.experts.down_proj`) is a target of its
//! own, `….experts.<proj>.<e>`, with its W̃0 written back into the fused tensor.
//!
//! The tiny Qwen3-VL-30B-A3B of `gse synth` has hidden size 64 and 16 experts of
//! intermediate size 32: `gate_up_proj` is stored [16, 64, 64] (square: transformers
//! keeps a shape equal to its parameter's, so each expert is taken as stored) and
//! `down_proj` [16, 32, 64] (transposed to [64, 32] at load): both orientations.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use serde_json::Value;

use crate::common::*;

/// A layer's experts only, so the runs stay small; expert 3 of one tensor is left out.
const LAYERS: &[&str] = &[
    "--target",
    r"layers\.(0|1)\.mlp\.experts\.",
    "--exclude",
    r"layers\.1\.mlp\.experts\.down_proj\.3$",
    "--moe-experts",
];

fn fixture() -> &'static (PathBuf, PathBuf) {
    static F: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    F.get_or_init(|| {
        let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("moe-fixture");
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let model = root.join("model");
        gse(
            &root,
            &[
                "-q",
                "synth",
                "--model",
                "qwen3-vl-30b-a3b",
                "--out",
                s(&model),
            ],
        )
        .ok();
        let adapter = root.join("adapter");
        init(&model, &adapter, &[]);
        (model, adapter)
    })
}

fn init(model: &Path, out: &Path, extra: &[&str]) {
    let mut args = vec!["-q", "init", s(model), "--out", s(out)];
    args.extend_from_slice(LAYERS);
    args.extend_from_slice(extra);
    gse(out.parent().unwrap(), &args).ok();
}

fn config(dir: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join("adapter_config.json")).unwrap()).unwrap()
}

fn verify_json(adapter: &Path, model: &Path) -> (i32, Value) {
    let r = gse(
        adapter.parent().unwrap(),
        &[
            "verify",
            s(adapter),
            "--base-model",
            s(model),
            "--output-format",
            "json",
        ],
    );
    (r.code, serde_json::from_str(&r.stdout).unwrap())
}

#[test]
fn budget_counts_every_expert_when_asked() {
    // Qwen3-VL-30B-A3B: 48 MoE layers of 128 experts, hidden 2048, moe_intermediate
    // 768, so each expert's gate_up_proj is [1536, 2048] and down_proj [2048, 768].
    // Rank 16 with 7 specialized experts: r·(m + n) factors + 7·n router weights:
    //   gate_up 16·(1536 + 2048) + 7·2048 = 71,680; down 16·(2048 + 768) + 7·768 = 50,432;
    //   (71,680 + 50,432) · 128 · 48 = 750,256,128 more than without the experts.
    let d = tmp();
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/configs/Qwen3-VL-30B-A3B-Instruct/config.json");
    let budget = |extra: &[&str]| -> Value {
        let mut a = vec!["budget", s(&cfg), "--output-format", "json"];
        a.extend_from_slice(extra);
        serde_json::from_str(&gse(d.path(), &a).ok()).unwrap()
    };
    let (plain, moe) = (budget(&[]), budget(&["--moe-experts"]));
    let gse_params = |v: &Value| v["gse_params"].as_u64().unwrap_or_else(|| panic!("{v}"));
    assert_eq!(gse_params(&moe) - gse_params(&plain), 750_256_128);
    let targets = |v: &Value| v["targets"].as_u64().unwrap();
    assert_eq!(targets(&moe) - targets(&plain), 48 * 128 * 2);
}

#[test]
fn init_verify_and_merge_of_expert_targets() {
    let (model, adapter) = fixture();
    let cfg = config(adapter);
    let targets: Vec<&str> = cfg["target_modules"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    // Two layers × two tensors × 16 experts, one left out.
    assert_eq!(targets.len(), 2 * 2 * 16 - 1);
    let l1 = "model.language_model.layers.1.mlp.experts";
    assert!(targets.contains(&format!("{l1}.down_proj.15").as_str()));
    assert!(!targets.contains(&format!("{l1}.down_proj.3").as_str()));
    let (code, rep) = verify_json(adapter, model);
    assert_eq!(code, 0, "{}", rep["failures"]);
    assert_eq!(rep["per_target"].as_array().unwrap().len(), targets.len());

    // The merge against numpy, which orients each expert by config.json's hidden size.
    let t = tmp();
    let merged = t.path().join("merged");
    gse(t.path(), &["-q", "merge", s(adapter), "--out", s(&merged)]).ok();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference/merge_reference.py");
    let out = crate::common::python_command()
        .arg(script)
        .args(["check-merge", s(adapter), s(&merged), s(model), "uniform"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["non_target_mismatches"], serde_json::json!([]), "{r}");
    assert_eq!(r["layout_mismatches"], serde_json::json!([]), "{r}");
    let per = r["targets"].as_object().unwrap();
    assert_eq!(per.len(), targets.len());
    for (m, v) in per {
        // One rounding of the merge; W0 back within ½ulp(W̃0) + ½ulp(merged).
        assert!(v["single"].as_f64().unwrap() <= 1.0, "{m}: {v}");
        assert!(v["roundtrip"].as_f64().unwrap() <= 1.0, "{m}: {v}");
        assert!(v["nearest"].as_f64().unwrap() <= 1.0, "{m}: {v}");
    }
}

/// Flips the top bit of one element of expert `e` of `tensor` in `dir`'s safetensors.
fn flip(dir: &Path, tensor: &str, e: usize) {
    let file = dir.join("model.safetensors");
    rewrite_safetensors(&file, |ts, _| {
        let t = ts.iter_mut().find(|t| t.0 == tensor).unwrap();
        let per = t.3.len() / t.2[0];
        t.3[e * per + 7] ^= 0x40;
    });
}

#[test]
fn a_changed_expert_is_named() {
    let (model, adapter) = fixture();
    let t = tmp();
    let bad = t.path().join("bad");
    copy_dir(adapter, &bad);
    let tensor = "model.language_model.layers.0.mlp.experts.down_proj";
    flip(&bad.join("base"), tensor, 9);
    let (code, rep) = verify_json(&bad, model);
    assert_eq!(code, 1, "{}", rep["failures"]);
    let failed: Vec<&str> = rep["failures"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|f| f["target"].as_str())
        .collect();
    assert!(
        !failed.is_empty() && failed.iter().all(|m| *m == format!("{tensor}.9")),
        "{}",
        rep["failures"]
    );
    // An expert that is no target must keep W0's bytes.
    let bad2 = t.path().join("bad2");
    copy_dir(adapter, &bad2);
    let other = "model.language_model.layers.1.mlp.experts.down_proj";
    flip(&bad2.join("base"), other, 3);
    let (code, rep) = verify_json(&bad2, model);
    assert_eq!(code, 1, "{}", rep["failures"]);
    let f = &rep["failures"][0];
    assert_eq!(f["check"], "untouched", "{f}");
    assert_eq!(f["tensor"], format!("{other}[3]"), "{f}");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let q = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &q);
        } else {
            std::fs::copy(&p, &q).unwrap();
        }
    }
}

#[test]
fn adapter_only_sharded_and_any_thread_count_runs_write_the_same_bytes() {
    let (model, adapter) = fixture();
    let t = tmp();
    let root = t.path();
    // Adapter-only: the merge rebuilds each expert's W̃0 into the fused tensor.
    let nb = root.join("nb");
    init(model, &nb, &["--no-base"]);
    let (a, b) = (root.join("m-base"), root.join("m-nb"));
    gse(root, &["-q", "merge", s(adapter), "--out", s(&a)]).ok();
    gse(root, &["-q", "merge", s(&nb), "--out", s(&b)]).ok();
    assert_eq!(dir_contents(&a), dir_contents(&b));
    assert_eq!(verify_json(&nb, model).0, 0);
    // Three shards (they split the experts of one fused tensor), joined.
    let parts: Vec<PathBuf> = (0..3).map(|i| root.join(format!("p{i}"))).collect();
    for (i, p) in parts.iter().enumerate() {
        init(model, p, &["--shard", &format!("{i}/3")]);
    }
    let joined = root.join("joined");
    let mut args = vec!["-q", "join"];
    args.extend(parts.iter().map(|p| s(p)));
    args.extend(["--out", s(&joined)]);
    gse(root, &args).ok();
    // One worker thread and three writes the same bytes as the fixture's default.
    let (one, three) = (root.join("t1"), root.join("t3"));
    init(model, &one, &["--threads", "1"]);
    init(model, &three, &["--threads", "3"]);
    for dir in [&joined, &one, &three] {
        assert_same_files(
            adapter,
            dir,
            &[
                "adapter_model.safetensors",
                "adapter_config.json",
                "base/model.safetensors",
            ],
        );
    }
}

#[test]
fn vla_gse_export_refuses_experts_and_the_lora_export_uses_target_parameters() {
    let (_, adapter) = fixture();
    let t = tmp();
    let out = t.path().join("vla");
    let r = gse(
        t.path(),
        &[
            "export",
            s(adapter),
            "--format",
            "vla-gse",
            "--out",
            s(&out),
        ],
    );
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        r.stderr.contains("fused tensor") && r.stderr.contains("peft-lora"),
        "{}",
        r.stderr
    );
    assert!(!out.exists());
    let lora = t.path().join("lora");
    gse(
        t.path(),
        &[
            "-q",
            "export",
            s(adapter),
            "--format",
            "peft-lora",
            "--rank",
            "4",
            "--out",
            s(&lora),
        ],
    )
    .ok();
    let lc = config(&lora);
    let l = "model.language_model.layers";
    assert_eq!(
        lc["target_parameters"],
        serde_json::json!([
            format!("{l}.0.mlp.experts.gate_up_proj"),
            format!("{l}.0.mlp.experts.down_proj"),
            format!("{l}.1.mlp.experts.gate_up_proj"),
            format!("{l}.1.mlp.experts.down_proj"),
        ])
    );
    assert_eq!(lc["target_modules"], serde_json::json!([]));
    // PEFT nests a module's parameter wrappers in definition order: gate_up_proj one
    // `base_layer` below down_proj. Each holds every expert: [r·E, in], [out, r·E].
    let file = lora.join("adapter_model.safetensors");
    let bytes = std::fs::read(&file).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let shape = |k: &str| header[k]["shape"].clone();
    let p = format!("base_model.model.{l}.0.mlp.experts");
    assert_eq!(
        shape(&format!("{p}.base_layer.lora_A.weight")),
        serde_json::json!([64, 64])
    );
    assert_eq!(
        shape(&format!("{p}.base_layer.lora_B.weight")),
        serde_json::json!([64, 64])
    );
    assert_eq!(
        shape(&format!("{p}.lora_A.weight")),
        serde_json::json!([64, 32])
    );
    assert_eq!(
        shape(&format!("{p}.lora_B.weight")),
        serde_json::json!([64, 64])
    );
}
