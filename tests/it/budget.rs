//! `gse budget` driven through the built binary.
//!
//! Every expected number is derived by hand from the configs in
//! `fixtures/configs/<model>/config.json` (worked in the comments), never from gse.
//!
//! Snapshots live in `tests/snapshots/budget/`. Run with `GSE_UPDATE_SNAPSHOTS=1`
//! to rewrite them from the current output (then review the diff: every figure in
//! them must match the hand-derived numbers below).

use crate::common;
use std::path::{Path, PathBuf};
use std::process::Output;

use serde_json::Value;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn config(model: &str) -> String {
    format!("fixtures/configs/{model}/config.json")
}

/// Runs gse in `dir` with the clean environment of `common::gse_cmd`.
fn gse_in(dir: &Path, args: &[&str]) -> Output {
    common::gse_cmd(dir).args(args).output().expect("run gse")
}

/// Runs gse in the crate root (so relative fixture paths appear verbatim in outputs).
fn gse(args: &[&str]) -> Output {
    gse_in(Path::new(ROOT), args)
}

fn stdout(o: &Output) -> String {
    String::from_utf8(o.stdout.clone()).expect("utf-8 stdout")
}

fn stderr(o: &Output) -> String {
    String::from_utf8(o.stderr.clone()).expect("utf-8 stderr")
}

fn ok(o: &Output) -> &Output {
    assert_eq!(o.status.code(), Some(0), "stderr: {}", stderr(o));
    o
}

fn json_of(args: &[&str]) -> Value {
    let mut all = args.to_vec();
    all.extend(["--output-format", "json"]);
    let o = gse(&all);
    serde_json::from_str(&stdout(ok(&o))).expect("JSON report")
}

fn int(v: &Value, key: &str) -> u64 {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("`{key}` is not an integer in {v}"))
}

/// Compares `actual` with `tests/snapshots/budget/NAME`, or rewrites the file when
/// `GSE_UPDATE_SNAPSHOTS=1`.
fn snapshot(name: &str, actual: &str) {
    let path = PathBuf::from(ROOT)
        .join("tests/snapshots/budget")
        .join(name);
    if std::env::var("GSE_UPDATE_SNAPSHOTS").as_deref() == Ok("1") {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, actual).unwrap();
        return;
    }
    let want = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "cannot read snapshot `{}` ({e}); run with GSE_UPDATE_SNAPSHOTS=1 to create it",
            path.display()
        )
    });
    assert_eq!(
        actual,
        want,
        "output differs from `{}` (GSE_UPDATE_SNAPSHOTS=1 rewrites it)",
        path.display()
    );
}

