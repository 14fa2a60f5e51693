//! Hostile numbers and degenerate inputs (issue 11): every one is refused up front
//! with exit 2 naming the flag, field or tensor, or handled so that `init` and
//! `verify` agree; nothing is written for a refused run.

use std::path::{Path, PathBuf};

use crate::common::*;
use serde_json::{json, Value};

/// A deterministic normal-ish sequence (sum of 4 uniforms, centred) for weights.
fn values(seed: u64, k: usize) -> Vec<f32> {
    let mut x = seed | 1;
    (0..k)
        .map(|_| {
            let mut s = 0.0;
            for _ in 0..4 {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                s += (x >> 11) as f64 / (1u64 << 53) as f64;
            }
            ((s - 2.0) * 0.05) as f32
        })
        .collect()
}

/// A model directory with two 32×32 F32 linear weights: `a` as given, `b` random.
fn two_targets(dir: &Path, a: Vec<f32>, config: Option<&str>) -> PathBuf {
    let p = dir.join("model");
    write(
        &p.join("model.safetensors"),
        st_file(
            &[
                raw(
                    "model.layers.0.mlp.up_proj.weight",
                    "F32",
                    &[32, 32],
                    f32_bytes(&a),
                ),
                raw(
                    "model.layers.0.mlp.down_proj.weight",
                    "F32",
                    &[32, 32],
                    f32_bytes(&values(9, 1024)),
                ),
            ],
            None,
        ),
    );
    if let Some(c) = config {
        write(&p.join("config.json"), c);
    }
    p
}

fn init(d: &Path, model: &Path, extra: &[&str]) -> Run {
    let out = d.join("out");
    let mut args = vec!["init", s(model), "--out", s(&out)];
    args.extend_from_slice(extra);
    gse(d, &args)
}

