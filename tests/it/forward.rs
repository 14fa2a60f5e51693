//! `gse forward`: golden vectors against an independent numpy implementation, the
//! expectation invariant E_x[W_eq(x)] = W0 at init measured through the binary, and
//! the errors a user can cause.

#![allow(clippy::needless_range_loop)]

use std::path::{Path, PathBuf};

use crate::common::{f32_bytes, gse, python, raw, st_file, synth, tmp, write};
use gse::io::checkpoint::Checkpoint;
use gse::util::rng::Rng;

const REFERENCE: &str = include_str!("../reference/forward_reference.py");

const GATE: &str = "model.language_model.layers.0.mlp.gate_proj";
const DOWN: &str = "model.language_model.layers.0.mlp.down_proj";
const QKV: &str = "model.visual.blocks.0.attn.qkv";

/// `gse init` of a few targets of a fresh synthesized model; returns (model, adapter).
fn init(root: &Path, dtype: &str, extra: &[&str]) -> (PathBuf, PathBuf) {
    let model = root.join("m");
    synth(&model, dtype, 1, 3, 2);
    let out = root.join("g");
    let mut args = vec![
        "-q",
        "init",
        model.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--target",
        r"layers\.0\.mlp\.(gate|down)_proj$",
        "--target",
        r"blocks\.0\.attn\.qkv$",
        "--seed",
        "5",
    ];
    args.extend_from_slice(extra);
    gse(root, &args).ok();
    (model, out)
}

/// `T × n` Gaussian inputs (seeded), with row 1 all zero: its logits are all 0, an
/// exact tie, so the top-k must be experts 0 … k−1 with equal weights.
fn inputs(path: &Path, t: usize, n: usize, seed: u64) -> Vec<f32> {
    let mut r = Rng::new(seed);
    let mut x: Vec<f32> = (0..t * n).map(|_| r.normal() as f32).collect();
    x[n..2 * n].iter_mut().for_each(|v| *v = 0.0);
    write(
        path,
        st_file(&[raw("x", "F32", &[t, n], f32_bytes(&x))], None),
    );
    x
}

fn forward(root: &Path, adapter: &Path, module: &str, x: &Path, y: &Path) {
    gse(
        root,
        &[
            "-q",
            "forward",
            adapter.to_str().unwrap(),
            "--module",
            module,
            "--input",
            x.to_str().unwrap(),
            "--out",
            y.to_str().unwrap(),
        ],
    )
    .ok();
}

fn reference(adapter: &Path, module: &str, x: &Path, y: &Path) -> serde_json::Value {
    let out = python(
        REFERENCE,
        &[
            adapter.to_str().unwrap(),
            module,
            x.to_str().unwrap(),
            y.to_str().unwrap(),
        ],
    );
    serde_json::from_str(out.trim()).unwrap()
}

