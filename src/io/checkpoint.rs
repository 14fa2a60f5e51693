//! Reading checkpoints: Hugging Face model directories, single safetensors files and
//! hub ids, from the local cache (downloaded into it when missing, see [`hub`]).
//!
//! A [`Checkpoint`] memory-maps every shard read-only and parses each header with the
//! safetensors crate (zero copy). It owns the list of tensors in storage order
//! (shard by shard, by data offset within a shard) with their dtype, shape and byte
//! range, and validates up front what later stages rely on: every shard named by the
//! index exists and holds the tensors the index says, no tensor is stored twice, every
//! header is well formed and covers its file exactly. Tensor data is only touched
//! when a caller asks for it ([`Checkpoint::bytes`], [`Checkpoint::read_f32`]), so
//! header-only work (inspect, budget) reads a few kilobytes per shard.

use std::collections::HashMap;
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

use crate::error::{Error, IoContext, Result};
use crate::io::dtype::FloatDtype;
use crate::io::file::is_regular;
use crate::io::hub;
use crate::io::pages::{MappedFile, CHUNK};

use crate::io::index::{first_repeat, JsonKeys, LFS_MAGIC};
pub use crate::io::index::{read_index, Index, INDEX_FILE, SINGLE_FILE};

/// Where the checkpoint came from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Source {
    /// A model directory (HF layout).
    Dir(PathBuf),
    /// A single `.safetensors` file.
    File(PathBuf),
    /// A hub id resolved from the cache into its snapshot directory.
    Hub {
        id: String,
        revision: String,
        snapshot: PathBuf,
    },
}

/// One memory-mapped safetensors file.
pub struct Shard {
    pub path: PathBuf,
    /// File name as written in the index (`model-00001-of-00002.safetensors`).
    pub file_name: String,
    /// `__metadata__` of the header, kept by writers.
    pub metadata: Option<HashMap<String, String>>,
    /// Tensor indices (into [`Checkpoint::tensors`]) in offset order.
    pub tensors: Vec<usize>,
    /// Bytes before the data section (8 + header length).
    pub data_start: usize,
    /// The map, its descriptor and the residency of its pages, for page-cache advice
    /// ([`crate::io::pages`]).
    map: MappedFile,
    _map_token: crate::io::guard::MapToken,
}

impl Shard {
    pub fn file_len(&self) -> usize {
        self.map.len()
    }
}

/// One tensor of a checkpoint, as its header describes it.
#[derive(Clone, Debug)]
pub struct TensorInfo {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    /// Index into [`Checkpoint::shards`].
    pub shard: usize,
    /// Absolute byte range in the shard file.
    pub range: Range<usize>,
}

impl TensorInfo {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn float_dtype(&self) -> Option<FloatDtype> {
        FloatDtype::from_safetensors(self.dtype)
    }
}

pub struct Checkpoint {
    pub source: Source,
    /// The directory holding the shards and the non-weight files.
    pub dir: PathBuf,
    /// The index file, when the checkpoint is sharded.
    pub index: Option<PathBuf>,
    /// The index's `metadata` object (other than `total_size`), kept by writers.
    pub index_metadata: serde_json::Map<String, serde_json::Value>,
    pub shards: Vec<Shard>,
    pub tensors: Vec<TensorInfo>,
    by_name: HashMap<String, usize>,
}

impl std::fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checkpoint")
            .field("source", &self.source)
            .field("shards", &self.shards.len())
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

impl Checkpoint {
    /// Opens `spec`: a directory, a `.safetensors` file, or a hub id (`org/name`) at
    /// `revision` (default `main`), from the Hugging Face cache, downloading what is
    /// missing unless `HF_HUB_OFFLINE` is set (no progress bars: see [`Self::open_with`]).
    pub fn open(spec: &str, revision: Option<&str>) -> Result<Self> {
        Self::open_with(
            spec,
            &hub::Options {
                revision: revision.map(str::to_string),
                ..Default::default()
            },
        )
    }

