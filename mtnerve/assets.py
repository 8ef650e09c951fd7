"""Where a body's MJCF file lies, written so that a run made on one machine loads on another.

A run stores each MJCF file in a *portable* form: ``gymnasium:NAME`` for one of gymnasium's own
assets, a relative path for a file inside the directory the run was started from (a repository,
usually), and an absolute path only for a file outside it. :func:`portable_path` gives that form and
:func:`locate_xml` finds the file again where the run is loaded: a relative path under the working
directory, the run directory or one of its parents; an absolute path that no longer exists (a run
made before this form, or in another checkout) by its trailing components under those same places.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

GYMNASIUM_PREFIX = "gymnasium:"
# The walkers and families resolve by name; a run's body record names them ``mtnerve:<body name>``.
REGISTRY_PREFIX = "mtnerve:"
_GYMNASIUM_ASSETS = ("gymnasium", "envs", "mujoco", "assets")


def gymnasium_assets() -> Path:
    """The directory of gymnasium's MuJoCo assets in this environment."""
    import gymnasium.envs.mujoco

    return Path(gymnasium.envs.mujoco.__file__).parent / "assets"


def resolve_asset(path: str) -> str:
    """``gymnasium:ant.xml`` → the path of gymnasium's MuJoCo asset ``ant.xml``; any other path as given."""
    if not path.startswith(GYMNASIUM_PREFIX):
        return path
    return str(gymnasium_assets() / path[len(GYMNASIUM_PREFIX) :])


def portable_path(path: str | Path, base: str | Path | None = None) -> str:
    """The form of ``path`` a run stores: ``gymnasium:NAME`` for a gymnasium asset (wherever gymnasium
    is installed, or was: an old path with ``.../gymnasium/envs/mujoco/assets/NAME`` maps back too),
    the path relative to ``base`` (default: the working directory) for a file inside it, else the
    absolute path."""
    text = str(path)
    if text.startswith((GYMNASIUM_PREFIX, REGISTRY_PREFIX)):
        return text
    p = Path(os.path.abspath(text))
    parts = p.parts
    for i in range(len(parts) - len(_GYMNASIUM_ASSETS)):
        if parts[i : i + len(_GYMNASIUM_ASSETS)] == _GYMNASIUM_ASSETS:
            return GYMNASIUM_PREFIX + "/".join(parts[i + len(_GYMNASIUM_ASSETS) :])
    root = Path(os.path.abspath(base if base is not None else os.getcwd()))
    try:
        return p.relative_to(root).as_posix()
    except ValueError:
        return str(p)


def search_dirs(near: str | Path | None) -> list[Path]:
    """Where a relative MJCF path is looked for: the working directory, then ``near`` (a run dir or a
    checkpoint file's directory) and each of its parents, nearest first."""
    out = [Path.cwd()]
    if near is not None:
        d = Path(os.path.abspath(near))
        out += [d, *d.parents]
    seen: set[Path] = set()
    return [d for d in out if not (d in seen or seen.add(d))]


def locate_xml(spec: str, dirs: Sequence[Path] = ()) -> Path | None:
    """The file a stored MJCF ``spec`` names here, absolute, or ``None`` where none is found.

    ``gymnasium:NAME`` resolves in this environment's gymnasium. A relative path is tried under each of
    ``dirs`` in turn. An absolute path that exists is itself; one that does not is tried as its last
    components under each of ``dirs``, longest tail first (the same file in this checkout, say)."""
    if spec.startswith(GYMNASIUM_PREFIX):
        p = Path(resolve_asset(spec))
        return p if p.is_file() else None
    p = Path(spec)
    if not p.is_absolute():
        return next((Path(os.path.abspath(d / p)) for d in dirs if (d / p).is_file()), None)
    if p.is_file():
        return p
    portable = portable_path(p, base="/")
    if portable.startswith(GYMNASIUM_PREFIX):
        return locate_xml(portable, dirs)
    for k in range(len(p.parts) - 1, 0, -1):
        tail = Path(*p.parts[-k:])
        found = next((d / tail for d in dirs if (d / tail).is_file()), None)
        if found is not None:
            return Path(os.path.abspath(found))
    return None
