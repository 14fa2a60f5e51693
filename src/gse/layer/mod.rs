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
//! `lab` need that); a layer read from a gse adapter has the format's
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
use crate::gse::backbone::Backbone;
pub mod golden;

use crate::gse::kernels::{axpy, dot, matmul_acc_dytx, matmul_acc_dyw, matmul_xwt};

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

/// Routing of one batch of tokens (not to be confused with `crate::gse::routing`,
/// the expert weights of a fold).
#[derive(Clone, Debug, PartialEq)]
pub struct TokenRouting {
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
    pub routing: TokenRouting,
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
    pub fn route(&self, x: &[f64], tokens: usize) -> TokenRouting {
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
    /// present) from its backbone, the experts and router from the adapter.
    /// A module that is not among the adapter's targets is a usage error naming one
    /// that is.
    pub fn from_adapter(adapter: &Adapter, backbone: &Backbone, module: &str) -> Result<GseLayer> {
        let cfg = &adapter.config;
        if !cfg.target_modules.iter().any(|t| t == module) {
            let known = &cfg.target_modules;
            return Err(Error::Usage(format!(
                "`{module}` is not a target of the adapter `{}` ({} targets{})",
                adapter.dir.display(),
                known.len(),
                known
                    .first()
                    .map(|k| format!(", e.g. `{k}`"))
                    .unwrap_or_default()
            )));
        }
        let base = backbone.tensors();
        let get = |n: &str| base.get(n).map(|t| (t.dtype, t.shape.as_slice()));
        let target = crate::model::plan::locate(module, &get).map_err(|reason| {
            Error::Usage(format!("`{}`: {reason}", base.display_path().display()))
        })?;
        let [m, n] = target.shape;
        let w0 = backbone.read_target(&target)?;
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
                Some(widen(&backbone.read_f32_finite(bt)?))
            }
            None => None,
        };
        let fac = adapter.finite_factors(module, m, n)?;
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
pub fn route_logits(logits: &[f64], tokens: usize, e: usize, k: usize) -> TokenRouting {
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
    TokenRouting {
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

#[cfg(test)]
mod tests;
