"""What `gse export --for vllm` writes is what vLLM applies, in the real runtime (vLLM's
CPU build, the venv of scripts/vllm-env.sh; run by tests/it/vllm.rs).

The loop a user runs, on gse's vLLM-sized tiny Qwen3-VL (text head_dim 64, vision
heads of 64: sizes vLLM's CPU attention takes; tokenizer, processor and chat template
from `gse synth`): `gse init` → a few steps of gse_torch training on text and
image batches → `save_adapter` → `gse verify` → `gse merge` and `gse export --format
peft-lora --for vllm`. Then, on a text prompt and an image prompt:

* vLLM(original + LoRA, `--enable-tower-connector-lora`) = vLLM(merged) =
  transformers + PEFT (float32): the same greedy tokens; logprobs within the bf16
  rounding of the served weights, measured here as the gap between vLLM's bf16 base
  model and transformers' float32 one on the same prompts;
* the LoRA changes the output far beyond that tolerance (so a dropped LoRA fails);
* the tower part is applied: the language-only export (`--modules language`) leaves
  the image prompt away from the merged model;
* a planted adapter with the old key prefix loads in vLLM and changes nothing, as
  `gse check` says (exit 1).

Qwen3-VL-MoE (`qwen3-vl-moe-vllm-tiny`, experts adapted with `--moe-experts`): vLLM
serves the merged model, which equals transformers + PEFT with the `--for vllm` LoRA
(fused experts in PEFT's `target_parameters` layout) within the same two roundings.
vLLM(original + LoRA) on the MoE is not run: vLLM's LoRA on fused MoE needs its Triton
kernels, which its CPU build lacks (docs/vllm-groundwork.md); that needs a GPU.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

import gse_torch

from tests_vllm.vllm_run import image

MODEL = "qwen3-vl-vllm-tiny"
TEXT_IDS = [1, 17, 42, 99, 256, 511, 700]
IMAGE_PROMPT = "<|vision_start|><|image_pad|><|vision_end|> t17 t42 t99"
TOKENS = 5


def quiet():
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()


def hf_model(path, dtype=torch.float32):
    from transformers import AutoModelForImageTextToText

    quiet()
    return AutoModelForImageTextToText.from_pretrained(str(path), dtype=dtype).eval()


def processor(path):
    from transformers import AutoProcessor

    quiet()
    return AutoProcessor.from_pretrained(str(path))


def inputs(proc, name):
    """The model inputs of a prompt, as the processor builds them."""
    if name == "text":
        return {"input_ids": torch.tensor([TEXT_IDS])}
    enc = proc(text=[IMAGE_PROMPT], images=[image(0)], return_tensors="pt")
    return {k: v for k, v in enc.items() if k != "attention_mask"}


def greedy(model, kw, steps=TOKENS):
    """Greedy tokens and the top-5 logprobs of each step (transformers' `generate`, raw
    logits), and the first step's logprobs over the whole vocabulary."""
    with torch.no_grad():
        out = model.generate(**kw, max_new_tokens=steps, min_new_tokens=steps, do_sample=False,
                             output_logits=True, return_dict_in_generate=True,
                             eos_token_id=None, pad_token_id=0)
    tokens, logprobs = [], []
    for t, logits in zip(out.sequences[0, kw["input_ids"].shape[1]:].tolist(), out.logits):
        lp = torch.log_softmax(logits[0].double(), -1)
        top = torch.topk(lp, 5)
        logprobs.append({str(int(i)): float(v) for v, i in zip(top.values, top.indices)})
        tokens.append(t)
    first = torch.log_softmax(out.logits[0][0].double(), -1)
    return {"tokens": tokens, "logprobs": logprobs, "first": first}


def gap(a, b):
    """Largest |Δ logprob| over the tokens both top-5 lists hold, every step; the lists
    must share at least 4 tokens at every step (else the runs are not close at all)."""
    worst = 0.0
    for step, (da, db) in enumerate(zip(a["logprobs"], b["logprobs"])):
        common = set(da) & set(db)
        assert len(common) >= 4, f"step {step}: top-5 {sorted(da)} vs {sorted(db)}"
        for k in common:
            worst = max(worst, abs(da[k] - db[k]))
    return worst


