//! Folding GSE experts back into dense weights, and exporting the change as a PEFT
//! LoRA adapter.
//!
//! Shapes: a target `P.weight` is `[m, n]` (out × in). Expert e stores `A_e`
//! `[rank_e, n]`, `B_e` `[m, rank_e]` and a scale `s_e` (see [`crate::gse::adapter`]). A
//! merge folds, per target, with expert weights `ω_e`:
//!
//! `W = W̃0 + Σ_e ω_e · s_e · B_e A_e`,
//!
//! computed in f64 over blocks of rows (about 8 MB of f64 workspace whatever the
//! weight's size) from the stored factors and rounded **once** to the output dtype.
//! The weights `ω` come from a [`Routing`]: `uniform` is the forward pass's expected
//! weight under symmetric routing (`1/G` per generalized expert, `1/E` per
//! specialized expert, for both conventions), `stats` replaces `1/E` by measured mean
//! routing weights `p̄_i`, `generalized-only` drops the specialized experts. Routing is
//! input-dependent, so any merge of routed experts reproduces the layer only in
//! expectation (docs/merge.md).
//!
//! A LoRA export takes `ΔW = W_merged − W0` (f64, unrounded merge) against the
//! original `W0`, its truncated SVD `U_R Σ_R V_Rᵀ` (certified, [`crate::svd`]) and
//! writes PEFT's `lora_A = Σ_R^{1/2} V_Rᵀ` `[R, n]`, `lora_B = U_R Σ_R^{1/2}` `[m, R]`
//! with `lora_alpha = r = R` (scaling 1), in f32 (formats/peft-lora.md).

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::time::Instant;

use faer::{Accum, Mat, MatMut, MatRef, Par};
use safetensors::Dtype;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::gse::adapter::{Adapter, AdapterConfig, TargetFactors};
use crate::gse::init::slice_of;
use crate::io::checkpoint::{Checkpoint, TensorInfo};
use crate::io::dtype::FloatDtype;
use crate::io::TensorMeta;
use crate::svd::{SvdMethod, SvdOptions};
use crate::util::progress::Reporter;
use crate::util::rng::Rng;

/// Tolerance on `Σ_i p̄_i = 1` in a routing-statistics file.
pub const STATS_SUM_TOL: f64 = 1e-6;

static EMPTY: serde_json::Value = serde_json::Value::Array(Vec::new());

/// Σ_e coef_e · s_e · B_e A_e of one target, held as the stacked factors
/// `Aᵀ` (n × r') and `(coef·s·B)ᵀ` (r' × m) of the experts with a non-zero coefficient.
pub struct ExpertSum {
    m: usize,
    n: usize,
    at: Mat<f64>,
    bwt: Mat<f64>,
}

impl ExpertSum {
    /// `coef` has one entry per expert (generalized first, then specialized).
    pub fn new(cfg: &AdapterConfig, f: &TargetFactors, coef: &[f64]) -> ExpertSum {
        let (m, n) = (f.m, f.n);
        let used: Vec<usize> = (0..coef.len()).filter(|&e| coef[e] != 0.0).collect();
        let r: usize = used.iter().map(|&e| slice_of(cfg, e).1).sum();
        let mut at = Mat::<f64>::zeros(n, r);
        let mut bwt = Mat::<f64>::zeros(r, m);
        let mut col = 0;
        for &e in &used {
            let (a, b, s) = f.expert(cfg, e);
            let rk = slice_of(cfg, e).1;
            // Same product order as `init::backbone`: (coef·s) first, then ·B.
            let w = coef[e] * s as f64;
            for c in 0..rk {
                for j in 0..n {
                    at[(j, col)] = a[c * n + j] as f64;
                }
                for i in 0..m {
                    bwt[(col, i)] = w * b[i * rk + c] as f64;
                }
                col += 1;
            }
        }
        ExpertSum { m, n, at, bwt }
    }

    /// Rank of the stacked product (0 when every coefficient is zero).
    pub fn rank(&self) -> usize {
        self.at.ncols()
    }

    /// Rows `r0 .. r0 + nr` of the sum, row-major, into `out` (`nr·n` values).
    pub fn rows(&self, r0: usize, nr: usize, out: &mut [f64]) {
        assert!(r0 + nr <= self.m && out.len() == nr * self.n);
        if self.rank() == 0 {
            out.fill(0.0);
            return;
        }
        // Column-major n × nr is row-major nr × n.
        let dst = MatMut::from_column_major_slice_mut(out, self.n, nr);
        faer::linalg::matmul::matmul(
            dst,
            Accum::Replace,
            self.at.as_ref(),
            self.bwt.as_ref().subcols(r0, nr),
            1.0,
            Par::Seq,
        );
    }
}

