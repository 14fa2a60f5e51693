//! AVX-512 f32 `A·X` tiles for a group whose needed columns end in half a vector.

#[cfg(target_arch = "x86_64")]
use core::arch::x86_64::*;

#[cfg(target_arch = "x86_64")]
use super::{prefetch_next_rows, Form, Group, PREFETCH_STEPS};

/// `A·X` for a group whose needed columns end in half a vector (24 columns, or 8), f32
/// at the AVX-512 level: each pair of output rows shares one vector for that half, its
/// lanes 0–7 row 2s's and 8–15 row 2s + 1's, multiplied by the two rows' entries
/// blended into one vector. Tiles of `2·P` rows with `NV` full vectors each (the last
/// rows one at a time, [`single_row`]); the same chains as [`tile`](super::tile) (a
/// 9728×2560 pass at 24 columns 8.1–8.9 → 7.1–8.0 ms, AMD EPYC Zen 5;
/// docs/PERFORMANCE.md), one FMA in four saved.
/// (`Aᵀ·Y` shares its halves the same way in [`bands`](super::bands).)
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
pub(super) unsafe fn tiles<const NV: usize, const P: usize>(
    a: &[f32],
    m: usize,
    n: usize,
    x: &[f32],
    g: Group,
    out: &mut [f32],
) {
    let (outs, len, block) = Form::Rows.extent(m, n);
    let mut t0 = 0;
    while t0 < len {
        let t1 = (t0 + block).min(len);
        let mut i = 0;
        while i + 2 * P <= outs {
            paired_tile::<NV, P>(a, n, x, g, out, i, t0..t1);
            i += 2 * P;
        }
        // The last rows one at a time, their half vector alone.
        while i < outs {
            single_row::<NV>(a, n, x, g, out, i, t0..t1);
            i += 1;
        }
        t0 = t1;
    }
}

/// Output rows `o0 .. o0 + 2P` of [`tiles`]: `NV` vectors per row and one shared half
/// vector per pair of rows; the software prefetch of [`tile`]'s.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn paired_tile<const NV: usize, const P: usize>(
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
    let h = 16 * NV;
    let mut main = [[[_mm512_setzero_ps(); NV]; 2]; P];
    let mut half = [_mm512_setzero_ps(); P];
    if ts.start > 0 {
        for (s, (main, half)) in main.iter_mut().zip(&mut half).enumerate() {
            for (r, main) in main.iter_mut().enumerate() {
                for (v, c) in main.iter_mut().enumerate() {
                    *c = _mm512_loadu_ps(op.add((2 * s + r) * w + 16 * v));
                }
            }
            let lo = _mm256_loadu_ps(op.add(2 * s * w + h));
            let hi = _mm256_loadu_ps(op.add((2 * s + 1) * w + h));
            *half = _mm512_insertf32x8::<1>(_mm512_castps256_ps512(lo), hi);
        }
    }
    let (ap, xp) = (a.as_ptr(), x.as_ptr().add(g.c0));
    let mut t0 = ts.start;
    while t0 < ts.end {
        prefetch_next_rows(ap.add(t0 + o0 * n), n, 2 * P);
        let t1 = (t0 + PREFETCH_STEPS).min(ts.end);
        for t in t0..t1 {
            let xt = xp.add(t * w);
            let mut xv = [_mm512_setzero_ps(); NV];
            for (v, xv) in xv.iter_mut().enumerate() {
                *xv = _mm512_loadu_ps(xt.add(16 * v));
            }
            let xh = _mm512_broadcast_f32x8(_mm256_loadu_ps(xt.add(h)));
            let at = ap.add(t + o0 * n);
            for (s, (main, half)) in main.iter_mut().zip(&mut half).enumerate() {
                let b0 = _mm512_set1_ps(*at.add(2 * s * n));
                let b1 = _mm512_set1_ps(*at.add((2 * s + 1) * n));
                for (v, &xv) in xv.iter().enumerate() {
                    main[0][v] = _mm512_fmadd_ps(b0, xv, main[0][v]);
                    main[1][v] = _mm512_fmadd_ps(b1, xv, main[1][v]);
                }
                *half = _mm512_fmadd_ps(blend_halves(b0, b1), xh, *half);
            }
        }
        t0 = t1;
    }
    for (s, (main, half)) in main.iter().zip(&half).enumerate() {
        for (r, main) in main.iter().enumerate() {
            for (v, c) in main.iter().enumerate() {
                _mm512_storeu_ps(op.add((2 * s + r) * w + 16 * v), *c);
            }
        }
        _mm256_storeu_ps(op.add(2 * s * w + h), _mm512_castps512_ps256(*half));
        _mm256_storeu_ps(
            op.add((2 * s + 1) * w + h),
            _mm512_extractf32x8_ps::<1>(*half),
        );
    }
}

/// Output row `o` of [`tiles`] alone: `NV` vectors and a half vector, within the
/// group's columns (the next row starts right after them in a packed stride).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn single_row<const NV: usize>(
    a: &[f32],
    n: usize,
    x: &[f32],
    g: Group,
    out: &mut [f32],
    o: usize,
    ts: core::ops::Range<usize>,
) {
    let w = g.ld;
    let op = out.as_mut_ptr().add(o * w + g.c0);
    let h = 16 * NV;
    let mut main = [_mm512_setzero_ps(); NV];
    let mut half = _mm256_setzero_ps();
    if ts.start > 0 {
        for (v, c) in main.iter_mut().enumerate() {
            *c = _mm512_loadu_ps(op.add(16 * v));
        }
        half = _mm256_loadu_ps(op.add(h));
    }
    let (ap, xp) = (a.as_ptr().add(o * n), x.as_ptr().add(g.c0));
    for t in ts {
        let xt = xp.add(t * w);
        let b = _mm512_set1_ps(*ap.add(t));
        for (v, c) in main.iter_mut().enumerate() {
            *c = _mm512_fmadd_ps(b, _mm512_loadu_ps(xt.add(16 * v)), *c);
        }
        half = _mm256_fmadd_ps(_mm512_castps512_ps256(b), _mm256_loadu_ps(xt.add(h)), half);
    }
    for (v, c) in main.iter().enumerate() {
        _mm512_storeu_ps(op.add(16 * v), *c);
    }
    _mm256_storeu_ps(op.add(h), half);
}

/// `b0`'s lanes 0–7 and `b1`'s 8–15, by `vblendmps`, which runs beside the FMAs. Written
/// as `_mm512_mask_blend_ps`, LLVM turned the blend of two broadcasts into a
/// `vpermt2ps`, which takes an FMA unit's slot: 16 slots a chain step for 12 FMAs (a
/// loop of 12 FMAs took 2.66 ns with 4 `vpermt2ps`, 2.01 ns with 4 `vblendmps`, 2.00 ns
/// alone; a 9728×2560 `A·X` at 24 columns 6.66–6.90 → 5.95–6.18 ms; AMD EPYC Zen 5,
/// docs/PERFORMANCE.md). The same values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) unsafe fn blend_halves(b0: __m512, b1: __m512) -> __m512 {
    let r: __m512;
    // SAFETY: register operands only; AVX-512F is enabled for this function.
    unsafe {
        core::arch::asm!(
            "vblendmps {r}{{{k}}}, {a}, {b}",
            r = lateout(zmm_reg) r,
            k = in(kreg) 0xFF00u16,
            a = in(zmm_reg) b0,
            b = in(zmm_reg) b1,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    r
}
