"""The PPO update, normalisation and reward scaling."""

import json
import shutil
from pathlib import Path

import gymnasium
import pytest
import torch
from helpers import tiny_config

from mtnerve.envs.group import task_morphologies
from mtnerve.models import build_model
from mtnerve.models.base import gaussian_log_prob
from mtnerve.morphology import Morphology
from mtnerve.ppo import NonFiniteError, ObsNormalizer, PPOUpdater, RewardScaler, TaskBatch, ppo_loss
from mtnerve.ppo.ppo import Minibatch, make_adam

GYM_ASSETS = Path(gymnasium.__file__).parent / "envs/mujoco/assets"


@pytest.fixture
def bodies():
    return task_morphologies(tiny_config().env)


def fixed_batches(policy, bodies, n=96, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = []
    with torch.no_grad():
        for i, m in enumerate(bodies):
            obs = torch.randn(n, m.obs_dim, generator=g)
            res = policy([obs], [i])
            act = res.mean[0] + torch.randn(n, m.act_dim, generator=g) * res.log_std[0].exp()
            out.append(TaskBatch(obs, act, gaussian_log_prob(res.mean[0], res.log_std[0], act), res.value[0],
                                 torch.randn(n, generator=g), torch.randn(n, generator=g)))  # fmt: skip
    return out


def full_minibatch(batches):
    tasks = list(range(len(batches)))
    return Minibatch(tasks, [b.obs for b in batches], [b.actions for b in batches], [b.logprobs for b in batches],
                     [b.values for b in batches], [b.advantages for b in batches], [b.returns for b in batches])  # fmt: skip


@pytest.mark.parametrize("kind", ["nervenet", "mlp"])
def test_one_update_on_a_fixed_batch_lowers_the_clipped_loss(kind, bodies):
    torch.manual_seed(0)
    cfg = tiny_config("ppo.epochs=4", kind=kind)
    policy = build_model(cfg.model, bodies)
    batches = fixed_batches(policy, bodies)
    before, _ = ppo_loss(policy, full_minibatch(batches), cfg.ppo)
    stats = PPOUpdater(policy, cfg.ppo).update(batches)
    after, _ = ppo_loss(policy, full_minibatch(batches), cfg.ppo)
    assert after.item() < before.item()
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance"):
        assert key in stats
    assert stats["approx_kl"] >= 0 and 0 <= stats["clipfrac"] <= 1


def test_task_weighting_averages_each_bodys_mean_loss(bodies):
    cfg = tiny_config("ppo.norm_adv=false")
    policy = build_model(cfg.model, bodies)
    batches = fixed_batches(policy, bodies)
    batches[1] = TaskBatch(*(x[:10] for x in vars(batches[1]).values()))  # unequal sample counts
    mb = full_minibatch(batches)
    both, _ = ppo_loss(policy, mb, cfg.ppo)
    singles = [ppo_loss(policy, Minibatch([i], *([getattr(mb, f)[i]] for f in
               ("obs", "actions", "logprobs", "values", "advantages", "returns"))), cfg.ppo)[0] for i in range(2)]  # fmt: skip
    torch.testing.assert_close(both, (singles[0] + singles[1]) / 2)
    per_sample, _ = ppo_loss(policy, mb, tiny_config("ppo.norm_adv=false", "ppo.task_weighting=sample").ppo)
    torch.testing.assert_close(per_sample, (96 * singles[0] + 10 * singles[1]) / 106)


@pytest.mark.skipif(shutil.which("g++") is None, reason="no C++ compiler to build the kernels")
@pytest.mark.parametrize("kind", ["nervenet", "mlp"])
@pytest.mark.parametrize(
    "options", [(), ("ppo.clip_value_loss=true",), ("ppo.task_weighting=sample", "ppo.norm_adv=false")]
)
def test_the_fused_loss_equals_the_pytorch_loss_and_its_gradients(kind, options, bodies):
    """The C++ loss (one autograd node) against the same loss in PyTorch ops: value, parts and every
    parameter's gradient, on unequal group sizes and a moved policy, so that ratios leave the clip
    range and value clipping binds for some samples."""
    torch.manual_seed(0)
    cfg = tiny_config("ppo.clip_coef=0.1", *options, kind=kind)
    policy = build_model(cfg.model, bodies)
    batches = fixed_batches(policy, bodies)
    batches[1] = TaskBatch(*(x[:37] for x in vars(batches[1]).values()))
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.1 * torch.randn_like(p))
    mb = full_minibatch(batches)
    results = []
    for fused in (True, False):
        policy.zero_grad()
        loss, parts = ppo_loss(policy, mb, cfg.ppo, fused=fused)
        assert (type(loss.grad_fn).__name__ == "_PPOLossBackward") == fused
        loss.backward()
        results.append((loss.detach(), parts, [p.grad.clone() for p in policy.parameters()]))
    (loss_f, parts_f, grads_f), (loss_t, parts_t, grads_t) = results
    assert 0.05 < parts_t["clipfrac"] < 0.95  # both branches of the clipped surrogate are exercised
    torch.testing.assert_close(loss_f, loss_t, rtol=1e-5, atol=1e-6)
    for key in parts_t:
        torch.testing.assert_close(parts_f[key], parts_t[key], rtol=1e-5, atol=1e-6)
    for gf, gt in zip(grads_f, grads_t):
        torch.testing.assert_close(gf, gt, rtol=1e-4, atol=1e-6)


