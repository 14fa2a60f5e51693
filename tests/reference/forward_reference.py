#!/usr/bin/env python3
"""Independent numpy implementation of the GSE layer forward pass (gse-math.md),
used to check `gse forward`'s golden vectors.

    python3 forward_reference.py ADAPTER_DIR MODULE X.safetensors Y.safetensors

Reads everything from the files themselves (safetensors parsed by hand: 8-byte
little-endian header length, JSON header, raw little-endian data; BF16 widened by
shifting into the top half of an IEEE binary32), computes in float64:

    z = W_z x,  p = softmax(z),  Ω = the k largest z (stable sort: lower index on ties)
    w_i = exp(z_i) / Σ_{j∈Ω} exp(z_j)
    y = W̃0 x + (1/G) Σ_j s_j B_j A_j x + Σ_{i∈Ω} w_i s_i B_i A_i x (+ bias)
    f_i = #picks / T,  P_i = mean p_i,  L_bal = E Σ f_i P_i

and compares with Y (written by gse in f32, rounded once from its f64 result):
every y within 2^-24 |y| (that one rounding) + 2^-40 · Σ|terms| (summation order);
top-k indices equal; weights, P and L_bal within 2^-23 relative; f exact. Prints a
JSON report; exit status 1 when anything is outside its tolerance.
"""
import json
import struct
import sys
from pathlib import Path

import numpy as np


def read_safetensors(path):
    raw = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    data = raw[8 + n :]
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        b, e = info["data_offsets"]
        buf = data[b:e]
        dt = info["dtype"]
        if dt == "F32":
            arr = np.frombuffer(buf, dtype="<f4").astype(np.float64)
        elif dt == "F16":
            arr = np.frombuffer(buf, dtype="<f2").astype(np.float64)
        elif dt == "BF16":
            bits = np.frombuffer(buf, dtype="<u2").astype(np.uint32) << 16
            arr = bits.view(np.float32).astype(np.float64)
        elif dt == "I64":
            arr = np.frombuffer(buf, dtype="<i8").copy()
        else:
            raise SystemExit(f"unsupported dtype {dt} of {name} in {path}")
        out[name] = arr.reshape(info["shape"])
    return out


def reference(adapter_dir, module, x):
    adapter_dir = Path(adapter_dir)
    cfg = json.loads((adapter_dir / "adapter_config.json").read_text())
    ad = read_safetensors(adapter_dir / "adapter_model.safetensors")
    base = {}
    for f in sorted((adapter_dir / "base").glob("*.safetensors")):
        base.update(read_safetensors(f))
    w0 = base[module + ".weight"]
    bias = base.get(module + ".bias")
    g, e, k = cfg["num_generalized_experts"], cfg["num_specialized_experts"], cfg["top_k"]
    p = module + ".gse."
    ga, gb = ad[p + "generalized.lora_A"], ad[p + "generalized.lora_B"]
    sa, sb = ad[p + "specialized.lora_A"], ad[p + "specialized.lora_B"]
    wz, s = ad[p + "router.weight"], ad[p + "scaling"]
    t = x.shape[0]

    y = x @ w0.T
    bound = np.abs(x) @ np.abs(w0).T
    if bias is not None:
        y = y + bias
        bound = bound + np.abs(bias)
    for j in range(g):
        u = x @ ga[j].T
        y = y + (s[j] / g) * (u @ gb[j].T)
        bound = bound + (abs(s[j]) / g) * (np.abs(u) @ np.abs(gb[j]).T)
    if e == 0:
        empty = np.zeros((t, 0))
        return y, bound, empty.astype(np.int64), empty, np.zeros(0), np.zeros(0), 0.0
    z = x @ wz.T
    zmax = z.max(axis=1, keepdims=True)
    ez = np.exp(z - zmax)
    prob = ez / ez.sum(axis=1, keepdims=True)
    order = np.argsort(-z, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(z, order, axis=1)
    et = np.exp(top - top.max(axis=1, keepdims=True))
    wts = et / et.sum(axis=1, keepdims=True)
    for tt in range(t):
        for q in range(k):
            i = order[tt, q]
            u = sa[i] @ x[tt]
            y[tt] += wts[tt, q] * s[g + i] * (sb[i] @ u)
            bound[tt] += wts[tt, q] * abs(s[g + i]) * (np.abs(sb[i]) @ np.abs(u))
    f = np.zeros(e)
    for i in order.ravel():
        f[i] += 1.0
    # An empty batch has f = P = 0 (and L_bal = 0) by definition.
    f /= max(t, 1)
    pm = prob.sum(axis=0) / max(t, 1)
    return y, bound, order, wts, f, pm, float(e * (f * pm).sum())


def main():
    adapter_dir, module, xfile, yfile = sys.argv[1:5]
    xs = read_safetensors(xfile)
    (x,) = xs.values()
    y, bound, order, wts, f, pm, lbal = reference(adapter_dir, module, x)
    got = read_safetensors(yfile)
    u = 2.0**-24
    rep = {}
    ok = True

    def check(name, cond, err):
        nonlocal ok
        rep[name] = err
        if not cond:
            ok = False

    dy = np.abs(got["y"] - y)
    tol = u * np.abs(y) + 2.0**-40 * bound
    check("y_max_abs_err", bool((dy <= tol).all()), float(dy.max(initial=0.0)))
    rep["y_max_err_over_tol"] = float((dy / np.maximum(tol, 1e-300)).max(initial=0.0))
    rep["y_max_abs"] = float(np.abs(y).max(initial=0.0))
    check("topk_indices_equal", bool(np.array_equal(got["topk_indices"], order)), bool(np.array_equal(got["topk_indices"], order)))
    dw = np.abs(got["topk_weights"] - wts)
    check("topk_weights_max_abs_err", bool((dw <= 2 * u * np.abs(wts) + 1e-300).all()), float(dw.max(initial=0.0)))
    check("f_equal", bool(np.array_equal(got["f"], f.astype(np.float32).astype(np.float64))), float(np.abs(got["f"] - f).max(initial=0.0)))
    dp = np.abs(got["P"] - pm)
    check("P_max_abs_err", bool((dp <= 2 * u * np.abs(pm) + 1e-300).all()), float(dp.max(initial=0.0)))
    dl = abs(float(got["l_bal"][0]) - lbal)
    check("l_bal_abs_err", dl <= 2 * u * abs(lbal) + 1e-300, dl)
    rep["tokens"] = int(x.shape[0])
    rep["ok"] = ok
    print(json.dumps(rep))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
