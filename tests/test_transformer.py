"""The transformer over a body's nodes (model.kind: transformer): relabeling invariance, mixed batches equal to
one body at a time in both layouts, bodies larger than any training body, the attention bias's gradient, a
checkpoint round trip, and its options."""

from __future__ import annotations

from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
import torch
from helpers import tiny_config
from test_models import _by_actuated_joint, _obs_of_state, _swapped_walker
from torch import nn
from torch.func import functional_call

from mtnerve.bodies import body_spec
from mtnerve.models import ModelConfig, NodeTransformer, build_model
from mtnerve.models import transformer as tf
from mtnerve.models.config import ignored_options
from mtnerve.morphology import Morphology
from mtnerve.walkers import WALKER_SPECS

ASSETS = Path(gymnasium.__file__).parent / "envs/mujoco/assets"
TOL = 1e-5
BIASES = ("hops", "mix")


def small(**kw) -> ModelConfig:
    base = dict(kind="transformer", hidden=16, attention_ff=32, output_layers=[16], value_layers=[16])
    return ModelConfig(**(base | kw))


@pytest.fixture(scope="module")
def walkers() -> list[Morphology]:
    return [Morphology.from_xml(spec.xml_path, name=name) for name, spec in WALKER_SPECS.items()]


def random_obs(bodies, counts, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(k, m.obs_dim, generator=g) for m, k in zip(bodies, counts)]


def with_random_bias(model: NodeTransformer) -> NodeTransformer:
    """The bias table starts at zero (plain attention); random rows make a test see the structure."""
    with torch.no_grad():
        for net in (model.policy_net, getattr(model, "value_net", None)):
            if net is not None and hasattr(net, "structure_bias"):
                net.structure_bias.normal_(generator=torch.Generator().manual_seed(7))
    return model


# ---------------------------------------------------------------------- structure
def test_pair_buckets_of_a_chain_are_self_parent_child_then_clipped_distance():
    hopper = Morphology.from_xml(ASSETS / "hopper.xml")  # torso → thigh → leg → foot
    S, P, C = tf.SELF, tf.KEY_IS_PARENT, tf.KEY_IS_CHILD
    assert tf.pair_buckets(hopper, max_hops=2).tolist() == [
        [S, C, 3, 3],
        [P, S, C, 3],
        [3, P, S, C],
        [3, 3, P, S],
    ]
    assert tf.pair_buckets(hopper, max_hops=4)[0].tolist() == [S, C, 3, 4]  # distance h → row h + 1
    with pytest.raises(ValueError, match="max_hops"):
        tf.pair_buckets(hopper, max_hops=1)


def test_pair_buckets_are_computed_once_per_body_whatever_the_batches(walkers, monkeypatch):
    calls = []
    real = tf.pair_buckets
    monkeypatch.setattr(tf, "pair_buckets", lambda m, h: calls.append(m.name) or real(m, h))
    model = build_model(small(value="gnn"), walkers)
    for counts in ([1, 2, 3, 4, 5], [8, 1, 1, 1, 1], [2, 2, 2, 2, 2]):
        out = model(random_obs(walkers, counts), list(range(5)))
        sum(m.sum() for m in out.mean).backward()
    # Once per body for each of the two networks (policy and value), never again.
    assert sorted(calls) == sorted([m.name for m in walkers] * 2)


# ---------------------------------------------------------------------- relabeling
@pytest.mark.parametrize("bias", BIASES)
def test_reordering_a_bodys_joints_in_its_file_permutes_the_actions_and_nothing_else(bias, tmp_path):
    original_path, swapped_path = ASSETS / "walker2d_v5.xml", _swapped_walker(tmp_path)
    orig, swap = Morphology.from_xml(original_path), Morphology.from_xml(swapped_path)
    assert orig.action_to_joint.tolist() != swap.action_to_joint.tolist()
    torch.manual_seed(0)
    model = with_random_bias(build_model(small(attention_bias=bias, value="shared"), [orig]))
    # The structure, read by node name, is the same.
    names_o = [orig.nodes[k].name for k in tf.token_nodes(orig)]
    names_s = [swap.nodes[k].name for k in tf.token_nodes(swap)]
    assert names_o != names_s
    perm = [names_s.index(n) for n in names_o]
    np.testing.assert_array_equal(tf.pair_buckets(orig, 4), tf.pair_buckets(swap, 4)[np.ix_(perm, perm)])

    m_orig, m_swap = mujoco.MjModel.from_xml_path(str(original_path)), mujoco.MjModel.from_xml_path(str(swapped_path))
    rng = np.random.default_rng(0)
    data = mujoco.MjData(m_orig)
    state = {}
    for j in range(m_orig.njnt):
        state[data.joint(j).name] = (
            rng.normal(size=data.joint(j).qpos.shape),
            rng.normal(size=data.joint(j).qvel.shape),
        )
    x_o = torch.stack([_obs_of_state(orig, m_orig, state)] * 2)
    x_s = torch.stack([_obs_of_state(swap, m_swap, state)] * 2)
    with torch.no_grad():
        a, b = model([x_o], [0]), model([x_s], [swap])
    by_a, by_b = _by_actuated_joint(m_orig, a.mean[0][0]), _by_actuated_joint(m_swap, b.mean[0][0])
    assert by_a.keys() == by_b.keys() and len(by_a) == m_orig.nu
    for k in by_a:
        assert abs(by_a[k] - by_b[k]) <= TOL, k
    assert not torch.allclose(a.mean[0][0], b.mean[0][0])  # the actuator order did change
    torch.testing.assert_close(a.value[0], b.value[0], rtol=0, atol=TOL)
    torch.testing.assert_close(a.log_std[0], b.log_std[0], rtol=0, atol=0)


