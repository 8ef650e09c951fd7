"""The fast backend (mtnerve/fast/): its fused C++ step computes the same values and gradients as the
graph network's reference path for every variant it lists, and only for those; the build and its cache."""

import itertools
import shutil

import numpy as np
import pytest
import torch

from mtnerve import fast
from mtnerve.config import load_config
from mtnerve.models import build_model
from mtnerve.models.config import MODEL_CHOICES, ModelConfig
from mtnerve.morphology import Morphology
from mtnerve.precision import bf16_units, matmul_precision
from mtnerve.walkers import WALKER_SPECS, WALKERS

pytestmark = pytest.mark.skipif(shutil.which("g++") is None, reason="no C++ compiler to build the kernels")
Variant = fast.propagation.Variant


@pytest.fixture
def cpp():
    """The C++ path (built on first use; a failed build fails the test), restored afterwards."""
    before = fast.mode()
    fast.set_mode("cpp")
    assert fast.available()
    yield
    fast.set_mode(before)


def _close(a, b, tol=2e-5):
    scale = max(b.abs().max().item(), 1.0)
    assert (a - b).abs().max().item() <= tol * scale


def _bodies(*names):
    return [Morphology.from_xml(WALKER_SPECS[w].xml_path, name=w) for w in names]


def _on_both_paths(policy, obs, loss_of, monkeypatch):
    """``policy`` on the fused step and on the reference: (outputs, parameter gradients) of each."""
    calls = []
    real = fast.propagation.step
    monkeypatch.setattr(fast.propagation, "step", lambda *a: calls.append(1) or real(*a))

    def run(mode):
        fast.set_mode(mode)
        calls.clear()
        policy.zero_grad()
        out = policy(obs, list(range(len(obs))))
        loss_of(out).backward()
        assert bool(calls) == (mode == "cpp")  # the fused step ran on the C++ path only
        outputs = [m.detach() for m in out.mean] + [v.detach() for v in out.value if v is not None]
        return outputs, {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}

    return run("cpp"), run("torch")


def _assert_equal_paths(fused, ref, tol=1e-4):
    (fused_out, fused_grads), (ref_out, ref_grads) = fused, ref
    for a, b in zip(fused_out, ref_out):
        _close(a, b)
    assert fused_grads.keys() == ref_grads.keys()
    for name in ref_grads:
        _close(fused_grads[name], ref_grads[name], tol=tol)


# ---------------------------------------------------------------------- which variants run where
def _variant(cfg: ModelConfig) -> Variant:
    return Variant(cfg.message, tuple(cfg.message_layers), cfg.aggregation, cfg.update)


ALL_VARIANTS = [
    ModelConfig(hidden=8, propagation_steps=2, message=msg, message_layers=layers, aggregation=agg, update=upd)
    for msg, layers, agg, upd in itertools.product(
        MODEL_CHOICES["message"], ([], [8]), MODEL_CHOICES["aggregation"], MODEL_CHOICES["update"]
    )
]
SUPPORTED = [c for c in ALL_VARIANTS if _variant(c) in fast.propagation.SUPPORTED]
UNSUPPORTED = [c for c in ALL_VARIANTS if _variant(c) not in fast.propagation.SUPPORTED]


def test_the_fused_step_lists_exactly_the_default_networks_variants():
    """One-Linear tanh messages, mean or sum aggregation, GRU updates: those two and nothing else."""
    assert fast.propagation.SUPPORTED == {Variant("mlp", (), "mean", "gru"), Variant("mlp", (), "sum", "gru")}
    assert _variant(ModelConfig()) in fast.propagation.SUPPORTED
    assert len(SUPPORTED) == 2 and len(UNSUPPORTED) == len(ALL_VARIANTS) - 2


