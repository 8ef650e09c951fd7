"""Typed configuration of a training run, read from ``configs/*.yaml`` with strict validation.

A YAML file maps onto :class:`Config` section by section (``model``, ``ppo``, ``env``, ``train``,
``wandb``). Unknown keys, wrong types and out-of-range values are refused before any work starts,
and every error names the offending key (``ppo.lr: expected a number, got 'fast'``). Dotted
overrides (``ppo.lr=1e-4``) are applied to the raw mapping first and validated the same way.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import os
import re
import types
import typing
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mtnerve.assets import locate_xml, portable_path, resolve_asset, search_dirs
from mtnerve.envs.walker_env import WalkerEnv
from mtnerve.fast.propagation import SUPPORTED, Variant
from mtnerve.files import atomic_write_bytes
from mtnerve.models.config import LAYER_LISTS, MLP_KINDS, MODEL_CHOICES, MODEL_KINDS, ModelConfig, ignored_options
from mtnerve.walkers import WALKERS, TerminationRule


class ConfigError(ValueError):
    """A configuration the run refuses. The message starts with the dotted key at fault."""


@dataclass
class PPOConfig:
    """The PPO update (the loss is written out in mtnerve/ppo/ppo.py). Defaults are NerveNet's (paper
    Table 4 and its code).

    steps_per_env: control steps each environment collects per iteration; the batch is
        ``steps_per_env × envs_per_walker × number of bodies`` samples.
    epochs: passes over the iteration's batch.
    minibatch_size: samples per gradient step; minibatches mix bodies and time steps, with the same
        number of samples of every body when the bodies have equal sample counts and the size is a
        multiple of the number of bodies (otherwise a random mix).
    gamma: discount factor of the returns and of GAE.
    gae_lambda: λ of generalised advantage estimation.
    clip_coef: ε of the clipped surrogate, the ratio kept within ``1 ± ε`` (and the value clip's range
        under ``clip_value_loss``).
    clip_value_loss: clip the value update around the old values by ``clip_coef`` (PPO2 style).
    ent_coef: weight of the entropy bonus in the loss.
    vf_coef: weight of the value loss in the loss.
    max_grad_norm: the gradients are clipped to this global norm before each Adam step.
    lr: Adam's learning rate at the start of the run.
    lr_schedule: "linear" (anneal to 0 over the run), "kl_adaptive" (NerveNet: ÷1.5 when the
        iteration's KL > 2·target_kl, ×1.5 when < target_kl/2, within [lr_min, lr_max]) or "constant".
    lr_min / lr_max: the bounds of the "kl_adaptive" schedule (no other schedule reads them).
    target_kl: the KL the "kl_adaptive" schedule and ``kl_early_stop`` aim at (nothing else reads it).
    kl_early_stop: stop an iteration's epochs once the approximate KL exceeds 1.5·target_kl.
    value_warmup_iterations: the run's first this many iterations train only the value function
        (the parameters of the model's ``value_modules``); the policy, and so the actions, stay as
        they start. For fine-tuning (``--init-from``) on a body whose value network starts fresh:
        without it the first updates follow advantages of an untrained value function. The steps
        count towards ``total_steps``; 0 (the default) turns it off.
    adam_eps: Adam's epsilon.
    norm_adv: normalise the advantages over each minibatch to mean 0 and std 1.
    task_weighting: "task" (each body's mean loss weighted equally, as NerveNet averages per-task
        gradients) or "sample" (every sample weighted equally).
    norm_obs / norm_reward: observation normalisation per (node type, feature slot) and reward
        scaling per body by the running std of the discounted return.
    obs_clip: normalised observations are clipped to ``±obs_clip`` (with ``norm_obs``).
    reward_clip: scaled rewards are clipped to ``±reward_clip`` (with ``norm_reward``).
    """

    steps_per_env: int = 256
    epochs: int = 10
    minibatch_size: int = 64
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_coef: float = 0.2
    clip_value_loss: bool = False
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 5.0
    lr: float = 3e-4
    lr_schedule: str = "linear"
    lr_min: float = 1e-5
    lr_max: float = 1e-2
    target_kl: float = 0.01
    kl_early_stop: bool = False
    value_warmup_iterations: int = 0
    adam_eps: float = 1e-5
    norm_adv: bool = True
    task_weighting: str = "task"
    norm_obs: bool = True
    norm_reward: bool = True
    obs_clip: float = 10.0
    reward_clip: float = 10.0


@dataclass
class SACConfig:
    """Soft Actor-Critic (``algo: sac``; the update is written out in mtnerve/sac/sac.py). Defaults are
    Stable-Baselines3's and CleanRL's, with SB3 zoo's 10k random steps on the MuJoCo bodies.

    gamma: discount factor of the soft Bellman target.
    tau: Polyak rate of the target critics.
    lr: Adam's learning rate, for the actor, the critics and the temperature alike.
    batch_size: transitions of each body per gradient step.
    buffer_size: transitions each body's replay buffer holds (the oldest are overwritten).
    learning_starts: env steps of each body taken with uniform random actions before the first
        gradient step (they fill the buffers; counted in ``total_steps``).
    updates_per_step: gradient steps per env step of a body (the update-to-data ratio): with
        ``envs_per_walker`` n, each control step of every env runs ``n · updates_per_step`` of them.
    hidden: hidden widths of the actor and of each twin critic (ReLU MLPs, the SAC standard).
    alpha: the entropy temperature α: its starting value when learned, else its fixed value.
    learn_alpha: tune α towards the target entropy (SB3's ``ent_coef="auto"``).
    target_entropy: the entropy α is tuned towards; null: ``−|A|`` of each body.
    steps_per_iteration: control steps of every env between two metrics rows (an "iteration":
        ``train.checkpoint_every`` counts them).
    save_buffer: write the replay buffers beside each checkpoint (``replay/``), so that ``--resume``
        continues exactly; without them a resume refills each buffer under the current policy.
    critic: "mlp" (twin MLP Qs of ``hidden`` per body on the observation and the action, the default:
        NerveNet's value is an MLP too, and a critic never judges an unseen body) or "graph" (twin graph
        networks of the actor's model over every body, each joint's action an input of its node, a
        pooled readout; graph actors only).
    """

    gamma: float = 0.99
    tau: float = 0.005
    lr: float = 3e-4
    batch_size: int = 256
    buffer_size: int = 1_000_000
    learning_starts: int = 10_000
    updates_per_step: float = 1.0
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    alpha: float = 1.0
    learn_alpha: bool = True
    target_entropy: float | None = None
    steps_per_iteration: int = 1000
    save_buffer: bool = True
    critic: str = "mlp"


@dataclass
class DIAYNConfig:
    """DIAYN (``algo: diayn``: skills without a reward, Eysenbach et al. 2019), SAC underneath with the
    ``sac:`` section's settings but its temperature: see mtnerve/diayn/skills.py.

    skills: K, the number of skills; z is drawn uniformly for each episode and held through it.
    alpha: SAC's temperature, fixed (the paper's 0.1); ``sac.alpha`` and ``sac.learn_alpha`` are not read.
    prior: what the discriminator q(z | s′) sees of a state: "obs" (the body's whole observation),
        "xvel_height" (the torso's forward velocity and height, for the planar walkers) or "xy" (a
        free-floating root's world x and y from the simulator's qpos, which the observation leaves out:
        the paper's prior for Ant).
    hidden: hidden widths of the discriminator (a ReLU MLP per body).
    lr: Adam's learning rate of the discriminator.
    finetune_skill: null, or a skill Z to fine-tune on the walker's own reward (the paper's §4.2): every
        episode takes Z, SAC learns from the env's reward, the discriminator rests. Start such a run
        from a DIAYN run's weights with ``--init-from``; it then acts with that policy from its first
        step (``sac.learning_starts`` only delays the updates).
    """

    skills: int = 20
    alpha: float = 0.1
    prior: str = "obs"
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    lr: float = 3e-4
    finetune_skill: int | None = None


ALGOS = ("ppo", "sac", "diayn")
SECTIONS = {"ppo": ("ppo",), "sac": ("sac",), "diayn": ("sac", "diayn")}  # each learner's own sections
DIAYN_PRIORS = ("obs", "xvel_height", "xy")


@dataclass
class EnvConfig:
    """The bodies trained on: bundled walkers by name and/or any MJCF files (tasks in that order).

    walkers: bundled bodies by name (the five walkers, docs/bodies.md); each is one task.
    xml_files: paths of MJCF files, each one more task on the generic env ``mtnerve/Walker-v0`` and
        named by its file's stem. ``gymnasium:NAME`` is gymnasium's own MuJoCo asset ``NAME``
        (``gymnasium:ant.xml``), wherever gymnasium is installed. A run stores each in a portable form
        (``gymnasium:NAME``, or relative to the directory it was started from) and finds it again
        under the working directory, the run directory or one of its parents (mtnerve/assets.py).
    envs_per_walker: environments per body, the same for every body (equal timesteps per task).
    env_kwargs: keyword arguments passed to every environment (e.g. ``ctrl_cost``, ``mass_scale``;
        ``contact_obs: true`` adds each node's clipped contact forces to the observation, docs/bodies.md).
    body_kwargs: options for one body, keyed by its name (a walker's, or an MJCF file's stem), over
        ``env_kwargs``: a user's body's fall rule (``termination``), control step (``frame_skip``)
        and costs, e.g. ``{ant: {frame_skip: 5, termination: {torso_z_range: [0.2, 1.0]}}}``
        (docs/custom-bodies.md). ``mtnerve eval`` applies them to the body of that name.
    """

    walkers: list[str] = field(default_factory=lambda: list(WALKERS))
    xml_files: list[str] = field(default_factory=list)
    envs_per_walker: int = 2
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    body_kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)

    def task_names(self) -> list[str]:
        """The name of each task (body), in task order: the walkers, then the MJCF files' stems."""
        return list(self.walkers) + [Path(x).stem for x in self.xml_files]

    def options(self, name: str) -> dict[str, Any]:
        """The environment options of the body ``name``: ``env_kwargs`` updated by its ``body_kwargs``."""
        return {**self.env_kwargs, **self.body_kwargs.get(name, {})}

    @property
    def num_tasks(self) -> int:
        return len(self.walkers) + len(self.xml_files)

    @property
    def num_envs(self) -> int:
        return self.num_tasks * self.envs_per_walker


@dataclass
class TrainConfig:
    """Run length and housekeeping.

    total_steps: environment steps summed over all bodies; rounded up to whole control steps of
        every environment (a multiple of ``env.num_envs``).
    init_fresh: with ``--init-from``, the parameters (names or module prefixes, e.g. ``[log_std]``)
        not copied from the checkpoint: they start at their fresh initialisation (for ``log_std``,
        ``model.init_log_std``, so a fine-tuned policy explores as a new one does). A name that
        matches no parameter of the model is refused. A run without ``--init-from`` ignores it.
    checkpoint_every: iterations between checkpoints (one is always written at the end).
    keep_checkpoints: how many of the newest checkpoints stay on disk.
    seed: seeds the weights, the action noise, the minibatch order and each environment's resets.
    torch_threads: ``torch.set_num_threads`` for the PPO update (and everything but the rollout).
        More than 1 pays only on an otherwise idle machine: each of the update's parallel regions
        waits for its slowest thread, so beside one other busy process a 2-thread update runs several
        times slower than a 1-thread one (docs/benchmarks.md, ``tools/bench_threads.py``).
    rollout_threads: torch threads while collecting the rollout. Its forwards are small (one graph
        per env) and gain nothing from more threads, while idle OpenMP workers spin against MuJoCo's
        stepping threads; 1 is fastest.
    env_threads: threads stepping the environments: each body's envs are one MuJoCo ``Batch``
        stepped on this many threads (:class:`mtnerve.envs.batched.WalkerBatch`; envs that cannot
        batch step on this many Python threads, :class:`mtnerve.envs.group.EnvStepper`). The
        rollout is the same for any value. Worth setting to the number of cores the run may use.
    progress: show a progress bar (metres per episode of each body) and, at the end of the run, a
        table of each body's return, metres and episode length (mtnerve/progress.py).
    precision: "float32", or "bfloat16" to run the default graph network's propagation (NerveNet,
        TreeNet; forward and backward) in the PPO update with bfloat16 matmuls and float32
        accumulation; states, weights and Adam stay float32, and everything else (input, output and
        value networks, other network variants, the MLP baselines, the rollout) exact float32 (see
        mtnerve/precision.py). Pays on CPUs with AMX / AVX512-BF16; on other AVX-512 CPUs it runs
        emulated and slower (the run warns), and without AVX-512 it changes nothing.
    device: where the PPO update runs: "auto" (the GPU where torch sees one, else the CPU), "cpu",
        "cuda" or "cuda:N". On a GPU the update runs in PyTorch ops (the C++ kernels are CPU-only);
        under torchrun "cuda" means each rank's own GPU (``LOCAL_RANK``). Checkpoints are written on
        the CPU, so a run continues or evaluates on either.
    rollout_device: where the rollout's policy forwards run ("cpu", "auto", "cuda[:N]"): the CPU by
        default, since one control step's forward is small and MuJoCo steps on the CPU; a copy of
        the weights follows each update there when it differs from ``device``.
    """

    total_steps: int = 1_000_000
    seed: int = 0
    init_fresh: list[str] = field(default_factory=list)
    torch_threads: int = 1
    rollout_threads: int = 1
    env_threads: int = 1
    checkpoint_every: int = 10
    keep_checkpoints: int = 3
    progress: bool = True
    precision: str = "float32"
    device: str = "auto"
    rollout_device: str = "cpu"


@dataclass
class WandbConfig:
    """Weights & Biases logging; a run's ``metrics.jsonl`` holds the same figures either way.

    mode: "online", "offline" or "disabled"; null means the ``WANDB_MODE`` environment variable, else
        "offline" (no account or network needed).
    project: the wandb project.
    entity: the wandb entity (user or team); null means wandb's default.
    name: the wandb run name; null means the run directory's name.
    """

    mode: str | None = None
    project: str = "mtnerve"
    entity: str | None = None
    name: str | None = None


@dataclass
class Config:
    """A run: the learner (``algo``: "ppo", "sac" or "diayn") with its own sections, the model, bodies and
    housekeeping."""

    algo: str = "ppo"
    model: ModelConfig = field(default_factory=ModelConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    diayn: DIAYNConfig = field(default_factory=DIAYNConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    wandb: WandbConfig = field(default_factory=WandbConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain data, as a run stores it: the MJCF files in their portable form (:func:`portable_path`),
        so a saved config or checkpoint holds no path of this machine's."""
        d = asdict(self)
        d["env"]["xml_files"] = [portable_path(x) for x in self.env.xml_files]
        # Only the chosen learner's sections: the others' settings would read as if they did something.
        for section in ("ppo", "sac", "diayn"):
            if section not in SECTIONS[self.algo]:
                del d[section]
        if self.algo == "ppo":
            del d["algo"]  # a PPO run's config reads as it did before there was a choice
        return d

    @property
    def batch_steps(self) -> int:
        """Environment steps per full iteration, summed over all bodies."""
        return self.ppo.steps_per_env * self.env.num_envs


# ---------------------------------------------------------------------- building from plain data
def _type_name(tp: Any) -> str:
    return {int: "an integer", float: "a number", bool: "true/false", str: "a string"}.get(tp, str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp`` (int, float, bool, str, list[...], dict, X | None)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], key)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        (item_tp,) = typing.get_args(tp)
        return [_coerce(v, item_tp, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            # Accept integers written as floats (1e6, 2.0e5).
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {tp}")


def _build(cls: type, data: Any, prefix: str) -> Any:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        raise ConfigError(f"{key}: unknown key; {cls.__name__} has {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _build(tp, value, key)
        else:
            kwargs[name] = _coerce(value, tp, key)
    return cls(**kwargs)


def check_env_options(options: dict[str, Any], key: str) -> None:
    """Refuse an environment option ``WalkerEnv`` does not take, or a ``termination`` it cannot read,
    naming ``key.<option>``. The options go to gym.make (its max_episode_steps) and on to WalkerEnv
    (its keyword-only options); the rollout sets body_nodes and the env checker itself."""
    params = inspect.signature(WalkerEnv.__init__).parameters
    known = sorted(
        [k for k, param in params.items() if param.kind is inspect.Parameter.KEYWORD_ONLY and k != "body_nodes"]
        + ["max_episode_steps"]
    )
    for k in options:
        if k not in known:
            raise ConfigError(f"{key}.{k}: not an environment option; the options are {known}")
    rule = options.get("termination")
    if isinstance(rule, dict):
        fields = sorted(f.name for f in dataclasses.fields(TerminationRule))
        for k in rule:
            if k not in fields:
                raise ConfigError(f"{key}.termination.{k}: not a termination rule field; the fields are {fields}")
    elif rule is not None:
        raise ConfigError(f"{key}.termination: expected a mapping of rule fields, got {rule!r}")


def _check_sac(cfg: Config, need) -> None:
    """What ``algo: sac`` needs of its section, the model and the run."""
    s, t = cfg.sac, cfg.train
    need(0.0 <= s.gamma <= 1.0, "sac.gamma", f"must be in [0, 1], got {s.gamma}")
    need(0.0 < s.tau <= 1.0, "sac.tau", f"must be in (0, 1], got {s.tau}")
    need(s.lr > 0.0, "sac.lr", f"must be positive, got {s.lr}")
    need(s.batch_size > 0, "sac.batch_size", f"must be positive, got {s.batch_size}")
    need(
        s.buffer_size >= s.batch_size,
        "sac.buffer_size",
        f"must hold at least one batch ({s.batch_size}), got {s.buffer_size}",
    )
    need(s.learning_starts >= 0, "sac.learning_starts", f"must be 0 or more, got {s.learning_starts}")
    need(s.updates_per_step > 0.0, "sac.updates_per_step", f"must be positive, got {s.updates_per_step}")
    need(bool(s.hidden) and all(h > 0 for h in s.hidden), "sac.hidden", f"needs positive widths, got {s.hidden}")
    need(s.alpha > 0.0, "sac.alpha", f"must be positive, got {s.alpha}")
    need(s.steps_per_iteration > 0, "sac.steps_per_iteration", f"must be positive, got {s.steps_per_iteration}")
    # The actor: SAC's standard MLP (sac.hidden) per body, or a graph model whose output network gives
    # each joint its mean and its log std (NerveNet, TreeNet, the transformer). The MLP baselines that
    # share layers have no such head yet.
    need(cfg.model.kind in ("mlp", "nervenet", "treenet", "transformer"), "model.kind",
         f"algo: sac drives 'mlp' (SAC's ReLU MLP of sac.hidden per body) or a graph model ('nervenet', "
         f"'treenet', 'transformer'), got {cfg.model.kind!r}")  # fmt: skip
    need(cfg.model.kind == "mlp" or cfg.model.log_std == "state", "model.log_std",
         "a graph actor of algo: sac needs 'state' (its output network gives each joint its mean and its log std), "
         f"got {cfg.model.log_std!r}")  # fmt: skip
    need(s.critic in ("mlp", "graph"), "sac.critic", f"must be 'mlp' or 'graph', got {s.critic!r}")
    need(s.critic == "mlp" or cfg.model.kind != "mlp", "sac.critic",
         "'graph' is a graph model's critic: it needs a graph actor (model.kind nervenet, treenet or transformer)")  # fmt: skip
    need(t.precision == "float32", "train.precision", "algo: sac runs in float32")
    need(t.device in ("auto", "cpu") and t.rollout_device == "cpu", "train.device",
         "algo: sac runs on the CPU so far")  # fmt: skip


def _check_values(cfg: Config) -> None:
    """Range checks; each error names its key."""

    def need(ok: bool, key: str, msg: str) -> None:
        if not ok:
            raise ConfigError(f"{key}: {msg}")

    def choice(value: Any, options: tuple | list, key: str) -> None:
        need(value in options, key, f"must be one of {list(options)}, got {value!r}")

    p, e, t, m = cfg.ppo, cfg.env, cfg.train, cfg.model
    if cfg.algo in ("sac", "diayn"):
        _check_sac(cfg, need)
    if cfg.algo == "diayn":
        d = cfg.diayn
        need(d.skills >= 2, "diayn.skills", f"needs at least 2 skills to tell apart, got {d.skills}")
        need(d.alpha > 0.0, "diayn.alpha", f"must be positive, got {d.alpha}")
        need(d.prior in DIAYN_PRIORS, "diayn.prior", f"must be one of {list(DIAYN_PRIORS)}, got {d.prior!r}")
        need(bool(d.hidden) and all(h > 0 for h in d.hidden), "diayn.hidden", f"needs positive widths, got {d.hidden}")
        need(d.lr > 0.0, "diayn.lr", f"must be positive, got {d.lr}")
        need(d.finetune_skill is None or 0 <= d.finetune_skill < d.skills, "diayn.finetune_skill",
             f"must be a skill, 0..{d.skills - 1}, got {d.finetune_skill}")  # fmt: skip
    if cfg.algo == "ppo":
        need(m.log_std != "state", "model.log_std",
             "'state' is SAC's actor (algo: sac); PPO's log std is 'shared' or 'per_stem'")  # fmt: skip
    choice(m.kind, MODEL_KINDS, "model.kind")
    for key, allowed in MODEL_CHOICES.items():
        choice(getattr(m, key), allowed, f"model.{key}")
    need(m.hidden > 0, "model.hidden", f"must be positive, got {m.hidden}")
    need(m.propagation_steps > 0, "model.propagation_steps", f"must be positive, got {m.propagation_steps}")
    need(math.isfinite(m.init_log_std), "model.init_log_std", f"must be a finite number, got {m.init_log_std}")
    for key in LAYER_LISTS:
        for i, width in enumerate(getattr(m, key)):
            need(width > 0, f"model.{key}[{i}]", f"a layer width must be positive, got {width}")
    for key in ("steps_per_env", "epochs", "minibatch_size"):
        need(getattr(p, key) > 0, f"ppo.{key}", f"must be positive, got {getattr(p, key)}")
    need(p.value_warmup_iterations >= 0, "ppo.value_warmup_iterations",
         f"must be 0 or more, got {p.value_warmup_iterations}")  # fmt: skip
    need(0.0 < p.gamma <= 1.0, "ppo.gamma", f"must be in (0, 1], got {p.gamma}")
    need(0.0 <= p.gae_lambda <= 1.0, "ppo.gae_lambda", f"must be in [0, 1], got {p.gae_lambda}")
    for key in (
        "clip_coef",
        "lr",
        "lr_min",
        "lr_max",
        "target_kl",
        "adam_eps",
        "max_grad_norm",
        "obs_clip",
        "reward_clip",
    ):
        v = getattr(p, key)
        need(math.isfinite(v) and v > 0, f"ppo.{key}", f"must be a positive number, got {v}")
    for key in ("ent_coef", "vf_coef"):
        v = getattr(p, key)
        need(math.isfinite(v) and v >= 0, f"ppo.{key}", f"must be a non-negative number, got {v}")
    need(p.lr_min <= p.lr_max, "ppo.lr_min", f"must not exceed ppo.lr_max ({p.lr_max}), got {p.lr_min}")
    choice(p.lr_schedule, ("linear", "kl_adaptive", "constant"), "ppo.lr_schedule")
    choice(p.task_weighting, ("task", "sample"), "ppo.task_weighting")

    from mtnerve.bodies import body_name_error

    for i, w in enumerate(e.walkers):
        error = body_name_error(w)  # names the walkers and the families (mtnerve.bodies)
        need(error is None, f"env.walkers[{i}]", str(error))
    need(len(set(e.walkers)) == len(e.walkers), "env.walkers", f"names a walker twice: {e.walkers}")
    names = e.task_names()  # a walker's name or the file's stem: metrics and checkpoints' bodies are keyed by them
    for i, x in enumerate(e.xml_files):
        need(Path(x).is_file(), f"env.xml_files[{i}]", f"no such MJCF file {x!r}")
        j = len(e.walkers) + i
        need(names[j] not in names[:j], f"env.xml_files[{i}]",
             f"{x!r} would be named {names[j]!r} like an earlier body; rename the file")  # fmt: skip
    need(e.num_tasks > 0, "env.walkers", "no bodies to train on (env.walkers and env.xml_files are both empty)")
    need(e.envs_per_walker > 0, "env.envs_per_walker", f"must be positive, got {e.envs_per_walker}")
    check_env_options(e.env_kwargs, "env.env_kwargs")
    for name, opts in e.body_kwargs.items():
        need(name in names, f"env.body_kwargs.{name}", f"names no body of the run; its bodies are {names}")
        need(isinstance(opts, dict), f"env.body_kwargs.{name}", f"expected a mapping of options, got {opts!r}")
        check_env_options(opts, f"env.body_kwargs.{name}")

    need(t.total_steps > 0, "train.total_steps", f"must be a positive number of env steps, got {t.total_steps}")
    need(t.torch_threads > 0, "train.torch_threads", f"must be positive, got {t.torch_threads}")
    need(t.rollout_threads > 0, "train.rollout_threads", f"must be positive, got {t.rollout_threads}")
    need(t.env_threads > 0, "train.env_threads", f"must be positive, got {t.env_threads}")
    need(t.checkpoint_every > 0, "train.checkpoint_every", f"must be positive, got {t.checkpoint_every}")
    need(t.keep_checkpoints > 0, "train.keep_checkpoints", f"must be positive, got {t.keep_checkpoints}")
    need(t.seed >= 0, "train.seed", f"must be non-negative, got {t.seed}")
    choice(t.precision, ("float32", "bfloat16"), "train.precision")
    for key in ("device", "rollout_device"):
        value = getattr(t, key)
        need(re.fullmatch(r"auto|cpu|cuda(:\d+)?", value) is not None, f"train.{key}",
             f"must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {value!r}")  # fmt: skip
    if cfg.wandb.mode is not None:
        choice(cfg.wandb.mode, ("online", "offline", "disabled"), "wandb.mode")


class ConfigLoader(yaml.SafeLoader):
    """PyYAML's safe loader with two changes for config files. Numbers such as ``1e-3`` are floats
    (YAML 1.1, which PyYAML implements, reads them as strings: its floats need a dot; YAML 1.2 and
    most people read them as numbers). And a key given twice in one mapping is an error (PyYAML keeps
    the last one silently)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *anchor` may be overridden by design
                    continue
                key = self.construct_object(key_node, deep=deep)
                try:
                    twice = key in seen
                except TypeError:  # an unhashable key: the base class reports it
                    continue
                if twice:
                    raise yaml.constructor.ConstructorError(
                        "while reading a mapping", node.start_mark, f"found the key {key!r} twice", key_node.start_mark
                    )
                seen.add(key)
        return super().construct_mapping(node, deep=deep)


ConfigLoader.add_implicit_resolver(  # YAML 1.2's floats: an exponent without a dot counts (1e-3, 5E6)
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def read_yaml(text: Any) -> Any:
    """Parse a config file's YAML (a string or an open file) with :class:`ConfigLoader`."""
    return yaml.load(text, Loader=ConfigLoader)  # a SafeLoader subclass: plain data only


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"ppo.lr=1e-4"`` → ``(["ppo", "lr"], 0.0001)``; the value is read as YAML."""
    if "=" not in text:
        raise ConfigError(f"{text}: an override must look like section.key=value")
    key, raw = text.split("=", 1)
    path = key.strip().split(".")
    if not all(path):
        raise ConfigError(f"{key}: malformed dotted key")
    try:
        value = read_yaml(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"{key}: cannot read value {raw!r}: {exc}") from exc
    # ConfigLoader already reads 1e-4 as a number; this still takes the forms it leaves as strings
    # (a quoted '1e-4', .5e-3) as floats, as overrides always have.
    if isinstance(value, str):
        try:
            value = float(value) if any(c in value.lower() for c in "e.") and value.strip() else value
        except ValueError:
            pass
    return path, value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Set each dotted override in a copy of the raw mapping (validation happens in :func:`config_from_dict`)."""
    data = yaml.safe_load(yaml.safe_dump(data)) or {}  # deep copy of plain data
    for text in overrides:
        path, value = parse_override(text)
        node = data
        for i, part in enumerate(path[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{'.'.join(path[: i + 1])}: is not a section, cannot set {'.'.join(path)}")
            node = child
        node[path[-1]] = value
    return data


def _given_keys(data: dict[str, Any], cfg: Config) -> set[str]:
    """The dotted keys of the ``ppo``, ``train`` and ``sac`` sections that a config file or override sets. A
    section that holds every one of its keys is a resolved config (a run's ``config.yaml``, a
    checkpoint's), not something a person wrote: there only the values away from their defaults count,
    so a resume or an eval does not repeat warnings about keys nobody set."""
    given = set()
    for section in ("ppo", "train", "sac"):
        raw = data.get(section) or {}
        names = [f.name for f in dataclasses.fields(getattr(cfg, section))]
        if set(names) <= set(raw):
            default = type(getattr(cfg, section))()
            raw = {k for k in names if getattr(getattr(cfg, section), k) != getattr(default, k)}
        given |= {f"{section}.{k}" for k in raw}
    return given


def ignored_run_options(cfg: Config, given: set[str]) -> list[tuple[str, str]]:
    """``(key, why)`` for each PPO or train option in ``given`` that the chosen settings never read: a
    run with it trains exactly as without it (the model options' counterpart is
    :func:`mtnerve.models.config.ignored_options`)."""
    p, t, m = cfg.ppo, cfg.train, cfg.model
    rules = [
        ("ppo.target_kl", p.lr_schedule != "kl_adaptive" and not p.kl_early_stop,
         f"ppo.lr_schedule={p.lr_schedule!r} and ppo.kl_early_stop=false (only the kl_adaptive schedule and "
         "the early stop read it)"),
        ("ppo.lr_min", p.lr_schedule != "kl_adaptive", f"ppo.lr_schedule={p.lr_schedule!r} (only kl_adaptive reads it)"),
        ("ppo.lr_max", p.lr_schedule != "kl_adaptive", f"ppo.lr_schedule={p.lr_schedule!r} (only kl_adaptive reads it)"),
        ("ppo.obs_clip", not p.norm_obs, "ppo.norm_obs=false (it clips normalised observations)"),
        ("ppo.reward_clip", not p.norm_reward, "ppo.norm_reward=false (it clips scaled rewards)"),
        ("ppo.task_weighting", cfg.env.num_tasks == 1, "one body (both weightings give the same loss)"),
        *((f"sac.{k}", cfg.algo == "diayn", "algo: diayn (its temperature is diayn.alpha, fixed)")
          for k in ("alpha", "learn_alpha", "target_entropy")),
        ("train.precision", t.precision == "bfloat16" and not _bf16_propagation(m),
         f"model.kind={m.kind!r}" + ("" if m.kind in MLP_KINDS else " and this propagation variant")
         + " (bfloat16 covers only the default graph propagation: one-Linear messages, mean or sum "
         "aggregation, GRU updates; everything else runs in float32)"),
    ]  # fmt: skip
    return [(key, why) for key, ignored, why in rules if ignored and key in given]


def _bf16_propagation(m: ModelConfig) -> bool:
    """Whether ``train.precision=bfloat16`` reaches this model: a graph model whose propagation variant the
    fused step lists (mtnerve/precision.py; the models decide the same way)."""
    variant = Variant(m.message, tuple(m.message_layers), m.aggregation, m.update)
    return m.kind in ("nervenet", "treenet") and variant in SUPPORTED  # the transformer runs in float32


def config_from_dict(
    data: dict[str, Any] | None,
    overrides: list[str] | None = None,
    warn_ignored: bool = True,
    near: str | Path | None = None,
    xml_substitutes: list[str] | None = None,
) -> Config:
    """Build and validate a :class:`Config` from plain data (a parsed YAML file).

    ``warn_ignored`` warns about settings that have no effect in this configuration. A reader that only
    rebuilds a checkpoint's policy turns it off: the run was warned when it started, and a config saved
    before a key existed would read as if a person had set every one of its keys.

    ``near``: the run directory (or config or checkpoint file) the data came from; its MJCF files are
    found under the working directory, then ``near`` and its parents (:func:`locate_xml`).
    ``xml_substitutes``: MJCF files (``mtnerve eval --xml``) that stand in for a training body whose
    file is found nowhere, matched by file name."""
    data = apply_overrides(data or {}, overrides or [])
    _check_learner_sections(data)
    cfg = _build(Config, data, "")
    # Absolute (not resolved: a symlink keeps its name, which names the body), so the run works from any
    # directory; `to_dict` writes them back in their portable form.
    cfg.env.xml_files = [_locate_xml(x, i, near, xml_substitutes or []) for i, x in enumerate(cfg.env.xml_files)]
    _check_values(cfg)
    if warn_ignored:
        _warn_ignored(cfg, data)
    return cfg


def _check_learner_sections(data: dict[str, Any]) -> None:
    """Refuse a section of the learner the config does not train (``ppo:`` settings under ``algo: sac``,
    ``sac:`` ones under PPO), naming the first key: it would be silently ignored."""
    algo = data.get("algo", "ppo")
    if algo not in ALGOS:
        raise ConfigError(f"algo: must be one of {list(ALGOS)}, got {algo!r}")
    for section in ("ppo", "sac", "diayn"):
        raw = data.get(section)
        if section not in SECTIONS[algo] and raw:
            key = next(iter(raw)) if isinstance(raw, dict) else ""
            learner = next(a for a in ALGOS if section in SECTIONS[a])
            own = " and ".join(f"{x}:" for x in SECTIONS[algo])
            raise ConfigError(
                f"{section}.{key}: a setting of algo: {learner}, and this config trains algo: {algo} (its "
                f"settings are under {own}); remove the {section}: section, or set algo: {learner}"
            )


def _locate_xml(spec: str, i: int, near: str | Path | None, substitutes: list[str]) -> str:
    """``env.xml_files[i]`` as an absolute path of this machine, or a :class:`ConfigError` that says
    where it was looked for and how to hand the file over."""
    dirs = search_dirs(Path(near).parent if near is not None and Path(near).is_file() else near)
    found = locate_xml(spec, dirs)
    if found is None:
        stand_in = [x for x in substitutes if Path(x).name == Path(spec).name and Path(resolve_asset(x)).is_file()]
        if not stand_in:
            where = "the working directory" + (f" and {Path(near)} with its parents" if near is not None else "")
            raise ConfigError(
                f"env.xml_files[{i}]: no such MJCF file {spec!r} (looked under {where}); give the path of "
                f"that body's file, or to `mtnerve eval` a file named {Path(spec).name!r} with --xml"
            )
        found = Path(resolve_asset(stand_in[0]))
    return os.path.abspath(found)


def _warn_ignored(cfg: Config, data: dict[str, Any]) -> None:
    """Warn (at :func:`config_from_dict`'s caller) about each given setting that has no effect in ``cfg``."""
    for key, why in ignored_run_options(cfg, _given_keys(data, cfg)):
        warnings.warn(f"{key} has no effect with {why}: the run trains the same as without it", stacklevel=3)
    unused = ignored_options(cfg.model)
    if unused:
        warnings.warn(
            f"model.{', model.'.join(unused)} {'has' if len(unused) == 1 else 'have'} no effect with "
            f"model.kind={cfg.model.kind!r}"
            + (f", model.value={cfg.model.value!r}" if "value_readout" in unused else "")
            + (f", model.message={cfg.model.message!r}" if cfg.model.message != "mlp" else "")
            + ": the run trains the same model as without "
            + ("it" if len(unused) == 1 else "them"),
            stacklevel=3,
        )


def check_world(cfg: Config, world: int) -> None:
    """Refuse a data-parallel run of ``world`` processes that cannot split every body's envs evenly."""
    n = cfg.env.envs_per_walker
    if n % world:
        raise ConfigError(
            f"env.envs_per_walker: {n} envs per body do not divide over {world} processes (torchrun's "
            f"--nproc_per_node × --nnodes); each process steps an equal share, so use a multiple of {world}"
        )


def _yaml_safe(obj: Any) -> Any:
    return yaml.safe_load(yaml.safe_dump(obj))


def load_config(path: str | Path, overrides: list[str] | None = None) -> Config:
    """Read a YAML config file, apply dotted overrides, and validate everything."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    with open(path) as f:
        try:
            data = read_yaml(f)
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections")
    try:
        return config_from_dict(data, overrides, near=path)
    except ConfigError as exc:
        raise ConfigError(f"{exc} (in {_blamed(str(exc), overrides or [], path)})") from None


def _blamed(message: str, overrides: list[str], path: Path) -> str:
    """Where the setting an error names came from: the last command-line override of that key (or of a
    key above or below it), else the config file."""
    key = message.split(":", 1)[0].split("[", 1)[0]
    named = [
        o for o in overrides if (k := o.split("=", 1)[0]) == key or key.startswith(k + ".") or k.startswith(key + ".")
    ]
    return f"the override {named[-1]!r}" if named else str(path)


def save_config(cfg: Config, path: str | Path) -> None:
    """Write the resolved config as YAML (readable back with :func:`load_config`), atomically: a kill
    mid-write leaves the old file, never a torn or empty one."""
    text = yaml.safe_dump(_yaml_safe(cfg.to_dict()), sort_keys=False)
    atomic_write_bytes(Path(path), lambda f: f.write(text.encode()))


__all__ = [
    "Config",
    "ConfigError",
    "DIAYNConfig",
    "EnvConfig",
    "PPOConfig",
    "SACConfig",
    "TrainConfig",
    "WandbConfig",
    "apply_overrides",
    "check_world",
    "config_from_dict",
    "load_config",
    "save_config",
]
