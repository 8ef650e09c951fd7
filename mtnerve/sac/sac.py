"""Soft Actor-Critic over one body or several (Haarnoja et al. 2018, with the learned temperature of their
"Algorithms and Applications" paper; Stable-Baselines3 and CleanRL are the reference implementations).

Per minibatch ``(s, a, r, s′, d)`` of the replay buffer, ``d`` = terminated (a time-limit truncation is
not terminal, so its value bootstraps)::

    a′ ~ π(·|s′),  ℓ′ = log π(a′|s′)                              the actor on s′, no gradient
    y    = r + γ (1 − d) (min(Q̄₁(s′,a′), Q̄₂(s′,a′)) − α ℓ′)       the soft Bellman target
    L_Q  = ½ mean (Q₁(s,a) − y)² + ½ mean (Q₂(s,a) − y)²          critic step
    ã ~ π(·|s),  ℓ = log π(ã|s)                                   one actor pass on s, reparameterised
    L_π  = mean (α ℓ − min(Q₁(s,ã), Q₂(s,ã)))                     actor step, the critics held fixed
    L_α  = −mean log α · (ℓ + H̄)                                  temperature step, ℓ detached; H̄ = −A
    Q̄    ← (1 − τ) Q̄ + τ Q                                        Polyak averaging of the targets

The actor is a Gaussian squashed by tanh: ``a = tanh(u)``, ``u = μ + σ ε``, ``ε ~ N(0, I)``, so
``log π(a|s) = log N(u; μ, σ) − Σ log(1 − tanh(u)²)`` with ``log(1 − tanh(u)²) = 2 (log 2 − u − softplus(−2u))``.
Actions are in (−1, 1); scaling them to a body's actuator range is the caller's.

Over several bodies (one agent for all of them, as the multi-task PPO): one actor module drives every
body (per-body MLPs, or one graph policy shared by all), each body has its own twin critics, targets,
temperature and target entropy ``−|A|``, and each update takes one minibatch of every body: the critic
and actor losses are the means of the bodies' losses, the temperatures' the sum (each its own α).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mtnerve.models.base import PolicyOutput
from mtnerve.sac.buffer import FIELDS

LOG_STD_MIN = -5.0  # CleanRL's bounds: σ from about 0.007 to 7.4
LOG_STD_MAX = 2.0


# ---------------------------------------------------------------------- the math, as pure functions
def clamp_log_std(raw: Tensor) -> Tensor:
    """The actor's raw log-std output mapped into ``[LOG_STD_MIN, LOG_STD_MAX]``: ``(..., A) → (..., A)``.

    A tanh rescale (CleanRL's) rather than a hard clamp (SB3's): past a clamp's bound the gradient is
    exactly zero, so an output pushed beyond it receives no signal to come back; the rescale is smooth
    and its gradient, though small near the bounds, never vanishes."""
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1.0)


def log1m_tanh_sq(u: Tensor) -> Tensor:
    """``log(1 − tanh(u)²)`` element-wise, as ``2 (log 2 − u − softplus(−2u))``: any shape.

    The direct form is ``log(0) = −inf`` once ``tanh(u)`` rounds to ±1 (``|u| ≳ 9`` in float32), and
    SB3's ``log(1 − tanh(u)² + 1e-6)`` is biased wherever ``1 − tanh(u)²`` is near 1e-6. This one is exact
    for every finite ``u`` (it is even in ``u``, as ``softplus(−2u) + u = softplus(2u) − u``)."""
    return 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))


def squashed_gaussian_sample(mean: Tensor, log_std: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
    """A reparameterised sample of ``tanh(N(mean, exp(log_std)))`` and its log density.

    mean, log_std, noise: ``(k, A)`` (``noise`` standard normal) → action ``(k, A)`` in (−1, 1),
    log_prob ``(k,)`` summed over the action dimensions."""
    u = mean + log_std.exp() * noise
    # log N(u; μ, σ) from ε itself: (u − μ)/σ is ε, so recomputing it would only add rounding. The value
    # and the gradients are those of torch's Normal(μ, σ).rsample() followed by .log_prob(u).
    gaussian = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)
    return torch.tanh(u), gaussian - log1m_tanh_sq(u).sum(-1)


def critic_target(
    reward: Tensor,
    terminated: Tensor,
    next_q1: Tensor,
    next_q2: Tensor,
    next_log_prob: Tensor,
    alpha: float | Tensor,
    gamma: float,
) -> Tensor:
    """The soft Bellman target ``y = r + γ (1 − d)(min(Q̄₁′, Q̄₂′) − α log π′)``: every input ``(B,)`` → ``(B,)``.

    ``terminated`` (``d``) is 1 only where the episode ended in a terminal state; a step cut by the time
    limit has ``d = 0`` and keeps its bootstrap. The min of the twins counters Q's overestimation."""
    soft_next_value = torch.min(next_q1, next_q2) - alpha * next_log_prob
    return reward + gamma * (1.0 - terminated) * soft_next_value


