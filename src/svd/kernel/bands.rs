//! AVX-512 f32 `Aᵀ·Y` read along the rows of `A`, as `A·X` reads it.

#[cfg(target_arch = "x86_64")]
use core::arch::x86_64::*;

#[cfg(target_arch = "x86_64")]
use super::paired::blend_halves;
#[cfg(target_arch = "x86_64")]
use super::{prefetch_next_rows, Group, PREFETCH_STEPS};

/// Most output rows (columns of `A`) per block of [`bands`]: their accumulators, at
/// most 4096 rows of a 24-column f32 stride (384 KiB), stay in L2 while every band of
/// rows of `A` adds to them. The `n` columns are split into equal blocks (multiples of
/// 16) of at most this many, so every row length of the 4B (1024, 2560, 4096) is one
/// block and the bands read whole rows of `A`, as `A·X` does. Blocks of 2048 split
/// rows of 2560 and 4096 into uneven pieces: every `Aᵀ·Y` of a whole run took 3 % longer
/// against the run's `A·X`; blocks of 256 or 512 were slower still
/// (docs/PERFORMANCE.md).
const BAND_BLOCK: usize = 4096;

/// The width of [`bands`]' blocks for `n` columns of `A`: `n` split into the fewest
/// blocks of at most [`BAND_BLOCK`], each a multiple of [`PREFETCH_STEPS`] columns (a
/// block starts at an even column, as the pairs need, and its prefetches fall once per
/// cache line of each row).
fn band_block(n: usize) -> usize {
    let blocks = n.div_ceil(BAND_BLOCK).max(1);
    n.div_ceil(blocks).div_ceil(PREFETCH_STEPS) * PREFETCH_STEPS
}

/// Rows of `A` per band: their rows of `Y` are held in registers (16 for a 24-column
/// group: 8 full vectors, 8 half vectors); 12 rows (24 registers), or 16 with `Y` read
/// from L1, were slower.
const BAND_ROWS: usize = 8;

/// `out = Aᵀ·Y` for one group of at most 32 f32 columns at the AVX-512 level: `NV`
/// full vectors, and with `HALF` half a vector more, of each row of `Y`. By blocks of
/// [`band_block`] columns of `A`, bands of [`BAND_ROWS`] rows of `A` (ascending; the
/// last rows one at a time) add their terms to the block's output rows, four at a time
/// as two pairs ([`pairs`]; each pair's half vectors shared in one register, as in
/// [`paired`](super::paired)), with the band's rows of `Y` held in registers. `A` is
/// read row by row, a band's rows side by side, with the next band's rows asked for
/// ahead ([`prefetch_next_rows`]); the output rows go through `out` between bands
/// (stored and reloaded exactly). Every chain runs over the rows of `A` in ascending
/// order from 0: the same chains, and bits, as the tiles'.
///
/// The tiles that ran `Aᵀ·Y` before (still the AVX2 and f64 ones) read `A` down its
/// columns, 8 entries of each of 256 rows 10 KB apart before the next 8: in a whole
/// run that took 19–57 % longer than `A·X` over the same matrix, more while the other
/// worker streamed its own `A`; these bands take 0.70–1.07 of their time on the 4B's
/// shapes, 0.91 over a whole run (docs/PERFORMANCE.md).
///
/// # Safety
/// AVX-512 (F, VL, DQ) is supported; `a` holds m × n, `y` m rows and `out` n rows of
/// stride `g.ld`, the group lying within it with `16·NV + 8·HALF ≤ g.w`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
pub(super) unsafe fn bands<const NV: usize, const HALF: bool>(
    a: &[f32],
    m: usize,
    n: usize,
    y: &[f32],
    g: Group,
    out: &mut [f32],
) {
    debug_assert!(16 * NV + 8 * usize::from(HALF) <= g.w);
    let block = band_block(n);
    let mut k0 = 0;
    while k0 < n {
        let k1 = (k0 + block).min(n);
        let mut i = 0;
        while i + BAND_ROWS <= m {
            band::<NV, HALF, BAND_ROWS>(a, n, y, g, out, i, k0..k1);
            i += BAND_ROWS;
        }
        while i < m {
            band::<NV, HALF, 1>(a, n, y, g, out, i, k0..k1);
            i += 1;
        }
        k0 = k1;
    }
}

