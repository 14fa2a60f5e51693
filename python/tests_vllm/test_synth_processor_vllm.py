"""`gse synth`'s tokenizer and processor files where torchvision and Pillow are
installed (the vLLM venv of ``scripts/vllm-env.sh``; the pinned torch venv has neither,
which transformers' Qwen3-VL image and video processors need): ``AutoProcessor`` builds
a ``Qwen3VLProcessor`` whose image expansion matches the model, and vLLM serves the
vLLM-sized synth directories with their own tokenizer and multimodal processor (no
``skip_tokenizer_init``), text and image prompts, plain and through the chat template.

Run: ``PY=$(bash scripts/vllm-env.sh | tail -n 1); cd python && GSE_BIN=… $PY -m pytest
-q -p no:cacheprovider tests_vllm``.
"""

from __future__ import annotations

import gc
import json

import numpy as np
import pytest
import torch

from tests.helpers import quiet_transformers


def _json(path):
    return json.loads(path.read_text(encoding="utf-8"))


def _image(seed=0):
    return np.random.default_rng(seed).integers(0, 256, (64, 64, 3), dtype=np.uint8)


@pytest.mark.parametrize("name,grid", [("qwen3-vl-vllm-tiny", [1, 4, 4]), ("qwen3-vl-moe-vllm-tiny", [1, 4, 4]),
                                       ("qwen3-vl-4b", [1, 8, 8])])
def test_auto_processor_puts_the_merged_image_tokens_between_the_vision_tokens(synth, name, grid):
    """A 64×64 image: patch 16 gives 4×4 patches (4 tokens after the 2×2 merge); the tiny
    4B's patch 4 with images of at most 32×32 px gives 8×8 patches (16 tokens)."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    quiet_transformers()
    d = synth(name)
    cfg = _json(d / "config.json")
    proc = AutoProcessor.from_pretrained(str(d))
    assert type(proc).__name__ == "Qwen3VLProcessor"
    assert type(proc.image_processor).__name__ == "Qwen2VLImageProcessor"
    assert type(proc.video_processor).__name__ == "Qwen3VLVideoProcessor"
    msgs = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "t17 t42"}]}]
    text = proc.apply_chat_template(msgs, add_generation_prompt=True)
    out = proc(text=[text], images=[_image()], return_tensors="pt")
    assert out["image_grid_thw"].tolist() == [grid]
    merge = cfg["vision_config"]["spatial_merge_size"]
    n = int(out["image_grid_thw"].prod()) // merge**2
    ids = out["input_ids"][0].tolist()
    bos, eos = cfg["text_config"]["bos_token_id"], cfg["text_config"]["eos_token_id"]
    assert ids == [bos, cfg["vision_start_token_id"]] + [cfg["image_token_id"]] * n + [
        cfg["vision_end_token_id"], 17, 42, eos, bos]
    assert out["mm_token_type_ids"][0].tolist() == [int(i == cfg["image_token_id"]) for i in ids]
    model = AutoModelForImageTextToText.from_pretrained(str(d), dtype=torch.float32).eval()
    with torch.no_grad():
        y = model(**out).logits
    assert y.shape == (1, len(ids), cfg["text_config"]["vocab_size"]) and torch.isfinite(y).all()


@pytest.mark.parametrize("name", ["qwen3-vl-vllm-tiny", "qwen3-vl-moe-vllm-tiny"])
def test_vllm_serves_the_synth_directory_with_its_tokenizer_and_processor(synth, name):
    from PIL import Image
    from vllm import LLM, SamplingParams

    d = synth(name)
    cfg = _json(d / "config.json")
    llm = LLM(model=str(d), enforce_eager=True, dtype="bfloat16", max_model_len=512, max_num_seqs=2, seed=0,
              kv_cache_memory_bytes=256 << 20, limit_mm_per_prompt={"image": 1, "video": 0})
    try:
        sp = SamplingParams(temperature=0.0, max_tokens=3, ignore_eos=True)
        img = Image.fromarray(_image())
        vs, ve, im = cfg["vision_start_token_id"], cfg["vision_end_token_id"], cfg["image_token_id"]
        text, image = llm.generate(
            ["t17 t42",
             {"prompt": "<|vision_start|><|image_pad|><|vision_end|> t17 t42", "multi_modal_data": {"image": img}}],
            sp, use_tqdm=False)
        assert text.prompt_token_ids == [17, 42]
        # vLLM's multimodal processor expanded the image to its 4 merged tokens.
        assert image.prompt_token_ids == [vs] + [im] * 4 + [ve, 17, 42]
        for o in (text, image):
            assert len(o.outputs[0].token_ids) == 3
        chat = llm.chat([{"role": "user", "content": [{"type": "image_pil", "image_pil": img},
                                                      {"type": "text", "text": "t17 t42"}]}],
                        sp, use_tqdm=False)[0]
        bos, eos = cfg["text_config"]["bos_token_id"], cfg["text_config"]["eos_token_id"]
        assert chat.prompt_token_ids == [bos, vs] + [im] * 4 + [ve, 17, 42, eos, bos]
        assert len(chat.outputs[0].token_ids) == 3
    finally:
        del llm
        gc.collect()
