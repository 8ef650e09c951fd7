"""Every model kind behind the Policy interface: batched = per-sample, registered parameters,
zero-shot bodies, relabeling invariance, and the Gaussian helpers."""

from __future__ import annotations

import copy
import xml.etree.ElementTree as ET
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
import torch
from torch import Tensor

from mtnerve.models import ModelConfig, build_model, gaussian_entropy, gaussian_log_prob
from mtnerve.morphology import Morphology
from mtnerve.precision import bf16_units
from mtnerve.walkers import WALKER_SPECS

ASSETS = Path(gymnasium.__file__).parent / "envs/mujoco/assets"
TOL = 1e-5

VARIANTS = {
    "mlp": ModelConfig(kind="mlp"),
    "mlp_sharing": ModelConfig(kind="mlp_sharing"),
    "mlp_aggregation": ModelConfig(kind="mlp_aggregation"),
    "nervenet": ModelConfig(),
    "treenet": ModelConfig(kind="treenet"),
    "attention": ModelConfig(message="attention"),
    "max_agg": ModelConfig(aggregation="max"),
    "sum_agg_mlp_update": ModelConfig(aggregation="sum", update="mlp", message_layers=[16]),
    "per_stem": ModelConfig(output="per_stem", log_std="per_stem", input_layers=[16]),
    "value_gnn": ModelConfig(value="gnn"),
    "value_shared": ModelConfig(value="shared"),
    "value_pool": ModelConfig(value="gnn", value_readout="pool"),
    "body_nodes": ModelConfig(body_nodes=True, value="shared", value_readout="pool"),
    "treenet_body_nodes": ModelConfig(kind="treenet", body_nodes=True),
    "role_embedding": ModelConfig(role_embedding=True, value="gnn"),
    "treenet_roles": ModelConfig(kind="treenet", role_embedding=True),
    "transformer": ModelConfig(kind="transformer"),
    "transformer_mix": ModelConfig(kind="transformer", attention_bias="mix", value="gnn"),
    "transformer_pool": ModelConfig(kind="transformer", body_nodes=True, value="shared", value_readout="pool"),
    "transformer_per_stem": ModelConfig(kind="transformer", output="per_stem", log_std="per_stem", role_embedding=True),
}
GNN_VARIANTS = [k for k, c in VARIANTS.items() if c.kind in ("nervenet", "treenet")]
MLP_KINDS = ["mlp", "mlp_sharing", "mlp_aggregation"]


def small(cfg: ModelConfig) -> ModelConfig:
    """The same variant with smaller widths, to keep the suite fast."""
    cfg = copy.deepcopy(cfg)
    cfg.hidden = 24
    cfg.propagation_steps = min(cfg.propagation_steps, 3)
    cfg.output_layers = [16]
    cfg.value_layers = [16]
    cfg.mlp_layers = [32, 32]
    return cfg


@pytest.fixture(scope="module")
def train_bodies() -> list[Morphology]:
    return [Morphology.from_xml(ASSETS / f"{n}.xml") for n in ("hopper", "walker2d_v5", "half_cheetah")]


def make(name: str, bodies, seed: int = 0):
    torch.manual_seed(seed)
    cfg = small(VARIANTS[name])
    if cfg.body_nodes:
        bodies = [Morphology.from_xml(m.source, body_nodes=True) for m in bodies]
    return build_model(cfg, bodies), bodies


def random_obs(bodies, counts, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(k, m.obs_dim, generator=g) for m, k in zip(bodies, counts)]


