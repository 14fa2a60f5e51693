"""Independent numpy reference for `gse merge` (driven by tests/it/merge.rs).

Nothing here shares code with gse: safetensors files are parsed from the format's
definition (8-byte little-endian header length N, N bytes of JSON, raw little-endian
data; bf16 is the upper half of an IEEE binary32), the folded weight is recomputed in
f64 with numpy, and ulps are taken from the bit patterns.

Commands (each prints one JSON object on stdout):

  check-merge ADAPTER MERGED ORIGINAL ROUTING [STATS]
      For every target P of ADAPTER/adapter_config.json, with W̃0 from ADAPTER/base,
      y = MERGED's P.weight and W0 = ORIGINAL's:
        single    = max |y − W_f64| / (½ulp_o(y) + slack)   (one rounding of the merge)
        roundtrip = max |y − W0| / (½ulp_b(W̃0) + ½ulp_o(y) + slack)
        nearest   = max |y − W0| / (ulp_b(W̃0) + slack) when W0 is representable in
                    the output dtype (else null)
        changed   = #elements with y ≠ W0
        over_half_ulp_out = #elements with |y − W0| > ½ulp_o(y) + slack
        over_w0_form = #elements with |y − W0| > ½ulp_b(W̃0) + ½ulp_o(W0) + slack
                    (the bound written with W0 instead of y; output dtype = W0's)
      with W_f64 = W̃0 + Σ_e ω_e s_e B_e A_e and slack = 2⁻⁴⁰·(|W0| + |W̃0| + |W_f64|).
      Also compares every non-target tensor byte for byte with ADAPTER/base and the
      shard layout (file names, tensor order, dtypes, shapes) and the index.

  check-lora LORA ADAPTER ORIGINAL ROUTING [STATS]
      Reconstructs W0 + (lora_alpha/r)·B·A from LORA and compares it with W_f64:
        rel_error = ‖W0 + (α/r)BA − W_f64‖_F / ‖W_f64 − W0‖_F,
        eckart_young = sqrt(Σ_{j>r} σ_j²)/‖ΔW‖_F from numpy's SVD of ΔW = W_f64 − W0.
"""

import json
import os
import sys

import numpy as np

SLACK = 2.0 ** -40


def read_st(path):
    """{name: (dtype, shape, raw bytes)} in data order, and the header's __metadata__."""
    with open(path, "rb") as f:
        data = f.read()
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__", None)
    base = 8 + n
    out = {}
    for name, info in sorted(header.items(), key=lambda kv: kv[1]["data_offsets"][0]):
        b, e = info["data_offsets"]
        out[name] = (info["dtype"], tuple(info["shape"]), data[base + b : base + e])
    return out, meta


def decode(dtype, shape, raw):
    """Exact f64 values of a tensor."""
    if dtype == "F32":
        v = np.frombuffer(raw, dtype="<f4")
    elif dtype == "BF16":
        v = (np.frombuffer(raw, dtype="<u2").astype(np.uint32) << 16).view(np.float32)
    elif dtype == "F16":
        v = np.frombuffer(raw, dtype="<f2")
    else:
        raise ValueError(f"not a float dtype: {dtype}")
    return v.astype(np.float64).reshape(shape)


def load_dir(d):
    """{name: (dtype, shape, raw, file)} of a model directory (sharded or not)."""
    idx = os.path.join(d, "model.safetensors.index.json")
    if os.path.exists(idx):
        with open(idx) as f:
            files = sorted(set(json.load(f)["weight_map"].values()))
    else:
        files = ["model.safetensors"]
    out = {}
    for fn in files:
        tensors, _ = read_st(os.path.join(d, fn))
        for k, (dt, sh, raw) in tensors.items():
            out[k] = (dt, sh, raw, fn)
    return out


def ulp(x, dtype):
    """Spacing from |x| to the next larger value of the dtype (x holds dtype values)."""
    a = np.abs(x).astype(np.float32)
    step = {"F32": 1, "BF16": 1 << 16}[dtype]
    nxt = (a.view(np.uint32) + np.uint32(step)).view(np.float32)
    return nxt.astype(np.float64) - a.astype(np.float64)


def representable(x, dtype):
    """Whether every value of x (f64 holding f32/bf16 values) is a value of dtype."""
    bits = x.astype(np.float32).view(np.uint32)
    return dtype == "F32" or bool(np.all(bits & np.uint32(0xFFFF) == 0))


# Fused MoE expert tensors (`init --moe-experts`): the parameter's name and which side
# of each expert's [out, in] matrix is the hidden size (transformers' Qwen3-VL-MoE:
# gate_up_proj [E, 2I, H], down_proj [E, H, I] in memory).
FUSED = {"mlp.experts.gate_up_proj": "in", "mlp.experts.down_proj": "out"}


