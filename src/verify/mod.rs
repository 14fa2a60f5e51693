//! Checking an adapter directory against the checkpoint it was made from.
//!
//! Owns every check `gse verify` runs and its report (formats/verify-json.md). For a
//! target `W0` `[m, n]` with experts `(A_e [rank_e, n], B_e [m, rank_e], s_e)`:
//!
//! - **Invariant** (at init): `E[W_eq] = W̃0 + (1/G)Σ_g s_g B_g A_g + (1/E)Σ_i s_i B_i A_i`
//!   against `W0`, in f64 over blocks of rows. With `W_res = Σ_e c_e s_e B_e A_e` the
//!   residual init subtracted (`c_e` = [`residual_weight`]) and `x = W0 − W_res`, the
//!   stored `W̃0 = round(x)`, so `|W̃0 − x| ≤ ½ulp(W̃0)` per element (plus 2⁻⁴⁰ of
//!   `|W0| + |W̃0|` for the f64 evaluation order) and every `W̃0` element must be within
//!   one ulp of `round(x)` recomputed here. The deviation `E[W_eq] − W0` is that
//!   rounding minus the convention's gap `Σ_e (c_e − w_e) s_e B_e A_e` (`w_e` = 1/G or
//!   1/E): zero for `paper`, `(1 − 1/E)(1/ρ)Σ_i U_i Σ_i V_iᵀ` for `reference` with
//!   G = 1, which is reported per target kind (a warning; a failure with `strict`).
//! - **SVD certificate** (at init, SVD): `σ̂ = s·ρ·‖B_c‖·‖A_c‖`, `û = B_c/‖B_c‖`,
//!   `v̂ = A_c/‖A_c‖` (ρ = 1 for `paper`) recovered from the stored factors, residuals
//!   `max(‖W0 v̂ − σ̂ û‖, ‖W0ᵀ û − σ̂ v̂‖)/σ̂₁` recomputed ([`crate::svd::residuals`]) and
//!   held to `svd.tol + 8u` (u the adapter dtype's unit roundoff). A failing component
//!   is pinned to one tensor: the factor that is not a singular vector on its own
//!   (`‖W0 W0ᵀ û − λ û‖`), else the factor whose norm breaks `‖A_c‖ = ‖B_c‖`, else the
//!   scale. Certified components must match the stored `singular_values`; the scales
//!   must follow the configured rule ([`scales`]) from them.
//! - Structure (always): shapes and dtypes of every tensor, finiteness, the tensor
//!   sets of the adapter and of `DIR/base` (nothing missing, nothing extra), the shard
//!   layout, byte-identical non-target tensors and non-weight files, the parameter
//!   count against [`Budget`], `adapter_config.json` against the tensors, and
//!   `routing_stats.json` when present.
//!
//! Trained adapters (`at_init: false`) skip the invariant, rounding, scale-rule and
//! certificate checks. Tensors stream through the ordered worker pool in storage
//! order; one worker holds one target's `W0` (f32, in a buffer reused from target to
//! target) and a few MB of f64 blocks, and reads the target's stored `W̃0` with `pread`
//! block by block as it checks it (`stored::StoredWt`).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;
use std::time::Instant;

use faer::{Mat, MatRef};
use safetensors::Dtype;

use crate::error::Result;
use crate::gse::adapter::{
    Adapter, AdapterConfig, Convention, Init, Keys, SpecializedScaling, TargetFactors,
};
use crate::gse::backbone::Backbone;
use crate::gse::budget::Budget;
use crate::gse::fold::{rows_per_block, ExpertSum};
use crate::gse::layout::ExpertLayout;
use crate::gse::routing::{RoutingStats, ROUTING_STATS_FILE};
use crate::gse::scales::{expected_weight, noise_floor_per_rank, residual_weight, scales};
use crate::io::checkpoint::{Checkpoint, TensorInfo};
use crate::io::dtype::FloatDtype;
use crate::model::plan::{Plan, Slot, Target};
use crate::util::progress::Reporter;

/// Version of the JSON report.
pub const SCHEMA: u32 = 1;
/// Slack on per-element bounds for f64 evaluation-order differences, relative to
/// `|W0| + |W̃0|` (2⁻⁴⁰, far below any storage dtype's ½ulp).
pub const SLACK: f64 = 1.0 / 1_099_511_627_776.0;
/// Relative tolerance of the scale rule (scales and singular values are f32).
pub const SCALE_TOL: f64 = 1e-6;

mod certificate;
mod invariant;
mod label;
mod report;
mod stored;
mod structure;
mod target;

pub use report::*;

use certificate::*;
use invariant::*;
use label::*;
use stored::*;
use structure::*;
use target::*;

pub struct VerifyOptions {
    pub strict: bool,
    pub threads: usize,
}

