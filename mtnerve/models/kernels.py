"""NerveNet's default propagation step, fused in C++ for the CPU, with its plain-PyTorch equivalent.

The default step (one-Linear tanh messages, mean/sum aggregation, GRU updates) spent most of its
PPO-update time not in matmuls but in chains of small elementwise ops, each a full pass over a
``(nodes, 3·64)`` tensor, and in the slices, concatenations and zero-filled scatter targets of their
backward. :func:`propagation_step` runs a step as one matmul per node type for its message and
``W_hh`` projections together, one per updated type for ``W_ih``, and two C++ kernels
(``kernels.cpp``), each one pass forward and one backward, under a hand-written backward:

- the message bias, tanh and the mean/sum aggregation of every edge type over a fixed CSR plan
  (:class:`AggregationPlan`, both directions, so no atomics and no scatter target);
- ``nn.GRUCell``'s gates and biases, writing their gradients straight into the projection's.

The projections stay with PyTorch (oneDNN). Under ``train.precision=bfloat16`` (on a CPU with bf16
units; :func:`table_dtype`, :mod:`mtnerve.precision`) the step's tables (the projections, ``gi``, the
saved gates, the aggregated messages and all their gradients) are stored in bfloat16, so the matmuls
read and write bf16 (on AMX units) and the kernels move half the bytes. The kernels compute in
float32; node states, biases, bias gradients and the parameters stay float32. The weight-gradient
products ``dGᵀ h`` and ``dgiᵀ m`` run on MKL's bf16 GEMM with float32 output where PyTorch carries it
(``weight_grad`` in ``kernels.cpp``: oneDNN had to transpose ``dG`` first, which made them the slowest
matmuls of the step). ``tools/bench_update.py`` measures both precisions.

The kernels are compiled on first use with ``torch.utils.cpp_extension`` (g++ and ninja, about
30 s once; cached in ``~/.cache/torch_extensions``), with ``-march=native`` and a build name keyed to
this CPU's instruction set. ``MTNERVE_KERNELS`` (or :func:`set_kernels`) picks the path:

- ``auto`` (default): the C++ kernels if they build, else PyTorch with one warning;
- ``cpp``: the C++ kernels, and an error if they cannot be built;
- ``torch``: plain PyTorch only.

Either path computes the same function (``tests/test_kernels.py`` compares values and gradients);
inputs that are not float32 CPU tensors (CUDA, float64 for ``gradcheck``) always take PyTorch.

The same extension carries two pieces of the PPO update that were mostly per-op overhead: the
PPO loss after the policy's forward, with its gradient (:func:`ppo_loss_fused`), and gradient
clipping with the Adam step on PyTorch's own optimizer state (:func:`clip_adam_step`); both fall
back to PyTorch the same way, and ``tests/test_ppo.py`` holds them to it.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import sysconfig
import threading
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from mtnerve.precision import bf16_active, cpu_flags_line, propagation_autocast

MODES = ("auto", "cpp", "torch")
_SOURCE = Path(__file__).with_name("kernels.cpp")
_mode = os.environ.get("MTNERVE_KERNELS", "auto")
_ext = None
_build_error: str | None = None


class KernelBuildError(RuntimeError):
    """``MTNERVE_KERNELS=cpp`` and the C++ kernels could not be compiled or loaded."""


def set_kernels(mode: str) -> None:
    """Choose ``"auto"``, ``"cpp"`` or ``"torch"`` (see the module docstring)."""
    global _mode
    if mode not in MODES:
        raise ValueError(f"kernels must be one of {MODES}, got {mode!r}")
    _mode = mode


def kernels_mode() -> str:
    if _mode not in MODES:
        raise ValueError(f"MTNERVE_KERNELS must be one of {MODES}, got {_mode!r}")
    return _mode


def _cpu_tag() -> str:
    """A short hash of this CPU's instruction-set flags: a ``-march=native`` build is only reused on a like CPU."""
    import platform

    return hashlib.sha1(f"{platform.machine()} {cpu_flags_line()}".encode()).hexdigest()[:10]


