//! Where an adapter's backbone comes from: the `base/` that `gse init` wrote, or, for
//! an adapter-only directory (`gse init --no-base`), the original checkpoint its
//! config records, with each target's `W̃0` rebuilt by the very function init uses
//! ([`crate::gse::fold::adjusted`] on the initial factors). Both present the same
//! tensors, in the same dtypes, with the same bytes.
//!
//! A rebuilt backbone trusts the original only as far as its hashes: every tensor is
//! hashed (BLAKE3) when it is read and compared with `original.tensors` of the config,
//! and the tensor list must be the recorded one, so a wrong or modified checkpoint is an
//! error naming the file and tensor, never a silently different `W̃0`.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::ops::Range;
use std::path::PathBuf;

use crate::error::{Error, Result};
use crate::gse::adapter::{Adapter, Init, BASE_DIR, CONFIG_FILE};
use crate::gse::original::{tensor_hash, OriginalRecord};
use crate::io::checkpoint::{Checkpoint, TensorInfo};
use crate::io::dtype::FloatDtype;
use crate::model::plan::{locate, Slot, Target};

/// The backbone of an adapter (see the module docs).
pub enum Backbone {
    /// `DIR/base/`, as init wrote it.
    Stored(Box<Checkpoint>),
    /// Rebuilt from the recorded original.
    Rebuilt(Box<Rebuilt>),
}

pub struct Rebuilt {
    original: Checkpoint,
    /// The adapter at init: its factors define `W̃0`.
    init: Adapter,
    record: OriginalRecord,
    config_path: PathBuf,
    base_dtype: Option<FloatDtype>,
    /// The targets of `target_modules` by tensor, and the tensors of the targets
    /// init kept unchanged.
    targets: HashMap<String, Vec<Target>>,
    skipped: HashSet<String>,
    /// Tensors whose hash has been checked.
    checked: std::sync::Mutex<HashSet<String>>,
}

impl Backbone {
    /// The backbone of `adapter`: `DIR/base/` when the directory has one; else the
    /// original that `adapter_config.json` records (opened with `hub`, at the recorded
    /// revision), or `original` (what the command line named) in its place. A
    /// directory with neither `base/` nor a record is an error naming the missing `base/`.
    pub fn open(
        adapter: &Adapter,
        original: Option<Checkpoint>,
        hub: &crate::io::hub::Options,
    ) -> Result<Backbone> {
        let base_dir = adapter.dir.join(BASE_DIR);
        let Some(record) = adapter.config.original.clone() else {
            if !base_dir.is_dir() {
                return Err(Error::NotFound { path: base_dir });
            }
            return Ok(Backbone::Stored(Box::new(Checkpoint::open(
                &base_dir.to_string_lossy(),
                None,
            )?)));
        };
        let original = match original {
            Some(ck) => ck,
            None => Checkpoint::open_with(
                &record.source,
                &crate::io::hub::Options {
                    revision: record.revision.clone(),
                    ..hub.clone()
                },
            )?,
        };
        let init = match adapter.initial(None)? {
            Some(a) => a,
            None => Adapter::open(&adapter.dir)?,
        };
        let config_path = adapter.dir.join(CONFIG_FILE);
        let recorded: HashSet<&str> = record.tensors.keys().map(String::as_str).collect();
        let present: HashSet<&str> = original.tensors.iter().map(|t| t.name.as_str()).collect();
        let not_the_original = |reason: String| Error::NotTheOriginal {
            path: original.display_path(),
            config: config_path.clone(),
            reason,
        };
        if let Some(name) = record
            .tensors
            .keys()
            .find(|n| !present.contains(n.as_str()))
        {
            return Err(not_the_original(format!("it has no tensor `{name}`")));
        }
        if let Some(t) = original
            .tensors
            .iter()
            .find(|t| !recorded.contains(t.name.as_str()))
        {
            return Err(not_the_original(format!(
                "tensor `{}` of `{}` was not in it",
                t.name,
                original.shard_path(t).display()
            )));
        }
        let cfg = &init.config;
        let get = |n: &str| original.get(n).map(|t| (t.dtype, t.shape.as_slice()));
        let locate = |module: &str| locate(module, &get).map_err(&not_the_original);
        let mut targets: HashMap<String, Vec<Target>> = HashMap::new();
        for module in &cfg.target_modules {
            let t = locate(module)?;
            targets.entry(t.tensor.clone()).or_default().push(t);
        }
        let skipped = record
            .skipped
            .iter()
            .map(|name| Ok(locate(name.strip_suffix(".weight").unwrap_or(name))?.tensor))
            .collect::<Result<HashSet<String>>>()?;
        Ok(Backbone::Rebuilt(Box::new(Rebuilt {
            targets,
            skipped,
            checked: Default::default(),
            base_dtype: cfg.base_dtype.dtype(),
            original,
            init,
            record,
            config_path,
        })))
    }

