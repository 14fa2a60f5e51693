//! The PEFT LoRA export, following PEFT's PiSSA → LoRA conversion: the change of the
//! folded experts since init,
//!
//! `ΔW = Σ_e ω_e s_e B_e A_e − Σ_e c_e s⁰_e B⁰_e A⁰_e`
//!
//! (ω the merge's routing weights of the trained factors, `c_e` the residual weights
//! init subtracted from W0 with the initial factors `B⁰, A⁰, s⁰`: `W0 = W̃0 + W_res`
//! before rounding), so loaded on the original W0 the adapter computes the merged
//! weight without W̃0's rounding noise; it is exactly zero for an untrained adapter
//! under uniform routing (paper convention) and of rank ≤ 2r. Its truncated SVD
//! `U_R Σ_R V_Rᵀ` (certified, [`crate::svd`]) is written as PEFT's
//! `lora_A = Σ_R^{1/2} V_Rᵀ` `[R, n]`, `lora_B = U_R Σ_R^{1/2}` `[m, R]` with
//! `lora_alpha = r = R` (scaling 1), in f32 (formats/peft-lora.md).

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use faer::Mat;
use safetensors::Dtype;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::gse::adapter::Adapter;
use crate::gse::backbone::Backbone;
use crate::gse::fold::{rows_per_block, ExpertSum};
use crate::gse::routing::Routing;
use crate::gse::scales::residual_weight;
use crate::io::checkpoint::Checkpoint;
use crate::io::dtype::FloatDtype;
use crate::io::TensorMeta;
use crate::model::plan::{Slot, Target};
use crate::util::progress::Reporter;

use super::dense::locate_targets;
use super::lora_layout::{error_sq, factors_of, nesting, Item, Unit};
use super::{Dest, Format, Job, Opt, Options, Source, Written};
pub use crate::gse::peft::{lora_config, peft_key, task_type, LoraConfig};

/// Certificate tolerance of the SVD of ΔW in a LoRA export.
pub const SVD_TOL: f64 = 1e-5;

/// `--format peft-lora` (and `gse merge --to-lora R`).
pub struct PeftLora;

impl Format for PeftLora {
    fn name(&self) -> &'static str {
        "peft-lora"
    }
    fn about(&self) -> &'static str {
        "A PEFT LoRA adapter of rank --rank on the original checkpoint"
    }
    fn output(&self) -> crate::io::staging::Output {
        crate::io::staging::Output::Directory
    }
    fn reads(&self) -> &'static [Opt] {
        &[
            Opt::Rank,
            Opt::Init,
            Opt::BaseModelName,
            Opt::Routing,
            Opt::Modules,
            Opt::Runtime,
        ]
    }
    fn prepare<'a>(&self, src: &'a Source<'a>, opts: &'a Options) -> Result<Box<dyn Job + 'a>> {
        let cfg = &src.adapter.config;
        // A trained PiSSA/OLoRA adapter's ΔW = s·(B·A − B⁰·A⁰) has rank ≤ 2r: that
        // rank is exact and the default; anything else has to be asked for.
        let plain = cfg.file_layout == crate::gse::adapter::FileLayout::PeftLora;
        let rank = match (opts.rank, plain) {
            (Some(r), _) => r,
            (None, true) => 2 * cfg.rank,
            (None, false) => {
                return Err(Error::Usage("`--format peft-lora` needs `--rank R`".into()))
            }
        };
        let spec = opts
            .original
            .clone()
            .unwrap_or_else(|| cfg.base_model.clone());
        let original = Checkpoint::open_with(&spec, &src.hub)?;
        let name = match &opts.base_model_name {
            Some(n) => n.clone(),
            None => original.provenance()?.0,
        };
        let model_config = original.config()?;
        let initial = src.adapter.initial(opts.init.as_deref())?;
        let modules = opts.modules.as_deref().map(kind_filter).transpose()?;
        Ok(Box::new(LoraJob {
            modules,
            runtime: opts.runtime,
            src,
            rank,
            spec,
            original,
            name,
            model_config,
            initial,
        }))
    }
}