/// What every per-tensor job reads.
pub(super) struct Cx<'a> {
    cfg: &'a AdapterConfig,
    adapter: &'a Adapter,
    base: &'a Backbone,
    original: &'a Checkpoint,
    adapter_file: String,
}

impl Cx<'_> {
    fn base_file(&self, t: &TensorInfo) -> String {
        self.base.file_of(t)
    }
}

/// What the check of one piece found: a tensor that is no target, a target, or an
/// expert of a fused tensor.
pub(super) enum PieceCheck {
    Untouched(Option<Failure>),
    Target(Box<TargetCheck>, Vec<Failure>),
    /// An expert of a fused tensor that is no target.
    Expert(Option<Failure>),
}

pub(super) fn fail(
    check: Check,
    tensor: impl Into<String>,
    file: impl Into<String>,
    target: Option<&str>,
    message: impl Into<String>,
) -> Failure {
    Failure {
        check,
        tensor: tensor.into(),
        file: file.into(),
        target: target.map(str::to_string),
        message: message.into(),
    }
}

/// Files named in failures.
struct Paths {
    adapter: String,
    model: String,
    base: String,
}

/// Runs every check; `Err` only for unreadable input (exit 2).
pub fn run(
    adapter: &Adapter,
    backbone: &Backbone,
    original: &Checkpoint,
    base_model: &str,
    opts: &VerifyOptions,
    rep: &Reporter,
) -> Result<Report> {
    let start = Instant::now();
    let cfg = &adapter.config;
    let shown = |p: &Path| p.display().to_string();
    let paths = Paths {
        adapter: shown(&adapter.dir.join(crate::gse::adapter::MODEL_FILE)),
        model: shown(&original.display_path()),
        base: shown(&backbone.dir()),
    };
    let base = backbone.tensors();
    let mut fails: Vec<Failure> = Vec::new();
    let resolved = resolve_targets(cfg, original, &paths, &mut fails)?;
    let targets: Vec<Target> = original
        .tensors
        .iter()
        .filter_map(|t| resolved.get(&t.name).cloned())
        .flatten()
        .collect();
    let mut structural_ok = adapter_tensors(adapter, &targets, &paths, &mut fails)?;
    let compare = base_tensors(
        cfg,
        backbone,
        original,
        &resolved,
        &mut structural_ok,
        &mut fails,
    );
    non_weight_files(original, base, &mut fails)?;
    let params = param_count(adapter, original, &targets, &paths, &mut fails);

    // The streaming pass: numeric checks of targets, byte comparison of the rest.
    let cx = Cx {
        cfg,
        adapter,
        base: backbone,
        original,
        adapter_file: paths.adapter.clone(),
    };
    let bar = rep.bytes_bar(original.total_bytes(), "verify");
    let mut per_target: Vec<TargetCheck> = Vec::new();
    let mut untouched = Untouched::default();
    // Pieces: whole tensors, and each expert of a fused tensor on its own.
    let plan = Plan {
        targets: targets.clone(),
        skipped: Vec::new(),
    };
    let comparable: HashSet<&str> = compare.iter().map(|t| t.name.as_str()).collect();
    let items = plan.pieces(
        original
            .storage_order()
            .filter(|(_, t)| comparable.contains(t.name.as_str())),
    );
    let beside = crate::model::pass::Beside {
        pieces_of: original,
        other: base,
    };
    crate::model::pass::run(
        &items,
        opts.threads,
        &[original, &beside],
        |p| -> Result<PieceCheck> {
            let to = &original.tensors[p.tensor];
            let tb = base.require(&to.name)?;
            let elements = p.elements(to);
            match p.target.map(|k| &plan.targets[k]) {
                Some(t) if structural_ok.contains(&t.name) => {
                    let size = backbone.float_dtype(tb)?.size();
                    let transposed = matches!(
                        t.slot,
                        Slot::Expert {
                            transposed: true,
                            ..
                        }
                    );
                    let (tc, f) = match backbone {
                        Backbone::Stored(ck) if !transposed => {
                            let part = elements.start * size..elements.end * size;
                            let wt = StoredWt::Read { ck, t: tb, part };
                            check_target(&cx, t, to, (tb, &wt))?
                        }
                        _ => {
                            let bytes = backbone.piece(tb, elements, Some(t))?;
                            let view = t.slice_matrix(&bytes, size);
                            check_target(&cx, t, to, (tb, &StoredWt::Bytes(&view)))?
                        }
                    };
                    Ok(PieceCheck::Target(Box::new(tc), f))
                }
                Some(t) => {
                    // Not checked, but read: a rebuilt backbone hashes every byte.
                    backbone.piece(tb, elements, None)?;
                    Ok(PieceCheck::Target(Box::new(unchecked(t)), Vec::new()))
                }
                None if resolved.contains_key(&to.name) => Ok(PieceCheck::Expert(
                    untouched_expert(&cx, (to, tb), elements, &p.bytes)?,
                )),
                None => Ok(PieceCheck::Untouched(compare_bytes(&cx, to, tb)?)),
            }
        },
        |p, out| {
            match out {
                PieceCheck::Untouched(f) => {
                    untouched.tensors += 1;
                    match f {
                        None => untouched.identical += 1,
                        Some(f) => fails.push(f),
                    }
                }
                PieceCheck::Target(tc, f) => {
                    fails.extend(f);
                    per_target.push(*tc);
                }
                PieceCheck::Expert(f) => fails.extend(f),
            }
            bar.inc(p.bytes.len() as u64);
            Ok(())
        },
    )?;
    bar.finish_and_clear();
    // Every byte of a recorded original that was read matched its hash.
    backbone.finish()?;
    // Targets with structural failures that never reached the pool.
    let checked: HashSet<String> = per_target.iter().map(|t| t.module.clone()).collect();
    per_target.extend(
        targets
            .iter()
            .filter(|t| !checked.contains(&t.module))
            .map(unchecked),
    );
    routing_stats(adapter, &mut fails);

    let mut warnings = Vec::new();
    let reference_gap = reference_gap(cfg, &per_target);
    if let Some(g) = &reference_gap {
        warnings.push(format!(
            "convention `reference`: E[W_eq] ≠ W0 at init; the expected gap reaches {:.3e} of ‖W0‖_F (relative Frobenius){}",
            g.max_rel_fro,
            if opts.strict { "; `--strict` makes it a failure" } else { "" }
        ));
        if opts.strict {
            for t in &per_target {
                let Some(gp) = &t.gap else { continue };
                fails.push(fail(
                    Check::ReferenceGap,
                    targets
                        .iter()
                        .find(|x| x.module == t.module)
                        .map(label::target_label)
                        .unwrap_or_else(|| format!("{}.weight", t.module)),
                    &paths.base,
                    Some(&t.module),
                    format!(
                        "E[W_eq] misses W0 by the reference convention's gap: ‖gap‖_F/‖W0‖_F = {:.3e}, max |gap| = {:.3e}",
                        gp.rel_fro, gp.max_abs
                    ),
                ));
            }
        }
    }

    // Mark targets with failures and sum up.
    let failed: HashSet<&str> = fails.iter().filter_map(|f| f.target.as_deref()).collect();
    for t in &mut per_target {
        if failed.contains(t.module.as_str()) {
            t.ok = false;
        }
    }
    let worst = per_target
        .iter()
        .filter_map(|t| t.rel_fro_error.map(|e| (e, t)))
        .max_by(|a, b| a.0.total_cmp(&b.0));
    let max_abs_error = per_target
        .iter()
        .filter_map(|t| t.max_abs_error)
        .reduce(f64::max);
    let max_storage_ratio = per_target
        .iter()
        .filter_map(|t| t.storage.as_ref().map(|s| s.worst_ratio))
        .reduce(f64::max);
    let certs: Vec<&Certificate> = per_target
        .iter()
        .filter_map(|t| t.certificate.as_ref())
        .collect();
    // A rebuilt backbone reads the original again, from the page cache or the disk.
    let bytes_read = original.total_bytes() + base.total_bytes() + adapter.tensors.total_bytes();
    let seconds = start.elapsed().as_secs_f64();
    Ok(Report {
        schema: SCHEMA,
        ok: fails.is_empty(),
        dir: adapter.dir.display().to_string(),
        base_model: base_model.to_string(),
        convention: match cfg.convention {
            Convention::Paper => "paper".into(),
            Convention::Reference => "reference".into(),
        },
        init: match cfg.init {
            Init::Svd => "svd".into(),
            Init::NoSvd => "no-svd".into(),
            Init::Qr => "qr".into(),
        },
        at_init: cfg.at_init,
        strict: opts.strict,
        targets: cfg.target_modules.len(),
        tensors: original.tensors.len(),
        failures: fails,
        warnings,
        max_rel_error: worst.map(|w| w.0),
        max_abs_error,
        worst_target: worst.map(|w| w.1.module.clone()),
        max_storage_ratio,
        max_svd_residual: certs.iter().map(|c| c.max_residual).reduce(f64::max),
        svd_residual_bound: certs.first().map(|c| c.bound),
        params,
        untouched,
        reference_gap,
        per_target,
        bytes_read,
        seconds,
        read_mb_per_s: if seconds > 0.0 {
            bytes_read as f64 / 1e6 / seconds
        } else {
            0.0
        },
    })
}

/// A target whose tensors are missing or misshapen: reported, not computed on.
fn unchecked(t: &Target) -> TargetCheck {
    TargetCheck {
        module: t.module.clone(),
        kind: t.kind.clone(),
        shape: t.shape,
        ok: false,
        ..Default::default()
    }
}