@pytest.mark.parametrize("cfg", UNSUPPORTED, ids=lambda c: "-".join(map(str, _variant(c).__dict__.values())))
def test_an_unsupported_variant_runs_the_reference_step(cpp, cfg, monkeypatch):
    """Max aggregation, attention, MLP messages or updates never reach the fused step, even with the
    kernels in use: a variant the step does not list is not silently summed by its kernel."""

    def refuse(*args, **kwargs):
        raise AssertionError(f"the fused step ran {_variant(cfg)}")

    monkeypatch.setattr(fast.propagation, "step", refuse)
    policy = build_model(cfg, _bodies("Hopper"))
    assert not fast.propagation.supports(_variant(cfg), list(policy.parameters()))
    out = policy([torch.randn(3, policy.morphologies[0].obs_dim)], [0])
    assert torch.isfinite(out.mean[0]).all()


def test_a_new_aggregation_is_refused_by_the_reference_and_not_summed(cpp, monkeypatch):
    """An aggregation added to the config's choices but to neither path is an error, not the sum."""
    import mtnerve.models.nervenet as nervenet

    choices = dict(MODEL_CHOICES, aggregation=(*MODEL_CHOICES["aggregation"], "softmax"))
    monkeypatch.setattr(nervenet, "MODEL_CHOICES", choices)
    monkeypatch.setattr(fast.propagation, "step", lambda *a, **k: pytest.fail("the fused step ran softmax"))
    policy = build_model(ModelConfig(hidden=8, aggregation="softmax"), _bodies("Hopper"))
    with pytest.raises(ValueError, match="no aggregation 'softmax'"):
        policy([torch.randn(2, policy.morphologies[0].obs_dim)], [0])


def test_tensors_off_the_cpu_or_not_float32_are_for_the_reference(cpp):
    """The kernels are CPU-only float32: a tensor on another device (CUDA; here the meta device) or in
    float64 (gradcheck) makes every fast function unavailable, so the caller runs its reference."""
    v = Variant("mlp", (), "mean", "gru")
    assert fast.propagation.supports(v, [torch.zeros(2)])
    assert not fast.propagation.supports(v, [torch.zeros(2), torch.zeros(2, device="meta")])
    assert not fast.propagation.supports(v, [torch.zeros(2, dtype=torch.float64)])
    assert not fast.ppo.loss_supports(torch.zeros(2), torch.zeros(2, device="meta"))
    assert not fast.ppo.loss_supports(torch.zeros(2), None)  # an unseen body's value


# ---------------------------------------------------------------------- both paths compute the same function
@pytest.mark.parametrize("cfg", SUPPORTED, ids=lambda c: c.aggregation)
@pytest.mark.parametrize(
    "shape",
    [
        {},  # NerveNet, value MLPs: the root only sends at the last step
        {"kind": "treenet"},  # the root only sends: a step input without a GRU
        {"value": "gnn"},  # a second network read out at the root: the root is updated at the last step
        {"value": "shared", "body_nodes": True, "value_readout": "pool"},
    ],
    ids=["nervenet", "treenet", "value_gnn", "body_nodes"],
)
def test_every_supported_variant_gives_the_same_outputs_and_gradients_on_both_paths(cpp, cfg, shape, monkeypatch):
    """A mixed batch of two bodies through the whole policy, on the fused step and on the reference."""
    cfg = ModelConfig(**{**vars(cfg), "hidden": 16, "propagation_steps": 3, **shape})
    bodies = _bodies("Hopper", "Wolf")
    if cfg.body_nodes:
        bodies = [Morphology.from_xml(m.source, body_nodes=True, name=m.name) for m in bodies]
    torch.manual_seed(0)
    policy = build_model(cfg, bodies)
    g = torch.Generator().manual_seed(0)
    obs = [torch.randn(k, m.obs_dim, generator=g) for k, m in zip((3, 5), bodies)]

    def loss(out):
        return sum((m * torch.arange(m.numel()).reshape(m.shape)).sum() + v.sum() for m, v in zip(out.mean, out.value))

    _assert_equal_paths(*_on_both_paths(policy, obs, loss, monkeypatch))


