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
        // With `.gse-output` and the five tokenizer and processor files.
        assert_eq!(ca.len(), if shards == 1 { 9 } else { 12 });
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
// The tokenizer and processor files (formats/synth.md, "Tokenizer and processor").

fn json_file(dir: &std::path::Path, name: &str) -> Value {
    let text = std::fs::read_to_string(dir.join(name))
        .unwrap_or_else(|e| panic!("`{name}` of `{}`: {e}", dir.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("`{name}` is not JSON: {e}"))
}

fn synth_model(dir: &std::path::Path, name: &str, extra: &[&str]) {
    let mut a = vec!["-q", "synth", "--model", name, "--out", s(dir)];
    a.extend_from_slice(extra);
    gse(dir.parent().unwrap(), &a).ok();
}

/// The vocabulary of `tokenizer.json`: every id of `0..vocab` once, by its string.
fn vocab_of(tok: &Value, vocab: u64) -> std::collections::BTreeMap<u64, String> {
    assert_eq!(tok["model"]["type"], "WordLevel");
    assert_eq!(tok["pre_tokenizer"]["type"], "WhitespaceSplit");
    let words = tok["model"]["vocab"].as_object().unwrap();
    let by_id: std::collections::BTreeMap<u64, String> = words
        .iter()
        .map(|(w, id)| (id.as_u64().unwrap(), w.clone()))
        .collect();
    assert_eq!(words.len() as u64, vocab, "vocabulary size");
    assert_eq!(by_id.len() as u64, vocab, "an id repeats");
    assert_eq!(by_id.keys().next_back(), Some(&(vocab - 1)));
    let unk = tok["model"]["unk_token"].as_str().unwrap();
    assert!(
        words.contains_key(unk),
        "the unk token `{unk}` is not in the vocabulary"
    );
    by_id
}

#[test]
fn synth_writes_a_tokenizer_and_processor_the_config_implies() {
    let tmp = tmp();
    let dir = tmp.path().join("tok");
    synth_model(&dir, "qwen3-vl-4b", &[]);
    let cfg = json_file(&dir, "config.json");
    let tok = json_file(&dir, "tokenizer.json");
    // The tiny 4B: vocabulary 512, special tokens moved to 151,936 − id from the end
    // (formats/synth.md's table); every other id is the word `t{id}`.
    let words = vocab_of(&tok, 512);
    let shift = 151_936 - 512;
    let specials = [
        ("text_config.bos_token_id", 151_643 - shift, "<|bos|>"),
        ("text_config.eos_token_id", 151_645 - shift, "<|eos|>"),
        ("vision_start_token_id", 151_652 - shift, "<|vision_start|>"),
        ("vision_end_token_id", 151_653 - shift, "<|vision_end|>"),
        ("image_token_id", 151_655 - shift, "<|image_pad|>"),
        ("video_token_id", 151_656 - shift, "<|video_pad|>"),
    ];
    let mut special_ids = vec![0u64]; // `<unk>` at the lowest free id
    for (path, id, word) in specials {
        let at = path.split('.').fold(&cfg, |v, k| &v[k]);
        assert_eq!(at.as_u64(), Some(id), "`{path}` of the written config");
        assert_eq!(words[&id], word, "token {id}");
        special_ids.push(id);
    }
    assert_eq!(words[&0], "<unk>");
    for (id, w) in &words {
        if !special_ids.contains(id) {
            assert_eq!(w, &format!("t{id}"));
        }
    }
    special_ids.sort();
    let added: Vec<(u64, &str, bool)> = tok["added_tokens"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t["id"].as_u64().unwrap(),
                t["content"].as_str().unwrap(),
                t["special"].as_bool().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        added.iter().map(|a| a.0).collect::<Vec<_>>(),
        special_ids,
        "added_tokens"
    );
    assert!(added.iter().all(|&(id, w, sp)| sp && words[&id] == w));

    let tc = json_file(&dir, "tokenizer_config.json");
    assert_eq!(tc["tokenizer_class"], "PreTrainedTokenizerFast");
    assert_eq!(
        (&tc["bos_token"], &tc["eos_token"], &tc["unk_token"]),
        (&"<|bos|>".into(), &"<|eos|>".into(), &"<unk>".into())
    );
    assert!(tc.get("pad_token").is_none(), "the config has no pad id");
    assert_eq!(tc["model_max_length"], 262_144);
    assert_eq!(tc["processor_class"], "Qwen3VLProcessor");

    // Preprocessors: the tiny vision config's patch 4, merge 2, temporal patch 2;
    // images between one merged token (8×8 px) and 16 (32×32 px).
    let vc = &cfg["vision_config"];
    assert_eq!(
        (
            &vc["patch_size"],
            &vc["spatial_merge_size"],
            &vc["temporal_patch_size"]
        ),
        (&4.into(), &2.into(), &2.into())
    );
    for (name, class_key, class) in [
        (
            "preprocessor_config.json",
            "image_processor_type",
            "Qwen2VLImageProcessor",
        ),
        (
            "video_preprocessor_config.json",
            "video_processor_type",
            "Qwen3VLVideoProcessor",
        ),
    ] {
        let p = json_file(&dir, name);
        assert_eq!(p[class_key], class, "{name}");
        assert_eq!(p["processor_class"], "Qwen3VLProcessor", "{name}");
        assert_eq!(
            (
                &p["patch_size"],
                &p["merge_size"],
                &p["temporal_patch_size"]
            ),
            (&4.into(), &2.into(), &2.into()),
            "{name}"
        );
        assert_eq!(
            (&p["size"]["shortest_edge"], &p["size"]["longest_edge"]),
            (&(8 * 8).into(), &(32 * 32).into()),
            "{name}"
        );
    }
    let chat = std::fs::read_to_string(dir.join("chat_template.jinja")).unwrap();
    assert!(
        chat.contains("'<|vision_start|><|image_pad|><|vision_end|>'"),
        "{chat}"
    );
    assert!(
        chat.contains("'<|vision_start|><|video_pad|><|vision_end|>'"),
        "{chat}"
    );
}

#[test]
fn a_family_without_a_processor_gets_the_tokenizer_only() {
    let tmp = tmp();
    let dir = tmp.path().join("llama");
    synth_model(&dir, "llama-3.2-1b", &[]);
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            ".gse-output",
            "chat_template.jinja",
            "config.json",
            "generation_config.json",
            "model.safetensors",
            "tokenizer.json",
            "tokenizer_config.json"
        ]
    );
    // Llama-3.2-1B: vocabulary 128,256, bos 128,000 and eos 128,001 → tiny 512:
    // 256 and 257; `<unk>` at 0.
    let words = vocab_of(&json_file(&dir, "tokenizer.json"), 512);
    assert_eq!(
        (
            words[&0].as_str(),
            words[&256].as_str(),
            words[&257].as_str(),
            words[&1].as_str()
        ),
        ("<unk>", "<|bos|>", "<|eos|>", "t1")
    );
    let tc = json_file(&dir, "tokenizer_config.json");
    assert!(tc.get("processor_class").is_none());
    assert_eq!(tc["model_max_length"], 131_072);
    let chat = std::fs::read_to_string(dir.join("chat_template.jinja")).unwrap();
    assert!(!chat.contains("'image'"), "{chat}");
}

