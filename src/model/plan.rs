//! Target selection: which 2-D weights get GSE experts, resolved into a [`Plan`].
//!
//! The default rule is PEFT's `all-linear`: every 2-D floating-point tensor named
//! `*.weight`, except embeddings (`embed` in the module path, which also catches
//! Qwen3-VL's `pos_embed` and `patch_embed`) and the output head (`lm_head`), and
//! except tensors with `min(out, in) < rank`. `--target REGEX` narrows that set (a
//! module path must match one of them), `--exclude REGEX` removes from it; both are
//! searched (unanchored) in the module path, i.e. the tensor name without `.weight`.
//! A weight is `[out, in]` = `[m, n]`, PyTorch `nn.Linear` order.
//!
//! With `--moe-experts` ([`TargetRule::moe_experts`]) each expert of a fused 3-D
//! expert tensor (`….mlp.experts.gate_up_proj [E, ·, ·]`, see
//! [`crate::model::family::FusedExperts`]) is a target of its own, module path
//! `….mlp.experts.gate_up_proj.{e}`: a [`Slot::Expert`] of that tensor.
//!
//! The plan is a plain value: what the user typed has been resolved into target
//! names, shapes, dtypes and module kinds, and tests inspect it directly. Every verb
//! finds a target's matrix in a checkpoint through [`locate`] and
//! [`Target::matrix`], whole or one expert of a fused tensor.

use std::borrow::Cow;
use std::collections::HashMap;
use std::ops::Range;

use regex::Regex;
use safetensors::Dtype;

use crate::error::{Error, Result};
use crate::io::dtype::{FiniteDecode, FloatDtype};
use crate::io::TensorMeta;
use crate::util::sumsq::SquareSum;

/// What the user asked for, before resolution.
#[derive(Clone, Debug, Default)]
pub struct TargetRule {
    pub rank: usize,
    pub include: Vec<String>,
    pub exclude: Vec<String>,
    /// Also take MoE routers ([`is_moe_router`]); PEFT's `all-linear` does not.
    pub include_routers: bool,
    /// Also take every expert of the fused expert tensors (`--moe-experts`).
    pub moe_experts: bool,
}

/// Where a target's `[out, in]` matrix lies in its tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Slot {
    /// The whole 2-D tensor `P.weight`.
    Whole,
    /// Expert `index` of a fused tensor `[experts, a, b]`: its elements
    /// `index·a·b .. (index+1)·a·b`, holding the matrix (`[a, b] = [out, in]`) or,
    /// when `transposed`, its transpose (`[a, b] = [in, out]`).
    Expert {
        index: usize,
        experts: usize,
        transposed: bool,
    },
}

/// One target: an `[out, in]` matrix, a whole weight `P.weight` or one expert of a
/// fused tensor.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Target {
    /// The target's name: the tensor name `P.weight`, or for an expert its module
    /// path (seeds, reports and hashes use it).
    pub name: String,
    /// Module path `P` (for an expert, `….experts.down_proj.{e}`).
    pub module: String,
    /// The checkpoint tensor holding it.
    pub tensor: String,
    pub slot: Slot,
    /// `[out, in]`.
    pub shape: [usize; 2],
    pub dtype: FloatDtype,
    /// Module kind such as `text.mlp.down_proj` or `vision.deepstack.linear_fc2`.
    pub kind: String,
    /// Module path with layer indices folded, `model.language_model.layers.{i}.mlp.down_proj`.
    pub pattern: String,
}

impl Target {
    pub fn out_features(&self) -> usize {
        self.shape[0]
    }
    pub fn in_features(&self) -> usize {
        self.shape[1]
    }

    /// The target's elements within its tensor.
    pub fn elements(&self) -> Range<usize> {
        let size = self.shape[0] * self.shape[1];
        match self.slot {
            Slot::Whole => 0..size,
            Slot::Expert { index, .. } => index * size..(index + 1) * size,
        }
    }

