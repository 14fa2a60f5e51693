//! Unit tests of the reference lab.

#![allow(clippy::needless_range_loop)]

use super::*;

fn tw(module: &str, m: usize, n: usize, seed: u64) -> TargetWeight {
    let mut r = Rng::new(seed);
    TargetWeight {
        module: module.into(),
        m,
        n,
        w0: crate::model::synth::spectral_matrix(m, n, &mut r),
    }
}

fn tiny_backbone(h: usize, i: usize, k: usize) -> Backbone {
    let mut r = Rng::new(77);
    Backbone {
        hidden: h,
        intermediate: i,
        blocks: (0..k)
            .map(|l| FrozenBlock {
                prefix: format!("b.{l}"),
                norm: (0..h).map(|_| 1.0 + 0.1 * r.normal()).collect(),
                eps: 1e-6,
                proj: [
                    tw(&format!("b.{l}.gate_proj"), i, h, 10 * l as u64 + 1),
                    tw(&format!("b.{l}.up_proj"), i, h, 10 * l as u64 + 2),
                    tw(&format!("b.{l}.down_proj"), h, i, 10 * l as u64 + 3),
                ],
            })
            .collect(),
    }
}

fn shape() -> GseShape {
    GseShape {
        rank: 8,
        experts: 4,
        generalized: 1,
        top_k: 2,
        s_g: 2.0,
        s_base: 2.0,
        router_std: 0.02,
        lora_scale: 2.0,
    }
}

/// Central differences of the full loss (L1 + α Σ L_bal) for every trainable
/// tensor of the model: every expert factor, every router, every head tensor,
/// through SiLU gating, RMSNorm, residuals, LayerNorm and ReLU.
#[test]
fn model_gradients_match_central_differences() {
    let bb = tiny_backbone(8, 12, 2);
    let mut sh = shape();
    sh.router_std = 1.0; // well-separated logits: ±h never changes a top-k set
    let head = Head::init(8, 6, 3);
    let mut vm = build_variant(&bb, Variant::Gse, &sh, &head, 5).unwrap();
    // Move every factor off its init (B of no expert is then special).
    let mut r = Rng::new(4);
    for l in vm.model.layers_mut() {
        for t in l.params_mut() {
            t.iter_mut().for_each(|x| *x += 0.3 * r.normal());
        }
    }
    let model = vm.model;
    let t = 24;
    let x: Vec<f64> = (0..t * 8).map(|_| r.normal()).collect();
    let a: Vec<f64> = (0..t * 6).map(|_| r.normal()).collect();
    let alpha = 0.37;
    let loss = |m: &Model| {
        let fw = m.forward(&x, t);
        let topk: Vec<Vec<usize>> = fw.routings().map(|r| r.topk.clone()).collect();
        (l1_loss(&fw.out, &a).0 + alpha * fw.aux(), topk)
    };
    let fw = model.forward(&x, t);
    let (_, dout) = l1_loss(&fw.out, &a);
    let mut g = model.zero_grads();
    model.backward(&fw, &dout, alpha, &mut g);
    let (_, topk0) = loss(&model);
    let an: Vec<Vec<f64>> = g.tensors().iter().map(|s| s.to_vec()).collect();
    let h = 1e-5;
    let mut worst = 0.0f64;
    for (p, an) in an.iter().enumerate() {
        let mut fd = vec![0.0; an.len()];
        for idx in 0..an.len() {
            let mut mp = model.clone();
            mp.params_mut().0[p][idx] += h;
            let mut mm = model.clone();
            mm.params_mut().0[p][idx] -= h;
            let (lp, tp) = loss(&mp);
            let (lm, tm) = loss(&mm);
            assert!(tp == topk0 && tm == topk0, "top-k changed under ±h");
            fd[idx] = (lp - lm) / (2.0 * h);
        }
        let num: f64 = fd.iter().zip(an).map(|(a, b)| (a - b).powi(2)).sum();
        let den: f64 = an.iter().map(|a| a * a).sum();
        assert!(
            den > 0.0,
            "tensor {p} has a zero gradient: the check would be vacuous"
        );
        let rel = (num / den).sqrt();
        worst = worst.max(rel);
        assert!(rel < 1e-6, "tensor {p}: relative error {rel:.2e}");
    }
    eprintln!(
        "worst relative error over {} tensors: {worst:.2e}",
        an.len()
    );
    assert!(worst < 1e-6);
}

