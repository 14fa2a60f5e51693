#!/usr/bin/env python3
"""Independent numpy reference for `gse init` (formats/gse-adapter.md, docs/init.md).

Reads the input checkpoint MODEL and the output directory OUT of
`gse init MODEL --out OUT ...` with nothing but numpy and the standard library
(safetensors files are parsed here from the format's definition: an 8-byte
little-endian header length N, N bytes of JSON, then raw little-endian data; bf16 is
decoded by shifting its 16 bits into the top of an f32), recomputes every quantity
from the mathematics of docs/gse-math.md with an exact float64
`numpy.linalg.svd` of each decoded W0, and checks:

  structure  adapter_config.json fields, the key scheme / shapes / dtypes /
             __metadata__ of adapter_model.safetensors, init_report.json, and that
             base/ mirrors MODEL (same files, shards, tensor order, metadata; every
             non-target tensor byte-identical; non-weight files byte-identical)
  sigma      |σ_gse − σ_exact| ≤ tol·σ1 + 2u32·σ + 1e-13·σ1   (tol: config svd.tol)
  residuals  the certificate recomputed from the stored factors (f32 adapters)
  scales     paper: s_g; trace-inverse s_base·mean(Tr)/Tr_i (or constant s_base);
             reference: sqrt(3ηn/r_e); each also against the stored σ to 1e-12
  experts    ‖s·B·A − U_e Σ_e V_eᵀ(/ρ)‖₂ ≤ rounding bound (adapter dtype's u)
             + Davis–Kahan bound from the certificate residuals and spectral gaps
  router     paper: N(0, router_std²) (mean, std, 1σ-mass within 6 and 5 standard
             errors per target / pooled); reference: U(−1/√n, 1/√n) (bound, std)
  backbone   W̃0 = round_base(W0 − W_res) element-wise, W_res in float64 from the
             STORED factors and scales (round-to-nearest-even written here); an
             element may differ only by one ulp and only where W0 − W_res lies
             within the float64 evaluation slack of a rounding tie
  invariant  paper: E[W_eq] = W0 up to that rounding; reference: W0 − E[W_eq]
             equals (1 − 1/G)ΣW_g + (1 − 1/E)ΣW_s (the spec's gap for G = 1)
  ablations  no-svd (A = 0, B ~ N(0, router_std²), σ = 0, W0 byte-identical),
             no-generalized (G = 0), no-specialized (E = 0), constant scaling

Exit status 0 when every check passes (a summary is printed), 1 on any violation
(each printed on stderr), 2 on bad usage or unreadable files.
"""

import argparse
import json
import math
import mmap
import os
import re
import struct
import sys

# Small matrices: threaded BLAS only adds contention (10× slower on 2 busy cores).
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

U32 = 2.0**-24  # unit roundoff of f32
UNIT_ROUNDOFF = {"F32": 2.0**-24, "BF16": 2.0**-8, "F16": 2.0**-11}
PRECISION = {"F32": (24, -126, 127), "BF16": (8, -126, 127), "F16": (11, -14, 15)}
DTYPE_SIZE = {
    "F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1,
    "U64": 8, "U32": 4, "U16": 2, "U8": 1, "BOOL": 1, "F8_E4M3": 1, "F8_E5M2": 1,
}
FLOAT_DTYPES = ("F32", "F16", "BF16")
# The spec's reference-convention constants (gse-math.md, convention `reference`).
REFERENCE_RHO, REFERENCE_ETA, REFERENCE_INIT_COF = 10.0, 1.0, 1.0
# A trace-inverse skip is legitimate only when some specialized slice's exact trace
# is this small relative to σ1 (the spec: "report rank-deficient targets").
SKIP_MAX_TRACE = 1e-4
# Statistical tolerances, in standard errors (per target / pooled over a run).
Z_TARGET, Z_POOLED = 6.0, 5.0
PHI_1 = math.erf(1 / math.sqrt(2))  # P(|z| < 1) for a standard normal


class Usage(Exception):
    pass


# ----------------------------------------------------------------------------------
# safetensors, decoded by hand


class Raw:
    """A tensor's bytes in a mapped file, read when used."""

    def __init__(self, data, begin, end):
        self.data, self.begin, self.end = data, begin, end

    def __len__(self):
        return self.end - self.begin

    def bytes(self):
        return self.data[self.begin : self.end]

    def __eq__(self, other):
        return len(self) == len(other) and self.bytes() == other.bytes()


