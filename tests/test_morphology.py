"""Morphology graphs read from MJCF: node/edge structure, layouts, relabeling, and clear errors."""

from __future__ import annotations

import re
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from mtnerve import WALKER_SPECS, WALKERS, Morphology, MorphologyError
from mtnerve.morphology import NODE_FEATURES, joint_stem

GYM_ASSETS = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets"
JOINTS = {"HalfHumanoid": 6, "Hopper": 3, "Horse": 7, "Ostrich": 8, "Wolf": 12}
OBS = {"HalfHumanoid": 17, "Hopper": 11, "Horse": 19, "Ostrich": 21, "Wolf": 29}


@pytest.mark.parametrize("walker", WALKERS)
def test_walker_graph_has_one_root_and_one_node_per_actuated_joint(walker):
    m = Morphology.from_xml(WALKER_SPECS[walker].xml_path)
    assert m.num_nodes("root") == 1 and m.nodes[0].type == "root"
    assert m.num_nodes("joint") == JOINTS[walker] == m.act_dim
    assert m.obs_dim == OBS[walker]
    assert m.root_kind == "planar"
    assert m.obs_layout[0].feature_names == ("z", "rot_y", "vel_x", "vel_z", "angvel_y")
    # Tree: every non-root node has exactly one parent, and edges run both ways.
    n_edges = sum(m.edge_index(et).shape[1] for et in m.edge_types)
    assert n_edges == 2 * (len(m.nodes) - 1)
    assert set(m.joint_stems) <= {"thigh", "leg", "foot", "neck", "tail"}


@pytest.mark.parametrize("walker", WALKERS)
def test_observation_layout_covers_the_flat_observation_exactly_once(walker):
    m = Morphology.from_xml(WALKER_SPECS[walker].xml_path)
    covered = np.concatenate([np.arange(s.start, s.stop) for s in m.obs_layout])
    assert np.array_equal(np.sort(covered), np.arange(m.obs_dim))
    # ...and the per-type feature maps read every entry exactly once as well.
    gathered = np.concatenate([m.feature_index(t).ravel() for t in m.node_types])
    assert np.array_equal(np.sort(gathered[gathered >= 0]), np.arange(m.obs_dim))


def test_heterodata_features_match_the_observation_layout():
    m = Morphology.from_xml(WALKER_SPECS["HalfHumanoid"].xml_path)
    obs = torch.arange(m.obs_dim, dtype=torch.float32) + 1.0
    data = m.to_heterodata(obs)
    for seg in m.obs_layout:
        t = m.nodes[seg.node].type
        row = data[t].x[m.local_index[seg.node]]
        assert torch.equal(row[list(seg.slots)], obs[seg.start : seg.stop])
    # Every action maps to the joint row whose joint its actuator drives.
    assert sorted(data["joint"].action_to_joint.tolist()) == list(range(m.act_dim))


def test_every_graph_has_every_type_so_pyg_collate_keeps_them():
    # A free-floating body and a planar one give the same node and edge types, even where empty.
    ant = Morphology.from_xml(GYM_ASSETS / "ant.xml", body_nodes=True)
    hop = Morphology.from_xml(GYM_ASSETS / "hopper.xml", body_nodes=True)
    assert ant.edge_types == hop.edge_types
    batch = Batch.from_data_list([hop.to_heterodata(), ant.to_heterodata()])
    assert set(batch.node_types) == {"root", "joint", "body"}
    assert set(batch.edge_types) == set(hop.edge_types)
    assert batch["joint"].x.shape == (3 + 8, len(NODE_FEATURES["joint"]))


@pytest.mark.parametrize("file,joints,obs_dim,root_kind", [
    ("hopper.xml", 3, 11, "planar"),
    ("walker2d_v5.xml", 6, 17, "planar"),
    ("half_cheetah.xml", 6, 17, "planar"),
    ("ant.xml", 8, 27, "free"),
    ("humanoid.xml", 17, 45, "free"),
])  # fmt: skip
def test_foreign_mjcf_files_become_graphs(file, joints, obs_dim, root_kind):
    m = Morphology.from_xml(GYM_ASSETS / file)
    assert (m.num_nodes("joint"), m.obs_dim, m.root_kind) == (joints, obs_dim, root_kind)


def test_free_root_has_height_orientation_and_six_velocities():
    m = Morphology.from_xml(GYM_ASSETS / "ant.xml")
    names = m.obs_layout[0].feature_names
    assert names[0] == "z" and names[1:5] == ("quat_w", "quat_x", "quat_y", "quat_z") and len(names) == 11


def test_body_nodes_sit_between_joints():
    m = Morphology.from_xml(WALKER_SPECS["Hopper"].xml_path, body_nodes=True)
    kinds = [m.nodes[k].type for k in range(len(m.nodes))]
    assert kinds.count("body") == 3 and kinds.count("joint") == 3
    for n in m.nodes[1:]:
        parent_type = m.nodes[n.parent].type
        assert (n.type, parent_type) in {("joint", "root"), ("joint", "body"), ("body", "joint")}


@pytest.mark.parametrize("name,stem", [
    ("front_left_thigh", "thigh"), ("bshin", "shin"), ("hip_4", "hip"), ("thigh_left_joint", "thigh"),
    ("neck", "neck"), ("abdomen_y", "abdomen"), ("motor_rot", "motor_rot"),
])  # fmt: skip
def test_joint_stem(name, stem):
    assert joint_stem(name) == stem


