"""The peer figure: mtnerve's single-task NerveNet PPO against the NerveNet a researcher would otherwise build.

That peer is what the public NerveNet ports do: a PyTorch Geometric NerveNet (``MessagePassing`` layers
per edge type, a GRU update per node type, the per-sample graphs collated by ``Batch.from_data_list``
at every forward) as the policy of Stable-Baselines3's PPO. One run of this script trains

(a) **peer**: :class:`PygNerveNetPolicy` below with SB3's ``PPO`` on ``DummyVecEnv`` (+ ``VecNormalize``
    when the config normalises observations or rewards), and
(b) **ours**: ``mtnerve train`` of ``configs/nervenet_single.yaml`` with ``env.walkers=[W]``,

on the same walker (mtnerve's env id ``mtnerve/Walker-<W>-v0`` for both), with the same PPO settings
(read from the resolved config: rollout length per env, envs, minibatch, epochs, γ, λ, clip, learning
rate and its linear decay, gradient clip, entropy and value weights, Adam's ε, advantage normalisation,
observation and reward clipping) and the same network (hidden size, propagation steps, input, message,
update and output networks, value MLP), for the same number of env steps, and prints each side's env
steps per second over whole iterations (rollout + advantages + update, wall clock). The first
``--warmup`` iteration(s) of each side are left out of the rate on both sides alike (first-use costs:
graph caches and plans, first allocations); the table also shows the rate with them. The last line
is ``sps_ratio_vs_pyg_sb3=<ours/theirs>``.

    python tools/bench_peer.py [--walker Hopper] [--steps 20480] [--threads 1] [--repeats 1] [--warmup 1]
                               [--config configs/nervenet_single.yaml] [key=value ...]

``key=value`` are dotted overrides of the config; the PPO and model settings they change apply to both
sides (settings the peer cannot reproduce are refused by name). ``--threads N`` gives both sides N
torch threads (SB3 uses them for its rollout's forwards too; ours keeps its rollout at
``train.rollout_threads``); both step their envs on one thread. ``--repeats`` runs the two sides in
pairs, alternating which goes first, and the ratio is the pairs' median (the shared machines drift by
tens of percent within minutes). ``--steps`` is rounded up to whole iterations.

How the peer differs from ours, on purpose: its graph is per-sample ``HeteroData`` collated each call
(the thing measured); its observation statistics are VecNormalize's per flat entry (ours: per node
type and feature, so that they carry to other bodies; the same work per step); its log std is SB3's
one per actuator (ours: one shared scalar); SB3's lr is decayed from the progress after the rollout
(ours: before it); SB3 uses plain Adam (ours: the fused one). Where the peer might do more work than
ours it does not: messages are a Linear + tanh per source node, not per edge, and like ours the last
step updates only the node types the outputs read.

SB3 comes from the ``bench`` extra: ``pip install -e .[bench]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

os.environ.setdefault("WANDB_MODE", "disabled")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from stable_baselines3.common.policies import ActorCriticPolicy  # noqa: E402
from torch import Tensor, nn  # noqa: E402
from torch_geometric.data import Batch, HeteroData  # noqa: E402
from torch_geometric.nn import HeteroConv, MessagePassing  # noqa: E402

import mtnerve  # noqa: E402, F401  (registers the environments)
from mtnerve.morphology import NODE_FEATURES, Morphology  # noqa: E402

EdgeType = tuple[str, str, str]


# ---------------------------------------------------------------------- the peer: PyG NerveNet in SB3
def _linear(n_in: int, n_out: int, gain: float) -> nn.Linear:
    """Orthogonal weights of this gain, zero bias (the CleanRL/SB3 init that mtnerve also uses)."""
    layer = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def _tanh_mlp(n_in: int, hidden: Sequence[int], n_out: int | None, out_gain: float = math.sqrt(2)) -> nn.Sequential:
    """``n_in → hidden... → n_out`` with tanh between layers; ``n_out=None`` ends on the last hidden tanh."""
    layers: list[nn.Module] = []
    width = n_in
    for h in hidden:
        layers += [_linear(width, h, math.sqrt(2)), nn.Tanh()]
        width = h
    if n_out is not None:
        layers.append(_linear(width, n_out, out_gain))
    return nn.Sequential(*layers)


class NerveNetMessage(MessagePassing):
    """One edge type's messages: ``m_v = aggr_{u→v} tanh(W h_u + b)`` (0 where ``v`` has no incoming edge).
    The Linear runs once per source node and ``propagate`` gathers its rows per edge (the GCNConv idiom)."""

    def __init__(self, d: int, aggr: str = "mean") -> None:
        super().__init__(aggr=aggr)
        self.lin = _linear(d, d, math.sqrt(2))

    def forward(self, x: Tensor | tuple[Tensor, Tensor], edge_index: Tensor) -> Tensor:
        x_src, x_dst = (x, x) if isinstance(x, Tensor) else x
        msg = torch.tanh(self.lin(x_src))
        return self.propagate(edge_index, x=(msg, x_dst), size=(x_src.shape[0], x_dst.shape[0]))

    def message(self, x_j: Tensor) -> Tensor:
        return x_j


class PygNerveNet(nn.Module):
    """SB3's ``mlp_extractor`` for one body: the NerveNet graph network (actor) and the value MLP (critic).

    ``forward_actor(obs (B, obs_dim)) → (B, J·d)``: the final states of the B graphs' J joint nodes.
    Each call builds one ``HeteroData`` per sample from the body's :class:`Morphology` (node features
    gathered from the flat observation by its layout, the fixed typed ``edge_index``) and collates
    them with ``Batch.from_data_list``; then a Linear + tanh input model per node type, T steps of
    ``HeteroConv`` (one :class:`NerveNetMessage` per edge type, summed over the edge types arriving at
    a node) each followed by a ``GRUCell`` per node type (weights shared across steps).
    ``forward_critic(obs) → (B, value_layers[-1])``: the value MLP's hidden layers on the flat
    observation (SB3's ``value_net`` is its last Linear), mtnerve's ``value: mlp``.
    """

    def __init__(
        self,
        morphology: Morphology,
        hidden: int = 64,
        propagation_steps: int = 4,
        input_layers: Sequence[int] = (),
        aggregation: str = "mean",
        value_layers: Sequence[int] = (64, 64),
    ) -> None:
        super().__init__()
        m = morphology
        self.d, self.steps = hidden, propagation_steps
        self.num_joints = m.num_nodes("joint")
        self.latent_dim_pi = self.num_joints * hidden
        self.latent_dim_vf = value_layers[-1]
        self.node_types = m.node_types
        edge_types = m.edge_types
        # The body's fixed structure, read once: where each node feature sits in the flat observation
        # (index obs_dim reads a 0 pad, obs_dim + 1 a 1 pad: body nodes' constant), and the typed edges.
        self.feature_index = {}
        for t in self.node_types:
            idx = m.feature_index(t)
            pad = m.obs_dim + 1 if t == "body" else m.obs_dim
            self.feature_index[t] = torch.from_numpy(np.where(idx >= 0, idx, pad))
        self.edge_index = {et: torch.from_numpy(m.edge_index(et)) for et in edge_types}

        # Work back from the joint states the output reads: which node types each step must update
        # (the last step only the joints), hence which edge types it runs.
        live, self.step_types, self.step_edges = {"joint"}, [], []
        for _ in range(propagation_steps):
            into = [et for et in edge_types if et[2] in live]
            self.step_types.insert(0, tuple(t for t in self.node_types if t in live))
            self.step_edges.insert(0, into)
            live |= {et[0] for et in into}
        self.input = nn.ModuleDict(
            {
                t: nn.Sequential(_tanh_mlp(len(NODE_FEATURES[t]), input_layers, hidden), nn.Tanh())
                for t in self.node_types
            }
        )
        self.conv = HeteroConv({et: NerveNetMessage(hidden, aggregation) for et in edge_types}, aggr="sum")
        self.gru = nn.ModuleDict(
            {t: nn.GRUCell(hidden, hidden) for t in sorted({t for s in self.step_types for t in s})}
        )
        self.value = _tanh_mlp(m.obs_dim, value_layers, None)

    def graphs(self, obs: Tensor) -> Batch:
        """``(B, obs_dim)`` → ``Batch.from_data_list`` of the B samples' graphs."""
        b = obs.shape[0]
        padded = torch.cat([obs, obs.new_zeros(b, 1), obs.new_ones(b, 1)], dim=1)
        x = {t: padded[:, idx] for t, idx in self.feature_index.items()}  # (B, n_t, F_t)
        data = []
        for i in range(b):
            g = HeteroData()
            for t in self.node_types:
                g[t].x = x[t][i]
            for et, ei in self.edge_index.items():
                g[et].edge_index = ei
            data.append(g)
        return Batch.from_data_list(data)

    def forward_actor(self, obs: Tensor) -> Tensor:
        batch = self.graphs(obs)
        h = {t: self.input[t](batch[t].x) for t in self.node_types}
        edge_index = batch.edge_index_dict
        for types, edges in zip(self.step_types, self.step_edges):
            msg = self.conv(h, {et: edge_index[et] for et in edges})
            h = {t: self.gru[t](msg[t] if t in msg else torch.zeros_like(h[t]), h[t]) for t in types}
        return h["joint"].reshape(obs.shape[0], self.latent_dim_pi)  # PyG keeps graph-major node order

    def forward_critic(self, obs: Tensor) -> Tensor:
        return self.value(obs)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        return self.forward_actor(obs), self.forward_critic(obs)


class SharedJointHead(nn.Module):
    """SB3's ``action_net``: one output MLP shared by every joint, ``(B, J·d) → (B, A)`` action means
    in the env's actuator order (the joint row each actuator drives: ``Morphology.action_to_joint``)."""

    def __init__(self, morphology: Morphology, hidden: int = 64, output_layers: Sequence[int] = (64,)) -> None:
        super().__init__()
        self.d = hidden
        self.net = _tanh_mlp(hidden, output_layers, 1, out_gain=0.01)
        self.register_buffer("action_to_joint", torch.from_numpy(np.asarray(morphology.action_to_joint)))

    def forward(self, latent: Tensor) -> Tensor:
        per_joint = self.net(latent.reshape(latent.shape[0], -1, self.d)).squeeze(-1)  # (B, J)
        return per_joint[:, self.action_to_joint]


class PygNerveNetPolicy(ActorCriticPolicy):
    """SB3 actor-critic with :class:`PygNerveNet` as its ``mlp_extractor`` and :class:`SharedJointHead` as
    its ``action_net``; SB3's diagonal Gaussian (state-independent log std per actuator) and ``value_net``
    (a Linear on the value MLP's last hidden layer) as they are.

    ``morphology`` is the body; ``nervenet`` the keyword arguments of :class:`PygNerveNet`;
    ``output_layers`` the output MLP's hidden sizes. Initialised like mtnerve's NerveNet (orthogonal,
    gain √2 on hidden layers, 0.01 on the action output, 1 on the value output, PyTorch's default for
    the GRUs), so SB3's own orthogonal init, which would give every Linear of the action head 0.01, is off."""

    def __init__(self, observation_space, action_space, lr_schedule, *, morphology: Morphology,
                 nervenet: dict | None = None, output_layers: Sequence[int] = (64,), **kwargs) -> None:  # fmt: skip
        self.morphology = morphology
        self.nervenet = dict(nervenet or {})
        self.output_layers = tuple(output_layers)
        kwargs["ortho_init"] = False
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build_mlp_extractor(self) -> None:
        self.mlp_extractor = PygNerveNet(self.morphology, **self.nervenet)

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)  # the extractor, a Linear action_net (replaced here), log std, value_net, Adam
        self.action_net = SharedJointHead(self.morphology, self.mlp_extractor.d, self.output_layers)
        nn.init.orthogonal_(self.value_net.weight, 1.0)
        nn.init.zeros_(self.value_net.bias)
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)