def test_the_default_configs_model_gives_the_same_outputs_and_gradients_on_both_paths(cpp, monkeypatch):
    """configs/default.yaml's model on all five walkers: the generic (reference) path and the fused step."""
    cfg = load_config("configs/default.yaml").model
    assert _variant(cfg) in fast.propagation.SUPPORTED
    bodies = _bodies(*WALKERS)
    torch.manual_seed(0)
    policy = build_model(cfg, bodies)
    g = torch.Generator().manual_seed(1)
    obs = [torch.randn(4, m.obs_dim, generator=g) for m in bodies]

    def loss(out):
        return sum(m.square().sum() + m.sum() + v.sum() for m, v in zip(out.mean, out.value))

    _assert_equal_paths(*_on_both_paths(policy, obs, loss, monkeypatch))


def test_a_backward_runs_on_the_kernels_its_forward_ran_on(cpp):
    """Switching the path between a fused forward and its backward (a benchmark's A/B) changes nothing."""
    policy = build_model(ModelConfig(hidden=8), _bodies("Hopper"))
    out = policy([torch.randn(2, policy.morphologies[0].obs_dim)], [0])
    fast.set_mode("torch")
    out.mean[0].sum().backward()
    assert all(p.grad is not None for p in policy.policy_net.update.parameters())


def test_a_non_finite_observation_stays_non_finite(cpp):
    """The run's NaN guard (ppo.NonFiniteError) sees through the kernels, built with -ffast-math: a NaN
    in one sample's observation makes that sample's actions NaN, on both paths alike."""
    bodies = _bodies("Hopper")
    policy = build_model(ModelConfig(kind="nervenet", hidden=16), bodies)
    obs = torch.zeros(2, bodies[0].obs_dim)
    obs[0, 0] = float("nan")
    finite = {}
    for mode in ("cpp", "torch"):
        fast.set_mode(mode)
        with torch.no_grad():
            finite[mode] = torch.isfinite(policy([obs], [0]).mean[0])
    assert not finite["cpp"][0].any() and finite["cpp"][1].all()
    assert torch.equal(finite["cpp"], finite["torch"])


# ---------------------------------------------------------------------- one step, against a written-out oracle
def _random_plan(rng, d, nodes=(5, 4), slots=(3, 1), n_dst=9):
    """Message tables with the given slots, edges that skip some rows and leave the last destination empty;
    also the edges themselves, ``[(src, dst, w)]`` per table."""
    edges = []
    for n, k in zip(nodes, slots):
        rows = n * k
        e = int(rng.integers(3, 8))
        src = rng.choice(max(rows - 2, 1), size=e)  # the last two rows of a table are never read
        edges.append((src, rng.integers(0, n_dst - 1, size=e), rng.uniform(0.2, 1.0, size=e).astype(np.float32)))
    plan = fast.propagation.AggregationPlan([n * k for n, k in zip(nodes, slots)], *zip(*edges), n_dst)
    g = torch.Generator().manual_seed(int(rng.integers(1 << 30)))
    tables = [torch.randn(n, k * d, generator=g) for n, k in zip(nodes, slots)]
    biases = [torch.randn(k * d, generator=g) for k in slots]
    return plan, tables, biases, edges


def _aggregate_loop(edges, tables, biases, n_dst, d):
    """The aggregation written out edge by edge: ``out[dst] += w · tanh(row src + bias)``."""
    out = torch.zeros(n_dst, d)
    for (src, dst, w), p, b in zip(edges, tables, biases):
        rows = torch.tanh(p + b).reshape(-1, d)
        for s, t, wt in zip(src.tolist(), dst.tolist(), w.tolist()):
            out[t] = out[t] + wt * rows[s]
    return out


# (in_types, sources, dst_types): both types send and are updated; a source that is not updated (the root
# at NerveNet's last step); an updated type that sends nothing.
STEPS = [(("a", "b"), ("a", "b"), ("a", "b")), (("a", "b"), ("a", "b"), ("b",)), (("a", "b"), ("a",), ("a", "b"))]


