"""Fused CPU kernels for NerveNet's propagation step, with their plain-PyTorch equivalents.

The default NerveNet step (one-Linear messages, mean/sum aggregation, GRU updates) spends most of
its PPO-update time not in matmuls but in chains of small elementwise ops, each a full pass over a
``(nodes, 3·64)`` tensor, and in the slices, concatenations and zero-filled scatter targets of their
backward. Two C++ kernels (``kernels.cpp``) do those parts in one pass each, forward and backward:

- :func:`gru_gates`: ``nn.GRUCell``'s gates from its two projections ``gi``, ``gh``;
- :func:`tanh_aggregate`: ``Σ_e w_e tanh(P[src_e])`` per destination node — the message
  nonlinearity and the mean/sum aggregation of every edge type, over a fixed CSR plan.

The matmuls stay with PyTorch (oneDNN), so ``train.precision=bfloat16`` still applies to them.
``tools/bench_update.py`` measures the gain.

The kernels are compiled on first use with ``torch.utils.cpp_extension`` (g++ and ninja, about
30 s once; cached in ``~/.cache/torch_extensions``), with ``-march=native`` and a build name keyed to
this CPU's instruction set. ``MTNERVE_KERNELS`` (or :func:`set_kernels`) picks the path:

- ``auto`` (default): the C++ kernels if they build, else PyTorch with one warning;
- ``cpp``: the C++ kernels, and an error if they cannot be built;
- ``torch``: plain PyTorch only.

Either path computes the same function (``tests/test_kernels.py`` compares values and gradients);
inputs that are not float32 CPU tensors (CUDA, float64 for ``gradcheck``) always take PyTorch.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import sysconfig
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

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
    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = line
                break
    except OSError:
        pass
    import platform

    return hashlib.sha1(f"{platform.machine()} {flags}".encode()).hexdigest()[:10]


def extension():
    """The compiled kernels module, or ``None`` on the PyTorch path (built on the first call)."""
    global _ext, _build_error, _mode
    mode = kernels_mode()
    if mode == "torch":
        return None
    if _ext is None and _build_error is None:
        try:
            from torch.utils.cpp_extension import load

            if shutil.which("ninja") is None:  # the pip-installed ninja of an environment that was not activated
                os.environ["PATH"] = sysconfig.get_path("scripts") + os.pathsep + os.environ.get("PATH", "")
            print("mtnerve: loading the fused CPU kernels (compiled on first use, about 30 s)...", file=sys.stderr)
            _ext = load(
                name=f"mtnerve_kernels_{_cpu_tag()}",
                sources=[str(_SOURCE)],
                # -ffast-math lets GCC call glibc's vector expf/tanhf; inf and NaN still propagate (no finite-math assumption is relied on).
                extra_cflags=["-O3", "-march=native", "-ffast-math", "-fopenmp"],
                extra_ldflags=["-fopenmp"],
                verbose=False,
            )
        except Exception as exc:  # noqa: BLE001 -- no compiler, no ninja, a failed build: all fall back
            _build_error = f"{type(exc).__name__}: {exc}"
    if _ext is None:
        if mode == "cpp":
            raise KernelBuildError(f"MTNERVE_KERNELS=cpp but the C++ kernels did not build: {_build_error}")
        warnings.warn(f"mtnerve: fused CPU kernels unavailable, using PyTorch ops ({_build_error})", stacklevel=3)
        _mode = "torch"  # a failed auto build: stop trying (and warning) for the rest of the process
    return _ext


def _fast(*tensors: Tensor) -> bool:
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors) and extension() is not None


# ---------------------------------------------------------------------- GRU gates
def gru_gates_reference(gi: Tensor, gh: Tensor, h: Tensor, b_ih: Tensor, b_hh: Tensor) -> Tensor:
    """``nn.GRUCell``'s update from its bias-free projections ``gi = m W_ihᵀ``, ``gh = h W_hhᵀ`` ``(N, 3d)``
    ([r | z | n]), the state ``h`` ``(N, d)`` and the biases ``(3d,)`` → ``(N, d)``."""
    d = h.shape[1]
    gi_rz, gi_n = (gi + b_ih).split([2 * d, d], dim=1)
    gh_rz, gh_n = (gh + b_hh).split([2 * d, d], dim=1)
    r, z = torch.sigmoid(gi_rz + gh_rz).chunk(2, dim=1)
    n = torch.tanh(torch.addcmul(gi_n, r, gh_n))
    return torch.lerp(n, h, z)  # (1 - z) n + z h


class _GRUGates(torch.autograd.Function):
    @staticmethod
    def forward(ctx, gi: Tensor, gh: Tensor, h: Tensor, b_ih: Tensor, b_hh: Tensor) -> Tensor:
        gh, h, b_hh = gh.contiguous(), h.contiguous(), b_hh.contiguous()
        out, rz, n = _ext.gru_gates_forward(gi.contiguous(), gh, h, b_ih.contiguous(), b_hh)
        ctx.save_for_backward(gh, h, rz, n, b_hh)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):
        dgi, dgh, dh = _ext.gru_gates_backward(grad.contiguous(), *ctx.saved_tensors)
        return dgi, dgh, dh, dgi.sum(0), dgh.sum(0)


def gru_gates(gi: Tensor, gh: Tensor, h: Tensor, b_ih: Tensor, b_hh: Tensor) -> Tensor:
    """:func:`gru_gates_reference`, fused in C++ where available."""
    if _fast(gi, gh, h, b_ih, b_hh):
        return _GRUGates.apply(gi, gh, h, b_ih, b_hh)
    return gru_gates_reference(gi, gh, h, b_ih, b_hh)


# ---------------------------------------------------------------------- aggregation
class AggregationPlan:
    """The fixed edges of one propagation step, for :func:`tanh_aggregate`.

    Message table ``k`` is ``(N_k, slots_k · d)``: one row of width ``d`` per (source node, edge type
    slot), flat row ``offset_k + node · slots_k + slot``; ``rows[k] = N_k · slots_k``. Edge ``e`` adds
    ``w[e] · tanh(row src[e] + bias)`` to destination ``dst[e]`` of ``n_dst`` (``src`` local to its
    table). Both CSR layouts are built once: by destination (forward) and by source row (backward)."""

    def __init__(self, rows: Sequence[int], src: Sequence[np.ndarray], dst: Sequence[np.ndarray],
                 w: Sequence[np.ndarray], n_dst: int) -> None:  # fmt: skip
        self.rows = [int(r) for r in rows]
        self.n_dst = int(n_dst)
        offsets = np.concatenate([[0], np.cumsum(self.rows)]).astype(np.int64)
        flat_src = np.concatenate([np.asarray(s, dtype=np.int64) + offsets[k] for k, s in enumerate(src)])
        flat_dst = np.concatenate([np.asarray(x, dtype=np.int64) for x in dst])
        flat_w = np.concatenate([np.asarray(x, dtype=np.float32).reshape(-1) for x in w])
        total = int(offsets[-1])
        if flat_src.size and (flat_src.min() < 0 or flat_src.max() >= total):
            raise ValueError("aggregation plan: a source row is outside the message tables")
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
        self.by_src = csr(flat_src, flat_dst, total)


def tanh_aggregate_reference(plan: AggregationPlan, sources: Sequence[Tensor], biases: Sequence[Tensor], d: int) -> Tensor:
    """``(n_dst, d)``: per destination, the weighted sum of ``tanh(row + bias)`` of its incoming message rows."""
    dtype = torch.promote_types(sources[0].dtype, torch.float32)
    out = torch.zeros(plan.n_dst, d, dtype=dtype, device=sources[0].device)
    for p, b, src, dst, w in zip(sources, biases, plan.src_local, plan.dst_local, plan.w_local):
        rows = torch.tanh(p + b).reshape(-1, d).index_select(0, src)
        out.index_add_(0, dst, rows.to(dtype) * w.to(dtype))
    return out


class _TanhAggregate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, plan: AggregationPlan, d: int, n: int, *tensors: Tensor) -> Tensor:
        tensors = [t.contiguous() for t in tensors]
        out = _ext.tanh_aggregate_forward(tensors[:n], tensors[n:], *plan.by_dst, d)
        ctx.save_for_backward(*tensors)
        ctx.plan, ctx.d, ctx.n = plan, d, n
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):
        saved, n = list(ctx.saved_tensors), ctx.n
        grads = _ext.tanh_aggregate_backward(saved[:n], saved[n:], grad.contiguous(), *ctx.plan.by_src, ctx.d)
        return (None, None, None, *grads, *(g.sum(0) for g in grads))


def tanh_aggregate(plan: AggregationPlan, sources: Sequence[Tensor], biases: Sequence[Tensor], d: int) -> Tensor:
    """:func:`tanh_aggregate_reference`, fused in C++ where available: ``sources[k]`` ``(N_k, slots_k · d)``
    (a message Linear's product without bias), ``biases[k]`` ``(slots_k · d,)`` → ``(n_dst, d)``."""
    if len(sources) != len(plan.rows) or any(s.numel() != r * d for s, r in zip(sources, plan.rows)):
        raise ValueError(
            f"tanh_aggregate: message tables of {[s.numel() // d for s in sources]} rows, the plan has {plan.rows}"
        )
    if _fast(*sources, *biases):
        return _TanhAggregate.apply(plan, d, len(sources), *sources, *biases)
    return tanh_aggregate_reference(plan, sources, biases, d)
