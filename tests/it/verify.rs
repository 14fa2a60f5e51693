//! `gse verify` from the outside: `init` → `verify` passes with numbers that numpy
//! recomputes from the files; one corruption per kind (a factor element, a scale, a
//! singular value, a W̃0 element, an untouched tensor, a deleted tensor) fails and
//! names the tensor; the reference convention's gap matches the formula evaluated
//! from numpy's exact SVD of W0; trained adapters skip the init-only checks.
//!
//! Corruptions rewrite file bytes located from the safetensors header (parsed here,
//! independently of gse). The reference is tests/reference/verify_reference.py.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::common::*;
use serde_json::Value;

const Q: &str = "model.language_model.layers.0.self_attn.q_proj";

/// The shared fixture (tests/it/common.rs): bf16 model in 2 shards and its paper-convention
/// init on `FIXTURE_TARGETS`, once per test binary.
fn fixture() -> &'static (PathBuf, PathBuf) {
    static F: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    F.get_or_init(|| model_and_init("verify-fixture", 7))
}

fn init(model: &Path, out: &Path, extra: &[&str]) {
    init_fixture_targets(model, out, extra)
}

/// A private copy of the fixture adapter directory to corrupt.
fn copy_adapter(into: &Path) -> PathBuf {
    let dst = into.join("adapter");
    for (rel, bytes) in dir_contents(&fixture().1) {
        write(&dst.join(rel), bytes);
    }
    dst
}

/// A private copy of the fixture adapter marked as trained (`at_init: false`), and its
/// config.
fn trained_copy(into: &Path) -> (PathBuf, Value) {
    let a = copy_adapter(into);
    let cfg_path = a.join("adapter_config.json");
    let mut cfg: Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg_path).unwrap()).unwrap();
    cfg["at_init"] = Value::Bool(false);
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    (a, cfg)
}

fn verify_json(dir: &Path, model: &Path, extra: &[&str]) -> (i32, Value, String) {
    let mut args = vec![
        "verify",
        s(dir),
        "--base-model",
        s(model),
        "--output-format",
        "json",
    ];
    args.extend_from_slice(extra);
    let r = gse(dir.parent().unwrap(), &args);
    let v: Value = serde_json::from_str(&r.stdout)
        .unwrap_or_else(|e| panic!("verify printed no JSON ({e}):\n{}\n{}", r.stdout, r.stderr));
    (r.code, v, r.stderr)
}

fn reference(cmd: &str, args: &[&Path]) -> Value {
    let mut a: Vec<&str> = vec![cmd];
    a.extend(args.iter().map(|p| s(p)));
    crate::common::reference_json("verify_reference.py", &a)
}

