//! The dense engine: a thin SVD in f64 of the whole converted matrix (faer), for
//! `--svd exact` and for the small projected problems of the Lanczos engine.

use super::*;

/// Singular values (non-increasing) and the thin left / right vectors asked for.
pub(super) struct DenseSvd {
    pub(super) s: Vec<f64>,
    pub(super) u: Option<Mat<f64>>,
    pub(super) v: Option<Mat<f64>>,
}

/// Dense thin SVD in f64 (`Par::Seq`).
pub(super) fn dense_svd(
    a: MatRef<'_, f64>,
    with_u: bool,
    with_v: bool,
) -> Result<DenseSvd, SvdError> {
    use faer::linalg::svd::{svd as faer_svd, svd_scratch, ComputeSvdVectors};
    let (m, n) = a.shape();
    let size = m.min(n);
    let mut s = faer::diag::Diag::<f64>::zeros(size);
    let mut u = with_u.then(|| Mat::<f64>::zeros(m, size));
    let mut v = with_v.then(|| Mat::<f64>::zeros(n, size));
    let compute = |yes: bool| {
        if yes {
            ComputeSvdVectors::Thin
        } else {
            ComputeSvdVectors::No
        }
    };
    let req = svd_scratch::<f64>(
        m,
        n,
        compute(with_u),
        compute(with_v),
        PAR,
        Default::default(),
    );
    let mut buf = MemBuffer::new(req);
    faer_svd(
        a,
        s.as_mut(),
        u.as_mut().map(|u| u.as_mut()),
        v.as_mut().map(|v| v.as_mut()),
        PAR,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|_| SvdError::NoConvergence)?;
    let s = s.column_vector().iter().copied().collect();
    Ok(DenseSvd { s, u, v })
}

/// The exact engine on the tall orientation `a` (m ≥ n); `w` is the caller's matrix
/// (for error positions).
pub(super) fn exact(a: MatRef<'_, f32>, w: MatRef<'_, f32>, k: usize) -> Result<Svd, SvdError> {
    check_finite(w)?;
    let a64 = Mat::<f64>::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)] as f64);
    let DenseSvd { s, u, v } = dense_svd(a64.as_ref(), true, true)?;
    let (u, v) = (u.expect("asked for u"), v.expect("asked for v"));
    drop(a64);
    let s: Vec<f64> = s[..k].to_vec();
    let u = u.subcols(0, k).to_owned();
    let v = v.subcols(0, k).to_owned();
    let residuals = residuals(a, &s, u.as_ref(), v.as_ref());
    Ok(Svd {
        s,
        u,
        v,
        residuals,
        passes: CERTIFICATE_PASSES,
        converged: false,
    })
}