// Qwen3-VL-4B-Instruct by hand (config.json): vision depth 24, hidden 1024,
// intermediate 4096, spatial merge 2 (merged width 1024·2² = 4096), out_hidden 2560,
// 3 deepstack mergers; text hidden H = 2560, intermediate 9728, 36 layers, 32 heads ×
// head_dim 128 = 4096, 8 kv heads × 128 = 1024; tied embeddings (no lm_head).
//
// Targets [m, n] (PEFT all-linear: every Linear but embeddings and lm_head), r = 16,
// 8 experts = 1 generalized + 7 specialized (E = 7), all rank 2:
//   kind                 count  [m, n]         m+n     r(m+n)    E·n
//   vision.attn.qkv        24   [3072, 1024]   4096    65,536    7,168
//   vision.attn.proj       24   [1024, 1024]   2048    32,768    7,168
//   vision.mlp.linear_fc1  24   [4096, 1024]   5120    81,920    7,168
//   vision.mlp.linear_fc2  24   [1024, 4096]   5120    81,920   28,672
//   merger + 3 deepstack:
//     linear_fc1            4   [4096, 4096]   8192   131,072   28,672
//     linear_fc2            4   [2560, 4096]   6656   106,496   28,672
//   text q_proj            36   [4096, 2560]   6656   106,496   17,920
//   text k_proj, v_proj  2×36   [1024, 2560]   3584    57,344   17,920
//   text o_proj            36   [2560, 4096]   6656   106,496   28,672
//   text gate/up_proj    2×36   [9728, 2560]  12288   196,608   17,920
//   text down_proj         36   [2560, 9728]  12288   196,608   68,096
// Targets: 24·4 + 4 + 4 + 36·7 = 96 + 8 + 252 = 356 → 356 generalized, 7·356 = 2,492
// specialized experts.
// Σ(m+n): vision 24·(4096+2048+5120+5120) = 24·16,384 = 393,216; mergers
//   4·(8192+6656) = 59,392; text 36·(6656+3584+3584+6656+3·12288) = 36·57,344 =
//   2,064,384; total 2,516,992.
// Adapter r·Σ(m+n) = 16·2,516,992 = 40,271,872.
// Σn: vision 24·(1024·3 + 4096) = 172,032; mergers 4·(4096+4096) = 32,768; text
//   36·(2560·5 + 4096 + 9728) = 36·26,624 = 958,464; total 1,163,264.
// Router E·Σn = 7·1,163,264 = 8,142,848. GSE = 40,271,872 + 8,142,848 = 48,414,720
//   (48.41M).
// OFT head, H = 2560, h = 5120, a = 7: 2H = 5,120; H·h + h = 13,107,200 + 5,120 =
//   13,112,320; 2(h² + 3h) = 2(26,214,400 + 15,360) = 52,459,520; 2h = 10,240;
//   h·a + a = 35,840 + 7 = 35,847; sum 65,623,047 (65.62M).
// Trainable 48,414,720 + 65,623,047 = 114,037,767 (114.04M).
// Frozen: the published 4B total, 4,437,815,808 (fixtures/configs README; 4,437.82M).
// Total 4,437,815,808 + 114,037,767 = 4,551,853,575 (4,551.85M);
// trainable% = 100·114,037,767 / 4,551,853,575 = 2.50530… (2.51%).
// Comparable LoRA rank: 48,414,720 / 2,516,992 = 19.235… → 19, spending
//   19·2,516,992 = 47,822,848.
const SIGMA_M_PLUS_N_4B: u64 = 2_516_992;
const SIGMA_N_4B: u64 = 1_163_264;
const BASE_4B: u64 = 4_437_815_808;
const HEAD_4B: u64 = 65_623_047;

#[test]
fn paper_table_for_qwen3_vl_4b() {
    let cfg = config("Qwen3-VL-4B-Instruct");
    let v = json_of(&["budget", &cfg, "--action-head", "oft"]);
    assert_eq!(v["schema"], 1);
    assert_eq!(int(&v, "base_params"), BASE_4B);
    assert_eq!(int(&v, "targets"), 356);
    assert_eq!(int(&v, "generalized_experts"), 356);
    assert_eq!(int(&v, "specialized_experts"), 2_492);
    assert_eq!(int(&v, "adapter_params"), 16 * SIGMA_M_PLUS_N_4B);
    assert_eq!(int(&v, "adapter_params"), 40_271_872);
    assert_eq!(int(&v, "router_params"), 7 * SIGMA_N_4B);
    assert_eq!(int(&v, "router_params"), 8_142_848);
    assert_eq!(int(&v, "gse_params"), 48_414_720);
    assert_eq!(int(&v, "action_head_params"), HEAD_4B);
    assert_eq!(int(&v, "trainable_params"), 114_037_767);
    assert_eq!(int(&v, "frozen_params"), BASE_4B);
    assert_eq!(int(&v, "total_params"), 4_551_853_575);
    let pct = v["trainable_percent"].as_f64().unwrap();
    assert!((pct - 100.0 * 114_037_767.0 / 4_551_853_575.0).abs() < 1e-12);
    // The paper's rounding: 48.41M, 65.62M, 114.04M (2.51%), 4,437.82M, 4,551.85M.
    let m = |key: &str| format!("{:.2}", int(&v, key) as f64 / 1e6);
    assert_eq!(
        [
            m("gse_params"),
            m("action_head_params"),
            m("trainable_params"),
            m("frozen_params"),
            m("total_params"),
            format!("{pct:.2}")
        ],
        ["48.41", "65.62", "114.04", "4437.82", "4551.85", "2.51"]
    );
    assert_eq!(int(&v["comparable_lora"], "rank"), 19);
    assert_eq!(int(&v["comparable_lora"], "params"), 47_822_848);
    assert_eq!(
        int(&v["comparable_lora"], "params_per_rank"),
        SIGMA_M_PLUS_N_4B
    );
    // Per-kind rows: text.mlp.down_proj is 36 × [2560, 9728]: adapter 36·196,608 =
    // 7,077,888, router 36·68,096 = 2,451,456; the rows sum to the totals.
    let rows = v["by_kind"].as_array().unwrap();
    let down = rows
        .iter()
        .find(|r| r["kind"] == "text.mlp.down_proj")
        .unwrap();
    assert_eq!(down["shape"], serde_json::json!([2560, 9728]));
    assert_eq!(
        (
            int(down, "targets"),
            int(down, "adapter_params"),
            int(down, "router_params")
        ),
        (36, 7_077_888, 2_451_456)
    );
    let merger = |k: &str| {
        rows.iter()
            .filter(|r| r["kind"].as_str().unwrap().ends_with(k))
            .map(|r| int(r, "targets"))
            .sum::<u64>()
    };
    assert_eq!(
        (merger("linear_fc1"), merger("linear_fc2")),
        (24 + 4, 24 + 4)
    );
    let total: u64 = rows.iter().map(|r| int(r, "targets")).sum();
    assert_eq!(total, 356);
    snapshot(
        "qwen3-vl-4b-oft.json",
        &stdout(&gse(&[
            "budget",
            &cfg,
            "--action-head",
            "oft",
            "--output-format",
            "json",
        ])),
    );
}

