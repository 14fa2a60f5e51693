//! Logs (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

/// `train_log.json`: configuration, data set summary, and per variant its budget,
/// per-step training log, held-out evaluations and final routing.
pub fn log_json(cfg: &TrainConfig, model: &str, data: &Dataset, runs: &[VariantRun]) -> Value {
    json!({
        "schema": 1,
        "model": model,
        "config": cfg,
        "schedule": "linear warmup over warmup_steps, then cosine decay to 0 at the last step",
        "dataset": {
            "definition": "dataset.json",
            "frozen_model_train_l1": data.frozen_l1.0,
            "frozen_model_heldout_l1": data.frozen_l1.1,
            "mean_action_heldout_l1": data.mean_action_l1,
        },
        "variants": runs.iter().map(|r| json!({
            "name": r.variant.name(),
            "description": r.variant.description(),
            "alpha": r.alpha,
            "budget": r.budget,
            "layers": r.model.layers().zip(&r.plans).map(|(l, p)| json!({
                "module": l.module,
                "shape": [l.m, l.n],
                "generalized_ranks": p.gen_ranks,
                "specialized_ranks": p.spec_ranks,
                "top_k": l.top_k,
                "init": p.init,
            })).collect::<Vec<_>>(),
            "initial_heldout_l1": r.evals.first().map(|e| e.heldout_l1),
            "final_heldout_l1": r.final_heldout(),
            "best_heldout_l1": r.best_heldout(),
            "final_train_l1": r.final_train.l1,
            "steps": r.steps,
            "evals": r.evals,
            "final_train_routing": r.final_train.routing,
            "seconds": r.seconds,
        })).collect::<Vec<_>>(),
    })
}

pub(super) fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.9e}")
    } else {
        String::new()
    }
}

/// `train_log.csv`: `variant,step,lr_adapter,lr_head,train_l1,aux_loss,grad_norm,heldout_l1`;
/// step 0 carries only the held-out L1 at init, held-out cells are empty between evaluations.
pub fn log_csv(runs: &[VariantRun]) -> String {
    let mut s =
        String::from("variant,step,lr_adapter,lr_head,train_l1,aux_loss,grad_norm,heldout_l1\n");
    for r in runs {
        let ho: BTreeMap<usize, f64> = r.evals.iter().map(|e| (e.step, e.heldout_l1)).collect();
        if let Some(h) = ho.get(&0) {
            s += &format!("{},0,,,,,,{}\n", r.variant.name(), num(*h));
        }
        for st in &r.steps {
            s += &format!(
                "{},{},{},{},{},{},{},{}\n",
                r.variant.name(),
                st.step,
                num(st.lr_adapter),
                num(st.lr_head),
                num(st.train_l1),
                num(st.aux_loss),
                num(st.grad_norm),
                ho.get(&st.step).map(|h| num(*h)).unwrap_or_default()
            );
        }
    }
    s
}

/// `curves.svg`: training L1 (mean over each evaluation interval) and held-out L1.
pub fn plot_svg(runs: &[VariantRun], data: &Dataset) -> String {
    use crate::lab::plot::{render, Panel, Series};
    let train = runs
        .iter()
        .map(|r| {
            let mut pts = Vec::new();
            let mut prev = 0;
            for e in r.evals.iter().skip(1) {
                let win: Vec<f64> = r.steps[prev..e.step].iter().map(|s| s.train_l1).collect();
                if !win.is_empty() {
                    pts.push((e.step as f64, win.iter().sum::<f64>() / win.len() as f64));
                }
                prev = e.step;
            }
            Series {
                name: r.variant.name().into(),
                points: pts,
            }
        })
        .collect();
    let mut held: Vec<Series> = runs
        .iter()
        .map(|r| Series {
            name: r.variant.name().into(),
            points: r
                .evals
                .iter()
                .map(|e| (e.step as f64, e.heldout_l1))
                .collect(),
        })
        .collect();
    if let Some(last) = runs.iter().map(|r| r.steps.len()).max() {
        held.push(Series {
            name: "frozen model (no adaptation)".into(),
            points: vec![(0.0, data.frozen_l1.1), (last as f64, data.frozen_l1.1)],
        });
    }
    render(
        "gse train: multi-skill control, equal trainable budget",
        &[
            Panel {
                title: "training L1 (mean over each evaluation interval)".into(),
                x_label: "step".into(),
                y_label: "L1".into(),
                log_y: true,
                series: train,
            },
            Panel {
                title: "held-out L1".into(),
                x_label: "step".into(),
                y_label: "L1".into(),
                log_y: true,
                series: held,
            },
        ],
    )
}