    /// The target's `[out, in]` matrix, row-major, out of its tensor's bytes
    /// (`size` bytes per element).
    pub fn matrix<'a>(&self, tensor: &'a [u8], size: usize) -> Cow<'a, [u8]> {
        let r = self.elements();
        self.slice_matrix(&tensor[r.start * size..r.end * size], size)
    }

    /// [`Target::matrix`] from the bytes of the target's elements alone.
    pub fn slice_matrix<'a>(&self, slice: &'a [u8], size: usize) -> Cow<'a, [u8]> {
        match self.slot {
            Slot::Expert {
                transposed: true, ..
            } => Cow::Owned(transpose_bytes(slice, self.shape[1], self.shape[0], size)),
            _ => Cow::Borrowed(slice),
        }
    }

    /// The target's W0 `[m, n]` decoded from tensor `t` of `ck` into a new buffer
    /// ([`Target::read_into`]).
    pub fn read(
        &self,
        ck: &crate::io::checkpoint::Checkpoint,
        t: &crate::io::checkpoint::TensorInfo,
    ) -> Result<Vec<f32>> {
        let mut out = Vec::new();
        self.read_into(ck, t, &mut out, None, None)?;
        Ok(out)
    }

    /// The target's W0 `[m, n]` decoded from tensor `t` of `ck` into `out` (its
    /// contents replaced, its capacity reused); a non-finite element is an error naming
    /// the target, the file and the element. With `hasher`, the tensor's stored bytes
    /// are also hashed in the same read (only for a target that is its whole tensor:
    /// an expert's slice is not the tensor's bytes). With `squares`, the decoded values'
    /// squares are summed in the same read.
    ///
    /// # Panics
    /// With a `hasher` for an expert slot.
    pub fn read_into(
        &self,
        ck: &crate::io::checkpoint::Checkpoint,
        t: &crate::io::checkpoint::TensorInfo,
        out: &mut Vec<f32>,
        hasher: Option<&mut blake3::Hasher>,
        squares: Option<&mut SquareSum>,
    ) -> Result<()> {
        assert!(
            hasher.is_none() || self.slot == Slot::Whole,
            "read_into: only a whole-tensor target can hash its tensor"
        );
        let dt = ck.float_dtype(t)?;
        let path = ck.shard_path(t);
        if matches!(
            self.slot,
            Slot::Expert {
                transposed: true,
                ..
            }
        ) {
            // A transposed expert is gathered from the map.
            let bytes = self.matrix(ck.bytes(t), dt.size());
            return self.decode_matrix(&bytes, dt, path, out, hasher, squares);
        }
        // The target's elements are one run of the tensor's bytes: read, not mapped
        // ([`Checkpoint::read_chunks`]), checked, hashed and decoded piece by piece.
        let (size, r) = (dt.size(), self.elements());
        self.decode_pieces(dt, r.len(), path, out, hasher, squares, |piece, f| {
            ck.read_chunks(t, r.start * size..r.end * size, piece, f)
        })
    }

    /// The target's W0 `[m, n]` decoded from `raw`, the bytes of its elements in its
    /// tensor (dtype `dt`, stored in `path`); a non-finite element is an error naming
    /// the target, the file and the element.
    pub fn decode(&self, raw: &[u8], dt: FloatDtype, path: &std::path::Path) -> Result<Vec<f32>> {
        let mut out = Vec::new();
        self.decode_matrix(
            &self.slice_matrix(raw, dt.size()),
            dt,
            path,
            &mut out,
            None,
            None,
        )?;
        Ok(out)
    }

    /// `bytes` (the target's `[m, n]` matrix in `dt`) checked and decoded into `out` in
    /// one read, hashed on the way with `hasher` and its decoded values' squares summed
    /// into `squares` ([`Target::decode_pieces`]).
    fn decode_matrix(
        &self,
        bytes: &[u8],
        dt: FloatDtype,
        path: &std::path::Path,
        out: &mut Vec<f32>,
        hasher: Option<&mut blake3::Hasher>,
        squares: Option<&mut SquareSum>,
    ) -> Result<()> {
        let n = bytes.len() / dt.size();
        self.decode_pieces(dt, n, path, out, hasher, squares, |piece, f| {
            bytes.chunks(piece).try_for_each(f)
        })
    }

    /// `n` elements in `dt` (stored in `path`) that `pieces` hands, a piece of at most
    /// the size it is given at a time, to the function it is given: each checked,
    /// hashed with `hasher`, decoded into `out` and its squares summed into `squares`
    /// while in cache ([`FiniteDecode`]); a non-finite element is an error naming the
    /// target, the file and the element.
    #[allow(clippy::too_many_arguments)]
    fn decode_pieces(
        &self,
        dt: FloatDtype,
        n: usize,
        path: &std::path::Path,
        out: &mut Vec<f32>,
        mut hasher: Option<&mut blake3::Hasher>,
        mut squares: Option<&mut SquareSum>,
        pieces: impl FnOnce(usize, &mut dyn FnMut(&[u8]) -> Result<()>) -> Result<()>,
    ) -> Result<()> {
        let size = dt.size();
        let mut d = FiniteDecode::new(dt, n, out);
        let mut feed = |c: &[u8]| {
            if let Some(h) = hasher.as_mut() {
                h.update(c);
            }
        };
        let mut decoded = |v: &[f32]| {
            if let Some(s) = squares.as_mut() {
                s.add(v);
            }
        };
        let mut seen = 0;
        pieces(FiniteDecode::CHUNK_ELEMENTS * size, &mut |b: &[u8]| {
            d.push(b, &mut feed, &mut decoded)
                .map_err(|index| Error::NonFinite {
                    tensor: self.name.clone(),
                    path: path.to_path_buf(),
                    index,
                    value: dt.decode(&b[(index - seen) * size..][..size])[0],
                })?;
            seen += b.len() / size;
            Ok(())
        })?;
        d.finish();
        Ok(())
    }

    /// The inverse of [`Target::matrix`]: the bytes of the target's elements in its
    /// tensor, from its `[out, in]` matrix.
    pub fn stored(&self, matrix: Vec<u8>, size: usize) -> Vec<u8> {
        match self.slot {
            Slot::Expert {
                transposed: true, ..
            } => transpose_bytes(&matrix, self.shape[0], self.shape[1], size),
            _ => matrix,
        }
    }
}

