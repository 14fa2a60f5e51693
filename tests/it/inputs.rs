//! What gse is given, as an attacker or an accident would give it: files far larger
//! than what they claim to be, special files among a model's files, paths that loop,
//! revisions with control characters, flags that contradict each other. Each case is
//! an error (exit 2) that names the file, flag or field, found before any large read
//! or any output; every one misbehaved before (docs/RELIABILITY.md).

use std::path::Path;

use crate::common::*;

/// A sparse file of `len` bytes (no disk used) at `p`.
fn sparse(p: &Path, len: u64) {
    let f = std::fs::File::create(p).unwrap();
    f.set_len(len).unwrap();
}

#[test]
fn small_json_inputs_are_read_only_up_to_a_cap() {
    let t = tmp();
    let d = t.path();
    let model = d.join("model");
    synth(&model, "bf16", 1, 0, 2);
    // A gse output whose marker is a 3 GB sparse file: refused without reading it
    // (the guarded run has a 2 GiB address-space cap).
    let out = d.join("out");
    std::fs::create_dir(&out).unwrap();
    sparse(&out.join(".gse-output"), 3 << 30);
    let e = guarded(d, &["init", s(&model), "--out", s(&out), "--force"]).fails();
    assert!(
        e.contains(".gse-output") && e.contains("3221225472 bytes"),
        "{e}"
    );
    // A marker that is a symlink to a valid marker elsewhere does not make a directory
    // gse's.
    let foreign = d.join("foreign");
    std::fs::create_dir(&foreign).unwrap();
    write(&foreign.join("data"), b"keep");
    guarded(d, &["-q", "synth", "--out", s(&d.join("real"))]).ok();
    std::os::unix::fs::symlink(d.join("real/.gse-output"), foreign.join(".gse-output")).unwrap();
    let e = guarded(d, &["init", s(&model), "--out", s(&foreign), "--force"]).fails();
    assert!(e.contains("a symbolic link, not the marker file"), "{e}");
    assert_eq!(std::fs::read(foreign.join("data")).unwrap(), b"keep");
    // A 100 MB config.json and a 300 MB index.
    let big = d.join("big");
    std::fs::create_dir(&big).unwrap();
    std::fs::copy(
        model.join("model.safetensors"),
        big.join("model.safetensors"),
    )
    .unwrap();
    sparse(&big.join("config.json"), 100 << 20);
    let e = guarded(d, &["init", s(&big), "--out", s(&d.join("o2"))]).fails();
    assert!(
        e.contains("config.json") && e.contains("more than the 67108864 bytes"),
        "{e}"
    );
    let idx = d.join("idx");
    std::fs::create_dir(&idx).unwrap();
    sparse(&idx.join("model.safetensors.index.json"), 300 << 20);
    let e = guarded(d, &["inspect", s(&idx)]).fails();
    assert!(
        e.contains("index.json") && e.contains("more than the 268435456 bytes"),
        "{e}"
    );
    // A huge `--stats` file.
    let adapter = d.join("a");
    guarded(
        d,
        &[
            "-q",
            "init",
            s(&model),
            "--out",
            s(&adapter),
            "--target",
            r"layers\.0\.mlp\.up_proj",
        ],
    )
    .ok();
    sparse(&d.join("stats.json"), 100 << 20);
    let e = guarded(
        d,
        &[
            "merge",
            s(&adapter),
            "--out",
            "m",
            "--routing",
            "stats",
            "--stats",
            s(&d.join("stats.json")),
        ],
    )
    .fails();
    assert!(e.contains("stats.json") && e.contains("bytes"), "{e}");
    // Each other small JSON file is capped at 64 MiB, and a hub ref or token at 4 KiB,
    // with a message naming the file and its size.
    let named = |e: &str, file: &str, cap: u64| {
        assert!(
            e.contains(file) && e.contains(&format!("more than the {cap} bytes")),
            "{file}: {e}"
        );
    };
    let cap = 64 << 20;
    // adapter_config.json of an adapter directory.
    let ac = d.join("ac");
    std::fs::create_dir(&ac).unwrap();
    sparse(&ac.join("adapter_config.json"), 100 << 20);
    let e = guarded(d, &["merge", s(&ac), "--out", "m2"]).fails();
    named(&e, "adapter_config.json", cap);
    // routing_stats.json of a trained directory.
    sparse(&adapter.join("routing_stats.json"), 100 << 20);
    let e = guarded(d, &["report", s(&adapter), "--out", "r.html"]).fails();
    named(&e, "routing_stats.json", cap);
    std::fs::remove_file(adapter.join("routing_stats.json")).unwrap();
    // shard.json of a part.
    let part = d.join("part");
    std::fs::create_dir(&part).unwrap();
    sparse(&part.join("shard.json"), 100 << 20);
    let e = guarded(d, &["join", s(&part), "--out", "j"]).fails();
    named(&e, "shard.json", cap);
    // modules.json of a sentence-transformers model.
    std::fs::remove_file(big.join("config.json")).unwrap();
    std::fs::copy(model.join("config.json"), big.join("config.json")).unwrap();
    sparse(&big.join("modules.json"), 100 << 20);
    let e = guarded(
        d,
        &[
            "init",
            s(&big),
            "--out",
            "o3",
            "--target",
            r"layers\.0\.mlp\.up_proj",
        ],
    )
    .fails();
    named(&e, "modules.json", cap);
    // A hub ref in the cache.
    let cache = d.join("cache");
    let refs = cache.join("models--Org--Tiny/refs");
    std::fs::create_dir_all(&refs).unwrap();
    sparse(&refs.join("main"), 1 << 20);
    let with_env = |env: &[(&str, &Path)], online: bool, args: &[&str]| {
        let mut c = gse_cmd(d);
        c.env("HF_HUB_CACHE", &cache).args(args);
        for (k, v) in env {
            c.env(k, v);
        }
        if online {
            c.env_remove("HF_HUB_OFFLINE")
                .env("HF_ENDPOINT", "http://127.0.0.1:9");
        }
        let (st, stdout, stderr) = finish(capped(c).spawn().unwrap(), &args.join(" "));
        Run {
            code: st.code().unwrap_or(-1),
            stdout,
            stderr,
        }
    };
    let e = with_env(&[], false, &["inspect", "Org/Tiny"]).fails();
    named(&e, "refs/main", 4096);
    // A hub token file (`HF_TOKEN_PATH`, `HF_HOME/token`): an error naming it before
    // any request, not a run that goes on silently without the token.
    std::fs::remove_file(refs.join("main")).unwrap();
    let token = d.join("token");
    sparse(&token, 1 << 20);
    let e = with_env(&[("HF_TOKEN_PATH", &token)], true, &["inspect", "Org/Tiny"]).fails();
    named(&e, s(&token), 4096);
    let home = d.join("hf-home");
    std::fs::create_dir(&home).unwrap();
    sparse(&home.join("token"), 1 << 20);
    let e = with_env(&[("HF_HOME", &home)], true, &["inspect", "Org/Tiny"]).fails();
    named(&e, "hf-home/token", 4096);
}