def extension():
    """The compiled kernels module, or ``None`` on the PyTorch path (built on the first call)."""
    global _ext, _build_error, _mode
    mode = kernels_mode()
    if mode == "torch":
        return None
    if _ext is None and _build_error is None:
        try:
            if shutil.which("ninja") is None:  # the pip-installed ninja of an environment that was not activated
                os.environ["PATH"] = sysconfig.get_path("scripts") + os.pathsep + os.environ.get("PATH", "")
            # Said only when loading takes long, i.e. it compiles (a cached build loads in about a second).
            notice = threading.Timer(
                3.0, print, ["mtnerve: compiling the fused CPU kernels (first use on this CPU, about 30 s)..."],
                {"file": sys.stderr, "flush": True},
            )  # fmt: skip
            notice.start()
            try:
                _ext = _load_kernels()
            finally:
                notice.cancel()
        except Exception as exc:  # noqa: BLE001 -- no compiler, no ninja, a failed build: all fall back
            _build_error = f"{type(exc).__name__}: {exc}"
    if _ext is None:
        if mode == "cpp":
            raise KernelBuildError(f"MTNERVE_KERNELS=cpp but the C++ kernels did not build: {_build_error}")
        warnings.warn(
            f"mtnerve: fused CPU kernels unavailable, using PyTorch ops, the same math, slower ({_build_error}); "
            "MTNERVE_KERNELS=torch skips the build",
            stacklevel=2,
        )
        _mode = "torch"  # a failed auto build: stop trying (and warning) for the rest of the process
    return _ext


def _load_kernels():
    """Build (or load the cached build of) ``kernels.cpp`` with ``torch.utils.cpp_extension.load``."""
    from torch.utils.cpp_extension import load

    return load(
        name=f"mtnerve_kernels_{_cpu_tag()}",
        sources=[str(_SOURCE)],
        # -ffast-math lets GCC call glibc's vector expf/tanhf. The kernels test no value for NaN or inf,
        # so a non-finite input still gives a non-finite output (tests/test_kernels.py checks it).
        # -mprefer-vector-width=512: on AVX-512 CPUs GCC otherwise vectorizes 8 wide and calls glibc's
        # AVX2 tanhf/expf, which took 2.3 / 1.3 ns per value against 0.7 / 0.7 at 16 wide on a Cascade
        # Lake-class CPU; the GRU forward kernel ran 25-35% faster and a float32 minibatch 72.1 → 68.7 ms
        # (ad hoc A/B of the two builds in one process). Without AVX-512 the flag changes nothing.
        extra_cflags=["-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp"],
        extra_ldflags=["-fopenmp"],
        verbose=False,
    )


def _fast(*tensors: Tensor) -> bool:
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors) and extension() is not None


def table_dtype() -> torch.dtype:
    """The dtype of the C++ path's tables: bfloat16 while the propagation runs in bf16
    (:func:`mtnerve.precision.bf16_active`: ``train.precision=bfloat16`` in the PPO update, on a CPU
    with bf16 units), else float32. See the module docstring."""
    return torch.bfloat16 if bf16_active() else torch.float32


# ---------------------------------------------------------------------- the PyTorch path
def gru_gates_reference(gi: Tensor, gh: Tensor, h: Tensor, b_ih: Tensor, b_hh: Tensor) -> Tensor:
    """``nn.GRUCell``'s update from its bias-free projections ``gi = m W_ihᵀ``, ``gh = h W_hhᵀ`` ``(N, 3d)``
    ([r | z | n]), the state ``h`` ``(N, d)`` and the biases ``(3d,)`` → ``(N, d)``."""
    d = h.shape[1]
    gi_rz, gi_n = (gi + b_ih).split([2 * d, d], dim=1)
    gh_rz, gh_n = (gh + b_hh).split([2 * d, d], dim=1)
    r, z = torch.sigmoid(gi_rz + gh_rz).chunk(2, dim=1)
    n = torch.tanh(torch.addcmul(gi_n, r, gh_n))
    return torch.lerp(n, h, z)  # (1 - z) n + z h


class AggregationPlan:
    """The fixed edges of one propagation step: which message rows each destination sums.

    Message table ``k`` holds ``N_k · slots_k`` rows of width ``d`` (one per source node and edge-type
    slot; local row ``node · slots_k + slot``). Edge ``e`` adds ``w[e] · tanh(row src[e] + bias)`` to
    destination ``dst[e]`` of ``n_dst`` (``src`` local to its table). Both CSR layouts are built once:
    by destination (forward) and by source row (backward)."""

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
        self.src_local = [torch.from_numpy(np.asarray(s, dtype=np.int64)) for s in src]  # for the PyTorch path
        self.dst_local = [torch.from_numpy(np.asarray(x, dtype=np.int64)) for x in dst]
        self.w_local = [torch.from_numpy(np.asarray(x, dtype=np.float32).reshape(-1, 1)) for x in w]

        def csr(keys: np.ndarray, values: np.ndarray, n: int) -> tuple[Tensor, Tensor, Tensor]:
            order = np.argsort(keys, kind="stable")
            indptr = np.concatenate([[0], np.cumsum(np.bincount(keys, minlength=n))]).astype(np.int64)
            return torch.from_numpy(indptr), torch.from_numpy(values[order].copy()), torch.from_numpy(flat_w[order].copy())

        self.by_dst = csr(flat_dst, flat_src, self.n_dst)
        self.by_src = csr(flat_src, flat_dst, int(offsets[-1]))


