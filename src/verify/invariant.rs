//! `E[W_eq] = W0` at init, the storage bound of W̃0's one rounding, the rounding itself,
//! and the reference convention's gap per target kind.

use super::*;

/// E[W_eq] against W0, the storage bound and the rounding of W̃0, in f64 row blocks.
#[allow(clippy::too_many_arguments)]
pub(super) fn invariant(
    cx: &Cx,
    t: &Target,
    tb: &TensorInfo,
    (bdt, stored): (FloatDtype, &StoredWt<'_>),
    f: &TargetFactors,
    w0: &[f32],
    tc: &mut TargetCheck,
    fails: &mut Vec<Failure>,
) -> Result<()> {
    let cfg = cx.cfg;
    let (m, n) = (t.shape[0], t.shape[1]);
    let module = t.module.as_str();
    let experts = cfg.num_experts;
    let c: Vec<f64> = (0..experts).map(|e| residual_weight(cfg, e)).collect();
    let gapc: Vec<f64> = (0..experts)
        .map(|e| c[e] - expected_weight(cfg, e))
        .collect();
    let res_sum = ExpertSum::new(cfg, f, &c);
    let gap_sum = gapc
        .iter()
        .any(|&x| x != 0.0)
        .then(|| ExpertSum::new(cfg, f, &gapc));
    let rows = rows_per_block(m, n);
    let mut wt = vec![0f32; rows * n];
    let mut res = vec![0f64; rows * n];
    let mut gap = vec![0f64; if gap_sum.is_some() { rows * n } else { 0 }];
    let mut acc = Acc::default();
    stored.rows(rows, n * bdt.size(), |r0, bytes| {
        let nr = bytes.len() / (n * bdt.size()).max(1);
        let wt = &mut wt[..nr * n];
        bdt.decode_into(bytes, wt);
        res_sum.rows(r0, nr, &mut res[..nr * n]);
        if let Some(g) = &gap_sum {
            g.rows(r0, nr, &mut gap[..nr * n]);
        }
        let w0b = &w0[r0 * n..(r0 + nr) * n];
        let gapb: Option<&[f64]> = gap_sum.as_ref().map(|_| &gap[..nr * n]);
        acc.block(bdt, r0 * n, wt, w0b, &res[..nr * n], gapb);
        std::ops::ControlFlow::Continue(())
    })?;
    let Acc {
        mut st,
        dev_sq,
        dev_max,
        es_sq,
        hu_sq,
        w0_sq,
        g_sq,
        g_max,
        worst_violation,
        first_mismatch,
        non_finite,
        ..
    } = acc.total();
    let rel = |sq: f64| {
        if w0_sq > 0.0 {
            (sq / w0_sq).sqrt()
        } else if sq > 0.0 {
            f64::INFINITY
        } else {
            0.0
        }
    };
    st.rel_fro = rel(es_sq);
    st.bound_rel_fro = rel(hu_sq);
    tc.max_abs_error = Some(dev_max);
    tc.rel_fro_error = Some(rel(dev_sq));
    if gap_sum.is_some() {
        tc.gap = Some(Gap {
            fro: g_sq.sqrt(),
            rel_fro: rel(g_sq),
            max_abs: g_max,
        });
    }
    let file = cx.base_file(tb);
    if let Some((idx, x)) = non_finite {
        fails.push(fail(
            Check::Finite,
            target_label(t),
            &file,
            Some(module),
            format!("W̃0 element {} is {x}", at(idx, n)),
        ));
    }
    if let Some((idx, wtv, y)) = first_mismatch {
        fails.push(fail(
            Check::Rounding,
            target_label(t),
            &file,
            Some(module),
            format!(
                "{} of {} W̃0 elements are not round(W0 − W_res) to {bdt} within one ulp; first at {}: stored {wtv:e}, expected {y:e}",
                st.rounding_mismatches,
                m * n,
                at(idx, n)
            ),
        ));
    }
    if let Some((idx, ratio, es)) = worst_violation {
        let what = if tc.gap.is_some() {
            "E[W_eq] + gap = W0"
        } else {
            "E[W_eq] = W0"
        };
        fails.push(fail(
            Check::Invariant,
            target_label(t),
            &file,
            Some(module),
            format!(
                "{what} fails beyond the storage bound ½ulp(W̃0) at {} of {} elements; worst at {}: error {es:.3e} is {ratio:.3e} × its bound",
                st.violations,
                m * n,
                at(idx, n)
            ),
        ));
    }
    tc.storage = Some(st);
    Ok(())
}

/// The reference convention's gap aggregated per target kind (`None` without a gap).
pub(super) fn reference_gap(
    cfg: &AdapterConfig,
    per_target: &[TargetCheck],
) -> Option<ReferenceGap> {
    // kind → (targets, Σ‖gap‖², Σ‖W0‖², max rel, max abs)
    let mut kinds: BTreeMap<&str, (usize, f64, f64, f64, f64)> = BTreeMap::new();
    for t in per_target {
        let Some(g) = &t.gap else { continue };
        let w0 = if g.rel_fro > 0.0 {
            g.fro / g.rel_fro
        } else {
            0.0
        };
        let k = kinds.entry(&t.kind).or_default();
        k.0 += 1;
        k.1 += g.fro * g.fro;
        k.2 += w0 * w0;
        k.3 = k.3.max(g.rel_fro);
        k.4 = k.4.max(g.max_abs);
    }
    if kinds.is_empty() {
        return None;
    }
    let by_kind: Vec<KindGap> = kinds
        .into_iter()
        .map(|(kind, (n, gsq, wsq, max_rel, max_abs))| KindGap {
            kind: kind.to_string(),
            targets: n,
            rel_fro: if wsq > 0.0 { (gsq / wsq).sqrt() } else { 0.0 },
            max_rel_fro: max_rel,
            max_abs,
        })
        .collect();
    Some(ReferenceGap {
        formula: "W0 − E[W_eq] = Σ_e (init_cof − w_e)·s_e·B_e·A_e with w_e = 1/G, 1/E; \
                  = (1 − 1/E)·(1/ρ)·Σ_i U_i Σ_i V_iᵀ for G = 1, init_cof = 1"
            .into(),
        rho: cfg.rho.unwrap_or(1.0),
        max_rel_fro: by_kind.iter().map(|k| k.max_rel_fro).fold(0.0, f64::max),
        by_kind,
    })
}

/// Lanes of the vectorized pass ([`Acc::block`]).
const LANES: usize = 8;
/// `1 − 2⁻⁵⁰`, below one by more than two roundings ([`Lanes::add`]).
const BELOW_ONE: f64 = 1.0 - 1.0 / (1u64 << 50) as f64;

/// The running sums and maxima of [`invariant`] over a target's elements.
#[derive(Default)]
struct Acc {
    st: Storage,
    dev_sq: f64,
    dev_max: f64,
    es_sq: f64,
    hu_sq: f64,
    w0_sq: f64,
    g_sq: f64,
    g_max: f64,
    worst_violation: Option<(usize, f64, f64)>,
    first_mismatch: Option<(usize, f32, f32)>,
    non_finite: Option<(usize, f32)>,
    /// Per-lane sums and maxima of the chunks with nothing to report.
    lanes: Lanes,
}

#[derive(Clone, Copy, Default)]
struct Lanes {
    es_sq: [f64; LANES],
    hu_sq: [f64; LANES],
    w0_sq: [f64; LANES],
    dev_sq: [f64; LANES],
    g_sq: [f64; LANES],
    max_abs: [f64; LANES],
    bound_max_abs: [f64; LANES],
    dev_max: [f64; LANES],
    g_max: [f64; LANES],
    ratio: [f64; LANES],
}

/// `max` of two finite values (no NaN handling, so it vectorizes).
#[inline(always)]
fn fmax(a: f64, b: f64) -> f64 {
    if a > b {
        a
    } else {
        b
    }
}

impl Lanes {
    /// A chunk with nothing to report, lane by lane. Without a gap (`GAP` false, `g`
    /// all zero) the gap's sums stay zero and the deviation is `es` itself, so those
    /// lanes are left to [`Lanes::finish`] instead of being summed twice.
    #[inline(always)]
    fn add<const GAP: bool>(
        &mut self,
        es: &[f64; LANES],
        hu: &[f64; LANES],
        bound: &[f64; LANES],
        g: &[f64; LANES],
        w0: &[f32],
    ) {
        // The largest ratio |es|/bound, without a division per chunk: a quotient
        // can exceed lane j's maximum r only where |es| > r·bound exactly, which
        // implies |es| > fl(fl(r·bound)·(1 − 2⁻⁵⁰)) (two roundings lift a product by
        // less than 2⁻⁵¹ of it). Only such chunks (a few per lane and target once the
        // maximum settles) are divided, so the maxima are the same quotients as
        // dividing every element.
        let mut rising = false;
        for j in 0..LANES {
            rising |= es[j].abs() > self.ratio[j] * bound[j] * BELOW_ONE;
        }
        if rising {
            for j in 0..LANES {
                self.ratio[j] = fmax(self.ratio[j], es[j].abs() / bound[j]);
            }
        }
        for j in 0..LANES {
            let (ea, w0v) = (es[j].abs(), w0[j] as f64);
            self.es_sq[j] += es[j] * es[j];
            self.max_abs[j] = fmax(self.max_abs[j], ea);
            self.hu_sq[j] += hu[j] * hu[j];
            self.bound_max_abs[j] = fmax(self.bound_max_abs[j], hu[j]);
            self.w0_sq[j] += w0v * w0v;
            if GAP {
                self.g_sq[j] += g[j] * g[j];
                self.g_max[j] = fmax(self.g_max[j], g[j].abs());
                let dev = es[j] - g[j];
                self.dev_sq[j] += dev * dev;
                self.dev_max[j] = fmax(self.dev_max[j], dev.abs());
            }
        }
    }

    /// After the chunks of a block without a gap: the deviation's lanes are those of
    /// `es` (`es − 0` squares and compares as `es`; both start from zero), the gap's
    /// stay zero.
    fn finish(&mut self, gap: bool) {
        if !gap {
            self.dev_sq = self.es_sq;
            self.dev_max = self.max_abs;
        }
    }
}

/// Chunks of `LANES` elements from `k0` while every `W̃0` is finite and within its
/// bound, added to `lanes`; returns where it stopped (`full`, or the first chunk with
/// something to report). No calls inside, so the accumulators stay in registers
/// (through `self`, or around a call, every chunk stored and reloaded them).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn plain_run<const GAP: bool, const STEP: u32>(
    lanes: &mut Lanes,
    bdt: FloatDtype,
    mut k0: usize,
    full: usize,
    wt: &[f32],
    w0: &[f32],
    res: &[f64],
    gap: &[f64],
) -> usize {
    let mut l = *lanes;
    while k0 < full {
        let wts: &[f32; LANES] = wt[k0..k0 + LANES].try_into().expect("a full chunk");
        let w0s: &[f32; LANES] = w0[k0..k0 + LANES].try_into().expect("a full chunk");
        let rs: &[f64; LANES] = res[k0..k0 + LANES].try_into().expect("a full chunk");
        let mut g = [0f64; LANES];
        if GAP {
            g.copy_from_slice(&gap[k0..k0 + LANES]);
        }
        let es: [f64; LANES] = std::array::from_fn(|j| wts[j] as f64 - (w0s[j] as f64 - rs[j]));
        let hu: [f64; LANES] = if STEP != 0 {
            // ½ the spacing above |W̃0| (`stored_ulp`) from the bits.
            std::array::from_fn(|j| {
                let a = wts[j].abs();
                0.5 * (f32::from_bits(a.to_bits().wrapping_add(STEP)) as f64 - a as f64)
            })
        } else {
            std::array::from_fn(|j| 0.5 * stored_ulp(bdt, wts[j]))
        };
        let bound: [f64; LANES] = std::array::from_fn(|j| {
            hu[j] + SLACK * ((w0s[j] as f64).abs() + (wts[j] as f64).abs())
        });
        let mut plain = true;
        for j in 0..LANES {
            plain &= wts[j].is_finite() & (es[j].abs() <= bound[j]);
        }
        if !plain {
            break;
        }
        l.add::<GAP>(&es, &hu, &bound, &g, w0s);
        k0 += LANES;
    }
    *lanes = l;
    k0
}