/// A prepared PEFT LoRA export.
struct LoraJob<'a> {
    src: &'a Source<'a>,
    rank: usize,
    /// The original as given (or recorded).
    spec: String,
    original: Checkpoint,
    /// `base_model_name_or_path`.
    name: String,
    model_config: Option<serde_json::Value>,
    /// The factors at init, when not the adapter's own.
    initial: Option<Adapter>,
    /// `--modules`: the module-kind prefixes whose targets are kept.
    modules: Option<Vec<String>>,
    /// `--for`: the serving runtime.
    runtime: Option<&'static crate::serve::Runtime>,
}

/// The kind prefixes of `--modules` (`language` is `text`; `all` keeps everything,
/// `None`); an empty entry is a usage error.
fn kind_filter(kinds: &[String]) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for k in kinds {
        match k.trim() {
            "" => {
                return Err(Error::Usage(
                    "`--modules`: an empty kind (give kinds such as `language`, `vision`, `text.mlp`, or `all`)".into(),
                ))
            }
            "all" => out.push(String::new()),
            "language" => out.push("text".into()),
            k => out.push(k.trim_end_matches('.').to_string()),
        }
    }
    Ok(out)
}

/// Whether `module`'s kind is one of `prefixes` or below one (at a `.`); the empty
/// prefix (`all`) takes every module.
fn kind_is_kept(module: &str, prefixes: &[String]) -> bool {
    let kind = crate::model::family::module_kind(module);
    prefixes.iter().any(|p| {
        p.is_empty()
            || kind == *p
            || kind
                .strip_prefix(p.as_str())
                .is_some_and(|r| r.starts_with('.'))
    })
}

impl Job for LoraJob<'_> {
    fn inputs(&self) -> Vec<std::path::PathBuf> {
        let mut out = vec![self.original.display_path(), self.original.dir.clone()];
        if let Some(a) = &self.initial {
            out.push(a.tensors.display_path());
        }
        out
    }

    fn write(
        &mut self,
        dest: Dest<'_>,
        out: &Path,
        threads: usize,
        rep: &Reporter,
    ) -> Result<Written> {
        let (src, rank) = (self.src, self.rank);
        let routing = src.routing.name();
        let set = LoraSettings {
            routing: src.routing.clone(),
            rank,
            base_model_name: &self.name,
            model_config: self.model_config.as_ref(),
            init: self.initial.as_ref().unwrap_or(src.adapter),
            exported_by: format!(
                "gse {} export --format peft-lora --rank {rank} --routing {routing}",
                env!("CARGO_PKG_VERSION")
            ),
            svd_tol: SVD_TOL,
            modules: self.modules.as_deref(),
            runtime: self.runtime,
        };
        let summary = export_lora(
            src.adapter,
            src.backbone,
            &self.original,
            &set,
            dest.dir()?,
            threads,
            rep,
        )?;
        let w = summary
            .targets
            .iter()
            .map(|t| t.module.len())
            .max()
            .unwrap_or(0);
        let rows = summary
            .targets
            .iter()
            .map(|t| {
                format!(
                    "{:<w$}  [{}, {}]  rank {:>3}  ‖ΔW − BA‖/‖ΔW‖ {:.3e}  ‖ΔW − BA‖/‖W0‖ {:.3e}",
                    t.module, t.shape[0], t.shape[1], t.kept_rank, t.rel_error, t.rel_error_to_w0
                )
            })
            .collect();
        let cfg = &self.src.adapter.config;
        let bound = if cfg.file_layout == crate::gse::adapter::FileLayout::PeftLora {
            // The change since a plain-LoRA init: two rank-r terms.
            let exact = 2 * cfg.rank;
            format!(
                "; ΔW since the {} init has rank ≤ 2r = {exact}{}",
                if cfg.init == crate::gse::adapter::Init::Qr {
                    "OLoRA"
                } else {
                    "PiSSA"
                },
                if rank >= exact {
                    ", kept whole".to_string()
                } else {
                    format!(", truncated to {rank} (per-target errors above)")
                }
            )
        } else {
            String::new()
        };
        let mut text = format!(
            "exported {} targets as a PEFT LoRA adapter of rank {rank} (lora_alpha {rank}, scaling 1) into `{}` ({}) in {:.1} s; worst relative error {:.3e}{bound}",
            summary.targets.len(),
            out.display(),
            crate::util::progress::human_bytes(summary.bytes_written),
            summary.wall_seconds,
            summary.max_rel_error
        );
        if let Some(rt) = self.runtime {
            for n in &summary.notes {
                text.push_str(&format!("\nnote: {n}"));
            }
            text.push_str(&format!(
                "\nserve with {}: {} (the adapter on the original `{}`; `gse check {}` replays its loading)",
                rt.release,
                summary.server_options.join(" "),
                self.spec,
                out.display()
            ));
        }
        let mut json = serde_json::Map::new();
        json.insert("mode".into(), "lora".into());
        json.insert("routing".into(), routing.into());
        json.insert("base_model".into(), self.spec.clone().into());
        json.insert("base_model_name_or_path".into(), self.name.clone().into());
        json.insert(
            "summary".into(),
            serde_json::to_value(&summary).unwrap_or_default(),
        );
        Ok(Written {
            json,
            rows,
            summary: text,
        })
    }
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
    /// `--for`: the options the server needs.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub server_options: Vec<String>,
    /// `--for`: what the user should know about serving it.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
}

