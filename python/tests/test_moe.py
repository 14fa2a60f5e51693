"""MoE experts as targets (`gse init --moe-experts`) in the real stack: gse_torch
wraps the fused experts of transformers' Qwen3-VL-MoE, trains and saves them, and the
LoRA export loads through PEFT's ``target_parameters`` and merges as `gse merge` does.

The tiny Qwen3-VL-30B-A3B of `gse synth` (f32 here) stores ``gate_up_proj`` [16, 64, 64] (square:
transformers keeps it as stored) and ``down_proj`` [16, 32, 64] (transposed at load to
[16, 64, 32]), so both orientations are exercised; transformers' own loading is the
independent reference for which one each is.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

import gse_torch

from .helpers import quiet_transformers

LAYERS = ["--target", r"layers\.(0|1)\.mlp\.experts\.", "--moe-experts"]


def _load(path):
    from transformers import AutoModelForImageTextToText

    quiet_transformers()
    return AutoModelForImageTextToText.from_pretrained(str(path), dtype=torch.float32).eval()


@pytest.fixture(scope="module")
def moe(gse, tmp_path_factory):
    root = tmp_path_factory.mktemp("moe")
    m, a = root / "model", root / "init"
    gse.run("synth", "--model", "qwen3-vl-30b-a3b", "--dtype", "f32", "--out", m, "-q")
    gse.run("init", m, "--out", a, "-q", *LAYERS)
    return m, a


def _experts(model, layer):
    return model.model.language_model.layers[layer].mlp.experts


def test_every_expert_target_is_wrapped(moe):
    m, a = moe
    model = gse_torch.load_adapter(_load(m), a)
    targets = json.loads((a / "adapter_config.json").read_text())["target_modules"]
    assert len(targets) == 2 * 2 * 16
    assert {l.module_path for _, l in gse_torch.gse_layers(model)} == set(targets)
    for layer in (0, 1):
        assert isinstance(_experts(model, layer), gse_torch.GSEExperts)
    assert type(_experts(model, 2)).__name__ == "Qwen3VLMoeTextExperts"


def test_expected_weight_is_w0_in_transformers_orientation(moe):
    """E[W_eq] = W̃0 + E[experts] equals each expert's W0 as transformers loaded it
    ([E, out, in] in memory) within W̃0's one f32 rounding: the orientation gse chose
    is the one transformers uses."""
    m, a = moe
    ref = _load(m)
    model = gse_torch.load_adapter(_load(m), a)
    for layer in (0, 1):
        ex, rx = _experts(model, layer), _experts(ref, layer)
        for p in ("gate_up_proj", "down_proj"):
            for e in range(16):
                gl = getattr(ex, f"gse_{p}")[str(e)]
                w0 = getattr(rx, p)[e].detach().double()
                wt = gl.weight.detach().double()
                # |W̃0 − (W0 − W_res)| ≤ ½ulp_f32(W̃0) ≤ 2⁻²⁴·|W̃0|, plus the f64 slack.
                err = (gl.expected_weight().detach() - w0).abs()
                assert bool((err <= 2.0**-24 * wt.abs() + 2.0**-40).all()), (layer, p, e, float(err.max()))


def test_gse_experts_is_the_module_when_the_experts_add_nothing(moe):
    """With W̃0 := W0 and every B zero, GSEExperts returns the original module's output
    bit for bit (same loop, same products): its routing and combination are the model's."""
    m, a = moe
    ref = _load(m)
    model = gse_torch.load_adapter(_load(m), a)
    ex, rx = _experts(model, 0), _experts(ref, 0)
    with torch.no_grad():
        for p in ("gate_up_proj", "down_proj"):
            for e, gl in getattr(ex, f"gse_{p}").items():
                gl.weight.copy_(getattr(rx, p)[int(e)])
                gl.gse.generalized.lora_B.zero_()
                gl.gse.specialized.lora_B.zero_()
        gen = torch.Generator().manual_seed(4)
        x = torch.randn(11, 64, generator=gen)
        idx = torch.stack([torch.randperm(16, generator=gen)[:2] for _ in range(11)])
        w = torch.softmax(torch.randn(11, 2, generator=gen), dim=-1)
        assert torch.equal(ex(x, idx, w), rx(x, idx, w))