    /// [`Self::open`] with the hub options of the command line (`--revision`,
    /// `--offline`, the progress reporter).
    pub fn open_with(spec: &str, hub_opts: &hub::Options) -> Result<Self> {
        let path = Path::new(spec);
        if let Ok(md) = std::fs::metadata(path) {
            if md.is_dir() {
                return Self::open_dir(path, Source::Dir(path.to_path_buf()));
            }
            if md.is_file() {
                return Self::open_file(path);
            }
            // `/dev/zero` or a FIFO: say what it is, never open it.
            return Err(Error::NotRegular {
                path: path.to_path_buf(),
                kind: crate::io::file::kind_of(&md),
            });
        }
        // Something is there that cannot be followed (a symlink loop, a dangling
        // link, no permission): it is a path, never a hub id to send to the network.
        if let (Ok(_), Err(e)) = (std::fs::symlink_metadata(path), std::fs::metadata(path)) {
            return Err(match e.kind() {
                std::io::ErrorKind::NotFound => Error::NotRegular {
                    path: path.to_path_buf(),
                    kind: "a symbolic link that leads nowhere",
                },
                _ => Error::Io {
                    action: "open",
                    path: path.to_path_buf(),
                    source: e,
                },
            });
        }
        // `out/model.safetensors` is a mistyped path, not a repository of that name.
        if hub::looks_like_hub_id(spec) && !spec.ends_with(".safetensors") {
            let revision = hub_opts.revision();
            let snapshot = hub::snapshot(spec, hub_opts)?;
            return Self::open_dir(
                &snapshot,
                Source::Hub {
                    id: spec.to_string(),
                    revision: revision.to_string(),
                    snapshot: snapshot.clone(),
                },
            );
        }
        Err(Error::NotFound {
            path: path.to_path_buf(),
        })
    }

    fn open_file(path: &Path) -> Result<Self> {
        let dir = path
            .parent()
            .map(|p| {
                if p.as_os_str().is_empty() {
                    Path::new(".")
                } else {
                    p
                }
            })
            .unwrap_or(Path::new("."))
            .to_path_buf();
        let file_name = file_name_of(path);
        let mut ck = Checkpoint {
            source: Source::File(path.to_path_buf()),
            dir,
            index: None,
            index_metadata: Default::default(),
            shards: Vec::new(),
            tensors: Vec::new(),
            by_name: HashMap::new(),
        };
        ck.add_shard(path.to_path_buf(), file_name)?;
        Ok(ck)
    }

    fn open_dir(dir: &Path, source: Source) -> Result<Self> {
        let index_path = dir.join(INDEX_FILE);
        let single = dir.join(SINGLE_FILE);
        let mut ck = Checkpoint {
            source,
            dir: dir.to_path_buf(),
            index: None,
            index_metadata: Default::default(),
            shards: Vec::new(),
            tensors: Vec::new(),
            by_name: HashMap::new(),
        };
        if is_regular(&index_path)? {
            let index = read_index(&index_path)?;
            for file in index.shard_order() {
                let shard_path = dir.join(file);
                if !is_regular(&shard_path)? {
                    return Err(Error::MissingShard {
                        index: index_path.clone(),
                        shard: shard_path,
                    });
                }
                ck.add_shard(shard_path, file.to_string())?;
            }
            // The index and the shards must agree tensor for tensor.
            for (tensor, file) in &index.weight_map {
                let shard_path = dir.join(file);
                match ck.by_name.get(tensor) {
                    Some(&i) if ck.shards[ck.tensors[i].shard].file_name == *file => {}
                    _ => {
                        return Err(Error::IndexMismatch {
                            tensor: tensor.clone(),
                            index: index_path.clone(),
                            shard: shard_path,
                        })
                    }
                }
            }
            if let Some(t) = ck
                .tensors
                .iter()
                .find(|t| !index.weight_map.contains_key(&t.name))
            {
                return Err(Error::BadIndex {
                    path: index_path.clone(),
                    reason: format!(
                        "tensor `{}` of `{}` is not in its `weight_map`",
                        t.name, ck.shards[t.shard].file_name
                    ),
                });
            }
            ck.index_metadata = index.metadata;
            ck.index = Some(index_path);
        } else if is_regular(&single)? {
            ck.add_shard(single, SINGLE_FILE.to_string())?;
        } else {
            // Accept a directory with exactly one safetensors file of another name.
            let mut found: Vec<PathBuf> = Vec::new();
            for p in list_dir(dir)? {
                // A link that leads nowhere (or loops) is named, not counted.
                if p.extension().is_some_and(|e| e == "safetensors") && is_regular(&p)? {
                    found.push(p);
                }
            }
            found.sort();
            match found.len() {
                1 => {
                    let p = found.pop().unwrap_or_default();
                    let name = file_name_of(&p);
                    ck.add_shard(p, name)?;
                }
                0 => {
                    return Err(Error::NotFound {
                        path: dir.join(SINGLE_FILE),
                    })
                }
                _ => {
                    return Err(Error::BadIndex {
                        path: index_path,
                        reason: format!(
                            "missing, and `{}` holds {} safetensors files, so the shard order is unknown",
                            dir.display(),
                            found.len()
                        ),
                    })
                }
            }
        }
        Ok(ck)
    }

