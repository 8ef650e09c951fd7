"""Size and disability transfer: the baselines of NerveNet's §4.2.1, and a transferred checkpoint.

A graph model (NerveNet, TreeNet) drives a larger or crippled body with its weights as they are:
``mtnerve eval --checkpoint RUN --env mtnerve/Centipede-8-v0``. An MLP cannot (its layers are sized
for one body), so the paper builds two baselines from a trained MLP for the new body:

- **MLPP** (pre-trained): the hidden layers are reused, a new input layer is initialised afresh, and
  the output layer is reused row by row (an actuator of the source keeps its row; a new one takes the
  mean of the source rows of its joint type, as MLPAA does, since a reused output layer of another
  size needs some such rule).
- **MLPAA** (activation assigning): the input layer's columns are copied by observation entry
  (``(joint name, feature)``, the root's features by name), the new entries' columns are zero; the
  hidden layers are copied; each actuator's output row, bias and log std are the source's where the
  joint name matches, else the mean over the source joints of the same type (stem: hip, ankle,
  body_yaw, ...). On a new body whose old entries read as the source's, the actions of the old
  actuators are the source's exactly (``tests/test_transfer.py``).
- **Random**: uniform actions in the action space (:func:`evaluate_random`).

:func:`transfer_checkpoint` writes the transferred MLP as an ordinary checkpoint of a run on the new
body (``<out>/checkpoints/ckpt_0000000.pt``), which ``mtnerve eval --checkpoint`` evaluates and
``mtnerve train --init-from`` fine-tunes; ``tools/transfer.py`` drives the whole study.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from mtnerve.assets import portable_path
from mtnerve.checkpoint import CheckpointError, body_records, load_checkpoint, restore_policy, save_checkpoint
from mtnerve.morphology import Morphology

METHODS: tuple[str, ...] = ("random", "mlpaa", "mlpp", "treenet", "nervenet")
MLP_METHODS: tuple[str, ...] = ("mlpp", "mlpaa")

__all__ = ["METHODS", "MLP_METHODS", "action_keys", "evaluate_random", "obs_keys", "transfer_checkpoint",
           "transfer_mlp", "transfer_state"]  # fmt: skip


# ---------------------------------------------------------------------- matching two bodies
def obs_keys(m: Morphology) -> list[tuple[str, str]]:
    """The name of each flat observation entry ``(obs_dim,)``: ``("root", feature)`` for the root's
    entries (whatever the root body is called), ``(joint name, "pos" | "vel")`` for a joint's."""
    keys: list[tuple[str, str]] = [("", "")] * m.obs_dim
    for seg in m.obs_layout:
        node = m.nodes[seg.node]
        owner = "root" if node.type == "root" else node.name
        for k, feature in zip(range(seg.start, seg.stop), seg.feature_names):
            keys[k] = (owner, feature)
    return keys


def action_keys(m: Morphology) -> list[tuple[str, str]]:
    """``(joint name, stem)`` of the joint each actuator drives, in actuator order ``(act_dim,)``."""
    return [(m.nodes[k].name, m.nodes[k].stem) for k in m.action_nodes]


def assign_columns(w_src: Tensor, src: Morphology, dst: Morphology) -> Tensor:
    """An input weight ``(h, src.obs_dim)`` → ``(h, dst.obs_dim)``: matched entries' columns copied,
    the others zero, so the new entries change nothing until training moves them."""
    where = {key: i for i, key in enumerate(obs_keys(src))}
    out = w_src.new_zeros(w_src.shape[0], dst.obs_dim)
    for j, key in enumerate(obs_keys(dst)):
        if key in where:
            out[:, j] = w_src[:, where[key]]
    return out


def assign_rows(rows: Tensor, src: Morphology, dst: Morphology) -> Tensor:
    """Per-actuator rows ``(src.act_dim, ...)`` → ``(dst.act_dim, ...)``: an actuator of the same joint
    name keeps its row, a new one takes the mean of the source rows of its joint stem (of all rows
    where the source has no joint of that stem)."""
    src_keys = action_keys(src)
    by_name = {name: i for i, (name, _) in enumerate(src_keys)}
    out = []
    for name, stem in action_keys(dst):
        if name in by_name:
            out.append(rows[by_name[name]])
            continue
        same = [i for i, (_, s) in enumerate(src_keys) if s == stem] or list(range(len(src_keys)))
        out.append(rows[same].mean(dim=0))
    return torch.stack(out)


def _linears(net: nn.Module) -> list[nn.Linear]:
    return [layer for layer in net.modules() if isinstance(layer, nn.Linear)]


def _transfer_net(
    src: nn.Module, dst: nn.Module, src_m: Morphology, dst_m: Morphology, method: str, per_actuator: bool
) -> None:
    """Fill ``dst`` (a fresh MLP for ``dst_m``) from ``src`` (one trained for ``src_m``), in place:
    hidden layers copied; the input layer assigned (``mlpaa``) or left fresh (``mlpp``); the output
    layer assigned by actuator when ``per_actuator`` (a policy), else copied (a value)."""
    s, d = _linears(src), _linears(dst)
    if len(s) != len(d) or len(s) < 2:
        raise ValueError(f"the source and target MLPs differ in depth ({len(s)} vs {len(d)} linear layers)")
    with torch.no_grad():
        if method == "mlpaa":
            d[0].weight.copy_(assign_columns(s[0].weight, src_m, dst_m))
            d[0].bias.copy_(s[0].bias)
        for a, b in zip(s[1:-1], d[1:-1]):
            b.weight.copy_(a.weight), b.bias.copy_(a.bias)
        if per_actuator:
            d[-1].weight.copy_(assign_rows(s[-1].weight, src_m, dst_m))
            d[-1].bias.copy_(assign_rows(s[-1].bias, src_m, dst_m))
        else:
            d[-1].weight.copy_(s[-1].weight), d[-1].bias.copy_(s[-1].bias)


