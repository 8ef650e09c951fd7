"""The generated body families (Centipede-N, CpCentipede-N, Snake-N): sizes, physics constants, the
reward and termination rules on hand-set states, batching, and clear errors for unsupported sizes."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from helpers import needs_batch

import mtnerve
from mtnerve import WalkerEnv
from mtnerve.bodies import UnknownBodyError, body_spec
from mtnerve.config import ConfigError, config_from_dict
from mtnerve.envs.batched import Batch
from mtnerve.envs.group import TaskEnvs
from mtnerve.walkers import unhealthy_check, unhealthy_rows


def make(name: str) -> WalkerEnv:
    return gym.make(mtnerve.env_id(name), disable_env_checker=True).unwrapped


@pytest.mark.parametrize("n", [4, 6, 8, 20])
def test_a_centipede_has_3n_minus_2_actuated_joints_and_6n_plus_7_observations(n):
    env = make(f"Centipede-{n}")
    m = env.morphology
    assert (m.root_kind, m.num_nodes("root"), m.num_nodes("joint"), m.act_dim) == ("free", 1, 3 * n - 2, 3 * n - 2)
    assert m.obs_dim == 11 + 2 * (3 * n - 2) == 6 * n + 7  # free root: z, quaternion, 6 velocities
    assert env.reset(seed=0)[0].shape == (6 * n + 7,)
    assert set(m.joint_stems) == {"ankle", "hip", "body_yaw", "body_pitch"}  # the roles: leg joints and body joints
    assert env.model.nbody == 1 + n // 2 + 2 * n  # world, torsos, a thigh and a foot per leg


@pytest.mark.parametrize("n", [3, 4, 6, 10])
def test_a_snake_has_n_minus_1_actuated_joints_and_2n_plus_2_observations(n):
    env = make(f"Snake-{n}")
    m = env.morphology
    assert (m.num_nodes("joint"), m.act_dim, m.obs_dim) == (n - 1, n - 1, 2 * n + 2)
    assert m.obs_layout[0].feature_names == (
        "rot_z",
        "vel_x",
        "vel_y",
        "angvel_z",
    )  # no position: translation invariant


@pytest.mark.parametrize("n", [8, 10])
def test_the_crippled_centipede_has_the_same_joints_and_four_fewer_actuators(n):
    whole, crippled = make(f"Centipede-{n}").morphology, make(f"CpCentipede-{n}").morphology
    assert [(x.name, x.type, x.parent) for x in whole.nodes] == [(x.name, x.type, x.parent) for x in crippled.nodes]
    assert crippled.obs_dim == whole.obs_dim and crippled.act_dim == whole.act_dim - 4
    driven = {crippled.nodes[k].name for k in crippled.action_nodes}
    passive = [x.name for x in crippled.nodes if x.type == "joint" and x.name not in driven]
    assert passive == ["right_hip_0", "right_ankle_0", "left_hip_0", "left_ankle_0"]  # the rear torso's legs


def test_the_physics_and_task_constants_are_the_originals():
    c, s = make("Centipede-6"), make("Snake-5")
    assert c.model.opt.integrator == s.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert c.model.opt.timestep == s.model.opt.timestep == 0.01
    assert (c.frame_skip, c.dt, s.frame_skip, s.dt) == (5, 0.05, 4, 0.04)
    deg = np.pi / 180
    ranges = {c.model.joint(j).name: c.model.jnt_range[j] / deg for j in range(1, c.model.njnt)}
    assert np.allclose(ranges["right_hip_1"], [-40, 40]) and np.allclose(ranges["left_ankle_2"], [30, 100])
    assert np.allclose(ranges["body_yaw_1"], [-20, 20]) and np.allclose(ranges["body_pitch_2"], [-10, 30])
    gears = {c.model.joint(c.model.actuator_trnid[a, 0]).name: c.model.actuator_gear[a, 0] for a in range(c.model.nu)}
    assert gears["body_yaw_1"] == gears["body_pitch_1"] == 100 and gears["left_hip_0"] == gears["right_ankle_2"] == 150
    assert (s.model.opt.viscosity, s.model.opt.density) == (0.1, 4000)
    assert s.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert np.allclose(s.model.jnt_range[3:] / deg, [-100, 100]) and (s.model.actuator_gear[:, 0] == 150).all()
    assert (c.ctrl_cost_weight, c.contact_cost_weight, c.alive_bonus) == (2 / 6, 2e-3 / 6, 1.0)
    assert (s.ctrl_cost_weight, s.contact_cost_weight, s.alive_bonus) == (3e-4 / 5, 0.0, 0.0)
    for env in (c, s):
        assert gym.make(mtnerve.env_id(env.morphology.name)).spec.max_episode_steps == 1000


def test_a_centipede_step_pays_the_front_torsos_velocity_alive_bonus_and_both_costs():
    env = make("Centipede-6")
    env.reset(seed=3)
    front = env.model.body("torso_2").id
    action = np.linspace(-0.9, 0.7, env.action_space.shape[0]).astype(np.float32)
    for _ in range(8):  # down onto the floor, where the contact forces are not zero
        x0 = env.data.xpos[front, 0]
        _, reward, terminated, _, info = env.step(action)
    x1 = env.data.xpos[front, 0]
    contact = np.square(np.clip(env.data.cfrc_ext, -1, 1)).sum()
    assert contact > 0  # the file's accelerometer makes mj_step compute cfrc_ext
    expected = (x1 - x0) / 0.05 + 1.0 - (2 / 6) * np.dot(action, action) - (2e-3 / 6) * contact
    assert not terminated and reward == pytest.approx(expected, rel=1e-6)
    assert info["reward_contact"] == pytest.approx(-(2e-3 / 6) * contact)


def _set(env: WalkerEnv, **joints: float) -> None:
    mujoco.mj_resetData(env.model, env.data)
    env.data.qpos[:] = env.model.qpos0
    for name, value in joints.items():
        if name == "z":
            env.data.qpos[2] = value
        else:
            env.data.qpos[env.model.jnt_qposadr[env.model.joint(name).id]] = value
    mujoco.mj_forward(env.model, env.data)


def test_a_centipede_ends_when_a_torso_leaves_its_height_band_or_the_chain_folds_sideways():
    env = make("Centipede-8")
    m = env.morphology
    check = unhealthy_check(env.termination, env.model, m.nodes[0].body_id, m.pitch_qpos)
    rows = unhealthy_rows(env.termination, env.model, m.nodes[0].body_id, m.pitch_qpos)
    cases = [
        ({}, False),  # the file's pose: every torso at 0.75
        ({"z": 0.36}, False), ({"z": 0.34}, True), ({"z": 1.14}, False), ({"z": 1.16}, True),
        ({"body_yaw_2": 0.8}, False),  # neighbours 0.5 sin(0.8) = 0.36 m apart sideways
        ({"body_yaw_2": 1.2}, True),  # 0.5 sin(1.2) = 0.47 m >= 0.45
        ({"z": 0.5, "body_pitch_1": 0.6}, True),  # the root in its band, but the chain bent 0.6 rad at torso 1:
    ]  # fmt: skip                              # torso 3 is 1.25 sin(0.6) = 0.71 m off 0.5, outside (0.35, 1.15)
    states = []
    for joints, ends in cases:
        _set(env, **joints)
        assert check(env.data) is ends, joints
        states.append((env.data.qpos.copy(), env.data.qvel.copy(), env.data.xpos.copy(), env.data.site_xpos.copy()))
    assert rows(*(np.stack(x) for x in zip(*states))).tolist() == [ends for _, ends in cases]


def test_a_snake_pays_the_heads_velocity_minus_its_control_cost_and_never_ends():
    env = make("Snake-4")
    env.reset(seed=0)
    action = np.array([0.5, -1.0, 0.25], dtype=np.float32)
    x0 = env.data.qpos[0]
    _, reward, terminated, _, info = env.step(action)
    assert reward == pytest.approx((env.data.qpos[0] - x0) / 0.04 - (3e-4 / 4) * np.dot(action, action), rel=1e-9)
    assert info["reward_alive"] == 0.0 and "reward_contact" not in info
    env.data.qpos[:] = [50.0, -20.0, 3.0, 1.7, -1.7, 0.0]  # anywhere, any pose: a swimmer cannot fall
    assert env.is_healthy()


@needs_batch
@pytest.mark.parametrize("name", ["Centipede-6", "CpCentipede-8", "Snake-4"])
def test_a_batch_of_family_envs_steps_exactly_as_the_envs_one_by_one(name):
    """The batch's front-torso x, contact cost, narrowed reset noise and chain termination give the
    single envs' numbers bit for bit, over episodes that end and restart."""
    fns = [lambda: gym.make(mtnerve.env_id(name), disable_env_checker=True, max_episode_steps=40)] * 3
    one, batch = TaskEnvs(fns, batched=False), TaskEnvs(fns, threads=2, batched=True)
    assert np.array_equal(one.reset(7), batch.reset(7))
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(90):
        actions = rng.uniform(-1, 1, (3, one.morphology.act_dim)).astype(np.float32)
        a, b = one.step(actions, 0), batch.step(actions, 0)
        for k in range(4):
            assert np.array_equal(a[k], b[k])
        assert a[4].keys() == b[4].keys() and all(np.array_equal(a[4][j], b[4][j]) for j in a[4])
        assert a[5] == b[5]
        ends += int(a[2].sum() + a[3].sum())
    assert ends > 0


