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
//! order; one worker holds one target's `W0` (f32) and a few MB of f64 blocks.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;
use std::time::Instant;

use faer::{Mat, MatRef};
use safetensors::Dtype;
use serde::Serialize;

use crate::error::Result;
use crate::export::{expected_weight, rows_per_block, ExpertSum, RoutingStats};
use crate::gse::adapter::{
    Adapter, AdapterConfig, Convention, Init, Keys, SpecializedScaling, TargetFactors,
};
use crate::gse::budget::{Budget, ExpertLayout};
use crate::gse::init::{residual_weight, scales, slice_of};
use crate::io::checkpoint::{Checkpoint, TensorInfo};
use crate::io::dtype::FloatDtype;
use crate::model::plan::{fold_indices, module_kind, Plan, Target};
use crate::util::progress::Reporter;

/// Version of the JSON report.
pub const SCHEMA: u32 = 1;
/// Routing statistics a trained adapter directory may hold (formats/routing-stats.md).
pub const ROUTING_STATS_FILE: &str = "routing_stats.json";
/// Slack on per-element bounds for f64 evaluation-order differences, relative to
/// `|W0| + |W̃0|` (2⁻⁴⁰, far below any storage dtype's ½ulp).
pub const SLACK: f64 = 1.0 / 1_099_511_627_776.0;
/// Relative tolerance of the scale rule (scales and singular values are f32).
pub const SCALE_TOL: f64 = 1e-6;

/// One check that did not hold.
#[derive(Clone, Debug, Serialize)]
pub struct Failure {
    /// `config`, `missing`, `extra`, `shape`, `dtype`, `layout`, `finite`,
    /// `singular-values`, `scale-rule`, `factor-norm`, `svd-certificate`, `invariant`,
    /// `rounding`, `untouched`, `non-weight-file`, `param-count`, `reference-gap`,
    /// `routing-stats`.
    pub check: &'static str,
    /// The tensor (or file) at fault.
    pub tensor: String,
    /// The file holding it.
    pub file: String,
    /// Module path of the target it belongs to, if any.
    pub target: Option<String>,
    pub message: String,
}

/// `W̃0 − (W0 − W_res)`: the one rounding init cannot avoid, and its bound.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Storage {
    pub max_abs: f64,
    /// `‖·‖_F / ‖W0‖_F`.
    pub rel_fro: f64,
    /// Largest per-element bound `½ulp(W̃0)`.
    pub bound_max_abs: f64,
    /// `‖½ulp(W̃0)‖_F / ‖W0‖_F`.
    pub bound_rel_fro: f64,
    /// Largest `|error| / bound` over the elements (≤ 1 when the bound holds).
    pub worst_ratio: f64,
    /// Elements over their bound.
    pub violations: u64,
    /// Elements of `W̃0` more than one ulp from `round(W0 − W_res)`.
    pub rounding_mismatches: u64,
}

/// The SVD certificate of one target.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Certificate {
    pub max_residual: f64,
    pub bound: f64,
}

/// The convention's expected gap `W0 − E[W_eq]` of one target.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Gap {
    pub fro: f64,
    pub rel_fro: f64,
    pub max_abs: f64,
}

/// What verify found for one target.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TargetCheck {
    pub module: String,
    pub kind: String,
    pub shape: [usize; 2],
    /// Dtype of `W̃0` in `DIR/base`.
    pub base_dtype: String,
    pub ok: bool,
    /// `max |E[W_eq] − W0|` (at init).
    pub max_abs_error: Option<f64>,
    /// `‖E[W_eq] − W0‖_F / ‖W0‖_F` (at init).
    pub rel_fro_error: Option<f64>,
    pub storage: Option<Storage>,
    pub certificate: Option<Certificate>,
    pub gap: Option<Gap>,
}

/// The parameter count of the adapter's tensors against `gse budget`'s.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Params {
    /// Elements of every factor and router tensor of the adapter.
    pub counted: u64,
    /// `Budget::gse_params` for the adapter's targets and layout.
    pub budget: Option<u64>,
    pub equal: bool,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct Untouched {
    /// Non-target tensors of the base model.
    pub tensors: usize,
    /// Of those, byte-identical in `DIR/base`.
    pub identical: usize,
}

/// The reference convention's gap per target kind.
#[derive(Clone, Debug, Default, Serialize)]
pub struct KindGap {
    pub kind: String,
    pub targets: usize,
    /// `sqrt(Σ‖gap‖²_F / Σ‖W0‖²_F)` over the kind's targets.
    pub rel_fro: f64,
    pub max_rel_fro: f64,
    pub max_abs: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct ReferenceGap {
    pub formula: String,
    pub rho: f64,
    pub by_kind: Vec<KindGap>,
    pub max_rel_fro: f64,
}

/// The whole report (formats/verify-json.md).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Report {
    pub schema: u32,
    pub ok: bool,
    pub dir: String,
    pub base_model: String,
    pub convention: String,
    pub init: String,
    pub at_init: bool,
    pub strict: bool,
    /// Targets of `adapter_config.json`.
    pub targets: usize,
    /// Tensors of the base model.
    pub tensors: usize,
    pub failures: Vec<Failure>,
    pub warnings: Vec<String>,
    pub max_rel_error: Option<f64>,
    pub max_abs_error: Option<f64>,
    pub worst_target: Option<String>,
    pub max_storage_ratio: Option<f64>,
    pub max_svd_residual: Option<f64>,
    pub svd_residual_bound: Option<f64>,
    pub params: Params,
    pub untouched: Untouched,
    pub reference_gap: Option<ReferenceGap>,
    pub per_target: Vec<TargetCheck>,
    pub bytes_read: u64,
    pub seconds: f64,
    pub read_mb_per_s: f64,
}

pub struct VerifyOptions {
    pub strict: bool,
    pub threads: usize,
}

/// What every per-tensor job reads.
struct Cx<'a> {
    cfg: &'a AdapterConfig,
    adapter: &'a Adapter,
    base: &'a Checkpoint,
    original: &'a Checkpoint,
    adapter_file: String,
}

