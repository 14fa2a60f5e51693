//! `Σ x²` of f32 or f64 values in f64, in a fixed order: element `i` (counted over everything
//! added) goes to lane `i mod 8`, each lane in element order, and the lanes are added
//! pairwise at the end. Eight independent chains instead of one (a single f64 chain
//! costs an add's latency per element: 28 ms of a 9728×2560 weight, measured); the same
//! bits at every `--simd` level, and whether the values arrive at once or in chunks.

use crate::util::simd::dispatch;

const LANES: usize = 8;

/// A running [`sum_of_squares`], fed chunk by chunk ([`SquareSum::add`]).
#[derive(Clone, Debug, Default)]
pub struct SquareSum {
    lanes: [f64; LANES],
    seen: usize,
}

impl SquareSum {
    /// Adds the squares of `x`, the next values in order.
    pub fn add<T: Copy + Into<f64>>(&mut self, x: &[T]) {
        // Up to the next multiple of 8 values one at a time, then 8 lanes at once.
        let head = ((LANES - self.seen % LANES) % LANES).min(x.len());
        for (i, &v) in x[..head].iter().enumerate() {
            let v: f64 = v.into();
            self.lanes[(self.seen + i) % LANES] += v * v;
        }
        let rest = &x[head..];
        let lanes = &mut self.lanes;
        dispatch(
            #[inline(always)]
            || {
                let mut acc = *lanes;
                let mut chunks = rest.chunks_exact(LANES);
                for c in &mut chunks {
                    for (a, &v) in acc.iter_mut().zip(c) {
                        let v: f64 = v.into();
                        *a += v * v;
                    }
                }
                for (a, &v) in acc.iter_mut().zip(chunks.remainder()) {
                    let v: f64 = v.into();
                    *a += v * v;
                }
                *lanes = acc;
            },
        );
        self.seen += x.len();
    }

    /// The sum of everything added.
    pub fn total(&self) -> f64 {
        let [a0, a1, a2, a3, a4, a5, a6, a7] = self.lanes;
        ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7))
    }
}

/// `Σ x²` in f64, in [`SquareSum`]'s order.
pub fn sum_of_squares<T: Copy + Into<f64>>(x: &[T]) -> f64 {
    let mut s = SquareSum::default();
    s.add(x);
    s.total()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sum_of_squares_is_exact_on_integers_and_covers_the_remainder() {
        // Σ_{i=1}^{n} i² = n(n+1)(2n+1)/6; every partial sum is an integer below 2⁵³,
        // so the f64 lanes are exact whatever the order. n = 1003 leaves a remainder of 3.
        for n in [0u64, 1, 7, 8, 9, 1003] {
            let x: Vec<f32> = (1..=n).map(|i| i as f32).collect();
            assert_eq!(
                sum_of_squares(&x),
                (n * (n + 1) * (2 * n + 1) / 6) as f64,
                "n = {n}"
            );
        }
    }

    #[test]
    fn chunks_of_any_size_give_the_bits_of_one_call() {
        // Values whose squares round (not integers), so that the lane of each element
        // matters: every split must keep element i in lane i mod 8, in order.
        let x: Vec<f32> = (0..1000)
            .map(|i| ((i * 7919) % 1013) as f32 / 97.0 - 5.0)
            .collect();
        let whole = sum_of_squares(&x);
        // Against the definition, written out here: lane sums, then the pairwise tree.
        let mut lanes = [0.0f64; 8];
        for (i, &v) in x.iter().enumerate() {
            lanes[i % 8] += f64::from(v) * f64::from(v);
        }
        let [a0, a1, a2, a3, a4, a5, a6, a7] = lanes;
        let want = ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7));
        assert_eq!(whole.to_bits(), want.to_bits());
        for step in [1, 3, 5, 8, 13, 64, 999] {
            let mut s = SquareSum::default();
            for c in x.chunks(step) {
                s.add(c);
            }
            assert_eq!(s.total().to_bits(), whole.to_bits(), "chunks of {step}");
        }
    }
}
