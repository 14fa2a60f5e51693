"""GSE as a PEFT method: PeftModel.from_pretrained on a gse directory."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

import gse_torch  # registers GSE with peft

from .helpers import load_hf_model


def _with_peft_type(init, tmp_path):
    """The directory as gse would write it with the proposed `"peft_type": "GSE"` field."""
    d = tmp_path / "adapter"
    shutil.copytree(init, d)
    cfg = json.loads((d / "adapter_config.json").read_text())
    cfg["peft_type"] = "GSE"
    (d / "adapter_config.json").write_text(json.dumps(cfg, indent=2) + "\n")
    return d


def _same_logits(model_dir, init, peft_model):
    ref = load_hf_model(model_dir)
    gse_torch.load_adapter(ref, init)
    ids = torch.randint(0, 512, (2, 9), generator=torch.Generator().manual_seed(0))
    peft_model.eval()
    ref.eval()
    with torch.no_grad():
        assert torch.equal(peft_model(input_ids=ids).logits, ref(input_ids=ids).logits)


def test_from_pretrained_with_peft_type(model_dir, init_paper, tmp_path):
    from peft import PeftModel

    d = _with_peft_type(init_paper, tmp_path)
    pm = PeftModel.from_pretrained(load_hf_model(model_dir), str(d), strict_adapter_check="error")
    layers = gse_torch.gse_layers(pm)
    assert len(layers) == len(json.loads((d / "adapter_config.json").read_text())["target_modules"])
    assert not any(p.requires_grad for p in pm.parameters())  # inference mode by default
    _same_logits(model_dir, init_paper, pm)
    trainable = PeftModel.from_pretrained(load_hf_model(model_dir), str(d), is_trainable=True)
    names = {n for n, p in trainable.named_parameters() if p.requires_grad}
    assert names and all(".gse." in n for n in names)


def test_from_pretrained_today_needs_an_explicit_config(model_dir, init_paper):
    """Without `peft_type` in the file (gse today) PEFT cannot pick the method, but
    an explicit GSEConfig works."""
    from peft import PeftModel

    with pytest.raises(KeyError, match="peft_type"):
        PeftModel.from_pretrained(load_hf_model(model_dir), str(init_paper))
    GSEConfig, _ = gse_torch.register_peft()
    cfg = GSEConfig.from_pretrained(str(init_paper))
    pm = PeftModel.from_pretrained(load_hf_model(model_dir), str(init_paper), config=cfg)
    _same_logits(model_dir, init_paper, pm)


def test_unknown_version_is_rejected_through_peft(model_dir, init_paper, tmp_path):
    from peft import PeftModel

    d = _with_peft_type(init_paper, tmp_path)
    cfg = json.loads((d / "adapter_config.json").read_text())
    cfg["format_version"] = 2
    (d / "adapter_config.json").write_text(json.dumps(cfg))
    with pytest.raises(gse_torch.GSEFormatError, match="version 2 is not `gse` version 1"):
        PeftModel.from_pretrained(load_hf_model(model_dir), str(d))