/// The transpose of a row-major `[rows, cols]` matrix of `size`-byte elements
/// (2 or 4 bytes: bf16, f16, f32).
pub fn transpose_bytes(src: &[u8], rows: usize, cols: usize, size: usize) -> Vec<u8> {
    assert_eq!(
        src.len(),
        rows * cols * size,
        "transpose of a misshapen matrix"
    );
    match size {
        2 => {
            let v: Vec<u16> = src
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect();
            transpose(&v, rows, cols)
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect()
        }
        4 => {
            let v: Vec<u32> = src
                .chunks_exact(4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            transpose(&v, rows, cols)
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect()
        }
        _ => panic!("transpose of {size}-byte elements"),
    }
}

/// The transpose of a row-major `[rows, cols]` matrix, in 32 × 32 blocks so that
/// both sides stay in cache.
fn transpose<T: Copy + Default>(src: &[T], rows: usize, cols: usize) -> Vec<T> {
    const B: usize = 32;
    let mut out = vec![T::default(); src.len()];
    for i0 in (0..rows).step_by(B) {
        let i1 = (i0 + B).min(rows);
        for j0 in (0..cols).step_by(B) {
            for j in j0..(j0 + B).min(cols) {
                let dst = &mut out[j * rows + i0..j * rows + i1];
                for (d, i) in dst.iter_mut().zip(i0..i1) {
                    *d = src[i * cols + j];
                }
            }
        }
    }
    out
}

/// A linear weight the default rule would take but the rank excludes.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Skipped {
    pub name: String,
    pub shape: [usize; 2],
    pub reason: String,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Plan {
    pub targets: Vec<Target>,
    pub skipped: Vec<Skipped>,
}

/// A tensor's dtype and shape, as a lookup by name gives them.
pub type Lookup<'a> = &'a dyn Fn(&str) -> Option<(Dtype, &'a [usize])>;

/// A 2-D float weight `P.weight` as a [`Slot::Whole`] target.
fn whole(name: &str, dtype: Dtype, shape: &[usize]) -> Option<Target> {
    let dtype = FloatDtype::from_safetensors(dtype).filter(|_| shape.len() == 2)?;
    let module = name.strip_suffix(".weight").unwrap_or(name);
    Some(Target {
        name: name.to_string(),
        module: module.to_string(),
        tensor: name.to_string(),
        slot: Slot::Whole,
        shape: [shape[0], shape[1]],
        dtype,
        kind: module_kind(module),
        pattern: fold_indices(module),
    })
}

/// Every expert of the fused expert tensor `name` as a target. The orientation is
/// transformers' (`Transpose(1, 2, check_dims=True)` at load): a stored shape equal
/// to the parameter's `[E, out, in]` is taken as it is, any other is transposed; the
/// hidden size that tells them apart is the block's router's second dimension.
pub fn experts_of(
    name: &str,
    dtype: Dtype,
    shape: &[usize],
    get: Lookup,
) -> Result<Vec<Target>, String> {
    let fx = crate::model::family::fused_experts(name)
        .ok_or_else(|| format!("`{name}` is not a fused expert tensor of a known family"))?;
    let dt = FloatDtype::from_safetensors(dtype)
        .filter(|_| shape.len() == 3)
        .ok_or_else(|| {
            format!(
                "`{name}` is {shape:?} {}, not a 3-D float tensor [experts, ·, ·]",
                crate::io::dtype::dtype_name(dtype)
            )
        })?;
    let router = format!("{}{}", &name[..name.len() - fx.suffix.len()], fx.router);
    let hidden = match get(&router) {
        Some((_, [e, h])) if *e == shape[0] => *h,
        Some((_, s)) => {
            return Err(format!(
                "the router `{router}` is {s:?}, not [{}, hidden] as the experts of `{name}` need",
                shape[0]
            ))
        }
        None => {
            return Err(format!(
                "`{name}` has no router `{router}` to tell its hidden size, so its orientation is unknown"
            ))
        }
    };
    let (a, b) = (shape[1], shape[2]);
    use crate::model::family::Side;
    let (as_is, transposed) = match fx.hidden {
        Side::In => (b == hidden, a == hidden),
        Side::Out => (a == hidden, b == hidden),
    };
    let (shape2, transposed) = match (as_is, transposed) {
        (true, _) => ([a, b], false),
        (false, true) => ([b, a], true),
        _ => {
            return Err(format!(
                "`{name}` is {shape:?}, but neither of its last two dimensions is the hidden size {hidden} of `{router}`"
            ))
        }
    };
    Ok((0..shape[0])
        .map(|index| {
            let module = format!("{name}.{index}");
            Target {
                name: module.clone(),
                kind: module_kind(&module),
                pattern: fold_indices(&module),
                module,
                tensor: name.to_string(),
                slot: Slot::Expert {
                    index,
                    experts: shape[0],
                    transposed,
                },
                shape: shape2,
                dtype: dt,
            }
        })
        .collect())
}

/// Locates `module`, a target of an adapter (`target_modules`), among a checkpoint's
/// tensors: the weight `module.weight`, or expert `e` of the fused tensor `X` for
/// `module = X.e`. `Err` says why it is not a target there.
pub fn locate(module: &str, get: Lookup) -> Result<Target, String> {
    let weight = format!("{module}.weight");
    if let Some((dtype, shape)) = get(&weight) {
        return whole(&weight, dtype, shape).ok_or_else(|| {
            format!(
                "target `{module}` is {shape:?} {}, not a 2-D float weight",
                crate::io::dtype::dtype_name(dtype)
            )
        });
    }
    if let Some((tensor, index)) = module.rsplit_once('.') {
        if let (Ok(index), Some((dtype, shape))) = (index.parse::<usize>(), get(tensor)) {
            if crate::model::family::fused_experts(tensor).is_some() {
                let mut all = experts_of(tensor, dtype, shape, get)?;
                return if index < all.len() {
                    Ok(all.swap_remove(index))
                } else {
                    Err(format!(
                        "target `{module}`: `{tensor}` has {} experts",
                        all.len()
                    ))
                };
            }
        }
    }
    Err(format!(
        "target `{module}` of adapter_config.json is not a weight of the base model"
    ))
}

/// One unit of a streaming pass over a checkpoint: a whole tensor, or the elements of
/// a fused tensor that one expert occupies.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Piece {
    /// Index into `Checkpoint::tensors`.
    pub tensor: usize,
    /// Byte range within the tensor's data.
    pub bytes: Range<usize>,
    /// Index into [`Plan::targets`].
    pub target: Option<usize>,
}

impl Piece {
    /// The piece's elements within tensor `t` (the one it was made from).
    pub fn elements(&self, t: &crate::io::checkpoint::TensorInfo) -> Range<usize> {
        let size = crate::io::dtype::dtype_bytes(t.dtype).unwrap_or(1).max(1);
        self.bytes.start / size..self.bytes.end / size
    }
}

fn compile(patterns: &[String]) -> Result<Vec<Regex>> {
    patterns
        .iter()
        .map(|p| {
            Regex::new(p).map_err(|source| Error::Regex {
                pattern: p.clone(),
                source,
            })
        })
        .collect()
}

/// Whether PEFT's `all-linear` rule takes this tensor (before the rank check).
pub fn is_linear_weight(t: &TensorMeta) -> bool {
    let Some(module) = t.name.strip_suffix(".weight") else {
        return false;
    };
    t.shape.len() == 2
        && FloatDtype::from_safetensors(t.dtype).is_some()
        && !module.contains("embed")
        && !module.split('.').any(|c| c == "lm_head")
}

/// Whether this 2-D weight belongs to a module that a known family marks as not an
/// `nn.Linear` (`not_linear` of its family file: the MoE routers `….mlp.gate`, in
/// transformers 5.x a `Qwen3VLMoeTextTopKRouter`). PEFT's `all-linear` does not select
/// them and a LoRA on them does not load, so the plan leaves them out unless
/// [`TargetRule::include_routers`] (`--include-routers`).
pub fn is_moe_router(t: &TensorMeta) -> bool {
    t.name
        .strip_suffix(".weight")
        .is_some_and(crate::model::family::is_not_linear)
}

impl Plan {
    /// Resolves `rule` against `tensors` (in storage order; the plan keeps that order).
    pub fn resolve<'a>(
        tensors: impl IntoIterator<Item = &'a TensorMeta>,
        rule: &TargetRule,
    ) -> Result<Plan> {
        let include = compile(&rule.include)?;
        let exclude = compile(&rule.exclude)?;
        let tensors: Vec<&TensorMeta> = tensors.into_iter().collect();
        let by_name: HashMap<&str, &TensorMeta> =
            tensors.iter().map(|t| (t.name.as_str(), *t)).collect();
        let get = |n: &str| by_name.get(n).map(|t| (t.dtype, t.shape.as_slice()));
        let mut plan = Plan::default();
        for t in tensors {
            let candidates =
                if rule.moe_experts && crate::model::family::fused_experts(&t.name).is_some() {
                    experts_of(&t.name, t.dtype, &t.shape, &get).map_err(Error::Usage)?
                } else if is_linear_weight(t) && (rule.include_routers || !is_moe_router(t)) {
                    whole(&t.name, t.dtype, &t.shape).into_iter().collect()
                } else {
                    continue;
                };
            for c in candidates {
                plan.take(c, rule, &include, &exclude)?;
            }
        }
        Ok(plan)
    }

    /// Adds `t` unless the filters leave it out or the rank skips it.
    fn take(
        &mut self,
        t: Target,
        rule: &TargetRule,
        include: &[Regex],
        exclude: &[Regex],
    ) -> Result<()> {
        let module = t.module.as_str();
        {
            if !include.is_empty() && !include.iter().any(|r| r.is_match(module)) {
                return Ok(());
            }
            if exclude.iter().any(|r| r.is_match(module)) {
                return Ok(());
            }
            let shape = t.shape;
            if shape[0].min(shape[1]) < rule.rank {
                let reason = format!(
                    "min(out, in) = {} < rank {}",
                    shape[0].min(shape[1]),
                    rule.rank
                );
                if !include.is_empty() {
                    return Err(Error::Usage(format!(
                        "`--target` selects `{}` of shape [{}, {}], but {reason}",
                        t.name, shape[0], shape[1]
                    )));
                }
                self.skipped.push(Skipped {
                    name: t.name.clone(),
                    shape,
                    reason,
                });
                return Ok(());
            }
        }
        self.targets.push(t);
        Ok(())
    }

    pub fn get(&self, name: &str) -> Option<&Target> {
        self.targets.iter().find(|t| t.name == name)
    }

    /// Elements of the largest target (0 without targets): what a worker's decode
    /// buffer is sized to once ([`crate::gse::init::compute`]).
    pub fn largest_target(&self) -> usize {
        self.targets
            .iter()
            .map(|t| t.shape[0] * t.shape[1])
            .max()
            .unwrap_or(0)
    }

    /// The targets of each tensor (an expert tensor's in expert order).
    pub fn by_tensor(&self) -> HashMap<&str, Vec<usize>> {
        let mut out: HashMap<&str, Vec<usize>> = HashMap::new();
        for (i, t) in self.targets.iter().enumerate() {
            out.entry(t.tensor.as_str()).or_default().push(i);
        }
        out
    }

    /// The pieces of `tensors` (in the order given, with their indices): a tensor
    /// without targets or with a whole one is one piece; a fused tensor with expert
    /// targets is one piece per expert, an expert that is no target with none.
    pub fn pieces<'a>(
        &self,
        tensors: impl IntoIterator<Item = (usize, &'a crate::io::checkpoint::TensorInfo)>,
    ) -> Vec<Piece> {
        let by_tensor = self.by_tensor();
        let mut out = Vec::new();
        for (i, t) in tensors {
            let len = t.range.len();
            match by_tensor.get(t.name.as_str()) {
                None => out.push(Piece {
                    tensor: i,
                    bytes: 0..len,
                    target: None,
                }),
                Some(ts) => match self.targets[ts[0]].slot {
                    Slot::Whole => out.push(Piece {
                        tensor: i,
                        bytes: 0..len,
                        target: Some(ts[0]),
                    }),
                    Slot::Expert { experts, .. } => {
                        let mut of: Vec<Option<usize>> = vec![None; experts];
                        for &k in ts {
                            if let Slot::Expert { index, .. } = self.targets[k].slot {
                                of[index] = Some(k);
                            }
                        }
                        let step = len / experts.max(1);
                        out.extend(of.into_iter().enumerate().map(|(e, target)| Piece {
                            tensor: i,
                            bytes: e * step..(e + 1) * step,
                            target,
                        }));
                    }
                },
            }
        }
        out
    }
}

