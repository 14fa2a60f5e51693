//! One init or extract spread over many machines: a deterministic, work-balanced
//! split of the targets into `N` shards ([`assign`]), the partial output each shard
//! writes ([`run_shard`]; `crate::export::extract::run_part`; formats/init-shard.md),
//! and the join, which assembles the parts into exactly what one run writes (same
//! tensors and files, byte for byte on the same CPU type; the timing fields of the
//! report aside): [`join`] for init, `crate::export::extract::join` for extract.
//!
//! Both verbs share what makes a part a part ([`Manifest`]): the `kind` (the verb that
//! wrote it), the index and count, the plan digest, the BLAKE3 of what it read
//! (`inputs`) and wrote (`files`); and the checks of `gse join` ([`check_parts`],
//! [`check_against_plan`], [`Recorded`]). A verb adds its own fields (`job`).
//!
//! Balance: a target's cost is dominated by the SVD's block products with `W0`, each
//! `O(m·n)` for a fixed number of passes, then the `O(m·n·r)` backbone product: so
//! the weight is `m·n`. Targets are dealt greedily in decreasing weight (ties by name)
//! to the least loaded shard (ties to the lowest index), the LPT rule, which keeps the
//! largest shard within 4/3 of the optimum.
//!
//! A part is identified by the digest of its *plan*: the adapter config the flags
//! resolve to (targets aside) and every tensor of the checkpoint (name, dtype, shape,
//! file). What a part read and wrote is hashed (BLAKE3): the bytes of each of its
//! targets in the checkpoint (`inputs`), and its two files (`files`). `join` refuses
//! parts of another model, other flags or another `N`, a missing or duplicated part
//! index, anything that is not a complete part, a part file that is not what its part
//! wrote, and a target whose bytes in the checkpoint changed since its part read them;
//! it reads the checkpoint again (the non-target tensors come from there, the targets
//! are hashed), so only the checkpoint and the parts must be on storage every machine
//! sees.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gse::adapter::AdapterConfig;
use crate::gse::init::{
    compute, warn_about, Assembler, InitSettings, RunSummary, TargetOutcome, TargetReport,
};
use crate::io::checkpoint::Checkpoint;
use crate::io::writer::DeferredSafetensorsWriter;
use crate::io::TensorMeta;
use crate::model::plan::{Piece, Plan, Slot, TargetRule};
use crate::util::progress::Reporter;
use crate::util::rng::fnv1a64;

/// The manifest of a part.
pub const MANIFEST: &str = "shard.json";
/// The adapter tensors of a part's targets.
pub const ADAPTER_PART: &str = "adapter_part.safetensors";
/// The `W̃0` of a part's targets.
pub const BASE_PART: &str = "base_part.safetensors";
/// `format` of a manifest.
pub const FORMAT: &str = "gse-init-shard";
pub const FORMAT_VERSION: u32 = 1;

/// The verb a part is of: parts of one run are all of one kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// `gse init --part` (a manifest without `kind`, of an older gse, is one).
    #[default]
    Init,
    /// `gse extract --part`.
    Extract,
}

impl Kind {
    pub fn verb(self) -> &'static str {
        match self {
            Kind::Init => "init",
            Kind::Extract => "extract",
        }
    }

    /// The files a part of this kind writes beside its manifest (all in `files`).
    pub fn files(self) -> &'static [&'static str] {
        match self {
            Kind::Init => &[ADAPTER_PART, BASE_PART],
            Kind::Extract => &[ADAPTER_PART],
        }
    }

    /// What to do about a part whose input changed.
    fn again(self) -> &'static str {
        match self {
            Kind::Init => "initialize that part again",
            Kind::Extract => "extract that part again",
        }
    }
}

