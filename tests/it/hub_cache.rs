//! Hub ids resolved offline from a Hugging Face cache laid out by hand (refs,
//! snapshots of symlinks into blobs), as huggingface_hub writes it.

use std::path::Path;

use crate::common;
use crate::common::*;
use serde_json::{json, Value};

// ---------------------------------------------------------------------------------
// Offline hub ids.

/// A snapshot: commit sha and its files (name, bytes).
type Snapshot<'a> = (&'a str, Vec<(&'a str, Vec<u8>)>);

/// Builds `ROOT/models--ORG--NAME` as huggingface_hub does: refs/<rev> holds a sha,
/// snapshots/<sha>/<file> are symlinks into blobs/.
fn hub_repo(root: &Path, id: &str, refs: &[(&str, &str)], snapshots: &[Snapshot]) {
    let repo = root.join(format!("models--{}", id.replace('/', "--")));
    for (rev, sha) in refs {
        write(&repo.join("refs").join(rev), sha);
    }
    for (sha, files) in snapshots {
        let snap = repo.join("snapshots").join(sha);
        std::fs::create_dir_all(&snap).unwrap();
        for (i, (name, bytes)) in files.iter().enumerate() {
            let blob = repo.join("blobs").join(format!("{sha}{i}"));
            write(&blob, bytes);
            std::os::unix::fs::symlink(
                Path::new("../../blobs").join(format!("{sha}{i}")),
                snap.join(name),
            )
            .unwrap();
        }
    }
}

fn one_tensor_model(rows: usize) -> Vec<u8> {
    let v: Vec<f32> = (0..rows * 32).map(|i| i as f32).collect();
    st_file(
        &[raw("w.weight", "F32", &[rows, 32], f32_bytes(&v))],
        Some(&[("format", "pt")]),
    )
}

fn inspect_hub(cwd: &Path, envs: &[(&str, &Path)], args: &[&str]) -> common::Run {
    let mut c = gse_cmd(cwd);
    for (k, v) in envs {
        c.env(k, v);
    }
    c.arg("inspect")
        .args(args)
        .args(["--output-format", "json"]);
    run_cmd(c)
}

fn first_shape(out: &str) -> Value {
    let v: Value = serde_json::from_str(out).unwrap();
    v["tensors"][0]["shape"].clone()
}

#[test]
fn hub_ids_resolve_offline_from_the_cache() {
    let tmp = tmp();
    let t = tmp.path();
    let (sha1, sha2) = (
        "1111111111111111111111111111111111111111",
        "2222222222222222222222222222222222222222",
    );
    let root = t.join("cache");
    hub_repo(
        &root,
        "Org/Model-1B",
        &[
            ("main", sha1),
            ("v2", sha2),
            ("newline", format!("{sha1}\n").as_str()),
        ],
        &[
            (
                sha1,
                vec![
                    ("config.json", b"{}".to_vec()),
                    ("model.safetensors", one_tensor_model(32)),
                ],
            ),
            (sha2, vec![("model.safetensors", one_tensor_model(48))]),
        ],
    );
    let env = [("HF_HUB_CACHE", root.as_path())];
    let out = inspect_hub(t, &env, &["Org/Model-1B"]).ok();
    assert_eq!(first_shape(&out), json!([32, 32]));
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(
        v["dir"],
        s(&root.join("models--Org--Model-1B/snapshots").join(sha1))
    );
    // A named ref, a raw commit sha, and a ref file ending in a newline.
    assert_eq!(
        first_shape(&inspect_hub(t, &env, &["Org/Model-1B", "--revision", "v2"]).ok()),
        json!([48, 32])
    );
    assert_eq!(
        first_shape(&inspect_hub(t, &env, &["Org/Model-1B", "--revision", sha2]).ok()),
        json!([48, 32])
    );
    assert_eq!(
        first_shape(&inspect_hub(t, &env, &["Org/Model-1B", "--revision", "newline"]).ok()),
        json!([32, 32])
    );

    // HF_HOME/hub when HF_HUB_CACHE is unset; HF_HUB_CACHE wins when both are set.
    let home = t.join("hf-home");
    hub_repo(
        &home.join("hub"),
        "Org/Model-1B",
        &[("main", sha2)],
        &[(sha2, vec![("model.safetensors", one_tensor_model(48))])],
    );
    let out = inspect_hub(t, &[("HF_HOME", home.as_path())], &["Org/Model-1B"]).ok();
    assert_eq!(first_shape(&out), json!([48, 32]));
    let out = inspect_hub(
        t,
        &[
            ("HF_HOME", home.as_path()),
            ("HF_HUB_CACHE", root.as_path()),
        ],
        &["Org/Model-1B"],
    )
    .ok();
    assert_eq!(first_shape(&out), json!([32, 32]));
    // Neither set: ~/.cache/huggingface/hub (the child's HOME is the temp dir).
    hub_repo(
        &t.join(".cache/huggingface/hub"),
        "Org/Model-1B",
        &[("main", sha1)],
        &[(sha1, vec![("model.safetensors", one_tensor_model(16))])],
    );
    assert_eq!(
        first_shape(&inspect_hub(t, &[], &["Org/Model-1B"]).ok()),
        json!([16, 32])
    );

    // Absent: the error names the path looked up, and hints how to fetch it.
    let stderr = inspect_hub(t, &env, &["Org/Absent"]).fails();
    let looked = root.join("models--Org--Absent").join("refs").join("main");
    assert!(stderr.contains(&bt(s(&looked))), "{stderr}");
    assert!(
        stderr.contains("`Org/Absent`") && stderr.contains("`--offline` or HF_HUB_OFFLINE"),
        "{stderr}"
    );
    let stderr = inspect_hub(t, &env, &["Org/Model-1B", "--revision", "nope"]).fails();
    assert!(
        stderr.contains(s(&root.join("models--Org--Model-1B/refs/nope"))),
        "{stderr}"
    );
    // A ref whose snapshot is gone names the snapshot directory.
    write(
        &root.join("models--Org--Model-1B/refs/gone"),
        "3333333333333333333333333333333333333333",
    );
    let stderr = inspect_hub(t, &env, &["Org/Model-1B", "--revision", "gone"]).fails();
    assert!(
        stderr.contains(s(&root.join(
            "models--Org--Model-1B/snapshots/3333333333333333333333333333333333333333"
        ))),
        "{stderr}"
    );
}
