//! The block products of the SVD: `A·X` and `Aᵀ·Y` for an f32 matrix `A` stored by
//! rows and a narrow block, in f32 (the `b = k + p` columns of a Lanczos pass) or f64
//! (the k columns of the certificate, `A`'s entries exact in f64).
//!
//! faer's GEMM reaches 160–200 GFLOP/s on wide blocks but pays a fixed cost per pass
//! at this width (a 9728×2560 `A·X` took 11.8 ms for 16 columns and 12.5 ms for 24 on
//! an AMD EPYC with AVX-512, docs/PERFORMANCE.md), so the pass was neither memory- nor
//! flop-bound. These kernels keep a tile of outputs in vector registers and stream
//! `A` once per group of at most [`Elem::GROUP`] columns. A group whose columns end in
//! half a vector (the Lanczos block's 24 columns, packed in a 24-column stride) shares
//! that half between two output rows ([`paired`]) instead of padding it: a quarter
//! fewer fused multiply-adds, the same chains. The f32 `Aᵀ·Y` at the AVX-512 level
//! reads `A` along its rows as `A·X` does, a band of 8 rows at a time adding to output
//! rows held in L2 ([`bands`]), where tiles down the columns of `A` waited on memory. The
//! certificate's two f64 products are independent and run in one sweep over `A`
//! ([`both`], in [`fused`]). The f32 kernels ask for the entries of `A` the next tile
//! or band reads ahead of it ([`prefetch_next_rows`]), which the hardware prefetcher
//! fetched late. The blocks come from faer's column-major f64 and go back to it
//! through [`layout`].
//!
//! Every output element is one chain of fused multiply-adds in a fixed order starting
//! from 0: `out[i, j] = fma(a[i, n−1], x[n−1, j], … fma(a[i, 0], x[0, j], 0))` (`k`
//! ascending; `i` ascending for `Aᵀ·Y`; `a` converted exactly to the element type),
//! whatever the tile, the vector width or the [`level`], so the products, and the SVD
//! built on them, are bit-identical at every `--simd` level. Without AVX2 the same
//! fused operation is computed by `mul_add`, one call at a time (correct, slow: a CPU
//! that has AVX2 and FMA keeps them under `--simd baseline`, see [`kernel_level`]).

#[cfg(target_arch = "x86_64")]
use core::arch::x86_64::*;

use std::borrow::Cow;

use crate::util::simd::{detected, level, Level};

mod bands;
mod fused;
mod layout;
mod paired;
#[cfg(test)]
mod tests;

pub(in crate::svd) use fused::both;
pub(in crate::svd) use layout::{block_rows, block_rows_f32, columns_f64};

/// Chain steps per block, per form. `A·X`: 4096 rows of a 24-column f32 `X` (384 KiB)
/// stay in L2 while every tile reads them. `Aᵀ·Y`: a tile reads `R` neighbouring columns
/// of `A` down the block, so 256 rows keep the block's cache lines of `A` in L1 for the
/// next tile, which reads the rest of each line (measured on the 4B's MLP shapes: 256
/// took 7.4–7.7 ms a pass, 2048 19.6 ms, unblocked 29.7 ms; `A·X` within noise of
/// unblocked from 512 up). The `Aᵀ·Y` tiles run at the AVX2 level and in f64; f32 at
/// the AVX-512 level uses [`bands`].
const ROWS_CHAIN_BLOCK: usize = 4096;
const COLS_CHAIN_BLOCK: usize = 256;

/// An element type of the blocks: f32 or f64.
pub(super) trait Elem: Copy + Default + 'static {
    /// Widest column group one sweep over `A` computes; wider blocks take several.
    const GROUP: usize;
    /// What the row stride is a multiple of at the AVX-512 level ([`stride`]): a
    /// vector's lanes, or half of them where [`Elem::special`] takes every group that
    /// ends in half a vector (f32).
    const AVX512_UNIT: usize;
    /// `a·x + c`, fused (`a` converted exactly).
    fn fma(a: f32, x: Self, c: Self) -> Self;
    /// Its AVX-512 and AVX2 vector types.
    #[cfg(target_arch = "x86_64")]
    type Wide: Vector<E = Self>;
    #[cfg(target_arch = "x86_64")]
    type Narrow: Vector<E = Self>;
    /// Runs a group at the AVX-512 level with a kernel of the element type's own
    /// (f32: [`bands::bands`] for `Aᵀ·Y`, [`paired::tiles`] for an `A·X` whose `need`
    /// columns end in half a vector), else returns false.
    ///
    /// # Safety
    /// As [`avx512`]: AVX-512 is supported and the slices hold the group's shapes.
    #[cfg(target_arch = "x86_64")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn special(
        _form: Form,
        _a: &[f32],
        _m: usize,
        _n: usize,
        _x: &[Self],
        _g: Group,
        _need: usize,
        _out: &mut [Self],
    ) -> bool {
        false
    }
}