@pytest.mark.parametrize("case", range(len(STEPS)))
@pytest.mark.parametrize("seed", range(2))
def test_one_fused_step_equals_its_definition_written_out(cpp, case, seed):
    """Values and the gradients of every input (states and weights) of one fused step against messages,
    the edge-by-edge aggregation and ``torch.gru_cell``; the empty last destination and the never-read
    message rows exercise the zero cases of the kernels."""
    in_types, sources, dst_types = STEPS[case]
    d, nodes, slots = 8, {"a": 5, "b": 4}, {"a": 3, "b": 1}
    rng = np.random.default_rng(seed)
    sizes = tuple(nodes[t] for t in dst_types)
    plan, _, _, edges = _random_plan(rng, d, [nodes[t] for t in sources], [slots[t] for t in sources], sum(sizes))
    spec = fast.propagation.StepSpec(in_types, sources, dst_types, sizes, slots, {"a": True, "b": True}, plan)
    g = torch.Generator().manual_seed(seed)
    shapes = {"w_msg": lambda t: (slots[t] * d, d), "b_msg": lambda t: (slots[t] * d,), "w_ih": lambda t: (3 * d, d),
              "b_ih": lambda t: (3 * d,), "w_hh": lambda t: (3 * d, d), "b_hh": lambda t: (3 * d,)}  # fmt: skip
    names = [(t, k) for t in in_types for k in shapes]
    inputs = [torch.randn(nodes[t], d, generator=g) for t in in_types]
    inputs += [torch.randn(*shapes[k](t), generator=g) * 0.5 for t, k in names]

    def run(fused):
        leaves = [x.clone().requires_grad_() for x in inputs]
        h = dict(zip(in_types, leaves))
        w = {t: {} for t in in_types}
        for (t, k), x in zip(names, leaves[len(in_types) :]):
            w[t][k] = x
        if fused:
            out = fast.propagation.step(spec, h, fast.propagation.add_projections(w), d)
        else:
            tables = [h[t] @ w[t]["w_msg"].T for t in sources]
            m = _aggregate_loop(edges, tables, [w[t]["b_msg"] for t in sources], sum(sizes), d).split(sizes)
            out = {u: torch.gru_cell(mu, h[u], w[u]["w_ih"], w[u]["w_hh"], w[u]["b_ih"], w[u]["b_hh"])
                   for u, mu in zip(dst_types, m)}  # fmt: skip
        loss = sum((out[t] * torch.linspace(-1, 1, out[t].numel()).reshape(out[t].shape)).sum() for t in dst_types)
        loss.backward()
        grads = [torch.zeros_like(x) if x.grad is None else x.grad for x in leaves]  # an unused weight: None or 0
        return [out[t].detach() for t in dst_types], grads

    fused, fused_grads = run(True)
    ref, ref_grads = run(False)
    for a, b in zip(fused + fused_grads, ref + ref_grads):
        _close(a, b)


def test_the_aggregation_oracle_is_the_reference_paths_index_add():
    """The oracle above against the reference path's way (index_select + index_add_ with edge weights)."""
    d = 4
    plan, tables, biases, edges = _random_plan(np.random.default_rng(7), d)
    expected = torch.zeros(plan.n_dst, d)
    for (src, dst, w), p, b in zip(edges, tables, biases):
        rows = torch.tanh(p + b).reshape(-1, d).index_select(0, torch.from_numpy(src))
        expected.index_add_(0, torch.from_numpy(dst), rows * torch.from_numpy(w)[:, None])
    _close(_aggregate_loop(edges, tables, biases, plan.n_dst, d), expected, tol=1e-6)


def test_bad_plans_are_refused():
    with pytest.raises(ValueError, match="outside its message table"):
        fast.propagation.AggregationPlan([4], [np.array([4])], [np.array([0])], [np.ones(1, np.float32)], 2)
    with pytest.raises(ValueError, match="outside the output"):
        fast.propagation.AggregationPlan([4], [np.array([0])], [np.array([2])], [np.ones(1, np.float32)], 2)


