//! `gse import --format vla-gse`: a state dict of the public VLA-GSE code back into an
//! adapter directory, and only one that was trained from the init it names. The
//! trained file is made by `gse export --format vla-gse` (the layout the public code
//! saves, formats/vla-gse.md) and edited by hand as a training run or a tamperer
//! would; every refusal here was accepted before (exit 0).

use std::path::{Path, PathBuf};

use crate::common::*;

const M: &str = "model.language_model.layers.0.mlp.down_proj";

/// A tiny model, its init, and the init exported as a VLA-GSE state dict.
fn fixture(d: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let model = d.join("model");
    synth(&model, "bf16", 1, 0, 2);
    let init = d.join("init");
    guarded(d, &["-q", "init", s(&model), "--out", s(&init)]).ok();
    let vla = d.join("trained.safetensors");
    guarded(
        d,
        &[
            "-q",
            "export",
            s(&init),
            "--format",
            "vla-gse",
            "--out",
            s(&vla),
        ],
    )
    .ok();
    (model, init, vla)
}

fn import(d: &Path, file: &Path, init: &Path, out: &str) -> Run {
    guarded(
        d,
        &[
            "import",
            s(file),
            "--format",
            "vla-gse",
            "--init",
            s(init),
            "--out",
            out,
        ],
    )
}

/// `file` with tensor `name` replaced (dtype, shape, bytes), or added when absent.
fn with_tensor(file: &Path, out: &Path, name: &str, dtype: &str, shape: &[usize], data: Vec<u8>) {
    std::fs::copy(file, out).unwrap();
    rewrite_safetensors(out, |ts, _| match ts.iter_mut().find(|t| t.0 == name) {
        Some(t) => *t = (name.to_string(), dtype.to_string(), shape.to_vec(), data),
        None => ts.push((name.to_string(), dtype.to_string(), shape.to_vec(), data)),
    });
}

fn tensor_bytes(file: &Path, name: &str) -> (String, Vec<usize>, Vec<u8>) {
    let mut found = None;
    let tmp = file.with_extension("read");
    std::fs::copy(file, &tmp).unwrap();
    rewrite_safetensors(&tmp, |ts, _| {
        found = ts
            .iter()
            .find(|t| t.0 == name)
            .map(|t| (t.1.clone(), t.2.clone(), t.3.clone()));
    });
    found.unwrap_or_else(|| panic!("no `{name}`"))
}

#[test]
fn an_export_of_the_init_imports_to_the_same_adapter() {
    let t = tmp();
    let d = t.path();
    let (_, init, vla) = fixture(d);
    import(d, &vla, &init, "back").ok();
    assert_eq!(
        std::fs::read(d.join("back/adapter_model.safetensors")).unwrap(),
        std::fs::read(init.join("adapter_model.safetensors")).unwrap()
    );
}

#[test]
fn frozen_scales_and_base_weights_must_be_the_init_s() {
    let t = tmp();
    let d = t.path();
    let (_, init, vla) = fixture(d);
    // The scale buffers of the public code are frozen: −3, 0 and 3e38 are not the init's.
    let scale = format!("model.{M}.moe_layer.default.specialized_experts.0.scaling");
    for v in [-3.0f32, 0.0, 3e38] {
        let f = d.join("scale.safetensors");
        with_tensor(&vla, &f, &scale, "F32", &[], v.to_le_bytes().to_vec());
        let e = import(d, &f, &init, "x").fails();
        assert!(
            e.contains(&scale) && e.contains("frozen in training"),
            "{v}: {e}"
        );
    }
    // The base layer stored in another dtype: compared by value. W̃0's bf16 values
    // widened to f32 are the same weight; one changed is not.
    let base = format!("model.{M}.base_layer.weight");
    let (dtype, shape, bytes) = tensor_bytes(&vla, &base);
    assert_eq!(dtype, "BF16");
    let widened: Vec<u8> = bytes
        .chunks_exact(2)
        .flat_map(|b| bf16_bits_to_f32(b[0], b[1]).to_le_bytes())
        .collect();
    let f = d.join("base-f32.safetensors");
    with_tensor(&vla, &f, &base, "F32", &shape, widened.clone());
    import(d, &f, &init, "widened").ok();
    let mut changed = widened;
    changed[4 * 7 + 3] ^= 0x01; // element 7's top byte: a different value
    with_tensor(&vla, &f, &base, "F32", &shape, changed);
    let e = import(d, &f, &init, "y").fails();
    assert!(e.contains(&base) && e.contains("compared in f32"), "{e}");
}

#[test]
fn keys_beyond_the_init_s_layout_are_refused() {
    let t = tmp();
    let d = t.path();
    let (_, init, vla) = fixture(d);
    // The init has 1 + 7 experts (0..=7): a key for expert 8 is another layout.
    let (dtype, shape, bytes) = tensor_bytes(&vla, &format!("model.{M}.lora_A.default.7.weight"));
    let extra = format!("model.{M}.lora_A.default.8.weight");
    let f = d.join("extra.safetensors");
    with_tensor(&vla, &f, &extra, &dtype, &shape, bytes);
    let e = import(d, &f, &init, "z").fails();
    assert!(e.contains(&extra) && e.contains("no key of target"), "{e}");
    // A prefix of 8,000 characters is refused before anything is read or written.
    let long = "p".repeat(8000);
    let e = guarded(
        d,
        &[
            "import",
            s(&vla),
            "--format",
            "vla-gse",
            "--init",
            s(&init),
            "--out",
            "w",
            "--prefix",
            &long,
        ],
    )
    .fails();
    assert!(
        e.contains("`--prefix` must be at most 256 characters"),
        "{e}"
    );
    let e = guarded(
        d,
        &[
            "export",
            s(&init),
            "--format",
            "vla-gse",
            "--out",
            "w.safetensors",
            "--prefix",
            &long,
        ],
    )
    .fails();
    assert!(
        e.contains("`--prefix` must be at most 256 characters"),
        "{e}"
    );
    assert!(!d.join("w").exists() && !d.join("w.safetensors").exists());
}
