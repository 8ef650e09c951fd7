"""A policy on a device other than the CPU: its forward, the PPO loss, the backward and the optimiser
step create every tensor on the policy's device, and the index structures of a mix of bodies are
built once per device and then reused (no host→device copy of index tensors per call).

This machine's torch has no GPU, so the tests run on PyTorch's ``meta`` device: a meta tensor has a
shape, dtype and device but no data, and every op runs its device and shape checks without computing
anything, so a tensor made on the CPU by mistake raises the device mismatch it would raise on CUDA.
Two things meta cannot show by itself, and how the tests cover them:

- PyTorch accepts a CPU *index* tensor into a CUDA (or meta) tensor (``x[idx]``, ``index_select``)
  without complaint: it copies the index to the device on every call. So the tests also run under
  :class:`HostTensorCheck`, a ``TorchDispatchMode`` that sees every op (forward and backward): on the
  first call of a structure (cold) no op may mix a CPU tensor into a device op except the one-time
  copies of a structure being built; on the next call (warm) no op may touch a CPU tensor at all.
  (``torch.tensor(python_numbers, device=...)`` copies without an op the mode sees: the model makes
  such tensors once and caches them, ``ppo_loss`` its two small per-group weight tensors per minibatch.)
- Another device is not a GPU: ``tools/gpu_check.sh`` holds the same code to the CPU's numbers on CUDA
  and counts the host→device copies of a warm forward with the CUDA profiler.
- Meta has no values, so nothing data-dependent runs on it (``.item()``, ``float(norm)``, boolean
  masks): the tests run the update's pieces as :meth:`PPOUpdater.update` strings them on a non-CPU
  device (``make_minibatch``, ``ppo_loss``'s PyTorch path, ``backward``, ``clip_grad_norm_``,
  ``optimizer.step()``) rather than ``update`` itself, whose bookkeeping reads numbers back.

The CPU arithmetic is held unchanged by the other tests of the suite (``test_graph_batch.py``: the
cached structure equals PyG's ``Batch.from_data_list``; ``test_models.py``, ``test_ppo.py``,
``test_kernels.py``) and here by the cached forward equalling, bit for bit, the forward on PyG's batch.
"""

from __future__ import annotations

import copy

import pytest
import torch
from helpers import tiny_config
from torch import Tensor
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

from mtnerve import fast
from mtnerve.config import config_from_dict
from mtnerve.envs.group import task_morphologies
from mtnerve.graph import GraphBatchCache
from mtnerve.models import ModelConfig, build_model
from mtnerve.ppo import PPOUpdater, TaskBatch, ppo_loss
from mtnerve.ppo.ppo import make_minibatch, minibatch_indices

DEVICE = torch.device("meta")
aten = torch.ops.aten
# The copies of a structure built on the host for the device: from_numpy / torch.tensor (lift_fresh), .to(device).
BUILD_COPIES = {aten.lift_fresh, aten.lift_fresh_copy, aten.to, aten._to_copy, aten.copy_}

MODELS = {
    "nervenet": ModelConfig(kind="nervenet"),
    "treenet": ModelConfig(kind="treenet"),
    "mlp": ModelConfig(kind="mlp"),
    "mlp_sharing": ModelConfig(kind="mlp_sharing"),
    "mlp_aggregation": ModelConfig(kind="mlp_aggregation"),
    # The graph network's other paths, each with index plans of its own.
    "attention": ModelConfig(message="attention"),
    "max_aggregation": ModelConfig(aggregation="max"),
    "sum_mlp_update": ModelConfig(aggregation="sum", update="mlp", message_layers=[16]),
    "per_stem": ModelConfig(output="per_stem", log_std="per_stem"),
    "value_pool": ModelConfig(value="gnn", value_readout="pool"),
    "value_shared": ModelConfig(value="shared"),
    "body_nodes": ModelConfig(body_nodes=True, value="shared", value_readout="pool"),
}


def small(cfg: ModelConfig) -> ModelConfig:
    cfg = copy.deepcopy(cfg)
    cfg.hidden, cfg.propagation_steps = 16, min(cfg.propagation_steps, 2)
    cfg.output_layers, cfg.value_layers, cfg.mlp_layers = [16], [16], [16, 16]
    return cfg


