"""The GSE linear layer in PyTorch: what `gse forward` computes (formats/forward-io.md).

A target weight is an ``nn.Linear`` of shape ``[m, n]`` (out × in). With ``G``
generalized experts of rank ``r_g`` and ``E`` specialized experts of rank ``d``
(docs/gse-math.md), for each token ``x`` (``[n]``; any leading dimensions are
flattened like ``nn.Linear``)::

    z   = W_z x;  p = softmax(z)                     # [E], routing in float32
    Ω   = the k largest z, decreasing; ties go to the lower expert index
    w_i = exp(z_i) / Σ_{j∈Ω} exp(z_j) for i ∈ Ω, else 0
    y   = W̃0 x + (1/G) Σ_j s_j B_j (A_j x') + Σ_{i∈Ω} w_i s_i B_i (A_i x')  (+ bias)

with ``x' = dropout(x)`` (experts only; the router and the backbone see ``x``). Over
the ``T`` tokens of one forward: ``f_i = #{t : i ∈ Ω_t} / T`` (``Σ f_i = k``),
``P_i = (1/T) Σ_t p_ti`` (``Σ P_i = 1``) and ``L_bal = E · Σ_i f_i P_i``; ``f`` has no
gradient (top-k counts), ``P`` does. Both conventions (``paper``, ``reference``) run
this same formula: they differ only in the stored scales, factors and ``W̃0``
(gse-math.md, "Convention reference": no extra factor on the generalized experts).

No dense expert weight is formed: ``A`` is applied first, the scale and routing
weight are folded into the ``[T, rank]`` activations, then one matmul by the stacked
``B``. Parameters are named so that the module's state-dict keys are the adapter
file's keys after ``P.``: ``gse.generalized.lora_A`` ``[G, r_g, n]``,
``gse.generalized.lora_B`` ``[G, m, r_g]``, ``gse.specialized.lora_A`` ``[E, d, n]``,
``gse.specialized.lora_B`` ``[E, m, d]``, ``gse.router.weight`` ``[E, n]``, buffers
``gse.scaling`` ``[G+E]`` and ``gse.singular_values`` ``[r]`` (F32); ``weight`` and
``bias`` are the frozen ``W̃0`` and bias.

Dtypes: the expert matmuls run in the input's dtype (f32 or bf16; parameters are
cast per call when they are stored in another dtype). Routing (logits, softmax,
top-k, renormalization) runs in float32 (float64 for a float64 input), so the routing weights of a bf16
model still sum to 1 within float32 rounding, as routing_stats.json requires.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class Routing:
    """Routing of the latest forward of one layer (``T`` tokens)."""

    topk_indices: torch.Tensor  # [T, k] int64, decreasing probability, ties → lower index
    topk_weights: torch.Tensor  # [T, k] float32, renormalized, rows sum to 1 (detached)
    probs: torch.Tensor  # [T, E] float32 softmax (detached)
    f: torch.Tensor  # [E] float32, top-k pick frequency, sums to k (no gradient)
    P: torch.Tensor  # [E] float32, mean softmax probability, sums to 1
    l_bal: torch.Tensor  # [] float32, E · Σ f_i P_i (differentiable through P)


def route(logits: torch.Tensor, k: int):
    """Top-``k`` routing of ``logits`` ``[T, E]`` (float32).

    Returns ``(indices [T, k], renormalized weights [T, k], probs [T, E])``. The
    selection is a stable descending sort of the logits, so equal logits keep the
    lower expert index first (``torch.topk`` guarantees no order on ties).
    """
    probs = torch.softmax(logits, dim=-1)
    order = torch.sort(logits.detach(), dim=-1, descending=True, stable=True).indices
    idx = order[:, :k]
    weights = torch.softmax(torch.gather(logits, 1, idx), dim=-1)
    return idx, weights, probs


class _Experts(nn.Module):
    def __init__(self, count: int, m: int, n: int, rank: int, dtype, device):
        super().__init__()
        self.lora_A = nn.Parameter(torch.zeros(count, rank, n, dtype=dtype, device=device))
        self.lora_B = nn.Parameter(torch.zeros(count, m, rank, dtype=dtype, device=device))


class _Router(nn.Module):
    def __init__(self, count: int, n: int, dtype, device):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(count, n, dtype=dtype, device=device))


class _GSE(nn.Module):
    """The adapter part of a target: experts, router, scales (keys `P.gse.*`)."""

    def __init__(self, m, n, g, e, rg, d, rank, dtype, device):
        super().__init__()
        self.generalized = _Experts(g, m, n, rg, dtype, device)
        self.specialized = _Experts(e, m, n, d, dtype, device)
        self.router = _Router(e, n, dtype, device)
        self.register_buffer("scaling", torch.ones(g + e, dtype=torch.float32, device=device))
        self.register_buffer("singular_values", torch.zeros(rank, dtype=torch.float32, device=device))


class GSELinear(nn.Module):
    """A frozen ``W̃0`` (+ bias) with generalized and routed specialized experts.

    Build it with :meth:`from_linear` or through :func:`gse_torch.load_adapter`.
    ``last_routing`` holds the :class:`Routing` of the latest forward (``None`` when
    ``E = 0``); while ``collect_stats`` is true (default: while ``self.training``) the
    forward adds each token's renormalized weights to the routing statistics whose
    mean :meth:`routing_mean` is ``p̄_i`` of formats/routing-stats.md.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        num_generalized: int,
        num_specialized: int,
        generalized_rank: int,
        specialized_rank: int,
        top_k: int,
        rank: Optional[int] = None,
        bias: bool = False,
        dropout: float = 0.0,
        dtype=torch.float32,
        base_dtype=None,
        device=None,
    ):
        super().__init__()
        g, e = num_generalized, num_specialized
        if e > 0 and not 1 <= top_k <= e:
            raise ValueError(f"top_k {top_k} is not in 1..E = {e}")
        if e == 0 and top_k != 0:
            raise ValueError(f"top_k {top_k} must be 0 without specialized experts")
        self.in_features, self.out_features = in_features, out_features
        self.num_generalized, self.num_specialized = g, e
        self.generalized_rank, self.specialized_rank = generalized_rank, specialized_rank
        self.top_k = top_k
        if rank is None:
            rank = g * generalized_rank + e * specialized_rank
        base_dtype = base_dtype or dtype
        self.weight = nn.Parameter(
            torch.zeros(out_features, in_features, dtype=base_dtype, device=device), requires_grad=False
        )
        if bias:
            self.bias = nn.Parameter(torch.zeros(out_features, dtype=base_dtype, device=device), requires_grad=False)
        else:
            self.register_parameter("bias", None)
        self.gse = _GSE(out_features, in_features, g, e, generalized_rank, specialized_rank, rank, dtype, device)
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.collect_stats: Optional[bool] = None  # None: follow self.training
        self.last_routing: Optional[Routing] = None
        # Whether `last_routing.l_bal` is still to be counted by `aux_loss`.
        self.aux_pending = False
        self.module_path: Optional[str] = None  # P, set by the loader
        self.reset_routing_stats()

    @classmethod
    def from_linear(cls, linear: nn.Linear, **layout) -> "GSELinear":
        """A GSELinear of ``linear``'s shape holding a copy of its weight and bias."""
        layer = cls(
            linear.in_features,
            linear.out_features,
            bias=linear.bias is not None,
            base_dtype=linear.weight.dtype,
            device=linear.weight.device,
            **layout,
        )
        with torch.no_grad():
            layer.weight.copy_(linear.weight)
            if linear.bias is not None:
                layer.bias.copy_(linear.bias)
        return layer

    def __getstate__(self):
        # The latest routing holds autograd graph tensors, which neither copy nor pickle.
        state = self.__dict__.copy()
        state["last_routing"] = None
        state["aux_pending"] = False
        return state

    # ---- routing statistics -------------------------------------------------------
    def reset_routing_stats(self) -> None:
        """Forget the accumulated routing weights."""
        dev = self.weight.device
        self.stats_weight_sum = torch.zeros(self.num_specialized, dtype=torch.float64, device=dev)
        self.stats_tokens = 0

    def routing_mean(self) -> Optional[torch.Tensor]:
        """``p̄_i = (1/T) Σ_t w_i(x_t)`` over every token seen (float64 ``[E]``), or
        ``None`` before any token."""
        if self.stats_tokens == 0:
            return None
        return self.stats_weight_sum / self.stats_tokens

    # ---- forward -------------------------------------------------------------------
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        n, m = self.in_features, self.out_features
        if x.shape[-1] != n:
            raise ValueError(f"input has {x.shape[-1]} features, expected {n}")
        xt = x.reshape(-1, n)
        dt = xt.dtype
        bias = None if self.bias is None else self.bias.to(dt)
        y = F.linear(xt, self.weight.to(dt), bias)
        g, e = self.num_generalized, self.num_specialized
        gse = self.gse
        xd = self.dropout(xt)
        scale = gse.scaling
        if g > 0:
            a = gse.generalized.lora_A.to(dt)  # [G, rg, n]
            b = gse.generalized.lora_B.to(dt)  # [G, m, rg]
            u = torch.einsum("tn,grn->tgr", xd, a)
            u = u * (scale[:g] / g).to(dt)[None, :, None]
            y = y + torch.einsum("tgr,gmr->tm", u, b)
        if e > 0:
            rdt = torch.float64 if dt == torch.float64 else torch.float32
            logits = F.linear(xt.to(rdt), gse.router.weight.to(rdt))  # [T, E]
            idx, wk, probs = route(logits, self.top_k)
            tokens = xt.shape[0]
            w = torch.zeros_like(probs).scatter(1, idx, wk)  # [T, E], zero off Ω
            a = gse.specialized.lora_A.to(dt)
            b = gse.specialized.lora_B.to(dt)
            u = torch.einsum("tn,edn->ted", xd, a)
            u = u * (w * scale[g:][None, :]).to(dt)[:, :, None]
            y = y + torch.einsum("ted,emd->tm", u, b)
            if tokens > 0:
                f = torch.zeros(e, dtype=rdt, device=x.device)
                f.scatter_add_(0, idx.reshape(-1), torch.ones(idx.numel(), dtype=rdt, device=x.device))
                f = f / tokens
                p_mean = probs.mean(dim=0)
            else:
                f = torch.zeros(e, dtype=rdt, device=x.device)
                p_mean = probs.sum(dim=0)  # zeros, still attached to the graph
            l_bal = e * torch.sum(f * p_mean)
            self.last_routing = Routing(idx, wk.detach(), probs.detach(), f, p_mean, l_bal)
            self.aux_pending = True
            collect = self.training if self.collect_stats is None else self.collect_stats
            if collect and tokens > 0:
                with torch.no_grad():
                    self.stats_weight_sum = self.stats_weight_sum.to(w.device) + w.double().sum(dim=0)
                    self.stats_tokens += tokens
        return y.reshape(*lead, m)

    def expected_weight(self, routing_weights: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``W̃0 + (1/G) Σ_j s_j B_j A_j + Σ_i ω_i s_i B_i A_i`` in float64, with ``ω``
        the given weights (default: :meth:`routing_mean`, else ``1/E``): what
        ``gse merge`` folds (docs/merge.md)."""
        gse = self.gse
        g, e = self.num_generalized, self.num_specialized
        w = self.weight.double().clone()
        s = gse.scaling.double()
        for j in range(g):
            w += s[j] / g * gse.generalized.lora_B[j].double() @ gse.generalized.lora_A[j].double()
        if e > 0:
            om = routing_weights if routing_weights is not None else self.routing_mean()
            if om is None:
                om = torch.full((e,), 1.0 / e, dtype=torch.float64)
            om = om.double().to(w.device)
            for i in range(e):
                w += om[i] * s[g + i] * gse.specialized.lora_B[i].double() @ gse.specialized.lora_A[i].double()
        return w

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"G={self.num_generalized}, E={self.num_specialized}, r_g={self.generalized_rank}, "
            f"d={self.specialized_rank}, top_k={self.top_k}, bias={self.bias is not None}"
        )


def gse_layers(model: nn.Module):
    """``(name, GSELinear)`` of every GSE layer in ``model``."""
    return [(name, mod) for name, mod in model.named_modules() if isinstance(mod, GSELinear)]


def aux_loss(model: nn.Module, alpha: float = 0.01) -> torch.Tensor:
    """``α · Σ_layers L_bal`` of the layers that ran since the previous call.

    Each forward's ``L_bal`` is counted once: a layer that did not run in this step
    (the vision tower on a text-only batch of a VLM) adds nothing, rather than the
    ``L_bal`` of an earlier step whose graph a ``backward`` has already freed.

    The paper's training loss is ``L = task + α Σ_layers L_bal`` with ``α = 0.01``;
    the public code **sums** (does not average) ``L_bal`` over the adapted layers
    (docs/gse-math.md), and so does this. Layers without specialized experts or not
    yet run contribute nothing; with none at all the result is a zero tensor.
    """
    total = None
    for _, layer in gse_layers(model):
        r = layer.last_routing
        if r is None or not layer.aux_pending:
            continue
        layer.aux_pending = False
        term = r.l_bal
        total = term if total is None else total + term.to(total.device)
    if total is None:
        return torch.zeros(())
    return alpha * total


def reset_routing_stats(model: nn.Module) -> None:
    """Forget the routing statistics of every GSE layer."""
    for _, layer in gse_layers(model):
        layer.reset_routing_stats()


def collect_routing_stats(model: nn.Module, enabled: Optional[bool]) -> None:
    """Collect statistics always (``True``), never (``False``) or while training (``None``)."""
    for _, layer in gse_layers(model):
        layer.collect_stats = enabled
