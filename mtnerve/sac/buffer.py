"""Off-policy storage of one body's transitions for SAC: a fixed-size ring of float32 rows that the
newest transitions overwrite, uniform minibatch sampling over the filled rows, and save/load as a plain
``.npz`` so a resumed run keeps its data.

Only ``terminated`` is stored: a step cut by the time limit is not terminal (its value still bootstraps
from the next state), so a truncated transition goes in with ``terminated = 0`` and its true final
observation as ``next_obs`` (gymnasium's ``final_obs``, not the reset observation that replaced it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from mtnerve.files import atomic_write_bytes

#: The per-row arrays, in the order :meth:`ReplayBuffer.add` takes them.
FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


class ReplayBuffer:
    """``capacity`` transitions of a body with ``obs_dim`` observations and ``act_dim`` actions.

    Row ``i`` of every array is one transition; rows ``[0, len)`` are filled, and once the ring is full
    ``pos`` is the next row to overwrite (the oldest one). ``extras``: more float32 fields per row, by
    name and width (DIAYN's skill and the discriminator's view of ``s′``), after :data:`FIELDS`."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, extras: dict[str, int] | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"a replay buffer needs a capacity of at least 1, not {capacity}")
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        extras = dict(extras or {})
        clash = [k for k in extras if k in FIELDS or k in ("pos", "size", "capacity") or hasattr(self, k)]
        if clash:
            raise ValueError(f"ReplayBuffer: extra field names {clash} are taken")
        self.fields: tuple[str, ...] = (*FIELDS, *extras)
        # Preallocated once: insertion is a copy into these, never a reallocation.
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.terminated = np.zeros(capacity, np.float32)  # float: it multiplies the bootstrap term
        for name, width in extras.items():
            setattr(self, name, np.zeros((capacity, int(width)), np.float32))
        self.pos = 0  # the next row to write
        # Each field's shape per row, what add and load check against.
        self.row_shapes: dict[str, tuple[int, ...]] = {name: getattr(self, name).shape[1:] for name in self.fields}
        self.size = 0  # rows filled

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        """Bytes of the filled rows: what :meth:`save` writes, less the ``.npz`` headers (a few hundred
        bytes). The preallocated arrays in memory take ``capacity / len`` times this."""
        return sum(getattr(self, name)[: self.size].nbytes for name in self.fields)

    # ------------------------------------------------------------------ insertion and sampling
    def add(self, obs, action, reward, next_obs, terminated, **extras) -> None:
        """Append a batch of ``n`` transitions (one per env): ``obs (n, O)``, ``action (n, A)``,
        ``reward (n,)``, ``next_obs (n, O)``, ``terminated (n,)`` (bool or 0/1; 0 for a time-limit
        truncation), and each extra field ``(n, width)`` by name. Numpy arrays or CPU tensors. The ``n``
        oldest rows are overwritten once full; a batch longer than the capacity keeps only its last
        ``capacity`` rows."""
        if set(extras) != set(self.fields[len(FIELDS) :]):
            raise ValueError(
                f"ReplayBuffer.add: extra fields {sorted(extras)}, expected {list(self.fields[len(FIELDS) :])}"
            )
        given = (obs, action, reward, next_obs, terminated, *(extras[k] for k in self.fields[len(FIELDS) :]))
        arrays = [np.asarray(x, dtype=np.float32) for x in given]
        n = arrays[0].shape[0] if arrays[0].ndim else 0
        for name, x in zip(self.fields, arrays):
            want = (n, *self.row_shapes[name])
            if x.shape != want:  # numpy would broadcast (O,) over (n, O) without a word
                raise ValueError(f"ReplayBuffer.add: {name} has shape {x.shape}, expected {want}")
        if n > self.capacity:  # its first rows would be overwritten by its own last ones
            arrays = [x[n - self.capacity :] for x in arrays]
            n = self.capacity
        # At most two slice copies: up to the end of the ring, then the rest from row 0.
        first = min(n, self.capacity - self.pos)
        for name, x in zip(self.fields, arrays):
            dest = getattr(self, name)
            dest[self.pos : self.pos + first] = x[:first]
            dest[: n - first] = x[first:]
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(
        self, batch_size: int, rng: np.random.Generator, device: torch.device | str | None = None
    ) -> dict[str, Tensor]:
        """``batch_size`` rows drawn uniformly with replacement from the filled ones, as float32 tensors
        keyed by :data:`FIELDS`: ``obs (B, O)``, ``action (B, A)``, ``reward (B,)``, ``next_obs (B, O)``,
        ``terminated (B,)``, and the extra fields ``(B, width)``; on ``device`` if given."""
        if self.size == 0:
            raise ValueError("ReplayBuffer.sample: the buffer is empty")
        idx = rng.integers(0, self.size, size=batch_size)
        # Fancy indexing copies, so the tensors own their memory and later writes cannot reach them.
        return {name: torch.from_numpy(getattr(self, name)[idx]).to(device) for name in self.fields}

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        """Write the filled rows, ``pos``, ``size`` and ``capacity`` to ``path`` as an uncompressed
        ``.npz``, atomically (:func:`mtnerve.files.atomic_write_bytes`): a kill leaves the old file."""
        arrays = {name: getattr(self, name)[: self.size] for name in self.fields}
        meta = {k: np.int64(v) for k, v in (("pos", self.pos), ("size", self.size), ("capacity", self.capacity))}
        atomic_write_bytes(Path(path), lambda f: np.savez(f, **arrays, **meta))

    def load(self, path: str | Path) -> None:
        """Replace this buffer's contents with those :meth:`save` wrote to ``path``.

        The file is untrusted input: it is read without pickle, and every array's dtype and shape is
        checked against this buffer's dimensions (a ``ValueError`` names the first that differs). Into
        a buffer of the same capacity the rows and ``pos`` come back as they were, so sampling continues
        exactly; into another capacity the rows are laid out oldest first and the newest ``capacity`` of
        them kept."""
        path = Path(path)
        with np.load(path, allow_pickle=False) as f:
            expected = set(self.fields) | {"pos", "size", "capacity"}
            if set(f.files) != expected:
                raise ValueError(
                    f"{path} is not a replay buffer file: it holds {sorted(f.files)}, expected {sorted(expected)}"
                )
            pos, size, capacity = (_scalar(f, key, path) for key in ("pos", "size", "capacity"))
            if not (0 <= size <= capacity and 0 <= pos < capacity and (size == capacity or pos == size)):
                raise ValueError(f"{path}: inconsistent ring position pos={pos}, size={size}, capacity={capacity}")
            arrays = {}
            for name in self.fields:
                x = f[name]
                want = (size, *self.row_shapes[name])
                if x.dtype != np.float32 or x.shape != want:
                    raise ValueError(
                        f"{path}: {name} is {x.dtype} of shape {x.shape}, but this buffer holds float32 of shape "
                        f"{want} (obs_dim {self.obs_dim}, act_dim {self.act_dim})"
                    )
                arrays[name] = x
        if capacity == self.capacity:
            keep, pos_after = size, pos
        else:
            # Oldest first: when the file's ring was full its oldest row is at pos, else at 0.
            start = pos if size == capacity else 0
            arrays = {k: np.roll(v, -start, axis=0) for k, v in arrays.items()}
            keep = min(size, self.capacity)
            arrays = {k: v[size - keep :] for k, v in arrays.items()}
            pos_after = keep % self.capacity
        for name in self.fields:
            getattr(self, name)[:keep] = arrays[name]
            getattr(self, name)[keep:] = 0.0
        self.pos, self.size = pos_after, keep


def _scalar(f, key: str, path: Path) -> int:
    """An integer scalar of an ``.npz`` file, checked (a shape or dtype an attacker chose is refused)."""
    x = f[key]
    if x.shape != () or not np.issubdtype(x.dtype, np.integer):
        raise ValueError(f"{path}: {key} should be an integer scalar, found {x.dtype} of shape {x.shape}")
    return int(x)
