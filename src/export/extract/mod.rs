//! `gse extract BASE TUNED --out DIR`: a PEFT LoRA adapter holding a full fine-tune's
//! change `ΔW = W_tuned − W_base` of every target (formats/extract.md).
//!
//! Both checkpoints are streamed tensor by tensor through the one pass
//! ([`crate::model::pass`], TUNED read beside BASE), so memory holds the tensors in
//! flight, whatever the checkpoints' size. Per target, ΔW is formed exactly (the two
//! decoded weights subtracted in f64; the f32 matrix the SVD reads is exact for bf16
//! and f16 inputs, one rounding for f32), its top triplets come from the certified
//! truncated SVD ([`crate::svd`]), and PEFT's factors are `lora_A = Σ_k^{1/2} V_kᵀ`
//! `[k, n]`, `lora_B = U_k Σ_k^{1/2}` `[m, k]` in f32 with scaling 1 (`lora_alpha = r`,
//! a target's own rank in `rank_pattern` and `alpha_pattern`). The rank is `--rank R`
//! (less where the spectrum ends first) or, with `--energy e`, the fewest triplets
//! holding `e·‖ΔW‖²_F`. Each target's `‖ΔW − B·A‖_F / ‖ΔW‖_F` is measured with the
//! stored factors against the exact ΔW. Fused MoE expert tensors (`--moe-experts`)
//! become PEFT `ParamWrapper` LoRAs as in the LoRA export; tensors that differ but are
//! no target are listed, and `--modules-to-save` carries their modules.
//!
//! A sharded extract (`--part I/N`, formats/init-shard.md) is the same mechanism as a
//! sharded init (`crate::gse::shard`: the split, the manifest, the checks of `gse
//! join`): part `I` extracts the targets of shard `I` ([`run_part`]: each target's
//! factors alone, under its name), and [`join`] checks the parts, reads both
//! checkpoints again and writes the directory through the writer of a single run
//! ([`write`]), the factors of each tensor's targets read back from the parts
//! instead of computed; the tensors that are no target (compared, listed, carried by
//! `--modules-to-save`) are the join's, as the join of an init takes them from the
//! checkpoint.
//!
//! The parts of a split extraction (`--part I/N`) and their join are in `part`.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use faer::MatRef;
use safetensors::Dtype;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gse::factors::STREAM_SVD;
use crate::gse::fold::rows_per_block;
use crate::gse::shard::{self, Kind, Manifest, Recorded, ADAPTER_PART};
use crate::io::checkpoint::{Checkpoint, TensorInfo};
use crate::io::dtype::FloatDtype;
use crate::io::pages::CHUNK;
use crate::io::writer::DeferredSafetensorsWriter;
use crate::model::plan::{Piece, Plan, Slot, Target, TargetRule};
use crate::svd::SvdOptions;
use crate::util::progress::Reporter;
use crate::util::rng::Rng;

use super::lora_layout::{error_sq, factors_of, nesting, Item, Unit};
use super::peft_lora::{lora_config, LoraConfig};

mod part;

pub use part::*;

/// The file beside the adapter with every target's rank and error.
pub const REPORT_FILE: &str = "extract_report.json";

/// How many singular triplets of ΔW each target keeps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RankRule {
    /// `min(R, out, in)`, fewer where ΔW's spectrum ends first (below).
    Fixed(usize),
    /// The fewest triplets with `Σ_{i≤k} σ_i² ≥ share·‖ΔW‖²_F`, at most `max`
    /// (default `min(out, in)`).
    Energy { share: f64, max: Option<usize> },
}

/// What an extraction needs besides the two checkpoints and the plan.
pub struct ExtractSettings<'a> {
    pub rank: RankRule,
    /// Tolerance, pass bound and engine of the SVD; the seed of each target's start
    /// is derived from `seed` and its name.
    pub svd: SvdOptions,
    pub seed: u64,
    /// Carry the modules of the tensors that differ but are no target.
    pub modules_to_save: bool,
    /// Written to `base_model_name_or_path`.
    pub base_model_name: &'a str,
    /// BASE's `config.json` (its `architectures` give `task_type`).
    pub model_config: Option<&'a serde_json::Value>,
    /// Provenance, in the safetensors `__metadata__`.
    pub exported_by: String,
}