def prefix_gap(a, b):
    """`gap` over the steps before the two runs' tokens first differ (that step included:
    both saw the same sequence)."""
    n = next((i + 1 for i, (x, y) in enumerate(zip(a["tokens"], b["tokens"])) if x != y), len(a["tokens"]))
    return gap({"logprobs": a["logprobs"][:n]}, {"logprobs": b["logprobs"][:n]})


def agree(a, ref, tol):
    """`a` follows the reference greedy run: the same token at every step, logprobs within
    `tol`, up to a step where the reference's two best tokens are within `2·tol` of each
    other (a tie at that precision, which either run may break either way; the steps
    after it continue different sequences and are not compared). The first step always
    counts. Returns the steps compared."""
    for step, (ta, tr, da, dr) in enumerate(zip(a["tokens"], ref["tokens"], a["logprobs"], ref["logprobs"])):
        best = sorted(dr.values(), reverse=True)
        tie = len(best) > 1 and best[0] - best[1] <= 2 * tol
        common = set(da) & set(dr)
        assert len(common) >= 4, f"step {step}: top-5 {sorted(da)} vs {sorted(dr)}"
        worst = max(abs(da[k] - dr[k]) for k in common)
        assert worst <= tol, f"step {step}: |Δ logprob| {worst:.3e} > {tol:.3e}"
        if ta != tr:
            assert tie, f"step {step}: token {ta} vs {tr}, the reference's margin {best[0] - best[1]:.3e} > 2·{tol:.3e}"
            return step + 1
        if tie:
            return step + 1
    return len(ref["tokens"])


def differs(a, b, by):
    """Whether two runs are apart by more than `by`: other tokens, other top-5 lists, or
    a logprob gap above it."""
    if a["tokens"] != b["tokens"]:
        return True
    for da, db in zip(a["logprobs"], b["logprobs"]):
        if set(da) != set(db) or any(abs(da[k] - db[k]) > by for k in da):
            return True
    return False


def train(model, proc, steps=12):
    gen = torch.Generator().manual_seed(0)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=2e-2)
    model.train()
    vocab = model.config.text_config.vocab_size
    for step in range(steps):
        if step % 2:
            kw = dict(inputs(proc, "image"))
        else:
            kw = {"input_ids": torch.randint(4, min(vocab, 1000), (2, 12), generator=gen)}
        out = model(**kw, labels=kw["input_ids"])
        loss = out.loss + gse_torch.aux_loss(model, alpha=0.01)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()


def vllm(spec, work: Path, name: str):
    """One engine in its own process (tests_vllm/vllm_run.py)."""
    spec_path, out_path = work / f"{name}.spec.json", work / f"{name}.out.json"
    spec_path.write_text(json.dumps(spec))
    proc = subprocess.run([sys.executable, "-m", "tests_vllm.vllm_run", str(spec_path), str(out_path)],
                          capture_output=True, text=True, cwd=Path(__file__).parent.parent)
    assert proc.returncode == 0, f"vLLM run `{name}` failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-8000:]}"
    return json.loads(out_path.read_text())


PROMPTS = {"text": {"ids": TEXT_IDS}, "image": {"text": IMAGE_PROMPT, "image_seed": 0}}


def trained(gse, d, model_name, *init_flags):
    """The user's loop up to the merge: synth, init, gse_torch training on text and image
    batches, save_adapter, verify, merge. Returns (base, trained, merged, processor)."""
    base, init, out, merged = d / "base", d / "init", d / "trained", d / "merged"
    gse.run("synth", "--model", model_name, "--out", base, "-q")
    gse.run("init", base, "--out", init, "-q", *init_flags)
    model = hf_model(base)
    proc = processor(base)
    gse_torch.load_adapter(model, init)
    train(model, proc)
    gse_torch.save_adapter(model, out, init_dir=init)
    assert gse.run("verify", out, "--original", base).returncode == 0
    gse.run("merge", out, "--out", merged, "-q")
    return base, out, merged, proc


