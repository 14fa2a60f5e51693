//! Output pins: every file that `synth`, `init`, `merge` (dense and LoRA), `forward`
//! and `train` write on tiny inputs, by SHA-256. These digests were taken from the
//! gse that existed before the layering refactor (issue 9), which had to leave every
//! output byte-identical; a change that moves one of them on purpose updates the
//! table and says why in CHANGELOG.md (synth's tokenizer and processor files of issue
//! 22 were added, and every directory that copies a synth's files carries them). `init_report.json` is left out (it holds
//! timings); JSON files that record their own directory are hashed with that
//! directory replaced by `<tmp>`, and `train_log.json` without its `seconds` fields.
//! Every output directory's `.gse-output` marker is pinned too (its content depends
//! only on the verb).
//!
//! Digests are of one CPU type: faer picks SIMD kernels at run time, so the SVD's
//! last bits may differ on another (docs/ARCHITECTURE.md, "What is reproducible").

use std::path::Path;
use std::process::Command;

use crate::common::{f32_bytes, gse, raw, st_file, tmp, write};

fn sha256(bytes: &[u8]) -> String {
    let mut child = Command::new("sha256sum")
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("sha256sum (coreutils) runs");
    use std::io::Write;
    child.stdin.take().unwrap().write_all(bytes).unwrap();
    let out = child.wait_with_output().unwrap();
    String::from_utf8(out.stdout).unwrap()[..16].to_string()
}

fn files(root: &Path, dir: &Path, out: &mut Vec<(String, Vec<u8>)>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            files(root, &p, out);
        } else {
            let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
            out.push((rel, std::fs::read(&p).unwrap()));
        }
    }
}

/// Removes every `seconds` field (wall-clock timings) from a JSON value.
fn drop_seconds(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            m.retain(|k, _| k != "seconds");
            m.values_mut().for_each(drop_seconds);
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(drop_seconds),
        _ => {}
    }
}

#[test]
fn outputs_are_pinned() {
    let dir = tmp();
    let d = dir.path();
    let run = |args: &[&str]| {
        let mut a = vec!["--no-progress", "-q"];
        a.extend_from_slice(args);
        gse(d, &a).ok();
    };
    run(&["synth", "--model", "qwen3-vl-4b", "--out", "m4"]);
    run(&[
        "synth",
        "--model",
        "qwen3-vl-4b",
        "--dtype",
        "f32",
        "--shards",
        "2",
        "--out",
        "m4f",
    ]);
    run(&["synth", "--model", "qwen3-vl-30b-a3b", "--out", "moe"]);
    run(&["init", "m4", "--out", "a"]);
    run(&[
        "init",
        "m4f",
        "--out",
        "af",
        "--convention",
        "reference",
        "--adapter-dtype",
        "bf16",
    ]);
    run(&[
        "init",
        "m4",
        "--out",
        "ab",
        "--base-dtype",
        "f32",
        "--ablation",
        "no-svd",
    ]);
    run(&[
        "init",
        "moe",
        "--out",
        "amoe",
        "--specialized-scaling",
        "constant",
    ]);
    // MoE experts as targets: two fused tensors of one layer, split over the workers.
    run(&[
        "init",
        "moe",
        "--out",
        "amx",
        "--moe-experts",
        "--target",
        r"layers\.0\.mlp\.experts\.",
    ]);
    run(&["merge", "a", "--out", "ma"]);
    run(&["merge", "af", "--out", "maf", "--dtype", "f32"]);
    run(&["merge", "a", "--to-lora", "8", "--out", "la"]);
    run(&[
        "merge",
        "amoe",
        "--out",
        "mmoe",
        "--routing",
        "generalized-only",
    ]);
    // 5 tokens of a q_proj input (n = 64): a fixed, hand-written sequence.
    let x: Vec<f32> = (0..5 * 64)
        .map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0)
        .collect();
    write(
        &d.join("x.safetensors"),
        st_file(&[raw("x", "F32", &[5, 64], f32_bytes(&x))], None),
    );
    let q = "model.language_model.layers.0.self_attn.q_proj";
    run(&[
        "forward",
        "a",
        "--module",
        q,
        "--input",
        "x.safetensors",
        "--out",
        "y.safetensors",
    ]);
    let small = [
        "--train-samples",
        "512",
        "--heldout-samples",
        "64",
        "--batch-size",
        "16",
    ];
    let mut probe = vec![
        "--threads",
        "2",
        "train",
        "--out",
        "t",
        "--steps",
        "6",
        "--eval-every",
        "3",
    ];
    probe.extend_from_slice(&small);
    probe.extend_from_slice(&["--probe-gradients", "--probe-batches", "2"]);
    run(&probe);
    let mut train = vec![
        "--threads",
        "2",
        "train",
        "--out",
        "t2",
        "--steps",
        "8",
        "--eval-every",
        "4",
    ];
    train.extend_from_slice(&small);
    run(&train);

    let mut all = Vec::new();
    files(d, d, &mut all);
    let prefix = d.to_string_lossy().into_owned();
    let got: Vec<String> = all
        .iter()
        .filter(|(rel, _)| !rel.ends_with("init_report.json") && rel != "x.safetensors")
        .map(|(rel, bytes)| {
            let bytes = if rel.ends_with("train_log.json") {
                let mut v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
                drop_seconds(&mut v);
                serde_json::to_string(&v)
                    .unwrap()
                    .replace(&prefix, "<tmp>")
                    .into_bytes()
            } else if rel.ends_with(".json") {
                String::from_utf8(bytes.clone())
                    .unwrap()
                    .replace(&prefix, "<tmp>")
                    .into_bytes()
            } else {
                bytes.clone()
            };
            format!("{} {rel}", sha256(&bytes))
        })
        .collect();
    let want: Vec<&str> = PINNED
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    if got != want {
        panic!("output digests changed; now:\n{}", got.join("\n"));
    }
}

