//! `gse init` driven through the built binary and checked by an independent numpy
//! reference (`tests/reference/init_reference.py`, written from
//! docs/gse-math.md, not from the Rust code): singular values against an
//! exact float64 SVD, every expert's effective weight against its exact spectrum slice,
//! the scales, the router's distribution, W̃0 element by element against a correct
//! rounding of `W0 − W_res` computed from the stored factors, the base/ mirror and the
//! file format (formats/gse-adapter.md). Also: byte-identical outputs across thread
//! counts and reruns, every error case (exit 2, nothing left behind), and a
//! rank-deficient target that must be skipped, not divided by zero.
//!
//! Runtime: most runs restrict `--target` to six modules of six different shapes
//! (square, tall, wide, `min(m, n) = rank`, and a 128×128 one that takes the
//! truncated Krylov engine); one run covers all 356 targets of the tiny model.

use std::path::{Path, PathBuf};

use crate::common::*;
use serde_json::{json, Value};

/// Six targets of the tiny Qwen3-VL-4B: q_proj [64, 64], k_proj [16, 64] (min = rank
/// 16), down_proj [64, 128] (wide), qkv [96, 32] (tall), merger fc1 [128, 128]
/// (truncated engine: min(m, n) ≥ 3·(16 + 16)), deepstack fc2 [64, 128].
const SIX: &str = r"layers\.0\.(self_attn\.(q|k)_proj|mlp\.down_proj)|blocks\.0\.attn\.qkv|merger\.linear_fc1|deepstack_merger_list\.0\.linear_fc2";

fn s(p: &Path) -> &str {
    p.to_str().expect("temporary paths are UTF-8")
}

fn reference_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference/init_reference.py")
}

/// What the reference prints with `--json`, plus its exit code and stderr.
struct Checked {
    code: i32,
    summary: Value,
    stderr: String,
}

fn run_reference(
    model: &Path,
    out: &Path,
    targets: &[&str],
    expect: &Value,
    script_args: &[&str],
) -> Checked {
    let mut c = crate::common::python_command();
    c.arg(reference_script())
        .args(["--model", s(model), "--out", s(out), "--json"])
        .args(["--expect", &expect.to_string()])
        .args(script_args);
    for t in targets {
        c.args(["--target", t]);
    }
    let o = c.output().expect("the pinned venv's python runs");
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    let summary = stdout
        .lines()
        .last()
        .and_then(|l| serde_json::from_str(l).ok())
        .unwrap_or(Value::Null);
    Checked {
        code: o.status.code().unwrap_or(-1),
        summary,
        stderr,
    }
}

/// Runs the reference and requires it to pass; returns its summary.
fn reference_ok(
    model: &Path,
    out: &Path,
    targets: &[&str],
    expect: &Value,
    script_args: &[&str],
) -> Value {
    let r = run_reference(model, out, targets, expect, script_args);
    assert_eq!(
        r.code,
        0,
        "numpy reference rejected `{}`:\n{}",
        out.display(),
        r.stderr
    );
    eprintln!("reference: {}", r.summary);
    r.summary
}

/// `gse init MODEL --out OUT --threads 2 [--target SIX] EXTRA…`, which must succeed.
fn init(cwd: &Path, model: &Path, out: &Path, target: Option<&str>, extra: &[&str]) -> Run {
    let mut args = vec!["init", s(model), "--out", s(out), "--threads", "2"];
    if let Some(t) = target {
        args.extend(["--target", t]);
    }
    args.extend(extra);
    let r = gse(cwd, &args);
    assert_eq!(r.code, 0, "gse init {args:?} failed:\n{}", r.stderr);
    r
}

fn read_json(p: &Path) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Synthesizes the tiny Qwen3-VL-4B into `dir/name` and returns its path.
fn tiny(dir: &Path, name: &str, dtype: &str, shards: usize) -> PathBuf {
    let p = dir.join(name);
    synth(&p, dtype, shards, 0, 2);
    p
}

