//! The truncated engine: block Golub–Kahan–Lanczos with thick restarts, f32 block
//! products with `W` ([`product`]), everything else in f64.

use super::*;

/// `a · x` in f32 (x rounded to f32, [`kernel`]'s fixed FMA chains), returned in f64,
/// with its largest column norm. `None` when a product is not finite.
pub(super) fn product(a: MatRef<'_, f32>, x: MatRef<'_, f64>) -> Option<(Mat<f64>, f64)> {
    let ((m, n), w) = (a.shape(), x.ncols());
    let ld = kernel::stride::<f32>(w);
    SCRATCH.with_borrow_mut(|(x32, p32)| {
        // The block rounded to f32, row-major with the kernels' stride, 0 beyond w.
        x32.resize(n * ld, 0.0);
        kernel::block_rows_f32(x, ld, x32);
        // Not cleared: the kernels write every element of the product before reading
        // it, and the columns beyond w are never read here.
        p32.resize(m * ld, 0.0);
        if m > 0 && n > 0 {
            match kernel::packed(a) {
                (s, false) => kernel::rows(&s, m, n, x32, w, ld, p32),
                // `a` is the transpose of a packed row-major n × m matrix.
                (s, true) => kernel::cols(&s, n, m, x32, w, ld, p32),
            }
        }
        // Into the column-major f64 result, with its squared column norms and its
        // finiteness.
        let (p, sq, finite) = kernel::columns_f64(p32, m, w, ld);
        if !finite {
            return None;
        }
        Some((p, sq.iter().copied().fold(0.0f64, f64::max).sqrt()))
    })
}

/// The start block `V₁` (n × b) of the block iteration on `a` (m × n) and its product
/// `a V₁` (m × b), without a pass over `a`: `c = START_SAMPLES·b` columns `S` of `a`
/// drawn uniformly in groups of [`START_GROUP`] adjacent ones, `G = a[:, S]`, the
/// leading `b` eigenvectors `Z` of `GᵀG`, and `V₁ = E_S Z` (distinct coordinate
/// vectors rotated: orthonormal), so that `a V₁ = G Z`, formed in f32 as every other
/// product of the iteration. `V₁` spans a sketch of `a`'s leading right singular
/// subspace, and the first step's product is free (docs/PERFORMANCE.md).
pub(super) fn sampled_start(a: MatRef<'_, f32>, b: usize, rng: &mut Rng) -> (Mat<f64>, Mat<f64>) {
    let (m, n) = a.shape();
    let c = (START_SAMPLES * b).min(n);
    let group = if n >= 4 * c { START_GROUP } else { 1 };
    let (groups, take) = (n / group, c.div_ceil(group));
    // A partial Fisher–Yates shuffle draws the groups; sorted, they are read in order.
    let mut order: Vec<usize> = (0..groups).collect();
    for i in 0..take {
        let pick = i + (rng.next_u64() % (groups - i) as u64) as usize;
        order.swap(i, pick);
    }
    let mut picked = order[..take].to_vec();
    picked.sort_unstable();
    let cols: Vec<usize> = picked
        .iter()
        .flat_map(|&g| g * group..(g + 1) * group)
        .take(c)
        .collect();
    // G (m × c) in `a`'s own layout: a row-major `a` (`W` itself) is read row by row,
    // each row's sampled groups in order, into a row-major G; any other column by
    // column into a column-major G (written across its rows instead, a 9728-row G left
    // L2 at every column).
    let mut g = vec![0.0f32; m * c];
    let row_major = a.row(0).try_as_row_major().is_some();
    if row_major {
        // The rows lie 10 KB apart (a 2560-column W), beyond what the hardware
        // prefetcher follows, so each group's first and last line of the row
        // `GATHER_AHEAD` rows down are asked for: the gather waited on one cache miss
        // after another (88 % of the start's samples on the 4B, docs/PERFORMANCE.md).
        let lines: Vec<usize> = picked
            .iter()
            .flat_map(|&g| [g * group, ((g + 1) * group).min(n) - 1])
            .collect();
        for i in 0..m {
            if i + GATHER_AHEAD < m {
                let ahead = a.row(i + GATHER_AHEAD).as_ptr();
                for &col in &lines {
                    kernel::prefetch_line(ahead.wrapping_add(col));
                }
            }
            let row = a.row(i).try_as_row_major().expect("row-major").as_slice();
            for (d, &col) in g[i * c..(i + 1) * c].iter_mut().zip(&cols) {
                *d = row[col];
            }
        }
    } else {
        for (j, &col) in cols.iter().enumerate() {
            let src = a.col(col);
            for (i, d) in g[j * m..(j + 1) * m].iter_mut().enumerate() {
                *d = src[i];
            }
        }
    }
    let g = if row_major {
        MatRef::from_row_major_slice(&g, m, c)
    } else {
        MatRef::from_column_major_slice(&g, m, c)
    };
    let mut gram = Mat::<f32>::zeros(c, c);
    matmul(gram.as_mut(), Accum::Replace, g.transpose(), g, 1.0, PAR);
    let gram = Mat::<f64>::from_fn(c, c, |i, j| f64::from(gram[(i, j)]));
    let finite = (0..c).all(|j| gram.col_as_slice(j).iter().all(|x| x.is_finite()));
    let evd = if finite {
        leading_eigh(gram.as_ref(), b)
    } else {
        None
    };
    let z = if let Some((_, z)) = evd {
        z
    } else {
        // A non-finite sample (the first step then reports it) or, not seen, an
        // eigendecomposition that failed: the first b sampled columns themselves.
        Mat::<f64>::from_fn(c, b, |i, j| f64::from(u8::from(i == j)))
    };
    let mut start = Mat::<f64>::zeros(n, b);
    for (t, &col) in cols.iter().enumerate() {
        for j in 0..b {
            start[(col, j)] = z[(t, j)];
        }
    }
    let z32 = Mat::<f32>::from_fn(c, b, |i, j| z[(i, j)] as f32);
    let mut first = Mat::<f32>::zeros(m, b);
    matmul(first.as_mut(), Accum::Replace, g, z32.as_ref(), 1.0, PAR);
    let first = Mat::<f64>::from_fn(m, b, |i, j| f64::from(first[(i, j)]));
    (start, first)
}