def tanh_aggregate_reference(plan: AggregationPlan, tables: Sequence[Tensor], biases: Sequence[Tensor], d: int) -> Tensor:
    """``(n_dst, d)``: per destination, the weighted sum of ``tanh(row + bias)`` of its incoming message rows;
    ``tables[k]`` ``(N_k, slots_k · d)`` (a message Linear's product without bias), ``biases[k]`` ``(slots_k · d,)``."""
    if len(tables) != len(plan.rows) or any(t.numel() != r * d for t, r in zip(tables, plan.rows)):
        raise ValueError(f"message tables of {[t.numel() // d for t in tables]} rows, the plan has {plan.rows}")
    dtype = torch.promote_types(tables[0].dtype, torch.float32)
    out = torch.zeros(plan.n_dst, d, dtype=dtype, device=tables[0].device)
    for p, b, src, dst, w in zip(tables, biases, plan.src_local, plan.dst_local, plan.w_local):
        rows = torch.tanh(p + b).reshape(-1, d).index_select(0, src)
        out.index_add_(0, dst, rows.to(dtype) * w.to(dtype))
    return out


# ---------------------------------------------------------------------- one propagation step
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
    the C++ path multiplies in one matmul. Built once per forward: every propagation step shares it."""
    for w in weights.values():
        parts = [w[k] for k in ("w_msg", "w_hh") if k in w]
        w["w_proj"] = parts[0] if len(parts) == 1 else torch.cat(parts)
    return weights


def propagation_step(spec: StepSpec, h: dict[str, Tensor], weights: Weights, d: int) -> dict[str, Tensor]:
    """One step of the default NerveNet network: tanh message Linear per source type, mean/sum
    aggregation of every edge type (the plan's weights), GRU update per destination type.

    h ``{type: (N_t, d)}`` → ``{type: (N_t, d)}`` for ``spec.dst_types``. On the C++ path one matmul
    per type computes the message and ``W_hh`` projections together, the kernels do the rest, and the
    backward is written by hand (:class:`_Step`); the PyTorch path is the same math in plain ops.
    ``weights`` must hold the stacked projections (:func:`add_projections`)."""
    tensors = [h[t] for t in spec.in_types]
    stacked = [weights[t]["w_proj"] for t in spec.in_types]
    per_source = [weights[t]["b_msg"] for t in spec.sources]
    per_dst = [weights[u][k] for u in spec.dst_types for k in ("w_ih", "b_ih", "b_hh")]
    if _fast(*tensors, *stacked, *per_source, *per_dst):
        out = _Step.apply(spec, d, *tensors, *stacked, *per_source, *per_dst)
        return dict(zip(spec.dst_types, out))
    with propagation_autocast():  # train.precision=bfloat16: this path's matmuls in bf16 (the C++ path: its tables)
        return _step_reference(spec, h, weights, d)


def _step_reference(spec: StepSpec, h: dict[str, Tensor], weights: Weights, d: int) -> dict[str, Tensor]:
    def product(x: Tensor, w: Tensor) -> Tensor:  # float32 even under an outer autocast
        return torch.nn.functional.linear(x, w).float()

    tables = [product(h[t], weights[t]["w_msg"]) for t in spec.sources]
    agg = tanh_aggregate_reference(spec.aggregation, tables, [weights[t]["b_msg"] for t in spec.sources], d)
    m = dict(zip(spec.dst_types, agg.split(list(spec.sizes))))
    out = {}
    for u in spec.dst_types:
        w = weights[u]
        out[u] = gru_gates_reference(product(m[u], w["w_ih"]), product(h[u], w["w_hh"]), h[u], w["b_ih"], w["b_hh"])
    return out


class _Step(torch.autograd.Function):
    """:func:`propagation_step` on the C++ path. Inputs: the states of ``in_types``, each type's stacked
    projection weight ``[W_msg; W_hh]`` (the parts it has), the sources' message biases, and per
    destination type ``W_ih, b_ih, b_hh``. The step's orchestration (casts, projections, kernels,
    weight gradients) is one C++ call each way (``step_forward`` / ``step_backward`` in ``kernels.cpp``):
    about twenty PyTorch calls from Python per direction were a fixed cost of the step."""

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
        res = _ext.step_forward(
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
        out = _ext.step_backward(
            grads, h, hx, W, w_ih, list(G), m_all, gates, b_msg, b_hh, src_of, dst_of, slots, has_update,
            list(spec.sizes), *spec.aggregation.by_src, d,
        )  # fmt: skip
        return (None, None, *out)


# ---------------------------------------------------------------------- the PPO loss
def ppo_loss_fused(
    means: Sequence[Tensor], log_stds: Sequence[Tensor], values: Sequence[Tensor], actions: Sequence[Tensor],
    old_logp: Tensor, advantages: Tensor, returns: Tensor, old_values: Tensor, group_w: Sequence[float],
    clip: float, vf_coef: float, ent_coef: float, clip_value: bool, norm_adv: bool,
) -> tuple[Tensor, dict[str, Tensor]] | None:  # fmt: skip
    """:func:`mtnerve.ppo.ppo.ppo_loss` after the policy's forward, in one C++ call each way
    (``ppo_loss_forward`` / ``ppo_loss_backward`` in ``kernels.cpp``): the loss and its parts from the
    groups' means ``(k_g, A_g)``, log stds ``(A_g,)``, values ``(k_g,)`` and actions, the samples'
    old log-probs, advantages, returns and old values ``(B,)`` in group order, and a sample weight
    per group. None where the C++ kernels are not in use (or an input is not a float32 CPU tensor):
    the caller computes it in PyTorch ops, the same function (``tests/test_ppo.py`` compares both)."""
    tensors = [*means, *log_stds, *values]
    if not _fast(*tensors, *actions, old_logp, advantages, returns, old_values):
        return None
    cfg = (float(clip), float(vf_coef), float(ent_coef), bool(clip_value), bool(norm_adv))
    loss, *parts = _PPOLoss.apply(cfg, [float(w) for w in group_w], list(actions), old_logp, advantages, returns,
                                  old_values, len(means), *tensors)  # fmt: skip
    return loss, dict(zip(("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac"), parts))


class _PPOLoss(torch.autograd.Function):
    """:func:`ppo_loss_fused`. Differentiable inputs: every group's mean, then log std, then value."""

    @staticmethod
    def forward(ctx, cfg, group_w, actions, old_logp, adv, returns, old_values, groups: int, *tensors: Tensor):
        means, log_stds, values = tensors[:groups], tensors[groups : 2 * groups], tensors[2 * groups :]
        clip, vf_coef, ent_coef, clip_value, norm_adv = cfg
        out = _ext.ppo_loss_forward(list(means), list(log_stds), list(values), actions, old_logp, adv, returns,
                                    old_values, group_w, clip, vf_coef, ent_coef, clip_value, norm_adv)  # fmt: skip
        ctx.save_for_backward(out[-1], *means, *log_stds)
        ctx.actions, ctx.group_w, ctx.ent_coef, ctx.groups = actions, group_w, ent_coef, groups
        ctx.mark_non_differentiable(*out[1:-1])
        return tuple(out[:-1])

    @staticmethod
    @once_differentiable
    def backward(ctx, grad, *_parts):
        saved, *rest = ctx.saved_tensors
        groups = ctx.groups
        means, log_stds = rest[:groups], rest[groups:]
        grads = _ext.ppo_loss_backward(grad, list(means), list(log_stds), ctx.actions, saved, ctx.group_w, ctx.ent_coef)
        return (None,) * 8 + tuple(grads)


