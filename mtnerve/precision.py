"""The precision of float32 matmuls in the PPO update: exact float32, or bfloat16 inside the matmul.

``train.precision=bfloat16`` runs every float32 matmul of the PPO update (forward and backward, every
model) through oneDNN with bfloat16 inputs and float32 accumulation:
``torch.set_float32_matmul_precision("medium")``, the CPU counterpart of TF32 on NVIDIA GPUs. Tensors,
weights, gradients and Adam stay float32 and no cast is ever written out; oneDNN converts the operands
while it packs them, which is why this beats casting around each matmul by hand. On the 2-core AMX dev
CPU a ``(2304, 64) @ (64, 192)`` linear took 255 instead of 480 µs and an epoch of NerveNet PPO updates
15% less time (hand-written casts had saved 5%). The rollout stays exact: its matmuls are tiny (one
graph per env) and were 55% *slower* in bf16, the packing costing more than it saves. On CPUs without
bfloat16 units PyTorch keeps float32.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

PRECISIONS = {"float32": "highest", "bfloat16": "medium"}
_BF16_UNITS: bool | None = None


def bf16_units() -> bool:
    """Whether oneDNN runs bfloat16 matmuls natively on this CPU (AMX / AVX512-BF16); checked once."""
    global _BF16_UNITS
    if _BF16_UNITS is None:
        try:
            _BF16_UNITS = bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            _BF16_UNITS = False
    return _BF16_UNITS


def bf16_active() -> bool:
    """Whether float32 matmuls run in bfloat16 right now: inside ``matmul_precision("bfloat16")`` (or any
    setting of float32 matmul precision "medium") on a CPU with bf16 units."""
    return torch.get_float32_matmul_precision() == PRECISIONS["bfloat16"] and bf16_units()


@contextmanager
def matmul_precision(precision: str) -> Iterator[None]:
    """Within the block, float32 matmuls run at ``precision`` ("float32" or "bfloat16"); the previous
    process-wide ``torch.get_float32_matmul_precision()`` comes back afterwards, also on an exception."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {tuple(PRECISIONS)}, got {precision!r}")
    before = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision(PRECISIONS[precision])
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(before)