#[test]
fn a_special_file_among_the_non_weight_files_is_named_not_left_out() {
    let t = tmp();
    let d = t.path();
    let model = d.join("model");
    synth(&model, "bf16", 1, 0, 2);
    for (name, make) in [
        // A name synth does not write (it writes `tokenizer.json` itself).
        (
            "special_tokens_map.json",
            &(|p: &Path| mkfifo(p)) as &dyn Fn(&Path),
        ),
        ("chat_template.json", &|p: &Path| {
            std::os::unix::fs::symlink("/nonexistent/x", p).unwrap()
        }),
    ] {
        let p = model.join(name);
        make(&p);
        let out = d.join(format!("out-{name}"));
        let e = guarded(
            d,
            &[
                "init",
                s(&model),
                "--out",
                s(&out),
                "--target",
                r"layers\.0\.mlp\.up_proj",
            ],
        )
        .fails();
        assert!(e.contains(name), "{name}: {e}");
        assert!(!out.exists(), "{name}");
        std::fs::remove_file(&p).unwrap();
    }
}

#[test]
fn paths_that_loop_are_paths_and_revisions_must_be_ref_names() {
    let t = tmp();
    let d = t.path();
    // A symlink loop whose name looks like a hub id: a path, never sent to the network.
    std::fs::create_dir(d.join("org")).unwrap();
    std::os::unix::fs::symlink("m", d.join("org/m")).unwrap();
    let mut c = gse_cmd(d);
    c.env_remove("HF_HUB_OFFLINE")
        .env("HF_ENDPOINT", "http://127.0.0.1:9")
        .args(["inspect", "org/m"]);
    let e = run_cmd(c).fails();
    assert!(
        e.contains("cannot open `org/m`") && !e.contains("hub"),
        "{e}"
    );
    // Two .safetensors symlinks that loop: the file is named, not "shard order".
    let dir = d.join("loops");
    std::fs::create_dir(&dir).unwrap();
    std::os::unix::fs::symlink("b.safetensors", dir.join("a.safetensors")).unwrap();
    std::os::unix::fs::symlink("a.safetensors", dir.join("b.safetensors")).unwrap();
    let e = guarded(d, &["inspect", s(&dir)]).fails();
    assert!(
        e.contains("a.safetensors") && !e.contains("shard order"),
        "{e}"
    );
    // A revision with CR/LF is refused before it names a file, and shown escaped.
    let e = guarded(
        d,
        &[
            "inspect",
            "Org/Tiny",
            "--revision",
            "main\r\nX-Injected: 1",
            "--offline",
        ],
    )
    .fails();
    assert!(
        e.contains(r"main\r\nX-Injected") && !e.contains('\r'),
        "{e:?}"
    );
}

