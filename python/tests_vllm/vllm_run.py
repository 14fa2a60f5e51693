"""One vLLM engine (CPU), run in its own process: greedy tokens and top-5 logprobs of
every prompt, without a LoRA and with each LoRA the spec names.

usage: python -m tests_vllm.vllm_run SPEC.json OUT.json
SPEC: {"model": DIR, "dtype": "bfloat16", "loras": {NAME: DIR}, "tower": bool,
       "max_lora_rank": R, "prompts": {NAME: {"ids": [...]} | {"text": S, "image_seed": N}},
       "tokens": N}
OUT:  {PROMPT: {"base" | LORA NAME: {"prompt_ids": [...], "tokens": [...],
       "logprobs": [{token id: logprob}, ...]}}}
"""

from __future__ import annotations

import json
import os
import sys

# The engine core in this process (no fork), no compilation: vLLM's CPU backend.
os.environ.setdefault("VLLM_ENABLE_V1_MULTIPROCESSING", "0")


def image(seed: int):
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(seed)
    return Image.fromarray(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))


def main(spec_path: str, out_path: str) -> None:
    from vllm import LLM, SamplingParams
    from vllm.lora.request import LoRARequest

    spec = json.load(open(spec_path))
    kw = dict(model=spec["model"], enforce_eager=True, dtype=spec["dtype"], max_model_len=512,
              max_num_seqs=2, seed=0, kv_cache_memory_bytes=256 << 20,
              limit_mm_per_prompt={"image": 1, "video": 0})
    loras = spec.get("loras", {})
    if loras:
        kw.update(enable_lora=True, max_lora_rank=spec["max_lora_rank"], max_loras=len(loras),
                  enable_tower_connector_lora=bool(spec.get("tower")))
    llm = LLM(**kw)
    sp = SamplingParams(temperature=0.0, max_tokens=spec.get("tokens", 5), logprobs=5,
                        detokenize=False, ignore_eos=True)
    requests = {"base": None}
    for i, (name, path) in enumerate(sorted(loras.items()), start=1):
        requests[name] = LoRARequest(name, i, os.path.abspath(path))
    out = {}
    for pname, p in spec["prompts"].items():
        if "ids" in p:
            prompt = {"prompt_token_ids": p["ids"]}
        else:
            prompt = {"prompt": p["text"], "multi_modal_data": {"image": image(p["image_seed"])}}
        out[pname] = {}
        for rname, req in requests.items():
            o = llm.generate([prompt], sp, lora_request=req, use_tqdm=False)[0]
            c = o.outputs[0]
            out[pname][rname] = {
                "prompt_ids": list(o.prompt_token_ids),
                "tokens": list(c.token_ids),
                "logprobs": [{str(k): v.logprob for k, v in d.items()} for d in c.logprobs],
            }
    json.dump(out, open(out_path, "w"))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
