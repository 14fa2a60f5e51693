//! The data set (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

/// One split: inputs `[N, H]`, actions `[N, A]`, skill ids.
#[derive(Clone, Debug, PartialEq)]
pub struct Split {
    pub x: Vec<f64>,
    pub actions: Vec<f64>,
    pub skill: Vec<usize>,
    pub len: usize,
}

/// The hidden per-skill change of one target: `ΔW_c = delta_scale · U_c V_cᵀ`.
#[derive(Clone, Debug, PartialEq)]
pub struct TeacherDelta {
    pub module: String,
    pub sigma1: f64,
    pub delta_scale: f64,
    /// Per skill `U_c` `[m, q]`.
    pub u: Vec<Vec<f64>>,
    /// Per skill `V_c` `[n, q]`.
    pub v: Vec<Vec<f64>>,
}

#[derive(Clone, Debug)]
pub struct Dataset {
    pub spec: DataSpec,
    pub hidden: usize,
    pub input_scale: f64,
    /// `RMS(x) / RMS(o(x))` on the training inputs at `input_scale` (RMSNorm's ε makes
    /// it differ from `residual_ratio` when `mean(x²)` is not ≫ ε).
    pub actual_ratio: f64,
    /// `μ_c` `[C, H]` (before `scale`).
    pub means: Vec<f64>,
    pub deltas: Vec<TeacherDelta>,
    pub train: Split,
    pub heldout: Split,
    /// L1 of the frozen model (no adaptation) on each split.
    pub frozen_l1: (f64, f64),
    /// Held-out L1 of predicting the training mean action.
    pub mean_action_l1: f64,
}

/// Predictions of `model` on a split, in batches.
pub(super) fn predict(model: &Model, x: &[f64], len: usize, hidden: usize) -> Vec<f64> {
    let mut out = Vec::new();
    let mut s = 0;
    while s < len {
        let e = (s + EVAL_BATCH).min(len);
        out.extend(model.forward(&x[s * hidden..e * hidden], e - s).out);
        s = e;
    }
    out
}

