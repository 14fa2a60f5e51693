"""Independent numpy reference for `gse verify` (driven by tests/it/verify.rs).

Safetensors are parsed by hand (merge_reference.py beside this file); nothing is
shared with gse. Commands (each prints one JSON object on stdout):

  gap ORIGINAL ADAPTER
      The reference convention's expected gap from an exact f64 SVD of each W0
      (numpy.linalg.svd), never from the stored factors:
        W0 − E[W_eq] = Σ_g (c − 1/G)·U_g Σ_g V_gᵀ/ρ + Σ_i (c − 1/E)·U_i Σ_i V_iᵀ/ρ,
      with c = init_cof; for G = 1, c = 1 this is (1 − 1/E)·(1/ρ)·Σ_i U_i Σ_i V_iᵀ.
      Per target: fro, rel_fro (÷ ‖W0‖_F), max_abs.

  invariant ORIGINAL ADAPTER
      E[W_eq] − W0 = W̃0 + (1/G)Σ s_g B_g A_g + (1/E)Σ s_i B_i A_i − W0 from the
      stored tensors, in f64. Per target: max_abs, rel_fro, bound_max_abs (½ulp(W̃0)),
      worst_ratio = max |W̃0 + W_res − W0| / (½ulp(W̃0) + 2⁻⁴⁰(|W0| + |W̃0|)), where
      W_res = Σ_e c_e s_e B_e A_e with c_e the weights init subtracted.
"""

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from merge_reference import SLACK, decode, folded, load_dir, open_adapter, ulp  # noqa: E402


def gap(original, adapter):
    cfg, _ = open_adapter(adapter)
    orig = load_dir(original)
    g, e = cfg["num_generalized_experts"], cfg["num_specialized_experts"]
    rg, d = cfg["generalized_rank"], cfg["specialized_rank"]
    rho = cfg.get("rho") or 1.0
    c = cfg.get("init_cof") or 1.0
    out = {}
    for module in cfg["target_modules"]:
        w0 = decode(*orig[f"{module}.weight"][:3])
        u, s, vt = np.linalg.svd(w0, full_matrices=False)
        coef = np.zeros(len(s))
        coef[: g * rg] = c - 1.0 / g if g else 0.0
        coef[g * rg : g * rg + e * d] = c - 1.0 / e if e else 0.0
        gm = (u * (coef * s / rho)) @ vt
        out[module] = {
            "fro": float(np.linalg.norm(gm)),
            "rel_fro": float(np.linalg.norm(gm) / np.linalg.norm(w0)),
            "max_abs": float(np.max(np.abs(gm))),
            "sigma": s[: g * rg + e * d].tolist(),
        }
    print(json.dumps(out))


def invariant(original, adapter):
    cfg, at = open_adapter(adapter)
    orig = load_dir(original)
    base = load_dir(os.path.join(adapter, "base"))
    g, e = cfg["num_generalized_experts"], cfg["num_specialized_experts"]
    c = (cfg.get("init_cof") or 1.0) if cfg["convention"] == "reference" else None
    expected = [1.0 / g if g else 0.0] * g + [1.0 / e if e else 0.0] * e
    init_w = expected if c is None else [c] * (g + e)
    out = {}
    for module in cfg["target_modules"]:
        name = f"{module}.weight"
        w0 = decode(*orig[name][:3])
        bdt, bsh, braw, _ = base[name]
        wt = decode(bdt, bsh, braw)
        eq = folded(at, cfg, module, wt, expected)
        back = folded(at, cfg, module, wt, init_w)
        half = 0.5 * ulp(wt, bdt)
        dev = eq - w0
        out[module] = {
            "max_abs": float(np.max(np.abs(dev))),
            "rel_fro": float(np.linalg.norm(dev) / np.linalg.norm(w0)),
            "bound_max_abs": float(np.max(half)),
            "worst_ratio": float(
                np.max(np.abs(back - w0) / (half + SLACK * (np.abs(w0) + np.abs(wt))))
            ),
        }
    print(json.dumps(out))


if __name__ == "__main__":
    cmd, args = sys.argv[1], sys.argv[2:]
    {"gap": gap, "invariant": invariant}[cmd](*args)
