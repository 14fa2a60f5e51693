//! `gse synth`: determinism at any thread count, the spectra and value distributions
//! formats/synth.md promises (measured by numpy), and the configs of tiny models.

use crate::common::*;
use gse::io::checkpoint::Checkpoint;
use safetensors::Dtype;
use serde_json::Value;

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