def references(base, lora, merged, proc):
    """transformers in float32: the original, the original + PEFT LoRA, the merged model."""
    from peft import PeftModel

    models = {
        "base": hf_model(base),
        "lora": PeftModel.from_pretrained(hf_model(base), str(lora)).eval(),
        "merged": hf_model(merged),
    }
    return {name: {p: greedy(m, inputs(proc, p)) for p in PROMPTS} for name, m in models.items()}


def roundings(served_base, ref):
    """Two roundings, measured: of bf16 arithmetic (vLLM's bf16 base model, whose weights
    are exact in bf16, against float32), and of the merged weights to bf16 (the merged
    checkpoint against PEFT's exact W0 + BA, both in float32)."""
    compute = max(prefix_gap(served_base[p], ref["base"][p]) for p in PROMPTS)
    weights = max(prefix_gap(ref["merged"][p], ref["lora"][p]) for p in PROMPTS)
    return compute, weights


@pytest.fixture(scope="module")
def loop(gse, tmp_path_factory):
    d = tmp_path_factory.mktemp("vllm")
    base, adapter, merged, proc = trained(gse, d, MODEL)
    out = {}
    for name, extra in {"lora": [], "lang": ["--modules", "language"]}.items():
        run = gse.run("export", adapter, "--format", "peft-lora", "--rank", "16", "--for", "vllm",
                      "--out", d / name, *extra)
        out[name] = run.stdout + run.stderr
    # The pre-transformers-4.52 key layout (`model.layers.N…`): loads, applies nothing.
    bad = d / "bad"
    bad.mkdir()
    t = load_file(d / "lang" / "adapter_model.safetensors")
    save_file({k.replace("model.language_model.", "model."): v for k, v in t.items()},
              bad / "adapter_model.safetensors", metadata={"format": "pt"})
    cfg = json.loads((d / "lang" / "adapter_config.json").read_text())
    cfg["target_modules"] = [m.replace("model.language_model.", "model.") for m in cfg["target_modules"]]
    (bad / "adapter_config.json").write_text(json.dumps(cfg))
    return {"dir": d, "base": base, "merged": merged, "lora": d / "lora", "lang": d / "lang",
            "bad": bad, "export_said": out["lora"], "processor": proc}


@pytest.fixture(scope="module")
def runs(loop):
    said = loop["export_said"]
    m = re.search(r"--max-lora-rank (\d+)", said)
    assert m and "--enable-tower-connector-lora" in said, said
    served = vllm({"model": str(loop["base"]), "dtype": "bfloat16", "tower": True,
                   "max_lora_rank": int(m.group(1)), "tokens": TOKENS, "prompts": PROMPTS,
                   "loras": {"gse": str(loop["lora"]), "lang": str(loop["lang"]), "bad": str(loop["bad"])}},
                  loop["dir"], "served")
    merged = vllm({"model": str(loop["merged"]), "dtype": "bfloat16", "tokens": TOKENS, "prompts": PROMPTS},
                  loop["dir"], "merged")
    ref = references(loop["base"], loop["lora"], loop["merged"], loop["processor"])
    compute, weights = roundings({p: served[p]["base"] for p in PROMPTS}, ref)
    return {"served": served, "merged": merged, "ref": ref, "compute": compute, "weights": weights}


def test_gse_check_predicts_what_vllm_does(gse, loop):
    ok = gse.run("check", loop["lora"], "--tower-connector-lora", check=False)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    no_flag = gse.run("check", loop["lora"], check=False)
    assert no_flag.returncode == 1 and "--enable-tower-connector-lora" in no_flag.stdout, no_flag.stdout
    bad = gse.run("check", loop["bad"], "--model", loop["base"], check=False)
    assert bad.returncode == 1 and "a wrong prefix?" in bad.stdout, bad.stdout


