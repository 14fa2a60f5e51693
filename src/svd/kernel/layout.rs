//! The blocks between faer's column-major f64 and the kernels' row-major layout.

#[cfg(target_arch = "x86_64")]
use core::arch::x86_64::*;

use faer::{Mat, MatRef};

#[cfg(target_arch = "x86_64")]
use crate::util::simd::{level, Level};

/// Rows per block of [`block_rows`] and [`columns_f64`]' fallback: a block of the
/// row-major side stays in L1 while each column is read or written.
const CHUNK: usize = 64;

/// `x` (column-major f64, rows × w) into `dst` as the row-major block the kernels read:
/// row stride `ld` ≥ w, element `(i, j)` at `i·ld + j` converted by `conv`, the columns
/// from `w` to `ld` 0. By blocks of rows, so that a block of `dst` stays in L1 while
/// each column of `x` is read into it (one column at a time over the whole of `dst`
/// went out to L2 at every column).
///
/// # Panics
/// If `dst` is not rows × `ld` long or `w > ld`.
pub(in crate::svd) fn block_rows<E: Copy + Default>(
    x: MatRef<'_, f64>,
    ld: usize,
    conv: impl Fn(f64) -> E,
    dst: &mut [E],
) {
    let (rows, w) = x.shape();
    assert!(w <= ld && dst.len() == rows * ld, "block_rows: wrong shape");
    for (c, block) in dst.chunks_mut(CHUNK * ld).enumerate() {
        let (i0, h) = (c * CHUNK, block.len() / ld);
        for j in 0..w {
            let col = x.col(j).subrows(i0, h);
            match col.try_as_col_major() {
                Some(col) => {
                    for (d, &v) in block[j..].iter_mut().step_by(ld).zip(col.as_slice()) {
                        *d = conv(v);
                    }
                }
                None => {
                    for (d, &v) in block[j..].iter_mut().step_by(ld).zip(col.iter()) {
                        *d = conv(v);
                    }
                }
            }
        }
        if w < ld {
            for row in block.chunks_exact_mut(ld) {
                row[w..].fill(E::default());
            }
        }
    }
}

/// [`block_rows`] rounding to f32 (`v as f32`), at the AVX-512 level by 8×8 tiles
/// transposed in registers when the columns are contiguous and come in multiples of
/// 8, where one element at a time cost a conversion, a load and a store each: with
/// [`columns_f64`], the layout changes of an adapter-only init of the 4B 2.06 → 1.36 %
/// of its samples (AMD EPYC Zen 5, docs/PERFORMANCE.md). The same values either way.
pub(in crate::svd) fn block_rows_f32(x: MatRef<'_, f64>, ld: usize, dst: &mut [f32]) {
    let (rows, w) = x.shape();
    assert!(w <= ld && dst.len() == rows * ld, "block_rows: wrong shape");
    #[cfg(target_arch = "x86_64")]
    if level() == Level::Avx512 && w.is_multiple_of(8) && ld.is_multiple_of(8) {
        if let Some(cols) = contiguous(x) {
            // SAFETY: AVX-512 is supported (`level`); the shapes are as asserted, every
            // column holds `rows` elements.
            unsafe { rows_avx512(&cols, rows, ld, dst) };
            return;
        }
    }
    block_rows(x, ld, |v| v as f32, dst);
}

/// The rows × w row-major f32 block `p` (row stride `ld`) as a column-major f64 matrix,
/// with the squares of each column summed over the rows in order (`q += d·d`, rows
/// ascending) and whether every element is finite; at the AVX-512 level by 8×8 tiles
/// as [`block_rows_f32`]. The same values and sums either way.
///
/// # Panics
/// If `p` is shorter than rows × `ld` or `w > ld`.
pub(in crate::svd) fn columns_f64(
    p: &[f32],
    rows: usize,
    w: usize,
    ld: usize,
) -> (Mat<f64>, Vec<f64>, bool) {
    assert!(w <= ld && p.len() >= rows * ld, "columns_f64: wrong shape");
    let mut out = Mat::<f64>::zeros(rows, w);
    let mut sq = vec![0.0f64; w];
    #[cfg(target_arch = "x86_64")]
    if level() == Level::Avx512 && w.is_multiple_of(8) && rows > 0 {
        // SAFETY: AVX-512 is supported (`level`); the shapes are as asserted, and the
        // columns of `out` are contiguous.
        let finite = unsafe { columns_avx512(p, rows, w, ld, &mut out, &mut sq) };
        return (out, sq, finite);
    }
    // The squares row by row: w independent sums (each still over the rows in order),
    // where one column at a time made every addition wait for the one before.
    let mut finite = true;
    for row in p.chunks_exact(ld).take(rows) {
        for (q, &s) in sq.iter_mut().zip(&row[..w]) {
            finite &= s.is_finite();
            let d = f64::from(s);
            *q += d * d;
        }
    }
    for i0 in (0..rows).step_by(CHUNK) {
        let h = CHUNK.min(rows - i0);
        for j in 0..w {
            let dst = &mut out.col_as_slice_mut(j)[i0..i0 + h];
            for (ii, d) in dst.iter_mut().enumerate() {
                *d = f64::from(p[(i0 + ii) * ld + j]);
            }
        }
    }
    (out, sq, finite)
}

/// The columns of `x` as slices, when each is contiguous.
fn contiguous<'a>(x: MatRef<'a, f64>) -> Option<Vec<&'a [f64]>> {
    (0..x.ncols())
        .map(|j| x.col(j).try_as_col_major().map(|c| c.as_slice()))
        .collect()
}

