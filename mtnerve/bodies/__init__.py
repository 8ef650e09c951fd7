"""Body families generated for any size: ``Centipede-N``, ``CpCentipede-N`` and ``Snake-N``.

The bodies of NerveNet's size and disability transfer study (ICLR 2018, §4.2), named like walkers:
``body_spec("Centipede-8")`` is a :class:`BodySpec` (a :class:`~mtnerve.walkers.WalkerSpec` with the
family's reward, reset and termination constants and a generated MJCF file), so that the config's
``env.walkers``, ``mtnerve.env_id`` and ``WalkerEnv(walker=...)`` take a family body wherever they
take a walker. Unsupported sizes are refused with :class:`UnknownBodyError` naming the size.

The MJCF text is written by :mod:`mtnerve.bodies.centipede` and :mod:`mtnerve.bodies.snake` and
stored on first use in a cache directory (``$MTNERVE_CACHE``, else ``$XDG_CACHE_HOME/mtnerve`` or
``~/.cache/mtnerve``; the temporary directory where that cannot be written) under the hash of its text, so a change of the generator never reuses a stale
file and any number of processes may write it at once (each write is atomic).

Task constants (from the original environments; see docs/TRANSFER.md):

- Centipede: frame skip 5 (dt 0.05 s); reward = forward velocity of the front torso + 1
  − (2/N)·Σa² − (2e−3/N)·Σclip(cfrc_ext, ±1)²; the episode ends when any torso's height leaves
  (0.35, 1.15) or two neighbouring torsos are 0.45 m or more apart in y; reset noise U(±0.1) on qpos
  (the chain's pitch entries: ±0.1/(N/2 − 1)) and 0.1·N(0, 1) on qvel.
- Snake: frame skip 4 (dt 0.04 s); reward = forward velocity of the head − (3e−4/N)·Σa², no alive
  bonus, no termination; reset noise U(±0.1) on qpos and qvel.
- Both: 1000 control steps per episode (a truncation).
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from mtnerve.bodies import centipede, snake
from mtnerve.walkers import WALKER_SPECS, TerminationRule, WalkerSpec

FAMILIES: tuple[str, ...] = ("Centipede", "CpCentipede", "Snake")
_NAME = re.compile(r"^(Centipede|CpCentipede|Snake)-(\d+)$")
# Ids registered with gymnasium when mtnerve is imported: every N up to this (the unsupported ones
# too, so that gym.make names the reason); larger bodies register on first use (mtnerve.env_id).
REGISTERED_UP_TO = 60


class UnknownBodyError(ValueError):
    """A body name that is neither a walker nor a supported size of a body family."""


@dataclass(frozen=True)
class BodySpec(WalkerSpec):
    """A generated body: the family, its size, and the task constants of :class:`WalkerSpec`."""

    family: str = ""
    n: int = 0

    @property
    def xml_text(self) -> str:
        return family_xml(self.family, self.n)

    @property
    def xml_path(self) -> Path:
        return _cached_file(self.name, self.xml_text)

    @property
    def env_id(self) -> str:
        return f"mtnerve/{self.name}-v0"


def parse_body_name(name: str) -> tuple[str, int] | None:
    """``"Centipede-8"`` → ``("Centipede", 8)``; None for a name of no family (a walker's, say)."""
    m = _NAME.match(name)
    return (m.group(1), int(m.group(2))) if m else None


def check_size(family: str, n: int) -> None:
    """Raise :class:`UnknownBodyError` naming the body unless ``family`` supports size ``n``."""
    try:
        if family == "Snake":
            snake.check_segments(n)
        else:
            centipede.check_legs(n)
    except ValueError as exc:
        raise UnknownBodyError(f"{family}-{n}: {exc}") from None


def family_xml(family: str, n: int) -> str:
    """The MJCF text of one family body."""
    check_size(family, n)
    if family == "Snake":
        return snake.snake_xml(n)
    return centipede.centipede_xml(n, crippled=family == "CpCentipede")


@cache
def family_spec(name: str) -> BodySpec:
    """The spec of a family body by name. Raises :class:`UnknownBodyError` for another name or an
    unsupported size, naming it."""
    parsed = parse_body_name(name)
    if parsed is None:
        raise UnknownBodyError(f"{name!r} is not a body family member; the families are "
                               f"{', '.join(f + '-<N>' for f in FAMILIES)}")  # fmt: skip
    family, n = parsed
    check_size(family, n)
    if family == "Snake":
        return BodySpec(name=name, ctrl_cost=3e-4 / n, reset_noise=0.1, reset_noise_kind="uniform",
                        termination=TerminationRule(), frame_skip=4, alive_bonus=0.0, family=family, n=n)  # fmt: skip
    torsos = centipede.torso_names(n)
    # The chain's pitch: the root's quaternion y (qpos offset 5 of the free joint) and each pitch hinge.
    pitch_noise = 0.1 / (len(torsos) - 1)
    narrowed = (("root", 5, pitch_noise), *((f"body_pitch_{k}", 0, pitch_noise) for k in range(1, len(torsos))))
    rule = TerminationRule(
        body_z_range={t: (0.35, 1.15) for t in torsos}, max_side_gap=0.45, side_gap_bodies=tuple(torsos)
    )
    return BodySpec(
        name=name,
        ctrl_cost=2.0 / n,
        reset_noise=0.1,
        reset_noise_kind="cheetah",  # qpos ~ U(±0.1), qvel ~ 0.1·N(0, 1)
        termination=rule,
        frame_skip=5,
        alive_bonus=1.0,
        contact_cost=2e-3 / n,
        forward_body=torsos[-1],
        reset_qpos_noise=narrowed,
        family=family,
        n=n,
    )


def is_body_name(name: str) -> bool:
    """Whether ``name`` names a walker or a supported family body."""
    return name in WALKER_SPECS or body_name_error(name) is None


def body_name_error(name: str) -> str | None:
    """Why ``name`` is not a body (a walker or a supported family size), or None if it is one."""
    try:
        body_spec(name)  # its message names the walkers and the families
    except UnknownBodyError as exc:
        return str(exc)
    return None


def body_spec(name: str) -> WalkerSpec:
    """The spec of a walker or of a family body. Raises :class:`UnknownBodyError` naming the body."""
    if name in WALKER_SPECS:
        return WALKER_SPECS[name]
    if parse_body_name(name) is None:
        raise UnknownBodyError(
            f"unknown body {name!r}; the walkers are {list(WALKER_SPECS)}, the families "
            f"{', '.join(f + '-<N>' for f in FAMILIES)} (Centipede N even >= 4, Snake N >= 3)"
        )
    return family_spec(name)


def family_env_ids(up_to: int = REGISTERED_UP_TO) -> list[tuple[str, str]]:
    """``(gymnasium id, body name)`` of every family size from 1 to ``up_to`` (valid or not)."""
    return [(f"mtnerve/{f}-{n}-v0", f"{f}-{n}") for f in FAMILIES for n in range(1, up_to + 1)]


def cache_dir() -> Path:
    """Where generated MJCF files are kept (see the module docstring)."""
    if os.environ.get("MTNERVE_CACHE"):
        return Path(os.environ["MTNERVE_CACHE"]) / "bodies"
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mtnerve" / "bodies"


def _cached_file(name: str, text: str) -> Path:
    """``text`` as ``<cache>/<hash>/<name>.xml`` (the stem names the body), written once, atomically."""
    from mtnerve.files import atomic_write_bytes

    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    for base in (cache_dir(), Path(tempfile.gettempdir()) / "mtnerve-bodies"):  # the second: a read-only home
        path = base / digest / f"{name}.xml"
        try:
            if not path.is_file() or path.read_text() != text:
                atomic_write_bytes(path, lambda f: f.write(text.encode()))
            return path
        except OSError:
            continue
    raise OSError(f"cannot write the generated MJCF of {name} under {cache_dir()} or the temporary directory")


__all__ = [
    "FAMILIES", "BodySpec", "UnknownBodyError", "body_name_error", "body_spec", "check_size", "family_env_ids",
    "family_spec", "family_xml", "is_body_name", "parse_body_name",
]  # fmt: skip
