//! The GSE linear layer: batched forward, top-k routing, load-balancing loss and
//! the analytic backward of every trainable tensor, in f64.
//!
//! Shapes (row-major): a batch `X` is `[T, n]`, the output `Y` is `[T, m]`; the
//! frozen backbone `W̃0` is `[m, n]` (`nn.Linear` order, out × in), expert `e` holds
//! `A_e [r_e, n]`, `B_e [m, r_e]` and a scale `s_e`; the router `W_z` is `[E, n]`.
//! With `G` generalized and `E` specialized experts (gse-math.md):
//!
//! ```text
//! z_t = W_z x_t,  p_t = softmax(z_t),  Ω_t = the k largest z_t (ties: lower index)
//! w_ti = exp(z_ti) / Σ_{j∈Ω_t} exp(z_tj)  for i ∈ Ω_t, else 0
//! y_t = W̃0 x_t + (1/G) Σ_j s_j B_j (A_j x_t) + Σ_{i∈Ω_t} w_ti s_i B_i (A_i x_t) (+ bias)
//! f_i = #{t : i ∈ Ω_t} / T (so Σ f_i = k),  P_i = (1/T) Σ_t p_ti,  L_bal = E Σ_i f_i P_i
//! ```
//!
//! No dense per-expert weight is ever formed: `A` is applied first (`[T, r]`), then
//! `B`. Ranks may differ between experts (the budget-matched baselines of
//! `crate::lab` need that); a layer read from a gse adapter has the format's
//! uniform ranks. Selection compares logits, which orders the experts exactly as
//! the probabilities do (softmax is strictly increasing).
//!
//! Backward (`g = ∂L/∂y`, `c = ∂L/∂L_bal`): with `u = A x`, `v = Bᵀ g`, expert `e`
//! of mixing weight `ω` (`1/G`, or `w_ti`) gets `∂B += ω s g uᵀ`, `∂A += ω s v xᵀ`,
//! `∂x += ω s Aᵀ v`; the renormalized weights give `∂w_ti = s_i vᵀu` and, over
//! `Ω_t`, `∂z_tj = w_tj (∂w_tj − Σ_{i∈Ω_t} w_ti ∂w_ti)`; the load-balancing loss
//! (f held constant, as top-k counts have no gradient) gives `∂P_i = c E f_i`, hence
//! `∂z_tj += p_tj (q_j − Σ_i p_ti q_i)` with `q_i = c E f_i / T`; finally
//! `∂W_z += ∂Zᵀ X` and `∂X += ∂Z W_z`. `W̃0` and the bias are frozen. Every sum runs
//! in a fixed order, so results do not depend on threads.

// Index loops below mirror the formulas (several arrays share one index).
#![allow(clippy::needless_range_loop)]

use crate::error::{Error, Result};
use crate::gse::adapter::Adapter;
use crate::io::checkpoint::Checkpoint;

/// One low-rank expert: `s · B · A`.
#[derive(Clone, Debug, PartialEq)]
pub struct Expert {
    pub rank: usize,
    /// `[rank, n]`.
    pub a: Vec<f64>,
    /// `[m, rank]`.
    pub b: Vec<f64>,
    pub scale: f64,
}

/// A GSE linear layer over one target.
#[derive(Clone, Debug)]
pub struct GseLayer {
    /// Module path `P` (the weight is `P.weight`).
    pub module: String,
    pub m: usize,
    pub n: usize,
    /// Frozen `W̃0`, `[m, n]`.
    pub base: Vec<f64>,
    /// Frozen bias `[m]`, when the base module has one.
    pub bias: Option<Vec<f64>>,
    /// Always-on experts, averaged with weight `1/G`.
    pub generalized: Vec<Expert>,
    /// Routed experts.
    pub specialized: Vec<Expert>,
    /// `W_z`, `[E, n]` (empty when `E = 0`).
    pub router: Vec<f64>,
    /// Specialized experts per token (0 when `E = 0`).
    pub top_k: usize,
}

/// Routing of one batch.
#[derive(Clone, Debug, PartialEq)]
pub struct Routing {
    pub tokens: usize,
    pub experts: usize,
    pub top_k: usize,
    /// `p = softmax(z)`, `[T, E]`.
    pub probs: Vec<f64>,
    /// `Ω_t` in decreasing order of probability (lower index first on ties), `[T, k]`.
    pub topk: Vec<usize>,
    /// Renormalized `w_ti` in the order of `topk`, `[T, k]`.
    pub weights: Vec<f64>,
    /// `f_i`, `[E]` (sums to k).
    pub f: Vec<f64>,
    /// `P_i`, `[E]` (sums to 1).
    pub p_mean: Vec<f64>,
    /// `E · Σ f_i P_i` (0 when `E = 0`).
    pub l_bal: f64,
}