# ---------------------------------------------------------------------- gradient clipping and Adam
def clip_adam_step(optimizer: torch.optim.Adam, max_norm: float) -> float | None:
    """``torch.nn.utils.clip_grad_norm_(params, max_norm)`` then ``optimizer.step()``, in one C++ call
    (``clip_adam_step`` in ``kernels.cpp``) on the optimizer's own state, which stays where PyTorch
    keeps it (checkpoints and resume see no difference). Returns the gradient norm before clipping;
    where it is not finite nothing changes (the caller stops the run). Returns None, having done
    nothing, where this path does not apply: no C++ kernels, a parameter that is not a float32 CPU
    tensor, Adam options it does not implement (weight decay, amsgrad, maximize, several groups, a
    tensor lr), or state not yet created (the first step goes through PyTorch and creates it)."""
    if len(optimizer.param_groups) != 1:
        return None
    group = optimizer.param_groups[0]
    if group["weight_decay"] or group["amsgrad"] or group["maximize"] or isinstance(group["lr"], Tensor):
        return None
    params, grads, avgs, sqs, steps = [], [], [], [], []
    for p in group["params"]:
        if p.grad is None:
            continue
        state = optimizer.state.get(p)
        if not state:
            return None
        params.append(p)
        grads.append(p.grad)
        avgs.append(state["exp_avg"])
        sqs.append(state["exp_avg_sq"])
        steps.append(state["step"])
    if not params or not _fast(*params, *grads, *avgs, *sqs, *steps) or any(g.is_sparse for g in grads):
        return None
    beta1, beta2 = group["betas"]
    with torch.no_grad():
        return _ext.clip_adam_step(params, grads, avgs, sqs, steps, float(max_norm), float(group["lr"]),
                                   float(beta1), float(beta2), float(group["eps"]))  # fmt: skip