/// What a LoRA export needs besides the adapter.
pub struct LoraSettings<'a> {
    pub routing: Routing,
    pub rank: usize,
    /// Written to `base_model_name_or_path`.
    pub base_model_name: &'a str,
    /// The original model's `config.json` (its `architectures` give `task_type`).
    pub model_config: Option<&'a serde_json::Value>,
    /// The factors at init (`adapter_model.safetensors` of the init, or the trained
    /// directory's copy of it); the adapter's own when it is at init.
    pub init: &'a Adapter,
    /// Provenance, written to the safetensors `__metadata__` (PEFT does not read it).
    pub exported_by: String,
    pub svd_tol: f64,
    /// `--modules`: keep only targets of these module-kind prefixes (`None`: all).
    pub modules: Option<&'a [String]>,
    /// `--for`: keep only what this runtime applies, named as it maps them.
    pub runtime: Option<&'static crate::serve::Runtime>,
}

/// Exports the change `ΔW` of every target since init (module docs) as a PEFT LoRA adapter into `out_dir`
/// (a staging directory): `adapter_model.safetensors` and `adapter_config.json`.
pub fn export_lora(
    adapter: &Adapter,
    backbone: &Backbone,
    original: &Checkpoint,
    set: &LoraSettings,
    out_dir: &Path,
    threads: usize,
    rep: &Reporter,
) -> Result<LoraSummary> {
    let start = Instant::now();
    let cfg = &adapter.config;
    let base = backbone.tensors();
    let r = set.rank;
    let targets = locate_targets(cfg, base)?;
    // Tensors holding targets, in the storage order of DIR/base, with their W0 in the
    // original.
    let items: Vec<Item> = base
        .shards
        .iter()
        .flat_map(|s| s.tensors.iter().map(|&i| &base.tensors[i]))
        .filter_map(|tb| targets.get(&tb.name).map(|ts| (tb, ts)))
        .map(|(tb, ts)| {
            Ok(Item {
                tb,
                to: original.require(&tb.name)?,
                targets: ts,
            })
        })
        .collect::<Result<_>>()?;
    // MoE routers (adapted under `init --include-routers`) are not nn.Linear modules in
    // transformers 5.x, so PEFT cannot load a LoRA on them: they are left out, said once.
    let (routers, items): (Vec<_>, Vec<_>) = items.into_iter().partition(|it| {
        crate::model::plan::is_moe_router(&TensorMeta {
            name: it.tb.name.clone(),
            dtype: it.tb.dtype,
            shape: it.tb.shape.clone(),
        })
    });
    if let Some(first) = routers.first() {
        rep.warn(&format!(
            "{} MoE router targets (e.g. `{}`) are left out of the LoRA export: PEFT cannot load a LoRA on a router; their change is not exported",
            routers.len(),
            first.tb.name
        ));
    }
    // `--modules`: targets of other kinds are left out, said before anything is written.
    let (items, dropped): (Vec<_>, Vec<_>) = match set.modules {
        None => (items, Vec::new()),
        Some(kinds) => items
            .into_iter()
            .partition(|it| kind_is_kept(&it.targets[0].module, kinds)),
    };
    if let Some(first) = dropped.first() {
        rep.warn(&format!(
            "`--modules`: {} of {} targets left out of the LoRA export (e.g. `{}`, of kind `{}`)",
            dropped.len(),
            dropped.len() + items.len(),
            first.targets[0].module,
            crate::model::family::module_kind(&first.targets[0].module)
        ));
    }
    if items.is_empty() {
        return Err(Error::Usage(format!(
            "`--modules`: no target is of the kinds {:?} (`gse budget` lists the kinds of a model)",
            set.modules.unwrap_or_default()
        )));
    }
    // Each target keeps rank min(R, out, in): a higher rank would only store zero rows
    // (a rank of 100000 once wrote 18.7 GB for a 3 MB model). PEFT reads the capped
    // ranks from `rank_pattern` (and `alpha_pattern`, so every scaling stays α/r = 1).
    let nested = nesting(&items);
    let prefixes = crate::model::family::module_prefixes(set.model_config);
    let units: Vec<Unit> = items
        .iter()
        .map(|it| Unit::of(it, r, &nested, prefixes))
        .collect();
    // `--for`: what the runtime applies, each named as it maps it; checked again on
    // exactly the units written.
    let (items, units, served) = match set.runtime {
        None => (items, units, None),
        Some(rt) => {
            let stored = items
                .iter()
                .map(|it| Unit::of(it, r, &nested, &[]))
                .collect();
            let (kept, served) = super::serving::restrict(
                rt,
                set.model_config,
                original,
                items,
                units,
                stored,
                r,
                rep,
            )?;
            let (items, by_stored): (Vec<Item>, Vec<bool>) = kept.into_iter().unzip();
            let nested = nesting(&items);
            let units: Vec<Unit> = items
                .iter()
                .zip(&by_stored)
                .map(|(it, &s)| Unit::of(it, r, &nested, if s { &[] } else { prefixes }))
                .collect();
            super::serving::confirm(rt, set.model_config, original, &units, r)?;
            (items, units, Some(served))
        }
    };
    let bytes = units.iter().try_fold(0u64, |acc, u| {
        let [a, b] = u.shapes();
        ((a[0] as u64).checked_mul(a[1] as u64))
            .and_then(|x| x.checked_add((b[0] as u64).checked_mul(b[1] as u64)?))
            .and_then(|x| x.checked_mul(4))
            .and_then(|x| acc.checked_add(x))
    });
    if bytes.is_none() {
        return Err(Error::Usage(format!(
            "LoRA rank {r}: the adapter's size overflows 64 bits"
        )));
    }
    let capped: Vec<(&str, usize)> = units
        .iter()
        .filter(|u| u.kept < r)
        .map(|u| (u.pattern_key.as_str(), u.kept))
        .collect();
    if !capped.is_empty() {
        rep.info(&format!(
            "note: LoRA rank {r} is above min(out, in) of {} of {} targets; each keeps rank min({r}, out, in) (`rank_pattern` in adapter_config.json)",
            capped.len(),
            units.len()
        ));
    }
    let mut specs = Vec::with_capacity(2 * items.len());
    for (it, u) in items.iter().zip(&units) {
        if it.to.shape != it.tb.shape {
            return Err(Error::Shape {
                tensor: it.to.name.clone(),
                path: original.shard_path(it.to).to_path_buf(),
                expected: it.tb.shape.clone(),
                got: it.to.shape.clone(),
            });
        }
        let [sa, sb] = u.shapes();
        for (name, shape) in [(&u.key_a, sa), (&u.key_b, sb)] {
            specs.push(TensorMeta {
                name: name.clone(),
                dtype: Dtype::F32,
                shape: shape.to_vec(),
            });
        }
    }
    let model_path = out_dir.join("adapter_model.safetensors");
    let mut writer = crate::io::writer::SafetensorsWriter::create(
        &model_path,
        Some(
            [
                ("format".to_string(), "pt".to_string()),
                ("exported_by".to_string(), set.exported_by.clone()),
            ]
            .into_iter()
            .collect(),
        ),
        specs,
    )?;
    let total: u64 = items.iter().map(|it| it.tb.range.len() as u64).sum();
    let bar = rep.bytes_bar(total, "to-lora");
    let mut reports = Vec::with_capacity(items.len());
    // One piece per tensor holding targets (a fused tensor whole: its LoRA stacks every
    // expert), through the one streaming pass, reading the original beside the backbone.
    let index: HashMap<&str, usize> = base
        .tensors
        .iter()
        .enumerate()
        .map(|(i, t)| (t.name.as_str(), i))
        .collect();
    let pieces: Vec<crate::model::plan::Piece> = items
        .iter()
        .enumerate()
        .map(|(k, it)| crate::model::plan::Piece {
            tensor: index[it.tb.name.as_str()],
            bytes: 0..it.tb.range.len(),
            target: Some(k),
        })
        .collect();
    let beside = crate::model::pass::Beside {
        pieces_of: base,
        other: original,
    };
    let unit = |p: &crate::model::plan::Piece| p.target.unwrap_or_default();
    crate::model::pass::run(
        &pieces,
        threads,
        &[base, &beside],
        |p| {
            lora_unit(
                adapter,
                backbone,
                original,
                set,
                &items[unit(p)],
                &units[unit(p)],
            )
        },
        |p, (a, b, rs)| {
            let (it, u) = (&items[unit(p)], &units[unit(p)]);
            writer.write(&u.key_a, &FloatDtype::F32.encode(&a))?;
            writer.write(&u.key_b, &FloatDtype::F32.encode(&b))?;
            for report in rs {
                if !report.svd_converged {
                    rep.warn(&format!(
                        "`{}`: SVD certificate of ΔW not met (worst residual {:.2e} > tol {:.1e}); the reported error is measured all the same",
                        report.module, report.svd_max_residual, set.svd_tol
                    ));
                }
                reports.push(report);
            }
            bar.inc(it.tb.range.len() as u64);
            Ok(())
        },
    )?;
    let written = writer.finish()?;
    bar.finish_and_clear();
    let target_modules: Vec<&str> = units
        .iter()
        .filter(|u| !u.experts)
        .map(|u| u.pattern_key.as_str())
        .collect();
    // Fused expert tensors go through `target_parameters` (PEFT's `ParamWrapper`).
    let target_parameters: Vec<&str> = units
        .iter()
        .filter(|u| u.experts)
        .map(|u| u.pattern_key.as_str())
        .collect();
    let pattern: serde_json::Map<String, serde_json::Value> = capped
        .iter()
        .map(|(key, k)| (key.to_string(), serde_json::Value::from(*k)))
        .collect();
    let config = lora_config(&LoraConfig {
        r,
        alpha: r as f64,
        target_modules: &target_modules,
        target_parameters: &target_parameters,
        rank_pattern: &pattern,
        alpha_pattern: &pattern,
        modules_to_save: &[],
        base_model_name: set.base_model_name,
        model_config: set.model_config,
    });
    crate::io::writer::write_json(&out_dir.join("adapter_config.json"), &config)?;
    let max_rel_error = reports.iter().map(|t| t.rel_error).fold(0.0, f64::max);
    Ok(LoraSummary {
        rank: r,
        targets: reports,
        max_rel_error,
        bytes_written: written,
        wall_seconds: start.elapsed().as_secs_f64(),
        server_options: served
            .as_ref()
            .map(|s| s.options.clone())
            .unwrap_or_default(),
        notes: served.map(|s| s.notes).unwrap_or_default(),
    })
}