const PINNED: &str = "
429cfbbf6246e91a a/.gse-output
ef9e85708c5dd5f7 a/adapter_config.json
5898399f87af8e34 a/adapter_model.safetensors
fee9427c9b6415a9 a/base/chat_template.jinja
baf654c7f109b56f a/base/config.json
dbbe52da0c251a57 a/base/generation_config.json
09e136d9d51e86e1 a/base/model.safetensors
eb5566a303c43077 a/base/preprocessor_config.json
a582956e4cfa0217 a/base/tokenizer.json
f9fb046b97fbe27a a/base/tokenizer_config.json
7ab7abc9cd2c50f9 a/base/video_preprocessor_config.json
429cfbbf6246e91a ab/.gse-output
7ae10bbc71fa852b ab/adapter_config.json
313004412e6f5839 ab/adapter_model.safetensors
fee9427c9b6415a9 ab/base/chat_template.jinja
baf654c7f109b56f ab/base/config.json
dbbe52da0c251a57 ab/base/generation_config.json
86468ede5a811310 ab/base/model.safetensors
eb5566a303c43077 ab/base/preprocessor_config.json
a582956e4cfa0217 ab/base/tokenizer.json
f9fb046b97fbe27a ab/base/tokenizer_config.json
7ab7abc9cd2c50f9 ab/base/video_preprocessor_config.json
429cfbbf6246e91a af/.gse-output
1b396c6f9c594570 af/adapter_config.json
152b69d475e7303a af/adapter_model.safetensors
fee9427c9b6415a9 af/base/chat_template.jinja
8eaf45168f284910 af/base/config.json
dbbe52da0c251a57 af/base/generation_config.json
2732a3b52dc0cfc1 af/base/model-00001-of-00002.safetensors
e3f374b8445de460 af/base/model-00002-of-00002.safetensors
3d6da6d1764920bd af/base/model.safetensors.index.json
eb5566a303c43077 af/base/preprocessor_config.json
a582956e4cfa0217 af/base/tokenizer.json
f9fb046b97fbe27a af/base/tokenizer_config.json
7ab7abc9cd2c50f9 af/base/video_preprocessor_config.json
429cfbbf6246e91a amoe/.gse-output
e2ab071afa03d0ce amoe/adapter_config.json
03cd80443b0d6089 amoe/adapter_model.safetensors
fee9427c9b6415a9 amoe/base/chat_template.jinja
d4c67f62007718e9 amoe/base/config.json
dbbe52da0c251a57 amoe/base/generation_config.json
90bab12906adff0f amoe/base/model.safetensors
eb5566a303c43077 amoe/base/preprocessor_config.json
a582956e4cfa0217 amoe/base/tokenizer.json
f9fb046b97fbe27a amoe/base/tokenizer_config.json
7ab7abc9cd2c50f9 amoe/base/video_preprocessor_config.json
429cfbbf6246e91a amx/.gse-output
18e116874b036f69 amx/adapter_config.json
9e368c092c7eb1d3 amx/adapter_model.safetensors
fee9427c9b6415a9 amx/base/chat_template.jinja
d4c67f62007718e9 amx/base/config.json
dbbe52da0c251a57 amx/base/generation_config.json
6789e87843b12c15 amx/base/model.safetensors
eb5566a303c43077 amx/base/preprocessor_config.json
a582956e4cfa0217 amx/base/tokenizer.json
f9fb046b97fbe27a amx/base/tokenizer_config.json
7ab7abc9cd2c50f9 amx/base/video_preprocessor_config.json
625ae9ab6f3de06c la/.gse-output
e3ba91348365d62e la/adapter_config.json
b071aba2b642fd49 la/adapter_model.safetensors
11095b55ee016cd7 m4/.gse-output
fee9427c9b6415a9 m4/chat_template.jinja
baf654c7f109b56f m4/config.json
dbbe52da0c251a57 m4/generation_config.json
ca44ec32183abd80 m4/model.safetensors
eb5566a303c43077 m4/preprocessor_config.json
a582956e4cfa0217 m4/tokenizer.json
f9fb046b97fbe27a m4/tokenizer_config.json
7ab7abc9cd2c50f9 m4/video_preprocessor_config.json
11095b55ee016cd7 m4f/.gse-output
fee9427c9b6415a9 m4f/chat_template.jinja
8eaf45168f284910 m4f/config.json
dbbe52da0c251a57 m4f/generation_config.json
6d17b583911e2408 m4f/model-00001-of-00002.safetensors
daaedfd439e69c68 m4f/model-00002-of-00002.safetensors
3d6da6d1764920bd m4f/model.safetensors.index.json
eb5566a303c43077 m4f/preprocessor_config.json
a582956e4cfa0217 m4f/tokenizer.json
f9fb046b97fbe27a m4f/tokenizer_config.json
7ab7abc9cd2c50f9 m4f/video_preprocessor_config.json
625ae9ab6f3de06c ma/.gse-output
fee9427c9b6415a9 ma/chat_template.jinja
baf654c7f109b56f ma/config.json
dbbe52da0c251a57 ma/generation_config.json
ff3d19552f040f38 ma/model.safetensors
eb5566a303c43077 ma/preprocessor_config.json
a582956e4cfa0217 ma/tokenizer.json
f9fb046b97fbe27a ma/tokenizer_config.json
7ab7abc9cd2c50f9 ma/video_preprocessor_config.json
625ae9ab6f3de06c maf/.gse-output
fee9427c9b6415a9 maf/chat_template.jinja
5a37f6a14e3658bc maf/config.json
dbbe52da0c251a57 maf/generation_config.json
bb9d9a26f79b80f1 maf/model-00001-of-00002.safetensors
a0c26f9d7f143223 maf/model-00002-of-00002.safetensors
3d6da6d1764920bd maf/model.safetensors.index.json
eb5566a303c43077 maf/preprocessor_config.json
a582956e4cfa0217 maf/tokenizer.json
f9fb046b97fbe27a maf/tokenizer_config.json
7ab7abc9cd2c50f9 maf/video_preprocessor_config.json
625ae9ab6f3de06c mmoe/.gse-output
fee9427c9b6415a9 mmoe/chat_template.jinja
d4c67f62007718e9 mmoe/config.json
dbbe52da0c251a57 mmoe/generation_config.json
da71a7b0498d832d mmoe/model.safetensors
eb5566a303c43077 mmoe/preprocessor_config.json
a582956e4cfa0217 mmoe/tokenizer.json
f9fb046b97fbe27a mmoe/tokenizer_config.json
7ab7abc9cd2c50f9 mmoe/video_preprocessor_config.json
11095b55ee016cd7 moe/.gse-output
fee9427c9b6415a9 moe/chat_template.jinja
d4c67f62007718e9 moe/config.json
dbbe52da0c251a57 moe/generation_config.json
abad4128121d97e1 moe/model.safetensors
eb5566a303c43077 moe/preprocessor_config.json
a582956e4cfa0217 moe/tokenizer.json
f9fb046b97fbe27a moe/tokenizer_config.json
7ab7abc9cd2c50f9 moe/video_preprocessor_config.json
66cdf82084f152b7 t/.gse-output
b2f0546829fa2d3c t/dataset.json
9a6d488e01c76979 t/dataset.safetensors
e2445c6501e6f29a t/gradient_probe.json
66cdf82084f152b7 t/model/.gse-output
fee9427c9b6415a9 t/model/chat_template.jinja
8eaf45168f284910 t/model/config.json
dbbe52da0c251a57 t/model/generation_config.json
1366ce908f1ee4e2 t/model/model.safetensors
eb5566a303c43077 t/model/preprocessor_config.json
a582956e4cfa0217 t/model/tokenizer.json
f9fb046b97fbe27a t/model/tokenizer_config.json
7ab7abc9cd2c50f9 t/model/video_preprocessor_config.json
66cdf82084f152b7 t2/.gse-output
959d3e9303e91829 t2/adapters/alpha-0/adapter_config.json
648e4539271009d2 t2/adapters/alpha-0/adapter_model.safetensors
fee9427c9b6415a9 t2/adapters/alpha-0/base/chat_template.jinja
8eaf45168f284910 t2/adapters/alpha-0/base/config.json
dbbe52da0c251a57 t2/adapters/alpha-0/base/generation_config.json
7ea65c4017eb07f6 t2/adapters/alpha-0/base/model.safetensors
eb5566a303c43077 t2/adapters/alpha-0/base/preprocessor_config.json
a582956e4cfa0217 t2/adapters/alpha-0/base/tokenizer.json
f9fb046b97fbe27a t2/adapters/alpha-0/base/tokenizer_config.json
7ab7abc9cd2c50f9 t2/adapters/alpha-0/base/video_preprocessor_config.json
e9b97f618b9f7d72 t2/adapters/alpha-0/init_adapter_model.safetensors
565e24e5ee36d79b t2/adapters/alpha-0/routing_stats.json
1bf74e1a334d37ee t2/adapters/constant-scaling/adapter_config.json
4690ae2e7065fd58 t2/adapters/constant-scaling/adapter_model.safetensors
fee9427c9b6415a9 t2/adapters/constant-scaling/base/chat_template.jinja
8eaf45168f284910 t2/adapters/constant-scaling/base/config.json
dbbe52da0c251a57 t2/adapters/constant-scaling/base/generation_config.json
7ea65c4017eb07f6 t2/adapters/constant-scaling/base/model.safetensors
eb5566a303c43077 t2/adapters/constant-scaling/base/preprocessor_config.json
a582956e4cfa0217 t2/adapters/constant-scaling/base/tokenizer.json
f9fb046b97fbe27a t2/adapters/constant-scaling/base/tokenizer_config.json
7ab7abc9cd2c50f9 t2/adapters/constant-scaling/base/video_preprocessor_config.json
6e0a49811fae0a18 t2/adapters/constant-scaling/init_adapter_model.safetensors
0a1d4400d3998b38 t2/adapters/constant-scaling/routing_stats.json
959d3e9303e91829 t2/adapters/gse/adapter_config.json
385458cc3c78b39d t2/adapters/gse/adapter_model.safetensors
fee9427c9b6415a9 t2/adapters/gse/base/chat_template.jinja
8eaf45168f284910 t2/adapters/gse/base/config.json
dbbe52da0c251a57 t2/adapters/gse/base/generation_config.json
7ea65c4017eb07f6 t2/adapters/gse/base/model.safetensors
eb5566a303c43077 t2/adapters/gse/base/preprocessor_config.json
a582956e4cfa0217 t2/adapters/gse/base/tokenizer.json
f9fb046b97fbe27a t2/adapters/gse/base/tokenizer_config.json
7ab7abc9cd2c50f9 t2/adapters/gse/base/video_preprocessor_config.json
e9b97f618b9f7d72 t2/adapters/gse/init_adapter_model.safetensors
87be665f94ba54f6 t2/adapters/gse/routing_stats.json
7b4f599194141aaf t2/adapters/no-svd/adapter_config.json
0331d2e6c3b116cd t2/adapters/no-svd/adapter_model.safetensors
fee9427c9b6415a9 t2/adapters/no-svd/base/chat_template.jinja
8eaf45168f284910 t2/adapters/no-svd/base/config.json
dbbe52da0c251a57 t2/adapters/no-svd/base/generation_config.json
1366ce908f1ee4e2 t2/adapters/no-svd/base/model.safetensors
eb5566a303c43077 t2/adapters/no-svd/base/preprocessor_config.json
a582956e4cfa0217 t2/adapters/no-svd/base/tokenizer.json
f9fb046b97fbe27a t2/adapters/no-svd/base/tokenizer_config.json
7ab7abc9cd2c50f9 t2/adapters/no-svd/base/video_preprocessor_config.json
2d4c205520830bf5 t2/adapters/no-svd/init_adapter_model.safetensors
e8c6d5ec1fbcf54c t2/adapters/no-svd/routing_stats.json
5b717a68cc825e38 t2/curves.svg
7c2f750e8e4df95d t2/dataset.json
78c24655967fbf4d t2/dataset.safetensors
66cdf82084f152b7 t2/model/.gse-output
fee9427c9b6415a9 t2/model/chat_template.jinja
8eaf45168f284910 t2/model/config.json
dbbe52da0c251a57 t2/model/generation_config.json
1366ce908f1ee4e2 t2/model/model.safetensors
eb5566a303c43077 t2/model/preprocessor_config.json
a582956e4cfa0217 t2/model/tokenizer.json
f9fb046b97fbe27a t2/model/tokenizer_config.json
7ab7abc9cd2c50f9 t2/model/video_preprocessor_config.json
3450c97d71773fc4 t2/train_log.csv
dbfb82e77ac65f19 t2/train_log.json
309c9e8c5461d3a1 y.safetensors
";