def critic_loss(q1: Tensor, q2: Tensor, target: Tensor) -> Tensor:
    """``½ mean (Q₁ − y)² + ½ mean (Q₂ − y)²``: ``(B,)`` each → ``()``. ``target`` is held fixed.

    The paper's and SB3's ½; CleanRL sums the two MSEs without it, which is the same as twice the lr."""
    target = target.detach()
    return 0.5 * (q1 - target).pow(2).mean() + 0.5 * (q2 - target).pow(2).mean()


def actor_loss(log_prob: Tensor, q1: Tensor, q2: Tensor, alpha: float | Tensor) -> Tensor:
    """``mean (α log π(ã|s) − min(Q₁(s,ã), Q₂(s,ã)))``: ``(B,)`` each → ``()``. α is not trained here."""
    if isinstance(alpha, Tensor):
        alpha = alpha.detach()
    return (alpha * log_prob - torch.min(q1, q2)).mean()


def alpha_loss(log_alpha: Tensor, log_prob: Tensor, target_entropy: float) -> Tensor:
    """``−mean log α · (log π + H̄)``: ``log_alpha ()``, ``log_prob (B,)`` → ``()``.

    Its gradient in log α is ``mean(−log π) − H̄``, the entropy's excess over the target: α falls while
    the policy is more random than ``H̄`` asks and rises while it is less. Learning log α (SB3) keeps α
    positive without a constraint."""
    return -(log_alpha * (log_prob + target_entropy).detach()).mean()


@torch.no_grad()
def polyak_update(target_params: Sequence[Tensor], params: Sequence[Tensor], tau: float) -> None:
    """``target ← (1 − τ) target + τ online`` in place, for parallel lists of tensors (one fused call)."""
    torch._foreach_lerp_(list(target_params), list(params), tau)


# ---------------------------------------------------------------------- networks
class TwinQ(nn.Module):
    """Two ``Q(s, a)`` MLPs evaluated as one: layer ``l`` keeps both critics' weights in one ``(2, in, out)``
    tensor and applies them with ``torch.baddbmm``, so the twins cost one matmul per layer, not two.

    Input ``concat(obs, action)``, ReLU between the ``hidden`` layers, a scalar output per critic."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        sizes = [obs_dim + act_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            # nn.Linear's default initialisation, U(±1/√fan_in) for weights and biases, drawn apart for
            # each critic: the twins start different, which is what makes their min a useful bound.
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(2, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(2, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """obs ``(B, O)``, action ``(B, A)`` → ``(2, B)``: row ``c`` is critic ``c``'s Q values."""
        h = torch.cat([obs, action], dim=-1).expand(2, -1, -1)  # (2, B, O + A), a view: one input, two critics
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w)  # (2, B, out) = b + h @ w, per critic
            if i < last:
                h = torch.relu(h)
        return h.squeeze(-1)