/// A synthesized model, an init with `extra` flags on the six targets, and the reference.
/// A `--router-std X` among `extra` is passed on to the reference.
fn case(dtype: &str, shards: usize, extra: &[&str], expect: Value) -> Value {
    let d = tmp();
    let model = tiny(d.path(), "m", dtype, shards);
    let out = d.path().join("g");
    init(d.path(), &model, &out, Some(SIX), extra);
    let mut script_args = vec![];
    if let Some(i) = extra.iter().position(|a| *a == "--router-std") {
        script_args.extend(["--router-std", extra[i + 1]]);
    }
    let summary = reference_ok(&model, &out, &[SIX], &expect, &script_args);
    assert_eq!(summary["targets"], 6, "{summary}");
    summary
}

// ---------------------------------------------------------------------------------
// Numerics against numpy, both conventions, dtypes, shardings, ablations.

#[test]
fn paper_bf16_single_file_every_target_matches_numpy() {
    // The whole tiny model (356 targets), default flags: paper convention, f32 adapter,
    // bf16 W̃0, truncated SVD certified to 1e-5.
    let d = tmp();
    let model = tiny(d.path(), "m", "bf16", 1);
    let out = d.path().join("g");
    let r = init(d.path(), &model, &out, None, &[]);
    assert!(
        r.stderr.contains("initialized 356 targets (0 skipped)"),
        "{}",
        r.stderr
    );
    let sm = reference_ok(
        &model,
        &out,
        &[],
        &json!({"convention": "paper", "init": "svd", "rank": 16,
                "num_generalized_experts": 1, "num_specialized_experts": 7,
                "top_k": 2, "adapter_dtype": "f32", "base_dtype": "same",
                "specialized_scaling": "trace-inverse", "router_std": 0.02}),
        &[],
    );
    assert_eq!(sm["targets"], 356);
    // Every element of W̃0 is exactly the correct rounding of W0 − W_res, except at
    // most a few one-ulp differences at a rounding tie (float64 evaluation order).
    let (n, exact) = (
        sm["backbone_elements"].as_u64().unwrap(),
        sm["backbone_exact"].as_u64().unwrap(),
    );
    assert_eq!(n, 1_548_288, "parameters in the 356 target weights");
    assert!(n - exact <= 4, "{sm}");
}

#[test]
fn reference_convention_f32_sharded_matches_numpy() {
    case(
        "f32",
        2,
        &["--convention", "reference"],
        json!({"convention": "reference", "specialized_scaling": "sqrt3-eta-n-over-r",
               "rho": 10.0, "eta": 1.0, "init_cof": 1.0}),
    );
}

#[test]
fn bf16_adapter_from_an_f32_checkpoint_matches_numpy() {
    case(
        "f32",
        1,
        &["--adapter-dtype", "bf16"],
        json!({"convention": "paper", "adapter_dtype": "bf16"}),
    );
}

#[test]
fn f32_base_with_exact_svd_from_a_sharded_bf16_checkpoint_matches_numpy() {
    let sm = case(
        "bf16",
        2,
        &["--base-dtype", "f32", "--svd", "exact"],
        json!({"base_dtype": "f32", "svd": {"method": "exact", "tol": 1e-5, "max_passes": 64}}),
    );
    // The dense f64 SVD of a tiny matrix is accurate to rounding.
    assert!(
        sm["figures"]["sigma_rel_err"].as_f64().unwrap() < 1e-12,
        "{sm}"
    );
}

#[test]
fn reference_convention_with_bf16_adapter_and_gradient_scale_balancing() {
    case(
        "bf16",
        1,
        &[
            "--convention",
            "reference",
            "--adapter-dtype",
            "bf16",
            "--gradient-scale-balancing",
        ],
        json!({"convention": "reference", "adapter_dtype": "bf16",
               "specialized_scaling": "trace-inverse"}),
    );
}

