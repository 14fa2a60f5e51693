//! Exactly rounded `W0 − Σ_k w_k·b_k·a_k`: the definition of W̃0's one rounding, and
//! the certified test that tells when the f64 product already gives it.
//!
//! W̃0 is defined as `RN_dt(x)`, the nearest-even rounding to the base dtype of the
//! *exact* real `x = W0 − Σ_k w_k b_ik a_kj`, with `w_k = fl64(c_e·s_e)` and `b`, `a`
//! the stored factors (formats/gse-adapter.md). A value defined this way does not
//! depend on a summation order, a SIMD width or a library, so the PyTorch loader and
//! `gse` on any CPU rebuild the same bytes from the same factors.
//!
//! Computing it: the f64 product `x̂` (faer, any order) is within a bound `β` of `x`
//! ([`error_bound`], the standard `γ_{r+2}` bound of a dot product, doubled). When no
//! rounding boundary of the dtype lies within `β` of `x̂` ([`certain`]), `RN_dt(x̂)` is
//! `RN_dt(x)`; the rare other elements are summed exactly ([`ExactSum`]: integers of
//! 3,072 bits, where every f64·f32·f32 product is exact) and rounded once.

use crate::io::dtype::FloatDtype;

/// 2⁻⁵², twice the unit roundoff of f64: the margin every bound below is taken with.
const U2: f64 = 2.220446049250313e-16;

/// 3,072-bit two's-complement integer holding a sum in units of 2⁻¹⁴⁰⁰.
const LIMBS: usize = 48;
/// Bit position of 2⁰. The smallest product `2⁻¹⁰⁷⁴·2⁻¹⁴⁹·2⁻¹⁴⁹ = 2⁻¹³⁷²` sits at bit
/// 28; the largest (`< 2¹⁰²⁴·2¹²⁸·2¹²⁸`) below bit 2,680, leaving room for 2³⁰⁰ terms.
const OFFSET: i32 = 1400;

/// An exact sum of f64 values and f64·f32·f32 products.
#[derive(Clone)]
pub struct ExactSum {
    limbs: [u64; LIMBS],
}

impl Default for ExactSum {
    fn default() -> Self {
        ExactSum { limbs: [0; LIMBS] }
    }
}

/// `(mantissa, exponent)` with `x = ±mantissa · 2^exponent`, and the sign.
fn split_f64(x: f64) -> (u64, i32, bool) {
    let bits = x.to_bits();
    let e = ((bits >> 52) & 0x7ff) as i32;
    let frac = bits & ((1u64 << 52) - 1);
    let neg = bits >> 63 == 1;
    if e == 0 {
        (frac, -1074, neg)
    } else {
        (frac | (1u64 << 52), e - 1075, neg)
    }
}

fn split_f32(x: f32) -> (u64, i32, bool) {
    let bits = x.to_bits();
    let e = ((bits >> 23) & 0xff) as i32;
    let frac = u64::from(bits & ((1u32 << 23) - 1));
    let neg = bits >> 31 == 1;
    if e == 0 {
        (frac, -149, neg)
    } else {
        (frac | (1u64 << 23), e - 150, neg)
    }
}

impl ExactSum {
    /// Adds `±mag · 2^exp` (`mag < 2¹²⁸`).
    fn add_scaled(&mut self, mag: u128, exp: i32, negative: bool) {
        if mag == 0 {
            return;
        }
        let pos = (exp + OFFSET) as usize;
        let (idx, sh) = (pos / 64, (pos % 64) as u32);
        // mag · 2^sh as four 64-bit limbs.
        let (lo, hi) = (mag as u64, (mag >> 64) as u64);
        let parts = if sh == 0 {
            [lo, hi, 0, 0]
        } else {
            [lo << sh, (hi << sh) | (lo >> (64 - sh)), hi >> (64 - sh), 0]
        };
        let mut carry = false;
        for (k, limb) in self.limbs[idx..].iter_mut().enumerate() {
            let p = parts.get(k).copied().unwrap_or(0);
            if k >= parts.len() && !carry {
                break;
            }
            if negative {
                let (d, b1) = limb.overflowing_sub(p);
                let (d, b2) = d.overflowing_sub(u64::from(carry));
                *limb = d;
                carry = b1 || b2;
            } else {
                let (s, c1) = limb.overflowing_add(p);
                let (s, c2) = s.overflowing_add(u64::from(carry));
                *limb = s;
                carry = c1 || c2;
            }
        }
    }

    pub fn add_f64(&mut self, x: f64) {
        debug_assert!(x.is_finite());
        let (m, e, neg) = split_f64(x);
        self.add_scaled(u128::from(m), e, neg);
    }