def transfer_mlp(policy: nn.Module, task: int, dst: Morphology, method: str, seed: int = 0) -> nn.Module:
    """A single-body MLP policy (``model.kind=mlp``) for ``dst`` built from task ``task`` of ``policy``
    by ``method`` (``"mlpp"`` or ``"mlpaa"``, see the module docstring). Fresh layers (MLPP's input
    layers) are initialised as a new model would be, from ``torch.manual_seed(seed)``."""
    from mtnerve.models import build_model

    if method not in MLP_METHODS:
        raise ValueError(f"method must be one of {list(MLP_METHODS)}, got {method!r}")
    kind = getattr(policy, "kind", None)
    if kind != "mlp":
        raise ValueError(f"{method} transfers a model of kind 'mlp' (one MLP per body), not {kind!r}")
    src = policy.morphologies[task]
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        new = build_model(policy.cfg, [dst])
    _transfer_net(policy.pi[task], new.pi[0], src, dst, method, per_actuator=True)
    _transfer_net(policy.vf[task], new.vf[0], src, dst, method, per_actuator=False)
    with torch.no_grad():
        new.log_std[0].copy_(assign_rows(policy.log_std[task].detach(), src, dst))
    return new.eval()


# ---------------------------------------------------------------------- a transferred checkpoint
def transfer_state(ckpt: dict[str, Any] | str | Path, body: str, method: str, *, source_body: str | None = None,
                   seed: int = 0) -> dict[str, Any]:  # fmt: skip
    """The checkpoint (a plain-data dict, as :func:`mtnerve.checkpoint.save_checkpoint` writes) of an
    MLP run on the walker or family body ``body``, transferred by ``method`` from checkpoint ``ckpt``
    (its task named ``source_body``, by default its first). The observation statistics come along:
    they are per node type and feature, so they apply to any body."""
    from mtnerve.config import config_from_dict
    from mtnerve.envs.group import task_morphologies

    if not isinstance(ckpt, dict):
        ckpt = load_checkpoint(ckpt)
    policy, _, cfg = restore_policy(ckpt)
    names = [m.name for m in policy.morphologies]
    task = 0 if source_body is None else (names.index(source_body) if source_body in names else -1)
    if task < 0:
        raise CheckpointError(f"{ckpt.get('path', 'checkpoint')}: no task {source_body!r}; its bodies are {names}")
    data = copy.deepcopy(ckpt["config"])
    data["env"]["walkers"], data["env"]["xml_files"] = [body], []
    new_cfg = config_from_dict(data, warn_ignored=False, near=ckpt.get("path"))
    (dst,) = task_morphologies(new_cfg.env, body_nodes=new_cfg.model.body_nodes)
    new = transfer_mlp(policy, task, dst, method, seed)
    return {
        "iteration": 0,
        "global_step": 0,
        "config": new_cfg.to_dict(),
        "bodies": body_records(new_cfg.env, [dst]),
        "policy": new.state_dict(),
        "obs_normalizer": ckpt.get("obs_normalizer"),
        "transfer": {
            "method": method,
            "source": portable_path(ckpt["path"]) if ckpt.get("path") else "",
            "source_body": names[task],
            "source_step": int(ckpt.get("global_step", 0)),
            "seed": seed,
        },  # fmt: skip
    }


def transfer_checkpoint(ckpt: str | Path, body: str, method: str, out_dir: str | Path, **kwargs: Any) -> Path:
    """Write :func:`transfer_state` as checkpoint 0 of the run directory ``out_dir`` (which
    ``mtnerve eval --checkpoint`` and ``mtnerve train --init-from`` take); returns the file."""
    return save_checkpoint(transfer_state(ckpt, body, method, **kwargs), out_dir, 0, keep=1)


# ---------------------------------------------------------------------- the Random baseline
def evaluate_random(env_id: str, episodes: int = 100, seed: int = 0, max_steps: int | None = None):
    """Uniform random actions on ``env_id``: an :class:`mtnerve.evaluate.EvalResult` with episode
    ``i`` reset from ``seed + i`` and the actions drawn from ``numpy.random.default_rng(seed)``."""
    import gymnasium as gym

    from mtnerve.evaluate import EvalResult

    env = gym.make(env_id, disable_env_checker=True)
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    returns, lengths, distances = [], [], []
    try:
        for i in range(episodes):
            env.reset(seed=seed + i)
            total, steps, distance = 0.0, 0, 0.0
            while max_steps is None or steps < max_steps:
                _, reward, terminated, truncated, info = env.step(rng.uniform(low, high).astype(np.float32))
                total, steps, distance = total + float(reward), steps + 1, float(info.get("distance", distance))
                if terminated or truncated:
                    break
            returns.append(total), lengths.append(steps), distances.append(distance)
    finally:
        env.close()
    return EvalResult(env=env_id, returns=returns, lengths=lengths, distances=distances,
                      seeds=[seed + i for i in range(episodes)], deterministic=False, model="random",
                      dt=float(env.unwrapped.dt))  # fmt: skip