impl Acc {
    /// One row block: `LANES` elements at a time without branches, where every `W̃0`
    /// is finite and within its bound (all but a handful of elements of a good
    /// adapter); a chunk with anything to report goes through [`Acc::element`]. The
    /// sums are taken in a fixed order (lane by lane, then the lanes), so the result
    /// does not depend on threads; maxima are exact in any order.
    fn block(
        &mut self,
        bdt: FloatDtype,
        base: usize,
        wt: &[f32],
        w0: &[f32],
        res: &[f64],
        gap: Option<&[f64]>,
    ) {
        let full = wt.len() / LANES * LANES;
        let mut lanes = std::mem::take(&mut self.lanes);
        // Dispatched (util::simd): the chunk loop runs in the widest vectors; the ulp's
        // bit step (f32, bf16; f16 has none) fixed at compile time.
        let gp = gap.unwrap_or(&[]);
        macro_rules! run {
            ($gap:literal, $step:expr) => {
                crate::util::simd::dispatch(
                    #[inline(always)]
                    || self.chunks::<$gap, { $step }>(&mut lanes, bdt, base, full, wt, w0, res, gp),
                )
            };
        }
        match (gap.is_some(), bdt) {
            (true, FloatDtype::F32) => run!(true, 1),
            (true, FloatDtype::Bf16) => run!(true, 1 << 16),
            (true, FloatDtype::F16) => run!(true, 0),
            (false, FloatDtype::F32) => run!(false, 1),
            (false, FloatDtype::Bf16) => run!(false, 1 << 16),
            (false, FloatDtype::F16) => run!(false, 0),
        }
        lanes.finish(gap.is_some());
        self.lanes = lanes;
        for k in full..wt.len() {
            self.element(bdt, base + k, wt[k], w0[k], res[k], gap.map(|g| g[k]));
        }
    }