/// Rows per block so that a block of f64 is about 8 MB (`2^20` values).
pub fn rows_per_block(m: usize, n: usize) -> usize {
    (1usize << 20).div_ceil(n.max(1)).clamp(1, m.max(1))
}

/// Expected weight of expert e in the forward pass under symmetric routing:
/// `1/G` (generalized, always on, averaged) or `1/E` (specialized), both conventions.
pub fn expected_weight(cfg: &AdapterConfig, e: usize) -> f64 {
    let (g, ne) = (cfg.num_generalized_experts, cfg.num_specialized_experts);
    if e < g {
        1.0 / g as f64
    } else {
        1.0 / ne as f64
    }
}

/// How the routed experts are weighted when folded.
#[derive(Clone, Debug)]
pub enum Routing {
    /// `1/E` each: the expected weight under symmetric routing.
    Uniform,
    /// Measured mean routing weights per target module.
    Stats(RoutingStats),
    /// Specialized experts dropped.
    GeneralizedOnly,
}

impl Routing {
    pub fn name(&self) -> &'static str {
        match self {
            Routing::Uniform => "uniform",
            Routing::Stats(_) => "stats",
            Routing::GeneralizedOnly => "generalized-only",
        }
    }

    /// `ω_e` of every expert of `module` (generalized first).
    pub fn weights(&self, cfg: &AdapterConfig, module: &str) -> Vec<f64> {
        let (g, ne) = (cfg.num_generalized_experts, cfg.num_specialized_experts);
        let mut w: Vec<f64> = (0..g + ne).map(|e| expected_weight(cfg, e)).collect();
        match self {
            Routing::Uniform => {}
            Routing::GeneralizedOnly => w[g..].iter_mut().for_each(|x| *x = 0.0),
            Routing::Stats(s) => {
                if let Some(p) = s.modules.get(module) {
                    w[g..].copy_from_slice(p);
                }
            }
        }
        w
    }
}

/// A validated routing-statistics file (formats/routing-stats.md): module path →
/// E mean routing weights, each ≥ 0, summing to 1 within [`STATS_SUM_TOL`].
#[derive(Clone, Debug)]
pub struct RoutingStats {
    pub modules: HashMap<String, Vec<f64>>,
}

impl RoutingStats {
    /// Reads and validates `path` against the adapter's targets and E.
    pub fn load(path: &Path, cfg: &AdapterConfig) -> Result<RoutingStats> {
        let text = crate::io::file::read_to_string(path)?;
        let bad = |reason: String| Error::BadConfig {
            path: path.to_path_buf(),
            reason,
        };
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| bad(format!("invalid JSON: {e}")))?;
        let obj = v.as_object().ok_or_else(|| {
            bad("not a JSON object (expected module path → array of E routing weights)".into())
        })?;
        let e = cfg.num_specialized_experts;
        let targets: HashSet<&str> = cfg.target_modules.iter().map(String::as_str).collect();
        if let Some(k) = obj.keys().find(|k| !targets.contains(k.as_str())) {
            return Err(bad(format!(
                "module `{k}` is not a target of the adapter (`target_modules` of adapter_config.json)"
            )));
        }
        let mut modules = HashMap::new();
        for m in &cfg.target_modules {
            // Without specialized experts there is nothing to weight: entries may be absent.
            let Some(entry) = obj.get(m).or(if e == 0 { Some(&EMPTY) } else { None }) else {
                return Err(bad(format!("module `{m}` is missing")));
            };
            let arr = entry
                .as_array()
                .ok_or_else(|| bad(format!("module `{m}`: not an array of numbers")))?;
            if arr.len() != e {
                return Err(bad(format!(
                    "module `{m}` has {} weights, expected E = {e} (one per specialized expert)",
                    arr.len()
                )));
            }
            let mut p = Vec::with_capacity(e);
            for (i, x) in arr.iter().enumerate() {
                let x = x.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
                    bad(format!("module `{m}`: weight {i} is not a finite number"))
                })?;
                if x < 0.0 {
                    return Err(bad(format!("module `{m}`: weight {i} is negative ({x})")));
                }
                p.push(x);
            }
            let sum: f64 = p.iter().sum();
            if e > 0 && (sum - 1.0).abs() > STATS_SUM_TOL {
                return Err(bad(format!(
                    "module `{m}`: weights sum to {sum}, not 1 (tolerance {STATS_SUM_TOL:e})"
                )));
            }
            modules.insert(m.clone(), p);
        }
        Ok(RoutingStats { modules })
    }
}