impl Cx<'_> {
    fn base_file(&self, t: &TensorInfo) -> String {
        self.base.shard_path(t).display().to_string()
    }
}

enum Outcome {
    Untouched(Option<Failure>),
    Target(Box<TargetCheck>, Vec<Failure>),
}

fn fail(
    check: &'static str,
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

/// `adapter_config.json` on its own. Returns whether the expert layout is usable.
fn config_checks(cfg: &AdapterConfig, file: &str, fails: &mut Vec<Failure>) -> bool {
    let mut cf = |msg: String| {
        fails.push(fail(
            "config",
            crate::gse::adapter::CONFIG_FILE,
            file,
            None,
            msg,
        ))
    };
    let (g, e, rg, d) = (
        cfg.num_generalized_experts,
        cfg.num_specialized_experts,
        cfg.generalized_rank,
        cfg.specialized_rank,
    );
    let mut usable = true;
    if cfg.rank != g * rg + e * d {
        cf(format!(
            "`rank` {} is not G·r_g + E·d = {g}·{rg} + {e}·{d}",
            cfg.rank
        ));
        usable = false;
    }
    if cfg.num_experts != g + e {
        cf(format!(
            "`num_experts` {} is not G + E = {g} + {e}",
            cfg.num_experts
        ));
    }
    match ExpertLayout::new(cfg.rank, cfg.num_experts, g, cfg.top_k) {
        Ok(l) if (l.num_specialized, l.generalized_rank, l.specialized_rank) != (e, rg, d) => cf(
            format!(
                "expert ranks (r_g {rg}, d {d}) are not the even split r/(G+E) = {} of `gse budget`",
                l.generalized_rank
            ),
        ),
        Ok(_) => {}
        Err(err) => cf(format!("the expert layout is invalid: {err}")),
    }
    if !(cfg.s_g.is_finite() && cfg.s_g > 0.0 && cfg.s_base.is_finite() && cfg.s_base > 0.0) {
        cf(format!(
            "`s_g` {} and `s_base` {} must be positive",
            cfg.s_g, cfg.s_base
        ));
    }
    match cfg.convention {
        Convention::Reference => {
            for (k, v) in [
                ("rho", cfg.rho),
                ("eta", cfg.eta),
                ("init_cof", cfg.init_cof),
            ] {
                if !v.is_some_and(|x| x.is_finite() && x > 0.0) {
                    cf(format!(
                        "convention `reference` needs a positive `{k}`, got {v:?}"
                    ));
                }
            }
        }
        Convention::Paper => {
            if cfg.specialized_scaling == SpecializedScaling::Sqrt3EtaNOverR {
                cf(
                    "`specialized_scaling` `sqrt3-eta-n-over-r` belongs to convention `reference`"
                        .into(),
                );
            }
        }
    }
    if cfg.base_dtype != "same" && cfg.base_dtype != "f32" {
        cf(format!(
            "`base_dtype` `{}` is neither `same` nor `f32`",
            cfg.base_dtype
        ));
    }
    if cfg.target_modules.is_empty() {
        cf("`target_modules` is empty".into());
    }
    let mut seen = HashSet::new();
    for m in &cfg.target_modules {
        if !seen.insert(m.as_str()) {
            cf(format!("target `{m}` is listed twice in `target_modules`"));
        }
    }
    usable
}

/// Files named in failures.
struct Paths {
    config: String,
    adapter: String,
    model: String,
    base: String,
}

/// Runs every check; `Err` only for unreadable input (exit 2).
pub fn run(
    adapter: &Adapter,
    base: &Checkpoint,
    original: &Checkpoint,
    base_model: &str,
    opts: &VerifyOptions,
    rep: &Reporter,
) -> Result<Report> {
    let start = Instant::now();
    let cfg = &adapter.config;
    let shown = |p: &Path| p.display().to_string();
    let paths = Paths {
        config: shown(&adapter.dir.join(crate::gse::adapter::CONFIG_FILE)),
        adapter: shown(&adapter.dir.join(crate::gse::adapter::MODEL_FILE)),
        model: shown(&original.display_path()),
        base: shown(&base.dir),
    };
    let mut fails: Vec<Failure> = Vec::new();
    let layout_usable = config_checks(cfg, &paths.config, &mut fails);
    let resolved = resolve_targets(cfg, original, &paths, &mut fails);
    let targets: Vec<Target> = original
        .tensors
        .iter()
        .filter_map(|t| resolved.get(&t.name).cloned())
        .collect();
    let mut structural_ok = adapter_tensors(adapter, &targets, layout_usable, &paths, &mut fails);
    let compare = base_tensors(
        cfg,
        base,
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
        base,
        original,
        adapter_file: paths.adapter.clone(),
    };
    let bar = rep.bytes_bar(original.total_bytes(), "verify");
    let mut per_target: Vec<TargetCheck> = Vec::new();
    let mut untouched = Untouched::default();
    crate::util::pipeline::ordered_map(
        &compare,
        opts.threads,
        2 * opts.threads,
        |_, &to| -> Result<Outcome> {
            let tb = base.require(&to.name)?;
            match resolved.get(&to.name) {
                Some(t) if structural_ok.contains(&to.name) => {
                    let (tc, f) = check_target(&cx, t, to, tb)?;
                    Ok(Outcome::Target(Box::new(tc), f))
                }
                Some(t) => Ok(Outcome::Target(Box::new(unchecked(t)), Vec::new())),
                None => Ok(Outcome::Untouched(compare_bytes(&cx, to, tb))),
            }
        },
        |_, &to, out| {
            match out {
                Outcome::Untouched(f) => {
                    untouched.tensors += 1;
                    match f {
                        None => untouched.identical += 1,
                        Some(f) => fails.push(f),
                    }
                }
                Outcome::Target(tc, f) => {
                    fails.extend(f);
                    per_target.push(*tc);
                }
            }
            // Keep the resident set at the tensors in flight, not the two checkpoints.
            original.release(to);
            if let Some(tb) = base.get(&to.name) {
                base.release(tb);
            }
            bar.inc(to.range.len() as u64);
            Ok(())
        },
    )?;
    bar.finish_and_clear();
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
                    "reference-gap",
                    format!("{}.weight", t.module),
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

/// The targets of `adapter_config.json` located in the original checkpoint, by tensor name.
fn resolve_targets(
    cfg: &AdapterConfig,
    original: &Checkpoint,
    paths: &Paths,
    fails: &mut Vec<Failure>,
) -> HashMap<String, Target> {
    let mut resolved = HashMap::new();
    for module in &cfg.target_modules {
        let name = format!("{module}.weight");
        let mut bad = |check, msg: String| {
            fails.push(fail(check, &name, &paths.model, Some(module), msg));
        };
        let Some(t) = original.get(&name) else {
            bad(
                "missing",
                format!(
                    "target `{module}` of adapter_config.json is not a weight of the base model"
                ),
            );
            continue;
        };
        let Some(dtype) = t.float_dtype().filter(|_| t.shape.len() == 2) else {
            bad(
                "config",
                format!(
                    "target `{module}` is {:?} {}, not a 2-D float weight",
                    t.shape,
                    crate::io::dtype::dtype_name(t.dtype)
                ),
            );
            continue;
        };
        let shape = [t.shape[0], t.shape[1]];
        if shape[0].min(shape[1]) < cfg.rank {
            bad(
                "config",
                format!(
                    "min(out, in) = {} < rank {}",
                    shape[0].min(shape[1]),
                    cfg.rank
                ),
            );
            continue;
        }
        resolved.insert(
            name.clone(),
            Target {
                name,
                module: module.clone(),
                shape,
                dtype,
                kind: module_kind(module),
                pattern: fold_indices(module),
            },
        );
    }
    resolved
}

/// The adapter file: every key of every target with its shape and dtype, nothing
/// else, and `format` metadata. Returns the targets whose tensors are all usable.
fn adapter_tensors(
    adapter: &Adapter,
    targets: &[Target],
    layout_usable: bool,
    paths: &Paths,
    fails: &mut Vec<Failure>,
) -> HashSet<String> {
    let cfg = &adapter.config;
    if let Some(f) = adapter.tensors.shards[0]
        .metadata
        .as_ref()
        .and_then(|m| m.get("format"))
        .filter(|f| *f != crate::gse::adapter::FORMAT)
    {
        fails.push(fail(
            "config",
            "__metadata__",
            &paths.adapter,
            None,
            format!(
                "header metadata `format` is `{f}`, not `{}`",
                crate::gse::adapter::FORMAT
            ),
        ));
    }
    let mut expected: HashSet<String> = HashSet::new();
    for module in &cfg.target_modules {
        let k = Keys::new(module);
        expected.extend([
            k.gen_a, k.gen_b, k.spec_a, k.spec_b, k.router, k.scaling, k.sigma,
        ]);
    }
    let factor_dtype = cfg.adapter_dtype.to_safetensors();
    let mut usable = HashSet::new();
    for t in targets {
        let keys = Keys::new(&t.module);
        let mut ok = layout_usable;
        for (i, (key, shape)) in keys
            .with_shapes(cfg, t.shape[0], t.shape[1])
            .into_iter()
            .enumerate()
        {
            // Factors and router in the adapter dtype, scaling and σ in f32.
            let want_dtype = if i < 5 { factor_dtype } else { Dtype::F32 };
            let mut bad = |check, msg: String| {
                ok = false;
                fails.push(fail(check, key, &paths.adapter, Some(&t.module), msg));
            };
            match adapter.tensors.get(key) {
                None => bad("missing", "not in the adapter".into()),
                Some(at) => {
                    if at.shape != shape {
                        bad("shape", format!("shape {:?}, expected {shape:?}", at.shape));
                    }
                    if at.dtype != want_dtype {
                        bad(
                            "dtype",
                            format!(
                                "dtype {}, expected {}",
                                crate::io::dtype::dtype_name(at.dtype),
                                crate::io::dtype::dtype_name(want_dtype)
                            ),
                        );
                    }
                }
            }
        }
        if ok {
            usable.insert(t.name.clone());
        }
    }
    for t in &adapter.tensors.tensors {
        if !expected.contains(&t.name) {
            fails.push(fail(
                "extra",
                &t.name,
                &paths.adapter,
                None,
                "not a tensor of any target in adapter_config.json",
            ));
        }
    }
    usable
}

/// `DIR/base` against the original: same tensors, shapes, shard layout and dtypes
/// (W̃0 in the configured base dtype). Returns the original's tensors (storage order)
/// whose `base/` counterpart can be compared; drops unusable targets from `usable`.
fn base_tensors<'a>(
    cfg: &AdapterConfig,
    base: &Checkpoint,
    original: &'a Checkpoint,
    resolved: &HashMap<String, Target>,
    usable: &mut HashSet<String>,
    fails: &mut Vec<Failure>,
) -> Vec<&'a TensorInfo> {
    let mut compare = Vec::new();
    let order = original
        .shards
        .iter()
        .flat_map(|s| s.tensors.iter().map(|&i| &original.tensors[i]));
    for to in order {
        let target = resolved.get(&to.name).map(|t| t.module.as_str());
        let Some(tb) = base.get(&to.name) else {
            let dir = base.dir.display().to_string();
            fails.push(fail("missing", &to.name, dir, target, "not in `base/`"));
            usable.remove(&to.name);
            continue;
        };
        let file = base.shard_path(tb).display().to_string();
        let mut ok = true;
        if tb.shape != to.shape {
            ok = false;
            fails.push(fail(
                "shape",
                &to.name,
                &file,
                target,
                format!(
                    "shape {:?} in `base/`, {:?} in the base model",
                    tb.shape, to.shape
                ),
            ));
        }
        let (bf, of) = (
            &base.shards[tb.shard].file_name,
            &original.shards[to.shard].file_name,
        );
        if bf != of {
            fails.push(fail(
                "layout",
                &to.name,
                &file,
                target,
                format!("stored in `{bf}`, but in `{of}` in the base model"),
            ));
        }
        let want = match target {
            Some(_) if cfg.base_dtype == "f32" => Dtype::F32,
            _ => to.dtype,
        };
        if tb.dtype != want {
            ok = false;
            fails.push(fail(
                if target.is_some() {
                    "dtype"
                } else {
                    "untouched"
                },
                &to.name,
                &file,
                target,
                format!(
                    "dtype {} in `base/`, expected {}",
                    crate::io::dtype::dtype_name(tb.dtype),
                    crate::io::dtype::dtype_name(want)
                ),
            ));
        }
        if ok {
            compare.push(to);
        } else {
            usable.remove(&to.name);
        }
    }
    for tb in &base.tensors {
        if original.get(&tb.name).is_none() {
            fails.push(fail(
                "extra",
                &tb.name,
                base.shard_path(tb).display().to_string(),
                None,
                "in `base/` but not in the base model",
            ));
        }
    }
    compare
}