    /// Adds `sign · w·b·a`, exactly (`sign` is `-1.0` or `1.0`).
    pub fn add_product(&mut self, sign: f64, w: f64, b: f32, a: f32) {
        debug_assert!(w.is_finite() && b.is_finite() && a.is_finite());
        let (mw, ew, nw) = split_f64(w);
        let (mb, eb, nb) = split_f32(b);
        let (ma, ea, na) = split_f32(a);
        let mag = u128::from(mw) * u128::from(mb) * u128::from(ma);
        self.add_scaled(mag, ew + eb + ea, (nw ^ nb ^ na) ^ (sign < 0.0));
    }

    /// The sum rounded to odd in f64 (`RO`): the nearest f64 below or above, whichever
    /// has an odd last bit, unless the sum is an f64. Rounding `RO(x)` to a format of
    /// at most 51 bits gives the correct rounding of `x` itself. An exact zero is
    /// `+0.0`; a sum below 2⁻¹⁰⁰⁰ in magnitude (under every dtype's half smallest
    /// subnormal) is `±2⁻¹⁰⁰⁰`, which rounds to a signed zero, as `x` does.
    pub fn round_to_odd(&self) -> f64 {
        let negative = self.limbs[LIMBS - 1] >> 63 == 1;
        let mut mag = self.limbs;
        if negative {
            let mut carry = true;
            for l in mag.iter_mut() {
                let (v, c) = (!*l).overflowing_add(u64::from(carry));
                *l = v;
                carry = c;
            }
        }
        let Some(top_limb) = (0..LIMBS).rev().find(|&k| mag[k] != 0) else {
            return 0.0;
        };
        let top = top_limb as i32 * 64 + 63 - mag[top_limb].leading_zeros() as i32;
        let bit = |p: i32| -> u64 {
            if p < 0 {
                0
            } else {
                (mag[(p / 64) as usize] >> (p % 64)) & 1
            }
        };
        // The 53 bits from `top` down, and whether anything below them is set.
        let low = top - 52;
        let mut m: u64 = 0;
        for p in (low..=top).rev() {
            m = (m << 1) | bit(p);
        }
        let sticky = low > 0 && {
            let (limb, sh) = ((low / 64) as usize, low % 64);
            mag[..limb].iter().any(|&l| l != 0) || (sh > 0 && mag[limb] << (64 - sh) != 0)
        };
        if sticky {
            m |= 1;
        }
        let value_exp = top - OFFSET; // x ∈ [2^value_exp, 2^(value_exp+1))
        let signed = |v: f64| if negative { -v } else { v };
        if value_exp < -1000 {
            return signed(pow2(-1000));
        }
        if value_exp > 1023 {
            return signed(f64::INFINITY);
        }
        // m · 2^(low − OFFSET), exact: two power-of-two steps keep each product normal.
        let k = low - OFFSET;
        let v = (m as f64) * pow2(k + 100) * pow2(-100);
        signed(v)
    }
}

/// `2^k` for `-1022 ≤ k ≤ 1023`.
fn pow2(k: i32) -> f64 {
    debug_assert!((-1022..=1023).contains(&k));
    f64::from_bits(((k + 1023) as u64) << 52)
}

/// An upper bound of `|x̂ − x|` for `x̂ = fl(W0 − ŝ)`, where `ŝ` is an f64 evaluation
/// (any order, FMA or not) of `Σ_k fl(w_k b_k)·a_k` over `r` terms:
/// `|ŝ − s| ≤ (r + 2)·u·Σ_k |w_k b_k|·|a_k|` and `|x̂ − (W0 − ŝ)| ≤ u·|x̂|`, with
/// `u = 2⁻⁵³` doubled for margin. `row_abs` bounds `Σ_k |w_k b_k|·|a_k|` (see
/// `ExpertSum::row_bounds`); `tiny` covers underflow in the products.
#[inline]
pub fn error_bound(xh: f64, r: usize, row_abs: f64, tiny: f64) -> f64 {
    U2 * (xh.abs() + (r as f64 + 2.0) * row_abs) * (1.0 + U2) + tiny
}

/// The fast form of [`certain`] for one row of a product: one comparison and one mask
/// per element, no exponent arithmetic. With `k = 53 − p` the low mantissa bits of
/// an f64 that the dtype drops, `R` their value in `x̂` and `M = 2^(k−1)` the midpoint
/// pattern, and a band `b = 2^(k−15)` (so about 2⁻¹³ of the elements fall in it and go
/// on to [`certain`]), it answers yes when
///
/// - `|x̂| ≥ threshold`, which makes `β ≤ b·2⁻⁵³·|x̂| ≤ b·ulp64(x̂)` and keeps `x̂` in
///   the dtype's normal range, and
/// - `|R − M| > b`: the nearest rounding boundary is then `min(|R − M|, 2^(k−2))·ulp64
///   > b·ulp64 ≥ β` away (`2^(k−2)`: the nearest midpoint of a neighbouring binade).
///
/// Everything else goes to [`certain`], then to the exact sum.
#[derive(Clone, Copy, Debug)]
pub struct RowTest {
    threshold: f64,
    mask: u64,
    near_lo: u64,
    width: u64,
}

