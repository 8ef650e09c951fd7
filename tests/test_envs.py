"""The gymnasium environments: registration, rewards from their terms, terminations, model scaling."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from helpers import needs_batch

import mtnerve
from mtnerve import WALKER_SPECS, WALKERS, MorphologyError, WalkerEnv

GYM_ASSETS = Path(gym.__file__).parent / "envs" / "mujoco" / "assets"
OBS = {"HalfHumanoid": 17, "Hopper": 11, "Horse": 19, "Ostrich": 21, "Wolf": 29}
JOINTS = {"HalfHumanoid": 6, "Hopper": 3, "Horse": 7, "Ostrich": 8, "Wolf": 12}


def test_walkers_lists_the_five_names_and_ids_are_registered():
    assert set(mtnerve.WALKERS) == set(OBS)
    for w in WALKERS:
        assert f"mtnerve/Walker-{w}-v0" in gym.registry
    assert "mtnerve/Walker-v0" in gym.registry


@pytest.mark.parametrize("walker", WALKERS)
def test_thousand_random_steps(walker):
    env = gym.make(f"mtnerve/Walker-{walker}-v0")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (OBS[walker],) and env.observation_space.contains(obs)
    morph = env.unwrapped.morphology
    assert morph.num_nodes("root") == 1 and morph.num_nodes("joint") == JOINTS[walker]
    env.action_space.seed(0)
    episodes = 0
    for _ in range(1000):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert np.isfinite(obs).all() and np.isfinite(reward)
        assert np.all(np.abs(obs[morph.obs_is_vel]) <= 10.0)
        if terminated or truncated:
            episodes += 1
            obs, _ = env.reset()
    env.close()


@pytest.mark.parametrize("walker", WALKERS)
def test_gymnasium_check_env_passes(walker):
    check_env(gym.make(f"mtnerve/Walker-{walker}-v0").unwrapped, skip_render_check=True)


@pytest.mark.parametrize("walker", WALKERS)
def test_reward_of_a_scripted_step_equals_the_formula(walker):
    env = WalkerEnv(walker)
    env.reset(seed=1)
    action = np.linspace(-0.8, 0.9, env.action_space.shape[0]).astype(np.float32)
    x0 = env.data.qpos[0]
    _, reward, terminated, _, info = env.step(action)
    x1 = env.data.qpos[0]  # rootx is the first joint of every walker
    c = WALKER_SPECS[walker].ctrl_cost
    assert info["reward_forward"] == pytest.approx((x1 - x0) / 0.008)
    assert info["reward_ctrl"] == pytest.approx(-c * float(np.sum(action.astype(np.float64) ** 2)))
    assert info["reward_alive"] == (0.0 if terminated else 1.0)
    assert reward == pytest.approx(info["reward_forward"] + info["reward_alive"] + info["reward_ctrl"])


@pytest.mark.parametrize("walker", WALKERS)
def test_a_standing_body_under_zero_action_does_not_terminate_at_first(walker):
    env = WalkerEnv(walker)
    env.reset(seed=0)
    for step in range(20):
        _, _, terminated, _, _ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        assert not terminated, f"{walker} terminated at step {step} while standing"


@pytest.mark.parametrize("walker", WALKERS)
def test_a_body_dropped_on_its_back_terminates(walker):
    env = WalkerEnv(walker)
    env.reset(seed=0)
    qpos = env.init_qpos.copy()
    qpos[env.morphology.pitch_qpos] = -1.6  # tipped over backwards
    qvel = np.zeros(env.model.nv)
    env.data.qpos[:], env.data.qvel[:] = qpos, qvel
    mujoco.mj_forward(env.model, env.data)
    terminated = False
    for _ in range(200):
        _, _, terminated, _, _ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        if terminated:
            break
    assert terminated


@pytest.mark.parametrize("walker", WALKERS)
def test_mass_and_strength_scale_edit_the_model(walker):
    base = WalkerEnv(walker)
    heavy = WalkerEnv(walker, mass_scale=1.5, strength_scale=0.5)
    assert heavy.total_mass() == pytest.approx(1.5 * base.total_mass())
    np.testing.assert_allclose(heavy.model.body_inertia, 1.5 * base.model.body_inertia)
    np.testing.assert_allclose(heavy.model.actuator_gear[:, 0], 0.5 * base.model.actuator_gear[:, 0])
    # The scaled model really moves differently under the same actions.
    final = []
    for env in (base, heavy):
        env.reset(seed=3)
        for _ in range(10):
            obs, *_ = env.step(np.full(env.action_space.shape, 0.5, dtype=np.float32))
        final.append(obs)
    assert not np.allclose(final[0], final[1])


def test_mass_bodies_scale_those_bodies_alone():
    """The study's Horse perturbation: the torso's mass and inertia times the factor, the legs unchanged."""
    base = WalkerEnv("Horse")
    heavy = WalkerEnv("Horse", mass_scale=1.6, mass_bodies=["torso"])
    torso = base.model.body("torso").id
    others = [i for i in range(base.model.nbody) if i != torso]
    assert heavy.model.body_mass[torso] == pytest.approx(1.6 * base.model.body_mass[torso])
    np.testing.assert_allclose(heavy.model.body_inertia[torso], 1.6 * base.model.body_inertia[torso])
    np.testing.assert_array_equal(heavy.model.body_mass[others], base.model.body_mass[others])
    assert heavy.total_mass() - base.total_mass() == pytest.approx(0.6 * base.model.body_mass[torso])
    with pytest.raises(ValueError, match=r"Horse has no body \['head'\]; its bodies are \['torso'"):
        WalkerEnv("Horse", mass_scale=1.2, mass_bodies=["head"])
    with pytest.raises(ValueError, match="mass_bodies is empty"):
        WalkerEnv("Horse", mass_bodies=[])
    with pytest.raises(ValueError, match="must be a list of body names"):
        WalkerEnv("Horse", mass_bodies="torso")


def test_bad_scales_and_walkers_are_refused():
    for bad in (0.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="mass_scale and strength_scale must be positive and finite"):
            WalkerEnv("Hopper", mass_scale=bad)
    with pytest.raises(ValueError, match="unknown walker 'Snake'"):
        WalkerEnv("Snake")
    with pytest.raises(ValueError, match="walker= .* or xml_file="):
        WalkerEnv()


@pytest.mark.parametrize("file", ["hopper.xml", "walker2d_v5.xml", "half_cheetah.xml", "ant.xml"])
def test_generic_env_drives_foreign_mjcf_files(file):
    env = gym.make("mtnerve/Walker-v0", xml_file=str(GYM_ASSETS / file))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (env.unwrapped.morphology.obs_dim,)
    for _ in range(50):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert np.isfinite(obs).all()
    check_env(env.unwrapped, skip_render_check=True)


def test_generic_env_on_an_unsupported_file_names_it():
    with pytest.raises(MorphologyError, match="reacher.xml"):
        gym.make("mtnerve/Walker-v0", xml_file=str(GYM_ASSETS / "reacher.xml"))


# ---------------------------------------------------------------------- one body written several ways
HOPPER_VARIANTS = {
    # Joint refs: qpos counts from ref, so the file's pose is qpos = ref (the thigh's range moves with it).
    "refs": [('name="rootz" type="slide"', 'name="rootz" ref="0.4" type="slide"'),
             ('name="rooty" type="hinge"', 'name="rooty" ref="10" type="hinge"'),
             ('<joint name="thigh" range="-150 0"/>', '<joint name="thigh" ref="-20" range="-170 -20"/>')],
    # Root axes along -x, -z, -y: the same motions with the signs of qpos and qvel flipped.
    "flipped axes": [('axis="1 0 0" limited="false"', 'axis="-1 0 0" limited="false"'),
                     ('axis="0 0 1" limited="false"', 'axis="0 0 -1" limited="false"'),
                     ('type="hinge" axis="0 1 0" limited="false"', 'type="hinge" axis="0 -1 0" limited="false"')],
    # The torso on a welded mount; a free ball and a pendulum on a ball joint (no contacts) elsewhere in the scene.
    "mount and ball": [('<body name="torso" pos="0 0 1.215">', '<body name="mount"><body name="torso" pos="0 0 1.215">'),
                       ("</body>\n  </worldbody>", "</body></body>\n    <body name=\"ball\" pos=\"0 3 1\"><freejoint/>"
                        "<geom type=\"sphere\" size=\"0.1\" contype=\"0\" conaffinity=\"0\"/></body>\n"
                        "    <body name=\"pendulum\" pos=\"0 -3 1\"><joint type=\"ball\"/>"
                        "<geom type=\"capsule\" fromto=\"0 0 0 0 0 -0.3\" size=\"0.05\" contype=\"0\" conaffinity=\"0\"/></body>\n"
                        "  </worldbody>")],
}  # fmt: skip


def _hopper_file(tmp_path: Path, name: str, edits: list[tuple[str, str]]) -> Path:
    text = Path(WALKER_SPECS["Hopper"].xml_path).read_text()
    for old, new in edits:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = tmp_path / f"{name.replace(' ', '_')}.xml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("variant", HOPPER_VARIANTS)
def test_a_body_reads_the_same_however_its_file_writes_it(tmp_path, variant):
    """Joint refs, root axes that point the other way, a welded mount and another object in the
    scene change qpos, not the body: its graph, observations (the height counts from the file's
    pose, the root's axes are the world's), rewards and distances stay those of the plain file.
    The variant's WalkerBatch observes the same as its env."""
    plain = _hopper_file(tmp_path, "plain", [])
    other = _hopper_file(tmp_path, variant, HOPPER_VARIANTS[variant])
    envs = [gym.make("mtnerve/Walker-v0", xml_file=str(f), reset_noise=0.0) for f in (plain, other)]
    morphs = [e.unwrapped.morphology for e in envs]
    assert [n.name for n in morphs[0].nodes] == [n.name for n in morphs[1].nodes]
    assert morphs[0].obs_layout == morphs[1].obs_layout
    obs = [e.reset(seed=0)[0] for e in envs]
    np.testing.assert_allclose(obs[1], obs[0], atol=1e-9)
    rng = np.random.default_rng(0)
    for _ in range(40):
        action = rng.uniform(-1, 1, 3)
        (o0, r0, _, _, i0), (o1, r1, _, _, i1) = (e.step(action) for e in envs)
        np.testing.assert_allclose(o1, o0, atol=1e-4)
        assert r1 == pytest.approx(r0, abs=1e-4) and i1["distance"] == pytest.approx(i0["distance"], abs=1e-6)
    assert abs(i0["distance"]) > 1e-3  # it moved, so the sign of x was tested
    from mtnerve.envs.batched import Batch, WalkerBatch

    if Batch is not None:
        single = gym.make("mtnerve/Walker-v0", xml_file=str(other), reset_noise=0.0, disable_env_checker=True)
        batch = WalkerBatch(
            [gym.make("mtnerve/Walker-v0", xml_file=str(other), reset_noise=0.0, disable_env_checker=True)]
        )
        assert np.array_equal(batch.reset(seeds=[0])[0], single.reset(seed=0)[0])
        for _ in range(10):
            action = rng.uniform(-1, 1, 3)
            o, r, *_ = single.step(action)
            bo, br, *_, bd = batch.step(action[None])
            assert np.array_equal(bo[0], o) and br[0] == r