/// What the backward pass needs from the forward pass.
#[derive(Clone, Debug)]
pub struct Cache {
    x: Vec<f64>,
    tokens: usize,
    /// `X Aᵀ` per generalized expert, `[T, r]`.
    gen_u: Vec<Vec<f64>>,
    /// `X Aᵀ` per specialized expert, `[T, r]`.
    spec_u: Vec<Vec<f64>>,
    pub routing: Routing,
}

/// Batch means of Theorem 1's per-sample terms ([`GseLayer::per_sample_terms`]),
/// one entry per specialized expert.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleTerms {
    /// `mean_t w_ti² s_i² ‖B_iᵀ ∂y_t‖² ‖x_t‖²`: the mean per-sample `‖g_Aⁱ‖²`.
    pub routed_a: Vec<f64>,
    /// `mean_t w_ti² s_i² ‖∂y_t‖² ‖A_i x_t‖²`: the mean per-sample `‖g_Bⁱ‖²`.
    pub routed_b: Vec<f64>,
    /// `mean_t s_i² ‖B_iᵀ ∂y_t‖² ‖x_t‖² = s_i Tr(Σ_i U_iᵀ G_L U_i)` at init, with
    /// `G_L = mean_t ‖x_t‖² ∂y_t ∂y_tᵀ`.
    pub unrouted_a: Vec<f64>,
    /// `mean_t s_i² ‖∂y_t‖² ‖A_i x_t‖² = s_i Tr(Σ_i V_iᵀ G_R V_i)` at init, with
    /// `G_R = mean_t ‖∂y_t‖² x_t x_tᵀ`.
    pub unrouted_b: Vec<f64>,
    /// `mean_t w_ti²` (`ρ_w` of the theorem).
    pub w_sq: Vec<f64>,
}

/// Gradient of one expert's factors.
#[derive(Clone, Debug, PartialEq)]
pub struct ExpertGrad {
    pub a: Vec<f64>,
    pub b: Vec<f64>,
}

/// Gradients of every trainable tensor of a layer (accumulated by [`GseLayer::backward`]).
#[derive(Clone, Debug, PartialEq)]
pub struct LayerGrads {
    pub generalized: Vec<ExpertGrad>,
    pub specialized: Vec<ExpertGrad>,
    pub router: Vec<f64>,
}

impl LayerGrads {
    /// Every gradient tensor, in the order of [`GseLayer::params_mut`].
    pub fn tensors(&self) -> Vec<&[f64]> {
        let mut out: Vec<&[f64]> = Vec::new();
        for g in self.generalized.iter().chain(&self.specialized) {
            out.push(&g.a);
            out.push(&g.b);
        }
        if !self.router.is_empty() {
            out.push(&self.router);
        }
        out
    }

    pub fn zero(&mut self) {
        for g in self.generalized.iter_mut().chain(&mut self.specialized) {
            g.a.iter_mut().for_each(|x| *x = 0.0);
            g.b.iter_mut().for_each(|x| *x = 0.0);
        }
        self.router.iter_mut().for_each(|x| *x = 0.0);
    }
}

impl GseLayer {
    pub fn num_generalized(&self) -> usize {
        self.generalized.len()
    }

    pub fn num_specialized(&self) -> usize {
        self.specialized.len()
    }

    /// Trainable parameters: `Σ_e r_e (m + n)` plus the router `E · n`.
    pub fn trainable_params(&self) -> u64 {
        let ranks: usize = self
            .generalized
            .iter()
            .chain(&self.specialized)
            .map(|e| e.rank)
            .sum();
        (ranks * (self.m + self.n) + self.router.len()) as u64
    }

    /// Zeroed gradients of the right shapes.
    pub fn zero_grads(&self) -> LayerGrads {
        let g = |e: &Expert| ExpertGrad {
            a: vec![0.0; e.a.len()],
            b: vec![0.0; e.b.len()],
        };
        LayerGrads {
            generalized: self.generalized.iter().map(g).collect(),
            specialized: self.specialized.iter().map(g).collect(),
            router: vec![0.0; self.router.len()],
        }
    }

    /// Every trainable tensor: `(A, B)` of each generalized, then each specialized
    /// expert, then the router (when there is one).
    pub fn params_mut(&mut self) -> Vec<&mut [f64]> {
        let mut out: Vec<&mut [f64]> = Vec::new();
        for e in self.generalized.iter_mut().chain(&mut self.specialized) {
            out.push(&mut e.a);
            out.push(&mut e.b);
        }
        if !self.router.is_empty() {
            out.push(&mut self.router);
        }
        out
    }

    /// Routing of a batch `x` `[T, n]` (softmax, top-k, renormalized weights, f, P, L_bal).
    pub fn route(&self, x: &[f64], tokens: usize) -> Routing {
        let (e, k, n) = (self.specialized.len(), self.top_k, self.n);
        let mut logits = vec![0.0; tokens * e];
        if e > 0 {
            matmul_xwt(x, &self.router, tokens, n, e, &mut logits);
        }
        route_logits(&logits, tokens, e, k)
    }

