"""Files written so that a kill at any moment leaves the old file or the new one, never a torn one:
a temporary file beside the target, fsynced, moved into place with ``os.replace``, and the directory
fsynced. Checkpoints, the metrics log and a run's ``config.yaml`` are written this way."""

from __future__ import annotations

import os
from pathlib import Path


def _temp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp.{os.getpid()}")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, write) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, fsync it, and move it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_path(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)


def remove_torn_writes(directory: Path, name_glob: str) -> None:
    """Delete the temporary files of :func:`atomic_write_bytes` for targets matching ``name_glob`` in
    ``directory`` that another process left behind (it was killed mid-write); never this process's own."""
    own = _temp_path(Path(directory) / "x").name.rsplit(".tmp.", 1)[1]
    for torn in Path(directory).glob(f".{name_glob}.tmp.*"):
        if torn.name.rsplit(".tmp.", 1)[1] != own:
            torn.unlink(missing_ok=True)