    fn add_shard(&mut self, path: PathBuf, file_name: String) -> Result<()> {
        let file: File = crate::io::file::open_regular(&path)?;
        // SAFETY: the map is read-only and private; gse never writes to its inputs, and
        // writers refuse output paths inside the input directory. A concurrent external
        // truncation makes a later access fault with SIGBUS: the map is registered with
        // `guard`, whose handler names this file, removes staging and exits 2.
        let map = unsafe { MappedFile::map(file) }.at("memory-map", &path)?;
        let mmap = map.for_header();
        let map_token = crate::io::guard::register_map(mmap.as_ptr(), mmap.len(), &path);
        if mmap.starts_with(LFS_MAGIC) {
            return Err(Error::LfsPointer { path });
        }
        // serde (and so the safetensors crate) keeps the last of two equal keys: a name
        // given twice must be caught on the raw header, before it is parsed.
        if let Some(dup) = header_json(mmap).and_then(duplicate_top_level_key) {
            return Err(Error::bad_safetensors(
                &path,
                format!("tensor `{dup}` appears twice in the header"),
            ));
        }
        let (header_len, meta) = SafeTensors::read_metadata(mmap)
            .map_err(|e| Error::bad_safetensors(&path, describe_st_error(&e, mmap)))?;
        let data_start = 8 + header_len;
        let shard_idx = self.shards.len();
        let mut ids = Vec::new();
        let mut names = meta.offset_keys();
        // Zero-byte tensors share their offset with a neighbour, and safetensors orders
        // such ties through a hash map (differently on every run); break them by their
        // position in the header JSON so storage order, and every mirror, is stable.
        let offsets = |n: &String| meta.info(n).map(|i| i.data_offsets);
        if names.windows(2).any(|w| offsets(&w[0]) == offsets(&w[1])) {
            let doc: serde_json::Map<String, serde_json::Value> =
                serde_json::from_slice(&mmap[8..data_start]).unwrap_or_default();
            let pos: HashMap<&str, usize> = doc
                .keys()
                .enumerate()
                .map(|(i, k)| (k.as_str(), i))
                .collect();
            names.sort_by_key(|n| (offsets(n), pos.get(n.as_str()).copied()));
        }
        for name in names {
            let info = meta.info(&name).ok_or_else(|| {
                Error::bad_safetensors(&path, format!("tensor `{name}` vanished from its header"))
            })?;
            let (s, e) = info.data_offsets;
            if let Some(&prev) = self.by_name.get(&name) {
                return Err(Error::DuplicateTensor {
                    tensor: name,
                    first: self.shards[self.tensors[prev].shard].path.clone(),
                    second: path,
                });
            }
            let idx = self.tensors.len();
            self.by_name.insert(name.clone(), idx);
            self.tensors.push(TensorInfo {
                name,
                dtype: info.dtype,
                shape: info.shape.clone(),
                shard: shard_idx,
                range: data_start + s..data_start + e,
            });
            ids.push(idx);
        }
        self.shards.push(Shard {
            path,
            file_name,
            metadata: meta.metadata().clone(),
            tensors: ids,
            data_start,
            map,
            _map_token: map_token,
        });
        Ok(())
    }

