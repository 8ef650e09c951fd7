"""The five planar Walker bodies: a registry from name to MJCF asset and task rules.

Each entry pairs a file in ``morphologies/`` with the reward weight, reset noise and termination
rule of that body (the original NerveNet tasks' values, with heights scaled to our own geometry), in
the spirit of dm_control's ``suite/walker.py`` beside ``walker.xml``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np


def _morphology_dir() -> Path:
    """Where the walkers' MJCF files are. An installed wheel holds them as package data in
    ``mtnerve/morphologies/`` (setup.py maps the top-level ``morphologies/`` there); a source
    checkout, an editable install included, keeps them at the top level beside ``mtnerve/``."""
    package = Path(__file__).resolve().parent
    installed = package / "morphologies"
    return installed if installed.is_dir() else package.parent / "morphologies"


MORPHOLOGY_DIR = _morphology_dir()


@dataclass(frozen=True)
class TerminationRule:
    """When an episode ends early. Every bound is optional; ``None`` disables it.

    Attributes:
        torso_z_range: the root body's height must stay strictly inside ``(low, high)``.
        max_abs_pitch: ``|pitch|`` (the root hinge about y, radians, from the file's pose: a ``ref``
            on the hinge is its zero) must stay below this.
        min_site_z: each named site's world height must stay above its bound.
        max_abs_state: every entry of ``concat(qpos, qvel)[2:]`` must stay below this (Hopper's rule).
        body_z_range: each named body's world height must stay strictly inside its ``(low, high)``
            (every torso of a Centipede, :mod:`mtnerve.bodies`).
        max_side_gap: neighbours in ``side_gap_bodies`` must stay less than this far apart in world y
            (a Centipede's chain must not fold sideways).
        min_root_up: for a free-floating root (an Ant), the world-z component of the root's own z axis
            must stay above this: 0 ends an episode once the torso tips past its side, so a flipped
            body no longer earns the alive bonus (a height range alone cannot tell: a flipped Ant's
            torso rests as high as a crouching one's).
    """

    torso_z_range: tuple[float, float] | None = None
    max_abs_pitch: float | None = None
    min_site_z: dict[str, float] = field(default_factory=dict)
    max_abs_state: float | None = None
    body_z_range: dict[str, tuple[float, float]] = field(default_factory=dict)
    max_side_gap: float | None = None
    side_gap_bodies: tuple[str, ...] = ()
    min_root_up: float | None = None

    @classmethod
    def from_dict(cls, fields: dict) -> TerminationRule:
        """A rule from its fields as a config writes them (lists for pairs): ``{"torso_z_range": [0.2,
        1.0]}`` gives the same rule as ``TerminationRule(torso_z_range=(0.2, 1.0))``."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(fields) - known)
        if unknown:
            raise ValueError(f"termination: unknown field {unknown[0]!r}; the fields are {sorted(known)}")
        out = dict(fields)
        for key in ("torso_z_range", "side_gap_bodies"):
            if out.get(key) is not None:
                out[key] = tuple(out[key])
        if out.get("body_z_range"):
            out["body_z_range"] = {k: tuple(v) for k, v in out["body_z_range"].items()}
        return cls(**out)


@dataclass(frozen=True)
class WalkerSpec:
    """One walker task: its asset and the constants of its reward, reset and termination."""

    name: str
    ctrl_cost: float
    # "uniform": qpos and qvel ~ U(-noise, noise); "cheetah": qpos ~ U(-noise, noise), qvel ~ noise * N(0, 1).
    reset_noise: float = 0.005
    reset_noise_kind: str = "uniform"
    termination: TerminationRule = field(default_factory=TerminationRule)
    # The generated bodies of mtnerve.bodies set these; the five walkers keep the defaults.
    frame_skip: int = 4
    alive_bonus: float = 1.0
    contact_cost: float = 0.0  # weight of sum(clip(cfrc_ext, -1, 1)^2)
    forward_body: str | None = None  # the body whose world x is rewarded (None: the root's x slide)
    # (joint, qpos offset within it, half-width): entries redrawn from U(qpos0 ± half-width) after the
    # body-wide noise, as the original Centipede narrows its chain's pitch so a long body starts upright.
    reset_qpos_noise: tuple[tuple[str, int, float], ...] = ()

    @property
    def xml_path(self) -> Path:
        return MORPHOLOGY_DIR / f"Walker-{self.name}.xml"

    @property
    def env_id(self) -> str:
        return f"mtnerve/Walker-{self.name}-v0"


def root_quat_qpos(model: mujoco.MjModel, root_body: int) -> int:
    """The qpos address of the root's orientation quaternion (w, x, y, z): its free joint's qpos[3:7].
    Raises ValueError for a root without a free joint (a planar body: use ``max_abs_pitch``)."""
    for j in range(model.body_jntadr[root_body], model.body_jntadr[root_body] + model.body_jntnum[root_body]):
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            return int(model.jnt_qposadr[j]) + 3
    raise ValueError(
        "termination.min_root_up needs a free-floating root (a free joint on the root body); "
        "a planar body's tilt rule is max_abs_pitch"
    )


def unhealthy_rows(
    rule: TerminationRule, model: mujoco.MjModel, root_body: int, pitch_qpos: int | None
) -> Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """``rule`` for one model as a test of many states at once: ``(qpos (n, nq), qvel (n, nv),
    xpos (n, nbody, 3), site_xpos (n, nsite, 3)) → unhealthy (n,)``. Site ids and bounds are looked
    up once here, because the test runs every control step. Heights come from ``xpos`` and
    ``site_xpos``, which ``mj_step`` leaves one substep behind; that is fine for a termination test."""
    sites = np.array([model.site(name).id for name in rule.min_site_z], dtype=np.int64)
    site_low = np.array(list(rule.min_site_z.values()), dtype=np.float64)
    z_low, z_high = rule.torso_z_range if rule.torso_z_range is not None else (-np.inf, np.inf)
    max_pitch = rule.max_abs_pitch if (rule.max_abs_pitch is not None and pitch_qpos is not None) else None
    pitch0 = float(model.qpos0[pitch_qpos]) if max_pitch is not None else 0.0
    max_state = rule.max_abs_state
    bodies = np.array([model.body(name).id for name in rule.body_z_range], dtype=np.int64)
    body_low = np.array([lo for lo, _ in rule.body_z_range.values()], dtype=np.float64)
    body_high = np.array([hi for _, hi in rule.body_z_range.values()], dtype=np.float64)
    chain = np.array([model.body(name).id for name in rule.side_gap_bodies], dtype=np.int64)
    max_gap = rule.max_side_gap if len(chain) > 1 else None
    min_up = rule.min_root_up
    quat = root_quat_qpos(model, root_body) if min_up is not None else 0

    def unhealthy(qpos: np.ndarray, qvel: np.ndarray, xpos: np.ndarray, site_xpos: np.ndarray) -> np.ndarray:
        bad = ~(np.isfinite(qpos).all(axis=1) & np.isfinite(qvel).all(axis=1))
        if max_state is not None:
            bad |= np.abs(qpos[:, 2:]).max(axis=1, initial=0.0) >= max_state
            bad |= np.abs(qvel).max(axis=1, initial=0.0) >= max_state
        z = xpos[:, root_body, 2]
        bad |= ~((z_low < z) & (z < z_high))
        if max_pitch is not None:
            bad |= np.abs(qpos[:, pitch_qpos] - pitch0) >= max_pitch
        if len(sites):
            bad |= (site_xpos[:, sites, 2] <= site_low).any(axis=1)
        if len(bodies):
            bz = xpos[:, bodies, 2]
            bad |= ~((body_low < bz) & (bz < body_high)).all(axis=1)
        if max_gap is not None:
            bad |= (np.abs(np.diff(xpos[:, chain, 1], axis=1)) >= max_gap).any(axis=1)
        if min_up is not None:  # the rotation's zz entry: 1 - 2 (x² + y²) of a unit quaternion (w, x, y, z)
            q = qpos[:, quat : quat + 4]
            up = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2) / (q**2).sum(axis=1)
            bad |= up <= min_up
        return bad

    return unhealthy


def unhealthy_check(
    rule: TerminationRule, model: mujoco.MjModel, root_body: int, pitch_qpos: int | None
) -> Callable[[mujoco.MjData], bool]:
    """:func:`unhealthy_rows` for one ``MjData``: ``data → unhealthy``. Written out for one state, on
    Python floats with early exits, because a single env runs it every step: the row version on one
    state took about 18 µs (an eighth of a control step on the AMX dev machine), and the same test in
    numpy calls 31.5 µs on the Cascade Lake-class one, against 7.5 µs for this (``env.is_healthy()``).
    ``tests/test_envs.py`` holds the two to each other."""
    site_pairs = [(model.site(name).id, low) for name, low in rule.min_site_z.items()]
    z_low, z_high = rule.torso_z_range if rule.torso_z_range is not None else (-math.inf, math.inf)
    max_pitch = rule.max_abs_pitch if (rule.max_abs_pitch is not None and pitch_qpos is not None) else None
    pitch0 = float(model.qpos0[pitch_qpos]) if max_pitch is not None else 0.0
    max_state = rule.max_abs_state
    body_bounds = [(model.body(name).id, lo, hi) for name, (lo, hi) in rule.body_z_range.items()]
    chain = [model.body(name).id for name in rule.side_gap_bodies]
    max_gap = rule.max_side_gap if len(chain) > 1 else None
    min_up = rule.min_root_up
    quat = root_quat_qpos(model, root_body) if min_up is not None else 0
    isfinite = math.isfinite

    def unhealthy(data: mujoco.MjData) -> bool:
        qpos, qvel = data.qpos.tolist(), data.qvel.tolist()
        if not (all(map(isfinite, qpos)) and all(map(isfinite, qvel))):
            return True
        if max_state is not None and max(map(abs, qpos[2:] + qvel), default=0.0) >= max_state:
            return True
        if not (z_low < float(data.xpos[root_body, 2]) < z_high):
            return True
        if max_pitch is not None and abs(qpos[pitch_qpos] - pitch0) >= max_pitch:
            return True
        if site_pairs:
            z = data.site_xpos[:, 2].tolist()
            if any(z[i] <= low for i, low in site_pairs):
                return True
        if body_bounds or max_gap is not None:
            xpos = data.xpos.tolist()
            if not all(lo < xpos[b][2] < hi for b, lo, hi in body_bounds):
                return True
            if max_gap is not None and any(abs(xpos[a][1] - xpos[b][1]) >= max_gap for a, b in zip(chain, chain[1:])):
                return True
        if min_up is not None:
            w, x, y, z = qpos[quat : quat + 4]
            if 1.0 - 2.0 * (x * x + y * y) / (w * w + x * x + y * y + z * z) <= min_up:
                return True
        return False

    return unhealthy


def is_unhealthy(
    rule: TerminationRule,
    model: mujoco.MjModel,
    data: mujoco.MjData,
    root_body: int,
    pitch_qpos: int | None,
) -> bool:
    """Whether ``data`` breaks ``rule`` (a one-off check; environments keep an :func:`unhealthy_check`).

    The ``max_abs_state`` bound applies to ``concat(qpos, qvel)[2:]``, as in gymnasium's Hopper."""
    return unhealthy_check(rule, model, root_body, pitch_qpos)(data)


# Values below are tuned to the geometry of our own files in morphologies/ (the original tasks'
# heights do not fit them): a body standing after reset never trips them, a fallen one always does.
WALKER_SPECS: dict[str, WalkerSpec] = {
    "HalfHumanoid": WalkerSpec(
        name="HalfHumanoid",
        ctrl_cost=1e-3,
        termination=TerminationRule(torso_z_range=(0.8, 2.0), max_abs_pitch=1.0),
    ),
    "Hopper": WalkerSpec(
        name="Hopper",
        ctrl_cost=1e-3,
        termination=TerminationRule(torso_z_range=(0.7, float("inf")), max_abs_pitch=0.2, max_abs_state=100.0),
    ),
    "Horse": WalkerSpec(
        name="Horse",
        ctrl_cost=0.1,
        reset_noise=0.1,
        reset_noise_kind="cheetah",
        termination=TerminationRule(min_site_z={"head_tip": 1.2, "torso_front": 0.7, "torso_back": 0.7}),
    ),
    "Ostrich": WalkerSpec(
        name="Ostrich",
        ctrl_cost=1e-3,
        termination=TerminationRule(torso_z_range=(0.8, 2.0), max_abs_pitch=1.0, min_site_z={"head_tip": 1.1}),
    ),
    "Wolf": WalkerSpec(
        name="Wolf",
        ctrl_cost=0.1,
        reset_noise=0.1,
        reset_noise_kind="cheetah",
        termination=TerminationRule(min_site_z={"torso_front": 0.7, "torso_back": 0.7}),
    ),
}

WALKERS: tuple[str, ...] = tuple(WALKER_SPECS)
