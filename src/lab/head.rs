//! The action head (the reference lab, [`super`]).

#![allow(clippy::needless_range_loop)]

use super::*;

#[derive(Clone, Debug, PartialEq)]
pub struct LayerNorm {
    pub gamma: Vec<f64>,
    pub beta: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Linear {
    pub inp: usize,
    pub out: usize,
    /// `[out, inp]`.
    pub w: Vec<f64>,
    pub b: Vec<f64>,
}

/// OpenVLA-OFT's MLP action head (also used, zeroed, as its own gradient).
#[derive(Clone, Debug, PartialEq)]
pub struct Head {
    pub ln_in: LayerNorm,
    pub fc_in: Linear,
    pub blocks: Vec<(LayerNorm, Linear)>,
    pub ln_out: LayerNorm,
    pub fc_out: Linear,
}

impl LayerNorm {
    fn new(d: usize) -> Self {
        LayerNorm {
            gamma: vec![1.0; d],
            beta: vec![0.0; d],
        }
    }
}

impl Linear {
    /// PyTorch's default init: weight and bias `U(±1/√inp)`.
    fn init(inp: usize, out: usize, seed: u64, name: &str) -> Self {
        let bound = 1.0 / (inp as f64).sqrt();
        let mut rw = Rng::for_tensor(seed, &format!("{name}.weight"), "head");
        let mut rb = Rng::for_tensor(seed, &format!("{name}.bias"), "head");
        Linear {
            inp,
            out,
            w: (0..inp * out)
                .map(|_| rw.uniform_in(-bound, bound))
                .collect(),
            b: (0..out).map(|_| rb.uniform_in(-bound, bound)).collect(),
        }
    }
}

/// Row-wise LayerNorm forward: returns `(y, x̂, 1/σ)`.
pub(super) fn ln_forward(ln: &LayerNorm, x: &[f64], t: usize) -> LnCache {
    let d = ln.gamma.len();
    let mut y = vec![0.0; t * d];
    let mut xhat = vec![0.0; t * d];
    let mut inv = vec![0.0; t];
    for r in 0..t {
        let row = &x[r * d..(r + 1) * d];
        let mean = row.iter().sum::<f64>() / d as f64;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / d as f64;
        let iv = 1.0 / (var + LN_EPS).sqrt();
        inv[r] = iv;
        for j in 0..d {
            let xh = (row[j] - mean) * iv;
            xhat[r * d + j] = xh;
            y[r * d + j] = ln.gamma[j] * xh + ln.beta[j];
        }
    }
    (y, xhat, inv)
}

/// LayerNorm backward: accumulates `∂γ`, `∂β` into `g`, returns `∂x`.
pub(super) fn ln_backward(
    ln: &LayerNorm,
    g: &mut LayerNorm,
    xhat: &[f64],
    inv: &[f64],
    dy: &[f64],
    t: usize,
) -> Vec<f64> {
    let d = ln.gamma.len();
    let mut dx = vec![0.0; t * d];
    let mut dxh = vec![0.0; d];
    for r in 0..t {
        let (xh, dyr) = (&xhat[r * d..(r + 1) * d], &dy[r * d..(r + 1) * d]);
        for j in 0..d {
            g.gamma[j] += dyr[j] * xh[j];
            g.beta[j] += dyr[j];
            dxh[j] = dyr[j] * ln.gamma[j];
        }
        let m1 = dxh.iter().sum::<f64>() / d as f64;
        let m2 = dxh.iter().zip(xh).map(|(a, b)| a * b).sum::<f64>() / d as f64;
        for j in 0..d {
            dx[r * d + j] = inv[r] * (dxh[j] - m1 - xh[j] * m2);
        }
    }
    dx
}

pub(super) fn linear_forward(l: &Linear, x: &[f64], t: usize) -> Vec<f64> {
    let mut y = vec![0.0; t * l.out];
    matmul_xwt(x, &l.w, t, l.inp, l.out, &mut y);
    for row in y.chunks_exact_mut(l.out) {
        row.iter_mut().zip(&l.b).for_each(|(o, b)| *o += b);
    }
    y
}

pub(super) fn linear_backward(
    l: &Linear,
    g: &mut Linear,
    x: &[f64],
    dy: &[f64],
    t: usize,
) -> Vec<f64> {
    matmul_acc_dytx(dy, x, t, l.out, l.inp, &mut g.w);
    for row in dy.chunks_exact(l.out) {
        g.b.iter_mut().zip(row).for_each(|(gb, d)| *gb += d);
    }
    let mut dx = vec![0.0; t * l.inp];
    matmul_acc_dyw(dy, &l.w, t, l.out, l.inp, &mut dx);
    dx
}

/// A LayerNorm's forward: `(y, x̂, 1/σ)`.
pub(super) type LnCache = (Vec<f64>, Vec<f64>, Vec<f64>);

pub(super) struct HeadCache {
    ln_in: LnCache,
    z1: Vec<f64>,
    /// Per residual block: its LayerNorm and the pre-ReLU output of its Linear.
    blocks: Vec<(LnCache, Vec<f64>)>,
    ln_out: LnCache,
}

/// What [`Model::backward_observed`] hands over per layer: index, layer, cache, `∂L/∂y`.
pub type LayerObserver<'a> = dyn FnMut(usize, &GseLayer, &crate::gse::layer::Cache, &[f64]) + 'a;

impl Head {
    /// The head on hidden size `hidden` (`h = 2·hidden`), `outputs` actions, seeded.
    pub fn init(hidden: usize, outputs: usize, seed: u64) -> Head {
        let h = 2 * hidden;
        Head {
            ln_in: LayerNorm::new(hidden),
            fc_in: Linear::init(hidden, h, seed, "head.fc_in"),
            blocks: (0..2)
                .map(|i| {
                    (
                        LayerNorm::new(h),
                        Linear::init(h, h, seed, &format!("head.blocks.{i}.fc")),
                    )
                })
                .collect(),
            ln_out: LayerNorm::new(h),
            fc_out: Linear::init(h, outputs, seed, "head.fc_out"),
        }
    }