/// What an extraction was asked: the flags that decide its output, as a part records
/// them (`job` of its manifest) and the join reads them back. The run, a part and the
/// join all take their [`ExtractSettings`] and target rule from it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExtractJob {
    /// BASE and TUNED as given (the join opens them: paths every machine sees).
    pub base: String,
    pub tuned: String,
    /// The target rule: `--target`, `--exclude`, `--moe-experts`.
    pub include: Vec<String>,
    pub exclude: Vec<String>,
    pub moe_experts: bool,
    pub rank: RankRule,
    pub svd: SvdOptions,
    pub seed: u64,
    pub modules_to_save: bool,
    pub base_model_name: String,
    pub exported_by: String,
}

impl ExtractJob {
    /// The target rule (resolved on BASE).
    pub fn rule(&self) -> TargetRule {
        TargetRule {
            rank: 0,
            include: self.include.clone(),
            exclude: self.exclude.clone(),
            include_routers: false,
            moe_experts: self.moe_experts,
        }
    }

    /// The settings of the run; `model_config` is BASE's `config.json`.
    pub fn settings<'a>(
        &'a self,
        model_config: Option<&'a serde_json::Value>,
    ) -> ExtractSettings<'a> {
        ExtractSettings {
            rank: self.rank,
            svd: self.svd.clone(),
            seed: self.seed,
            modules_to_save: self.modules_to_save,
            base_model_name: &self.base_model_name,
            model_config,
            exported_by: self.exported_by.clone(),
        }
    }

    /// The plan digest of a sharded extract: the job and the tensors of BASE and TUNED.
    pub fn digest(&self, base: &Checkpoint, tuned: &Checkpoint) -> String {
        shard::digest(
            &serde_json::to_string(self).unwrap_or_default(),
            &[base, tuned],
        )
    }
}

/// One target of an extraction.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ExtractTarget {
    pub module: String,
    pub shape: [usize; 2],
    /// Triplets kept.
    pub rank: usize,
    /// `‖ΔW‖_F`.
    pub delta_fro: f64,
    /// `‖ΔW − B·A‖_F / ‖ΔW‖_F`, B and A as stored (f32), ΔW exact.
    pub rel_error: f64,
    /// `Σ_{i≤k} σ_i² / ‖ΔW‖²_F`.
    pub energy: f64,
    /// The kept singular values.
    pub singular_values: Vec<f64>,
    /// Largest certificate residual (relative to σ₁) and whether it met the tolerance.
    pub svd_max_residual: f64,
    pub svd_converged: bool,
}

/// What an extraction wrote and found.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ExtractSummary {
    /// `r` of the config: R, or with `--energy` the largest rank kept.
    pub rank: usize,
    pub targets: Vec<ExtractTarget>,
    /// Targets whose ΔW is exactly zero: no LoRA.
    pub unchanged: Vec<String>,
    /// Tensors that differ but are no target.
    pub other_changed: Vec<String>,
    /// Modules written whole from TUNED (`modules_to_save`).
    pub modules_to_save: Vec<String>,
    pub max_rel_error: f64,
    pub bytes_read: u64,
    pub bytes_written: u64,
    pub wall_seconds: f64,
}

/// Checks that TUNED holds the tensors of BASE with the same shapes and dtypes (each
/// difference an error naming the tensor and the file).
pub fn check_pair(base: &Checkpoint, tuned: &Checkpoint) -> Result<()> {
    for t in &base.tensors {
        let Some(u) = tuned.get(&t.name) else {
            return Err(Error::TensorNotFound {
                tensor: t.name.clone(),
                path: tuned.display_path(),
            });
        };
        if u.shape != t.shape {
            return Err(Error::Shape {
                tensor: t.name.clone(),
                path: tuned.shard_path(u).to_path_buf(),
                expected: t.shape.clone(),
                got: u.shape.clone(),
            });
        }
        if u.dtype != t.dtype {
            return Err(Error::Mismatch {
                tensor: t.name.clone(),
                path: tuned.shard_path(u).to_path_buf(),
                reason: format!(
                    "dtype {:?}, but {:?} in `{}`: extract compares the weights as stored (convert one of them first)",
                    u.dtype,
                    t.dtype,
                    base.shard_path(t).display()
                ),
            });
        }
    }
    if let Some(u) = tuned.tensors.iter().find(|u| base.get(&u.name).is_none()) {
        return Err(Error::TensorNotFound {
            tensor: u.name.clone(),
            path: base.display_path(),
        });
    }
    Ok(())
}

