//! Storage dtypes and their conversion to compute precision.
//!
//! Storage dtype is not compute dtype: BF16, F16 and F32 tensors are decoded into
//! f32 buffers (with `half`) when a computation needs them, accumulations run in f32
//! or f64, and results are rounded **once** (round-to-nearest-even) when written.
//! Every other safetensors dtype is carried through byte for byte and never targeted.
//! Decoding works on little-endian byte chunks, so it has no alignment requirement on
//! the memory-mapped input.

use std::mem::MaybeUninit;

use crate::util::simd::dispatch;
use half::{bf16, f16};
use safetensors::Dtype;

/// A floating-point storage dtype that gse can compute with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FloatDtype {
    F32,
    F16,
    Bf16,
}

impl FloatDtype {
    pub fn from_safetensors(dtype: Dtype) -> Option<Self> {
        match dtype {
            Dtype::F32 => Some(FloatDtype::F32),
            Dtype::F16 => Some(FloatDtype::F16),
            Dtype::BF16 => Some(FloatDtype::Bf16),
            _ => None,
        }
    }

    pub fn to_safetensors(self) -> Dtype {
        match self {
            FloatDtype::F32 => Dtype::F32,
            FloatDtype::F16 => Dtype::F16,
            FloatDtype::Bf16 => Dtype::BF16,
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "float32" => Some(FloatDtype::F32),
            "f16" | "float16" => Some(FloatDtype::F16),
            "bf16" | "bfloat16" => Some(FloatDtype::Bf16),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            FloatDtype::F32 => "f32",
            FloatDtype::F16 => "f16",
            FloatDtype::Bf16 => "bf16",
        }
    }

    pub fn size(self) -> usize {
        match self {
            FloatDtype::F32 => 4,
            FloatDtype::F16 | FloatDtype::Bf16 => 2,
        }
    }

    /// The largest finite value: f32 and bf16 ≈ 3.4e38, f16 65504.
    pub fn max_finite(self) -> f64 {
        match self {
            FloatDtype::F32 => f64::from(f32::MAX),
            FloatDtype::F16 => f64::from(half::f16::MAX),
            FloatDtype::Bf16 => f64::from(half::bf16::MAX),
        }
    }

    /// Unit roundoff u = 2^-p (half an ulp of 1): 2^-24, 2^-11, 2^-8.
    pub fn unit_roundoff(self) -> f64 {
        match self {
            FloatDtype::F32 => 2f64.powi(-24),
            FloatDtype::F16 => 2f64.powi(-11),
            FloatDtype::Bf16 => 2f64.powi(-8),
        }
    }

    /// Decodes little-endian `bytes` into `out` (`out.len()` elements).
    pub fn decode_into(self, bytes: &[u8], out: &mut [f32]) {
        // SAFETY: `[f32]` and `[MaybeUninit<f32>]` have the same layout, and
        // `decode_uninit` only stores initialized values, so `out` stays initialized.
        let out = unsafe { &mut *(out as *mut [f32] as *mut [MaybeUninit<f32>]) };
        self.decode_uninit(bytes, out);
    }

    /// Decodes little-endian `bytes` into a new vector.
    ///
    /// Decoded into uninitialized capacity rather than a zeroed vector: an allocator
    /// that reuses freed memory would otherwise clear a tensor-sized buffer only for it
    /// to be overwritten.
    pub fn decode(self, bytes: &[u8]) -> Vec<f32> {
        let mut out = Vec::new();
        self.decode_to(bytes, &mut out);
        out
    }

    /// Decodes little-endian `bytes` into `out`, replacing its contents and reusing its
    /// capacity (a worker that decodes tensor after tensor into one buffer faults its
    /// pages in once, not once per tensor).
    pub fn decode_to(self, bytes: &[u8], out: &mut Vec<f32>) {
        let n = bytes.len() / self.size();
        out.clear();
        out.reserve(n);
        self.decode_uninit(bytes, &mut out.spare_capacity_mut()[..n]);
        // SAFETY: `decode_uninit` has written all `n` elements.
        unsafe { out.set_len(n) };
    }

