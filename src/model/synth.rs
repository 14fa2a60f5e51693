//! Synthesized checkpoints of any known model family: the real names and shapes of
//! the family's layout (`crate::model::layout`) from a config, generated values.
//!
//! Linear weights `[m, n]` get a trained-like spectrum: a decaying low-rank part
//! `Σ_{k≤K} σ_k u_k v_kᵀ` with `σ_k ∝ k^-0.6` (K = min(64, m, n); `u_k`, `v_k`
//! Gaussian with variance 1/m and 1/n, so nearly orthonormal) on top of a Gaussian
//! noise floor whose largest singular value is about `0.025·σ_1` (noise std
//! `ν = 0.025·σ_1 / (√m + √n)`), scaled so that entries have RMS 0.02 like an
//! initializer-range-0.02 weight. The leading singular values are therefore well
//! separated and the tail decays slowly, as in trained weights; each expert of a fused
//! MoE expert tensor (`mlp.experts.gate_up_proj [E, a, b]`) is such a matrix. Norm weights are
//! `1 + 0.02·z`, everything else `0.02·z`. Every tensor is generated from its own
//! stream (`--seed` + tensor name), one tensor at a time, so memory stays bounded by
//! the largest tensor and the output is deterministic for a seed. Beside the weights
//! and configs go a tokenizer over the config's vocabulary and, for a family with a
//! processor, its preprocessor files and chat template (`crate::model::tokenizer`).

use std::path::Path;

use faer::{Accum, MatMut, MatRef, Par};
use serde_json::Value;

use crate::error::{Error, Result};
use crate::io::dtype::FloatDtype;
use crate::io::staging::Staging;
use crate::io::writer::{write_file, write_index, write_json, SafetensorsWriter};
use crate::io::TensorMeta;
use crate::model::layout::Layout;
pub use crate::model::layout::Scale;
use crate::model::plan::is_linear_weight;
use crate::util::pipeline::ordered_map;
use crate::util::progress::Reporter;
use crate::util::rng::Rng;

#[derive(Clone, Debug)]
pub struct SynthPlan {
    pub config: Value,
    pub dims: Layout,
    pub dtype: FloatDtype,
    pub shards: usize,
    pub seed: u64,
    pub layout: Vec<TensorMeta>,
    /// The tokenizer and processor files, `(file name, text)`
    /// (`crate::model::tokenizer`).
    pub extras: Vec<(String, String)>,
}

impl SynthPlan {
    pub fn new(
        config: &Value,
        scale: Scale,
        dtype: FloatDtype,
        shards: usize,
        seed: u64,
    ) -> std::result::Result<Self, String> {
        let family = crate::model::family::of_config(config)?;
        let dims = Layout::new(family, config, scale)?;
        let config = match scale {
            Scale::Tiny => dims.apply_to_config(config),
            Scale::Full => config.clone(),
        };
        let layout = dims.tensors(dtype.to_safetensors())?;
        if shards == 0 || shards > layout.len() {
            return Err(format!("`--files` must be between 1 and {}", layout.len()));
        }
        let extras = crate::model::tokenizer::files(&dims, &config)?;
        Ok(SynthPlan {
            config,
            dims,
            dtype,
            shards,
            seed,
            layout,
            extras,
        })
    }

    /// Splits the layout into `shards` contiguous groups of about equal bytes.
    pub fn shard_groups(&self) -> Vec<(String, std::ops::Range<usize>)> {
        if self.shards == 1 {
            return vec![(
                crate::io::index::SINGLE_FILE.to_string(),
                0..self.layout.len(),
            )];
        }
        let bytes: Vec<u64> = self
            .layout
            .iter()
            .map(|t| t.numel() * self.dtype.size() as u64)
            .collect();
        let total: u64 = bytes.iter().sum();
        let mut groups = Vec::new();
        let mut start = 0;
        let mut acc = 0u64;
        for (i, b) in bytes.iter().enumerate() {
            acc += b;
            let k = groups.len() + 1;
            let remaining_tensors = self.layout.len() - (i + 1);
            let remaining_shards = self.shards - k;
            if k < self.shards
                && (acc * self.shards as u64 >= total * k as u64
                    || remaining_tensors == remaining_shards)
            {
                groups.push(start..i + 1);
                start = i + 1;
            }
        }
        groups.push(start..self.layout.len());
        let n = groups.len();
        groups
            .into_iter()
            .enumerate()
            .map(|(k, r)| (format!("model-{:05}-of-{:05}.safetensors", k + 1, n), r))
            .collect()
    }
}