    /// Forward pass of a batch `x` `[T, n]`; returns `y` `[T, m]` and the cache.
    pub fn forward(&self, x: &[f64], tokens: usize) -> (Vec<f64>, Cache) {
        let (m, n) = (self.m, self.n);
        assert_eq!(
            x.len(),
            tokens * n,
            "input of `{}` is not [T, n]",
            self.module
        );
        let mut y = vec![0.0; tokens * m];
        matmul_xwt(x, &self.base, tokens, n, m, &mut y);
        if let Some(b) = &self.bias {
            for row in y.chunks_exact_mut(m) {
                row.iter_mut().zip(b).for_each(|(o, b)| *o += b);
            }
        }
        let g = self.generalized.len();
        let mut gen_u = Vec::with_capacity(g);
        for ex in &self.generalized {
            let u = expert_in(x, ex, tokens, n);
            let w = ex.scale / g as f64;
            for t in 0..tokens {
                add_bu(
                    &mut y[t * m..(t + 1) * m],
                    ex,
                    &u[t * ex.rank..(t + 1) * ex.rank],
                    w,
                );
            }
            gen_u.push(u);
        }
        let routing = self.route(x, tokens);
        let spec_u: Vec<Vec<f64>> = self
            .specialized
            .iter()
            .map(|ex| expert_in(x, ex, tokens, n))
            .collect();
        let k = routing.top_k;
        for t in 0..tokens {
            for q in 0..k {
                let i = routing.topk[t * k + q];
                let ex = &self.specialized[i];
                let w = routing.weights[t * k + q] * ex.scale;
                let u = &spec_u[i][t * ex.rank..(t + 1) * ex.rank];
                add_bu(&mut y[t * m..(t + 1) * m], ex, u, w);
            }
        }
        (
            y,
            Cache {
                x: x.to_vec(),
                tokens,
                gen_u,
                spec_u,
                routing,
            },
        )
    }

    /// Backward pass: accumulates `∂L/∂θ` into `grads` for `∂L/∂y = dy` `[T, m]` and
    /// `∂L/∂L_bal = bal_coef`, and returns `∂L/∂x` `[T, n]`.
    pub fn backward(
        &self,
        cache: &Cache,
        dy: &[f64],
        bal_coef: f64,
        grads: &mut LayerGrads,
    ) -> Vec<f64> {
        let (m, n, tokens) = (self.m, self.n, cache.tokens);
        assert_eq!(
            dy.len(),
            tokens * m,
            "gradient of `{}` is not [T, m]",
            self.module
        );
        let x = &cache.x;
        let mut dx = vec![0.0; tokens * n];
        matmul_acc_dyw(dy, &self.base, tokens, m, n, &mut dx);

        let g = self.generalized.len();
        for (j, ex) in self.generalized.iter().enumerate() {
            let w = ex.scale / g as f64;
            let u = &cache.gen_u[j];
            let gr = &mut grads.generalized[j];
            let r = ex.rank;
            let mut v = vec![0.0; r];
            for t in 0..tokens {
                let dyt = &dy[t * m..(t + 1) * m];
                expert_back(
                    ex,
                    gr,
                    dyt,
                    &u[t * r..(t + 1) * r],
                    &x[t * n..(t + 1) * n],
                    w,
                    &mut v,
                    &mut dx[t * n..(t + 1) * n],
                );
            }
        }

        let routing = &cache.routing;
        let (e, k) = (routing.experts, routing.top_k);
        if e == 0 {
            return dx;
        }
        let mut dz = vec![0.0; tokens * e];
        let mut dw = vec![0.0; k];
        let mut v = Vec::new();
        for t in 0..tokens {
            let dyt = &dy[t * m..(t + 1) * m];
            let xt = &x[t * n..(t + 1) * n];
            for q in 0..k {
                let i = routing.topk[t * k + q];
                let ex = &self.specialized[i];
                let r = ex.rank;
                v.resize(r, 0.0);
                let u = &cache.spec_u[i][t * r..(t + 1) * r];
                let wt = routing.weights[t * k + q];
                expert_back(
                    ex,
                    &mut grads.specialized[i],
                    dyt,
                    u,
                    xt,
                    wt * ex.scale,
                    &mut v,
                    &mut dx[t * n..(t + 1) * n],
                );
                // ∂w = s vᵀu (v = Bᵀ g is left in `v` by expert_back).
                dw[q] = ex.scale * dot(&v, u);
            }
            let wsum: f64 = (0..k).map(|q| routing.weights[t * k + q] * dw[q]).sum();
            for q in 0..k {
                let i = routing.topk[t * k + q];
                dz[t * e + i] += routing.weights[t * k + q] * (dw[q] - wsum);
            }
        }
        if bal_coef != 0.0 {
            let qv: Vec<f64> = routing
                .f
                .iter()
                .map(|f| bal_coef * e as f64 * f / tokens as f64)
                .collect();
            for t in 0..tokens {
                let p = &routing.probs[t * e..(t + 1) * e];
                let mean: f64 = p.iter().zip(&qv).map(|(p, q)| p * q).sum();
                for i in 0..e {
                    dz[t * e + i] += p[i] * (qv[i] - mean);
                }
            }
        }
        matmul_acc_dytx(&dz, x, tokens, e, n, &mut grads.router);
        matmul_acc_dyw(&dz, &self.router, tokens, e, n, &mut dx);
        dx
    }