    /// Writes every element of `out` (`out.len()` of them) from `bytes`.
    fn decode_uninit(self, bytes: &[u8], out: &mut [MaybeUninit<f32>]) {
        assert_eq!(
            bytes.len(),
            out.len() * self.size(),
            "decode length mismatch"
        );
        dispatch(
            #[inline(always)]
            || match self {
                FloatDtype::F32 => {
                    for (o, c) in out.iter_mut().zip(bytes.chunks_exact(4)) {
                        o.write(f32::from_le_bytes([c[0], c[1], c[2], c[3]]));
                    }
                }
                FloatDtype::F16 => {
                    for (o, c) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                        o.write(f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32());
                    }
                }
                FloatDtype::Bf16 => {
                    for (o, c) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                        // bf16 is the top half of an f32: exact widening.
                        o.write(f32::from_bits(
                            (u16::from_le_bytes([c[0], c[1]]) as u32) << 16,
                        ));
                    }
                }
            },
        )
    }

    /// Rounds each value once (nearest-even) to this dtype and appends its little-endian bytes.
    pub fn encode_into(self, values: &[f32], out: &mut Vec<u8>) {
        dispatch(
            #[inline(always)]
            || match self {
                FloatDtype::F32 => append_each(out, values, |v| v.to_le_bytes()),
                FloatDtype::F16 => {
                    append_each(out, values, |v| f16::from_f32(v).to_bits().to_le_bytes())
                }
                FloatDtype::Bf16 => append_each(out, values, |v| bf16_bits(v).to_le_bytes()),
            },
        )
    }

    pub fn encode(self, values: &[f32]) -> Vec<u8> {
        let mut out = Vec::new();
        self.encode_into(values, &mut out);
        out
    }

    /// Rounds each f64 once (nearest-even, directly from f64) and appends the bytes.
    pub fn encode_f64_into(self, values: &[f64], out: &mut Vec<u8>) {
        dispatch(
            #[inline(always)]
            || match self {
                FloatDtype::F32 => append_each(out, values, |v| (v as f32).to_le_bytes()),
                FloatDtype::F16 => append_each(out, values, |v| {
                    f16::from_f32(f64_to_f32_odd(v)).to_bits().to_le_bytes()
                }),
                FloatDtype::Bf16 => {
                    append_each(out, values, |v| bf16_bits(f64_to_f32_odd(v)).to_le_bytes())
                }
            },
        )
    }

    /// The first element of little-endian `bytes` of this dtype that is infinite or
    /// NaN (all exponent bits set), if any: a check of encoded values without
    /// decoding them.
    pub fn first_non_finite(self, bytes: &[u8]) -> Option<usize> {
        let (size, exp) = match self {
            FloatDtype::F32 => (4, 0x7F80_0000u32),
            FloatDtype::F16 => (2, 0x7C00),
            FloatDtype::Bf16 => (2, 0x7F80),
        };
        let bits = |c: &[u8]| -> u32 {
            if size == 4 {
                u32::from_le_bytes([c[0], c[1], c[2], c[3]])
            } else {
                u16::from_le_bytes([c[0], c[1]]) as u32
            }
        };
        // The element size a constant in each arm, so the fold vectorizes.
        let any = dispatch(
            #[inline(always)]
            || match size {
                4 => bytes
                    .chunks_exact(4)
                    .fold(false, |a, c| a | (bits(c) & exp == exp)),
                _ => bytes
                    .chunks_exact(2)
                    .fold(false, |a, c| a | (bits(c) & exp == exp)),
            },
        );
        if !any {
            return None;
        }
        bytes.chunks_exact(size).position(|c| bits(c) & exp == exp)
    }

    /// Rounds an f64 once to this dtype (via f64 → dtype directly, no double rounding
    /// through f32 for the 16-bit types) and returns the stored value as f32.
    pub fn round_f64(self, x: f64) -> f32 {
        match self {
            FloatDtype::F32 => x as f32,
            FloatDtype::F16 => f16::from_f32(f64_to_f32_odd(x)).to_f32(),
            FloatDtype::Bf16 => bf16::from_f32(f64_to_f32_odd(x)).to_f32(),
        }
    }

    /// The spacing of representable values at |x| (ulp), for the error bounds of verify.
    pub fn ulp(self, x: f32) -> f64 {
        let x = x.abs();
        match self {
            FloatDtype::F32 => {
                let next = f32::from_bits(x.to_bits() + 1);
                (next as f64) - (x as f64)
            }
            FloatDtype::F16 => {
                let h = f16::from_f32(x);
                let next = f16::from_bits(h.to_bits() + 1);
                next.to_f64() - h.to_f64()
            }
            FloatDtype::Bf16 => {
                let h = bf16::from_f32(x);
                let next = bf16::from_bits(h.to_bits() + 1);
                next.to_f64() - h.to_f64()
            }
        }
    }
}