/// The LoRA of one tensor: `(lora_A, lora_B, reports)`. A fused expert tensor's
/// experts are stacked as PEFT's `ParamWrapper` reads them: `lora_A [k·E, n]` with
/// expert e's `A_e` in rows `e·k .. (e+1)·k`, `lora_B [m, k·E]` with `B_e`'s column c
/// at column `c·E + e` (`get_delta_weight`: `B.reshape(m, k, E)`, `A.reshape(E, k, n)`,
/// `ΔW_e = B[:, :, e] · A[e]`). An expert that is no target stays zero.
fn lora_unit(
    adapter: &Adapter,
    backbone: &Backbone,
    original: &Checkpoint,
    set: &LoraSettings,
    it: &Item,
    u: &Unit,
) -> Result<(Vec<f32>, Vec<f32>, Vec<LoraTarget>)> {
    // W0 of the tensor: through a rebuilt backbone the recorded original, copied and
    // hash-checked whole (the bytes decoded are the bytes hashed); else the original
    // as given.
    let checked = backbone.original_tensor(it.tb)?;
    let raw: &[u8] = checked.as_deref().unwrap_or_else(|| original.bytes(it.to));
    let dt = original.float_dtype(it.to)?;
    let path = original.shard_path(it.to);
    let w0 = |t: &Target| {
        let r = t.elements();
        t.decode(&raw[r.start * dt.size()..r.end * dt.size()], dt, path)
    };
    if !u.experts {
        let t = &it.targets[0];
        let (a, b, report) = lora_target(adapter, set, t, &w0(t)?)?;
        return Ok((a, b, vec![report]));
    }
    let (k, e_all, m, n) = (u.kept, u.count, u.m, u.n);
    let mut a_all = vec![0f32; k * e_all * n];
    let mut b_all = vec![0f32; m * k * e_all];
    let mut reports = Vec::with_capacity(it.targets.len());
    for t in it.targets {
        let Slot::Expert { index: e, .. } = t.slot else {
            continue;
        };
        let (a, b, report) = lora_target(adapter, set, t, &w0(t)?)?;
        a_all[e * k * n..(e + 1) * k * n].copy_from_slice(&a);
        for row in 0..m {
            for c in 0..k {
                b_all[row * k * e_all + c * e_all + e] = b[row * k + c];
            }
        }
        reports.push(report);
    }
    Ok((a_all, b_all, reports))
}

