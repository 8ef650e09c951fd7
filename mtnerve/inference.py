"""Checkpoint → a ready-to-act policy: weights, observation normaliser and config in one object.

:func:`load_policy` reads a checkpoint (a file, or a run directory's newest checkpoint) with the
code-free loader of :mod:`mtnerve.checkpoint` and returns a :class:`LoadedPolicy`, whose
:meth:`LoadedPolicy.act` maps raw environment observations of any body to clipped actions. A body is
matched to a training body by its structure (nodes, layout, dims; not its name or file), so a
mass-scaled walker or the same MJCF under another path counts as the training body; anything else
is an unseen body, which only the graph models (NerveNet, TreeNet, the transformer) can drive.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mtnerve.checkpoint import load_checkpoint, restore_policy
from mtnerve.config import Config, ConfigError
from mtnerve.models.base import Body, Policy, in_module
from mtnerve.morphology import Morphology

__all__ = ["LoadedPolicy", "UnsupportedBodyError", "WeightTransfer", "init_from_checkpoint", "load_policy"]


class UnsupportedBodyError(ValueError):
    """The checkpoint's model cannot drive this body (e.g. an MLP on a body it was not trained on)."""


def _body_key(d: dict) -> tuple:
    """A body description's structure (everything but its name and file), comparable across runs."""
    nodes = tuple(tuple(sorted(n.items())) for n in d["nodes"])
    return (d["root_kind"], nodes, d["obs_dim"], d["act_dim"])


def _structure(m: Morphology) -> tuple:
    """What makes two Morphologies the same body for a policy: everything but the name and file."""
    return (*_body_key(m.describe()), m.body_nodes)


