//! GSE initialization of one target, and the streaming run over a checkpoint.
//!
//! Shapes: W0 is `[m, n]` (out × in), row-major as stored. Thin SVD
//! `W0 = U Σ Vᵀ` truncated to the top r = G·r_g + E·d triplets (certified, see
//! `crate::svd`). Expert e covers a slice of the spectrum (generalized first, then
//! specialized) and stores `B_e [m, rank_e]`, `A_e [rank_e, n]` with scale `s_e`:
//!
//! - convention `paper`: `B = √(1/s)·U Σ^{1/2}`, `A = √(1/s)·Σ^{1/2} Vᵀ`, so
//!   `s·B·A = U Σ Vᵀ` of the slice; `s_g` given; specialized `s_i = s_base·C/Tr(Σ_i)`
//!   with `C = (1/E)Σ_j Tr(Σ_j)` (trace-inverse) or `s_base` (constant); residual
//!   `W_res = (1/G)Σ_j s_g B_j A_j + (1/E)Σ_i s_i B_i A_i`.
//! - convention `reference` (the public PyTorch code): `s_e = √(3ηn/r_e)`,
//!   `B = U·diag(√(σ/(sρ)))`, `A = diag(√(σ/(sρ)))·Vᵀ`, so `s·B·A = UΣVᵀ/ρ`;
//!   residual `W_res = init_cof·Σ_e s_e B_e A_e`.
//!
//! `W̃0 = W0 − W_res` is computed in f64 **from the factors as stored** (after their
//! rounding to the adapter dtype) and rounded once to the base dtype, so the stored
//! backbone plus the stored experts reproduce W0 in expectation up to that one
//! rounding. Every random draw (SVD start, router) is seeded by `--seed` and the
//! tensor name.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use faer::{Mat, MatRef};
use serde::Serialize;

use crate::error::{Error, Result};
use crate::gse::adapter::{AdapterConfig, AdapterSpec, FileLayout, Init, TargetFactors};
use crate::gse::factors::{self, Rounding, Spectrum, STREAM_NO_SVD_B, STREAM_ROUTER, STREAM_SVD};
use crate::gse::fold::adjusted;
use crate::gse::layer::Expert;
use crate::gse::scales::{noise_floor_per_rank, scales};
use crate::io::checkpoint::{Checkpoint, TensorInfo};
use crate::io::dtype::FloatDtype;
use crate::io::writer::{DeferredSafetensorsWriter, MirrorWriter};
use crate::model::plan::{Plan, Slot, Target};
use crate::svd::SvdOptions;
use crate::util::progress::Reporter;
use crate::util::rng::Rng;
use crate::util::sumsq::SquareSum;

/// The smallest σ₁ a target may have to be initialized: 2⁻¹⁰⁰ ≈ 7.9e-31, so that
/// `ε_f32·σ₁` is still a normal f32 (≥ 2⁻¹²⁶) and every certificate holds.
pub const MIN_SIGMA1: f64 = 7.888609052210118e-31;

/// Time spent per stage on one target (seconds of one worker).
#[derive(Clone, Copy, Debug, Default, Serialize, serde::Deserialize)]
pub struct Timing {
    pub decode: f64,
    pub svd: f64,
    pub factors: f64,
    pub backbone: f64,
}

/// What `init_report.json` says about one target.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct TargetReport {
    pub name: String,
    pub shape: [usize; 2],
    pub kind: String,
    pub singular_values: Vec<f64>,
    pub residuals: Vec<f64>,
    pub max_residual: f64,
    pub passes: usize,
    pub converged: bool,
    pub scaling: Vec<f64>,
    pub skipped: Option<String>,
    pub seconds: Timing,
    /// `‖W0‖_F`, so that a reader can tell how much of the weight the kept
    /// singular values hold (`Σσ²/‖W0‖²`, `gse report`).
    #[serde(default)]
    pub frobenius: f64,
}