/// Whether `tb` of `base` and `to` of `tuned` hold the same bytes, compared
/// [`CHUNK`] at a time with both sides released once compared, so that a large tensor
/// that is no target (the 778 MB embedding of a 4B, twice) is never resident whole.
fn same_bytes(base: &Checkpoint, tb: &TensorInfo, tuned: &Checkpoint, to: &TensorInfo) -> bool {
    let (a, b) = (base.bytes(tb), tuned.bytes(to));
    if a.len() != b.len() {
        return false;
    }
    let mut start = 0;
    while start < a.len() {
        let end = (start + CHUNK).min(a.len());
        let same = a[start..end] == b[start..end];
        base.release_range(tb, start..end);
        tuned.release_range(to, start..end);
        if !same {
            return false;
        }
        start = end;
    }
    true
}

/// What one piece (a whole tensor) of the pass gives.
enum Done {
    /// The LoRA of a tensor holding targets: `(lora_A [k·E, n], lora_B [m, k·E], k,
    /// reports)`; `k = 0` when every target of it is unchanged.
    Lora(Vec<f32>, Vec<f32>, usize, Vec<(ExtractTarget, bool)>),
    /// A tensor that is no target, and whether it differs.
    Other(bool),
}

/// Extracts the LoRA of `tuned − base` over the targets of `plan` (resolved on BASE)
/// into `out_dir` (a staging directory): `adapter_model.safetensors`,
/// `adapter_config.json` and [`REPORT_FILE`].
pub fn extract(
    base: &Checkpoint,
    tuned: &Checkpoint,
    plan: &Plan,
    set: &ExtractSettings,
    out_dir: &Path,
    threads: usize,
    rep: &Reporter,
) -> Result<ExtractSummary> {
    write(base, tuned, plan, set, out_dir, threads, rep, |it| {
        it.targets
            .iter()
            .map(|t| {
                let (a, b, report) =
                    extract_target(set, t, &t.read(base, it.tb)?, &t.read(tuned, it.to)?)?;
                Ok((expert_index(t), a, b, report))
            })
            .collect()
    })
}

/// The factors of one target: `(index of the expert (0 for a whole target), lora_A
/// [k, n], lora_B [m, k], report)`.
type Factors = (usize, Vec<f32>, Vec<f32>, ExtractTarget);

fn expert_index(t: &Target) -> usize {
    match t.slot {
        Slot::Whole => 0,
        Slot::Expert { index, .. } => index,
    }
}

fn warn_unconverged(rep: &Reporter, report: &ExtractTarget, tol: f64) {
    if !report.svd_converged {
        rep.warn(&format!(
            "`{}`: SVD certificate of ΔW not met (worst residual {:.2e} > tol {:.1e}); the reported error is measured all the same",
            report.module, report.svd_max_residual, tol
        ));
    }
}