# ---------------------------------------------------------------------- mixed batches
@pytest.mark.parametrize("batching", ["auto", "grouped", "padded"])
@pytest.mark.parametrize("bias", BIASES)
def test_a_mixed_batch_of_the_five_walkers_equals_each_body_alone(bias, batching, walkers):
    torch.manual_seed(0)
    model = with_random_bias(build_model(small(attention_bias=bias, value="gnn"), walkers))
    model.policy_net.batching = model.value_net.batching = batching
    counts = [3, 1, 2, 4, 2]
    obs = random_obs(walkers, counts)
    with torch.no_grad():
        mixed = model(obs, list(range(5)))
        for i, (m, k) in enumerate(zip(walkers, counts)):
            alone = model([obs[i]], [i])
            assert mixed.mean[i].shape == (k, m.act_dim) and mixed.value[i].shape == (k,)
            torch.testing.assert_close(mixed.mean[i], alone.mean[0], rtol=0, atol=TOL)
            torch.testing.assert_close(mixed.value[i], alone.value[0], rtol=0, atol=TOL)
            one = model([obs[i][-1:]], [i])
            torch.testing.assert_close(mixed.mean[i][-1:], one.mean[0], rtol=0, atol=TOL)


@pytest.mark.parametrize("bias", BIASES)
def test_the_padded_and_the_grouped_layout_give_the_same_gradients(bias, walkers):
    bodies = [Morphology.from_xml(m.source, name=m.name, body_nodes=True) for m in walkers]
    torch.manual_seed(0)
    model = with_random_bias(build_model(small(attention_bias=bias, value="shared", body_nodes=True), bodies))
    obs = random_obs(model.morphologies, [2, 3, 1, 2, 4])
    grads = []
    for batching in ("grouped", "padded"):
        model.zero_grad()
        model.policy_net.batching = batching
        out = model(obs, list(range(5)))
        sum(m.square().sum() + s.sum() + v.sum() for m, s, v in zip(out.mean, out.log_std, out.value)).backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() == {n for n, _ in model.named_parameters()}
    for n in grads[0]:
        torch.testing.assert_close(grads[0][n], grads[1][n], rtol=1e-4, atol=1e-6, msg=n)


def test_auto_batching_pads_small_batches_and_groups_large_ones(walkers):
    model = build_model(small(), walkers)
    net = model.policy_net
    lays = [net.layout(m, torch.device("cpu")) for m in walkers]
    assert net.padded(model.cache.get([(m, 2) for m in walkers]), lays)  # a rollout step
    assert not net.padded(model.cache.get([(m, 128) for m in walkers]), lays)  # a PPO minibatch of 640
    assert not net.padded(model.cache.get([(walkers[0], 4)]), lays[:1])  # one body: nothing to pad


# ---------------------------------------------------------------------- any body size
@pytest.mark.parametrize("bias", BIASES)
def test_a_body_larger_than_any_training_body_runs_and_gives_finite_actions(bias, walkers):
    torch.manual_seed(0)
    model = with_random_bias(build_model(small(attention_bias=bias, value="shared"), walkers[:2]))  # 7, 4 tokens
    centipede = Morphology.from_xml(body_spec("Centipede-12").xml_path, name="Centipede-12")
    assert len(centipede.nodes) > max(len(m.nodes) for m in walkers)
    keys = list(model.state_dict())
    obs = random_obs([walkers[1], centipede], [2, 3])
    with torch.no_grad():
        out = model(obs, [1, centipede])
        alone = model([obs[1]], [centipede])
    assert out.mean[1].shape == (3, centipede.act_dim) and torch.isfinite(out.mean[1]).all()
    assert torch.isfinite(out.value[1]).all()
    torch.testing.assert_close(out.mean[1], alone.mean[0], rtol=0, atol=TOL)
    assert list(model.state_dict()) == keys


# ---------------------------------------------------------------------- the attention bias
class _EncodeOneBody(nn.Module):
    """The network's encoder on fixed tokens of one body, as a function of its parameters."""

    def __init__(self, net: tf.TransformerNetwork, lay: tf.TokenLayout, tokens: torch.Tensor) -> None:
        super().__init__()
        self.net, self.lay, self.tokens = net, lay, tokens

    def forward(self) -> torch.Tensor:
        return self.net.encode(self.tokens, self.net.masks(self.lay))