@pytest.mark.skipif(shutil.which("g++") is None, reason="no C++ compiler to build the kernels")
@pytest.mark.parametrize("max_norm", [0.05, 100.0])  # clipping binds / does not
def test_the_fused_clip_and_adam_step_equals_pytorchs(max_norm, bodies, monkeypatch):
    """Two epochs of updates with clipping + Adam in one C++ call and with clip_grad_norm_ +
    torch.optim.Adam, from the same weights and minibatch order: the same weights, Adam state and
    logged gradient norm (to float32 rounding), and the C++ path ran after the first step."""
    import copy

    from mtnerve import fast

    calls = []
    real = fast.ppo.clip_adam_supports
    monkeypatch.setattr(fast.ppo, "clip_adam_supports", lambda *a: calls.append(real(*a)) or calls[-1])
    torch.manual_seed(0)
    cfg = tiny_config("ppo.epochs=2", f"ppo.max_grad_norm={max_norm}")
    policy = build_model(cfg.model, bodies)
    batches = fixed_batches(policy, bodies)
    runs = []
    for fused in (True, False):
        net = copy.deepcopy(policy)
        updater = PPOUpdater(net, cfg.ppo)
        updater.fused_step = fused
        torch.manual_seed(1)
        stats = updater.update(batches)
        runs.append((net, updater, stats))
    (net_f, upd_f, stats_f), (net_t, upd_t, stats_t) = runs
    assert calls[0] is False and len(calls) > 2 and all(calls[1:])  # the first step creates Adam's state
    assert stats_f["grad_norm"] == pytest.approx(stats_t["grad_norm"], rel=1e-5)
    if max_norm < 1:
        assert stats_t["grad_norm"] > max_norm
    for (name, a), b in zip(net_f.named_parameters(), net_t.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)
        sa, sb = upd_f.optimizer.state[a], upd_t.optimizer.state[b]
        assert sa["step"].item() == sb["step"].item() == 2 * 96 * 2 // 64
        torch.testing.assert_close(sa["exp_avg"], sb["exp_avg"], rtol=1e-4, atol=1e-8)
        torch.testing.assert_close(sa["exp_avg_sq"], sb["exp_avg_sq"], rtol=1e-4, atol=1e-10)


def test_non_finite_loss_stops_the_update_before_the_weights_change(bodies):
    cfg = tiny_config()
    policy = build_model(cfg.model, bodies)
    batches = fixed_batches(policy, bodies)
    batches[0].advantages[:] = float("nan")  # every minibatch, the first one included, sees a NaN
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    with pytest.raises(NonFiniteError, match="loss"):
        PPOUpdater(policy, cfg.ppo).update(batches)
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(v, before[k])