@dataclass(eq=False)
class LoadedPolicy:
    """A trained policy with its normaliser, ready for evaluation on any body it supports.

    policy: the :class:`~mtnerve.models.base.Policy` in eval mode.
    obs_normalizer: the :class:`~mtnerve.ppo.normalizer.ObsNormalizer`, or None if the run did not normalise.
    config: the run's resolved :class:`~mtnerve.config.Config`.
    path: the checkpoint file read; global_step: its training step.
    """

    policy: Policy
    obs_normalizer: Any
    config: Config
    path: str = ""
    global_step: int = 0
    skill: int | None = None  # a skill-conditioned (DIAYN) policy's skill, when act is given none
    _bodies: dict[Morphology, Body] = field(default_factory=dict, repr=False)

    @property
    def morphologies(self) -> list[Morphology]:
        """The training bodies, task ``i`` = ``morphologies[i]``."""
        return self.policy.morphologies

    @property
    def model_kind(self) -> str:
        return self.config.model.kind

    @property
    def supports_unseen_bodies(self) -> bool:
        return bool(self.policy.supports_unseen_bodies)

    # ------------------------------------------------------------------ bodies
    def task_of(self, morphology: Morphology) -> int | None:
        """The training task whose body has the same structure as ``morphology`` (same name preferred), else None."""
        m = morphology
        if m.body_nodes != self.config.model.body_nodes and Path(m.source).is_file():
            m = Morphology.from_xml(
                m.source, body_nodes=self.config.model.body_nodes, name=m.name, contact_obs=m.contact_obs
            )
        key = _structure(m)
        hits = [i for i, t in enumerate(self.morphologies) if _structure(t) == key]
        if not hits:
            return None
        named = [i for i in hits if self.morphologies[i].name == morphology.name]
        return (named or hits)[0]

    def _body(self, morphology: Morphology) -> Body:
        """What to hand the model for ``morphology``: its task index, or the Morphology itself (zero-shot).
        Raises :class:`UnsupportedBodyError` if the model cannot drive it."""
        body = self._bodies.get(morphology)
        if body is not None:
            return body
        task = self.task_of(morphology)
        if task is not None:
            body = task
        elif not self.supports_unseen_bodies:
            trained = ", ".join(f"{m.name} (obs {m.obs_dim}, act {m.act_dim})" for m in self.morphologies)
            raise UnsupportedBodyError(
                f"model kind {self.model_kind!r} cannot drive body {morphology.name!r} "
                f"(obs {morphology.obs_dim}, act {morphology.act_dim}): it matches none of the bodies it was "
                f"trained on [{trained}]; only the graph models (nervenet, treenet, transformer) drive unseen bodies"
            )
        else:
            body = morphology
            try:  # a model can still refuse a body, e.g. per-stem heads for a joint stem never seen
                with torch.inference_mode():
                    self.policy([torch.zeros(1, morphology.obs_dim + self.skills)], [body], with_value=False)
            except (ValueError, KeyError, RuntimeError, IndexError) as exc:
                raise UnsupportedBodyError(
                    f"model kind {self.model_kind!r} cannot drive body {morphology.name!r}: {exc}"
                ) from None
        self._bodies[morphology] = body
        return body

    def supports(self, morphology: Morphology) -> bool:
        """Whether :meth:`act` can drive ``morphology``."""
        try:
            self._body(morphology)
        except UnsupportedBodyError:
            return False
        return True

    def check(self, morphology: Morphology) -> None:
        """Raise :class:`UnsupportedBodyError`, saying why, if the model cannot drive ``morphology``."""
        self._body(morphology)

    # ------------------------------------------------------------------ acting
    def joint_states(self, obs: np.ndarray | Tensor, morphology: Morphology) -> np.ndarray:
        """Raw observations ``(k, obs_dim)`` of ``morphology`` → each joint's final propagation state,
        ``(k, J, d)`` float32, in the body's joint order (graph models only: an MLP has no joint states)."""
        if not hasattr(self.policy, "joint_states"):
            raise UnsupportedBodyError(f"model kind {self.model_kind!r} has no per-joint states (graph models only)")
        body = self._body(morphology)
        x = torch.as_tensor(obs, dtype=torch.float32).reshape(-1, morphology.obs_dim)
        with torch.inference_mode():
            if self.obs_normalizer is not None:
                x = self.obs_normalizer.normalize(x, morphology)
            return self.policy.joint_states([x], [body])[0].float().numpy()

    @property
    def skills(self) -> int:
        """K of a skill-conditioned (DIAYN) policy, 0 for any other."""
        return int(getattr(self.policy, "skills", 0))

    def _with_skill(self, x: Tensor, skill: int | None) -> Tensor:
        """Observations ``(k, O)`` with the skill's one-hot after them, for a skill-conditioned policy."""
        if not self.skills:
            if skill is not None:
                raise ValueError(f"skill={skill}: this policy (model {self.model_kind!r}) has no skills")
            return x
        if skill is None or not 0 <= int(skill) < self.skills:
            raise ValueError(
                f"this policy is skill-conditioned: give skill=Z with Z in 0..{self.skills - 1}, got {skill}"
            )
        code = torch.zeros(x.shape[0], self.skills, dtype=x.dtype)
        code[:, int(skill)] = 1.0
        return torch.cat([x, code], dim=1)

    def act(
        self,
        obs: np.ndarray | Tensor,
        morphology: Morphology,
        deterministic: bool = True,
        *,
        low: float | np.ndarray | None = None,
        high: float | np.ndarray | None = None,
        generator: torch.Generator | None = None,
        skill: int | None = None,
    ) -> np.ndarray:
        """Raw observations of ``morphology`` → actions clipped to ``[low, high]`` (by default the
        body's control range, ``morphology.action_low`` / ``action_high``: its environment's action space).

        obs: ``(k, obs_dim)`` for ``k`` environments of the body, or one ``(obs_dim,)`` observation.
        Returns ``(k, act_dim)`` (or ``(act_dim,)``) float32 numpy actions in the body's actuator order:
        the Gaussian mean when ``deterministic``, else a sample (from ``generator`` if given).
        skill: the skill of a skill-conditioned (DIAYN) policy, ``0 … skills − 1`` (by default :attr:`skill`).
        """
        body = self._body(morphology)
        x = torch.as_tensor(obs, dtype=torch.float32)
        single = x.ndim == 1
        if single:
            x = x.unsqueeze(0)
        if x.ndim != 2 or x.shape[1] != morphology.obs_dim:
            raise ValueError(
                f"observations of {morphology.name!r} must be (k, {morphology.obs_dim}) or ({morphology.obs_dim},), "
                f"got {tuple(torch.as_tensor(obs).shape)}"
            )
        with torch.inference_mode():
            if self.obs_normalizer is not None:
                x = self.obs_normalizer.normalize(x, morphology)
            x = self._with_skill(x, self.skill if skill is None else skill)
            out = self.policy([x], [body], with_value=False)
            action = out.mean[0]
            if not deterministic:
                noise = torch.randn(action.shape, generator=generator, dtype=action.dtype)
                action = action + noise * out.log_std[0].exp()
            if getattr(self.policy, "squashed", False):  # a SAC actor: tanh, then the control range
                from mtnerve.sac.policy import squash_to_range

                span = [torch.as_tensor(v, dtype=action.dtype) for v in (morphology.action_low, morphology.action_high)]
                action = squash_to_range(action, *span)
        low = morphology.action_low if low is None else low
        high = morphology.action_high if high is None else high
        a = np.clip(action.numpy(), low, high).astype(np.float32)
        return a[0] if single else a


