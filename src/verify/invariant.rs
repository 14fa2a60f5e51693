//! `E[W_eq] = W0` at init, the storage bound of W̃0's one rounding, the rounding itself,
//! and the reference convention's gap per target kind.

use super::*;

/// E[W_eq] against W0, the storage bound and the rounding of W̃0, in f64 row blocks.
#[allow(clippy::too_many_arguments)]
pub(super) fn invariant(
    cx: &Cx,
    t: &Target,
    tb: &TensorInfo,
    (bdt, bytes): (FloatDtype, &[u8]),
    f: &TargetFactors,
    w0: &[f32],
    tc: &mut TargetCheck,
    fails: &mut Vec<Failure>,
) {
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
    let mut st = Storage::default();
    let (mut dev_sq, mut dev_max, mut es_sq, mut hu_sq, mut w0_sq, mut g_sq, mut g_max) =
        (0f64, 0f64, 0f64, 0f64, 0f64, 0f64, 0f64);
    let mut worst_violation: Option<(usize, f64, f64)> = None;
    let mut first_mismatch: Option<(usize, f32, f32)> = None;
    let mut non_finite: Option<(usize, f32)> = None;
    let mut r0 = 0;
    while r0 < m {
        let nr = rows.min(m - r0);
        let wt = &mut wt[..nr * n];
        bdt.decode_into(&bytes[r0 * n * bdt.size()..(r0 + nr) * n * bdt.size()], wt);
        res_sum.rows(r0, nr, &mut res[..nr * n]);
        if let Some(g) = &gap_sum {
            g.rows(r0, nr, &mut gap[..nr * n]);
        }
        let w0b = &w0[r0 * n..(r0 + nr) * n];
        let gapb: &[f64] = if gap_sum.is_some() {
            &gap[..nr * n]
        } else {
            &[]
        };
        for (k, ((&wtv, &w0f), &rk)) in wt.iter().zip(w0b).zip(&res[..nr * n]).enumerate() {
            if !wtv.is_finite() {
                non_finite.get_or_insert((r0 * n + k, wtv));
                continue;
            }
            let w0v = w0f as f64;
            let x = w0v - rk;
            let es = wtv as f64 - x;
            let ea = es.abs();
            let hu = 0.5 * stored_ulp(bdt, wtv);
            let bound = hu + SLACK * (w0v.abs() + (wtv as f64).abs());
            if ea > st.worst_ratio * bound {
                st.worst_ratio = ea / bound;
            }
            if ea > bound {
                let idx = r0 * n + k;
                let ratio = ea / bound;
                st.violations += 1;
                if !matches!(worst_violation, Some((_, r, _)) if r >= ratio) {
                    worst_violation = Some((idx, ratio, es));
                }
                // Within the bound, |W̃0 − round(x)| ≤ 2|W̃0 − x| ≤ ulp(W̃0) since
                // round(x) is the nearest value: the rounding check only needs
                // evaluating where the bound fails.
                let y = bdt.round_f64(x);
                if ((wtv - y) as f64).abs() > bdt.ulp(wtv).max(bdt.ulp(y)) {
                    st.rounding_mismatches += 1;
                    first_mismatch.get_or_insert((idx, wtv, y));
                }
            }
            es_sq += es * es;
            st.max_abs = st.max_abs.max(ea);
            hu_sq += hu * hu;
            st.bound_max_abs = st.bound_max_abs.max(hu);
            w0_sq += w0v * w0v;
            let dev = match gapb.get(k) {
                Some(&g) => {
                    g_sq += g * g;
                    g_max = g_max.max(g.abs());
                    es - g
                }
                None => es,
            };
            dev_sq += dev * dev;
            dev_max = dev_max.max(dev.abs());
        }
        r0 += nr;
    }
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
            super::target::target_label(t),
            &file,
            Some(module),
            format!("W̃0 element {} is {x}", at(idx, n)),
        ));
    }
    if let Some((idx, wtv, y)) = first_mismatch {
        fails.push(fail(
            Check::Rounding,
            super::target::target_label(t),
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
            super::target::target_label(t),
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
