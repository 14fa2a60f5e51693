//! Tests of the GSE layer: routing, forward against a hand computation, gradients
//! against finite differences.

use super::*;
use crate::util::rng::Rng;

fn gauss(rng: &mut Rng, len: usize, std: f64) -> Vec<f64> {
    (0..len).map(|_| std * rng.normal()).collect()
}

/// A layer with random everything; specialized ranks differ to exercise that case.
fn layer(seed: u64, m: usize, n: usize, g: usize, spec_ranks: &[usize], k: usize) -> GseLayer {
    let mut rng = Rng::new(seed);
    let ex = |rank: usize, rng: &mut Rng| Expert {
        rank,
        a: gauss(rng, rank * n, 0.5),
        b: gauss(rng, m * rank, 0.5),
        scale: 0.5 + rng.uniform(),
    };
    let generalized = (0..g).map(|i| ex(1 + i % 2, &mut rng)).collect();
    let specialized: Vec<Expert> = spec_ranks.iter().map(|&r| ex(r, &mut rng)).collect();
    let e = specialized.len();
    GseLayer {
        module: "test.proj".into(),
        m,
        n,
        base: gauss(&mut rng, m * n, 0.3),
        bias: Some(gauss(&mut rng, m, 0.1)),
        generalized,
        specialized,
        router: gauss(&mut rng, e * n, 1.0),
        top_k: k,
    }
}

/// L = Σ c ⊙ y + λ · L_bal.
fn loss(l: &GseLayer, x: &[f64], t: usize, c: &[f64], lam: f64) -> (f64, Vec<usize>) {
    let (y, cache) = l.forward(x, t);
    (
        dot(&y, c) + lam * cache.routing.l_bal,
        cache.routing.topk.clone(),
    )
}

/// Relative error ‖fd − an‖ / ‖an‖ of the gradient of every trainable tensor and
/// of the input, by central differences with step h = 1e-5.
fn fd_check(l: &GseLayer, x: &[f64], t: usize, c: &[f64], lam: f64) -> Vec<(String, Option<f64>)> {
    let (_, cache) = l.forward(x, t);
    let topk0 = cache.routing.topk.clone();
    let mut grads = l.zero_grads();
    let dx = l.backward(&cache, c, lam, &mut grads);
    let h = 1e-5;
    let mut out = Vec::new();
    let an_tensors: Vec<Vec<f64>> = grads.tensors().iter().map(|s| s.to_vec()).collect();
    let mut names = Vec::new();
    for (j, e) in l.generalized.iter().enumerate() {
        let _ = e;
        names.push(format!("generalized[{j}].A"));
        names.push(format!("generalized[{j}].B"));
    }
    for (i, _) in l.specialized.iter().enumerate() {
        names.push(format!("specialized[{i}].A"));
        names.push(format!("specialized[{i}].B"));
    }
    if !l.router.is_empty() {
        names.push("router".into());
    }
    for (p, (name, an)) in names.iter().zip(&an_tensors).enumerate() {
        let mut fd = vec![0.0; an.len()];
        for idx in 0..an.len() {
            let mut lp = l.clone();
            lp.params_mut()[p][idx] += h;
            let (fp, tp) = loss(&lp, x, t, c, lam);
            let mut lm = l.clone();
            lm.params_mut()[p][idx] -= h;
            let (fm, tm) = loss(&lm, x, t, c, lam);
            assert!(tp == topk0 && tm == topk0, "top-k changed under ±h");
            fd[idx] = (fp - fm) / (2.0 * h);
        }
        out.push((name.clone(), rel_err(&fd, an)));
    }
    let mut fdx = vec![0.0; x.len()];
    for idx in 0..x.len() {
        let mut xp = x.to_vec();
        xp[idx] += h;
        let mut xm = x.to_vec();
        xm[idx] -= h;
        let (fp, tp) = loss(l, &xp, t, c, lam);
        let (fm, tm) = loss(l, &xm, t, c, lam);
        assert!(tp == topk0 && tm == topk0, "top-k changed under ±h");
        fdx[idx] = (fp - fm) / (2.0 * h);
    }
    out.push(("input".into(), rel_err(&fdx, &dx)));
    out
}

/// `‖fd − an‖ / ‖an‖`, or `None` when the analytic gradient is exactly zero (then
/// the differences must vanish too).
fn rel_err(fd: &[f64], an: &[f64]) -> Option<f64> {
    let num: f64 = fd.iter().zip(an).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
    let den: f64 = an.iter().map(|a| a * a).sum::<f64>();
    if den == 0.0 {
        assert!(
            num.sqrt() < 1e-8,
            "zero analytic gradient, differences {}",
            num.sqrt()
        );
        return None;
    }
    Some((num / den).sqrt())
}