impl std::fmt::Display for FloatDtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// f64 → f32 rounded to odd: truncate toward zero, and set the last bit when the
/// conversion was inexact. Rounding that result to nearest-even in a format with at
/// least two fewer significand bits (bf16: 8, f16: 11, against f32's 24) equals a
/// single correct rounding of the f64 (Boldo & Melquiond, "Emulation of FMA and
/// correctly rounded sums: proved algorithms using rounding to odd", 2008). `half`'s
/// own f64 → bf16 conversion truncates the low 32 bits first, which can misround
/// values just above a tie, so gse does not use it.
#[inline(always)]
pub fn f64_to_f32_odd(x: f64) -> f32 {
    let t = x as f32; // nearest-even
    let back = t as f64;
    // Inexact: step to the neighbour toward zero if nearest-even rounded away from
    // zero (magnitude down by one ulp; sign bit untouched, t ≠ 0 then), and make the
    // last bit 1. Written as a select so that slices of it vectorize.
    let inexact = x.is_finite() & (back != x);
    let away = back.abs() > x.abs();
    let odd = t.to_bits().wrapping_sub(away as u32) | 1;
    f32::from_bits(if inexact { odd } else { t.to_bits() })
}

/// bf16 bits of an f32, nearest-even, exactly as `half::bf16::from_f32` (a NaN keeps
/// its sign and top mantissa bits and is made quiet), written without branches.
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let rne = (b.wrapping_add(0x7FFF + ((b >> 16) & 1)) >> 16) as u16;
    let nan = ((b >> 16) | 0x40) as u16;
    if b & 0x7FFF_FFFF > 0x7F80_0000 {
        nan
    } else {
        rne
    }
}

/// Appends the `N` bytes `f` gives for each value to `out`, written in place rather
/// than into cleared space (a tensor-sized output would be written twice).
#[inline(always)]
fn append_each<T: Copy, const N: usize>(out: &mut Vec<u8>, values: &[T], f: impl Fn(T) -> [u8; N]) {
    let len = values.len() * N;
    out.reserve(len);
    let start = out.len();
    for (d, v) in out.spare_capacity_mut()[..len]
        .chunks_exact_mut(N)
        .zip(values)
    {
        for (o, b) in d.iter_mut().zip(f(*v)) {
            o.write(b);
        }
    }
    // SAFETY: the loop wrote all `len` bytes after `start`: `values.len()` chunks of `N`.
    unsafe { out.set_len(start + len) };
}

/// The lowercase name of any safetensors dtype (`bf16`, `i64`, …) for reports.
pub fn dtype_name(dtype: Dtype) -> String {
    format!("{dtype:?}").to_ascii_lowercase()
}

/// Bytes of one element, for dtypes of a whole number of bytes (None for sub-byte types).
pub fn dtype_bytes(dtype: Dtype) -> Option<usize> {
    let bits = dtype.bitsize();
    bits.is_multiple_of(8).then_some(bits / 8)
}