def test_aggregation_forward_leaves_tanh_in_the_rows_edges_read_and_refuses_disagreeing_csrs(cpp):
    """The forward evaluates tanh once per message row an edge reads, in place (the backward reads it
    from there); rows no edge reads keep their values. The two CSR layouts must describe the same edges."""
    ext = fast.build.extension()
    d = 4
    plan, tables, biases, edges = _random_plan(np.random.default_rng(11), d)
    before = [t.clone() for t in tables]
    out = ext.tanh_aggregate_forward(tables, [3, 1], biases, *plan.by_dst, plan.by_src[0], d)
    _close(out, _aggregate_loop(edges, before, biases, plan.n_dst, d), tol=1e-6)
    read = plan.by_src[0][1:] > plan.by_src[0][:-1]  # per flat message row
    for k, (t, t0, b, (src, _, _)) in enumerate(zip(tables, before, biases, edges)):
        rows, rows0 = t.reshape(-1, d), t0.reshape(-1, d)
        first = sum(plan.rows[:k])
        mask = read[first : first + plan.rows[k]]
        assert mask.sum() == np.unique(src).size > 0 and (~mask).any()
        _close(rows[mask], torch.tanh(t0 + b).reshape(-1, d)[mask], tol=1e-6)
        assert torch.equal(rows[~mask], rows0[~mask])
    other = _random_plan(np.random.default_rng(12), d)[0]
    with pytest.raises(RuntimeError, match="CSR"):
        ext.tanh_aggregate_forward(tables, [3, 1], biases, *plan.by_dst, other.by_src[0], d)


# ---------------------------------------------------------------------- bfloat16 tables
needs_bf16 = pytest.mark.skipif(not bf16_units(), reason="no bfloat16 units on this CPU")


@needs_bf16
@pytest.mark.parametrize("cfg", SUPPORTED, ids=lambda c: c.aggregation)
def test_bf16_tables_under_bf16_precision_stay_close_to_float32(cpp, cfg):
    """Under train.precision=bfloat16 the fused step keeps its tables in bf16: outputs and every gradient
    stay within bf16 rounding of the exact float32 run (and are not the float32 result)."""
    cfg = ModelConfig(**{**vars(cfg), "hidden": 16, "propagation_steps": 3})
    torch.manual_seed(0)
    policy = build_model(cfg, _bodies("Hopper", "Wolf"))
    obs = [torch.randn(k, m.obs_dim) for k, m in zip((3, 5), policy.morphologies)]

    def run():
        policy.zero_grad()
        out = policy(obs, [0, 1])
        sum(m.square().sum() for m in out.mean).backward()
        return [*(m.detach() for m in out.mean), *(p.grad.clone() for p in policy.parameters() if p.grad is not None)]

    exact = run()
    with matmul_precision("bfloat16"):
        assert fast.propagation.table_dtype() == torch.bfloat16
        low = run()
    assert fast.propagation.table_dtype() == torch.float32  # the precision context is gone
    for a, b in zip(low, exact):
        assert a.dtype == torch.float32
        _close(a, b, tol=4e-2)
    assert any(not torch.equal(a, b) for a, b in zip(low, exact))


def _bf16_pair(*shape, generator):
    """A random bf16 tensor and the same values in float32."""
    x = torch.randn(*shape, generator=generator).bfloat16()
    return x, x.float()


def _bf16_close(low: torch.Tensor, exact: torch.Tensor) -> None:
    """``low`` is ``exact`` up to rounding to bf16 (8 significant bits) where it is a bf16 table."""
    assert exact.dtype == torch.float32
    _close(low.float(), exact, tol=2**-8 if low.dtype == torch.bfloat16 else 1e-5)


