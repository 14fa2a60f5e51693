//! The foundation of gse, tested from the outside: reading single and sharded
//! checkpoints (library and `gse inspect`), every malformed input, offline hub ids,
//! the streaming writer and mirror writer, staging, the target plan of Qwen3-VL-4B,
//! `gse synth` determinism and spectra, and CLI snapshots.
//!
//! References are independent of the code under test: numpy decodes tensors from the
//! raw bytes and the header, bad files are built byte by byte (tests/it/common.rs), and the
//! tensor list of the real Qwen3-VL-4B checkpoint is fixtures/configs/…/tensors.tsv.

use crate::common;
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::common::*;
use gse::io::checkpoint::{Checkpoint, Source};
use gse::io::staging::Staging;
use gse::io::writer::{write_mirror, SafetensorsWriter};
use gse::io::TensorMeta;
use gse::model::plan::{Plan, TargetRule};
use proptest::prelude::*;
use safetensors::{Dtype, SafeTensors};
use serde_json::{json, Value};

fn manifest(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn s(p: &Path) -> &str {
    p.to_str().expect("temporary paths are UTF-8")
}

// ---------------------------------------------------------------------------------
// The independent reference lists.

/// (kind, name prefix, name suffix, count, real shape, tiny shape).
type Kind = (
    &'static str,
    &'static str,
    &'static str,
    usize,
    [usize; 2],
    [usize; 2],
);

/// The GSE targets of Qwen3-VL-4B by module kind: name prefix and suffix, count, shape
/// of the real model, shape at the family's tiny size. Worked by hand from the config:
/// text H = 2560, 32 heads × d 128 = 4096, 8 kv heads × 128 = 1024, I = 9728, 36 layers;
/// vision h = 1024, I = 4096, depth 24, merge 2 → h·s² = 4096, out_hidden 2560,
/// 3 deepstack mergers. Tiny: H 64, 4 heads × 16 = 64, 4·8/32 = 1 kv head × 16 = 16,
/// I 128; vision h 32, I 64, h·s² = 128, out_hidden 64.
#[rustfmt::skip]
const KINDS: &[Kind] = &[
    ("text.self_attn.q_proj", "model.language_model.layers.", ".self_attn.q_proj.weight", 36, [4096, 2560], [64, 64]),
    ("text.self_attn.k_proj", "model.language_model.layers.", ".self_attn.k_proj.weight", 36, [1024, 2560], [16, 64]),
    ("text.self_attn.v_proj", "model.language_model.layers.", ".self_attn.v_proj.weight", 36, [1024, 2560], [16, 64]),
    ("text.self_attn.o_proj", "model.language_model.layers.", ".self_attn.o_proj.weight", 36, [2560, 4096], [64, 64]),
    ("text.mlp.gate_proj", "model.language_model.layers.", ".mlp.gate_proj.weight", 36, [9728, 2560], [128, 64]),
    ("text.mlp.up_proj", "model.language_model.layers.", ".mlp.up_proj.weight", 36, [9728, 2560], [128, 64]),
    ("text.mlp.down_proj", "model.language_model.layers.", ".mlp.down_proj.weight", 36, [2560, 9728], [64, 128]),
    ("vision.attn.qkv", "model.visual.blocks.", ".attn.qkv.weight", 24, [3072, 1024], [96, 32]),
    ("vision.attn.proj", "model.visual.blocks.", ".attn.proj.weight", 24, [1024, 1024], [32, 32]),
    ("vision.mlp.linear_fc1", "model.visual.blocks.", ".mlp.linear_fc1.weight", 24, [4096, 1024], [64, 32]),
    ("vision.mlp.linear_fc2", "model.visual.blocks.", ".mlp.linear_fc2.weight", 24, [1024, 4096], [32, 64]),
    ("vision.merger.linear_fc1", "model.visual.merger", ".linear_fc1.weight", 1, [4096, 4096], [128, 128]),
    ("vision.merger.linear_fc2", "model.visual.merger", ".linear_fc2.weight", 1, [2560, 4096], [64, 128]),
    ("vision.deepstack.linear_fc1", "model.visual.deepstack_merger_list.", ".linear_fc1.weight", 3, [4096, 4096], [128, 128]),
    ("vision.deepstack.linear_fc2", "model.visual.deepstack_merger_list.", ".linear_fc2.weight", 3, [2560, 4096], [64, 128]),
];

/// Checks (name, kind, shape) targets against [`KINDS`]; `tiny` picks the shape column.
fn check_kinds<'a>(targets: impl IntoIterator<Item = (&'a str, &'a str, [usize; 2])>, tiny: bool) {
    let mut counts = vec![0usize; KINDS.len()];
    for (name, kind, shape) in targets {
        let rows: Vec<usize> = (0..KINDS.len())
            .filter(|&i| name.starts_with(KINDS[i].1) && name.ends_with(KINDS[i].2))
            .collect();
        assert_eq!(rows.len(), 1, "`{name}` matches {} kinds", rows.len());
        let k = &KINDS[rows[0]];
        assert_eq!(kind, k.0, "kind of `{name}`");
        assert_eq!(shape, if tiny { k.5 } else { k.4 }, "shape of `{name}`");
        counts[rows[0]] += 1;
    }
    for (k, c) in KINDS.iter().zip(counts) {
        assert_eq!(c, k.3, "number of `{}` targets", k.0);
    }
}

// ---------------------------------------------------------------------------------
// Reading: single and sharded, three dtypes, library and `gse inspect`.

/// numpy decode of a model directory straight from the bytes: shards in index order
/// (or the single file), tensors by data offset, bf16 widened by shifting its bits,
/// f16 by numpy. Writes PREFIX.json (rows) and PREFIX.f32 (all values, little-endian).
const DECODE_PY: &str = r#"
import json, os, struct, sys
import numpy as np
d, prefix = sys.argv[1], sys.argv[2]
idx = os.path.join(d, 'model.safetensors.index.json')
wm = json.load(open(idx))['weight_map'] if os.path.exists(idx) else None
files = sorted(set(wm.values())) if wm else ['model.safetensors']
rows, pos = [], 0
with open(prefix + '.f32', 'wb') as blob:
    for f in files:
        b = open(os.path.join(d, f), 'rb').read()
        n = struct.unpack('<Q', b[:8])[0]
        h = json.loads(b[8:8 + n]); h.pop('__metadata__', None)
        assert 8 + n + max(v['data_offsets'][1] for v in h.values()) == len(b)
        for name, v in sorted(h.items(), key=lambda kv: kv[1]['data_offsets']):
            if wm: assert wm[name] == f, name
            s, e = v['data_offsets']; raw = b[8 + n + s:8 + n + e]; dt = v['dtype']
            if dt == 'F32': x = np.frombuffer(raw, '<f4')
            elif dt == 'F16': x = np.frombuffer(raw, '<f2').astype('<f4')
            elif dt == 'BF16': x = (np.frombuffer(raw, '<u2').astype('<u4') << 16).view('<f4')
            else: raise SystemExit('unexpected dtype ' + dt)
            assert x.size == int(np.prod(v['shape'], dtype=np.int64))
            blob.write(x.astype('<f4').tobytes())
            rows.append(dict(name=name, dtype=dt.lower(), shape=v['shape'], file=f, start=pos, count=int(x.size)))
            pos += x.size
    if wm: assert len(wm) == len(rows)
json.dump(rows, open(prefix + '.json', 'w'))
"#;

struct Decoded {
    rows: Vec<Value>,
    values: Vec<f32>,
}