def test_obs_statistics_are_kept_per_node_type_and_feature_slot(bodies):
    hopper, wolf = bodies
    norm = ObsNormalizer()
    x_h, x_w = torch.randn(50, hopper.obs_dim) * 3 + 1, torch.randn(40, wolf.obs_dim) * 2 - 1
    norm.update([x_h, x_w], [hopper, wolf])
    # Joint "pos": every joint's qpos entry of both bodies, pooled.
    pos = lambda m, x: x[:, [s.start for s in m.obs_layout if m.nodes[s.node].type == "joint"]].reshape(-1)  # noqa: E731
    pooled = torch.cat([pos(hopper, x_h), pos(wolf, x_w)]).double()
    k = norm.keys.index(("joint", "pos"))
    torch.testing.assert_close(norm.rms.mean[k], pooled.mean(), atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(norm.rms.var[k], pooled.var(unbiased=False), atol=1e-3, rtol=1e-3)
    out = norm.normalize(x_h, hopper)
    assert out.shape == x_h.shape and out.abs().max() <= 10.0


def test_obs_statistics_transfer_to_an_unseen_body(bodies):
    norm = ObsNormalizer()
    norm.update([torch.randn(20, m.obs_dim) + 2 for m in bodies], bodies)
    unseen = Morphology.from_xml(GYM_ASSETS / "walker2d_v5.xml")
    obs = torch.randn(5, unseen.obs_dim)
    out = norm.normalize(obs, unseen)
    idx = norm.stat_index(unseen)
    expected = (obs.double() - norm.rms.mean[idx]) / (norm.rms.var[idx] + 1e-8).sqrt()
    torch.testing.assert_close(out, expected.float().clamp(-10, 10))


def test_reward_scaling_is_per_task():
    scaler = RewardScaler(num_tasks=2, envs_per_task=2, gamma=0.99)
    no = torch.zeros(4, dtype=torch.bool)
    g = torch.Generator().manual_seed(0)  # its own stream: the 5% bound is not met for every seed
    for _ in range(300):
        out = scaler(torch.tensor([1.0, 1.0, 100.0, 100.0]) + torch.randn(4, generator=g) * 0.1, no)
    assert out[:2].mean() == pytest.approx(out[2:].mean().item(), rel=0.05)


def test_rollout_bootstraps_time_limit_truncations_with_the_final_observation(bodies):
    import gymnasium as gym

    from mtnerve.envs.group import TaskEnvs
    from mtnerve.ppo import RolloutBuffer, collect_rollout

    cfg = tiny_config("env.walkers=[Wolf]")  # Wolf does not fall within 5 steps
    policy = build_model(cfg.model, bodies[1:])
    make = lambda: gym.make("mtnerve/Walker-Wolf-v0", max_episode_steps=5, disable_env_checker=True)  # noqa: E731
    task = TaskEnvs([make, make])
    task.reset(seed=0)
    buffer = RolloutBuffer(12, 2, [bodies[1].obs_dim], [bodies[1].act_dim])
    times = collect_rollout(policy, [task], buffer, ObsNormalizer(), None, 12)
    expected = torch.zeros(12, 2, dtype=torch.bool)
    expected[[4, 9]] = True
    assert torch.equal(buffer.truncated, expected)
    assert not buffer.terminated.any()
    assert (buffer.final_values[expected] != 0).all() and (buffer.final_values[~expected] == 0).all()
    assert [(e.task, e.length) for e in times.episodes] == [(0, 5)] * 4


def test_threaded_env_stepping_gives_the_same_rollout(bodies):
    """Envs stepped one by one on 2 or 3 Python threads, or as one MuJoCo Batch per body on 1, 2 or
    3 threads, fill the buffer exactly as one thread stepping them one by one does, episode ends and
    resets included (3 envs per task: an uneven split), and report the episodes in the same order.
    (On MuJoCo 3, which has no batch, only the Python threads.)"""
    import gymnasium as gym

    from mtnerve.envs.batched import Batch
    from mtnerve.envs.group import EnvStepper, TaskEnvs
    from mtnerve.ppo import RolloutBuffer, collect_rollout

    cfg = tiny_config()
    policy = build_model(cfg.model, bodies)

    def rollout(threads, batched):
        tasks = []
        for i, m in enumerate(bodies):  # short time limits: every env ends an episode and resets
            make = lambda name=m.name: gym.make(
                f"mtnerve/Walker-{name}-v0", max_episode_steps=7, disable_env_checker=True
            )
            tasks.append(TaskEnvs([make] * 3, threads=threads, batched=batched))
            tasks[-1].reset(seed=10 * i)
        buffer = RolloutBuffer(16, 3, [m.obs_dim for m in bodies], [m.act_dim for m in bodies])
        torch.manual_seed(0)
        stepper = EnvStepper(tasks, threads)
        assert (stepper._pool is not None) == (threads > 1 and not batched)
        times = collect_rollout(policy, tasks, buffer, ObsNormalizer(), None, 16, stepper)
        stepper.close()
        return buffer, [(e.task, e.ret, e.length) for e in times.episodes]

    one, episodes = rollout(1, batched=False)
    assert one.truncated.any() and len(episodes) > 0
    for threads, batched in ((2, False), (3, False), (1, True), (2, True), (3, True)):
        if batched and Batch is None:
            continue
        other, other_episodes = rollout(threads, batched)
        assert other_episodes == episodes
        for name in ("rewards", "values", "logprobs", "terminated", "truncated", "final_values", "last_values"):
            assert torch.equal(getattr(other, name), getattr(one, name)), name
        for a, b in zip(other.obs + other.actions, one.obs + one.actions):
            assert torch.equal(a, b)
    with pytest.raises(ValueError, match="at least 1"):
        EnvStepper([], 0)


def test_lr_schedules():
    policy = torch.nn.Linear(2, 2)
    linear = PPOUpdater(policy, tiny_config("ppo.lr=1e-3").ppo)
    assert linear.start_iteration(0.25) == pytest.approx(7.5e-4)
    adaptive = PPOUpdater(policy, tiny_config("ppo.lr=1e-3", "ppo.lr_schedule=kl_adaptive", "ppo.target_kl=0.01").ppo)
    adaptive._adapt_lr(0.05)
    assert adaptive.start_iteration(0.5) == pytest.approx(1e-3 / 1.5)
    adaptive._adapt_lr(0.001)
    adaptive._adapt_lr(0.001)
    assert adaptive.lr == pytest.approx(1.5e-3)


# ---------------------------------------------------------------------- minibatches
def test_stratified_minibatches_hold_k_samples_of_every_task_and_cover_each_sample_once():
    from mtnerve.ppo.ppo import minibatch_indices

    torch.manual_seed(0)
    sizes, mb = [100, 100, 100], 30  # k = 10 per task; 10 minibatches
    offsets = torch.tensor([0, 100, 200, 300])
    idx = minibatch_indices(sizes, mb)
    assert len(idx) == 10
    for i in idx:
        task = torch.searchsorted(offsets[1:], i, right=True)
        assert torch.bincount(task, minlength=3).tolist() == [10, 10, 10]
    assert sorted(torch.cat(idx).tolist()) == list(range(300))
    # A remainder minibatch is still stratified: 100 = 3·32 + 4 per task.
    idx = minibatch_indices(sizes, 96)
    assert [i.numel() for i in idx] == [96, 96, 96, 12]
    assert sorted(torch.cat(idx).tolist()) == list(range(300))


@pytest.mark.parametrize("sizes, mb", [([100, 60], 40), ([50, 50, 50], 40)])
def test_unequal_tasks_or_an_indivisible_minibatch_fall_back_to_random_mixing(sizes, mb):
    from mtnerve.ppo.ppo import minibatch_indices

    idx = minibatch_indices(sizes, mb)
    assert [i.numel() for i in idx[:-1]] == [mb] * (len(idx) - 1)
    assert sorted(torch.cat(idx).tolist()) == list(range(sum(sizes)))


def test_stratified_and_random_mixing_give_the_same_loss_on_the_same_samples(bodies):
    from mtnerve.ppo.ppo import make_minibatch, minibatch_indices

    torch.manual_seed(0)
    cfg = tiny_config()
    policy = build_model(cfg.model, bodies)
    batches = fixed_batches(policy, bodies, n=64)
    offsets = torch.tensor([0, 64, 128])
    strat = minibatch_indices([64, 64], 32)[0]  # 16 of each task, grouped by task
    mixed = strat[torch.randperm(strat.numel())]  # the same samples in a random mixing order
    a, pa = ppo_loss(policy, make_minibatch(batches, strat, offsets), cfg.ppo)
    b, pb = ppo_loss(policy, make_minibatch(batches, mixed, offsets), cfg.ppo)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    for k in pa:
        torch.testing.assert_close(pa[k], pb[k], rtol=0, atol=1e-6)


def test_the_fused_adam_makes_the_same_steps_as_the_reference_loop(bodies):
    torch.manual_seed(0)
    cfg = tiny_config()
    a, b = build_model(cfg.model, bodies), build_model(cfg.model, bodies)
    b.load_state_dict(a.state_dict())
    start = [p.detach().clone() for p in a.parameters()]
    fused = make_adam(a.parameters(), lr=1e-2, eps=1e-5)
    loop = torch.optim.Adam(b.parameters(), lr=1e-2, eps=1e-5, foreach=False, fused=False)
    assert fused.defaults["fused"]
    batches = fixed_batches(a, bodies)
    for _ in range(3):
        for policy, opt in ((a, fused), (b, loop)):
            loss, _ = ppo_loss(policy, full_minibatch(batches), cfg.ppo)
            opt.zero_grad()
            loss.backward()
            opt.step()
    for (name, pa), pb in zip(a.named_parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6, msg=name)
    assert all(not torch.equal(p, p0) for p, p0 in zip(a.parameters(), start) if p.grad is not None)


@pytest.mark.parametrize(
    ("kind", "options"),
    [("mlp", ()), ("mlp_sharing", ()), ("mlp_aggregation", ()), ("treenet", ()), ("nervenet", ()),
     ("nervenet", ("model.value=shared",)), ("nervenet", ("model.value=gnn",))],
)  # fmt: skip
def test_a_value_only_update_trains_the_value_and_leaves_the_actions_exactly_as_they_were(kind, options, bodies):
    """A value warm-up's update (two of them: PyTorch's first Adam step, then the fused one) changes the
    values but not one bit of the action distribution; the same update without the flag moves the actions."""
    torch.manual_seed(0)
    cfg = tiny_config(*options, kind=kind)
    policy = build_model(cfg.model, bodies)
    batches = fixed_batches(policy, bodies)
    obs = [b.obs for b in batches]
    with torch.no_grad():
        before = policy(obs, [0, 1])
    updater = PPOUpdater(policy, cfg.ppo)
    for _ in range(2):
        stats = updater.update(batches, value_only=True)
    with torch.no_grad():
        after = policy(obs, [0, 1])
    for b, a in zip(before.mean + before.log_std, after.mean + after.log_std):
        assert torch.equal(b, a)
    assert not torch.allclose(torch.cat(before.value), torch.cat(after.value))
    assert stats["approx_kl"] == 0.0 and stats["clipfrac"] == 0.0  # the ratio stays exactly 1
    updater.update(batches)
    with torch.no_grad():
        moved = policy(obs, [0, 1])
    assert any(not torch.equal(a, m) for a, m in zip(after.mean, moved.mean))


def test_a_value_warmup_run_keeps_its_initial_policy_for_those_iterations_then_trains_it(tmp_path):
    """``ppo.value_warmup_iterations=2`` of a 4-iteration run: after 2 iterations (one of them resumed)
    every policy parameter equals the run's initial one, the value MLPs do not; after 4 the policy has
    moved, and only the warm-up iterations log a KL of exactly 0."""
    from mtnerve.checkpoint import load_checkpoint
    from mtnerve.distributed import SINGLE
    from mtnerve.train import build_run, seed_everything, train

    cfg = tiny_config("ppo.value_warmup_iterations=2")
    seed_everything(cfg.train.seed)  # as train() does before it builds the run
    initial = build_run(cfg, tmp_path / "unused", SINGLE, torch.device("cpu"), torch.device("cpu")).policy
    start = {k: v.detach().clone() for k, v in initial.state_dict().items()}
    value_keys = {k for k in start if initial.is_value_parameter(k)}
    assert value_keys and all(k.startswith("value_mlps.") for k in value_keys)

    train(cfg, tmp_path / "run", max_iterations=1)
    train(cfg, tmp_path / "run", resume=True, max_iterations=1)
    warm = load_checkpoint(tmp_path / "run")["policy"]
    assert all(torch.equal(start[k], warm[k]) for k in start if k not in value_keys)
    assert any(not torch.equal(start[k], warm[k]) for k in value_keys)
    train(cfg, tmp_path / "run", resume=True)
    last = load_checkpoint(tmp_path / "run")["policy"]
    assert any(not torch.equal(warm[k], last[k]) for k in start if k not in value_keys)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["approx_kl"] == 0.0 for r in rows] == [True, True, False, False]
