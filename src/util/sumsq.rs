//! `Σ x²` of f32 or f64 values in f64, in a fixed order: element `i` (counted over everything
//! added) goes to lane `i mod 16`, each lane in element order, and the lanes are added
//! pairwise at the end. Sixteen independent chains instead of one (a single f64 chain
//! costs an add's latency per element: 28 ms of a 9728×2560 weight, measured), two
//! vectors of eight: the decode's `‖W0‖_F` took 3.2 % of the f32 tiles' samples in an
//! adapter-only init of the full 4B with one vector of eight lanes, 2.0 % with two
//! (32 lanes in one array were kept on the stack and took 16 %). The same bits at
//! every `--simd` level, and whether the values arrive at once or in chunks.

use crate::util::simd::dispatch;

const LANES: usize = 16;

/// A running [`sum_of_squares`], fed chunk by chunk ([`SquareSum::add`]).
#[derive(Clone, Debug, Default)]
pub struct SquareSum {
    lanes: [f64; LANES],
    seen: usize,
}

impl SquareSum {
    /// Adds the squares of `x`, the next values in order.
    pub fn add<T: Copy + Into<f64>>(&mut self, x: &[T]) {
        // Up to the next multiple of 16 values one at a time, then 16 lanes at once.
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
                // Two arrays of eight lanes (0–7, 8–15), each one vector register; one
                // array of 32 lanes was kept on the stack (module doc).
                let (mut lo, mut hi) = ([0.0f64; 8], [0.0f64; 8]);
                lo.copy_from_slice(&lanes[..8]);
                hi.copy_from_slice(&lanes[8..]);
                let mut chunks = rest.chunks_exact(LANES);
                for c in &mut chunks {
                    let (cl, ch) = c.split_at(8);
                    for (a, &v) in lo.iter_mut().zip(cl) {
                        let v: f64 = v.into();
                        *a += v * v;
                    }
                    for (a, &v) in hi.iter_mut().zip(ch) {
                        let v: f64 = v.into();
                        *a += v * v;
                    }
                }
                for (a, &v) in lo.iter_mut().chain(hi.iter_mut()).zip(chunks.remainder()) {
                    let v: f64 = v.into();
                    *a += v * v;
                }
                lanes[..8].copy_from_slice(&lo);
                lanes[8..].copy_from_slice(&hi);
            },
        );
        self.seen += x.len();
    }

    /// The sum of everything added.
    pub fn total(&self) -> f64 {
        let l = &self.lanes;
        let eight = |o: usize| {
            ((l[o] + l[o + 1]) + (l[o + 2] + l[o + 3]))
                + ((l[o + 4] + l[o + 5]) + (l[o + 6] + l[o + 7]))
        };
        eight(0) + eight(8)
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
        // Against the definition, written out here: 16 lane sums, then the pairwise
        // tree (pairs, pairs of pairs, …, four levels).
        let mut level = vec![0.0f64; 16];
        for (i, &v) in x.iter().enumerate() {
            level[i % 16] += f64::from(v) * f64::from(v);
        }
        while level.len() > 1 {
            level = level.chunks(2).map(|p| p[0] + p[1]).collect();
        }
        let want = level[0];
        assert_eq!(whole.to_bits(), want.to_bits());
        for step in [1, 3, 5, 8, 13, 15, 16, 17, 64, 999] {
            let mut s = SquareSum::default();
            for c in x.chunks(step) {
                s.add(c);
            }
            assert_eq!(s.total().to_bits(), whole.to_bits(), "chunks of {step}");
        }
    }
}
