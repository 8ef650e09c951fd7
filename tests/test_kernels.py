"""The fused C++ kernels compute the same values and gradients as their PyTorch equivalents."""

import shutil

import numpy as np
import pytest
import torch

from mtnerve.models import build_model, kernels
from mtnerve.models.config import ModelConfig
from mtnerve.morphology import Morphology
from mtnerve.walkers import WALKER_SPECS

pytestmark = pytest.mark.skipif(shutil.which("g++") is None, reason="no C++ compiler to build the kernels")


@pytest.fixture
def cpp():
    """The C++ path (built on first use; a failed build fails the test), restored afterwards."""
    before = kernels.kernels_mode()
    kernels.set_kernels("cpp")
    assert kernels.extension() is not None
    yield
    kernels.set_kernels(before)


def _close(a, b, tol=2e-5):
    scale = max(b.abs().max().item(), 1.0)
    assert (a - b).abs().max().item() <= tol * scale


def test_gru_gates_reference_is_grucell():
    """The reference (the PyTorch path) is nn.GRUCell with its own parameters."""
    torch.manual_seed(0)
    cell = torch.nn.GRUCell(8, 8)
    m, h = torch.randn(5, 8), torch.randn(5, 8)
    ours = kernels.gru_gates_reference(m @ cell.weight_ih.T, h @ cell.weight_hh.T, h, cell.bias_ih, cell.bias_hh)
    _close(ours, cell(m, h), tol=1e-6)


def _random_plan(rng, d, nodes=(5, 4), slots=(3, 1), n_dst=9):
    """Message tables with the given slots, edges that skip some rows and leave the last destination empty."""
    src, dst, w = [], [], []
    for n, k in zip(nodes, slots):
        rows = n * k
        e = int(rng.integers(3, 8))
        src.append(rng.choice(max(rows - 2, 1), size=e))  # the last two rows of a table are never read
        dst.append(rng.integers(0, n_dst - 1, size=e))
        w.append(rng.uniform(0.2, 1.0, size=e).astype(np.float32))
    plan = kernels.AggregationPlan([n * k for n, k in zip(nodes, slots)], src, dst, w, n_dst)
    g = torch.Generator().manual_seed(int(rng.integers(1 << 30)))
    tables = [torch.randn(n, k * d, generator=g) for n, k in zip(nodes, slots)]
    biases = [torch.randn(k * d, generator=g) for k in slots]
    return plan, tables, biases


# (in_types, sources, dst_types): both types send and are updated; a source that is not updated (the root
# at NerveNet's last step); an updated type that sends nothing.
STEPS = [(("a", "b"), ("a", "b"), ("a", "b")), (("a", "b"), ("a", "b"), ("b",)), (("a", "b"), ("a",), ("a", "b"))]


@pytest.mark.parametrize("case", range(len(STEPS)))
@pytest.mark.parametrize("seed", range(2))
def test_propagation_step_matches_pytorch(cpp, case, seed):
    """Values and the gradients of every input (states and weights) on both paths; the empty last
    destination and the never-read message rows exercise the zero cases of the kernels."""
    in_types, sources, dst_types = STEPS[case]
    d, nodes, slots = 8, {"a": 5, "b": 4}, {"a": 3, "b": 1}
    rng = np.random.default_rng(seed)
    sizes = tuple(nodes[t] for t in dst_types)
    plan, _, _ = _random_plan(rng, d, [nodes[t] for t in sources], [slots[t] for t in sources], sum(sizes))
    spec = kernels.StepSpec(in_types, sources, dst_types, sizes, slots, {"a": True, "b": True}, plan)
    g = torch.Generator().manual_seed(seed)
    shapes = {"w_msg": lambda t: (slots[t] * d, d), "b_msg": lambda t: (slots[t] * d,), "w_ih": lambda t: (3 * d, d),
              "b_ih": lambda t: (3 * d,), "w_hh": lambda t: (3 * d, d), "b_hh": lambda t: (3 * d,)}  # fmt: skip
    names = [(t, k) for t in in_types for k in shapes]
    inputs = [torch.randn(nodes[t], d, generator=g) for t in in_types]
    inputs += [torch.randn(*shapes[k](t), generator=g) * 0.5 for t, k in names]

    def run(mode):
        kernels.set_kernels(mode)
        leaves = [x.clone().requires_grad_() for x in inputs]
        weights = {t: {} for t in in_types}
        for (t, k), x in zip(names, leaves[len(in_types) :]):
            weights[t][k] = x
        out = kernels.propagation_step(spec, dict(zip(in_types, leaves)), kernels.add_projections(weights), d)
        loss = sum((out[t] * torch.linspace(-1, 1, out[t].numel()).reshape(out[t].shape)).sum() for t in dst_types)
        loss.backward()
        return [out[t].detach() for t in dst_types], [x.grad for x in leaves]

    fused, fused_grads = run("cpp")
    ref, ref_grads = run("torch")
    for a, b in zip(fused, ref):
        _close(a, b)
    for x, a, b in zip(inputs, fused_grads, ref_grads):  # an unused weight: None on one path, zeros on the other
        _close(torch.zeros_like(x) if a is None else a, torch.zeros_like(x) if b is None else b)


