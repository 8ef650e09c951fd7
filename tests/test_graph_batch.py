"""GraphBatch: the cached batched structure equals PyG's own batching of the per-sample graphs."""

from __future__ import annotations

from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from mtnerve.graph import BodyGraph, GraphBatch, GraphBatchCache
from mtnerve.morphology import Morphology

ASSETS = Path(gymnasium.__file__).parent / "envs/mujoco/assets"


@pytest.fixture(scope="module")
def bodies() -> dict[str, Morphology]:
    names = ["hopper", "walker2d_v5", "half_cheetah", "ant"]
    return {n: Morphology.from_xml(ASSETS / f"{n}.xml") for n in names}


@pytest.fixture(scope="module")
def bodies_with_body_nodes() -> dict[str, Morphology]:
    names = ["hopper", "walker2d_v5", "humanoid"]
    return {n: Morphology.from_xml(ASSETS / f"{n}.xml", body_nodes=True) for n in names}


def _random_obs(groups, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(k, m.obs_dim, generator=g) for m, k in groups]


def _assert_equals_from_data_list(groups):
    obs = _random_obs(groups)
    gb = GraphBatchCache().get(groups)
    ours = gb.to_heterodata(obs)
    ref = Batch.from_data_list([m.to_heterodata(o[j]) for (m, k), o in zip(groups, obs) for j in range(k)])
    assert ours.num_graphs == ref.num_graphs
    assert set(ours.node_types) == set(ref.node_types)
    assert set(ours.edge_types) == set(ref.edge_types)
    for t in ref.node_types:
        torch.testing.assert_close(ours[t].x, ref[t].x, rtol=0, atol=0)
        assert torch.equal(ours[t].batch, ref[t].batch), t
        assert torch.equal(ours[t].ptr, ref[t].ptr), t
        assert ours[t].num_nodes == ref[t].num_nodes
    assert torch.equal(ours["joint"].action_to_joint, ref["joint"].action_to_joint)
    for et in ref.edge_types:
        assert torch.equal(ours[et].edge_index, ref[et].edge_index), et
    return ours, ref


@pytest.mark.parametrize("counts", [(1, 1, 1, 1), (3, 2, 5, 1), (20, 1, 0, 2), (40, 17, 3, 33)])
def test_batched_structure_equals_from_data_list(bodies, counts):
    groups = [(m, k) for m, k in zip(bodies.values(), counts) if k > 0]
    _assert_equals_from_data_list(groups)


def test_batched_structure_with_body_nodes_equals_from_data_list(bodies_with_body_nodes):
    groups = list(zip(bodies_with_body_nodes.values(), (2, 3, 2)))
    _assert_equals_from_data_list(groups)


def test_get_example_recovers_each_sample_graph(bodies):
    groups = [(bodies["hopper"], 2), (bodies["ant"], 3)]
    ours, _ = _assert_equals_from_data_list(groups)
    obs = _random_obs(groups)
    one = ours.get_example(3)  # the second ant
    expected = bodies["ant"].to_heterodata(obs[1][1])
    for t in expected.node_types:
        torch.testing.assert_close(one[t].x, expected[t].x)
    for et in expected.edge_types:
        assert torch.equal(one[et].edge_index, expected[et].edge_index), et


def test_same_body_twice_in_one_batch_is_two_groups(bodies):
    h = bodies["hopper"]
    _assert_equals_from_data_list([(h, 2), (bodies["walker2d_v5"], 1), (h, 3)])


def test_split_actions_maps_joint_rows_to_each_groups_actuator_order(bodies):
    groups = [(bodies["walker2d_v5"], 3), (bodies["ant"], 2)]
    gb = GraphBatchCache().get(groups)
    joint_values = torch.randn(gb.num_nodes["joint"])
    out = gb.split_actions(joint_values)
    for i, (m, k) in enumerate(groups):
        assert out[i].shape == (k, m.act_dim)
        for j in range(k):
            start = gb.node_offsets["joint"][i] + j * m.num_nodes("joint")
            rows = joint_values[start : start + m.num_nodes("joint")]
            torch.testing.assert_close(out[i][j], rows[torch.from_numpy(m.action_to_joint)])


def test_star_graph_links_the_root_with_every_joint(bodies):
    m = bodies["walker2d_v5"]
    g = BodyGraph.of(m, "star")
    assert set(g.edge_types) == {("root", "to_child", "joint"), ("joint", "to_parent", "root")}
    n = m.num_nodes("joint")
    assert g.edge_index[("root", "to_child", "joint")].tolist() == [[0] * n, list(range(n))]
    gb = GraphBatch.build([(g, 3)])
    assert gb.np_edge_index[("joint", "to_parent", "root")].shape == (2, 3 * n)
    np.testing.assert_allclose(gb.inv_deg[("joint", "to_parent", "root")], 1.0 / n)


def test_cache_returns_the_same_structure_for_the_same_key(bodies):
    cache = GraphBatchCache(max_size=2)
    h, w = bodies["hopper"], bodies["walker2d_v5"]
    a = cache.get([(h, 4), (w, 2)])
    assert cache.get([(h, 4), (w, 2)]) is a
    assert cache.get([(h, 4), (w, 3)]) is not a
    cache.get([(h, 1)])
    cache.get([(h, 2)])
    assert cache.get([(h, 4), (w, 2)]) is not a  # evicted (LRU of 2)


def test_wrong_observation_shape_is_a_clear_error(bodies):
    gb = GraphBatchCache().get([(bodies["hopper"], 2)])
    with pytest.raises(ValueError, match="must be"):
        gb.node_features([torch.zeros(3, bodies["hopper"].obs_dim)])