pub use super::family::{fold_indices, module_kind};

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::Dtype;

    fn t(name: &str, shape: &[usize]) -> TensorMeta {
        TensorMeta {
            name: name.into(),
            dtype: Dtype::BF16,
            shape: shape.to_vec(),
        }
    }

    #[test]
    fn expert_orientation_follows_transformers() {
        // transformers holds gate_up_proj [E, 2I, H] and down_proj [E, H, I] and keeps
        // a stored shape equal to that, transposing any other (H = 8, I = 3, E = 4).
        let router = [4usize, 8];
        let get = |n: &str| (n == "b.mlp.gate.weight").then_some((Dtype::BF16, &router[..]));
        let slot = |name: &str, shape: &[usize]| {
            experts_of(name, Dtype::BF16, shape, &get).map(|v| (v[1].shape, v[1].slot, v.len()))
        };
        let ex = |transposed| Slot::Expert {
            index: 1,
            experts: 4,
            transposed,
        };
        let gu = "b.mlp.experts.gate_up_proj";
        let down = "b.mlp.experts.down_proj";
        assert_eq!(slot(gu, &[4, 8, 6]), Ok(([6, 8], ex(true), 4)));
        assert_eq!(slot(gu, &[4, 6, 8]), Ok(([6, 8], ex(false), 4)));
        assert_eq!(slot(gu, &[4, 8, 8]), Ok(([8, 8], ex(false), 4)));
        assert_eq!(slot(down, &[4, 3, 8]), Ok(([8, 3], ex(true), 4)));
        assert_eq!(slot(down, &[4, 8, 3]), Ok(([8, 3], ex(false), 4)));
        assert!(slot(down, &[4, 3, 5])
            .unwrap_err()
            .contains("hidden size 8"));
        assert!(slot(down, &[5, 3, 8]).unwrap_err().contains("router"));
        assert!(
            experts_of("c.mlp.experts.down_proj", Dtype::BF16, &[4, 3, 8], &get)
                .unwrap_err()
                .contains("no router")
        );
        // The elements of expert 1 of [4, 3, 8]: 24..48.
        let t = &experts_of(down, Dtype::BF16, &[4, 3, 8], &get).unwrap()[1];
        assert_eq!(t.elements(), 24..48);
        assert_eq!(t.module, "b.mlp.experts.down_proj.1");
        assert_eq!(t.kind, "b.mlp.experts.down_proj");
    }

    #[test]
    fn transposes_by_hand() {
        // [2, 3] of u16 1..=6 → [3, 2]: rows (1 4), (2 5), (3 6).
        let src: Vec<u8> = (1u16..=6).flat_map(|x| x.to_le_bytes()).collect();
        let want: Vec<u8> = [1u16, 4, 2, 5, 3, 6]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        assert_eq!(transpose_bytes(&src, 2, 3, 2), want);
        // f32-sized elements across more than one 32 × 32 block, there and back.
        let (r, c) = (37usize, 70usize);
        let src: Vec<u8> = (0..(r * c) as u32).flat_map(|x| x.to_le_bytes()).collect();
        let t = transpose_bytes(&src, r, c, 4);
        let at = |b: &[u8], k: usize| u32::from_le_bytes(b[4 * k..4 * k + 4].try_into().unwrap());
        assert_eq!(at(&t, 5 * r + 3), (3 * c + 5) as u32);
        assert_eq!(transpose_bytes(&t, c, r, 4), src);
    }

    #[test]
    fn kinds() {
        assert_eq!(
            module_kind("model.language_model.layers.3.mlp.down_proj"),
            "text.mlp.down_proj"
        );
        assert_eq!(
            module_kind("model.visual.blocks.0.attn.qkv"),
            "vision.attn.qkv"
        );
        assert_eq!(
            module_kind("model.visual.deepstack_merger_list.2.linear_fc2"),
            "vision.deepstack.linear_fc2"
        );
        assert_eq!(
            module_kind("model.visual.merger.linear_fc1"),
            "vision.merger.linear_fc1"
        );
        assert_eq!(module_kind("encoder.layer.4.dense"), "encoder.layer.dense");
    }

    #[test]
    fn default_rule_and_filters() {
        let ts = vec![
            t("model.language_model.embed_tokens.weight", &[100, 32]),
            t(
                "model.language_model.layers.0.mlp.up_proj.weight",
                &[64, 32],
            ),
            t("model.language_model.layers.0.mlp.up_proj.bias", &[64]),
            t(
                "model.language_model.layers.0.self_attn.k_proj.weight",
                &[8, 32],
            ),
            t("model.visual.patch_embed.proj.weight", &[32, 3, 2, 4, 4]),
            t("lm_head.weight", &[100, 32]),
            TensorMeta {
                name: "x.weight".into(),
                dtype: Dtype::I8,
                shape: vec![64, 64],
            },
        ];
        let rule = TargetRule {
            rank: 16,
            ..Default::default()
        };
        let p = Plan::resolve(&ts, &rule).unwrap();
        assert_eq!(p.targets.len(), 1);
        assert_eq!(p.targets[0].shape, [64, 32]);
        assert_eq!(p.skipped.len(), 1);
        let narrowed = Plan::resolve(
            &ts,
            &TargetRule {
                rank: 16,
                exclude: vec!["mlp".into()],
                ..Default::default()
            },
        )
        .unwrap();
        assert!(narrowed.targets.is_empty());
        // An explicit --target whose shape is below the rank is an error, not a skip.
        let err = Plan::resolve(
            &ts,
            &TargetRule {
                rank: 16,
                include: vec!["k_proj".into()],
                ..Default::default()
            },
        );
        assert!(err.is_err());
        assert!(Plan::resolve(
            &ts,
            &TargetRule {
                rank: 16,
                include: vec!["(".into()],
                ..Default::default()
            }
        )
        .is_err());
    }
}