impl Elem for f32 {
    const GROUP: usize = 32;
    /// Half a vector: the Lanczos block's 24 columns packed, 1.5 cache lines a row,
    /// where a 32-column stride spread them over 2 (every product of a whole run
    /// 10.6–12.5 → 10.1–11.1 worker-s, `A·X` 4096×4096 5.1–5.2 → 4.3–4.7 ms; AMD EPYC
    /// Zen 5, docs/PERFORMANCE.md). The same chains, and bits.
    const AVX512_UNIT: usize = 8;
    #[inline(always)]
    fn fma(a: f32, x: f32, c: f32) -> f32 {
        a.mul_add(x, c)
    }
    #[cfg(target_arch = "x86_64")]
    type Wide = __m512;
    #[cfg(target_arch = "x86_64")]
    type Narrow = __m256;
    #[cfg(target_arch = "x86_64")]
    unsafe fn special(
        form: Form,
        a: &[f32],
        m: usize,
        n: usize,
        x: &[f32],
        g: Group,
        need: usize,
        out: &mut [f32],
    ) -> bool {
        // The needed columns as full vectors and a half (the group's width is a
        // multiple of 8 columns, at most 32, with the needed ones in its last 8: every
        // case below fits in it, and every group ending in half a vector has one).
        match (form, need / 16, need % 16) {
            (Form::Cols, 0, 1..=8) => bands::bands::<0, true>(a, m, n, x, g, out),
            (Form::Cols, 0, _) | (Form::Cols, 1, 0) => bands::bands::<1, false>(a, m, n, x, g, out),
            (Form::Cols, 1, 1..=8) => bands::bands::<1, true>(a, m, n, x, g, out),
            (Form::Cols, _, _) => bands::bands::<2, false>(a, m, n, x, g, out),
            (Form::Rows, 0, 1..=8) => paired::tiles::<0, 8>(a, m, n, x, g, out),
            (Form::Rows, 1, 1..=8) => paired::tiles::<1, 4>(a, m, n, x, g, out),
            (Form::Rows, _, _) => return false,
        }
        true
    }
}

impl Elem for f64 {
    const GROUP: usize = 16;
    const AVX512_UNIT: usize = 8;
    #[inline(always)]
    fn fma(a: f32, x: f64, c: f64) -> f64 {
        f64::from(a).mul_add(x, c)
    }
    #[cfg(target_arch = "x86_64")]
    type Wide = __m512d;
    #[cfg(target_arch = "x86_64")]
    type Narrow = __m256d;
}

/// The level the kernels run at: [`level`] (the CPU's, capped by `--simd`), but AVX2 for
/// a cap of `baseline` on a CPU that has AVX2 and FMA. The bits are the same either way;
/// at the baseline every fused multiply-add is a call into the C library, 140× slower
/// (18.2 s against 0.128 s for a 9728×2560 target's SVD, measured on the AMD EPYC).
fn kernel_level() -> Level {
    match level() {
        Level::Baseline if detected() >= Level::Avx2 => Level::Avx2,
        l => l,
    }
}

/// Row stride of a block of `w` columns of `E` in [`rows`] and [`cols`] at the kernels'
/// level: `w` rounded up to the vector width, or at the AVX-512 level to
/// [`Elem::AVX512_UNIT`] (the columns beyond `w` must be 0 in the input; they come out
/// 0 or NaN and are not part of the result).
pub(super) fn stride<E: Elem>(w: usize) -> usize {
    stride_at::<E>(kernel_level(), w)
}

fn stride_at<E: Elem>(at: Level, w: usize) -> usize {
    let lanes = match at {
        Level::Avx512 => E::AVX512_UNIT,
        Level::Avx2 => 32 / size_of::<E>(),
        Level::Baseline => 1,
    };
    w.div_ceil(lanes) * lanes
}

