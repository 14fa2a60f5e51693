//! Structure checks against the base model, always run (the adapter directory itself
//! was validated by [`Adapter::open`], which every verb uses): the targets exist in
//! MODEL with the shapes the experts were built for, `DIR/base` has MODEL's tensors
//! (nothing missing, nothing extra, shapes, dtypes, shard layout), the parameter count
//! against `gse budget`, byte-identical untouched tensors and non-weight files, and
//! `routing_stats.json`.

use super::*;

/// The targets of `adapter_config.json` located in the original checkpoint, by tensor
/// name (a fused expert tensor's in expert order).
pub(super) fn resolve_targets(
    cfg: &AdapterConfig,
    original: &Checkpoint,
    paths: &Paths,
    fails: &mut Vec<Failure>,
) -> Result<HashMap<String, Vec<Target>>> {
    let mut resolved: HashMap<String, Vec<Target>> = HashMap::new();
    let get = |n: &str| original.get(n).map(|t| (t.dtype, t.shape.as_slice()));
    for module in &cfg.target_modules {
        // A target that is no matrix of this checkpoint at all (no such weight, an
        // expert index beyond the fused tensor's, not a 2-D float) is a structural
        // problem, exit 2 here as in every other verb, not a failed check.
        let t = crate::model::plan::locate(module, &get)
            .map_err(|reason| crate::error::Error::Usage(format!("`{}`: {reason}", paths.model)))?;
        if t.shape[0].min(t.shape[1]) < cfg.rank {
            fails.push(fail(
                Check::Config,
                &t.tensor,
                &paths.model,
                Some(module),
                format!(
                    "min(out, in) = {} < rank {}",
                    t.shape[0].min(t.shape[1]),
                    cfg.rank
                ),
            ));
            continue;
        }
        resolved.entry(t.tensor.clone()).or_default().push(t);
    }
    for ts in resolved.values_mut() {
        ts.sort_by_key(|t| t.elements().start);
    }
    Ok(resolved)
}

/// The adapter's targets against the original: each adapter was built for a weight
/// of the shape the original has (the adapter file itself was validated by
/// [`Adapter::open`]). Returns the targets whose tensors can be checked numerically.
pub(super) fn adapter_tensors(
    adapter: &Adapter,
    targets: &[Target],
    paths: &Paths,
    fails: &mut Vec<Failure>,
) -> Result<HashSet<String>> {
    let mut usable = HashSet::new();
    for t in targets {
        let built_for = adapter.target_shape(&t.module)?;
        if built_for != t.shape {
            fails.push(fail(
                Check::Shape,
                Keys::of(&t.module, &adapter.config).gen_b,
                &paths.adapter,
                Some(&t.module),
                format!(
                    "the experts are built for a [{}, {}] weight, but `{}` of the base model is {:?}",
                    built_for[0], built_for[1], t.name, t.shape
                ),
            ));
        } else {
            usable.insert(t.name.clone());
        }
    }
    Ok(usable)
}

