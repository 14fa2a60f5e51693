//! The kernels against their definition, at every level.

use super::*;
use crate::util::rng::Rng;
use crate::util::simd::detected;

/// The definition, one element at a time: `fma` chains over the shared index.
fn reference<E: Elem>(form: Form, a: &[f32], m: usize, n: usize, x: &[E], w: usize) -> Vec<E> {
    let (outs, len) = match form {
        Form::Rows => (m, n),
        Form::Cols => (n, m),
    };
    let mut out = vec![E::default(); outs * w];
    for o in 0..outs {
        for j in 0..w {
            let mut c = E::default();
            for t in 0..len {
                let av = match form {
                    Form::Rows => a[o * n + t],
                    Form::Cols => a[t * n + o],
                };
                c = E::fma(av, x[t * w + j], c);
            }
            out[o * w + j] = c;
        }
    }
    out
}

/// Every level against [`reference`], bit for bit, on shapes around the tiles
/// (1–16 rows), the bands (8 rows; their steps of two pairs of output rows end in an
/// odd row for 9, in a pair and an odd row for 11, in a pair for 14), the groups (w up
/// to 2·GROUP + 1) and the chain blocks (a chain of 600 crosses COLS_CHAIN_BLOCK twice;
/// 4200 output rows of `Aᵀ·Y` are the bands' two blocks of 2112 and 2088).
fn same_at_every_level<E: Elem + PartialEq + core::fmt::Debug>(
    bits: impl Fn(E) -> u64,
    from: impl Fn(f64) -> E,
) {
    let levels: Vec<Level> = [Level::Baseline, Level::Avx2, Level::Avx512]
        .into_iter()
        .filter(|&l| l <= detected())
        .collect();
    let mut rng = Rng::new(7);
    for &(m, n) in &[
        (1, 1),
        (5, 3),
        (17, 9),
        (19, 11),
        (9, 14),
        (33, 600),
        (600, 20),
        (11, 4200),
    ] {
        let a: Vec<f32> = (0..m * n).map(|_| rng.normal() as f32).collect();
        for w in [1, 4, 7, 8, 12, 16, 24, 31, 32, 40, 65] {
            for form in [Form::Rows, Form::Cols] {
                let (rows_x, outs) = if form == Form::Rows { (n, m) } else { (m, n) };
                let x: Vec<E> = (0..rows_x * w).map(|_| from(rng.normal())).collect();
                let want = reference(form, &a, m, n, &x, w);
                for &at in &levels {
                    let ld = stride_at::<E>(at, w);
                    let mut xp = vec![E::default(); rows_x * ld];
                    for (d, s) in xp.chunks_exact_mut(ld).zip(x.chunks_exact(w)) {
                        d[..w].copy_from_slice(s);
                    }
                    let mut got = vec![from(f64::NAN); outs * ld];
                    run(form, at, &a, m, n, &xp, w, ld, &mut got);
                    let same =
                        (0..outs * w).all(|e| bits(got[e / w * ld + e % w]) == bits(want[e]));
                    assert!(same, "{m}×{n}, w {w}, {form:?} at {at:?}");
                }
            }
        }
    }
}

#[test]
fn every_level_computes_the_same_fma_chains_bit_for_bit() {
    same_at_every_level::<f32>(|v| u64::from(v.to_bits()), |v| v as f32);
    same_at_every_level::<f64>(f64::to_bits, |v| v);
}

#[test]
fn products_match_exact_sums_within_f32_rounding() {
    // Small integers: every partial sum is an integer below 2²⁴, exact in f32 (and
    // f64), so the products must equal the integer matrix product computed here in i64.
    let (m, n, w) = (19, 37, 24);
    let ai: Vec<i64> = (0..m * n).map(|i| (i as i64 * 7919) % 11 - 5).collect();
    let xi: Vec<i64> = (0..n * w).map(|i| (i as i64 * 104729) % 13 - 6).collect();
    let yi: Vec<i64> = (0..m * w).map(|i| (i as i64 * 1299709) % 9 - 4).collect();
    let a: Vec<f32> = ai.iter().map(|&z| z as f32).collect();
    check::<f32>(&ai, &xi, &yi, &a, m, n, w, |z| z as f32, |v| v as f64);
    check::<f64>(&ai, &xi, &yi, &a, m, n, w, |z| z as f64, |v| v);
}