    /// Theorem 1's per-sample terms for a batch. Token `t`'s weight gradient is
    /// `g_t = ∂L/∂y_t x_tᵀ`, so expert `i`'s per-sample gradients are
    /// `g_A = w_ti s_i B_iᵀ g_t` and `g_B = w_ti s_i g_t A_iᵀ`, of squared norms
    /// `w_ti² s_i² ‖B_iᵀ ∂y_t‖² ‖x_t‖²` and `w_ti² s_i² ‖∂y_t‖² ‖A_i x_t‖²`. Returns the
    /// batch means of those (routed), of the same without `w_ti²` (all tokens), and of
    /// `w_ti²`.
    pub fn per_sample_terms(&self, cache: &Cache, dy: &[f64]) -> SampleTerms {
        let (m, n, tokens) = (self.m, self.n, cache.tokens);
        let e = self.specialized.len();
        let mut out = SampleTerms {
            routed_a: vec![0.0; e],
            routed_b: vec![0.0; e],
            unrouted_a: vec![0.0; e],
            unrouted_b: vec![0.0; e],
            w_sq: vec![0.0; e],
        };
        let ro = &cache.routing;
        let inv_t = 1.0 / tokens.max(1) as f64;
        let mut wt = vec![0.0; e];
        let mut v = Vec::new();
        for t in 0..tokens {
            let g = &dy[t * m..(t + 1) * m];
            let x = &cache.x[t * n..(t + 1) * n];
            let (g2, x2) = (dot(g, g), dot(x, x));
            wt.iter_mut().for_each(|w| *w = 0.0);
            for q in 0..ro.top_k {
                wt[ro.topk[t * ro.top_k + q]] = ro.weights[t * ro.top_k + q];
            }
            for (i, ex) in self.specialized.iter().enumerate() {
                let r = ex.rank;
                v.clear();
                v.resize(r, 0.0);
                for (gi, brow) in g.iter().zip(ex.b.chunks_exact(r)) {
                    axpy(*gi, brow, &mut v);
                }
                let u = &cache.spec_u[i][t * r..(t + 1) * r];
                let s2 = ex.scale * ex.scale;
                let ta = s2 * dot(&v, &v) * x2;
                let tb = s2 * g2 * dot(u, u);
                let w2 = wt[i] * wt[i];
                out.unrouted_a[i] += ta * inv_t;
                out.unrouted_b[i] += tb * inv_t;
                out.routed_a[i] += w2 * ta * inv_t;
                out.routed_b[i] += w2 * tb * inv_t;
                out.w_sq[i] += w2 * inv_t;
            }
        }
        out
    }

    /// The layer of target `module` of an adapter directory: `W̃0` (and the bias, when
    /// present) from `base`, the experts and router from the adapter.
    pub fn from_adapter(adapter: &Adapter, base: &Checkpoint, module: &str) -> Result<GseLayer> {
        let cfg = &adapter.config;
        let wname = format!("{module}.weight");
        let wt = base.require(&wname)?;
        if wt.shape.len() != 2 {
            return Err(Error::Shape {
                tensor: wname,
                path: base.shard_path(wt).to_path_buf(),
                expected: vec![0, 0],
                got: wt.shape.clone(),
            });
        }
        let (m, n) = (wt.shape[0], wt.shape[1]);
        let w0 = base.read_f32_finite(wt)?;
        let bias = match base.get(&format!("{module}.bias")) {
            Some(bt) => {
                if bt.shape != [m] {
                    return Err(Error::Shape {
                        tensor: bt.name.clone(),
                        path: base.shard_path(bt).to_path_buf(),
                        expected: vec![m],
                        got: bt.shape.clone(),
                    });
                }
                Some(widen(&base.read_f32_finite(bt)?))
            }
            None => None,
        };
        let fac = adapter.factors(module, m, n)?;
        let all = fac
            .gen_a
            .iter()
            .chain(&fac.gen_b)
            .chain(&fac.spec_a)
            .chain(&fac.spec_b)
            .chain(&fac.router)
            .chain(&fac.scaling);
        if all.clone().any(|x| !x.is_finite()) {
            return Err(Error::Numeric {
                tensor: format!("{module}.gse.*"),
                reason: format!(
                    "a non-finite value in the adapter `{}`",
                    adapter.tensors.display_path().display()
                ),
            });
        }
        let g = cfg.num_generalized_experts;
        let expert = |e: usize, rank: usize| {
            let (a, b, s) = fac.expert(cfg, e);
            Expert {
                rank,
                a: widen(a),
                b: widen(b),
                scale: s as f64,
            }
        };
        Ok(GseLayer {
            module: module.to_string(),
            m,
            n,
            base: widen(&w0),
            bias,
            generalized: (0..g).map(|e| expert(e, cfg.generalized_rank)).collect(),
            specialized: (0..cfg.num_specialized_experts)
                .map(|i| expert(g + i, cfg.specialized_rank))
                .collect(),
            router: widen(&fac.router),
            top_k: cfg.top_k,
        })
    }
}