def load_policy(path: str | Path, xml_substitutes: list[str | Path] | None = None) -> LoadedPolicy:
    """Load a checkpoint file, or the newest checkpoint of a run directory, as a :class:`LoadedPolicy`.

    The training bodies' MJCF files are looked for near the checkpoint (mtnerve/assets.py); a file of
    ``xml_substitutes`` stands in for one found nowhere that has its file name.

    Only plain data is unpickled (``torch.load(weights_only=True)``): a file carrying pickled code is
    refused with :class:`~mtnerve.checkpoint.CheckpointError` before anything in it runs.
    """
    ckpt = load_checkpoint(path)
    policy, normalizer, cfg = restore_policy(ckpt, [str(x) for x in xml_substitutes or []])
    return LoadedPolicy(policy, normalizer, cfg, path=str(ckpt["path"]), global_step=int(ckpt.get("global_step", 0)))


@dataclass
class WeightTransfer:
    """What :func:`init_from_checkpoint` copied: parameter names loaded, and those left at their fresh init."""

    path: str
    loaded: list[str]
    skipped: list[str]
    normalizer: bool


def _task_sources(bodies: list[Morphology], saved: list[dict]) -> list[int | None]:
    """Per new task, the index of the checkpoint task with the same body (same name preferred), or None."""
    out: list[int | None] = []
    for m in bodies:
        d = m.describe()
        same = [i for i, s in enumerate(saved) if _body_key(s) == _body_key(d)]
        named = [i for i in same if saved[i]["name"] == d["name"]]
        out.append((named or same or [None])[0])
    return out


def _source_key(key: str, per_task: tuple[str, ...], source: list[int | None]) -> str | None:
    """The checkpoint's name for parameter ``key``: itself if shared, the matched task's entry if
    per task (``prefix.j.rest`` → ``prefix.i.rest``), None for a task with no match."""
    for prefix in per_task:
        if key.startswith(prefix + "."):
            task, _, rest = key[len(prefix) + 1 :].partition(".")
            i = source[int(task)]
            return None if i is None else ".".join(filter(None, (prefix, str(i), rest)))
    return key


def init_from_checkpoint(
    policy: Policy, path: str | Path, obs_normalizer: Any = None, keep_fresh: Sequence[str] = ()
) -> WeightTransfer:
    """Start ``policy`` (and ``obs_normalizer``) from a checkpoint's weights, for fine-tuning (``--init-from``).

    The models must be of the same kind and sizes (the checkpoint's ``model`` config equal to the one
    ``policy`` was built from); the bodies may differ. Shared parameters are copied by name (for
    NerveNet the whole graph network and output head). Per-task parameters (``policy.per_task``:
    NerveNet's value MLPs, the MLP baselines' per-body layers) are matched **by body**: new task ``j``
    takes the entries of the checkpoint task whose body has the same structure, preferring the same
    name, whatever its index; a body the checkpoint has not seen keeps its fresh init, listed in
    ``skipped``. ``keep_fresh``: parameter names or module prefixes (``log_std``) never copied, which
    keep their fresh init too; one that names no parameter of ``policy`` is refused. Normaliser
    statistics are per node type and feature, so they transfer to any body.
    """
    from mtnerve.checkpoint import CheckpointError

    ckpt = load_checkpoint(path)
    cfg = getattr(policy, "cfg", None)
    if cfg is not None:
        from dataclasses import asdict

        now, saved = asdict(cfg), ckpt["config"]["model"]
        diff = sorted(k for k in set(now) | set(saved) if now.get(k) != saved.get(k))
        if diff:
            pairs = ", ".join(f"model.{k}: checkpoint {saved.get(k)!r} vs config {now.get(k)!r}" for k in diff)
            raise CheckpointError(f"{ckpt['path']}: --init-from needs the same model ({pairs})")
    own = policy.state_dict()

    unknown = [k for k in keep_fresh if not any(in_module(key, k) for key in own)]
    if unknown:
        raise ConfigError(f"train.init_fresh: {', '.join(unknown)} names no parameter of this {type(policy).__name__} "
                         f"(its parameters start with: {', '.join(sorted({k.split('.')[0] for k in own}))})")  # fmt: skip
    saved = ckpt["policy"]
    source = _task_sources(policy.morphologies, ckpt["bodies"])
    take = {}
    for key, value in own.items():
        src = _source_key(key, policy.per_task, source)
        fresh = any(in_module(key, k) for k in keep_fresh)
        if src is not None and src in saved and saved[src].shape == value.shape and not fresh:
            take[key] = saved[src]
    if not take:
        raise CheckpointError(
            f"{ckpt['path']}: --init-from would copy nothing: no parameter of this model matches one of the "
            "checkpoint's by name, shape and body (a per-body model, such as an MLP, shares no weights with "
            "a model of other bodies)"
        )
    policy.load_state_dict(take, strict=False)
    restored = False
    if obs_normalizer is not None and ckpt.get("obs_normalizer") is not None:
        obs_normalizer.load_state_dict(ckpt["obs_normalizer"])
        restored = True
    return WeightTransfer(str(ckpt["path"]), sorted(take), sorted(set(own) - set(take)), restored)
