"""GSE as a PEFT method: PeftModel.from_pretrained on a gse directory."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

import gse_torch  # registers GSE with peft

from .helpers import load_hf_model


def _copy(init, tmp_path):
    d = tmp_path / "adapter"
    shutil.copytree(init, d)
    return d


def _same_logits(model_dir, init, peft_model):
    ref = load_hf_model(model_dir)
    gse_torch.load_adapter(ref, init)
    ids = torch.randint(0, 512, (2, 9), generator=torch.Generator().manual_seed(0))
    peft_model.eval()
    ref.eval()
    with torch.no_grad():
        assert torch.equal(peft_model(input_ids=ids).logits, ref(input_ids=ids).logits)


def test_gse_writes_peft_type(init_paper):
    assert json.loads((init_paper / "adapter_config.json").read_text())["peft_type"] == "GSE_TORCH"


def test_from_pretrained_on_a_gse_directory(model_dir, init_paper):
    from peft import PeftModel

    d = init_paper
    pm = PeftModel.from_pretrained(load_hf_model(model_dir), str(d), strict_adapter_check="error")
    layers = gse_torch.gse_layers(pm)
    assert len(layers) == len(json.loads((d / "adapter_config.json").read_text())["target_modules"])
    assert not any(p.requires_grad for p in pm.parameters())  # inference mode by default
    _same_logits(model_dir, init_paper, pm)
    trainable = PeftModel.from_pretrained(load_hf_model(model_dir), str(d), is_trainable=True)
    names = {n for n, p in trainable.named_parameters() if p.requires_grad}
    assert names and all(".gse." in n for n in names)


def test_without_gse_torch_peft_names_the_method(model_dir, init_paper):
    """In a fresh interpreter without `import gse_torch`, PEFT does not know the
    method: its error is the KeyError of the name `GSE` (formats/gse-adapter.md says
    what to import)."""
    import subprocess
    import sys

    code = (
        "import torch\n"
        "from transformers import Qwen3VLForConditionalGeneration\n"
        "from peft import PeftModel\n"
        f"m = Qwen3VLForConditionalGeneration.from_pretrained({str(model_dir)!r})\n"
        "try:\n"
        f"    PeftModel.from_pretrained(m, {str(init_paper)!r})\n"
        "except KeyError as e:\n"
        "    print('KeyError', e)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "KeyError 'GSE_TORCH'" in proc.stdout, proc.stdout + proc.stderr


def test_unknown_version_is_rejected_through_peft(model_dir, init_paper, tmp_path):
    from peft import PeftModel

    d = _copy(init_paper, tmp_path)
    cfg = json.loads((d / "adapter_config.json").read_text())
    cfg["format_version"] = 2
    (d / "adapter_config.json").write_text(json.dumps(cfg))
    with pytest.raises(gse_torch.GSEFormatError, match="version 2 is not `gse` version 1"):
        PeftModel.from_pretrained(load_hf_model(model_dir), str(d))