/// The one writer of an extraction, of a run ([`extract`]) and of a join ([`join`]):
/// both checkpoints streamed tensor by tensor, `factors` giving the factors of the
/// targets of each tensor holding targets, the tensors that are no target compared
/// (and carried by `--modules-to-save`), then the config and the report.
#[allow(clippy::too_many_arguments)]
fn write(
    base: &Checkpoint,
    tuned: &Checkpoint,
    plan: &Plan,
    set: &ExtractSettings,
    out_dir: &Path,
    threads: usize,
    rep: &Reporter,
    factors: impl Fn(&Item) -> Result<Vec<Factors>> + Sync,
) -> Result<ExtractSummary> {
    let start = Instant::now();
    check_pair(base, tuned)?;
    let by_tensor = plan.by_tensor();
    let targets: HashMap<&str, Vec<Target>> = by_tensor
        .iter()
        .map(|(&k, ix)| (k, ix.iter().map(|&i| plan.targets[i].clone()).collect()))
        .collect();
    let order: Vec<(usize, &TensorInfo)> = base.storage_order().collect();
    let items: Vec<Item> = order
        .iter()
        .filter_map(|(_, tb)| targets.get(tb.name.as_str()).map(|ts| (*tb, ts)))
        .map(|(tb, ts)| {
            Ok(Item {
                tb,
                to: tuned.require(&tb.name)?,
                targets: ts,
            })
        })
        .collect::<Result<_>>()?;
    let nested = nesting(&items);
    let cap = match set.rank {
        RankRule::Fixed(r) => r,
        RankRule::Energy { max, .. } => max.unwrap_or(usize::MAX),
    };
    let prefixes = crate::model::family::module_prefixes(set.model_config);
    let units: Vec<Unit> = items
        .iter()
        .map(|it| Unit::of(it, cap, &nested, prefixes))
        .collect();
    let item_of: HashMap<&str, usize> = items
        .iter()
        .enumerate()
        .map(|(k, it)| (it.tb.name.as_str(), k))
        .collect();
    // One piece per tensor (a fused tensor whole: its LoRA stacks every expert).
    let pieces: Vec<Piece> = order
        .iter()
        .map(|&(i, t)| Piece {
            tensor: i,
            bytes: 0..t.range.len(),
            target: item_of.get(t.name.as_str()).copied(),
        })
        .collect();
    let model_path = out_dir.join("adapter_model.safetensors");
    let mut writer = DeferredSafetensorsWriter::create(&model_path)?;
    let total: u64 = order.iter().map(|(_, t)| t.range.len() as u64).sum();
    let bar = rep.bytes_bar(total, "extract");
    let mut summary = ExtractSummary::default();
    // (pattern key, rank, fused) of every LoRA written.
    let mut written: Vec<(String, usize, bool)> = Vec::new();
    let beside = crate::model::pass::Beside {
        pieces_of: base,
        other: tuned,
    };
    crate::model::pass::run(
        &pieces,
        threads,
        &[base, &beside],
        |p| {
            let tb = &base.tensors[p.tensor];
            let to = tuned.require(&tb.name)?;
            match p.target {
                Some(k) => Ok(stack(&units[k], factors(&items[k])?)),
                None => Ok(Done::Other(!same_bytes(base, tb, tuned, to))),
            }
        },
        |p, done| {
            let tb = &base.tensors[p.tensor];
            match done {
                Done::Other(differs) => {
                    if differs {
                        summary.other_changed.push(tb.name.clone());
                    }
                }
                Done::Lora(a, b, k, reports) => {
                    for (report, changed) in reports {
                        warn_unconverged(rep, &report, set.svd.tol);
                        if changed {
                            summary.targets.push(report);
                        } else {
                            summary.unchanged.push(report.module);
                        }
                    }
                    if k > 0 {
                        let u = &units[p.target.unwrap_or_default()];
                        let q = k * u.count;
                        writer.write(
                            &u.key_a,
                            Dtype::F32,
                            &[q, u.n],
                            &FloatDtype::F32.encode(&a),
                        )?;
                        writer.write(
                            &u.key_b,
                            Dtype::F32,
                            &[u.m, q],
                            &FloatDtype::F32.encode(&b),
                        )?;
                        written.push((u.pattern_key.clone(), k, u.experts));
                    }
                }
            }
            summary.bytes_read += 2 * tb.range.len() as u64;
            bar.inc(tb.range.len() as u64);
            Ok(())
        },
    )?;
    bar.finish_and_clear();
    // Non-target tensors that changed: their modules, carried whole from TUNED.
    let target_modules: std::collections::HashSet<&str> =
        plan.targets.iter().map(|t| t.module.as_str()).collect();
    let module_of = |name: &str| name.rsplit_once('.').map_or("", |(m, _)| m).to_string();
    if set.modules_to_save {
        let mut carried: Vec<String> = Vec::new();
        for name in &summary.other_changed {
            let module = module_of(name);
            if module.is_empty() || target_modules.contains(module.as_str()) {
                return Err(Error::Usage(format!(
                    "`{name}` differs but a LoRA cannot carry it ({}); leave out `--modules-to-save`, or `--exclude` its module so that it is carried whole",
                    if module.is_empty() {
                        "a parameter of no module"
                    } else {
                        "a parameter of a LoRA target"
                    }
                )));
            }
            if !carried.contains(&module) {
                carried.push(module);
            }
        }
        for module in &carried {
            let prefix = format!("{module}.");
            for (_, t) in tuned.storage_order() {
                let Some(leaf) = t.name.strip_prefix(&prefix) else {
                    continue;
                };
                if leaf.contains('.') {
                    continue;
                }
                let key = format!(
                    "base_model.model.{}",
                    crate::model::family::module_path(prefixes, &t.name)
                );
                writer.write(&key, t.dtype, &t.shape, tuned.bytes(t))?;
                summary.bytes_read += t.range.len() as u64;
            }
        }
        summary.modules_to_save = carried
            .iter()
            .map(|m| crate::model::family::module_path(prefixes, m).into_owned())
            .collect();
    } else if let Some(first) = summary.other_changed.first() {
        rep.warn(&format!(
            "{} tensors that are no target differ (e.g. `{first}`) and are not in the adapter; `--modules-to-save` carries their modules (extract_report.json lists them)",
            summary.other_changed.len()
        ));
    }
    if written.is_empty() && summary.modules_to_save.is_empty() {
        return Err(Error::Usage(format!(
            "`{}` and `{}` are equal on every target{}: there is no change to extract",
            base.display_path().display(),
            tuned.display_path().display(),
            if summary.other_changed.is_empty() {
                " and every other tensor"
            } else {
                ""
            }
        )));
    }
    let r = match set.rank {
        RankRule::Fixed(r) => r,
        RankRule::Energy { .. } => written.iter().map(|w| w.1).max().unwrap_or(1),
    };
    let pattern: serde_json::Map<String, serde_json::Value> = written
        .iter()
        .filter(|w| w.1 != r)
        .map(|w| (w.0.clone(), serde_json::Value::from(w.1)))
        .collect();
    let modules: Vec<&str> = written
        .iter()
        .filter(|w| !w.2)
        .map(|w| w.0.as_str())
        .collect();
    let parameters: Vec<&str> = written
        .iter()
        .filter(|w| w.2)
        .map(|w| w.0.as_str())
        .collect();
    let to_save: Vec<&str> = summary.modules_to_save.iter().map(String::as_str).collect();
    let config = lora_config(&LoraConfig {
        r,
        alpha: r as f64,
        target_modules: &modules,
        target_parameters: &parameters,
        rank_pattern: &pattern,
        alpha_pattern: &pattern,
        modules_to_save: &to_save,
        base_model_name: set.base_model_name,
        model_config: set.model_config,
    });
    summary.bytes_written = writer
        .finish(Some(
            [
                ("format".to_string(), "pt".to_string()),
                ("exported_by".to_string(), set.exported_by.clone()),
            ]
            .into_iter()
            .collect(),
        ))?
        .data_bytes;
    crate::io::writer::write_json(&out_dir.join("adapter_config.json"), &config)?;
    summary.rank = r;
    summary.max_rel_error = summary
        .targets
        .iter()
        .map(|t| t.rel_error)
        .fold(0.0, f64::max);
    summary.wall_seconds = start.elapsed().as_secs_f64();
    crate::io::writer::write_json(
        &out_dir.join(REPORT_FILE),
        &serde_json::json!({"schema": 1, "summary": &summary}),
    )?;
    Ok(summary)
}