/// (dtype, shape, absolute byte range) of `name` in a safetensors file, from its header.
fn locate(file: &Path, name: &str) -> (String, Vec<usize>, Range<usize>) {
    let bytes = std::fs::read(file).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let info = &header[name];
    let offs: Vec<usize> = info["data_offsets"]
        .as_array()
        .unwrap_or_else(|| panic!("`{name}` is not in {}", file.display()))
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect();
    let shape = info["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect();
    (
        info["dtype"].as_str().unwrap().to_string(),
        shape,
        8 + n + offs[0]..8 + n + offs[1],
    )
}

/// Replaces element `k` of an f32 tensor by `f(old)`; returns the old value.
fn edit_f32(file: &Path, name: &str, k: usize, f: impl Fn(f32) -> f32) -> f32 {
    let (dtype, _, r) = locate(file, name);
    assert_eq!(dtype, "F32");
    let mut bytes = std::fs::read(file).unwrap();
    let at = r.start + 4 * k;
    let old = f32::from_le_bytes(bytes[at..at + 4].try_into().unwrap());
    bytes[at..at + 4].copy_from_slice(&f(old).to_le_bytes());
    std::fs::write(file, bytes).unwrap();
    old
}

/// Replaces the raw 16-bit pattern of element `k` of a bf16 tensor by `f(old)`.
fn edit_bf16(file: &Path, name: &str, k: usize, f: impl Fn(u16) -> u16) {
    let (dtype, _, r) = locate(file, name);
    assert_eq!(dtype, "BF16");
    let mut bytes = std::fs::read(file).unwrap();
    let at = r.start + 2 * k;
    let old = u16::from_le_bytes([bytes[at], bytes[at + 1]]);
    bytes[at..at + 2].copy_from_slice(&f(old).to_le_bytes());
    std::fs::write(file, bytes).unwrap();
}

/// Adds `delta` to the raw 16-bit pattern of element `k` of a bf16 tensor (a shift by
/// `delta` ulps for a value away from a binade edge).
fn edit_bf16_bits(file: &Path, name: &str, k: usize, delta: i32) {
    edit_bf16(file, name, k, |old| (old as i32 + delta) as u16);
}

/// Rewrites a safetensors file without `drop` (offsets of the rest recomputed).
fn delete_tensor(file: &Path, drop: &str) {
    rewrite_safetensors(file, |tensors, _| {
        let before = tensors.len();
        tensors.retain(|t| t.0 != drop);
        assert_eq!(
            tensors.len() + 1,
            before,
            "`{drop}` is not in {}",
            file.display()
        );
    });
}

fn failures(v: &Value) -> Vec<(String, String, String)> {
    v["failures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            (
                f["check"].as_str().unwrap().to_string(),
                f["tensor"].as_str().unwrap().to_string(),
                f["message"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

fn names(v: &Value) -> Vec<String> {
    failures(v).into_iter().map(|f| f.1).collect()
}

/// Shard of DIR/base holding `name`.
fn base_shard(adapter: &Path, name: &str) -> PathBuf {
    let idx: Value = serde_json::from_str(
        &std::fs::read_to_string(adapter.join("base/model.safetensors.index.json")).unwrap(),
    )
    .unwrap();
    adapter
        .join("base")
        .join(idx["weight_map"][name].as_str().unwrap())
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * b.abs().max(1e-300)
}

#[test]
fn init_then_verify_passes_with_numbers_numpy_recomputes() {
    let (model, adapter) = fixture();
    let (code, v, stderr) = verify_json(adapter, model, &[]);
    assert_eq!(code, 0, "{v}\n{stderr}");
    assert_eq!(v["schema"], 1);
    assert_eq!(v["ok"], true);
    assert!(failures(&v).is_empty());
    assert_eq!(v["targets"], 5);
    // Parameter count: r(m+n) + E·n per target with r = 16, E = 7 (shapes from the
    // model header): q 16·128 + 7·64, k 16·80 + 7·64, down 16·192 + 7·128,
    // qkv 16·128 + 7·32, merger fc1 16·256 + 7·128.
    let want = 16 * (128 + 80 + 192 + 128 + 256) + 7 * (64 + 64 + 128 + 32 + 128);
    assert_eq!(v["params"]["counted"], want);
    assert_eq!(v["params"]["budget"], want);
    // … and `gse budget` on the same targets says the same.
    let mut b: Vec<String> = vec![
        "budget".into(),
        s(model).into(),
        "--output-format".into(),
        "json".into(),
    ];
    b.extend(target_args());
    let refs: Vec<&str> = b.iter().map(String::as_str).collect();
    let bj: Value = serde_json::from_str(&gse(model.parent().unwrap(), &refs).ok()).unwrap();
    assert_eq!(bj["gse_params"], want);
    // Every non-target tensor was compared and is identical.
    let total = v["tensors"].as_u64().unwrap();
    assert_eq!(v["untouched"]["tensors"].as_u64().unwrap(), total - 5);
    assert_eq!(v["untouched"]["identical"], v["untouched"]["tensors"]);

    // Per target: E[W_eq] − W0 and the storage bound agree with numpy's f64 evaluation.
    let np = reference("invariant", &[model, adapter]);
    for t in v["per_target"].as_array().unwrap() {
        let m = t["module"].as_str().unwrap();
        let r = &np[m];
        assert!(
            close(
                t["max_abs_error"].as_f64().unwrap(),
                r["max_abs"].as_f64().unwrap(),
                1e-9
            ),
            "{m}: {t} vs {r}"
        );
        assert!(
            close(
                t["rel_fro_error"].as_f64().unwrap(),
                r["rel_fro"].as_f64().unwrap(),
                1e-9
            ),
            "{m}"
        );
        let st = &t["storage"];
        assert_eq!(
            st["bound_max_abs"].as_f64().unwrap(),
            r["bound_max_abs"].as_f64().unwrap(),
            "{m}"
        );
        assert!(
            close(
                st["worst_ratio"].as_f64().unwrap(),
                r["worst_ratio"].as_f64().unwrap(),
                1e-6
            ),
            "{m}"
        );
        // The bound holds and is tight: bf16 rounding errors reach most of it.
        let ratio = r["worst_ratio"].as_f64().unwrap();
        assert!(ratio <= 1.0 && ratio > 0.9, "{m}: worst ratio {ratio}");
        assert_eq!(st["violations"], 0);
        assert_eq!(st["rounding_mismatches"], 0);
        // The certificate: f32 factors, tolerance 1e-5 plus 8 f32 unit roundoffs.
        let c = &t["certificate"];
        assert!(c["max_residual"].as_f64().unwrap() <= c["bound"].as_f64().unwrap());
        assert!((c["bound"].as_f64().unwrap() - (1e-5 + 8.0 * 2f64.powi(-24))).abs() < 1e-18);
    }
    // Text: a summary, no failure lines.
    let r = gse(
        adapter.parent().unwrap(),
        &["verify", s(adapter), "--base-model", s(model)],
    );
    assert_eq!(r.code, 0);
    assert!(r.stdout.contains(": ok\n"), "{}", r.stdout);
    assert!(!r.stdout.contains("FAIL"));
}

#[test]
fn bf16_factors_f32_backbone_and_f32_models_verify() {
    let (model, _) = fixture();
    let t = tmp();
    // bf16 factors: the certificate bound widens by 8 bf16 unit roundoffs.
    let a = t.path().join("bf16-factors");
    init(model, &a, &["--adapter-dtype", "bf16"]);
    let (code, v, _) = verify_json(&a, model, &[]);
    assert_eq!(code, 0, "{v}");
    let bound = v["svd_residual_bound"].as_f64().unwrap();
    assert!((bound - (1e-5 + 8.0 * 2f64.powi(-8))).abs() < 1e-15);
    // W̃0 stored in f32: the storage bound is f32's, about 2^-16 of the bf16 one.
    let b = t.path().join("f32-base");
    init(model, &b, &["--base-dtype", "f32"]);
    let (code, v, _) = verify_json(&b, model, &[]);
    assert_eq!(code, 0, "{v}");
    for pt in v["per_target"].as_array().unwrap() {
        assert_eq!(pt["base_dtype"], "f32");
        assert!(pt["storage"]["worst_ratio"].as_f64().unwrap() <= 1.0);
        assert!(pt["rel_fro_error"].as_f64().unwrap() < 1e-7, "{pt}");
    }
    // An f32 model, single file.
    let m32 = t.path().join("m32");
    synth(&m32, "f32", 1, 3, 2);
    let c = t.path().join("c");
    init(&m32, &c, &[]);
    let (code, v, _) = verify_json(&c, &m32, &[]);
    assert_eq!(code, 0, "{v}");
    assert!(v["max_rel_error"].as_f64().unwrap() < 1e-7);
}

#[test]
fn corrupting_a_specialized_lora_a_element_names_it() {
    let (model, _) = fixture();
    let t = tmp();
    let a = copy_adapter(t.path());
    let key = format!("{Q}.gse.specialized.lora_A");
    // Expert 3, component 1, column 5 of A [E, d, n] = [7, 2, 64]: index (3·2 + 1)·64 + 5.
    // Adding a tenth of the row's scale (‖A_c‖ ≈ √(σ/s), entries ≈ ‖A_c‖/8) moves it far.
    let old = edit_f32(
        &a.join("adapter_model.safetensors"),
        &key,
        (3 * 2 + 1) * 64 + 5,
        |x| x + 0.05,
    );
    assert!(old.is_finite());
    let (code, v, _) = verify_json(&a, model, &[]);
    assert_eq!(code, 1, "{v}");
    let f = failures(&v);
    assert!(
        f.iter().any(|(c, n, m)| c == "svd-certificate"
            && *n == key
            && m.contains("specialized expert 3 component 1")),
        "{f:?}"
    );
    // Pinned to A: B of the same expert is not blamed.
    assert!(
        !names(&v).contains(&format!("{Q}.gse.specialized.lora_B")),
        "{f:?}"
    );
    assert!(f
        .iter()
        .any(|(c, n, _)| c == "invariant" && *n == format!("{Q}.weight")));
    // Only that target fails.
    let bad: Vec<&Value> = v["per_target"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["ok"] == false)
        .collect();
    assert_eq!(bad.len(), 1);
    assert_eq!(bad[0]["module"], Q);
}

#[test]
fn corrupting_a_generalized_lora_b_element_names_it() {
    let (model, _) = fixture();
    let t = tmp();
    let a = copy_adapter(t.path());
    let key = format!("{Q}.gse.generalized.lora_B");
    // B [G, m, r_g] = [1, 64, 2]: row 10, column 0. Flipping its sign keeps ‖B_c‖, so only
    // the direction test can find it.
    edit_f32(&a.join("adapter_model.safetensors"), &key, 10 * 2, |x| -x);
    let (code, v, _) = verify_json(&a, model, &[]);
    assert_eq!(code, 1);
    let f = failures(&v);
    assert!(
        f.iter().any(|(c, n, m)| c == "svd-certificate"
            && *n == key
            && m.contains("left singular vector")),
        "{f:?}"
    );
    assert!(
        !names(&v).contains(&format!("{Q}.gse.generalized.lora_A")),
        "{f:?}"
    );
}

#[test]
fn corrupting_a_scale_names_the_scaling_tensor() {
    let (model, _) = fixture();
    let t = tmp();
    let a = copy_adapter(t.path());
    let key = format!("{Q}.gse.scaling");
    // s of specialized expert 1 (index G + 1 = 2), 10 % off.
    edit_f32(&a.join("adapter_model.safetensors"), &key, 2, |x| x * 1.1);
    let (code, v, _) = verify_json(&a, model, &[]);
    assert_eq!(code, 1);
    let f = failures(&v);
    assert!(
        f.iter()
            .any(|(c, n, m)| c == "scale-rule" && *n == key && m.contains("specialized expert 1")),
        "{f:?}"
    );
    assert!(
        f.iter()
            .any(|(c, n, _)| c == "svd-certificate" && *n == key),
        "{f:?}"
    );
    // Neither factor nor the singular values are blamed.
    for other in [
        "specialized.lora_A",
        "specialized.lora_B",
        "singular_values",
    ] {
        assert!(
            !names(&v).contains(&format!("{Q}.gse.{other}")),
            "{other}: {f:?}"
        );
    }
}

#[test]
fn corrupting_a_singular_value_names_it_and_not_the_scales() {
    let (model, _) = fixture();
    let t = tmp();
    let a = copy_adapter(t.path());
    let key = format!("{Q}.gse.singular_values");
    // σ_6 (index 5) up 1 %: the trace-inverse rule would move every specialized scale,
    // but the certified factors show the scales are right and σ_6 is wrong.
    edit_f32(&a.join("adapter_model.safetensors"), &key, 5, |x| x * 1.01);
    let (code, v, _) = verify_json(&a, model, &[]);
    assert_eq!(code, 1);
    let f = failures(&v);
    assert!(
        f.iter()
            .any(|(c, n, m)| c == "singular-values" && *n == key && m.contains("σ_6")),
        "{f:?}"
    );
    assert!(!names(&v).contains(&format!("{Q}.gse.scaling")), "{f:?}");
    // The invariant does not involve σ.
    assert!(!f.iter().any(|(c, _, _)| c == "invariant"), "{f:?}");
}

#[test]
fn corrupting_a_backbone_element_names_it_with_its_position() {
    let (model, _) = fixture();
    let t = tmp();
    let a = copy_adapter(t.path());
    let name = format!("{Q}.weight");
    // Element [3, 7] of W̃0 [64, 64], 4 bf16 ulps up.
    edit_bf16_bits(&base_shard(&a, &name), &name, 3 * 64 + 7, 4);
    let (code, v, _) = verify_json(&a, model, &[]);
    assert_eq!(code, 1);
    let f = failures(&v);
    assert!(
        f.iter().any(|(c, n, m)| c == "rounding"
            && *n == name
            && m.contains("1 of 4096")
            && m.contains("[3, 7]")),
        "{f:?}"
    );
    assert!(
        f.iter()
            .any(|(c, n, m)| c == "invariant" && *n == name && m.contains("[3, 7]")),
        "{f:?}"
    );
    // The factors are fine.
    assert!(!f.iter().any(|(c, _, _)| c == "svd-certificate"), "{f:?}");
}

#[test]
fn corrupting_an_untouched_tensor_names_it() {
    let (model, _) = fixture();
    let t = tmp();
    let a = copy_adapter(t.path());
    let name = "model.language_model.layers.1.mlp.up_proj.weight"; // not a fixture target
    edit_bf16_bits(&base_shard(&a, name), name, 100, 1);
    let (code, v, _) = verify_json(&a, model, &[]);
    assert_eq!(code, 1);
    let f = failures(&v);
    assert_eq!(f.len(), 1, "{f:?}");
    assert_eq!((f[0].0.as_str(), f[0].1.as_str()), ("untouched", name));
    assert!(f[0].2.contains("element 100"), "{f:?}");
    assert_eq!(
        v["untouched"]["identical"].as_u64().unwrap() + 1,
        v["untouched"]["tensors"].as_u64().unwrap()
    );
}

#[test]
fn deleting_a_tensor_names_it() {
    let (model, _) = fixture();
    let t = tmp();
    let a = copy_adapter(t.path());
    let key = "model.visual.blocks.0.attn.qkv.gse.router.weight";
    delete_tensor(&a.join("adapter_model.safetensors"), key);
    // The adapter directory itself is malformed: a structural error (exit 2), as in
    // every verb that reads adapters.
    let e = gse(t.path(), &["verify", s(&a), "--base-model", s(model)]).fails();
    assert!(
        e.contains(key) && e.contains("adapter_model.safetensors"),
        "{e}"
    );
    // A tensor deleted from base/ (index rewritten to match) is missing there.
    let b = copy_adapter(&t.path().join("second"));
    let name = "model.language_model.norm.weight";
    let shard = base_shard(&b, name);
    delete_tensor(&shard, name);
    let idx_path = b.join("base/model.safetensors.index.json");
    let mut idx: Value =
        serde_json::from_str(&std::fs::read_to_string(&idx_path).unwrap()).unwrap();
    idx["weight_map"].as_object_mut().unwrap().remove(name);
    std::fs::write(&idx_path, idx.to_string()).unwrap();
    let (code, v, _) = verify_json(&b, model, &[]);
    assert_eq!(code, 1);
    assert!(
        failures(&v)
            .iter()
            .any(|(c, n, m)| c == "missing" && n == name && m.contains("base/")),
        "{v}"
    );
}

#[test]
fn text_output_has_one_line_per_failing_target_and_a_summary() {
    let (model, _) = fixture();
    let t = tmp();
    let a = copy_adapter(t.path());
    // Two targets broken (two failures each at least), one untouched tensor.
    edit_f32(
        &a.join("adapter_model.safetensors"),
        &format!("{Q}.gse.scaling"),
        0,
        |x| x * 2.0,
    );
    let qkv = "model.visual.blocks.0.attn.qkv.weight";
    edit_bf16_bits(&base_shard(&a, qkv), qkv, 0, 8);
    let norm = "model.language_model.norm.weight";
    edit_bf16_bits(&base_shard(&a, norm), norm, 0, 1);
    let r = gse(t.path(), &["verify", s(&a), "--base-model", s(model)]);
    assert_eq!(r.code, 1, "{}", r.stderr);
    let fails: Vec<&str> = r
        .stdout
        .lines()
        .filter(|l| l.starts_with("FAIL "))
        .collect();
    assert_eq!(fails.len(), 3, "{}", r.stdout);
    assert!(
        fails[0].starts_with(&format!("FAIL {Q}: "))
            || fails[1].starts_with(&format!("FAIL {Q}: "))
    );
    assert!(fails
        .iter()
        .any(|l| l.starts_with("FAIL model.visual.blocks.0.attn.qkv: ")));
    assert!(fails
        .iter()
        .any(|l| l.starts_with(&format!("FAIL untouched `{norm}`"))));
    assert!(r.stdout.contains("FAILED ("), "{}", r.stdout);
}

#[test]
fn reference_convention_gap_matches_the_exact_svd_formula() {
    let (model, _) = fixture();
    let t = tmp();
    let a = t.path().join("reference");
    init(model, &a, &["--convention", "reference", "--svd", "exact"]);
    let (code, v, stderr) = verify_json(&a, model, &[]);
    assert_eq!(code, 0, "a property of the convention is a warning: {v}");
    assert!(
        stderr.contains("warning: convention `reference`: E[W_eq] ≠ W0"),
        "{stderr}"
    );
    assert_eq!(v["warnings"].as_array().unwrap().len(), 1);
    let np = reference("gap", &[model, &a]);
    for pt in v["per_target"].as_array().unwrap() {
        let m = pt["module"].as_str().unwrap();
        let (g, r) = (&pt["gap"], &np[m]);
        for k in ["fro", "rel_fro", "max_abs"] {
            let (x, y) = (g[k].as_f64().unwrap(), r[k].as_f64().unwrap());
            assert!(close(x, y, 1e-6), "{m} {k}: gse {x} numpy {y}");
        }
        // (1 − 1/E)/ρ·sqrt(Σ_{spec} σ²) = (6/7)/10·‖σ_3..σ_16‖ with numpy's σ.
        let sig: Vec<f64> = r["sigma"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let by_hand = (6.0 / 7.0) / 10.0 * sig[2..16].iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!(close(g["fro"].as_f64().unwrap(), by_hand, 1e-6), "{m}");
        // The deviation E[W_eq] − W0 is the gap, up to the storage rounding.
        let dev = pt["rel_fro_error"].as_f64().unwrap();
        let grel = g["rel_fro"].as_f64().unwrap();
        assert!(
            (dev - grel).abs() <= pt["storage"]["rel_fro"].as_f64().unwrap() * 1.01,
            "{m}"
        );
        assert!(
            grel > 0.01,
            "{m}: the public default init misses W0 by percents"
        );
    }
    // Per kind, the same numbers aggregate.
    let kinds = v["reference_gap"]["by_kind"].as_array().unwrap();
    assert_eq!(
        kinds
            .iter()
            .map(|k| k["targets"].as_u64().unwrap())
            .sum::<u64>(),
        5
    );
    let r = gse(t.path(), &["verify", s(&a), "--base-model", s(model)]);
    assert!(r.stdout.contains("text.self_attn.q_proj"), "{}", r.stdout);
    // --strict: the gap fails every target.
    let (code, v, _) = verify_json(&a, model, &["--strict"]);
    assert_eq!(code, 1);
    let gaps = failures(&v)
        .into_iter()
        .filter(|f| f.0 == "reference-gap")
        .count();
    assert_eq!(gaps, 5);
}

#[test]
fn trained_adapters_skip_init_checks_but_keep_structure() {
    let (model, _) = fixture();
    let t = tmp();
    let (a, cfg) = trained_copy(t.path());
    // "Training" moved a factor and a scale: no longer an init, still a valid adapter.
    let file = a.join("adapter_model.safetensors");
    edit_f32(&file, &format!("{Q}.gse.specialized.lora_A"), 17, |x| {
        x + 0.05
    });
    edit_f32(&file, &format!("{Q}.gse.scaling"), 3, |x| x * 1.5);
    // routing_stats.json: module → E = 7 weights summing to 1.
    let modules: Vec<String> = cfg["target_modules"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap().to_string())
        .collect();
    let good: serde_json::Map<String, Value> = modules
        .iter()
        .map(|m| {
            (
                m.clone(),
                serde_json::json!([0.4, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]),
            )
        })
        .collect();
    std::fs::write(
        a.join("routing_stats.json"),
        Value::Object(good.clone()).to_string(),
    )
    .unwrap();
    let (code, v, _) = verify_json(&a, model, &[]);
    assert_eq!(code, 0, "{v}");
    assert_eq!(v["at_init"], false);
    assert!(v["max_rel_error"].is_null());
    // Structure is still checked: a NaN factor, a bad stats file, an untouched tensor.
    edit_f32(&file, &format!("{Q}.gse.router.weight"), 0, |_| f32::NAN);
    let mut bad = good;
    bad.insert(
        modules[0].clone(),
        serde_json::json!([0.5, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]),
    );
    std::fs::write(a.join("routing_stats.json"), Value::Object(bad).to_string()).unwrap();
    let norm = "model.language_model.norm.weight";
    edit_bf16_bits(&base_shard(&a, norm), norm, 3, 1);
    let (code, v, _) = verify_json(&a, model, &[]);
    assert_eq!(code, 1);
    let f = failures(&v);
    let checks: Vec<&str> = f.iter().map(|x| x.0.as_str()).collect();
    assert!(
        f.iter()
            .any(|(c, n, _)| c == "finite" && *n == format!("{Q}.gse.router.weight")),
        "{f:?}"
    );
    assert!(
        f.iter()
            .any(|(c, _, m)| c == "routing-stats" && m.contains("sum to")),
        "{f:?}"
    );
    assert!(checks.contains(&"untouched"));
    assert_eq!(f.len(), 3, "{f:?}");
}

#[test]
fn a_trained_adapter_names_the_first_non_finite_backbone_element() {
    let (model, _) = fixture();
    let t = tmp();
    let (a, _) = trained_copy(t.path());
    // W̃0 [64, 64]: +inf at [2, 5] (bf16 0x7f80), NaN at [40, 1] (0x7fc0).
    let name = format!("{Q}.weight");
    let shard = base_shard(&a, &name);
    edit_bf16(&shard, &name, 40 * 64 + 1, |_| 0x7fc0);
    edit_bf16(&shard, &name, 2 * 64 + 5, |_| 0x7f80);
    let (code, v, _) = verify_json(&a, model, &[]);
    assert_eq!(code, 1, "{v}");
    let f = failures(&v);
    let finite: Vec<_> = f.iter().filter(|(c, _, _)| c == "finite").collect();
    assert_eq!(finite.len(), 1, "{f:?}");
    let (_, _, msg) = finite[0];
    assert!(msg.contains("[2, 5]") && msg.contains("inf"), "{f:?}");
}

#[test]
fn unreadable_inputs_exit_2() {
    let (model, adapter) = fixture();
    let t = tmp();
    let missing = t.path().join("nope");
    let e = gse(t.path(), &["verify", s(&missing), "--base-model", s(model)]).fails();
    assert!(e.contains("nope"), "{e}");
    let e = gse(
        t.path(),
        &["verify", s(adapter), "--base-model", s(&missing)],
    )
    .fails();
    assert!(e.contains("not found"), "{e}");
    // An adapter without base/ (trained directories must keep it).
    let a = copy_adapter(t.path());
    std::fs::remove_dir_all(a.join("base")).unwrap();
    let e = gse(t.path(), &["verify", s(&a), "--base-model", s(model)]).fails();
    assert!(e.contains("base"), "{e}");
}
