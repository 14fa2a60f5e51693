//! Theorem 1: the gradient probe (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProbeTarget {
    pub module: String,
    pub shape: [usize; 2],
    /// `Tr(Σ_i)` of each specialized expert's slice.
    pub traces: Vec<f64>,
    pub scales: Vec<f64>,
    /// `s_i Tr(Σ_i)`: proportional to `E‖g_Aⁱ‖²` (and `E‖g_Bⁱ‖²`) under Theorem 1's
    /// assumptions (balanced routing, isotropic `G_L`, `G_R`).
    pub predicted: Vec<f64>,
    pub predicted_spread: f64,
    /// Per sample (Theorem 1's setting): the mean over tokens of `‖g_Aⁱ‖²` and
    /// `‖g_Bⁱ‖²` of each token's own gradient.
    pub sample_a: Vec<f64>,
    pub sample_b: Vec<f64>,
    pub sample_spread_a: Option<f64>,
    pub sample_spread_b: Option<f64>,
    /// Theorem 1's formula with its expectations measured instead of assumed:
    /// `ρ_w,i · s_i Tr(Σ_i U_iᵀ G_L U_i)` (A) and `ρ_w,i · s_i Tr(Σ_i V_iᵀ G_R V_i)` (B)
    /// with `ρ_w,i = mean_t w_ti²` and `G_L`, `G_R` the measured per-sample second
    /// moments; it differs from `sample_*` only by the correlation between routing and
    /// gradients that the theorem neglects.
    pub theorem_a: Vec<f64>,
    pub theorem_b: Vec<f64>,
    pub theorem_spread_a: Option<f64>,
    pub theorem_spread_b: Option<f64>,
    /// `ρ_w,i` and its spread (balanced routing makes it 1).
    pub rho_w: Vec<f64>,
    pub rho_w_spread: Option<f64>,
    /// Spread of `Tr(Σ_i U_iᵀ G_L U_i) / Tr(Σ_i)` (and of the `G_R` analogue) over the
    /// experts: 1 for isotropic gradients, the theorem's other assumption.
    pub anisotropy_l: Option<f64>,
    pub anisotropy_r: Option<f64>,
    /// Mean over batches of `‖g_Aⁱ‖²_F` and `‖g_Bⁱ‖²_F` of the batch gradient.
    pub grad_a_sq: Vec<f64>,
    pub grad_b_sq: Vec<f64>,
    /// max / min over the experts (`None` when an expert got no gradient at all).
    pub spread_a: Option<f64>,
    pub spread_b: Option<f64>,
    /// `f_i / k` over the probed tokens.
    pub utilization: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProbeRun {
    pub scaling: String,
    pub batches: usize,
    pub batch_size: usize,
    pub targets: Vec<ProbeTarget>,
    /// Geometric mean over the targets of the spreads.
    pub geomean_spread_a: Option<f64>,
    pub geomean_spread_b: Option<f64>,
    pub max_spread_a: Option<f64>,
    pub max_spread_b: Option<f64>,
}

pub(super) fn spread(v: &[f64]) -> Option<f64> {
    let mx = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mn = v.iter().copied().fold(f64::INFINITY, f64::min);
    (mn > 0.0 && mx.is_finite()).then(|| mx / mn)
}

pub(super) fn geomean(v: &[Option<f64>]) -> Option<f64> {
    let xs: Option<Vec<f64>> = v.iter().copied().collect();
    let xs = xs?;
    (!xs.is_empty()).then(|| (xs.iter().map(|x| x.ln()).sum::<f64>() / xs.len() as f64).exp())
}