@pytest.mark.parametrize("batched", [False, True] if Batch is not None else [False])
def test_a_saved_centipede_continues_its_episodes_exactly(batched):
    """The front torso's world x after a step is read from its last substep's start, not from the final
    state; the saved reading, not a recomputation, starts the first step after a resume."""
    fns = [lambda: gym.make(mtnerve.env_id("Centipede-6"), disable_env_checker=True, max_episode_steps=20)] * 2
    a = TaskEnvs(fns, batched=batched)
    a.reset(3)
    actions = np.random.default_rng(0).uniform(-1, 1, (50, 2, a.morphology.act_dim)).astype(np.float32)
    for t in range(25):
        a.step(actions[t], 0)
    b = TaskEnvs(fns, batched=batched)
    b.reset(99)
    b.load_state_dict(a.state_dict())
    for t in range(25, 50):  # the episodes end at step 40 and restart
        ra, rb = a.step(actions[t], 0), b.step(actions[t], 0)
        for k in range(4):
            assert np.array_equal(ra[k], rb[k]), (t, k)


def test_unsupported_sizes_are_refused_naming_them():
    for name, says in [("Centipede-7", "Centipede-7: .*even number of legs N >= 4.*N=7"),
                       ("CpCentipede-2", "CpCentipede-2: .*N=2"), ("Snake-2", "Snake-2: a Snake has N >= 3 segments")]:  # fmt: skip
        with pytest.raises(UnknownBodyError, match=says):
            body_spec(name)
        with pytest.raises(UnknownBodyError, match=says):
            gym.make(f"mtnerve/{name}-v0")
        with pytest.raises(ConfigError, match=f"env.walkers\\[0\\]: {says}"):
            config_from_dict({"env": {"walkers": [name]}})
    with pytest.raises(ValueError, match="unknown walker 'Centipede'"):
        WalkerEnv("Centipede")
    assert (
        mtnerve.env_id("Snake-80") == "mtnerve/Snake-80-v0" and "mtnerve/Snake-80-v0" in gym.registry
    )  # beyond the ids registered at import


