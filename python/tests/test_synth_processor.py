"""The tokenizer, chat template and processor files of `gse synth` in transformers 5.27
(formats/synth.md, "Tokenizer and processor").

In this venv (no torchvision, no Pillow: transformers' Qwen3-VL image and video
processors need both) the tokenizer and the chat template are loaded and run as
transformers loads them; the image inputs are built from the written preprocessor
config by the Qwen2-VL resize rule (reimplemented here from its definition) and the
model loaded from the same directory runs on them. `AutoProcessor` itself, and vLLM's
multimodal processor, run in the vLLM venv: `python/tests_vllm/`.
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from .helpers import quiet_transformers

QWEN3_VL = ["qwen3-vl-vllm-tiny", "qwen3-vl-moe-vllm-tiny", "qwen3-vl-4b"]


def _json(path):
    return json.loads(path.read_text(encoding="utf-8"))


def _tokenizer(path):
    from transformers import AutoTokenizer

    quiet_transformers()
    return AutoTokenizer.from_pretrained(str(path))


def _text_ids(cfg):
    t = cfg.get("text_config", cfg)
    return t.get("bos_token_id", cfg.get("bos_token_id")), t.get("eos_token_id", cfg.get("eos_token_id"))


@pytest.mark.parametrize("name", QWEN3_VL + ["llama-3.2-1b", "smolvlm2-500m"])
def test_tokenizer_encodes_words_to_their_ids_and_names_the_config_ids(synth, name):
    d = synth(name)
    cfg = _json(d / "config.json")
    vocab = cfg.get("text_config", cfg).get("vocab_size", cfg.get("vocab_size"))
    tok = _tokenizer(d)
    assert len(tok) == vocab
    assert tok("t17 t42")["input_ids"] == [17, 42]
    assert tok.decode([17, 42]) == "t17 t42"
    added = tok.added_tokens_decoder
    assert all(t.special for t in added.values())
    words = tok.convert_ids_to_tokens(list(range(vocab)))
    assert [i for i, w in enumerate(words) if w != f"t{i}"] == sorted(added)
    bos, eos = _text_ids(cfg)
    assert (tok.bos_token_id, tok.eos_token_id) == (bos, eos)
    # A word outside the vocabulary is `<unk>`, at an id no config key names.
    assert tok("t99999999")["input_ids"] == [tok.unk_token_id]
    assert tok.unk_token == "<unk>" and tok.unk_token_id not in (bos, eos)
    if name in QWEN3_VL:
        for key, word in [("image_token_id", "<|image_pad|>"), ("video_token_id", "<|video_pad|>"),
                          ("vision_start_token_id", "<|vision_start|>"), ("vision_end_token_id", "<|vision_end|>")]:
            assert tok.convert_tokens_to_ids(word) == cfg[key], key
        # Special tokens split out of running text, and decode skips them on request.
        ids = tok("t5 <|vision_start|><|image_pad|><|vision_end|> t6")["input_ids"]
        assert ids == [5, cfg["vision_start_token_id"], cfg["image_token_id"], cfg["vision_end_token_id"], 6]
        assert tok.decode(ids, skip_special_tokens=True) == "t5 t6"


@pytest.mark.parametrize("name", QWEN3_VL)
def test_chat_template_renders_text_and_image_parts(synth, name):
    d = synth(name)
    cfg = _json(d / "config.json")
    bos, eos = _text_ids(cfg)
    tok = _tokenizer(d)
    ids = tok.apply_chat_template([{"role": "user", "content": "t17 t42"}], add_generation_prompt=True,
                                  tokenize=True, return_dict=True)["input_ids"]
    assert ids == [bos, 17, 42, eos, bos]
    msgs = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "t7"}]},
            {"role": "assistant", "content": [{"type": "text", "text": "t8"}]}]
    text = tok.apply_chat_template(msgs, tokenize=False)
    assert tok(text)["input_ids"] == [bos, cfg["vision_start_token_id"], cfg["image_token_id"],
                                      cfg["vision_end_token_id"], 7, eos, bos, 8, eos]
    with pytest.raises(Exception, match="no content part of type audio"):
        tok.apply_chat_template([{"role": "user", "content": [{"type": "audio"}]}], tokenize=False)


def _smart_resize(h, w, factor, min_pixels, max_pixels):
    """Qwen2-VL's resize rule: both sides multiples of `factor`, nearest to the image,
    the area brought inside [min_pixels, max_pixels] keeping the aspect ratio."""
    hb, wb = max(factor, round(h / factor) * factor), max(factor, round(w / factor) * factor)
    if hb * wb > max_pixels:
        beta = math.sqrt(h * w / max_pixels)
        hb, wb = math.floor(h / beta / factor) * factor, math.floor(w / beta / factor) * factor
    elif hb * wb < min_pixels:
        beta = math.sqrt(min_pixels / (h * w))
        hb, wb = math.ceil(h * beta / factor) * factor, math.ceil(w * beta / factor) * factor
    return hb, wb


@pytest.mark.parametrize("name,grid", [("qwen3-vl-vllm-tiny", [1, 4, 4]), ("qwen3-vl-moe-vllm-tiny", [1, 4, 4]),
                                       ("qwen3-vl-4b", [1, 8, 8])])
def test_model_runs_on_the_chat_of_a_64px_image(synth, name, grid):
    """A 64×64 image: patch 16 (vLLM-sized) gives 4×4 patches, 4 tokens after the 2×2
    merge; the tiny 4B's patch 4 with at most 32×32 px gives 8×8 patches, 16 tokens."""
    from transformers import AutoModelForImageTextToText

    d = synth(name)
    cfg = _json(d / "config.json")
    pre = _json(d / "preprocessor_config.json")
    p, m, t = pre["patch_size"], pre["merge_size"], pre["temporal_patch_size"]
    vc = cfg["vision_config"]
    assert (p, m, t) == (vc["patch_size"], vc["spatial_merge_size"], vc["temporal_patch_size"])
    h, w = _smart_resize(64, 64, p * m, pre["size"]["shortest_edge"], pre["size"]["longest_edge"])
    assert [1, h // p, w // p] == grid
    n_patches = grid[1] * grid[2]
    n_tokens = n_patches // (m * m)

    tok = _tokenizer(d)
    text = tok.apply_chat_template([{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "t17 t42"}]}],
                                   add_generation_prompt=True, tokenize=False)
    # What the processor does to the text: one image token becomes n_tokens of them.
    text = text.replace("<|image_pad|>", "<|image_pad|>" * n_tokens)
    ids = torch.tensor([tok(text)["input_ids"]])
    assert int((ids == cfg["image_token_id"]).sum()) == n_tokens
    gen = torch.Generator().manual_seed(0)
    pixel_values = torch.randn(n_patches, vc.get("in_channels", 3) * t * p * p, generator=gen)
    kw = {"input_ids": ids, "pixel_values": pixel_values, "image_grid_thw": torch.tensor([grid]),
          "mm_token_type_ids": (ids == cfg["image_token_id"]).long()}
    quiet_transformers()
    model = AutoModelForImageTextToText.from_pretrained(str(d), dtype=torch.float32).eval()
    with torch.no_grad():
        y = model(**kw).logits
        y2 = model(**{**kw, "pixel_values": pixel_values + 1.0}).logits
    assert y.shape == (1, ids.shape[1], cfg["text_config"]["vocab_size"]) and torch.isfinite(y).all()
    assert not torch.allclose(y, y2), "the image does not reach the logits"


@pytest.mark.parametrize("name", ["qwen3-vl-vllm-tiny", "qwen3-vl-moe-vllm-tiny"])
def test_the_vllm_sizes_keep_head_dim_64_at_their_default_scale(synth, name):
    """vLLM's CPU attention takes head sizes 32, 64, 80, …: the default synth of these
    sizes keeps 64 in the text and the vision tower (transformers' own reading)."""
    from transformers import AutoConfig

    quiet_transformers()
    cfg = AutoConfig.from_pretrained(str(synth(name)))
    tc, vc = cfg.text_config, cfg.vision_config
    assert tc.head_dim == 64 and tc.num_attention_heads * tc.head_dim == 128
    assert vc.hidden_size // vc.num_heads == 64