@needs_bf16
def test_kernels_on_bf16_tables_equal_float32_kernels_on_the_same_values(cpp):
    """Each kernel on bf16 tables gives the float32 kernel's result on the same (bf16-exact) values,
    up to the rounding of the tables it writes; its float32 outputs (states, bias sums) agree closely."""
    ext = fast.build.extension()
    g = torch.Generator().manual_seed(3)
    d, n, slots = 8, 6, 2
    K = slots * d + 3 * d
    G_b, G_f = _bf16_pair(n, K, generator=g)
    gi_b, gi_f = _bf16_pair(n, 3 * d, generator=g)
    h, b_ih, b_hh = torch.randn(n, d, generator=g), torch.randn(3 * d, generator=g), torch.randn(3 * d, generator=g)
    low = ext.gru_gates_forward(gi_b, G_b, slots * d, h, b_ih, b_hh)
    exact = ext.gru_gates_forward(gi_f, G_f, slots * d, h, b_ih, b_hh)
    assert [x.dtype for x in low] == [torch.float32, torch.bfloat16, torch.bfloat16]  # h', then the saved gates
    for a, b in zip(low, exact):
        _bf16_close(a, b)

    grad = torch.randn(n, d, generator=g)
    rz_b, n_b = low[1], low[2]
    dG_b, dG_f = torch.zeros_like(G_b), torch.zeros_like(G_f)
    low = ext.gru_gates_backward(grad, G_b, slots * d, h, rz_b, n_b, b_hh, dG_b)
    exact = ext.gru_gates_backward(grad, G_f, slots * d, h, rz_b.float(), n_b.float(), b_hh, dG_f)
    for a, b in zip([*low, dG_b], [*exact, dG_f]):
        _bf16_close(a, b)

    plan = _random_plan(np.random.default_rng(3), d, nodes=(n,), slots=(slots,), n_dst=5)[0]
    bias = [torch.randn(slots * d, generator=g)]
    low = ext.tanh_aggregate_forward([G_b], [slots], bias, *plan.by_dst, plan.by_src[0], d)
    exact = ext.tanh_aggregate_forward([G_f], [slots], bias, *plan.by_dst, plan.by_src[0], d)
    _bf16_close(low, exact)
    dm_b, dm_f = _bf16_pair(5, d, generator=g)
    # The forward left T = tanh(P + b) in the tables' message rows, a bf16 table in G_b: the backward
    # starts from values rounded to bf16, so even its float32 bias sums agree to bf16 rounding only.
    low = ext.tanh_aggregate_backward([G_b], [slots], bias, dm_b, *plan.by_src, d, [dG_b])
    exact = ext.tanh_aggregate_backward([G_f], [slots], bias, dm_f, *plan.by_src, d, [dG_f])
    _close(low[0], exact[0], tol=2**-7)
    _close(dG_b.float(), dG_f, tol=2**-7)
    with pytest.raises(RuntimeError, match="dtype of the projection tables"):
        ext.gru_gates_forward(gi_f, G_b, slots * d, h, b_ih, b_hh)


@pytest.mark.parametrize("shape", [(2304, 384, 64), (37, 5, 3), (0, 4, 2)])
def test_weight_grad_is_the_transposed_product_in_float32(cpp, shape):
    """``weight_grad(a, b) = aᵀ b`` in float32: exact on float32 tables (torch.mm), and on bf16 tables
    (MKL's bf16 GEMM where PyTorch carries it) the float32 product of the same values up to float32
    summation order, not rounded to bf16."""
    ext = fast.build.extension()
    n, k, m = shape
    g = torch.Generator().manual_seed(5)
    a, b = torch.randn(n, k, generator=g), torch.randn(n, m, generator=g)
    out = ext.weight_grad(a, b)
    assert out.dtype == torch.float32 and out.shape == (k, m)
    assert torch.equal(out, a.t().mm(b))
    ab, bb = a.bfloat16(), b.bfloat16()
    exact = ab.double().t().mm(bb.double())
    low = ext.weight_grad(ab, bb)
    assert low.dtype == torch.float32 and low.shape == (k, m)
    tol = 1e-5 if ext.fast_weight_grad() else 1e-2  # without MKL: torch.mm's bf16 product, rounded to bf16
    assert (low.double() - exact).abs().max().item() <= tol * max(exact.abs().max().item(), 1.0)
    with pytest.raises(RuntimeError, match="dtype of the projection tables"):
        ext.weight_grad(ab, b)
    with pytest.raises(RuntimeError, match="weight_grad"):
        ext.weight_grad(a, b[:-1] if n else torch.zeros(1, m))