/// `out = A·X` with `A` m × n row-major (packed), `X` n × w and `out` m × w, both
/// row-major with row stride `ld` = [`stride`]`(w)`: `out[i, j] = Σₖ a[i, k]·x[k, j]`,
/// `k` ascending; what `out` held before is never read. The columns of `out` from `w`
/// to `ld` are left as they are or overwritten (with 0 or NaN: the inputs there must
/// be 0).
///
/// # Panics
/// If a slice is shorter than its shape needs, `w > ld` or `ld` is not
/// [`stride`]`(ld)`.
#[allow(clippy::too_many_arguments)]
pub(super) fn rows<E: Elem>(
    a: &[f32],
    m: usize,
    n: usize,
    x: &[E],
    w: usize,
    ld: usize,
    out: &mut [E],
) {
    run(Form::Rows, kernel_level(), a, m, n, x, w, ld, out);
}

/// `out = Aᵀ·Y` with `A` m × n row-major (packed), `Y` m × w and `out` n × w with row
/// stride `ld` as in [`rows`]: `out[k, j] = Σᵢ a[i, k]·y[i, j]`, `i` ascending.
///
/// # Panics
/// As [`rows`].
#[allow(clippy::too_many_arguments)]
pub(super) fn cols<E: Elem>(
    a: &[f32],
    m: usize,
    n: usize,
    y: &[E],
    w: usize,
    ld: usize,
    out: &mut [E],
) {
    run(Form::Cols, kernel_level(), a, m, n, y, w, ld, out);
}

/// `a` (m × n, any strides) as the packed row-major matrix the kernels read: `a`
/// itself when its rows are packed, its transpose (n × m, `true`) when its columns are,
/// else a packed copy of `a` (not on gse's own paths, which read row-major weights).
pub(super) fn packed<'a>(a: faer::MatRef<'a, f32>) -> (Cow<'a, [f32]>, bool) {
    let (m, n) = a.shape();
    if m == 0 || n == 0 {
        return (Cow::Owned(Vec::new()), false);
    }
    // SAFETY (both views): the m·n elements of a packed matrix are one slice.
    if a.col_stride() == 1 && a.row_stride() == n as isize {
        (
            Cow::Borrowed(unsafe { std::slice::from_raw_parts(a.as_ptr(), m * n) }),
            false,
        )
    } else if a.row_stride() == 1 && a.col_stride() == m as isize {
        (
            Cow::Borrowed(unsafe { std::slice::from_raw_parts(a.as_ptr(), m * n) }),
            true,
        )
    } else {
        let copy = (0..m)
            .flat_map(|i| (0..n).map(move |k| a[(i, k)]))
            .collect();
        (Cow::Owned(copy), false)
    }
}

#[derive(Clone, Copy, PartialEq, Debug)]
pub(super) enum Form {
    /// `A·X`: the chains run along a row of `A`.
    Rows,
    /// `Aᵀ·Y`: the chains run down a column of `A`.
    Cols,
}

impl Form {
    /// Output rows, chain length and chain block of this form on an m × n `A`.
    fn extent(self, m: usize, n: usize) -> (usize, usize, usize) {
        match self {
            Form::Rows => (m, n, ROWS_CHAIN_BLOCK),
            Form::Cols => (n, m, COLS_CHAIN_BLOCK),
        }
    }

    /// Distances in `A` (n columns) from one chain step to the next and from one output
    /// row to the next: along a row of `A` (step 1, rows n apart) for `Rows`, down a
    /// column (step n, columns 1 apart) for `Cols`.
    fn steps(self, n: usize) -> (usize, usize) {
        match self {
            Form::Rows => (1, n),
            Form::Cols => (n, 1),
        }
    }
}

/// Runs the kernel of `at` (at most the detected level) on groups of at most
/// [`Elem::GROUP`] of the first `w` of the `ld` columns, one sweep over `A` each.
#[allow(clippy::too_many_arguments)]
fn run<E: Elem>(
    form: Form,
    at: Level,
    a: &[f32],
    m: usize,
    n: usize,
    x: &[E],
    w: usize,
    ld: usize,
    out: &mut [E],
) {
    let (rows_x, rows_out) = match form {
        Form::Rows => (n, m),
        Form::Cols => (m, n),
    };
    assert!(
        at <= crate::util::simd::detected(),
        "kernel: {at:?} is not supported here"
    );
    assert!(
        ld == stride_at::<E>(at, ld),
        "kernel: row stride {ld} is not one of the kernels' strides"
    );
    assert!(
        a.len() >= m * n && x.len() >= rows_x * ld && out.len() >= rows_out * ld && w <= ld,
        "kernel: short slice"
    );
    if at == Level::Baseline {
        baseline(form, a, m, n, x, ld, out);
        return;
    }
    let mut c0 = 0;
    while c0 < w {
        let g = Group {
            c0,
            ld,
            w: E::GROUP.min(ld - c0),
        };
        let need = (w - c0).min(g.w);
        // SAFETY: `at` does not exceed what the CPU supports; the slices hold the
        // shapes asserted above and the group lies within the stride.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            if !(at == Level::Avx512 && E::special(form, a, m, n, x, g, need, out)) {
                match at {
                    Level::Avx512 => avx512::<E::Wide>(form, a, m, n, x, g, out),
                    _ => avx2::<E::Narrow>(form, a, m, n, x, g, out),
                }
            }
        }
        c0 += g.w;
    }
}

