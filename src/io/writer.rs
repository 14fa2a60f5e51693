//! Writing checkpoints: streaming safetensors files, the shard index, mirrored
//! checkpoints, and small files. Every output, a directory or a single file, is
//! staged by [`crate::io::staging`]; the writers here only ever write inside a
//! staging directory or into a staged file, never through a symbolic link
//! ([`crate::io::file::create_output`]).
//!
//! Streaming: a [`SafetensorsWriter`] writes the header first (it is computed from
//! names, dtypes and shapes alone, by the safetensors crate's own `Metadata`
//! serializer) and then each tensor's bytes in order, so peak memory is one tensor,
//! never the model. Data is written through a [`Sink`] (direct I/O, falling back to
//! buffered writes), never through a memory map.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Metadata, TensorInfo as StInfo};
use safetensors::Dtype;

use crate::error::{Error, IoContext, Result};
use crate::io::checkpoint::Checkpoint;
use crate::io::index::INDEX_FILE;
use crate::io::sink::Sink;
use crate::io::TensorMeta;

/// Writes one small safetensors file whose tensors are all in memory (inside a
/// staging directory).
pub fn write_safetensors(
    path: &Path,
    metadata: Option<HashMap<String, String>>,
    tensors: &[(TensorMeta, Vec<u8>)],
) -> Result<u64> {
    let file = crate::io::file::create_output(path).at("create", path)?;
    write_safetensors_on(file, path, metadata, tensors)
}

/// Writes one small safetensors file whose tensors are all in memory into `file`
/// (an empty output file, named `path` in messages: a staged file).
pub fn write_safetensors_on(
    file: File,
    path: &Path,
    metadata: Option<HashMap<String, String>>,
    tensors: &[(TensorMeta, Vec<u8>)],
) -> Result<u64> {
    let specs = tensors.iter().map(|(m, _)| m.clone()).collect();
    let mut w = SafetensorsWriter::on(file, path, metadata, specs)?;
    for (m, bytes) in tensors {
        w.write(&m.name, bytes)?;
    }
    w.finish()
}

/// Bytes of a tensor of this dtype and shape.
pub fn tensor_bytes(dtype: Dtype, shape: &[usize]) -> usize {
    shape.iter().product::<usize>() * dtype.bitsize() / 8
}

/// Streams one safetensors file: header at creation, then tensors in the given order,
/// through a [`Sink`] (direct I/O where the filesystem allows it).
pub struct SafetensorsWriter {
    path: PathBuf,
    file: Sink,
    specs: Vec<TensorMeta>,
    next: usize,
    /// Bytes of tensor `next` written so far ([`SafetensorsWriter::write_part`]).
    partial: usize,
    data_len: u64,
}

impl SafetensorsWriter {
    /// Creates (or truncates) `path` and writes the header.
    pub fn create(
        path: &Path,
        metadata: Option<HashMap<String, String>>,
        specs: Vec<TensorMeta>,
    ) -> Result<Self> {
        let file = crate::io::file::create_output(path).at("create", path)?;
        Self::on(file, path, metadata, specs)
    }

    /// Writes the header into `file`, an empty output file opened for writing (a
    /// staged file), named `path` in messages.
    pub fn on(
        file: File,
        path: &Path,
        metadata: Option<HashMap<String, String>>,
        specs: Vec<TensorMeta>,
    ) -> Result<Self> {
        let header = header_bytes(metadata, &specs)
            .map_err(|e| Error::bad_safetensors(path, format!("cannot build header: {e}")))?;
        let mut file = Sink::on(file).at("create", path)?;
        file.write_all(&(header.len() as u64).to_le_bytes())
            .at("write", path)?;
        file.write_all(&header).at("write", path)?;
        Ok(SafetensorsWriter {
            path: path.to_path_buf(),
            file,
            specs,
            next: 0,
            partial: 0,
            data_len: 0,
        })
    }

    /// The tensor expected next, if any.
    pub fn next_name(&self) -> Option<&str> {
        self.specs.get(self.next).map(|s| s.name.as_str())
    }

    /// Writes the next tensor's little-endian bytes; the name and size must match.
    pub fn write(&mut self, name: &str, bytes: &[u8]) -> Result<()> {
        if self.partial == 0 && self.write_part(name, bytes)? {
            return Ok(());
        }
        Err(Error::Numeric {
            tensor: name.to_string(),
            reason: format!("{} bytes produced, not the whole tensor", bytes.len()),
        })
    }