/// The general init reproduces `gse init`'s `init_target` on the GSE layout:
/// same factors and W̃0 up to init's f32 rounding.
#[test]
fn init_layer_matches_init_target() {
    use crate::gse::adapter::{AdapterSpec, Init, SpecializedScaling};
    use crate::gse::init::{init_target, InitSettings};
    for (init, rule) in [
        (
            Init::Svd,
            InitRule::Svd {
                s_g: 2.0,
                spec: SpecScale::TraceInverse { s_base: 2.0 },
            },
        ),
        (
            Init::NoSvd,
            InitRule::NoSvd {
                s_g: 2.0,
                s_base: 2.0,
            },
        ),
    ] {
        let t = tw("m.mlp.up_proj", 40, 24, 8);
        let spec = AdapterSpec {
            convention: Convention::Paper,
            init,
            layout: ExpertLayout::new(8, 4, 1, 2).unwrap(),
            s_g: 2.0,
            s_base: 2.0,
            specialized_scaling: SpecializedScaling::TraceInverse,
            router_std: 0.02,
            adapter_dtype: crate::gse::adapter::AdapterDtype::F32,
            base_dtype: crate::gse::adapter::BaseDtype::F32,
            svd: SvdOptions::default(),
            seed: 3,
            base_model: "x".into(),
            file_layout: crate::gse::adapter::FileLayout::Gse,
        };
        let set = InitSettings::new(&spec);
        let target = crate::model::plan::Target {
            name: "m.mlp.up_proj.weight".into(),
            module: "m.mlp.up_proj".into(),
            tensor: "m.mlp.up_proj.weight".into(),
            slot: crate::model::plan::Slot::Whole,
            shape: [40, 24],
            dtype: crate::io::dtype::FloatDtype::F32,
            kind: "k".into(),
            pattern: "p".into(),
        };
        let sumsq = crate::util::sumsq::sum_of_squares(&t.w0);
        let out = init_target(&set, &target, &t.w0, sumsq, 0.0).unwrap();
        let plan = LayerPlan {
            gen_ranks: vec![2],
            spec_ranks: vec![2, 2, 2],
            top_k: 2,
            init: rule,
        };
        let mine = init_layer(&t, &plan, 0.02, 3).unwrap().layer;
        let dec = |name: &str| -> Vec<f64> {
            let (_, bytes) = out
                .adapter
                .iter()
                .find(|(m, _)| m.name.ends_with(name))
                .unwrap();
            crate::io::dtype::FloatDtype::F32
                .decode(bytes)
                .iter()
                .map(|&x| x as f64)
                .collect()
        };
        let close = |a: &[f64], b: &[f64], what: &str| {
            let scale = b.iter().fold(0f64, |m, x| m.max(x.abs())).max(1e-30);
            for (x, y) in a.iter().zip(b) {
                // f32 rounding of init's stored values: half an ulp, relative 2^-24.
                assert!(
                    (x - y).abs() <= 4.0 * 2f64.powi(-24) * scale,
                    "{what}: {x} vs {y}"
                );
            }
            assert_eq!(a.len(), b.len(), "{what}");
        };
        let cat = |v: &[Expert], f: fn(&Expert) -> &Vec<f64>| -> Vec<f64> {
            v.iter().flat_map(|e| f(e).iter().copied()).collect()
        };
        close(
            &cat(&mine.generalized, |e| &e.a),
            &dec("generalized.lora_A"),
            "gen A",
        );
        close(
            &cat(&mine.generalized, |e| &e.b),
            &dec("generalized.lora_B"),
            "gen B",
        );
        close(
            &cat(&mine.specialized, |e| &e.a),
            &dec("specialized.lora_A"),
            "spec A",
        );
        close(
            &cat(&mine.specialized, |e| &e.b),
            &dec("specialized.lora_B"),
            "spec B",
        );
        close(&mine.router, &dec("router.weight"), "router");
        let scales: Vec<f64> = mine
            .generalized
            .iter()
            .chain(&mine.specialized)
            .map(|e| e.scale)
            .collect();
        close(&scales, &dec("gse.scaling"), "scales");
        let base: Vec<f64> = match &out.base {
            Some(b) => crate::io::dtype::FloatDtype::F32
                .decode(b)
                .iter()
                .map(|&x| x as f64)
                .collect(),
            None => t.w0.iter().map(|&x| x as f64).collect(),
        };
        close(&mine.base, &base, "W̃0");
    }
}

