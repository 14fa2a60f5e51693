//! The model (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

#[derive(Clone, Debug)]
pub struct Block {
    pub norm: Vec<f64>,
    pub eps: f64,
    /// gate, up, down.
    pub proj: [GseLayer; 3],
}

#[derive(Clone, Debug)]
pub struct Model {
    pub blocks: Vec<Block>,
    pub head: Head,
}

/// Gradients of a model: one [`LayerGrads`] per projection (block order, gate/up/down), the head's.
#[derive(Clone, Debug)]
pub struct ModelGrads {
    pub layers: Vec<LayerGrads>,
    pub head: Head,
}

impl ModelGrads {
    pub fn tensors(&self) -> Vec<&[f64]> {
        let mut v: Vec<&[f64]> = self.layers.iter().flat_map(|l| l.tensors()).collect();
        v.extend(self.head.tensors());
        v
    }
    pub fn zero(&mut self) {
        self.layers.iter_mut().for_each(LayerGrads::zero);
        for t in self.head.tensors_mut() {
            t.iter_mut().for_each(|x| *x = 0.0);
        }
    }
}

pub(super) struct BlockCache {
    h: Vec<f64>,
    inv_rms: Vec<f64>,
    gate: Vec<f64>,
    up: Vec<f64>,
    caches: [crate::gse::layer::Cache; 3],
}

/// A forward pass: predictions and what the backward pass needs.
pub struct Forward {
    pub out: Vec<f64>,
    blocks: Vec<BlockCache>,
    head: HeadCache,
    tokens: usize,
}

impl Forward {
    /// The routing of every layer (block order, gate/up/down).
    pub fn routings(&self) -> impl Iterator<Item = &TokenRouting> {
        self.blocks
            .iter()
            .flat_map(|b| b.caches.iter().map(|c| &c.routing))
    }
    /// `Σ_layers L_bal`.
    pub fn aux(&self) -> f64 {
        self.routings().fold(0.0, |a, r| a + r.l_bal)
    }
}

pub(super) fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

impl Model {
    pub fn frozen(backbone: &Backbone, head: Head) -> Model {
        Model {
            blocks: backbone
                .blocks
                .iter()
                .map(|b| Block {
                    norm: b.norm.clone(),
                    eps: b.eps,
                    proj: [
                        frozen_layer(&b.proj[0]),
                        frozen_layer(&b.proj[1]),
                        frozen_layer(&b.proj[2]),
                    ],
                })
                .collect(),
            head,
        }
    }

    pub fn layers(&self) -> impl Iterator<Item = &GseLayer> {
        self.blocks.iter().flat_map(|b| b.proj.iter())
    }

    pub fn layers_mut(&mut self) -> impl Iterator<Item = &mut GseLayer> {
        self.blocks.iter_mut().flat_map(|b| b.proj.iter_mut())
    }

    pub fn zero_grads(&self) -> ModelGrads {
        ModelGrads {
            layers: self.layers().map(GseLayer::zero_grads).collect(),
            head: self.head.zeros_like(),
        }
    }

    /// Every trainable tensor and its group (0: adapters and routers, 1: head), in
    /// the order of [`ModelGrads::tensors`].
    pub fn params_mut(&mut self) -> (Vec<&mut [f64]>, Vec<usize>) {
        let mut p: Vec<&mut [f64]> = Vec::new();
        let mut g = Vec::new();
        for b in &mut self.blocks {
            for l in b.proj.iter_mut() {
                for t in l.params_mut() {
                    p.push(t);
                    g.push(0);
                }
            }
        }
        for t in self.head.tensors_mut() {
            p.push(t);
            g.push(1);
        }
        (p, g)
    }

    /// Adapter and router parameters (the budgeted ones).
    pub fn adapter_params(&self) -> (u64, u64) {
        let mut a = 0;
        let mut r = 0;
        for l in self.layers() {
            r += l.router.len() as u64;
            a += l.trainable_params() - l.router.len() as u64;
        }
        (a, r)
    }