/// Columns `c0 .. c0 + w` of blocks with row stride `ld`.
#[derive(Clone, Copy)]
pub(super) struct Group {
    c0: usize,
    ld: usize,
    w: usize,
}

/// The chains one element at a time, for CPUs without AVX2 and FMA.
fn baseline<E: Elem>(form: Form, a: &[f32], m: usize, n: usize, x: &[E], w: usize, out: &mut [E]) {
    // At this level the stride is the width (one lane).
    out[..match form {
        Form::Rows => m,
        Form::Cols => n,
    } * w]
        .fill(E::default());
    match form {
        Form::Rows => {
            for (row, o) in a.chunks_exact(n).zip(out.chunks_exact_mut(w)).take(m) {
                for (&av, xk) in row.iter().zip(x.chunks_exact(w)) {
                    for (d, &xv) in o.iter_mut().zip(xk) {
                        *d = E::fma(av, xv, *d);
                    }
                }
            }
        }
        Form::Cols => {
            for (row, yi) in a.chunks_exact(n).zip(x.chunks_exact(w)).take(m) {
                for (&av, o) in row.iter().zip(out.chunks_exact_mut(w)) {
                    for (d, &yv) in o.iter_mut().zip(yi) {
                        *d = E::fma(av, yv, *d);
                    }
                }
            }
        }
    }
}

/// One vector type: what the tiles need of it.
pub(super) trait Vector: Copy {
    type E;
    const LANES: usize;
    unsafe fn zero() -> Self;
    unsafe fn load(p: *const Self::E) -> Self;
    /// `a`, converted exactly, in every lane.
    unsafe fn splat(a: f32) -> Self;
    /// `a·b + c`, fused, per lane.
    unsafe fn fma(a: Self, b: Self, c: Self) -> Self;
    unsafe fn store(self, p: *mut Self::E);
}

macro_rules! vector {
    ($v:ty, $e:ty, $lanes:expr, $zero:ident, $load:ident, $splat:expr, $fma:ident, $store:ident) => {
        #[cfg(target_arch = "x86_64")]
        impl Vector for $v {
            type E = $e;
            const LANES: usize = $lanes;
            #[inline(always)]
            unsafe fn zero() -> Self {
                $zero()
            }
            #[inline(always)]
            unsafe fn load(p: *const $e) -> Self {
                $load(p)
            }
            #[inline(always)]
            unsafe fn splat(a: f32) -> Self {
                $splat(a)
            }
            #[inline(always)]
            unsafe fn fma(a: Self, b: Self, c: Self) -> Self {
                $fma(a, b, c)
            }
            #[inline(always)]
            unsafe fn store(self, p: *mut $e) {
                $store(p, self)
            }
        }
    };
}

vector!(
    __m512,
    f32,
    16,
    _mm512_setzero_ps,
    _mm512_loadu_ps,
    _mm512_set1_ps,
    _mm512_fmadd_ps,
    _mm512_storeu_ps
);
vector!(
    __m256,
    f32,
    8,
    _mm256_setzero_ps,
    _mm256_loadu_ps,
    _mm256_set1_ps,
    _mm256_fmadd_ps,
    _mm256_storeu_ps
);
// The f64 broadcasts convert a broadcast f32 vector (`vbroadcastss` + `vcvtps2pd`):
// `set1_pd(f64::from(a))` compiled to a scalar `vcvtss2sd` that merges into its own
// destination, a false dependency from one broadcast to the next (the certificate's
// `A·V` 8.4–9.6 → 7.6–8.4 ms, 9728×2560, 16 columns, AMD EPYC Zen 5). Same values.
vector!(
    __m512d,
    f64,
    8,
    _mm512_setzero_pd,
    _mm512_loadu_pd,
    |a: f32| _mm512_cvtps_pd(_mm256_set1_ps(a)),
    _mm512_fmadd_pd,
    _mm512_storeu_pd
);
vector!(
    __m256d,
    f64,
    4,
    _mm256_setzero_pd,
    _mm256_loadu_pd,
    |a: f32| _mm256_cvtps_pd(_mm_set1_ps(a)),
    _mm256_fmadd_pd,
    _mm256_storeu_pd
);