# ---------------------------------------------------------------------- settings shared by both sides
def peer_settings(cfg) -> tuple[dict, dict, dict]:
    """``(ppo kwargs, VecNormalize kwargs or None, policy kwargs)`` for SB3 from mtnerve's resolved
    config; raises ``ValueError`` naming a setting the peer cannot reproduce."""
    p, m = cfg.ppo, cfg.model
    refuse = {
        "model.kind": (m.kind, "nervenet"),
        "model.message": (m.message, "mlp"),
        "model.message_layers": (m.message_layers, []),
        "model.update": (m.update, "gru"),
        "model.output": (m.output, "shared"),
        "model.value": (m.value, "mlp"),
    }
    for key, (value, want) in refuse.items():
        if value != want:
            raise ValueError(f"{key}={value!r}: the peer implements only {want!r}")
    if len(cfg.env.walkers) + len(cfg.env.xml_files) != 1:
        raise ValueError("the peer trains one body: give exactly one walker (--walker)")
    if p.lr_schedule == "kl_adaptive":
        raise ValueError("ppo.lr_schedule='kl_adaptive' has no SB3 counterpart: use linear or constant")
    lr = p.lr

    def schedule(progress_remaining: float) -> float:
        return lr * progress_remaining if p.lr_schedule == "linear" else lr

    ppo = dict(
        learning_rate=schedule,
        n_steps=p.steps_per_env,
        batch_size=p.minibatch_size,
        n_epochs=p.epochs,
        gamma=p.gamma,
        gae_lambda=p.gae_lambda,
        clip_range=p.clip_coef,
        clip_range_vf=p.clip_coef if p.clip_value_loss else None,
        normalize_advantage=p.norm_adv,
        ent_coef=p.ent_coef,
        vf_coef=p.vf_coef,
        max_grad_norm=p.max_grad_norm,
        # SB3 stops at the first minibatch whose KL exceeds 1.5 target_kl, ours after an epoch whose mean does.
        target_kl=p.target_kl if p.kl_early_stop else None,
    )
    vecnorm = None
    if p.norm_obs or p.norm_reward:
        vecnorm = dict(norm_obs=p.norm_obs, norm_reward=p.norm_reward, clip_obs=p.obs_clip,
                       clip_reward=p.reward_clip, gamma=p.gamma, epsilon=1e-8)  # fmt: skip
    policy = dict(
        nervenet=dict(hidden=m.hidden, propagation_steps=m.propagation_steps, input_layers=tuple(m.input_layers),
                      aggregation=m.aggregation, value_layers=tuple(m.value_layers)),
        output_layers=tuple(m.output_layers),
        log_std_init=m.init_log_std,
        optimizer_kwargs=dict(eps=p.adam_eps),
    )  # fmt: skip
    return ppo, vecnorm, policy