# ---------------------------------------------------------------------- batched = one at a time
@pytest.mark.parametrize("name", list(VARIANTS))
def test_batched_forward_over_mixed_bodies_equals_per_sample_forward(name, train_bodies):
    model, bodies = make(name, train_bodies)
    counts = [2, 1, 3]
    obs = random_obs(bodies, counts)
    tasks = [0, 1, 2]
    actions = [torch.randn(k, m.act_dim) for m, k in zip(bodies, counts)]
    with torch.no_grad():
        out = model(obs, tasks)
        for i, (m, k) in enumerate(zip(bodies, counts)):
            assert out.mean[i].shape == (k, m.act_dim)
            assert out.log_std[i].shape == (m.act_dim,)
            assert out.value[i].shape == (k,)
            batched_lp = gaussian_log_prob(out.mean[i], out.log_std[i], actions[i])
            for j in range(k):
                one = model([obs[i][j : j + 1]], [tasks[i]])
                torch.testing.assert_close(out.mean[i][j], one.mean[0][0], rtol=0, atol=TOL)
                torch.testing.assert_close(out.log_std[i], one.log_std[0], rtol=0, atol=TOL)
                torch.testing.assert_close(out.value[i][j], one.value[0][0], rtol=0, atol=TOL)
                lp = gaussian_log_prob(one.mean[0], one.log_std[0], actions[i][j : j + 1])
                torch.testing.assert_close(batched_lp[j], lp[0], rtol=0, atol=TOL)


@pytest.mark.parametrize("name", ["nervenet", "mlp_sharing"])
def test_group_order_and_repeated_bodies_do_not_change_outputs(name, train_bodies):
    model, bodies = make(name, train_bodies)
    obs = random_obs(bodies, [2, 3, 2])
    with torch.no_grad():
        a = model(obs, [0, 1, 2])
        b = model([obs[2], obs[0][:1], obs[1], obs[0][1:]], [2, 0, 1, 0])
    torch.testing.assert_close(a.mean[0], torch.cat([b.mean[1], b.mean[3]]), rtol=0, atol=TOL)
    torch.testing.assert_close(a.mean[2], b.mean[0], rtol=0, atol=TOL)
    torch.testing.assert_close(a.value[1], b.value[2], rtol=0, atol=TOL)


# ---------------------------------------------------------------------- Gaussian helpers
def test_log_prob_and_entropy_equal_torch_normal():
    g = torch.Generator().manual_seed(0)
    mean, log_std = torch.randn(7, 5, generator=g), torch.randn(5, generator=g) * 0.5
    action = torch.randn(7, 5, generator=g)
    dist = torch.distributions.Normal(mean, log_std.exp().expand_as(mean))
    torch.testing.assert_close(gaussian_log_prob(mean, log_std, action), dist.log_prob(action).sum(-1))
    torch.testing.assert_close(gaussian_entropy(log_std), dist.entropy()[0].sum())


# ---------------------------------------------------------------------- parameters
@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_parameter_gets_a_gradient_and_state_dict_round_trip_restores_outputs(name, train_bodies):
    model, bodies = make(name, train_bodies, seed=0)
    obs = random_obs(bodies, [2, 2, 2])
    out = model(obs, [0, 1, 2])
    loss = sum(m.sum() for m in out.mean) + sum(s.sum() for s in out.log_std) + sum(v.sum() for v in out.value)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, f"parameters without gradient: {missing}"
    assert model.state_dict().keys() == dict(model.named_parameters()).keys() | {k for k, _ in model.named_buffers()}
    assert not _hidden_tensors(model), f"weights outside parameters(): {_hidden_tensors(model)}"
    fresh, _ = make(name, train_bodies, seed=123)
    fresh.load_state_dict(model.state_dict())
    with torch.no_grad():
        a, b = model(obs, [0, 1, 2]), fresh(obs, [0, 1, 2])
    for x, y in zip(a.mean + a.log_std + a.value, b.mean + b.log_std + b.value):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def _hidden_tensors(model: torch.nn.Module) -> list[str]:
    """Trainable tensors kept as plain attributes, or inside plain lists/dicts, of any submodule."""
    found = []
    for mod_name, mod in model.named_modules():
        for attr, value in vars(mod).items():
            if attr.startswith("_"):
                continue
            items = (
                value.values() if isinstance(value, dict) else value if isinstance(value, (list, tuple)) else [value]
            )
            if any(isinstance(v, torch.Tensor) and v.requires_grad for v in items):
                found.append(f"{mod_name}.{attr}")
    return found