/// What a merge does besides reading the adapter.
#[derive(Clone, Debug)]
pub struct MergeSettings {
    pub routing: Routing,
    /// `None`: each merged weight keeps its dtype in `DIR/base`.
    pub dtype: Option<FloatDtype>,
}

/// The targets of an adapter located in a checkpoint: tensor name → (module, [m, n]).
pub fn locate_targets(
    cfg: &AdapterConfig,
    ck: &Checkpoint,
) -> Result<HashMap<String, (String, [usize; 2])>> {
    let mut out = HashMap::new();
    for module in &cfg.target_modules {
        let name = format!("{module}.weight");
        let t = ck.require(&name)?;
        if t.shape.len() != 2 {
            return Err(Error::Shape {
                tensor: name,
                path: ck.shard_path(t).to_path_buf(),
                expected: vec![0, 0],
                got: t.shape.clone(),
            });
        }
        ck.float_dtype(t)?;
        out.insert(name, (module.clone(), [t.shape[0], t.shape[1]]));
    }
    Ok(out)
}

/// Reads one target's factors and rejects non-finite values, naming the tensor.
pub fn finite_factors(
    adapter: &Adapter,
    module: &str,
    m: usize,
    n: usize,
) -> Result<TargetFactors> {
    let f = adapter.factors(module, m, n)?;
    let keys = crate::gse::adapter::Keys::new(module);
    for (key, v) in [
        (&keys.gen_a, &f.gen_a),
        (&keys.gen_b, &f.gen_b),
        (&keys.spec_a, &f.spec_a),
        (&keys.spec_b, &f.spec_b),
        (&keys.router, &f.router),
        (&keys.scaling, &f.scaling),
    ] {
        if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            let t = adapter.tensors.require(key)?;
            return Err(Error::NonFinite {
                tensor: key.clone(),
                path: adapter.tensors.shard_path(t).to_path_buf(),
                index: i,
                value: *x,
            });
        }
    }
    Ok(f)
}

/// `W̃0 + Σ ω s B A` of one target, row block by row block, handed to `each` in f64
/// (`(first row, rows, values)`).
fn fold_blocks(
    base: &Checkpoint,
    tb: &TensorInfo,
    sum: &ExpertSum,
    m: usize,
    n: usize,
    mut each: impl FnMut(usize, usize, &[f64]) -> Result<()>,
) -> Result<()> {
    let bdt = base.float_dtype(tb)?;
    let bytes = base.bytes(tb);
    let rows = rows_per_block(m, n);
    let mut wt = vec![0f32; rows * n];
    let mut buf = vec![0f64; rows * n];
    let mut r0 = 0;
    while r0 < m {
        let nr = rows.min(m - r0);
        let (wt, blk) = (&mut wt[..nr * n], &mut buf[..nr * n]);
        bdt.decode_into(&bytes[r0 * n * bdt.size()..(r0 + nr) * n * bdt.size()], wt);
        if let Some((i, x)) = wt.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(Error::NonFinite {
                tensor: tb.name.clone(),
                path: base.shard_path(tb).to_path_buf(),
                index: r0 * n + i,
                value: *x,
            });
        }
        sum.rows(r0, nr, blk);
        for (x, w) in blk.iter_mut().zip(wt.iter()) {
            *x += *w as f64;
        }
        each(r0, nr, blk)?;
        r0 += nr;
    }
    Ok(())
}

/// Totals of a checkpoint merge.
#[derive(Clone, Debug, Default, Serialize)]
pub struct MergeSummary {
    pub targets: usize,
    pub tensors: usize,
    pub bytes_read: u64,
    pub bytes_written: u64,
    pub wall_seconds: f64,
}