fn read(path: &Path, name: &str) -> (Vec<usize>, Vec<u8>) {
    let ck = Checkpoint::open(path.to_str().unwrap(), None).unwrap();
    let t = ck.require(name).unwrap();
    (t.shape.clone(), ck.bytes(t).to_vec())
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn i64s(bytes: &[u8]) -> Vec<i64> {
    bytes
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[test]
fn golden_vectors_match_numpy_paper_and_reference_conventions() {
    let d = tmp();
    // Paper convention on an f32 model; reference convention with bf16 factors on a
    // bf16 model (so the reference also decodes bf16 W̃0 and factors).
    for (case, dtype, extra) in [
        ("paper", "f32", vec![]),
        (
            "reference",
            "bf16",
            vec!["--convention", "reference", "--adapter-dtype", "bf16"],
        ),
    ] {
        let root = d.path().join(case);
        std::fs::create_dir_all(&root).unwrap();
        let (_, adapter) = init(&root, dtype, &extra);
        // gate [128, 64] and down [64, 128] of the text model; vision qkv [96, 32] has a bias.
        for (module, n) in [(GATE, 64), (DOWN, 128), (QKV, 32)] {
            let x = root.join(format!("x-{n}.safetensors"));
            inputs(&x, 40, n, 7);
            let y = root.join(format!("y-{n}.safetensors"));
            forward(&root, &adapter, module, &x, &y);
            let rep = reference(&adapter, module, &x, &y);
            assert_eq!(rep["ok"], true, "{case} {module}: {rep}");
            // The check is not vacuous: outputs are O(0.1..1) and errors within a few f32 ulps.
            assert!(rep["y_max_abs"].as_f64().unwrap() > 1e-2, "{rep}");
            let (shape, b) = read(&y, "topk_indices");
            assert_eq!(shape, vec![40, 2]);
            let idx = i64s(&b);
            assert_eq!(&idx[2..4], &[0, 1], "{case} {module}: tie of the zero row");
            let (_, w) = read(&y, "topk_weights");
            assert_eq!(&f32s(&w)[2..4], &[0.5, 0.5]);
            let (shape, _) = read(&y, "y");
            let m = if module == DOWN {
                64
            } else if module == QKV {
                96
            } else {
                128
            };
            assert_eq!(shape, vec![40, m]);
            let (shape, f) = read(&y, "f");
            assert_eq!(shape, vec![7]);
            // Σ f_i = k = 2 (f counts top-k picks / T).
            let sum: f32 = f32s(&f).iter().sum();
            assert!((sum - 2.0).abs() < 1e-5, "{sum}");
        }
    }
}

/// Solves `g c = b` for a small SPD `g` by Gauss–Jordan elimination with pivoting.
fn solve(mut g: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
    let n = b.len();
    for c in 0..n {
        let p = (c..n)
            .max_by(|&i, &j| g[i][c].abs().total_cmp(&g[j][c].abs()))
            .unwrap();
        g.swap(c, p);
        b.swap(c, p);
        for r in 0..n {
            if r != c {
                let f = g[r][c] / g[c][c];
                for k in c..n {
                    g[r][k] -= f * g[c][k];
                }
                b[r] -= f * b[c];
            }
        }
    }
    (0..n).map(|i| b[i] / g[i][i]).collect()
}

/// Mean over tokens of `W_eq(x_t)·u` against `W0·u`, through `gse forward` only.
///
/// Construction: with `W_z` the router (`[E, n]`, full row rank), `x'_t = W_z⁺ ζ_t`
/// with `ζ_t ~ N(0, I_E)` and `x_t = x'_t + u` with `u` in the null space of `W_z`.
/// Both tokens have logits exactly `ζ_t`, so the same routing, and
/// `y_t − y'_t = W_eq(ζ_t) u`. The logits are i.i.d. across experts, so routing is
/// symmetric and `E[w_i] = 1/E` exactly: the paper's backbone adjustment then gives
/// `E[y_t − y'_t] = W0 u`. Returns `(χ², m)` with
/// `χ² = Σ_j ((mean_j − (W0 u)_j) / se_j)²`, which is about `m` (± √(2m)) when the
/// invariant holds, and `‖mean − W0 u‖ / ‖W0 u‖`.
fn expectation_statistic(
    root: &Path,
    model: &Path,
    adapter: &Path,
    pairs: usize,
) -> (f64, usize, f64) {
    let (m, n) = (128, 64);
    let ad = gse::gse::adapter::Adapter::open(adapter).unwrap();
    let fac = ad.factors(GATE, m, n).unwrap();
    let e = ad.config.num_specialized_experts;
    let wz: Vec<Vec<f64>> = (0..e)
        .map(|i| {
            fac.router[i * n..(i + 1) * n]
                .iter()
                .map(|&v| v as f64)
                .collect()
        })
        .collect();
    let gram: Vec<Vec<f64>> = (0..e)
        .map(|i| {
            (0..e)
                .map(|j| (0..n).map(|k| wz[i][k] * wz[j][k]).sum())
                .collect()
        })
        .collect();
    // x = W_zᵀ (W_z W_zᵀ)⁻¹ ζ has W_z x = ζ.
    let pinv = |zeta: &[f64]| -> Vec<f64> {
        let c = solve(gram.clone(), zeta.to_vec());
        (0..n)
            .map(|k| (0..e).map(|i| wz[i][k] * c[i]).sum())
            .collect()
    };
    let mut r = Rng::new(11);
    let v: Vec<f64> = (0..n).map(|_| r.normal()).collect();
    let wv: Vec<f64> = (0..e)
        .map(|i| (0..n).map(|k| wz[i][k] * v[k]).sum())
        .collect();
    let back = pinv(&wv);
    let u: Vec<f64> = (0..n).map(|k| v[k] - back[k]).collect();
    let mut rows: Vec<f32> = Vec::with_capacity(2 * pairs * n);
    let mut primes: Vec<f32> = Vec::with_capacity(pairs * n);
    for _ in 0..pairs {
        let zeta: Vec<f64> = (0..e).map(|_| r.normal()).collect();
        let xp = pinv(&zeta);
        rows.extend(xp.iter().zip(&u).map(|(a, b)| (a + b) as f32));
        primes.extend(xp.iter().map(|&a| a as f32));
    }
    rows.extend_from_slice(&primes);
    let x = root.join("xe.safetensors");
    write(
        &x,
        st_file(&[raw("x", "F32", &[2 * pairs, n], f32_bytes(&rows))], None),
    );
    let y = root.join("ye.safetensors");
    forward(root, adapter, GATE, &x, &y);
    let (_, yb) = read(&y, "y");
    let yv = f32s(&yb);
    let (_, ib) = read(&y, "topk_indices");
    let idx = i64s(&ib);
    let k = ad.config.top_k;
    assert_eq!(
        &idx[..pairs * k],
        &idx[pairs * k..],
        "x_t and x'_t must be routed identically (same logits by construction)"
    );
    // W0 u from the original checkpoint.
    let ck = Checkpoint::open(model.to_str().unwrap(), None).unwrap();
    let w0 = ck
        .read_f32(ck.require(&format!("{GATE}.weight")).unwrap())
        .unwrap();
    let w0u: Vec<f64> = (0..m)
        .map(|i| (0..n).map(|j| w0[i * n + j] as f64 * u[j]).sum())
        .collect();
    let mut chi2 = 0.0;
    let (mut num, mut den) = (0.0, 0.0);
    for (i, target) in w0u.iter().enumerate() {
        let d: Vec<f64> = (0..pairs)
            .map(|t| yv[t * m + i] as f64 - yv[(pairs + t) * m + i] as f64)
            .collect();
        let mean = d.iter().sum::<f64>() / pairs as f64;
        let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (pairs - 1) as f64;
        let se2 = var / pairs as f64;
        chi2 += (mean - target).powi(2) / se2;
        num += (mean - target).powi(2);
        den += target * target;
    }
    (chi2, m, (num / den).sqrt())
}

#[test]
fn mean_equivalent_weight_approaches_w0_at_init() {
    let d = tmp();
    let pairs = 6000;
    // Paper convention: E[W_eq] = W0, so χ² ≈ m = 128 (sd 16); 128 + 6·16 = 224 bounds it.
    let root = d.path().join("paper");
    std::fs::create_dir_all(&root).unwrap();
    let (model, adapter) = init(&root, "f32", &[]);
    let (chi2, m, rel) = expectation_statistic(&root, &model, &adapter, pairs);
    let bound = m as f64 + 6.0 * (2.0 * m as f64).sqrt();
    assert!(
        chi2 < bound,
        "paper: χ² = {chi2:.1} over {m} outputs, relative gap {rel:.2e}"
    );
    // The test can fail: under the reference convention E[W_eq] − W0 =
    // −(1 − 1/E)(1/ρ) Σ_i U_i Σ_i V_iᵀ (gse-math.md), and the same statistic sees it.
    let root = d.path().join("reference");
    std::fs::create_dir_all(&root).unwrap();
    let (model, adapter) = init(&root, "f32", &["--convention", "reference"]);
    let (chi2_ref, _, rel_ref) = expectation_statistic(&root, &model, &adapter, pairs);
    assert!(
        chi2_ref > 10.0 * bound,
        "reference: χ² = {chi2_ref:.1} should reject E[W_eq] = W0 (relative gap {rel_ref:.2e})"
    );
    eprintln!("paper: χ² {chi2:.1} (m = {m}), relative gap {rel:.2e}; reference: χ² {chi2_ref:.1}, gap {rel_ref:.2e}");
}

#[test]
fn user_errors_exit_2_and_name_the_problem() {
    let d = tmp();
    let root = d.path();
    let (_, adapter) = init(root, "f32", &[]);
    let a = adapter.to_str().unwrap();
    let x = root.join("x.safetensors");
    inputs(&x, 4, 64, 1);
    let xs = x.to_str().unwrap();
    let y = root.join("y.safetensors");
    let ys = y.to_str().unwrap();
    // Not a target.
    let err = gse(
        root,
        &[
            "forward",
            a,
            "--module",
            "model.nope",
            "--input",
            xs,
            "--out",
            ys,
        ],
    )
    .fails();
    assert!(err.contains("`model.nope` is not a target"), "{err}");
    // Wrong width: down_proj takes 128 inputs.
    let err = gse(
        root,
        &["forward", a, "--module", DOWN, "--input", xs, "--out", ys],
    )
    .fails();
    assert!(
        err.contains("tensor `x`") && err.contains("[4, 128]"),
        "{err}"
    );
    // Two tensors in the input file.
    let two = root.join("two.safetensors");
    write(
        &two,
        st_file(
            &[
                raw("a", "F32", &[1, 64], f32_bytes(&[0.0; 64])),
                raw("b", "F32", &[1, 64], f32_bytes(&[0.0; 64])),
            ],
            None,
        ),
    );
    let err = gse(
        root,
        &[
            "forward",
            a,
            "--module",
            GATE,
            "--input",
            two.to_str().unwrap(),
            "--out",
            ys,
        ],
    )
    .fails();
    assert!(err.contains("holds 2 tensors"), "{err}");
    // A non-finite input names the element.
    let nan = root.join("nan.safetensors");
    let mut v = vec![0.0f32; 64];
    v[5] = f32::NAN;
    write(
        &nan,
        st_file(&[raw("x", "F32", &[1, 64], f32_bytes(&v))], None),
    );
    let err = gse(
        root,
        &[
            "forward",
            a,
            "--module",
            GATE,
            "--input",
            nan.to_str().unwrap(),
            "--out",
            ys,
        ],
    )
    .fails();
    assert!(
        err.contains("non-finite") && err.contains("element 5"),
        "{err}"
    );
    // Output over the input, or inside the adapter directory, is refused.
    let err = gse(
        root,
        &["forward", a, "--module", GATE, "--input", xs, "--out", xs],
    )
    .fails();
    assert!(err.contains("refusing to write"), "{err}");
    let inside = adapter.join("y.safetensors");
    let err = gse(
        root,
        &[
            "forward",
            a,
            "--module",
            GATE,
            "--input",
            xs,
            "--out",
            inside.to_str().unwrap(),
        ],
    )
    .fails();
    assert!(err.contains("refusing to write"), "{err}");
    // A missing adapter directory.
    let err = gse(
        root,
        &[
            "forward", "nowhere", "--module", GATE, "--input", xs, "--out", ys,
        ],
    )
    .fails();
    assert!(err.contains("nowhere"), "{err}");
    assert!(!y.exists(), "no output after failures");
}

#[test]
fn leading_dimensions_are_tokens_as_in_nn_linear() {
    // [2, 5, n] and [n] inputs give the bytes of the [10, n] and [1, n] runs, with the
    // leading dimensions kept in y and the top-k tensors.
    let d = tmp();
    let root = d.path();
    let (_, adapter) = init(root, "f32", &[]);
    let flat = root.join("flat.safetensors");
    let x = inputs(&flat, 10, 64, 3);
    let cube = root.join("cube.safetensors");
    write(
        &cube,
        st_file(&[raw("x", "F32", &[2, 5, 64], f32_bytes(&x))], None),
    );
    let one = root.join("one.safetensors");
    write(
        &one,
        st_file(&[raw("x", "F32", &[64], f32_bytes(&x[..64]))], None),
    );
    let one_row = root.join("one-row.safetensors");
    write(
        &one_row,
        st_file(&[raw("x", "F32", &[1, 64], f32_bytes(&x[..64]))], None),
    );
    let (yf, yc, y1, y1r) = (
        root.join("yf.safetensors"),
        root.join("yc.safetensors"),
        root.join("y1.safetensors"),
        root.join("y1r.safetensors"),
    );
    forward(root, &adapter, GATE, &flat, &yf);
    forward(root, &adapter, GATE, &cube, &yc);
    forward(root, &adapter, GATE, &one, &y1);
    forward(root, &adapter, GATE, &one_row, &y1r);
    for name in ["y", "topk_indices", "topk_weights", "f", "P", "l_bal"] {
        let (sf, bf) = read(&yf, name);
        let (sc, bc) = read(&yc, name);
        assert_eq!(bf, bc, "{name}");
        if sf.len() == 2 {
            assert_eq!(sc, vec![2, 5, sf[1]], "{name}");
        } else {
            assert_eq!(sc, sf, "{name}");
        }
        let (s1, b1) = read(&y1, name);
        let (s1r, b1r) = read(&y1r, name);
        assert_eq!(b1, b1r, "{name}");
        if s1r.len() == 2 {
            assert_eq!(s1, vec![s1r[1]], "{name}");
        }
    }
    // The last dimension must still be n.
    let bad = root.join("bad.safetensors");
    write(
        &bad,
        st_file(&[raw("x", "F32", &[2, 5, 63], f32_bytes(&x[..630]))], None),
    );
    let err = gse(
        root,
        &[
            "forward",
            adapter.to_str().unwrap(),
            "--module",
            GATE,
            "--input",
            bad.to_str().unwrap(),
            "--out",
            root.join("yb.safetensors").to_str().unwrap(),
        ],
    )
    .fails();
    assert!(err.contains("[2, 5, 64]"), "{err}");
}