#[test]
fn ablation_no_svd_keeps_w0_and_zeroes_a() {
    // The reference requires A = 0, σ = 0, B ~ N(0, router_std²) and W0 byte-identical.
    case(
        "bf16",
        1,
        &["--ablation", "no-svd"],
        json!({"init": "no-svd", "specialized_scaling": "constant"}),
    );
    case(
        "f32",
        1,
        &[
            "--ablation",
            "no-svd",
            "--convention",
            "reference",
            "--gradient-scale-balancing",
        ],
        json!({"init": "no-svd", "specialized_scaling": "sqrt3-eta-n-over-r"}),
    );
}

#[test]
fn ablation_no_generalized_experts() {
    case(
        "bf16",
        1,
        &["--ablation", "no-generalized"],
        json!({"num_generalized_experts": 0, "num_specialized_experts": 8, "top_k": 2}),
    );
}

#[test]
fn ablation_no_specialized_experts() {
    case(
        "bf16",
        1,
        &["--ablation", "no-specialized"],
        json!({"num_generalized_experts": 8, "num_specialized_experts": 0, "top_k": 0}),
    );
    case(
        "bf16",
        1,
        &["--ablation", "no-specialized", "--convention", "reference"],
        json!({"num_generalized_experts": 8, "num_specialized_experts": 0}),
    );
}

#[test]
fn ablation_constant_specialized_scaling() {
    case(
        "bf16",
        1,
        &[
            "--specialized-scaling",
            "constant",
            "--s-base",
            "3",
            "--router-std",
            "0.05",
        ],
        json!({"specialized_scaling": "constant", "s_base": 3.0, "router_std": 0.05}),
    );
}

/// The reference is not vacuous: small corruptions of a correct output are caught.
#[test]
fn the_numpy_reference_rejects_corrupted_outputs() {
    let d = tmp();
    let model = tiny(d.path(), "m", "bf16", 1);
    let out = d.path().join("g");
    let target = r"layers\.0\.mlp\.down_proj";
    init(d.path(), &model, &out, Some(target), &[]);
    reference_ok(&model, &out, &[target], &json!({}), &[]);
    let corrupt = |file: &Path, tensor: &str, element: usize, edit: &dyn Fn(&mut [u8])| {
        let bytes = std::fs::read(file).unwrap();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        let info = &header[tensor];
        let size = if info["dtype"] == "F32" { 4 } else { 2 };
        let at = 8 + n + info["data_offsets"][0].as_u64().unwrap() as usize + element * size;
        let mut changed = bytes.clone();
        edit(&mut changed[at..at + size]);
        std::fs::write(file, &changed).unwrap();
        let r = run_reference(&model, &out, &[target], &json!({}), &[]);
        std::fs::write(file, &bytes).unwrap();
        r
    };
    let base = out.join("base/model.safetensors");
    let adapter = out.join("adapter_model.safetensors");
    let w = "model.language_model.layers.0.mlp.down_proj.weight";
    // One ulp on one element of W̃0 (bf16: the lowest significand bit).
    let r = corrupt(&base, w, 777, &|b| b[0] ^= 1);
    assert_eq!(r.code, 1, "{}", r.stderr);
    assert!(r.stderr.contains("W̃0[6, 9]"), "{}", r.stderr);
    // An untouched tensor changed by one bit.
    let r = corrupt(&base, "model.language_model.norm.weight", 3, &|b| b[0] ^= 1);
    assert_eq!(r.code, 1);
    assert!(
        r.stderr
            .contains("`model.language_model.norm.weight` is not byte-identical"),
        "{}",
        r.stderr
    );
    // A relative 1e-6 change (17 ulps) of one factor element (f32 adapter).
    let a = "model.language_model.layers.0.mlp.down_proj.gse.specialized.lora_A";
    let r = corrupt(&adapter, a, 5, &|b| {
        let x = f32::from_le_bytes([b[0], b[1], b[2], b[3]]) * 1.000001;
        b.copy_from_slice(&x.to_le_bytes());
    });
    assert_eq!(r.code, 1);
    assert!(
        r.stderr
            .contains("`model.language_model.layers.0.mlp.down_proj.weight` expert 1"),
        "{}",
        r.stderr
    );
}