class HostTensorCheck(TorchDispatchMode):
    """Every op run inside that touches a CPU tensor of one or more dimensions (a 0-dim CPU tensor is a
    scalar PyTorch passes by value, e.g. Adam's step count), as ``found``. ``cold``: an op that only
    touches CPU tensors (building a structure on the host) or is one of :data:`BUILD_COPIES` is allowed."""

    def __init__(self, cold: bool) -> None:
        super().__init__()
        self.cold = cold
        self.found: list[str] = []
        self.ops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        self.ops += 1
        tensors = [t for t in tree_leaves((args, kwargs, out)) if isinstance(t, Tensor)]
        host = [tuple(t.shape) for t in tensors if t.device.type == "cpu" and t.dim() > 0]
        if host and self.cold and (func.overloadpacket in BUILD_COPIES or all(t.device.type == "cpu" for t in tensors)):
            return out
        if host:
            self.found.append(f"{func} with CPU tensors of shapes {host}")
        return out


def assert_clean(check: HostTensorCheck, what: str) -> None:
    assert check.ops > 0, f"{what}: no op was seen"
    assert not check.found, f"{what}: " + "; ".join(check.found[:8])


@pytest.fixture(scope="module")
def bodies():
    cfg = config_from_dict({"env": {"walkers": ["HalfHumanoid", "Hopper", "Wolf"]}, "wandb": {"mode": "disabled"}})
    return task_morphologies(cfg.env)


def on_device_batches(bodies, n: int) -> list[TaskBatch]:
    """A rollout's samples of every body, on the device (values are irrelevant on meta)."""
    return [
        TaskBatch(*(torch.empty(n, *shape, device=DEVICE) for shape in ((m.obs_dim,), (m.act_dim,), (), (), (), ())))
        for m in bodies
    ]


@pytest.mark.parametrize("name", list(MODELS))
def test_a_policy_on_another_device_computes_forward_loss_and_update_there_without_a_host_tensor(name, bodies):
    torch.manual_seed(0)
    policy = build_model(small(MODELS[name]), bodies).to(DEVICE)
    tasks = list(range(len(bodies)))
    obs = [torch.empty(k, m.obs_dim, device=DEVICE) for m, k in zip(bodies, (3, 1, 2))]

    # A rollout step (inference mode), first and second call of the same group sizes.
    for cold in (True, False):
        with torch.inference_mode(), HostTensorCheck(cold) as check:
            out = policy(obs, tasks)
        assert_clean(check, f"rollout forward ({'cold' if cold else 'warm'})")
        for t in out.mean + out.log_std + out.value:
            assert t.device == DEVICE

    # PPO minibatches: stratified (one cached structure) as the update draws them, on the device.
    ppo = tiny_config("ppo.minibatch_size=12", kind=MODELS[name].kind).ppo
    batches = on_device_batches(bodies, 8)
    updater = PPOUpdater(policy, ppo)
    # make_adam's fused Adam has a CUDA kernel but none for meta (it fails at the first step, not when built):
    # PyTorch's per-parameter Adam stands in for it here, the same step through the same state.
    updater.optimizer = torch.optim.Adam(updater.params, lr=ppo.lr, eps=ppo.adam_eps)
    sizes = [b.obs.shape[0] for b in batches]
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), torch.tensor(sizes).cumsum(0)])
    for i, idx in enumerate(minibatch_indices(sizes, ppo.minibatch_size)[:2]):
        mb = make_minibatch(batches, idx, offsets)  # CPU indices, one copy per group: outside the check
        for t in mb.obs + mb.actions + mb.logprobs + mb.values + mb.advantages + mb.returns:
            assert t.device == DEVICE
        with HostTensorCheck(cold=i == 0) as check:
            loss, parts = ppo_loss(policy, mb, ppo, fused=updater.fused_loss)
            updater.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        assert_clean(check, f"minibatch {i}: forward, loss and backward")
        assert loss.device == DEVICE and all(p.device == DEVICE for p in parts.values())
        grads = [p.grad for p in updater.params if p.grad is not None]
        assert grads and all(g.device == DEVICE for g in grads)
        # The fused C++ CPU step is not for these tensors: PyTorch's clip and Adam step run, on the device.
        with HostTensorCheck(cold=False) as check:
            if i == 1:
                assert not fast.ppo.clip_adam_supports(updater.optimizer)
            torch.nn.utils.clip_grad_norm_(updater.params, ppo.max_grad_norm)
            updater.optimizer.step()
        assert_clean(check, f"minibatch {i}: clip and Adam step")
        assert all(p.device == DEVICE for p in policy.parameters())


