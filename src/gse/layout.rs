//! How one target's rank is split into experts, and which spectrum slice each owns.
//!
//! `r = G·r_g + E·d` with the even split `r_g = d = r / (G + E)`; expert `e` (generalized
//! first) owns the singular components `[c0, c0 + rank_e)` of `W0 = U Σ Vᵀ`
//! ([`ExpertLayout::slice`]). Every verb, the budget and the adapter format read the
//! layout from here.

use crate::error::{Error, Result};

/// How one target's rank `r` is split into experts: `G` generalized experts of rank
/// `r_g` (always on) and `E` specialized experts of rank `d` (routed, top-`k`), with
/// `r = G·r_g + E·d`.
///
/// gse uses the even split `r_g = d = r / (G + E)` (the paper: `r = 16`, 8 experts,
/// `G = 1` → rank 2 each, `E = 7`, `k = 2`), so `r` must be a positive multiple of
/// `G + E`. Components are numbered from the top of the spectrum: generalized expert
/// `j` owns singular components `j·r_g .. (j+1)·r_g`, specialized expert `i` owns
/// `G·r_g + i·d .. G·r_g + (i+1)·d` (0-based, half-open).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct ExpertLayout {
    /// Total rank per target, `G·r_g + E·d`.
    pub rank: usize,
    /// `G + E`.
    pub num_experts: usize,
    /// `G`.
    pub num_generalized: usize,
    /// `E`.
    pub num_specialized: usize,
    /// `r_g`.
    pub generalized_rank: usize,
    /// `d`.
    pub specialized_rank: usize,
    /// Specialized experts routed per token, `1 ≤ k ≤ E` (`0` when `E = 0`).
    pub top_k: usize,
}

impl ExpertLayout {
    /// Splits `rank` over `experts` experts of which `generalized` are generalized.
    ///
    /// Errors ([`Error::Usage`], exit 2) unless `experts ≥ 1`, `generalized ≤ experts`,
    /// `rank` is a positive multiple of `experts`, and `1 ≤ top_k ≤ E` (with no
    /// specialized experts there is nothing to route and `top_k` must be 0).
    pub fn new(rank: usize, experts: usize, generalized: usize, top_k: usize) -> Result<Self> {
        if experts == 0 {
            return Err(Error::Usage("`--experts` must be at least 1".into()));
        }
        if generalized > experts {
            return Err(Error::Usage(format!(
                "`--generalized` {generalized} exceeds `--experts` {experts}"
            )));
        }
        if rank == 0 || !rank.is_multiple_of(experts) {
            let below = rank / experts * experts;
            // The multiple above may not exist (near usize::MAX): never suggest a wrap.
            let such_as = match (below, below.checked_add(experts)) {
                (0, Some(above)) => above.to_string(),
                (_, Some(above)) => format!("{below} or {above}"),
                (_, None) => below.to_string(),
            };
            return Err(Error::Usage(format!(
                "`--rank` {rank} cannot be split evenly over {experts} experts \
                 (r = G·r_g + E·d with r_g = d = r / (G + E)); use a multiple of {experts} such as {such_as}"
            )));
        }
        let specialized = experts - generalized;
        if specialized == 0 && top_k != 0 {
            return Err(Error::Usage(format!(
                "`--top-k` {top_k} routes specialized experts, but all {experts} experts are generalized; pass `--top-k 0`"
            )));
        }
        if specialized > 0 && (top_k == 0 || top_k > specialized) {
            return Err(Error::Usage(format!(
                "`--top-k` {top_k} must be between 1 and the {specialized} specialized experts \
                 (`--experts` {experts} − `--generalized` {generalized})"
            )));
        }
        let per_expert = rank / experts;
        Ok(ExpertLayout {
            rank,
            num_experts: experts,
            num_generalized: generalized,
            num_specialized: specialized,
            generalized_rank: per_expert,
            specialized_rank: per_expert,
            top_k,
        })
    }