// ---------------------------------------------------------------------------------
// Determinism.

/// init_report.json without its timing fields (`seconds`, `wall_seconds`, `stage_seconds`).
fn without_timings(v: &Value) -> Value {
    match v {
        Value::Object(m) => Value::Object(
            m.iter()
                .filter(|(k, _)| {
                    !matches!(k.as_str(), "seconds" | "wall_seconds" | "stage_seconds")
                })
                .map(|(k, v)| (k.clone(), without_timings(v)))
                .collect(),
        ),
        Value::Array(a) => Value::Array(a.iter().map(without_timings).collect()),
        other => other.clone(),
    }
}

#[test]
fn outputs_are_byte_identical_across_threads_and_reruns() {
    let d = tmp();
    let model = tiny(d.path(), "m", "bf16", 2);
    // Twelve targets so that two workers really interleave.
    let t = r"layers\.[01]\.|merger\.linear_fc1|blocks\.0\.attn\.qkv";
    let run = |name: &str, threads: &str, seed: &str| {
        let out = d.path().join(name);
        let r = gse(
            d.path(),
            &[
                "init",
                s(&model),
                "--out",
                s(&out),
                "--target",
                t,
                "--threads",
                threads,
                "--seed",
                seed,
            ],
        );
        assert_eq!(r.code, 0, "{}", r.stderr);
        out
    };
    let one = run("t1", "1", "0");
    let two = run("t2", "2", "0");
    let again = run("t2b", "2", "0");
    let files = |dir: &Path| -> Vec<(String, Vec<u8>)> {
        dir_contents(dir)
            .into_iter()
            .filter(|(n, _)| n != "init_report.json")
            .collect()
    };
    let reference = files(&one);
    let names: Vec<&str> = reference.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            ".gse-output",
            "adapter_config.json",
            "adapter_model.safetensors",
            "base/chat_template.jinja",
            "base/config.json",
            "base/generation_config.json",
            "base/model-00001-of-00002.safetensors",
            "base/model-00002-of-00002.safetensors",
            "base/model.safetensors.index.json",
            "base/preprocessor_config.json",
            "base/tokenizer.json",
            "base/tokenizer_config.json",
            "base/video_preprocessor_config.json",
        ]
    );
    for other in [&two, &again] {
        let got = files(other);
        for ((n, a), (m, b)) in reference.iter().zip(&got) {
            assert_eq!(n, m);
            assert!(
                a == b,
                "`{n}` differs between `{}` and `{}`",
                one.display(),
                other.display()
            );
        }
        assert_eq!(reference.len(), got.len());
        let (r1, r2) = (
            read_json(&one.join("init_report.json")),
            read_json(&other.join("init_report.json")),
        );
        assert_eq!(
            without_timings(&r1),
            without_timings(&r2),
            "init_report.json differs beyond timings"
        );
    }
    // The comparison is not vacuous: another seed draws other routers.
    let seeded = run("s1", "2", "1");
    assert_ne!(
        std::fs::read(one.join("adapter_model.safetensors")).unwrap(),
        std::fs::read(seeded.join("adapter_model.safetensors")).unwrap()
    );
}

// ---------------------------------------------------------------------------------
// Errors: exit 2, a message naming what is wrong, nothing left behind.

fn assert_nothing_written(dir: &Path, out_name: &str) {
    assert!(
        !dir.join(out_name).exists(),
        "`{out_name}` exists after a failed run"
    );
    assert!(
        partial_leftovers(dir).is_empty(),
        "leftovers: {:?}",
        partial_leftovers(dir)
    );
}