def test_output_layer_is_small_at_init(train_bodies):
    model, bodies = make("nervenet", train_bodies)
    with torch.no_grad():
        out = model(random_obs(bodies, [8, 8, 8]), [0, 1, 2])
    assert max(m.abs().max().item() for m in out.mean) < 0.2  # policy head gain 0.01


def _count(module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("name", ["nervenet", "treenet", "value_gnn", "attention", "transformer", "transformer_mix"])
def test_shared_parts_do_not_grow_with_the_number_of_bodies(name, train_bodies):
    one, _ = make(name, train_bodies[:1])
    three, _ = make(name, train_bodies)
    for part in ("policy_net", "action_head"):
        assert _count(getattr(one, part)) == _count(getattr(three, part)), part
    assert one.log_std.numel() == three.log_std.numel() == 1
    if VARIANTS[name].value == "gnn":
        assert _count(one) == _count(three)


# ---------------------------------------------------------------------- bodies it was not built for
@pytest.mark.parametrize("name", ["nervenet", "treenet", "value_gnn", "attention", "transformer", "transformer_mix"])
def test_nervenet_drives_a_foreign_body_with_no_new_parameters(name, train_bodies):
    model, _ = make(name, train_bodies[:2])  # hopper + walker2d
    cheetah = Morphology.from_xml(ASSETS / "half_cheetah.xml")
    keys, n_params = list(model.state_dict()), _count(model)
    obs = random_obs([cheetah], [3])
    with torch.no_grad():
        out = model(obs, [cheetah])
    assert out.mean[0].shape == (3, cheetah.act_dim) and torch.isfinite(out.mean[0]).all()
    assert out.log_std[0].shape == (cheetah.act_dim,)
    if VARIANTS[name].value == "mlp":
        assert out.value[0] is None  # the per-task value MLPs cannot value an unseen body
    else:
        assert out.value[0].shape == (3,)
    assert list(model.state_dict()) == keys and _count(model) == n_params


def test_nervenet_drives_a_foreign_body_alongside_training_bodies(train_bodies):
    model, _ = make("value_shared", train_bodies[:2])
    ant = Morphology.from_xml(ASSETS / "ant.xml")
    obs = random_obs([train_bodies[0], ant], [2, 3])
    with torch.no_grad():
        mixed = model(obs, [0, ant])
        alone = model([obs[1]], [ant])
    torch.testing.assert_close(mixed.mean[1], alone.mean[0], rtol=0, atol=TOL)


@pytest.mark.parametrize("name", MLP_KINDS)
def test_mlp_kinds_refuse_a_foreign_body_clearly(name, train_bodies):
    model, _ = make(name, train_bodies[:2])
    cheetah = Morphology.from_xml(ASSETS / "half_cheetah.xml")
    with pytest.raises(ValueError, match=f"model kind '{name}' cannot drive a body it was not built for"):
        model(random_obs([cheetah], [1]), [cheetah])


@pytest.mark.parametrize("name", ["per_stem", "role_embedding"])
def test_per_stem_parts_refuse_a_body_with_an_unseen_stem(name, train_bodies):
    model, _ = make(name, train_bodies[:1])  # hopper: thigh, leg, foot
    cheetah = Morphology.from_xml(ASSETS / "half_cheetah.xml")  # thigh, shin, foot
    with pytest.raises(ValueError, match="shin"):
        model(random_obs([cheetah], [1]), [cheetah])


def test_role_embedding_gives_each_joint_its_stems_row(train_bodies):
    """Swapping two stems' embedding rows changes the actions; swapping back restores them; and a joint's
    initial state is its input model's output beside its stem's row."""
    model, bodies = make("role_embedding", train_bodies[:2])  # hopper, walker: thigh, leg, foot
    obs = random_obs(bodies, [3, 2])
    with torch.no_grad():
        before = model(obs, [0, 1]).mean
        table = model.policy_net.role
        swap = [model.stems.index("foot"), model.stems.index("thigh")]
        table[swap] = table[swap[::-1]].clone()
        swapped = model(obs, [0, 1]).mean
        table[swap] = table[swap[::-1]].clone()
        after = model(obs, [0, 1]).mean
    assert all(not torch.allclose(a, b) for a, b in zip(before, swapped))
    assert all(torch.equal(a, b) for a, b in zip(before, after))

    gb = model.cache.get([(m, k) for m, k in zip(bodies, [3, 2])], None)
    x = gb.node_features(obs)
    roles = model._joint_roles(gb)
    stems = [s for m, k in zip(bodies, [3, 2]) for _ in range(k) for s in m.joint_stems]
    assert roles.tolist() == [model.stems.index(s) for s in stems]
    net = model.policy_net
    net.steps, steps = 0, net.steps  # no propagation: the forward returns the initial states
    try:
        with torch.no_grad():
            h0 = net(gb, x, roles)["joint"]
            expected = torch.cat([net.input["joint"](x["joint"]), net.role[roles]], dim=-1)
    finally:
        net.steps = steps
    torch.testing.assert_close(h0, expected)


def test_unknown_model_kind_is_a_clear_error(train_bodies):
    with pytest.raises(ValueError, match="kind"):
        build_model(ModelConfig(kind="perceiver"), train_bodies)


# ---------------------------------------------------------------------- relabeling invariance
def _swapped_walker(tmp_path: Path) -> Path:
    """walker2d with its two legs swapped in XML order and its actuators listed in reverse
    (so both the joint node order and the actuator order change)."""
    tree = ET.parse(ASSETS / "walker2d_v5.xml")
    root = tree.getroot()
    torso = root.find("./worldbody/body[@name='torso']")
    legs = [b for b in torso.findall("body")]
    assert len(legs) == 2
    for b in legs:
        torso.remove(b)
    for b in reversed(legs):
        torso.append(b)
    act = root.find("actuator")
    motors = list(act)
    for m in motors:
        act.remove(m)
    for m in reversed(motors):
        act.append(m)
    path = tmp_path / "walker2d_swapped.xml"
    tree.write(path)
    return path


def _obs_of_state(morph: Morphology, model: mujoco.MjModel, state: dict[str, tuple[np.ndarray, np.ndarray]]):
    data = mujoco.MjData(model)
    for name, (q, v) in state.items():
        data.joint(name).qpos[:] = q
        data.joint(name).qvel[:] = v
    return torch.as_tensor(np.concatenate([data.qpos, data.qvel])[morph.obs_state_index], dtype=torch.float32)


def _by_actuated_joint(model: mujoco.MjModel, action: torch.Tensor) -> dict[str, float]:
    """Actions keyed by the joint each actuator drives (gymnasium's actuators have no names)."""
    return {model.joint(int(model.actuator_trnid[i, 0])).name: action[i].item() for i in range(model.nu)}


@pytest.mark.parametrize("name", ["nervenet", "attention", "max_agg", "body_nodes", "role_embedding"])
def test_relabeling_the_nodes_of_a_body_leaves_its_actions_unchanged(name, train_bodies, tmp_path):
    original_path = ASSETS / "walker2d_v5.xml"
    swapped_path = _swapped_walker(tmp_path)
    body_nodes = VARIANTS[name].body_nodes
    orig = Morphology.from_xml(original_path, body_nodes=body_nodes)
    swap = Morphology.from_xml(swapped_path, body_nodes=body_nodes)
    assert orig.joint_stems != swap.joint_stems or orig.action_to_joint.tolist() != swap.action_to_joint.tolist()
    model, _ = make(name, [orig])
    m_orig = mujoco.MjModel.from_xml_path(str(original_path))
    m_swap = mujoco.MjModel.from_xml_path(str(swapped_path))
    rng = np.random.default_rng(0)
    data = mujoco.MjData(m_orig)
    for _ in range(3):
        state = {}
        for j in range(m_orig.njnt):
            jnt = data.joint(j)
            state[jnt.name] = (rng.normal(size=jnt.qpos.shape), rng.normal(size=jnt.qvel.shape))
        with torch.no_grad():
            a = model([_obs_of_state(orig, m_orig, state)[None]], [0]).mean[0][0]
            b = model([_obs_of_state(swap, m_swap, state)[None]], [swap]).mean[0][0]
        by_name_a = _by_actuated_joint(m_orig, a)
        by_name_b = _by_actuated_joint(m_swap, b)
        assert by_name_a.keys() == by_name_b.keys() and len(by_name_a) == m_orig.nu
        for k in by_name_a:
            assert abs(by_name_a[k] - by_name_b[k]) <= TOL, k


@pytest.mark.parametrize("name", ["nervenet", "value_pool", "max_agg"])
def test_forward_on_a_pyg_batch_equals_the_cached_forward(name, train_bodies):
    from torch_geometric.data import Batch

    model, bodies = make(name, train_bodies)
    counts = [2, 1, 3]
    obs = random_obs(bodies, counts)
    data = Batch.from_data_list([m.to_heterodata(o[j]) for m, o, k in zip(bodies, obs, counts) for j in range(k)])
    with torch.no_grad():
        a = model(obs, [0, 1, 2])
        b = model.forward_heterodata(data, obs, [0, 1, 2])
    for x, y in zip(a.mean + a.value, b.mean + b.value):
        torch.testing.assert_close(x, y, rtol=0, atol=TOL)


@pytest.mark.parametrize("name", ["nervenet", "treenet", "per_stem", "value_pool"])
def test_an_inference_forward_does_not_spoil_training_on_the_same_group_sizes(name, train_bodies):
    """A rollout (inference mode) and a PPO minibatch with the same group sizes: the training forward
    and backward still work and give the same outputs as on a fresh model (the cached batch structure
    is kept apart per mode: index tensors made under inference mode cannot be saved for backward)."""
    model, bodies = make(name, train_bodies)
    fresh, _ = make(name, train_bodies)
    obs = random_obs(bodies, [3, 3, 3])
    with torch.inference_mode():
        model(obs, [0, 1, 2])
    out, ref = model(obs, [0, 1, 2]), fresh(obs, [0, 1, 2])
    sum(m.sum() for m in out.mean).backward()
    for a, b in zip(out.mean + out.value, ref.mean + ref.value):
        assert torch.equal(a, b)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())