/// The LoRA of one tensor holding targets out of the factors of each of its targets
/// (`each`, in the order of the tensor's targets): a whole target's factors, or a
/// fused tensor's experts stacked at one rank `k` (the largest an expert keeps; PEFT's
/// `ParamWrapper` layout, [`super::peft_lora`]), an expert that is no target or
/// unchanged zero.
fn stack(u: &Unit, each: Vec<Factors>) -> Done {
    let k = each.iter().map(|e| e.3.rank).max().unwrap_or(0);
    let (count, m, n) = (u.count, u.m, u.n);
    let mut a_all = vec![0f32; k * count * n];
    let mut b_all = vec![0f32; m * k * count];
    let mut reports = Vec::with_capacity(each.len());
    for (e, a, b, report) in each {
        let ke = report.rank;
        // Expert e's rows e·k .. e·k + ke of A; B's column c at c·E + e (a whole
        // target: E = 1, e = 0).
        a_all[e * k * n..(e * k + ke) * n].copy_from_slice(&a);
        for row in 0..m {
            for c in 0..ke {
                b_all[row * k * count + c * count + e] = b[row * ke + c];
            }
        }
        let changed = report.delta_fro > 0.0;
        reports.push((report, changed));
    }
    Done::Lora(a_all, b_all, k, reports)
}

