//! The block products of the Lanczos passes: `A·X` and `Aᵀ·Y` for an f32 matrix `A`
//! stored by rows and a narrow block (the `b = k + p` columns of one step).
//!
//! faer's GEMM reaches 160–200 GFLOP/s on wide blocks but pays a fixed cost per pass
//! at this width (a 9728×2560 `A·X` took 11.8 ms for 16 columns and 12.5 ms for 24 on
//! an AMD EPYC with AVX-512, docs/PERFORMANCE.md), so the pass was neither memory- nor
//! flop-bound. These kernels keep a tile of outputs in vector registers and stream
//! `A` once per group of at most [`GROUP`] columns.
//!
//! Every output element is one chain of fused multiply-adds in a fixed order starting
//! from 0: `out[i, j] = fma(a[i, n−1], x[n−1, j], … fma(a[i, 0], x[0, j], 0))` (`k`
//! ascending; `i` ascending for `Aᵀ·Y`), whatever the tile, the vector width or the
//! [`level`], so the products, and the SVD built on them, are bit-identical at every
//! `--simd` level. Without AVX2 the same fused operation is computed by `f32::mul_add`
//! (in software on an x86-64 CPU without FMA: correct, slow).

#[cfg(target_arch = "x86_64")]
use core::arch::x86_64::*;

use crate::util::simd::{level, Level};

/// Widest column group one sweep over `A` computes; wider blocks take several sweeps.
const GROUP: usize = 32;
/// Chain steps per block, per form. `A·X`: 4096 rows of a 32-column `X` (512 KiB) stay
/// in L2 while every tile reads them. `Aᵀ·Y`: a tile reads `R` neighbouring columns of
/// `A` down the block, so 256 rows keep the block's cache lines of `A` in L1 for the
/// next tile, which reads the rest of each line (measured on the 4B's MLP shapes: 256
/// took 7.4–7.7 ms a pass, 2048 19.6 ms, unblocked 29.7 ms; `A·X` within noise of
/// unblocked from 512 up).
const ROWS_CHAIN_BLOCK: usize = 4096;
const COLS_CHAIN_BLOCK: usize = 256;

/// Row stride of a block of `w` columns in [`rows`] and [`cols`] at the current level:
/// `w` rounded up to the vector width (the columns beyond `w` must be 0 in the input;
/// they come out 0 or NaN and are not part of the result).
pub(super) fn stride(w: usize) -> usize {
    stride_at(level(), w)
}

fn stride_at(at: Level, w: usize) -> usize {
    w.div_ceil(lanes(at)) * lanes(at)
}

fn lanes(at: Level) -> usize {
    match at {
        Level::Avx512 => 16,
        Level::Avx2 => 8,
        Level::Baseline => 1,
    }
}

/// `out = A·X` with `A` m × n row-major (packed), `X` n × w and `out` m × w, both
/// row-major with row stride `ld` = [`stride`]`(w)`: `out[i, j] = Σₖ a[i, k]·x[k, j]`,
/// `k` ascending.
///
/// # Panics
/// If a slice is shorter than its shape needs or `ld` is not [`stride`]`(ld)`.
pub(super) fn rows(a: &[f32], m: usize, n: usize, x: &[f32], ld: usize, out: &mut [f32]) {
    run(Form::Rows, level(), a, m, n, x, ld, out);
}

/// `out = Aᵀ·Y` with `A` m × n row-major (packed), `Y` m × w and `out` n × w with row
/// stride `ld` as in [`rows`]: `out[k, j] = Σᵢ a[i, k]·y[i, j]`, `i` ascending.
///
/// # Panics
/// As [`rows`].
pub(super) fn cols(a: &[f32], m: usize, n: usize, y: &[f32], ld: usize, out: &mut [f32]) {
    run(Form::Cols, level(), a, m, n, y, ld, out);
}

#[derive(Clone, Copy, PartialEq)]
enum Form {
    /// `A·X`: the chains run along a row of `A`.
    Rows,
    /// `Aᵀ·Y`: the chains run down a column of `A`.
    Cols,
}

/// Runs the kernel of `at` (at most the detected level) on groups of at most [`GROUP`]
/// of the `ld` columns, one sweep over `A` each.
#[allow(clippy::too_many_arguments)]
fn run(
    form: Form,
    at: Level,
    a: &[f32],
    m: usize,
    n: usize,
    x: &[f32],
    ld: usize,
    out: &mut [f32],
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
        ld == stride_at(at, ld),
        "kernel: row stride {ld} is not a multiple of the vector width"
    );
    assert!(
        a.len() >= m * n && x.len() >= rows_x * ld && out.len() >= rows_out * ld,
        "kernel: short slice"
    );
    if at == Level::Baseline {
        baseline(form, a, m, n, x, ld, out);
        return;
    }
    let mut c0 = 0;
    while c0 < ld {
        let g = Group {
            c0,
            ld,
            w: GROUP.min(ld - c0),
        };
        // SAFETY: `at` does not exceed what the CPU supports; the slices hold the
        // shapes asserted above and the group lies within the stride.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            match at {
                Level::Avx512 => avx512(form, a, m, n, x, g, out),
                _ => avx2(form, a, m, n, x, g, out),
            }
        }
        c0 += g.w;
    }
}