def test_same_seed_same_episode():
    def run(seed):
        env = WalkerEnv("Hopper")
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(20):
            out.append(env.step(np.full(3, 0.3, dtype=np.float32))[0])
        return np.stack(out)

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_rgb_array_render_gives_an_image():
    env = WalkerEnv("Hopper", render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    frame = env.render()
    env.close()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0


@pytest.mark.parametrize("walker", ["Hopper", "Wolf"])
def test_saved_state_continues_the_episode_and_the_next_reset_exactly(walker):
    """``get_state`` mid-episode, ``set_state`` on a fresh env of the same body: the same actions give
    the same observations, rewards and ends, and the reset after a fall draws the same noise."""
    rng = np.random.default_rng(0)
    a, b = gym.make(mtnerve.env_id(walker)).unwrapped, gym.make(mtnerve.env_id(walker)).unwrapped
    a.reset(seed=5)
    for _ in range(40):
        a.step(rng.uniform(-1, 1, a.action_space.shape))
    b.reset(seed=99)
    b.set_state(a.get_state())
    actions = rng.uniform(-1, 1, (300, *a.action_space.shape))
    ended = 0
    for act in actions:
        out_a, out_b = a.step(act), b.step(act)
        np.testing.assert_array_equal(out_a[0], out_b[0])
        assert out_a[1:3] == out_b[1:3]
        if out_a[2]:
            ended += 1
            np.testing.assert_array_equal(a.reset()[0], b.reset()[0])
    assert walker == "Wolf" or ended > 0  # the Hopper falls (and resets) under random actions


def test_a_saved_state_of_another_body_is_refused():
    hopper, wolf = WalkerEnv("Hopper"), WalkerEnv("Wolf")
    hopper.reset(seed=0), wolf.reset(seed=0)
    with pytest.raises(ValueError, match="physics state"):
        wolf.set_state(hopper.get_state())


def test_a_pitch_rule_counts_from_the_files_pose(tmp_path):
    """A root hinge with ``ref="10"`` (degrees) starts at qpos 0.17 rad: a pitch bound of 0.05 rad must
    end its episodes where the plain file's end, in the env and in a WalkerBatch, not at the first step."""
    from mtnerve.envs.batched import Batch, WalkerBatch

    rule = {"max_abs_pitch": 0.05}
    plain = _hopper_file(tmp_path, "plain", [])
    refs = _hopper_file(tmp_path, "refs", HOPPER_VARIANTS["refs"])
    make = lambda f: gym.make(
        "mtnerve/Walker-v0", xml_file=str(f), reset_noise=0.0, termination=rule, disable_env_checker=True
    )  # noqa: E731
    envs = [make(plain), make(refs)]
    for e in envs:
        e.reset(seed=0)
    ends = []
    for e in envs:
        rng = np.random.default_rng(3)
        for t in range(200):
            if e.step(rng.uniform(-1, 1, 3))[2]:
                ends.append(t)
                break
    assert len(ends) == 2 and ends[0] == ends[1] > 0
    if Batch is not None:
        batch = WalkerBatch([make(refs)])
        batch.reset(seeds=[0])
        rng = np.random.default_rng(3)
        terminated = [batch.step(rng.uniform(-1, 1, (1, 3)))[2][0] for _ in range(ends[0] + 1)]
        assert terminated == [False] * ends[0] + [True]


# ---------------------------------------------------------------------- many envs of one body as one MuJoCo Batch
def _task_envs(walker, batched, threads=1, n=3, limit=23, **kwargs):
    from mtnerve.envs.group import TaskEnvs

    make = lambda: gym.make(mtnerve.env_id(walker), max_episode_steps=limit, disable_env_checker=True, **kwargs)
    return TaskEnvs([make] * n, threads=threads, batched=batched)


def _same_step(a, b):
    for k in range(4):  # obs, reward, terminated, truncated
        assert np.array_equal(a[k], b[k])
    assert a[4].keys() == b[4].keys() and all(np.array_equal(a[4][j], b[4][j]) for j in a[4])
    assert a[5] == b[5]  # the finished episodes: task, return, length, distance


@needs_batch
@pytest.mark.parametrize("walker", WALKERS)
def test_a_batch_of_envs_steps_exactly_as_the_envs_one_by_one(walker):
    """One WalkerBatch on 2 MuJoCo threads against the same envs stepped one at a time: the same
    observations, rewards, terminations, time-limit truncations, resets, episodes and saved states,
    bit for bit, over episodes that end both ways."""
    one, batch = _task_envs(walker, False), _task_envs(walker, True, threads=2)
    assert one.batch is None and batch.batch is not None
    assert np.array_equal(one.reset(5), batch.reset(5))
    rng = np.random.default_rng(1)
    ends = np.zeros(2, dtype=int)
    for _ in range(120):
        actions = rng.uniform(-1.5, 1.5, (3, one.morphology.act_dim)).astype(np.float32)  # some outside the box
        a, b = one.step(actions, 0), batch.step(actions, 0)
        _same_step(a, b)
        ends += [a[2].sum(), a[3].sum()]
    assert ends[1] > 0  # truncations (and terminations for the bodies that fall: checked over all bodies below)
    for x, y in zip(one.state_dict()["envs"], batch.state_dict()["envs"]):
        assert torch_equal(x["physics"], y["physics"]) and x["rng"] == y["rng"]
        assert (x["x_start"], x["elapsed"]) == (y["x_start"], y["elapsed"])


@needs_batch
def test_batched_envs_terminate_as_the_envs_do():
    """Random actions topple HalfHumanoid and Hopper within 120 steps: the batch's vectorized
    termination test fires at the same steps as each env's own."""
    for walker in ("HalfHumanoid", "Hopper"):
        one, batch = _task_envs(walker, False, limit=None), _task_envs(walker, True, threads=2, limit=None)
        one.reset(0), batch.reset(0)
        rng = np.random.default_rng(2)
        terminations = 0
        for _ in range(120):
            actions = rng.uniform(-1, 1, (3, one.morphology.act_dim)).astype(np.float32)
            a, b = one.step(actions, 0), batch.step(actions, 0)
            _same_step(a, b)
            terminations += a[2].sum()
        assert terminations > 0


@needs_batch
def test_a_saved_batch_state_resumes_in_either_kind_of_task_envs():
    """A state saved from a batch loads into the one-by-one envs and into a fresh batch, and all
    three continue identically: checkpoints do not depend on how the envs were stepped."""
    src = _task_envs("Wolf", True, limit=9)
    src.reset(3)
    rng = np.random.default_rng(4)
    for _ in range(13):
        src.step(rng.uniform(-1, 1, (3, src.morphology.act_dim)).astype(np.float32), 0)
    state = src.state_dict()
    others = [_task_envs("Wolf", False, limit=9), _task_envs("Wolf", True, limit=9)]
    for other in others:
        other.reset(99)  # a different state, overwritten by the load
        other.load_state_dict(state)
    for _ in range(20):
        actions = rng.uniform(-1, 1, (3, src.morphology.act_dim)).astype(np.float32)
        ref = src.step(actions, 0)
        for other in others:
            _same_step(ref, other.step(actions, 0))


@needs_batch
def test_a_batch_runs_each_env_on_its_own_model():
    """Envs built with mass and strength scales step on their edited models in the batch."""
    one = _task_envs("Horse", False, mass_scale=1.3, strength_scale=0.7)
    batch = _task_envs("Horse", True, mass_scale=1.3, strength_scale=0.7)
    plain = _task_envs("Horse", True)
    one.reset(0), batch.reset(0), plain.reset(0)
    actions = np.full((3, one.morphology.act_dim), 0.8, dtype=np.float32)
    for _ in range(10):
        a, b, c = one.step(actions, 0), batch.step(actions, 0), plain.step(actions, 0)
        _same_step(a, b)
    assert not np.array_equal(a[0], c[0])


@needs_batch
def test_envs_that_cannot_batch_are_stepped_one_by_one_or_refused():
    from mtnerve.envs.batched import WalkerBatch
    from mtnerve.envs.group import TaskEnvs

    wrapped = lambda: gym.wrappers.ClipReward(gym.make(mtnerve.env_id("Hopper"), disable_env_checker=True), -1, 1)
    assert TaskEnvs([wrapped] * 2).batch is None  # automatic: falls back
    with pytest.raises(ValueError, match="env 0 cannot run in a WalkerBatch: its wrapper ClipReward"):
        TaskEnvs([wrapped] * 2, batched=True)
    mixed = [gym.make(mtnerve.env_id("Hopper")), gym.make(mtnerve.env_id("Wolf"))]
    with pytest.raises(ValueError, match="env 1 is not the same task as env 0"):
        WalkerBatch(mixed)
    with pytest.raises(ValueError, match="different time limits"):
        WalkerBatch([gym.make(mtnerve.env_id("Hopper"), max_episode_steps=5), gym.make(mtnerve.env_id("Hopper"))])
    batch = WalkerBatch([gym.make(mtnerve.env_id("Hopper"))] * 1)
    batch.reset([0])
    with pytest.raises(ValueError, match=r"actions have shape \(1, 2\), expected \(1, 3\)"):
        batch.step(np.zeros((1, 2)))


def torch_equal(a, b):
    import torch

    return torch.equal(a, b)


@pytest.mark.parametrize("walker", WALKERS)
def test_the_batched_termination_test_agrees_with_the_single_env_one(walker):
    """unhealthy_rows (the batch's) and unhealthy_check (one env's) on the same 300 states: perturbed
    poses and velocities around qpos0 at three scales, the second coordinate shifted down or up, some
    holding NaN and some a joint angle beyond Hopper's state bound: both verdicts occur, and the two
    tests give the same one for every state."""
    from mtnerve.walkers import unhealthy_check, unhealthy_rows

    env = gym.make(mtnerve.env_id(walker)).unwrapped
    m, d = env.model, env.data
    root, pitch = env.morphology.nodes[0].body_id, env.morphology.pitch_qpos
    rows = unhealthy_rows(env.termination, m, root, pitch)
    one = unhealthy_check(env.termination, m, root, pitch)
    rng = np.random.default_rng(0)
    states, expected = [], []
    for i in range(300):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = m.qpos0 + rng.normal(0, [0.05, 0.3, 1.0][i % 3], m.nq)
        d.qpos[1] += rng.choice([0.0, -1.5, 1.0])
        d.qvel[:] = rng.normal(0, [1.0, 10.0, 200.0][i % 3], m.nv)
        if i % 17 == 0:
            d.qvel[i % m.nv] = np.nan
        if i % 23 == 0:  # a joint far out: Hopper's bound on |qpos[2:]| must trip, not only its qvel bound
            d.qpos[3 + i % (m.nq - 3)] = 150.0
        mujoco.mj_forward(m, d)
        states.append((d.qpos.copy(), d.qvel.copy(), d.xpos.copy(), d.site_xpos.copy()))
        expected.append(one(d))
    got = rows(*(np.stack(parts) for parts in zip(*states)))
    assert got.tolist() == expected
    assert 0 < sum(expected) < len(expected)