fn widen(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// `u = X Aᵀ`, `[T, r]`.
fn expert_in(x: &[f64], ex: &Expert, tokens: usize, n: usize) -> Vec<f64> {
    let mut u = vec![0.0; tokens * ex.rank];
    matmul_xwt(x, &ex.a, tokens, n, ex.rank, &mut u);
    u
}

/// `y += w · B u` for one token.
fn add_bu(y: &mut [f64], ex: &Expert, u: &[f64], w: f64) {
    let r = ex.rank;
    for (yi, brow) in y.iter_mut().zip(ex.b.chunks_exact(r)) {
        *yi += w * dot(brow, u);
    }
}

/// One token's backward through `w · s · B A x` (`ws` = the product): accumulates
/// `∂B`, `∂A`, `∂x`, and leaves `v = Bᵀ g` in `v`.
#[allow(clippy::too_many_arguments)]
fn expert_back(
    ex: &Expert,
    gr: &mut ExpertGrad,
    g: &[f64],
    u: &[f64],
    x: &[f64],
    ws: f64,
    v: &mut [f64],
    dx: &mut [f64],
) {
    let r = ex.rank;
    v.iter_mut().for_each(|x| *x = 0.0);
    for ((gi, brow), dbrow) in g
        .iter()
        .zip(ex.b.chunks_exact(r))
        .zip(gr.b.chunks_exact_mut(r))
    {
        for c in 0..r {
            v[c] += gi * brow[c];
            dbrow[c] += ws * gi * u[c];
        }
    }
    let n = x.len();
    for c in 0..r {
        let f = ws * v[c];
        axpy(f, x, &mut gr.a[c * n..(c + 1) * n]);
        axpy(f, &ex.a[c * n..(c + 1) * n], dx);
    }
}

/// Softmax, top-k and the load-balancing statistics from logits `[T, E]`.
pub fn route_logits(logits: &[f64], tokens: usize, e: usize, k: usize) -> Routing {
    let mut probs = vec![0.0; tokens * e];
    let mut topk = vec![0usize; tokens * k];
    let mut weights = vec![0.0; tokens * k];
    let mut f = vec![0.0; e];
    let mut p_mean = vec![0.0; e];
    let mut order: Vec<usize> = (0..e).collect();
    for t in 0..tokens {
        let z = &logits[t * e..(t + 1) * e];
        let zmax = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let p = &mut probs[t * e..(t + 1) * e];
        let mut sum = 0.0;
        for (pi, zi) in p.iter_mut().zip(z) {
            *pi = (zi - zmax).exp();
            sum += *pi;
        }
        p.iter_mut().for_each(|x| *x /= sum);
        // Decreasing logit, then increasing index: a total order, so ties are deterministic.
        for (i, o) in order.iter_mut().enumerate() {
            *o = i;
        }
        order.sort_by(|&a, &b| z[b].total_cmp(&z[a]).then(a.cmp(&b)));
        let sel = &order[..k];
        let top = sel.iter().map(|&i| z[i]).fold(f64::NEG_INFINITY, f64::max);
        let ex: Vec<f64> = sel.iter().map(|&i| (z[i] - top).exp()).collect();
        let den: f64 = ex.iter().sum();
        for (q, &i) in sel.iter().enumerate() {
            topk[t * k + q] = i;
            weights[t * k + q] = ex[q] / den;
            f[i] += 1.0;
        }
        for (pm, pi) in p_mean.iter_mut().zip(p.iter()) {
            *pm += pi;
        }
    }
    if tokens > 0 {
        f.iter_mut().for_each(|x| *x /= tokens as f64);
        p_mean.iter_mut().for_each(|x| *x /= tokens as f64);
    }
    let l_bal = if e == 0 {
        0.0
    } else {
        e as f64 * f.iter().zip(&p_mean).map(|(a, b)| a * b).sum::<f64>()
    };
    Routing {
        tokens,
        experts: e,
        top_k: k,
        probs,
        topk,
        weights,
        f,
        p_mean,
        l_bal,
    }
}

// ---------------------------------------------------------------------------
// Dense kernels (row-major, f64, fixed summation order).

/// `Σ a_i b_i` with eight interleaved partial sums (combined in a fixed order).
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0.0f64; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail
}

/// `y += a · x`.
pub fn axpy(a: f64, x: &[f64], y: &mut [f64]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}

