"""Adapter-only directories (``gse init --no-base``) in PyTorch: the rebuilt ``W̃0``
equals gse's ``base/`` to the bit, gse's ``W̃0`` is the exactly rounded value (checked
against an independent nearest-even rounding of exact rationals), the loader and saver
work without ``base/``, and a modified original is named."""

from __future__ import annotations

import json
import shutil
from fractions import Fraction
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

import gse_torch
from gse_torch import GSEFormatError
from gse_torch.backbone import RebuiltBase, adjusted, residual_weights
from gse_torch.format import BaseCheckpoint, read_config

from .helpers import load_hf_model
from .test_train_save import train_steps

Q = "model.language_model.layers.0.self_attn.q_proj"
FLAGS = {
    "paper": [],
    "reference": ["--convention", "reference"],
    "base-f32": ["--base-dtype", "f32"],
    "g2-bf16": ["--generalized", "2", "--adapter-dtype", "bf16"],
}


def _bits(t: torch.Tensor) -> bytes:
    flat = torch.empty(t.numel(), dtype=t.dtype)
    flat.copy_(t.reshape(-1))  # a fresh, unit-stride copy (a 1-element view keeps its stride)
    return flat.view(torch.uint8).numpy().tobytes()


@pytest.fixture(scope="module", params=sorted(FLAGS))
def pair(request, gse, model_dir, tmp_path_factory):
    """``(with base/, adapter-only)`` inits of the same flags."""
    root = tmp_path_factory.mktemp(f"nobase-{request.param}")
    a, b = root / "with-base", root / "adapter-only"
    gse.run("init", model_dir, "--out", a, "-q", *FLAGS[request.param])
    gse.run("init", model_dir, "--out", b, "-q", "--no-base", *FLAGS[request.param])
    return a, b