#[test]
fn gradients_match_central_differences() {
    let (m, n, t) = (7, 5, 24);
    let l = layer(11, m, n, 2, &[2, 1, 3, 2], 2);
    let mut rng = Rng::new(5);
    let x = gauss(&mut rng, t * n, 1.0);
    let c = gauss(&mut rng, t * m, 1.0);
    // Task gradient only, then with the load-balancing loss. Every tensor must get
    // a non-zero gradient (each expert is picked by some token), or the comparison
    // would be vacuous.
    for lam in [0.0, 0.8] {
        for (name, err) in fd_check(&l, &x, t, &c, lam) {
            let err = err.unwrap_or_else(|| panic!("λ={lam} {name}: zero gradient"));
            eprintln!("λ={lam} {name}: relative error {err:.2e}");
            assert!(err < 1e-6, "λ={lam} {name}: relative error {err:.2e}");
        }
    }
    // L_bal alone: it reaches the router and the input, and no expert factor.
    let zero = vec![0.0; t * m];
    for (name, err) in fd_check(&l, &x, t, &zero, 1.3) {
        if name == "router" || name == "input" {
            let err = err.expect("L_bal has a gradient");
            assert!(err < 1e-6, "L_bal only: {name} relative error {err:.2e}");
        } else {
            assert!(err.is_none(), "L_bal only: {name} has a gradient");
        }
    }
}

#[test]
fn gradients_with_k_one_and_no_generalized() {
    let l = layer(3, 4, 6, 0, &[1, 1, 1], 1);
    let mut rng = Rng::new(9);
    let (t, n, m) = (20, 6, 4);
    let x = gauss(&mut rng, t * n, 1.0);
    let c = gauss(&mut rng, t * m, 1.0);
    for (name, err) in fd_check(&l, &x, t, &c, 0.5) {
        let err = err.unwrap_or_else(|| panic!("{name}: zero gradient"));
        assert!(err < 1e-6, "{name}: relative error {err:.2e}");
    }
}

#[test]
fn forward_equals_the_dense_equivalent_weight() {
    let (m, n, t) = (6, 5, 4);
    let l = layer(21, m, n, 2, &[2, 2, 2], 2);
    let mut rng = Rng::new(2);
    let x = gauss(&mut rng, t * n, 1.0);
    let (y, cache) = l.forward(&x, t);
    let r = &cache.routing;
    for tt in 0..t {
        // W_eq(x) = W̃0 + (1/G) Σ s_j B_j A_j + Σ_{i∈Ω} w_i s_i B_i A_i, formed densely.
        let mut w = l.base.clone();
        let mut add = |ex: &Expert, c: f64| {
            for i in 0..m {
                for j in 0..n {
                    for q in 0..ex.rank {
                        w[i * n + j] += c * ex.scale * ex.b[i * ex.rank + q] * ex.a[q * n + j];
                    }
                }
            }
        };
        for ex in &l.generalized {
            add(ex, 0.5);
        }
        for q in 0..2 {
            add(&l.specialized[r.topk[tt * 2 + q]], r.weights[tt * 2 + q]);
        }
        for i in 0..m {
            let mut want = l.bias.as_ref().unwrap()[i];
            for j in 0..n {
                want += w[i * n + j] * x[tt * n + j];
            }
            let got = y[tt * m + i];
            assert!(
                (got - want).abs() <= 1e-12 * (1.0 + want.abs()),
                "{got} vs {want}"
            );
        }
    }
}