/// `out [T, m] = x [T, n] · wᵀ` with `w` `[m, n]`.
pub fn matmul_xwt(x: &[f64], w: &[f64], tokens: usize, n: usize, m: usize, out: &mut [f64]) {
    debug_assert_eq!(x.len(), tokens * n);
    debug_assert_eq!(w.len(), m * n);
    for t in 0..tokens {
        let xt = &x[t * n..(t + 1) * n];
        for (o, wi) in out[t * m..(t + 1) * m]
            .iter_mut()
            .zip(w.chunks_exact(n.max(1)))
        {
            *o = dot(xt, wi);
        }
    }
}

/// `out [T, n] += dy [T, m] · w [m, n]`.
pub fn matmul_acc_dyw(dy: &[f64], w: &[f64], tokens: usize, m: usize, n: usize, out: &mut [f64]) {
    for t in 0..tokens {
        let o = &mut out[t * n..(t + 1) * n];
        for (i, &g) in dy[t * m..(t + 1) * m].iter().enumerate() {
            if g != 0.0 {
                axpy(g, &w[i * n..(i + 1) * n], o);
            }
        }
    }
}

/// `out [m, n] += dyᵀ · x` with `dy` `[T, m]`, `x` `[T, n]`.
pub fn matmul_acc_dytx(dy: &[f64], x: &[f64], tokens: usize, m: usize, n: usize, out: &mut [f64]) {
    for t in 0..tokens {
        let xt = &x[t * n..(t + 1) * n];
        for (i, &g) in dy[t * m..(t + 1) * m].iter().enumerate() {
            if g != 0.0 {
                axpy(g, xt, &mut out[i * n..(i + 1) * n]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::rng::Rng;

    fn gauss(rng: &mut Rng, len: usize, std: f64) -> Vec<f64> {
        (0..len).map(|_| std * rng.normal()).collect()
    }

    /// A layer with random everything; specialized ranks differ to exercise that case.
    fn layer(seed: u64, m: usize, n: usize, g: usize, spec_ranks: &[usize], k: usize) -> GseLayer {
        let mut rng = Rng::new(seed);
        let ex = |rank: usize, rng: &mut Rng| Expert {
            rank,
            a: gauss(rng, rank * n, 0.5),
            b: gauss(rng, m * rank, 0.5),
            scale: 0.5 + rng.uniform(),
        };
        let generalized = (0..g).map(|i| ex(1 + i % 2, &mut rng)).collect();
        let specialized: Vec<Expert> = spec_ranks.iter().map(|&r| ex(r, &mut rng)).collect();
        let e = specialized.len();
        GseLayer {
            module: "test.proj".into(),
            m,
            n,
            base: gauss(&mut rng, m * n, 0.3),
            bias: Some(gauss(&mut rng, m, 0.1)),
            generalized,
            specialized,
            router: gauss(&mut rng, e * n, 1.0),
            top_k: k,
        }
    }

    /// L = Σ c ⊙ y + λ · L_bal.
    fn loss(l: &GseLayer, x: &[f64], t: usize, c: &[f64], lam: f64) -> (f64, Vec<usize>) {
        let (y, cache) = l.forward(x, t);
        (
            dot(&y, c) + lam * cache.routing.l_bal,
            cache.routing.topk.clone(),
        )
    }

    /// Relative error ‖fd − an‖ / ‖an‖ of the gradient of every trainable tensor and
    /// of the input, by central differences with step h = 1e-5.
    fn fd_check(
        l: &GseLayer,
        x: &[f64],
        t: usize,
        c: &[f64],
        lam: f64,
    ) -> Vec<(String, Option<f64>)> {
        let (_, cache) = l.forward(x, t);
        let topk0 = cache.routing.topk.clone();
        let mut grads = l.zero_grads();
        let dx = l.backward(&cache, c, lam, &mut grads);
        let h = 1e-5;
        let mut out = Vec::new();
        let an_tensors: Vec<Vec<f64>> = grads.tensors().iter().map(|s| s.to_vec()).collect();
        let mut names = Vec::new();
        for (j, e) in l.generalized.iter().enumerate() {
            let _ = e;
            names.push(format!("generalized[{j}].A"));
            names.push(format!("generalized[{j}].B"));
        }
        for (i, _) in l.specialized.iter().enumerate() {
            names.push(format!("specialized[{i}].A"));
            names.push(format!("specialized[{i}].B"));
        }
        if !l.router.is_empty() {
            names.push("router".into());
        }
        for (p, (name, an)) in names.iter().zip(&an_tensors).enumerate() {
            let mut fd = vec![0.0; an.len()];
            for idx in 0..an.len() {
                let mut lp = l.clone();
                lp.params_mut()[p][idx] += h;
                let (fp, tp) = loss(&lp, x, t, c, lam);
                let mut lm = l.clone();
                lm.params_mut()[p][idx] -= h;
                let (fm, tm) = loss(&lm, x, t, c, lam);
                assert!(tp == topk0 && tm == topk0, "top-k changed under ±h");
                fd[idx] = (fp - fm) / (2.0 * h);
            }
            out.push((name.clone(), rel_err(&fd, an)));
        }
        let mut fdx = vec![0.0; x.len()];
        for idx in 0..x.len() {
            let mut xp = x.to_vec();
            xp[idx] += h;
            let mut xm = x.to_vec();
            xm[idx] -= h;
            let (fp, tp) = loss(l, &xp, t, c, lam);
            let (fm, tm) = loss(l, &xm, t, c, lam);
            assert!(tp == topk0 && tm == topk0, "top-k changed under ±h");
            fdx[idx] = (fp - fm) / (2.0 * h);
        }
        out.push(("input".into(), rel_err(&fdx, &dx)));
        out
    }

    /// `‖fd − an‖ / ‖an‖`, or `None` when the analytic gradient is exactly zero (then
    /// the differences must vanish too).
    fn rel_err(fd: &[f64], an: &[f64]) -> Option<f64> {
        let num: f64 = fd.iter().zip(an).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
        let den: f64 = an.iter().map(|a| a * a).sum::<f64>();
        if den == 0.0 {
            assert!(
                num.sqrt() < 1e-8,
                "zero analytic gradient, differences {}",
                num.sqrt()
            );
            return None;
        }
        Some((num / den).sqrt())
    }

    #[test]
    fn gradients_match_central_differences() {
        let (m, n, t) = (7, 5, 24);
        let l = layer(11, m, n, 2, &[2, 1, 3, 2], 2);
        let mut rng = Rng::new(5);
        let x = gauss(&mut rng, t * n, 1.0);
        let c = gauss(&mut rng, t * m, 1.0);
        // Task gradient only, then with the load-balancing loss. Every tensor must get
        // a non-zero gradient (each expert is picked by some token), or the comparison
        // would be vacuous.
        for lam in [0.0, 0.8] {
            for (name, err) in fd_check(&l, &x, t, &c, lam) {
                let err = err.unwrap_or_else(|| panic!("λ={lam} {name}: zero gradient"));
                eprintln!("λ={lam} {name}: relative error {err:.2e}");
                assert!(err < 1e-6, "λ={lam} {name}: relative error {err:.2e}");
            }
        }
        // L_bal alone: it reaches the router and the input, and no expert factor.
        let zero = vec![0.0; t * m];
        for (name, err) in fd_check(&l, &x, t, &zero, 1.3) {
            if name == "router" || name == "input" {
                let err = err.expect("L_bal has a gradient");
                assert!(err < 1e-6, "L_bal only: {name} relative error {err:.2e}");
            } else {
                assert!(err.is_none(), "L_bal only: {name} has a gradient");
            }
        }
    }

    #[test]
    fn gradients_with_k_one_and_no_generalized() {
        let l = layer(3, 4, 6, 0, &[1, 1, 1], 1);
        let mut rng = Rng::new(9);
        let (t, n, m) = (20, 6, 4);
        let x = gauss(&mut rng, t * n, 1.0);
        let c = gauss(&mut rng, t * m, 1.0);
        for (name, err) in fd_check(&l, &x, t, &c, 0.5) {
            let err = err.unwrap_or_else(|| panic!("{name}: zero gradient"));
            assert!(err < 1e-6, "{name}: relative error {err:.2e}");
        }
    }

    #[test]
    fn forward_equals_the_dense_equivalent_weight() {
        let (m, n, t) = (6, 5, 4);
        let l = layer(21, m, n, 2, &[2, 2, 2], 2);
        let mut rng = Rng::new(2);
        let x = gauss(&mut rng, t * n, 1.0);
        let (y, cache) = l.forward(&x, t);
        let r = &cache.routing;
        for tt in 0..t {
            // W_eq(x) = W̃0 + (1/G) Σ s_j B_j A_j + Σ_{i∈Ω} w_i s_i B_i A_i, formed densely.
            let mut w = l.base.clone();
            let mut add = |ex: &Expert, c: f64| {
                for i in 0..m {
                    for j in 0..n {
                        for q in 0..ex.rank {
                            w[i * n + j] += c * ex.scale * ex.b[i * ex.rank + q] * ex.a[q * n + j];
                        }
                    }
                }
            };
            for ex in &l.generalized {
                add(ex, 0.5);
            }
            for q in 0..2 {
                add(&l.specialized[r.topk[tt * 2 + q]], r.weights[tt * 2 + q]);
            }
            for i in 0..m {
                let mut want = l.bias.as_ref().unwrap()[i];
                for j in 0..n {
                    want += w[i * n + j] * x[tt * n + j];
                }
                let got = y[tt * m + i];
                assert!(
                    (got - want).abs() <= 1e-12 * (1.0 + want.abs()),
                    "{got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn per_sample_terms_match_per_token_gradients() {
        // The per-sample gradient of expert i's A for token t alone is what backward
        // gives on a batch of that one token: compare ‖·‖² with the closed form.
        let (m, n, t) = (5, 4, 6);
        let l = layer(8, m, n, 1, &[2, 1, 2], 2);
        let mut rng = Rng::new(3);
        let x = gauss(&mut rng, t * n, 1.0);
        let dy = gauss(&mut rng, t * m, 1.0);
        let (_, cache) = l.forward(&x, t);
        let terms = l.per_sample_terms(&cache, &dy);
        let e = l.specialized.len();
        let (mut ra, mut rb, mut w2) = (vec![0.0; e], vec![0.0; e], vec![0.0; e]);
        for tt in 0..t {
            let xt = &x[tt * n..(tt + 1) * n];
            let (_, c1) = l.forward(xt, 1);
            let mut g = l.zero_grads();
            l.backward(&c1, &dy[tt * m..(tt + 1) * m], 0.0, &mut g);
            for i in 0..e {
                ra[i] += g.specialized[i].a.iter().map(|z| z * z).sum::<f64>() / t as f64;
                rb[i] += g.specialized[i].b.iter().map(|z| z * z).sum::<f64>() / t as f64;
            }
            for q in 0..2 {
                let i = c1.routing.topk[q];
                w2[i] += c1.routing.weights[q].powi(2) / t as f64;
            }
        }
        for i in 0..e {
            assert!((terms.routed_a[i] - ra[i]).abs() <= 1e-12 * ra[i].max(1.0));
            assert!((terms.routed_b[i] - rb[i]).abs() <= 1e-12 * rb[i].max(1.0));
            assert!((terms.w_sq[i] - w2[i]).abs() <= 1e-14);
            // Unrouted ≥ routed: the weights are at most 1.
            assert!(
                terms.unrouted_a[i] >= terms.routed_a[i]
                    && terms.unrouted_b[i] >= terms.routed_b[i]
            );
        }
    }

    #[test]
    fn routing_statistics_and_ties() {
        // Row 0: logits (1, 3, 3, 0): tie between experts 1 and 2 → order [1, 2].
        // Row 1: all zero → experts 0, 1 with weights 1/2.
        let z = [1.0, 3.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let r = route_logits(&z, 2, 4, 2);
        assert_eq!(r.topk, vec![1, 2, 0, 1]);
        assert_eq!(r.weights, vec![0.5, 0.5, 0.5, 0.5]);
        // f = counts / T: expert 0 once, 1 twice, 2 once, 3 never.
        assert_eq!(r.f, vec![0.5, 1.0, 0.5, 0.0]);
        assert!((r.f.iter().sum::<f64>() - 2.0).abs() < 1e-15);
        assert!((r.p_mean.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        // Row 0 softmax by hand: e = (e¹, e³, e³, 1)/Σ; row 1 uniform 1/4.
        let s = 1f64.exp() + 2.0 * 3f64.exp() + 1.0;
        let p0 = [1f64.exp() / s, 3f64.exp() / s, 3f64.exp() / s, 1.0 / s];
        for i in 0..4 {
            assert!((r.p_mean[i] - (p0[i] + 0.25) / 2.0).abs() < 1e-15);
        }
        let l_bal: f64 = 4.0 * (0..4).map(|i| r.f[i] * r.p_mean[i]).sum::<f64>();
        assert!((r.l_bal - l_bal).abs() < 1e-15);
        // Renormalized weights: (e^z_i) / Σ_{top-k} e^z_j.
        let r = route_logits(&[0.0, 2.0, 1.0], 1, 3, 2);
        assert_eq!(r.topk, vec![1, 2]);
        let w1 = 2f64.exp() / (2f64.exp() + 1f64.exp());
        assert!((r.weights[0] - w1).abs() < 1e-15 && (r.weights[1] - (1.0 - w1)).abs() < 1e-15);
    }

    #[test]
    fn kernels_match_naive_loops() {
        let mut rng = Rng::new(1);
        let (t, n, m) = (3, 11, 4);
        let x = gauss(&mut rng, t * n, 1.0);
        let w = gauss(&mut rng, m * n, 1.0);
        let mut out = vec![0.0; t * m];
        matmul_xwt(&x, &w, t, n, m, &mut out);
        for a in 0..t {
            for i in 0..m {
                let want: f64 = (0..n).map(|j| x[a * n + j] * w[i * n + j]).sum();
                assert!((out[a * m + i] - want).abs() < 1e-13);
            }
        }
        let dy = gauss(&mut rng, t * m, 1.0);
        let mut dx = vec![0.0; t * n];
        matmul_acc_dyw(&dy, &w, t, m, n, &mut dx);
        let mut dw = vec![0.0; m * n];
        matmul_acc_dytx(&dy, &x, t, m, n, &mut dw);
        for a in 0..t {
            for j in 0..n {
                let want: f64 = (0..m).map(|i| dy[a * m + i] * w[i * n + j]).sum();
                assert!((dx[a * n + j] - want).abs() < 1e-13);
            }
        }
        for i in 0..m {
            for j in 0..n {
                let want: f64 = (0..t).map(|a| dy[a * m + i] * x[a * n + j]).sum();
                assert!((dw[i * n + j] - want).abs() < 1e-13);
            }
        }
    }
}
