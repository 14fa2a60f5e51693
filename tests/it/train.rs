//! `gse train` on a very short configuration: the files it promises, their formats,
//! the saved adapter read back by `gse forward` and checked against numpy, budget
//! matching, determinism across thread counts, and the gradient probe.

use std::path::Path;

use crate::common::{assert_same_files, f32_bytes, gse, python, raw, st_file, tmp, write};
use gse::io::checkpoint::Checkpoint;

const REFERENCE: &str = include_str!("../reference/forward_reference.py");

const SHORT: &[&str] = &[
    "--variant",
    "gse",
    "--variant",
    "lora",
    "--blocks",
    "1",
    "--steps",
    "8",
    "--batch-size",
    "16",
    "--train-samples",
    "256",
    "--heldout-samples",
    "64",
    "--eval-every",
    "4",
];

fn train(root: &Path, out: &Path, threads: &str, extra: &[&str]) -> String {
    let mut args = vec![
        "-q",
        "--threads",
        threads,
        "train",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    gse(root, &args).ok()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

const MODULES: [&str; 3] = [
    "model.language_model.layers.0.mlp.gate_proj",
    "model.language_model.layers.0.mlp.up_proj",
    "model.language_model.layers.0.mlp.down_proj",
];

#[test]
fn short_run_writes_logs_plot_data_and_a_usable_adapter() {
    let d = tmp();
    let root = d.path();
    let out = root.join("run");
    train(root, &out, "2", SHORT);
    for f in [
        "train_log.json",
        "train_log.csv",
        "curves.svg",
        "dataset.json",
        "dataset.safetensors",
        "model/model.safetensors",
        "adapters/gse/adapter_config.json",
        "adapters/gse/adapter_model.safetensors",
        "adapters/gse/base/model.safetensors",
        "adapters/gse/routing_stats.json",
    ] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    // LoRA's layout is not the gse format: no adapter directory for it.
    assert!(!out.join("adapters/lora").exists());

    let log = json(&out.join("train_log.json"));
    assert_eq!(log["schema"], 1);
    let vars = log["variants"].as_array().unwrap();
    assert_eq!(vars.len(), 2);
    let gse_params = vars[0]["budget"]["adapter"].as_u64().unwrap()
        + vars[0]["budget"]["router"].as_u64().unwrap();
    // GSE on gate/up [128, 64] and down [64, 128]: 2·(16·192 + 7·64) + (16·192 + 7·128) = 11008.
    assert_eq!(gse_params, 11008);
    for v in vars {
        assert_eq!(v["steps"].as_array().unwrap().len(), 8);
        let eval_steps: Vec<u64> = v["evals"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["step"].as_u64().unwrap())
            .collect();
        assert_eq!(eval_steps, vec![0, 4, 8]);
        let pct = v["budget"]["vs_gse_percent"].as_f64().unwrap();
        assert!(pct.abs() <= 1.0, "{}: {pct}%", v["name"]);
        let head = v["budget"]["head"].as_u64().unwrap();
        // OFT head on H = 64 (h = 128, A = 4·7 = 28): 2H + (H·h + h) + 2(h² + 3h) + 2h + (h·A + A).
        assert_eq!(
            head,
            2 * 64 + (64 * 128 + 128) + 2 * (128 * 128 + 3 * 128) + 2 * 128 + (128 * 28 + 28)
        );
        for s in v["steps"].as_array().unwrap() {
            assert!(s["train_l1"].as_f64().unwrap().is_finite());
        }
    }
    // LoRA's budget: ranks [18, 18, 21] (m + n = 192 each) → 57·192 = 10944, −0.58%.
    let lora_ranks: Vec<u64> = vars[1]["budget"]["ranks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_u64().unwrap())
        .collect();
    assert_eq!(lora_ranks, vec![18, 18, 21]);
    let lora_params: u64 = lora_ranks.iter().map(|r| r * 192).sum();
    assert_eq!(lora_params, vars[1]["budget"]["adapter"].as_u64().unwrap());
    assert!((lora_params as f64 / 11008.0 - 1.0).abs() <= 0.01);

    // CSV: header, then per variant one step-0 row and 8 step rows.
    let csv = std::fs::read_to_string(out.join("train_log.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(
        lines[0],
        "variant,step,lr_adapter,lr_head,train_l1,aux_loss,grad_norm,heldout_l1"
    );
    assert_eq!(lines.len(), 1 + 2 * 9);
    assert!(lines[1].starts_with("gse,0,,,,,,"));
    // The held-out L1 at step 4 in the CSV is the JSON's.
    let row4: Vec<&str> = lines[5].split(',').collect();
    assert_eq!(row4[1], "4");
    let j4 = vars[0]["evals"][1]["heldout_l1"].as_f64().unwrap();
    assert!((row4[7].parse::<f64>().unwrap() - j4).abs() <= 1e-9 * j4);
    // LoRA has no router: zero aux loss. GSE's step-1 aux loss is the JSON's, and
    // positive (a sum of E Σ f_i P_i over 3 layers with f, P ≥ 0 and Σ f_i = k > 0).
    let aux = |line: &str| -> f64 { line.split(',').nth(5).unwrap().parse().unwrap() };
    assert_eq!(aux(lines[11]).to_bits(), 0f64.to_bits());
    let j1 = vars[0]["steps"][0]["aux_loss"].as_f64().unwrap();
    assert!(
        aux(lines[2]) > 0.0 && (aux(lines[2]) - j1).abs() <= 1e-9 * j1,
        "{}",
        lines[2]
    );

    let svg = std::fs::read_to_string(out.join("curves.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("<polyline"));
    assert!(svg.contains(">gse<") && svg.contains(">lora<"));

    // Data set definition and tensors.
    let ds = json(&out.join("dataset.json"));
    assert_eq!(ds["spec"]["train"], 256);
    let dck = Checkpoint::open(out.join("dataset.safetensors").to_str().unwrap(), None).unwrap();
    assert_eq!(dck.require("train.inputs").unwrap().shape, vec![256, 64]);
    assert_eq!(dck.require("heldout.actions").unwrap().shape, vec![64, 28]);
    assert_eq!(
        dck.require("train.skill").unwrap().dtype,
        safetensors::Dtype::I64
    );

    // The adapter: same keys and shapes as `gse init` on those targets, at_init false.
    let ad = out.join("adapters/gse");
    let cfg = json(&ad.join("adapter_config.json"));
    assert_eq!(cfg["at_init"], false);
    assert_eq!(cfg["format"], "gse");
    let modules: Vec<&str> = cfg["target_modules"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap())
        .collect();
    assert_eq!(modules, MODULES);
    let init_dir = root.join("init");
    gse(
        root,
        &[
            "-q",
            "init",
            out.join("model").to_str().unwrap(),
            "--out",
            init_dir.to_str().unwrap(),
            "--target",
            r"layers\.0\.mlp\.",
        ],
    )
    .ok();
    let keys = |p: &Path| -> Vec<(String, Vec<usize>)> {
        let ck = Checkpoint::open(p.to_str().unwrap(), None).unwrap();
        let mut v: Vec<(String, Vec<usize>)> = ck
            .tensors
            .iter()
            .map(|t| (t.name.clone(), t.shape.clone()))
            .collect();
        v.sort();
        v
    };
    assert_eq!(
        keys(&ad.join("adapter_model.safetensors")),
        keys(&init_dir.join("adapter_model.safetensors"))
    );
    // base/ mirrors the model: every tensor, W̃0 (F32) for the three targets, the
    // original bytes elsewhere, and the non-weight files.
    let orig = Checkpoint::open(out.join("model").to_str().unwrap(), None).unwrap();
    let mirror = Checkpoint::open(ad.join("base").to_str().unwrap(), None).unwrap();
    assert_eq!(mirror.tensors.len(), orig.tensors.len());
    for t in &orig.tensors {
        let mt = mirror.require(&t.name).unwrap();
        assert_eq!(mt.shape, t.shape);
        if MODULES.iter().any(|m| t.name == format!("{m}.weight")) {
            assert_eq!(mt.dtype, safetensors::Dtype::F32);
        } else {
            assert_eq!(mirror.bytes(mt), orig.bytes(t), "{} changed", t.name);
        }
    }
    assert!(ad.join("base/config.json").is_file());
    // The other verbs accept it: verify (trained checks) and merge with the routing stats.
    gse(
        root,
        &[
            "-q",
            "verify",
            ad.to_str().unwrap(),
            "--base-model",
            out.join("model").to_str().unwrap(),
        ],
    )
    .ok();
    let merged = root.join("merged");
    gse(
        root,
        &[
            "-q",
            "merge",
            ad.to_str().unwrap(),
            "--out",
            merged.to_str().unwrap(),
            "--routing",
            "stats",
            "--stats",
            ad.join("routing_stats.json").to_str().unwrap(),
        ],
    )
    .ok();
    // Routing statistics: module → 7 weights summing to 1.
    let stats = json(&ad.join("routing_stats.json"));
    let obj = stats.as_object().unwrap();
    assert_eq!(obj.len(), 3);
    for m in MODULES {
        let w: Vec<f64> = obj[m]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert_eq!(w.len(), 7);
        assert!(w.iter().all(|x| *x >= 0.0));
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{m}: {w:?}");
    }

    // `gse forward` reads the trained adapter, and numpy agrees with it.
    let mut r = gse::util::rng::Rng::new(2);
    let x: Vec<f32> = (0..24 * 64).map(|_| r.normal() as f32).collect();
    let xf = root.join("x.safetensors");
    write(
        &xf,
        st_file(&[raw("x", "F32", &[24, 64], f32_bytes(&x))], None),
    );
    let yf = root.join("y.safetensors");
    gse(
        root,
        &[
            "-q",
            "forward",
            ad.to_str().unwrap(),
            "--module",
            MODULES[1],
            "--input",
            xf.to_str().unwrap(),
            "--out",
            yf.to_str().unwrap(),
        ],
    )
    .ok();
    let rep = python(
        REFERENCE,
        &[
            ad.to_str().unwrap(),
            MODULES[1],
            xf.to_str().unwrap(),
            yf.to_str().unwrap(),
        ],
    );
    let rep: serde_json::Value = serde_json::from_str(rep.trim()).unwrap();
    assert_eq!(rep["ok"], true, "{rep}");
}

#[test]
fn results_do_not_depend_on_threads() {
    let d = tmp();
    let root = d.path();
    let (a, b) = (root.join("a"), root.join("b"));
    train(root, &a, "1", SHORT);
    train(root, &b, "3", SHORT);
    assert_same_files(
        &a,
        &b,
        &[
            "train_log.csv",
            "curves.svg",
            "dataset.safetensors",
            "adapters/gse/adapter_model.safetensors",
            "adapters/gse/base/model.safetensors",
            "adapters/gse/routing_stats.json",
        ],
    );
    // The JSON log differs only in wall-clock seconds and the output's own path.
    let strip = |p: &Path| {
        let mut v = json(&p.join("train_log.json"));
        v.as_object_mut().unwrap().remove("model");
        for var in v["variants"].as_array_mut().unwrap() {
            var.as_object_mut().unwrap().remove("seconds");
        }
        v
    };
    assert!(
        strip(&a) == strip(&b),
        "train_log.json differs beyond seconds and paths"
    );
}

#[test]
fn gradient_probe_reports_both_scalings() {
    let d = tmp();
    let root = d.path();
    let out = root.join("probe");
    let stdout = train(
        root,
        &out,
        "2",
        &[
            "--probe-gradients",
            "--blocks",
            "1",
            "--probe-batches",
            "3",
            "--batch-size",
            "16",
        ],
    );
    assert!(
        stdout.contains("trace-inverse") && stdout.contains("constant"),
        "{stdout}"
    );
    let p = json(&out.join("gradient_probe.json"));
    let runs = p["runs"].as_array().unwrap();
    assert_eq!(runs[0]["scaling"], "trace-inverse");
    assert_eq!(runs[1]["scaling"], "constant");
    // Predicted spreads from the singular values, computed independently by numpy from
    // the written model: constant scales → max/min Tr(Σ_i); trace-inverse → 1.
    let model = out.join("model/model.safetensors");
    let script = r#"
import json, struct, sys
import numpy as np
raw = open(sys.argv[1], 'rb').read()
n = struct.unpack('<Q', raw[:8])[0]
h = json.loads(raw[8:8 + n])
out = {}
for name in sys.argv[2:]:
    i = h[name + '.weight']
    b, e = i['data_offsets']
    w = np.frombuffer(raw[8 + n + b:8 + n + e], dtype='<f4').astype(np.float64).reshape(i['shape'])
    s = np.linalg.svd(w, compute_uv=False)[:16]
    tr = [s[2 + 2 * k:4 + 2 * k].sum() for k in range(7)]
    out[name] = max(tr) / min(tr)
print(json.dumps(out))
"#;
    let mut args = vec![model.to_str().unwrap()];
    args.extend_from_slice(&MODULES);
    let want: serde_json::Value = serde_json::from_str(python(script, &args).trim()).unwrap();
    for (ri, run) in runs.iter().enumerate() {
        let targets = run["targets"].as_array().unwrap();
        assert_eq!(targets.len(), 3);
        for t in targets {
            let m = t["module"].as_str().unwrap();
            let pred = t["predicted_spread"].as_f64().unwrap();
            if ri == 0 {
                assert!((pred - 1.0).abs() < 1e-9, "{m}: {pred}");
            } else {
                let w = want[m].as_f64().unwrap();
                assert!((pred - w).abs() < 1e-4 * w, "{m}: {pred} vs numpy {w}");
            }
            for key in [
                "spread_a",
                "spread_b",
                "sample_spread_a",
                "theorem_spread_a",
                "rho_w_spread",
            ] {
                let v = t[key].as_f64().unwrap();
                assert!(v.is_finite() && v >= 1.0, "{m} {key}: {v}");
            }
            assert_eq!(t["grad_a_sq"].as_array().unwrap().len(), 7);
        }
    }
    // At init both scalings compute the same function (s_i B_i A_i is the slice's
    // U Σ Vᵀ either way), so the same g reaches every expert and ‖g_Aⁱ‖², ‖g_Bⁱ‖² are
    // proportional to s_i (B ∝ s^-1/2, A ∝ s^-1/2, g_A = w s Bᵀ g, g_B = w s g Aᵀ): the
    // ratio of the two runs is the ratio of the scales, expert by expert.
    let f = |v: &serde_json::Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    for (ti, c) in runs[0]["targets"]
        .as_array()
        .unwrap()
        .iter()
        .zip(runs[1]["targets"].as_array().unwrap())
    {
        let (s_ti, s_c) = (f(&ti["scales"]), f(&c["scales"]));
        for key in ["grad_a_sq", "grad_b_sq", "sample_a", "sample_b"] {
            let (a, b) = (f(&ti[key]), f(&c[key]));
            for i in 0..7 {
                let want = s_ti[i] / s_c[i];
                assert!(
                    (a[i] / b[i] - want).abs() <= 1e-9 * want,
                    "{key}[{i}]: {} vs {want}",
                    a[i] / b[i]
                );
            }
        }
    }
}

#[test]
fn bad_arguments_exit_2() {
    let d = tmp();
    let root = d.path();
    let out = root.join("x");
    let o = out.to_str().unwrap();
    let err = gse(root, &["train", "--out", o, "--variant", "dora"]).fails();
    assert!(
        err.contains("unknown variant `dora`") && err.contains("lora-moe"),
        "{err}"
    );
    let err = gse(root, &["train", "--out", o, "--blocks", "0"]).fails();
    assert!(
        err.contains("--blocks") && err.contains("0 is not in 1.."),
        "{err}"
    );
    let err = gse(root, &["train", "--out", o, "--rank", "12"]).fails();
    assert!(err.contains("`--rank` 12"), "{err}");
    let err = gse(root, &["train", "--out", o, "--lr-head=-1"]).fails();
    assert!(err.contains("`--lr-head`"), "{err}");
    let err = gse(root, &["train", "--out", o, "--model", "missing-dir"]).fails();
    assert!(err.contains("missing-dir"), "{err}");
    assert!(!out.exists());
}
