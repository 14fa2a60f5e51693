//! A sharded extraction: one part's run (`gse extract --part I/N`), its manifest's record,
//! and the join of the parts into the single run's output (`gse join`).

use super::*;

/// What a part of a sharded extract records besides what every part does (`job` of
/// its [`Manifest`]).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ExtractPart {
    #[serde(flatten)]
    pub job: ExtractJob,
    /// The report of each of this part's targets, in storage order (unchanged ones
    /// with rank 0).
    pub targets: Vec<PartTarget>,
    /// BLAKE3 of each of this part's targets' bytes in TUNED (`inputs`: in BASE).
    #[serde(default)]
    pub tuned_inputs: BTreeMap<String, String>,
}

/// One target of a part: its name (the factors' key prefix in the part file) and
/// report.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PartTarget {
    pub name: String,
    #[serde(flatten)]
    pub report: ExtractTarget,
}

/// The key of a factor of target `name` in a part's [`ADAPTER_PART`].
fn part_key(name: &str, factor: &str) -> String {
    format!("{name}.{factor}")
}

/// Extracts the targets of shard `index` of `shards` ([`shard::assign`], the split of
/// a sharded init) into the part directory `dir` (a staging directory the caller
/// commits): each changed target's `lora_A [k, n]` and `lora_B [m, k]` (F32) in
/// [`ADAPTER_PART`] under `NAME.lora_A` and `NAME.lora_B`, then the manifest.
#[allow(clippy::too_many_arguments)]
pub fn run_part(
    base: &Checkpoint,
    tuned: &Checkpoint,
    plan: &Plan,
    job: &ExtractJob,
    set: &ExtractSettings,
    index: usize,
    shards: usize,
    dir: &Path,
    threads: usize,
    rep: &Reporter,
) -> Result<Manifest<ExtractPart>> {
    check_pair(base, tuned)?;
    let mine = shard::assign(plan, shards);
    let items: Vec<Piece> = plan
        .pieces(base.storage_order())
        .into_iter()
        .filter(|p| p.target.is_some_and(|i| mine[i] == index))
        .collect();
    let mut writer = DeferredSafetensorsWriter::create(&dir.join(ADAPTER_PART))?;
    let (mut targets, mut inputs, mut tuned_inputs) = (
        Vec::with_capacity(items.len()),
        BTreeMap::new(),
        BTreeMap::new(),
    );
    let bar = rep.bytes_bar(
        items.iter().map(|p| 2 * p.bytes.len() as u64).sum(),
        "extract",
    );
    let beside = crate::model::pass::Beside {
        pieces_of: base,
        other: tuned,
    };
    let target_of = |p: &Piece| &plan.targets[p.target.unwrap_or_default()];
    crate::model::pass::run(
        &items,
        threads,
        &[base, &beside],
        |p| {
            let (tb, t) = (&base.tensors[p.tensor], target_of(p));
            let to = tuned.require(&tb.name)?;
            let hashes = (
                shard::input_hash(base, tb, t),
                shard::input_hash(tuned, to, t),
            );
            let factors = extract_target(set, t, &t.read(base, tb)?, &t.read(tuned, to)?)?;
            Ok((hashes, factors))
        },
        |p, ((hb, ht), (a, b, report))| {
            let t = target_of(p);
            warn_unconverged(rep, &report, set.svd.tol);
            let (k, m, n) = (report.rank, t.shape[0], t.shape[1]);
            if k > 0 {
                let f32s = |v: &[f32]| FloatDtype::F32.encode(v);
                writer.write(&part_key(&t.name, "lora_A"), Dtype::F32, &[k, n], &f32s(&a))?;
                writer.write(&part_key(&t.name, "lora_B"), Dtype::F32, &[m, k], &f32s(&b))?;
            }
            inputs.insert(t.name.clone(), hb);
            tuned_inputs.insert(t.name.clone(), ht);
            targets.push(PartTarget {
                name: t.name.clone(),
                report,
            });
            bar.inc(2 * p.bytes.len() as u64);
            Ok(())
        },
    )?;
    bar.finish_and_clear();
    let files = BTreeMap::from([(ADAPTER_PART.to_string(), writer.finish(None)?.blake3)]);
    let manifest = Manifest {
        format: shard::FORMAT.into(),
        format_version: shard::FORMAT_VERSION,
        kind: Kind::Extract,
        shard: index,
        shards,
        plan: job.digest(base, tuned),
        job: ExtractPart {
            job: job.clone(),
            targets,
            tuned_inputs,
        },
        plan_targets: plan.targets.len(),
        inputs,
        files,
    };
    shard::write_manifest(dir, &manifest)?;
    Ok(manifest)
}