/// The result of one target: its adapter tensors, W̃0 bytes, and report.
pub struct TargetOutcome {
    pub adapter: Vec<(crate::io::TensorMeta, Vec<u8>)>,
    /// W̃0 in the base dtype, as the target's elements of its tensor are stored (an
    /// expert's slice of a fused tensor in that tensor's orientation); `None` when
    /// skipped (W0 is then kept as it is).
    pub base: Option<Vec<u8>>,
    pub report: TargetReport,
    /// BLAKE3 of the target's tensor (its stored bytes, hex) when the worker hashed it
    /// while reading it: an adapter-only init of a whole-tensor target, whose writer
    /// then need not read the tensor a second time for `original.tensors`.
    pub hash: Option<String>,
}

/// Settings of a run that the per-target computation needs.
#[derive(Clone, Debug)]
pub struct InitSettings {
    pub config: AdapterConfig,
    pub svd: SvdOptions,
    /// `None`: W̃0 keeps each target's input dtype.
    pub base_dtype: Option<FloatDtype>,
    /// What PEFT's `adapter_config.json` of a PiSSA or OLoRA init needs.
    pub peft: Option<PeftInit>,
}

/// The parts of PEFT's `adapter_config.json` that gse's config does not hold.
#[derive(Clone, Debug)]
pub struct PeftInit {
    /// `lora_alpha` as the user gave it (`s_g = α/r` is its quotient).
    pub alpha: f64,
    /// `base_model_name_or_path`: the hub id, or the absolute path of the model.
    pub base_model_name: String,
    /// The model's `config.json` (its `architectures` give `task_type`).
    pub model_config: Option<serde_json::Value>,
}

impl InitSettings {
    /// The settings of an init by `spec` (the config's `target_modules` stay empty:
    /// [`run`] returns the config with the targets it initialized).
    pub fn new(spec: &AdapterSpec) -> InitSettings {
        InitSettings {
            config: AdapterConfig::new(spec, Vec::new(), true),
            svd: spec.svd.clone(),
            base_dtype: spec.base_dtype.dtype(),
            peft: None,
        }
    }

    /// The settings an adapter config records (a sharded run's parts carry it).
    pub fn from_config(config: &AdapterConfig) -> InitSettings {
        InitSettings {
            config: config.clone(),
            svd: SvdOptions {
                method: config.svd.method,
                tol: config.svd.tol,
                max_passes: config.svd.max_passes,
                ..SvdOptions::default()
            },
            base_dtype: config.base_dtype.dtype(),
            peft: None,
        }
    }

    pub fn base_dtype_of(&self, input: FloatDtype) -> FloatDtype {
        self.base_dtype.unwrap_or(input)
    }

    /// Whether the output holds `base/` (the config records no original to rebuild
    /// `W̃0` from).
    pub fn store_base(&self) -> bool {
        self.config.original.is_none()
    }
}

