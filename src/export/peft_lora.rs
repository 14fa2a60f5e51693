//! The PEFT LoRA export: `ΔW = W_merged − W0` of every target (f64, unrounded merge)
//! against the original `W0`, its truncated SVD `U_R Σ_R V_Rᵀ` (certified,
//! [`crate::svd`]), written as PEFT's `lora_A = Σ_R^{1/2} V_Rᵀ` `[R, n]`,
//! `lora_B = U_R Σ_R^{1/2}` `[m, R]` with `lora_alpha = r = R` (scaling 1), in f32
//! (formats/peft-lora.md).

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use faer::{Accum, Mat, MatMut, MatRef, Par};
use safetensors::Dtype;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::gse::adapter::Adapter;
use crate::gse::fold::{fold_blocks, rows_per_block, ExpertSum};
use crate::gse::routing::Routing;
use crate::io::checkpoint::{Checkpoint, TensorInfo};
use crate::io::dtype::FloatDtype;
use crate::io::TensorMeta;
use crate::svd::{SvdMethod, SvdOptions};
use crate::util::progress::Reporter;
use crate::util::rng::Rng;

use super::dense::locate_targets;

/// PEFT key of a LoRA factor: `base_model.model.P.lora_A.weight`.
pub fn peft_key(module: &str, factor: &str) -> String {
    format!("base_model.model.{module}.{factor}.weight")
}

/// One target of a LoRA export.
#[derive(Clone, Debug, Serialize)]
pub struct LoraTarget {
    pub module: String,
    pub shape: [usize; 2],
    /// Singular triplets kept (`min(R, m, n)`); the rest of the R slots are zero.
    pub kept_rank: usize,
    /// `‖ΔW‖_F`.
    pub delta_fro: f64,
    /// `‖ΔW − B·A‖_F / ‖ΔW‖_F` (0 when ΔW = 0), B and A as stored (f32).
    pub rel_error: f64,
    /// `‖ΔW − B·A‖_F / ‖W0‖_F`.
    pub rel_error_to_w0: f64,
    /// Largest SVD certificate residual and whether it met the tolerance.
    pub svd_max_residual: f64,
    pub svd_converged: bool,
}

/// Totals of a LoRA export.
#[derive(Clone, Debug, Default, Serialize)]
pub struct LoraSummary {
    pub rank: usize,
    pub targets: Vec<LoraTarget>,
    pub max_rel_error: f64,
    pub bytes_written: u64,
    pub wall_seconds: f64,
}

/// What a LoRA export needs besides the adapter.
pub struct LoraSettings<'a> {
    pub routing: Routing,
    pub rank: usize,
    pub seed: u64,
    /// Written to `base_model_name_or_path`.
    pub base_model_name: &'a str,
    pub svd_tol: f64,
}