#[test]
fn the_vllm_tiny_sizes_keep_their_head_sizes_by_default() {
    let tmp = tmp();
    for (name, fixture) in [
        ("qwen3-vl-vllm-tiny", "gse-qwen3-vl-vllm-tiny"),
        ("qwen3-vl-moe-vllm-tiny", "gse-qwen3-vl-moe-vllm-tiny"),
    ] {
        let dir = tmp.path().join(name);
        synth_model(&dir, name, &[]);
        let mut cfg = json_file(&dir, "config.json");
        // Written as it is (its `scale` is `full`): the fixture plus `torch_dtype`.
        assert_eq!(cfg["torch_dtype"], "bfloat16");
        cfg.as_object_mut().unwrap().remove("torch_dtype");
        let fixture: Value = serde_json::from_str(
            &std::fs::read_to_string(manifest(&format!("fixtures/configs/{fixture}/config.json")))
                .unwrap(),
        )
        .unwrap();
        assert_eq!(cfg, fixture, "{name}");
        // Head sizes vLLM's CPU attention accepts: text head_dim 64 (2 heads, q_proj
        // [128, 128]), vision hidden 128 over 2 heads = 64.
        assert_eq!(cfg["text_config"]["head_dim"], 64, "{name}");
        assert_eq!(cfg["vision_config"]["hidden_size"], 128, "{name}");
        assert_eq!(cfg["vision_config"]["num_heads"], 2, "{name}");
        let ck = Checkpoint::open(s(&dir), None).unwrap();
        let q = ck
            .tensors
            .iter()
            .find(|t| t.name == "model.language_model.layers.0.self_attn.q_proj.weight")
            .unwrap();
        assert_eq!(q.shape, [2 * 64, 128], "{name}");
        // The preprocessors follow the vision config: patch 16, merge 2.
        let p = json_file(&dir, "preprocessor_config.json");
        assert_eq!(
            (
                &p["patch_size"],
                &p["size"]["shortest_edge"],
                &p["size"]["longest_edge"]
            ),
            (&16.into(), &(32 * 32).into(), &(128 * 128).into()),
            "{name}"
        );
        let words = vocab_of(&json_file(&dir, "tokenizer.json"), 1024);
        assert_eq!(
            [0, 1, 2, 1000, 1001, 1002, 1003].map(|i| words[&i].clone()),
            [
                "<unk>",
                "<|bos|>",
                "<|eos|>",
                "<|image_pad|>",
                "<|video_pad|>",
                "<|vision_start|>",
                "<|vision_end|>"
            ]
        );
        assert_eq!(
            json_file(&dir, "tokenizer_config.json")["model_max_length"],
            4096
        );
    }
    // `--scale tiny` still shrinks it: head_dim 16, vocabulary 512 (ids keep their
    // distance from its end: 1000 → 488).
    let dir = tmp.path().join("shrunk");
    synth_model(&dir, "qwen3-vl-vllm-tiny", &["--scale", "tiny"]);
    let cfg = json_file(&dir, "config.json");
    assert_eq!(cfg["text_config"]["head_dim"], 16);
    assert_eq!(cfg["image_token_id"], 1000 - 512);
    let words = vocab_of(&json_file(&dir, "tokenizer.json"), 512);
    assert_eq!(words[&488], "<|image_pad|>");
}
