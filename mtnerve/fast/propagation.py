"""NerveNet's default propagation step as fused C++ CPU kernels under a hand-written backward.

A caller asks :func:`supports` (the network variant, its tensors) and runs :func:`step`, or else its own
reference; the reference of this step is the graph network's generic path (``mtnerve/models/nervenet.py``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from mtnerve.fast import build
from mtnerve.precision import bf16_active


@dataclass(frozen=True)
class Variant:
    """A propagation step's kind, in the graph network's config terms (``ModelConfig``'s options)."""

    message: str
    message_layers: tuple[int, ...]
    aggregation: str
    update: str


# The variants the fused step computes, listed one by one: one Linear + tanh per source type for all its
# edge types, the mean or sum of each edge type's messages (the plan's edge weights), a GRU update. Any
# other variant (max aggregation, attention, MLP messages or updates, an option added later) is not here
# and runs the caller's reference.
SUPPORTED: frozenset[Variant] = frozenset({Variant("mlp", (), "mean", "gru"), Variant("mlp", (), "sum", "gru")})


def supports(variant: Variant, tensors: Iterable[Tensor]) -> bool:
    """Whether :func:`step` computes ``variant`` on these tensors (the step's states and weights): a
    listed variant, float32 CPU tensors (not CUDA, not float64) and the C++ kernels in use."""
    return variant in SUPPORTED and build.runs_on(*tensors)


def table_dtype() -> torch.dtype:
    """The dtype of the step's tables: bfloat16 while the propagation runs in bf16
    (:func:`mtnerve.precision.bf16_active`: ``train.precision=bfloat16`` in the PPO update, on a CPU with
    bf16 units), else float32. States, biases, parameters and the kernels' arithmetic stay float32."""
    return torch.bfloat16 if bf16_active() else torch.float32


class AggregationPlan:
    """The fixed edges of one propagation step: which message rows each destination sums.

    Message table ``k`` holds ``N_k · slots_k`` rows of width ``d`` (one per source node and edge-type
    slot; local row ``node · slots_k + slot``). Edge ``e`` adds ``w[e] · tanh(row src[e] + bias)`` to
    destination ``dst[e]`` of ``n_dst`` (``src`` local to its table). Both CSR layouts are built once:
    by destination (forward) and by source row (backward), so the kernels need no atomics."""

    def __init__(self, rows: Sequence[int], src: Sequence[np.ndarray], dst: Sequence[np.ndarray],
                 w: Sequence[np.ndarray], n_dst: int) -> None:  # fmt: skip
        if not rows:
            raise ValueError("aggregation plan: no message tables")
        self.rows = [int(r) for r in rows]
        self.n_dst = int(n_dst)
        offsets = np.concatenate([[0], np.cumsum(self.rows)]).astype(np.int64)
        flat_src = np.concatenate([np.asarray(s, dtype=np.int64) + offsets[k] for k, s in enumerate(src)])
        flat_dst = np.concatenate([np.asarray(x, dtype=np.int64) for x in dst])
        flat_w = np.concatenate([np.asarray(x, dtype=np.float32).reshape(-1) for x in w])
        if any(np.asarray(s).size and (np.min(s) < 0 or np.max(s) >= r) for s, r in zip(src, self.rows)):
            raise ValueError("aggregation plan: a source row is outside its message table")
        if flat_dst.size and (flat_dst.min() < 0 or flat_dst.max() >= self.n_dst):
            raise ValueError("aggregation plan: a destination is outside the output")

        def csr(keys: np.ndarray, values: np.ndarray, n: int) -> tuple[Tensor, Tensor, Tensor]:
            order = np.argsort(keys, kind="stable")
            indptr = np.concatenate([[0], np.cumsum(np.bincount(keys, minlength=n))]).astype(np.int64)
            return (
                torch.from_numpy(indptr),
                torch.from_numpy(values[order].copy()),
                torch.from_numpy(flat_w[order].copy()),
            )

        self.by_dst = csr(flat_dst, flat_src, self.n_dst)
        self.by_src = csr(flat_src, flat_dst, int(offsets[-1]))


@dataclass(frozen=True)
class StepSpec:
    """What one propagation step reads and writes, fixed for a network and a batch structure.

    ``in_types``: the node types whose states the step reads; ``sources``: those whose messages it
    aggregates (the order of ``aggregation``'s tables); ``dst_types``: those it updates, stacked in
    that order into the aggregation's output (``sizes`` rows each). ``slots[t]``: message edge types
    of ``t`` (0 without a message Linear); ``has_update[t]``: whether ``t`` has a GRU."""

    in_types: tuple[str, ...]
    sources: tuple[str, ...]
    dst_types: tuple[str, ...]
    sizes: tuple[int, ...]
    slots: dict[str, int]
    has_update: dict[str, bool]
    aggregation: AggregationPlan

    @cached_property
    def layout(self) -> tuple[list[int], list[int], list[int], list[int]]:
        """The C++ step's view: the ``in_types`` index of each source and of each destination type, and
        per input type its slot count and whether it has a GRU."""
        idx = {t: i for i, t in enumerate(self.in_types)}
        return (
            [idx[t] for t in self.sources],
            [idx[t] for t in self.dst_types],
            [self.slots[t] for t in self.in_types],
            [int(self.has_update[t]) for t in self.in_types],
        )


# type → the weights it has, of {"w_msg", "b_msg", "w_ih", "b_ih", "w_hh", "b_hh"}, and "w_proj" (add_projections)
Weights = dict[str, dict[str, Tensor]]


def add_projections(weights: Weights) -> Weights:
    """Add each type's stacked projection weight ``w_proj = [W_msg; W_hh]`` (the parts it has), which
    the step multiplies in one matmul. Built once per forward: every propagation step shares it."""
    for w in weights.values():
        parts = [w[k] for k in ("w_msg", "w_hh") if k in w]
        w["w_proj"] = parts[0] if len(parts) == 1 else torch.cat(parts)
    return weights


def step_tensors(spec: StepSpec, h: dict[str, Tensor], weights: Weights) -> list[Tensor]:
    """The tensors :func:`step` reads, in its order: states of ``in_types``, their stacked projections,
    the sources' message biases, and ``W_ih, b_ih, b_hh`` per destination type."""
    return [
        *(h[t] for t in spec.in_types),
        *(weights[t]["w_proj"] for t in spec.in_types),
        *(weights[t]["b_msg"] for t in spec.sources),
        *(weights[u][k] for u in spec.dst_types for k in ("w_ih", "b_ih", "b_hh")),
    ]


def step(spec: StepSpec, h: dict[str, Tensor], weights: Weights, d: int) -> dict[str, Tensor]:
    """One step of the default NerveNet network (tanh message Linear per source type, mean/sum aggregation
    over the plan's edges, GRU update per destination type) on the C++ kernels: ``h`` ``{type: (N_t, d)}``
    → ``{type: (N_t, d)}`` for ``spec.dst_types``. One matmul per type computes its message and ``W_hh``
    projections together; the kernels do the rest, under a hand-written backward (:class:`_Step`).
    ``weights`` must hold the stacked projections (:func:`add_projections`); the caller has checked
    :func:`supports`."""
    if build.extension() is None:
        raise RuntimeError("fast.propagation.step: the C++ kernels are not in use (ask fast.propagation.supports)")
    out = _Step.apply(spec, d, *step_tensors(spec, h, weights))
    return dict(zip(spec.dst_types, out))


class _Step(torch.autograd.Function):
    """:func:`step`. The step's orchestration (casts, projections, kernels, weight gradients) is one C++
    call each way (``step_forward`` / ``step_backward`` in ``propagation.cpp``)."""

    @staticmethod
    @torch.amp.custom_fwd(device_type="cpu", cast_inputs=torch.float32)  # float32 inside an outer autocast
    def forward(ctx, spec: StepSpec, d: int, *tensors: Tensor):
        n_in, n_src, n_dst = len(spec.in_types), len(spec.sources), len(spec.dst_types)
        h = tensors[:n_in]
        stacked = tensors[n_in : 2 * n_in]
        b_msg = tensors[2 * n_in : 2 * n_in + n_src]
        per_dst = tensors[2 * n_in + n_src :]
        src_of, dst_of, slots, _ = spec.layout
        agg = spec.aggregation
        ext = ctx.ext = build.extension()  # the backward runs on the module the forward ran on
        res = ext.step_forward(
            h, stacked, b_msg, per_dst[0::3], per_dst[1::3], per_dst[2::3], src_of, dst_of, slots, list(spec.sizes),
            *agg.by_dst, agg.by_src[0], d, table_dtype() == torch.bfloat16,
        )  # fmt: skip
        # [h' per destination | h, hx, W per input type | W_ih per destination | G per input type | m | gates]
        ctx.save_for_backward(*res[n_dst:], *b_msg, *per_dst[2::3])
        ctx.spec, ctx.d = spec, d
        return tuple(res[:n_dst])

    @staticmethod
    @torch.amp.custom_bwd(device_type="cpu")
    @once_differentiable
    def backward(ctx, *grads: Tensor):
        spec, d = ctx.spec, ctx.d
        n_in, n_src, n_dst = len(spec.in_types), len(spec.sources), len(spec.dst_types)
        saved = ctx.saved_tensors
        h, hx, W = saved[:n_in], saved[n_in : 2 * n_in], saved[2 * n_in : 3 * n_in]
        w_ih, G = saved[3 * n_in : 3 * n_in + n_dst], saved[3 * n_in + n_dst : 4 * n_in + n_dst]
        m_all, rest = saved[4 * n_in + n_dst], saved[4 * n_in + n_dst + 1 :]
        gates, b_msg, b_hh = rest[: 2 * n_dst], rest[2 * n_dst : 2 * n_dst + n_src], rest[2 * n_dst + n_src :]
        idx = {t: i for i, t in enumerate(spec.in_types)}
        grads = [g if g is not None else torch.zeros_like(h[idx[u]]) for g, u in zip(grads, spec.dst_types)]
        src_of, dst_of, slots, has_update = spec.layout
        out = ctx.ext.step_backward(
            grads, h, hx, W, w_ih, list(G), m_all, gates, b_msg, b_hh, src_of, dst_of, slots, has_update,
            list(spec.sizes), *spec.aggregation.by_src, d,
        )  # fmt: skip
        return (None, None, *out)