/// [`FloatDtype::decode_to`] of finite bytes in one read of them, as they arrive in
/// pieces (read from a file, or slices of a map): `n` elements decoded into `out` (its
/// contents replaced, its capacity reused) [`FiniteDecode::CHUNK_ELEMENTS`] at a time
/// (small enough to stay in the core's cache), each chunk checked
/// ([`FloatDtype::first_non_finite`]), handed to `feed` (a hash of the bytes, say),
/// decoded, and its values handed to `decoded` (a sum of their squares, say) while they
/// are in cache. `out` is empty until [`FiniteDecode::finish`], and stays so after an
/// error (the index of the first non-finite element; `feed` and `decoded` have then seen
/// the chunks before it).
pub struct FiniteDecode<'a> {
    dt: FloatDtype,
    out: &'a mut Vec<f32>,
    n: usize,
    done: usize,
}

impl<'a> FiniteDecode<'a> {
    /// Elements per step: 128 KiB of bf16, small enough to stay in the core's cache
    /// while it is checked, hashed and decoded.
    pub const CHUNK_ELEMENTS: usize = 1 << 16;

    /// A decode of `n` elements into `out` (cleared). An `out` too small for them is
    /// replaced by one of exactly `n`, the old one freed first: growing it in place
    /// copied its whole old capacity into fresh pages and doubled it (a worker's
    /// reused W0 buffer, docs/PERFORMANCE.md).
    pub fn new(dt: FloatDtype, n: usize, out: &'a mut Vec<f32>) -> Self {
        out.clear();
        if out.capacity() < n {
            *out = Vec::new();
            out.reserve_exact(n);
        }
        FiniteDecode {
            dt,
            out,
            n,
            done: 0,
        }
    }

    /// The next `bytes` (whole elements, at most the `n` announced in all): the index
    /// of the first non-finite element (counted from the first piece) is the error.
    ///
    /// # Panics
    /// If `bytes` is not whole elements or goes beyond the `n` elements.
    pub fn push(
        &mut self,
        bytes: &[u8],
        feed: &mut impl FnMut(&[u8]),
        decoded: &mut impl FnMut(&[f32]),
    ) -> Result<(), usize> {
        let size = self.dt.size();
        assert!(
            bytes.len().is_multiple_of(size) && self.done + bytes.len() / size <= self.n,
            "FiniteDecode: {} bytes after {} of {} elements",
            bytes.len(),
            self.done,
            self.n
        );
        let spare = &mut self.out.spare_capacity_mut()[self.done..self.n];
        for (b, o) in bytes
            .chunks(Self::CHUNK_ELEMENTS * size)
            .zip(spare.chunks_mut(Self::CHUNK_ELEMENTS))
        {
            let o = &mut o[..b.len() / size];
            if let Some(j) = self.dt.first_non_finite(b) {
                return Err(self.done + j);
            }
            feed(b);
            self.dt.decode_uninit(b, o);
            // SAFETY: `decode_uninit` has written every element of `o`.
            decoded(unsafe { &*(o as *const [MaybeUninit<f32>] as *const [f32]) });
            self.done += o.len();
        }
        Ok(())
    }