/// `r` (8 rows of 8) transposed: 8 columns of 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn transpose8(r: [__m512d; 8]) -> [__m512d; 8] {
    // Pairs within 128-bit lanes, then lanes across registers (`shuffle_f64x2`:
    // 0x88 takes lanes 0 and 2 of each source, 0xdd lanes 1 and 3).
    let t = [
        _mm512_unpacklo_pd(r[0], r[1]),
        _mm512_unpackhi_pd(r[0], r[1]),
        _mm512_unpacklo_pd(r[2], r[3]),
        _mm512_unpackhi_pd(r[2], r[3]),
        _mm512_unpacklo_pd(r[4], r[5]),
        _mm512_unpackhi_pd(r[4], r[5]),
        _mm512_unpacklo_pd(r[6], r[7]),
        _mm512_unpackhi_pd(r[6], r[7]),
    ];
    let u = [
        _mm512_shuffle_f64x2::<0x88>(t[0], t[2]),
        _mm512_shuffle_f64x2::<0x88>(t[1], t[3]),
        _mm512_shuffle_f64x2::<0xdd>(t[0], t[2]),
        _mm512_shuffle_f64x2::<0xdd>(t[1], t[3]),
        _mm512_shuffle_f64x2::<0x88>(t[4], t[6]),
        _mm512_shuffle_f64x2::<0x88>(t[5], t[7]),
        _mm512_shuffle_f64x2::<0xdd>(t[4], t[6]),
        _mm512_shuffle_f64x2::<0xdd>(t[5], t[7]),
    ];
    [
        _mm512_shuffle_f64x2::<0x88>(u[0], u[4]),
        _mm512_shuffle_f64x2::<0x88>(u[1], u[5]),
        _mm512_shuffle_f64x2::<0x88>(u[2], u[6]),
        _mm512_shuffle_f64x2::<0x88>(u[3], u[7]),
        _mm512_shuffle_f64x2::<0xdd>(u[0], u[4]),
        _mm512_shuffle_f64x2::<0xdd>(u[1], u[5]),
        _mm512_shuffle_f64x2::<0xdd>(u[2], u[6]),
        _mm512_shuffle_f64x2::<0xdd>(u[3], u[7]),
    ]
}

/// [`block_rows_f32`] at the AVX-512 level: `cols` the w columns (w a multiple of 8),
/// each `rows` long.
///
/// # Safety
/// AVX-512 F is supported; `dst` holds rows × `ld`, `ld` a multiple of 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn rows_avx512(cols: &[&[f64]], rows: usize, ld: usize, dst: &mut [f32]) {
    let w = cols.len();
    let d = dst.as_mut_ptr();
    let full = rows - rows % 8;
    for i0 in (0..full).step_by(8) {
        for j0 in (0..w).step_by(8) {
            let mut c = [_mm512_setzero_pd(); 8];
            for (k, c) in c.iter_mut().enumerate() {
                *c = _mm512_loadu_pd(cols[j0 + k].as_ptr().add(i0));
            }
            for (k, r) in transpose8(c).into_iter().enumerate() {
                _mm256_storeu_ps(d.add((i0 + k) * ld + j0), _mm512_cvtpd_ps(r));
            }
        }
        for k in 0..8 {
            for j in (w..ld).step_by(8) {
                _mm256_storeu_ps(d.add((i0 + k) * ld + j), _mm256_setzero_ps());
            }
        }
    }
    for i in full..rows {
        let row = &mut dst[i * ld..(i + 1) * ld];
        for (d, col) in row.iter_mut().zip(cols) {
            *d = col[i] as f32;
        }
        row[w..].fill(0.0);
    }
}

/// [`columns_f64`] at the AVX-512 level (w a multiple of 8): returns whether every
/// element is finite.
///
/// # Safety
/// AVX-512 F and DQ are supported; `p` holds rows × `ld`, `out` is rows × w with
/// contiguous columns, `sq` w long.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2,fma")]
unsafe fn columns_avx512(
    p: &[f32],
    rows: usize,
    w: usize,
    ld: usize,
    out: &mut Mat<f64>,
    sq: &mut [f64],
) -> bool {
    let s = p.as_ptr();
    let full = rows - rows % 8;
    // An element is finite when its exponent bits are not all ones.
    let exp = _mm256_set1_epi32(0x7f80_0000);
    let mut bad = _mm256_setzero_si256();
    for j0 in (0..w).step_by(8) {
        let mut q = _mm512_loadu_pd(sq.as_ptr().add(j0));
        for i0 in (0..full).step_by(8) {
            let mut r = [_mm512_setzero_pd(); 8];
            for (k, r) in r.iter_mut().enumerate() {
                let v = _mm256_loadu_ps(s.add((i0 + k) * ld + j0));
                let e = _mm256_and_si256(_mm256_castps_si256(v), exp);
                bad = _mm256_or_si256(bad, _mm256_cmpeq_epi32(e, exp));
                *r = _mm512_cvtps_pd(v);
                // Row i0 + k's squares, after row i0 + k − 1's: the order of the sums.
                q = _mm512_add_pd(q, _mm512_mul_pd(*r, *r));
            }
            for (k, c) in transpose8(r).into_iter().enumerate() {
                _mm512_storeu_pd(out.col_as_slice_mut(j0 + k).as_mut_ptr().add(i0), c);
            }
        }
        _mm512_storeu_pd(sq.as_mut_ptr().add(j0), q);
    }
    let mut finite = _mm256_testz_si256(bad, bad) == 1;
    for i in full..rows {
        let row = &p[i * ld..i * ld + w];
        for (j, (q, &v)) in sq.iter_mut().zip(row).enumerate() {
            finite &= v.is_finite();
            let d = f64::from(v);
            *q += d * d;
            out[(i, j)] = d;
        }
    }
    finite
}
