#!/usr/bin/env bash
# Benchmark of the truncated SVD engine (src/svd/) on synthetic f32 weights of the
# real target shapes, single-threaded, release build. Not a test: it prints figures.
#
#   scripts/bench-svd.sh [REPS] [--exact]
#
# REPS (default 3) runs per case, each with another seed; --exact also runs the dense
# f64 SVD once per noisy case (about a minute each) to compare σ13..σ16 against it.
# Synthetic matrices are cached in $GSE_BENCH_DIR (default $TMPDIR/gse-svd-bench),
# beside the scratch crate that links the library; timings on a busy machine vary.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
dir=${GSE_BENCH_DIR:-${TMPDIR:-/tmp}/gse-svd-bench}
mkdir -p "$dir/src" "$dir/data"
cp "$repo/Cargo.lock" "$dir/Cargo.lock"
cat > "$dir/Cargo.toml" <<EOF
[package]
name = "gse-svd-bench"
version = "0.0.0"
edition = "2021"
publish = false

[dependencies]
gse = { path = "$repo" }
faer = { version = "=0.24.4", default-features = false, features = ["std", "linalg"] }

[profile.release]
debug = 1
codegen-units = 4

[workspace]
EOF
cat > "$dir/src/main.rs" <<'EOF'
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use gse::rng::Rng;
use gse::svd::{svd, SvdMethod, SvdOptions};
use std::time::Instant;

/// Orthonormal m × r (QR of a seeded Gaussian).
fn orthonormal(m: usize, r: usize, rng: &mut Rng) -> Mat<f64> {
    Mat::<f64>::from_fn(m, r, |_, _| rng.normal()).qr().compute_thin_Q()
}

/// Row-major f32 `U diag(sig) Vᵀ + noise·G`.
fn spectral(m: usize, n: usize, sig: &[f64], noise: f64, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    let r = sig.len();
    let u = orthonormal(m, r, &mut rng);
    let v = orthonormal(n, r, &mut rng);
    let us = Mat::<f32>::from_fn(m, r, |i, j| (u[(i, j)] * sig[j]) as f32);
    let v32 = Mat::<f32>::from_fn(n, r, |i, j| v[(i, j)] as f32);
    let mut wt = Mat::<f32>::zeros(n, m); // Wᵀ column-major = W row-major
    matmul(wt.as_mut(), Accum::Replace, v32.as_ref(), us.transpose(), 1.0f32, Par::Seq);
    let mut buf = vec![0f32; m * n];
    for i in 0..m {
        buf[i * n..(i + 1) * n].copy_from_slice(wt.col_as_slice(i));
    }
    if noise > 0.0 {
        buf.iter_mut().for_each(|x| *x += (noise * rng.normal()) as f32);
    }
    buf
}

fn cached(name: &str, len: usize, make: impl FnOnce() -> Vec<f32>) -> Vec<f32> {
    let path = format!("{}/data/{name}.f32", std::env::var("BENCH_DIR").unwrap());
    if let Ok(b) = std::fs::read(&path) {
        if b.len() == 4 * len {
            return b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        }
    }
    let w = make();
    let bytes: Vec<u8> = w.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(&path, bytes).unwrap();
    w
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let reps: u64 = args.iter().find_map(|a| a.parse().ok()).unwrap_or(3);
    let with_exact = args.iter().any(|a| a == "--exact");
    let pl = |r: usize| (1..=r).map(|i| (i as f64).powf(-0.5)).collect::<Vec<f64>>();
    let floor = |m: usize, n: usize, c: f64| c / ((m as f64).sqrt() + (n as f64).sqrt());
    type Case = (&'static str, usize, usize, Box<dyn Fn() -> (Vec<f64>, f64)>);
    let cases: Vec<Case> = vec![
        ("powerlaw-full 9728x2560", 9728, 2560, Box::new(move || (pl(2560), 0.0))),
        ("powerlaw-full 4096x4096", 4096, 4096, Box::new(move || (pl(4096), 0.0))),
        ("powerlaw64+noise 9728x2560", 9728, 2560, Box::new(move || (pl(64), floor(9728, 2560, 0.1)))),
        ("exp64+noise 4096x4096", 4096, 4096,
            Box::new(move || ((0..64).map(|i| (-(i as f64) / 12.0).exp()).collect(), floor(4096, 4096, 0.05)))),
        ("gaussian 9728x2560", 9728, 2560, Box::new(|| (Vec::new(), 1.0))),
    ];
    println!("case | s/svd (min, median) | max passes | all converged | worst residual | max|Δσ13..16|/σ1 (reference)");
    for (idx, (name, m, n, spec)) in cases.iter().enumerate() {
        let (sig, noise) = spec();
        let key = name.replace(' ', "_");
        let buf = cached(&key, m * n, || {
            if sig.is_empty() {
                let mut rng = Rng::new(idx as u64);
                (0..m * n).map(|_| rng.normal() as f32).collect()
            } else {
                spectral(*m, *n, &sig, noise, idx as u64)
            }
        });
        let w = MatRef::from_row_major_slice(&buf, *m, *n);
        // Reference σ: exact by construction without noise, else the dense f64 SVD.
        let reference: Option<(Vec<f64>, &str)> = if noise == 0.0 {
            Some((sig.clone(), "by construction"))
        } else if with_exact && !sig.is_empty() {
            let o = SvdOptions { method: SvdMethod::Exact, ..SvdOptions::default() };
            Some((svd(w, &o).unwrap().s, "dense f64 svd"))
        } else {
            None
        };
        let mut times = Vec::new();
        let (mut passes, mut converged, mut worst, mut dsig) = (0, true, 0.0f64, 0.0f64);
        for seed in 0..reps {
            let opts = SvdOptions { seed, ..SvdOptions::default() };
            let t = Instant::now();
            let r = svd(w, &opts).unwrap();
            times.push(t.elapsed().as_secs_f64());
            passes = passes.max(r.passes);
            converged &= r.converged;
            worst = r.residuals.iter().copied().fold(worst, f64::max);
            if let Some((s, _)) = &reference {
                dsig = (12..16).map(|i| (r.s[i] - s[i]).abs() / s[0]).fold(dsig, f64::max);
            }
        }
        let how = reference.as_ref().map_or("-".to_string(), |(_, how)| format!("{dsig:.1e} ({how})"));
        let line = format!("{passes} | {converged} | {worst:.2e} | {how}");
        times.sort_by(f64::total_cmp);
        println!("{name} | {:.3}, {:.3} | {line}", times[0], times[times.len() / 2]);
    }
}
EOF
cd "$dir"
BENCH_DIR="$dir" cargo run --quiet --release -- "$@"