#[test]
fn bad_layouts_are_usage_errors() {
    let d = tmp();
    let model = tiny(d.path(), "m", "bf16", 1);
    let out = d.path().join("g");
    let fails = |extra: &[&str]| {
        let mut args = vec!["init", s(&model), "--out", s(&out)];
        args.extend(extra);
        let e = gse(d.path(), &args).fails();
        assert_nothing_written(d.path(), "g");
        e
    };
    let e = fails(&["--rank", "15"]);
    assert!(
        e.contains("`--rank` 15 cannot be split evenly over 8 experts"),
        "{e}"
    );
    let e = fails(&["--top-k", "8"]);
    assert!(
        e.contains("`--top-k` 8 must be between 1 and the 7 specialized experts"),
        "{e}"
    );
    // k_proj is [16, 64]: min(m, n) = 16 < rank 24.
    let e = fails(&["--rank", "24", "--target", r"layers\.0\.self_attn\.k_proj"]);
    assert!(
        e.contains("`--target` selects `model.language_model.layers.0.self_attn.k_proj.weight` of shape [16, 64], but min(out, in) = 16 < rank 24"),
        "{e}"
    );
}

#[test]
fn output_inside_or_equal_to_the_input_is_refused() {
    let d = tmp();
    let model = tiny(d.path(), "m", "bf16", 1);
    let before = dir_contents(&model);
    for out in [model.clone(), model.join("sub")] {
        let e = gse(
            d.path(),
            &["init", s(&model), "--out", s(&out), "--target", "q_proj"],
        )
        .fails();
        assert!(e.contains("refusing to write into"), "{e}");
        assert!(e.contains(s(&model)), "{e}");
    }
    assert_eq!(dir_contents(&model), before, "the input was modified");
    assert!(partial_leftovers(d.path()).is_empty() && partial_leftovers(&model).is_empty());
}

/// Byte offset of element `i` of tensor `name` (4-byte elements) in a safetensors file.
fn element_offset(bytes: &[u8], name: &str, i: usize) -> usize {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    8 + n + header[name]["data_offsets"][0].as_u64().unwrap() as usize + 4 * i
}

#[test]
fn a_nan_in_a_target_fails_cleanly_and_a_rerun_succeeds() {
    let d = tmp();
    let model = tiny(d.path(), "m", "f32", 2);
    let shard = model.join("model-00002-of-00002.safetensors");
    let good = std::fs::read(&shard).unwrap();
    let name = "model.language_model.layers.35.mlp.down_proj.weight";
    let at = element_offset(&good, name, 100);
    let mut bad = good.clone();
    bad[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&shard, &bad).unwrap();
    let out = d.path().join("g");
    // Targets early and late in storage order, so that base/ is half written when
    // the NaN is met.
    let t = r"layers\.(0|35)\.mlp";
    let e = gse(
        d.path(),
        &[
            "init",
            s(&model),
            "--out",
            s(&out),
            "--target",
            t,
            "--threads",
            "2",
        ],
    )
    .fails();
    assert!(
        e.contains(&format!(
            "tensor `{name}` in `{}` holds a non-finite value (NaN) at element 100",
            shard.display()
        )),
        "{e}"
    );
    assert_nothing_written(d.path(), "g");
    // A killed run leaves its staging directory; the next run clears it and succeeds.
    std::fs::write(&shard, &good).unwrap();
    write(
        &d.path().join(".g.gse-partial/adapter_model.safetensors"),
        b"stale",
    );
    init(d.path(), &model, &out, Some(t), &[]);
    assert!(
        partial_leftovers(d.path()).is_empty(),
        "{:?}",
        partial_leftovers(d.path())
    );
    reference_ok(&model, &out, &[t], &json!({}), &[]);
}

// ---------------------------------------------------------------------------------
// A rank-deficient target.