class MLPActor(nn.Module):
    """The squashed-Gaussian policy's network: an MLP (ReLU, ``hidden`` widths) giving, per action
    dimension, the mean and the log std (state-dependent, bounded by :func:`clamp_log_std`) of ``u``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for fan_in, fan_out in zip([obs_dim, *hidden[:-1]], hidden):
            layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
        self.trunk = nn.Sequential(*layers)
        # Mean and raw log std from one Linear: one matmul, split after.
        self.head = nn.Linear(hidden[-1] if hidden else obs_dim, 2 * act_dim)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """obs ``(k, O)`` → mean ``(k, A)``, log_std ``(k, A)``."""
        mean, raw_log_std = self.head(self.trunk(obs)).chunk(2, dim=-1)
        return mean, clamp_log_std(raw_log_std)


# ---------------------------------------------------------------------- the learner
@dataclass
class SACHyper:
    """SAC's hyperparameters, SB3's defaults (which are CleanRL's but for its separate critic lr)."""

    gamma: float = 0.99
    tau: float = 0.005  # Polyak rate of the target critics
    lr: float = 3e-4  # Adam's, for the actor, the critics and log α alike
    batch_size: int = 256  # what the caller samples per update
    hidden: tuple[int, ...] = (256, 256)  # the actor's and each critic's hidden widths
    alpha: float = 1.0  # the temperature: its initial value when learned (SB3's "auto"), else fixed
    learn_alpha: bool = True
    target_entropy: float | None = None  # H̄; None: −act_dim

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"SACHyper.gamma must be in [0, 1], not {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"SACHyper.tau must be in (0, 1], not {self.tau}")
        if not self.lr > 0.0:
            raise ValueError(f"SACHyper.lr must be positive, not {self.lr}")
        if self.batch_size < 1:
            raise ValueError(f"SACHyper.batch_size must be at least 1, not {self.batch_size}")
        if not self.alpha > 0.0:
            raise ValueError(f"SACHyper.alpha must be positive (it is learned as log α), not {self.alpha}")
        self.hidden = tuple(int(h) for h in self.hidden)


def make_adam(params: Iterable[Tensor], lr: float) -> torch.optim.Adam:
    """Adam with PyTorch's fused kernel (one pass over all the tensors) where this torch and device
    have it, else the foreach kernel; the same update either way."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


class MLPActors(nn.Module):
    """One :class:`MLPActor` per body behind the actor interface :class:`SAC` calls:
    ``(obs list, body indices, with_value) → PolicyOutput`` of means and log stds ``(k_i, A_i)``."""

    def __init__(self, dims: Sequence[tuple[int, int]], hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.actors = nn.ModuleList([MLPActor(o, a, hidden) for o, a in dims])

    def forward(self, obs: Sequence[Tensor], bodies: Sequence[int], with_value: bool = False) -> PolicyOutput:
        outs = [self.actors[b](o) for o, b in zip(obs, bodies, strict=True)]
        return PolicyOutput(mean=[m for m, _ in outs], log_std=[s for _, s in outs], value=None)


class SAC:
    """The actor, each body's twin critics and their Polyak targets, the temperatures, and the optimisers.

    dims: ``(obs_dim, act_dim)`` of each body, in task order. actor: a module ``(obs list, bodies) →
    PolicyOutput`` whose means and log stds (already bounded) are ``(k_i, A_i)`` (a run's
    :class:`~mtnerve.sac.policy.SACPolicy`, so evaluation reads the weights trained here); by default
    :class:`MLPActors`. ``generator``: draws the policy's noise (torch's global generator if ``None``);
    its state is part of :meth:`state_dict`, so a resumed run draws what the uninterrupted one would."""

    def __init__(
        self,
        dims: Sequence[tuple[int, int]],
        hyper: SACHyper | None = None,
        device: torch.device | str = "cpu",
        generator: torch.Generator | None = None,
        actor: nn.Module | None = None,
        critics: nn.Module | None = None,
    ) -> None:
        self.hyper = hyper = hyper if hyper is not None else SACHyper()
        self.dims = [(int(o), int(a)) for o, a in dims]
        self.bodies = list(range(len(self.dims)))
        self.device = torch.device(device)
        self.generator = generator
        self.actor = (actor if actor is not None else MLPActors(self.dims, hyper.hidden)).to(self.device)
        # ``critics``: ``(obs list, action list) → [(2, B_i)]``, the twin Q values of every body; by default
        # an MLP twin per body (:class:`BodyCritics`), or one graph network for all (mtnerve/sac/policy.py).
        self.critics = (critics if critics is not None else BodyCritics(self.dims, hyper.hidden)).to(self.device)
        self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)
        # Listed once for the Polyak step, which runs every update.
        self.critic_params = list(self.critics.parameters())
        self.target_params = list(self.target_critics.parameters())
        entropy = [hyper.target_entropy if hyper.target_entropy is not None else -float(a) for _, a in self.dims]
        self.target_entropy = torch.tensor(entropy, device=self.device)
        self.log_alpha = torch.full((len(self.dims),), math.log(hyper.alpha), device=self.device,
                                    requires_grad=hyper.learn_alpha)  # fmt: skip
        self.actor_optimizer = make_adam([p for p in self.actor.parameters() if p.requires_grad], hyper.lr)
        self.critic_optimizer = make_adam(self.critic_params, hyper.lr)
        self.alpha_optimizer = make_adam([self.log_alpha], hyper.lr) if hyper.learn_alpha else None

    @property
    def alpha(self) -> list[float]:
        """Each body's temperature."""
        return self.log_alpha.detach().exp().tolist()

    def _noise(self, like: Tensor) -> Tensor:
        """Standard normal noise shaped like ``like``, from :attr:`generator`."""
        return torch.randn(like.shape, generator=self.generator, device=like.device, dtype=like.dtype)

    def _sample(self, obs: Sequence[Tensor]) -> tuple[list[Tensor], list[Tensor]]:
        """One actor pass over every body's ``obs[i] (k_i, O_i)`` → per body a reparameterised action
        ``(k_i, A_i)`` in (−1, 1) and its log probability ``(k_i,)`` (noise drawn body by body)."""
        out = self.actor(list(obs), self.bodies, with_value=False)
        pairs = [squashed_gaussian_sample(m, s, self._noise(m)) for m, s in zip(out.mean, out.log_std)]
        return [a for a, _ in pairs], [lp for _, lp in pairs]

    @torch.no_grad()
    def act(self, obs: Sequence[Tensor], deterministic: bool = False) -> list[Tensor]:
        """Actions in (−1, 1) for every body's obs ``(k_i, O_i)`` → ``(k_i, A_i)``: samples, or ``tanh(mean)``."""
        if deterministic:
            return [torch.tanh(m) for m in self.actor(list(obs), self.bodies, with_value=False).mean]
        return self._sample(obs)[0]

    def update(self, batches: Sequence[dict[str, Tensor]]) -> list[dict[str, float]]:
        """One gradient step of each part on one minibatch of every body (as :meth:`ReplayBuffer.sample`
        gives it: ``obs (B, O)``, ``action (B, A)``, ``reward (B,)``, ``next_obs (B, O)``, ``terminated (B,)``),
        in the paper's order: critics, actor, temperatures, then the targets' Polyak step. Returns per
        body the mean Q₁ on the batch's actions, its losses, the α they used, and the entropy estimate
        ``−mean log π(ã|s)``."""
        obs, action, reward, next_obs, terminated = ([b[k] for b in batches] for k in FIELDS)
        hyper, n = self.hyper, len(batches)
        alpha = self.log_alpha.detach().exp()  # this update's α of each body, for its target and actor loss

        # Critics. The targets read the actor on s′ and the target critics, and take no gradient.
        with torch.no_grad():
            next_action, next_log_prob = self._sample(next_obs)
            next_q = self.target_critics(next_obs, next_action)
            targets = [critic_target(reward[i], terminated[i], next_q[i][0], next_q[i][1], next_log_prob[i],
                                     alpha[i], hyper.gamma) for i in self.bodies]  # fmt: skip
        qs = self.critics(obs, action)
        losses_q = [critic_loss(q[0], q[1], y) for q, y in zip(qs, targets)]
        self.critic_optimizer.zero_grad(set_to_none=True)
        (sum(losses_q) / n).backward()
        self.critic_optimizer.step()

        # Actor. Its one pass on s gives ã for L_π and log π for L_α too. The critics, just stepped, are
        # held fixed: with their weights out of the graph the backward reaches ã but computes no weight
        # gradients that would only be thrown away.
        pi_action, log_prob = self._sample(obs)
        self.critics.requires_grad_(False)
        try:
            q_pi = self.critics(obs, pi_action)
        finally:
            self.critics.requires_grad_(True)
        losses_pi = [actor_loss(lp, q[0], q[1], alpha[i]) for i, (lp, q) in enumerate(zip(log_prob, q_pi))]
        self.actor_optimizer.zero_grad(set_to_none=True)
        (sum(losses_pi) / n).backward()
        self.actor_optimizer.step()

        losses_alpha: list[Tensor] = []
        if self.alpha_optimizer is not None:  # each body's α is its own: their losses add
            losses_alpha = [alpha_loss(self.log_alpha[i], lp, self.target_entropy[i]) for i, lp in enumerate(log_prob)]
            self.alpha_optimizer.zero_grad(set_to_none=True)
            sum(losses_alpha).backward()
            self.alpha_optimizer.step()

        polyak_update(self.target_params, self.critic_params, hyper.tau)
        return [
            {
                "q1_mean": float(qs[i][0].detach().mean()),
                "critic_loss": float(losses_q[i].detach()),
                "actor_loss": float(losses_pi[i].detach()),
                "alpha": float(alpha[i]),
                "entropy": float(-log_prob[i].detach().mean()),
                **({"alpha_loss": float(losses_alpha[i].detach())} if losses_alpha else {}),
            }
            for i in self.bodies
        ]

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """Everything an update reads or changes: the actor, the critics and their targets, log α, the
        three optimisers' states (the temperature's ``None`` when α is fixed) and the noise generator's
        state (``None`` when the global generator is used). Tensors are the live ones, as PyTorch's
        ``state_dict`` gives them: save the dict (``torch.save``) before the next update."""
        return {
            "actor": self.actor.state_dict(),
            "critics": self.critics.state_dict(),
            "target_critics": self.target_critics.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "alpha_optimizer": None if self.alpha_optimizer is None else self.alpha_optimizer.state_dict(),
            "generator": None if self.generator is None else self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`'s output. The optimiser states are copied: ``Optimizer.load_state_dict``
        would otherwise keep the very moment tensors it is given, shared with a learner still running."""
        if (state["alpha_optimizer"] is None) != (self.alpha_optimizer is None):
            saved = "fixed" if state["alpha_optimizer"] is None else "learned"
            raise ValueError(f"the saved SAC state has a {saved} α, this learner does not (SACHyper.learn_alpha)")
        self.actor.load_state_dict(state["actor"])
        self.critics.load_state_dict(state["critics"])
        self.target_critics.load_state_dict(state["target_critics"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_optimizer.load_state_dict(copy.deepcopy(state["actor_optimizer"]))
        self.critic_optimizer.load_state_dict(copy.deepcopy(state["critic_optimizer"]))
        if self.alpha_optimizer is not None:
            self.alpha_optimizer.load_state_dict(copy.deepcopy(state["alpha_optimizer"]))
        if self.generator is not None and state.get("generator") is not None:
            self.generator.set_state(state["generator"])


# ---------------------------------------------------------------------- critics over every body
class BodyCritics(nn.Module):
    """Each body's :class:`TwinQ` on ``concat(obs, action)``, behind the interface :class:`SAC` calls:
    ``(obs list, action list) → [(2, B_i)]``, one entry per body in task order."""

    def __init__(self, dims: Sequence[tuple[int, int]], hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.twins = nn.ModuleList([TwinQ(o, a, hidden) for o, a in dims])

    def forward(self, obs: Sequence[Tensor], action: Sequence[Tensor]) -> list[Tensor]:
        return [q(o, a) for q, o, a in zip(self.twins, obs, action, strict=True)]