/// Columns `c0 .. c0 + w` of blocks with row stride `ld`.
#[derive(Clone, Copy)]
struct Group {
    c0: usize,
    ld: usize,
    w: usize,
}

/// The chains one element at a time, for CPUs without AVX2 and FMA.
fn baseline(form: Form, a: &[f32], m: usize, n: usize, x: &[f32], w: usize, out: &mut [f32]) {
    // At this level the stride is the width (one lane).
    out[..match form {
        Form::Rows => m,
        Form::Cols => n,
    } * w]
        .fill(0.0);
    match form {
        Form::Rows => {
            for (row, o) in a.chunks_exact(n).zip(out.chunks_exact_mut(w)).take(m) {
                for (&av, xk) in row.iter().zip(x.chunks_exact(w)) {
                    for (d, &xv) in o.iter_mut().zip(xk) {
                        *d = av.mul_add(xv, *d);
                    }
                }
            }
        }
        Form::Cols => {
            for (row, yi) in a.chunks_exact(n).zip(x.chunks_exact(w)).take(m) {
                for (&av, o) in row.iter().zip(out.chunks_exact_mut(w)) {
                    for (d, &yv) in o.iter_mut().zip(yi) {
                        *d = av.mul_add(yv, *d);
                    }
                }
            }
        }
    }
}

/// One vector type: what the tiles need of it.
trait Vector: Copy {
    const LANES: usize;
    unsafe fn zero() -> Self;
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn splat(x: f32) -> Self;
    /// `a·b + c`, fused, per lane.
    unsafe fn fma(a: Self, b: Self, c: Self) -> Self;
    unsafe fn store(self, p: *mut f32);
}