/// One target: `(lora_A [k, n], lora_B [m, k], report)` of `ΔW = tuned − base`
/// (`[m, n]` row-major each).
fn extract_target(
    set: &ExtractSettings,
    t: &Target,
    base: &[f32],
    tuned: &[f32],
) -> Result<(Vec<f32>, Vec<f32>, ExtractTarget)> {
    let (m, n) = (t.shape[0], t.shape[1]);
    let delta = |i: usize| f64::from(tuned[i]) - f64::from(base[i]);
    let dsq: f64 = (0..m * n).map(|i| delta(i) * delta(i)).sum();
    let mut report = ExtractTarget {
        module: t.module.clone(),
        shape: [m, n],
        rank: 0,
        delta_fro: dsq.sqrt(),
        rel_error: 0.0,
        energy: 0.0,
        singular_values: Vec::new(),
        svd_max_residual: 0.0,
        svd_converged: true,
    };
    if dsq == 0.0 {
        return Ok((Vec::new(), Vec::new(), report));
    }
    let dw: Vec<f32> = (0..m * n).map(|i| delta(i) as f32).collect();
    if let Some(i) = dw.iter().position(|x| !x.is_finite()) {
        return Err(Error::Numeric {
            tensor: t.name.clone(),
            reason: format!("ΔW element {i} overflows f32 ({})", delta(i)),
        });
    }
    let w = MatRef::from_row_major_slice(&dw, m, n);
    let full = m.min(n);
    let mut opts = set.svd.clone();
    opts.seed = Rng::for_tensor(set.seed, &t.name, STREAM_SVD).next_u64();
    let mut run = |rank: usize| {
        opts.rank = rank;
        crate::svd::svd(w, &opts).map_err(|e| Error::Svd {
            tensor: t.name.clone(),
            reason: e.to_string(),
        })
    };
    let (svd, want) = match set.rank {
        RankRule::Fixed(r) => (run(r.min(full))?, r.min(full)),
        RankRule::Energy { share, max } => {
            let cap = max.unwrap_or(full).min(full);
            let mut k = cap.min(16);
            loop {
                let s = run(k)?;
                let mut acc = 0.0;
                let hit = s.s.iter().position(|&x| {
                    acc += x * x;
                    acc >= share * dsq
                });
                match hit {
                    Some(i) => break (s, i + 1),
                    None if k == cap => break (s, cap),
                    None => k = (2 * k).min(cap),
                }
            }
        }
    };
    // Triplets below σ₁·ε_f32 are below the resolution of ΔW in f32 (the SVD's input)
    // and carry nothing: the spectrum ends there.
    let floor = svd.s[0] * f64::from(f32::EPSILON);
    let k = (0..want).take_while(|&c| svd.s[c] > floor).count();
    let (a, b) = factors_of(&svd, k, k, m, n);
    // ‖ΔW − B·A‖_F with the stored factors, ΔW exact, row block by row block.
    let esq = error_sq(&a, &b, k, k, m, n, |f| {
        let rows = rows_per_block(m, n);
        let mut blk = vec![0f64; rows * n];
        let mut r0 = 0;
        while r0 < m {
            let nr = rows.min(m - r0);
            for (i, x) in blk[..nr * n].iter_mut().enumerate() {
                *x = delta(r0 * n + i);
            }
            f(r0, nr, &blk[..nr * n]);
            r0 += nr;
        }
    });
    let residuals = &svd.residuals[..k];
    report.rank = k;
    report.rel_error = esq.sqrt() / dsq.sqrt();
    report.energy = svd.s[..k].iter().map(|x| x * x).sum::<f64>() / dsq;
    report.singular_values = svd.s[..k].to_vec();
    report.svd_max_residual = residuals.iter().copied().fold(0.0, f64::max);
    report.svd_converged = residuals.iter().all(|&x| x <= set.svd.tol);
    Ok((a, b, report))
}