/// Cheap near-Gaussian draw: Irwin–Hall sum of four 16-bit uniforms from one u64,
/// standardized (mean 2, variance 4/12). Accurate to the fourth moment, which is
/// all a synthetic noise floor needs, at about a nanosecond per value.
#[inline]
fn fast_normal(rng: &mut Rng) -> f32 {
    let x = rng.next_u64();
    let s = (x & 0xFFFF) + ((x >> 16) & 0xFFFF) + ((x >> 32) & 0xFFFF) + (x >> 48);
    // (s + 2) / 65536 − 2 has mean 0 (the +2 centres the 4 half-steps); std 1/√3.
    ((s as f32 + 2.0) * (1.0 / 65536.0) - 2.0) * 1.732_050_8
}

/// The values of one tensor, row-major, in f32.
pub fn tensor_values(t: &TensorMeta, seed: u64) -> Vec<f32> {
    let mut out = Vec::new();
    generate(t, seed, &mut |chunk| out.extend_from_slice(chunk));
    out
}

/// The stored bytes of one tensor in `dtype`.
pub fn tensor_bytes(t: &TensorMeta, seed: u64, dtype: FloatDtype) -> Vec<u8> {
    let mut out = Vec::with_capacity(t.numel() as usize * dtype.size());
    generate(t, seed, &mut |chunk| dtype.encode_into(chunk, &mut out));
    out
}

/// Generates a tensor's values in order, handing them over in chunks so that
/// element-wise tensors (embeddings: 389M values at full 4B size) never exist in f32
/// all at once. Linear weights need their whole f32 matrix for the product anyway.
fn generate(t: &TensorMeta, seed: u64, sink: &mut dyn FnMut(&[f32])) {
    let mut rng = Rng::for_tensor(seed, &t.name, "synth");
    if is_linear_weight(t) {
        sink(&spectral_matrix(t.shape[0], t.shape[1], &mut rng));
        return;
    }
    // A fused expert tensor is E linear weights, each with its own spectrum (the
    // spectrum of a stored [a, b] slice is its transpose's).
    if t.shape.len() == 3 && crate::model::family::fused_experts(&t.name).is_some() {
        for _ in 0..t.shape[0] {
            sink(&spectral_matrix(t.shape[1], t.shape[2], &mut rng));
        }
        return;
    }
    let leaf = t.name.rsplit('.').nth(1).unwrap_or("");
    let offset = if t.name.ends_with(".weight") && t.shape.len() == 1 && leaf.contains("norm") {
        1.0
    } else {
        0.0
    };
    let mut left = t.numel() as usize;
    let mut chunk = Vec::with_capacity(left.min(1 << 16));
    while left > 0 {
        let n = left.min(1 << 16);
        chunk.clear();
        chunk.extend((0..n).map(|_| offset + 0.02 * fast_normal(&mut rng)));
        sink(&chunk);
        left -= n;
    }
}

/// `[m, n]` row-major: decaying low-rank part plus noise floor (see module docs).
pub fn spectral_matrix(m: usize, n: usize, rng: &mut Rng) -> Vec<f32> {
    let k = 64.min(m).min(n);
    let sigma: Vec<f64> = (1..=k).map(|i| (i as f64).powf(-0.6)).collect();
    let nu = 0.025 / ((m as f64).sqrt() + (n as f64).sqrt());
    // Choose the overall scale c so that E‖W‖_F² = c²(Σσ² + ν²mn) = 0.02²·m·n.
    let energy: f64 = sigma.iter().map(|s| s * s).sum::<f64>() + nu * nu * (m * n) as f64;
    let c = (0.02f64 * 0.02 * (m * n) as f64 / energy).sqrt();
    // Row-major W [m, n] is column-major Wᵀ [n, m]: Wᵀ = V·diag(cσ)·Uᵀ + noise.
    let noise = (c * nu) as f32;
    let mut w: Vec<f32> = (0..m * n).map(|_| noise * fast_normal(rng)).collect();
    let inv_sqrt_m = 1.0 / (m as f32).sqrt();
    let inv_sqrt_n = 1.0 / (n as f32).sqrt();
    let u: Vec<f32> = (0..m * k).map(|_| fast_normal(rng) * inv_sqrt_m).collect(); // Uᵀ as k×m col-major
    let mut v: Vec<f32> = (0..n * k).map(|_| fast_normal(rng) * inv_sqrt_n).collect(); // V as n×k col-major
    for (j, s) in sigma.iter().enumerate() {
        let s = (c * s) as f32;
        v[j * n..(j + 1) * n].iter_mut().for_each(|x| *x *= s);
    }
    let ut = MatRef::from_column_major_slice(&u, k, m);
    let vm = MatRef::from_column_major_slice(&v, n, k);
    let wt = MatMut::from_column_major_slice_mut(&mut w, n, m);
    faer::linalg::matmul::matmul(wt, Accum::Add, vm, ut, 1.0f32, Par::Seq);
    w
}