/// Rows ahead of the sampled start's gather that its prefetch asks for.
const GATHER_AHEAD: usize = 16;

thread_local! {
    /// [`product`]'s f32 block and result, reused from pass to pass on a worker (at most
    /// `(m + n)·stride(b)` floats: a pass no longer maps and faults in fresh pages).
    static SCRATCH: core::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { core::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// Writes `block` into columns `at ..` of `basis` (which has at least `at` columns),
/// appending the columns it lacks filled from `block` directly (never zeroed first).
fn put_cols(basis: &mut Mat<f64>, at: usize, block: MatRef<'_, f64>) {
    let (rows, w) = block.shape();
    let have = basis.ncols();
    assert!(
        have >= at && basis.nrows() == rows,
        "put_cols: no column {at}"
    );
    let keep = (have - at).min(w);
    basis
        .as_mut()
        .subcols_mut(at, keep)
        .copy_from(block.subcols(0, keep));
    if at + w > have {
        basis.resize_with(rows, at + w, |i, j| block[(i, j - at)]);
    }
}

/// Ritz triplets of a projection `X Θ Yᵀ`: `(θᵢ, U xᵢ, V[:, ..v_cols] yᵢ)`.
pub(super) struct Ritz {
    theta: Vec<f64>,
    x: Mat<f64>,
    y: Mat<f64>,
    /// Columns of V the right vectors refer to.
    v_cols: usize,
    /// Estimated residual of each triplet (absolute).
    est: Vec<f64>,
}

/// Block Golub–Kahan–Lanczos state on the tall orientation `a` (m ≥ n).
pub(super) struct Lanczos<'a> {
    a: MatRef<'a, f32>,
    b: usize,
    cap: usize,
    /// m × cap, the first `cu` columns in use.
    u: Mat<f64>,
    /// n × cap, the first `cu + b` columns in use (the pending block last).
    v: Mat<f64>,
    /// cap × cap, `Uᵀ A V` on the first cu × cu.
    h: Mat<f64>,
    cu: usize,
    /// R factor of the last V remainder (b × b): `Aᵀ U_last = … + V_pending L`.
    tail: Mat<f64>,
    /// `‖tail‖₂`, a proxy for the next one; `None` before the first V-side half step,
    /// and always when half-step stops are not tried.
    l_norm: Option<f64>,
    /// `Uᵀ A V_pending` (row offset into U, block), known from the recurrence.
    coupling: (usize, Mat<f64>),
    /// ‖R‖₂ of the last U-side step, a proxy for the next one.
    r_norm: f64,
    passes: usize,
    /// `A · V₁` of the start block ([`sampled_start`]), until the first step takes it.
    start: Option<Mat<f64>>,
    /// Running estimate of ‖A‖ (largest product column norm seen).
    scale: f64,
    rng: Rng,
    /// Whether half-step stops are tried ([`Lanczos::run`]).
    half: bool,
}

impl<'a> Lanczos<'a> {
    /// The iteration on `a` with blocks of `b` columns, started from [`sampled_start`]
    /// when `sampled`, else from a Gaussian block (its first step then takes a pass);
    /// half-step stops are tried when `half`.
    pub(super) fn new(
        a: MatRef<'a, f32>,
        b: usize,
        sampled: bool,
        half: bool,
        mut rng: Rng,
    ) -> Self {
        let (m, n) = a.shape();
        let cap = (MAX_BASIS_BLOCKS * b).min(n);
        let (mut start, first) = if sampled {
            let (start, first) = sampled_start(a, b, &mut rng);
            (start, Some(first))
        } else {
            (Mat::<f64>::from_fn(n, b, |_, _| rng.normal()), None)
        };
        // The bases reserve their whole capacity but grow column by column as the
        // iteration fills them: the pages of columns never used (half of them in a
        // 5-step run) are never touched, where zeroing all of them took 10 % of a
        // 1024×2560 target's SVD (docs/PERFORMANCE.md).
        let (mut u, mut v) = (Mat::with_capacity(m, cap), Mat::with_capacity(n, cap));
        u.resize_with(m, 0, |_, _| 0.0);
        v.resize_with(n, 0, |_, _| 0.0);
        if sampled {
            put_cols(&mut v, 0, start.as_ref());
        } else {
            orthonormalize(&mut v, 0, &mut start, None, 0.0, &mut rng);
        }
        Lanczos {
            a,
            b,
            cap,
            u,
            v,
            h: Mat::zeros(cap, cap),
            cu: 0,
            tail: Mat::zeros(b, b),
            l_norm: None,
            coupling: (0, Mat::zeros(0, b)),
            r_norm: 0.0,
            passes: 0,
            start: first,
            scale: 0.0,
            rng,
            half,
        }
    }

    /// The U-side half of a block step: U_j from A V_pending, one pass (none for the
    /// first step, whose `A V₁` the start brought). Afterwards `A V[:, ..cu] = U H`
    /// with the square `H`; returns `R_j`, which the V-side half needs.
    fn left(&mut self) -> Option<Mat<f64>> {
        let (b, cu) = (self.b, self.cu);
        debug_assert!(cu + 2 * b <= self.cap);
        let (mut p, pn) = match self.start.take() {
            Some(p) => {
                let pn = (0..b).map(|j| col_norm(p.as_ref(), j)).fold(0.0, f64::max);
                if !pn.is_finite() {
                    return None;
                }
                (p, pn)
            }
            None => {
                self.passes += 1;
                product(self.a, self.v.as_ref().subcols(cu, b))?
            }
        };
        self.scale = self.scale.max(pn);
        let (off, ref cpl) = self.coupling;
        let known = (cpl.nrows() > 0).then(|| (off, cpl.as_ref()));
        let thr = DEFICIENT * self.scale;
        let (coeff, r) = orthonormalize(&mut self.u, cu, &mut p, known, thr, &mut self.rng);
        self.h
            .as_mut()
            .submatrix_mut(0, cu, cu, b)
            .copy_from(&coeff);
        self.h.as_mut().submatrix_mut(cu, cu, b, b).copy_from(&r);
        self.cu = cu + b;
        self.r_norm = norm2(r.as_ref());
        Some(r)
    }

    /// The V-side half of a block step: the next V_pending from `Aᵀ U_j`, one pass;
    /// `r` is `R_j` from [`Lanczos::left`].
    fn right(&mut self, r: Mat<f64>) -> Option<()> {
        let b = self.b;
        let cu = self.cu - b;
        let (mut z, zn) = product(self.a.transpose(), self.u.as_ref().subcols(cu, b))?;
        self.passes += 1;
        self.scale = self.scale.max(zn);
        // U_jᵀ A V = [0 … 0 R]: the only known coupling is Rᵀ on the pending block.
        let rt = r.transpose().to_owned();
        let thr = DEFICIENT * self.scale;
        let (_, l) = orthonormalize(
            &mut self.v,
            cu + b,
            &mut z,
            Some((cu, rt.as_ref())),
            thr,
            &mut self.rng,
        );
        self.coupling = (cu, l.transpose().to_owned());
        if self.half {
            self.l_norm = Some(norm2(l.as_ref()));
        }
        self.tail = l;
        Some(())
    }

    /// Rayleigh–Ritz on the square `H = Uᵀ A V[:, ..cu]`; these triplets satisfy
    /// `A vᵢ = θᵢ uᵢ`, as a thick restart needs.
    fn ritz_square(&self) -> Result<Ritz, SvdError> {
        let c = self.cu;
        let d = dense_svd(self.h.as_ref().submatrix(0, 0, c, c), true, true)?;
        let (theta, x, y) = (d.s, d.u.expect("asked for u"), d.v.expect("asked for v"));
        Ok(Ritz {
            theta,
            x,
            y,
            v_cols: c,
            est: Vec::new(),
        })
    }

    /// Rayleigh–Ritz for the stopping test, on one of two projections, `r` triplets.
    ///
    /// After a whole step (`pending`), the rectangular `K = Uᵀ A V = [H | coupling]`
    /// (cu × (cu + b)), which also uses the pending block: `Aᵀ uᵢ = θᵢ vᵢ` exactly and
    /// `A vᵢ − θᵢ uᵢ = (I − UUᵀ) A V_pending y_{i,pending}`, estimated by
    /// `‖R_last‖₂ ‖y_{i,pending}‖` (the next R is not known before the next pass).
    ///
    /// After the U-side half of a step (not `pending`), the square `K = H` (cu × cu):
    /// `A vᵢ = θᵢ uᵢ` exactly and `Aᵀ uᵢ − θᵢ vᵢ = V_next L_j x_{i,last}`, with `L_j`
    /// not known before the V-side pass; estimated by `‖L_{j−1}‖₂ ‖x_{i,last}‖`, the last
    /// block's part of `xᵢ` ([`HALF_TRY`] says how far to trust it). `None` before the
    /// first V-side half, when no L is known.
    ///
    /// The leading `r` triplets, from the leading `r` eigenpairs of `K Kᵀ = X Θ² Xᵀ`
    /// ([`leading_eigh`]) and `Y = Kᵀ X Θ⁻¹`, cheaper than the SVD of `K`
    /// (docs/PERFORMANCE.md); from the SVD of `K` when `θ_r < EIGH_FLOOR·θ₁`, below
    /// which squaring would cost the small triplets their accuracy.
    fn ritz_leading(&self, r: usize, pending: bool) -> Result<Option<Ritz>, SvdError> {
        let (b, c) = (self.b, self.cu);
        let l_norm = match (pending, self.l_norm) {
            (true, _) => 0.0,
            (false, Some(l)) => l,
            (false, None) => return Ok(None),
        };
        let cols = if pending { c + b } else { c };
        let mut k = Mat::<f64>::zeros(c, cols);
        k.as_mut()
            .submatrix_mut(0, 0, c, c)
            .copy_from(self.h.as_ref().submatrix(0, 0, c, c));
        if pending {
            let (off, ref cpl) = self.coupling;
            k.as_mut()
                .submatrix_mut(off, c, cpl.nrows(), b)
                .copy_from(cpl);
        }
        let (theta, x, y) = match leading_by_eigh(k.as_ref(), r) {
            Some(t) => t,
            None => {
                let d = dense_svd(k.as_ref(), true, true)?;
                let (x, y) = (d.u.expect("asked for u"), d.v.expect("asked for v"));
                (
                    d.s[..r].to_vec(),
                    x.subcols(0, r).to_owned(),
                    y.subcols(0, r).to_owned(),
                )
            }
        };
        let est = (0..r)
            .map(|i| {
                if pending {
                    self.r_norm * col_norm(y.as_ref().subrows(c, b), i)
                } else {
                    l_norm * col_norm(x.as_ref().subrows(c - b, b), i)
                }
            })
            .collect();
        Ok(Some(Ritz {
            theta,
            x,
            y,
            v_cols: cols,
            est,
        }))
    }

    /// The leading `r` Ritz vectors: (U X_r, V Y_r).
    fn vectors(&self, ritz: &Ritz, r: usize) -> (Mat<f64>, Mat<f64>) {
        let mut u = Mat::<f64>::zeros(self.u.nrows(), r);
        let mut v = Mat::<f64>::zeros(self.v.nrows(), r);
        let ub = self.u.as_ref().subcols(0, self.cu);
        let vb = self.v.as_ref().subcols(0, ritz.v_cols);
        matmul(
            u.as_mut(),
            Accum::Replace,
            ub,
            ritz.x.as_ref().subcols(0, r),
            1.0,
            PAR,
        );
        matmul(
            v.as_mut(),
            Accum::Replace,
            vb,
            ritz.y.as_ref().subcols(0, r),
            1.0,
            PAR,
        );
        (u, v)
    }

    /// Thick restart: keep the leading `r` square Ritz triplets and the pending block.
    /// Then `A V_r = U_r Θ_r` and `Aᵀ U_r = V_r Θ_r + V_pending L X_{last,r}`.
    fn restart(&mut self, r: usize) -> Result<(), SvdError> {
        let (b, c) = (self.b, self.cu);
        let ritz = self.ritz_square()?;
        let (u, v) = self.vectors(&ritz, r);
        let pending = self.v.as_ref().subcols(c, b).to_owned();
        put_cols(&mut self.u, 0, u.as_ref());
        put_cols(&mut self.v, 0, v.as_ref());
        put_cols(&mut self.v, r, pending.as_ref());
        self.h.as_mut().submatrix_mut(0, 0, c, c).fill(0.0);
        for i in 0..r {
            self.h[(i, i)] = ritz.theta[i];
        }
        let mut lx = Mat::<f64>::zeros(b, r);
        let last = ritz.x.as_ref().submatrix(c - b, 0, b, r);
        matmul(
            lx.as_mut(),
            Accum::Replace,
            self.tail.as_ref(),
            last,
            1.0,
            PAR,
        );
        self.coupling = (0, lx.transpose().to_owned());
        self.cu = r;
        Ok(())
    }

    pub(super) fn run(
        &mut self,
        w: MatRef<'_, f32>,
        k: usize,
        opts: &SvdOptions,
    ) -> Result<Svd, SvdError> {
        let b = self.b;
        let mut target = opts.tol;
        // Half-step stops are tried until one fails its certificate, from the step
        // after a whole step's estimate within HALF_AHEAD of the target.
        let mut half = self.half;
        let mut last_est = f64::INFINITY;
        loop {
            let r = self.left().ok_or_else(|| product_failure(w))?;
            // A failed half-step certificate must leave room for the V-side pass and
            // the whole step's certificate.
            if half
                && last_est <= HALF_AHEAD * target
                && self.passes + 1 + 2 * CERTIFICATE_PASSES <= opts.max_passes
            {
                if let Some(rz) = self.ritz_leading(k, false)? {
                    if rz.est_rel(k) <= HALF_TRY * target {
                        let done = self.certify(&rz, k, opts);
                        if done.converged {
                            return Ok(done);
                        }
                        half = false;
                    }
                }
            }
            self.right(r).ok_or_else(|| product_failure(w))?;
            let rz = self
                .ritz_leading(k, true)?
                .expect("a whole step's projection");
            let est_rel = rz.est_rel(k);
            last_est = est_rel;
            let can_step = self.passes + STEP_PASSES + CERTIFICATE_PASSES <= opts.max_passes;
            if est_rel <= target || !can_step {
                let done = self.certify(&rz, k, opts);
                let can_step = self.passes + STEP_PASSES + CERTIFICATE_PASSES <= opts.max_passes;
                if done.converged || !can_step {
                    return Ok(done);
                }
                // The estimate was optimistic (or the f32 floor is near): aim lower.
                target = target.min(est_rel) * 0.1;
            }
            if self.cu + 2 * b > self.cap {
                self.restart(b)?;
            }
        }
    }

    /// The leading `k` triplets of `rz` with their certificate (two passes, counted):
    /// `converged` when every residual is within `opts.tol`.
    fn certify(&mut self, rz: &Ritz, k: usize, opts: &SvdOptions) -> Svd {
        let (u, v) = self.vectors(rz, k);
        let s = rz.theta[..k].to_vec();
        let res = residuals(self.a, &s, u.as_ref(), v.as_ref());
        self.passes += CERTIFICATE_PASSES;
        let converged = res.iter().all(|&r| r <= opts.tol);
        Svd {
            s,
            u,
            v,
            residuals: res,
            passes: self.passes,
            converged,
        }
    }
}

impl Ritz {
    /// The largest of the first `k` estimated residuals relative to θ₁ (0 when θ₁ is).
    fn est_rel(&self, k: usize) -> f64 {
        let est_max = self.est[..k].iter().copied().fold(0.0f64, f64::max);
        if self.theta[0] > 0.0 {
            est_max / self.theta[0]
        } else {
            0.0
        }
    }
}

/// `‖m‖₂` of a small block (its largest singular value), infinite when the SVD fails.
fn norm2(m: MatRef<'_, f64>) -> f64 {
    dense_svd(m, false, false).map_or(f64::INFINITY, |d| d.s[0])
}

/// The leading `r` singular triplets of `k` (c × (c + b), c ≥ r) from the
/// leading eigenpairs of `k kᵀ` ([`leading_eigh`]): `(θ, X, Y)` with
/// `Y = kᵀ X Θ⁻¹`, or `None` when `θ_r ≤ EIGH_FLOOR·θ₁` (or the decomposition fails).
/// The squared problem resolves `θᵢ` to about `u·θ₁²/θᵢ` and keeps `Y` orthonormal to
/// about `u·(θ₁/θᵢ)²`: 1e-12 at the floor.
pub(super) fn leading_by_eigh(
    k: MatRef<'_, f64>,
    r: usize,
) -> Option<(Vec<f64>, Mat<f64>, Mat<f64>)> {
    let c = k.nrows();
    let mut g = Mat::<f64>::zeros(c, c);
    matmul(g.as_mut(), Accum::Replace, k, k.transpose(), 1.0, PAR);
    let (lambda, x) = leading_eigh(g.as_ref(), r)?;
    let theta: Vec<f64> = lambda.iter().map(|&l| l.max(0.0).sqrt()).collect();
    if !(theta[0].is_finite() && theta[r - 1] > EIGH_FLOOR * theta[0]) {
        return None;
    }
    let mut y = Mat::<f64>::zeros(k.ncols(), r);
    matmul(
        y.as_mut(),
        Accum::Replace,
        k.transpose(),
        x.as_ref(),
        1.0,
        PAR,
    );
    for (j, &t) in theta.iter().enumerate() {
        let inv = 1.0 / t;
        y.col_as_slice_mut(j).iter_mut().for_each(|v| *v *= inv);
    }
    Some((theta, x, y))
}