def read_safetensors(path):
    """{name: (dtype, shape, raw bytes)} in data order, and the __metadata__ map."""
    try:
        with open(path, "rb") as f:
            # memory-mapped: a full-size checkpoint is not read into memory at once
            data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if os.path.getsize(path) else b""
    except OSError as e:
        raise Usage(f"cannot read `{path}`: {e}")
    if len(data) < 8:
        raise Usage(f"`{path}` is shorter than a safetensors header")
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n].decode("utf-8"))
    meta = header.pop("__metadata__", None)
    items = sorted(header.items(), key=lambda kv: tuple(kv[1]["data_offsets"]))
    out, end = {}, 0
    for name, info in items:
        b, e = info["data_offsets"]
        dt, shape = info["dtype"], info["shape"]
        if b != end:
            raise Usage(f"`{path}`: tensor `{name}` starts at {b}, previous ended at {end}")
        if e - b != DTYPE_SIZE[dt] * int(np.prod(shape, dtype=np.int64)):
            raise Usage(f"`{path}`: tensor `{name}` has {e - b} bytes for {dt} {shape}")
        out[name] = (dt, list(shape), Raw(data, 8 + n + b, 8 + n + e))
        end = e
    if 8 + n + end != len(data):
        raise Usage(f"`{path}`: {len(data) - 8 - n - end} trailing bytes after the data")
    return out, meta


def decode(dt, shape, raw):
    """Little-endian raw bytes → float64 array (bf16: its bits are the top of an f32)."""
    if isinstance(raw, Raw):
        raw = raw.bytes()
    if dt == "F32":
        v = np.frombuffer(raw, dtype="<f4").astype(np.float64)
    elif dt == "BF16":
        bits = np.frombuffer(raw, dtype="<u2").astype(np.uint32) << np.uint32(16)
        v = bits.view(np.float32).astype(np.float64)
    elif dt == "F16":
        v = np.frombuffer(raw, dtype="<f2").astype(np.float64)
    else:
        raise Usage(f"dtype {dt} is not a float dtype")
    return v.reshape(shape)


class Checkpoint:
    """A model directory: model.safetensors, or an index and its shards."""

    def __init__(self, d):
        self.dir = d
        index = os.path.join(d, "model.safetensors.index.json")
        if os.path.isfile(index):
            with open(index) as f:
                self.index = json.load(f)
            shards = []
            for s in sorted(set(self.index["weight_map"].values())):
                shards.append(s)
        elif os.path.isfile(os.path.join(d, "model.safetensors")):
            self.index = None
            shards = ["model.safetensors"]
        else:
            raise Usage(f"`{d}` holds neither model.safetensors nor an index")
        self.shards = []  # (file name, {name: (dt, shape, raw)}, metadata)
        self.tensors = {}  # name → (dt, shape, raw, shard file name)
        self.order = []
        for s in shards:
            ts, meta = read_safetensors(os.path.join(d, s))
            self.shards.append((s, ts, meta))
            for name, (dt, shape, raw) in ts.items():
                self.tensors[name] = (dt, shape, raw, s)
                self.order.append(name)

    def array(self, name):
        dt, shape, raw, _ = self.tensors[name]
        return decode(dt, shape, raw)

    def config(self):
        p = os.path.join(self.dir, "config.json")
        if not os.path.isfile(p):
            return None
        with open(p) as f:
            return json.load(f)


# ----------------------------------------------------------------------------------
# Correct rounding of float64 to a binary format with p significand bits


def round_to(x, dt):
    """Round-to-nearest-even of float64 `x` to `dt` (F32, BF16, F16), as float64.

    x = m·2^e with 0.5 ≤ |m| < 1 lies in [2^(e−1), 2^e), where the spacing of a
    p-bit format is 2^(e−p) (never below the subnormal spacing 2^(emin−p+1)). Scaling
    by a power of two is exact, and numpy's rint rounds half to even."""
    p, emin, emax = PRECISION[dt]
    x = np.asarray(x, dtype=np.float64)
    _, e = np.frexp(x)
    k = np.maximum(e - p, emin - p + 1)
    y = np.ldexp(np.rint(np.ldexp(x, -k)), k)
    largest = (2.0 - 2.0 ** (1 - p)) * 2.0**emax
    return np.where(np.abs(y) > largest, np.copysign(np.inf, x), y)


def spacing(y, dt):
    """The distance from |y| (representable) to the next representable magnitude."""
    p, emin, _ = PRECISION[dt]
    _, e = np.frexp(np.abs(y))
    return np.ldexp(1.0, np.maximum(e - p, emin - p + 1))


