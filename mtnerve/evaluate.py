"""Evaluation: run episodes of a loaded policy on a walker id or any MJCF body, with fixed seeds.

:func:`evaluate` runs ``episodes`` episodes one after another, episode ``i`` from
``env.reset(seed=seed + i)``, with deterministic (mean) actions unless asked otherwise, and returns
every episode's return, length and distance travelled. Episodes run one at a time, not batched, so
that each one is exactly the episode a user reproduces by hand with ``policy.act`` on one
observation (a batched forward can differ in the last float bits, which chaotic contacts amplify).

:func:`add_eval_arguments` and :func:`run_eval` are the ``mtnerve eval`` command; ``python -m
mtnerve.evaluate`` runs the same command on its own.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from mtnerve.config import ConfigError, check_env_options, parse_override
from mtnerve.inference import LoadedPolicy, UnsupportedBodyError, load_policy
from mtnerve.morphology import MorphologyError
from mtnerve.walkers import TerminationRule

__all__ = ["EvalError", "EvalResult", "add_eval_arguments", "evaluate", "make_eval_env", "run_eval"]


class EvalError(ValueError):
    """An evaluation that cannot run: unknown env id, an env without a body description, bad arguments."""


@dataclass
class EvalResult:
    """Per-episode outcomes of one evaluation (episode ``i`` was reset with seed ``seeds[i]``)."""

    env: str
    returns: list[float]
    lengths: list[int]
    distances: list[float]
    seeds: list[int]
    mass_scale: float = 1.0
    strength_scale: float = 1.0
    deterministic: bool = True
    mass_bodies: list[str] | None = None  # the bodies mass_scale applied to (None: all)
    checkpoint: str = ""
    model: str = ""
    dt: float = 0.0  # seconds per control step of the env
    generic: bool = (
        False  # mtnerve/Walker-v0 on an MJCF file with the default rule: no termination but non-finite states
    )
    frame_skip: int | None = None  # physics steps per control step (None: not recorded)
    termination: dict | None = None  # the fall rule's fields that are set ({}: no fall rule; None: not recorded)
    run_options: dict = field(default_factory=dict)  # the run's env options for this body, the scales aside
    env_options: dict = field(default_factory=dict)  # --env-option's, over the run's
    extra: dict = field(default_factory=dict)

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths))

    @property
    def std_length(self) -> float:
        return float(np.std(self.lengths))

    @property
    def mean_distance(self) -> float:
        return float(np.mean(self.distances))

    @property
    def std_distance(self) -> float:
        return float(np.std(self.distances))

    def to_dict(self) -> dict:
        d = _json_safe(asdict(self))  # Hopper's torso_z_range ends at inf, which strict JSON cannot write
        d.update(mean_return=self.mean_return, std_return=self.std_return, mean_length=self.mean_length,
                 std_length=self.std_length, mean_distance=self.mean_distance, std_distance=self.std_distance)  # fmt: skip
        return d

    @property
    def _mass_where(self) -> str:
        return "" if self.mass_bodies is None else f" on {', '.join(self.mass_bodies)}"

    def options_text(self) -> str:
        """The task the episodes ran, beyond the scales: ``frame skip 4 (control step 0.008 s); fall rule
        max_abs_pitch=0.2, ...; the run's env options: ctrl_cost=0.1`` (and ``--env-option``'s, if any)."""
        parts = []
        if self.frame_skip is not None:
            parts.append(f"frame skip {self.frame_skip} (control step {self.dt:g} s)")
        if self.termination is not None:
            rule = _options_text(self.termination, dotted=False)
            parts.append(f"fall rule {rule}" if rule else "no fall rule")
        parts.append(f"the run's env options: {_options_text(self.run_options) or 'none'}")
        if self.env_options:
            parts.append(f"--env-option: {_options_text(self.env_options)}")
        return "; ".join(parts)

    def summary(self) -> str:
        n = len(self.returns)
        mode = "deterministic" if self.deterministic else "stochastic"
        return "\n".join([
            f"env: {self.env} (mass x{self.mass_scale:g}{self._mass_where}, strength x{self.strength_scale:g}); "
            f"{n} episode{'s' if n != 1 else ''}, seed{'s' if n != 1 else ''} "
            f"{self.seeds[0]}{f'..{self.seeds[-1]}' if n != 1 else ''}, {mode} actions",
            f"options:  {self.options_text()}",
            f"return:   {self.mean_return:10.2f} ± {self.std_return:.2f}",
            f"length:   {self.mean_length:10.1f} ± {self.std_length:.1f} steps",
            f"distance: {self.mean_distance:10.3f} ± {self.std_distance:.3f} m",
        ] + ([
            f"note: the generic env of an MJCF file (control step {self.dt:g} s; the walkers' is 0.008 s): an episode "
            "ends only at the time limit or on a non-finite state, so the return is mostly the alive bonus; "
            "a walker's own termination and costs come with --env mtnerve/Walker-<Name>-v0",
        ] if self.generic else []))  # fmt: skip


def _value_text(value) -> str:
    """An option's value as a config writes it: ``0.1``, ``[0.7, inf]``, ``{head_tip: 1.1}``, ``true``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value_text(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_value_text(v)}" for k, v in value.items()) + "}"
    return "null" if value is None else str(value)


