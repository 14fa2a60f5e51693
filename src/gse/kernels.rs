//! The f64 kernels of the reference layer and lab: dot products and the three
//! products of a linear layer's forward and backward pass, in a fixed summation
//! order (so results do not depend on threads or SIMD width).

/// `Σ a_i b_i` with eight interleaved partial sums (combined in a fixed order).
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0.0f64; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail
}

/// `y += a · x`.
pub fn axpy(a: f64, x: &[f64], y: &mut [f64]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}

/// `out [T, m] = x [T, n] · wᵀ` with `w` `[m, n]`.
pub fn matmul_xwt(x: &[f64], w: &[f64], tokens: usize, n: usize, m: usize, out: &mut [f64]) {
    debug_assert_eq!(x.len(), tokens * n);
    debug_assert_eq!(w.len(), m * n);
    for t in 0..tokens {
        let xt = &x[t * n..(t + 1) * n];
        for (o, wi) in out[t * m..(t + 1) * m]
            .iter_mut()
            .zip(w.chunks_exact(n.max(1)))
        {
            *o = dot(xt, wi);
        }
    }
}

/// `out [T, n] += dy [T, m] · w [m, n]`.
pub fn matmul_acc_dyw(dy: &[f64], w: &[f64], tokens: usize, m: usize, n: usize, out: &mut [f64]) {
    for t in 0..tokens {
        let o = &mut out[t * n..(t + 1) * n];
        for (i, &g) in dy[t * m..(t + 1) * m].iter().enumerate() {
            if g != 0.0 {
                axpy(g, &w[i * n..(i + 1) * n], o);
            }
        }
    }
}

/// `out [m, n] += dyᵀ · x` with `dy` `[T, m]`, `x` `[T, n]`.
pub fn matmul_acc_dytx(dy: &[f64], x: &[f64], tokens: usize, m: usize, n: usize, out: &mut [f64]) {
    for t in 0..tokens {
        let xt = &x[t * n..(t + 1) * n];
        for (i, &g) in dy[t * m..(t + 1) * m].iter().enumerate() {
            if g != 0.0 {
                axpy(g, xt, &mut out[i * n..(i + 1) * n]);
            }
        }
    }
}
