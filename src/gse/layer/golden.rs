//! The golden-vector file of `gse forward` (formats/forward-io.md): one target's GSE
//! layer run on a batch, written as one safetensors file that gse_torch and the
//! public code are compared against.
//!
//! For an input `x` of shape `[..., n]` (any leading dimensions `L`, `T = ΠL`
//! tokens), the file holds, in this order: `y [L…, m]` F32, `topk_indices [L…, k]`
//! I64, `topk_weights [L…, k]` F32, `f [E]`, `P [E]` and `l_bal [1]` F32, and its
//! `__metadata__` is `{format: gse-forward, module, convention, top_k, bias}` (the
//! `format` entry is also what marks the file as gse's, `crate::io::staging`).

use std::collections::HashMap;

use safetensors::Dtype;

use super::{GseLayer, TokenRouting};
use crate::io::TensorMeta;

/// `format` of the file's `__metadata__`.
pub const FORMAT: &str = "gse-forward";

/// A forward run, ready to be written.
pub struct Golden {
    pub metadata: HashMap<String, String>,
    pub tensors: Vec<(TensorMeta, Vec<u8>)>,
    pub tokens: usize,
    pub routing: TokenRouting,
}

impl Golden {
    /// The batch of a safetensors file holding exactly one tensor `[..., n]` (any
    /// leading dimensions, as `nn.Linear`: that many tokens of `n` features), in f64,
    /// with its leading dimensions; a non-finite value or another last dimension is an
    /// error naming the tensor and the file.
    pub fn input(
        layer: &GseLayer,
        input: &crate::io::checkpoint::Checkpoint,
    ) -> crate::error::Result<(Vec<f64>, Vec<usize>)> {
        let xt = input.single_tensor()?;
        if xt.shape.last() != Some(&layer.n) {
            let mut expected = xt.shape.clone();
            match expected.last_mut() {
                Some(last) => *last = layer.n,
                None => expected.push(layer.n),
            }
            return Err(crate::error::Error::Shape {
                tensor: xt.name.clone(),
                path: input.display_path(),
                expected,
                got: xt.shape.clone(),
            });
        }
        let lead = xt.shape[..xt.shape.len() - 1].to_vec();
        let x = input
            .read_f32_finite(xt)?
            .iter()
            .map(|&v| v as f64)
            .collect();
        Ok((x, lead))
    }

    /// Runs `layer` (target `module` of an adapter of `convention`) on `x`, `lead`
    /// leading dimensions of `n` features each.
    pub fn run(layer: &GseLayer, convention: &str, x: &[f64], lead: &[usize]) -> Golden {
        let tokens: usize = lead.iter().product();
        let with_last = |last: usize| -> Vec<usize> {
            let mut s = lead.to_vec();
            s.push(last);
            s
        };
        let (y, cache) = layer.forward(x, tokens);
        let r = cache.routing;
        let (e, k) = (r.experts, r.top_k);
        let f32s =
            |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| (*x as f32).to_le_bytes()).collect() };
        let tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
            ("y", Dtype::F32, with_last(layer.m), f32s(&y)),
            (
                "topk_indices",
                Dtype::I64,
                with_last(k),
                r.topk
                    .iter()
                    .flat_map(|&i| (i as i64).to_le_bytes())
                    .collect(),
            ),
            ("topk_weights", Dtype::F32, with_last(k), f32s(&r.weights)),
            ("f", Dtype::F32, vec![e], f32s(&r.f)),
            ("P", Dtype::F32, vec![e], f32s(&r.p_mean)),
            ("l_bal", Dtype::F32, vec![1], f32s(&[r.l_bal])),
        ];
        let metadata = [
            ("format", FORMAT.to_string()),
            ("module", layer.module.clone()),
            ("convention", convention.to_string()),
            ("top_k", k.to_string()),
            ("bias", layer.bias.is_some().to_string()),
        ]
        .into_iter()
        .map(|(a, b)| (a.to_string(), b))
        .collect();
        let tensors = tensors
            .into_iter()
            .map(|(name, dtype, shape, bytes)| {
                let name = name.to_string();
                (TensorMeta { name, dtype, shape }, bytes)
            })
            .collect();
        Golden {
            metadata,
            tensors,
            tokens,
            routing: r,
        }
    }
}