    pub fn get(&self, name: &str) -> Option<&TensorInfo> {
        self.by_name.get(name).map(|&i| &self.tensors[i])
    }

    pub fn require(&self, name: &str) -> Result<&TensorInfo> {
        self.get(name).ok_or_else(|| Error::TensorNotFound {
            tensor: name.to_string(),
            path: self.display_path(),
        })
    }

    /// The one tensor of a file that must hold exactly one (an input batch).
    pub fn single_tensor(&self) -> Result<&TensorInfo> {
        match self.tensors.as_slice() {
            [t] => Ok(t),
            ts => Err(Error::bad_safetensors(
                self.display_path(),
                format!(
                    "holds {} tensors; exactly one, [..., n], is read here",
                    ts.len()
                ),
            )),
        }
    }

    /// The path to name in messages about the checkpoint as a whole.
    /// How a config names this checkpoint for a later run: the hub id and the commit
    /// it resolved to, or the absolute path of the directory or file.
    pub fn provenance(&self) -> Result<(String, Option<String>)> {
        match &self.source {
            Source::Hub { id, snapshot, .. } => Ok((
                id.clone(),
                snapshot
                    .file_name()
                    .map(|s| s.to_string_lossy().into_owned()),
            )),
            Source::Dir(p) | Source::File(p) => {
                let abs = std::path::absolute(p).map_err(|e| Error::io("resolve", p, e))?;
                Ok((abs.to_string_lossy().into_owned(), None))
            }
        }
    }

    pub fn display_path(&self) -> PathBuf {
        match &self.source {
            Source::File(p) => p.clone(),
            _ => self.dir.clone(),
        }
    }

    pub fn shard_path(&self, t: &TensorInfo) -> &Path {
        &self.shards[t.shard].path
    }

    /// Every tensor with its index into [`Checkpoint::tensors`], in storage order
    /// (shard by shard, by offset).
    pub fn storage_order(&self) -> impl Iterator<Item = (usize, &TensorInfo)> {
        self.shards
            .iter()
            .flat_map(|s| s.tensors.iter().map(|&i| (i, &self.tensors[i])))
    }

    /// The raw little-endian bytes of a tensor, straight from the map.
    pub fn bytes(&self, t: &TensorInfo) -> &[u8] {
        self.shards[t.shard].map.data(t.range.clone())
    }

    /// Checks that the tensor is BF16, F16 or F32 and returns that dtype.
    pub fn float_dtype(&self, t: &TensorInfo) -> Result<FloatDtype> {
        t.float_dtype().ok_or_else(|| Error::UnsupportedDtype {
            tensor: t.name.clone(),
            path: self.shard_path(t).to_path_buf(),
            dtype: crate::io::dtype::dtype_name(t.dtype),
            expected: "bf16, f16 or f32",
        })
    }

    /// Decodes a float tensor into a fresh f32 buffer (row-major, its own shape).
    pub fn read_f32(&self, t: &TensorInfo) -> Result<Vec<f32>> {
        let dt = self.float_dtype(t)?;
        Ok(dt.decode(self.bytes(t)))
    }