    /// The checkpoint whose tensor list, storage order, shard files, config and module
    /// folders the backbone has: `base/`, or the original.
    pub fn tensors(&self) -> &Checkpoint {
        match self {
            Backbone::Stored(ck) => ck,
            Backbone::Rebuilt(r) => &r.original,
        }
    }

    pub fn is_stored(&self) -> bool {
        matches!(self, Backbone::Stored(_))
    }

    /// What messages name as the backbone: `base/`, or the original (rebuilt).
    pub fn dir(&self) -> PathBuf {
        match self {
            Backbone::Stored(ck) => ck.dir.clone(),
            Backbone::Rebuilt(r) => r.original.display_path(),
        }
    }

    /// The original checkpoint a rebuilt backbone reads (an input of every verb that
    /// reads this adapter, which no output may overlap); `None` for `base/`.
    pub fn original_dir(&self) -> Option<PathBuf> {
        match self {
            Backbone::Stored(_) => None,
            Backbone::Rebuilt(r) => Some(r.original.dir.clone()),
        }
    }

    /// The file a message names for tensor `t`.
    pub fn file_of(&self, t: &TensorInfo) -> String {
        match self {
            Backbone::Stored(ck) => ck.shard_path(t).display().to_string(),
            Backbone::Rebuilt(r) => format!("{} (W̃0 rebuilt)", r.original.shard_path(t).display()),
        }
    }

    /// The dtype `t` has in the backbone (a target's may differ from the original's
    /// with `--base-dtype f32`).
    pub fn float_dtype(&self, t: &TensorInfo) -> Result<FloatDtype> {
        match self {
            Backbone::Stored(ck) => ck.float_dtype(t),
            Backbone::Rebuilt(r) => {
                let input = r.original.float_dtype(t)?;
                Ok(if r.converted(t) {
                    r.base_dtype.unwrap_or(input)
                } else {
                    input
                })
            }
        }
    }

    /// The safetensors dtype of any tensor (non-float tensors keep theirs).
    pub fn st_dtype(&self, t: &TensorInfo) -> safetensors::Dtype {
        match self {
            Backbone::Rebuilt(r) if r.converted(t) => match r.base_dtype {
                Some(dt) => dt.to_safetensors(),
                None => t.dtype,
            },
            _ => t.dtype,
        }
    }

    /// The bytes of `t` in the backbone: `base/`'s, or for a rebuilt one the original's
    /// (hash-checked), with a target's `W̃0` computed as init computes it.
    pub fn bytes(&self, t: &TensorInfo) -> Result<Cow<'_, [u8]>> {
        match self {
            Backbone::Stored(ck) => Ok(Cow::Borrowed(ck.bytes(t))),
            Backbone::Rebuilt(r) => r.bytes(t),
        }
    }

    /// The bytes of the elements `elements` of `t` in the backbone (a piece of a
    /// streaming pass, `crate::model::plan::Piece`): for a target's own elements
    /// (`target`) its `W̃0` as stored, else the backbone's values there. A rebuilt
    /// backbone computes only that piece, after checking the tensor's hash once.
    pub fn piece(
        &self,
        t: &TensorInfo,
        elements: Range<usize>,
        target: Option<&Target>,
    ) -> Result<Cow<'_, [u8]>> {
        match self {
            Backbone::Stored(ck) => {
                let size = crate::io::dtype::dtype_bytes(t.dtype).unwrap_or(1);
                Ok(Cow::Borrowed(
                    &ck.bytes(t)[elements.start * size..elements.end * size],
                ))
            }
            Backbone::Rebuilt(r) => r.piece(t, elements, target),
        }
    }

    /// `t` decoded to f32; a non-finite value is an error naming it.
    pub fn read_f32_finite(&self, t: &TensorInfo) -> Result<Vec<f32>> {
        let v = self.float_dtype(t)?.decode(&self.bytes(t)?);
        match v.iter().position(|x| !x.is_finite()) {
            None => Ok(v),
            Some(index) => Err(Error::NonFinite {
                tensor: t.name.clone(),
                path: self.tensors().shard_path(t).to_path_buf(),
                index,
                value: v[index],
            }),
        }
    }

    /// The `[m, n]` matrix of `target` in the backbone, decoded to f32; a non-finite
    /// value is an error naming it.
    pub fn read_target(&self, target: &Target) -> Result<Vec<f32>> {
        let t = self.tensors().require(&target.tensor)?;
        let dt = self.float_dtype(t)?;
        let piece = self.piece(t, target.elements(), Some(target))?;
        let v = dt.decode(&target.slice_matrix(&piece, dt.size()));
        match v.iter().position(|x| !x.is_finite()) {
            None => Ok(v),
            Some(index) => Err(Error::NonFinite {
                tensor: target.name.clone(),
                path: self.tensors().shard_path(t).to_path_buf(),
                index,
                value: v[index],
            }),
        }
    }
}