impl RowTest {
    /// The test of a row whose bound `row_abs` and underflow term `tiny` are those of
    /// [`error_bound`] for `r` terms.
    pub fn new(dt: FloatDtype, r: usize, row_abs: f64, tiny: f64) -> RowTest {
        let (precision, min_exp) = dt_format(dt);
        let k = 53 - precision as u32;
        let band = 1u64 << (k - 15);
        // ulp64(x̂) ≥ 2⁻⁵³|x̂|, so β ≤ b·ulp64 follows from β ≤ b·2⁻⁵³|x̂|, and with
        // β = U2(1+U2)|x̂| + c that is |x̂| ≥ c / (b·2⁻⁵³ − U2(1+U2)).
        let c = U2 * (1.0 + U2) * (r as f64 + 2.0) * row_abs + tiny;
        let room = band as f64 * 2f64.powi(-53) - U2 * (1.0 + U2);
        let need = c / room * (1.0 + 2f64.powi(-40));
        RowTest {
            threshold: need.max(pow2(min_exp)),
            mask: (1u64 << k) - 1,
            near_lo: (1u64 << (k - 1)) - band,
            width: 2 * band,
        }
    }

    #[inline(always)]
    pub fn certain(&self, xh: f64) -> bool {
        let a = xh.abs();
        // NaN fails the comparison; ±∞ has R = 0, far from M, but is beyond the range
        // check of the caller.
        let r = a.to_bits() & self.mask;
        a >= self.threshold && r.wrapping_sub(self.near_lo) > self.width
    }
}

/// `(precision p, smallest normal exponent)` of a base dtype.
fn dt_format(dt: FloatDtype) -> (i32, i32) {
    match dt {
        FloatDtype::F32 => (24, -126),
        FloatDtype::F16 => (11, -14),
        FloatDtype::Bf16 => (8, -126),
    }
}