def test_the_gradient_of_the_attention_bias_table_matches_finite_differences():
    torch.manual_seed(0)
    wolf = Morphology.from_xml(WALKER_SPECS["Wolf"].xml_path, name="Wolf")  # distances up to 6: every row used
    model = build_model(small(hidden=8, attention_ff=8, attention_layers=2, max_hops=3), [wolf])
    net = model.policy_net.double()
    lay = net.layout(wolf, torch.device("cpu"))
    probe = _EncodeOneBody(net, lay, torch.randn(2, len(wolf.nodes), 8, dtype=torch.float64))
    table = torch.randn(net.structure_bias.shape, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: functional_call(probe, {"net.structure_bias": t}, ()), (table,))


@pytest.mark.parametrize("batching", ["grouped", "padded"])
def test_the_attention_bias_gets_a_nonzero_gradient_in_every_row(batching, walkers):
    torch.manual_seed(0)
    model = build_model(small(), walkers)
    model.policy_net.batching = batching
    out = model(random_obs(walkers, [2, 2, 2, 2, 2]), list(range(5)))
    sum(m.square().sum() for m in out.mean).backward()
    grad = model.policy_net.structure_bias.grad
    assert grad.shape == (6, 2) and (grad.abs() > 0).all()  # max_hops 4: self, parent, child, 2, 3, 4+


def test_the_two_bias_variants_share_every_other_weight_and_act_differently(walkers):
    models = {}
    for bias in BIASES:
        torch.manual_seed(0)
        models[bias] = build_model(small(attention_bias=bias), walkers)
    hops, mix = models["hops"].state_dict(), models["mix"].state_dict()
    assert set(hops) - set(mix) == {"policy_net.structure_bias"} and set(mix) <= set(hops)
    assert all(torch.equal(mix[k], hops[k]) for k in mix)
    obs = random_obs(walkers, [3] * 5)
    with torch.no_grad():
        a, b = models["hops"](obs, list(range(5))), models["mix"](obs, list(range(5)))
    for x, y in zip(a.mean, b.mean):
        assert torch.isfinite(y).all() and not torch.allclose(x, y, rtol=0, atol=1e-6)


def test_log_std_state_gives_each_sample_its_own_log_stds(walkers):
    model = build_model(small(log_std="state"), walkers[:2])
    out = model(random_obs(walkers[:2], [3, 2]), [0, 1])
    assert [tuple(s.shape) for s in out.log_std] == [(3, walkers[0].act_dim), (2, walkers[1].act_dim)]
    assert "log_std" not in dict(model.named_parameters())  # the output network gives them


# ---------------------------------------------------------------------- training and checkpoints
@pytest.mark.parametrize("bias", BIASES)
def test_a_checkpoint_round_trip_restores_identical_actions(bias, tmp_path):
    from mtnerve.inference import load_policy
    from mtnerve.train import train

    result = train(tiny_config(f"model.attention_bias={bias}", kind="transformer", total_steps=128), tmp_path)
    assert isinstance(result.policy, NodeTransformer)
    loaded = load_policy(tmp_path)
    assert loaded.model_kind == "transformer"
    for task, walker in enumerate(["Hopper", "Wolf"]):
        body = Morphology.from_xml(WALKER_SPECS[walker].xml_path, name=walker)
        obs = np.random.default_rng(task).normal(size=(5, body.obs_dim)).astype(np.float32)
        x = result.obs_normalizer.normalize(torch.from_numpy(obs), result.policy.morphologies[task])
        with torch.inference_mode():
            want = result.policy([x], [task], with_value=False).mean[0].clamp(-1, 1).numpy()
        np.testing.assert_array_equal(loaded.act(obs, body), want)


# ---------------------------------------------------------------------- options
def test_options_the_chosen_kind_does_not_read_are_reported():
    assert ignored_options(ModelConfig(kind="nervenet", attention_layers=5, max_hops=3)) == [
        "attention_layers",
        "max_hops",
    ]
    assert ignored_options(ModelConfig(kind="mlp", attention_heads=4)) == ["attention_heads"]
    assert ignored_options(ModelConfig(kind="transformer", propagation_steps=2, aggregation="sum")) == [
        "aggregation",
        "propagation_steps",
    ]
    assert ignored_options(ModelConfig(kind="transformer", attention_bias="mix", max_hops=6)) == ["max_hops"]
    assert ignored_options(ModelConfig(kind="transformer", attention_layers=2, attention_ff=64, max_hops=3)) == []


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"hidden": 15}, "multiple of attention_heads"),
        ({"attention_layers": 0}, "attention_layers"),
        ({"attention_ff": 0}, "attention_ff"),
        ({"max_hops": 1}, "max_hops"),
        ({"attention_bias": "full"}, "attention_bias"),
    ],
)
def test_sizes_that_cannot_build_are_refused_naming_the_option(options, match, walkers):
    with pytest.raises(ValueError, match=match):
        build_model(small(**options), walkers[:1])
