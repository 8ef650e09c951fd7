"""tools/bench_peer.py's peer (a PyG NerveNet as SB3's PPO policy) is the same network on the same graphs."""

import importlib.util
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from mtnerve.config import EnvConfig, load_config  # noqa: E402
from mtnerve.envs.group import task_morphologies  # noqa: E402
from mtnerve.graph import BodyGraph, GraphBatch  # noqa: E402
from mtnerve.models import ModelConfig, build_model  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def bench():
    name = "tools_bench_peer"
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / "bench_peer.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # PyG's MessagePassing reads its subclass's module to inspect message()
    spec.loader.exec_module(module)
    yield module
    del sys.modules[name]


def peer_policy(bench, m):
    obs_space = gym.spaces.Box(-np.inf, np.inf, (m.obs_dim,), np.float32)
    act_space = gym.spaces.Box(m.action_low, m.action_high, dtype=np.float32)
    return bench.PygNerveNetPolicy(obs_space, act_space, lambda _: 3e-4, morphology=m)


def copy_weights(ours, peer) -> None:
    """mtnerve NerveNet's weights into the peer: its per-source-type message Linear is the peer's
    per-edge-type Linears stacked (one column block per outgoing edge type)."""
    net, ex = ours.policy_net, peer.mlp_extractor
    with torch.no_grad():
        for t in ex.node_types:
            ex.input[t][0][0].load_state_dict(net.input[t][0].state_dict())
        for t, edges in net.out_edges.items():
            lin = net.message[t][0]
            for j, et in enumerate(edges):
                rows = slice(j * net.d, (j + 1) * net.d)
                ex.conv.convs[et].lin.weight.copy_(lin.weight[rows])
                ex.conv.convs[et].lin.bias.copy_(lin.bias[rows])
        for t, gru in net.update.items():
            ex.gru[t].load_state_dict(gru.state_dict())
        peer.action_net.net.load_state_dict(ours.action_head.state_dict())
        value = ours.value_mlps[0]
        ex.value.load_state_dict({k: v for k, v in value.state_dict().items() if int(k.split(".")[0]) < len(ex.value)})
        peer.value_net.load_state_dict(value[-1].state_dict())


@pytest.mark.parametrize("walker,body_nodes", [("Hopper", False), ("Wolf", False), ("Wolf", True)])
def test_the_peers_collated_graphs_are_mtnerves_graph_batch(bench, walker, body_nodes):
    m = task_morphologies(EnvConfig(walkers=[walker]), body_nodes=body_nodes)[0]
    k = 5
    obs = torch.randn(k, m.obs_dim)
    data = bench.PygNerveNet(m).graphs(obs)
    gb = GraphBatch.build([(BodyGraph.of(m), k)])
    x = gb.node_features([obs])
    for t in gb.node_types:
        assert data[t].num_nodes == gb.num_nodes[t]
        assert torch.equal(data[t].x, x[t])
    for et in gb.edge_types:
        assert torch.equal(data[et].edge_index, gb.edge_index[et])
    one = m.to_heterodata(obs[0])
    first = data.get_example(0)
    assert all(torch.equal(first[t].x, one[t].x) for t in m.node_types)


@pytest.mark.parametrize("walker", ["Hopper", "Wolf"])
def test_the_peer_with_mtnerves_weights_computes_mtnerves_action_means_and_values(bench, walker):
    m = task_morphologies(EnvConfig(walkers=[walker]))[0]
    ours = build_model(ModelConfig(), [m])
    peer = peer_policy(bench, m)
    # The same parameters, but SB3's log std per actuator where mtnerve shares one.
    assert sum(p.numel() for p in peer.parameters()) == sum(p.numel() for p in ours.parameters()) + m.act_dim - 1
    copy_weights(ours, peer)
    obs = torch.randn(7, m.obs_dim)
    with torch.no_grad():
        out = ours([obs], [0])
        latent_pi, latent_vf = peer.mlp_extractor(obs)
        mean, value = peer.action_net(latent_pi), peer.value_net(latent_vf).squeeze(-1)
    torch.testing.assert_close(mean, out.mean[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(value, out.value[0], atol=1e-5, rtol=1e-5)


def test_the_peer_takes_the_configs_ppo_settings_and_trains_inside_sb3(bench):
    cfg = load_config(REPO / "configs/nervenet_single.yaml", ["env.walkers=[Hopper]"])
    ppo, vecnorm, _ = bench.peer_settings(cfg)
    assert (ppo["n_steps"], ppo["batch_size"], ppo["n_epochs"], ppo["max_grad_norm"]) == (1024, 64, 10, 5.0)
    assert ppo["learning_rate"](1.0) == 3e-4 and ppo["learning_rate"](0.5) == 1.5e-4  # linear decay
    assert vecnorm["norm_obs"] and vecnorm["norm_reward"] and vecnorm["clip_obs"] == 10.0
    with pytest.raises(ValueError, match="kl_adaptive"):
        bench.peer_settings(load_config(REPO / "configs/nervenet_single.yaml", ["ppo.lr_schedule=kl_adaptive"]))

    tiny = ["env.walkers=[Hopper]", "ppo.steps_per_env=8", "ppo.epochs=1", "ppo.minibatch_size=8",
            "train.total_steps=32"]  # fmt: skip
    out = bench.run_peer(load_config(REPO / "configs/nervenet_single.yaml", tiny), threads=1, warmup=1)
    assert (out["steps"], out["iterations"], out["measured_steps"]) == (32, 2, 16)
    assert out["sps"] > 0
