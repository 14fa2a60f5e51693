//! Optimization: AdamW with parameter groups, linear warmup + cosine schedule, and
//! gradient clipping by global norm.
//!
//! AdamW (Loshchilov & Hutter, decoupled weight decay, PyTorch's update order): for
//! step `t ≥ 1`, gradient `g` (already clipped), group learning rate `η` and weight
//! decay `λ`:
//!
//! ```text
//! θ ← θ · (1 − η λ)
//! m ← β1 m + (1 − β1) g,   v ← β2 v + (1 − β2) g²
//! θ ← θ − η · (m / (1 − β1ᵗ)) / (√(v / (1 − β2ᵗ)) + ε)
//! ```
//!
//! Schedule: `η_t = η · factor(t)` with `factor(t) = t / w` for `t ≤ w` (linear
//! warmup over `w` steps) and `½ (1 + cos(π (t − w) / (N − w)))` after it (cosine
//! decay to 0 at the last step `N`). Clipping: `c = min(1, max_norm / ‖g‖₂)` with
//! `‖g‖₂` over every tensor of every group, summed in a fixed order.

/// Learning rate and weight decay of one parameter group.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct GroupSettings {
    pub lr: f64,
    pub weight_decay: f64,
}

/// AdamW state over a fixed list of tensors, each in one group.
#[derive(Clone, Debug)]
pub struct AdamW {
    pub groups: Vec<GroupSettings>,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    step: u64,
    m: Vec<Vec<f64>>,
    v: Vec<Vec<f64>>,
}

impl AdamW {
    /// PyTorch's defaults: β = (0.9, 0.999), ε = 1e-8.
    pub fn new(groups: Vec<GroupSettings>) -> AdamW {
        AdamW {
            groups,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            m: Vec::new(),
            v: Vec::new(),
        }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// One update. `params[i]` belongs to group `group_of[i]`; `grads[i]` is its
    /// gradient, multiplied by `grad_scale` (the clipping factor) before use; every
    /// group's learning rate is multiplied by `lr_factor` (the schedule).
    pub fn step(
        &mut self,
        params: &mut [&mut [f64]],
        group_of: &[usize],
        grads: &[&[f64]],
        lr_factor: f64,
        grad_scale: f64,
    ) {
        assert_eq!(params.len(), grads.len(), "one gradient per tensor");
        assert_eq!(params.len(), group_of.len(), "one group per tensor");
        if self.m.is_empty() {
            self.m = params.iter().map(|p| vec![0.0; p.len()]).collect();
            self.v = self.m.clone();
        }
        assert_eq!(self.m.len(), params.len(), "the tensor list changed");
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        for (i, p) in params.iter_mut().enumerate() {
            let gs = self.groups[group_of[i]];
            let lr = gs.lr * lr_factor;
            let (m, v, g) = (&mut self.m[i], &mut self.v[i], grads[i]);
            assert_eq!(p.len(), g.len(), "gradient {i} has the wrong length");
            for j in 0..p.len() {
                let gj = g[j] * grad_scale;
                p[j] *= 1.0 - lr * gs.weight_decay;
                m[j] = self.beta1 * m[j] + (1.0 - self.beta1) * gj;
                v[j] = self.beta2 * v[j] + (1.0 - self.beta2) * gj * gj;
                let mh = m[j] / bc1;
                let vh = v[j] / bc2;
                p[j] -= lr * mh / (vh.sqrt() + self.eps);
            }
        }
    }
}

/// Linear warmup over `warmup` steps, then cosine decay to 0 at step `total`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Schedule {
    pub warmup: usize,
    pub total: usize,
}

impl Schedule {
    /// The learning-rate multiplier of step `t` (1-based).
    pub fn factor(&self, t: usize) -> f64 {
        if self.warmup > 0 && t <= self.warmup {
            return t as f64 / self.warmup as f64;
        }
        let span = self.total.saturating_sub(self.warmup);
        if span == 0 {
            return 1.0;
        }
        let progress = (t - self.warmup) as f64 / span as f64;
        0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
    }
}