impl Rebuilt {
    /// Whether init stored `t` in the base dtype: every planned target.
    fn converted(&self, t: &TensorInfo) -> bool {
        self.targets.contains_key(&t.name) || self.skipped.contains(&t.name)
    }

    /// Checks `t` against its recorded hash (once per tensor).
    fn check(&self, t: &TensorInfo) -> Result<()> {
        let mut checked = self.checked.lock().unwrap_or_else(|e| e.into_inner());
        if checked.contains(&t.name) {
            return Ok(());
        }
        let ck = &self.original;
        let expected = self.record.tensors.get(&t.name).and_then(|v| v.as_str());
        let actual = tensor_hash(ck, t);
        if expected != Some(actual.as_str()) {
            return Err(Error::NotTheOriginal {
                path: ck.shard_path(t).to_path_buf(),
                config: self.config_path.clone(),
                reason: format!(
                    "tensor `{}` has BLAKE3 {actual}, the config records {}",
                    t.name,
                    expected.unwrap_or("none")
                ),
            });
        }
        checked.insert(t.name.clone());
        Ok(())
    }

    fn bytes(&self, t: &TensorInfo) -> Result<Cow<'_, [u8]>> {
        let all = 0..t.numel();
        let targets = match self.targets.get(&t.name) {
            Some(ts) if self.init.config.init == Init::Svd => ts,
            _ => return self.piece(t, all, None),
        };
        if let [only] = targets.as_slice() {
            if only.slot == Slot::Whole {
                return self.piece(t, all, Some(only));
            }
        }
        // Each expert's W̃0 in its slice; the elements of no target keep the input.
        let mut out = self.piece(t, all, None)?.into_owned();
        let size = out.len() / t.numel().max(1);
        for target in targets {
            let r = target.elements();
            let w = self.piece(t, r.clone(), Some(target))?;
            out[r.start * size..r.end * size].copy_from_slice(&w);
        }
        Ok(Cow::Owned(out))
    }

    /// See [`Backbone::piece`].
    fn piece(
        &self,
        t: &TensorInfo,
        elements: Range<usize>,
        target: Option<&Target>,
    ) -> Result<Cow<'_, [u8]>> {
        self.check(t)?;
        let ck = &self.original;
        let input = match t.float_dtype() {
            Some(dt) => dt,
            None => {
                let size = crate::io::dtype::dtype_bytes(t.dtype).unwrap_or(1);
                return Ok(Cow::Borrowed(
                    &ck.bytes(t)[elements.start * size..elements.end * size],
                ));
            }
        };
        let raw = &ck.bytes(t)[elements.start * input.size()..elements.end * input.size()];
        if !self.converted(t) {
            return Ok(Cow::Borrowed(raw));
        }
        let dt = self.base_dtype.unwrap_or(input);
        let cfg = &self.init.config;
        let planned = |x: &Target| {
            self.targets
                .get(&t.name)
                .is_some_and(|ts| ts.iter().any(|y| y.name == x.name))
        };
        match target {
            Some(target) if cfg.init == Init::Svd && planned(target) => {
                let (m, n) = (target.shape[0], target.shape[1]);
                let f = self.init.finite_factors(&target.module, m, n)?;
                let w0 = target.read(ck, t)?;
                let w = crate::gse::fold::adjusted(cfg, &f, &w0, dt).map_err(|reason| {
                    Error::Numeric {
                        tensor: target.name.clone(),
                        reason,
                    }
                })?;
                Ok(Cow::Owned(target.stored(w, dt.size())))
            }
            _ if dt == input => Ok(Cow::Borrowed(raw)),
            _ => Ok(Cow::Owned(dt.encode(&input.decode(raw)))),
        }
    }
}
