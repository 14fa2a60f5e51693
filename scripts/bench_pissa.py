"""Helper of scripts/bench-pissa.sh (pinned venv): PEFT's own PiSSA init of MODEL's
`all-linear` targets, timed around `get_peft_model` alone (the model is loaded first).

  python scripts/bench_pissa.py MODEL RANK pissa|pissa_niter_4|olora [REGEX]

REGEX (PEFT's `target_modules` as one regex, matched against the whole module path)
limits the targets; default `all-linear`.
"""

import json
import sys
import time

import torch
from peft import LoraConfig, get_peft_model
from transformers import AutoModelForImageTextToText

model_dir, rank, how = sys.argv[1], int(sys.argv[2]), sys.argv[3]
torch.set_num_threads(int(__import__("os").environ.get("THREADS", "2")))
t0 = time.perf_counter()
model = AutoModelForImageTextToText.from_pretrained(model_dir, dtype=torch.bfloat16)
t1 = time.perf_counter()
targets = sys.argv[4] if len(sys.argv) > 4 else "all-linear"
cfg = LoraConfig(r=rank, lora_alpha=rank, target_modules=targets, init_lora_weights=how)
pm = get_peft_model(model, cfg)
t2 = time.perf_counter()
n = sum(1 for name, _ in pm.named_modules() if name.endswith(".lora_A"))
print(json.dumps({"init": how, "targets": n, "load_s": round(t1 - t0, 1), "init_s": round(t2 - t1, 1)}))
