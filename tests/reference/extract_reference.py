"""Independent numpy reference for `gse extract` (driven by tests/it/extract.rs).

Nothing here shares code with gse: safetensors files are parsed and written from the
format's definition (8-byte little-endian header length N, N bytes of JSON, raw
little-endian data), ΔW is taken in f64 and decomposed with numpy's dense SVD.

Commands (each prints one JSON object on stdout):

  tune BASE OUT MODULE...
      OUT = a copy of the f32 checkpoint directory BASE (one `model.safetensors`,
      `config.json`) where each `MODULE.weight` (m × n) gets the change
      Δ = Q₁ diag(4, 2, 1) Q₂ᵀ (Q₁, Q₂ orthonormal m × 3 and n × 3, seeded by the
      module's position), W_tuned = RN_f32(W + Δ), and
      `model.language_model.norm.weight` gets +0.5 (a changed tensor that is no target).
  variant TUNED OUT KIND TENSOR
      OUT = TUNED with TENSOR reshaped (KIND `shape`), removed (`missing`), duplicated
      under TENSOR + `_extra` (`extra`) or stored as f16 (`dtype`).
  check BASE TUNED LORA RANK
      For every target of LORA/adapter_config.json (k = its rank from rank_pattern,
      else r; scaling lora_alpha/r, or alpha_pattern/k):
        rel_error     ‖ΔW − s·B·A‖_F / ‖ΔW‖_F with the stored factors
        eckart_young  sqrt(Σ_{j>k} σ_j²)/‖ΔW‖_F (numpy's SVD of ΔW = W_tuned − W_base)
        to_best       ‖s·B·A − U_k Σ_k V_kᵀ‖_F / ‖ΔW‖_F
        sigma         numpy's σ_1..σ_RANK; sigma_ba the singular values of s·B·A
"""

import json
import shutil
import struct
import sys
from pathlib import Path

import numpy as np

DT = {"F32": np.float32, "F16": np.float16, "F64": np.float64}


def read(path):
    raw = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    meta = header.pop("__metadata__", None)
    data = raw[8 + n :]
    out = {}
    for name, h in sorted(header.items(), key=lambda kv: kv[1]["data_offsets"][0]):
        a, b = h["data_offsets"]
        out[name] = (h["dtype"], np.frombuffer(data[a:b], dtype=DT[h["dtype"]]).reshape(h["shape"]))
    return out, meta


def write(path, tensors, meta=None):
    header, blobs, off = {}, [], 0
    for name, (dt, arr) in tensors.items():
        b = np.ascontiguousarray(arr, dtype=DT[dt]).tobytes()
        header[name] = {"dtype": dt, "shape": list(arr.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    if meta:
        header["__metadata__"] = meta
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    Path(path).write_bytes(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def copy_dir(src, dst):
    dst.mkdir(parents=True)
    for f in src.iterdir():
        if f.suffix != ".safetensors":
            shutil.copy(f, dst / f.name)


def tune(base, out, modules):
    base, out = Path(base), Path(out)
    copy_dir(base, out)
    t, meta = read(base / "model.safetensors")
    for i, mod in enumerate(modules):
        dt, w = t[f"{mod}.weight"]
        m, n = w.shape
        rng = np.random.default_rng(1000 + i)
        q1, _ = np.linalg.qr(rng.standard_normal((m, 3)))
        q2, _ = np.linalg.qr(rng.standard_normal((n, 3)))
        delta = q1 @ np.diag([4.0, 2.0, 1.0]) @ q2.T
        t[f"{mod}.weight"] = (dt, (w.astype(np.float64) + delta).astype(np.float32))
    dt, w = t["model.language_model.norm.weight"]
    t["model.language_model.norm.weight"] = (dt, w + np.float32(0.5))
    write(out / "model.safetensors", t, meta)
    return {"ok": True}


def variant(tuned, out, kind, tensor):
    tuned, out = Path(tuned), Path(out)
    copy_dir(tuned, out)
    t, meta = read(tuned / "model.safetensors")
    dt, w = t[tensor]
    if kind == "shape":
        t[tensor] = (dt, w.reshape(-1, 1) if w.ndim == 2 else w.reshape(1, -1))
    elif kind == "missing":
        del t[tensor]
    elif kind == "extra":
        t[tensor + "_extra"] = (dt, w)
    elif kind == "dtype":
        t[tensor] = ("F16", w.astype(np.float16))
    write(out / "model.safetensors", t, meta)
    return {"ok": True}


def check(base, tuned, lora, rank):
    wb, _ = read(Path(base) / "model.safetensors")
    wt, _ = read(Path(tuned) / "model.safetensors")
    cfg = json.loads((Path(lora) / "adapter_config.json").read_text())
    ad, _ = read(Path(lora) / "adapter_model.safetensors")
    out = {}
    for mod in cfg["target_modules"]:
        k = cfg["rank_pattern"].get(mod, cfg["r"])
        alpha = cfg["alpha_pattern"].get(mod, cfg["lora_alpha"])
        s = alpha / k
        a = ad[f"base_model.model.{mod}.lora_A.weight"][1].astype(np.float64)
        b = ad[f"base_model.model.{mod}.lora_B.weight"][1].astype(np.float64)
        dw = wt[f"{mod}.weight"][1].astype(np.float64) - wb[f"{mod}.weight"][1].astype(np.float64)
        u, sig, vt = np.linalg.svd(dw, full_matrices=False)
        best = (u[:, :k] * sig[:k]) @ vt[:k]
        ba = s * (b @ a)
        norm = np.linalg.norm(dw)
        out[mod] = {
            "rank": k,
            "shape": [int(a.shape[1]), int(b.shape[0])],
            "rel_error": float(np.linalg.norm(dw - ba) / norm),
            "eckart_young": float(np.sqrt(np.sum(sig[k:] ** 2)) / norm),
            "to_best": float(np.linalg.norm(ba - best) / norm),
            "sigma": [float(x) for x in sig[: int(rank)]],
            "sigma_ba": [float(x) for x in np.linalg.svd(ba, compute_uv=False)[:k]],
        }
    return out


if __name__ == "__main__":
    cmd, *args = sys.argv[1:]
    if cmd == "tune":
        res = tune(args[0], args[1], args[2:])
    elif cmd == "variant":
        res = variant(*args)
    elif cmd == "check":
        res = check(*args)
    else:
        sys.exit(f"unknown command {cmd}")
    print(json.dumps(res))