fn numpy_decode(dir: &Path, prefix: &Path) -> Decoded {
    python(DECODE_PY, &[s(dir), s(prefix)]);
    let rows: Vec<Value> =
        serde_json::from_str(&std::fs::read_to_string(prefix.with_extension("json")).unwrap())
            .unwrap();
    let bytes = std::fs::read(prefix.with_extension("f32")).unwrap();
    let values = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    Decoded { rows, values }
}

#[test]
fn reads_single_and_sharded_checkpoints_in_every_float_dtype() {
    let tmp = tmp();
    let tsv = tsv_rows();
    let linear: Vec<&str> = tsv
        .iter()
        .filter(|r| r.2 == "linear")
        .map(|r| r.0.as_str())
        .collect();
    for dtype in ["bf16", "f16", "f32"] {
        for shards in [1usize, 3] {
            let dir = tmp.path().join(format!("{dtype}-{shards}"));
            synth(&dir, dtype, shards, 5, 2);
            let np = numpy_decode(&dir, &tmp.path().join(format!("np-{dtype}-{shards}")));
            let ck = Checkpoint::open(s(&dir), None).unwrap();
            let ctx = format!("{dtype}, {shards} shard(s)");
            assert_eq!(ck.shards.len(), shards, "{ctx}");
            assert_eq!(ck.index.is_some(), shards > 1, "{ctx}");
            // Same names, in the real checkpoint's order (tiny keeps the structure).
            assert_eq!(ck.tensors.len(), tsv.len(), "{ctx}");
            assert_eq!(np.rows.len(), tsv.len(), "{ctx}");
            for ((t, row), want) in ck.tensors.iter().zip(&np.rows).zip(&tsv) {
                assert_eq!(t.name, want.0, "{ctx}");
                assert_eq!(row["name"], t.name.as_str(), "{ctx}");
                assert_eq!(row["dtype"], gse::io::dtype::dtype_name(t.dtype), "{ctx}");
                assert_eq!(row["dtype"], dtype, "{ctx}");
                assert_eq!(row["shape"], json!(t.shape), "{ctx}");
                assert_eq!(row["file"], ck.shards[t.shard].file_name.as_str(), "{ctx}");
                let (start, count) = (
                    row["start"].as_u64().unwrap() as usize,
                    row["count"].as_u64().unwrap() as usize,
                );
                let ours = ck.read_f32(t).unwrap();
                let theirs = &np.values[start..start + count];
                // Widening bf16/f16 → f32 is exact, so the bits must agree.
                assert!(
                    ours.iter()
                        .zip(theirs)
                        .all(|(a, b)| a.to_bits() == b.to_bits())
                        && ours.len() == count,
                    "values of `{}` differ from numpy ({ctx})",
                    t.name
                );
            }
            if dtype == "bf16" {
                // And a decode by hand of the raw bytes of one weight.
                let t = ck
                    .require("model.language_model.layers.0.mlp.down_proj.weight")
                    .unwrap();
                let hand: Vec<f32> = ck
                    .bytes(t)
                    .chunks_exact(2)
                    .map(|c| bf16_bits_to_f32(c[0], c[1]))
                    .collect();
                assert_eq!(hand.len(), 64 * 128);
                let ours = ck.read_f32(t).unwrap();
                assert!(hand
                    .iter()
                    .zip(&ours)
                    .all(|(a, b)| a.to_bits() == b.to_bits()));
            }
            if shards == 1 {
                // The file itself opens too, as a bare file.
                let file = dir.join("model.safetensors");
                let f = Checkpoint::open(s(&file), None).unwrap();
                assert_eq!(f.source, Source::File(file.clone()));
                assert_eq!(f.tensors.len(), ck.tensors.len());
                assert!(f.non_weight_files().unwrap().is_empty());
            }

            // The same through `gse inspect --output-format json`.
            let out = gse(tmp.path(), &["inspect", s(&dir), "--output-format", "json"]).ok();
            let v: Value = serde_json::from_str(&out).unwrap();
            assert_eq!(v["schema"], 1);
            assert_eq!(v["sharded"], shards > 1);
            assert_eq!(v["shards"].as_array().unwrap().len(), shards);
            let listed: Vec<Value> = v["tensors"].as_array().unwrap().clone();
            assert_eq!(listed.len(), np.rows.len(), "{ctx}");
            for (a, b) in listed.iter().zip(&np.rows) {
                for key in ["name", "dtype", "shape", "file"] {
                    assert_eq!(a[key], b[key], "{key} in inspect JSON ({ctx})");
                }
            }
            let numel: u64 = np.rows.iter().map(|r| r["count"].as_u64().unwrap()).sum();
            assert_eq!(v["total_params"], numel);
            let size = if dtype == "f32" { 4 } else { 2 };
            assert_eq!(v["total_bytes"], numel * size);
            let targets = v["targets"].as_array().unwrap();
            let names: Vec<&str> = targets
                .iter()
                .map(|t| t["name"].as_str().unwrap())
                .collect();
            assert_eq!(names, linear, "targets in storage order ({ctx})");
            assert_eq!(v["num_targets"], linear.len());
            assert!(targets.iter().all(|t| t["dtype"] == dtype));
            let shape =
                |t: &Value| -> [usize; 2] { serde_json::from_value(t["shape"].clone()).unwrap() };
            check_kinds(
                targets.iter().map(|t| {
                    (
                        t["name"].as_str().unwrap(),
                        t["kind"].as_str().unwrap(),
                        shape(t),
                    )
                }),
                true,
            );
        }
    }
}

// ---------------------------------------------------------------------------------
// Bad inputs: exit 2, the file named, and the tensor where there is one.

/// Opens `spec` with the library and with `gse inspect`; both must fail and name every needle.
fn expect_bad(cwd: &Path, spec: &str, needles: &[&str]) -> String {
    let err = Checkpoint::open(spec, None).unwrap_err().to_string();
    let stderr = gse(cwd, &["inspect", spec]).fails();
    for n in needles {
        assert!(err.contains(n), "library error lacks {n:?}: {err}");
        assert!(stderr.contains(n), "stderr lacks {n:?}: {stderr}");
    }
    stderr
}

fn bt(name: &str) -> String {
    format!("`{name}`")
}

fn four_floats() -> Vec<u8> {
    f32_bytes(&[1.0, -2.0, 3.5, 0.25])
}

/// A two-shard directory from (file, tensors) lists and an index text.
fn sharded_dir(dir: &Path, shards: &[(&str, Vec<Raw>)], index: &str) {
    for (file, tensors) in shards {
        write(&dir.join(file), st_file(tensors, Some(&[("format", "pt")])));
    }
    write(&dir.join("model.safetensors.index.json"), index);
}

#[test]
fn missing_files_are_named() {
    let tmp = tmp();
    let t = tmp.path();
    let absent = t.join("absent").join("model.safetensors");
    let named = bt(s(&absent));
    expect_bad(t, s(&absent), &[named.as_str(), "not found"]);
    let absent_dir = t.join("no-such-dir");
    expect_bad(t, s(&absent_dir), &[s(&absent_dir), "not found"]);
    // A directory without weights names the file it looked for.
    std::fs::create_dir_all(t.join("empty")).unwrap();
    expect_bad(
        t,
        s(&t.join("empty")),
        &[s(&t.join("empty").join("model.safetensors"))],
    );
    // `dir/model.safetensors` is a path even though it has the shape of a hub id.
    let stderr = gse(t, &["inspect", "sub/model.safetensors"]).fails();
    assert!(
        stderr.contains("`sub/model.safetensors` not found"),
        "{stderr}"
    );
    assert!(!stderr.contains("Hugging Face"), "{stderr}");
}

