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


def _grads(fn, inputs):
    leaves = [x.detach().clone().requires_grad_() for x in inputs]
    out = fn(leaves)
    g = torch.randn_like(out, generator=torch.Generator().manual_seed(1))
    out.backward(g)
    return out.detach(), [x.grad for x in leaves]


def _close(a, b, tol=2e-5):
    scale = max(b.abs().max().item(), 1.0)
    assert (a - b).abs().max().item() <= tol * scale


@pytest.mark.parametrize("n", [1, 7, 300])
def test_gru_gates_match_pytorch(cpp, n):
    g = torch.Generator().manual_seed(n)
    d = 16
    inputs = [torch.randn(n, 3 * d, generator=g) * 2, torch.randn(n, 3 * d, generator=g) * 2,
              torch.randn(n, d, generator=g), torch.randn(3 * d, generator=g), torch.randn(3 * d, generator=g)]  # fmt: skip
    fused, fused_grads = _grads(lambda x: kernels.gru_gates(*x), inputs)
    ref, ref_grads = _grads(lambda x: kernels.gru_gates_reference(*x), inputs)
    _close(fused, ref)
    for a, b in zip(fused_grads, ref_grads):
        _close(a, b)


def test_gru_gates_reference_is_grucell():
    """The reference (the PyTorch path) is nn.GRUCell with its own parameters."""
    torch.manual_seed(0)
    cell = torch.nn.GRUCell(8, 8)
    m, h = torch.randn(5, 8), torch.randn(5, 8)
    ours = kernels.gru_gates_reference(m @ cell.weight_ih.T, h @ cell.weight_hh.T, h, cell.bias_ih, cell.bias_hh)
    _close(ours, cell(m, h), tol=1e-6)


def _random_plan(rng, d):
    """Two message tables (3 and 1 slots), edges that skip some rows and leave some destinations empty."""
    nodes, slots, n_dst = [5, 4], [3, 1], 9
    src, dst, w = [], [], []
    for k in range(2):
        rows = nodes[k] * slots[k]
        e = rng.integers(3, 8)
        src.append(rng.choice(rows - 2, size=e))  # the last two rows of each table are never read
        dst.append(rng.integers(0, n_dst - 1, size=e))  # the last destination gets nothing
        w.append(rng.uniform(0.2, 1.0, size=e).astype(np.float32))
    plan = kernels.AggregationPlan([n * s for n, s in zip(nodes, slots)], src, dst, w, n_dst)
    g = torch.Generator().manual_seed(int(rng.integers(1 << 30)))
    tables = [torch.randn(n, s * d, generator=g) for n, s in zip(nodes, slots)]
    biases = [torch.randn(s * d, generator=g) for s in slots]
    return plan, tables, biases


@pytest.mark.parametrize("seed", range(3))
def test_tanh_aggregate_matches_pytorch(cpp, seed):
    d = 8
    plan, tables, biases = _random_plan(np.random.default_rng(seed), d)

    def run(fn):
        return lambda x: fn(plan, x[:2], x[2:], d)

    fused, fused_grads = _grads(run(kernels.tanh_aggregate), tables + biases)
    ref, ref_grads = _grads(run(kernels.tanh_aggregate_reference), tables + biases)
    _close(fused, ref)
    assert torch.equal(fused[-1], torch.zeros(d))  # a destination with no incoming edge
    for a, b in zip(fused_grads, ref_grads):
        _close(a, b)
    assert torch.equal(fused_grads[0][-1, -d:], torch.zeros(d))  # a row no edge reads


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
    with pytest.raises(ValueError, match="outside the message tables"):
        kernels.AggregationPlan([4], [np.array([4])], [np.array([0])], [np.ones(1, np.float32)], 2)
    with pytest.raises(ValueError, match="outside the output"):
        kernels.AggregationPlan([4], [np.array([0])], [np.array([2])], [np.ones(1, np.float32)], 2)
    plan = kernels.AggregationPlan([4], [np.array([0])], [np.array([1])], [np.ones(1, np.float32)], 2)
    with pytest.raises(ValueError, match="the plan has"):
        kernels.tanh_aggregate(plan, [torch.zeros(3, 8)], [torch.zeros(8)], 8)


def test_nervenet_loss_and_gradients_equal_on_both_paths(cpp):
    """A mixed batch of two bodies through the whole policy: same outputs and parameter gradients."""
    bodies = [Morphology.from_xml(WALKER_SPECS[w].xml_path, name=w) for w in ("Hopper", "Wolf")]
    torch.manual_seed(0)
    policy = build_model(ModelConfig(kind="nervenet", hidden=16, propagation_steps=3), bodies)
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
