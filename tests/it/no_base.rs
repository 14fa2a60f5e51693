//! Adapter-only directories (`gse init --no-base`): no `base/`, the original recorded
//! with a BLAKE3 hash per tensor. Every verb that reads `W̃0` rebuilds it from the
//! original, and what it writes is byte for byte what the same verb writes from the
//! `base/` of an ordinary init of the same flags; a wrong or modified original is an
//! error naming the file and the tensor.

use std::path::Path;

use crate::common::*;
use serde_json::Value;

fn config(dir: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join("adapter_config.json")).unwrap()).unwrap()
}

/// `gse init` of the fixture targets with and without `base/`, same flags.
fn both(root: &Path, model: &Path, extra: &[&str]) -> (std::path::PathBuf, std::path::PathBuf) {
    let (a, b) = (root.join("with-base"), root.join("adapter-only"));
    init_fixture_targets(model, &a, extra);
    let mut nb = extra.to_vec();
    nb.push("--no-base");
    init_fixture_targets(model, &b, &nb);
    (a, b)
}

#[test]
fn adapter_only_outputs_equal_those_from_base() {
    let d = tmp();
    // bf16 and f32 checkpoints; the paper and reference conventions; W̃0 widened to f32;
    // the no-svd ablation (W̃0 = W0).
    let cases: [(&str, &str, &[&str]); 4] = [
        ("paper", "bf16", &[]),
        ("reference", "f32", &["--convention", "reference"]),
        ("base-f32", "bf16", &["--base-dtype", "f32"]),
        ("no-svd", "bf16", &["--ablation", "no-svd"]),
    ];
    for (case, dtype, extra) in cases {
        let root = d.path().join(case);
        std::fs::create_dir_all(&root).unwrap();
        let model = root.join("model");
        synth(&model, dtype, 2, 5, 2);
        let (a, b) = both(&root, &model, extra);
        assert!(
            a.join("base").is_dir() && !b.join("base").exists(),
            "{case}"
        );
        assert_eq!(
            std::fs::read(a.join("adapter_model.safetensors")).unwrap(),
            std::fs::read(b.join("adapter_model.safetensors")).unwrap(),
            "{case}: the experts do not depend on --no-base"
        );
        // The configs differ only by the record of the original.
        let (mut ca, mut cb) = (config(&a), config(&b));
        let original = cb.as_object_mut().unwrap().remove("original").unwrap();
        ca.as_object_mut().unwrap().remove("original");
        assert_eq!(ca, cb, "{case}");
        let abs = std::path::absolute(&model).unwrap();
        assert_eq!(original["source"], Value::from(s(&abs)), "{case}");
        assert_eq!(original["hash"], "blake3");
        let index: Value = serde_json::from_slice(
            &std::fs::read(model.join("model.safetensors.index.json")).unwrap(),
        )
        .unwrap();
        let names: std::collections::BTreeSet<&str> = index["weight_map"]
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        let recorded: std::collections::BTreeSet<&str> = original["tensors"]
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        assert_eq!(
            names, recorded,
            "{case}: one hash per tensor of the checkpoint"
        );
        // Each hash is BLAKE3 of the tensor's stored bytes, whether the writer took it
        // (untouched tensors) or the worker that decoded the target: checked here with
        // the safetensors crate's reading of the shards.
        let shards: std::collections::BTreeSet<&str> = index["weight_map"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_str().unwrap())
            .collect();
        let mut checked = 0;
        for shard in shards {
            let raw = std::fs::read(model.join(shard)).unwrap();
            let st = safetensors::SafeTensors::deserialize(&raw).unwrap();
            for (name, view) in st.tensors() {
                let want = blake3::hash(view.data()).to_hex().to_string();
                assert_eq!(
                    original["tensors"][&name],
                    Value::from(want),
                    "{case}: {name}"
                );
                checked += 1;
            }
        }
        assert_eq!(checked, names.len(), "{case}");

        // The VLA-GSE export holds every target's W̃0 (`base_layer.weight`): equal files
        // mean the rebuilt W̃0 is base/'s, byte for byte. Merge and forward likewise.
        for dir in [&a, &b] {
            let x = s(dir);
            let vla = format!("{x}.vla.safetensors");
            gse(
                &root,
                &["-q", "export", x, "--format", "vla-gse", "--out", &vla],
            )
            .ok();
            gse(&root, &["-q", "merge", x, "--out", &format!("{x}.merged")]).ok();
            let verify = gse(
                &root,
                &[
                    "verify",
                    x,
                    "--base-model",
                    s(&model),
                    "--output-format",
                    "json",
                ],
            )
            .ok();
            let v: Value = serde_json::from_str(&verify).unwrap();
            assert_eq!(v["ok"], true, "{case}: {verify}");
        }
        let read = |p: String| std::fs::read(p).unwrap();
        assert_eq!(
            read(format!("{}.vla.safetensors", s(&a))),
            read(format!("{}.vla.safetensors", s(&b))),
            "{case}: W̃0 rebuilt differs from base/"
        );
        assert_eq!(
            dir_contents(&root.join("with-base.merged")),
            dir_contents(&root.join("adapter-only.merged")),
            "{case}: merged checkpoints differ"
        );
    }
}