def test_tanh_aggregate_reference_against_a_loop():
    """The reference itself, against the definition written out edge by edge."""
    d = 4
    plan, tables, biases = _random_plan(np.random.default_rng(7), d)
    expected = torch.zeros(plan.n_dst, d)
    for p, b, src, dst, w in zip(tables, biases, plan.src_local, plan.dst_local, plan.w_local):
        rows = torch.tanh(p + b).reshape(-1, d)
        for s, t, wt in zip(src.tolist(), dst.tolist(), w.reshape(-1).tolist()):
            expected[t] += wt * rows[s]
    _close(kernels.tanh_aggregate_reference(plan, tables, biases, d), expected, tol=1e-6)


def test_bad_plans_and_tables_are_refused():
    with pytest.raises(ValueError, match="outside its message table"):
        kernels.AggregationPlan([4], [np.array([4])], [np.array([0])], [np.ones(1, np.float32)], 2)
    with pytest.raises(ValueError, match="outside the output"):
        kernels.AggregationPlan([4], [np.array([0])], [np.array([2])], [np.ones(1, np.float32)], 2)
    plan = kernels.AggregationPlan([4], [np.array([0])], [np.array([1])], [np.ones(1, np.float32)], 2)
    with pytest.raises(ValueError, match="the plan has"):
        kernels.tanh_aggregate_reference(plan, [torch.zeros(3, 8)], [torch.zeros(8)], 8)


@pytest.mark.parametrize("kind", ["nervenet", "treenet"])
def test_nervenet_loss_and_gradients_equal_on_both_paths(cpp, kind):
    """A mixed batch of two bodies through the whole policy: same outputs and parameter gradients.
    (TreeNet's root only sends: a step input without a GRU.)"""
    bodies = [Morphology.from_xml(WALKER_SPECS[w].xml_path, name=w) for w in ("Hopper", "Wolf")]
    torch.manual_seed(0)
    policy = build_model(ModelConfig(kind=kind, hidden=16, propagation_steps=3), bodies)
    g = torch.Generator().manual_seed(0)
    obs = [torch.randn(k, m.obs_dim, generator=g) for k, m in zip((3, 5), bodies)]

    def run(mode):
        kernels.set_kernels(mode)
        policy.zero_grad()
        out = policy(obs, [0, 1])
        loss = sum((m * torch.arange(m.numel()).reshape(m.shape)).sum() for m in out.mean)
        loss.backward()
        return [m.detach() for m in out.mean], {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}

    fused_mean, fused_grads = run("cpp")
    ref_mean, ref_grads = run("torch")
    for a, b in zip(fused_mean, ref_mean):
        _close(a, b)
    assert fused_grads.keys() == ref_grads.keys()
    for name in ref_grads:
        _close(fused_grads[name], ref_grads[name], tol=1e-4)


def test_unknown_mode_and_a_failed_build_are_clear_errors(monkeypatch, tmp_path):
    with pytest.raises(ValueError, match="kernels must be one of"):
        kernels.set_kernels("fast")
    # A real failed build (the source file is missing), with the cache of this process set aside.
    monkeypatch.setattr(kernels, "_SOURCE", tmp_path / "missing.cpp")
    monkeypatch.setattr(kernels, "_ext", None)
    monkeypatch.setattr(kernels, "_build_error", None)
    monkeypatch.setattr(kernels, "_mode", "cpp")
    with pytest.raises(kernels.KernelBuildError, match="did not build"):
        kernels.extension()
    monkeypatch.setattr(kernels, "_mode", "auto")
    with pytest.warns(UserWarning, match="using PyTorch ops"):
        assert kernels.extension() is None
    assert kernels.kernels_mode() == "torch"  # auto stops trying after one failure


def test_a_non_finite_observation_stays_non_finite(cpp):
    """The run's NaN guard (ppo.NonFiniteError) sees through the kernels, built with -ffast-math: a NaN
    in one sample's observation makes that sample's actions NaN, on both paths alike."""
    bodies = [Morphology.from_xml(WALKER_SPECS["Hopper"].xml_path, name="Hopper")]
    policy = build_model(ModelConfig(kind="nervenet", hidden=16), bodies)
    obs = torch.zeros(2, bodies[0].obs_dim)
    obs[0, 0] = float("nan")
    finite = {}
    for mode in ("cpp", "torch"):
        kernels.set_kernels(mode)
        with torch.no_grad():
            finite[mode] = torch.isfinite(policy([obs], [0]).mean[0])
    assert not finite["cpp"][0].any() and finite["cpp"][1].all()
    assert torch.equal(finite["cpp"], finite["torch"])
