"""The precision of the default graph propagation in the PPO update (``train.precision``): exact float32,
or bfloat16 matmuls, set by :func:`matmul_precision` for the update only (the process-wide
``torch.get_float32_matmul_precision()`` is never touched).

Under bfloat16 the fast backend's fused step keeps its tables in bf16 and the reference path runs under
CPU autocast; states, weights, gradients and every other matmul stay float32. It pays only on CPUs with
bf16 arithmetic of their own (:func:`bf16_native`); :func:`bf16_warning` says so elsewhere.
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
        return (
            "train.precision=bfloat16: this CPU has no bfloat16 arithmetic of its own (AMX / AVX512-BF16), "
            "so the update's bf16 matmuls run emulated and slower than float32; train.precision=float32 "
            "is faster here"
        )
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