/// Builds the checkpoint into `out` (staged, renamed into place when complete).
pub fn write(
    plan: &SynthPlan,
    out: &Path,
    threads: usize,
    force: bool,
    rep: &Reporter,
) -> Result<u64> {
    let staging = Staging::new(out, &[], force)?;
    let dir = staging.path().to_path_buf();
    let total_bytes: u64 = plan
        .layout
        .iter()
        .map(|t| t.numel() * plan.dtype.size() as u64)
        .sum();
    let bar = rep.bytes_bar(total_bytes, "synth");
    let groups = plan.shard_groups();
    let mut weight_map = Vec::new();
    let mut written = 0u64;
    let metadata = Some(
        [("format".to_string(), "pt".to_string())]
            .into_iter()
            .collect(),
    );
    for (file, range) in &groups {
        let specs = plan.layout[range.clone()].to_vec();
        let path = dir.join(file);
        let mut w = SafetensorsWriter::create(&path, metadata.clone(), specs.clone())?;
        // Two tensors in flight per worker: one being generated, one waiting to be written.
        ordered_map(
            &specs,
            threads,
            2 * threads,
            |_, t| Ok(tensor_bytes(t, plan.seed, plan.dtype)),
            |_, t, bytes| {
                w.write(&t.name, &bytes)?;
                bar.inc(bytes.len() as u64);
                weight_map.push((t.name.clone(), file.clone()));
                Ok(())
            },
        )?;
        written += w.finish()?;
    }
    bar.finish_and_clear();
    if groups.len() > 1 {
        write_index(
            &dir.join(crate::io::index::INDEX_FILE),
            Default::default(),
            written,
            &weight_map,
        )?;
    }
    let mut config = plan.config.clone();
    if let Some(o) = config.as_object_mut() {
        let dt = match plan.dtype {
            FloatDtype::Bf16 => "bfloat16",
            FloatDtype::F16 => "float16",
            FloatDtype::F32 => "float32",
        };
        o.insert("torch_dtype".into(), dt.into());
    }
    write_json(&dir.join("config.json"), &config)?;
    let text = plan.config.get("text_config");
    let gen = serde_json::json!({
        "bos_token_id": text.and_then(|t| t.get("bos_token_id")).cloned().unwrap_or(Value::Null),
        "eos_token_id": text.and_then(|t| t.get("eos_token_id")).cloned().unwrap_or(Value::Null),
        "_note": "written by gse synth: a synthesized checkpoint with generated weights",
    });
    write_json(&dir.join("generation_config.json"), &gen)?;
    for (name, text) in &plan.extras {
        write_file(&dir.join(name), text.as_bytes())?;
    }
    staging.commit()?;
    Ok(written)
}

/// Parses a config file given on the command line.
pub fn read_config(path: &Path) -> Result<Value> {
    let text = crate::io::file::read_text_capped(path, crate::io::file::JSON_CAP)?;
    serde_json::from_str(&text).map_err(|e| Error::BadConfig {
        path: path.to_path_buf(),
        reason: format!("invalid JSON: {e}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_normal_moments() {
        let mut r = Rng::new(3);
        let n = 100_000;
        let xs: Vec<f64> = (0..n).map(|_| fast_normal(&mut r) as f64).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(
            mean.abs() < 1.5e-2 && (var - 1.0).abs() < 2e-2,
            "{mean} {var}"
        );
    }

    #[test]
    fn spectral_matrix_has_rms_002() {
        let mut r = Rng::new(1);
        let w = spectral_matrix(96, 48, &mut r);
        let rms = (w.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / w.len() as f64).sqrt();
        assert!((rms - 0.02).abs() < 0.004, "rms {rms}");
    }
}