# ---------------------------------------------------------------------- bfloat16 matmuls
BF16_TOL = 3e-2  # bfloat16 keeps 8 mantissa bits (relative rounding 2⁻⁹ ≈ 0.2% per matmul input), over 4 steps


BF16_SUPPORTED = bf16_units()


@pytest.mark.parametrize(
    "name", ["nervenet", "treenet", "value_gnn", "attention", "max_agg", "sum_agg_mlp_update", "mlp_sharing", "mlp"]
)
def test_bfloat16_precision_rounds_only_the_propagation_and_is_restored(name, train_bodies):
    """The default graph network: outputs change by bf16 rounding only and are exact again after the
    block; the other variants and the MLP models run exact float32 throughout. The process-wide float32
    matmul precision is never touched."""
    from mtnerve.precision import matmul_precision

    model, bodies = make(name, train_bodies)
    obs = random_obs(bodies, [8, 8, 8])
    before = torch.get_float32_matmul_precision()
    with torch.no_grad():
        ref = model(obs, [0, 1, 2])
        with matmul_precision("bfloat16"):
            assert torch.get_float32_matmul_precision() == before
            low = model(obs, [0, 1, 2])
        again = model(obs, [0, 1, 2])
    assert torch.get_float32_matmul_precision() == before
    worst = 0.0
    for a, b, c in zip(ref.mean + ref.value, low.mean + low.value, again.mean + again.value):
        assert b.dtype == torch.float32
        torch.testing.assert_close(b, a, rtol=0, atol=BF16_TOL)
        assert torch.equal(c, a)  # exact float32 again after the block
        worst = max(worst, (b - a).abs().max().item())
    if name in MLP_KINDS or name in ("attention", "max_agg", "sum_agg_mlp_update"):
        assert worst == 0  # nothing of these runs in bf16
    elif BF16_SUPPORTED:
        assert worst > 0  # the bf16 path really ran