#[allow(clippy::too_many_arguments)]
fn check<E: Elem>(
    ai: &[i64],
    xi: &[i64],
    yi: &[i64],
    a: &[f32],
    m: usize,
    n: usize,
    w: usize,
    from: impl Fn(i64) -> E,
    to: impl Fn(E) -> f64,
) {
    let ld = stride::<E>(w);
    // Blocks stored with row stride ld, zero beyond w.
    let pad = |v: &[i64]| -> Vec<E> {
        let rows = v.len() / w;
        (0..rows * ld)
            .map(|e| {
                if e % ld < w {
                    from(v[e / ld * w + e % ld])
                } else {
                    E::default()
                }
            })
            .collect()
    };
    let (x, y) = (pad(xi), pad(yi));
    let mut ax = vec![E::default(); m * ld];
    rows(a, m, n, &x, w, ld, &mut ax);
    let mut aty = vec![E::default(); n * ld];
    cols(a, m, n, &y, w, ld, &mut aty);
    for i in 0..m {
        for j in 0..w {
            let e: i64 = (0..n).map(|k| ai[i * n + k] * xi[k * w + j]).sum();
            assert_eq!(to(ax[i * ld + j]), e as f64, "A·X[{i}, {j}]");
        }
    }
    for k in 0..n {
        for j in 0..w {
            let e: i64 = (0..m).map(|i| ai[i * n + k] * yi[i * w + j]).sum();
            assert_eq!(to(aty[k * ld + j]), e as f64, "Aᵀ·Y[{k}, {j}]");
        }
    }
}

#[test]
fn block_rows_lays_a_column_major_block_out_by_rows() {
    // 130 rows cross two of the 64-row blocks; the column view of a wider matrix is
    // contiguous, its transpose's columns are not (the strided path).
    let x = faer::Mat::<f64>::from_fn(130, 7, |i, j| (i * 10 + j) as f64);
    for (view, w) in [
        (x.as_ref().subcols(1, 5), 5),
        (x.as_ref().transpose(), 130usize),
    ] {
        let rows = view.nrows();
        let ld = w.next_multiple_of(8);
        let mut dst = vec![f32::NAN; rows * ld];
        block_rows(view, ld, |v| v as f32, &mut dst);
        assert_rows_of(&dst, view, ld);
    }
}

/// `dst` is `x` rounded to f32, row-major with stride `ld`, 0 beyond x's columns.
fn assert_rows_of(dst: &[f32], x: faer::MatRef<'_, f64>, ld: usize) {
    let (rows, w) = x.shape();
    for i in 0..rows {
        for j in 0..ld {
            let want = if j < w { x[(i, j)] as f32 } else { 0.0 };
            assert_eq!(
                dst[i * ld + j].to_bits(),
                want.to_bits(),
                "({i}, {j}) of {rows}×{w}"
            );
        }
    }
}

#[test]
fn the_f32_layouts_are_their_definitions_bit_for_bit() {
    // 130 rows: 16 tiles of 8 and 2 rows left; widths that take the tiles (multiples of
    // 8) and one that does not.
    let mut rng = Rng::new(11);
    for w in [5usize, 8, 16, 24, 40] {
        let rows = 130;
        let ld = w.next_multiple_of(8);
        let x = faer::Mat::<f64>::from_fn(rows, w, |_, _| rng.normal());
        let mut got = vec![f32::NAN; rows * ld];
        block_rows_f32(x.as_ref(), ld, &mut got);
        assert_rows_of(&got, x.as_ref(), ld);
        // Back: the values in f64, the squares summed over the rows in order.
        let p: Vec<f32> = (0..rows * ld)
            .map(|e| {
                if e % ld < w {
                    rng.normal() as f32
                } else {
                    f32::NAN
                }
            })
            .collect();
        let (out, sq, finite) = columns_f64(&p, rows, w, ld);
        assert!(finite, "w {w}");
        for j in 0..w {
            let mut want = 0.0f64;
            for i in 0..rows {
                let d = f64::from(p[i * ld + j]);
                assert_eq!(out[(i, j)].to_bits(), d.to_bits(), "p ({i}, {j}), w {w}");
                want += d * d;
            }
            assert_eq!(
                sq[j].to_bits(),
                want.to_bits(),
                "column {j}'s squares, w {w}"
            );
        }
        // One infinity, in a tile and in the rows left, is seen.
        for i in [77, 129] {
            let mut bad = p.clone();
            bad[i * ld + w - 1] = f32::INFINITY;
            assert!(!columns_f64(&bad, rows, w, ld).2, "row {i}, w {w}");
        }
    }
}
