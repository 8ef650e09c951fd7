"""Sanity checks for the five Walker bodies in ``morphologies/``, with raw mujoco only.

For each walker it prints: nq, nu, bodies (besides world), total mass, gears, the torso height and
the lowest geom's clearance above the floor at qpos0, and (all at frame skip 4):

* ``stand0``: control steps with zero action from qpos0 (zero velocity) until ``is_unhealthy`` first
  fires (``>N`` if it never did within the cap);
* ``standN``: the fewest such steps over several resets with the spec's reset noise;
* ``back`` / ``front``: steps until it fires after being dropped on its back / front
  (pitch +-1.6 rad, torso low, zero velocity; 0 means already at the drop);
* ``rand``: episodes of uniform random actions in [-1, 1] that ended early, of how many, and the
  mean episode length (cap 1000);
* ``max|qvel|`` and ``nan``: over one 1000-step random-action rollout run without termination.

Usage: python tools/check_bodies.py [--episodes 10] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from mtnerve.walkers import WALKER_SPECS, WalkerSpec, is_unhealthy  # noqa: E402

FRAME_SKIP = 4
EPISODE_STEPS = 1000
DROP_PITCH = 1.6
DROP_HEIGHT = 0.4


class Body:
    def __init__(self, spec: WalkerSpec):
        self.spec = spec
        self.model = mujoco.MjModel.from_xml_path(str(spec.xml_path))
        self.data = mujoco.MjData(self.model)
        self.torso = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "torso")
        self.pitch = int(self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "rooty")])
        self.zadr = int(self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "rootz")])
        self.floor = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "floor")

    def reset(self, rng: np.random.Generator | None = None) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        if rng is not None:
            n = self.spec.reset_noise
            d.qpos[:] = m.qpos0 + rng.uniform(-n, n, m.nq)
            if self.spec.reset_noise_kind == "cheetah":
                d.qvel[:] = n * rng.standard_normal(m.nv)
            else:
                d.qvel[:] = rng.uniform(-n, n, m.nv)
        mujoco.mj_forward(m, d)

    def unhealthy(self) -> bool:
        mujoco.mj_kinematics(self.model, self.data)
        return is_unhealthy(self.spec.termination, self.model, self.data, self.torso, self.pitch)

    def step(self, action: np.ndarray) -> None:
        self.data.ctrl[:] = action
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)

    def clearance(self) -> float:
        """Smallest distance between any body geom and the floor (negative: penetration)."""
        m, d = self.model, self.data
        best = np.inf
        for g in range(m.ngeom):
            if g != self.floor:
                best = min(best, mujoco.mj_geomDistance(m, d, g, self.floor, 10.0, None))
        return float(best)

    def steps_until_unhealthy(self, policy, cap: int = EPISODE_STEPS) -> int:
        """Control steps until is_unhealthy fires (0: already at the start); cap + 1 if never."""
        if self.unhealthy():
            return 0
        for t in range(1, cap + 1):
            self.step(policy())
            if self.unhealthy():
                return t
        return cap + 1

    def drop(self, pitch: float) -> None:
        """Lay the body at pitch ``pitch`` with the torso low, lifted just clear of the floor."""
        self.reset()
        d = self.data
        d.qpos[self.pitch] = pitch
        d.qpos[self.zadr] = DROP_HEIGHT - self.model.body_pos[self.torso, 2]
        mujoco.mj_forward(self.model, d)
        gap = self.clearance()
        if gap < 0.01:
            d.qpos[self.zadr] += 0.01 - gap
        mujoco.mj_forward(self.model, d)


def fmt_steps(t: int, cap: int) -> str:
    return f">{cap}" if t > cap else str(t)


def check(name: str, spec: WalkerSpec, episodes: int, seed: int) -> dict:
    b = Body(spec)
    m = b.model
    rng = np.random.default_rng(seed)
    zero = np.zeros(m.nu)
    row: dict = {
        "walker": name,
        "nq": m.nq,
        "nu": m.nu,
        "bodies": m.nbody - 1,
        "mass": float(m.body_mass.sum()),
        "gears": "/".join(f"{g:g}" for g in sorted(set(m.actuator_gear[:, 0]))),
    }
    b.reset()
    row["torso_z"] = float(b.data.xpos[b.torso, 2])
    row["clear"] = b.clearance()
    row["stand0"] = fmt_steps(b.steps_until_unhealthy(lambda: zero), EPISODE_STEPS)

    worst = EPISODE_STEPS + 1
    for _ in range(20):
        b.reset(rng)
        worst = min(worst, b.steps_until_unhealthy(lambda: zero))
    row["standN"] = fmt_steps(worst, EPISODE_STEPS)

    for key, pitch in (("back", DROP_PITCH), ("front", -DROP_PITCH)):
        b.drop(pitch)
        row[key] = fmt_steps(b.steps_until_unhealthy(lambda: zero, cap=100), 100)

    lengths = []
    for _ in range(episodes):
        b.reset(rng)
        t = b.steps_until_unhealthy(lambda: rng.uniform(-1.0, 1.0, m.nu))
        lengths.append(min(t, EPISODE_STEPS))
    row["rand"] = f"{sum(t < EPISODE_STEPS for t in lengths)}/{episodes} mean {np.mean(lengths):.0f}"

    b.reset(rng)
    vmax, finite = 0.0, True
    for _ in range(EPISODE_STEPS):
        b.step(rng.uniform(-1.0, 1.0, m.nu))
        if not (np.isfinite(b.data.qpos).all() and np.isfinite(b.data.qvel).all()):
            finite = False
            break
        vmax = max(vmax, float(np.abs(b.data.qvel).max()))
    row["max|qvel|"] = f"{vmax:.1f}"
    row["nan"] = "no" if finite else "YES"
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rows = [check(name, spec, args.episodes, args.seed) for name, spec in WALKER_SPECS.items()]
    cols = list(rows[0])
    cells = [[f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths)))
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)))


if __name__ == "__main__":
    main()
