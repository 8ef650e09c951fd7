"""The scenes' look (sky, checkered floor, lights) is visual alone: the physics and the graphs stay.

How this is checked without git at run time: each body's MJCF file is compared with the same file
stripped of every visual element (``strip_visual``: the ``<visual>``, ``<texture>``, ``<material>``
and ``<light>`` elements, wherever they sit, and every ``material=`` attribute; MuJoCo's skybox is a
``<texture type="skybox">``). Both are compiled, and

- every array of the two ``MjModel``s is identical except MuJoCo's rendering arrays (textures,
  materials, lights, geom colours and material ids) and the name buffer (which holds those elements'
  names), and ``opt`` and ``stat`` are identical field by field;
- the same initial state and the same 200 control steps of random actions give bit-identical
  ``qpos`` / ``qvel`` / ``qacc`` at every step;
- ``Morphology.from_xml`` gives the same ``describe()`` but for ``source`` (with and without body
  nodes), with the node counts pinned below.

So whatever the look adds can change nothing a rollout or a policy sees. What this cannot see is a
physical edit made in the same change as the look: the stripped file would carry it too. The pinned
node counts guard the graphs against that; the scene change itself was checked once, with these
helpers, against the walker files and the body generators as they stood at commit ``a02311f`` (the
last before the look): every non-rendering array, the rollouts and the descriptions were identical.
The walker files include no other files (asserted below), so the stripped text compiles from a string.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

import mtnerve
from mtnerve.bodies import family_spec
from mtnerve.morphology import Morphology

VISUAL_TAGS = frozenset({"visual", "texture", "material", "light"})
# Model arrays (and sizes) that only rendering reads, or that index the name buffer.
RENDERING_PREFIXES = ("tex_", "mat_", "light_", "name_", "names")
RENDERING_FIELDS = frozenset({"geom_matid", "geom_rgba", "ntex", "ntexdata", "nmat", "nlight", "nnames",
                              "nnames_map", "nbuffer", "signature"})  # fmt: skip
# (joint nodes, body nodes) of each body's graph, as before the scene was given its look.
NODES = {"HalfHumanoid": (6, 6), "Hopper": (3, 3), "Horse": (7, 7), "Ostrich": (8, 8), "Wolf": (12, 12),
         "Centipede-4": (10, 9), "CpCentipede-6": (16, 14), "Snake-3": (2, 2)}  # fmt: skip
WALKERS = sorted(mtnerve.WALKER_SPECS)
FAMILY = ["Centipede-4", "CpCentipede-6", "Snake-3"]
STEPS = 200


def strip_visual(text: str) -> str:
    """``text`` without its visual elements and ``material=`` attributes (see the module docstring)."""
    root = ET.fromstring(text)
    for parent in root.iter():
        for child in list(parent):
            if child.tag in VISUAL_TAGS:
                parent.remove(child)
        parent.attrib.pop("material", None)
    return ET.tostring(root, encoding="unicode")


def physics_fields(model: mujoco.MjModel) -> dict:
    """Every array and size of ``model`` but the rendering ones, and the fields of ``opt`` and ``stat``."""
    out = {}
    for name in dir(model):
        if name.startswith("_") or name.startswith(RENDERING_PREFIXES) or name in RENDERING_FIELDS:
            continue
        value = getattr(model, name)
        if isinstance(value, (np.ndarray, int, float)):
            out[name] = np.asarray(value)
    for struct in ("opt", "stat"):
        obj = getattr(model, struct)
        for name in dir(obj):
            value = getattr(obj, name)
            if not name.startswith("_") and isinstance(value, (np.ndarray, int, float)):
                out[f"{struct}.{name}"] = np.asarray(value)
    return out


def rollout(model: mujoco.MjModel, frame_skip: int, steps: int = STEPS) -> dict[str, np.ndarray]:
    """``qpos``/``qvel``/``qacc`` after each of ``steps`` control steps of seeded uniform actions from a
    seeded perturbation of the initial pose."""
    rng = np.random.default_rng(0)
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0 + rng.uniform(-0.05, 0.05, model.nq)
    data.qvel[:] = rng.uniform(-0.05, 0.05, model.nv)
    out = {"qpos": [], "qvel": [], "qacc": []}
    for _ in range(steps):
        data.ctrl[:] = rng.uniform(-1.0, 1.0, model.nu)
        mujoco.mj_step(model, data, nstep=frame_skip)
        for key in out:
            out[key].append(getattr(data, key).copy())
    return {key: np.stack(rows) for key, rows in out.items()}


def _body(name: str) -> tuple[str, int]:
    """The MJCF text of a walker or a family body, and its frame skip."""
    if name in mtnerve.WALKER_SPECS:
        spec = mtnerve.WALKER_SPECS[name]
        return spec.xml_path.read_text(), spec.frame_skip
    spec = family_spec(name)
    return spec.xml_text, spec.frame_skip


def _both(name: str) -> tuple[mujoco.MjModel, mujoco.MjModel]:
    text, _ = _body(name)
    return mujoco.MjModel.from_xml_string(text), mujoco.MjModel.from_xml_string(strip_visual(text))


@pytest.mark.parametrize("name", WALKERS)
def test_the_walker_files_include_no_other_file(name):
    root = ET.fromstring(_body(name)[0])
    assert not root.findall(".//include") and not [e for e in root.iter() if "file" in e.attrib]


@pytest.mark.parametrize("name", WALKERS + FAMILY)
def test_the_scene_has_a_sky_a_checkered_floor_and_a_light_that_follows_the_body(name):
    model, stripped = _both(name)
    types = list(model.tex_type)
    assert mujoco.mjtTexture.mjTEXTURE_SKYBOX in types
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    material = model.geom_matid[floor]
    assert material >= 0
    texture = model.mat_texid[material, mujoco.mjtTextureRole.mjTEXROLE_RGB]
    assert model.tex_type[texture] == mujoco.mjtTexture.mjTEXTURE_2D
    root = 1  # the first body under the world: the torso, the rear torso, the head
    assert mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM in [model.light_mode[i] for i in range(model.nlight)
                                                      if model.light_bodyid[i] == root]  # fmt: skip
    assert stripped.nlight == stripped.ntex == stripped.nmat == 0  # the strip took all of it


@pytest.mark.parametrize("name", WALKERS + FAMILY)
def test_the_look_leaves_every_physics_array_as_it_is(name):
    model, stripped = _both(name)
    ours, theirs = physics_fields(model), physics_fields(stripped)
    assert ours.keys() == theirs.keys()
    assert {"body_mass", "geom_size", "geom_friction", "dof_damping", "actuator_gear", "opt.timestep"} <= ours.keys()
    differ = [k for k in ours if ours[k].shape != theirs[k].shape or not np.array_equal(ours[k], theirs[k])]
    assert differ == []


@pytest.mark.parametrize("name", WALKERS + FAMILY)
def test_a_rollout_is_bit_identical_with_and_without_the_look(name):
    model, stripped = _both(name)
    frame_skip = _body(name)[1]
    ours, theirs = rollout(model, frame_skip), rollout(stripped, frame_skip)
    for key in ours:
        assert np.array_equal(ours[key], theirs[key]), key
    assert np.abs(ours["qpos"][-1] - ours["qpos"][0]).max() > 0.01  # the body did move


@pytest.mark.parametrize("name", WALKERS + FAMILY)
def test_the_graph_is_the_same_with_and_without_the_look(name, tmp_path):
    text, _ = _body(name)
    stem = name if name not in mtnerve.WALKER_SPECS else f"Walker-{name}"
    (tmp_path / "new").mkdir()
    (tmp_path / "stripped").mkdir()
    new, bare = tmp_path / "new" / f"{stem}.xml", tmp_path / "stripped" / f"{stem}.xml"
    new.write_text(text)
    bare.write_text(strip_visual(text))
    for body_nodes in (False, True):
        ours = Morphology.from_xml(new, body_nodes=body_nodes)
        theirs = Morphology.from_xml(bare, body_nodes=body_nodes)
        assert {**ours.describe(), "source": None} == {**theirs.describe(), "source": None}
    assert (ours.num_nodes("joint"), ours.num_nodes("body")) == NODES[name]


def test_a_render_shows_a_sky_above_a_floor_of_two_shades():
    env = mtnerve.WalkerEnv("Wolf", render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    frame = env.render().astype(int)
    env.close()
    assert frame[0].mean() > 40  # the sky at the top is not black
    floor = frame[-8:].reshape(-1, 3).sum(axis=1)
    assert floor.max() - floor.min() > 60  # the floor near the camera shows its checkers
