//! The dense merge: every target folded into a mirror of `DIR/base`,
//!
//! `W = W̃0 + Σ_e ω_e · s_e · B_e A_e`,
//!
//! computed in f64 over blocks of rows ([`crate::gse::fold`]) from the stored factors and
//! rounded **once** to the output dtype; every other tensor and file is copied byte for
//! byte. The weights `ω` come from a [`Routing`] ([`crate::gse::routing`]): routing is
//! input-dependent, so a merge of routed experts reproduces the layer only in
//! expectation (docs/merge.md).
//!
//! Dtypes: the output is one dtype throughout, the one its `config.json` declares.
//! `--dtype same` keeps each target's dtype in `DIR/base`, except that `W̃0` stored
//! wider than the model (`init --base-dtype f32`) is rounded back to the dtype
//! `config.json` declares (`torch_dtype`/`dtype`), so the merged model is what it says
//! it is. `--dtype D` writes **every** float tensor in `D` (non-targets converted:
//! exactly when widening, rounded once when narrowing) and sets `config.json`'s
//! `torch_dtype`/`dtype` to `D`.

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use safetensors::Dtype;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::gse::adapter::{Adapter, AdapterConfig, BaseDtype};
use crate::gse::backbone::Backbone;
use crate::gse::fold::{fold_blocks, ExpertSum};
use crate::gse::routing::Routing;
use crate::io::checkpoint::{Checkpoint, TensorInfo};
use crate::io::dtype::FloatDtype;
use crate::model::plan::{Plan, Target};
use crate::util::progress::Reporter;

use super::{Dest, Format, Job, Opt, Options, Source, Written};

/// `--format dense` (and `gse merge`).
pub struct Dense;

impl Format for Dense {
    fn name(&self) -> &'static str {
        "dense"
    }
    fn about(&self) -> &'static str {
        "A dense checkpoint mirroring the backbone with the experts folded in (as `gse merge`)"
    }
    fn output(&self) -> crate::io::staging::Output {
        crate::io::staging::Output::Directory
    }
    fn reads(&self) -> &'static [Opt] {
        &[Opt::Dtype, Opt::Routing]
    }
    fn prepare<'a>(&self, src: &'a Source<'a>, opts: &'a Options) -> Result<Box<dyn Job + 'a>> {
        Ok(Box::new(DenseJob {
            src,
            set: MergeSettings {
                routing: src.routing.clone(),
                dtype: opts.dtype,
            },
        }))
    }
}

struct DenseJob<'a> {
    src: &'a Source<'a>,
    set: MergeSettings,
}

impl Job for DenseJob<'_> {
    fn inputs(&self) -> Vec<std::path::PathBuf> {
        Vec::new()
    }

    fn write(
        &mut self,
        dest: Dest<'_>,
        out: &Path,
        threads: usize,
        rep: &Reporter,
    ) -> Result<Written> {
        let set = &self.set;
        let summary = merge_checkpoint(
            self.src.adapter,
            self.src.backbone,
            set,
            dest.dir()?,
            threads,
            rep,
        )?;
        let dtype = set.dtype.map(|d| d.name()).unwrap_or("same");
        let mut json = serde_json::Map::new();
        json.insert("mode".into(), "checkpoint".into());
        json.insert("routing".into(), set.routing.name().into());
        json.insert("dtype".into(), dtype.into());
        json.insert(
            "summary".into(),
            serde_json::to_value(&summary).unwrap_or_default(),
        );
        Ok(Written {
            json,
            rows: Vec::new(),
            summary: format!(
                "merged {} targets ({} tensors) into `{}` (routing {}, dtype {dtype}): wrote {} in {:.1} s",
                summary.targets,
                summary.tensors,
                out.display(),
                set.routing.name(),
                crate::util::progress::human_bytes(summary.bytes_written),
                summary.wall_seconds
            ),
        })
    }
}

/// What a merge does besides reading the adapter.
#[derive(Clone, Debug)]
pub struct MergeSettings {
    pub routing: Routing,
    /// `None`: each merged weight keeps its dtype in `DIR/base`.
    pub dtype: Option<FloatDtype>,
}

