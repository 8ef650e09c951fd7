"""Checkpoints: everything a run needs to continue, stored as plain data that loads without running code.

A checkpoint is one ``torch.save`` file of a dict holding only tensors, numbers, strings, lists,
tuples and dicts: the policy weights, the normaliser statistics, the optimiser and lr-schedule
state, the RNG states, the global step, the resolved config and the bodies' descriptions. It is read
back with ``torch.load(weights_only=True)``, whose unpickler refuses every other object, so a file
that carries a pickled callable is rejected instead of executed.

Files are written atomically (:mod:`mtnerve.files`: temporary file, fsync, ``os.replace``, fsync of
the directory), so a run killed at any moment leaves either the old or the new checkpoint, never a torn one.
"""

from __future__ import annotations

import pickle
import random
import re
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mtnerve.assets import REGISTRY_PREFIX, portable_path
from mtnerve.config import Config, EnvConfig, config_from_dict
from mtnerve.envs.group import observes_contacts, task_morphologies
from mtnerve.files import atomic_write_bytes, remove_torn_writes
from mtnerve.models import ModelConfig, build_model
from mtnerve.ppo.normalizer import ObsNormalizer

FORMAT = "mtnerve-checkpoint"
VERSION = 1
_NAME = re.compile(r"^ckpt_(\d+)\.pt$")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: unreadable, unsafe, or not matching the code or config."""


# ---------------------------------------------------------------------- files
def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def checkpoint_path(run_dir: str | Path, iteration: int) -> Path:
    return checkpoint_dir(run_dir) / f"ckpt_{iteration:07d}.pt"


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """The run's checkpoints, oldest first."""
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


