//! The numeric checks of one target: finiteness, the singular values, then (at init)
//! the certificate ([`super::certificate`]), the scale rule and the invariant
//! ([`super::invariant`]).

use super::*;

/// The numeric checks of one target whose tensors are all present and well-shaped.
pub(super) fn check_target(
    cx: &Cx,
    t: &Target,
    to: &TensorInfo,
    (tb, wt): (&TensorInfo, &StoredWt<'_>),
) -> Result<(TargetCheck, Vec<Failure>)> {
    let cfg = cx.cfg;
    let (m, n) = (t.shape[0], t.shape[1]);
    let module = t.module.as_str();
    let keys = Keys::of(module, cfg);
    let mut fails = Vec::new();
    let mut tc = TargetCheck {
        module: module.to_string(),
        kind: t.kind.clone(),
        shape: t.shape,
        base_dtype: crate::io::dtype::dtype_name(cx.base.st_dtype(tb)),
        ok: true,
        ..Default::default()
    };
    let f = cx.adapter.factors(module, m, n)?;
    let non_finite = f.non_finite();
    let finite = non_finite.is_empty();
    for (key, i, x) in non_finite {
        fails.push(fail(
            Check::Finite,
            key,
            &cx.adapter_file,
            Some(module),
            format!("element {i} is {x}"),
        ));
    }
    if let Some(i) =
        (0..f.sigma.len()).find(|&i| f.sigma[i] < 0.0 || (i > 0 && f.sigma[i] > f.sigma[i - 1]))
    {
        fails.push(fail(
            Check::SingularValues,
            keys.sigma.as_str(),
            &cx.adapter_file,
            Some(module),
            if f.sigma[i] < 0.0 {
                format!("σ_{} = {} is negative", i + 1, f.sigma[i])
            } else {
                format!(
                    "not non-increasing: σ_{} = {} > σ_{} = {}",
                    i + 1,
                    f.sigma[i],
                    i,
                    f.sigma[i - 1]
                )
            },
        ));
    }
    let bdt = cx.base.float_dtype(tb)?;
    if !finite || !cfg.at_init {
        // Trained (or unusable) factors: W̃0 must still be finite.
        let rows = rows_per_block(m, n);
        let mut buf = vec![0f32; rows * n];
        let mut first: Option<(usize, f32)> = None;
        wt.rows(rows, n * bdt.size(), |r0, bytes| {
            let blk = &mut buf[..bytes.len() / bdt.size()];
            bdt.decode_into(bytes, blk);
            first = blk
                .iter()
                .position(|x| !x.is_finite())
                .map(|i| (r0 * n + i, blk[i]));
            // The first non-finite element is the one reported: the rest is not read.
            if first.is_some() {
                std::ops::ControlFlow::Break(())
            } else {
                std::ops::ControlFlow::Continue(())
            }
        })?;
        if let Some((i, x)) = first {
            fails.push(fail(
                Check::Finite,
                target_label(t),
                cx.base_file(tb),
                Some(module),
                format!("W̃0 element {} is {x}", at(i, n)),
            ));
        }
        tc.ok = fails.is_empty();
        return Ok((tc, fails));
    }

    // W0 into this worker's buffer of the run before: a fresh target-sized vector
    // had every page faulted in and cleared again.
    let mut w0 = W0.take();
    t.read_into(cx.original, to, &mut w0, None, None)?;
    let sigma_ref: Vec<f64>;
    let mut scale_tol = SCALE_TOL;
    if cfg.init == Init::Svd {
        let (cert, sigma_hat, sigma_ok) = certificate(cx, t, &f, &w0, &mut fails);
        tc.certificate = Some(cert);
        if sigma_ok {
            sigma_ref = f.sigma.iter().map(|&x| x as f64).collect();
        } else {
            sigma_ref = sigma_hat;
            scale_tol += 8.0 * cfg.adapter_dtype.dtype().unit_roundoff();
        }
    } else if cfg.init == Init::Qr {
        // OLoRA: no spectrum; the invariant below is the whole check.
        sigma_ref = Vec::new();
    } else {
        if let Some(i) = f.sigma.iter().position(|&x| x != 0.0) {
            fails.push(fail(
                Check::SingularValues,
                keys.sigma.as_str(),
                &cx.adapter_file,
                Some(module),
                format!(
                    "init `no-svd` stores zero singular values, σ_{} = {}",
                    i + 1,
                    f.sigma[i]
                ),
            ));
        }
        sigma_ref = f.sigma.iter().map(|&x| x as f64).collect();
    }
    scale_rule(cx, t, &f, &sigma_ref, scale_tol, &mut fails);
    invariant(cx, t, tb, (bdt, wt), &f, &w0, &mut tc, &mut fails)?;
    W0.set(w0);
    tc.ok = fails.is_empty();
    Ok((tc, fails))
}

thread_local! {
    /// [`check_target`]'s W0, reused from target to target on a worker.
    static W0: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Stored scales against the configured rule evaluated on `sigma`.
pub(super) fn scale_rule(
    cx: &Cx,
    t: &Target,
    f: &TargetFactors,
    sigma: &[f64],
    tol: f64,
    fails: &mut Vec<Failure>,
) {
    let cfg = cx.cfg;
    let (m, n) = (t.shape[0], t.shape[1]);
    let key = Keys::new(&t.module).scaling;
    let floor = noise_floor_per_rank(m, n, sigma.first().copied().unwrap_or(0.0));
    let rule = match cfg.convention {
        Convention::Paper => match (cfg.specialized_scaling, cfg.init) {
            (SpecializedScaling::TraceInverse, Init::Svd) => {
                "s_g, then trace-inverse s_base·C/Tr(Σ_i)"
            }
            _ => "s_g, then constant s_base",
        },
        Convention::Reference => match cfg.specialized_scaling {
            SpecializedScaling::TraceInverse => "√(3ηn/r_g), then trace-inverse s_base·C/Tr(Σ_i)",
            _ => "√(3ηn/r_e)",
        },
    };
    match scales(cfg, sigma, n, floor) {
        Err(reason) => fails.push(fail(
            Check::ScaleRule,
            key.as_str(),
            &cx.adapter_file,
            Some(&t.module),
            format!("the rule `{rule}` is undefined here ({reason}); init skips such targets"),
        )),
        Ok(want) => {
            let bad: Vec<String> = want
                .iter()
                .zip(&f.scaling)
                .enumerate()
                .filter(|(_, (w, s))| (**s as f64 - **w).abs() > tol * w.abs())
                .map(|(e, (w, s))| format!("{}: {s} (rule {w:.7})", expert_label(cfg, e)))
                .collect();
            if !bad.is_empty() {
                fails.push(fail(
                    Check::ScaleRule,
                    key.as_str(),
                    &cx.adapter_file,
                    Some(&t.module),
                    format!("scales break the rule `{rule}`: {}", bad.join(", ")),
                ));
            }
        }
    }
}