/// `DIR/base` against the original: same tensors, shapes, shard layout and dtypes
/// (W̃0 in the configured base dtype). Returns the original's tensors (storage order)
/// whose `base/` counterpart can be compared; drops unusable targets from `usable`.
pub(super) fn base_tensors<'a>(
    cfg: &AdapterConfig,
    backbone: &Backbone,
    original: &'a Checkpoint,
    resolved: &HashMap<String, Vec<Target>>,
    usable: &mut HashSet<String>,
    fails: &mut Vec<Failure>,
) -> Vec<&'a TensorInfo> {
    let base = backbone.tensors();
    let mut compare = Vec::new();
    let order = original
        .shards
        .iter()
        .flat_map(|s| s.tensors.iter().map(|&i| &original.tensors[i]));
    for to in order {
        let of = resolved
            .get(&to.name)
            .map(Vec::as_slice)
            .unwrap_or_default();
        let target = of.first().map(|t| t.module.as_str());
        let unusable = |usable: &mut HashSet<String>| {
            for t in of {
                usable.remove(&t.name);
            }
        };
        let Some(tb) = base.get(&to.name) else {
            let dir = base.dir.display().to_string();
            fails.push(fail(
                Check::Missing,
                &to.name,
                dir,
                target,
                "not in `base/`",
            ));
            unusable(usable);
            continue;
        };
        let file = base.shard_path(tb).display().to_string();
        let mut ok = true;
        if tb.shape != to.shape {
            ok = false;
            fails.push(fail(
                Check::Shape,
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
                Check::Layout,
                &to.name,
                &file,
                target,
                format!("stored in `{bf}`, but in `{of}` in the base model"),
            ));
        }
        let want = match target {
            Some(_) if cfg.base_dtype == crate::gse::adapter::BaseDtype::F32 => Dtype::F32,
            _ => to.dtype,
        };
        let have = backbone.st_dtype(tb);
        if have != want {
            ok = false;
            fails.push(fail(
                if target.is_some() {
                    Check::Dtype
                } else {
                    Check::Untouched
                },
                &to.name,
                &file,
                target,
                format!(
                    "dtype {} in `base/`, expected {}",
                    crate::io::dtype::dtype_name(have),
                    crate::io::dtype::dtype_name(want)
                ),
            ));
        }
        if ok {
            compare.push(to);
        } else {
            unusable(usable);
        }
    }
    for tb in &base.tensors {
        if original.get(&tb.name).is_none() {
            fails.push(fail(
                Check::Extra,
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
pub(super) fn param_count(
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
            let k = Keys::of(&t.module, cfg);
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
    let budget = layout.ok().and_then(|layout| {
        let plan = Plan {
            targets: targets.to_vec(),
            skipped: Vec::new(),
        };
        Budget::new(original.total_params(), &plan, layout, None)
            .ok()
            .map(|b| b.gse_params)
    });
    if let Some(b) = budget.filter(|&b| b != counted) {
        fails.push(fail(
            Check::ParamCount,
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
pub(super) fn routing_stats(adapter: &Adapter, fails: &mut Vec<Failure>) {
    let stats = adapter.dir.join(ROUTING_STATS_FILE);
    if stats.is_file() {
        if let Err(e) = RoutingStats::load(&stats, &adapter.config) {
            let file = stats.display().to_string();
            fails.push(fail(
                Check::RoutingStats,
                ROUTING_STATS_FILE,
                file,
                None,
                e.to_string(),
            ));
        }
    }
}

/// Non-weight files of the base model must be in `DIR/base`, byte for byte.
pub(super) fn non_weight_files(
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
                Check::NonWeightFile,
                &n,
                base.dir.join(&n).display().to_string(),
                None,
                "missing from `base/`",
            )),
            Some(q) => {
                if !crate::io::file::same_contents(&p, q)? {
                    fails.push(fail(
                        Check::NonWeightFile,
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
                Check::Extra,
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
pub(super) fn compare_bytes(cx: &Cx, to: &TensorInfo, tb: &TensorInfo) -> Result<Option<Failure>> {
    let a = cx.original.bytes(to);
    let blen = tb.numel() * crate::io::dtype::dtype_bytes(cx.base.st_dtype(tb)).unwrap_or(1);
    if a.len() != blen {
        return Ok(Some(fail(
            Check::Untouched,
            &to.name,
            cx.base_file(tb),
            None,
            format!("{} bytes in the base model, {} in `base/`", a.len(), blen),
        )));
    }
    // Chunk by chunk, dropping the pages of both as it goes: the embedding alone is
    // 778 MB on a 4B, twice over. A rebuilt backbone hashes each chunk it hands over.
    let mut first = None;
    let mut at = 0;
    cx.base
        .stream(tb, 0..tb.numel(), |b: &[u8]| -> Result<()> {
            if first.is_none() && a[at..at + b.len()] != *b {
                let k = a[at..at + b.len()].iter().zip(b).position(|(x, y)| x != y);
                first = k.map(|k| at + k);
            }
            cx.original.release_range(to, at..at + b.len());
            at += b.len();
            Ok(())
        })?;
    let Some(at) = first else {
        return Ok(None);
    };
    let size = crate::io::dtype::dtype_bytes(to.dtype).unwrap_or(1).max(1);
    Ok(Some(fail(
        Check::Untouched,
        &to.name,
        cx.base_file(tb),
        None,
        format!(
            "not a target, but differs from the base model (first at element {})",
            at / size
        ),
    )))
}

/// An expert of a fused tensor that is no target (left out by `--target` or
/// `--exclude`) must be the input's values in `base/`: its bytes, or their exact
/// conversion where `W̃0` is stored wider (`--base-dtype f32`). `part` is its byte
/// range in the original tensor.
pub(super) fn untouched_expert(
    cx: &Cx,
    (to, tb): (&TensorInfo, &TensorInfo),
    elements: std::ops::Range<usize>,
    part: &std::ops::Range<usize>,
) -> Result<Option<Failure>> {
    let (idt, bdt) = (cx.original.float_dtype(to)?, cx.base.float_dtype(tb)?);
    let e = part.start / part.len().max(1);
    let a = &cx.original.bytes(to)[part.clone()];
    let b = cx.base.piece(tb, elements, None)?;
    let same = if idt == bdt {
        a == &b[..]
    } else {
        bdt.encode(&idt.decode(a)) == b[..]
    };
    Ok((!same).then(|| {
        fail(
            Check::Untouched,
            format!("{}[{e}]", to.name),
            cx.base_file(tb),
            None,
            format!("expert {e} is no target, but its values in `base/` are not the base model's"),
        )
    }))
}