/// `shard.json`: what every part records, and its verb's own fields (`job`:
/// [`InitPart`], `crate::export::extract::ExtractPart`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Manifest<J> {
    pub format: String,
    pub format_version: u32,
    /// The verb that wrote the part.
    #[serde(default)]
    pub kind: Kind,
    /// 0-based index of this shard.
    pub shard: usize,
    /// Number of shards of the plan.
    pub shards: usize,
    /// Digest of the plan (16 hex digits).
    pub plan: String,
    /// The verb's fields.
    #[serde(flatten)]
    pub job: J,
    /// Targets of the whole plan.
    pub plan_targets: usize,
    /// BLAKE3 of each of this part's targets' bytes in the checkpoint (extract: in
    /// BASE), by target name.
    #[serde(default)]
    pub inputs: BTreeMap<String, String>,
    /// BLAKE3 of each file the part wrote, by file name.
    #[serde(default)]
    pub files: BTreeMap<String, String>,
}

/// A manifest as `gse join` first reads it: the verb's fields untyped.
pub type Header = Manifest<serde_json::Map<String, serde_json::Value>>;

impl Header {
    /// The manifest with its verb's fields read as `J`; an error naming the part.
    pub fn typed<J: DeserializeOwned>(&self, part: &Path) -> Result<Manifest<J>> {
        let v = serde_json::to_value(self).unwrap_or_default();
        serde_json::from_value(v).map_err(|e| Error::BadConfig {
            path: part.join(MANIFEST),
            reason: format!(
                "not a manifest of a `gse {} --part` part: {e}",
                self.kind.verb()
            ),
        })
    }
}

/// The fields of an init part (`job` of its [`Manifest`]).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct InitPart {
    /// The checkpoint, as `base_model` of the config records it (join opens it).
    pub model: String,
    /// The target rule: `--rank`, `--target`, `--exclude`.
    pub rank: usize,
    pub include: Vec<String>,
    pub exclude: Vec<String>,
    /// `--include-routers`.
    #[serde(default)]
    pub include_routers: bool,
    /// `--moe-experts`.
    #[serde(default)]
    pub moe_experts: bool,
    /// The adapter config the flags resolved to (`target_modules` empty).
    pub config: AdapterConfig,
    /// The reports of this shard's targets, in storage order.
    pub targets: Vec<TargetReport>,
}

/// BLAKE3 of the bytes of `target`'s elements in tensor `t` of `ck`.
pub fn input_hash(
    ck: &Checkpoint,
    t: &crate::io::checkpoint::TensorInfo,
    target: &crate::model::plan::Target,
) -> String {
    let size = crate::io::dtype::dtype_bytes(t.dtype).unwrap_or(1);
    let r = target.elements();
    blake3::hash(&ck.bytes(t)[r.start * size..r.end * size])
        .to_hex()
        .to_string()
}

/// The shard index of every target of `plan` (same order) for `n` shards.
pub fn assign(plan: &Plan, n: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..plan.targets.len()).collect();
    let cost = |i: usize| plan.targets[i].shape[0] as u128 * plan.targets[i].shape[1] as u128;
    order.sort_by(|&a, &b| {
        cost(b)
            .cmp(&cost(a))
            .then_with(|| plan.targets[a].name.cmp(&plan.targets[b].name))
    });
    let mut load = vec![0u128; n.max(1)];
    let mut out = vec![0; plan.targets.len()];
    for i in order {
        let s = (0..load.len()).min_by_key(|&s| (load[s], s)).unwrap_or(0);
        load[s] += cost(i);
        out[i] = s;
    }
    out
}

/// The digest that identifies a plan (module header): the config and the tensor list.
pub fn plan_digest(ck: &Checkpoint, config: &AdapterConfig) -> String {
    let mut cfg = config.clone();
    cfg.target_modules.clear();
    cfg.gse_version.clear();
    digest(&serde_json::to_string(&cfg).unwrap_or_default(), &[ck])
}