    /// Adapter parameters of one target `[m, n]`: `r·(m+n)` (`None` beyond 64 bits).
    pub fn adapter_params(&self, shape: [usize; 2]) -> Option<u64> {
        (shape[0] as u64)
            .checked_add(shape[1] as u64)?
            .checked_mul(self.rank as u64)
    }

    /// Router parameters of one target `[m, n]`: `E·n` (`None` beyond 64 bits).
    pub fn router_params(&self, shape: [usize; 2]) -> Option<u64> {
        (self.num_specialized as u64).checked_mul(shape[1] as u64)
    }

    /// `(first component, rank)` of expert `e`'s spectrum slice (0-based), generalized
    /// experts first: `j·r_g` for generalized `j < G`, `G·r_g + i·d` for specialized `i`.
    pub fn slice(&self, e: usize) -> (usize, usize) {
        let (g, rg, d) = (
            self.num_generalized,
            self.generalized_rank,
            self.specialized_rank,
        );
        if e < g {
            (e * rg, rg)
        } else {
            (g * rg + (e - g) * d, d)
        }
    }

    /// The slices of all `G + E` experts, generalized first.
    pub fn slices(&self) -> Vec<(usize, usize)> {
        (0..self.num_experts).map(|e| self.slice(e)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_split() {
        let l = ExpertLayout::new(16, 8, 1, 2).unwrap();
        assert_eq!(
            (
                l.num_generalized,
                l.num_specialized,
                l.generalized_rank,
                l.specialized_rank
            ),
            (1, 7, 2, 2)
        );
        assert_eq!(l.slice(0), (0, 2));
        assert_eq!(l.slice(1), (2, 2));
        assert_eq!(l.slice(7), (14, 2));
        // r(m+n) and E·n on a [10, 3] weight: 16·13 and 7·3.
        assert_eq!(l.adapter_params([10, 3]), Some(208));
        assert_eq!(l.router_params([10, 3]), Some(21));
    }

    #[test]
    fn ablation_splits() {
        // w/o generalized: 8 specialized of rank 2.
        let l = ExpertLayout::new(16, 8, 0, 2).unwrap();
        assert_eq!((l.num_specialized, l.specialized_rank), (8, 2));
        assert_eq!(l.slice(0), (0, 2));
        // w/o specialized: 8 generalized, nothing routed, no router.
        let l = ExpertLayout::new(16, 8, 8, 0).unwrap();
        assert_eq!(l.router_params([10, 3]), Some(0));
        assert_eq!(l.slice(7), (14, 2));
        // 2 generalized + 2 specialized of rank 4.
        let l = ExpertLayout::new(16, 4, 2, 1).unwrap();
        assert_eq!(l.slice(1), (4, 4));
        assert_eq!(l.slice(3), (12, 4));
    }

    #[test]
    fn invalid_splits_are_usage_errors() {
        for (r, e, g, k) in [
            (16, 0, 0, 0), // no experts
            (16, 8, 9, 2), // more generalized than experts
            (15, 8, 1, 2), // 15 not a multiple of 8
            (4, 8, 1, 2),  // rank below one per expert
            (0, 8, 1, 2),  // zero rank
            (16, 8, 1, 0), // nothing routed
            (16, 8, 1, 8), // top-k above E = 7
            (16, 8, 8, 2), // top-k with no specialized experts
        ] {
            let err = ExpertLayout::new(r, e, g, k).unwrap_err();
            assert!(matches!(err, Error::Usage(_)), "{r} {e} {g} {k}: {err}");
        }
        // Near usize::MAX the multiple above would wrap to 0: only the one below.
        let msg = ExpertLayout::new(usize::MAX, 8, 1, 2)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains(&format!("such as {}", usize::MAX / 8 * 8)),
            "{msg}"
        );
        assert!(!msg.contains(" or 0"), "{msg}");
        let msg = ExpertLayout::new(15, 8, 1, 2).unwrap_err().to_string();
        assert!(
            msg.contains("`--rank` 15") && msg.contains("8 or 16"),
            "{msg}"
        );
    }
}