/// Flips the low bit of the first byte of tensor `name`, wherever it is stored.
fn tamper(model: &Path, name: &str) {
    let mut found = false;
    for e in std::fs::read_dir(model).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "safetensors") {
            rewrite_safetensors(&p, |tensors, _| {
                for t in tensors.iter_mut().filter(|t| t.0 == name) {
                    t.3[0] ^= 1;
                    found = true;
                }
            });
        }
    }
    assert!(found, "no tensor {name}");
}

#[test]
fn a_modified_original_is_named_and_nothing_is_written() {
    let d = tmp();
    let root = d.path();
    for (what, tensor) in [
        (
            "target",
            "model.language_model.layers.0.self_attn.q_proj.weight",
        ),
        ("untouched", "model.language_model.norm.weight"),
    ] {
        let model = root.join(format!("model-{what}"));
        synth(&model, "bf16", 2, 9, 2);
        let adapter = root.join(format!("adapter-{what}"));
        init_fixture_targets(&model, &adapter, &["--no-base"]);
        tamper(&model, tensor);
        let a = s(&adapter);
        let merged = root.join(format!("merged-{what}"));
        let vla = root.join(format!("vla-{what}.safetensors"));
        let mut runs = vec![
            gse(root, &["verify", a, "--base-model", s(&model)]),
            gse(root, &["merge", a, "--out", s(&merged)]),
        ];
        // The VLA-GSE export reads only the targets (and their biases).
        if what == "target" {
            runs.push(gse(
                root,
                &["export", a, "--format", "vla-gse", "--out", s(&vla)],
            ));
        }
        for r in runs {
            let err = r.fails();
            assert!(
                err.contains("is not the checkpoint") && err.contains(tensor),
                "{what}: {err}"
            );
            assert!(err.contains("adapter_config.json"), "{what}: {err}");
        }
        assert!(
            !merged.exists() && !vla.exists(),
            "{what}: output left behind"
        );
        assert!(partial_leftovers(root).is_empty(), "{what}");
    }
}

#[test]
fn another_checkpoint_in_place_of_the_original_is_refused() {
    let d = tmp();
    let root = d.path();
    let (m1, m2) = (root.join("m1"), root.join("m2"));
    synth(&m1, "bf16", 1, 1, 2);
    synth(&m2, "bf16", 1, 2, 2);
    let adapter = root.join("adapter");
    init_fixture_targets(&m1, &adapter, &["--no-base"]);
    let err = gse(root, &["verify", s(&adapter), "--base-model", s(&m2)]).fails();
    assert!(err.contains("is not the checkpoint"), "{err}");
    // A checkpoint with a tensor more or less than the recorded one is named too.
    let m3 = root.join("m3");
    synth(&m3, "bf16", 1, 1, 2);
    rewrite_safetensors(&m3.join("model.safetensors"), |tensors, _| {
        tensors.retain(|t| t.0 != "model.language_model.norm.weight");
    });
    let err = gse(root, &["verify", s(&adapter), "--base-model", s(&m3)]).fails();
    assert!(
        err.contains("has no tensor `model.language_model.norm.weight`"),
        "{err}"
    );
    // The recorded original moved away: the error names the path the config records.
    std::fs::rename(&m1, root.join("moved")).unwrap();
    let err = gse(root, &["merge", s(&adapter), "--out", "merged"]).fails();
    assert!(err.contains(s(&m1)), "{err}");
}
