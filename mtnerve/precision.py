"""The precision of the graph networks' propagation in the PPO update: exact float32, or bfloat16.

``train.precision=bfloat16`` runs the message and GRU projections of the default NerveNet / TreeNet
propagation steps (one-Linear messages, mean/sum aggregation, GRU; forward and backward) in bfloat16
with float32 accumulation, on CPUs where oneDNN runs bfloat16 (:func:`bf16_units`); elsewhere it changes
nothing. It pays only where the CPU has bf16 arithmetic of its own (AMX or AVX512-BF16,
:func:`bf16_native`): an AVX-512 CPU without them (Skylake / Cascade Lake) runs the same path emulated,
and there one update epoch took 5.06 s against 2.79 s in float32 (``tools/bench_update.py``,
``bf16_update_speedup=0.55``); :func:`bf16_warning` says so at the start of such a run.
On the fused C++ step the step's tables are bf16 (:mod:`mtnerve.models.kernels`); on its PyTorch-ops
path the steps run under ``torch.autocast("cpu", torch.bfloat16)``. Node states, weights, gradients
and Adam stay float32.

Every other matmul stays exact float32: the input, output and value networks, the other network
variants (attention, max aggregation, MLP messages or updates) and the MLP baselines, whose products
are small. Through oneDNN's bf16 path (what ``torch.set_float32_matmul_precision
("medium")`` selects, and an earlier ``train.precision`` used for every matmul) a ``(64, 64) @ (64, 64)``
product took 22 µs on the 2-core AMX dev CPU against 9 µs in float32 MKL, and a ``(64, 17) @ (17, 64)``
22 against 3 µs (``tools/bench_update.py``'s product lines). The rollout stays exact too: its matmuls are tiny (one graph per env).

The setting is this module's own flag, set by :func:`matmul_precision` for the update only; the
process-wide ``torch.get_float32_matmul_precision()`` is never touched.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path

import torch

PRECISIONS = ("float32", "bfloat16")
_BF16_UNITS: bool | None = None
_bf16 = False  # inside matmul_precision("bfloat16")


def bf16_units() -> bool:
    """Whether oneDNN runs bfloat16 matmuls natively on this CPU (AMX / AVX512-BF16); checked once."""
    global _BF16_UNITS
    if _BF16_UNITS is None:
        try:
            _BF16_UNITS = bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            _BF16_UNITS = False
    return _BF16_UNITS


@cache
def cpu_flags_line() -> str:
    """The first line of ``/proc/cpuinfo`` listing the CPU's instruction-set flags (``flags`` on x86,
    ``Features`` on Arm), or ``""`` where it cannot be read. Read once per process."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return ""


def bf16_native() -> bool:
    """Whether the CPU has bfloat16 arithmetic of its own (AMX-BF16 or AVX512-BF16, from Linux's CPU flags;
    ``False`` where they cannot be read). oneDNN also runs bf16 on plain AVX-512, emulated and slower."""
    return bool({"amx_bf16", "avx512_bf16"} & set(cpu_flags_line().split()))


def bf16_warning(precision: str) -> str | None:
    """A warning for a run asking for ``precision`` where it cannot pay (``None`` where it can)."""
    if precision != "bfloat16":
        return None
    if not bf16_units():
        return "train.precision=bfloat16: this CPU cannot run bfloat16 matmuls; the run is exact float32"
    if not bf16_native():
        return ("train.precision=bfloat16: this CPU has no bfloat16 arithmetic of its own (AMX / AVX512-BF16), "
                "so the update's bf16 matmuls run emulated and slower than float32; train.precision=float32 "
                "is faster here")
    return None


def bf16_active() -> bool:
    """Whether the propagation runs in bfloat16 right now: inside ``matmul_precision("bfloat16")`` on a
    CPU with bf16 units."""
    return _bf16 and bf16_units()


def propagation_autocast() -> torch.autocast:
    """The autocast context of the propagation's PyTorch-ops path: bfloat16 matmuls while
    :func:`bf16_active`, else disabled (exact float32)."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16_active())


@contextmanager
def matmul_precision(precision: str) -> Iterator[None]:
    """Within the block, the propagation runs at ``precision`` ("float32" or "bfloat16"); the previous
    setting comes back afterwards, also on an exception."""
    global _bf16
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    before = _bf16
    _bf16 = precision == "bfloat16"
    try:
        yield
    finally:
        _bf16 = before