def test_vllm_tokenizes_the_image_prompt_as_transformers_does(loop, runs):
    ids = inputs(loop["processor"], "image")["input_ids"][0].tolist()
    assert runs["served"]["image"]["gse"]["prompt_ids"] == ids
    assert runs["served"]["text"]["gse"]["prompt_ids"] == TEXT_IDS


@pytest.mark.parametrize("prompt", list(PROMPTS))
def test_lora_in_vllm_equals_the_merged_model_and_peft(runs, prompt):
    served = runs["served"][prompt]["gse"]
    merged = runs["merged"][prompt]["base"]
    ref = runs["ref"]["lora"][prompt]
    compute, weights = runs["compute"], runs["weights"]
    # vLLM's LoRA path in bf16 against PEFT in float32: bf16 arithmetic only (a third
    # rounding, of the LoRA product, is the margin over the base's).
    agree(served, ref, 3 * compute)
    # Against the merged checkpoint: also the merged weights' rounding.
    tol = weights + 3 * compute
    agree(served, merged, tol)
    agree(merged, ref, tol)
    # The LoRA moves the output far beyond that (PEFT against the original, the first
    # step over the whole vocabulary): a dropped LoRA would fail the checks above.
    effect = float((runs["ref"]["lora"][prompt]["first"] - runs["ref"]["base"][prompt]["first"]).abs().max())
    assert effect > 10 * tol, (effect, tol)


def test_the_tower_part_is_applied(runs):
    # Without its tower and connector targets the image prompt stays away from the
    # merged model, beyond the tolerance the full LoRA meets.
    tol = runs["weights"] + 3 * runs["compute"]
    assert differs(runs["served"]["image"]["lang"], runs["merged"]["image"]["base"], 3 * tol)


def test_a_wrong_prefix_changes_nothing_in_vllm(runs):
    for p in PROMPTS:
        assert runs["served"][p]["bad"] == runs["served"][p]["base"], p


@pytest.fixture(scope="module")
def moe(gse, tmp_path_factory):
    """The loop on the MoE: trained experts, merged, exported; vLLM serves the merged model."""
    d = tmp_path_factory.mktemp("vllm-moe")
    base, adapter, merged, proc = trained(gse, d, "qwen3-vl-moe-vllm-tiny", "--moe-experts")
    lora = d / "lora"
    said = gse.run("export", adapter, "--format", "peft-lora", "--rank", "16", "--for", "vllm", "--out", lora)
    cfg = json.loads((lora / "adapter_config.json").read_text())
    assert cfg["target_parameters"], cfg
    served = {"base": vllm({"model": str(base), "dtype": "bfloat16", "tokens": TOKENS, "prompts": PROMPTS},
                           d, "moe-base"),
              "merged": vllm({"model": str(merged), "dtype": "bfloat16", "tokens": TOKENS, "prompts": PROMPTS},
                             d, "moe-merged")}
    ref = references(base, lora, merged, proc)
    compute, weights = roundings({p: served["base"][p]["base"] for p in PROMPTS}, ref)
    return {"served": served, "ref": ref, "compute": compute, "weights": weights,
            "export_said": said.stdout + said.stderr}


@pytest.mark.parametrize("prompt", list(PROMPTS))
def test_moe_merged_in_vllm_equals_peft_with_the_lora(moe, prompt):
    merged = moe["served"]["merged"][prompt]["base"]
    ref = moe["ref"]["lora"][prompt]
    tol = moe["weights"] + 3 * moe["compute"]
    agree(merged, ref, tol)
    effect = float((moe["ref"]["lora"][prompt]["first"] - moe["ref"]["base"][prompt]["first"]).abs().max())
    assert effect > 10 * tol, (effect, tol)
    # What `--for vllm` said about the experts and the vision qkv it left out.
    assert "fused-expert LoRAs" in moe["export_said"] and ".attn.qkv" in moe["export_said"]
