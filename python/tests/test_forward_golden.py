"""GSELinear against `gse forward`'s golden vectors (formats/forward-io.md).

gse computes every value in f64 from the stored tensors and rounds once to f32.
Tolerances, per output element, with u = 2⁻²⁴ (the unit roundoff of f32) and
S = Σ |terms| the f64 sum of the absolute values of every product entering y
(|W̃0||x| + |b| + (1/G) Σ_j s_j |B_j||A_j||x| + Σ_{i∈Ω} w_i s_i |B_i||A_i||x|):

- torch in float64: the two f64 results differ by far less than S·2⁻⁴⁰ and are
  each rounded once to f32, so they are at most one f32 rounding apart:
  |y − y_gse| ≤ 2u|y_gse| + 2⁻⁴⁰ S.
- torch in float32: gse's one rounding, plus Higham's first-order bound of an f32
  evaluation whose longest chain of roundings is the inner product over n, the
  product by B over the rank, the folded scale, and the adds of the three
  branches: |y − y_gse| ≤ u|y_gse| + (n + r + 4)·u·S.
- torch in bfloat16 (bf16 adapter, bf16 input, so every stored value is exact):
  the same chain with u_bf16 = 2⁻⁸: |y − y_gse| ≤ u|y_gse| + (n + r + 4)·2⁻⁸·S.
Routing is computed in f32 (f64 for an f64 input) from the same logits; top-k
indices must be identical (random inputs have no near-ties at this scale) and the
weights / P / L_bal agree within the logit error (n + 2)·u·Σ|W_z||x| (times 2 for
the softmax), plus gse's one rounding.
"""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

import gse_torch

U32 = 2.0**-24
U_BF16 = 2.0**-8

# A text attention input projection, a text MLP output projection (n = 128), and a
# vision linear with a bias.
MODULES = [
    "model.language_model.layers.0.self_attn.q_proj",
    "model.language_model.layers.3.mlp.down_proj",
    "model.visual.blocks.1.attn.qkv",
]


def golden(gse, adapter, module, x2d, tmp_path):
    xin = tmp_path / "x.safetensors"
    yout = tmp_path / "y.safetensors"
    save_file({"x": x2d.contiguous()}, str(xin))
    gse.run("forward", adapter, "--module", module, "--input", xin, "--out", yout, "-q")
    return load_file(str(yout))


def abs_terms(layer: gse_torch.GSELinear, x2d: torch.Tensor, idx, w) -> torch.Tensor:
    """S of the module docstring, per element [T, m], in f64."""
    x = x2d.double().abs()
    g = layer.gse
    s = g.scaling.double()
    G, E = layer.num_generalized, layer.num_specialized
    S = x @ layer.weight.double().abs().T
    if layer.bias is not None:
        S = S + layer.bias.double().abs()
    for j in range(G):
        S = S + (s[j] / G) * ((x @ g.generalized.lora_A[j].double().abs().T) @ g.generalized.lora_B[j].double().abs().T)
    dense_w = torch.zeros(x.shape[0], E, dtype=torch.float64).scatter(1, idx, w.double())
    for i in range(E):
        part = (x @ g.specialized.lora_A[i].double().abs().T) @ g.specialized.lora_B[i].double().abs().T
        S = S + dense_w[:, i : i + 1] * s[G + i] * part
    return S


@pytest.mark.parametrize("convention", ["paper", "reference", "paper-G2"])
@pytest.mark.parametrize("module", MODULES)
@pytest.mark.parametrize("compute", ["float32", "float64"])
def test_matches_gse_forward(gse, init_paper, init_reference, init_g2, tmp_path, convention, module, compute):
    adapter = {"paper": init_paper, "reference": init_reference, "paper-G2": init_g2}[convention]
    layer = gse_torch.load_layer(adapter, module)
    assert layer.gse.scaling.dtype == torch.float32
    gen = torch.Generator().manual_seed(7)
    B, S_len, n = 3, 5, layer.in_features
    x = torch.randn(B, S_len, n, generator=gen, dtype=torch.float32)
    ref = golden(gse, adapter, module, x.reshape(-1, n), tmp_path)

    dt = getattr(torch, compute)
    layer = layer.to(dt)
    layer.train()
    y = layer(x.to(dt))
    assert y.shape == (B, S_len, layer.out_features) and y.dtype == dt
    y2 = y.reshape(-1, layer.out_features).detach().double()
    r = layer.last_routing
    assert torch.equal(r.topk_indices, ref["topk_indices"])
    S = abs_terms(layer, x.reshape(-1, n), ref["topk_indices"], ref["topk_weights"])
    yref = ref["y"].double()
    rank = layer.gse.singular_values.numel()
    if compute == "float64":
        tol = 2 * U32 * yref.abs() + 2.0**-40 * S
    else:
        tol = U32 * yref.abs() + (n + rank + 4) * U32 * S
    err = (y2 - yref).abs()
    assert (err <= tol).all(), f"max err {err.max():.3e}, worst err/tol {(err / tol).max():.3f}"

    # Routing: logits carry at most (n + 2)·u·Σ|W_z||x| in f32.
    zabs = (x.reshape(-1, n).double().abs() @ layer.gse.router.weight.double().abs().T).max()
    dz = (n + 2) * U32 * zabs if compute == "float32" else 2.0**-40 * zabs
    wtol = 2 * U32 + 2 * dz
    assert (r.topk_weights.double() - ref["topk_weights"].double()).abs().max() <= wtol
    assert (r.P.double() - ref["P"].double()).abs().max() <= wtol
    assert torch.equal(r.f.float(), ref["f"])
    E = layer.num_specialized
    print(f"worst err/tol {(err / tol).max():.3g}")
    assert abs(float(r.l_bal.detach()) - float(ref["l_bal"][0])) <= E * layer.top_k * wtol + 2 * U32 * float(ref["l_bal"][0])
    # The stats accumulate p̄ while training.
    assert layer.stats_tokens == B * S_len
    assert abs(float(layer.routing_mean().sum()) - 1.0) <= 1e-6