/// At init, W̃0 + (1/G)Σ W_g + (1/E)Σ W_s = W0 for every SVD-initialized layout
/// (the expectation rule), and zero-init layouts leave W0 and add nothing.
#[test]
fn expected_weight_is_w0_at_init() {
    let bb = tiny_backbone(16, 24, 1);
    let head = Head::init(16, 4, 1);
    for v in Variant::ALL {
        let vm = build_variant(&bb, v, &shape(), &head, 2).unwrap();
        for (l, tgt) in vm.model.layers().zip(bb.targets()) {
            let (m, n) = (l.m, l.n);
            let mut w = l.base.clone();
            let (g, e) = (l.generalized.len() as f64, l.specialized.len() as f64);
            for (ex, c) in l
                .generalized
                .iter()
                .map(|x| (x, 1.0 / g))
                .chain(l.specialized.iter().map(|x| (x, 1.0 / e)))
            {
                for i in 0..m {
                    for j in 0..n {
                        for q in 0..ex.rank {
                            w[i * n + j] += c * ex.scale * ex.b[i * ex.rank + q] * ex.a[q * n + j];
                        }
                    }
                }
            }
            let wmax = tgt.w0.iter().fold(0f64, |a, b| a.max(b.abs() as f64));
            for (x, y) in w.iter().zip(&tgt.w0) {
                assert!(
                    (x - *y as f64).abs() <= 1e-12 * wmax,
                    "{}: {x} vs {y}",
                    v.name()
                );
            }
        }
    }
}

#[test]
fn budgets_match_within_one_percent() {
    // The default tiny Qwen3-VL MLP: gate/up [128, 64], down [64, 128], 2 blocks.
    let dims = [
        (128, 64),
        (128, 64),
        (64, 128),
        (128, 64),
        (128, 64),
        (64, 128),
    ];
    let sh = GseShape {
        rank: 16,
        experts: 8,
        ..shape()
    };
    // GSE: Σ r(m+n) + E·n = 4·(16·192 + 7·64) + 2·(16·192 + 7·128) = 22016.
    let gse = 4 * (16 * 192 + 7 * 64) + 2 * (16 * 192 + 7 * 128);
    assert_eq!(gse, 22016);
    for v in Variant::DEFAULT {
        let (plans, _) = plan_layers(v, &sh, &dims).unwrap();
        let p: u64 = plans
            .iter()
            .zip(&dims)
            .map(|(p, &(m, n))| p.params(m, n))
            .sum();
        let rel = (p as f64 / gse as f64 - 1.0).abs();
        assert!(rel <= 0.01, "{}: {p} vs {gse}", v.name());
    }
    // LoRA-MoE spends exactly GSE's budget: 7 experts of ranks 3,3,2,2,2,2,2.
    let (plans, _) = plan_layers(Variant::LoraMoe, &sh, &dims).unwrap();
    assert_eq!(plans[0].spec_ranks, vec![3, 3, 2, 2, 2, 2, 2]);
    // LoRA: gate/up get 18 or 19, down 21 (Σ r(m+n) = 22080, +0.29%).
    let (plans, _) = plan_layers(Variant::Lora, &sh, &dims).unwrap();
    let total: usize = plans.iter().map(|p| p.total_rank() * 192).sum();
    assert_eq!(total, 22080);
}