/// Every output file of a few runs at one `--simd` level (timing reports left out),
/// plus the JSON reports of `verify`, their timings removed.
fn outputs_at(simd: &str) -> Vec<(String, Vec<u8>)> {
    let dir = tmp();
    let d = dir.path();
    let run = |args: &[&str]| {
        let mut a = vec!["--no-progress", "-q", "--threads", "2", "--simd", simd];
        a.extend_from_slice(args);
        gse(d, &a).ok()
    };
    for (dtype, out) in [("bf16", "mb"), ("f16", "mh"), ("f32", "mf")] {
        run(&[
            "synth",
            "--model",
            "qwen3-vl-4b",
            "--dtype",
            dtype,
            "--out",
            out,
        ]);
    }
    run(&["synth", "--model", "qwen3-vl-30b-a3b", "--out", "moe"]);
    run(&["init", "mb", "--out", "ab"]);
    run(&["init", "mh", "--out", "ah", "--convention", "reference"]);
    run(&["init", "mf", "--out", "af", "--adapter-dtype", "bf16"]);
    run(&["init", "mb", "--out", "an", "--no-base"]);
    run(&[
        "init",
        "moe",
        "--out",
        "ax",
        "--moe-experts",
        "--target",
        r"layers\.0\.mlp\.experts\.",
    ]);
    let mut reports = Vec::new();
    for (a, m) in [
        ("ab", "mb"),
        ("ah", "mh"),
        ("af", "mf"),
        ("an", "mb"),
        ("ax", "moe"),
    ] {
        let json = run(&["--output-format", "json", "verify", a, "--base-model", m]);
        let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
        drop_seconds(&mut v);
        // Throughput is a timing too.
        v.as_object_mut().unwrap().remove("read_mb_per_s");
        let text = serde_json::to_string(&v)
            .unwrap()
            .replace(&*d.to_string_lossy(), "<tmp>");
        reports.push((format!("verify {a}"), text.into_bytes()));
    }
    run(&["merge", "ab", "--out", "mab"]);
    run(&["merge", "an", "--out", "man", "--dtype", "f32"]);
    run(&["merge", "ax", "--out", "max"]);
    let mut all = Vec::new();
    files(d, d, &mut all);
    all.retain(|(rel, _)| !rel.ends_with("init_report.json"));
    // An adapter-only config records the original checkpoint's absolute path.
    let prefix = d.to_string_lossy().into_owned();
    for (rel, bytes) in &mut all {
        if rel.ends_with(".json") {
            *bytes = String::from_utf8(std::mem::take(bytes))
                .unwrap()
                .replace(&prefix, "<tmp>")
                .into_bytes();
        }
    }
    all.extend(reports);
    all
}

/// `--simd` changes only which instructions gse's own loops use (util::simd), never a
/// bit of what they compute: init (bf16, f16, f32, adapter-only, MoE experts),
/// verify's reports and merge agree byte for byte at every level. On a CPU without
/// AVX2 or AVX-512 the wider levels fall back to the baseline and compare equal
/// trivially; the project's CI machine has AVX-512.
#[test]
fn outputs_do_not_depend_on_the_instruction_set() {
    let base = outputs_at("baseline");
    for simd in ["avx2", "avx512"] {
        let other = outputs_at(simd);
        let names = |v: &[(String, Vec<u8>)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
        assert_eq!(names(&base), names(&other), "--simd {simd}: other files");
        for ((name, a), (_, b)) in base.iter().zip(&other) {
            assert!(
                a == b,
                "--simd {simd}: `{name}` differs from --simd baseline"
            );
        }
    }
}