/// Initializes one target from its decoded weight `w0` (`[m, n]` row-major f32) and
/// `Σ w0²` (`sumsq`, in [`SquareSum`]'s order: taken in the read that decodes `w0`).
pub fn init_target(
    set: &InitSettings,
    t: &Target,
    w0: &[f32],
    sumsq: f64,
    decode_s: f64,
) -> Result<TargetOutcome> {
    let cfg = &set.config;
    let layout = cfg.layout();
    let (m, n) = (t.shape[0], t.shape[1]);
    let (g, e) = (layout.num_generalized, layout.num_specialized);
    let rounding = Rounding::To(cfg.adapter_dtype.dtype());
    let mut timing = Timing {
        decode: decode_s,
        ..Default::default()
    };
    let seed = cfg.seed;

    // 1. Truncated SVD (skipped by the no-SVD ablation).
    let t0 = Instant::now();
    let (sigma, u, v, residuals, passes, converged) = if cfg.init == Init::Qr {
        // OLoRA: no spectrum; the QR is computed with the factors (step 2).
        (
            Vec::new(),
            Mat::zeros(m, 0),
            Mat::zeros(n, 0),
            Vec::new(),
            0,
            true,
        )
    } else if cfg.init == Init::Svd {
        let mut opts = set.svd.clone();
        opts.rank = cfg.rank;
        opts.seed = Rng::for_tensor(seed, &t.name, STREAM_SVD).next_u64();
        let w = MatRef::from_row_major_slice(w0, m, n);
        let svd = crate::svd::svd(w, &opts).map_err(|e| Error::Svd {
            tensor: t.name.clone(),
            reason: e.to_string(),
        })?;
        (
            svd.s,
            svd.u,
            svd.v,
            svd.residuals,
            svd.passes,
            svd.converged,
        )
    } else {
        (
            vec![0.0; cfg.rank],
            Mat::zeros(m, cfg.rank),
            Mat::zeros(n, cfg.rank),
            vec![0.0; cfg.rank],
            0,
            true,
        )
    };
    timing.svd = t0.elapsed().as_secs_f64();

    let t1 = Instant::now();
    let floor = noise_floor_per_rank(m, n, sigma.first().copied().unwrap_or(0.0));
    let mut report = TargetReport {
        name: t.name.clone(),
        shape: t.shape,
        kind: t.kind.clone(),
        singular_values: sigma.clone(),
        max_residual: residuals.iter().cloned().fold(0.0, f64::max),
        residuals,
        passes,
        converged,
        scaling: Vec::new(),
        skipped: None,
        seconds: timing,
        frobenius: sumsq.sqrt(),
    };
    // A weight whose σ₁ is near the bottom of f32's normal range cannot be factored in
    // f32 storage (σ and the factors lose their precision to subnormals, and no
    // certificate relative to σ₁ can hold): kept unchanged, like a rank-deficient one.
    let sigma1 = sigma.first().copied().unwrap_or(0.0);
    let scaled = if cfg.init == Init::Svd && (sigma1.is_nan() || sigma1 < MIN_SIGMA1) {
        Err(format!(
            "σ₁ = {sigma1:.3e} is below {MIN_SIGMA1:.1e}: the weight is zero or too small to factor in f32"
        ))
    } else {
        scales(cfg, &sigma, n, floor)
    };
    // Scales are stored as f32: round them once here so the factors and W̃0 are built
    // from the stored values (otherwise W̃0 + Σ s_stored·B·A misses W0 by ~2⁻²⁴·|W_res|).
    let s = match scaled {
        Ok(s) => s.into_iter().map(|x| x as f32 as f64).collect::<Vec<f64>>(),
        Err(reason) => {
            report.skipped = Some(reason);
            report.seconds.factors = t1.elapsed().as_secs_f64();
            return Ok(TargetOutcome {
                adapter: Vec::new(),
                base: None,
                report,
                hash: None,
            });
        }
    };
    report.scaling = s.clone();

    // 2. Factors in f64, rounded once to the adapter dtype.
    let slices = layout.slices();
    let experts = if cfg.init == Init::Qr {
        let w = MatRef::from_row_major_slice(w0, m, n);
        factors::qr_experts(w, cfg.rank, s[0], rounding)
    } else if cfg.init == Init::Svd {
        let spectrum = Spectrum {
            sigma: &sigma,
            u: u.as_ref(),
            v: v.as_ref(),
        };
        factors::svd_experts(&spectrum, &slices, &s, cfg.rho(), rounding)
    } else {
        let ranks: Vec<usize> = slices.iter().map(|&(_, rk)| rk).collect();
        let mut brng = Rng::for_tensor(seed, &t.name, STREAM_NO_SVD_B);
        factors::no_svd_experts(m, n, &ranks, &s, cfg.router_std, &mut brng, rounding)
    };
    let mut rng = Rng::for_tensor(seed, &t.name, STREAM_ROUTER);
    let router = factors::router(e, n, cfg.convention, cfg.router_std, &mut rng, rounding);
    let f32s = |v: &[f64]| -> Vec<f32> { v.iter().map(|&x| x as f32).collect() };
    let stack = |ex: &[Expert], a: bool| -> Vec<f32> {
        ex.iter()
            .flat_map(|x| f32s(if a { &x.a } else { &x.b }))
            .collect()
    };
    let factors = TargetFactors {
        module: t.module.clone(),
        m,
        n,
        gen_a: stack(&experts[..g], true),
        gen_b: stack(&experts[..g], false),
        spec_a: stack(&experts[g..], true),
        spec_b: stack(&experts[g..], false),
        router: f32s(&router),
        scaling: s.iter().map(|&x| x as f32).collect(),
        sigma: sigma.iter().map(|&x| x as f32).collect(),
    };
    // Checked before anything is written: flags such as a tiny `--s-base` or a huge
    // `--router-std` can push a factor beyond f32.
    if let Some((key, index, value)) = factors.non_finite().into_iter().next() {
        return Err(Error::Numeric {
            tensor: key,
            reason: format!(
                "element {index} would be stored as {value} (check `--s-g`, `--s-base` and `--router-std`)"
            ),
        });
    }
    timing.factors = t1.elapsed().as_secs_f64();

    // 3. W̃0 = W0 − Σ_e c_e s_e B̂_e Â_e in f64 from the stored factors, rounded once.
    let t2 = Instant::now();
    let base_dt = set.base_dtype_of(t.dtype);
    let base = if !set.store_base() {
        // Adapter-only: W̃0 is rebuilt from the original when it is needed.
        None
    } else if cfg.init.adjusts() {
        Some(
            adjusted(cfg, &factors, w0, base_dt).map_err(|reason| Error::Numeric {
                tensor: t.name.clone(),
                reason,
            })?,
        )
    } else if base_dt == t.dtype {
        None
    } else {
        Some(base_dt.encode(w0))
    };
    timing.backbone = t2.elapsed().as_secs_f64();
    report.seconds = timing;

    // 4. Adapter tensors, in the key order of the format (values already rounded).
    Ok(TargetOutcome {
        adapter: factors.encode(cfg),
        base,
        report,
        hash: None,
    })
}

