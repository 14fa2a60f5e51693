//! Reading checkpoints from the outside: single and sharded, every float dtype
//! (library and `gse inspect`), every malformed input (exit 2, the file and tensor
//! named), Git LFS pointers, non-float tensors. numpy decodes the tensors from the raw
//! bytes and the header, and bad files are built byte by byte (tests/it/common.rs).

use std::borrow::Cow;
use std::path::Path;

use crate::common::*;
use crate::kinds::*;
use gse::io::checkpoint::{Checkpoint, Source};
use gse::io::staging::Staging;
use gse::io::writer::write_mirror;
use gse::model::plan::{Plan, TargetRule};
use serde_json::{json, Value};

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

/// A target's bytes are read with `pread` (`Checkpoint::read_chunks`), not mapped: a
/// shard cut short after it was opened is an error naming the shard and the tensor,
/// and the pieces before the cut arrive whole and in order.
#[test]
fn a_shard_cut_short_after_opening_fails_the_read_naming_shard_and_tensor() {
    let tmp = tmp();
    let d = tmp.path().join("m");
    let values: Vec<f32> = (0..4096).map(|i| i as f32).collect();
    let tensors = vec![
        raw(
            "model.layers.0.a.weight",
            "F32",
            &[64, 64],
            f32_bytes(&values),
        ),
        raw(
            "model.layers.0.b.weight",
            "F32",
            &[64, 64],
            f32_bytes(&values),
        ),
    ];
    let file = d.join("model.safetensors");
    write(&file, st_file(&tensors, Some(&[("format", "pt")])));
    let ck = Checkpoint::open(s(&d), None).unwrap();
    let b = ck.require("model.layers.0.b.weight").unwrap();
    // Whole: 16 KiB in pieces of 4 KiB, the bytes numpy-free (the values written above).
    let mut got = Vec::new();
    ck.read_chunks(b, 0..b.range.len(), 4096, |p| {
        assert!(p.len() <= 4096);
        got.extend_from_slice(p);
        Ok::<(), gse::error::Error>(())
    })
    .unwrap();
    assert_eq!(got, f32_bytes(&values));
    // Cut the file 100 bytes into b's data: one whole piece would need 4096.
    let cut = b.range.start + 100;
    std::fs::OpenOptions::new()
        .write(true)
        .open(&file)
        .unwrap()
        .set_len(cut as u64)
        .unwrap();
    let mut pieces = 0;
    let e = ck
        .read_chunks(b, 0..b.range.len(), 4096, |_| {
            pieces += 1;
            Ok::<(), gse::error::Error>(())
        })
        .unwrap_err();
    let msg = format!("{e}: {}", std::error::Error::source(&e).unwrap());
    assert_eq!(pieces, 0, "no piece past the cut");
    assert!(
        msg.contains(&bt(s(&file)))
            && msg.contains("`model.layers.0.b.weight`")
            && msg.contains("truncated while gse read it"),
        "{msg}"
    );
}