// Tile shapes: accumulators (rows × vectors) that keep both FMA units busy without
// spilling: 32 vector registers with AVX-512 (8 rows of 2 vectors, or 16 of 1: for
// `Aᵀ·Y` a whole cache line of each row of `A` per tile), 16 with AVX2, with room for
// one row of the block and the broadcast (12 accumulators for 24 f32 columns spilled:
// 21.6 ms a pass against 13.1 with 9, measured on the 9728×2560 shape).

/// The AVX-512 kernel for a vector type (`__m512` or `__m512d`), by vectors per row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn avx512<V: Vector>(
    form: Form,
    a: &[f32],
    m: usize,
    n: usize,
    x: &[V::E],
    g: Group,
    out: &mut [V::E],
) {
    match g.w / V::LANES {
        1 => tiles::<V, 1, 16>(form, a, m, n, x, g, out),
        _ => tiles::<V, 2, 8>(form, a, m, n, x, g, out),
    }
}

/// The AVX2 kernel for a vector type (`__m256` or `__m256d`), by vectors per row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn avx2<V: Vector>(
    form: Form,
    a: &[f32],
    m: usize,
    n: usize,
    x: &[V::E],
    g: Group,
    out: &mut [V::E],
) {
    match g.w / V::LANES {
        1 => tiles::<V, 1, 8>(form, a, m, n, x, g, out),
        2 => tiles::<V, 2, 4>(form, a, m, n, x, g, out),
        3 => tiles::<V, 3, 3>(form, a, m, n, x, g, out),
        _ => tiles::<V, 4, 2>(form, a, m, n, x, g, out),
    }
}

/// Runs tiles of `R` output rows (the last ones one at a time) of `NV` vectors each,
/// over the chain index in blocks ([`ROWS_CHAIN_BLOCK`], [`COLS_CHAIN_BLOCK`]) that keep
/// what the tiles share in cache; a tile's accumulators go through `out` between blocks
/// (stored and reloaded exactly, so the chains are unchanged).
///
/// [`paired::tiles`], [`bands`] and [`fused`]'s sweep repeat this loop over blocks and
/// tiles instead of sharing it through a closure: a closure defined in these
/// `#[inline(always)]` functions is compiled on its own, without the caller's target
/// features (tried: its fused multiply-adds became calls into the C library).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn tiles<V: Vector, const NV: usize, const R: usize>(
    form: Form,
    a: &[f32],
    m: usize,
    n: usize,
    x: &[V::E],
    g: Group,
    out: &mut [V::E],
) {
    debug_assert_eq!(g.w, NV * V::LANES);
    let (outs, len, block) = form.extent(m, n);
    let mut t0 = 0;
    while t0 < len {
        let t1 = (t0 + block).min(len);
        let mut i = 0;
        while i + R <= outs {
            tile::<V, NV, R>(form, a, n, x, g, out, i, t0..t1);
            i += R;
        }
        while i < outs {
            tile::<V, NV, 1>(form, a, n, x, g, out, i, t0..t1);
            i += 1;
        }
        t0 = t1;
    }
}

/// Output rows `o0 .. o0 + R`, chain steps `ts`: `R × NV` vector accumulators, one
/// FMA chain per lane, started from 0 at step 0 and from `out` after it.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<V: Vector, const NV: usize, const R: usize>(
    form: Form,
    a: &[f32],
    n: usize,
    x: &[V::E],
    g: Group,
    out: &mut [V::E],
    o0: usize,
    ts: core::ops::Range<usize>,
) {
    match form {
        Form::Rows => tile_of::<V, NV, R, true>(a, n, x, g, out, o0, ts),
        Form::Cols => tile_of::<V, NV, R, false>(a, n, x, g, out, o0, ts),
    }
}

/// Chain steps between two of a `Rows` tile's requests for the next tile's rows: one
/// cache line of f32 entries of A.
#[cfg(target_arch = "x86_64")]
pub(super) const PREFETCH_STEPS: usize = 16;