impl Dataset {
    pub fn generate(backbone: &Backbone, head: &Head, spec: DataSpec) -> Result<Dataset> {
        let hd = backbone.hidden;
        if spec.skills == 0 || spec.train == 0 || spec.heldout == 0 {
            return Err(Error::Usage(
                "the data set needs at least one skill, one training and one held-out sample"
                    .into(),
            ));
        }
        let mut mr = Rng::for_tensor(spec.seed, "skill_means", "data");
        let means: Vec<f64> = (0..spec.skills * hd).map(|_| mr.normal()).collect();
        let draw = |name: &str, len: usize| -> (Vec<f64>, Vec<usize>) {
            let mut r = Rng::for_tensor(spec.seed, name, "data");
            let mut z = Vec::with_capacity(len * hd);
            let mut skill = Vec::with_capacity(len);
            for _ in 0..len {
                let c = ((r.uniform() * spec.skills as f64) as usize).min(spec.skills - 1);
                skill.push(c);
                for j in 0..hd {
                    z.push(means[c * hd + j] + spec.noise * r.normal());
                }
            }
            (z, skill)
        };
        let (mut ztr, str_) = draw("train", spec.train);
        let (mut zho, sho) = draw("heldout", spec.heldout);

        let mut model = Model::frozen(backbone, head.clone());
        // scale = residual_ratio · RMS(o(z)) / RMS(z), o the first frozen block's MLP
        // output, evaluated on the unscaled z (mean z² ≈ 1 + noise² ≫ ε, where RMSNorm
        // makes o independent of the input's scale). At the resulting scale ε may not be
        // negligible, so the actual ratio RMS(x) / RMS(o(x)) is measured and reported.
        let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
        let first = Model {
            blocks: vec![model.blocks[0].clone()],
            head: head.clone(),
        };
        let block_out = |x: &[f64]| -> Vec<f64> {
            let (h1, _) = first.backbone_forward(x, x.len() / hd);
            h1.iter().zip(x).map(|(a, b)| a - b).collect()
        };
        let input_scale = spec.residual_ratio * rms(&block_out(&ztr)) / rms(&ztr);
        if !(input_scale.is_finite() && input_scale > 0.0) {
            return Err(Error::Numeric {
                tensor: backbone.blocks[0].proj[2].module.clone(),
                reason: "the first MLP block's output is zero, so the input scale is undefined"
                    .into(),
            });
        }
        ztr.iter_mut().for_each(|v| *v *= input_scale);
        zho.iter_mut().for_each(|v| *v *= input_scale);
        let actual_ratio = rms(&ztr) / rms(&block_out(&ztr));

        // Teacher changes.
        let q = spec.teacher_rank;
        let mut deltas = Vec::new();
        for t in backbone.targets() {
            let name = format!("{}.weight", t.module);
            let opts = SvdOptions {
                rank: 1,
                seed: Rng::for_tensor(spec.seed, &name, "teacher-svd").next_u64(),
                ..SvdOptions::default()
            };
            let s1 = crate::svd::svd(MatRef::from_row_major_slice(&t.w0, t.m, t.n), &opts)
                .map_err(|e| Error::Svd {
                    tensor: name.clone(),
                    reason: e.to_string(),
                })?
                .s[0];
            let mut r = Rng::for_tensor(spec.seed, &name, "teacher");
            let (mut us, mut vs) = (Vec::new(), Vec::new());
            for _ in 0..spec.skills {
                let (um, vn) = (1.0 / (t.m as f64).sqrt(), 1.0 / (t.n as f64).sqrt());
                us.push((0..t.m * q).map(|_| um * r.normal()).collect::<Vec<_>>());
                vs.push((0..t.n * q).map(|_| vn * r.normal()).collect::<Vec<_>>());
            }
            deltas.push(TeacherDelta {
                module: t.module.clone(),
                sigma1: s1,
                delta_scale: spec.teacher_strength * s1,
                u: us,
                v: vs,
            });
        }
        let outputs = spec.outputs();
        let teach = |z: &[f64], skill: &[usize], len: usize, model: &mut Model| -> Vec<f64> {
            let mut actions = vec![0.0; len * outputs];
            for c in 0..spec.skills {
                for (layer, d) in model.layers_mut().zip(&deltas) {
                    let (m, n) = (layer.m, layer.n);
                    let mut a = vec![0.0; q * n];
                    for j in 0..n {
                        for k in 0..q {
                            a[k * n + j] = d.v[c][j * q + k];
                        }
                    }
                    layer.generalized = vec![Expert {
                        rank: q,
                        a,
                        b: d.u[c].iter().map(|v| v * d.delta_scale).collect(),
                        scale: 1.0,
                    }];
                    debug_assert_eq!(d.u[c].len(), m * q);
                }
                let idx: Vec<usize> = (0..len).filter(|&i| skill[i] == c).collect();
                let xs: Vec<f64> = idx
                    .iter()
                    .flat_map(|&i| z[i * hd..(i + 1) * hd].iter().copied())
                    .collect();
                let pred = predict(model, &xs, idx.len(), hd);
                for (k, &i) in idx.iter().enumerate() {
                    actions[i * outputs..(i + 1) * outputs]
                        .copy_from_slice(&pred[k * outputs..(k + 1) * outputs]);
                }
            }
            for layer in model.layers_mut() {
                layer.generalized.clear();
            }
            actions
        };
        let atr = teach(&ztr, &str_, spec.train, &mut model);
        let aho = teach(&zho, &sho, spec.heldout, &mut model);
        let frozen_tr = l1_loss(&predict(&model, &ztr, spec.train, hd), &atr).0;
        let frozen_ho = l1_loss(&predict(&model, &zho, spec.heldout, hd), &aho).0;
        let mut mean = vec![0.0; outputs];
        for row in atr.chunks_exact(outputs) {
            axpy(1.0 / spec.train as f64, row, &mut mean);
        }
        let mean_pred: Vec<f64> = (0..spec.heldout)
            .flat_map(|_| mean.iter().copied())
            .collect();
        let mean_action_l1 = l1_loss(&mean_pred, &aho).0;
        Ok(Dataset {
            spec,
            hidden: hd,
            input_scale,
            actual_ratio,
            means,
            deltas,
            train: Split {
                x: ztr,
                actions: atr,
                skill: str_,
                len: spec.train,
            },
            heldout: Split {
                x: zho,
                actions: aho,
                skill: sho,
                len: spec.heldout,
            },
            frozen_l1: (frozen_tr, frozen_ho),
            mean_action_l1,
        })
    }
}