/// Elements of the factor and router tensors against `Budget::gse_params` of the same
/// targets and layout.
fn param_count(
    adapter: &Adapter,
    original: &Checkpoint,
    targets: &[Target],
    paths: &Paths,
    fails: &mut Vec<Failure>,
) -> Params {
    let cfg = &adapter.config;
    let counted: u64 = targets
        .iter()
        .flat_map(|t| {
            let k = Keys::new(&t.module);
            [k.gen_a, k.gen_b, k.spec_a, k.spec_b, k.router]
        })
        .filter_map(|k| adapter.tensors.get(&k).map(|t| t.numel() as u64))
        .sum();
    let layout = ExpertLayout::new(
        cfg.rank,
        cfg.num_experts,
        cfg.num_generalized_experts,
        cfg.top_k,
    );
    let budget = layout.ok().map(|layout| {
        let plan = Plan {
            targets: targets.to_vec(),
            skipped: Vec::new(),
        };
        Budget::new(original.total_params(), &plan, layout, None).gse_params
    });
    if let Some(b) = budget.filter(|&b| b != counted) {
        fails.push(fail(
            "param-count",
            crate::gse::adapter::MODEL_FILE,
            &paths.adapter,
            None,
            format!(
                "the adapter holds {counted} parameters, `gse budget` counts {b} for the same targets and layout"
            ),
        ));
    }
    Params {
        counted,
        budget,
        equal: budget == Some(counted),
    }
}