def _canonical_edges(m: Morphology) -> set[tuple[str, str, str]]:
    """Edges named by their end nodes: equal for two bodies that differ only by node order."""
    names = {t: [m.nodes[k].name for k in m.nodes_of_type(t)] for t in m.node_types}
    names["root"] = ["ROOT"]
    out = set()
    for et in m.edge_types:
        for s, d in m.edge_index(et).T:
            out.add((names[et[0]][s], et[1], names[et[2]][d]))
    return out


def test_reordered_xml_gives_the_same_graph_up_to_relabeling(tmp_path):
    src = WALKER_SPECS["HalfHumanoid"].xml_path
    tree = ET.parse(src)
    torso = tree.getroot().find(".//worldbody/body[@name='torso']")
    legs = torso.findall("body")
    assert len(legs) == 2
    for leg in legs:  # swap the two leg subtrees
        torso.remove(leg)
    for leg in reversed(legs):
        torso.append(leg)
    actuator = tree.getroot().find("actuator")
    motors = list(actuator)
    for mtr in motors:  # and list the actuators backwards
        actuator.remove(mtr)
    for mtr in reversed(motors):
        actuator.append(mtr)
    out = tmp_path / "reordered.xml"
    tree.write(out)
    # Resolve relative asset paths the same way: the copy sits in another folder.
    a, b = Morphology.from_xml(src), Morphology.from_xml(out)
    assert [n.name for n in a.nodes] != [n.name for n in b.nodes]  # really relabeled
    assert _canonical_edges(a) == _canonical_edges(b)
    assert sorted(a.joint_stems) == sorted(b.joint_stems)
    # The actuator → joint map follows the names, whatever the order.
    names = lambda m: [m.nodes[k].name for k in m.action_nodes]  # noqa: E731
    assert names(b) == list(reversed(names(a)))


# ---------------------------------------------------------------- clear errors
def _write(tmp_path: Path, body: str, actuators: str = "", extra: str = "") -> Path:
    p = tmp_path / "body.xml"
    p.write_text(
        f"""<mujoco><worldbody><body name="torso" pos="0 0 1">
        <joint name="rootx" type="slide" axis="1 0 0"/><geom type="sphere" size="0.1"/>
        {body}</body></worldbody>{extra}<actuator>{actuators}</actuator></mujoco>"""
    )
    return p


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(MorphologyError, match=re.escape(str(tmp_path / "nope.xml")) + ".*no such"):
        Morphology.from_xml(tmp_path / "nope.xml")


def test_malformed_xml_is_a_clear_error(tmp_path):
    p = tmp_path / "broken.xml"
    p.write_text("<mujoco><worldbody><body></worldbody>")
    with pytest.raises(MorphologyError, match="broken.xml.*cannot compile"):
        Morphology.from_xml(p)


def test_body_without_actuators_is_refused(tmp_path):
    p = _write(
        tmp_path, '<body pos="0 0 -0.3"><joint name="knee" axis="0 1 0"/><geom type="sphere" size="0.1"/></body>'
    )
    with pytest.raises(MorphologyError, match="body.xml.*no actuators"):
        Morphology.from_xml(p)


def test_tendon_driven_actuator_is_refused(tmp_path):
    p = _write(
        tmp_path,
        '<body pos="0 0 -0.3"><joint name="knee" axis="0 1 0"/><geom type="sphere" size="0.1"/><site name="s1"/></body>'
        '<site name="s0"/>',
        actuators='<motor tendon="t"/>',
        extra='<tendon><spatial name="t"><site site="s0"/><site site="s1"/></spatial></tendon>',
    )
    with pytest.raises(MorphologyError, match="body.xml.*TENDON"):
        Morphology.from_xml(p)


def test_ball_joint_is_refused(tmp_path):
    p = _write(
        tmp_path,
        '<body pos="0 0 -0.3"><joint name="knee" axis="0 1 0"/><geom type="sphere" size="0.1"/>'
        '<body pos="0 0 -0.3"><joint name="hip" type="ball"/><geom type="sphere" size="0.1"/></body></body>',
        actuators='<motor joint="knee"/>',
    )
    with pytest.raises(MorphologyError, match="body.xml.*'hip' is a ball joint"):
        Morphology.from_xml(p)


def test_passive_joint_below_the_root_is_refused():
    with pytest.raises(
        MorphologyError,
        match="inverted_pendulum.xml.*'hinge' of body 'pole' has no actuator; below the root body 'cart'",
    ):
        Morphology.from_xml(GYM_ASSETS / "inverted_pendulum.xml")


def test_an_unnamed_joint_is_named_by_its_number_and_body(tmp_path):
    p = _write(
        tmp_path,
        '<body name="shin" pos="0 0 -0.3"><joint name="knee" axis="0 1 0"/><joint axis="1 0 0"/><geom type="sphere" size="0.1"/></body>',
        actuators='<motor joint="knee"/>',
    )
    with pytest.raises(MorphologyError, match=r"joint #2 \(unnamed\) of body 'shin' has no actuator"):
        Morphology.from_xml(p)


def test_a_servo_actuator_is_accepted_with_a_warning_that_names_it(tmp_path):
    knee = '<body pos="0 0 -0.3"><joint name="knee" axis="0 1 0"/><geom type="sphere" size="0.1"/></body>'
    with pytest.warns(UserWarning, match="actuators 'knee_servo' are not plain motors"):
        m = Morphology.from_xml(_write(tmp_path, knee, actuators='<position name="knee_servo" joint="knee" kp="10"/>'))
    assert m.act_dim == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Morphology.from_xml(_write(tmp_path, knee, actuators='<motor name="knee_motor" joint="knee"/>'))