/// Per specialized expert, the mean over `batches` training batches of `‖g_Aⁱ‖²_F`
/// and `‖g_Bⁱ‖²_F` of the task loss (L1 only) at init, for the GSE variant with
/// trace-inverse (`constant = false`) or constant specialized scales.
pub fn probe_gradients(
    backbone: &Backbone,
    data: &Dataset,
    cfg: &TrainConfig,
    head: &Head,
    constant: bool,
    batches: usize,
) -> Result<ProbeRun> {
    let variant = if constant {
        Variant::ConstantScaling
    } else {
        Variant::Gse
    };
    let vm = build_variant(backbone, variant, &cfg.shape, head, cfg.seed)?;
    let model = vm.model;
    let (hd, outs) = (data.hidden, data.spec.outputs());
    let bs = cfg.batch_size.min(data.train.len).max(1);
    let layers: Vec<&GseLayer> = model.layers().collect();
    let mut ga: Vec<Vec<f64>> = layers
        .iter()
        .map(|l| vec![0.0; l.specialized.len()])
        .collect();
    let mut gb = ga.clone();
    let mut picks = ga.clone();
    let mut sa = ga.clone();
    let mut sb = ga.clone();
    let mut ua = ga.clone();
    let mut ub = ga.clone();
    let mut rho = ga.clone();
    let mut grads = model.zero_grads();
    let mut tokens = 0usize;
    for b in 0..batches {
        let idx: Vec<usize> = (0..bs).map(|i| (b * bs + i) % data.train.len).collect();
        let (x, a) = gather(&data.train, &idx, hd, outs);
        grads.zero();
        let fw = model.forward(&x, bs);
        let (_, dout) = l1_loss(&fw.out, &a);
        let nb = batches as f64;
        model.backward_observed(&fw, &dout, 0.0, &mut grads, &mut |li, layer, cache, dy| {
            let st = layer.per_sample_terms(cache, dy);
            for i in 0..st.w_sq.len() {
                sa[li][i] += st.routed_a[i] / nb;
                sb[li][i] += st.routed_b[i] / nb;
                ua[li][i] += st.unrouted_a[i] / nb;
                ub[li][i] += st.unrouted_b[i] / nb;
                rho[li][i] += st.w_sq[i] / nb;
            }
        });
        for (li, r) in fw.routings().enumerate() {
            for i in 0..r.experts {
                picks[li][i] += r.f[i] * bs as f64;
            }
        }
        tokens += bs;
        for (li, lg) in grads.layers.iter().enumerate() {
            for (i, eg) in lg.specialized.iter().enumerate() {
                ga[li][i] += eg.a.iter().map(|x| x * x).sum::<f64>() / batches as f64;
                gb[li][i] += eg.b.iter().map(|x| x * x).sum::<f64>() / batches as f64;
            }
        }
    }
    let mut targets = Vec::new();
    for (li, l) in layers.iter().enumerate() {
        let plan = &vm.plans[li];
        let g = plan.gen_ranks.len();
        let sig = &vm.sigma[li];
        let mut off: usize = plan.gen_ranks.iter().sum();
        let traces: Vec<f64> = plan
            .spec_ranks
            .iter()
            .map(|&r| {
                let t = sig[off..off + r].iter().sum();
                off += r;
                t
            })
            .collect();
        let _ = g;
        let scales: Vec<f64> = l.specialized.iter().map(|e| e.scale).collect();
        let predicted: Vec<f64> = traces.iter().zip(&scales).map(|(t, s)| t * s).collect();
        let k = l.top_k.max(1) as f64;
        let th_a: Vec<f64> = rho[li].iter().zip(&ua[li]).map(|(r, t)| r * t).collect();
        let th_b: Vec<f64> = rho[li].iter().zip(&ub[li]).map(|(r, t)| r * t).collect();
        // At init the unrouted term is s_i Tr(Σ_i U_iᵀ G_L U_i); dividing by s_i Tr(Σ_i)
        // leaves G_L's Rayleigh-like quotient on the slice (constant when isotropic).
        let aniso = |t: &[f64]| -> Option<f64> {
            spread(
                &t.iter()
                    .zip(&predicted)
                    .map(|(t, p)| t / p)
                    .collect::<Vec<_>>(),
            )
        };
        let (anisotropy_l, anisotropy_r) = (aniso(&ua[li]), aniso(&ub[li]));
        targets.push(ProbeTarget {
            module: l.module.clone(),
            shape: [l.m, l.n],
            predicted_spread: spread(&predicted).unwrap_or(f64::NAN),
            traces,
            scales,
            predicted,
            spread_a: spread(&ga[li]),
            spread_b: spread(&gb[li]),
            grad_a_sq: ga[li].clone(),
            grad_b_sq: gb[li].clone(),
            sample_spread_a: spread(&sa[li]),
            sample_spread_b: spread(&sb[li]),
            sample_a: sa[li].clone(),
            sample_b: sb[li].clone(),
            theorem_spread_a: spread(&th_a),
            theorem_spread_b: spread(&th_b),
            theorem_a: th_a,
            theorem_b: th_b,
            rho_w_spread: spread(&rho[li]),
            rho_w: rho[li].clone(),
            anisotropy_l,
            anisotropy_r,
            utilization: picks[li].iter().map(|c| c / (tokens as f64 * k)).collect(),
        });
    }
    let sa: Vec<Option<f64>> = targets.iter().map(|t| t.spread_a).collect();
    let sb: Vec<Option<f64>> = targets.iter().map(|t| t.spread_b).collect();
    let max = |v: &[Option<f64>]| -> Option<f64> {
        let xs: Option<Vec<f64>> = v.iter().copied().collect();
        xs.map(|x| x.into_iter().fold(f64::NEG_INFINITY, f64::max))
    };
    Ok(ProbeRun {
        scaling: if constant {
            "constant"
        } else {
            "trace-inverse"
        }
        .into(),
        batches,
        batch_size: bs,
        geomean_spread_a: geomean(&sa),
        geomean_spread_b: geomean(&sb),
        max_spread_a: max(&sa),
        max_spread_b: max(&sb),
        targets,
    })
}