def _options_text(options: dict, dotted: bool = True) -> str:
    """``{"frame_skip": 5, "termination": {"min_root_up": 0}}`` → ``frame_skip=5, termination.min_root_up=0``
    (``dotted``: a mapping's entries by their dotted keys, as ``--env-option`` takes them)."""
    items = []
    for key, value in options.items():
        if dotted and isinstance(value, dict) and value:
            items += [f"{key}.{k}={_value_text(v)}" for k, v in value.items()]
        else:
            items.append(f"{key}={_value_text(value)}")
    return ", ".join(items)


def _json_safe(value):
    """``value`` with every non-finite float as None (no bound), so that ``json.dumps`` writes strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _set_fields(rule: TerminationRule) -> dict:
    """The fields of a fall rule that differ from the default (none of which ends an episode)."""
    default = TerminationRule()
    return {f.name: getattr(rule, f.name) for f in fields(rule) if getattr(rule, f.name) != getattr(default, f.name)}


_SCALES = ("mass_scale", "mass_bodies", "strength_scale")  # an evaluation's own, never the run's


def _run_options(policy: LoadedPolicy, name: str) -> dict:
    """The run's environment options for the body ``name`` (``env.env_kwargs`` and its ``env.body_kwargs``), the
    scales aside."""
    return {k: v for k, v in policy.config.env.options(name).items() if k not in _SCALES}


def make_eval_env(
    policy: LoadedPolicy,
    env_id: str | None = None,
    xml_file: str | Path | None = None,
    *,
    mass_scale: float = 1.0,
    strength_scale: float = 1.0,
    mass_bodies: Sequence[str] | None = None,
    env_options: dict | None = None,
    **kwargs,
) -> gym.Env:
    """The environment to evaluate ``policy`` on: a registered id, or ``mtnerve/Walker-v0`` on an MJCF file.

    The run's ``env.env_kwargs`` (e.g. a control cost) and the ``env.body_kwargs`` of the body of this
    name (a walker's, or the MJCF file's stem) apply as in training, except the scales, which are this
    call's (``mass_bodies``: the bodies ``mass_scale`` applies to, None for all); ``env_options``
    (``mtnerve eval --env-option``) go over both. Raises :class:`EvalError` for an unknown id, an env
    that is not an mtnerve walker env or an option the body refuses,
    :class:`~mtnerve.morphology.MorphologyError` for an MJCF body mtnerve cannot read, and
    :class:`UnsupportedBodyError` for a body the model cannot drive.
    """
    from mtnerve.envs import GENERIC_ENV_ID

    if (env_id is None) == (xml_file is None):
        raise EvalError("give exactly one of an env id or an MJCF file")
    if xml_file is not None:
        name = Path(xml_file).stem
    else:
        name = (gym.registry[env_id].kwargs or {}).get("walker", "") if env_id in gym.registry else ""
    opts = _run_options(policy, name)
    if env_options:
        check_env_options(env_options, "--env-option")
        opts.update(env_options)
    opts.update(mass_scale=mass_scale, strength_scale=strength_scale, body_nodes=policy.config.model.body_nodes)
    if mass_bodies is not None:
        opts["mass_bodies"] = list(mass_bodies)
    opts.update(kwargs)
    if xml_file is not None:
        if not Path(xml_file).is_file():
            raise EvalError(f"{xml_file}: no such MJCF file")
        env_id, opts["xml_file"] = GENERIC_ENV_ID, str(xml_file)
    elif env_id == GENERIC_ENV_ID:
        raise EvalError(f"{GENERIC_ENV_ID} needs a body: give the MJCF file with --xml PATH")
    if env_id not in gym.registry:
        from mtnerve.bodies import FAMILIES, parse_body_name

        # The family ids (one per size) would swamp the list: they are named by their pattern.
        known = sorted(k for k in gym.registry if k.startswith("mtnerve/") and parse_body_name(k[8:-3]) is None)
        known += [f"mtnerve/{f}-<N>-v0" for f in FAMILIES]
        raise EvalError(f"unknown env id {env_id!r}; mtnerve's ids are {known} (any MJCF body: --xml PATH)")
    if not gym.registry[env_id].entry_point.startswith("mtnerve."):  # type: ignore[union-attr]
        raise EvalError(
            f"{env_id!r} is not an mtnerve walker env (its observations carry no body graph); "
            "evaluate its MJCF file with --xml PATH instead"
        )
    try:
        env = gym.make(env_id, disable_env_checker=True, **opts)
    except MorphologyError:
        raise
    except ValueError as exc:  # an option the body refuses, e.g. mass_bodies naming no body of it
        raise EvalError(f"{env_id}: {exc}") from exc
    try:
        policy.check(env.unwrapped.morphology)
    except UnsupportedBodyError:
        env.close()
        raise
    return env


def run_episode(
    policy: LoadedPolicy,
    env: gym.Env,
    seed: int,
    *,
    deterministic: bool = True,
    max_steps: int | None = None,
    generator: torch.Generator | None = None,
    on_frame=None,
) -> tuple[float, int, float]:
    """One episode from ``env.reset(seed=seed)``: ``(return, length, distance)``.

    Ends at termination, the env's time limit, or ``max_steps``. ``on_frame(env)`` is called after the
    reset and after every step (for rendering).
    """
    morph = env.unwrapped.morphology
    low, high = env.action_space.low, env.action_space.high
    obs, info = env.reset(seed=seed)
    if on_frame is not None:
        on_frame(env)
    total, steps, distance = 0.0, 0, float(info.get("distance", 0.0))
    while max_steps is None or steps < max_steps:
        action = policy.act(obs, morph, deterministic, low=low, high=high, generator=generator)
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        steps += 1
        distance = float(info.get("distance", distance))
        if on_frame is not None:
            on_frame(env)
        if terminated or truncated:
            break
    return total, steps, distance


def evaluate(
    policy: LoadedPolicy | str | Path,
    env_id: str | None = None,
    xml_file: str | Path | None = None,
    *,
    episodes: int = 5,
    seed: int = 0,
    mass_scale: float = 1.0,
    strength_scale: float = 1.0,
    mass_bodies: Sequence[str] | None = None,
    deterministic: bool = True,
    max_steps: int | None = None,
    env_options: dict | None = None,
) -> EvalResult:
    """Run ``episodes`` episodes of ``policy`` (a LoadedPolicy or a checkpoint path) on ``env_id`` or ``xml_file``.

    Episode ``i`` starts from ``reset(seed=seed + i)``; stochastic actions draw from a torch generator
    seeded with ``seed``, so a stochastic evaluation is reproducible too. ``env_options`` are
    environment options over the run's own (:func:`make_eval_env`).
    """
    if episodes < 1:
        raise EvalError(f"episodes must be at least 1, got {episodes}")
    if not isinstance(policy, LoadedPolicy):
        policy = load_policy(policy)
    env = make_eval_env(
        policy, env_id, xml_file, mass_scale=mass_scale, strength_scale=strength_scale, mass_bodies=mass_bodies,
        env_options=env_options,
    )  # fmt: skip
    gen = None if deterministic else torch.Generator().manual_seed(seed)
    returns, lengths, distances = [], [], []
    try:
        for i in range(episodes):
            r, n, d = run_episode(
                policy, env, seed + i, deterministic=deterministic, max_steps=max_steps, generator=gen
            )
            returns.append(r), lengths.append(n), distances.append(d)
    finally:
        env.close()
    return EvalResult(
        env=str(env_id if env_id is not None else xml_file),
        returns=returns,
        lengths=lengths,
        distances=distances,
        seeds=[seed + i for i in range(episodes)],
        mass_scale=mass_scale,
        strength_scale=strength_scale,
        deterministic=deterministic,
        mass_bodies=None if mass_bodies is None else list(mass_bodies),
        checkpoint=policy.path,
        model=policy.model_kind,
        dt=float(env.unwrapped.dt),
        generic=xml_file is not None and env.unwrapped.termination == TerminationRule(),
        frame_skip=int(env.unwrapped.frame_skip),
        termination=_set_fields(env.unwrapped.termination),
        run_options=_run_options(policy, env.unwrapped.morphology.name),
        env_options=dict(env_options or {}),
    )


# ---------------------------------------------------------------------- the `mtnerve eval` command
def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def _count(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text}")
    return value


def add_eval_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of ``mtnerve eval`` (see :func:`run_eval`)."""
    parser.add_argument("--checkpoint", required=True, type=Path, help="checkpoint file, or a run dir (its newest)")
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("--env", metavar="ID", help="gymnasium id, e.g. mtnerve/Walker-Hopper-v0")
    target.add_argument("--xml", type=Path, metavar="PATH", help="any MJCF body (zero-shot for graph models)")
    parser.add_argument("--episodes", type=_count, default=5, help="episodes to run (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="episode i resets with seed S+i (default 0)")
    parser.add_argument("--mass-scale", type=_positive, default=1.0, help="multiply every body's mass and inertia")
    parser.add_argument("--mass-bodies", nargs="+", metavar="BODY", help="scale only these bodies' mass (e.g. torso)")
    parser.add_argument("--strength-scale", type=_positive, default=1.0, help="multiply every actuator's gear")
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of the Gaussian mean")
    parser.add_argument("--skill", type=int, metavar="Z", help="the skill of a skill-conditioned (DIAYN) policy")
    parser.add_argument("--max-steps", type=_count, help="cut episodes after this many steps (default: env limit)")
    parser.add_argument("--json", action="store_true", help="print the per-episode results as one JSON object")
    parser.add_argument(
        "--env-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an environment option over the run's own (YAML value; repeatable), e.g. frame_skip=5 or "
        "termination.torso_z_range=[0.2,1.0] (docs/custom-bodies.md)",
    )
    return parser


def parse_env_options(items: list[str]) -> dict:
    """``["frame_skip=5", "termination.torso_z_range=[0.2,1.0]"]`` → ``{"frame_skip": 5, "termination":
    {"torso_z_range": [0.2, 1.0]}}`` (values read as YAML, dotted keys nest)."""
    out: dict = {}
    for text in items:
        path, value = parse_override(text)
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--env-option {text}: {part} is already set to a value, not a mapping")
        node[path[-1]] = value
    return out


def run_eval(args: argparse.Namespace) -> int:
    """``mtnerve eval``: print mean ± std return, length and distance. 0 on success, 2 (message on
    stderr, no traceback) for a checkpoint, env or body that cannot be used."""
    from mtnerve.checkpoint import CheckpointError

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks, one observation per forward: more threads only contend
    try:
        env_options = parse_env_options(args.env_option)
        policy = load_policy(args.checkpoint, [args.xml] if args.xml is not None else None)
        if args.skill is not None or policy.skills:
            if policy.skills and args.skill is None:
                raise EvalError(f"the checkpoint's policy has {policy.skills} skills: choose one with --skill Z "
                                f"(0..{policy.skills - 1})")  # fmt: skip
            if not policy.skills:
                raise EvalError(f"--skill {args.skill}: the checkpoint's policy has no skills (not a DIAYN run)")
            if not 0 <= args.skill < policy.skills:
                raise EvalError(f"--skill {args.skill}: the policy has skills 0..{policy.skills - 1}")
            policy.skill = args.skill
        result = evaluate(
            policy,
            env_id=args.env,
            xml_file=args.xml,
            episodes=args.episodes,
            seed=args.seed,
            mass_scale=args.mass_scale,
            mass_bodies=args.mass_bodies,
            strength_scale=args.strength_scale,
            deterministic=not args.stochastic,
            max_steps=args.max_steps,
            env_options=env_options,
        )
    except (CheckpointError, ConfigError, EvalError, MorphologyError, UnsupportedBodyError) as exc:
        print(f"mtnerve eval: error: {exc}", file=sys.stderr)
        return 2
    finally:
        torch.set_num_threads(threads)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        skill = f", skill {policy.skill} of {policy.skills}" if policy.skills else ""
        algo = f", algo {policy.config.algo}" if policy.config.algo != "ppo" else ""
        print(f"checkpoint: {policy.path} (model {policy.model_kind}{algo}, step {policy.global_step}{skill})")
        print(result.summary())
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="mtnerve eval", description="Evaluate a checkpoint on a walker or any MJCF body."
    )
    return run_eval(add_eval_arguments(parser).parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