/// `DIR/routing_stats.json`, when present, must be valid for the adapter.
fn routing_stats(adapter: &Adapter, fails: &mut Vec<Failure>) {
    let stats = adapter.dir.join(ROUTING_STATS_FILE);
    if stats.is_file() {
        if let Err(e) = RoutingStats::load(&stats, &adapter.config) {
            let file = stats.display().to_string();
            fails.push(fail(
                "routing-stats",
                ROUTING_STATS_FILE,
                file,
                None,
                e.to_string(),
            ));
        }
    }
}

/// The reference convention's gap aggregated per target kind (`None` without a gap).
fn reference_gap(cfg: &AdapterConfig, per_target: &[TargetCheck]) -> Option<ReferenceGap> {
    // kind → (targets, Σ‖gap‖², Σ‖W0‖², max rel, max abs)
    let mut kinds: BTreeMap<&str, (usize, f64, f64, f64, f64)> = BTreeMap::new();
    for t in per_target {
        let Some(g) = &t.gap else { continue };
        let w0 = if g.rel_fro > 0.0 {
            g.fro / g.rel_fro
        } else {
            0.0
        };
        let k = kinds.entry(&t.kind).or_default();
        k.0 += 1;
        k.1 += g.fro * g.fro;
        k.2 += w0 * w0;
        k.3 = k.3.max(g.rel_fro);
        k.4 = k.4.max(g.max_abs);
    }
    if kinds.is_empty() {
        return None;
    }
    let by_kind: Vec<KindGap> = kinds
        .into_iter()
        .map(|(kind, (n, gsq, wsq, max_rel, max_abs))| KindGap {
            kind: kind.to_string(),
            targets: n,
            rel_fro: if wsq > 0.0 { (gsq / wsq).sqrt() } else { 0.0 },
            max_rel_fro: max_rel,
            max_abs,
        })
        .collect();
    Some(ReferenceGap {
        formula: "W0 − E[W_eq] = Σ_e (init_cof − w_e)·s_e·B_e·A_e with w_e = 1/G, 1/E; \
                  = (1 − 1/E)·(1/ρ)·Σ_i U_i Σ_i V_iᵀ for G = 1, init_cof = 1"
            .into(),
        rho: cfg.rho.unwrap_or(1.0),
        max_rel_fro: by_kind.iter().map(|k| k.max_rel_fro).fold(0.0, f64::max),
        by_kind,
    })
}

