//! Training (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StepLog {
    pub step: usize,
    pub lr_adapter: f64,
    pub lr_head: f64,
    pub train_l1: f64,
    pub aux_loss: f64,
    pub grad_norm: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalLog {
    pub step: usize,
    pub heldout_l1: f64,
    pub heldout_aux: f64,
    /// Module → `f_i / k` on the held-out split.
    pub utilization: BTreeMap<String, Vec<f64>>,
    /// Module → skill/expert mutual information (bits) on the held-out split.
    pub skill_mi_bits: BTreeMap<String, f64>,
}

pub struct VariantRun {
    pub variant: Variant,
    pub alpha: f64,
    pub budget: ParamBudget,
    pub plans: Vec<LayerPlan>,
    pub sigma: Vec<Vec<f64>>,
    pub steps: Vec<StepLog>,
    pub evals: Vec<EvalLog>,
    /// Routing on the training split after the last step.
    pub final_train: Eval,
    pub model: Model,
    /// The model as built, before the first step (the initial factors, which a trained
    /// adapter directory keeps for the LoRA export).
    pub init_model: Model,
    pub seconds: f64,
}

impl VariantRun {
    pub fn final_heldout(&self) -> f64 {
        self.evals.last().map_or(f64::NAN, |e| e.heldout_l1)
    }
    pub fn best_heldout(&self) -> f64 {
        self.evals
            .iter()
            .map(|e| e.heldout_l1)
            .fold(f64::INFINITY, f64::min)
    }
}

/// Shuffled epochs over `len` samples (Fisher–Yates from one stream), `batch` at a
/// time; the same sequence for every variant.
pub struct Batches {
    rng: Rng,
    order: Vec<usize>,
    pos: usize,
    batch: usize,
}

impl Batches {
    pub fn new(seed: u64, len: usize, batch: usize) -> Batches {
        Batches {
            rng: Rng::for_tensor(seed, "train", "batches"),
            order: (0..len).collect(),
            pos: len,
            batch: batch.min(len).max(1),
        }
    }
    pub fn next_batch(&mut self) -> &[usize] {
        if self.pos + self.batch > self.order.len() {
            for i in (1..self.order.len()).rev() {
                let j = (self.rng.uniform() * (i + 1) as f64) as usize;
                self.order.swap(i, j.min(i));
            }
            self.pos = 0;
        }
        let s = self.pos;
        self.pos += self.batch;
        &self.order[s..s + self.batch]
    }
}

pub(super) fn gather(
    split: &Split,
    idx: &[usize],
    hidden: usize,
    outputs: usize,
) -> (Vec<f64>, Vec<f64>) {
    let mut x = Vec::with_capacity(idx.len() * hidden);
    let mut a = Vec::with_capacity(idx.len() * outputs);
    for &i in idx {
        x.extend_from_slice(&split.x[i * hidden..(i + 1) * hidden]);
        a.extend_from_slice(&split.actions[i * outputs..(i + 1) * outputs]);
    }
    (x, a)
}

pub(super) fn eval_log(step: usize, e: &Eval) -> EvalLog {
    EvalLog {
        step,
        heldout_l1: e.l1,
        heldout_aux: e.aux,
        utilization: e
            .routing
            .iter()
            .filter(|r| !r.utilization.is_empty())
            .map(|r| (r.module.clone(), r.utilization.clone()))
            .collect(),
        skill_mi_bits: e
            .routing
            .iter()
            .filter(|r| !r.utilization.is_empty())
            .map(|r| (r.module.clone(), r.skill_mi_bits))
            .collect(),
    }
}

/// Trains one variant and evaluates it on the held-out split every `eval_every`
/// steps (and at steps 0 and N).
pub fn train_variant(
    backbone: &Backbone,
    data: &Dataset,
    cfg: &TrainConfig,
    variant: Variant,
    head: &Head,
) -> Result<VariantRun> {
    let start = std::time::Instant::now();
    let vm = build_variant(backbone, variant, &cfg.shape, head, cfg.seed)?;
    let mut model = vm.model;
    let init_model = model.clone();
    let alpha = if variant == Variant::Alpha0 {
        0.0
    } else {
        cfg.alpha
    };
    let (hd, outs) = (data.hidden, data.spec.outputs());
    let mut opt = AdamW::new(vec![cfg.adapter, cfg.head]);
    let sched = Schedule {
        warmup: cfg.warmup_steps,
        total: cfg.steps,
    };
    let mut batches = Batches::new(cfg.seed, data.train.len, cfg.batch_size);
    let mut grads = model.zero_grads();
    let mut steps = Vec::with_capacity(cfg.steps);
    let mut evals = vec![eval_log(0, &evaluate(&model, &data.heldout, hd))];
    for step in 1..=cfg.steps {
        let idx = batches.next_batch().to_vec();
        let (x, a) = gather(&data.train, &idx, hd, outs);
        let t = idx.len();
        grads.zero();
        let fw = model.forward(&x, t);
        let (l1, dout) = l1_loss(&fw.out, &a);
        model.backward(&fw, &dout, alpha, &mut grads);
        let aux = fw.aux();
        drop(fw);
        let gt = grads.tensors();
        let norm = global_norm(&gt);
        if !(norm.is_finite() && l1.is_finite()) {
            return Err(Error::Numeric {
                tensor: format!("variant `{}`", variant.name()),
                reason: format!(
                    "training diverged at step {step} (loss {l1}, gradient norm {norm})"
                ),
            });
        }
        let factor = sched.factor(step);
        let (mut params, groups) = model.params_mut();
        opt.step(
            &mut params,
            &groups,
            &gt,
            factor,
            clip_factor(norm, cfg.clip_norm),
        );
        steps.push(StepLog {
            step,
            lr_adapter: cfg.adapter.lr * factor,
            lr_head: cfg.head.lr * factor,
            train_l1: l1,
            aux_loss: aux,
            grad_norm: norm,
        });
        if step % cfg.eval_every.max(1) == 0 || step == cfg.steps {
            evals.push(eval_log(step, &evaluate(&model, &data.heldout, hd)));
        }
    }
    let final_train = evaluate(&model, &data.train, hd);
    Ok(VariantRun {
        variant,
        alpha,
        budget: vm.budget,
        plans: vm.plans,
        sigma: vm.sigma,
        steps,
        evals,
        final_train,
        model,
        init_model,
        seconds: start.elapsed().as_secs_f64(),
    })
}