    /// Ends the decode: `out` holds the `n` elements.
    ///
    /// # Panics
    /// If fewer than the `n` elements announced were pushed.
    pub fn finish(self) {
        assert_eq!(self.done, self.n, "FiniteDecode: elements missing");
        // SAFETY: the spare capacity's first `n` elements were written in order by
        // `push` (each call after the last's).
        unsafe { self.out.set_len(self.n) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `bytes` through [`FiniteDecode`] in pieces of `piece` elements.
    fn decode_in_pieces(
        dt: FloatDtype,
        bytes: &[u8],
        piece: usize,
        out: &mut Vec<f32>,
        mut feed: impl FnMut(&[u8]),
        mut decoded: impl FnMut(&[f32]),
    ) -> Result<(), usize> {
        let mut d = FiniteDecode::new(dt, bytes.len() / dt.size(), out);
        for b in bytes.chunks(piece * dt.size()) {
            d.push(b, &mut feed, &mut decoded)?;
        }
        d.finish();
        Ok(())
    }

    #[test]
    fn finite_decode_reads_once_in_chunks_and_stops_at_the_first_non_finite() {
        // 70 000 bf16 elements: more than one chunk (2¹⁶ elements). The values are
        // k/64 − 512 for k < 2¹⁶, exact in bf16 only where representable, so the
        // reference is the element-wise bf16 → f32 conversion done here by shifting.
        let n = 70_000usize;
        let bits: Vec<u16> = (0..n)
            .map(|k| half::bf16::from_f32(k as f32 / 64.0 - 512.0).to_bits())
            .collect();
        let bytes: Vec<u8> = bits.iter().flat_map(|b| b.to_le_bytes()).collect();
        let want: Vec<u32> = bits.iter().map(|&b| u32::from(b) << 16).collect();
        // One piece (split into two chunks inside), and pieces of 3000 elements (24).
        for (piece, chunks) in [(n, 2), (3000, 24)] {
            let (mut fed, mut seen) = (Vec::new(), Vec::new());
            let mut out = vec![1.0f32; 3];
            decode_in_pieces(
                FloatDtype::Bf16,
                &bytes,
                piece,
                &mut out,
                |c| fed.extend_from_slice(c),
                |v| seen.push(v.to_vec()),
            )
            .unwrap();
            assert_eq!(fed, bytes, "every byte fed once, in order");
            let got: Vec<u32> = out.iter().map(|v| v.to_bits()).collect();
            assert_eq!(got, want);
            // Every decoded value handed on once, in order, a chunk at a time.
            assert_eq!(seen.len(), chunks, "pieces of {piece}");
            let handed: Vec<u32> = seen.concat().iter().map(|v| v.to_bits()).collect();
            assert_eq!(handed, want);
        }
        // A NaN in the second chunk (element 65 540) and an infinity after it: the
        // first is reported, counted from the first piece; the chunks before it were
        // fed, nothing is decoded.
        let mut bad = bytes.clone();
        bad[65_540 * 2..][..2].copy_from_slice(&0x7FC0u16.to_le_bytes());
        bad[69_000 * 2..][..2].copy_from_slice(&0x7F80u16.to_le_bytes());
        let mut out = Vec::new();
        for (piece, fed_before) in [(n, 1 << 16), (3000, 63_000)] {
            let mut fed = Vec::new();
            let err = decode_in_pieces(
                FloatDtype::Bf16,
                &bad,
                piece,
                &mut out,
                |c| fed.extend_from_slice(c),
                |_| (),
            );
            assert_eq!(err, Err(65_540));
            assert!(out.is_empty());
            assert_eq!(fed, &bytes[..fed_before * 2]);
        }
        // f32: the element size is taken into account in the chunking and the index.
        let f: Vec<u8> = (0..n)
            .flat_map(|k| if k == 66_001 { f32::INFINITY } else { k as f32 }.to_le_bytes())
            .collect();
        assert_eq!(
            decode_in_pieces(FloatDtype::F32, &f, n, &mut out, |_| (), |_| ()),
            Err(66_001)
        );
    }

    #[test]
    fn round_to_odd_picks_the_odd_neighbour() {
        // Reference: x itself when it is an f32; else, of the two f32 values around x
        // (the nearest-even one and its neighbour on x's other side), the one whose
        // last bit is 1.
        let next = |t: f32, up: bool| {
            let b = t.to_bits();
            // One ulp in the direction of `up` on the real line.
            let toward_zero = (t > 0.0) != up;
            f32::from_bits(if t == 0.0 {
                1 | if up { 0 } else { 1 << 31 }
            } else if toward_zero {
                b - 1
            } else {
                b + 1
            })
        };
        let reference = |x: f64| -> f32 {
            let t = x as f32;
            if !x.is_finite() || t as f64 == x {
                return t;
            }
            let other = next(t, (t as f64) < x);
            if t.to_bits() & 1 == 1 {
                t
            } else {
                other
            }
        };
        let mut r = crate::util::rng::Rng::new(7);
        let mut xs: Vec<f64> = vec![
            0.0,
            -0.0,
            1.0,
            -1.5,
            1e-50,
            -1e-50,
            3.4e38,
            3.5e38,
            f64::MAX,
            f64::MIN_POSITIVE,
        ];
        xs.extend((0..200_000).map(|_| r.normal() * 10f64.powi((r.next_u64() % 60) as i32 - 30)));
        for x in xs {
            assert_eq!(
                super::f64_to_f32_odd(x).to_bits(),
                reference(x).to_bits(),
                "{x:e}"
            );
        }
    }

    #[test]
    fn bf16_bits_is_half_s_rounding() {
        // Every bf16 upper half with the lower halves that decide a rounding (exact,
        // just below/at/above the midpoint, odd and even, the largest), and NaNs and
        // infinities among them: against the half crate's conversion.
        for hi in 0u32..=0xFFFF {
            for lo in [0u32, 1, 0x7FFF, 0x8000, 0x8001, 0xC000, 0xFFFF, 0x1234] {
                let x = f32::from_bits(hi << 16 | lo);
                assert_eq!(
                    super::bf16_bits(x),
                    half::bf16::from_f32(x).to_bits(),
                    "{:#010x}",
                    x.to_bits()
                );
            }
        }
    }

    #[test]
    fn bf16_round_trip_and_rounding() {
        // 1 + 2^-8 lies exactly between bf16 neighbours 1 and 1 + 2^-7: ties to even gives 1.
        let x = 1.0f32 + 2f32.powi(-8);
        let b = FloatDtype::Bf16.encode(&[x, 3.0]);
        let back = FloatDtype::Bf16.decode(&b);
        assert_eq!(back, vec![1.0, 3.0]);
        // 1 + 3·2^-9 rounds up to 1 + 2^-7.
        let y = 1.0f32 + 3.0 * 2f32.powi(-9);
        assert_eq!(
            FloatDtype::Bf16.decode(&FloatDtype::Bf16.encode(&[y])),
            vec![1.0 + 2f32.powi(-7)]
        );
    }

    #[test]
    fn f64_to_bf16_is_correctly_rounded_just_above_a_tie() {
        // 1 + 2^-8 is the tie between bf16 1 and 1 + 2^-7; 1 + 2^-8 + 2^-40 is above it
        // by an amount only the low 32 bits of the f64 hold, so the correct rounding is up.
        let x = 1.0 + 2f64.powi(-8) + 2f64.powi(-40);
        assert_eq!(FloatDtype::Bf16.round_f64(x), 1.0 + 2f32.powi(-7));
        // Just below the tie rounds down; the tie itself goes to even (1.0).
        assert_eq!(
            FloatDtype::Bf16.round_f64(1.0 + 2f64.powi(-8) - 2f64.powi(-40)),
            1.0
        );
        assert_eq!(FloatDtype::Bf16.round_f64(1.0 + 2f64.powi(-8)), 1.0);
        assert_eq!(
            FloatDtype::Bf16.round_f64(-(1.0 + 2f64.powi(-8) + 2f64.powi(-40))),
            -(1.0 + 2f32.powi(-7))
        );
        // f16: tie between 1 and 1 + 2^-10 is 1 + 2^-11.
        assert_eq!(
            FloatDtype::F16.round_f64(1.0 + 2f64.powi(-11) + 2f64.powi(-45)),
            1.0 + 2f32.powi(-10)
        );
        let mut b = Vec::new();
        FloatDtype::Bf16.encode_f64_into(&[x], &mut b);
        assert_eq!(FloatDtype::Bf16.decode(&b), vec![1.0 + 2f32.powi(-7)]);
    }

    #[test]
    fn ulp_values() {
        // ulp(1) = 2^-23, 2^-10, 2^-7 for f32, f16, bf16.
        assert_eq!(FloatDtype::F32.ulp(1.0), 2f64.powi(-23));
        assert_eq!(FloatDtype::F16.ulp(1.0), 2f64.powi(-10));
        assert_eq!(FloatDtype::Bf16.ulp(1.0), 2f64.powi(-7));
    }

    #[test]
    fn f16_decode_matches_bits() {
        // 0x3C00 = 1.0, 0xC000 = -2.0 in IEEE binary16.
        assert_eq!(
            FloatDtype::F16.decode(&[0x00, 0x3C, 0x00, 0xC0]),
            vec![1.0, -2.0]
        );
    }
}