/// FNV-1a (64 bit) of `head` and every tensor of each of `cks` (name, dtype, shape,
/// file) in storage order, a line `#` between two checkpoints: a plan digest.
pub fn digest(head: &str, cks: &[&Checkpoint]) -> String {
    let mut text = head.to_string();
    for (k, ck) in cks.iter().enumerate() {
        if k > 0 {
            text.push_str("\n#");
        }
        for s in &ck.shards {
            for &i in &s.tensors {
                let t = &ck.tensors[i];
                text.push_str(&format!(
                    "\n{} {:?} {:?} {}",
                    t.name, t.dtype, t.shape, s.file_name
                ));
            }
        }
    }
    format!("{:016x}", fnv1a64(text.as_bytes()))
}

/// Writes `manifest` into the part directory `dir`: the last file of a part.
pub fn write_manifest<J: Serialize>(dir: &Path, manifest: &Manifest<J>) -> Result<()> {
    crate::io::writer::write_json(
        &dir.join(MANIFEST),
        &serde_json::to_value(manifest).unwrap_or_default(),
    )
}

/// Initializes the targets of shard `index` of `shards` into the part directory `dir`
/// (a staging directory the caller commits): [`ADAPTER_PART`], [`BASE_PART`] and the
/// manifest, written last.
#[allow(clippy::too_many_arguments)]
pub fn run_shard(
    ck: &Checkpoint,
    rule: &TargetRule,
    plan: &Plan,
    settings: &InitSettings,
    index: usize,
    shards: usize,
    dir: &Path,
    threads: usize,
    rep: &Reporter,
) -> Result<Manifest<InitPart>> {
    let mine = assign(plan, shards);
    let items: Vec<Piece> = plan
        .pieces(ck.storage_order())
        .into_iter()
        .filter(|p| p.target.is_some_and(|i| mine[i] == index))
        .collect();
    let mut adapter = DeferredSafetensorsWriter::create(&dir.join(ADAPTER_PART))?;
    let mut base = DeferredSafetensorsWriter::create(&dir.join(BASE_PART))?;
    let mut reports = Vec::with_capacity(items.len());
    let mut inputs = std::collections::BTreeMap::new();
    let bar = rep.bytes_bar(items.iter().map(|p| p.bytes.len() as u64).sum(), "init");
    let target_of = |p: &Piece| &plan.targets[p.target.unwrap_or_default()];
    let largest = plan.largest_target();
    crate::model::pass::run(
        &items,
        threads,
        &[ck],
        |p| {
            let (t, target) = (&ck.tensors[p.tensor], target_of(p));
            Ok((
                input_hash(ck, t, target),
                compute(ck, settings, t, target, largest)?,
            ))
        },
        |p, (input, o): (String, TargetOutcome)| {
            let (t, target) = (&ck.tensors[p.tensor], target_of(p));
            if let Some(b) = &o.base {
                // Stored as the target's elements of its tensor are (an expert: its slice).
                let dt = settings.base_dtype_of(ck.float_dtype(t)?);
                let shape = match target.slot {
                    Slot::Whole => t.shape.clone(),
                    Slot::Expert { .. } => t.shape[1..].to_vec(),
                };
                base.write(&target.name, dt.to_safetensors(), &shape, b)?;
            }
            for (meta, bytes) in &o.adapter {
                adapter.write(&meta.name, meta.dtype, &meta.shape, bytes)?;
            }
            warn_about(rep, &o.report, settings.svd.tol);
            inputs.insert(target.name.clone(), input);
            reports.push(o.report);
            bar.inc(p.bytes.len() as u64);
            Ok(())
        },
    )?;
    bar.finish_and_clear();
    let files = BTreeMap::from([
        (ADAPTER_PART.to_string(), adapter.finish(None)?.blake3),
        (BASE_PART.to_string(), base.finish(None)?.blake3),
    ]);
    let manifest = Manifest {
        format: FORMAT.into(),
        format_version: FORMAT_VERSION,
        kind: Kind::Init,
        shard: index,
        shards,
        plan: plan_digest(ck, &settings.config),
        job: InitPart {
            model: settings.config.base_model.clone(),
            rank: rule.rank,
            include: rule.include.clone(),
            exclude: rule.exclude.clone(),
            include_routers: rule.include_routers,
            moe_experts: rule.moe_experts,
            config: settings.config.clone(),
            targets: reports,
        },
        plan_targets: plan.targets.len(),
        inputs,
        files,
    };
    write_manifest(dir, &manifest)?;
    Ok(manifest)
}