/// The targets of an adapter located in a checkpoint ([`crate::model::plan::locate`]),
/// by tensor name (a fused expert tensor's in expert order).
pub fn locate_targets(
    cfg: &AdapterConfig,
    ck: &Checkpoint,
) -> Result<HashMap<String, Vec<Target>>> {
    let get = |n: &str| ck.get(n).map(|t| (t.dtype, t.shape.as_slice()));
    let mut out: HashMap<String, Vec<Target>> = HashMap::new();
    for module in &cfg.target_modules {
        let t = crate::model::plan::locate(module, &get).map_err(|reason| {
            Error::Usage(format!("`{}`: {reason}", ck.display_path().display()))
        })?;
        out.entry(t.tensor.clone()).or_default().push(t);
    }
    for ts in out.values_mut() {
        ts.sort_by_key(|t| t.elements().start);
    }
    Ok(out)
}

/// The merged `[m, n]` weight of target `t` in `odt`, from its `W̃0` matrix `w`.
fn merge_target(
    adapter: &Adapter,
    set: &MergeSettings,
    t: &Target,
    w: (&[u8], FloatDtype),
    odt: FloatDtype,
    file: &Path,
) -> Result<Vec<u8>> {
    let cfg = &adapter.config;
    let (m, n) = (t.shape[0], t.shape[1]);
    let f = adapter.finite_factors(&t.module, m, n)?;
    let sum = ExpertSum::new(cfg, &f, &set.routing.weights(cfg, &t.module));
    let mut out = Vec::with_capacity(m * n * odt.size());
    fold_blocks(w, (t.name.as_str(), file), &sum, m, n, |r0, _, blk| {
        let at = out.len();
        odt.encode_f64_into(blk, &mut out);
        if let Some(k) = odt.first_non_finite(&out[at..]) {
            return Err(Error::Numeric {
                tensor: t.name.clone(),
                reason: format!("merged element {} ({}) overflows {odt}", r0 * n + k, blk[k]),
            });
        }
        Ok(())
    })?;
    Ok(out)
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

/// Merges every target of `adapter` into a mirror of its backbone (`DIR/base`, or the
/// original it is rebuilt from: `crate::gse::backbone`) written
/// into `out_dir` (a staging directory the caller commits). Non-target tensors are
/// copied byte for byte; tensors stream through the ordered worker pool.
pub fn merge_checkpoint(
    adapter: &Adapter,
    backbone: &Backbone,
    set: &MergeSettings,
    out_dir: &Path,
    threads: usize,
    rep: &Reporter,
) -> Result<MergeSummary> {
    let start = Instant::now();
    let cfg = &adapter.config;
    let base = backbone.tensors();
    let targets = locate_targets(cfg, base)?;
    let config = base.config()?;
    let declared = config.as_ref().and_then(declared_dtype);
    // The dtype of a target under `same`: base/'s, or the declared one for a W̃0 that
    // init stored wider than the model.
    let same = |t: &TensorInfo| -> Result<FloatDtype> {
        let bdt = backbone.float_dtype(t)?;
        Ok(match declared {
            Some(d) if cfg.base_dtype == BaseDtype::F32 && bdt == FloatDtype::F32 => d,
            _ => bdt,
        })
    };
    let out_dtype = |t: &TensorInfo| -> Dtype {
        let have = backbone.st_dtype(t);
        let float = FloatDtype::from_safetensors(have).is_some();
        match (targets.contains_key(&t.name), set.dtype) {
            (_, Some(d)) if float => d.to_safetensors(),
            (true, None) => same(t).map(FloatDtype::to_safetensors).unwrap_or(have),
            _ => have,
        }
    };
    let mut mirror = crate::io::writer::MirrorWriter::new(base, out_dir, out_dtype);
    // Pieces: whole tensors, and each expert of a fused tensor on its own, so the
    // experts of one tensor spread over the workers and memory holds pieces.
    let plan = Plan {
        targets: targets.values().flatten().cloned().collect(),
        skipped: Vec::new(),
    };
    let items = plan.pieces(base.storage_order());
    let bar = rep.bytes_bar(base.total_bytes(), "merge");
    crate::model::pass::run(
        &items,
        threads,
        &[base],
        |p| -> Result<Option<Vec<u8>>> {
            let tb = &base.tensors[p.tensor];
            let elements = p.elements(tb);
            let Some(t) = p.target.map(|k| &plan.targets[k]) else {
                // Elements of no target in another dtype than the output's: converted.
                let want = out_dtype(tb);
                return Ok(
                    match (
                        FloatDtype::from_safetensors(want),
                        FloatDtype::from_safetensors(backbone.st_dtype(tb)),
                    ) {
                        (Some(d), Some(src)) if d != src => {
                            Some(d.encode(&src.decode(&backbone.piece(tb, elements, None)?)))
                        }
                        _ => None,
                    },
                );
            };
            let odt = match set.dtype {
                Some(d) => d,
                None => same(tb)?,
            };
            let bdt = backbone.float_dtype(tb)?;
            let w = backbone.piece(tb, elements, Some(t))?;
            let merged = merge_target(
                adapter,
                set,
                t,
                (&t.slice_matrix(&w, bdt.size()), bdt),
                odt,
                base.shard_path(tb),
            )?;
            Ok(Some(t.stored(merged, odt.size())))
        },
        |p, bytes| {
            let t = &base.tensors[p.tensor];
            let elements = p.elements(t);
            match bytes {
                Some(b) => mirror.write_part(t, &b)?,
                // The backbone's bytes as they are: copied chunk by chunk.
                None => {
                    backbone.stream(t, elements, |c| mirror.write_part(t, c).map(drop))?;
                    true
                }
            };
            bar.inc(p.bytes.len() as u64);
            Ok(())
        },
    )?;
    let written = mirror.finish()?;
    crate::model::modules::copy_module_folders(&base.dir, out_dir)?;
    bar.finish_and_clear();
    if let (Some(d), Some(mut c)) = (set.dtype, config) {
        set_declared_dtype(&mut c, d);
        crate::io::writer::write_json(&out_dir.join("config.json"), &c)?;
    }
    Ok(MergeSummary {
        targets: targets.values().map(Vec::len).sum(),
        tensors: base.tensors.len(),
        bytes_read: base.total_bytes(),
        bytes_written: written,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

/// The dtype a `config.json` declares: `torch_dtype` or `dtype`, top level first, then
/// `text_config`.
pub fn declared_dtype(cfg: &serde_json::Value) -> Option<FloatDtype> {
    let name = |v: &serde_json::Value| {
        ["torch_dtype", "dtype"]
            .iter()
            .find_map(|k| v.get(*k).and_then(|x| x.as_str()).map(str::to_string))
    };
    let n = name(cfg).or_else(|| cfg.get("text_config").and_then(name))?;
    match n.as_str() {
        "bfloat16" => Some(FloatDtype::Bf16),
        "float16" => Some(FloatDtype::F16),
        "float32" => Some(FloatDtype::F32),
        _ => None,
    }
}

/// Sets every `torch_dtype`/`dtype` field (top level, `text_config`, `vision_config`)
/// of a config to `d`; the top level gets `torch_dtype` when it has neither.
fn set_declared_dtype(cfg: &mut serde_json::Value, d: FloatDtype) {
    let name = match d {
        FloatDtype::Bf16 => "bfloat16",
        FloatDtype::F16 => "float16",
        FloatDtype::F32 => "float32",
    };
    let mut any_top = false;
    for section in [None, Some("text_config"), Some("vision_config")] {
        let obj = match section {
            None => Some(&mut *cfg),
            Some(s) => cfg.get_mut(s),
        };
        let Some(obj) = obj.and_then(|o| o.as_object_mut()) else {
            continue;
        };
        for k in ["torch_dtype", "dtype"] {
            if obj.contains_key(k) {
                obj.insert(k.to_string(), name.into());
                any_top |= section.is_none();
            }
        }
    }
    if !any_top {
        if let Some(o) = cfg.as_object_mut() {
            o.insert("torch_dtype".into(), name.into());
        }
    }
}