def test_bfloat16_propagation_on_the_pytorch_ops_path_matches_the_fused_step(train_bodies):
    """The default network's PyTorch-ops path (autocast) under bf16: float32 outputs and gradients,
    within bf16 rounding of the exact ones and of the fused step's bf16 ones."""
    from mtnerve import fast
    from mtnerve.precision import matmul_precision

    model, bodies = make("nervenet", train_bodies)
    obs = random_obs(bodies, [4, 4, 4])

    before = fast.mode()

    def run(path: str) -> list[Tensor]:
        fast.set_mode(path)
        try:
            model.zero_grad()
            out = model(obs, [0, 1, 2])
            sum(m.square().sum() + v.sum() for m, v in zip(out.mean, out.value)).backward()
        finally:
            fast.set_mode(before)
        return [*out.mean, *[p.grad.clone() for p in model.parameters() if p.grad is not None]]

    exact = run("torch")
    with matmul_precision("bfloat16"):
        low = run("torch")
        fused = run(before)  # the C++ step where it builds
    assert len(low) == len(exact) == len(fused)
    for a, b, c in zip(exact, low, fused):
        assert b.dtype == torch.float32 and torch.isfinite(b).all()
        torch.testing.assert_close(b, a, rtol=0.1, atol=BF16_TOL)
        torch.testing.assert_close(b, c, rtol=0.1, atol=BF16_TOL)
    if BF16_SUPPORTED:
        assert any(not torch.equal(a, b) for a, b in zip(exact, low))  # autocast really ran


