"""load_adapter: module mapping onto Qwen3VLForConditionalGeneration, freezing, strictness."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

import gse_torch
from gse_torch import GSEFormatError

from .helpers import load_hf_model

Q = "model.language_model.layers.0.self_attn.q_proj"


def test_wraps_every_target_and_freezes_the_rest(model_dir, init_paper):
    model = load_hf_model(model_dir)
    gse_torch.load_adapter(model, init_paper)
    cfg = json.loads((init_paper / "adapter_config.json").read_text())
    modules = dict(model.named_modules())
    for t in cfg["target_modules"]:
        assert isinstance(modules[t], gse_torch.GSELinear), t
    assert not isinstance(modules["lm_head"], gse_torch.GSELinear)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    suffixes = ("gse.generalized.lora_A", "gse.generalized.lora_B", "gse.specialized.lora_A",
                "gse.specialized.lora_B", "gse.router.weight")
    assert trainable == {f"{t}.{s}" for t in cfg["target_modules"] for s in suffixes}
    # W̃0 and bias come from base/, factors from the adapter file.
    base = load_file(str(init_paper / "base" / "model.safetensors"))
    adapter = load_file(str(init_paper / "adapter_model.safetensors"))
    q = modules[Q]
    assert torch.equal(q.weight, base[f"{Q}.weight"])
    assert torch.equal(q.gse.router.weight, adapter[f"{Q}.gse.router.weight"])
    qkv = modules["model.visual.blocks.0.attn.qkv"]
    assert torch.equal(qkv.bias, base["model.visual.blocks.0.attn.qkv.bias"])
    with pytest.raises(GSEFormatError, match="already a GSELinear"):
        gse_torch.load_adapter(model, init_paper)


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "adapter"
    shutil.copytree(src, dst)
    return dst


def _rewrite(adapter: Path, edit) -> None:
    path = adapter / "adapter_model.safetensors"
    tensors = load_file(str(path))
    edit(tensors)
    save_file(tensors, str(path), metadata={"format": "gse", "format_version": "1"})


def test_missing_tensor_is_named(model_dir, init_paper, tmp_path):
    a = _copy(init_paper, tmp_path)
    _rewrite(a, lambda t: t.pop(f"{Q}.gse.specialized.lora_B"))
    with pytest.raises(GSEFormatError, match=rf"tensor `{Q}\.gse\.specialized\.lora_B` is missing from `.*adapter_model\.safetensors`"):
        gse_torch.load_adapter(load_hf_model(model_dir), a)


def test_extra_tensor_is_named(model_dir, init_paper, tmp_path):
    a = _copy(init_paper, tmp_path)
    _rewrite(a, lambda t: t.__setitem__(f"{Q}.gse.bonus", torch.zeros(3)))
    with pytest.raises(GSEFormatError, match=rf"unexpected tensor `{Q}\.gse\.bonus` in `.*adapter_model\.safetensors`"):
        gse_torch.load_adapter(load_hf_model(model_dir), a)
    # Non-strict ignores it.
    gse_torch.load_adapter(load_hf_model(model_dir), a, strict=False)


def test_wrong_shape_is_named(model_dir, init_paper, tmp_path):
    a = _copy(init_paper, tmp_path)

    def edit(t):
        w = t[f"{Q}.gse.router.weight"]
        t[f"{Q}.gse.router.weight"] = torch.zeros(w.shape[0], w.shape[1] + 1)

    _rewrite(a, edit)
    with pytest.raises(GSEFormatError, match=rf"tensor `{Q}\.gse\.router\.weight` in `.*` has shape \[7, 65\], expected \[7, 64\]"):
        gse_torch.load_adapter(load_hf_model(model_dir), a)


def test_wrong_dtype_is_named(model_dir, init_paper, tmp_path):
    a = _copy(init_paper, tmp_path)

    def edit(t):
        t[f"{Q}.gse.scaling"] = t[f"{Q}.gse.scaling"].double()

    _rewrite(a, edit)
    with pytest.raises(GSEFormatError, match=rf"tensor `{Q}\.gse\.scaling` in `.*` has dtype F64, expected F32"):
        gse_torch.load_adapter(load_hf_model(model_dir), a)


@pytest.mark.parametrize("field,value,pattern", [
    ("format_version", 2, r"adapter_config\.json`: format `gse` version 2 is not `gse` version 1"),
    ("format", "lora", r"adapter_config\.json`: format `lora` version 1 is not `gse` version 1"),
])
def test_unknown_format_is_rejected(model_dir, init_paper, tmp_path, field, value, pattern):
    a = _copy(init_paper, tmp_path)
    cfg = json.loads((a / "adapter_config.json").read_text())
    cfg[field] = value
    (a / "adapter_config.json").write_text(json.dumps(cfg, indent=2) + "\n")
    with pytest.raises(GSEFormatError, match=pattern):
        gse_torch.load_adapter(load_hf_model(model_dir), a)
    with pytest.raises(GSEFormatError, match=pattern):
        gse_torch.load_adapter(load_hf_model(model_dir), a, strict=False)


def test_missing_module_is_named(model_dir, init_paper):
    model = load_hf_model(model_dir)
    del model.model.language_model.layers[35]  # drop the last decoder layer
    last = "model.language_model.layers.35.self_attn.q_proj"
    with pytest.raises(GSEFormatError, match=rf"target module `{last}` of `.*adapter_config\.json` is not in the model"):
        gse_torch.load_adapter(model, init_paper)
    with pytest.warns(UserWarning, match="skipped"):
        gse_torch.load_adapter(model, init_paper, strict=False)


def test_missing_base_tensor_is_named(model_dir, init_paper, tmp_path):
    a = _copy(init_paper, tmp_path)
    path = a / "base" / "model.safetensors"
    tensors = load_file(str(path))
    del tensors[f"{Q}.weight"]
    save_file(tensors, str(path), metadata={"format": "pt"})
    with pytest.raises(GSEFormatError, match=rf"tensor `{Q}\.weight` is missing from `.*base`"):
        gse_torch.load_adapter(load_hf_model(model_dir), a)