#[test]
fn mutual_information_by_hand() {
    // Independent: p(c,i) = p(c)p(i) → 0 bits.
    assert!(mutual_information(&[vec![1.0, 3.0], vec![2.0, 6.0]]).abs() < 1e-15);
    // Each of 2 skills always to its own expert: H(skill) = 1 bit.
    assert!((mutual_information(&[vec![5.0, 0.0], vec![0.0, 5.0]]) - 1.0).abs() < 1e-15);
    // 4 skills → 4 experts one to one: 2 bits.
    let eye: Vec<Vec<f64>> = (0..4)
        .map(|c| (0..4).map(|i| f64::from(u8::from(c == i))).collect())
        .collect();
    assert!((mutual_information(&eye) - 2.0).abs() < 1e-15);
}

/// The inputs satisfy their definition: scale = residual_ratio · RMS(o(z)) / RMS(z)
/// on the unscaled z = x / scale, and the reported actual ratio is RMS(x)/RMS(o(x)).
#[test]
fn input_scale_follows_its_definition() {
    let bb = tiny_backbone(16, 24, 2);
    let head = Head::init(16, 6, 9);
    let spec = DataSpec {
        seed: 1,
        skills: 3,
        train: 64,
        heldout: 8,
        noise: 1.0,
        residual_ratio: 0.7,
        teacher_rank: 2,
        teacher_strength: 0.5,
        chunk: 2,
        action_dim: 3,
    };
    let data = Dataset::generate(&bb, &head, spec).unwrap();
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    let first = Model {
        blocks: vec![Model::frozen(&bb, head.clone()).blocks[0].clone()],
        head,
    };
    let out = |x: &[f64]| -> Vec<f64> {
        let (h1, _) = first.backbone_forward(x, 64);
        h1.iter().zip(x).map(|(a, b)| a - b).collect()
    };
    let z: Vec<f64> = data.train.x.iter().map(|v| v / data.input_scale).collect();
    let want = 0.7 * rms(&out(&z)) / rms(&z);
    assert!((data.input_scale - want).abs() <= 1e-9 * want);
    let actual = rms(&data.train.x) / rms(&out(&data.train.x));
    assert!((data.actual_ratio - actual).abs() <= 1e-9 * actual);
}

#[test]
fn split_and_batches() {
    assert_eq!(split_rank(16, 7), vec![3, 3, 2, 2, 2, 2, 2]);
    assert_eq!(split_rank(15, 8), vec![2, 2, 2, 2, 2, 2, 2, 1]);
    let mut b = Batches::new(1, 10, 4);
    let mut seen: Vec<usize> = b.next_batch().to_vec();
    seen.extend_from_slice(b.next_batch());
    seen.sort();
    seen.dedup();
    assert_eq!(seen.len(), 8, "one epoch draws without replacement");
}

#[test]
fn training_is_deterministic_and_learns() {
    let bb = tiny_backbone(16, 24, 1);
    let head = Head::init(16, 6, 9);
    let spec = DataSpec {
        seed: 4,
        skills: 3,
        train: 96,
        heldout: 48,
        noise: 0.5,
        residual_ratio: 1.0,
        teacher_rank: 2,
        teacher_strength: 1.0,
        chunk: 2,
        action_dim: 3,
    };
    let data = Dataset::generate(&bb, &head, spec).unwrap();
    let cfg = TrainConfig {
        seed: 4,
        steps: 30,
        batch_size: 16,
        warmup_steps: 3,
        adapter: GroupSettings {
            lr: 3e-3,
            weight_decay: 0.0,
        },
        head: GroupSettings {
            lr: 1e-3,
            weight_decay: 0.0,
        },
        clip_norm: 1.0,
        alpha: 0.01,
        eval_every: 10,
        shape: shape(),
        data: spec,
    };
    let a = train_variant(&bb, &data, &cfg, Variant::Gse, &head).unwrap();
    let b = train_variant(&bb, &data, &cfg, Variant::Gse, &head).unwrap();
    assert_eq!(a.steps, b.steps);
    assert_eq!(a.evals, b.evals);
    let first = a.evals.first().unwrap().heldout_l1;
    assert!(
        a.final_heldout() < first,
        "{} !< {first}",
        a.final_heldout()
    );
    // Routing statistics over a split: each sums to 1.
    for r in &a.final_train.routing {
        for v in [&r.utilization, &r.p_mean, &r.w_mean] {
            assert!((v.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }
}