#[test]
fn numbers_that_would_make_non_finite_outputs_are_refused() {
    let t = tmp();
    let d = t.path();
    let model = two_targets(d, values(3, 1024), None);
    for (flags, want) in [
        (&["--router-std", "1e39"][..], "--router-std"),
        (&["--s-base", "1e-45"][..], "--s-base"),
        (&["--s-g", "1e300"][..], "--s-g"),
        (&["--svd-tol", "2"][..], "--svd-tol"),
        (
            &["--gradient-scale-balancing"][..],
            "--gradient-scale-balancing",
        ),
    ] {
        let e = init(d, &model, flags).fails();
        assert!(e.contains(want), "{flags:?}: {e}");
        assert!(!d.join("out").exists());
    }
    // The same numbers from config.json: the field is named, not a flag never passed.
    for (cfg, want) in [
        (r#"{"initializer_range": 1e308}"#, "`initializer_range`"),
        (r#"{"initializer_range": -1}"#, "`initializer_range`"),
        (r#"{"initializer_range": "abc"}"#, "`initializer_range`"),
        (
            r#"{"text_config": {"initializer_range": null}}"#,
            "`text_config.initializer_range`",
        ),
        (r#"[1, 2]"#, "not a JSON object"),
    ] {
        let t2 = tmp();
        let m = two_targets(t2.path(), values(3, 1024), Some(cfg));
        let e = init(t2.path(), &m, &[]).fails();
        assert!(e.contains(want) && e.contains("config.json"), "{cfg}: {e}");
        assert!(!e.contains("`--router-std` -1"), "{e}");
        // `--router-std` overrides the config's value, which is then never read.
        init(t2.path(), &m, &["--router-std", "0.02"]).ok();
    }
}

#[test]
fn degenerate_targets_make_init_and_verify_agree() {
    // An all-zero weight, and one so small that σ₁ is near f32's subnormals: skipped
    // (kept unchanged) and the other target initialized; verify passes on the result.
    for (name, a) in [
        ("zero", vec![0f32; 1024]),
        (
            "subnormal",
            values(3, 1024)
                .iter()
                .map(|x| x * 1e-33)
                .collect::<Vec<f32>>(),
        ),
    ] {
        let t = tmp();
        let d = t.path();
        let model = two_targets(d, a, None);
        let run = init(d, &model, &["--rank", "8", "--experts", "4"]);
        assert_eq!(run.code, 0, "{name}: {}", run.stderr);
        assert!(
            run.stderr
                .contains("skipped `model.layers.0.mlp.up_proj.weight`"),
            "{name}: {}",
            run.stderr
        );
        let cfg: Value = serde_json::from_str(
            &std::fs::read_to_string(d.join("out/adapter_config.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(
            cfg["target_modules"],
            json!(["model.layers.0.mlp.down_proj"]),
            "{name}"
        );
        let v = gse(d, &["verify", "out", "--base-model", s(&model)]);
        assert_eq!(
            v.code, 0,
            "{name}: verify disagrees with init:\n{}",
            v.stdout
        );
    }
    // Every target degenerate: nothing to write, said, exit 2, no output.
    let t = tmp();
    let d = t.path();
    let p = d.join("model");
    write(
        &p.join("model.safetensors"),
        st_file(
            &[raw(
                "model.layers.0.mlp.up_proj.weight",
                "F32",
                &[32, 32],
                f32_bytes(&[0.0; 1024]),
            )],
            None,
        ),
    );
    let e = init(d, &p, &["--rank", "8", "--experts", "4"]).fails();
    assert!(
        e.contains("no target could be initialized") && e.contains("up_proj"),
        "{e}"
    );
    assert!(!d.join("out").exists());
}

#[test]
fn configs_with_absurd_counts_are_refused_at_once() {
    let base: Value = crate::common::builtin_config("qwen3-vl-4b");
    for (section, key, v, want) in [
        (
            "text_config",
            "num_hidden_layers",
            json!(1_000_000_000_000u64),
            "num_hidden_layers",
        ),
        (
            "text_config",
            "hidden_size",
            json!(1u64 << 62),
            "hidden_size",
        ),
        (
            "text_config",
            "num_hidden_layers",
            json!(1e12),
            "num_hidden_layers",
        ),
        ("text_config", "vocab_size", json!(0), "vocab_size"),
        (
            "vision_config",
            "deepstack_visual_indexes",
            json!([99]),
            "deepstack_visual_indexes",
        ),
    ] {
        let t = tmp();
        let mut cfg = base.clone();
        cfg[section][key] = v.clone();
        let p = t.path().join("config.json");
        write(&p, cfg.to_string());
        for verb in [
            &["budget", s(&p)][..],
            &["synth", "--config", s(&p), "--out", "o"][..],
        ] {
            let e = gse(t.path(), verb).fails();
            assert!(
                e.contains(want) && e.contains("config.json"),
                "{verb:?} {key}={v}: {e}"
            );
        }
        assert!(!t.path().join("o").exists());
    }
}

#[test]
fn lora_rank_above_the_targets_is_capped_and_the_output_sized_by_it() {
    let t = tmp();
    let d = t.path();
    let model = two_targets(d, values(3, 1024), None);
    init(d, &model, &["--rank", "8", "--experts", "4"]).ok();
    // 100000 once wrote 18.7 GB for a 3 MB model: each target now keeps rank
    // min(R, out, in) = 32, said on stderr and in rank_pattern.
    for (rank, dir) in [
        ("100000", "l1"),
        ("18446744073709551615", "l2"),
        ("32", "l3"),
    ] {
        let run = gse(
            d,
            &[
                "export",
                "out",
                "--format",
                "peft-lora",
                "--rank",
                rank,
                "--out",
                dir,
            ],
        );
        assert_eq!(run.code, 0, "{rank}: {}", run.stderr);
        let size = std::fs::metadata(d.join(dir).join("adapter_model.safetensors"))
            .unwrap()
            .len();
        // Two targets, rank 32, (32 + 32)·32 f32 each, plus the header.
        assert!(size < 2 * 64 * 32 * 4 + 4096, "{rank}: {size} bytes");
        let cfg: Value = serde_json::from_str(
            &std::fs::read_to_string(d.join(dir).join("adapter_config.json")).unwrap(),
        )
        .unwrap();
        if rank != "32" {
            assert!(run.stderr.contains("rank_pattern"), "{}", run.stderr);
            assert_eq!(
                cfg["rank_pattern"]["model.layers.0.mlp.up_proj"], 32,
                "{cfg}"
            );
        } else {
            assert_eq!(cfg["rank_pattern"], json!({}));
        }
    }
}

#[test]
fn forward_never_replaces_an_existing_output_silently() {
    let t = tmp();
    let d = t.path();
    let model = two_targets(d, values(3, 1024), None);
    init(d, &model, &["--rank", "8", "--experts", "4"]).ok();
    write(
        &d.join("x.safetensors"),
        st_file(&[raw("x", "F32", &[1, 32], f32_bytes(&[0.25; 32]))], None),
    );
    write(&d.join("y.safetensors"), b"precious");
    let args = [
        "forward",
        "out",
        "--module",
        "model.layers.0.mlp.down_proj",
        "--input",
        "x.safetensors",
        "--out",
        "y.safetensors",
    ];
    let e = gse(d, &args).fails();
    assert!(e.contains("y.safetensors") && e.contains("--force"), "{e}");
    assert_eq!(std::fs::read(d.join("y.safetensors")).unwrap(), b"precious");
    // `--force` replaces only a file gse wrote: not this one.
    let mut forced = args.to_vec();
    forced.push("--force");
    let e = gse(d, &forced).fails();
    assert!(
        e.contains("refusing to replace") && e.contains("gse did not write it"),
        "{e}"
    );
    assert_eq!(std::fs::read(d.join("y.safetensors")).unwrap(), b"precious");
    // A forward output of its own it does replace (with another batch here).
    std::fs::remove_file(d.join("y.safetensors")).unwrap();
    gse(d, &args).ok();
    write(
        &d.join("x.safetensors"),
        st_file(&[raw("x", "F32", &[2, 32], f32_bytes(&[0.5; 64]))], None),
    );
    let before = std::fs::read(d.join("y.safetensors")).unwrap();
    gse(d, &forced).ok();
    assert_ne!(std::fs::read(d.join("y.safetensors")).unwrap(), before);
}

#[test]
fn an_action_head_sized_from_a_config_that_contradicts_the_tensors_is_refused() {
    let t = tmp();
    let d = t.path();
    let model = d.join("m");
    synth(&model, "bf16", 1, 1, 1);
    let p = model.join("config.json");
    let mut cfg: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    cfg["text_config"]["hidden_size"] = json!(999);
    std::fs::write(&p, cfg.to_string()).unwrap();
    let e = gse(d, &["budget", s(&model), "--action-head", "oft"]).fails();
    assert!(
        e.contains("999") && e.contains("embed_tokens.weight") && e.contains("config.json"),
        "{e}"
    );
}

#[test]
fn train_blocks_beyond_the_checkpoint_says_how_many_there_are() {
    let t = tmp();
    let d = t.path();
    let model = d.join("m");
    synth(&model, "f32", 1, 1, 1);
    let e = gse(
        d,
        &[
            "train",
            "--model",
            s(&model),
            "--out",
            "run",
            "--blocks",
            "1000",
        ],
    )
    .fails();
    // The tiny 4B has the real model's 36 text layers.
    assert!(
        e.contains("`--blocks` 1000") && e.contains("has 36 text layers"),
        "{e}"
    );
    assert!(!e.contains("not found"), "{e}");
    assert!(!d.join("run").exists());
}