def test_matmul_precision_refuses_an_unknown_name_and_restores_after_an_error():
    from mtnerve.precision import matmul_precision

    with pytest.raises(ValueError, match="precision"):
        with matmul_precision("float16"):
            pass
    before = torch.get_float32_matmul_precision()
    with pytest.raises(RuntimeError):
        with matmul_precision("bfloat16"):
            raise RuntimeError("boom")
    assert torch.get_float32_matmul_precision() == before


def test_forward_under_an_outer_bfloat16_autocast_returns_float32(train_bodies):
    model, bodies = make("nervenet", train_bodies)
    obs = random_obs(bodies, [3, 3, 3])
    with torch.no_grad():
        ref = model(obs, [0, 1, 2])
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(obs, [0, 1, 2])
    for a, b in zip(ref.mean + ref.value, out.mean + out.value):
        assert b.dtype == torch.float32
        torch.testing.assert_close(b, a, rtol=0, atol=BF16_TOL)


def test_max_aggregation_takes_the_elementwise_maximum_of_incoming_messages():
    """aggregation='max' against the definition, node by node (Wolf: the root has several children).
    The fused GRU path sums messages, so it must not be taken for max (it once was)."""
    body = Morphology.from_xml(WALKER_SPECS["Wolf"].xml_path, name="Wolf")
    torch.manual_seed(0)
    model = build_model(ModelConfig(aggregation="max", hidden=8, propagation_steps=2), [body])
    net = model.policy_net
    gb = model.cache.get([(body, 1)])
    x = gb.node_features([torch.randn(1, body.obs_dim)])
    with torch.no_grad():
        got = net(gb, x)["joint"]
        h = {t: net.input[t](x[t]) for t in net.node_types}
        for step in range(net.steps):
            new = {}
            for t in net.updated[step]:
                m = torch.zeros_like(h[t])
                for et in (et for et in net.edge_types if et[2] == t):
                    s = et[0]
                    msgs = net.message[s](h[s]).reshape(h[s].shape[0], -1, net.d)[:, net.out_edges[s].index(et)]
                    src, dst = body.edge_index(et)
                    for v in range(h[t].shape[0]):
                        if (dst == v).any():
                            m[v] += msgs[torch.from_numpy(src[dst == v])].max(0).values
                new[t] = net.update[t](m, h[t])
            h = new
    torch.testing.assert_close(got, h["joint"])