def morphology_of(cfg) -> Morphology:
    from mtnerve.envs.group import task_morphologies

    return task_morphologies(cfg.env, body_nodes=cfg.model.body_nodes)[0]


# ---------------------------------------------------------------------- the two runs
def summarise(iters: list[tuple[int, float, float, float]], warmup: int, returns: list[float]) -> dict:
    """Per iteration ``(env steps, wall s, rollout s, update s)`` → the rates with and without warm-up."""
    kept = iters[warmup:]
    steps, wall = sum(i[0] for i in kept), sum(i[1] for i in kept)
    return {
        "steps": sum(i[0] for i in iters),
        "iterations": len(iters),
        "measured_steps": steps,
        "wall": wall,
        "sps": steps / wall,
        "sps_all": sum(i[0] for i in iters) / sum(i[1] for i in iters),
        "rollout_s": sum(i[2] for i in kept),
        "update_s": sum(i[3] for i in kept),
        "return": float(np.mean(returns)) if returns else float("nan"),
    }


def run_peer(cfg, threads: int, warmup: int) -> dict:
    """SB3 PPO with :class:`PygNerveNetPolicy` for ``cfg.train.total_steps`` env steps."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from mtnerve.envs.group import make_env_fn

    class Clock(BaseCallback):
        """Wall-clock times at every rollout's start and end (an iteration is a rollout, then ``train()``)."""

        def __init__(self) -> None:
            super().__init__()
            self.starts: list[float] = []
            self.ends: list[float] = []

        def _on_rollout_start(self) -> None:
            self.starts.append(time.perf_counter())

        def _on_rollout_end(self) -> None:
            self.ends.append(time.perf_counter())

        def _on_step(self) -> bool:
            return True

    torch.set_num_threads(threads)
    ppo_kwargs, vecnorm, policy_kwargs = peer_settings(cfg)
    # The env mtnerve's run makes (gym.make of mtnerve/Walker-<W>-v0, checker off), in SB3's Monitor.
    env = make_vec_env(make_env_fn(cfg.env, 0), n_envs=cfg.env.envs_per_walker, seed=cfg.train.seed,
                       vec_env_cls=DummyVecEnv)  # fmt: skip
    if vecnorm is not None:
        env = VecNormalize(env, **vecnorm)
    policy_kwargs["morphology"] = morphology_of(cfg)
    model = PPO(PygNerveNetPolicy, env, policy_kwargs=policy_kwargs, seed=cfg.train.seed, device="cpu", verbose=0,
                **ppo_kwargs)  # fmt: skip
    clock = Clock()
    batch = cfg.ppo.steps_per_env * cfg.env.envs_per_walker
    model.learn(total_timesteps=cfg.train.total_steps, callback=clock)
    end = time.perf_counter()
    env.close()
    bounds = clock.starts + [end]
    iters = [(batch, b - a, e - a, b - e) for a, e, b in zip(bounds, clock.ends, bounds[1:])]
    returns = [ep["r"] for ep in list(model.ep_info_buffer)[-10:]]
    out = summarise(iters, warmup, returns)
    out["params"] = sum(p.numel() for p in model.policy.parameters())
    return out