/// Exports `ΔW = W_merged − W0` of every target as a PEFT LoRA adapter into `out_dir`
/// (a staging directory): `adapter_model.safetensors` and `adapter_config.json`.
pub fn export_lora(
    adapter: &Adapter,
    base: &Checkpoint,
    original: &Checkpoint,
    set: &LoraSettings,
    out_dir: &Path,
    threads: usize,
    rep: &Reporter,
) -> Result<LoraSummary> {
    let start = Instant::now();
    let cfg = &adapter.config;
    let r = set.rank;
    let targets = locate_targets(cfg, base)?;
    // Targets in the storage order of DIR/base, with their W0 in the original.
    let items: Vec<(&TensorInfo, &TensorInfo)> = base
        .shards
        .iter()
        .flat_map(|s| s.tensors.iter().map(|&i| &base.tensors[i]))
        .filter(|tb| targets.contains_key(&tb.name))
        .map(|tb| Ok((tb, original.require(&tb.name)?)))
        .collect::<Result<_>>()?;
    // Each target keeps rank min(R, out, in): a higher rank would only store zero rows
    // (a rank of 100000 once wrote 18.7 GB for a 3 MB model). PEFT reads the capped
    // ranks from `rank_pattern` (and `alpha_pattern`, so every scaling stays α/r = 1).
    let kept = |m: usize, n: usize| r.min(m.min(n));
    let bytes = items.iter().try_fold(0u64, |acc, (tb, _)| {
        let [m, n] = targets[&tb.name].1;
        (m as u64)
            .checked_add(n as u64)
            .and_then(|mn| mn.checked_mul(kept(m, n) as u64))
            .and_then(|x| x.checked_mul(4))
            .and_then(|x| acc.checked_add(x))
    });
    if bytes.is_none() {
        return Err(Error::Usage(format!(
            "LoRA rank {r}: the adapter's size overflows 64 bits"
        )));
    }
    let capped: Vec<(&String, usize)> = items
        .iter()
        .map(|(tb, _)| &targets[&tb.name])
        .filter(|(_, [m, n])| kept(*m, *n) < r)
        .map(|(module, [m, n])| (module, kept(*m, *n)))
        .collect();
    if !capped.is_empty() {
        rep.info(&format!(
            "note: LoRA rank {r} is above min(out, in) of {} of {} targets; each keeps rank min({r}, out, in) (`rank_pattern` in adapter_config.json)",
            capped.len(),
            items.len()
        ));
    }
    let mut specs = Vec::with_capacity(2 * items.len());
    for &(tb, to) in &items {
        if to.shape != tb.shape {
            return Err(Error::Shape {
                tensor: to.name.clone(),
                path: original.shard_path(to).to_path_buf(),
                expected: tb.shape.clone(),
                got: to.shape.clone(),
            });
        }
        let (module, [m, n]) = &targets[&tb.name];
        let k = kept(*m, *n);
        specs.push(TensorMeta {
            name: peft_key(module, "lora_A"),
            dtype: Dtype::F32,
            shape: vec![k, *n],
        });
        specs.push(TensorMeta {
            name: peft_key(module, "lora_B"),
            dtype: Dtype::F32,
            shape: vec![*m, k],
        });
    }
    let model_path = out_dir.join("adapter_model.safetensors");
    let mut writer = crate::io::writer::SafetensorsWriter::create(
        &model_path,
        Some(
            [("format".to_string(), "pt".to_string())]
                .into_iter()
                .collect(),
        ),
        specs,
    )?;
    let total: u64 = items.iter().map(|(tb, _)| tb.range.len() as u64).sum();
    let bar = rep.bytes_bar(total, "to-lora");
    let mut reports = Vec::with_capacity(items.len());
    crate::util::pipeline::ordered_map(
        &items,
        threads,
        2 * threads,
        |_, &(tb, to)| lora_target(adapter, base, original, set, tb, to, &targets),
        |_, &(tb, to), (a, b, report)| {
            base.release(tb);
            original.release(to);
            let module = &targets[&tb.name].0;
            writer.write(&peft_key(module, "lora_A"), &FloatDtype::F32.encode(&a))?;
            writer.write(&peft_key(module, "lora_B"), &FloatDtype::F32.encode(&b))?;
            if !report.svd_converged {
                rep.warn(&format!(
                    "`{}`: SVD certificate of ΔW not met (worst residual {:.2e} > tol {:.1e}); the reported error is measured all the same",
                    report.module, report.svd_max_residual, set.svd_tol
                ));
            }
            reports.push(report);
            bar.inc(tb.range.len() as u64);
            Ok(())
        },
    )?;
    let written = writer.finish()?;
    bar.finish_and_clear();
    let target_modules: Vec<&str> = reports.iter().map(|t| t.module.as_str()).collect();
    let pattern: serde_json::Map<String, serde_json::Value> = capped
        .iter()
        .map(|(module, k)| ((*module).clone(), serde_json::Value::from(*k)))
        .collect();
    let config = serde_json::json!({
        "peft_type": "LORA",
        "task_type": "CAUSAL_LM",
        "base_model_name_or_path": set.base_model_name,
        "revision": null,
        "r": r,
        "lora_alpha": r,
        "lora_dropout": 0.0,
        "target_modules": target_modules,
        "bias": "none",
        "fan_in_fan_out": false,
        "use_rslora": false,
        "use_dora": false,
        "init_lora_weights": true,
        "inference_mode": true,
        "modules_to_save": null,
        "layers_to_transform": null,
        "layers_pattern": null,
        "rank_pattern": pattern,
        "alpha_pattern": pattern,
        "exported_by": format!("gse {} merge --to-lora {r} --routing {}", env!("CARGO_PKG_VERSION"), set.routing.name()),
    });
    crate::io::writer::write_json(&out_dir.join("adapter_config.json"), &config)?;
    let max_rel_error = reports.iter().map(|t| t.rel_error).fold(0.0, f64::max);
    Ok(LoraSummary {
        rank: r,
        targets: reports,
        max_rel_error,
        bytes_written: written,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

/// One target of [`export_lora`]: `(lora_A [k, n], lora_B [m, k], report)` with
/// `k = min(R, m, n)`.
fn lora_target(
    adapter: &Adapter,
    base: &Checkpoint,
    original: &Checkpoint,
    set: &LoraSettings,
    tb: &TensorInfo,
    to: &TensorInfo,
    targets: &HashMap<String, (String, [usize; 2])>,
) -> Result<(Vec<f32>, Vec<f32>, LoraTarget)> {
    let cfg = &adapter.config;
    let (module, [m, n]) = &targets[&tb.name];
    let (m, n, r) = (*m, *n, set.rank);
    // Rank min(R, out, in) (see `export_lora`).
    let f = adapter.finite_factors(module, m, n)?;
    let sum = ExpertSum::new(cfg, &f, &set.routing.weights(cfg, module));
    let w0 = original.read_f32_finite(to)?;
    // ΔW in f64 per block, kept as f32 for the SVD.
    let mut dw = vec![0f32; m * n];
    let (mut dsq, mut w0sq) = (0f64, 0f64);
    fold_blocks(base, tb, &sum, m, n, |r0, nr, blk| {
        let w = &w0[r0 * n..(r0 + nr) * n];
        for ((d, x), w) in dw[r0 * n..(r0 + nr) * n].iter_mut().zip(blk).zip(w) {
            let v = x - *w as f64;
            dsq += v * v;
            w0sq += (*w as f64) * (*w as f64);
            *d = v as f32;
        }
        Ok(())
    })?;
    let k = r.min(m.min(n));
    let opts = SvdOptions {
        rank: k,
        tol: set.svd_tol,
        seed: Rng::for_tensor(set.seed, &tb.name, "lora-svd").next_u64(),
        method: SvdMethod::Truncated,
        ..SvdOptions::default()
    };
    let svd = crate::svd::svd(MatRef::from_row_major_slice(&dw, m, n), &opts).map_err(|e| {
        Error::Svd {
            tensor: tb.name.clone(),
            reason: e.to_string(),
        }
    })?;
    drop(dw);
    let mut a = vec![0f32; k * n];
    let mut b = vec![0f32; m * k];
    for c in 0..k {
        let h = svd.s[c].max(0.0).sqrt();
        for j in 0..n {
            a[c * n + j] = (h * svd.v[(j, c)]) as f32;
        }
        for row in 0..m {
            b[row * k + c] = (h * svd.u[(row, c)]) as f32;
        }
    }
    // ‖ΔW − B·A‖_F with the stored (f32) factors, ΔW recomputed in f64.
    let at = Mat::<f64>::from_fn(n, k, |j, c| a[c * n + j] as f64);
    let bt = Mat::<f64>::from_fn(k, m, |c, row| b[row * k + c] as f64);
    let rows = rows_per_block(m, n);
    let mut ba = vec![0f64; rows * n];
    let mut esq = 0f64;
    fold_blocks(base, tb, &sum, m, n, |r0, nr, blk| {
        let ba = &mut ba[..nr * n];
        if k == 0 {
            ba.fill(0.0);
        } else {
            faer::linalg::matmul::matmul(
                MatMut::from_column_major_slice_mut(ba, n, nr),
                Accum::Replace,
                at.as_ref(),
                bt.as_ref().subcols(r0, nr),
                1.0,
                Par::Seq,
            );
        }
        let w = &w0[r0 * n..(r0 + nr) * n];
        for ((x, w), p) in blk.iter().zip(w).zip(ba.iter()) {
            let e = (x - *w as f64) - p;
            esq += e * e;
        }
        Ok(())
    })?;
    let err = esq.sqrt();
    let report = LoraTarget {
        module: module.clone(),
        shape: [m, n],
        kept_rank: k,
        delta_fro: dsq.sqrt(),
        rel_error: if dsq > 0.0 { err / dsq.sqrt() } else { 0.0 },
        rel_error_to_w0: if w0sq > 0.0 { err / w0sq.sqrt() } else { 0.0 },
        svd_max_residual: svd.residuals.iter().copied().fold(0.0, f64::max),
        svd_converged: svd.converged,
    };
    Ok((a, b, report))
}