/// Totals of a run, for the summary line and `init_report.json`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RunSummary {
    pub targets: usize,
    pub skipped: usize,
    pub not_converged: usize,
    pub worst_residual: f64,
    pub worst_residual_tensor: String,
    pub bytes_read: u64,
    pub bytes_written: u64,
    pub wall_seconds: f64,
    /// Summed over workers (CPU seconds per stage).
    pub stage_seconds: StageSeconds,
}

#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct StageSeconds {
    pub decode: f64,
    pub svd: f64,
    pub factors: f64,
    pub backbone: f64,
    /// Time the (single) writer spent writing and copying, wall-clock.
    pub write: f64,
}

/// The writer side of an init: `base/` mirrored from the checkpoint with each target's
/// `W̃0`, the expert tensors appended to `adapter_model.safetensors`, the reports,
/// then `adapter_config.json` and `init_report.json`. It is the sink of a streaming
/// pass (`crate::model::pass`, which releases each piece once written) over every
/// piece of the checkpoint in storage order, with the outcome of each target: from
/// [`compute`] in [`run`], or from the parts of a sharded run in `gse::shard::join`,
/// so that both write the same bytes.
pub struct Assembler<'a> {
    ck: &'a Checkpoint,
    settings: &'a InitSettings,
    rep: &'a Reporter,
    dir: PathBuf,
    /// `base/`; `None` for an adapter-only output, which records hashes instead.
    mirror: Option<MirrorWriter<'a>>,
    /// Tensors holding targets: `base/` stores them in the base dtype.
    targeted: HashSet<String>,
    hashes: serde_json::Map<String, serde_json::Value>,
    adapter: DeferredSafetensorsWriter,
    reports: Vec<TargetReport>,
    targets: usize,
    write_s: f64,
    bar: indicatif::ProgressBar,
    start: Instant,
}