/// Reads a part's manifest; anything else than a complete part is an error naming it.
pub fn read_manifest(part: &Path) -> Result<Header> {
    let path = part.join(MANIFEST);
    if !part.is_dir() {
        return Err(Error::Usage(format!(
            "`{}` is not a part (a directory written by `gse init --part I/N` or `gse extract --part I/N`)",
            part.display()
        )));
    }
    let text = crate::io::file::read_text_capped(&path, crate::io::file::JSON_CAP)?;
    let m: Header = serde_json::from_str(&text).map_err(|e| Error::BadConfig {
        path: path.clone(),
        reason: format!("not a gse part manifest: {e}"),
    })?;
    if m.format != FORMAT || m.format_version != FORMAT_VERSION {
        return Err(Error::BadConfig {
            path,
            reason: format!(
                "format `{}` version {} is not `{FORMAT}` version {FORMAT_VERSION}",
                m.format, m.format_version
            ),
        });
    }
    // What `--part` writes: 1 ≤ N ≤ the plan's targets, I < N.
    if m.shards == 0 || m.shards > m.plan_targets || m.shard >= m.shards {
        return Err(Error::BadConfig {
            path,
            reason: format!(
                "part {} of {} of a plan of {} targets is not a part gse writes (1 ≤ N ≤ targets, I < N)",
                m.shard, m.shards, m.plan_targets
            ),
        });
    }
    Ok(m)
}

/// Checks that `parts` are exactly the shards `0..N` of one plan of one verb, in any
/// order, and returns them sorted by index.
pub fn check_parts(parts: &[(PathBuf, Header)]) -> Result<Vec<&(PathBuf, Header)>> {
    let Some((first_path, first)) = parts.first() else {
        return Err(Error::Usage(
            "`gse join` needs the parts of a split init or extract".into(),
        ));
    };
    let mut by_index: BTreeMap<usize, &(PathBuf, Header)> = Default::default();
    for p in parts {
        let (path, m) = p;
        if m.kind != first.kind {
            return Err(Error::Usage(format!(
                "`{}` is a part of a `gse {}`, but `{}` is a part of a `gse {}`: join the parts of one run",
                path.display(),
                m.kind.verb(),
                first_path.display(),
                first.kind.verb()
            )));
        }
        if m.plan != first.plan || m.shards != first.shards {
            return Err(Error::Usage(format!(
                "`{}` is part {}/{} of plan {}, but `{}` is part {}/{} of plan {}: another model, other flags or another N",
                path.display(), m.shard, m.shards, m.plan,
                first_path.display(), first.shard, first.shards, first.plan
            )));
        }
        if let Some((other, _)) = by_index.insert(m.shard, p) {
            return Err(Error::Usage(format!(
                "part {} is given twice: `{}` and `{}`",
                m.shard,
                other.display(),
                path.display()
            )));
        }
    }
    let missing = first.shards - by_index.len();
    if missing > 0 {
        // Named up to ten, then counted: a manifest may claim a million parts.
        let mut named: Vec<String> = (0..first.shards)
            .filter(|i| !by_index.contains_key(i))
            .take(10)
            .map(|i| i.to_string())
            .collect();
        if missing > named.len() {
            named.push(format!("… ({missing} in all)"));
        }
        return Err(Error::Usage(format!(
            "part(s) {} of {} are missing (a part that did not finish leaves no directory)",
            named.join(", "),
            first.shards
        )));
    }
    Ok(by_index.into_values().collect())
}