#[test]
fn index_problems_are_named() {
    let tmp = tmp();
    let t = tmp.path();
    let (s1, s2) = (
        "model-00001-of-00002.safetensors",
        "model-00002-of-00002.safetensors",
    );

    // A shard named by the index is missing.
    let d = t.join("missing-shard");
    write(
        &d.join(s1),
        st_file(&[raw("a", "F32", &[4], four_floats())], None),
    );
    write(
        &d.join("model.safetensors.index.json"),
        format!(
            r#"{{"metadata": {{"total_size": 32}}, "weight_map": {{"a": "{s1}", "b": "{s2}"}}}}"#
        ),
    );
    let idx = d.join("model.safetensors.index.json");
    expect_bad(t, s(&d), &[s(&d.join(s2)), s(&idx), "missing"]);

    // A tensor stored in two shards.
    let d = t.join("twice-in-shards");
    sharded_dir(
        &d,
        &[
            (
                s1,
                vec![
                    raw("a", "F32", &[4], four_floats()),
                    raw("b", "F32", &[4], four_floats()),
                ],
            ),
            (
                s2,
                vec![
                    raw("b", "F32", &[4], four_floats()),
                    raw("c", "F32", &[4], four_floats()),
                ],
            ),
        ],
        &format!(r#"{{"weight_map": {{"a": "{s1}", "b": "{s1}", "c": "{s2}"}}}}"#),
    );
    let stderr = expect_bad(t, s(&d), &["`b`", s(&d.join(s1)), s(&d.join(s2)), "twice"]);
    assert!(
        !stderr.contains("`a`") && !stderr.contains("`c`"),
        "{stderr}"
    );

    // A tensor named twice in the index's weight_map JSON text.
    let d = t.join("twice-in-index");
    sharded_dir(
        &d,
        &[
            (s1, vec![raw("a", "F32", &[4], four_floats())]),
            (s2, vec![raw("c", "F32", &[4], four_floats())]),
        ],
        &format!(r#"{{"weight_map": {{"a": "{s1}", "c": "{s2}", "a": "{s1}"}}}}"#),
    );
    expect_bad(
        t,
        s(&d),
        &[
            s(&d.join("model.safetensors.index.json")),
            "`a`",
            "twice in `weight_map`",
        ],
    );

    // The index puts a tensor in a shard that does not hold it.
    let d = t.join("wrong-shard");
    sharded_dir(
        &d,
        &[
            (s1, vec![raw("a", "F32", &[4], four_floats())]),
            (s2, vec![raw("c", "F32", &[4], four_floats())]),
        ],
        &format!(r#"{{"weight_map": {{"a": "{s2}", "c": "{s2}"}}}}"#),
    );
    expect_bad(t, s(&d), &["`a`", s(&d.join(s2))]);

    // A shard holds a tensor the index does not list.
    let d = t.join("unlisted");
    sharded_dir(
        &d,
        &[
            (
                s1,
                vec![
                    raw("a", "F32", &[4], four_floats()),
                    raw("extra", "F32", &[4], four_floats()),
                ],
            ),
            (s2, vec![raw("c", "F32", &[4], four_floats())]),
        ],
        &format!(r#"{{"weight_map": {{"a": "{s1}", "c": "{s2}"}}}}"#),
    );
    expect_bad(
        t,
        s(&d),
        &["`extra`", s(&d.join("model.safetensors.index.json"))],
    );

    // An index entry pointing outside the directory.
    let d = t.join("escape");
    sharded_dir(
        &d,
        &[(s1, vec![raw("a", "F32", &[4], four_floats())])],
        r#"{"weight_map": {"a": "../elsewhere.safetensors"}}"#,
    );
    expect_bad(t, s(&d), &["`a`", "outside the directory"]);
}

#[test]
fn malformed_safetensors_are_named() {
    let tmp = tmp();
    let t = tmp.path();
    let case = |name: &str, bytes: Vec<u8>, needles: &[&str]| {
        let p = t.join(format!("{name}.safetensors"));
        write(&p, bytes);
        let mut all = vec![bt(s(&p))];
        all.extend(needles.iter().map(|n| n.to_string()));
        let all: Vec<&str> = all.iter().map(String::as_str).collect();
        expect_bad(t, s(&p), &all);
    };

    // Header length past the end of the file.
    let mut b = 1000u64.to_le_bytes().to_vec();
    b.extend_from_slice(b"{}      ");
    case("header-past-end", b, &["header length points past the end"]);

    // Shorter than the 8-byte length field.
    case("tiny", vec![1, 2, 3], &["too short"]);

    // Header that is not JSON.
    case(
        "bad-json",
        raw_file(r#"{"a": {"dtype": "F32", "shape": [4],"#, &four_floats()),
        &["not valid JSON"],
    );

    // Overlapping offsets: `b` starts inside `a`.
    case(
        "overlap",
        raw_file(
            r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}}"#,
            &[0u8; 12],
        ),
        &["`b`", "overlapping"],
    );

    // Out-of-bounds offsets: `b` ends 8 bytes past the 8-byte data section.
    case(
        "out-of-bounds",
        raw_file(
            r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[8,16]}}"#,
            &[0u8; 8],
        ),
        &["`b`", "ends at byte 16", "only 8 bytes"],
    );

    // Data size not matching shape × dtype: [3] f32 needs 12 bytes, the span is 8.
    case(
        "size-mismatch",
        raw_file(
            r#"{"a":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}}"#,
            &[0u8; 8],
        ),
        &["`a`", "spans 8 bytes", "needs 12"],
    );

    // Truncated file: a valid file with the last 5 bytes cut (of `b`'s 16).
    let mut b = st_file(
        &[
            raw("a", "F32", &[4], four_floats()),
            raw("b", "F32", &[4], four_floats()),
        ],
        None,
    );
    b.truncate(b.len() - 5);
    case(
        "truncated",
        b,
        &["`b`", "truncated", "ends at byte 32", "only 27 bytes"],
    );

    // Trailing bytes after the last tensor.
    let mut b = st_file(&[raw("a", "F32", &[4], four_floats())], None);
    b.extend_from_slice(&[0u8; 3]);
    case("trailing", b, &["trailing bytes"]);
}

const LFS_POINTER: &str = "version https://git-lfs.github.com/spec/v1\n\
oid sha256:4d7a214614ab2935c943f9e0ff69d22eadbb8f32b1258daaa5e2ca24d17e2393\n\
size 8044982080\n";

#[test]
fn git_lfs_pointers_are_recognized() {
    let tmp = tmp();
    let t = tmp.path();
    let d = t.join("lfs");
    write(&d.join("model.safetensors"), LFS_POINTER);
    write(&d.join("config.json"), "{}");
    let stderr = expect_bad(
        t,
        s(&d),
        &[s(&d.join("model.safetensors")), "Git LFS pointer"],
    );
    assert!(
        stderr.contains("hint:") && stderr.contains("git lfs pull"),
        "{stderr}"
    );

    // A sharded checkpoint whose second shard is a pointer.
    let d = t.join("lfs-sharded");
    let (s1, s2) = (
        "model-00001-of-00002.safetensors",
        "model-00002-of-00002.safetensors",
    );
    write(
        &d.join(s1),
        st_file(&[raw("a", "F32", &[4], four_floats())], None),
    );
    write(&d.join(s2), LFS_POINTER);
    write(
        &d.join("model.safetensors.index.json"),
        format!(r#"{{"weight_map": {{"a": "{s1}", "b": "{s2}"}}}}"#),
    );
    let stderr = expect_bad(t, s(&d), &[s(&d.join(s2)), "Git LFS pointer"]);
    assert!(stderr.contains("git lfs pull"), "{stderr}");
}

/// A file mixing float and integer tensors, two of them 2-D `.weight`s.
fn mixed_dtype_tensors() -> Vec<Raw<'static>> {
    let w: Vec<f32> = (0..32 * 32).map(|i| (i as f32 * 0.37).sin()).collect();
    vec![
        raw(
            "model.layers.0.q.weight",
            "I8",
            &[32, 32],
            (0..1024).map(|i| (i % 251) as u8).collect(),
        ),
        raw("model.layers.0.k.weight", "F32", &[32, 32], f32_bytes(&w)),
        raw(
            "model.position_ids",
            "I64",
            &[5],
            (0..5i64)
                .flat_map(|i| (i * 1000 - 7).to_le_bytes())
                .collect(),
        ),
        raw(
            "model.layers.0.v.weight",
            "I64",
            &[32, 32],
            (0..1024i64).flat_map(|i| i.to_le_bytes()).collect(),
        ),
    ]
}

#[test]
fn non_float_tensors_are_refused_for_computation_and_carried_through() {
    let tmp = tmp();
    let t = tmp.path();
    let d = t.join("mixed");
    let tensors = mixed_dtype_tensors();
    write(
        &d.join("model.safetensors"),
        st_file(&tensors, Some(&[("format", "pt")])),
    );
    write(&d.join("config.json"), r#"{"model_type": "test"}"#);
    let ck = Checkpoint::open(s(&d), None).unwrap();
    let file = d.join("model.safetensors");
    for (name, dtype) in [
        ("model.layers.0.q.weight", "i8"),
        ("model.position_ids", "i64"),
        ("model.layers.0.v.weight", "i64"),
    ] {
        let e = ck
            .read_f32(ck.require(name).unwrap())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&bt(name)) && e.contains(&bt(s(&file))) && e.contains(dtype),
            "{e}"
        );
        assert!(e.contains("bf16, f16 or f32"), "{e}");
    }
    assert_eq!(
        ck.read_f32(ck.require("model.layers.0.k.weight").unwrap())
            .unwrap()
            .len(),
        1024
    );

    // The plan takes only the float 2-D weight.
    let plan = Plan::resolve(
        &ck.metas(),
        &TargetRule {
            rank: 16,
            ..Default::default()
        },
    )
    .unwrap();
    let names: Vec<&str> = plan.targets.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names, ["model.layers.0.k.weight"]);
    assert!(plan.skipped.is_empty());
    let v: Value =
        serde_json::from_str(&gse(t, &["inspect", s(&d), "--output-format", "json"]).ok()).unwrap();
    assert_eq!(v["num_targets"], 1);
    assert_eq!(v["targets"][0]["name"], "model.layers.0.k.weight");
    assert_eq!(v["tensors"][0]["dtype"], "i8");
    assert_eq!(v["tensors"][2]["dtype"], "i64");

    // A mirror carries the integer tensors through byte for byte.
    let out = t.join("mirror");
    let staging = Staging::new(&out, &[&d], false).unwrap();
    write_mirror(
        &ck,
        staging.path(),
        |t| t.dtype,
        |t| Ok(Cow::Borrowed(ck.bytes(t))),
    )
    .unwrap();
    staging.commit().unwrap();
    let back = Checkpoint::open(s(&out), None).unwrap();
    for (a, want) in back.tensors.iter().zip(&tensors) {
        assert_eq!(a.name, want.name);
        assert_eq!(
            gse::io::dtype::dtype_name(a.dtype),
            want.dtype.to_ascii_lowercase()
        );
        assert_eq!(
            back.bytes(a),
            &want.data[..],
            "`{}` carried through",
            a.name
        );
    }
}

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