/// A deterministic value in [−1, 1) (xorshift64*), for hand-built weights.
struct Gen(u64);
impl Gen {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let x = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
        (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

/// An f32 checkpoint written by hand: `up_proj` [64, 32] of rank 3 (three outer
/// products with weights 1, 0.5, 0.25), a full-rank `down_proj` [32, 64], its bias, and
/// an I64 tensor that must be carried through.
fn rank_deficient_model(dir: &Path) -> PathBuf {
    let mut g = Gen(0x9E37_79B9_7F4A_7C15);
    let (m, n) = (64, 32);
    let us: Vec<Vec<f64>> = (0..3).map(|_| (0..m).map(|_| g.next()).collect()).collect();
    let vs: Vec<Vec<f64>> = (0..3).map(|_| (0..n).map(|_| g.next()).collect()).collect();
    let mut low = vec![0f32; m * n];
    for i in 0..m {
        for j in 0..n {
            let x: f64 = (0..3)
                .map(|k| [1.0, 0.5, 0.25][k] * us[k][i] * vs[k][j])
                .sum();
            low[i * n + j] = (0.02 * x) as f32;
        }
    }
    let full: Vec<f32> = (0..n * m).map(|_| (0.02 * g.next()) as f32).collect();
    let bias: Vec<f32> = (0..n).map(|_| (0.02 * g.next()) as f32).collect();
    let ids: Vec<u8> = (0..4i64).flat_map(|i| (i * 1000).to_le_bytes()).collect();
    let p = dir.join("rd");
    write(
        &p.join("model.safetensors"),
        st_file(
            &[
                raw(
                    "model.layers.0.mlp.up_proj.weight",
                    "F32",
                    &[m, n],
                    f32_bytes(&low),
                ),
                raw(
                    "model.layers.0.mlp.down_proj.weight",
                    "F32",
                    &[n, m],
                    f32_bytes(&full),
                ),
                raw(
                    "model.layers.0.mlp.down_proj.bias",
                    "F32",
                    &[n],
                    f32_bytes(&bias),
                ),
                raw("position_ids", "I64", &[4], ids),
            ],
            Some(&[("format", "pt")]),
        ),
    );
    p
}

#[test]
fn a_rank_deficient_target_is_skipped_and_kept() {
    let d = tmp();
    let model = rank_deficient_model(d.path());
    let out = d.path().join("g");
    let up = "model.layers.0.mlp.up_proj.weight";
    let r = init(d.path(), &model, &out, None, &[]);
    assert!(
        r.stderr
            .contains(&format!("warning: skipped `{up}`: rank-deficient")),
        "{}",
        r.stderr
    );
    assert!(
        r.stderr.contains("initialized 1 targets (1 skipped)"),
        "{}",
        r.stderr
    );
    let report = read_json(&out.join("init_report.json"));
    let t = &report["targets"][0];
    assert_eq!(t["name"], up);
    assert!(
        t["skipped"].as_str().unwrap().contains("rank-deficient"),
        "{t}"
    );
    assert!(report["targets"][1]["skipped"].is_null());
    // No NaN in the report (serde writes NaN as null, so every number must be a number).
    for v in t["singular_values"].as_array().unwrap() {
        assert!(v.as_f64().is_some_and(f64::is_finite), "{t}");
    }
    let cfg = read_json(&out.join("adapter_config.json"));
    assert_eq!(
        cfg["target_modules"],
        json!(["model.layers.0.mlp.down_proj"])
    );
    // The reference checks the skip is legitimate (an exact specialized trace below
    // 1e-4·σ1), that the weight and every other tensor are byte-identical in base/,
    // and that the kept target is right.
    let sm = reference_ok(&model, &out, &[], &json!({}), &[]);
    assert_eq!(sm["skipped"], json!([up]));
    // The reference convention has no trace to divide by: nothing is skipped, and the
    // near-zero slices give finite (tiny) factors.
    let out2 = d.path().join("g2");
    let r = init(
        d.path(),
        &model,
        &out2,
        None,
        &["--convention", "reference"],
    );
    assert!(!r.stderr.contains("warning"), "{}", r.stderr);
    let sm = reference_ok(&model, &out2, &[], &json!({"convention": "reference"}), &[]);
    assert_eq!(sm["targets"], 2);
}