/// Non-weight files of the base model must be in `DIR/base`, byte for byte.
fn non_weight_files(
    original: &Checkpoint,
    base: &Checkpoint,
    fails: &mut Vec<Failure>,
) -> Result<()> {
    let name = |p: &Path| {
        p.file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let theirs: HashMap<String, std::path::PathBuf> = base
        .non_weight_files()?
        .into_iter()
        .map(|p| (name(&p), p))
        .collect();
    let mut ours = HashSet::new();
    for p in original.non_weight_files()? {
        let n = name(&p);
        ours.insert(n.clone());
        match theirs.get(&n) {
            None => fails.push(fail(
                "non-weight-file",
                &n,
                base.dir.join(&n).display().to_string(),
                None,
                "missing from `base/`",
            )),
            Some(q) => {
                let a = crate::io::file::read(&p)?;
                let b = crate::io::file::read(q)?;
                if a != b {
                    fails.push(fail(
                        "non-weight-file",
                        &n,
                        q.display().to_string(),
                        None,
                        "differs from the base model's copy",
                    ));
                }
            }
        }
    }
    for (n, q) in &theirs {
        if !ours.contains(n) {
            fails.push(fail(
                "extra",
                n,
                q.display().to_string(),
                None,
                "in `base/` but not among the base model's files",
            ));
        }
    }
    Ok(())
}

/// A non-target tensor of `DIR/base` must be the input's bytes.
fn compare_bytes(cx: &Cx, to: &TensorInfo, tb: &TensorInfo) -> Option<Failure> {
    let (a, b) = (cx.original.bytes(to), cx.base.bytes(tb));
    if a == b {
        return None;
    }
    let at = a.iter().zip(b).position(|(x, y)| x != y).unwrap_or(0);
    let size = crate::io::dtype::dtype_bytes(to.dtype).unwrap_or(1).max(1);
    Some(fail(
        "untouched",
        &to.name,
        cx.base_file(tb),
        None,
        format!(
            "not a target, but differs from the base model (first at element {})",
            at / size
        ),
    ))
}

/// `[i, j]` of a row-major index.
fn at(idx: usize, n: usize) -> String {
    format!("[{}, {}]", idx / n, idx % n)
}

fn expert_label(cfg: &AdapterConfig, e: usize) -> String {
    let g = cfg.num_generalized_experts;
    if e < g {
        format!("generalized expert {e}")
    } else {
        format!("specialized expert {}", e - g)
    }
}

/// The numeric checks of one target whose tensors are all present and well-shaped.
fn check_target(
    cx: &Cx,
    t: &Target,
    to: &TensorInfo,
    tb: &TensorInfo,
) -> Result<(TargetCheck, Vec<Failure>)> {
    let cfg = cx.cfg;
    let (m, n) = (t.shape[0], t.shape[1]);
    let module = t.module.as_str();
    let keys = Keys::new(module);
    let mut fails = Vec::new();
    let mut tc = TargetCheck {
        module: module.to_string(),
        kind: t.kind.clone(),
        shape: t.shape,
        base_dtype: crate::io::dtype::dtype_name(tb.dtype),
        ok: true,
        ..Default::default()
    };
    let f = cx.adapter.factors(module, m, n)?;
    let mut finite = true;
    for (key, v) in [
        (&keys.gen_a, &f.gen_a),
        (&keys.gen_b, &f.gen_b),
        (&keys.spec_a, &f.spec_a),
        (&keys.spec_b, &f.spec_b),
        (&keys.router, &f.router),
        (&keys.scaling, &f.scaling),
        (&keys.sigma, &f.sigma),
    ] {
        if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            finite = false;
            fails.push(fail(
                "finite",
                key.as_str(),
                &cx.adapter_file,
                Some(module),
                format!("element {i} is {x}"),
            ));
        }
    }
    if let Some(i) =
        (0..f.sigma.len()).find(|&i| f.sigma[i] < 0.0 || (i > 0 && f.sigma[i] > f.sigma[i - 1]))
    {
        fails.push(fail(
            "singular-values",
            keys.sigma.as_str(),
            &cx.adapter_file,
            Some(module),
            if f.sigma[i] < 0.0 {
                format!("σ_{} = {} is negative", i + 1, f.sigma[i])
            } else {
                format!(
                    "not non-increasing: σ_{} = {} > σ_{} = {}",
                    i + 1,
                    f.sigma[i],
                    i,
                    f.sigma[i - 1]
                )
            },
        ));
    }
    let bdt = cx.base.float_dtype(tb)?;
    if !finite || !cfg.at_init {
        // Trained (or unusable) factors: W̃0 must still be finite.
        let bytes = cx.base.bytes(tb);
        let rows = rows_per_block(m, n);
        let mut buf = vec![0f32; rows * n];
        let mut r0 = 0;
        while r0 < m {
            let nr = rows.min(m - r0);
            let blk = &mut buf[..nr * n];
            bdt.decode_into(&bytes[r0 * n * bdt.size()..(r0 + nr) * n * bdt.size()], blk);
            if let Some((i, x)) = blk.iter().enumerate().find(|(_, x)| !x.is_finite()) {
                fails.push(fail(
                    "finite",
                    &tb.name,
                    cx.base_file(tb),
                    Some(module),
                    format!("W̃0 element {} is {x}", at(r0 * n + i, n)),
                ));
                break;
            }
            r0 += nr;
        }
        tc.ok = fails.is_empty();
        return Ok((tc, fails));
    }

    let w0 = cx.original.read_f32_finite(to)?;
    let sigma_ref: Vec<f64>;
    let mut scale_tol = SCALE_TOL;
    if cfg.init == Init::Svd {
        let (cert, sigma_hat, sigma_ok) = certificate(cx, t, &f, &w0, &mut fails);
        tc.certificate = Some(cert);
        if sigma_ok {
            sigma_ref = f.sigma.iter().map(|&x| x as f64).collect();
        } else {
            sigma_ref = sigma_hat;
            scale_tol += 8.0 * cfg.adapter_dtype.unit_roundoff();
        }
    } else {
        if let Some(i) = f.sigma.iter().position(|&x| x != 0.0) {
            fails.push(fail(
                "singular-values",
                keys.sigma.as_str(),
                &cx.adapter_file,
                Some(module),
                format!(
                    "init `no-svd` stores zero singular values, σ_{} = {}",
                    i + 1,
                    f.sigma[i]
                ),
            ));
        }
        sigma_ref = f.sigma.iter().map(|&x| x as f64).collect();
    }
    scale_rule(cx, t, &f, &sigma_ref, scale_tol, &mut fails);
    invariant(cx, t, tb, bdt, &f, &w0, &mut tc, &mut fails);
    tc.ok = fails.is_empty();
    Ok((tc, fails))
}