@pytest.mark.parametrize("kind", ["nervenet", "treenet"])
def test_the_index_structures_are_built_once_per_device_and_reused(kind, bodies):
    policy = build_model(small(ModelConfig(kind=kind)), bodies)
    groups = [(m, k) for m, k in zip(bodies, (3, 1, 2))]
    cache = GraphBatchCache(policy.graph)
    cpu = cache.get(groups)
    assert cache.get(groups, device="cpu") is cpu and cache.get(groups, device=torch.device("cpu")) is cpu
    meta = cache.get(groups, device=DEVICE)
    assert meta is not cpu and cache.get(groups, device="meta") is meta
    for a, b in [(cpu.x_index, meta.x_index), (cpu.edge_index, meta.edge_index), (cpu.ptr, meta.ptr),
                 (cpu.batch, meta.batch), ({0: cpu.action_index}, {0: meta.action_index})]:  # fmt: skip
        assert a.keys() == b.keys()
        for key in a:
            assert a[key].device.type == "cpu" and b[key].device == DEVICE, key
            assert a[key].shape == b[key].shape and a[key].dtype == b[key].dtype, key

    # The model's own plans live in the structure of their device: a second forward makes none.
    policy.to(DEVICE)
    obs = [torch.empty(k, m.obs_dim, device=DEVICE) for m, k in groups]
    policy(obs, [0, 1, 2])
    gb = policy.cache.get([(m, k) for m, k in groups], device=DEVICE)
    derived = dict(gb.derived)
    assert derived, "the forward cached no plan"
    for t in tree_leaves(derived):
        if isinstance(t, Tensor):
            assert t.device == DEVICE
    with HostTensorCheck(cold=False) as check:
        policy(obs, [0, 1, 2])
    assert_clean(check, "second forward")
    assert gb.derived.keys() == derived.keys()


@pytest.mark.parametrize("name", ["nervenet", "treenet", "value_pool", "per_stem", "max_aggregation"])
def test_the_cpu_forward_on_the_cached_structure_equals_the_forward_on_pygs_batch_bit_for_bit(name, bodies):
    """On the CPU the structure is the numpy one unchanged (``.to("cpu")`` returns the very tensor):
    the cached forward and the forward on PyG's ``Batch.from_data_list`` of the per-sample graphs
    (an independent structure) compute the same numbers exactly."""
    from torch_geometric.data import Batch

    torch.manual_seed(0)
    cfg = small(MODELS[name])
    policy = build_model(cfg, bodies)
    g = torch.Generator().manual_seed(1)
    counts = (3, 1, 2)
    obs = [torch.randn(k, m.obs_dim, generator=g) for m, k in zip(bodies, counts)]
    gmorphs = [policy._graph_morphology(m) for m in bodies]
    if policy.graph == "tree":
        data = Batch.from_data_list([m.to_heterodata(o[j]) for m, o, k in zip(gmorphs, obs, counts) for j in range(k)])
    else:  # the star graph has no per-sample PyG form of its own: take the cached structure's PyG view
        data = policy.cache.get([(m, k) for m, k in zip(gmorphs, counts)]).to_heterodata(obs)
    with torch.no_grad():
        a = policy(obs, [0, 1, 2])
        b = policy.forward_heterodata(data, obs, [0, 1, 2])
    for x, y in zip(a.mean + a.log_std + a.value, b.mean + b.log_std + b.value):
        assert x.device.type == "cpu" and torch.equal(x, y)