#[cfg(target_arch = "x86_64")]
impl Vector for __m512 {
    const LANES: usize = 16;
    #[inline(always)]
    unsafe fn zero() -> Self {
        _mm512_setzero_ps()
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        _mm512_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        _mm512_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn fma(a: Self, b: Self, c: Self) -> Self {
        _mm512_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        _mm512_storeu_ps(p, self)
    }
}

#[cfg(target_arch = "x86_64")]
impl Vector for __m256 {
    const LANES: usize = 8;
    #[inline(always)]
    unsafe fn zero() -> Self {
        _mm256_setzero_ps()
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        _mm256_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        _mm256_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn fma(a: Self, b: Self, c: Self) -> Self {
        _mm256_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        _mm256_storeu_ps(p, self)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn avx512(form: Form, a: &[f32], m: usize, n: usize, x: &[f32], g: Group, out: &mut [f32]) {
    // 32 registers: 8 rows of 2 vectors or 16 of 1 (`Aᵀ·Y`: a whole cache line of
    // each row of `A` per tile).
    match g.w {
        16 => tiles::<__m512, 1, 16>(form, a, m, n, x, g, out),
        _ => tiles::<__m512, 2, 8>(form, a, m, n, x, g, out),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn avx2(form: Form, a: &[f32], m: usize, n: usize, x: &[f32], g: Group, out: &mut [f32]) {
    // 16 registers: accumulators, one row of the block and the broadcast, with room
    // to spare (12 accumulators for 24 columns spilled: 21.6 ms a pass against 13.1
    // with 9, measured on the 9728×2560 shape).
    match g.w {
        8 => tiles::<__m256, 1, 8>(form, a, m, n, x, g, out),
        16 => tiles::<__m256, 2, 4>(form, a, m, n, x, g, out),
        24 => tiles::<__m256, 3, 3>(form, a, m, n, x, g, out),
        _ => tiles::<__m256, 4, 2>(form, a, m, n, x, g, out),
    }
}

/// Runs tiles of `R` output rows (the last ones one at a time) of `NV` vectors each,
/// over the chain index in blocks ([`ROWS_CHAIN_BLOCK`], [`COLS_CHAIN_BLOCK`]) that keep
/// what the tiles share in cache; a tile's accumulators go through `out` between blocks
/// (stored and reloaded exactly, so the chains are unchanged).
#[inline(always)]
unsafe fn tiles<V: Vector, const NV: usize, const R: usize>(
    form: Form,
    a: &[f32],
    m: usize,
    n: usize,
    x: &[f32],
    g: Group,
    out: &mut [f32],
) {
    debug_assert_eq!(g.w, NV * V::LANES);
    let (outs, len, block) = match form {
        Form::Rows => (m, n, ROWS_CHAIN_BLOCK),
        Form::Cols => (n, m, COLS_CHAIN_BLOCK),
    };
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
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<V: Vector, const NV: usize, const R: usize>(
    form: Form,
    a: &[f32],
    n: usize,
    x: &[f32],
    g: Group,
    out: &mut [f32],
    o0: usize,
    ts: core::ops::Range<usize>,
) {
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
    // Rows: the chain runs along a row of A (step 1, rows n apart); Cols: down a
    // column (step n, columns 1 apart).
    let (a_step, a_next) = match form {
        Form::Rows => (1, n),
        Form::Cols => (n, 1),
    };
    for t in ts {
        let xt = xp.add(t * w);
        let mut xv = [V::zero(); NV];
        for (v, xv) in xv.iter_mut().enumerate() {
            *xv = V::load(xt.add(v * V::LANES));
        }
        let at = ap.add(t * a_step + o0 * a_next);
        for (r, acc) in acc.iter_mut().enumerate() {
            let av = V::splat(*at.add(r * a_next));
            for (c, &xv) in acc.iter_mut().zip(&xv) {
                *c = V::fma(av, xv, *c);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        for (v, c) in acc.iter().enumerate() {
            c.store(op.add(r * w + v * V::LANES));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::rng::Rng;
    use crate::util::simd::detected;

    /// The definition, one element at a time: `fma` chains over the shared index.
    fn reference(form: Form, a: &[f32], m: usize, n: usize, x: &[f32], w: usize) -> Vec<f32> {
        let (outs, len) = match form {
            Form::Rows => (m, n),
            Form::Cols => (n, m),
        };
        let mut out = vec![0.0f32; outs * w];
        for o in 0..outs {
            for j in 0..w {
                let mut c = 0.0f32;
                for t in 0..len {
                    let av = match form {
                        Form::Rows => a[o * n + t],
                        Form::Cols => a[t * n + o],
                    };
                    c = av.mul_add(x[t * w + j], c);
                }
                out[o * w + j] = c;
            }
        }
        out
    }

    #[test]
    fn every_level_computes_the_same_fma_chains_bit_for_bit() {
        let levels: Vec<Level> = [Level::Baseline, Level::Avx2, Level::Avx512]
            .into_iter()
            .filter(|&l| l <= detected())
            .collect();
        let mut rng = Rng::new(7);
        // Shapes around the tiles (1–16 rows), the groups (w up to 2·GROUP + 1) and
        // the chain blocks (a chain of 600 crosses COLS_CHAIN_BLOCK twice).
        for &(m, n) in &[(1, 1), (5, 3), (17, 9), (33, 600), (600, 20)] {
            let a: Vec<f32> = (0..m * n).map(|_| rng.normal() as f32).collect();
            for w in [1, 7, 8, 16, 24, 31, 32, 40, 65] {
                for form in [Form::Rows, Form::Cols] {
                    let (rows_x, outs) = if form == Form::Rows { (n, m) } else { (m, n) };
                    let x: Vec<f32> = (0..rows_x * w).map(|_| rng.normal() as f32).collect();
                    let want = reference(form, &a, m, n, &x, w);
                    for &at in &levels {
                        let ld = stride_at(at, w);
                        let mut xp = vec![0.0f32; rows_x * ld];
                        for (d, s) in xp.chunks_exact_mut(ld).zip(x.chunks_exact(w)) {
                            d[..w].copy_from_slice(s);
                        }
                        let mut got = vec![f32::NAN; outs * ld];
                        run(form, at, &a, m, n, &xp, ld, &mut got);
                        let same = (0..outs * w)
                            .all(|e| got[e / w * ld + e % w].to_bits() == want[e].to_bits());
                        assert!(same, "{m}×{n}, w {w}, {:?} at {at:?}", form as u8);
                    }
                }
            }
        }
    }

    #[test]
    fn products_match_exact_sums_within_f32_rounding() {
        // Small integers: every partial sum is an integer below 2²⁴, exact in f32, so the
        // products must equal the integer matrix product computed here in i64.
        let (m, n, w) = (19, 37, 24);
        let ld = stride(w);
        let ai: Vec<i64> = (0..m * n).map(|i| (i as i64 * 7919) % 11 - 5).collect();
        let xi: Vec<i64> = (0..n * w).map(|i| (i as i64 * 104729) % 13 - 6).collect();
        let yi: Vec<i64> = (0..m * w).map(|i| (i as i64 * 1299709) % 9 - 4).collect();
        // Blocks stored with row stride ld, zero beyond w.
        let f = |v: &[i64], wv: usize, ldv: usize| -> Vec<f32> {
            let rows = v.len() / wv;
            (0..rows * ldv)
                .map(|e| {
                    if e % ldv < wv {
                        v[e / ldv * wv + e % ldv] as f32
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        let (a, x, y) = (f(&ai, n, n), f(&xi, w, ld), f(&yi, w, ld));
        let mut ax = vec![0.0f32; m * ld];
        rows(&a, m, n, &x, ld, &mut ax);
        let mut aty = vec![0.0f32; n * ld];
        cols(&a, m, n, &y, ld, &mut aty);
        for i in 0..m {
            for j in 0..w {
                let e: i64 = (0..n).map(|k| ai[i * n + k] * xi[k * w + j]).sum();
                assert_eq!(ax[i * ld + j], e as f32, "A·X[{i}, {j}]");
            }
        }
        for k in 0..n {
            for j in 0..w {
                let e: i64 = (0..m).map(|i| ai[i * n + k] * yi[i * w + j]).sum();
                assert_eq!(aty[k * ld + j], e as f32, "Aᵀ·Y[{k}, {j}]");
            }
        }
    }
}