    /// [`Acc::block`]'s chunks of `LANES` elements up to `full` (`gap` is empty
    /// without `GAP`; `STEP` is the bit step of one ulp, 0 for f16): the plain ones in
    /// [`plain_run`], each one with something to report element by element.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn chunks<const GAP: bool, const STEP: u32>(
        &mut self,
        lanes: &mut Lanes,
        bdt: FloatDtype,
        base: usize,
        full: usize,
        wt: &[f32],
        w0: &[f32],
        res: &[f64],
        gap: &[f64],
    ) {
        let mut k0 = 0;
        while k0 < full {
            k0 = plain_run::<GAP, STEP>(lanes, bdt, k0, full, wt, w0, res, gap);
            if k0 < full {
                for k in k0..k0 + LANES {
                    let g = GAP.then(|| gap[k]);
                    self.element(bdt, base + k, wt[k], w0[k], res[k], g);
                }
                k0 += LANES;
            }
        }
    }

    /// One element `idx` of the target, with every check and report.
    fn element(
        &mut self,
        bdt: FloatDtype,
        idx: usize,
        wtv: f32,
        w0f: f32,
        rk: f64,
        g: Option<f64>,
    ) {
        let st = &mut self.st;
        if !wtv.is_finite() {
            self.non_finite.get_or_insert((idx, wtv));
            return;
        }
        let w0v = w0f as f64;
        let x = w0v - rk;
        let es = wtv as f64 - x;
        let ea = es.abs();
        let hu = 0.5 * stored_ulp(bdt, wtv);
        let bound = hu + SLACK * (w0v.abs() + (wtv as f64).abs());
        st.worst_ratio = st.worst_ratio.max(ea / bound);
        if ea > bound {
            let ratio = ea / bound;
            st.violations += 1;
            if !matches!(self.worst_violation, Some((_, r, _)) if r >= ratio) {
                self.worst_violation = Some((idx, ratio, es));
            }
            // Within the bound, |W̃0 − round(x)| ≤ 2|W̃0 − x| ≤ ulp(W̃0) since
            // round(x) is the nearest value: the rounding check only needs
            // evaluating where the bound fails.
            let y = bdt.round_f64(x);
            if ((wtv - y) as f64).abs() > bdt.ulp(wtv).max(bdt.ulp(y)) {
                st.rounding_mismatches += 1;
                self.first_mismatch.get_or_insert((idx, wtv, y));
            }
        }
        self.es_sq += es * es;
        st.max_abs = st.max_abs.max(ea);
        self.hu_sq += hu * hu;
        st.bound_max_abs = st.bound_max_abs.max(hu);
        self.w0_sq += w0v * w0v;
        let g = g.unwrap_or(0.0);
        self.g_sq += g * g;
        self.g_max = self.g_max.max(g.abs());
        let dev = es - g;
        self.dev_sq += dev * dev;
        self.dev_max = self.dev_max.max(dev.abs());
    }

    /// The lanes folded into the totals (sums: the scalar part, then lane 0, 1, …).
    fn total(mut self) -> Acc {
        let l = std::mem::take(&mut self.lanes);
        let sum = |base: f64, x: [f64; LANES]| x.iter().fold(base, |a, b| a + b);
        let max = |base: f64, x: [f64; LANES]| x.iter().fold(base, |a, &b| a.max(b));
        self.es_sq = sum(self.es_sq, l.es_sq);
        self.hu_sq = sum(self.hu_sq, l.hu_sq);
        self.w0_sq = sum(self.w0_sq, l.w0_sq);
        self.dev_sq = sum(self.dev_sq, l.dev_sq);
        self.g_sq = sum(self.g_sq, l.g_sq);
        self.st.max_abs = max(self.st.max_abs, l.max_abs);
        self.st.bound_max_abs = max(self.st.bound_max_abs, l.bound_max_abs);
        self.st.worst_ratio = max(self.st.worst_ratio, l.ratio);
        self.dev_max = max(self.dev_max, l.dev_max);
        self.g_max = max(self.g_max, l.g_max);
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::rng::Rng;

    /// A block of `n` elements: `W̃0 = round(W0 − W_res)` to `bdt`; unless `clean`,
    /// every seventh element pushed 0.4–3 ulps off (some within the bound, some over
    /// it) and one infinite; a gap on request.
    fn block(
        bdt: FloatDtype,
        n: usize,
        gap: bool,
        clean: bool,
        seed: u64,
    ) -> (Vec<f32>, Vec<f32>, Vec<f64>, Option<Vec<f64>>) {
        let mut rng = Rng::new(seed);
        let w0: Vec<f32> = (0..n).map(|_| (0.05 * rng.normal()) as f32).collect();
        let res: Vec<f64> = (0..n).map(|_| 0.01 * rng.normal()).collect();
        let mut wt: Vec<f32> = (0..n)
            .map(|k| bdt.round_f64(w0[k] as f64 - res[k]))
            .collect();
        for k in (3..n).step_by(7).filter(|_| !clean) {
            let off = (0.4 + 2.6 * rng.uniform()) * if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
            wt[k] = bdt.round_f64(wt[k] as f64 + off * bdt.ulp(wt[k]));
        }
        if !clean {
            wt[n / 2] = f32::INFINITY;
        }
        let g = gap.then(|| (0..n).map(|_| 1e-4 * rng.normal()).collect());
        (wt, w0, res, g)
    }

    #[test]
    fn the_vector_pass_agrees_with_the_element_by_element_checks() {
        for bdt in [FloatDtype::F32, FloatDtype::Bf16, FloatDtype::F16] {
            for (gap, clean) in [(false, false), (true, false), (false, true), (true, true)] {
                // 1003 elements: chunks, the odd ones among them, and a tail of 3. A
                // clean block takes its largest ratio (< 1) from the lanes alone.
                let (wt, w0, res, g) = block(bdt, 1003, gap, clean, 7);
                let mut fast = Acc::default();
                fast.block(bdt, 0, &wt, &w0, &res, g.as_deref());
                let fast = fast.total();
                let mut slow = Acc::default();
                for k in 0..wt.len() {
                    slow.element(bdt, k, wt[k], w0[k], res[k], g.as_ref().map(|g| g[k]));
                }
                let slow = slow.total();
                let what = format!("{bdt:?}, gap {gap}, clean {clean}");
                // Maxima, counts and first positions exactly; sums (another order)
                // to a few ulps.
                assert_eq!(fast.st.worst_ratio, slow.st.worst_ratio, "{what}");
                assert_eq!(fast.st.max_abs, slow.st.max_abs, "{what}");
                assert_eq!(fast.st.bound_max_abs, slow.st.bound_max_abs, "{what}");
                assert_eq!(fast.dev_max, slow.dev_max, "{what}");
                assert_eq!(fast.g_max, slow.g_max, "{what}");
                assert_eq!(fast.st.violations, slow.st.violations, "{what}");
                assert_eq!(fast.st.violations > 0, !clean, "{what}: violations");
                assert!(fast.st.worst_ratio > 0.9, "{what}: {}", fast.st.worst_ratio);
                assert_eq!(
                    fast.st.rounding_mismatches, slow.st.rounding_mismatches,
                    "{what}"
                );
                assert_eq!(fast.worst_violation, slow.worst_violation, "{what}");
                assert_eq!(fast.first_mismatch, slow.first_mismatch, "{what}");
                let inf = (!clean).then_some(wt.len() / 2);
                assert_eq!(fast.non_finite.map(|x| x.0), inf, "{what}");
                for (a, b) in [
                    (fast.es_sq, slow.es_sq),
                    (fast.hu_sq, slow.hu_sq),
                    (fast.w0_sq, slow.w0_sq),
                    (fast.dev_sq, slow.dev_sq),
                    (fast.g_sq, slow.g_sq),
                ] {
                    assert!((a - b).abs() <= 1e-13 * b.abs(), "{what}: {a} vs {b}");
                }
                assert_eq!(gap, fast.g_sq > 0.0, "{what}");
            }
        }
    }
}