/// Rows `i0 .. i0 + R` of `A` in [`bands`], added to the output rows `ks`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn band<const NV: usize, const HALF: bool, const R: usize>(
    a: &[f32],
    n: usize,
    y: &[f32],
    g: Group,
    out: &mut [f32],
    i0: usize,
    ks: core::ops::Range<usize>,
) {
    let w = g.ld;
    let h = 16 * NV;
    // The first band starts every chain from 0; the others continue them from `out`.
    let first = i0 == 0;
    let (ap, yp, op) = (
        a.as_ptr().add(i0 * n),
        y.as_ptr().add(i0 * w + g.c0),
        out.as_mut_ptr().add(g.c0),
    );
    let mut ym = [[_mm512_setzero_ps(); NV]; R];
    let mut yh = [_mm512_setzero_ps(); R];
    for r in 0..R {
        for (v, ym) in ym[r].iter_mut().enumerate() {
            *ym = _mm512_loadu_ps(yp.add(r * w + 16 * v));
        }
        if HALF {
            yh[r] = _mm512_broadcast_f32x8(_mm256_loadu_ps(yp.add(r * w + h)));
        }
    }
    let mut k = ks.start;
    while k + 4 <= ks.end {
        pairs::<NV, HALF, R, 2>(ap, n, w, op, first, &ym, &yh, k);
        k += 4;
    }
    if k + 2 <= ks.end {
        pairs::<NV, HALF, R, 1>(ap, n, w, op, first, &ym, &yh, k);
        k += 2;
    }
    if k < ks.end {
        // An odd last output row alone, its half vector in the low lanes.
        let o = op.add(k * w);
        let mut c = [_mm512_setzero_ps(); NV];
        let mut ch = _mm256_setzero_ps();
        if !first {
            for (v, c) in c.iter_mut().enumerate() {
                *c = _mm512_loadu_ps(o.add(16 * v));
            }
            if HALF {
                ch = _mm256_loadu_ps(o.add(h));
            }
        }
        for r in 0..R {
            let b = _mm512_set1_ps(*ap.add(r * n + k));
            for v in 0..NV {
                c[v] = _mm512_fmadd_ps(b, ym[r][v], c[v]);
            }
            if HALF {
                let yr = _mm512_castps512_ps256(yh[r]);
                ch = _mm256_fmadd_ps(_mm512_castps512_ps256(b), yr, ch);
            }
        }
        for (v, &c) in c.iter().enumerate() {
            _mm512_storeu_ps(o.add(16 * v), c);
        }
        if HALF {
            _mm256_storeu_ps(o.add(h), ch);
        }
    }
}

/// `P` pairs of output rows from `k` (even) in [`band`], their chains advancing side by
/// side over the band's rows of `A`. At 24 columns one pair is three chains of
/// `BAND_ROWS` dependent FMAs; two pairs (six chains, 28 of the 32 registers with the
/// rows of `Y`) took every `Aᵀ·Y` of a whole run down 4 % against the same run's `A·X`
/// (three rounds alternated, AMD EPYC Zen 5, docs/PERFORMANCE.md).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn pairs<const NV: usize, const HALF: bool, const R: usize, const P: usize>(
    ap: *const f32,
    n: usize,
    w: usize,
    op: *mut f32,
    first: bool,
    ym: &[[__m512; NV]; R],
    yh: &[__m512; R],
    k: usize,
) {
    let h = 16 * NV;
    // Once per cache line of the band's rows (k is even: blocks start at multiples of
    // PREFETCH_STEPS).
    for p in 0..P {
        if (k + 2 * p).is_multiple_of(PREFETCH_STEPS) {
            prefetch_next_rows(ap.add(k + 2 * p), n, R);
        }
    }
    let mut c = [[[_mm512_setzero_ps(); NV]; 2]; P];
    let mut ch = [_mm512_setzero_ps(); P];
    if !first {
        for p in 0..P {
            let (o0, o1) = (op.add((k + 2 * p) * w), op.add((k + 2 * p + 1) * w));
            for (r, o) in [o0, o1].into_iter().enumerate() {
                for (v, c) in c[p][r].iter_mut().enumerate() {
                    *c = _mm512_loadu_ps(o.add(16 * v));
                }
            }
            if HALF {
                ch[p] = _mm512_insertf32x8::<1>(
                    _mm512_castps256_ps512(_mm256_loadu_ps(o0.add(h))),
                    _mm256_loadu_ps(o1.add(h)),
                );
            }
        }
    }
    for r in 0..R {
        for p in 0..P {
            let b0 = _mm512_set1_ps(*ap.add(r * n + k + 2 * p));
            let b1 = _mm512_set1_ps(*ap.add(r * n + k + 2 * p + 1));
            for v in 0..NV {
                c[p][0][v] = _mm512_fmadd_ps(b0, ym[r][v], c[p][0][v]);
                c[p][1][v] = _mm512_fmadd_ps(b1, ym[r][v], c[p][1][v]);
            }
            if HALF {
                ch[p] = _mm512_fmadd_ps(blend_halves(b0, b1), yh[r], ch[p]);
            }
        }
    }
    for p in 0..P {
        let (o0, o1) = (op.add((k + 2 * p) * w), op.add((k + 2 * p + 1) * w));
        for (r, o) in [o0, o1].into_iter().enumerate() {
            for (v, &c) in c[p][r].iter().enumerate() {
                _mm512_storeu_ps(o.add(16 * v), c);
            }
        }
        if HALF {
            _mm256_storeu_ps(o0.add(h), _mm512_castps512_ps256(ch[p]));
            _mm256_storeu_ps(o1.add(h), _mm512_extractf32x8_ps::<1>(ch[p]));
        }
    }
}