impl<'a> Assembler<'a> {
    /// Starts the output in `dir` (a staging directory the caller commits).
    pub fn new(
        ck: &'a Checkpoint,
        plan: &Plan,
        settings: &'a InitSettings,
        dir: &Path,
        rep: &'a Reporter,
    ) -> Result<Self> {
        let targeted: HashSet<String> = plan.targets.iter().map(|t| t.tensor.clone()).collect();
        let mirror = if settings.store_base() {
            let base_dir = dir.join(crate::gse::adapter::BASE_DIR);
            std::fs::create_dir(&base_dir)
                .map_err(|e| Error::io("create directory", &base_dir, e))?;
            let base_dtype = settings.base_dtype;
            Some(MirrorWriter::new(ck, &base_dir, |t| {
                match (targeted.contains(&t.name), base_dtype) {
                    (true, Some(dt)) => dt.to_safetensors(),
                    _ => t.dtype,
                }
            }))
        } else {
            None
        };
        let adapter =
            DeferredSafetensorsWriter::create(&dir.join(crate::gse::adapter::MODEL_FILE))?;
        Ok(Assembler {
            ck,
            settings,
            rep,
            dir: dir.to_path_buf(),
            mirror,
            targeted,
            hashes: serde_json::Map::new(),
            adapter,
            reports: Vec::new(),
            targets: plan.targets.len(),
            write_s: 0.0,
            bar: rep.bytes_bar(ck.total_bytes(), "init"),
            start: Instant::now(),
        })
    }

    /// The next piece of the checkpoint (storage order, see
    /// [`crate::model::plan::Plan::pieces`]): the bytes `part` of tensor `t` and, for
    /// a target, its outcome.
    pub fn put(
        &mut self,
        t: &TensorInfo,
        part: std::ops::Range<usize>,
        outcome: Option<TargetOutcome>,
    ) -> Result<()> {
        let (ck, tw) = (self.ck, Instant::now());
        let Some(mirror) = &mut self.mirror else {
            if part.start == 0 {
                let hash = match outcome.as_ref().and_then(|o| o.hash.clone()) {
                    Some(h) => h,
                    None => crate::gse::original::tensor_hash(ck, t),
                };
                self.hashes.insert(t.name.clone(), hash.into());
            }
            return self.put_adapter(part, outcome, tw);
        };
        match outcome.as_ref().and_then(|o| o.base.as_ref()) {
            Some(b) => mirror.write_part(t, b)?,
            None => {
                // The input as it is, in the base dtype where the tensor holds targets.
                let raw = &ck.bytes(t)[part.clone()];
                match t.float_dtype().filter(|_| self.targeted.contains(&t.name)) {
                    Some(input) if self.settings.base_dtype_of(input) != input => mirror
                        .write_part(
                            t,
                            &self
                                .settings
                                .base_dtype_of(input)
                                .encode(&input.decode(raw)),
                        )?,
                    // Copied chunk by chunk, so a large untouched tensor (the 1.2 GB
                    // embedding of an 8B) does not stay resident as a whole.
                    _ => {
                        ck.stream(t, part.clone(), |c| mirror.write_part(t, c).map(drop))?;
                        true
                    }
                }
            }
        };
        self.put_adapter(part, outcome, tw)
    }

    /// The adapter side of [`Assembler::put`]: a target's tensors and its report.
    fn put_adapter(
        &mut self,
        part: std::ops::Range<usize>,
        outcome: Option<TargetOutcome>,
        tw: Instant,
    ) -> Result<()> {
        if let Some(o) = outcome {
            for (meta, bytes) in &o.adapter {
                self.adapter
                    .write(&meta.name, meta.dtype, &meta.shape, bytes)?;
            }
            let r = o.report;
            warn_about(self.rep, &r, self.settings.svd.tol);
            self.reports.push(r);
            self.bar
                .set_message(format!("init {}/{}", self.reports.len(), self.targets));
        }
        self.bar.inc(part.len() as u64);
        self.write_s += tw.elapsed().as_secs_f64();
        Ok(())
    }

