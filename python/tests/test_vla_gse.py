"""The public VLA-GSE code's state-dict layout (formats/vla-gse.md): `gse export
--format vla-gse` and `gse import --format vla-gse`.

The VLA-GSE code itself is not installed here; its layer's forward is restated from
docs/gse-math.md ("Forward pass") in `vla_forward` below, reading only the exported
keys, and compared with `gse forward`'s golden vectors."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

import gse_torch
from gse_torch.vla_gse import is_alias, pt_to_safetensors

from .helpers import load_hf_model

MODULES = [
    "model.language_model.layers.0.self_attn.q_proj",
    "model.language_model.layers.3.mlp.down_proj",
    "model.visual.blocks.1.attn.qkv",
]


def export(gse, adapter, out, *flags):
    gse.run("export", adapter, "--format", "vla-gse", "--out", out, "-q", *flags)
    return load_file(str(out))


def test_keys_and_values(gse, init_paper, tmp_path):
    cfg = json.loads((init_paper / "adapter_config.json").read_text())
    G, E, k = cfg["num_generalized_experts"], cfg["num_specialized_experts"], cfg["top_k"]
    sd = export(gse, init_paper, tmp_path / "v.safetensors")
    ad = load_file(str(init_paper / "adapter_model.safetensors"))
    base = {}
    for f in (init_paper / "base").glob("*.safetensors"):
        base.update(load_file(str(f)))
    n_bias = 0
    for P in cfg["target_modules"]:
        x = f"model.{P}"
        assert torch.equal(sd[f"{x}.base_layer.weight"], base[f"{P}.weight"])
        if f"{P}.bias" in base:
            n_bias += 1
            assert torch.equal(sd[f"{x}.base_layer.bias"], base[f"{P}.bias"])
        for e in range(G + E):
            kind, j = ("generalized", e) if e < G else ("specialized", e - G)
            a = ad[f"{P}.gse.{kind}.lora_A"][j]
            b = ad[f"{P}.gse.{kind}.lora_B"][j]
            assert torch.equal(sd[f"{x}.lora_A.default.{e}.weight"], a)
            assert torch.equal(sd[f"{x}.lora_B.default.{e}.weight"], b)
            alias = f"{x}.moe_layer.default.{kind}_experts.{j}"
            assert torch.equal(sd[f"{alias}.lora_A.weight"], a)
            assert torch.equal(sd[f"{alias}.lora_B.weight"], b)
            s = sd[f"{alias}.scaling"]
            assert s.shape == () and s.dtype == torch.float32
            assert float(s) == float(ad[f"{P}.gse.scaling"][e])
        assert torch.equal(sd[f"{x}.lora_gating.default.weight"], ad[f"{P}.gse.router.weight"])
        assert torch.equal(sd[f"{x}.moe_layer.default.gate.weight"], ad[f"{P}.gse.router.weight"])
    per_target = 1 + 2 * (G + E) + 1 + 3 * (G + E) + 1
    assert len(sd) == per_target * len(cfg["target_modules"]) + n_bias
    # The count the public code's GSEModel has on the 4B layout (356 targets, 104 biases).
    assert len(sd) == 15_412 and n_bias == 104
    # The prefix of the VLA training checkpoints.
    sd2 = export(gse, init_paper, tmp_path / "w.safetensors", "--prefix", "qwen_vl_interface.model.")
    assert sorted(sd2) == sorted("qwen_vl_interface." + key for key in sd)


def vla_forward(sd, prefix, G, E, k, x):
    """The VLA-GSE layer from the exported keys alone: generalized experts averaged,
    router softmax → top-k → renormalized, each expert B(A x)·scaling, plus the base."""
    w = sd[f"{prefix}.base_layer.weight"].double()
    y = x @ w.T
    if f"{prefix}.base_layer.bias" in sd:
        y = y + sd[f"{prefix}.base_layer.bias"].double()
    def expert(e):
        a = sd[f"{prefix}.lora_A.default.{e}.weight"].double()
        b = sd[f"{prefix}.lora_B.default.{e}.weight"].double()
        kind, j = ("generalized", e) if e < G else ("specialized", e - G)
        s = float(sd[f"{prefix}.moe_layer.default.{kind}_experts.{j}.scaling"])
        return (x @ a.T) @ b.T * s
    for e in range(G):
        y = y + expert(e) / G
    z = x @ sd[f"{prefix}.lora_gating.default.weight"].double().T
    top = torch.topk(z, k, dim=-1).indices
    wts = torch.softmax(torch.gather(z, -1, top), dim=-1)
    for i in range(E):
        wi = (wts * (top == i)).sum(-1, keepdim=True)
        y = y + wi * expert(G + i)
    return y


@pytest.mark.parametrize("module", MODULES)
def test_forward_of_the_layout_equals_gse_forward(gse, init_paper, tmp_path, module):
    cfg = json.loads((init_paper / "adapter_config.json").read_text())
    G, E, k = cfg["num_generalized_experts"], cfg["num_specialized_experts"], cfg["top_k"]
    sd = export(gse, init_paper, tmp_path / "v.safetensors")
    n = sd[f"model.{module}.base_layer.weight"].shape[1]
    x = torch.randn(9, n, generator=torch.Generator().manual_seed(2), dtype=torch.float32)
    save_file({"x": x}, str(tmp_path / "x.safetensors"))
    gse.run("forward", init_paper, "--module", module, "--input", tmp_path / "x.safetensors",
            "--out", tmp_path / "y.safetensors", "-q")
    y_gse = load_file(str(tmp_path / "y.safetensors"))["y"].double()
    y = vla_forward(sd, f"model.{module}", G, E, k, x.double())
    # Both in f64 from the same stored values; gse rounds once to f32.
    assert torch.allclose(y, y_gse, rtol=2.0**-23, atol=2.0**-30 * float(y.abs().max()))


@pytest.fixture(scope="module")
def trained_dir(model_dir, init_paper, tmp_path_factory):
    model = load_hf_model(model_dir)
    gse_torch.load_adapter(model, init_paper)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    model.train()
    ids = torch.randint(0, 500, (2, 10), generator=torch.Generator().manual_seed(0))
    loss = model(input_ids=ids, labels=ids).loss + gse_torch.aux_loss(model)
    loss.backward()
    opt.step()
    gen = torch.Generator().manual_seed(1)
    for _, layer in gse_torch.gse_layers(model):
        if layer.stats_tokens == 0:
            layer(torch.randn(4, layer.in_features, generator=gen))
    out = tmp_path_factory.mktemp("vla") / "trained"
    gse_torch.save_adapter(model, out, init_dir=init_paper)
    return out


@pytest.mark.parametrize("which", ["init", "trained"])
def test_export_then_import_is_byte_identical(gse, init_paper, trained_dir, model_dir, tmp_path, which):
    src = init_paper if which == "init" else trained_dir
    f = tmp_path / "v.safetensors"
    export(gse, src, f)
    out = tmp_path / "imported"
    gse.run("import", f, "--format", "vla-gse", "--init", init_paper, "--out", out, "-q")
    assert (out / "adapter_model.safetensors").read_bytes() == (src / "adapter_model.safetensors").read_bytes()
    assert (out / "init_adapter_model.safetensors").read_bytes() == (init_paper / "adapter_model.safetensors").read_bytes()
    for b in (init_paper / "base").iterdir():
        assert (out / "base" / b.name).read_bytes() == b.read_bytes()
    assert json.loads((out / "adapter_config.json").read_text())["at_init"] is False
    proc = gse.run("verify", out, "--base-model", model_dir, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    gse.run("merge", out, "--out", tmp_path / "merged", "-q")
    gse.run("export", out, "--format", "peft-lora", "--rank", 32, "--out", tmp_path / "lora", "-q")


def test_pt_checkpoint_goes_through_gse_torch(gse, init_paper, trained_dir, tmp_path):
    """A `torch.save` state dict of that code (aliases sharing storage with the
    primary keys, a longer prefix, other model keys) → safetensors → gse import."""
    G = json.loads((init_paper / "adapter_config.json").read_text())["num_generalized_experts"]
    f = tmp_path / "v.safetensors"
    sd = export(gse, trained_dir, f, "--prefix", "qwen_vl_interface.model.")
    state = {}
    for key, v in sd.items():
        if not is_alias(key):
            state[key] = v.clone()
    for key in sd:
        if is_alias(key):  # the alias is the same tensor object, as in the module tree
            primary = key.replace(".moe_layer.default.gate.weight", ".lora_gating.default.weight")
            if primary == key:
                head, tail = key.split(".moe_layer.default.")
                kind, j, fac = tail.split(".")[0], int(tail.split(".")[1]), tail.split(".")[2]
                e = j if kind.startswith("generalized") else j + G
                primary = f"{head}.{fac}.default.{e}.weight"
            state[key] = state[primary]
    state["qwen_vl_interface.model.lm_head.weight"] = torch.zeros(3, 3)
    pt = tmp_path / "ckpt.pt"
    torch.save({"state_dict": state}, pt)
    proc = gse.run("import", pt, "--format", "vla-gse", "--init", init_paper, "--out", tmp_path / "x", check=False)
    assert proc.returncode == 2 and "pt_to_safetensors" in proc.stderr
    st = pt_to_safetensors(pt, tmp_path / "ckpt.safetensors")
    out = tmp_path / "imported"
    gse.run("import", st, "--format", "vla-gse", "--init", init_paper, "--prefix", "qwen_vl_interface.model.",
            "--out", out, "-q")
    assert (out / "adapter_model.safetensors").read_bytes() == (trained_dir / "adapter_model.safetensors").read_bytes()


def test_import_refuses_a_tampered_alias(gse, init_paper, tmp_path):
    f = tmp_path / "v.safetensors"
    sd = export(gse, init_paper, f)
    key = next(k for k in sd if k.endswith(".moe_layer.default.gate.weight"))
    sd[key] = sd[key] + 1
    save_file({k: v.contiguous() for k, v in sd.items()}, str(f))
    proc = gse.run("import", f, "--format", "vla-gse", "--init", init_paper, "--out", tmp_path / "o", check=False)
    assert proc.returncode == 2 and "alias" in proc.stderr
