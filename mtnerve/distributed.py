"""Data-parallel runs on torch.distributed: the process group of a ``torchrun`` launch, and the few
collectives the training loop needs (gloo on CPUs, NCCL on GPUs), behind one :class:`Comm`.

A plain ``mtnerve train`` is one process: :data:`SINGLE`, whose collectives return their input.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor

from mtnerve.config import ConfigError

# A collective that waits longer than this raises on every rank still in it (a hung peer, a lost
# node). A rank that dies is noticed much sooner: torchrun stops the others within its monitor
# interval (0.1 s), and gloo fails a collective whose peer closed its connection.
TIMEOUT = timedelta(minutes=10)


@dataclass(frozen=True)
class Comm:
    """This process's place in the run: ``rank`` of ``world`` processes; collectives go through
    ``device`` (the CPU for gloo, this rank's GPU for NCCL) and hand back tensors where they came from."""

    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        """Rank 0, the one process that writes metrics, progress and checkpoints."""
        return self.rank == 0

    def sum(self, x: Tensor) -> Tensor:
        """``x`` summed over the ranks (a new tensor of ``x``'s shape, dtype and device, the same on every rank)."""
        if self.world == 1:
            return x.clone()
        y = x.to(self.device, copy=True)
        dist.all_reduce(y, op=dist.ReduceOp.SUM)
        return y.to(x.device)

    def gather(self, x: Tensor) -> list[Tensor]:
        """Every rank's ``x`` (the same shape on every rank), in rank order."""
        if self.world == 1:
            return [x]
        y = x.to(self.device)
        out = [torch.empty_like(y) for _ in range(self.world)]
        dist.all_gather(out, y.contiguous())
        return [t.to(x.device) for t in out]

    def gather_objects(self, obj: Any) -> list[Any]:
        """Every rank's ``obj`` (picklable; tensors come back on the CPU), in rank order."""
        if self.world == 1:
            return [obj]
        out: list[Any] = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def broadcast(self, x: Tensor, src: int = 0) -> Tensor:
        """Rank ``src``'s ``x`` on every rank (a new tensor on ``x``'s device)."""
        if self.world == 1:
            return x.clone()
        y = x.to(self.device, copy=True)
        dist.broadcast(y, src)
        return y.to(x.device)

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()


SINGLE = Comm()


def launched_world() -> int:
    """The number of processes torchrun started for this run (``WORLD_SIZE``; 1 without torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def local_rank() -> int:
    """This process's index among the run's processes on its machine (``LOCAL_RANK``; 0 without torchrun)."""
    return int(os.environ.get("LOCAL_RANK", "0"))


def start(device: torch.device) -> Comm:
    """Join the process group of a torchrun launch (``env://``: torchrun's ``RANK``, ``WORLD_SIZE``,
    ``MASTER_ADDR``, ``MASTER_PORT``), NCCL when ``device`` is a GPU, else gloo; :data:`SINGLE` when
    the process was not started by torchrun or is its only process."""
    if launched_world() == 1:
        return SINGLE
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)  # NCCL and all_gather_object use the current device
        dist.init_process_group(backend, timeout=TIMEOUT, device_id=device if device.type == "cuda" else None)
    return Comm(dist.get_rank(), dist.get_world_size(), device if device.type == "cuda" else torch.device("cpu"))


def stop() -> None:
    """Leave the process group (closing this rank's connections, so a peer still waiting fails at once)."""
    if dist.is_initialized():
        dist.destroy_process_group()


def resolve_device(spec: str, key: str) -> torch.device:
    """A config's device (``auto``, ``cpu``, ``cuda``, ``cuda:N``) → a :class:`torch.device`; ``auto`` is
    the GPU where torch sees one, and ``cuda`` under torchrun is this rank's (``LOCAL_RANK``). A GPU this
    process cannot use is refused naming ``key`` (a ``ConfigError``)."""
    if spec == "cpu" or (spec == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        build = (
            "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}, but no GPU is visible"
        )
        raise ConfigError(
            f"{key}: {spec!r} needs a CUDA GPU; this torch {torch.__version__} is {build} (use 'cpu' or 'auto')"
        )
    index = int(spec.split(":")[1]) if ":" in spec else local_rank() % torch.cuda.device_count()
    if index >= torch.cuda.device_count():
        raise ConfigError(f"{key}: {spec!r} names GPU {index}; this machine has {torch.cuda.device_count()}")
    return torch.device("cuda", index)