    /// Writes the next bytes of the next tensor (a tensor may come in consecutive
    /// parts, as a fused expert tensor does, expert by expert); returns whether the
    /// tensor is now complete. The name must match; the parts must not overrun it.
    pub fn write_part(&mut self, name: &str, bytes: &[u8]) -> Result<bool> {
        let spec = self.specs.get(self.next).ok_or_else(|| Error::Numeric {
            tensor: name.to_string(),
            reason: format!("`{}` has no room for another tensor", self.path.display()),
        })?;
        let want = tensor_bytes(spec.dtype, &spec.shape);
        // Internal invariant: callers produce tensors in header order.
        assert_eq!(
            spec.name,
            name,
            "tensor written out of order to {}",
            self.path.display()
        );
        if self.partial + bytes.len() > want {
            return Err(Error::Numeric {
                tensor: name.to_string(),
                reason: format!(
                    "{} bytes produced, {} expected",
                    self.partial + bytes.len(),
                    want
                ),
            });
        }
        self.file.write_all(bytes).at("write", &self.path)?;
        self.data_len += bytes.len() as u64;
        self.partial += bytes.len();
        let complete = self.partial == want;
        if complete {
            self.next += 1;
            self.partial = 0;
        }
        Ok(complete)
    }

    /// Flushes and syncs the file; every tensor must have been written.
    pub fn finish(self) -> Result<u64> {
        assert_eq!(
            self.next,
            self.specs.len(),
            "{} is missing tensors",
            self.path.display()
        );
        self.file.finish().at("write", &self.path)?;
        Ok(self.data_len)
    }
}

/// The header JSON (padded with spaces to a multiple of 8 bytes, as the safetensors
/// crate does) for tensors laid out back to back in `specs` order.
pub fn header_bytes(
    metadata: Option<HashMap<String, String>>,
    specs: &[TensorMeta],
) -> std::result::Result<Vec<u8>, String> {
    let mut offset = 0usize;
    let mut infos = Vec::with_capacity(specs.len());
    for s in specs {
        let n = tensor_bytes(s.dtype, &s.shape);
        infos.push((
            s.name.clone(),
            StInfo {
                dtype: s.dtype,
                shape: s.shape.clone(),
                data_offsets: (offset, offset + n),
            },
        ));
        offset += n;
    }
    let meta = Metadata::new(metadata, infos).map_err(|e| e.to_string())?;
    // Through an (insertion-ordered) Value with `__metadata__` sorted: the crate's own
    // serializer writes that HashMap in a different order on every run, and for an
    // empty map with no tensors announces 0 entries, so serde_json emits invalid JSON.
    let mut v = serde_json::to_value(&meta).map_err(|e| e.to_string())?;
    if let Some(m) = v.get_mut("__metadata__").and_then(|m| m.as_object_mut()) {
        m.sort_keys();
    }
    let mut header = serde_json::to_vec(&v).map_err(|e| e.to_string())?;
    let pad = (8 - header.len() % 8) % 8;
    header.extend(std::iter::repeat_n(b' ', pad));
    Ok(header)
}

/// Writes `model.safetensors.index.json` with `total_size` (bytes of tensor data) and
/// the `weight_map`, keeping any other `metadata` entries of the input's index.
pub fn write_index(
    path: &Path,
    mut metadata: serde_json::Map<String, serde_json::Value>,
    total_size: u64,
    weight_map: &[(String, String)],
) -> Result<()> {
    metadata.insert("total_size".into(), total_size.into());
    let mut wm: Vec<&(String, String)> = weight_map.iter().collect();
    wm.sort();
    let mut map = serde_json::Map::new();
    for (t, f) in wm {
        map.insert(t.clone(), f.clone().into());
    }
    let v = serde_json::json!({ "metadata": metadata, "weight_map": map });
    let mut text = serde_json::to_string_pretty(&v).map_err(|e| Error::BadIndex {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    text.push('\n');
    write_file(path, text.as_bytes())
}

pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = crate::io::file::create_output(path).at("create", path)?;
    f.write_all(bytes).at("write", path)?;
    f.sync_all().at("sync", path)
}

pub fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let mut text = serde_json::to_string_pretty(v).unwrap_or_default();
    text.push('\n');
    write_file(path, text.as_bytes())
}