def self_test_rounding():
    """The rounding written above agrees with numpy's f32 cast and with the bf16 bit trick."""
    rng = np.random.default_rng(12345)
    x = rng.standard_normal(20000) * np.exp2(rng.integers(-140, 120, 20000))
    x = np.concatenate([x, [0.0, -0.0, 1.0, 2.0**-149, 2.0**-150 * 1.5]])
    assert np.array_equal(round_to(x, "F32"), x.astype(np.float32).astype(np.float64))
    f = x.astype(np.float32)
    bits = f.view(np.uint32).astype(np.uint64)
    rne = ((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16) << 16
    trick = rne.astype(np.uint32).view(np.float32).astype(np.float64)
    assert np.array_equal(round_to(f.astype(np.float64), "BF16"), trick)
    # Just above the tie 1 + 2^-8 by an amount an f32 cannot hold: rounds up.
    assert round_to(1 + 2.0**-8 + 2.0**-40, "BF16") == 1 + 2.0**-7
    assert round_to(1 + 2.0**-8, "BF16") == 1.0
    assert round_to(-(1 + 2.0**-8 + 2.0**-40), "BF16") == -(1 + 2.0**-7)


# ----------------------------------------------------------------------------------


class Checker:
    def __init__(self):
        self.violations = []
        self.figures = {}

    def fail(self, msg):
        self.violations.append(msg)

    def check(self, cond, msg):
        if not cond:
            self.fail(msg)
        return cond

    def worst(self, key, value, where):
        if key not in self.figures or value > self.figures[key][0]:
            self.figures[key] = (float(value), where)


def planned_targets(ck, rank, include):
    """The spec's target rule: PEFT all-linear (2-D float `*.weight`, no embeddings, no
    lm_head), min(out, in) ≥ rank, narrowed by --target regexes (searched in the path)."""
    pats = [re.compile(p) for p in include]
    out = []
    for name in ck.order:
        dt, shape, _, _ = ck.tensors[name]
        if not name.endswith(".weight") or len(shape) != 2 or dt not in FLOAT_DTYPES:
            continue
        module = name[: -len(".weight")]
        if "embed" in module or "lm_head" in module.split("."):
            continue
        if pats and not any(p.search(module) for p in pats):
            continue
        if min(shape) < rank:
            continue
        out.append(name)
    return out


def check_config(c, cfg, ck, args):
    req = {
        "peft_type": str, "format": str, "format_version": int, "gse_version": str, "convention": str,
        "init": str, "rank": int, "num_experts": int, "num_generalized_experts": int,
        "num_specialized_experts": int, "generalized_rank": int, "specialized_rank": int,
        "top_k": int, "s_g": (int, float), "s_base": (int, float),
        "specialized_scaling": str, "router_std": (int, float), "router_init": str,
        "adapter_dtype": str, "base_dtype": str, "svd": dict, "seed": int,
        "base_model": str, "target_modules": list, "at_init": bool,
    }
    for k, ty in req.items():
        if not c.check(k in cfg and isinstance(cfg[k], ty), f"adapter_config.json: `{k}` missing or not {ty}"):
            raise Usage("adapter_config.json is unusable")
    c.check(cfg["format"] == "gse" and cfg["format_version"] == 1, "adapter_config.json: not format `gse` version 1")
    c.check(cfg["peft_type"] == "GSE_TORCH", "adapter_config.json: `peft_type` is not `GSE_TORCH`")
    G, E = cfg["num_generalized_experts"], cfg["num_specialized_experts"]
    rg, d, r = cfg["generalized_rank"], cfg["specialized_rank"], cfg["rank"]
    c.check(cfg["num_experts"] == G + E, "num_experts != G + E")
    c.check(r == G * rg + E * d, f"rank {r} != G·r_g + E·d = {G * rg + E * d}")
    c.check(rg == d == r // (G + E) and r % (G + E) == 0, "rank is not split evenly over the experts")
    if E > 0:
        c.check(1 <= cfg["top_k"] <= E, f"top_k {cfg['top_k']} not in 1..E={E}")
    else:
        c.check(cfg["top_k"] == 0, "top_k must be 0 without specialized experts")
    c.check(cfg["convention"] in ("paper", "reference"), "unknown convention")
    c.check(cfg["init"] in ("svd", "no-svd"), "unknown init")
    c.check(cfg["adapter_dtype"] in ("f32", "bf16"), "unknown adapter_dtype")
    c.check(cfg["base_dtype"] in ("same", "f32"), "unknown base_dtype")
    c.check(cfg["at_init"] is True, "at_init must be true for an init output")
    c.check(cfg["svd"].get("method") in ("truncated", "exact"), "svd.method")
    c.check(cfg["svd"].get("tol", 0) > 0, "svd.tol must be positive")
    ref = cfg["convention"] == "reference"
    for k, v in (("rho", REFERENCE_RHO), ("eta", REFERENCE_ETA), ("init_cof", REFERENCE_INIT_COF)):
        if ref:
            c.check(cfg.get(k) == v, f"reference convention: `{k}` is {cfg.get(k)}, the spec says {v}")
        else:
            c.check(k not in cfg, f"paper convention: `{k}` must be absent")
    want_scaling = ("sqrt3-eta-n-over-r", "trace-inverse") if ref else ("trace-inverse", "constant")
    c.check(cfg["specialized_scaling"] in want_scaling, f"specialized_scaling `{cfg['specialized_scaling']}` under {cfg['convention']}")
    if cfg["init"] == "no-svd":
        c.check(cfg["specialized_scaling"] != "trace-inverse", "init no-svd has no spectrum: specialized_scaling cannot be trace-inverse")
    c.check(cfg["router_init"] == ("uniform(-1/sqrt(n), 1/sqrt(n))" if ref else "normal(0, router_std)"), "router_init")
    # router_std: --router-std, else the config's initializer_range, else 0.02.
    if args.router_std is not None:
        want = args.router_std
    else:
        mc = ck.config() or {}
        want = mc.get("initializer_range", (mc.get("text_config") or {}).get("initializer_range", 0.02))
    c.check(cfg["router_std"] == want, f"router_std {cfg['router_std']} != expected {want}")
    for k, v in args.expect.items():
        c.check(cfg.get(k) == v, f"adapter_config.json `{k}` is {json.dumps(cfg.get(k))}, expected {json.dumps(v)}")


def keys_of(module):
    return [
        f"{module}.gse.generalized.lora_A", f"{module}.gse.generalized.lora_B",
        f"{module}.gse.specialized.lora_A", f"{module}.gse.specialized.lora_B",
        f"{module}.gse.router.weight", f"{module}.gse.scaling", f"{module}.gse.singular_values",
    ]


def check_base(c, ck, out_dir, cfg, targets, skipped):
    """base/ mirrors the input: file names, shards, order, metadata, bytes."""
    base_dir = os.path.join(out_dir, "base")
    in_files = sorted(f for f in os.listdir(ck.dir) if not f.startswith(".") and os.path.isfile(os.path.join(ck.dir, f)))
    out_files = sorted(f for f in os.listdir(base_dir) if not f.startswith("."))
    c.check(in_files == out_files, f"base/ files {out_files} != input files {in_files}")
    for f in in_files:
        if f.endswith(".safetensors") or f == "model.safetensors.index.json":
            continue
        with open(os.path.join(ck.dir, f), "rb") as a, open(os.path.join(base_dir, f), "rb") as b:
            c.check(a.read() == b.read(), f"base/{f} differs from the input's")
    base = Checkpoint(base_dir)
    c.check(base.order == ck.order, "base/ tensor order differs from the input's")
    c.check([s[0] for s in base.shards] == [s[0] for s in ck.shards], "base/ shard files differ")
    for (s, _, m_in), (_, _, m_out) in zip(ck.shards, base.shards):
        c.check(m_in == m_out, f"base/{s}: __metadata__ {m_out} != input {m_in}")
    total = 0
    for name in ck.order:
        dt, shape, raw, shard = ck.tensors[name]
        bdt, bshape, braw, bshard = base.tensors[name]
        total += len(braw)
        c.check(bshape == shape and bshard == shard, f"base `{name}`: shape/shard changed")
        if name in targets and cfg["base_dtype"] == "f32":
            c.check(bdt == "F32", f"base `{name}`: --base-dtype f32 but stored {bdt}")
        else:
            c.check(bdt == dt, f"base `{name}`: dtype {bdt} != input {dt}")
        if name not in targets or name in skipped or cfg["init"] == "no-svd":
            if bdt == dt:
                c.check(braw == raw, f"base `{name}` is not byte-identical to the input")
            else:  # widened to f32: exact
                c.check(np.array_equal(decode(bdt, bshape, braw), decode(dt, shape, raw)), f"base `{name}`: f32 widening is not exact")
    if ck.index is not None:
        c.check(base.index is not None, "base/ lacks model.safetensors.index.json")
        if base.index is not None:
            c.check(base.index["weight_map"] == ck.index["weight_map"], "base/ index weight_map differs")
            c.check(base.index["metadata"].get("total_size") == total, "base/ index total_size is not the data size")
            for k, v in ck.index.get("metadata", {}).items():
                if k != "total_size":
                    c.check(base.index["metadata"].get(k) == v, f"base/ index metadata `{k}` not kept")
    return base, total


def lowrank_norm2(L, R):
    """‖L·R‖₂ for L (m×k), R (k×n), k small: QR of both sides, then a k×k SVD."""
    _, rl = np.linalg.qr(L)
    _, rr = np.linalg.qr(R.T)
    return float(np.linalg.svd(rl @ rr.T, compute_uv=False)[0]) if L.shape[1] else 0.0


def wedin_bound(sig_hat, res, sigma1_hat, sig_exact, sl):
    """‖Û Σ̂ V̂ᵀ − U Σ Vᵀ‖₂ for one slice, from the certificate residuals (Davis–Kahan on
    the dilation [[0, W], [Wᵀ, 0]]; see docs/init.md) and the trivial bound."""
    rh = math.sqrt(sum(float(x) ** 2 for x in res)) * sigma1_hat + 1e-13 * sigma1_hat
    s_hat = sig_hat[sl]
    outside = np.delete(sig_exact, np.arange(sl.start, sl.stop))
    delta = float(np.min(s_hat))
    if outside.size:
        delta = min(delta, float(np.min(np.abs(s_hat[:, None] - outside[None, :]))))
    smax_hat, smax = float(np.max(s_hat)), float(np.max(sig_exact[sl]))
    trivial = smax_hat + smax
    if delta <= 0:
        return trivial
    return min(2 * rh * (1 + (smax_hat + smax + rh) / delta), trivial)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="the input checkpoint directory")
    ap.add_argument("--out", required=True, help="the gse init output directory")
    ap.add_argument("--target", action="append", default=[], help="the --target regexes given to gse init")
    ap.add_argument("--router-std", type=float, default=None, help="the --router-std given to gse init")
    ap.add_argument("--expect", default="{}", help="JSON object of adapter_config.json fields to require")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    args = ap.parse_args()
    try:
        args.expect = json.loads(args.expect)
    except json.JSONDecodeError as e:
        raise Usage(f"--expect is not JSON: {e}")

    self_test_rounding()
    c = Checker()
    ck = Checkpoint(args.model)
    with open(os.path.join(args.out, "adapter_config.json")) as f:
        cfg = json.load(f)
    with open(os.path.join(args.out, "init_report.json")) as f:
        report = json.load(f)
    check_config(c, cfg, ck, args)
    G, E = cfg["num_generalized_experts"], cfg["num_specialized_experts"]
    rg, d, r = cfg["generalized_rank"], cfg["specialized_rank"], cfg["rank"]
    ref = cfg["convention"] == "reference"
    svd_init = cfg["init"] == "svd"
    adt = {"f32": "F32", "bf16": "BF16"}[cfg["adapter_dtype"]]
    ua = UNIT_ROUNDOFF[adt]
    tol = float(cfg["svd"]["tol"])
    rho = cfg.get("rho", 1.0)
    init_cof = cfg.get("init_cof", 1.0)
    eta = cfg.get("eta", 1.0)

    # --- the plan and the report
    plan = planned_targets(ck, r, args.target)
    c.check(report.get("schema") == 1, "init_report.json: schema != 1")
    rep = {t["name"]: t for t in report.get("targets", [])}
    names = [t["name"] for t in report.get("targets", [])]
    if names != plan:
        first = next((i for i, (a, b) in enumerate(zip(names, plan)) if a != b), min(len(names), len(plan)))
        c.fail(f"init_report.json has {len(names)} targets, the plan {len(plan)}; first difference at #{first}: "
               f"{names[first] if first < len(names) else None!r} vs planned {plan[first] if first < len(plan) else None!r}")
    skipped = [n for n in plan if rep.get(n, {}).get("skipped") is not None]
    kept = [n for n in plan if n not in skipped]
    c.check(cfg["target_modules"] == [n[: -len(".weight")] for n in kept], "target_modules != the non-skipped planned targets in storage order")
    summ = report.get("summary", {})
    c.check(summ.get("targets") == len(kept) and summ.get("skipped") == len(skipped), "summary targets/skipped counts")
    c.check(summ.get("bytes_read") == sum(len(ck.tensors[n][2]) for n in ck.order), "summary bytes_read")

    # --- adapter_model.safetensors: keys, order, shapes, dtypes, metadata
    ad, ad_meta = read_safetensors(os.path.join(args.out, "adapter_model.safetensors"))
    c.check(ad_meta == {"format": "gse", "format_version": "1"}, f"adapter __metadata__ {ad_meta}")
    want_keys = [k for n in kept for k in keys_of(n[: -len(".weight")])]
    c.check(list(ad) == want_keys, "adapter_model.safetensors keys are not the 7 keys of each kept target in order")
    base, base_total = check_base(c, ck, args.out, cfg, set(plan), set(skipped))
    c.check(summ.get("bytes_written") == base_total + sum(len(v[2]) for v in ad.values()), "summary bytes_written")

    # --- numerics, per target
    router_pool, b_pool = [], []
    n_elems = n_exact = n_tie = 0
    routers_seen = {}
    for name in plan:
        if name not in rep:
            continue  # already a violation: the report lacks it
        t = rep[name]
        W0 = ck.array(name)
        m, n = W0.shape
        c.check(t["shape"] == [m, n], f"`{name}`: report shape {t['shape']}")
        Uf, S, Vt = np.linalg.svd(W0, full_matrices=False)
        if name in skipped:
            c.check(svd_init and cfg["specialized_scaling"] == "trace-inverse", f"`{name}` skipped without trace-inverse scaling")
            traces = [S[G * rg + i * d : G * rg + (i + 1) * d].sum() for i in range(E)]
            c.check(E > 0 and min(traces) <= SKIP_MAX_TRACE * S[0], f"`{name}` skipped but its smallest specialized trace is {min(traces) / S[0]:.2e}·σ1")
            c.check(isinstance(t["skipped"], str) and "rank-deficient" in t["skipped"], f"`{name}`: skip reason {t['skipped']!r}")
            c.check(all(not k.startswith(name[: -len(".weight")] + ".gse.") for k in ad), f"`{name}` skipped but has adapter tensors")
            continue
        module = name[: -len(".weight")]
        K = dict(zip(["ga", "gb", "sa", "sb", "router", "scaling", "sigma"], keys_of(module)))
        shapes = {"ga": [G, rg, n], "gb": [G, m, rg], "sa": [E, d, n], "sb": [E, m, d], "router": [E, n], "scaling": [G + E], "sigma": [r]}
        if not c.check(all(key in ad for key in K.values()), f"`{name}`: adapter tensors missing"):
            continue
        T = {}
        for k, key in K.items():
            dt, shape, raw = ad[key]
            want_dt = "F32" if k in ("scaling", "sigma") else adt
            c.check(shape == shapes[k] and dt == want_dt, f"`{key}`: {dt} {shape}, expected {want_dt} {shapes[k]}")
            T[k] = decode(dt, shape, raw)
            c.check(bool(np.all(np.isfinite(T[k]))), f"`{key}` holds a non-finite value")
        sig_hat = np.asarray(t["singular_values"], dtype=np.float64)
        res = np.asarray(t["residuals"], dtype=np.float64)
        s_rep = np.asarray(t["scaling"], dtype=np.float64)
        c.check(len(sig_hat) == r and len(res) == r and len(s_rep) == G + E, f"`{name}`: report vector lengths")
        c.check(np.array_equal(T["sigma"], sig_hat.astype(np.float32).astype(np.float64)), f"`{name}`: stored σ is not the f32 rounding of the reported σ")
        c.check(np.array_equal(T["scaling"], s_rep.astype(np.float32).astype(np.float64)), f"`{name}`: stored scaling is not the f32 rounding of the reported one")
        s = T["scaling"]

        # experts: (A, B, slice) generalized first
        experts = [(T["ga"][j], T["gb"][j], slice(j * rg, (j + 1) * rg)) for j in range(G)]
        experts += [(T["sa"][i], T["sb"][i], slice(G * rg + i * d, G * rg + (i + 1) * d)) for i in range(E)]

        if svd_init:
            c.check(t["converged"] is True and max(res) <= tol, f"`{name}`: certificate not met (max residual {max(res):.2e}, tol {tol:.1e})")
            c.check(t["max_residual"] == max(res), f"`{name}`: max_residual is not max(residuals)")
            # sigma vs exact
            dsig = np.abs(sig_hat - S[:r])
            bound = tol * S[0] + 2 * U32 * S[:r] + 1e-13 * S[0]
            c.check(bool(np.all(dsig <= bound)), f"`{name}`: |Δσ| {np.max(dsig / S[0]):.2e}·σ1 exceeds tol·σ1 (+ f32 slack)")
            c.check(bool(np.all(np.abs(T["sigma"] - S[:r]) <= bound + U32 * S[:r])), f"`{name}`: stored f32 σ off the exact σ")
            c.worst("sigma_rel_err", float(np.max(dsig / S[0])), name)
            c.check(bool(np.all(np.diff(sig_hat) <= 0)) and sig_hat[-1] >= 0, f"`{name}`: σ not non-increasing and ≥ 0")
        else:
            c.check(np.all(sig_hat == 0) and np.all(T["sigma"] == 0), f"`{name}`: no-svd must store σ = 0")

        # scales
        if ref:
            want = [math.sqrt(3 * eta * n / rg)] * G + [math.sqrt(3 * eta * n / d)] * E
        else:
            want = [cfg["s_g"]] * G + [cfg["s_base"]] * E
        exp_trace = svd_init and cfg["specialized_scaling"] == "trace-inverse" and E > 0
        if exp_trace:
            tr_hat = np.array([sig_hat[G * rg + i * d : G * rg + (i + 1) * d].sum() for i in range(E)])
            tr_ex = np.array([S[G * rg + i * d : G * rg + (i + 1) * d].sum() for i in range(E)])
            from_hat = cfg["s_base"] * tr_hat.mean() / tr_hat
            from_exact = cfg["s_base"] * tr_ex.mean() / tr_ex
            # |ΔTr| ≤ d·Δσ for each trace and for their mean: first-order relative error.
            dtr = d * (tol * S[0] + 2 * U32 * S[0])
            rel = dtr / tr_ex.min() + dtr / tr_ex.mean()
            c.check(bool(np.all(np.abs(s_rep[G:] - from_hat) <= (U32 + 1e-12) * from_hat)), f"`{name}`: trace-inverse scales differ from s_base·mean(Tr)/Tr_i of the reported σ (rounded to f32)")
            c.check(bool(np.all(np.abs(s_rep[G:] - from_exact) <= from_exact * (rel / (1 - rel) + U32 + 1e-12))), f"`{name}`: trace-inverse scales differ from the exact-σ formula beyond {rel:.1e}")
            c.worst("scale_rel_err_vs_exact", float(np.max(np.abs(s_rep[G:] - from_exact) / from_exact)), name)
            want = want[:G] + list(from_hat)
        c.check(bool(np.all(np.abs(s_rep - np.array(want)) <= (U32 + 1e-12) * np.abs(want))), f"`{name}`: scales {list(s_rep)} != {want} (to f32 rounding)")

        # residual weights of W_res and forward weights of E[W_eq]
        w_fwd = [1.0 / G for _ in range(G)] + [1.0 / E for _ in range(E)]
        w_res = [init_cof] * (G + E) if ref else w_fwd

        Wres = np.zeros((m, n))
        Mabs = np.zeros((m, n))
        Weq_part = np.zeros((m, n))
        gap_formula = np.zeros((m, n))
        gap_tol = 0.0
        for e, (A, B, sl) in enumerate(experts):
            Weff = s[e] * (B @ A)
            absprod = abs(s[e]) * (np.abs(B) @ np.abs(A))
            Wres += w_res[e] * Weff
            Mabs += w_res[e] * absprod
            Weq_part += w_fwd[e] * Weff
            if not svd_init:
                c.check(np.all(A == 0), f"`{name}`: no-svd expert {e} has A ≠ 0")
                b_pool.append(B.ravel())
                continue
            target = (Uf[:, sl] * S[sl]) @ Vt[sl, :] / (rho if ref else 1.0)
            # Weff − target = [s·B, −U_e Σ_e/ρ]·[A; V_eᵀ] has rank ≤ 2·r_e
            lr = np.hstack([s[e] * B, -(Uf[:, sl] * S[sl]) / (rho if ref else 1.0)])
            err = lowrank_norm2(lr, np.vstack([A, Vt[sl, :]]))
            # rounding of B and A to the adapter dtype (|δ| ≤ u each, relative to the
            # stored values) and of the scale to f32: elementwise ≤ c·|s||B||A|
            cr = (2 * ua + ua * ua) / (1 - ua) ** 2 + 2 * U32
            rnd = cr * np.linalg.norm(absprod, "fro")
            svd_term = wedin_bound(sig_hat, res[sl], sig_hat[0], S, sl) / (rho if ref else 1.0)
            bound = rnd + svd_term + 1e-12 * S[0]
            c.check(err <= bound, f"`{name}` expert {e}: ‖s·B·A − slice‖₂ = {err:.3e} > bound {bound:.3e} (rounding {rnd:.1e}, svd {svd_term:.1e})")
            # element-wise: the rounding part is bounded element by element, the SVD
            # part by its 2-norm (which bounds every element)
            dev = np.abs(Weff - target)
            ebound = cr * absprod + svd_term + 1e-13 * S[0]
            ratio = dev / ebound
            if (ratio > 1).any():
                i = np.unravel_index(np.argmax(ratio), ratio.shape)
                c.fail(f"`{name}` expert {e}: element {[int(a) for a in i]} of s·B·A − slice is {dev[i]:.3e} > its bound {ebound[i]:.3e}")
            c.worst("expert_elem_err_over_bound", float(ratio.max()), f"{name} expert {e}")
            c.worst("expert_err_over_bound", err / bound, f"{name} expert {e}")
            c.worst("expert_err_rel_sigma1", err / S[0], f"{name} expert {e}")
            gap_formula += (1 - w_fwd[e]) * target
            gap_tol += (1 - w_fwd[e]) * bound
            if adt == "F32":
                # certificate recomputed from the stored factors
                for cc in range(A.shape[0]):
                    bu, av = B[:, cc], A[cc, :]
                    nb, na = np.linalg.norm(bu), np.linalg.norm(av)
                    if nb == 0 or na == 0:
                        continue
                    u_, v_ = bu / nb, av / na
                    sg = T["sigma"][sl.start + cc]
                    rr = max(np.linalg.norm(W0 @ v_ - sg * u_), np.linalg.norm(W0.T @ u_ - sg * v_)) / T["sigma"][0]
                    c.check(rr <= res[sl.start + cc] + 16 * U32, f"`{name}` triplet {sl.start + cc}: recomputed residual {rr:.2e} > reported {res[sl.start + cc]:.2e} + 16u")
                    c.worst("recomputed_residual", rr, f"{name} triplet {sl.start + cc}")

        # router
        R = T["router"]
        if E > 0:
            key = R.tobytes()
            c.check(key not in routers_seen, f"`{name}`: router identical to `{routers_seen.get(key)}`'s (not seeded by name)")
            routers_seen[key] = name
            N = R.size
            if ref:
                b = 1 / math.sqrt(n)
                c.check(np.max(np.abs(R)) <= b * (1 + ua), f"`{name}`: router outside ±1/√n")
                sd = math.sqrt(np.mean(R**2))
                # uniform on (−b, b): E x² = b²/3, sd(x²) = b²·√(4/45); the root-mean-square
                # therefore has relative standard error √(4/45)·3/2/√N ≈ 0.447/√N.
                c.check(abs(sd / (b / math.sqrt(3)) - 1) <= Z_TARGET * 0.4472 / math.sqrt(N) + ua, f"`{name}`: router rms {sd:.4g} vs 1/√(3n) = {b / math.sqrt(3):.4g}")
                router_pool.append(R.ravel() / b)
            else:
                sdv = cfg["router_std"]
                sd = math.sqrt(np.mean(R**2))
                c.check(abs(sd / sdv - 1) <= Z_TARGET / math.sqrt(2 * N) + ua, f"`{name}`: router std {sd:.4g} vs router_std {sdv} (N = {N})")
                c.check(abs(R.mean()) <= Z_TARGET * sdv / math.sqrt(N), f"`{name}`: router mean {R.mean():.3g}")
                router_pool.append(R.ravel() / sdv)

        # backbone W̃0
        bdt, bshape, braw, _ = base.tensors[name]
        stored = decode(bdt, bshape, braw)
        if not svd_init:
            c.check(np.array_equal(stored, W0), f"`{name}`: no-svd must keep W0")
            continue
        x = W0 - Wres
        expect = round_to(x, bdt)
        # float64 evaluation slack: the products and the sum of r rank-one terms
        slack = (4 * r + 8) * 2.0**-53 * (Mabs + np.abs(W0))
        mism = stored != expect
        n_elems += stored.size
        n_exact += int(stored.size - mism.sum())
        if mism.any():
            sp = spacing(np.maximum(np.abs(stored), np.abs(expect)), bdt)
            one_ulp = np.abs(stored - expect) <= sp
            near_tie = np.abs(x - (stored + expect) / 2) <= slack
            bad = mism & ~(one_ulp & near_tie)
            n_tie += int((mism & one_ulp & near_tie).sum())
            if bad.any():
                i = np.argwhere(bad)[0]
                c.fail(f"`{name}`: W̃0{[int(a) for a in i]} = {stored[tuple(i)]!r} but round(W0 − W_res) = {expect[tuple(i)]!r} (x = {x[tuple(i)]!r}); {int(bad.sum())} such elements")
        # E[W_eq] = W̃0 + (1/G)ΣW_g + (1/E)ΣW_s
        weq = stored + Weq_part
        half = 0.5 * spacing(stored, bdt) + slack
        if ref:
            gap = W0 - weq
            err = np.linalg.norm(gap - gap_formula, 2)
            bound = gap_tol + np.linalg.norm(half, "fro") + 1e-12 * S[0]
            c.check(err <= bound, f"`{name}`: W0 − E[W_eq] differs from (1−1/G)ΣW_g + (1−1/E)ΣW_s by {err:.2e} > {bound:.2e}")
            c.worst("reference_gap_rel_sigma1", np.linalg.norm(gap, 2) / S[0], name)
        else:
            dev = np.abs(weq - W0)
            c.check(bool(np.all(dev <= half * (1 + 1e-12))), f"`{name}`: E[W_eq] − W0 exceeds half an ulp of W̃0 ({np.max(dev / half):.3f} of it)")
            c.worst("E_Weq_dev_over_half_ulp", float(np.max(dev / half)), name)

    # pooled router statistics
    if router_pool:
        z = np.concatenate(router_pool)
        N = z.size
        if ref:
            rms = math.sqrt(np.mean(z**2))
            c.check(abs(rms * math.sqrt(3) - 1) <= Z_POOLED * 0.4472 / math.sqrt(N) + ua, f"pooled router rms {rms * math.sqrt(3):.4f}·(1/√(3n))")
            frac = float(np.mean(np.abs(z) < 0.5))
            c.check(abs(frac - 0.5) <= Z_POOLED * 0.5 / math.sqrt(N), f"pooled router: {frac:.4f} of |x| < 1/(2√n), uniform gives 0.5")
            c.figures["router_rms_over_expected"] = (rms * math.sqrt(3), f"{N} values")
        else:
            sd = math.sqrt(np.mean(z**2))
            c.check(abs(sd - 1) <= Z_POOLED / math.sqrt(2 * N) + ua, f"pooled router std {sd:.4f}·router_std (N = {N})")
            frac = float(np.mean(np.abs(z) < 1))
            c.check(abs(frac - PHI_1) <= Z_POOLED * math.sqrt(PHI_1 * (1 - PHI_1) / N), f"pooled router: {frac:.4f} within 1 std, a normal gives {PHI_1:.4f}")
            c.figures["router_std_over_expected"] = (sd, f"{N} values")
    if b_pool:
        z = np.concatenate(b_pool) / cfg["router_std"]
        sd = math.sqrt(np.mean(z**2))
        c.check(abs(sd - 1) <= Z_POOLED / math.sqrt(2 * z.size) + ua, f"no-svd B std {sd:.4f}·router_std (N = {z.size})")
        c.figures["no_svd_B_std_over_router_std"] = (sd, f"{z.size} values")

    summary = {
        "ok": not c.violations,
        "targets": len(kept),
        "skipped": skipped,
        "convention": cfg["convention"],
        "init": cfg["init"],
        "backbone_elements": n_elems,
        "backbone_exact": n_exact,
        "backbone_one_ulp_at_tie": n_tie,
        "figures": {k: v[0] for k, v in c.figures.items()},
        "violations": len(c.violations),
    }
    for v in c.violations[:50]:
        print(f"violation: {v}", file=sys.stderr)
    if len(c.violations) > 50:
        print(f"... and {len(c.violations) - 50} more violations", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    else:
        figs = ", ".join(f"{k} {v[0]:.3g} ({v[1]})" for k, v in c.figures.items())
        print(
            f"{'ok' if not c.violations else 'FAILED'}: {len(kept)} targets, {len(skipped)} skipped, "
            f"{cfg['convention']}/{cfg['init']}; W̃0 {n_exact}/{n_elems} elements exactly round(W0 − W_res), "
            f"{n_tie} one ulp off at a tie; {figs}"
        )
    return 0 if not c.violations else 1


if __name__ == "__main__":
    try:
        sys.exit(main())
    except Usage as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