/// Software prefetch of the entries of A a tile reads next: the hardware prefetcher
/// follows a tile's streams late. A `Rows` tile reads its `r` rows of A along the
/// chain; every [`PREFETCH_STEPS`] steps it asks for the next tile's `r` rows at the
/// same columns (into L2), `rows_at` being the tile's own entry at that step. A `Cols`
/// tile reads `r` neighbouring entries of each row down the chain; the first tile of a
/// cache line asks for the next line of each row (into L1, [`prefetch_next_line`]).
/// Hints only: they never fault, so the addresses may lie beyond A (formed with
/// `wrapping_add`), and the bits are the same. One 9728×2560 pass at 24 columns, best
/// of 8, three rounds alternated (AMD EPYC Zen 5, docs/PERFORMANCE.md): AVX-512 `A·X`
/// 5.9–6.7 → 5.3–5.6 ms, `Aᵀ·Y` 6.8–7.2 → 6.2–6.7 ms (5.0–5.4 with A in L2); AVX2 `A·X`
/// 11.6–12.7 → 9.2–9.6 ms. The certificate's one-sweep f64 tiles ([`fused`]) do not
/// prefetch: the same requests made them slower (13.4–15.4 → 15.6–16.9 ms).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) unsafe fn prefetch_next_rows(rows_at: *const f32, n: usize, r: usize) {
    for k in 0..r {
        _mm_prefetch::<_MM_HINT_T1>(rows_at.wrapping_add((r + k) * n) as *const i8);
    }
}

/// Asks for the cache line of `at` (into L1): a hint that never faults, so `at` may
/// lie anywhere; nothing where the target has no prefetch instruction.
#[inline(always)]
pub(in crate::svd) fn prefetch_line(at: *const f32) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch reads no memory and never faults, whatever the address; SSE
    // is part of every x86-64 CPU.
    unsafe {
        _mm_prefetch::<_MM_HINT_T0>(at as *const i8)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = at;
}

/// See [`prefetch_next_rows`]: the `Cols` tile at output row `o0` of `r`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) unsafe fn prefetch_next_line(cols_at: *const f32, o0: usize, r: usize) {
    if o0 % 16 < r {
        _mm_prefetch::<_MM_HINT_T0>(cols_at.wrapping_add(16) as *const i8);
    }
}

/// [`tile`] for one form (`ROWS`: `Rows`), with [`prefetch_next_rows`] or
/// [`prefetch_next_line`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_of<V: Vector, const NV: usize, const R: usize, const ROWS: bool>(
    a: &[f32],
    n: usize,
    x: &[V::E],
    g: Group,
    out: &mut [V::E],
    o0: usize,
    ts: core::ops::Range<usize>,
) {
    let form = if ROWS { Form::Rows } else { Form::Cols };
    let w = g.ld;
    let op = out.as_mut_ptr().add(o0 * w + g.c0);
    let mut acc = [[V::zero(); NV]; R];
    if ts.start > 0 {
        for (r, acc) in acc.iter_mut().enumerate() {
            for (v, c) in acc.iter_mut().enumerate() {
                *c = V::load(op.add(r * w + v * V::LANES));
            }
        }
    }
    let (ap, xp) = (a.as_ptr(), x.as_ptr().add(g.c0));
    let (a_step, a_next) = form.steps(n);
    let mut t0 = ts.start;
    while t0 < ts.end {
        let t1 = if ROWS {
            prefetch_next_rows(ap.add(t0 + o0 * n), n, R);
            (t0 + PREFETCH_STEPS).min(ts.end)
        } else {
            ts.end
        };
        for t in t0..t1 {
            let xt = xp.add(t * w);
            let mut xv = [V::zero(); NV];
            for (v, xv) in xv.iter_mut().enumerate() {
                *xv = V::load(xt.add(v * V::LANES));
            }
            let at = ap.add(t * a_step + o0 * a_next);
            if !ROWS {
                prefetch_next_line(at, o0, R);
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                let av = V::splat(*at.add(r * a_next));
                for (c, &xv) in acc.iter_mut().zip(&xv) {
                    *c = V::fma(av, xv, *c);
                }
            }
        }
        t0 = t1;
    }
    for (r, acc) in acc.iter().enumerate() {
        for (v, c) in acc.iter().enumerate() {
            c.store(op.add(r * w + v * V::LANES));
        }
    }
}