/// Copies the input's non-weight files (config, tokenizer, processor, chat template…).
pub fn copy_non_weight_files(ck: &Checkpoint, dest: &Path) -> Result<()> {
    for src in ck.non_weight_files()? {
        let name = src.file_name().unwrap_or_default();
        let to = dest.join(name);
        let mut from = crate::io::file::open_regular(&src)?;
        let mut into = crate::io::file::create_output(&to).at("create", &to)?;
        std::io::copy(&mut from, &mut into).at("copy", &src)?;
        into.sync_all().at("sync", &to)?;
    }
    Ok(())
}

/// The error for a non-weight entry that is not a regular file (or a link to one).
fn not_regular(p: &Path) -> Error {
    match std::fs::metadata(p) {
        Ok(md) => Error::NotRegular {
            path: p.to_path_buf(),
            kind: crate::io::file::kind_of(&md),
        },
        Err(_) => Error::NotRegular {
            path: p.to_path_buf(),
            kind: "a symbolic link that leads nowhere",
        },
    }
}

/// Writes a complete checkpoint into a directory that mirrors `ck`: same shard file
/// names, tensor names and order, `__metadata__`, index (rewritten) and non-weight
/// files. Tensors are handed over one at a time in storage order with
/// [`write`](Self::write); shard files are opened and finished as the order crosses
/// them, so any pipeline (sequential or the ordered worker pool) can feed it.
pub struct MirrorWriter<'a> {
    ck: &'a Checkpoint,
    dir: PathBuf,
    dtypes: Vec<Dtype>,
    shard: usize,
    current: Option<SafetensorsWriter>,
    total: u64,
    weight_map: Vec<(String, String)>,
}

impl<'a> MirrorWriter<'a> {
    /// `dtype_of` gives each output tensor's dtype (the input's, unless a verb converts).
    pub fn new(
        ck: &'a Checkpoint,
        dir: &Path,
        dtype_of: impl Fn(&crate::io::checkpoint::TensorInfo) -> Dtype,
    ) -> Self {
        MirrorWriter {
            ck,
            dir: dir.to_path_buf(),
            dtypes: ck.tensors.iter().map(dtype_of).collect(),
            shard: 0,
            current: None,
            total: 0,
            weight_map: Vec::new(),
        }
    }

    fn open_shard(&mut self, s: usize) -> Result<()> {
        let shard = &self.ck.shards[s];
        let specs: Vec<TensorMeta> = shard
            .tensors
            .iter()
            .map(|&i| {
                let t = &self.ck.tensors[i];
                TensorMeta {
                    name: t.name.clone(),
                    dtype: self.dtypes[i],
                    shape: t.shape.clone(),
                }
            })
            .collect();
        let path = self.dir.join(&shard.file_name);
        self.current = Some(SafetensorsWriter::create(
            &path,
            shard.metadata.clone(),
            specs,
        )?);
        self.shard = s;
        Ok(())
    }

    /// Finishes the open shard and opens shard `s` (none when `s` is past the last),
    /// writing the shards in between, which hold no tensors, on the way.
    fn advance_to(&mut self, s: usize) -> Result<()> {
        let first = match self.current.take() {
            Some(w) => {
                self.total += w.finish()?;
                self.shard + 1
            }
            None => 0,
        };
        for empty in first..s {
            self.open_shard(empty)?;
            if let Some(w) = self.current.take() {
                self.total += w.finish()?;
            }
        }
        if s < self.ck.shards.len() {
            self.open_shard(s)?;
        }
        Ok(())
    }

    /// Writes the next tensor of storage order (`t` must be it).
    pub fn write(&mut self, t: &crate::io::checkpoint::TensorInfo, bytes: &[u8]) -> Result<()> {
        if self.write_part(t, bytes)? {
            return Ok(());
        }
        Err(Error::Numeric {
            tensor: t.name.clone(),
            reason: format!("{} bytes produced, not the whole tensor", bytes.len()),
        })
    }

    /// Writes the next bytes of the tensor of storage order (`t` must be it); returns
    /// whether it is complete (see [`SafetensorsWriter::write_part`]).
    pub fn write_part(
        &mut self,
        t: &crate::io::checkpoint::TensorInfo,
        bytes: &[u8],
    ) -> Result<bool> {
        if self.current.is_none() || self.shard != t.shard {
            self.advance_to(t.shard)?;
        }
        let complete = match self.current.as_mut() {
            Some(w) => w.write_part(&t.name, bytes)?,
            None => true,
        };
        if complete {
            self.weight_map
                .push((t.name.clone(), self.ck.shards[t.shard].file_name.clone()));
        }
        Ok(complete)
    }