#[test]
fn text_table_snapshot() {
    let cfg = config("Qwen3-VL-4B-Instruct");
    let o = gse(&["budget", &cfg, "--action-head", "oft"]);
    let text = stdout(ok(&o));
    // PEFT's line with the hand-derived figures.
    assert!(text.contains(
        "trainable params: 114,037,767 || all params: 4,551,853,575 || trainable%: 2.5053"
    ));
    assert!(text.contains("comparable LoRA rank: 19 "));
    snapshot("qwen3-vl-4b-oft.txt", &text);
    // Without a head: trainable = GSE = 48,414,720 of 4,486,230,528 (1.0792%).
    let o = gse(&["budget", &cfg]);
    let text = stdout(ok(&o));
    assert!(text.contains(
        "trainable params: 48,414,720 || all params: 4,486,230,528 || trainable%: 1.0792"
    ));
    snapshot("qwen3-vl-4b.txt", &text);
}

#[test]
fn gate_fails_over_the_limit_and_passes_under_it() {
    let cfg = config("Qwen3-VL-4B-Instruct");
    // 2.5053% > 2.5: exit 1, the report on stdout, one line of reason on stderr.
    let o = gse(&[
        "budget",
        &cfg,
        "--action-head",
        "oft",
        "--max-trainable-percent",
        "2.5",
    ]);
    assert_eq!(o.status.code(), Some(1), "stderr: {}", stderr(&o));
    let err = stderr(&o);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(stdout(&o).contains("trainable%: 2.5053"));
    snapshot("gate-failure.stderr.txt", &err);
    // The same gate in JSON says so too.
    let o = gse(&[
        "budget",
        &cfg,
        "--action-head",
        "oft",
        "--max-trainable-percent",
        "2.5",
        "--output-format",
        "json",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["within_budget"], false);
    // 2.5053% ≤ 2.51: passes.
    let o = gse(&[
        "budget",
        &cfg,
        "--action-head",
        "oft",
        "--max-trainable-percent",
        "2.51",
    ]);
    ok(&o);
    assert!(stderr(&o).is_empty());
    // Without the head, 1.0792% passes a 1.1% gate and fails a 1.07% one.
    ok(&gse(&["budget", &cfg, "--max-trainable-percent", "1.1"]));
    assert_eq!(
        gse(&["budget", &cfg, "--max-trainable-percent", "1.07"])
            .status
            .code(),
        Some(1)
    );
    // A gate that is not a percentage is a usage error.
    assert_eq!(
        gse(&["budget", &cfg, "--max-trainable-percent", "-1"])
            .status
            .code(),
        Some(2)
    );
}

#[test]
fn all_five_configs() {
    // Targets by hand: vision blocks × 4 (qkv, proj, fc1, fc2) + 2 (merger) + 2 per
    // deepstack merger + text layers × (4 attention + dense MLP 3 | MoE: none, the
    // router mlp.gate is not an nn.Linear in transformers 5.x, so PEFT's all-linear
    // and gse leave it out unless --include-routers).
    //   2B:  depth 24, 3 deepstack, 28 dense layers: 96 + 2 + 6 + 28·7 = 300
    //   4B:  depth 24, 3 deepstack, 36 dense layers: 96 + 2 + 6 + 36·7 = 356
    //   8B:  depth 27, 3 deepstack, 36 dense layers: 108 + 2 + 6 + 36·7 = 368
    //   32B: depth 27, 3 deepstack, 64 dense layers: 108 + 2 + 6 + 64·7 = 564
    //   30B-A3B: depth 27, 3 deepstack, 48 MoE layers (decoder_sparse_step 1, no
    //     mlp_only_layers): 108 + 2 + 6 + 48·4 = 308 (PEFT's all-linear count)
    for (model, targets) in [
        ("Qwen3-VL-2B-Instruct", 300),
        ("Qwen3-VL-4B-Instruct", 356),
        ("Qwen3-VL-8B-Instruct", 368),
        ("Qwen3-VL-32B-Instruct", 564),
        ("Qwen3-VL-30B-A3B-Instruct", 308),
    ] {
        let v = json_of(&["budget", &config(model), "--action-head", "oft"]);
        assert_eq!(int(&v, "targets"), targets, "{model}");
        assert_eq!(int(&v, "generalized_experts"), targets, "{model}");
        assert_eq!(int(&v, "specialized_experts"), 7 * targets, "{model}");
        assert_eq!(int(&v, "skipped"), 0, "{model}");
        assert_eq!(
            int(&v, "gse_params"),
            int(&v, "adapter_params") + int(&v, "router_params")
        );
        assert_eq!(
            int(&v, "total_params"),
            int(&v, "base_params") + int(&v, "trainable_params")
        );
    }
    // 30B-A3B: the fused 3-D expert tensors are no linear layers, and the routers
    // are left out by default; with --include-routers the router mlp.gate.weight
    // [128 experts, H = 2048] of each of the 48 layers is a target (356 in all):
    // adapter 48·16·(128 + 2048) = 1,671,168, router 48·7·2048 = 688,128.
    let v = json_of(&["budget", &config("Qwen3-VL-30B-A3B-Instruct")]);
    let rows = v["by_kind"].as_array().unwrap();
    assert!(rows.iter().all(|r| r["kind"] != "text.mlp.gate"));
    let v = json_of(&[
        "budget",
        &config("Qwen3-VL-30B-A3B-Instruct"),
        "--include-routers",
    ]);
    assert_eq!(int(&v, "targets"), 356);
    let rows = v["by_kind"].as_array().unwrap();
    assert!(rows
        .iter()
        .all(|r| !r["kind"].as_str().unwrap().contains("experts")));
    let gate = rows.iter().find(|r| r["kind"] == "text.mlp.gate").unwrap();
    assert_eq!(gate["shape"], serde_json::json!([128, 2048]));
    assert_eq!(
        (
            int(gate, "targets"),
            int(gate, "adapter_params"),
            int(gate, "router_params")
        ),
        (48, 1_671_168, 688_128)
    );
    // OFT head on the 8B (H = 4096, h = 8192, a = 7): 8,192 + (33,554,432 + 8,192)
    // + 2·(67,108,864 + 24,576) + 16,384 + (57,344 + 7) = 167,911,431.
    let v = json_of(&[
        "budget",
        &config("Qwen3-VL-8B-Instruct"),
        "--action-head",
        "oft",
    ]);
    assert_eq!(int(&v, "action_head_params"), 167_911_431);
    assert_eq!(v["action_head"]["hidden_size"], 4096);
}

#[test]
fn expert_splits_and_filters() {
    let cfg = config("Qwen3-VL-4B-Instruct");
    // w/o generalized: 8 specialized of rank 2 → router 8·Σn = 9,306,112, adapter unchanged.
    let v = json_of(&["budget", &cfg, "--generalized", "0"]);
    assert_eq!(int(&v, "router_params"), 8 * SIGMA_N_4B);
    assert_eq!(int(&v, "adapter_params"), 16 * SIGMA_M_PLUS_N_4B);
    assert_eq!(int(&v, "specialized_experts"), 8 * 356);
    // All generalized: no router.
    let v = json_of(&["budget", &cfg, "--generalized", "8", "--top-k", "0"]);
    assert_eq!(int(&v, "router_params"), 0);
    // r = 32 over 4 experts (1 G + 3 E, rank 8): adapter 32·Σ(m+n), router 3·Σn.
    let v = json_of(&[
        "budget",
        &cfg,
        "--rank",
        "32",
        "--experts",
        "4",
        "--top-k",
        "1",
    ]);
    assert_eq!(int(&v, "adapter_params"), 32 * SIGMA_M_PLUS_N_4B);
    assert_eq!(int(&v, "router_params"), 3 * SIGMA_N_4B);
    assert_eq!(v["expert_layout"]["specialized_rank"], 8);
    // Text MLPs only: 3·36 = 108 targets; Σ(m+n) = 36·3·12,288 = 1,327,104 → adapter
    // 21,233,664; Σn = 36·(2560 + 2560 + 9728) = 534,528 → router 3,741,696.
    let v = json_of(&["budget", &cfg, "--target", r"language_model\..*\.mlp\."]);
    assert_eq!(int(&v, "targets"), 108);
    assert_eq!(int(&v, "adapter_params"), 21_233_664);
    assert_eq!(int(&v, "router_params"), 3_741_696);
    // Minus the vision tower: 356 − (96 + 8) = 252.
    let v = json_of(&["budget", &cfg, "--exclude", r"^model\.visual\."]);
    assert_eq!(int(&v, "targets"), 252);
}

#[test]
fn usage_errors_exit_2() {
    let cfg = config("Qwen3-VL-4B-Instruct");
    for (args, needle) in [
        (
            vec!["--rank", "15"],
            "`--rank` 15 cannot be split evenly over 8 experts",
        ),
        (
            vec!["--generalized", "9"],
            "`--generalized` 9 exceeds `--experts` 8",
        ),
        (
            vec!["--top-k", "8"],
            "`--top-k` 8 must be between 1 and the 7",
        ),
        (vec!["--generalized", "8"], "pass `--top-k 0`"),
        (
            vec!["--action-head", "oft", "--action-dim", "0"],
            "'--action-dim <A>'",
        ),
        (
            vec!["--revision", "main"],
            "`--revision` applies to hub ids",
        ),
    ] {
        let mut all = vec!["budget", cfg.as_str()];
        all.extend(args.iter().copied());
        let o = gse(&all);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        assert!(stderr(&o).contains(needle), "{args:?}: {}", stderr(&o));
    }
    let o = gse(&["budget", "fixtures/configs/none/config.json"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("`fixtures/configs/none/config.json` not found"));
}

#[test]
fn other_model_types_point_at_the_checkpoint() {
    let dir = common::tmp();
    std::fs::write(
        dir.path().join("config.json"),
        r#"{"model_type": "gpt2", "hidden_size": 4096}"#,
    )
    .unwrap();
    let o = gse_in(dir.path(), &["budget", "config.json"]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(
        e.starts_with("error: `config.json`: model_type `gpt2` is not supported here (only ")
            && e.contains("configs can be expanded into a tensor layout); point `gse budget` at the checkpoint instead"),
        "{e}"
    );
    // It names the model types of every family file (read here from the files).
    let families = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/gse_torch/families");
    for f in std::fs::read_dir(families).unwrap() {
        let v: Value = serde_json::from_slice(&std::fs::read(f.unwrap().path()).unwrap()).unwrap();
        for t in v["model_types"].as_array().unwrap() {
            assert!(
                e.contains(&format!("`{}`", t.as_str().unwrap())),
                "{t} missing: {e}"
            );
        }
    }
}

/// Removes the fields that name the input, so reports from different inputs compare.
fn without_input(mut v: Value) -> Value {
    let o = v.as_object_mut().unwrap();
    o.remove("model");
    o.remove("source");
    v
}

#[test]
fn header_path_agrees_with_config_path_on_a_tiny_checkpoint() {
    // `gse synth` writes a tiny 4B (same names and structure, small widths) and the
    // config.json describing it; counting from the headers and from that config must
    // agree field by field.
    let dir = common::tmp();
    let out = dir.path().join("tiny4b");
    let out_s = out.to_str().unwrap();
    ok(&gse(&["synth", "--out", out_s, "-q"]));
    let cfg = out.join("config.json");
    for extra in [
        vec!["--action-head", "oft"],
        vec![
            "--rank",
            "8",
            "--experts",
            "4",
            "--generalized",
            "2",
            "--top-k",
            "1",
        ],
        vec!["--exclude", "visual"],
    ] {
        let mut a = vec!["budget", out_s];
        a.extend(extra.iter().copied());
        let from_headers = without_input(json_of(&a));
        a[1] = cfg.to_str().unwrap();
        let from_config = without_input(json_of(&a));
        assert_eq!(from_headers, from_config, "{extra:?}");
    }
    // The tiny 4B keeps the 356 targets; its H is 64 (h = 128, a = 7):
    // 128 + (8,192 + 128) + 2·(16,384 + 384) + 256 + (896 + 7) = 43,143.
    let v = json_of(&["budget", out_s, "--action-head", "oft"]);
    assert_eq!(int(&v, "targets"), 356);
    assert_eq!(int(&v, "action_head_params"), 43_143);
    // A bare safetensors file has no config.json for H: a usage error, but fine
    // without a head.
    let file = out.join("model.safetensors");
    let o = gse(&["budget", file.to_str().unwrap(), "--action-head", "oft"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("hidden size"), "{}", stderr(&o));
    let v = json_of(&["budget", file.to_str().unwrap()]);
    assert_eq!(int(&v, "targets"), 356);
}

/// A bf16 safetensors file whose header lists `tensors`, with a sparse data section:
/// the file is as long as the real checkpoint but holds (almost) no disk blocks.
fn write_sparse_safetensors(path: &Path, tensors: &[(String, Vec<usize>)]) -> u64 {
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".into(), serde_json::json!({"format": "pt"}));
    let mut offset = 0u64;
    for (name, shape) in tensors {
        let bytes = 2 * shape.iter().map(|&d| d as u64).product::<u64>();
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": "BF16", "shape": shape, "data_offsets": [offset, offset + bytes]}),
        );
        offset += bytes;
    }
    let mut text = serde_json::to_string(&Value::Object(header)).unwrap();
    while !(8 + text.len()).is_multiple_of(8) {
        text.push(' ');
    }
    let mut head = (text.len() as u64).to_le_bytes().to_vec();
    head.extend_from_slice(text.as_bytes());
    std::fs::write(path, &head).unwrap();
    let f = std::fs::OpenOptions::new().write(true).open(path).unwrap();
    f.set_len(head.len() as u64 + offset).unwrap();
    offset
}

#[test]
fn full_size_4b_header_gives_the_paper_numbers() {
    // The real 4B checkpoint's tensor list (fixtures/configs/Qwen3-VL-4B-Instruct/
    // tensors.tsv, checked against the published totals), as one header over an
    // 8.9 GB sparse data section: only the header is ever read.
    let tensors: Vec<(String, Vec<usize>)> =
        common::tsv_rows().into_iter().map(|r| (r.0, r.1)).collect();
    let dir = common::tmp();
    let data = write_sparse_safetensors(&dir.path().join("model.safetensors"), &tensors);
    assert_eq!(data, 2 * BASE_4B);
    std::fs::copy(
        PathBuf::from(ROOT).join(config("Qwen3-VL-4B-Instruct")),
        dir.path().join("config.json"),
    )
    .unwrap();
    let v = without_input(json_of(&[
        "budget",
        dir.path().to_str().unwrap(),
        "--action-head",
        "oft",
    ]));
    assert_eq!(int(&v, "base_params"), BASE_4B);
    assert_eq!(int(&v, "gse_params"), 48_414_720);
    assert_eq!(int(&v, "trainable_params"), 114_037_767);
    assert_eq!(int(&v, "total_params"), 4_551_853_575);
    let cfg = config("Qwen3-VL-4B-Instruct");
    assert_eq!(
        v,
        without_input(json_of(&["budget", &cfg, "--action-head", "oft"]))
    );
}