/// The parts checked by [`check_parts`] with their verb's fields read as `J`.
pub fn typed<J: DeserializeOwned>(
    parts: &[&(PathBuf, Header)],
) -> Result<Vec<(PathBuf, Manifest<J>)>> {
    parts
        .iter()
        .map(|(path, m)| Ok((path.clone(), m.typed(path)?)))
        .collect()
}

/// Checks the parts (sorted by [`check_parts`]) against the plan resolved again from
/// the checkpoints as they are now (`digest` its digest; `source` names them with
/// their verb, "`MODEL` is", "`BASE` and `TUNED` are"): the
/// same plan, each part holding as many targets (`count`) as its shard of the plan,
/// and each file of the part the one it wrote. Returns the shard of each target.
pub fn check_against_plan<J>(
    parts: &[(PathBuf, Manifest<J>)],
    plan: &Plan,
    digest: &str,
    source: &str,
    count: impl Fn(&J) -> usize,
) -> Result<Vec<usize>> {
    if let Some((path, m)) = parts.iter().find(|(_, m)| m.plan != digest) {
        return Err(Error::Usage(format!(
            "`{}` was made from another checkpoint than {source} now, or with other flags (plan {} ≠ {digest})",
            path.display(),
            m.plan
        )));
    }
    let owner = assign(plan, parts.len());
    for (i, (path, m)) in parts.iter().enumerate() {
        let want = owner.iter().filter(|&&s| s == i).count();
        let holds = count(&m.job);
        if holds != want {
            return Err(Error::Usage(format!(
                "`{}` holds {holds} targets, but part {} of this plan has {want}: an incomplete part",
                path.display(),
                m.shard
            )));
        }
    }
    // A part's files must be the ones it wrote.
    for (path, m) in parts {
        for &name in m.kind.files() {
            let file = path.join(name);
            let actual = crate::gse::original::file_hash(&file)?;
            if m.files.get(name) != Some(&actual) {
                return Err(Error::BadConfig {
                    path: file,
                    reason: format!(
                        "BLAKE3 {actual}, but `{}` records {}: not the file this part wrote",
                        path.join(MANIFEST).display(),
                        m.files.get(name).map_or("none", String::as_str)
                    ),
                });
            }
        }
    }
    Ok(owner)
}

/// What the parts recorded of one checkpoint's targets (`inputs`, or an extract's
/// `tuned_inputs`): target name → (BLAKE3, the part).
pub struct Recorded<'a> {
    kind: Kind,
    hashes: HashMap<&'a str, (&'a str, &'a Path)>,
}

impl<'a> Recorded<'a> {
    pub fn new(
        kind: Kind,
        maps: impl IntoIterator<Item = (&'a BTreeMap<String, String>, &'a Path)>,
    ) -> Self {
        let hashes = maps
            .into_iter()
            .flat_map(|(map, part)| {
                map.iter()
                    .map(move |(k, v)| (k.as_str(), (v.as_str(), part)))
            })
            .collect();
        Recorded { kind, hashes }
    }

    /// `target`'s bytes in tensor `t` of `ck` now must be those its part read.
    pub fn check(
        &self,
        ck: &Checkpoint,
        t: &crate::io::checkpoint::TensorInfo,
        target: &crate::model::plan::Target,
    ) -> Result<()> {
        let now = input_hash(ck, t, target);
        match self.hashes.get(target.name.as_str()) {
            Some((h, _)) if *h == now => Ok(()),
            Some((_, part)) => Err(Error::Usage(format!(
                "target `{}` of `{}` changed since `{}` was made from it (BLAKE3 {now}): {}",
                target.name,
                ck.shard_path(t).display(),
                part.display(),
                self.kind.again()
            ))),
            None => Err(Error::Usage(format!(
                "no part records the input of target `{}` (a part of an older gse?)",
                target.name
            ))),
        }
    }
}

