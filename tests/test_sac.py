"""SAC (mtnerve/sac/): the losses against hand computations, the tanh-squashed density against a
numerical one, the batched twin critics against two plain MLPs, the replay buffer's ring and files, and
one update against the Polyak rule."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from mtnerve.sac import (
    SAC,
    ReplayBuffer,
    SACHyper,
    TwinQ,
    actor_loss,
    alpha_loss,
    clamp_log_std,
    critic_loss,
    critic_target,
    polyak_update,
    squashed_gaussian_sample,
)
from mtnerve.sac.sac import LOG_STD_MAX, LOG_STD_MIN, log1m_tanh_sq

T = torch.tensor


# ---------------------------------------------------------------------- losses by hand
def test_the_critic_target_is_the_reward_plus_the_discounted_soft_min_of_the_next_qs():
    r, d, q1, q2, lp = [1.0, -0.5, 2.0], [0.0, 1.0, 0.0], [2.0, 3.0, -1.0], [1.5, 4.0, -0.5], [-0.3, 0.2, 1.1]
    alpha, gamma = 0.2, 0.99
    expected = [r[i] + gamma * (1 - d[i]) * (min(q1[i], q2[i]) - alpha * lp[i]) for i in range(3)]
    assert expected[1] == -0.5  # the terminal row is its reward alone
    y = critic_target(T(r), T(d), T(q1), T(q2), T(lp), alpha, gamma)
    assert y.tolist() == pytest.approx(expected, abs=1e-6)
    # 1 + 0.99 (1.5 + 0.06), written out once so that the formula above is checked as well
    assert y[0].item() == pytest.approx(2.5444, abs=1e-5)


def test_a_terminated_step_drops_the_bootstrap_and_a_truncated_step_stored_as_not_terminated_keeps_it():
    buffer = ReplayBuffer(4, 1, 1)
    # Same transition twice: once it ended in a fall (terminated), once the time limit cut it (truncated:
    # stored with terminated = 0 and the true final observation).
    terminated, truncated = np.array([True, False]), np.array([False, True])
    buffer.add(np.zeros((2, 1)), np.zeros((2, 1)), np.array([1.0, 1.0]), np.ones((2, 1)), terminated)
    assert buffer.terminated[:2].tolist() == [1.0, 0.0] and truncated[1]
    d = torch.from_numpy(buffer.terminated[:2])
    y = critic_target(T([1.0, 1.0]), d, T([5.0, 5.0]), T([4.0, 4.0]), T([0.5, 0.5]), 0.1, 0.9)
    assert y[0].item() == pytest.approx(1.0)
    assert y[1].item() == pytest.approx(1.0 + 0.9 * (4.0 - 0.1 * 0.5))


def test_the_critic_loss_is_half_the_mean_squared_error_of_each_critic_summed():
    q1, q2, y = [1.0, 2.0], [0.0, 3.0], [1.5, 1.0]
    expected = 0.5 * ((1.0 - 1.5) ** 2 + (2.0 - 1.0) ** 2) / 2 + 0.5 * ((0.0 - 1.5) ** 2 + (3.0 - 1.0) ** 2) / 2
    assert critic_loss(T(q1), T(q2), T(y)).item() == pytest.approx(expected)


def test_the_actor_loss_is_the_mean_of_alpha_log_prob_minus_the_smaller_q():
    lp, q1, q2, alpha = [-1.0, 0.5, 2.0], [3.0, -1.0, 0.0], [2.0, 1.0, 0.5], 0.3
    expected = ((0.3 * -1.0 - 2.0) + (0.3 * 0.5 - -1.0) + (0.3 * 2.0 - 0.0)) / 3
    assert actor_loss(T(lp), T(q1), T(q2), alpha).item() == pytest.approx(expected)
    alpha_t, lp_t = T(alpha, requires_grad=True), T(lp, requires_grad=True)
    actor_loss(lp_t, T(q1), T(q2), alpha_t).backward()
    assert alpha_t.grad is None  # α is not trained by the actor's loss
    assert lp_t.grad.tolist() == pytest.approx([alpha / 3] * 3)


def test_the_alpha_loss_is_minus_log_alpha_times_the_log_prob_plus_the_target_entropy():
    lp, target_entropy = [-1.0, 0.4, 2.5], -2.0
    log_alpha = T(math.log(0.5), requires_grad=True)
    loss = alpha_loss(log_alpha, T(lp), target_entropy)
    expected = -math.log(0.5) * sum(x + target_entropy for x in lp) / 3
    assert loss.item() == pytest.approx(expected)
    loss.backward()
    # d/d log α = −mean(log π + H̄) = (−mean log π) − H̄: the entropy estimate −0.633 exceeds the target
    # −2, the policy is more random than asked, so the gradient is positive and descent lowers α.
    assert log_alpha.grad.item() == pytest.approx(-sum(x + target_entropy for x in lp) / 3)
    assert log_alpha.grad.item() > 0


# ---------------------------------------------------------------------- the squashed Gaussian
def test_the_squashed_log_prob_is_the_change_of_variables_density_of_the_action():
    m, sigma = 0.3, 0.7
    h = 1e-7
    for eps in (-2.0, -0.5, 0.0, 1.0, 2.5):
        a, lp = squashed_gaussian_sample(T([[m]], dtype=torch.float64), T([[math.log(sigma)]], dtype=torch.float64),
                                         T([[eps]], dtype=torch.float64))  # fmt: skip
        a = a.item()
        u = math.atanh(a)
        gaussian = math.exp(-((u - m) ** 2) / (2 * sigma**2)) / (sigma * math.sqrt(2 * math.pi))
        datanh = (math.atanh(a + h) - math.atanh(a - h)) / (2 * h)  # |du/da| by finite differences
        assert math.exp(lp.item()) == pytest.approx(gaussian * datanh, rel=1e-5)


def test_the_squashed_density_integrates_to_one_over_the_open_interval():
    m, log_std, n = -0.4, math.log(0.8), 200_000
    a = -1.0 + (torch.arange(n, dtype=torch.float64) + 0.5) * (2.0 / n)  # midpoints of (−1, 1)
    noise = ((torch.atanh(a) - m) / math.exp(log_std)).unsqueeze(-1)
    mean, log_stds = torch.full_like(noise, m), torch.full_like(noise, log_std)
    a_back, lp = squashed_gaussian_sample(mean, log_stds, noise)
    assert torch.allclose(a_back.squeeze(-1), a, atol=1e-9)
    assert (lp.exp().sum() * (2.0 / n)).item() == pytest.approx(1.0, abs=1e-4)


def test_the_tanh_correction_stays_finite_in_float32_where_the_direct_form_is_minus_infinity():
    u = T([12.0, -12.0, 30.0, 0.5])
    direct = torch.log(1 - torch.tanh(u) ** 2)
    assert torch.isinf(direct[0]) and torch.isinf(direct[2])  # tanh(12) rounds to 1 in float32
    exact = [-2.0 * math.log(math.cosh(x)) for x in u.tolist()]  # log sech²(u), in double precision
    assert log1m_tanh_sq(u).tolist() == pytest.approx(exact, rel=1e-6)
    _, lp = squashed_gaussian_sample(T([[12.0, -12.0]]), T([[-1.0, -1.0]]), T([[0.3, -0.2]]))
    assert torch.isfinite(lp).all()


def test_the_log_std_is_squashed_into_cleanrls_bounds_and_keeps_a_gradient_past_them():
    raw = T([-1e3, 0.0, 1e3, 3.0], requires_grad=True)
    out = clamp_log_std(raw)
    assert out.tolist() == pytest.approx([LOG_STD_MIN, (LOG_STD_MIN + LOG_STD_MAX) / 2, LOG_STD_MAX, out[3].item()])
    assert (LOG_STD_MIN, LOG_STD_MAX) == (-5.0, 2.0)
    out.sum().backward()
    assert raw.grad[3] > 0  # a hard clamp at 2 would give raw = 3 no gradient at all


# ---------------------------------------------------------------------- Polyak and the twin critics
def test_the_polyak_update_sets_each_target_to_one_minus_tau_target_plus_tau_online():
    g = torch.Generator().manual_seed(0)
    target = [torch.randn(3, 4, generator=g), torch.randn(5, generator=g)]
    online = [torch.randn(3, 4, generator=g), torch.randn(5, generator=g)]
    before = [t.clone() for t in target]
    polyak_update(target, online, 0.005)
    for t, b, o in zip(target, before, online):
        assert torch.allclose(t, 0.995 * b + 0.005 * o, atol=1e-7)
        assert not torch.equal(t, b)


def test_the_batched_twin_critics_equal_two_plain_mlps_with_the_same_weights():
    torch.manual_seed(0)
    twin = TwinQ(3, 2, hidden=(5, 4))
    obs, action = torch.randn(7, 3), torch.randn(7, 2)
    out = twin(obs, action)
    assert out.shape == (2, 7)
    for c in range(2):
        mlp = nn.Sequential(nn.Linear(5, 5), nn.ReLU(), nn.Linear(5, 4), nn.ReLU(), nn.Linear(4, 1))
        with torch.no_grad():
            for linear, w, b in zip(mlp[::2], twin.weights, twin.biases):
                linear.weight.copy_(w[c].T)
                linear.bias.copy_(b[c, 0])
        assert torch.allclose(out[c], mlp(torch.cat([obs, action], -1)).squeeze(-1), atol=1e-6)
    assert not torch.allclose(out[0], out[1])  # the twins start from different weights


# ---------------------------------------------------------------------- the replay buffer
def items(ids, obs_dim=2, act_dim=1):
    """Transitions numbered by ``ids``: every field of item ``i`` is a function of ``i``."""
    i = np.asarray(ids, dtype=np.float32)
    return (np.repeat(i[:, None], obs_dim, 1), np.repeat(-i[:, None], act_dim, 1), 10 * i,
            np.repeat(i[:, None] + 0.5, obs_dim, 1), i % 2)  # fmt: skip


def test_the_buffer_overwrites_its_oldest_rows_in_order_when_it_wraps():
    buffer = ReplayBuffer(5, 2, 1)
    for batch in ([0, 1, 2], [3, 4, 5, 6], [7]):  # capacity + 3 items; the second batch wraps mid-way
        buffer.add(*items(batch))
    assert len(buffer) == 5 and buffer.pos == 3
    expected = [5, 6, 7, 3, 4]  # items 0, 1, 2 overwritten, each row by the item 5 later
    for name, field in zip(("obs", "action", "reward", "next_obs", "terminated"), items(expected)):
        assert np.array_equal(getattr(buffer, name), field), name


def test_a_batch_longer_than_the_capacity_keeps_only_its_last_rows():
    buffer = ReplayBuffer(4, 2, 1)
    buffer.add(*items([0]))
    buffer.add(*items([1, 2, 3, 4, 5, 6]))
    assert len(buffer) == 4
    assert sorted(buffer.obs[:, 0].tolist()) == [3, 4, 5, 6]
    order = [buffer.obs[(buffer.pos + k) % 4, 0] for k in range(4)]  # oldest first from pos
    assert order == [3, 4, 5, 6]


def test_sampling_draws_uniformly_from_the_filled_rows_only():
    buffer = ReplayBuffer(100, 2, 1)
    buffer.add(*items([1, 2, 3, 4]))
    batch = buffer.sample(4000, np.random.default_rng(0))
    assert batch["obs"].shape == (4000, 2) and batch["action"].shape == (4000, 1) and batch["reward"].shape == (4000,)
    assert all(v.dtype == torch.float32 for v in batch.values())
    ids, counts = np.unique(batch["obs"][:, 0].numpy(), return_counts=True)
    assert ids.tolist() == [1, 2, 3, 4]  # never an unfilled (zero) row
    assert counts.min() > 850  # about 1000 each
    assert torch.equal(batch["reward"], 10 * batch["obs"][:, 0])  # the fields of one row stay together
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(3, 2, 1).sample(1, np.random.default_rng(0))


def test_add_refuses_a_field_of_the_wrong_shape_instead_of_broadcasting_it():
    buffer = ReplayBuffer(10, 2, 1)
    obs, action, reward, next_obs, terminated = items([0, 1, 2])
    with pytest.raises(ValueError, match="next_obs"):
        buffer.add(obs, action, reward, next_obs[0], terminated)
    with pytest.raises(ValueError, match="action"):
        buffer.add(obs, np.zeros((3, 2)), reward, next_obs, terminated)
    assert len(buffer) == 0


def test_save_and_load_round_trip_the_filled_rows_and_the_ring_position(tmp_path):
    buffer = ReplayBuffer(5, 2, 1)
    buffer.add(*items(range(8)))
    path = tmp_path / "replay.npz"
    buffer.save(path)
    assert not list(tmp_path.glob(".*.tmp.*"))  # written through a temporary file, moved into place
    assert 0 < path.stat().st_size - buffer.nbytes < 2048  # nbytes tells the size on disk, less headers
    restored = ReplayBuffer(5, 2, 1)
    restored.load(path)
    assert (restored.pos, len(restored)) == (buffer.pos, len(buffer))
    for name in ("obs", "action", "reward", "next_obs", "terminated"):
        assert np.array_equal(getattr(restored, name), getattr(buffer, name)), name
    a, b = buffer.sample(16, np.random.default_rng(3)), restored.sample(16, np.random.default_rng(3))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_partly_filled_buffer_saves_only_its_filled_rows(tmp_path):
    buffer = ReplayBuffer(1000, 2, 1)
    buffer.add(*items([0, 1, 2]))
    buffer.save(tmp_path / "replay.npz")
    with np.load(tmp_path / "replay.npz", allow_pickle=False) as f:
        assert f["obs"].shape == (3, 2) and int(f["pos"]) == 3 and int(f["size"]) == 3
    restored = ReplayBuffer(1000, 2, 1)
    restored.load(tmp_path / "replay.npz")
    assert len(restored) == 3 and restored.pos == 3 and np.array_equal(restored.obs[:3], buffer.obs[:3])


def test_loading_a_file_of_another_shape_raises_an_error_naming_the_field(tmp_path):
    buffer = ReplayBuffer(5, 3, 2)
    buffer.add(*items([0, 1], obs_dim=3, act_dim=2))
    buffer.save(tmp_path / "replay.npz")
    with pytest.raises(ValueError, match=r"obs is float32 of shape \(2, 3\).*obs_dim 4"):
        ReplayBuffer(5, 4, 2).load(tmp_path / "replay.npz")
    with pytest.raises(ValueError, match=r"action .*act_dim 1"):
        ReplayBuffer(5, 3, 1).load(tmp_path / "replay.npz")


def test_a_file_with_an_object_array_or_missing_fields_is_refused(tmp_path):
    arrays = dict(zip(("obs", "action", "reward", "next_obs", "terminated"), items([0, 1])))
    meta = {"pos": np.int64(2), "size": np.int64(2), "capacity": np.int64(5)}
    np.savez(tmp_path / "pickled.npz", **{**arrays, "obs": np.array([object(), object()], dtype=object)}, **meta)
    with pytest.raises(ValueError, match="allow_pickle|obs"):
        ReplayBuffer(5, 2, 1).load(tmp_path / "pickled.npz")
    np.savez(tmp_path / "partial.npz", obs=arrays["obs"], **meta)
    with pytest.raises(ValueError, match="not a replay buffer file"):
        ReplayBuffer(5, 2, 1).load(tmp_path / "partial.npz")
    np.savez(tmp_path / "ring.npz", **arrays, **{**meta, "pos": np.int64(7)})
    with pytest.raises(ValueError, match="inconsistent ring position"):
        ReplayBuffer(5, 2, 1).load(tmp_path / "ring.npz")


def test_loading_into_a_smaller_buffer_keeps_the_newest_rows_oldest_first(tmp_path):
    buffer = ReplayBuffer(5, 2, 1)
    buffer.add(*items(range(8)))  # holds 3..7, the oldest (3) at row pos = 3
    buffer.save(tmp_path / "replay.npz")
    small = ReplayBuffer(3, 2, 1)
    small.load(tmp_path / "replay.npz")
    assert len(small) == 3 and small.pos == 0
    assert small.obs[:, 0].tolist() == [5, 6, 7]
    small.add(*items([8]))  # overwrites the oldest, 5
    assert small.obs[:, 0].tolist() == [8, 6, 7]


# ---------------------------------------------------------------------- the update
def random_batch(obs_dim, act_dim, n=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randn(n, obs_dim, generator=g),
        "action": torch.rand(n, act_dim, generator=g) * 2 - 1,
        "reward": torch.randn(n, generator=g),
        "next_obs": torch.randn(n, obs_dim, generator=g),
        "terminated": (torch.rand(n, generator=g) < 0.2).float(),
    }


def test_one_update_changes_every_part_and_moves_the_targets_by_tau_of_the_gap():
    torch.manual_seed(0)
    sac = SAC([(4, 2)], SACHyper(hidden=(16, 16), tau=0.05), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():  # a target apart from the critic, so the gap is not zero
        for p in sac.target_params:
            p.add_(torch.randn_like(p))
    actor0 = [p.detach().clone() for p in sac.actor.parameters()]
    critic0 = [p.detach().clone() for p in sac.critic_params]
    target0 = [p.detach().clone() for p in sac.target_params]
    log_alpha0 = sac.log_alpha.item()
    (metrics,) = sac.update([random_batch(4, 2)])
    assert set(metrics) >= {"q1_mean", "critic_loss", "actor_loss", "alpha", "entropy"}
    assert all(math.isfinite(v) for v in metrics.values())
    assert metrics["alpha"] == pytest.approx(1.0)  # the α the losses used: SB3's initial value
    assert all(not torch.equal(a, p) for a, p in zip(actor0, sac.actor.parameters()))
    assert all(not torch.equal(c, p) for c, p in zip(critic0, sac.critic_params))
    assert sac.log_alpha.item() != log_alpha0
    for t0, t1, c1 in zip(target0, sac.target_params, sac.critic_params):
        # τ of the gap to the critic after its step: t1 − t0 = τ (c1 − t0)
        assert torch.allclose(t1 - t0, 0.05 * (c1 - t0), atol=1e-6)
    assert all(p.requires_grad for p in sac.critic_params)  # held fixed for the actor step only
    assert not any(p.requires_grad for p in sac.target_params)


def test_with_a_fixed_alpha_the_temperature_never_changes():
    sac = SAC([(3, 2)], SACHyper(hidden=(8,), alpha=0.2, learn_alpha=False))
    assert sac.alpha_optimizer is None
    for seed in range(3):
        (metrics,) = sac.update([random_batch(3, 2, seed=seed)])
    assert sac.alpha == pytest.approx([0.2]) and metrics["alpha"] == pytest.approx(0.2)


def test_a_learner_restored_from_its_state_dict_takes_the_same_next_update():
    hyper = SACHyper(hidden=(8, 8))
    a = SAC([(3, 2)], hyper, generator=torch.Generator().manual_seed(0))
    a.update([random_batch(3, 2, seed=0)])
    state = a.state_dict()
    torch.manual_seed(123)  # different initial weights
    b = SAC([(3, 2)], hyper, generator=torch.Generator().manual_seed(99))
    b.load_state_dict(state)
    ma, mb = a.update([random_batch(3, 2, seed=1)]), b.update([random_batch(3, 2, seed=1)])
    assert ma == mb
    for pa, pb in zip(a.state_dict()["target_critics"].values(), b.state_dict()["target_critics"].values()):
        assert torch.equal(pa, pb)
    with pytest.raises(ValueError, match="learned"):
        SAC([(3, 2)], SACHyper(hidden=(8, 8), learn_alpha=False)).load_state_dict(state)


def test_the_actions_lie_in_the_open_interval_and_the_deterministic_one_is_tanh_of_the_mean():
    sac = SAC([(3, 2)], SACHyper(hidden=(8,)))
    obs = torch.randn(5, 3)
    (sampled,) = sac.act([obs])
    assert sampled.shape == (5, 2) and (sampled.abs() < 1).all()
    (mean,) = sac.actor([obs], [0]).mean
    assert torch.equal(sac.act([obs], deterministic=True)[0], torch.tanh(mean).detach())


def test_the_hyperparameters_refuse_values_outside_their_range():
    for bad in ({"tau": 0.0}, {"gamma": 1.5}, {"alpha": 0.0}, {"batch_size": 0}, {"lr": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SACHyper(**bad)
    assert SAC([(3, 4), (5, 2)]).target_entropy.tolist() == [-4.0, -2.0]


def test_a_two_body_update_steps_each_bodys_actor_critics_and_temperature_from_its_own_minibatch():
    """One minibatch per body: each body's critics, actor and α move, and a body whose minibatch holds
    only terminal steps gets a target with no bootstrap (its critic target is its reward alone)."""
    torch.manual_seed(0)
    sac = SAC([(3, 2), (4, 1)], SACHyper(hidden=(8,)), generator=torch.Generator().manual_seed(5))
    before = [[p.detach().clone() for p in m.parameters()] for m in (*sac.actor.actors, *sac.critics.twins)]
    alpha0 = sac.log_alpha.detach().clone()
    terminal = {**random_batch(4, 1, seed=2), "terminated": torch.ones(32)}
    with torch.no_grad():
        q0 = sac.critics.twins[1](terminal["obs"], terminal["action"])
    r = terminal["reward"]
    expected = 0.5 * (q0[0] - r).pow(2).mean() + 0.5 * (q0[1] - r).pow(2).mean()
    out = sac.update([random_batch(3, 2, seed=1), terminal])
    assert len(out) == 2 and all(math.isfinite(v) for o in out for v in o.values())
    after = [list(m.parameters()) for m in (*sac.actor.actors, *sac.critics.twins)]
    for b, a in zip(before, after, strict=True):
        assert any(not torch.equal(x, y) for x, y in zip(b, a))
    assert (sac.log_alpha.detach() != alpha0).all()
    # the terminal body's loss is ½ mean (Q₁ − r)² + ½ mean (Q₂ − r)², whatever its next states
    assert out[1]["critic_loss"] == pytest.approx(float(expected), rel=1e-6)
