//! The certificate's two f64 products, `A·V` and `Aᵀ·U`, in one sweep over `A`.

#[cfg(target_arch = "x86_64")]
use core::arch::x86_64::*;

use super::{run, Form, Level};
#[cfg(target_arch = "x86_64")]
use super::{stride_at, Group, Vector};

/// Both products of the certificate in f64, `av = A·V` as [`rows`](super::rows) and
/// `atu = Aᵀ·U` as [`cols`](super::cols) (`V` n × w, `U` m × w, the same row stride
/// `ld`), with the same chains and so the same bits; at the AVX-512 level in one sweep
/// over `A` per group of 16 columns ([`fused`]: two 16-column products of 9728×2560
/// 19.1–20.8 → 15.9–16.7 ms, AMD EPYC Zen 5), else one sweep each.
///
/// # Panics
/// As [`rows`](super::rows).
#[allow(clippy::too_many_arguments)]
pub(in crate::svd) fn both(
    a: &[f32],
    m: usize,
    n: usize,
    v: &[f64],
    u: &[f64],
    w: usize,
    ld: usize,
    av: &mut [f64],
    atu: &mut [f64],
) {
    both_at(super::kernel_level(), a, m, n, v, u, w, ld, av, atu);
}

#[allow(clippy::too_many_arguments)]
fn both_at(
    at: Level,
    a: &[f32],
    m: usize,
    n: usize,
    v: &[f64],
    u: &[f64],
    w: usize,
    ld: usize,
    av: &mut [f64],
    atu: &mut [f64],
) {
    #[cfg(target_arch = "x86_64")]
    if at == Level::Avx512 {
        assert!(
            ld == stride_at::<f64>(at, ld)
                && w <= ld
                && a.len() >= m * n
                && v.len() >= n * ld
                && u.len() >= m * ld
                && av.len() >= m * ld
                && atu.len() >= n * ld,
            "kernel: short slice"
        );
        atu[..n * ld].fill(0.0);
        let mut c0 = 0;
        while c0 < w {
            let g = Group {
                c0,
                ld,
                w: 16.min(ld - c0),
            };
            // SAFETY: AVX-512 is supported (the level never exceeds the detected one);
            // the slices hold the shapes asserted above; the group lies in the stride.
            unsafe {
                match g.w {
                    8 => fused::<1, 8>(a, m, n, v, u, g, av, atu),
                    _ => fused::<2, 8>(a, m, n, v, u, g, av, atu),
                }
            }
            c0 += g.w;
        }
        return;
    }
    run(Form::Rows, at, a, m, n, v, w, ld, av);
    run(Form::Cols, at, a, m, n, u, w, ld, atu);
}

/// Chain steps of [`fused`] per block: 2048 rows of the 16-column f64 `V` and of the
/// `Aᵀ·U` accumulators (256 KiB each) stay in L2 while every tile reads them.
const FUSED_CHAIN_BLOCK: usize = 2048;

/// [`both`] at the AVX-512 level for one group of `NV` f64 vectors: by blocks of
/// `A`'s columns, tiles of `R` rows (ascending, the last rows one at a time) compute
/// their rows of `A·V` along the block (accumulators in registers, through `av` between
/// blocks) and add their rows' terms to the block's `Aᵀ·U` accumulators (in `atu`, 0
/// at the start) with the same broadcast entries, two columns of `A` a step: every
/// chain runs in the order of [`tile`](super::tile)'s, the `Aᵀ·U` ones over the rows in
/// ascending order. One column a step left each `Aᵀ·U` row a chain of `R` dependent
/// FMAs at a time; two took a 9728×2560 sweep alone 20.1 → 17.5 ms and 2560×9728
/// 18.2 → 16.8, every certificate of a whole run 2.71–2.81 → 2.68–2.69 worker-s
/// (AMD EPYC Zen 5, docs/PERFORMANCE.md).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn fused<const NV: usize, const R: usize>(
    a: &[f32],
    m: usize,
    n: usize,
    v: &[f64],
    u: &[f64],
    g: Group,
    av: &mut [f64],
    atu: &mut [f64],
) {
    let mut k0 = 0;
    while k0 < n {
        let k1 = (k0 + FUSED_CHAIN_BLOCK).min(n);
        let mut i = 0;
        while i + R <= m {
            fused_tile::<NV, R>(a, n, v, u, g, av, atu, i, k0..k1);
            i += R;
        }
        while i < m {
            fused_tile::<NV, 1>(a, n, v, u, g, av, atu, i, k0..k1);
            i += 1;
        }
        k0 = k1;
    }
}