    /// Finishes every file; the config lists the targets that were initialized.
    pub fn finish(mut self) -> Result<(RunSummary, AdapterConfig)> {
        let tw = Instant::now();
        let base_bytes = match self.mirror.take() {
            Some(mirror) => {
                let bytes = mirror.finish()?;
                if !matches!(self.ck.source, crate::io::checkpoint::Source::File(_)) {
                    crate::model::modules::copy_module_folders(
                        &self.ck.dir,
                        &self.dir.join(crate::gse::adapter::BASE_DIR),
                    )?;
                }
                bytes
            }
            None => 0,
        };
        let layout = self.settings.config.file_layout;
        let adapter = self
            .adapter
            .finish(Some(crate::gse::adapter::file_metadata_of(layout)))?;
        let adapter_bytes = adapter.data_bytes;
        // An adapter-only directory records its initial factors' hash: they define W̃0.
        let adapter_hash = self
            .settings
            .config
            .original
            .as_ref()
            .map(|_| adapter.blake3);
        self.write_s += tw.elapsed().as_secs_f64();
        self.bar.finish_and_clear();
        let reports = &self.reports;
        let mut summary = RunSummary::default();
        let mut config = self.settings.config.clone();
        config.target_modules = reports
            .iter()
            .filter(|r| r.skipped.is_none())
            .map(|r| {
                r.name
                    .strip_suffix(".weight")
                    .unwrap_or(&r.name)
                    .to_string()
            })
            .collect();
        summary.targets = config.target_modules.len();
        if let Some(o) = &mut config.original {
            o.tensors = std::mem::take(&mut self.hashes);
            o.init_adapter = adapter_hash;
            o.skipped = reports
                .iter()
                .filter(|r| r.skipped.is_some())
                .map(|r| r.name.clone())
                .collect();
        }
        if config.target_modules.is_empty() {
            let why = reports
                .iter()
                .find_map(|r| r.skipped.as_ref().map(|w| format!("`{}`: {w}", r.name)))
                .unwrap_or_default();
            return Err(Error::Usage(format!(
                "no target could be initialized: all {} were skipped ({why}); an adapter needs at least one",
                reports.len()
            )));
        }
        summary.skipped = reports.iter().filter(|r| r.skipped.is_some()).count();
        summary.not_converged = reports
            .iter()
            .filter(|r| r.skipped.is_none() && !r.converged)
            .count();
        for r in reports {
            let st = &mut summary.stage_seconds;
            st.decode += r.seconds.decode;
            st.svd += r.seconds.svd;
            st.factors += r.seconds.factors;
            st.backbone += r.seconds.backbone;
            if r.max_residual >= summary.worst_residual {
                summary.worst_residual = r.max_residual;
                summary.worst_residual_tensor = r.name.clone();
            }
        }
        summary.stage_seconds.write = self.write_s;
        summary.bytes_read = self.ck.total_bytes();
        summary.bytes_written = base_bytes + adapter_bytes;
        summary.wall_seconds = self.start.elapsed().as_secs_f64();
        let gse_config = serde_json::to_value(&config).unwrap_or_default();
        match layout {
            FileLayout::Gse => crate::io::writer::write_json(
                &self.dir.join(crate::gse::adapter::CONFIG_FILE),
                &gse_config,
            )?,
            FileLayout::PeftLora => {
                let p = self.settings.peft.as_ref().ok_or_else(|| {
                    Error::Usage("internal: a PEFT-layout init without its PEFT settings".into())
                })?;
                // PEFT's config for PEFT, gse's beside it (PEFT warns about keys it
                // does not know, so gse's record is a file of its own).
                let modules: Vec<String> = config
                    .target_modules
                    .iter()
                    .map(|m| config.peft_module(m).into_owned())
                    .collect();
                let modules: Vec<&str> = modules.iter().map(String::as_str).collect();
                let empty = serde_json::Map::new();
                let peft = crate::gse::peft::lora_config(&crate::gse::peft::LoraConfig {
                    r: config.rank,
                    alpha: p.alpha,
                    target_modules: &modules,
                    target_parameters: &[],
                    rank_pattern: &empty,
                    alpha_pattern: &empty,
                    modules_to_save: &[],
                    base_model_name: &p.base_model_name,
                    model_config: p.model_config.as_ref(),
                });
                crate::io::writer::write_json(
                    &self.dir.join(crate::gse::adapter::CONFIG_FILE),
                    &peft,
                )?;
                crate::io::writer::write_json(
                    &self.dir.join(crate::gse::adapter::GSE_CONFIG_FILE),
                    &gse_config,
                )?;
            }
        }
        crate::io::writer::write_json(
            &self.dir.join(crate::gse::adapter::REPORT_FILE),
            &serde_json::json!({ "schema": 1, "summary": summary, "targets": reports }),
        )?;
        Ok((summary, config))
    }
}

