//! One set of rules for an adapter directory (`gse::adapter::Adapter::open`): every
//! verb that reads adapters (verify, merge, export, forward) refuses the same
//! malformed directories with exit 2 and a message naming the file and the culprit,
//! and none of them panics. Each case is one edit of a valid init output.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::common::*;
use serde_json::{json, Value};

const Q: &str = "model.language_model.layers.0.self_attn.q_proj";

fn fixture() -> &'static (PathBuf, PathBuf) {
    static F: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    F.get_or_init(|| model_and_init("adapter-rules-fixture", 5))
}

fn copy_adapter(into: &Path) -> PathBuf {
    let dst = into.join("adapter");
    for (rel, bytes) in dir_contents(&fixture().1) {
        write(&dst.join(rel), bytes);
    }
    dst
}

fn edit_config(dir: &Path, f: impl FnOnce(&mut Value)) {
    let p = dir.join("adapter_config.json");
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

/// Every adapter-reading verb on `dir`: each must exit 2 with `want` (and no panic).
fn every_verb_refuses(dir: &Path, want: &[&str]) {
    let (model, _) = fixture();
    let t = dir.parent().unwrap();
    let x = t.join("x.safetensors");
    write(
        &x,
        st_file(&[raw("x", "F32", &[1, 64], f32_bytes(&[0.5; 64]))], None),
    );
    let runs: Vec<Vec<String>> = vec![
        vec![
            "verify".into(),
            s(dir).into(),
            "--base-model".into(),
            s(model).into(),
        ],
        vec![
            "merge".into(),
            s(dir).into(),
            "--out".into(),
            s(&t.join("m")).into(),
        ],
        vec![
            "export".into(),
            s(dir).into(),
            "--format".into(),
            "peft-lora".into(),
            "--rank".into(),
            "2".into(),
            "--base-model".into(),
            s(model).into(),
            "--out".into(),
            s(&t.join("l")).into(),
        ],
        vec![
            "forward".into(),
            s(dir).into(),
            "--module".into(),
            Q.into(),
            "--input".into(),
            s(&x).into(),
            "--out".into(),
            s(&t.join("y.safetensors")).into(),
        ],
    ];
    for args in runs {
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let run = gse(t, &refs);
        assert_eq!(
            run.code, 2,
            "{} on {want:?}: exit {}\n{}",
            args[0], run.code, run.stderr
        );
        assert!(
            !run.stderr.contains("panicked"),
            "{}: {}",
            args[0],
            run.stderr
        );
        for w in want {
            assert!(
                run.stderr.contains(w),
                "{}: `{w}` not in:\n{}",
                args[0],
                run.stderr
            );
        }
        for out in ["m", "l", "y.safetensors"] {
            assert!(!t.join(out).exists(), "{} left `{out}` behind", args[0]);
        }
    }
}

fn case(name: &str, edit: impl FnOnce(&Path), want: &[&str]) {
    let t = tmp();
    let d = t.path().join(name);
    std::fs::create_dir_all(&d).unwrap();
    let a = copy_adapter(&d);
    edit(&a);
    every_verb_refuses(&a, want);
}

#[test]
fn config_rules_are_one_for_every_verb() {
    let cfg = "adapter_config.json";
    case(
        "top-k-99",
        |a| edit_config(a, |v| v["top_k"] = json!(99)),
        &[cfg, "`top_k` 99"],
    );
    case(
        "top-k-0",
        |a| edit_config(a, |v| v["top_k"] = json!(0)),
        &[cfg, "`top_k` 0"],
    );
    case(
        "base-f16",
        |a| edit_config(a, |v| v["base_dtype"] = json!("f16")),
        &[cfg, "base_dtype"],
    );
    case(
        "adapter-f16",
        |a| edit_config(a, |v| v["adapter_dtype"] = json!("f16")),
        &[cfg, "adapter_dtype"],
    );
    case(
        "s-g-neg",
        |a| edit_config(a, |v| v["s_g"] = json!(-2.0)),
        &[cfg, "s_g"],
    );
    case(
        "router-inf",
        |a| edit_config(a, |v| v["router_std"] = json!(-1.0)),
        &[cfg, "router_std"],
    );
    case(
        "no-targets",
        |a| edit_config(a, |v| v["target_modules"] = json!([])),
        &[cfg, "target_modules"],
    );
    case(
        "twice",
        |a| {
            edit_config(a, |v| {
                let first = v["target_modules"][0].clone();
                v["target_modules"].as_array_mut().unwrap().push(first);
            })
        },
        &[cfg, "listed twice"],
    );
    case(
        "version-2",
        |a| edit_config(a, |v| v["format_version"] = json!(2)),
        &[cfg, "version 2"],
    );
    case(
        "rank-split",
        |a| edit_config(a, |v| v["specialized_rank"] = json!(1)),
        &[cfg, "even split"],
    );
}

#[test]
fn tensor_file_rules_are_one_for_every_verb() {
    let file = "adapter_model.safetensors";
    let key = format!("{Q}.gse.router.weight");
    case(
        "extra",
        |a| {
            rewrite_safetensors(&a.join(file), |t, _| {
                t.push(("stray".into(), "F32".into(), vec![2], vec![0; 8]));
            })
        },
        &[file, "`stray`"],
    );
    case(
        "meta-pt",
        |a| {
            rewrite_safetensors(&a.join(file), |_, m| {
                *m = Some(vec![("format".into(), "pt".into())])
            })
        },
        &[file, "__metadata__"],
    );
    case(
        "meta-none",
        |a| rewrite_safetensors(&a.join(file), |_, m| *m = None),
        &[file, "__metadata__"],
    );
    case(
        "meta-v2",
        |a| {
            rewrite_safetensors(&a.join(file), |_, m| {
                *m = Some(vec![
                    ("format".into(), "gse".into()),
                    ("format_version".into(), "2".into()),
                ])
            })
        },
        &[file, "__metadata__"],
    );
    let k = key.clone();
    case(
        "missing",
        move |a| rewrite_safetensors(&a.join(file), |t, _| t.retain(|x| x.0 != k)),
        &[file, &key],
    );
    let k = key.clone();
    case(
        "dtype",
        move |a| {
            rewrite_safetensors(&a.join(file), |t, _| {
                let x = t.iter_mut().find(|x| x.0 == k).unwrap();
                // F32 [E, n] → BF16 [E, n]: half the bytes.
                x.1 = "BF16".into();
                x.3.truncate(x.3.len() / 2);
            })
        },
        &[file, &key, "dtype bf16"],
    );
    let k = key.clone();
    case(
        "shape",
        move |a| {
            rewrite_safetensors(&a.join(file), |t, _| {
                let x = t.iter_mut().find(|x| x.0 == k).unwrap();
                let (e, n) = (x.2[0], x.2[1]);
                x.2 = vec![n, e];
            })
        },
        &[file, &key],
    );
}
