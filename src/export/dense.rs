//! The dense merge: every target folded into a mirror of `DIR/base`,
//!
//! `W = W̃0 + Σ_e ω_e · s_e · B_e A_e`,
//!
//! computed in f64 over blocks of rows ([`crate::gse::fold`]) from the stored factors and
//! rounded **once** to the output dtype; every other tensor and file is copied byte for
//! byte. The weights `ω` come from a [`Routing`] ([`crate::gse::routing`]): routing is
//! input-dependent, so a merge of routed experts reproduces the layer only in
//! expectation (docs/merge.md).

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use safetensors::Dtype;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::gse::adapter::{Adapter, AdapterConfig};
use crate::gse::fold::{fold_blocks, ExpertSum};
use crate::gse::routing::Routing;
use crate::io::checkpoint::{Checkpoint, TensorInfo};
use crate::io::dtype::FloatDtype;
use crate::util::progress::Reporter;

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
            let f = adapter.finite_factors(module, m, n)?;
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