@pytest.mark.parametrize("module", MODULES)
def test_bf16_matches_gse_forward(gse, init_bf16, tmp_path, module):
    layer = gse_torch.load_layer(init_bf16, module)
    assert layer.gse.router.weight.dtype == torch.bfloat16
    n = layer.in_features
    x = torch.randn(2, 4, n, generator=torch.Generator().manual_seed(3)).to(torch.bfloat16)
    ref = golden(gse, init_bf16, module, x.reshape(-1, n), tmp_path)
    layer = layer.to(torch.bfloat16)
    y = layer(x)
    assert y.dtype == torch.bfloat16
    assert torch.equal(layer.last_routing.topk_indices, ref["topk_indices"])
    S = abs_terms(layer, x.reshape(-1, n), ref["topk_indices"], ref["topk_weights"])
    rank = layer.gse.singular_values.numel()
    tol = U32 * ref["y"].double().abs() + (n + rank + 4) * U_BF16 * S
    err = (y.reshape(-1, layer.out_features).double() - ref["y"].double()).abs()
    assert (err <= tol).all(), f"worst err/tol {(err / tol).max():.3f}"


def test_ties_go_to_the_lower_index():
    logits = torch.tensor([[0.5, 1.0, 1.0, 1.0, 0.0], [2.0, 2.0, 2.0, 2.0, 2.0]])
    idx, w, _ = gse_torch.route(logits, 2)
    assert idx.tolist() == [[1, 2], [0, 1]]
    assert torch.allclose(w, torch.full_like(w, 0.5))


def test_empty_batch_and_leading_dims(init_paper):
    layer = gse_torch.load_layer(init_paper, MODULES[0])
    y = layer(torch.zeros(0, layer.in_features))
    assert y.shape == (0, layer.out_features)
    assert float(layer.last_routing.l_bal.detach()) == 0.0
    y = layer(torch.randn(2, 1, 3, layer.in_features))
    assert y.shape == (2, 1, 3, layer.out_features)


@pytest.mark.parametrize("ablation", ["no-generalized", "no-specialized", "no-svd"])
def test_ablations_match_gse_forward(gse, model_dir, tmp_path_factory, tmp_path, ablation):
    adapter = tmp_path_factory.mktemp(ablation) / "adapter"
    gse.run("init", model_dir, "--out", adapter, "--ablation", ablation, "-q")
    module = MODULES[1]
    layer = gse_torch.load_layer(adapter, module).double()
    x = torch.randn(4, 3, layer.in_features, generator=torch.Generator().manual_seed(5))
    ref = golden(gse, adapter, module, x.reshape(-1, layer.in_features), tmp_path)
    y = layer(x.double()).reshape(-1, layer.out_features).detach()
    if layer.num_specialized == 0:
        assert layer.last_routing is None and ref["topk_indices"].shape == (12, 0)
        assert float(gse_torch.aux_loss(layer)) == 0.0
    else:
        assert torch.equal(layer.last_routing.topk_indices, ref["topk_indices"])
    yref = ref["y"].double()
    # f64 on both sides, each rounded once to f32 (2u|y|); 1e-12 absolute covers the
    # f64 summation differences (≈ 2⁻⁵² Σ|terms| ≈ 1e-16 here) near cancellations.
    assert ((y - yref).abs() <= 2 * U32 * yref.abs() + 1e-12).all()


def test_aux_loss_counts_each_forward_once(init_paper):
    # A VLM trained on text and image batches: the vision layers run only on image
    # steps. aux_loss of a text step must not reach back into an image step's graph
    # (freed by its backward: "Trying to backward through the graph a second time").
    a, b = (gse_torch.load_layer(init_paper, m) for m in MODULES[:2])
    gen = torch.Generator().manual_seed(0)
    x = lambda layer: torch.randn(8, layer.in_features, generator=gen)  # noqa: E731
    (a(x(a)).sum() + b(x(b)).sum() + gse_torch.aux_loss(torch.nn.ModuleList([a, b]))).backward()
    y = b(x(b))
    loss = gse_torch.aux_loss(torch.nn.ModuleList([a, b]))
    # Only b ran: its L_bal, by hand α · E · Σ f·p̄ of its latest routing.
    r = b.last_routing
    assert torch.equal(loss.detach(), 0.01 * (b.num_specialized * torch.sum(r.f * r.P)).detach())
    (y.sum() + loss).backward()
    # Counted once: a second call in the same step adds nothing.
    assert float(gse_torch.aux_loss(torch.nn.ModuleList([a, b]))) == 0.0