/// Rows `i0 .. i0 + R` of [`fused`] over the columns `ks` of `A`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn fused_tile<const NV: usize, const R: usize>(
    a: &[f32],
    n: usize,
    v: &[f64],
    u: &[f64],
    g: Group,
    av: &mut [f64],
    atu: &mut [f64],
    i0: usize,
    ks: core::ops::Range<usize>,
) {
    let ld = g.ld;
    let op = av.as_mut_ptr().add(i0 * ld + g.c0);
    let mut acc = [[_mm512_setzero_pd(); NV]; R];
    if ks.start > 0 {
        for (r, acc) in acc.iter_mut().enumerate() {
            for (q, c) in acc.iter_mut().enumerate() {
                *c = _mm512_loadu_pd(op.add(r * ld + 8 * q));
            }
        }
    }
    let (ap, vp, up, cp) = (
        a.as_ptr().add(i0 * n),
        v.as_ptr().add(g.c0),
        u.as_ptr().add(i0 * ld + g.c0),
        atu.as_mut_ptr().add(g.c0),
    );
    let mut k = ks.start;
    while k + 2 <= ks.end {
        columns::<NV, R, 2>(ap, n, ld, vp, up, cp, &mut acc, k);
        k += 2;
    }
    if k < ks.end {
        // An odd last column alone.
        columns::<NV, R, 1>(ap, n, ld, vp, up, cp, &mut acc, k);
    }
    for (r, acc) in acc.iter().enumerate() {
        for (q, &c) in acc.iter().enumerate() {
            _mm512_storeu_pd(op.add(r * ld + 8 * q), c);
        }
    }
}

/// `T` columns of `A` from `k` in [`fused_tile`]: each row's entry of `U` loaded once
/// for all of them, the `T` rows' `Aᵀ·U` chains (R dependent FMAs each) side by side,
/// and every `A·V` chain taking column k, then k + 1, as one column a step would.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn columns<const NV: usize, const R: usize, const T: usize>(
    ap: *const f32,
    n: usize,
    ld: usize,
    vp: *const f64,
    up: *const f64,
    cp: *mut f64,
    acc: &mut [[__m512d; NV]; R],
    k: usize,
) {
    let (vk, ck) = (vp.add(k * ld), cp.add(k * ld));
    let mut vx = [[_mm512_setzero_pd(); NV]; T];
    let mut cx = [[_mm512_setzero_pd(); NV]; T];
    for t in 0..T {
        for q in 0..NV {
            vx[t][q] = _mm512_loadu_pd(vk.add(t * ld + 8 * q));
            cx[t][q] = _mm512_loadu_pd(ck.add(t * ld + 8 * q));
        }
    }
    for (r, acc) in acc.iter_mut().enumerate() {
        let mut b = [_mm512_setzero_pd(); T];
        for (t, b) in b.iter_mut().enumerate() {
            *b = <__m512d as Vector>::splat(*ap.add(r * n + k + t));
        }
        for q in 0..NV {
            let ur = _mm512_loadu_pd(up.add(r * ld + 8 * q));
            for t in 0..T {
                acc[q] = _mm512_fmadd_pd(b[t], vx[t][q], acc[q]);
            }
            for t in 0..T {
                cx[t][q] = _mm512_fmadd_pd(b[t], ur, cx[t][q]);
            }
        }
    }
    for (t, cx) in cx.iter().enumerate() {
        for (q, &c) in cx.iter().enumerate() {
            _mm512_storeu_pd(ck.add(t * ld + 8 * q), c);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::rng::Rng;
    use crate::util::simd::detected;

    #[test]
    fn both_products_in_one_sweep_are_the_two_kernels_bit_for_bit() {
        // Shapes around the fused tiles (8 rows and the last rows one at a time), the
        // groups of 16 columns, the steps of two columns (an odd last one: 3, 2051)
        // and FUSED_CHAIN_BLOCK (2100 and 2051 columns cross it).
        let mut rng = Rng::new(5);
        let levels: Vec<Level> = [Level::Baseline, Level::Avx2, Level::Avx512]
            .into_iter()
            .filter(|&l| l <= detected())
            .collect();
        for &(m, n) in &[(1, 1), (9, 3), (17, 40), (33, 2100), (9, 2051)] {
            let a: Vec<f32> = (0..m * n).map(|_| rng.normal() as f32).collect();
            for w in [1, 8, 13, 16, 24, 33] {
                for &at in &levels {
                    let ld = stride_at::<f64>(at, w);
                    let block = |rows: usize, rng: &mut Rng| -> Vec<f64> {
                        (0..rows * ld)
                            .map(|e| if e % ld < w { rng.normal() } else { 0.0 })
                            .collect()
                    };
                    let (v, u) = (block(n, &mut rng), block(m, &mut rng));
                    let (mut av, mut atu) = (vec![f64::NAN; m * ld], vec![f64::NAN; n * ld]);
                    both_at(at, &a, m, n, &v, &u, w, ld, &mut av, &mut atu);
                    let (mut av1, mut atu1) = (vec![0.0; m * ld], vec![0.0; n * ld]);
                    run(Form::Rows, at, &a, m, n, &v, w, ld, &mut av1);
                    run(Form::Cols, at, &a, m, n, &u, w, ld, &mut atu1);
                    for (got, want, what) in [(&av, &av1, "A·V"), (&atu, &atu1, "Aᵀ·U")] {
                        let rows = got.len() / ld;
                        for e in 0..rows * ld {
                            if e % ld < w {
                                assert_eq!(
                                    got[e].to_bits(),
                                    want[e].to_bits(),
                                    "{m}×{n}, w {w}, {what} at {at:?}, element {e}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