    pub fn zeros_like(&self) -> Head {
        let mut z = self.clone();
        for t in z.tensors_mut() {
            t.iter_mut().for_each(|x| *x = 0.0);
        }
        z
    }

    pub fn tensors(&self) -> Vec<&[f64]> {
        let mut v: Vec<&[f64]> = vec![
            &self.ln_in.gamma,
            &self.ln_in.beta,
            &self.fc_in.w,
            &self.fc_in.b,
        ];
        for (ln, fc) in &self.blocks {
            v.extend([&ln.gamma[..], &ln.beta, &fc.w, &fc.b]);
        }
        v.extend([
            &self.ln_out.gamma[..],
            &self.ln_out.beta,
            &self.fc_out.w,
            &self.fc_out.b,
        ]);
        v
    }

    pub fn tensors_mut(&mut self) -> Vec<&mut [f64]> {
        let mut v: Vec<&mut [f64]> = vec![
            &mut self.ln_in.gamma,
            &mut self.ln_in.beta,
            &mut self.fc_in.w,
            &mut self.fc_in.b,
        ];
        for (ln, fc) in &mut self.blocks {
            v.push(&mut ln.gamma);
            v.push(&mut ln.beta);
            v.push(&mut fc.w);
            v.push(&mut fc.b);
        }
        v.push(&mut self.ln_out.gamma);
        v.push(&mut self.ln_out.beta);
        v.push(&mut self.fc_out.w);
        v.push(&mut self.fc_out.b);
        v
    }

    pub fn params(&self) -> u64 {
        self.tensors().iter().map(|t| t.len() as u64).sum()
    }

    pub(super) fn forward(&self, x: &[f64], t: usize) -> (Vec<f64>, HeadCache) {
        let ln_in = ln_forward(&self.ln_in, x, t);
        let z1 = linear_forward(&self.fc_in, &ln_in.0, t);
        let mut r = z1.iter().map(|v| v.max(0.0)).collect::<Vec<_>>();
        let mut blocks = Vec::with_capacity(self.blocks.len());
        for (ln, fc) in &self.blocks {
            let lc = ln_forward(ln, &r, t);
            let z = linear_forward(fc, &lc.0, t);
            let next: Vec<f64> = r.iter().zip(&z).map(|(a, b)| a + b.max(0.0)).collect();
            r = next;
            blocks.push((lc, z));
        }
        let ln_out = ln_forward(&self.ln_out, &r, t);
        let out = linear_forward(&self.fc_out, &ln_out.0, t);
        (
            out,
            HeadCache {
                ln_in,
                z1,
                blocks,
                ln_out,
            },
        )
    }

    pub(super) fn backward(&self, c: &HeadCache, dout: &[f64], t: usize, g: &mut Head) -> Vec<f64> {
        let dno = linear_backward(&self.fc_out, &mut g.fc_out, &c.ln_out.0, dout, t);
        let mut dr = ln_backward(
            &self.ln_out,
            &mut g.ln_out,
            &c.ln_out.1,
            &c.ln_out.2,
            &dno,
            t,
        );
        for (bi, (ln, fc)) in self.blocks.iter().enumerate().rev() {
            let ((ly, lxh, linv), z) = &c.blocks[bi];
            let dz: Vec<f64> = dr
                .iter()
                .zip(z)
                .map(|(d, z)| if *z > 0.0 { *d } else { 0.0 })
                .collect();
            let (gln, gfc) = &mut g.blocks[bi];
            let dly = linear_backward(fc, gfc, ly, &dz, t);
            let dx = ln_backward(ln, gln, lxh, linv, &dly, t);
            dr.iter_mut().zip(&dx).for_each(|(a, b)| *a += b);
        }
        let dz1: Vec<f64> = dr
            .iter()
            .zip(&c.z1)
            .map(|(d, z)| if *z > 0.0 { *d } else { 0.0 })
            .collect();
        let da0 = linear_backward(&self.fc_in, &mut g.fc_in, &c.ln_in.0, &dz1, t);
        ln_backward(&self.ln_in, &mut g.ln_in, &c.ln_in.1, &c.ln_in.2, &da0, t)
    }
}