#[test]
fn contradicting_flags_and_unfit_targets_are_usage_errors() {
    let t = tmp();
    let d = t.path();
    let model = d.join("model");
    synth(&model, "bf16", 1, 0, 2);
    let e = guarded(
        d,
        &[
            "init",
            s(&model),
            "--out",
            "o",
            "--ablation",
            "no-specialized",
            "--top-k",
            "5",
        ],
    )
    .fails();
    assert!(e.contains("`--top-k 5` routes specialized experts"), "{e}");
    // `train --blocks 1000` on the built-in model names it, not a staging path.
    let e = guarded(
        d,
        &["train", "--out", "run", "--blocks", "1000", "--steps", "1"],
    )
    .fails();
    assert!(
        e.contains("built-in tiny `qwen3-vl-4b` has 36 text layers") && !e.contains("gse-partial"),
        "{e}"
    );
    // A target the original does not have is exit 2 in verify too.
    let a = d.join("a");
    guarded(
        d,
        &[
            "-q",
            "init",
            s(&model),
            "--out",
            s(&a),
            "--target",
            r"layers\.0\.mlp\.up_proj",
        ],
    )
    .ok();
    let other = d.join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::copy(model.join("config.json"), other.join("config.json")).unwrap();
    std::fs::copy(
        model.join("model.safetensors"),
        other.join("model.safetensors"),
    )
    .unwrap();
    rewrite_safetensors(&other.join("model.safetensors"), |ts, _| {
        for t in ts.iter_mut() {
            if t.0 == "model.language_model.layers.0.mlp.up_proj.weight" {
                t.0 = "model.language_model.layers.0.mlp.renamed.weight".into();
            }
        }
    });
    let e = guarded(d, &["verify", s(&a), "--original", s(&other)]).fails();
    assert!(
        e.contains("layers.0.mlp.up_proj") && e.contains("not a weight"),
        "{e}"
    );
    // `adapter_dtype` f16 and f64 get the same kind of message, naming the field.
    for bad in ["f16", "f64"] {
        let p = a.join("adapter_config.json");
        let text = std::fs::read_to_string(&p).unwrap();
        std::fs::write(
            &p,
            text.replace(
                "\"adapter_dtype\": \"f32\"",
                &format!("\"adapter_dtype\": \"{bad}\""),
            ),
        )
        .unwrap();
        let e = guarded(d, &["verify", s(&a), "--original", s(&model)]).fails();
        assert!(
            e.contains("`adapter_dtype`: unknown variant")
                && e.contains("expected `f32` or `bf16`"),
            "{bad}: {e}"
        );
        std::fs::write(&p, text).unwrap();
    }
}