    /// The final hidden state `h_K` and the block caches.
    pub(super) fn backbone_forward(&self, x: &[f64], t: usize) -> (Vec<f64>, Vec<BlockCache>) {
        let mut h = x.to_vec();
        let mut caches = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            let d = b.norm.len();
            let mut nrm = vec![0.0; t * d];
            let mut inv_rms = vec![0.0; t];
            for r in 0..t {
                let row = &h[r * d..(r + 1) * d];
                let ms = row.iter().map(|v| v * v).sum::<f64>() / d as f64;
                let iv = 1.0 / (ms + b.eps).sqrt();
                inv_rms[r] = iv;
                for j in 0..d {
                    nrm[r * d + j] = row[j] * iv * b.norm[j];
                }
            }
            let (gate, cg) = b.proj[0].forward(&nrm, t);
            let (up, cu) = b.proj[1].forward(&nrm, t);
            let act: Vec<f64> = gate
                .iter()
                .zip(&up)
                .map(|(g, u)| g * sigmoid(*g) * u)
                .collect();
            let (o, cd) = b.proj[2].forward(&act, t);
            let next: Vec<f64> = h.iter().zip(&o).map(|(a, b)| a + b).collect();
            caches.push(BlockCache {
                h: std::mem::replace(&mut h, next),
                inv_rms,
                gate,
                up,
                caches: [cg, cu, cd],
            });
        }
        (h, caches)
    }

    pub fn forward(&self, x: &[f64], t: usize) -> Forward {
        let (h, blocks) = self.backbone_forward(x, t);
        let (out, head) = self.head.forward(&h, t);
        Forward {
            out,
            blocks,
            head,
            tokens: t,
        }
    }

    /// Backward pass for `∂L/∂out = dout` and `∂L/∂L_bal = alpha` on every layer;
    /// accumulates into `g`.
    pub fn backward(&self, fw: &Forward, dout: &[f64], alpha: f64, g: &mut ModelGrads) {
        self.backward_observed(fw, dout, alpha, g, &mut |_, _, _, _| {});
    }

    /// [`backward`](Self::backward), handing `observe(layer index, layer, cache, ∂L/∂y)`
    /// every layer's output gradient on the way.
    pub fn backward_observed(
        &self,
        fw: &Forward,
        dout: &[f64],
        alpha: f64,
        g: &mut ModelGrads,
        observe: &mut LayerObserver<'_>,
    ) {
        let t = fw.tokens;
        let mut dh = self.head.backward(&fw.head, dout, t, &mut g.head);
        for (bi, b) in self.blocks.iter().enumerate().rev() {
            let c = &fw.blocks[bi];
            let d = b.norm.len();
            let (lg, rest) = g.layers[3 * bi..3 * bi + 3].split_at_mut(1);
            let (lu, ld) = rest.split_at_mut(1);
            observe(3 * bi + 2, &b.proj[2], &c.caches[2], &dh);
            let da = b.proj[2].backward(&c.caches[2], &dh, alpha, &mut ld[0]);
            let mut dgate = vec![0.0; da.len()];
            let mut dup = vec![0.0; da.len()];
            for i in 0..da.len() {
                let (gv, uv) = (c.gate[i], c.up[i]);
                let s = sigmoid(gv);
                dup[i] = da[i] * gv * s;
                dgate[i] = da[i] * uv * s * (1.0 + gv * (1.0 - s));
            }
            observe(3 * bi, &b.proj[0], &c.caches[0], &dgate);
            observe(3 * bi + 1, &b.proj[1], &c.caches[1], &dup);
            let mut dn = b.proj[0].backward(&c.caches[0], &dgate, alpha, &mut lg[0]);
            let dn2 = b.proj[1].backward(&c.caches[1], &dup, alpha, &mut lu[0]);
            dn.iter_mut().zip(&dn2).for_each(|(a, b)| *a += b);
            // RMSNorm: ∂h_k = w_k ∂n_k / r − h_k / (H r³) Σ_j w_j ∂n_j h_j.
            for r in 0..t {
                let h = &c.h[r * d..(r + 1) * d];
                let iv = c.inv_rms[r];
                let dnr = &dn[r * d..(r + 1) * d];
                let s: f64 = (0..d).map(|j| b.norm[j] * dnr[j] * h[j]).sum();
                let k = s * iv * iv * iv / d as f64;
                for j in 0..d {
                    dh[r * d + j] += b.norm[j] * dnr[j] * iv - h[j] * k;
                }
            }
        }
    }
}

/// `mean |p − a|` and its gradient `sign(p − a) / len`.
pub fn l1_loss(pred: &[f64], target: &[f64]) -> (f64, Vec<f64>) {
    let len = pred.len().max(1) as f64;
    let mut loss = 0.0;
    let grad = pred
        .iter()
        .zip(target)
        .map(|(p, a)| {
            let d = p - a;
            loss += d.abs();
            if d > 0.0 {
                1.0 / len
            } else if d < 0.0 {
                -1.0 / len
            } else {
                0.0
            }
        })
        .collect();
    (loss / len, grad)
}