/// Assembles the parts of a sharded extract (checked by [`shard::check_parts`]) into
/// the output `dir` (a staging directory): BASE and TUNED opened again as the parts
/// recorded them, the plan and its digest resolved again, every part checked against
/// them ([`shard::check_against_plan`]), and the directory written by the [`write`] of
/// a single run, each target's bytes in BASE and TUNED hashed against what its part
/// read and its factors read back from its part.
pub fn join(
    parts: &[(PathBuf, Manifest<ExtractPart>)],
    dir: &Path,
    threads: usize,
    rep: &Reporter,
) -> Result<ExtractSummary> {
    let job = &parts[0].1.job.job;
    let base = Checkpoint::open(&job.base, None)?;
    let tuned = Checkpoint::open(&job.tuned, None)?;
    check_pair(&base, &tuned)?;
    let plan = Plan::resolve(&base.metas(), &job.rule())?;
    let owner = shard::check_against_plan(
        parts,
        &plan,
        &job.digest(&base, &tuned),
        &format!("`{}` and `{}` are", job.base, job.tuned),
        |j| j.targets.len(),
    )?;
    let shard_of: HashMap<&str, usize> = plan
        .targets
        .iter()
        .zip(&owner)
        .map(|(t, &s)| (t.name.as_str(), s))
        .collect();
    let recorded = |pick: fn(&Manifest<ExtractPart>) -> &BTreeMap<String, String>| {
        Recorded::new(
            Kind::Extract,
            parts.iter().map(move |p| (pick(&p.1), p.0.as_path())),
        )
    };
    let (in_base, in_tuned) = (recorded(|m| &m.inputs), recorded(|m| &m.job.tuned_inputs));
    let held: HashMap<&str, (usize, &ExtractTarget)> = parts
        .iter()
        .enumerate()
        .flat_map(|(i, p)| {
            p.1.job
                .targets
                .iter()
                .map(move |t| (t.name.as_str(), (i, &t.report)))
        })
        .collect();
    let files: Vec<Checkpoint> = parts
        .iter()
        .map(|p| Checkpoint::open(&p.0.join(ADAPTER_PART).to_string_lossy(), None))
        .collect::<Result<_>>()?;
    let model_config = base.config()?;
    let set = job.settings(model_config.as_ref());
    let (base, tuned) = (&base, &tuned);
    write(base, tuned, &plan, &set, dir, threads, rep, |it| {
        it.targets
            .iter()
            .map(|t| {
                in_base.check(base, it.tb, t)?;
                in_tuned.check(tuned, it.to, t)?;
                let want = shard_of.get(t.name.as_str()).copied().unwrap_or_default();
                let Some(&(part, report)) = held.get(t.name.as_str()).filter(|h| h.0 == want)
                else {
                    return Err(Error::Usage(format!(
                        "no part holds target `{}` (part {want})",
                        t.name
                    )));
                };
                let (k, m, n) = (report.rank, t.shape[0], t.shape[1]);
                let (a, b) = if k == 0 {
                    (Vec::new(), Vec::new())
                } else {
                    let read = |factor: &str, shape: [usize; 2]| -> Result<Vec<f32>> {
                        let key = part_key(&t.name, factor);
                        let f = &files[part];
                        let info = f.require(&key)?;
                        if info.dtype != Dtype::F32 || info.shape != shape {
                            return Err(Error::BadConfig {
                                path: parts[part].0.join(ADAPTER_PART),
                                reason: format!(
                                    "`{key}` is {:?} {:?}, but the part's manifest gives target `{}` rank {k}: F32 {shape:?}",
                                    info.dtype, info.shape, t.name
                                ),
                            });
                        }
                        Ok(FloatDtype::F32.decode(f.bytes(info)))
                    };
                    (read("lora_A", [k, n])?, read("lora_B", [m, k])?)
                };
                Ok((expert_index(t), a, b, report.clone()))
            })
            .collect()
    })
}