    /// Finishes the last shard, writes the index and copies the non-weight files.
    /// Returns the bytes of tensor data written.
    pub fn finish(mut self) -> Result<u64> {
        if self.weight_map.len() != self.ck.tensors.len() {
            return Err(Error::Usage(format!(
                "internal: {} of {} tensors written to `{}`",
                self.weight_map.len(),
                self.ck.tensors.len(),
                self.dir.display()
            )));
        }
        self.advance_to(self.ck.shards.len())?;
        if self.ck.index.is_some() {
            write_index(
                &self.dir.join(INDEX_FILE),
                self.ck.index_metadata.clone(),
                self.total,
                &self.weight_map,
            )?;
        }
        copy_non_weight_files(self.ck, &self.dir)?;
        Ok(self.total)
    }
}

/// [`MirrorWriter`] fed sequentially: `produce` returns each tensor's bytes in storage order.
pub fn write_mirror<'a>(
    ck: &'a Checkpoint,
    dir: &Path,
    dtype_of: impl Fn(&crate::io::checkpoint::TensorInfo) -> Dtype,
    mut produce: impl FnMut(&'a crate::io::checkpoint::TensorInfo) -> Result<std::borrow::Cow<'a, [u8]>>,
) -> Result<u64> {
    let mut w = MirrorWriter::new(ck, dir, dtype_of);
    for shard in &ck.shards {
        for &i in &shard.tensors {
            let t = &ck.tensors[i];
            let bytes = produce(t)?;
            w.write(t, &bytes)?;
        }
    }
    w.finish()
}

/// A safetensors file whose tensor list is only known at the end: data is spilled
/// to a temporary file as it comes, and the header + data are assembled by
/// [`finish`](Self::finish) (one extra sequential copy of the data, memory bounded),
/// which also hashes the file as it writes it.
pub struct DeferredSafetensorsWriter {
    path: PathBuf,
    spill_path: PathBuf,
    spill: BufWriter<File>,
    specs: Vec<TensorMeta>,
}

/// A file [`DeferredSafetensorsWriter::finish`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Finished {
    /// Bytes of tensor data (the file less its header).
    pub data_bytes: u64,
    /// BLAKE3 of the whole file as written, 64 lowercase hex digits (what
    /// [`crate::gse::original::file_hash`] gives for the file on disk).
    pub blake3: String,
}

/// Bytes per read of the spill in [`DeferredSafetensorsWriter::finish`].
const COPY_CHUNK: usize = 1 << 20;

impl DeferredSafetensorsWriter {
    pub fn create(path: &Path) -> Result<Self> {
        let spill_path = path.with_extension("spill");
        let f = crate::io::file::create_output(&spill_path).at("create", &spill_path)?;
        Ok(DeferredSafetensorsWriter {
            path: path.to_path_buf(),
            spill_path,
            spill: BufWriter::with_capacity(4 << 20, f),
            specs: Vec::new(),
        })
    }

    pub fn write(&mut self, name: &str, dtype: Dtype, shape: &[usize], bytes: &[u8]) -> Result<()> {
        let want = tensor_bytes(dtype, shape);
        if bytes.len() != want {
            return Err(Error::Numeric {
                tensor: name.to_string(),
                reason: format!("{} bytes produced, {} expected", bytes.len(), want),
            });
        }
        self.spill.write_all(bytes).at("write", &self.spill_path)?;
        self.specs.push(TensorMeta {
            name: name.to_string(),
            dtype,
            shape: shape.to_vec(),
        });
        Ok(())
    }