/// The SVD certificate of the stored triplets. Returns the certificate, the
/// recovered σ̂, and whether the stored singular values match the certified ones.
fn certificate(
    cx: &Cx,
    t: &Target,
    f: &TargetFactors,
    w0: &[f32],
    fails: &mut Vec<Failure>,
) -> (Certificate, Vec<f64>, bool) {
    let cfg = cx.cfg;
    let (m, n) = (t.shape[0], t.shape[1]);
    let module = t.module.as_str();
    let keys = Keys::new(module);
    let r = cfg.rank;
    let rho = match cfg.convention {
        Convention::Paper => 1.0,
        Convention::Reference => cfg.rho.unwrap_or(1.0),
    };
    let mut u = Mat::<f64>::zeros(m, r);
    let mut v = Mat::<f64>::zeros(n, r);
    let mut sh = vec![0f64; r];
    let mut norms = vec![(0f64, 0f64, 0f64, 0usize); r]; // (‖A_c‖, ‖B_c‖, s, expert)
    for e in 0..cfg.num_experts {
        let (a, b, s) = f.expert(cfg, e);
        let (c0, rk) = slice_of(cfg, e);
        for c in 0..rk {
            let k = c0 + c;
            let nb = (0..m)
                .map(|i| (b[i * rk + c] as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            let na = (0..n)
                .map(|j| (a[c * n + j] as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            sh[k] = s as f64 * rho * nb * na;
            norms[k] = (na, nb, s as f64, e);
            if nb > 0.0 {
                for i in 0..m {
                    u[(i, k)] = b[i * rk + c] as f64 / nb;
                }
            }
            if na > 0.0 {
                for j in 0..n {
                    v[(j, k)] = a[c * n + j] as f64 / na;
                }
            }
        }
    }
    let w = MatRef::from_row_major_slice(w0, m, n);
    let res = crate::svd::residuals(w, &sh, u.as_ref(), v.as_ref());
    let ua = cfg.adapter_dtype.unit_roundoff();
    let bound = cfg.svd.tol + 8.0 * ua;
    let cert = Certificate {
        max_residual: res.iter().copied().fold(0.0, f64::max),
        bound,
    };
    let s1 = sh
        .iter()
        .copied()
        .chain(f.sigma.iter().map(|&x| x as f64))
        .fold(0.0, f64::max);
    let ok: Vec<bool> = res.iter().map(|&x| x <= bound).collect();
    let mut blamed: HashSet<(String, usize)> = HashSet::new();
    for k in (0..r).filter(|&k| !ok[k]) {
        let (na, nb, s, e) = norms[k];
        let c = k - slice_of(cfg, e).0;
        let (ka, kb) = if e < cfg.num_generalized_experts {
            (&keys.gen_a, &keys.gen_b)
        } else {
            (&keys.spec_a, &keys.spec_b)
        };
        let uk: Vec<f64> = (0..m).map(|i| u[(i, k)]).collect();
        let vk: Vec<f64> = (0..n).map(|j| v[(j, k)]).collect();
        let scale2 = (s1 * s1).max(f64::MIN_POSITIVE);
        let r_b = direction_residual(w0, m, n, &uk, true) / scale2;
        let r_a = direction_residual(w0, m, n, &vk, false) / scale2;
        let dir_bound = 4.0 * bound;
        let what = format!(
            "{} component {c} (σ_{}): certificate residual {:.3e} > bound {:.3e}",
            expert_label(cfg, e),
            k + 1,
            res[k],
            bound
        );
        let mut blame = |tensor: &str, check: &'static str, why: String| {
            if blamed.insert((tensor.to_string(), e)) {
                fails.push(fail(
                    check,
                    tensor,
                    &cx.adapter_file,
                    Some(module),
                    format!("{what}: {why}"),
                ));
            }
        };
        if r_a > dir_bound || r_b > dir_bound || r_a.is_nan() || r_b.is_nan() {
            if r_a > dir_bound || r_a.is_nan() {
                blame(
                    ka,
                    "svd-certificate",
                    format!("row {c} of `lora_A` is not a right singular vector of W0 (direction residual {r_a:.3e} > {dir_bound:.3e})"),
                );
            }
            if r_b > dir_bound || r_b.is_nan() {
                blame(
                    kb,
                    "svd-certificate",
                    format!("column {c} of `lora_B` is not a left singular vector of W0 (direction residual {r_b:.3e} > {dir_bound:.3e})"),
                );
            }
            continue;
        }
        // Directions are singular vectors: the magnitude is off.
        let rq = rayleigh(w0, m, n, &uk, &vk);
        let (a2, b2) = (s * rho * na * na, s * rho * nb * nb);
        if (a2 - b2).abs() > (6.0 * ua + 1e-9) * a2.max(b2) {
            let (tensor, val) = if (a2 - rq).abs() >= (b2 - rq).abs() {
                (ka, a2)
            } else {
                (kb, b2)
            };
            blame(
                tensor,
                "factor-norm",
                format!(
                    "s·ρ·‖·‖² of the factor is {val:.6e}, but uᵀ W0 v = {rq:.6e} (‖A_c‖ ≠ ‖B_c‖)"
                ),
            );
        } else {
            blame(
                &keys.scaling,
                "svd-certificate",
                format!(
                    "recovered σ = s·ρ·‖B_c‖·‖A_c‖ = {:.6e}, but uᵀ W0 v = {rq:.6e}: the scale s = {s} does not match its factors",
                    sh[k]
                ),
            );
        }
    }
    // Certified components must match the stored singular values.
    let tol_rel = 4.0 * ua + 4.0 * f64::from(f32::EPSILON) / 2.0;
    let mut sigma_ok = true;
    for k in (0..r).filter(|&k| ok[k]) {
        let stored = f.sigma[k] as f64;
        if (stored - sh[k]).abs() > tol_rel * sh[k] + f64::from(f32::EPSILON) / 2.0 * s1 {
            if sigma_ok {
                fails.push(fail(
                    "singular-values",
                    keys.sigma.as_str(),
                    &cx.adapter_file,
                    Some(module),
                    format!(
                        "σ_{} stored as {stored:.6e}, but the certified factors give s·ρ·‖B‖·‖A‖ = {:.6e}",
                        k + 1,
                        sh[k]
                    ),
                ));
            }
            sigma_ok = false;
        }
    }
    (cert, sh, sigma_ok)
}

/// `ulp(x)` (spacing from |x| to the next larger value) of a value `x` that is
/// exactly representable in `dt`: a bit increment for f32 and bf16 (bf16 is the top
/// half of an f32), [`FloatDtype::ulp`] otherwise.
fn stored_ulp(dt: FloatDtype, x: f32) -> f64 {
    let step = match dt {
        FloatDtype::F32 => 1,
        FloatDtype::Bf16 => 1 << 16,
        FloatDtype::F16 => return dt.ulp(x),
    };
    let a = x.abs();
    f32::from_bits(a.to_bits() + step) as f64 - a as f64
}

/// `‖W Wᵀ x − λ x‖` with `λ = ‖Wᵀ x‖²` (`left`), or `‖Wᵀ W x − λ x‖` with
/// `λ = ‖W x‖²`: zero iff the unit vector `x` is a singular vector on its own.
fn direction_residual(w: &[f32], m: usize, n: usize, x: &[f64], left: bool) -> f64 {
    let mut y = vec![0f64; if left { n } else { m }];
    let mut z = vec![0f64; x.len()];
    if left {
        for i in 0..m {
            let row = &w[i * n..(i + 1) * n];
            for (yj, &wij) in y.iter_mut().zip(row) {
                *yj += wij as f64 * x[i];
            }
        }
        for i in 0..m {
            let row = &w[i * n..(i + 1) * n];
            z[i] = row.iter().zip(&y).map(|(&a, b)| a as f64 * b).sum();
        }
    } else {
        for i in 0..m {
            let row = &w[i * n..(i + 1) * n];
            y[i] = row.iter().zip(x).map(|(&a, b)| a as f64 * b).sum();
        }
        for i in 0..m {
            let row = &w[i * n..(i + 1) * n];
            for (zj, &wij) in z.iter_mut().zip(row) {
                *zj += wij as f64 * y[i];
            }
        }
    }
    let lambda: f64 = y.iter().map(|a| a * a).sum();
    z.iter()
        .zip(x)
        .map(|(a, b)| (a - lambda * b).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// `uᵀ W v`.
fn rayleigh(w: &[f32], m: usize, n: usize, u: &[f64], v: &[f64]) -> f64 {
    (0..m)
        .map(|i| {
            u[i] * w[i * n..(i + 1) * n]
                .iter()
                .zip(v)
                .map(|(&a, b)| a as f64 * b)
                .sum::<f64>()
        })
        .sum()
}

/// Stored scales against the configured rule evaluated on `sigma`.
fn scale_rule(
    cx: &Cx,
    t: &Target,
    f: &TargetFactors,
    sigma: &[f64],
    tol: f64,
    fails: &mut Vec<Failure>,
) {
    let cfg = cx.cfg;
    let (m, n) = (t.shape[0], t.shape[1]);
    let key = Keys::new(&t.module).scaling;
    let floor = (m.max(n) as f64)
        * f64::from(f32::EPSILON)
        * sigma.first().copied().unwrap_or(0.0)
        * cfg.specialized_rank as f64;
    let rule = match cfg.convention {
        Convention::Paper => match (cfg.specialized_scaling, cfg.init) {
            (SpecializedScaling::TraceInverse, Init::Svd) => {
                "s_g, then trace-inverse s_base·C/Tr(Σ_i)"
            }
            _ => "s_g, then constant s_base",
        },
        Convention::Reference => match cfg.specialized_scaling {
            SpecializedScaling::TraceInverse => "√(3ηn/r_g), then trace-inverse s_base·C/Tr(Σ_i)",
            _ => "√(3ηn/r_e)",
        },
    };
    match scales(cfg, sigma, n, floor) {
        Err(reason) => fails.push(fail(
            "scale-rule",
            key.as_str(),
            &cx.adapter_file,
            Some(&t.module),
            format!("the rule `{rule}` is undefined here ({reason}); init skips such targets"),
        )),
        Ok(want) => {
            let bad: Vec<String> = want
                .iter()
                .zip(&f.scaling)
                .enumerate()
                .filter(|(_, (w, s))| (**s as f64 - **w).abs() > tol * w.abs())
                .map(|(e, (w, s))| format!("{}: {s} (rule {w:.7})", expert_label(cfg, e)))
                .collect();
            if !bad.is_empty() {
                fails.push(fail(
                    "scale-rule",
                    key.as_str(),
                    &cx.adapter_file,
                    Some(&t.module),
                    format!("scales break the rule `{rule}`: {}", bad.join(", ")),
                ));
            }
        }
    }
}

/// E[W_eq] against W0, the storage bound and the rounding of W̃0, in f64 row blocks.
#[allow(clippy::too_many_arguments)]
fn invariant(
    cx: &Cx,
    t: &Target,
    tb: &TensorInfo,
    bdt: FloatDtype,
    f: &TargetFactors,
    w0: &[f32],
    tc: &mut TargetCheck,
    fails: &mut Vec<Failure>,
) {
    let cfg = cx.cfg;
    let (m, n) = (t.shape[0], t.shape[1]);
    let module = t.module.as_str();
    let experts = cfg.num_experts;
    let c: Vec<f64> = (0..experts).map(|e| residual_weight(cfg, e)).collect();
    let gapc: Vec<f64> = (0..experts)
        .map(|e| c[e] - expected_weight(cfg, e))
        .collect();
    let res_sum = ExpertSum::new(cfg, f, &c);
    let gap_sum = gapc
        .iter()
        .any(|&x| x != 0.0)
        .then(|| ExpertSum::new(cfg, f, &gapc));
    let bytes = cx.base.bytes(tb);
    let rows = rows_per_block(m, n);
    let mut wt = vec![0f32; rows * n];
    let mut res = vec![0f64; rows * n];
    let mut gap = vec![0f64; if gap_sum.is_some() { rows * n } else { 0 }];
    let mut st = Storage::default();
    let (mut dev_sq, mut dev_max, mut es_sq, mut hu_sq, mut w0_sq, mut g_sq, mut g_max) =
        (0f64, 0f64, 0f64, 0f64, 0f64, 0f64, 0f64);
    let mut worst_violation: Option<(usize, f64, f64)> = None;
    let mut first_mismatch: Option<(usize, f32, f32)> = None;
    let mut non_finite: Option<(usize, f32)> = None;
    let mut r0 = 0;
    while r0 < m {
        let nr = rows.min(m - r0);
        let wt = &mut wt[..nr * n];
        bdt.decode_into(&bytes[r0 * n * bdt.size()..(r0 + nr) * n * bdt.size()], wt);
        res_sum.rows(r0, nr, &mut res[..nr * n]);
        if let Some(g) = &gap_sum {
            g.rows(r0, nr, &mut gap[..nr * n]);
        }
        let w0b = &w0[r0 * n..(r0 + nr) * n];
        let gapb: &[f64] = if gap_sum.is_some() {
            &gap[..nr * n]
        } else {
            &[]
        };
        for (k, ((&wtv, &w0f), &rk)) in wt.iter().zip(w0b).zip(&res[..nr * n]).enumerate() {
            if !wtv.is_finite() {
                non_finite.get_or_insert((r0 * n + k, wtv));
                continue;
            }
            let w0v = w0f as f64;
            let x = w0v - rk;
            let es = wtv as f64 - x;
            let ea = es.abs();
            let hu = 0.5 * stored_ulp(bdt, wtv);
            let bound = hu + SLACK * (w0v.abs() + (wtv as f64).abs());
            if ea > st.worst_ratio * bound {
                st.worst_ratio = ea / bound;
            }
            if ea > bound {
                let idx = r0 * n + k;
                let ratio = ea / bound;
                st.violations += 1;
                if !matches!(worst_violation, Some((_, r, _)) if r >= ratio) {
                    worst_violation = Some((idx, ratio, es));
                }
                // Within the bound, |W̃0 − round(x)| ≤ 2|W̃0 − x| ≤ ulp(W̃0) since
                // round(x) is the nearest value: the rounding check only needs
                // evaluating where the bound fails.
                let y = bdt.round_f64(x);
                if ((wtv - y) as f64).abs() > bdt.ulp(wtv).max(bdt.ulp(y)) {
                    st.rounding_mismatches += 1;
                    first_mismatch.get_or_insert((idx, wtv, y));
                }
            }
            es_sq += es * es;
            st.max_abs = st.max_abs.max(ea);
            hu_sq += hu * hu;
            st.bound_max_abs = st.bound_max_abs.max(hu);
            w0_sq += w0v * w0v;
            let dev = match gapb.get(k) {
                Some(&g) => {
                    g_sq += g * g;
                    g_max = g_max.max(g.abs());
                    es - g
                }
                None => es,
            };
            dev_sq += dev * dev;
            dev_max = dev_max.max(dev.abs());
        }
        r0 += nr;
    }
    let rel = |sq: f64| {
        if w0_sq > 0.0 {
            (sq / w0_sq).sqrt()
        } else if sq > 0.0 {
            f64::INFINITY
        } else {
            0.0
        }
    };
    st.rel_fro = rel(es_sq);
    st.bound_rel_fro = rel(hu_sq);
    tc.max_abs_error = Some(dev_max);
    tc.rel_fro_error = Some(rel(dev_sq));
    if gap_sum.is_some() {
        tc.gap = Some(Gap {
            fro: g_sq.sqrt(),
            rel_fro: rel(g_sq),
            max_abs: g_max,
        });
    }
    let file = cx.base_file(tb);
    if let Some((idx, x)) = non_finite {
        fails.push(fail(
            "finite",
            &tb.name,
            &file,
            Some(module),
            format!("W̃0 element {} is {x}", at(idx, n)),
        ));
    }
    if let Some((idx, wtv, y)) = first_mismatch {
        fails.push(fail(
            "rounding",
            &tb.name,
            &file,
            Some(module),
            format!(
                "{} of {} W̃0 elements are not round(W0 − W_res) to {bdt} within one ulp; first at {}: stored {wtv:e}, expected {y:e}",
                st.rounding_mismatches,
                m * n,
                at(idx, n)
            ),
        ));
    }
    if let Some((idx, ratio, es)) = worst_violation {
        let what = if tc.gap.is_some() {
            "E[W_eq] + gap = W0"
        } else {
            "E[W_eq] = W0"
        };
        fails.push(fail(
            "invariant",
            &tb.name,
            &file,
            Some(module),
            format!(
                "{what} fails beyond the storage bound ½ulp(W̃0) at {} of {} elements; worst at {}: error {es:.3e} is {ratio:.3e} × its bound",
                st.violations,
                m * n,
                at(idx, n)
            ),
        ));
    }
    tc.storage = Some(st);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stored_ulp_is_the_spacing_above() {
        // ulp(1) = 2^-23 (f32), 2^-7 (bf16); at 2^k the spacing above is the binade's.
        assert_eq!(stored_ulp(FloatDtype::F32, 1.0), 2f64.powi(-23));
        assert_eq!(stored_ulp(FloatDtype::Bf16, -1.0), 2f64.powi(-7));
        assert_eq!(stored_ulp(FloatDtype::Bf16, 0.75), 2f64.powi(-8));
        // 0: the smallest subnormal, 2^-149 (f32) and 2^-133 (bf16).
        assert_eq!(stored_ulp(FloatDtype::F32, 0.0), 2f64.powi(-149));
        assert_eq!(stored_ulp(FloatDtype::Bf16, 0.0), 2f64.powi(-133));
        // It agrees with the general definition on stored values.
        for x in [3.0f32, -0.015625, 1.5e-3, 7.0e5] {
            let b = FloatDtype::Bf16.round_f64(x as f64);
            assert_eq!(stored_ulp(FloatDtype::Bf16, b), FloatDtype::Bf16.ulp(b));
            assert_eq!(stored_ulp(FloatDtype::F32, x), FloatDtype::F32.ulp(x));
        }
    }
}