/// Whether every real within `beta` of `xh` rounds to the same value of `dt` as `xh`.
///
/// In the binade of `|xh|` the dtype's values are spaced `q` apart (fixed `q` in the
/// subnormal range); its rounding boundaries are the midpoints `(j + ½)·q`. The answer
/// is yes when `beta < q/4` (so the interval reaches at most the neighbouring binade,
/// whose nearest midpoint is at least `q/4` away), the midpoint distance of `xh`
/// exceeds `beta`, and the interval stays on one side of zero (a signed zero).
/// Everything is exact in f64: `|xh|/q` and its fractional part are exact scalings.
#[inline]
pub fn certain(dt: FloatDtype, xh: f64, beta: f64) -> bool {
    let a = xh.abs();
    // NaN β or x̂ fail every comparison: refused, as is anything near zero.
    if a.is_nan() || beta.is_nan() || a <= beta || !a.is_finite() || a < 1e-290 {
        return false;
    }
    let (precision, min_exp) = dt_format(dt);
    let e = ((a.to_bits() >> 52) as i32) - 1023; // a ∈ [2^e, 2^(e+1)), a normal f64
    let qe = e.max(min_exp) - (precision - 1);
    let q = pow2(qe);
    if beta >= 0.25 * q {
        return false;
    }
    // t < 2^precision: truncating through u64 is its floor, without the libm call
    // that `f64::floor` compiles to on baseline x86-64 (no SSE4.1 `roundsd`).
    let t = a * pow2(-qe);
    let frac = t - (t as u64) as f64;
    (frac - 0.5).abs() * q > beta
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exact(terms: &[(f64, f32, f32)], w0: f32) -> f64 {
        let mut s = ExactSum::default();
        s.add_f64(w0 as f64);
        for &(w, b, a) in terms {
            s.add_product(-1.0, w, b, a);
        }
        s.round_to_odd()
    }

    #[test]
    fn exact_sums_of_representable_values() {
        // 3 − 1·2·0.5 = 2 exactly; 0.75 − 0.25·1·3 = 0 (+0.0).
        assert_eq!(exact(&[(1.0, 2.0, 0.5)], 3.0), 2.0);
        let z = exact(&[(0.25, 1.0, 3.0)], 0.75);
        assert_eq!(z.to_bits(), 0.0f64.to_bits());
        // Subnormal factors: 2⁻¹⁰⁷⁴·2⁻¹⁴⁹·2⁻¹⁴⁹ cannot be lost: 0 − it is negative.
        let tiny = exact(
            &[(f64::from_bits(1), f32::from_bits(1), f32::from_bits(1))],
            0.0,
        );
        assert!(tiny < 0.0 && tiny.abs() == 2f64.powi(-1000));
    }

    #[test]
    fn round_to_odd_keeps_what_f64_loses() {
        // 1 + 2⁻⁶⁰ is not an f64: RO gives the odd neighbour 1 + 2⁻⁵², and
        // 1 − 2⁻⁶⁰ gives 1 − 2⁻⁵³ (the odd neighbour below 1, in the lower binade).
        let up = exact(&[(-(2f64.powi(-60)), 1.0, 1.0)], 1.0);
        assert_eq!(up, 1.0 + 2f64.powi(-52));
        let down = exact(&[(2f64.powi(-60), 1.0, 1.0)], 1.0);
        assert_eq!(down, 1.0 - 2f64.powi(-53));
        // Cancellation: 2⁹⁰·1·1 − 2⁹⁰·1·1 + 2⁻¹⁰⁰ leaves only 2⁻¹⁰⁰ (here W0 = 0 and the
        // terms are +2⁹⁰, −2⁹⁰, −2⁻¹⁰⁰ with the subtraction's sign).
        let c = exact(
            &[
                (-(2f64.powi(90)), 1.0, 1.0),
                (2f64.powi(90), 1.0, 1.0),
                (-(2f64.powi(-100)), 1.0, 1.0),
            ],
            0.0,
        );
        assert_eq!(c, 2f64.powi(-100));
        // Negative results: 1 − 3·1·1 = −2.
        assert_eq!(exact(&[(3.0, 1.0, 1.0)], 1.0), -2.0);
    }

    #[test]
    fn the_row_test_never_says_yes_where_the_full_test_says_no() {
        // Values on, near and far from bf16/f16/f32 midpoints, β from tiny to large:
        // a yes of the fast test must be a yes of `certain` with the bound it assumes.
        let mut checked = 0;
        for dt in [FloatDtype::Bf16, FloatDtype::F16, FloatDtype::F32] {
            let (p, _) = dt_format(dt);
            for row_abs in [0.0, 1e-6, 1.0, 1e3] {
                let t = RowTest::new(dt, 16, row_abs, 1e-300);
                for base in [1.0f64, 0.75, 3.0e-3, 1.0e-5] {
                    let e = base.log2().floor() as i32;
                    let q = 2f64.powi(e - (p - 1));
                    for off in [0.0, 0.5, 0.5 + 1e-12, 0.25, 0.499_999, 1e-9] {
                        for sign in [1.0, -1.0] {
                            let xh = sign * (base + off * q);
                            if t.certain(xh) {
                                checked += 1;
                                let beta = error_bound(xh, 16, row_abs, 1e-300);
                                assert!(certain(dt, xh, beta), "{dt:?} {xh:e} {row_abs}");
                            }
                        }
                    }
                }
            }
        }
        assert!(checked > 50, "the fast test said yes only {checked} times");
        // On a midpoint it is always a no.
        let t = RowTest::new(FloatDtype::Bf16, 16, 0.0, 1e-300);
        assert!(!t.certain(1.0 + 2f64.powi(-8)));
        assert!(t.certain(1.0 + 2f64.powi(-9)));
        // Just outside the band (b = 2³⁰ ulps for bf16) it is a yes, just inside a no.
        let mid = 1.0 + 2f64.powi(-8);
        assert!(t.certain(mid + 2f64.powi(30 - 52) * 1.5));
        assert!(!t.certain(mid + 2f64.powi(30 - 52) * 0.5));
    }

    #[test]
    fn certainty_at_and_near_midpoints() {
        // bf16 at 1: q = 2⁻⁷, midpoint 1 + 2⁻⁸. x̂ on the midpoint is never certain;
        // 1 + 2⁻⁹ with β = 2⁻¹¹ is (distance 2⁻⁹ > β), with β = 2⁻⁹ it is not.
        let bf = FloatDtype::Bf16;
        assert!(!certain(bf, 1.0 + 2f64.powi(-8), 1e-300));
        assert!(certain(bf, 1.0 + 2f64.powi(-9), 2f64.powi(-11)));
        assert!(!certain(bf, 1.0 + 2f64.powi(-9), 2f64.powi(-9)));
        // β ≥ q/4 is refused whatever the position.
        assert!(!certain(bf, 1.0, 2f64.powi(-9)));
        // Intervals reaching zero are refused (the sign of a zero result).
        assert!(!certain(FloatDtype::F32, 1e-30, 2e-30));
        assert!(!certain(FloatDtype::F32, 0.0, 0.0));
        // f16 subnormal range: q = 2⁻²⁴ fixed; 3·2⁻²⁴ sits on a value, 3.5·2⁻²⁴ on a midpoint.
        let h = FloatDtype::F16;
        assert!(certain(h, 3.0 * 2f64.powi(-24), 2f64.powi(-30)));
        assert!(!certain(h, 3.5 * 2f64.powi(-24), 2f64.powi(-40)));
    }
}