/// `‖g‖₂` over all tensors, summed tensor by tensor in the given order.
pub fn global_norm(grads: &[&[f64]]) -> f64 {
    grads
        .iter()
        .map(|g| g.iter().map(|x| x * x).sum::<f64>())
        .sum::<f64>()
        .sqrt()
}

/// The factor that clips a gradient of norm `norm` to at most `max_norm` (1 when
/// already within it, or when clipping is off: `max_norm` not positive).
pub fn clip_factor(norm: f64, max_norm: f64) -> f64 {
    if max_norm > 0.0 && norm > max_norm {
        max_norm / norm
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_values() {
        let s = Schedule {
            warmup: 4,
            total: 12,
        };
        // Warmup: 1/4, 2/4, 3/4, 1.
        assert_eq!(s.factor(1), 0.25);
        assert_eq!(s.factor(4), 1.0);
        // Halfway through the decay (t = 8 of 4..12): ½(1 + cos(π/2)) = ½.
        assert!((s.factor(8) - 0.5).abs() < 1e-15);
        // t = 6: ½(1 + cos(π/4)) = ½ + √2/4.
        assert!((s.factor(6) - (0.5 + 2f64.sqrt() / 4.0)).abs() < 1e-15);
        assert!(s.factor(12).abs() < 1e-15);
    }

    #[test]
    fn clipping_by_global_norm() {
        // ‖(3, 4) ∪ (12)‖ = 13.
        let a = [3.0, 4.0];
        let b = [12.0];
        let n = global_norm(&[&a, &b]);
        assert_eq!(n, 13.0);
        assert_eq!(clip_factor(n, 1.0), 1.0 / 13.0);
        assert_eq!(clip_factor(n, 20.0), 1.0);
        assert_eq!(clip_factor(n, 0.0), 1.0);
    }

    #[test]
    fn adamw_first_steps_by_hand() {
        // Group 0: lr 0.1, wd 0.5; group 1: lr 0.01, wd 0.
        let mut opt = AdamW::new(vec![
            GroupSettings {
                lr: 0.1,
                weight_decay: 0.5,
            },
            GroupSettings {
                lr: 0.01,
                weight_decay: 0.0,
            },
        ]);
        let mut p0 = vec![1.0, -2.0];
        let mut p1 = vec![3.0];
        let g0 = [0.5, -4.0];
        let g1 = [2.0];
        {
            let mut params: Vec<&mut [f64]> = vec![&mut p0, &mut p1];
            opt.step(&mut params, &[0, 1], &[&g0, &g1], 1.0, 1.0);
        }
        // Step 1: m̂ = g, v̂ = g², so the Adam step is lr · g / (|g| + ε) ≈ lr · sign(g).
        let eps = 1e-8;
        let want0 = [
            1.0 * (1.0 - 0.05) - 0.1 * 0.5 / (0.5 + eps),
            -2.0 * (1.0 - 0.05) - 0.1 * (-4.0) / (4.0 + eps),
        ];
        assert!((p0[0] - want0[0]).abs() < 1e-15 && (p0[1] - want0[1]).abs() < 1e-15);
        assert!((p1[0] - (3.0 - 0.01 * 2.0 / (2.0 + eps))).abs() < 1e-15);
        // Step 2 on group 1 with gradient 1, lr factor ½, grad scale 2 (so g = 2 again):
        // m = 0.9·0.2 + 0.1·2 = 0.38 → m̂ = 0.38/0.19 = 2; v = 0.999·0.004 + 0.001·4 →
        // v̂ = 4 · (0.999·0.001 + 0.001)/(1 − 0.999²) = 4; step = 0.005 · 2/(2 + ε).
        let before = p1[0];
        let g1 = [1.0];
        let g0 = [0.0, 0.0];
        {
            let mut params: Vec<&mut [f64]> = vec![&mut p0, &mut p1];
            opt.step(&mut params, &[0, 1], &[&g0, &g1], 0.5, 2.0);
        }
        assert!((p1[0] - (before - 0.005 * 2.0 / (2.0 + eps))).abs() < 1e-14);
        assert_eq!(opt.steps(), 2);
    }
}