def test_rebuilt_base_is_gse_base_bit_for_bit(pair):
    a, b = pair
    assert not (b / "base").exists()
    cfg, _, lay = read_config(b)
    stored = BaseCheckpoint(a / "base")
    rebuilt = RebuiltBase(b, cfg, lay)
    for name in stored.where:
        x, y = stored.get(name), rebuilt.get(name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert _bits(x) == _bits(y), name


def _rn_reference(x: Fraction, dtype: torch.dtype) -> bytes:
    """Nearest-even rounding of ``x`` to ``dtype``, by comparing exact distances to the
    neighbours of a first guess (independent of gse_torch.backbone's rounding)."""
    guess = torch.tensor([float(x)], dtype=torch.float64).to(dtype)
    int_t, width = {torch.bfloat16: (torch.int16, 16), torch.float16: (torch.int16, 16), torch.float32: (torch.int32, 32)}[dtype]
    mask = (1 << width) - 1
    bits = int(guess.view(int_t)[0]) & mask
    cands = []
    for d in (-2, -1, 0, 1, 2):
        u = (bits + d) & mask
        signed = u - (1 << width) if u >> (width - 1) else u
        c = torch.tensor([signed], dtype=int_t).view(dtype)
        if torch.isfinite(c).all():
            cands.append(c)
    best = min(cands, key=lambda c: (abs(Fraction(float(c[0])) - x), int(c.view(int_t)[0]) & 1))
    if float(best[0]) == 0.0:  # the sign of a zero is the sign of x (+0 for x = 0)
        best = torch.tensor([-0.0 if x < 0 else 0.0], dtype=dtype)
    return _bits(best)


def test_gse_w_tilde_is_the_exact_rounding(init_paper):
    """k_proj [16, 64] of the paper init: every element of base/'s W̃0 against the
    exact rational W0 − Σ_e c_e·s_e·B_e A_e rounded nearest-even."""
    k = "model.language_model.layers.0.self_attn.k_proj"
    cfg, _, lay = read_config(init_paper)
    original = BaseCheckpoint(Path(cfg["base_model"]))
    w0 = original.get(f"{k}.weight").float()
    base = BaseCheckpoint(init_paper / "base").get(f"{k}.weight")
    f = load_file(str(init_paper / "adapter_model.safetensors"))
    coef = residual_weights(cfg, lay)
    g = lay.num_generalized
    s = f[f"{k}.gse.scaling"].tolist()
    terms = []
    for e in range(g + lay.num_specialized):
        a = f[f"{k}.gse.generalized.lora_A"][e] if e < g else f[f"{k}.gse.specialized.lora_A"][e - g]
        bb = f[f"{k}.gse.generalized.lora_B"][e] if e < g else f[f"{k}.gse.specialized.lora_B"][e - g]
        terms.append((Fraction(coef[e] * s[e]), a.float().tolist(), bb.float().tolist()))
    m, n = w0.shape
    for i in range(m):
        for j in range(n):
            x = Fraction(float(w0[i, j]))
            for w, a, bb in terms:
                x -= w * sum(Fraction(bb[i][r]) * Fraction(a[r][j]) for r in range(len(a)))
            assert _bits(base[i : i + 1, j]) == _rn_reference(x, base.dtype), (i, j)


def test_elements_on_a_midpoint_take_the_exact_sum():
    # W0 = 1 + 2⁻⁸ is the bf16 midpoint between 1 and 1 + 2⁻⁷; the expert adds
    # −(1·(−2⁻³⁰)·2⁻³⁰) = +2⁻⁶⁰, so the exact value is above the midpoint and
    # rounds to 1 + 2⁻⁷ (0x3F81), while float64 holds only the midpoint (→ 1.0).
    w0 = torch.tensor([[1.0 + 2.0**-8]])
    a, b = torch.tensor([[2.0**-30]]), torch.tensor([[-(2.0**-30)]])
    w, exact = adjusted(w0, [(a, b, 1.0)], [1.0], torch.bfloat16)
    assert exact == 1 and int(w.view(torch.int16)) == 0x3F81
    # An ordinary element is certain: no exact sum.
    w, exact = adjusted(torch.tensor([[0.3]]), [(a, b, 1.0)], [1.0], torch.float32)
    assert exact == 0 and float(w) == float(torch.tensor(0.3, dtype=torch.float32))


def test_load_and_save_without_base(gse, pair, model_dir, tmp_path):
    a, b = pair
    ma, mb = load_hf_model(model_dir), load_hf_model(model_dir)
    gse_torch.load_adapter(ma, a)
    gse_torch.load_adapter(mb, b)
    sa, sb = ma.state_dict(), mb.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert _bits(sa[key]) == _bits(sb[key]), key
    train_steps(mb, steps=1)
    out = tmp_path / "trained"
    gse_torch.save_adapter(mb, out, init_dir=b)
    assert not (out / "base").exists()
    assert json.loads((out / "adapter_config.json").read_text())["original"]["source"] == str(model_dir.resolve())
    gse.run("verify", out, "--base-model", model_dir)
    gse.run("merge", out, "--out", tmp_path / "merged", "-q")


def test_a_modified_original_is_named(gse, model_dir, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(model_dir, model)
    adapter = tmp_path / "adapter"
    gse.run("init", model, "--out", adapter, "-q", "--no-base")
    st = next(model.glob("*.safetensors"))
    tensors = load_file(str(st))
    name = f"{Q}.weight"
    tensors[name] = tensors[name].clone()
    tensors[name][0, 0] = tensors[name][0, 0] * 2 + 1
    save_file(tensors, str(st))
    with pytest.raises(GSEFormatError, match=f"is not the checkpoint .*{name}"):
        gse_torch.load_adapter(load_hf_model(model_dir), adapter)


def test_trained_initial_factors_are_hash_checked(gse, pair, model_dir, tmp_path):
    """A trained adapter-only directory rebuilds W̃0 from its copy of the initial
    factors: a flipped bit there is refused (gse records their BLAKE3 as
    ``original.init_adapter``), by gse_torch as by gse."""
    _, b = pair
    m = load_hf_model(model_dir)
    gse_torch.load_adapter(m, b)
    train_steps(m, steps=1)
    out = tmp_path / "trained"
    gse_torch.save_adapter(m, out, init_dir=b)
    cfg = json.loads((out / "adapter_config.json").read_text())
    assert len(cfg["original"]["init_adapter"]) == 64
    init = out / "init_adapter_model.safetensors"
    raw = bytearray(init.read_bytes())
    raw[-5] ^= 1
    init.write_bytes(bytes(raw))
    with pytest.raises(GSEFormatError, match="not the initial factors init wrote"):
        gse_torch.load_adapter(load_hf_model(model_dir), out)
    r = gse.run("merge", out, "--out", tmp_path / "merged", "-q", check=False)
    assert r.returncode == 2 and "not the initial factors init wrote" in r.stderr