    /// Like [`read_f32`](Self::read_f32), and rejects NaN or infinity naming the element.
    pub fn read_f32_finite(&self, t: &TensorInfo) -> Result<Vec<f32>> {
        let v = self.read_f32(t)?;
        if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(Error::NonFinite {
                tensor: t.name.clone(),
                path: self.shard_path(t).to_path_buf(),
                index: i,
                value: *x,
            });
        }
        Ok(v)
    }

    /// Name, dtype and shape of every tensor in storage order: what plans are made from.
    pub fn metas(&self) -> Vec<crate::io::TensorMeta> {
        self.tensors
            .iter()
            .map(|t| crate::io::TensorMeta {
                name: t.name.clone(),
                dtype: t.dtype,
                shape: t.shape.clone(),
            })
            .collect()
    }

    pub fn total_params(&self) -> u64 {
        self.tensors.iter().map(|t| t.numel() as u64).sum()
    }

    pub fn total_bytes(&self) -> u64 {
        self.tensors.iter().map(|t| t.range.len() as u64).sum()
    }

    /// Tells the kernel that this tensor's bytes are no longer needed
    /// (`MappedFile::release`): the resident set of a pass stays at the tensors in
    /// flight, and the pages it brought into the page cache leave it again.
    pub fn release(&self, t: &TensorInfo) {
        self.release_range(t, 0..t.range.len());
    }

    /// [`Checkpoint::release`] of the bytes `part` of `t`'s data (offsets within it),
    /// so a pass over a large tensor (the 778 MB embedding of a 4B) can drop what it
    /// has read chunk by chunk ([`CHUNK`]).
    pub fn release_range(&self, t: &TensorInfo, part: Range<usize>) {
        self.shards[t.shard].map.release(self.absolute(t, part));
    }

    /// Unmaps the bytes `part` of `t`'s data but keeps them in the page cache
    /// (`MappedFile::unmap`), for a pass that reads them again soon.
    pub fn unmap_range(&self, t: &TensorInfo, part: Range<usize>) {
        self.shards[t.shard].map.unmap(self.absolute(t, part));
    }

    /// Reads the bytes `part` of `t`'s data ahead (`MappedFile::prefetch`).
    pub fn prefetch(&self, t: &TensorInfo, part: Range<usize>) {
        self.shards[t.shard].map.prefetch(self.absolute(t, part));
    }

    /// Reads the bytes `part` of `t`'s data from its shard with `pread`, `chunk` bytes
    /// at a time (the last piece shorter), handing each to `f` (not at all for an empty
    /// part). For a pass that reads each byte once: the mapped pages cost more to
    /// fault in and unmap than the copy (8.9 GB of cached shards checked for finite
    /// values, one thread: 1.45–2.43 s mapped, 0.81–1.08 s read, AMD EPYC Zen 5). A
    /// shard that ends early (truncated while gse reads it) is an error naming the
    /// shard and the tensor. The page-cache advice ([`Checkpoint::release_range`])
    /// works on these reads as on the map's.
    pub fn read_chunks<E: From<Error>>(
        &self,
        t: &TensorInfo,
        part: Range<usize>,
        chunk: usize,
        mut f: impl FnMut(&[u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        let range = self.absolute(t, part);
        let map = &self.shards[t.shard].map;
        let mut buf = vec![0u8; chunk.min(range.len())];
        let mut at = range.start;
        while at < range.end {
            let len = chunk.min(range.end - at);
            map.read_at(&mut buf[..len], at).map_err(|e| {
                let e = if e.kind() == std::io::ErrorKind::UnexpectedEof {
                    std::io::Error::new(
                        e.kind(),
                        format!(
                            "the file ends before byte {} of tensor `{}` (truncated while gse read it?)",
                            at + len,
                            t.name
                        ),
                    )
                } else {
                    e
                };
                Error::io("read", self.shard_path(t), e)
            })?;
            f(&buf[..len])?;
            at += len;
        }
        Ok(())
    }

    /// Feeds the bytes `part` of `t`'s data to `f` [`CHUNK`] at a time (once, empty,
    /// for an empty part), releasing each chunk once fed, so a large tensor copied as
    /// it is (the 778 MB embedding of a 4B) is never mapped whole.
    pub fn stream<E>(
        &self,
        t: &TensorInfo,
        part: Range<usize>,
        mut f: impl FnMut(&[u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        let raw = &self.bytes(t)[part.clone()];
        let mut start = 0;
        loop {
            let end = (start + CHUNK).min(raw.len());
            f(&raw[start..end])?;
            self.release_range(t, part.start + start..part.start + end);
            start = end;
            if start == raw.len() {
                return Ok(());
            }
        }
    }

    /// The file offsets of the bytes `part` of `t`'s data (clamped to the tensor).
    fn absolute(&self, t: &TensorInfo, part: Range<usize>) -> Range<usize> {
        t.range.start + part.start.min(t.range.len())..t.range.start + part.end.min(t.range.len())
    }

    /// `config.json` of the model directory, when there is one.
    pub fn config(&self) -> Result<Option<serde_json::Value>> {
        let p = self.dir.join("config.json");
        if matches!(self.source, Source::File(_)) || !is_regular(&p)? {
            return Ok(None);
        }
        let text = crate::io::file::read_text_capped(&p, crate::io::file::JSON_CAP)?;
        let v = serde_json::from_str(&text).map_err(|e| Error::BadConfig {
            path: p.clone(),
            reason: format!("invalid JSON: {e}"),
        })?;
        Ok(Some(v))
    }

    /// The files of the model directory that are not weights (config, tokenizer,
    /// processor, chat template, …): what a writer copies. Empty for a bare file.
    pub fn non_weight_files(&self) -> Result<Vec<PathBuf>> {
        if matches!(self.source, Source::File(_)) {
            return Ok(Vec::new());
        }
        let mut files: Vec<PathBuf> = Vec::new();
        for p in list_dir(&self.dir)? {
            let name = file_name_of(&p);
            if name.ends_with(".safetensors") || name == INDEX_FILE || name.starts_with('.') {
                continue;
            }
            match std::fs::metadata(&p) {
                Ok(md) if md.is_file() => files.push(p),
                // Module folders are carried by `crate::model::modules`.
                Ok(md) if md.is_dir() => {}
                // A FIFO, socket or device (or a link to one, or to nothing) among the
                // files a writer copies is named, never silently left out.
                Ok(md) => {
                    return Err(Error::NotRegular {
                        path: p,
                        kind: crate::io::file::kind_of(&md),
                    })
                }
                Err(_) => {
                    return Err(Error::NotRegular {
                        path: p,
                        kind: "a symbolic link that leads nowhere",
                    })
                }
            }
        }
        files.sort();
        Ok(files)
    }
}

/// The header JSON bytes of a safetensors file, when its length field fits the file.
fn header_json(file: &[u8]) -> Option<&[u8]> {
    let n = u64::from_le_bytes(file.get(..8)?.try_into().ok()?);
    if n > 100_000_000 {
        return None; // the safetensors crate's limit, reported by it
    }
    let end = 8usize.checked_add(usize::try_from(n).ok()?)?;
    file.get(8..end)
}

/// A top-level key given twice in a safetensors header (valid JSON only).
fn duplicate_top_level_key(header: &[u8]) -> Option<String> {
    first_repeat(serde_json::from_slice::<JsonKeys>(header).ok()?.0)
}

fn describe_st_error(e: &safetensors::SafeTensorError, file: &[u8]) -> String {
    use safetensors::SafeTensorError as E;
    let file_len = file.len();
    match e {
        E::HeaderTooSmall => format!("file is {file_len} bytes, too short for the 8-byte header length"),
        E::InvalidHeaderLength => "header length points past the end of the file".into(),
        E::HeaderTooLarge => "header length is larger than 100 MB".into(),
        E::InvalidHeader(u) => format!("header is not UTF-8 ({u})"),
        E::InvalidHeaderDeserialization(j) => match tensor_that_fails_to_parse(file) {
            Some((t, why)) => format!("tensor `{t}` has an invalid entry in the header ({why})"),
            None => format!("header is not valid JSON ({j})"),
        },
        E::InvalidOffset(t) => format!(
            "tensor `{t}` has overlapping, out-of-order or out-of-bounds data offsets"
        ),
        E::TensorInvalidInfo => match tensor_with_bad_size(file) {
            Some((t, want, got)) => format!(
                "tensor `{t}` spans {got} bytes but its shape × dtype needs {want}"
            ),
            None => "a tensor's data size does not match its shape × dtype".into(),
        },
        E::MetadataIncompleteBuffer => match data_overrun(file) {
            Some((t, end, have)) => format!(
                "tensor `{t}` ends at byte {end} of the data section, but the file holds only {have} bytes of data (truncated file or out-of-bounds offsets)"
            ),
            None => match data_trailer(file) {
                Some((t, end, have)) => format!(
                    "{} bytes follow the end of the last tensor `{t}` (byte {end} of a {have}-byte data section): trailing bytes, or a tensor missing from the header",
                    have - end
                ),
                None => "the data offsets do not cover the data section exactly (truncated file or trailing bytes)".into(),
            },
        },
        E::ValidationOverflow => match tensor_with_overflowing_shape(file) {
            Some(t) => format!("tensor `{t}` has a shape whose size overflows"),
            None => "a tensor's shape overflows".into(),
        },
        other => other.to_string(),
    }
}

/// Every tensor's name and data end offset, and the data section's length.
fn tensor_ends(file: &[u8]) -> Option<(Vec<(String, usize)>, usize)> {
    let n = u64::from_le_bytes(file.get(..8)?.try_into().ok()?) as usize;
    let have = file.len().checked_sub(8usize.checked_add(n)?)?;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(file.get(8..8 + n)?).ok()?;
    let ends = header
        .into_iter()
        .filter(|(name, _)| name != "__metadata__")
        .filter_map(|(name, v)| {
            let info: safetensors::tensor::TensorInfo = serde_json::from_value(v).ok()?;
            Some((name, info.data_offsets.1))
        })
        .collect();
    Some((ends, have))
}

/// The tensor that ends furthest past the data section, with its end offset and the
/// data section's length (the safetensors crate reports the fault without the name).
fn data_overrun(file: &[u8]) -> Option<(String, usize, usize)> {
    let (ends, have) = tensor_ends(file)?;
    ends.into_iter()
        .filter(|&(_, end)| end > have)
        .max_by_key(|&(_, end)| end)
        .map(|(name, end)| (name, end, have))
}

/// The tensor whose data ends last, its end and the data section's length, when the
/// section is longer than every tensor's data (trailing bytes).
fn data_trailer(file: &[u8]) -> Option<(String, usize, usize)> {
    let (ends, have) = tensor_ends(file)?;
    ends.into_iter()
        .max_by_key(|&(_, end)| end)
        .filter(|&(_, end)| end < have)
        .map(|(name, end)| (name, end, have))
}

/// The header as a JSON object of raw entries, when it is one.
fn header_entries(file: &[u8]) -> Option<serde_json::Map<String, serde_json::Value>> {
    serde_json::from_slice(header_json(file)?).ok()
}

/// The first tensor entry that is not a valid `{dtype, shape, data_offsets}`, and why
/// (the safetensors crate reports serde's position, not the name).
fn tensor_that_fails_to_parse(file: &[u8]) -> Option<(String, String)> {
    header_entries(file)?
        .into_iter()
        .filter(|(name, _)| name != "__metadata__")
        .find_map(|(name, v)| {
            serde_json::from_value::<safetensors::tensor::TensorInfo>(v)
                .err()
                .map(|e| (name, e.to_string()))
        })
}

/// The first tensor whose element count or byte size overflows.
fn tensor_with_overflowing_shape(file: &[u8]) -> Option<String> {
    header_entries(file)?
        .into_iter()
        .filter(|(name, _)| name != "__metadata__")
        .find_map(|(name, v)| {
            let info: safetensors::tensor::TensorInfo = serde_json::from_value(v).ok()?;
            let fits = info
                .shape
                .iter()
                .try_fold(1usize, |a, &b| a.checked_mul(b))
                .and_then(|n| n.checked_mul(info.dtype.bitsize()));
            fits.is_none().then_some(name)
        })
}

/// Names the tensor whose byte span disagrees with shape × dtype (the safetensors
/// crate reports the fault without the name).
fn tensor_with_bad_size(file: &[u8]) -> Option<(String, usize, usize)> {
    let n = u64::from_le_bytes(file.get(..8)?.try_into().ok()?) as usize;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(file.get(8..8usize.checked_add(n)?)?).ok()?;
    for (name, v) in header {
        if name == "__metadata__" {
            continue;
        }
        let info: safetensors::tensor::TensorInfo = serde_json::from_value(v).ok()?;
        let numel = info
            .shape
            .iter()
            .try_fold(1usize, |a, &b| a.checked_mul(b))?;
        let want = numel.checked_mul(info.dtype.bitsize())? / 8;
        let got = info.data_offsets.1.wrapping_sub(info.data_offsets.0);
        if want != got {
            return Some((name, want, got));
        }
    }
    None
}

pub(crate) fn file_name_of(p: &Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn list_dir(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).at("read directory", dir)?;
    let mut out = Vec::new();
    for e in rd {
        out.push(e.at("read directory", dir)?.path());
    }
    Ok(out)
}