#[test]
fn per_sample_terms_match_per_token_gradients() {
    // The per-sample gradient of expert i's A for token t alone is what backward
    // gives on a batch of that one token: compare ‖·‖² with the closed form.
    let (m, n, t) = (5, 4, 6);
    let l = layer(8, m, n, 1, &[2, 1, 2], 2);
    let mut rng = Rng::new(3);
    let x = gauss(&mut rng, t * n, 1.0);
    let dy = gauss(&mut rng, t * m, 1.0);
    let (_, cache) = l.forward(&x, t);
    let terms = l.per_sample_terms(&cache, &dy);
    let e = l.specialized.len();
    let (mut ra, mut rb, mut w2) = (vec![0.0; e], vec![0.0; e], vec![0.0; e]);
    for tt in 0..t {
        let xt = &x[tt * n..(tt + 1) * n];
        let (_, c1) = l.forward(xt, 1);
        let mut g = l.zero_grads();
        l.backward(&c1, &dy[tt * m..(tt + 1) * m], 0.0, &mut g);
        for i in 0..e {
            ra[i] += g.specialized[i].a.iter().map(|z| z * z).sum::<f64>() / t as f64;
            rb[i] += g.specialized[i].b.iter().map(|z| z * z).sum::<f64>() / t as f64;
        }
        for q in 0..2 {
            let i = c1.routing.topk[q];
            w2[i] += c1.routing.weights[q].powi(2) / t as f64;
        }
    }
    for i in 0..e {
        assert!((terms.routed_a[i] - ra[i]).abs() <= 1e-12 * ra[i].max(1.0));
        assert!((terms.routed_b[i] - rb[i]).abs() <= 1e-12 * rb[i].max(1.0));
        assert!((terms.w_sq[i] - w2[i]).abs() <= 1e-14);
        // Unrouted ≥ routed: the weights are at most 1.
        assert!(
            terms.unrouted_a[i] >= terms.routed_a[i] && terms.unrouted_b[i] >= terms.routed_b[i]
        );
    }
}

#[test]
fn routing_statistics_and_ties() {
    // Row 0: logits (1, 3, 3, 0): tie between experts 1 and 2 → order [1, 2].
    // Row 1: all zero → experts 0, 1 with weights 1/2.
    let z = [1.0, 3.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let r = route_logits(&z, 2, 4, 2);
    assert_eq!(r.topk, vec![1, 2, 0, 1]);
    assert_eq!(r.weights, vec![0.5, 0.5, 0.5, 0.5]);
    // f = counts / T: expert 0 once, 1 twice, 2 once, 3 never.
    assert_eq!(r.f, vec![0.5, 1.0, 0.5, 0.0]);
    assert!((r.f.iter().sum::<f64>() - 2.0).abs() < 1e-15);
    assert!((r.p_mean.iter().sum::<f64>() - 1.0).abs() < 1e-15);
    // Row 0 softmax by hand: e = (e¹, e³, e³, 1)/Σ; row 1 uniform 1/4.
    let s = 1f64.exp() + 2.0 * 3f64.exp() + 1.0;
    let p0 = [1f64.exp() / s, 3f64.exp() / s, 3f64.exp() / s, 1.0 / s];
    for i in 0..4 {
        assert!((r.p_mean[i] - (p0[i] + 0.25) / 2.0).abs() < 1e-15);
    }
    let l_bal: f64 = 4.0 * (0..4).map(|i| r.f[i] * r.p_mean[i]).sum::<f64>();
    assert!((r.l_bal - l_bal).abs() < 1e-15);
    // Renormalized weights: (e^z_i) / Σ_{top-k} e^z_j.
    let r = route_logits(&[0.0, 2.0, 1.0], 1, 3, 2);
    assert_eq!(r.topk, vec![1, 2]);
    let w1 = 2f64.exp() / (2f64.exp() + 1f64.exp());
    assert!((r.weights[0] - w1).abs() < 1e-15 && (r.weights[1] - (1.0 - w1)).abs() < 1e-15);
}

#[test]
fn kernels_match_naive_loops() {
    let mut rng = Rng::new(1);
    let (t, n, m) = (3, 11, 4);
    let x = gauss(&mut rng, t * n, 1.0);
    let w = gauss(&mut rng, m * n, 1.0);
    let mut out = vec![0.0; t * m];
    matmul_xwt(&x, &w, t, n, m, &mut out);
    for a in 0..t {
        for i in 0..m {
            let want: f64 = (0..n).map(|j| x[a * n + j] * w[i * n + j]).sum();
            assert!((out[a * m + i] - want).abs() < 1e-13);
        }
    }
    let dy = gauss(&mut rng, t * m, 1.0);
    let mut dx = vec![0.0; t * n];
    matmul_acc_dyw(&dy, &w, t, m, n, &mut dx);
    let mut dw = vec![0.0; m * n];
    matmul_acc_dytx(&dy, &x, t, m, n, &mut dw);
    for a in 0..t {
        for j in 0..n {
            let want: f64 = (0..m).map(|i| dy[a * m + i] * w[i * n + j]).sum();
            assert!((dx[a * n + j] - want).abs() < 1e-13);
        }
    }
    for i in 0..m {
        for j in 0..n {
            let want: f64 = (0..t).map(|a| dy[a * m + i] * x[a * n + j]).sum();
            assert!((dw[i * n + j] - want).abs() < 1e-13);
        }
    }
}