/// Assembles the parts of an init (checked by [`check_parts`]) into the output `dir`
/// (a staging directory): the same files one `gse init` writes, through the same
/// [`Assembler`]. The checkpoint, the target rule and the settings come from the
/// manifests; the plan digest is computed again from the checkpoint as it is now.
pub fn join(
    parts: &[(PathBuf, Manifest<InitPart>)],
    dir: &Path,
    rep: &Reporter,
) -> Result<(RunSummary, AdapterConfig)> {
    let m0 = &parts[0].1.job;
    let ck = Checkpoint::open(&m0.model, None)?;
    let rule = TargetRule {
        rank: m0.rank,
        include: m0.include.clone(),
        exclude: m0.exclude.clone(),
        include_routers: m0.include_routers,
        moe_experts: m0.moe_experts,
    };
    let plan = Plan::resolve(&ck.metas(), &rule)?;
    let settings = InitSettings::from_config(&m0.config);
    let digest = plan_digest(&ck, &settings.config);
    let owner = check_against_plan(parts, &plan, &digest, &format!("`{}` is", m0.model), |j| {
        j.targets.len()
    })?;
    let (ck, plan, settings) = (&ck, &plan, &settings);
    let mut reports: HashMap<String, (usize, TargetReport)> = HashMap::new();
    for (i, (_, m)) in parts.iter().enumerate() {
        for r in &m.job.targets {
            reports.insert(r.name.clone(), (i, r.clone()));
        }
    }
    let inputs = Recorded::new(
        Kind::Init,
        parts.iter().map(|p| (&p.1.inputs, p.0.as_path())),
    );
    let open = |name: &str, p: &Path| Checkpoint::open(&p.join(name).to_string_lossy(), None);
    let adapters: Vec<Checkpoint> = parts
        .iter()
        .map(|p| open(ADAPTER_PART, &p.0))
        .collect::<Result<_>>()?;
    let bases: Vec<Checkpoint> = parts
        .iter()
        .map(|p| open(BASE_PART, &p.0))
        .collect::<Result<_>>()?;
    let mut out = Assembler::new(ck, plan, settings, dir, rep)?;
    let reports = std::sync::Mutex::new(reports);
    // The outcome of each target, read back from the part that holds it.
    let load = |piece: &Piece| -> Result<Option<TargetOutcome>> {
        let Some(ti) = piece.target else {
            return Ok(None);
        };
        let target = &plan.targets[ti];
        // The target's bytes now must be those its part read.
        inputs.check(ck, &ck.tensors[piece.tensor], target)?;
        let taken = reports
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&target.name);
        let Some((part, report)) = taken else {
            return Err(Error::Usage(format!(
                "no part holds target `{}` (part {})",
                target.name, owner[ti]
            )));
        };
        let mut adapter = Vec::new();
        if report.skipped.is_none() {
            let keys = crate::gse::adapter::Keys::new(&target.module);
            let a = &adapters[part];
            for (key, _) in keys.with_shapes(&settings.config, target.shape[0], target.shape[1]) {
                let info = a.require(key)?;
                adapter.push((
                    TensorMeta {
                        name: key.to_string(),
                        dtype: info.dtype,
                        shape: info.shape.clone(),
                    },
                    a.bytes(info).to_vec(),
                ));
            }
        }
        let base = bases[part]
            .get(&target.name)
            .map(|b| bases[part].bytes(b).to_vec());
        Ok(Some(TargetOutcome {
            adapter,
            base,
            report,
            hash: None,
        }))
    };
    let items = plan.pieces(ck.storage_order());
    crate::model::pass::run(&items, 1, &[ck], load, |p, outcome| {
        out.put(&ck.tensors[p.tensor], p.bytes.clone(), outcome)
    })?;
    out.finish()
}