    /// Writes the file (header, then the spilled data) and removes the spill. The
    /// file is hashed from the bytes as they go out: the [`Sink`] writes around the
    /// page cache, so hashing the file afterwards read it back from the disk (0.4 s
    /// for the 4B's 194 MB adapter, docs/PERFORMANCE.md).
    pub fn finish(self, metadata: Option<HashMap<String, String>>) -> Result<Finished> {
        let DeferredSafetensorsWriter {
            path,
            spill_path,
            spill,
            specs,
        } = self;
        spill
            .into_inner()
            .map_err(|e| Error::io("write", &spill_path, e.into_error()))?;
        let header = header_bytes(metadata, &specs)
            .map_err(|e| Error::bad_safetensors(&path, format!("cannot build header: {e}")))?;
        let mut out = Sink::create(&path).at("create", &path)?;
        let mut hasher = blake3::Hasher::new();
        let mut put = |out: &mut Sink, bytes: &[u8]| {
            hasher.update(bytes);
            out.write_all(bytes).at("write", &path)
        };
        put(&mut out, &(header.len() as u64).to_le_bytes())?;
        put(&mut out, &header)?;
        let mut data = File::open(&spill_path).at("open", &spill_path)?;
        let mut chunk = vec![0u8; COPY_CHUNK];
        let mut data_bytes = 0u64;
        loop {
            let k = match std::io::Read::read(&mut data, &mut chunk) {
                Ok(0) => break,
                Ok(k) => k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(Error::io("read", &spill_path, e)),
            };
            put(&mut out, &chunk[..k])?;
            data_bytes += k as u64;
        }
        out.finish().at("write", &path)?;
        std::fs::remove_file(&spill_path).at("remove", &spill_path)?;
        Ok(Finished {
            data_bytes,
            blake3: hasher.finalize().to_hex().to_string(),
        })
    }
}

/// Copies a directory tree (files and subdirectories), each file a new inode. A
/// symlink to a regular file is copied as that file (a Hugging Face snapshot's files
/// are symlinks into `blobs/`, as the top-level files [`copy_non_weight_files`]
/// reads); other kinds of entry (symlinks to directories, special files) are skipped.
pub fn copy_tree(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).at("create directory", to)?;
    for entry in std::fs::read_dir(from).at("read directory", from)? {
        let entry = entry.at("read directory", from)?;
        let p = entry.path();
        let ty = entry.file_type().at("stat", &p)?;
        let file_link = ty.is_symlink() && std::fs::metadata(&p).is_ok_and(|m| m.is_file());
        if ty.is_dir() {
            copy_tree(&p, &to.join(entry.file_name()))?;
        } else if ty.is_file() || file_link {
            let mut src = crate::io::file::open_regular(&p)?;
            let dest = to.join(entry.file_name());
            let mut into = crate::io::file::create_output(&dest).at("create", &dest)?;
            std::io::copy(&mut src, &mut into).at("copy", &p)?;
        } else if !(ty.is_symlink() && std::fs::metadata(&p).is_ok_and(|m| m.is_dir())) {
            // A link to a directory is not followed (a copy stays inside the folder);
            // a FIFO, socket, device or a link to one (or to nothing) is named, never
            // silently left out of a copy that claims to be complete.
            return Err(not_regular(&p));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_padded_and_parses() {
        let specs = vec![
            TensorMeta {
                name: "b".into(),
                dtype: Dtype::BF16,
                shape: vec![3],
            },
            TensorMeta {
                name: "a".into(),
                dtype: Dtype::F32,
                shape: vec![2, 2],
            },
        ];
        let h = header_bytes(None, &specs).unwrap();
        assert_eq!(h.len() % 8, 0);
        let mut file = (h.len() as u64).to_le_bytes().to_vec();
        file.extend_from_slice(&h);
        file.extend(std::iter::repeat_n(0u8, 6 + 16));
        let st = safetensors::SafeTensors::deserialize(&file).unwrap();
        assert_eq!(st.tensor("a").unwrap().shape(), &[2, 2]);
        // Order by offset is the given order, not the alphabetical one.
        let (_, meta) = safetensors::SafeTensors::read_metadata(&file).unwrap();
        assert_eq!(meta.offset_keys(), vec!["b".to_string(), "a".to_string()]);
    }

    #[test]
    fn a_deferred_file_is_hashed_as_written() {
        // 1.5 MiB of data, so the copy takes more than one chunk of the spill.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.safetensors");
        let big: Vec<u8> = (0..3 << 19).map(|i: u32| (i % 251) as u8).collect();
        let small = [7u8; 12];
        let mut w = DeferredSafetensorsWriter::create(&path).unwrap();
        w.write("big", Dtype::U8, &[big.len()], &big).unwrap();
        w.write("small", Dtype::F32, &[3], &small).unwrap();
        let done = w.finish(None).unwrap();
        let file = std::fs::read(&path).unwrap();
        assert_eq!(done.blake3, blake3::hash(&file).to_hex().to_string());
        assert_eq!(done.data_bytes, (big.len() + small.len()) as u64);
        let st = safetensors::SafeTensors::deserialize(&file).unwrap();
        assert_eq!(st.tensor("big").unwrap().data(), &big[..]);
        assert_eq!(st.tensor("small").unwrap().data(), &small[..]);
        assert!(!path.with_extension("spill").exists());
    }
}