def run_ours(cfg, warmup: int) -> dict:
    """One mtnerve training run of ``cfg`` in a temporary directory."""
    from mtnerve.train import train

    torch.set_num_threads(cfg.train.torch_threads)
    with tempfile.TemporaryDirectory() as tmp:
        result = train(cfg, Path(tmp) / "run")
        rows = [json.loads(line) for line in (Path(tmp) / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = np.diff([0] + [r["global_step"] for r in rows]).tolist()
    iters = [(k, k / r["sps"], r["time/env_s"] + r["time/policy_s"], r["time/update_s"]) for k, r in zip(steps, rows)]
    ret = rows[-1].get(f"return/{cfg.env.walkers[0]}")
    out = summarise(iters, warmup, [] if ret is None else [ret])
    out["params"] = sum(p.numel() for p in result.policy.parameters())
    return out


# ---------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--walker", default="Hopper", help="the body both sides train on (default Hopper)")
    parser.add_argument(
        "--steps", type=int, default=20480, help="env steps for each side, rounded up to whole iterations"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads for both sides (default 1)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="pairs of runs, alternating which side goes first; the ratio is the pairs' median")  # fmt: skip
    parser.add_argument("--warmup", type=int, default=1, help="first iterations of each side left out of the rate")
    parser.add_argument("--config", default="configs/nervenet_single.yaml")
    parser.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. ppo.minibatch_size=128")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.threads < 1 or args.warmup < 0:
        parser.error("--repeats and --threads must be at least 1, --warmup at least 0")

    from mtnerve import fast
    from mtnerve.config import load_config

    base = [f"env.walkers=[{args.walker}]", "env.xml_files=[]", "train.progress=false", "wandb.mode=disabled",
            "train.checkpoint_every=1000000", "train.device=cpu", "train.rollout_device=cpu",
            f"train.torch_threads={args.threads}", "train.env_threads=1"]  # fmt: skip
    cfg = load_config(args.config, base + args.overrides)
    batch = cfg.batch_steps
    iterations = max(math.ceil(args.steps / batch), args.warmup + 1)
    cfg = load_config(args.config, base + args.overrides + [f"train.total_steps={iterations * batch}"])
    try:
        peer_settings(cfg)
    except ValueError as exc:
        parser.error(str(exc))
    m, p = cfg.model, cfg.ppo
    body = morphology_of(cfg)
    kernels = "fused C++" if fast.available() else "PyTorch ops"
    import stable_baselines3
    import torch_geometric

    print(f"machine: {os.cpu_count()} cpus, torch {torch.__version__}, torch_geometric {torch_geometric.__version__}, "
          f"stable-baselines3 {stable_baselines3.__version__}; {args.threads} torch thread(s) for both; "
          f"ours: NerveNet step {kernels} (MTNERVE_KERNELS={fast.mode()}), precision {cfg.train.precision}")  # fmt: skip
    print(f"body: {body!r} (env mtnerve/Walker-{args.walker}-v0)")
    print(f"both: {args.config} + env.walkers=[{args.walker}]: {cfg.env.envs_per_walker} envs x {p.steps_per_env} steps "
          f"= {batch} per iteration, {iterations} iterations ({iterations * batch} env steps), {p.epochs} epochs, "
          f"minibatch {p.minibatch_size}, gamma {p.gamma}, lambda {p.gae_lambda}, clip {p.clip_coef}, lr {p.lr} "
          f"({p.lr_schedule}), grad clip {p.max_grad_norm}, norm obs/reward {p.norm_obs}/{p.norm_reward}")  # fmt: skip
    print(f"network: hidden {m.hidden}, {m.propagation_steps} steps, GRU, {m.aggregation} messages, output MLP "
          f"{m.output_layers} shared over joints, value MLP {m.value_layers}; rate over iterations "
          f"{args.warmup + 1}..{iterations} (warm-up excluded on both sides)")  # fmt: skip

    pairs = []
    for r in range(args.repeats):
        if r % 2 == 0:
            ours = run_ours(cfg, args.warmup)
            theirs = run_peer(cfg, args.threads, args.warmup)
        else:
            theirs = run_peer(cfg, args.threads, args.warmup)
            ours = run_ours(cfg, args.warmup)
        pairs.append((ours["sps"] / theirs["sps"], ours, theirs))
        print(f"pair {r + 1}/{args.repeats}: ours {ours['sps']:.0f} steps/s, peer {theirs['sps']:.0f} steps/s, "
              f"ratio {ours['sps'] / theirs['sps']:.2f}")  # fmt: skip
    ratio, ours, theirs = sorted(pairs, key=lambda x: x[0])[len(pairs) // 2]

    print(f"\nmedian pair of {len(pairs)}:")
    head = f"{'side':46s} {'params':>7s} {'steps/s':>8s} {'incl. warm-up':>13s} {'rollout s':>9s} {'update s':>9s} {'return':>8s}"
    print(head)
    for name, s in (("ours: mtnerve NerveNet PPO", ours), ("peer: PyG NerveNet (from_data_list) + SB3 PPO", theirs)):
        print(f"{name:46s} {s['params']:7d} {s['sps']:8.0f} {s['sps_all']:13.0f} {s['rollout_s']:9.1f} "
              f"{s['update_s']:9.1f} {s['return']:8.1f}")  # fmt: skip
    print(f"(rates over {ours['measured_steps']} env steps each; rollout/update seconds over the same iterations; "
          "return: mean of the last episodes, a sanity check, not a learning comparison)")  # fmt: skip
    if len(pairs) > 1:
        print(f"pair ratios: {', '.join(f'{x[0]:.2f}' for x in pairs)}")
    print(f"sps_ratio_vs_pyg_sb3={ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