def test_a_config_names_family_bodies_like_walkers():
    from mtnerve.envs.group import task_morphologies

    cfg = config_from_dict({"env": {"walkers": ["Hopper", "Centipede-6", "Snake-3"]}})
    assert cfg.env.task_names() == ["Hopper", "Centipede-6", "Snake-3"]
    assert [(m.name, m.act_dim) for m in task_morphologies(cfg.env)] == [
        ("Hopper", 3),
        ("Centipede-6", 16),
        ("Snake-3", 2),
    ]


def test_a_passive_joint_declaration_must_name_unactuated_joints_below_the_root(tmp_path):
    from mtnerve.morphology import Morphology, MorphologyError

    good = tmp_path / "body.xml"
    good.write_text(Path(make("CpCentipede-8").morphology.source).read_text())
    assert Morphology.from_xml(good).act_dim == 18
    for names, says in [("right_hip_0 no_such", "names joint 'no_such', which the model does not have"),
                        ("right_hip_0 left_hip_3", "names joint 'left_hip_3', which is actuated")]:  # fmt: skip
        bad = tmp_path / "bad.xml"
        bad.write_text(good.read_text().replace("right_hip_0 right_ankle_0", names))
        with pytest.raises(MorphologyError, match=f"bad.xml: mtnerve_passive_joints {says}"):
            Morphology.from_xml(bad)
