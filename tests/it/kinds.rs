//! The independent reference of the Qwen3-VL-4B target plan: its targets by module
//! kind, worked by hand from the config (shared by the reading, plan and synth tests).

/// (kind, name prefix, name suffix, count, real shape, tiny shape).
pub type Kind = (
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
pub const KINDS: &[Kind] = &[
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
pub fn check_kinds<'a>(
    targets: impl IntoIterator<Item = (&'a str, &'a str, [usize; 2])>,
    tiny: bool,
) {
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