def hidden_size(model_dir):
    """text_config.hidden_size (else hidden_size) of the model's config.json."""
    with open(os.path.join(model_dir, "config.json")) as f:
        c = json.load(f)
    return c.get("text_config", c).get("hidden_size", c.get("hidden_size"))


def target_tensor(module, tensors):
    """(tensor name, expert index or None) of a target module path."""
    if f"{module}.weight" in tensors:
        return f"{module}.weight", None
    name, e = module.rsplit(".", 1)
    return name, int(e)


def matrix(module, tensors, hidden):
    """The target's [out, in] matrix (f64) and a function that puts such a matrix back
    into a copy of its tensor. An expert is transposed unless its stored [a, b] is
    already [out, in], as transformers' `Transpose(1, 2, check_dims=True)` decides: a
    shape equal to the parameter's is kept."""
    name, e = target_tensor(module, tensors)
    dt, sh, raw = tensors[name][:3]
    full = decode(dt, sh, raw)
    if e is None:
        return full, name, (lambda w: w)
    side = next(v for k, v in FUSED.items() if name.endswith(k))
    a, b = sh[1], sh[2]
    keep = (b == hidden) if side == "in" else (a == hidden)
    w = full[e] if keep else full[e].T
    return w, name, (lambda x: x if keep else x.T)


def experts(cfg):
    g, e = cfg["num_generalized_experts"], cfg["num_specialized_experts"]
    return g, e, cfg["generalized_rank"], cfg["specialized_rank"]


def weights(cfg, routing, stats, module):
    g, e, _, _ = experts(cfg)
    w = [1.0 / g if g else 0.0] * g + [1.0 / e if e else 0.0] * e
    if routing == "generalized-only":
        w[g:] = [0.0] * e
    elif routing == "stats":
        w[g:] = stats[module]
    return w


def residual_weights(cfg):
    """The weights c_e of W_res = Σ c_e s_e B_e A_e that init subtracted from W0."""
    g, e, _, _ = experts(cfg)
    if cfg["convention"] == "reference":
        return [cfg.get("init_cof", 1.0)] * (g + e)
    return [1.0 / g if g else 0.0] * g + [1.0 / e if e else 0.0] * e


def folded(adapter_tensors, cfg, module, wt, omega):
    """W̃0 + Σ_e ω_e s_e B_e A_e in f64."""
    g, e, rg, d = experts(cfg)

    def t(suffix):
        dt, sh, raw = adapter_tensors[f"{module}.gse.{suffix}"]
        return decode(dt, sh, raw)

    ga, gb = t("generalized.lora_A"), t("generalized.lora_B")
    sa, sb = t("specialized.lora_A"), t("specialized.lora_B")
    s = t("scaling")
    w = wt.copy()
    for k in range(g):
        w += omega[k] * s[k] * (gb[k] @ ga[k])
    for i in range(e):
        w += omega[g + i] * s[g + i] * (sb[i] @ sa[i])
    return w


def open_adapter(adapter):
    with open(os.path.join(adapter, "adapter_config.json")) as f:
        cfg = json.load(f)
    tensors, _ = read_st(os.path.join(adapter, "adapter_model.safetensors"))
    return cfg, tensors


def load_stats(routing, argv):
    if routing != "stats":
        return None
    with open(argv[0]) as f:
        return json.load(f)


def check_merge(adapter, merged, original, routing, rest):
    cfg, at = open_adapter(adapter)
    stats = load_stats(routing, rest)
    base = load_dir(os.path.join(adapter, "base"))
    out = load_dir(merged)
    orig = load_dir(original)
    hidden = hidden_size(original)
    targets = {target_tensor(m, base)[0] for m in cfg["target_modules"]}
    report = {"targets": {}, "non_target_mismatches": [], "layout_mismatches": []}
    if list(out) != list(base):
        report["layout_mismatches"].append("tensor order or set differs from base/")
    for name, (dt, sh, raw, fn) in base.items():
        odt, osh, oraw, ofn = out[name]
        if ofn != fn or osh != sh:
            report["layout_mismatches"].append(name)
        if name in targets:
            continue
        if (odt, oraw) != (dt, raw):
            report["non_target_mismatches"].append(name)
    # Experts of a fused tensor that are no target keep W̃0 = W0 (in the merge's dtype).
    for name in targets:
        e_targets = {target_tensor(m, base)[1] for m in cfg["target_modules"] if target_tensor(m, base)[0] == name}
        if None in e_targets:
            continue
        y, w0 = decode(*out[name][:3]), decode(*orig[name][:3])
        for e in range(base[name][1][0]):
            if e not in e_targets and not np.array_equal(y[e], w0[e]):
                report["non_target_mismatches"].append(f"{name}[{e}]")
    for module in cfg["target_modules"]:
        wt, name, _ = matrix(module, base, hidden)
        bdt = base[name][0]
        y, _, _ = matrix(module, out, hidden)
        odt = out[name][0]
        w0, _, _ = matrix(module, orig, hidden)
        wf = folded(at, cfg, module, wt, weights(cfg, routing, stats, module))
        slack = SLACK * (np.abs(w0) + np.abs(wt) + np.abs(wf))
        half_o = 0.5 * ulp(y, odt)
        half_b = 0.5 * ulp(wt, bdt)
        report["targets"][module] = {
            "out_dtype": odt,
            "base_dtype": bdt,
            "single": float(np.max(np.abs(y - wf) / (half_o + slack))),
            "roundtrip": float(np.max(np.abs(y - w0) / (half_b + half_o + slack))),
            "nearest": float(np.max(np.abs(y - w0) / (2 * half_b + slack)))
            if representable(w0, odt)
            else None,
            "changed": int(np.sum(y != w0)),
            "over_half_ulp_out": int(np.sum(np.abs(y - w0) > half_o + slack)),
            "over_w0_form": int(
                np.sum(np.abs(y - w0) > half_b + 0.5 * ulp(w0.astype(np.float32), odt) + slack)
            )
            if odt == orig[name][0]
            else None,
            "rel_fro_to_w0": float(np.linalg.norm(y - w0) / np.linalg.norm(w0)),
            "elements": int(y.size),
        }
    idx = os.path.join(original, "model.safetensors.index.json")
    if os.path.exists(idx):
        with open(idx) as f:
            a = json.load(f)["weight_map"]
        with open(os.path.join(merged, "model.safetensors.index.json")) as f:
            b = json.load(f)
        report["index_weight_map_equal"] = a == b["weight_map"]
        report["index_total_size"] = b["metadata"]["total_size"]
        report["data_bytes"] = sum(len(v[2]) for v in out.values())
    print(json.dumps(report))


