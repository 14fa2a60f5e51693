"""`gse extract` in the real stack: a LoRA extracted from a tiny Qwen3-VL and its full
fine-tune (three AdamW steps in transformers) loads strictly in PEFT, and
`merge_and_unload()` gives back the fine-tune within the truncation error gse reports."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file

from .helpers import load_hf_model


@pytest.fixture(scope="module")
def pair(gse, tmp_path_factory):
    root = tmp_path_factory.mktemp("extract")
    base = root / "base"
    gse.run("synth", "--model", "qwen3-vl-4b", "--dtype", "f32", "--out", base, "-q")
    model = load_hf_model(base)
    for name, p in model.named_parameters():
        # Tied embeddings stay frozen (a LoRA pair cannot carry a tied matrix).
        p.requires_grad_("embed_tokens" not in name and "lm_head" not in name)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    model.train()
    for _ in range(3):
        ids = torch.randint(0, 500, (2, 12), generator=gen)
        loss = model(input_ids=ids, labels=ids).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    tuned = root / "tuned"
    tuned.mkdir()
    for f in base.iterdir():
        if f.suffix != ".safetensors":
            shutil.copy(f, tuned / f.name)
    sd = model.state_dict()
    names = list(load_file(str(base / "model.safetensors")))
    save_file({k: sd[k].detach().contiguous().numpy() for k in names}, str(tuned / "model.safetensors"),
              metadata={"format": "pt"})
    return base, tuned


def _weights(d):
    out = {}
    for f in sorted(d.glob("*.safetensors")):
        out.update(load_file(str(f)))
    return out


@pytest.mark.parametrize("how", [("--rank", "8"), ("--energy", "1")])
def test_extracted_lora_loads_in_peft_and_merges_to_the_fine_tune(gse, pair, tmp_path, how):
    from peft import PeftModel

    base, tuned = pair
    out = tmp_path / "lora"
    gse.run("extract", base, tuned, "--out", out, "--modules-to-save", "-q", *how)
    cfg = json.loads((out / "adapter_config.json").read_text())
    report = json.loads((out / "extract_report.json").read_text())["summary"]
    assert cfg["modules_to_save"], "the fine-tune changed the norms"
    pm = PeftModel.from_pretrained(load_hf_model(base), str(out), strict_adapter_check="error")
    mm = pm.merge_and_unload()
    merged = {k: v.detach().numpy() for k, v in mm.state_dict().items()}
    wb, wt = _weights(base), _weights(tuned)
    assert report["targets"], "the fine-tune changed the text targets"
    for t in report["targets"]:
        key = t["module"] + ".weight"
        dw = wt[key].astype(np.float64) - wb[key].astype(np.float64)
        err = np.linalg.norm(merged[key].astype(np.float64) - wt[key].astype(np.float64))
        # PEFT's merge W + B·A in f32: one rounding of each element (≤ ½ulp of the
        # weight) plus the f32 product (Higham: k·u·|B||A|) beyond gse's own error.
        slack = np.linalg.norm(np.spacing(np.abs(wt[key])).astype(np.float64)) + \
            t["rank"] * 2.0**-24 * np.linalg.norm(np.abs(dw)) * 4
        assert err <= t["rel_error"] * np.linalg.norm(dw) + slack, (key, err, t["rel_error"])
    # Everything else: the carried modules are the fine-tune's, the rest the base's.
    for key in wb:
        if key.endswith(".weight") and key[: -len(".weight")] in {t["module"] for t in report["targets"]}:
            continue
        want = wt[key] if any(key.startswith(m + ".") for m in cfg["modules_to_save"]) else wb[key]
        assert np.array_equal(merged[key], want), key
    if how[0] == "--energy":
        # Full rank: the merged model computes what the fine-tune computes, up to f32.
        ids = torch.randint(0, 500, (2, 9), generator=torch.Generator().manual_seed(4))
        ref = load_hf_model(tuned).eval()
        with torch.no_grad():
            a = mm.eval()(input_ids=ids).logits
            b = ref(input_ids=ids).logits
        assert float((a - b).abs().max()) <= 1e-4 * float(b.abs().max())