def save_checkpoint(state: dict[str, Any], run_dir: str | Path, iteration: int, keep: int) -> Path:
    """Write ``state`` as checkpoint ``iteration`` of the run and delete all but the newest ``keep``."""
    path = checkpoint_path(run_dir, iteration)
    state = {"format": FORMAT, "version": VERSION, **state}
    atomic_write_bytes(path, lambda f: torch.save(state, f))
    for old in list_checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    remove_torn_writes(path.parent, "ckpt_*.pt")
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint file (or the newest checkpoint of a run directory) without executing code."""
    path = Path(path)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise CheckpointError(f"{path}: no checkpoints in {checkpoint_dir(path)}")
        path = found
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's message also suggests loading again with weights_only=False: never pass that on.
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        named = next((line for line in lines if "GLOBAL" in line), None)
        if named is not None:
            raise CheckpointError(
                f"{path}: refused to load: the file holds an object that is not plain tensors and data "
                f"({named}); a weights_only load rejects it rather than run its code. Do not load it with "
                "weights_only=False unless you trust where it came from"
            ) from None
        detail = next((line for line in lines if line.startswith("Unsupported")), type(exc).__name__)
        raise CheckpointError(
            f"{path}: not a readable checkpoint (corrupt, or not written by torch.save): {detail}"
        ) from None
    except Exception as exc:  # torn or foreign files
        raise CheckpointError(
            f"{path}: not a readable checkpoint (corrupt, or not written by torch.save): {type(exc).__name__}: {exc}"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an mtnerve checkpoint (no format tag {FORMAT!r})")
    if state.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {state.get('version')}, this code reads {VERSION}")
    state["path"] = str(path)
    return state


# ---------------------------------------------------------------------- RNG state as plain data
def rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    return {
        "python": random.getstate(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]],
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), int(pos), int(has_gauss), float(cached)))
    torch.set_rng_state(state["torch"])


# ---------------------------------------------------------------------- matching code and config
def body_records(env_cfg: EnvConfig, bodies) -> list[dict]:
    """The bodies' descriptions as a checkpoint stores them, each ``source`` in a form that reads on any
    machine: a walker or family body by its name (``mtnerve:Hopper``, ``mtnerve:Centipede-6``), an MJCF
    file as the config stores it (``gymnasium:ant.xml``, a relative path)."""
    sources = [REGISTRY_PREFIX + w for w in env_cfg.walkers] + [portable_path(x) for x in env_cfg.xml_files]
    return [b.describe() | {"source": s} for b, s in zip(bodies, sources, strict=True)]


def _describe_bodies(bodies) -> list[dict]:
    return [{k: v for k, v in b.describe().items() if k != "source"} for b in bodies]


def check_compatible(ckpt: dict[str, Any], cfg: Config, bodies) -> None:
    """Refuse a checkpoint written for another model or other bodies than ``cfg`` and ``bodies``."""
    where = ckpt.get("path", "checkpoint")
    # An option newer than the checkpoint is absent from it: the model was built as the option's
    # default builds it (a new option's default is always the behaviour from before it).
    defaults = asdict(ModelConfig())
    saved_model = {**defaults, **ckpt["config"]["model"]}
    now_model = cfg.to_dict()["model"]
    diff = sorted(k for k in set(saved_model) | set(now_model) if saved_model.get(k) != now_model.get(k))
    if diff:
        pairs = ", ".join(f"model.{k}: checkpoint {saved_model.get(k)!r} vs config {now_model.get(k)!r}" for k in diff)
        raise CheckpointError(f"{where}: the checkpoint was written for another model ({pairs})")
    # What the saved normalisers, reward scaler and env states are shaped by, besides the bodies.
    saved, now = ckpt["config"], cfg.to_dict()
    if saved.get("algo", "ppo") != cfg.algo:
        raise CheckpointError(f"{where}: the checkpoint was written by algo: {saved.get('algo', 'ppo')}, "
                              f"the config trains algo: {cfg.algo}")  # fmt: skip
    fixed = [("env", "envs_per_walker")]
    fixed += {"ppo": [("ppo", "norm_obs"), ("ppo", "norm_reward")], "sac": [("sac", "hidden"), ("sac", "critic")],
              "diayn": [("sac", "hidden"), ("diayn", "skills"), ("diayn", "prior"), ("diayn", "hidden")]}[cfg.algo]  # fmt: skip
    # A key the checkpoint lacks predates it: the run behaved as its default does.
    defaults = asdict(Config())  # every section's defaults, whichever learner
    old = {(a, b): saved.get(a, {}).get(b, defaults[a][b]) for a, b in fixed}
    changed = [(f"{a}.{b}", old[a, b], now[a][b]) for a, b in fixed if old[a, b] != now[a][b]]
    if changed:
        pairs = ", ".join(f"{k}: checkpoint {x!r} vs config {y!r}" for k, x, y in changed)
        raise CheckpointError(
            f"{where}: the run cannot continue with {pairs}; its saved state was made for the checkpoint's"
        )
    saved_bodies = [{k: v for k, v in b.items() if k != "source"} for b in ckpt["bodies"]]
    now_bodies = _describe_bodies(bodies)
    if saved_bodies != now_bodies:
        s = [(b["name"], b["obs_dim"], b["act_dim"]) for b in saved_bodies]
        n = [(b["name"], b["obs_dim"], b["act_dim"]) for b in now_bodies]
        keys = [f"env.{k}: checkpoint {saved.get('env', {}).get(k, [])!r} vs config {now['env'][k]!r}"
                for k in ("walkers", "xml_files") if saved.get("env", {}).get(k, []) != now["env"][k]]  # fmt: skip
        raise CheckpointError(
            f"{where}: the checkpoint's bodies (name, obs_dim, act_dim) {s} differ from the config's {n}"
            + (f" ({', '.join(keys)}); a run keeps its bodies: train others with --init-from" if keys else "")
        )


def load_policy_state(policy: torch.nn.Module, ckpt: dict[str, Any]) -> None:
    """``policy.load_state_dict`` with an error that says which checkpoint and model disagree."""
    try:
        policy.load_state_dict(ckpt["policy"], strict=True)
    except RuntimeError as exc:
        kind = ckpt["config"]["model"]["kind"]
        raise CheckpointError(
            f"{ckpt.get('path', 'checkpoint')}: weights (model.kind={kind!r}) do not fit this code's model: {exc}"
        ) from None


def restore_policy(ckpt: dict[str, Any] | str | Path, xml_substitutes: list[str] | None = None):
    """``(policy, obs_normalizer or None, config)`` rebuilt from a checkpoint (dict or path), in eval mode.

    The training bodies' MJCF files are found as :func:`mtnerve.config.config_from_dict` finds them,
    near the checkpoint; ``xml_substitutes`` (``mtnerve eval --xml``) stand in for one found nowhere."""
    if not isinstance(ckpt, dict):
        ckpt = load_checkpoint(ckpt)
    cfg = config_from_dict(ckpt["config"], warn_ignored=False, near=ckpt.get("path"), xml_substitutes=xml_substitutes)
    bodies = task_morphologies(cfg.env, body_nodes=cfg.model.body_nodes)
    check_compatible(ckpt, cfg, bodies)
    if cfg.algo in ("sac", "diayn"):
        from mtnerve.sac.policy import SACPolicy

        policy = SACPolicy(cfg, bodies)
    else:
        policy = build_model(cfg.model, bodies)
    load_policy_state(policy, ckpt)
    policy.eval()
    normalizer = None
    if ckpt.get("obs_normalizer") is not None:
        normalizer = ObsNormalizer(clip=cfg.ppo.obs_clip, contact_obs=observes_contacts(cfg.env))
        normalizer.load_state_dict(ckpt["obs_normalizer"])
    return policy, normalizer, cfg