def test_train_save_verify_merge_and_peft_lora(gse, moe, tmp_path):
    """The whole loop on the experts: train two steps, save, `gse verify`; the LoRA
    export loads in PEFT (`target_parameters`) with every key used, and its
    merge_and_unload() equals `gse merge` within one f32 ulp plus PEFT's f32 product."""
    from peft import PeftModel, get_peft_model_state_dict

    m, a = moe
    model = gse_torch.load_adapter(_load(m), a).train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-2)
    ids = torch.randint(0, 500, (2, 12), generator=torch.Generator().manual_seed(5))
    for _ in range(2):
        loss = model(input_ids=ids).logits.square().mean() + gse_torch.aux_loss(model)
        opt.zero_grad()
        loss.backward()
        opt.step()
    # Experts no token reached: a direct forward, so every layer has routing statistics.
    gen = torch.Generator().manual_seed(0)
    for _, layer in gse_torch.gse_layers(model):
        if layer.stats_tokens == 0:
            layer(torch.randn(4, layer.in_features, generator=gen)).square().mean().backward()
    opt.step()
    trained = gse_torch.save_adapter(model, tmp_path / "trained", init_dir=a)
    proc = gse.run("verify", trained, "--base-model", m, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr

    r = json.loads((a / "adapter_config.json").read_text())["rank"]
    lora = tmp_path / "lora"
    gse.run("export", trained, "--format", "peft-lora", "--rank", 2 * r, "--out", lora, "-q")
    lc = json.loads((lora / "adapter_config.json").read_text())
    assert lc["target_modules"] == [] and len(lc["target_parameters"]) == 4
    pm = PeftModel.from_pretrained(_load(m), str(lora), strict_adapter_check="error")
    lsd = load_file(str(lora / "adapter_model.safetensors"))
    model_keys = set(get_peft_model_state_dict(pm))
    assert set(lsd) == model_keys and len(model_keys) == 2 * 4

    merged = tmp_path / "merged"
    gse.run("merge", trained, "--out", merged, "--dtype", "f32", "-q")
    dense = _load(merged)  # transformers orients the merged tensors itself
    w0 = _load(m)
    peft_sd = {k: v.detach().double() for k, v in pm.merge_and_unload().state_dict().items()}
    worst, moved = 0.0, 0.0
    for layer in (0, 1):
        for p in ("gate_up_proj", "down_proj"):
            key = f"model.language_model.layers.{layer}.mlp.experts.{p}"
            w_gse = getattr(_experts(dense, layer), p).detach().double()
            w_peft = peft_sd[key]
            w_orig = getattr(_experts(w0, layer), p).detach().double()
            moved = max(moved, float((w_gse - w_orig).abs().max()))
            big = torch.maximum(w_gse.abs(), w_peft.abs()).maximum(w_orig.abs())
            ulp = torch.from_numpy(np.spacing(big.float().numpy())).double()
            # PEFT's merge evaluates B·A in f32 (Higham: 2r·u·|B||A|, bounded by the
            # factors' largest entries) and rounds W0 + ΔW once.
            prefix = f"base_model.model.model.language_model.layers.{layer}.mlp.experts"
            depth = ".base_layer" if p == "gate_up_proj" else ""
            amax = float(np.abs(lsd[f"{prefix}{depth}.lora_A.weight"]).max())
            bmax = float(np.abs(lsd[f"{prefix}{depth}.lora_B.weight"]).max())
            tol = 2 * ulp + 2 * (2 * r) ** 2 * 2.0**-24 * amax * bmax
            worst = max(worst, float(((w_gse - w_peft).abs() / tol).max()))
    assert moved > 0, "training changed nothing"
    assert worst <= 1.0, worst


def test_adapter_only_rebuild_equals_base(gse, moe, tmp_path):
    """An adapter-only init's fused tensors, rebuilt by gse_torch (each targeted
    expert's W̃0 in its slice, the others W0), equal `base/` bit for bit."""
    from gse_torch.backbone import open_base
    from gse_torch.format import BaseCheckpoint, read_config

    m, a = moe
    nb = tmp_path / "nb"
    gse.run("init", m, "--out", nb, "--no-base", "-q", *LAYERS)
    cfg, _, lay = read_config(nb)
    rebuilt, stored = open_base(nb, cfg, lay), BaseCheckpoint(a / "base")
    for layer in (0, 1, 2):
        for p in ("gate_up_proj", "down_proj"):
            name = f"model.language_model.layers.{layer}.mlp.experts.{p}"
            assert torch.equal(rebuilt.get(name), stored.get(name)), name
    # Not vacuous: a targeted tensor's W̃0 differs from W0, an untargeted one is W0.
    orig = BaseCheckpoint(m)
    l0, l2 = (f"model.language_model.layers.{i}.mlp.experts.down_proj" for i in (0, 2))
    assert not torch.equal(stored.get(l0), orig.get(l0)) and torch.equal(stored.get(l2), orig.get(l2))