/// Says on stderr what a target's report means for the user: skipped, or not certified.
pub fn warn_about(rep: &Reporter, r: &TargetReport, tol: f64) {
    if let Some(why) = &r.skipped {
        rep.warn(&format!(
            "skipped `{}`: {why}; its weight is kept unchanged",
            r.name
        ));
    } else if !r.converged {
        rep.warn(&format!(
            "`{}`: SVD certificate not met after {} passes (worst residual {:.2e} > tol {:.1e})",
            r.name, r.passes, r.max_residual, tol
        ));
    }
}

/// Decodes and initializes target `target` of tensor `t` of `ck` (the per-target job
/// of every init); `largest` is the run's [`Plan::largest_target`].
pub fn compute(
    ck: &Checkpoint,
    settings: &InitSettings,
    t: &TensorInfo,
    target: &Target,
    largest: usize,
) -> Result<TargetOutcome> {
    thread_local! {
        /// The worker's W0 buffer, reused from target to target: a fresh 100 MB
        /// allocation per target was mapped and zeroed page by page each time.
        static W0: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    let t0 = Instant::now();
    let input = ck.float_dtype(t)?;
    // An adapter-only init records every input tensor's hash; a whole-tensor target's
    // is taken here, in the read that decodes it.
    let mut hasher =
        (!settings.store_base() && target.slot == Slot::Whole).then(blake3::Hasher::new);
    // ‖W0‖_F for the report, summed chunk by chunk in the read, while each chunk is in
    // cache (afterwards a pass over W0 from memory: 6 ms of a 9728×2560 target).
    let mut squares = SquareSum::default();
    let mut o = W0.with_borrow_mut(|w0| {
        // Sized once for the run's largest target: grown target by target, a worker's
        // buffer faulted in 4.2 to 99.6 MB four or five times over (213 MB a worker
        // on the 4B, docs/PERFORMANCE.md).
        if w0.capacity() < largest {
            *w0 = Vec::new();
            w0.reserve_exact(largest);
        }
        target.read_into(ck, t, w0, hasher.as_mut(), Some(&mut squares))?;
        let decode = t0.elapsed().as_secs_f64();
        init_target(settings, target, w0, squares.total(), decode)
    })?;
    o.hash = hasher.map(|h| h.finalize().to_hex().to_string());
    let size = settings.base_dtype_of(input).size();
    o.base = o.base.map(|b| target.stored(b, size));
    Ok(o)
}

/// Runs the whole init: streams every tensor of `ck` in storage order through the
/// worker pool, writes `dir/base/` (mirroring `ck`), `dir/adapter_model.safetensors`,
/// `dir/adapter_config.json` and `dir/init_report.json` ([`Assembler`]). `dir` is a
/// staging directory; the caller commits it.
pub fn run(
    ck: &Checkpoint,
    plan: &Plan,
    settings: &InitSettings,
    dir: &Path,
    threads: usize,
    rep: &Reporter,
) -> Result<(RunSummary, AdapterConfig)> {
    let mut out = Assembler::new(ck, plan, settings, dir, rep)?;
    let items = plan.pieces(ck.storage_order());
    let largest = plan.largest_target();
    crate::model::pass::run(
        &items,
        threads,
        &[ck],
        |p| match p.target {
            None => Ok(None),
            Some(i) => compute(
                ck,
                settings,
                &ck.tensors[p.tensor],
                &plan.targets[i],
                largest,
            )
            .map(Some),
        },
        |p, outcome| out.put(&ck.tensors[p.tensor], p.bytes.clone(), outcome),
    )?;
    out.finish()
}
