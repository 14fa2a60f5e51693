"""load_adapter then save_adapter with no training keeps every tensor byte."""

from __future__ import annotations

import json

import pytest
import torch

import gse_torch

from .helpers import load_hf_model


@pytest.mark.parametrize("which", ["init_paper", "init_reference", "init_bf16"])
def test_untouched_round_trip_is_byte_identical(request, gse, model_dir, tmp_path, which):
    init = request.getfixturevalue(which)
    model = load_hf_model(model_dir)
    gse_torch.load_adapter(model, init)
    out = tmp_path / "saved"
    with pytest.warns(UserWarning, match="no routing statistics"):
        gse_torch.save_adapter(model, out, init_dir=init)
    assert (out / "adapter_model.safetensors").read_bytes() == (init / "adapter_model.safetensors").read_bytes()
    # The config differs in `at_init` alone, byte for byte elsewhere.
    a = (init / "adapter_config.json").read_text()
    b = (out / "adapter_config.json").read_text()
    assert b == a.replace('"at_init": true', '"at_init": false') and a != b
    assert json.loads(b)["at_init"] is False
    assert not (out / "routing_stats.json").exists()
    proc = gse.run("verify", out, "--base-model", model_dir, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_hardlinked_base(model_dir, init_paper, tmp_path):
    model = load_hf_model(model_dir)
    gse_torch.load_adapter(model, init_paper)
    out = tmp_path / "saved"
    with pytest.warns(UserWarning):
        gse_torch.save_adapter(model, out, base="hardlink")  # init_dir: the loaded one
    src = init_paper / "base" / "model.safetensors"
    assert (out / "base" / "model.safetensors").stat().st_ino == src.stat().st_ino


def test_trained_without_specialized_experts(gse, model_dir, tmp_path):
    """E = 0 (ablation no-specialized): no routing, no routing_stats.json, still valid."""
    init = tmp_path / "init"
    gse.run("init", model_dir, "--out", init, "--ablation", "no-specialized", "-q")
    model = load_hf_model(model_dir)
    gse_torch.load_adapter(model, init)
    model.train()
    ids = torch.randint(0, 512, (2, 8), generator=torch.Generator().manual_seed(0))
    loss = model(input_ids=ids, labels=ids).loss + gse_torch.aux_loss(model)
    loss.backward()
    torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-2).step()
    out = tmp_path / "saved"
    gse_torch.save_adapter(model, out)
    assert not (out / "routing_stats.json").exists()
    assert (out / "adapter_model.safetensors").read_bytes() != (init / "adapter_model.safetensors").read_bytes()
    proc = gse.run("verify", out, "--base-model", model_dir, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