/// Merges every target of `adapter` into a mirror of `base` (= `DIR/base`) written
/// into `out_dir` (a staging directory the caller commits). Non-target tensors are
/// copied byte for byte; tensors stream through the ordered worker pool.
pub fn merge_checkpoint(
    adapter: &Adapter,
    base: &Checkpoint,
    set: &MergeSettings,
    out_dir: &Path,
    threads: usize,
    rep: &Reporter,
) -> Result<MergeSummary> {
    let start = Instant::now();
    let cfg = &adapter.config;
    let targets = locate_targets(cfg, base)?;
    let out_dtype = |t: &TensorInfo| -> Dtype {
        match (targets.contains_key(&t.name), set.dtype) {
            (true, Some(d)) => d.to_safetensors(),
            _ => t.dtype,
        }
    };
    let mut mirror = crate::io::writer::MirrorWriter::new(base, out_dir, out_dtype);
    let items: Vec<usize> = base
        .shards
        .iter()
        .flat_map(|s| s.tensors.iter().copied())
        .collect();
    let bar = rep.bytes_bar(base.total_bytes(), "merge");
    crate::util::pipeline::ordered_map(
        &items,
        threads,
        2 * threads,
        |_, &i| -> Result<Option<Vec<u8>>> {
            let tb = &base.tensors[i];
            let Some((module, [m, n])) = targets.get(&tb.name) else {
                return Ok(None);
            };
            let (m, n) = (*m, *n);
            let f = finite_factors(adapter, module, m, n)?;
            let sum = ExpertSum::new(cfg, &f, &set.routing.weights(cfg, module));
            let odt = set.dtype.unwrap_or(base.float_dtype(tb)?);
            let mut out = Vec::with_capacity(m * n * odt.size());
            fold_blocks(base, tb, &sum, m, n, |r0, _, blk| {
                let at = out.len();
                odt.encode_f64_into(blk, &mut out);
                let back = odt.decode(&out[at..]);
                if let Some((k, _)) = back.iter().enumerate().find(|(_, x)| !x.is_finite()) {
                    return Err(Error::Numeric {
                        tensor: tb.name.clone(),
                        reason: format!(
                            "merged element {} ({}) overflows {odt}",
                            r0 * n + k,
                            blk[k]
                        ),
                    });
                }
                Ok(())
            })?;
            Ok(Some(out))
        },
        |_, &i, bytes| {
            let t = &base.tensors[i];
            match bytes {
                Some(b) => mirror.write(t, &b)?,
                None => mirror.write(t, base.bytes(t))?,
            }
            base.release(t);
            bar.inc(t.range.len() as u64);
            Ok(())
        },
    )?;
    let written = mirror.finish()?;
    bar.finish_and_clear();
    Ok(MergeSummary {
        targets: targets.len(),
        tensors: base.tensors.len(),
        bytes_read: base.total_bytes(),
        bytes_written: written,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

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
        specs.push(TensorMeta {
            name: peft_key(module, "lora_A"),
            dtype: Dtype::F32,
            shape: vec![r, *n],
        });
        specs.push(TensorMeta {
            name: peft_key(module, "lora_B"),
            dtype: Dtype::F32,
            shape: vec![*m, r],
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
        "rank_pattern": {},
        "alpha_pattern": {},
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

/// One target of [`export_lora`]: `(lora_A [R, n], lora_B [m, R], report)`.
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
    let f = finite_factors(adapter, module, m, n)?;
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
    let mut a = vec![0f32; r * n];
    let mut b = vec![0f32; m * r];
    for c in 0..k {
        let h = svd.s[c].max(0.0).sqrt();
        for j in 0..n {
            a[c * n + j] = (h * svd.v[(j, c)]) as f32;
        }
        for row in 0..m {
            b[row * r + c] = (h * svd.u[(row, c)]) as f32;
        }
    }
    // ‖ΔW − B·A‖_F with the stored (f32) factors, ΔW recomputed in f64.
    let at = Mat::<f64>::from_fn(n, k, |j, c| a[c * n + j] as f64);
    let bt = Mat::<f64>::from_fn(k, m, |c, row| b[row * r + c] as f64);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gse::adapter::{Convention, Init, SpecializedScaling, SvdSettings};

    fn cfg(g: usize, e: usize, d: usize) -> AdapterConfig {
        AdapterConfig {
            format: "gse".into(),
            format_version: 1,
            gse_version: "0".into(),
            convention: Convention::Paper,
            init: Init::Svd,
            rank: (g + e) * d,
            num_experts: g + e,
            num_generalized_experts: g,
            num_specialized_experts: e,
            generalized_rank: d,
            specialized_rank: d,
            top_k: 1,
            s_g: 2.0,
            s_base: 2.0,
            specialized_scaling: SpecializedScaling::TraceInverse,
            router_std: 0.02,
            router_init: String::new(),
            adapter_dtype: FloatDtype::F32,
            base_dtype: "same".into(),
            svd: SvdSettings {
                method: "exact".into(),
                tol: 1e-5,
                max_passes: 64,
            },
            seed: 0,
            base_model: String::new(),
            target_modules: vec!["a".into(), "b".into()],
            rho: None,
            eta: None,
            init_cof: None,
            at_init: true,
        }
    }

    #[test]
    fn expert_sum_matches_a_hand_product() {
        // G = 1, E = 1, d = 1 on a 2 × 3 target: s_0 B_0 A_0 with B_0 = [1, 2]ᵀ,
        // A_0 = [1, 0, -1], s_0 = 2 and s_1 B_1 A_1 with B_1 = [0, 1]ᵀ, A_1 = [3, 3, 3],
        // s_1 = 0.5. Coefficients (1, 2): row 0 = 2·[1, 0, -1] = [2, 0, -2];
        // row 1 = 2·2·[1, 0, -1] + 2·0.5·[3, 3, 3] = [7, 3, -1].
        let c = cfg(1, 1, 1);
        let f = TargetFactors {
            module: "a".into(),
            m: 2,
            n: 3,
            gen_a: vec![1.0, 0.0, -1.0],
            gen_b: vec![1.0, 2.0],
            spec_a: vec![3.0, 3.0, 3.0],
            spec_b: vec![0.0, 1.0],
            router: vec![0.0; 3],
            scaling: vec![2.0, 0.5],
            sigma: vec![0.0; 2],
        };
        let s = ExpertSum::new(&c, &f, &[1.0, 2.0]);
        let mut out = vec![0.0; 6];
        s.rows(0, 2, &mut out);
        assert_eq!(out, vec![2.0, 0.0, -2.0, 7.0, 3.0, -1.0]);
        let mut row1 = vec![0.0; 3];
        s.rows(1, 1, &mut row1);
        assert_eq!(row1, vec![7.0, 3.0, -1.0]);
        // A zero coefficient drops the expert: only 2·s_0 B_0 A_0 remains.
        let s = ExpertSum::new(&c, &f, &[2.0, 0.0]);
        assert_eq!(s.rank(), 1);
        s.rows(0, 2, &mut out);
        assert_eq!(out, vec![4.0, 0.0, -4.0, 8.0, 0.0, -8.0]);
    }

    #[test]
    fn routing_weights() {
        let c = cfg(1, 4, 1);
        assert_eq!(
            Routing::Uniform.weights(&c, "a"),
            vec![1.0, 0.25, 0.25, 0.25, 0.25]
        );
        assert_eq!(
            Routing::GeneralizedOnly.weights(&c, "a"),
            vec![1.0, 0.0, 0.0, 0.0, 0.0]
        );
        let stats = RoutingStats {
            modules: [("a".to_string(), vec![0.1, 0.2, 0.3, 0.4])]
                .into_iter()
                .collect(),
        };
        assert_eq!(
            Routing::Stats(stats).weights(&c, "a"),
            vec![1.0, 0.1, 0.2, 0.3, 0.4]
        );
        // Two generalized experts are averaged: 1/G each.
        assert_eq!(
            Routing::Uniform.weights(&cfg(2, 2, 1), "a"),
            vec![0.5, 0.5, 0.5, 0.5]
        );
    }

    #[test]
    fn stats_validation_names_file_and_module() {
        let c = cfg(1, 2, 1);
        let dir = std::env::temp_dir().join(format!("gse-stats-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("s.json");
        let cases: &[(&str, &str)] = &[
            (r#"{"a": [0.5, 0.5], "b": [1.0, 0.0]}"#, ""),
            (r#"{"a": [0.5, 0.5]}"#, "module `b` is missing"),
            (
                r#"{"a": [0.5, 0.5], "b": [1.0]}"#,
                "module `b` has 1 weights",
            ),
            (r#"{"a": [1.5, -0.5], "b": [1.0, 0.0]}"#, "negative"),
            (r#"{"a": [0.5, 0.5001], "b": [1.0, 0.0]}"#, "sum to"),
            (
                r#"{"a": [0.5, 0.5], "b": [1.0, 0.0], "c": [1.0, 0.0]}"#,
                "module `c` is not a target",
            ),
            (r#"[1, 2]"#, "not a JSON object"),
        ];
        for (text, want) in cases {
            std::fs::write(&p, text).unwrap();
            match RoutingStats::load(&p, &c) {
                Ok(s) => assert!(want.is_empty(), "{text} should fail with {want}: {s:?}"),
                Err(e) => {
                    let msg = e.to_string();
                    assert!(!want.is_empty() && msg.contains(want), "{text}: {msg}");
                    assert!(msg.contains("s.json"), "{msg}");
                }
            }
        }
        // E = 0: nothing to weight, entries may be absent or empty.
        std::fs::write(&p, r#"{"a": []}"#).unwrap();
        assert!(RoutingStats::load(&p, &cfg(1, 0, 1)).is_ok());
        // Within 1e-6 of 1 is accepted.
        std::fs::write(&p, r#"{"a": [0.5, 0.5000005], "b": [1.0, 0.0]}"#).unwrap();
        assert!(RoutingStats::load(&p, &c).is_ok());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