// ---------------------------------------------------------------------------------
// Writers.

/// Every dtype of a whole number of bytes: the floats gse computes with and the ones
/// (and integers) it carries through.
fn any_dtype() -> impl Strategy<Value = Dtype> {
    prop::sample::select(vec![
        Dtype::BOOL,
        Dtype::U8,
        Dtype::I8,
        Dtype::F8_E5M2,
        Dtype::F8_E4M3,
        Dtype::I16,
        Dtype::U16,
        Dtype::F16,
        Dtype::BF16,
        Dtype::I32,
        Dtype::U32,
        Dtype::F32,
        Dtype::F64,
        Dtype::I64,
        Dtype::U64,
    ])
}

fn any_tensor() -> impl Strategy<Value = (Dtype, Vec<usize>, Vec<u8>)> {
    (any_dtype(), prop::collection::vec(0usize..5, 1..=3)).prop_flat_map(|(dtype, shape)| {
        let n = shape.iter().product::<usize>() * dtype.bitsize() / 8;
        prop::collection::vec(any::<u8>(), n).prop_map(move |b| (dtype, shape.clone(), b))
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// SafetensorsWriter → Checkpoint::open and SafeTensors::deserialize give back the
    /// same names in the same order, dtypes, shapes, bytes and `__metadata__`.
    #[test]
    fn safetensors_writer_round_trips(
        tensors in prop::collection::vec((any_tensor(), "[a-z][a-z0-9_.]{0,12}"), 0..7),
        metadata in prop::option::of(prop::collection::hash_map("[a-z_]{1,8}", "[ -~]{0,12}", 0..3)),
    ) {
        let tmp = tmp();
        let path = tmp.path().join("x.safetensors");
        let specs: Vec<TensorMeta> = tensors
            .iter()
            .enumerate()
            .map(|(i, ((dtype, shape, _), name))| TensorMeta { name: format!("{i}.{name}"), dtype: *dtype, shape: shape.clone() })
            .collect();
        let mut w = SafetensorsWriter::create(&path, metadata.clone(), specs.clone()).unwrap();
        for (spec, ((_, _, bytes), _)) in specs.iter().zip(&tensors) {
            prop_assert_eq!(w.next_name(), Some(spec.name.as_str()));
            w.write(&spec.name, bytes).unwrap();
        }
        let total: usize = tensors.iter().map(|t| t.0 .2.len()).sum();
        prop_assert_eq!(w.finish().unwrap(), total as u64);

        let ck = Checkpoint::open(s(&path), None).unwrap();
        prop_assert_eq!(ck.tensors.len(), specs.len());
        for (t, (spec, ((_, _, bytes), _))) in ck.tensors.iter().zip(specs.iter().zip(&tensors)) {
            prop_assert_eq!(&t.name, &spec.name);
            prop_assert_eq!(t.dtype, spec.dtype);
            prop_assert_eq!(&t.shape, &spec.shape);
            prop_assert_eq!(ck.bytes(t), &bytes[..]);
        }
        prop_assert_eq!(&ck.shards[0].metadata, &metadata);

        let file = std::fs::read(&path).unwrap();
        let n = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
        prop_assert_eq!(n % 8, 0, "header padded to 8 bytes");
        let st = SafeTensors::deserialize(&file).unwrap();
        prop_assert_eq!(st.len(), specs.len());
        for (spec, ((_, _, bytes), _)) in specs.iter().zip(&tensors) {
            let view = st.tensor(&spec.name).unwrap();
            prop_assert_eq!(view.dtype(), spec.dtype);
            prop_assert_eq!(view.shape(), &spec.shape[..]);
            prop_assert_eq!(view.data(), &bytes[..]);
        }
        let (_, meta) = SafeTensors::read_metadata(&file).unwrap();
        prop_assert_eq!(meta.metadata(), &metadata);
    }
}

/// A hand-built two-shard checkpoint with mixed dtypes, zero-sized tensors, a storage
/// order that is not alphabetical, extra index metadata and non-weight files.
fn hand_sharded(dir: &Path) -> Vec<(&'static str, Vec<Raw<'static>>)> {
    let bf: Vec<u8> = (0..12u16)
        .flat_map(|i| (0x3F80u16 + i * 3).to_le_bytes())
        .collect();
    let f16: Vec<u8> = [0x3C00u16, 0xC000, 0x3555, 0x0001]
        .iter()
        .flat_map(|h| h.to_le_bytes())
        .collect();
    let shards = vec![
        (
            "model-00001-of-00002.safetensors",
            vec![
                raw("b.weight", "BF16", &[4, 3], bf),
                raw("a.bias", "F32", &[3], f32_bytes(&[0.5, -1.25, 1e-30])),
                raw("z.empty", "F16", &[0, 4], vec![]),
                raw("m.empty", "F16", &[0], vec![]),
                raw("y.empty", "I64", &[3, 0], vec![]),
            ],
        ),
        (
            "model-00002-of-00002.safetensors",
            vec![
                raw(
                    "ids",
                    "I64",
                    &[2],
                    [7i64, -9].iter().flat_map(|i| i.to_le_bytes()).collect(),
                ),
                raw("c.weight", "F16", &[2, 2], f16),
                raw("q.weight", "I8", &[2, 2], vec![1, 255, 3, 128]),
            ],
        ),
    ];
    let mut wm = serde_json::Map::new();
    let mut total = 0;
    for (i, (file, tensors)) in shards.iter().enumerate() {
        let note = format!("shard {i}");
        write(
            &dir.join(file),
            st_file(tensors, Some(&[("format", "pt"), ("note", &note)])),
        );
        for t in tensors {
            wm.insert(t.name.into(), (*file).into());
            total += t.data.len();
        }
    }
    let index = json!({"metadata": {"total_size": total, "producer": "hand"}, "weight_map": wm});
    write(
        &dir.join("model.safetensors.index.json"),
        serde_json::to_string_pretty(&index).unwrap(),
    );
    write(&dir.join("config.json"), r#"{"model_type": "test"}"#);
    write(&dir.join("tokenizer.json"), r#"{"version": "1.0"}"#);
    write(&dir.join("chat_template.jinja"), "{{ messages }}\n");
    write(&dir.join(".gitattributes"), "*.safetensors filter=lfs\n");
    shards
}

#[test]
fn write_mirror_round_trips_a_sharded_checkpoint() {
    let tmp = tmp();
    let t = tmp.path();
    let input = t.join("in");
    let shards = hand_sharded(&input);
    let ck = Checkpoint::open(s(&input), None).unwrap();
    // Storage order is the files' order, zero-sized tensors included.
    let order: Vec<&str> = ck.tensors.iter().map(|t| t.name.as_str()).collect();
    let want: Vec<&str> = shards
        .iter()
        .flat_map(|(_, ts)| ts.iter().map(|t| t.name))
        .collect();
    assert_eq!(order, want);

    let mirror = |out: &Path, upcast: bool| -> u64 {
        let staging = Staging::new(out, &[&input], false).unwrap();
        let to_f32 = |t: &gse::io::checkpoint::TensorInfo| upcast && t.float_dtype().is_some();
        let total = write_mirror(
            &ck,
            staging.path(),
            |t| if to_f32(t) { Dtype::F32 } else { t.dtype },
            |t| {
                Ok(if to_f32(t) {
                    Cow::Owned(f32_bytes(&ck.read_f32(t)?))
                } else {
                    Cow::Borrowed(ck.bytes(t))
                })
            },
        )
        .unwrap();
        staging.commit().unwrap();
        assert!(partial_leftovers(t).is_empty());
        total
    };

    let out = t.join("out");
    let total = mirror(&out, false);
    let want_total: usize = shards
        .iter()
        .flat_map(|(_, ts)| ts.iter().map(|t| t.data.len()))
        .sum();
    assert_eq!(total, want_total as u64);
    let files: Vec<String> = dir_contents(&out).into_iter().map(|(n, _)| n).collect();
    assert_eq!(
        files,
        [
            ".gse-output",
            "chat_template.jinja",
            "config.json",
            "model-00001-of-00002.safetensors",
            "model-00002-of-00002.safetensors",
            "model.safetensors.index.json",
            "tokenizer.json",
        ]
    );
    for name in ["chat_template.jinja", "config.json", "tokenizer.json"] {
        assert_eq!(
            std::fs::read(out.join(name)).unwrap(),
            std::fs::read(input.join(name)).unwrap()
        );
    }
    let back = Checkpoint::open(s(&out), None).unwrap();
    for (i, (file, tensors)) in shards.iter().enumerate() {
        let sh = &back.shards[i];
        assert_eq!(sh.file_name, *file);
        let meta: HashMap<String, String> = [
            ("format".to_string(), "pt".to_string()),
            ("note".to_string(), format!("shard {i}")),
        ]
        .into();
        assert_eq!(sh.metadata.as_ref(), Some(&meta));
        let names: Vec<&str> = sh
            .tensors
            .iter()
            .map(|&k| back.tensors[k].name.as_str())
            .collect();
        let want: Vec<&str> = tensors.iter().map(|t| t.name).collect();
        assert_eq!(names, want, "tensor order of {file}");
        for (&k, r) in sh.tensors.iter().zip(tensors) {
            let tb = &back.tensors[k];
            assert_eq!(tb.shape, r.shape);
            assert_eq!(format!("{:?}", tb.dtype), r.dtype);
            assert_eq!(back.bytes(tb), &r.data[..]);
        }
        // The safetensors crate reads the mirror too.
        let bytes = std::fs::read(out.join(file)).unwrap();
        assert_eq!(
            SafeTensors::deserialize(&bytes).unwrap().len(),
            tensors.len()
        );
    }
    let index: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("model.safetensors.index.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(index["metadata"]["total_size"], want_total);
    assert_eq!(index["metadata"]["producer"], "hand");
    let wm: BTreeMap<String, String> = serde_json::from_value(index["weight_map"].clone()).unwrap();
    let want_wm: BTreeMap<String, String> = shards
        .iter()
        .flat_map(|(f, ts)| ts.iter().map(|t| (t.name.to_string(), f.to_string())))
        .collect();
    assert_eq!(wm, want_wm);

    // Deterministic: a second mirror (a fresh open, fresh hash maps) is byte-identical.
    let ck2 = Checkpoint::open(s(&input), None).unwrap();
    let again = t.join("again");
    let staging = Staging::new(&again, &[&input], false).unwrap();
    write_mirror(
        &ck2,
        staging.path(),
        |t| t.dtype,
        |t| Ok(Cow::Borrowed(ck2.bytes(t))),
    )
    .unwrap();
    staging.commit().unwrap();
    assert_eq!(dir_contents(&again), dir_contents(&out));
    // And a mirror of the mirror is byte-identical to it.
    let out2 = t.join("out2");
    let staging = Staging::new(&out2, &[&out], false).unwrap();
    write_mirror(
        &back,
        staging.path(),
        |t| t.dtype,
        |t| Ok(Cow::Borrowed(back.bytes(t))),
    )
    .unwrap();
    staging.commit().unwrap();
    assert_eq!(dir_contents(&out2), dir_contents(&out));

    // Upcasting floats to f32 changes dtypes and total_size, keeps values exactly
    // (widening) and integer tensors byte for byte.
    let up = t.join("up");
    let total = mirror(&up, true);
    let want_up: usize = shards
        .iter()
        .flat_map(|(_, ts)| ts.iter())
        .map(|r| match r.dtype {
            "BF16" | "F16" => r.data.len() * 2,
            _ => r.data.len(),
        })
        .sum();
    assert_eq!(total, want_up as u64);
    let index: Value = serde_json::from_str(
        &std::fs::read_to_string(up.join("model.safetensors.index.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(index["metadata"]["total_size"], want_up);
    let back = Checkpoint::open(s(&up), None).unwrap();
    for tb in &back.tensors {
        let orig = ck.require(&tb.name).unwrap();
        if orig.float_dtype().is_some() {
            assert_eq!(tb.dtype, Dtype::F32);
            assert_eq!(back.read_f32(tb).unwrap(), ck.read_f32(orig).unwrap());
        } else {
            assert_eq!(tb.dtype, orig.dtype);
            assert_eq!(back.bytes(tb), ck.bytes(orig));
        }
    }
    // The hand values decode as worked out: bf16 0x3F80 = 1.0, f16 0xC000 = -2.0.
    assert_eq!(
        back.read_f32(back.require("b.weight").unwrap()).unwrap()[0],
        1.0
    );
    assert_eq!(
        back.read_f32(back.require("c.weight").unwrap()).unwrap()[1],
        -2.0
    );
}

#[test]
fn write_mirror_keeps_a_shard_without_tensors() {
    let tmp = tmp();
    let t = tmp.path();
    let input = t.join("in");
    write(
        &input.join("model.safetensors"),
        st_file(&[], Some(&[("format", "pt")])),
    );
    let ck = Checkpoint::open(s(&input), None).unwrap();
    assert!(ck.tensors.is_empty());
    let out = t.join("out");
    let staging = Staging::new(&out, &[&input], false).unwrap();
    assert_eq!(
        write_mirror(
            &ck,
            staging.path(),
            |t| t.dtype,
            |t| Ok(Cow::Borrowed(ck.bytes(t)))
        )
        .unwrap(),
        0
    );
    staging.commit().unwrap();
    let back = Checkpoint::open(s(&out), None).unwrap();
    assert_eq!(back.shards.len(), 1);
    assert_eq!(back.shards[0].metadata, ck.shards[0].metadata);
}

#[test]
fn staging_refuses_overlap_with_the_input() {
    let tmp = tmp();
    let t = tmp.path();
    let input = t.join("in");
    write(
        &input.join("model.safetensors"),
        st_file(&[raw("a", "F32", &[4], four_floats())], None),
    );
    std::os::unix::fs::symlink(&input, t.join("link")).unwrap();
    let cases: Vec<(PathBuf, &str)> = vec![
        (input.clone(), "the same path as"),
        (input.join("sub"), "inside"),
        (input.join("model.safetensors"), "inside"),
        (t.to_path_buf(), "a parent of"),
        (t.join("link"), "the same path as"),
        (t.join("link").join("deeper").join("x"), "inside"),
        // A non-existent directory followed by `..` must not hide the input.
        (t.join("no-such").join("..").join("in").join("x"), "inside"),
        (t.join("in").join("..").join("in"), "the same path as"),
    ];
    for (out, relation) in &cases {
        let e = Staging::new(out, &[&input], false).unwrap_err().to_string();
        assert!(
            e.contains("refusing to write") && e.contains(relation),
            "{}: {e}",
            out.display()
        );
        assert!(partial_leftovers(t).is_empty() && partial_leftovers(&input).is_empty());
        assert!(
            !t.join("no-such").exists(),
            "nothing is created for a refused output"
        );
    }
    // The single input file counts as an input too.
    let file = input.join("model.safetensors");
    let e = Staging::new(
        &t.join("in").join("model.safetensors").join("x"),
        &[&file],
        false,
    )
    .unwrap_err();
    assert!(e.to_string().contains("inside"), "{e}");
    // A sibling is fine, and its name sharing a prefix with the input is no overlap.
    let sibling = Staging::new(&t.join("in-out"), &[&input], false).unwrap();
    assert_eq!(
        sibling.path(),
        t.canonicalize()
            .unwrap()
            .join(format!(".in-out.gse-partial.{}", std::process::id()))
    );
    drop(sibling);
    assert!(
        partial_leftovers(t).is_empty(),
        "an uncommitted staging directory is removed"
    );
    assert!(!t.join("in-out").exists());
}

#[test]
fn staging_leaves_nothing_behind_on_failure() {
    let tmp = tmp();
    let t = tmp.path();
    let input = t.join("in");
    hand_sharded(&input);
    let ck = Checkpoint::open(s(&input), None).unwrap();
    let out = t.join("out");
    let staging = Staging::new(&out, &[&input], false).unwrap();
    assert!(staging.path().is_dir());
    let mut n = 0;
    let err = write_mirror(
        &ck,
        staging.path(),
        |t| t.dtype,
        |t| {
            n += 1;
            if n == 3 {
                return Err(gse::Error::Numeric {
                    tensor: t.name.clone(),
                    reason: "injected failure".into(),
                });
            }
            Ok(Cow::Borrowed(ck.bytes(t)))
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("injected failure"));
    drop(staging);
    assert!(partial_leftovers(t).is_empty());
    assert!(!out.exists());

    // A stale staging directory from an interrupted run is cleared by the next run.
    write(&t.join(".fresh.gse-partial").join("junk"), "x");
    synth(&t.join("fresh"), "bf16", 1, 0, 1);
    assert!(partial_leftovers(t).is_empty());
    assert!(!t.join("fresh").join("junk").exists());
}

#[test]
fn synth_refuses_a_non_empty_output_without_force() {
    let tmp = tmp();
    let t = tmp.path();
    write(&t.join("busy").join("keep.txt"), "precious");
    let stderr = gse(t, &["-q", "synth", "--out", "busy"]).fails();
    assert!(
        stderr.contains("`busy` exists and is not empty") && stderr.contains("--force"),
        "{stderr}"
    );
    assert_eq!(
        dir_contents(&t.join("busy")),
        vec![("keep.txt".to_string(), b"precious".to_vec())]
    );
    assert!(partial_leftovers(t).is_empty());
    // An existing file is refused as well.
    write(&t.join("afile"), "x");
    let stderr = gse(t, &["-q", "synth", "--out", "afile"]).fails();
    assert!(stderr.contains("`afile` exists and is a file"), "{stderr}");
    // An empty directory is fine; --force replaces a full one, leaving nothing else.
    std::fs::create_dir(t.join("empty")).unwrap();
    gse(t, &["-q", "synth", "--out", "empty"]).ok();
    assert!(t.join("empty/model.safetensors").is_file());
    // --force replaces only what gse wrote (docs/RELIABILITY.md): not `busy`…
    let stderr = gse(t, &["-q", "synth", "--out", "busy", "--force"]).fails();
    assert!(stderr.contains("refusing to replace `busy`"), "{stderr}");
    assert!(t.join("busy/keep.txt").is_file());
    // …but a full gse output, leaving nothing else.
    write(&t.join("empty").join("stray.txt"), "x");
    gse(t, &["-q", "synth", "--out", "empty", "--force"]).ok();
    assert!(!t.join("empty/stray.txt").exists() && t.join("empty/model.safetensors").is_file());
    assert!(partial_leftovers(t).is_empty());
}

// ---------------------------------------------------------------------------------
// The target plan.

#[test]
fn full_size_qwen3_vl_4b_plan_has_356_targets() {
    let cfg: Value = serde_json::from_str(
        &std::fs::read_to_string(manifest(
            "fixtures/configs/Qwen3-VL-4B-Instruct/config.json",
        ))
        .unwrap(),
    )
    .unwrap();
    let layout = crate::common::config_layout(&cfg, Dtype::BF16);
    let tsv = tsv_rows();
    let got: Vec<(&str, &[usize])> = layout
        .iter()
        .map(|t| (t.name.as_str(), &t.shape[..]))
        .collect();
    let want: Vec<(&str, &[usize])> = tsv.iter().map(|r| (r.0.as_str(), &r.1[..])).collect();
    assert_eq!(got, want, "layout equals the real checkpoint's tensor list");

    let plan = Plan::resolve(
        &layout,
        &TargetRule {
            rank: 16,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(plan.targets.len(), 36 * 7 + 24 * 4 + 2 + 3 * 2);
    assert!(plan.skipped.is_empty());
    let got: Vec<(&str, Vec<usize>)> = plan
        .targets
        .iter()
        .map(|t| (t.name.as_str(), t.shape.to_vec()))
        .collect();
    let want: Vec<(&str, Vec<usize>)> = tsv
        .iter()
        .filter(|r| r.2 == "linear")
        .map(|r| (r.0.as_str(), r.1.clone()))
        .collect();
    assert_eq!(got, want, "targets are exactly the tsv's linear rows");
    check_kinds(
        plan.targets
            .iter()
            .map(|t| (t.name.as_str(), t.kind.as_str(), t.shape)),
        false,
    );
    for t in &plan.targets {
        assert_eq!(t.dtype, gse::io::dtype::FloatDtype::Bf16);
        assert_eq!(format!("{}.weight", t.module), t.name);
        assert_eq!(
            t.pattern,
            t.module
                .split('.')
                .map(|c| if c.parse::<usize>().is_ok() { "{i}" } else { c })
                .collect::<Vec<_>>()
                .join(".")
        );
    }
    // Rank 1025 drops every vision block linear (min(out, in) = 1024) and the k/v
    // projections (1024 × 2560): 24·4 + 36·2 = 168 skipped, 356 − 168 = 188 kept.
    let plan = Plan::resolve(
        &layout,
        &TargetRule {
            rank: 1025,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!((plan.targets.len(), plan.skipped.len()), (188, 168));
    assert!(plan
        .skipped
        .iter()
        .all(|s| s.reason == "min(out, in) = 1024 < rank 1025"));
}

#[test]
fn tiny_plan_and_target_exclude_narrowing() {
    let tmp = tmp();
    let t = tmp.path();
    let dir = t.join("tiny");
    synth(&dir, "bf16", 3, 0, 2);
    let ck = Checkpoint::open(s(&dir), None).unwrap();
    let metas = ck.metas();
    let resolve = |rank: usize, include: &[&str], exclude: &[&str]| {
        Plan::resolve(
            &metas,
            &TargetRule {
                rank,
                include: include.iter().map(|s| s.to_string()).collect(),
                exclude: exclude.iter().map(|s| s.to_string()).collect(),
                include_routers: false,
                moe_experts: false,
            },
        )
    };
    let plan = resolve(16, &[], &[]).unwrap();
    let linear: Vec<String> = tsv_rows()
        .into_iter()
        .filter(|r| r.2 == "linear")
        .map(|r| r.0)
        .collect();
    let names: Vec<&String> = plan.targets.iter().map(|t| &t.name).collect();
    assert_eq!(names.len(), 356);
    assert!(names.iter().zip(&linear).all(|(a, b)| *a == b));
    check_kinds(
        plan.targets
            .iter()
            .map(|t| (t.name.as_str(), t.kind.as_str(), t.shape)),
        true,
    );

    let count = |inc: &[&str], exc: &[&str]| resolve(16, inc, exc).unwrap().targets.len();
    assert_eq!(count(&[r"mlp\.down_proj$"], &[]), 36);
    assert_eq!(count(&[], &[r"^model\.visual\."]), 36 * 7);
    assert_eq!(count(&["visual"], &["deepstack"]), 24 * 4 + 2);
    assert_eq!(
        count(&[r"self_attn\.(q|k)_proj", "merger"], &[]),
        36 * 2 + 2 + 6
    );
    // Unanchored search in the module path (without `.weight`).
    assert_eq!(count(&["weight"], &[]), 0);
    assert!(resolve(16, &[r"mlp\.down_proj$"], &[])
        .unwrap()
        .targets
        .iter()
        .all(|t| t.kind == "text.mlp.down_proj"));
    // Rank 32 skips the k/v projections [16, 64] (36·2 = 72), keeps 356 − 72 = 284.
    let p = resolve(32, &[], &[]).unwrap();
    assert_eq!((p.targets.len(), p.skipped.len()), (284, 72));
    assert!(p
        .skipped
        .iter()
        .all(|s| s.shape == [16, 64] && s.reason == "min(out, in) = 16 < rank 32"));

    // The same through the binary.
    let json = |args: &[&str]| -> Value {
        let mut a = vec!["inspect", "tiny", "--output-format", "json"];
        a.extend_from_slice(args);
        serde_json::from_str(&gse(t, &a).ok()).unwrap()
    };
    let v = json(&["--target", "visual", "--exclude", "deepstack"]);
    assert_eq!(v["num_targets"], 98);
    assert!(v["targets"].as_array().unwrap().iter().all(|x| {
        let n = x["name"].as_str().unwrap();
        n.contains("visual") && !n.contains("deepstack")
    }));
    let v = json(&["--rank", "32"]);
    assert_eq!(
        (
            v["num_targets"].as_u64(),
            v["skipped"].as_array().unwrap().len()
        ),
        (Some(284), 72)
    );
    // An explicit target below the rank is an error naming it; so is a bad regex.
    let stderr = gse(
        t,
        &["inspect", "tiny", "--target", "k_proj", "--rank", "32"],
    )
    .fails();
    assert!(
        stderr.contains("k_proj.weight") && stderr.contains("rank 32"),
        "{stderr}"
    );
    let stderr = gse(t, &["inspect", "tiny", "--target", "("]).fails();
    assert!(
        stderr.contains("invalid regular expression `(`"),
        "{stderr}"
    );
}

// ---------------------------------------------------------------------------------
// Synth.

#[test]
fn synth_is_deterministic_whatever_the_threads() {
    let tmp = tmp();
    let t = tmp.path();
    for (dtype, shards) in [("bf16", 1), ("f16", 3)] {
        let a = t.join(format!("a-{dtype}"));
        let b = t.join(format!("b-{dtype}"));
        synth(&a, dtype, shards, 7, 1);
        synth(&b, dtype, shards, 7, 2);
        let (ca, cb) = (dir_contents(&a), dir_contents(&b));
        assert_eq!(ca.len(), if shards == 1 { 4 } else { 7 }); // with `.gse-output`
        assert!(
            ca == cb,
            "same seed, 1 vs 2 threads: files differ ({dtype})"
        );
    }
    // Another seed: same headers and configs, different data in every tensor.
    let c = t.join("c");
    synth(&c, "bf16", 1, 8, 2);
    let a = t.join("a-bf16");
    assert_eq!(
        std::fs::read(a.join("config.json")).unwrap(),
        std::fs::read(c.join("config.json")).unwrap()
    );
    let (ka, kc) = (
        Checkpoint::open(s(&a), None).unwrap(),
        Checkpoint::open(s(&c), None).unwrap(),
    );
    assert_eq!(ka.shards[0].data_start, kc.shards[0].data_start);
    let fa = std::fs::read(a.join("model.safetensors")).unwrap();
    let fc = std::fs::read(c.join("model.safetensors")).unwrap();
    assert_eq!(fa[..ka.shards[0].data_start], fc[..kc.shards[0].data_start]);
    for (x, y) in ka.tensors.iter().zip(&kc.tensors) {
        assert_ne!(
            ka.bytes(x),
            kc.bytes(y),
            "`{}` is the same for seeds 7 and 8",
            x.name
        );
    }
}

/// Spectra and value distributions of a synthesized checkpoint, by numpy.
const SPECTRA_PY: &str = r#"
import json, struct, sys
import numpy as np
b = open(sys.argv[1], 'rb').read()
n = struct.unpack('<Q', b[:8])[0]
h = json.loads(b[8:8 + n]); h.pop('__metadata__', None)
worst, count, lin, norms, other = 1.0, 0, [], [], []
for name, v in h.items():
    s, e = v['data_offsets']; raw = b[8 + n + s:8 + n + e]
    if v['dtype'] == 'BF16': x = (np.frombuffer(raw, '<u2').astype('<u4') << 16).view('<f4')
    else: x = np.frombuffer(raw, '<f4')
    x = x.astype(np.float64).reshape(v['shape'])
    mod = name[:-len('.weight')] if name.endswith('.weight') else None
    if mod and x.ndim == 2 and 'embed' not in mod and 'lm_head' not in mod.split('.'):
        sv = np.linalg.svd(x, compute_uv=False)[:16]
        gaps = (sv[:-1] - sv[1:]) / sv[:-1]
        worst = min(worst, float(gaps.min())); count += 1; lin.append(x.ravel())
    elif mod and x.ndim == 1 and 'norm' in name.split('.')[-2]:
        norms.append(x.ravel())
    else:
        other.append(x.ravel())
lin, norms, other = (np.concatenate(a) for a in (lin, norms, other))
print(json.dumps(dict(count=count, worst_gap=worst,
    lin_rms=float(np.sqrt((lin ** 2).mean())),
    norm_mean=float(norms.mean()), norm_std=float(norms.std()),
    other_mean=float(other.mean()), other_std=float(other.std()), other_n=int(other.size))))
"#;

#[test]
fn synth_weights_have_separated_leading_singular_values() {
    let tmp = tmp();
    let dir = tmp.path().join("spec");
    synth(&dir, "bf16", 1, 0, 2);
    let v: Value =
        serde_json::from_str(&python(SPECTRA_PY, &[s(&dir.join("model.safetensors"))])).unwrap();
    // numpy's own selection of linear weights finds all 356.
    assert_eq!(v["count"], 356);
    // σ1 > σ2 > … > σ16 with every relative gap (σk − σk+1)/σk above 1e-3, in every
    // target (σk ∝ k^-0.6 gives (1 − (15/16)^0.6) ≈ 3.8% at k = 15 before noise).
    let worst = v["worst_gap"].as_f64().unwrap();
    assert!(
        worst > 1e-3,
        "smallest relative gap among the top 16: {worst}"
    );
}

#[test]
fn synth_value_distributions_follow_the_format_doc() {
    let tmp = tmp();
    let dir = tmp.path().join("dist");
    synth(&dir, "f32", 1, 0, 2);
    let v: Value =
        serde_json::from_str(&python(SPECTRA_PY, &[s(&dir.join("model.safetensors"))])).unwrap();
    let f = |k: &str| v[k].as_f64().unwrap();
    // Linear weights: RMS 0.02 over all 1,548,288 entries (E‖W‖² = 0.02²·m·n per weight).
    assert!(
        (f("lin_rms") - 0.02).abs() < 0.02 * 0.05,
        "linear RMS {}",
        f("lin_rms")
    );
    // Norm weights 1 + 0.02·z over 7,776 entries: mean 1 within 1e-3 (4.4 standard
    // errors of 0.02/√7776), std 0.02 within 5%.
    assert!(
        (f("norm_mean") - 1.0).abs() < 1e-3,
        "norm mean {}",
        f("norm_mean")
    );
    assert!(
        (f("norm_std") - 0.02).abs() < 1e-3,
        "norm std {}",
        f("norm_std")
    );
    // Everything else (biases, embeddings, conv) 0.02·z.
    let se = 0.02 / f("other_n").sqrt();
    assert!(
        f("other_mean").abs() < 5.0 * se,
        "other mean {}",
        f("other_mean")
    );
    assert!(
        (f("other_std") - 0.02).abs() < 1e-3,
        "other std {}",
        f("other_std")
    );
}

#[test]
fn synth_writes_configs_from_the_tiny_dims() {
    let tmp = tmp();
    let dir = tmp.path().join("cfg");
    synth(&dir, "f16", 1, 0, 1);
    let cfg: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["torch_dtype"], "float16");
    assert_eq!(cfg["model_type"], "qwen3_vl");
    let tc = &cfg["text_config"];
    assert_eq!(
        (
            tc["hidden_size"].as_u64(),
            tc["num_attention_heads"].as_u64(),
            tc["num_key_value_heads"].as_u64()
        ),
        (Some(64), Some(4), Some(1))
    );
    assert_eq!(
        (tc["num_hidden_layers"].as_u64(), tc["vocab_size"].as_u64()),
        (Some(36), Some(512))
    );
    assert_eq!(cfg["vision_config"]["depth"], 24);
    assert_eq!(cfg["vision_config"]["hidden_size"], 32);
    // The written config describes the written tensors.
    let ck = Checkpoint::open(s(&dir), None).unwrap();
    let layout = crate::common::config_layout(&cfg, Dtype::F16);
    assert_eq!(layout, ck.metas());
    let gen: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("generation_config.json")).unwrap())
            .unwrap();
    // Special tokens keep their distance from the end of the vocabulary (151936 → 512),
    // so they lie inside it; vision heads of width 16; M-RoPE sections sum to head_dim/2.
    assert_eq!(
        (gen["bos_token_id"].as_u64(), gen["eos_token_id"].as_u64()),
        (Some(151643 - 151424), Some(151645 - 151424))
    );
    for (key, id) in [
        ("image_token_id", 151655u64),
        ("video_token_id", 151656),
        ("vision_start_token_id", 151652),
        ("vision_end_token_id", 151653),
    ] {
        assert_eq!(cfg[key].as_u64(), Some(id - 151424), "{key}");
    }
    assert_eq!(cfg["vision_config"]["num_heads"], 2);
    assert_eq!(
        tc["rope_scaling"]["mrope_section"],
        serde_json::json!([4, 2, 2])
    );
}

// ---------------------------------------------------------------------------------
// CLI snapshots (tests/snapshots/inspect/; GSE_UPDATE_SNAPSHOTS=1 rewrites them).

#[test]
fn cli_snapshots() {
    let tmp = tmp();
    let t = tmp.path();
    gse(t, &["-q", "synth", "--out", "tiny"]).ok();
    snapshot("inspect-help.txt", &gse(t, &["inspect", "--help"]).ok());
    snapshot("synth-help.txt", &gse(t, &["synth", "--help"]).ok());
    snapshot("inspect-tiny.txt", &gse(t, &["inspect", "tiny"]).ok());
    let out = gse(t, &["inspect", "tiny", "--output-format", "json"]).ok();
    let mut v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["dir"], "tiny");
    v["dir"] = "<dir>".into();
    snapshot(
        "inspect-tiny.json",
        &(serde_json::to_string_pretty(&v).unwrap() + "\n"),
    );
    snapshot(
        "inspect-missing.stderr",
        &gse(t, &["inspect", "missing"]).fails(),
    );
    write(&t.join("busy/keep"), "x");
    snapshot(
        "synth-not-empty.stderr",
        &gse(t, &["-q", "synth", "--out", "busy"]).fails(),
    );
    // `gse --help` lists every verb: refresh it when a verb is added.
    snapshot("gse-help.txt", &gse(t, &["--help"]).ok());
}

/// The 4B layout derived from the config must equal the checked list of the real
/// checkpoint's tensors, and its published parameter total (configs/README.md).
#[test]
fn layout_4b_matches_tensors_tsv() {
    let cfg = crate::common::builtin_config("qwen3-vl-4b");
    let layout = crate::common::config_layout(&cfg, Dtype::BF16);
    let got: Vec<(String, Vec<usize>)> = layout
        .iter()
        .map(|t| (t.name.clone(), t.shape.clone()))
        .collect();
    let want: Vec<(String, Vec<usize>)> = tsv_rows().into_iter().map(|r| (r.0, r.1)).collect();
    assert_eq!(got, want);
    assert_eq!(layout.iter().map(|t| t.numel()).sum::<u64>(), 4_437_815_808);
}