def check_lora(lora, adapter, original, routing, rest):
    cfg, at = open_adapter(adapter)
    stats = load_stats(routing, rest)
    base = load_dir(os.path.join(adapter, "base"))
    orig = load_dir(original)
    with open(os.path.join(lora, "adapter_config.json")) as f:
        lcfg = json.load(f)
    lt, meta = read_st(os.path.join(lora, "adapter_model.safetensors"))
    r, alpha = lcfg["r"], lcfg["lora_alpha"]
    init_file = os.path.join(adapter, "init_adapter_model.safetensors")
    init_at = read_st(init_file)[0] if os.path.exists(init_file) else at
    report = {"config": lcfg, "metadata": meta, "keys": list(lt), "targets": {}}
    for module in cfg["target_modules"]:
        name = f"{module}.weight"
        wt = decode(*base[name][:3])
        w0 = decode(*orig[name][:3])
        wf = folded(at, cfg, module, wt, weights(cfg, routing, stats, module))
        adt, ash, araw = lt[f"base_model.model.{module}.lora_A.weight"]
        bdt, bsh, braw = lt[f"base_model.model.{module}.lora_B.weight"]
        a, b = decode(adt, ash, araw), decode(bdt, bsh, braw)
        # PEFT: a module named in rank_pattern/alpha_pattern has its own r and alpha.
        r_t = lcfg.get("rank_pattern", {}).get(module, r)
        alpha_t = lcfg.get("alpha_pattern", {}).get(module, alpha)
        assert ash[0] == r_t and bsh[1] == r_t, (module, ash, bsh, r_t)
        recon = w0 + (alpha_t / r_t) * (b @ a)
        # PEFT's PiSSA→LoRA rule: ΔW = Σ ω s B A − Σ c s⁰ B⁰ A⁰ (the experts' change since
        # init; c the residual weights init subtracted), so W0 + ΔW is the merge without
        # W̃0's rounding.
        zero = np.zeros_like(w0)
        dw = folded(at, cfg, module, zero, weights(cfg, routing, stats, module)) - folded(
            init_at, cfg, module, zero, residual_weights(cfg)
        )
        wf = w0 + dw
        dn = np.linalg.norm(dw)
        sv = np.linalg.svd(dw, compute_uv=False)
        report["targets"][module] = {
            "a": [adt, list(ash)],
            "b": [bdt, list(bsh)],
            "rel_error": float(np.linalg.norm(recon - wf) / dn) if dn > 0 else 0.0,
            "rel_error_to_w0": float(np.linalg.norm(recon - wf) / np.linalg.norm(w0)),
            "eckart_young": float(np.sqrt(np.sum(sv[r:] ** 2)) / dn) if dn > 0 else 0.0,
            "delta_fro": float(dn),
            "numerical_rank": int(np.sum(sv > sv[0] * 1e-6)) if sv.size else 0,
        }
    print(json.dumps(report))


if __name__ == "__main__":
    cmd, args = sys.argv[1], sys.argv[2:]
    if cmd == "check-merge":
        check_merge(args[0], args[1], args[2], args[3], args[4:])
    elif cmd == "check-lora":
        check_lora(args[0], args[1], args[2], args[3], args[4:])
    else:
        raise SystemExit(f"unknown command {cmd}")