# ---------------------------------------------------------------------- the build
def test_the_fast_backend_sits_at_the_bottom():
    """mtnerve/fast/ imports nothing of mtnerve but itself and the torch-level precision flags, so any
    layer may use it and it reaches into none (no config, model or PPO type crosses into it)."""
    import ast
    from pathlib import Path

    allowed = {"mtnerve.fast", "mtnerve.precision"}
    for path in Path(fast.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] if node.module != "mtnerve" else [f"mtnerve.{a.name}" for a in node.names]
            for name in names:
                if name.split(".")[0] == "mtnerve":
                    assert any(name == a or name.startswith(a + ".") for a in allowed), f"{path.name} imports {name}"


def test_the_build_is_keyed_to_everything_it_depends_on(monkeypatch):
    """Two venvs or clones that differ in the sources or their path, torch or its path, Python, the compiler,
    its flags or the CPU build apart in the cache instead of overwriting each other's build (and the same
    inputs give one name)."""
    name = fast.build.build_name(b"source")
    assert name == fast.build.build_name(b"source") and name.startswith("mtnerve_kernels_")
    assert fast.build.build_name(b"other source") != name
    changes = [
        (torch, "__version__", "0.0.0"),
        (torch, "__file__", "/another/venv/site-packages/torch/__init__.py"),
        (fast.build.sys, "version", "3.0.0"),
        (fast.build, "CFLAGS", ("-O2",)),
        (fast.build, "cpu_flags_line", lambda: "flags : sse2"),
        (
            fast.build,
            "SOURCES",
            tuple(f.parent / "elsewhere" / f.name for f in fast.build.SOURCES),
        ),  # a clone elsewhere
    ]
    for obj, attr, value in changes:
        with monkeypatch.context() as m:
            m.setattr(obj, attr, value)
            assert fast.build.build_name(b"source") != name, attr
    with monkeypatch.context() as m:
        m.setenv("CXX", "clang++")
        assert fast.build.build_name(b"source") != name


def test_the_first_use_says_in_one_line_which_path_runs(cpp, monkeypatch, capsys):
    monkeypatch.setattr(fast.build, "_announced", False)
    capsys.readouterr()
    assert fast.available() and fast.available()
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("mtnerve: fast path on") and fast.build.build_name() in err[0]
    monkeypatch.setattr(fast.build, "_announced", False)
    fast.set_mode("torch")
    assert not fast.available() and not fast.available()
    assert capsys.readouterr().err.splitlines() == [
        "mtnerve: fast path off (MTNERVE_KERNELS=torch): PyTorch reference ops"
    ]


def test_unknown_mode_and_a_failed_build_are_clear_errors(monkeypatch, tmp_path):
    with pytest.raises(ValueError, match="kernels must be one of"):
        fast.set_mode("fast")
    # A real failed build (the source file is missing), with the cache of this process set aside.
    monkeypatch.setattr(fast.build, "SOURCES", (tmp_path / "missing.cpp",))
    monkeypatch.setattr(fast.build, "_ext", None)
    monkeypatch.setattr(fast.build, "_build_error", None)
    monkeypatch.setattr(fast.build, "_mode", "cpp")
    with pytest.raises(fast.KernelBuildError, match="did not build"):
        fast.available()
    monkeypatch.setattr(fast.build, "_mode", "auto")
    with pytest.warns(UserWarning, match="using PyTorch ops"):
        assert not fast.available()
    assert fast.mode() == "torch"  # auto stops trying after one failure