/// One target of [`export_lora`]: `(lora_A [k, n], lora_B [m, k], report)` with
/// `k = min(R, m, n)`; `w0` is its W0 `[m, n]` in the original.
fn lora_target(
    adapter: &Adapter,
    set: &LoraSettings,
    t: &Target,
    w0: &[f32],
) -> Result<(Vec<f32>, Vec<f32>, LoraTarget)> {
    let cfg = &adapter.config;
    let module = &t.module;
    let (m, n, r) = (t.shape[0], t.shape[1], set.rank);
    // Rank min(R, out, in) (see `export_lora`).
    let f = adapter.finite_factors(module, m, n)?;
    let trained = ExpertSum::new(cfg, &f, &set.routing.weights(cfg, module));
    let icfg = &set.init.config;
    let f0 = set.init.finite_factors(module, m, n)?;
    let coef: Vec<f64> = (0..icfg.num_experts)
        .map(|e| residual_weight(icfg, e))
        .collect();
    let init = ExpertSum::new(icfg, &f0, &coef);
    let delta = DeltaRows {
        trained: &trained,
        init: &init,
        n,
    };
    let w0sq: f64 = w0.iter().map(|w| (*w as f64) * (*w as f64)).sum();
    // ‖ΔW‖_F from ΔW's rows in f64 (exactly 0 when the factors are the initial ones:
    // the same products in the same order).
    let mut dsq = 0f64;
    delta.each(m, |_, _, blk| dsq += blk.iter().map(|x| x * x).sum::<f64>());
    // ΔW = L Rᵀ exactly: L = [(ω s B)ᵀᵀ | −(c s⁰ B⁰)ᵀᵀ] (m × q), R = [Aᵀ | A⁰ᵀ] (n × q),
    // q ≤ 2r; its SVD from the factors is exact to f64 rounding (crate::svd::product_svd).
    let (at1, bwt1) = trained.factors();
    let (at0, bwt0) = init.factors();
    let (q1, q0) = (at1.ncols(), at0.ncols());
    let lf = Mat::<f64>::from_fn(m, q1 + q0, |i, c| {
        if c < q1 {
            bwt1[(c, i)]
        } else {
            -bwt0[(c - q1, i)]
        }
    });
    let rf = Mat::<f64>::from_fn(n, q1 + q0, |j, c| {
        if c < q1 {
            at1[(j, c)]
        } else {
            at0[(j, c - q1)]
        }
    });
    let mut svd = crate::svd::product_svd(lf.as_ref(), rf.as_ref()).map_err(|e| Error::Svd {
        tensor: t.name.clone(),
        reason: e.to_string(),
    })?;
    // Triplets at the f64 rounding level of the product (‖L‖·‖R‖·q·2⁻⁵²) are noise, and
    // a ΔW that is exactly zero keeps none: the export of an untrained adapter is zero.
    let fro = |x: &Mat<f64>| x.norm_l2();
    let floor = fro(&lf) * fro(&rf) * (q1 + q0).max(1) as f64 * f64::EPSILON;
    // Each target's LoRA has rank min(R, out, in) (see `export_lora`).
    let kept = r.min(m.min(n));
    let k = if dsq == 0.0 {
        0
    } else {
        (0..kept.min(svd.s.len()))
            .take_while(|&c| svd.s[c] > floor)
            .count()
    };
    svd.residuals.truncate(k);
    svd.converged = svd.residuals.iter().all(|&x| x <= set.svd_tol);
    let (a, b) = factors_of(&svd, k, kept, m, n);
    // ‖ΔW − B·A‖_F with the stored (f32) factors, ΔW recomputed in f64.
    let esq = error_sq(&a, &b, k, kept, m, n, |f| delta.each(m, f));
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

/// `ΔW = trained − init` (two expert sums), row block by row block in f64.
struct DeltaRows<'a> {
    trained: &'a ExpertSum,
    init: &'a ExpertSum,
    n: usize,
}

impl DeltaRows<'_> {
    fn each(&self, m: usize, mut f: impl FnMut(usize, usize, &[f64])) {
        let n = self.n;
        let rows = rows_per_block(m, n);
        let (mut a, mut b) = (vec![0f64; rows * n], vec![0f64; rows * n]);
        let mut r0 = 0;
        while r0 < m {
            let nr = rows.min(m - r0);
            let (a, b) = (&mut a[..nr * n], &mut b[..nr * n]);
            self.trained.rows(r0, nr, a);
            self.init.rows(r0, nr, b);
            for (x, y) in a.iter_mut().zip(b.iter()) {
                *x -= *y;
            }
            f(r0, nr, a);
            r0 += nr;
        }
    }
}
