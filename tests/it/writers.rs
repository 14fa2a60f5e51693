//! The writers: the streaming safetensors writer (a property test of its round
//! trip), the mirror writer of a sharded checkpoint, staging (overlap refused, nothing
//! left on failure) and `synth`'s refusal of a non-empty output.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::common::*;
use gse::io::checkpoint::Checkpoint;
use gse::io::staging::Staging;
use gse::io::writer::{write_mirror, SafetensorsWriter};
use gse::io::TensorMeta;
use proptest::prelude::*;
use safetensors::{Dtype, SafeTensors};
use serde_json::{json, Value};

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
