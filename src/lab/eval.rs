//! Evaluation and routing statistics (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

/// Routing over a whole split, per layer.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LayerRouting {
    pub module: String,
    /// `f_i / k`: the share of top-k picks (sums to 1).
    pub utilization: Vec<f64>,
    /// `P_i`: the mean softmax probability (sums to 1).
    pub p_mean: Vec<f64>,
    /// The mean renormalized top-k weight `E_x[w_i(x)]` (sums to 1): what folding needs.
    pub w_mean: Vec<f64>,
    pub l_bal: f64,
    /// Per skill `c`, the share of its top-k picks that go to expert `i` (`[C][E]`).
    pub skill_utilization: Vec<Vec<f64>>,
    /// Mutual information (bits) between a sample's skill and the experts it picks:
    /// `Σ p(c,i) log₂(p(c,i) / (p(c) p(i)))` over top-k picks; 0 when routing ignores
    /// the skill, at most `log₂ C`.
    pub skill_mi_bits: f64,
}

/// Mutual information (bits) of a joint count table `[C][E]`.
pub(super) fn mutual_information(joint: &[Vec<f64>]) -> f64 {
    let total: f64 = joint.iter().flatten().sum();
    if total <= 0.0 {
        return 0.0;
    }
    let e = joint.first().map_or(0, Vec::len);
    let pc: Vec<f64> = joint
        .iter()
        .map(|r| r.iter().sum::<f64>() / total)
        .collect();
    let pi: Vec<f64> = (0..e)
        .map(|i| joint.iter().map(|r| r[i]).sum::<f64>() / total)
        .collect();
    let mut mi = 0.0;
    for (c, row) in joint.iter().enumerate() {
        for (i, &n) in row.iter().enumerate() {
            if n > 0.0 {
                let p = n / total;
                mi += p * (p / (pc[c] * pi[i])).log2();
            }
        }
    }
    mi.max(0.0)
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Eval {
    pub l1: f64,
    /// `Σ_layers L_bal` over the whole split.
    pub aux: f64,
    pub routing: Vec<LayerRouting>,
}

pub fn evaluate(model: &Model, split: &Split, hidden: usize) -> Eval {
    let layers: Vec<&GseLayer> = model.layers().collect();
    let mut counts: Vec<Vec<f64>> = layers
        .iter()
        .map(|l| vec![0.0; l.specialized.len()])
        .collect();
    let mut psum = counts.clone();
    let mut wsum = counts.clone();
    let skills = split.skill.iter().copied().max().map_or(0, |c| c + 1);
    let mut joint: Vec<Vec<Vec<f64>>> = counts
        .iter()
        .map(|c| vec![vec![0.0; c.len()]; skills])
        .collect();
    let mut l1sum = 0.0;
    let mut s = 0;
    while s < split.len {
        let e = (s + EVAL_BATCH).min(split.len);
        let t = e - s;
        let fw = model.forward(&split.x[s * hidden..e * hidden], t);
        let outs = fw.out.len() / t.max(1);
        let (l1, _) = l1_loss(&fw.out, &split.actions[s * outs..e * outs]);
        l1sum += l1 * t as f64;
        for (li, r) in fw.routings().enumerate() {
            for i in 0..r.experts {
                counts[li][i] += r.f[i] * t as f64;
                psum[li][i] += r.p_mean[i] * t as f64;
            }
            for (q, &i) in r.topk.iter().enumerate() {
                wsum[li][i] += r.weights[q];
                let sample = s + q / r.top_k.max(1);
                joint[li][split.skill[sample]][i] += 1.0;
            }
        }
        s = e;
    }
    let nn = split.len as f64;
    let mut aux = 0.0;
    let routing = layers
        .iter()
        .enumerate()
        .map(|(li, l)| {
            let ne = l.specialized.len();
            let k = l.top_k.max(1) as f64;
            let f: Vec<f64> = counts[li].iter().map(|c| c / nn).collect();
            let p: Vec<f64> = psum[li].iter().map(|c| c / nn).collect();
            let l_bal = if ne == 0 {
                0.0
            } else {
                ne as f64 * f.iter().zip(&p).map(|(a, b)| a * b).sum::<f64>()
            };
            aux += l_bal;
            LayerRouting {
                module: l.module.clone(),
                utilization: f.iter().map(|x| x / k).collect(),
                p_mean: p,
                w_mean: wsum[li].iter().map(|c| c / nn).collect(),
                l_bal,
                skill_mi_bits: mutual_information(&joint[li]),
                skill_utilization: joint[li]
                    .iter()
                    .filter(|_| ne > 0)
                    .map(|row| {
                        let t: f64 = row.iter().sum();
                        row.iter()
                            .map(|x| if t > 0.0 { x / t } else { 0.0 })
                            .collect()
                    })
                    .collect(),
            }
        })
        .collect();
    Eval {
        l1: l1sum / nn,
        aux,
        routing,
    }
}
