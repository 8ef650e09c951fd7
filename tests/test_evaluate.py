"""`mtnerve eval`: reproducible episodes on walkers and foreign MJCF bodies, and clear errors."""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import gymnasium
import gymnasium as gym
import pytest
from helpers import one_env_config, write_hostile_checkpoint

import mtnerve  # noqa: F401
from mtnerve import cli
from mtnerve.evaluate import EvalError, add_eval_arguments, evaluate, make_eval_env, run_eval
from mtnerve.inference import load_policy
from mtnerve.train import train

REPO = Path(__file__).resolve().parent.parent
ASSETS = Path(gymnasium.__file__).parent / "envs/mujoco/assets"


def tiny_config(kind: str):
    return one_env_config(kind, walkers=("Hopper", "HalfHumanoid"), total_steps=64, seed=2)


@pytest.fixture(scope="module")
def nervenet_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("nervenet")
    train(tiny_config("nervenet"), run)
    return run


@pytest.fixture(scope="module")
def mlp_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("mlp")
    train(tiny_config("mlp"), run)
    return run


def eval_args(*argv: str) -> argparse.Namespace:
    return add_eval_arguments(argparse.ArgumentParser()).parse_args(list(argv))


def run_json(capsys, *argv: str) -> dict:
    assert run_eval(eval_args(*argv, "--json")) == 0
    return json.loads(capsys.readouterr().out)


def test_eval_reproduces_the_return_of_the_same_episodes_run_by_hand(nervenet_run, capsys):
    got = run_json(capsys, "--checkpoint", str(nervenet_run), "--env", "mtnerve/Walker-Hopper-v0",
                   "--episodes", "3", "--seed", "11")  # fmt: skip
    policy = load_policy(nervenet_run)
    env = gym.make("mtnerve/Walker-Hopper-v0")
    returns, lengths = [], []
    for i in range(3):
        obs, _ = env.reset(seed=11 + i)
        total, n, done = 0.0, 0, False
        while not done:
            obs, r, term, trunc, info = env.step(policy.act(obs, env.unwrapped.morphology, deterministic=True))
            total, n, done = total + r, n + 1, term or trunc
        returns.append(total), lengths.append(n)
    assert got["returns"] == pytest.approx(returns, rel=1e-9)
    assert got["lengths"] == lengths
    assert got["mean_return"] == pytest.approx(sum(returns) / 3)
    assert got["seeds"] == [11, 12, 13] and got["deterministic"] is True


def test_eval_prints_mean_and_std_of_return_length_and_distance(nervenet_run, capsys):
    assert (
        run_eval(eval_args("--checkpoint", str(nervenet_run), "--env", "mtnerve/Walker-Hopper-v0", "--episodes", "2"))
        == 0
    )
    out = capsys.readouterr().out
    for word in ("return:", "length:", "distance:", "±", "deterministic", "model nervenet"):
        assert word in out


def test_stochastic_eval_is_reproducible_and_differs_from_deterministic(nervenet_run):
    kw = dict(episodes=2, seed=0, max_steps=40)
    a = evaluate(nervenet_run, "mtnerve/Walker-HalfHumanoid-v0", deterministic=False, **kw)
    b = evaluate(nervenet_run, "mtnerve/Walker-HalfHumanoid-v0", deterministic=False, **kw)
    d = evaluate(nervenet_run, "mtnerve/Walker-HalfHumanoid-v0", **kw)
    assert a.returns == b.returns and a.returns != d.returns


def test_mass_and_strength_scales_reach_the_environment(nervenet_run):
    policy = load_policy(nervenet_run)
    base = make_eval_env(policy, "mtnerve/Walker-Hopper-v0")
    env = make_eval_env(policy, "mtnerve/Walker-Hopper-v0", mass_scale=0.8, strength_scale=1.5)
    assert env.unwrapped.total_mass() == pytest.approx(0.8 * base.unwrapped.total_mass())
    assert env.unwrapped.model.actuator_gear[:, 0] == pytest.approx(1.5 * base.unwrapped.model.actuator_gear[:, 0])
    torso = make_eval_env(policy, "mtnerve/Walker-Hopper-v0", mass_scale=2.0, mass_bodies=["torso"]).unwrapped
    added = torso.total_mass() - base.unwrapped.total_mass()
    assert added == pytest.approx(base.unwrapped.model.body("torso").mass[0])


def test_eval_says_which_bodies_a_mass_scale_changed(nervenet_run, capsys):
    args = ["--checkpoint", str(nervenet_run), "--env", "mtnerve/Walker-Hopper-v0", "--episodes", "1"]
    assert run_eval(eval_args(*args, "--max-steps", "5", "--mass-scale", "1.5", "--mass-bodies", "torso")) == 0
    assert "(mass x1.5 on torso, strength x1)" in capsys.readouterr().out


@pytest.mark.parametrize("xml", ["half_cheetah.xml", "walker2d_v5.xml"])
def test_nervenet_drives_mjcf_bodies_nobody_in_this_project_wrote(nervenet_run, capsys, xml):
    got = run_json(capsys, "--checkpoint", str(nervenet_run), "--xml", str(ASSETS / xml), "--episodes", "2",
                   "--max-steps", "50")  # fmt: skip
    assert len(got["returns"]) == 2 and all(1 <= n <= 50 for n in got["lengths"])
    assert all(isinstance(r, float) for r in got["returns"])


def test_eval_of_an_mjcf_file_says_its_env_is_the_generic_one(nervenet_run, capsys):
    """The same body as a file and as a walker id are different tasks (the file's env has no fall
    rule): the text output says so, with the file's control step, and the walker's does not."""
    args = ["--checkpoint", str(nervenet_run), "--episodes", "2", "--max-steps", "20"]
    assert run_eval(eval_args(*args, "--xml", str(ASSETS / "half_cheetah.xml"))) == 0
    out = capsys.readouterr().out
    assert "note: the generic env of an MJCF file (control step 0.04 s" in out  # timestep 0.01, frame skip 4
    assert "2 episodes, seeds 0..1," in out
    assert (
        run_eval(eval_args(*args[:2], "--episodes", "1", "--max-steps", "5", "--env", "mtnerve/Walker-Hopper-v0")) == 0
    )
    assert "1 episode, seed 0," in capsys.readouterr().out
    assert run_eval(eval_args(*args, "--env", "mtnerve/Walker-Hopper-v0")) == 0
    assert "generic env" not in capsys.readouterr().out
    got = run_json(capsys, *args, "--env", "mtnerve/Walker-Hopper-v0")
    assert got["dt"] == pytest.approx(0.008) and got["generic"] is False and {"std_length", "std_distance"} <= set(got)


def _options_line(capsys, *argv: str) -> str:
    assert run_eval(eval_args(*argv, "--episodes", "1", "--max-steps", "3")) == 0
    return next(line for line in capsys.readouterr().out.splitlines() if line.startswith("options:"))


def test_eval_header_names_the_frame_skip_the_fall_rule_and_the_options_over_the_bodys_defaults(nervenet_run, capsys):
    """Without --json the text says which task the episodes ran: a walker's own frame skip and fall rule, the
    generic env's lack of one, and what --env-option set over them."""
    ckpt = ["--checkpoint", str(nervenet_run)]
    hopper = _options_line(capsys, *ckpt, "--env", "mtnerve/Walker-Hopper-v0")
    assert hopper == ("options:  frame skip 4 (control step 0.008 s); fall rule torso_z_range=[0.7, inf], "
                      "max_abs_pitch=0.2, max_abs_state=100; the run's env options: none")  # fmt: skip
    cheetah = ["--xml", str(ASSETS / "half_cheetah.xml")]
    assert _options_line(capsys, *ckpt, *cheetah) == (
        "options:  frame skip 4 (control step 0.04 s); no fall rule; the run's env options: none"
    )
    line = _options_line(capsys, *ckpt, *cheetah, "--env-option", "frame_skip=5",
                         "--env-option", "termination.torso_z_range=[0.2,1.0]")  # fmt: skip
    assert line == ("options:  frame skip 5 (control step 0.05 s); fall rule torso_z_range=[0.2, 1]; the run's env "
                    "options: none; --env-option: frame_skip=5, termination.torso_z_range=[0.2, 1]")  # fmt: skip


def test_eval_header_and_json_show_the_env_options_the_run_was_trained_with(nervenet_run, capsys):
    """A run trained with env.env_kwargs and env.body_kwargs: eval applies them as training did, and says so."""
    policy = load_policy(nervenet_run)
    policy.config.env.env_kwargs = {"ctrl_cost": 0.1, "mass_scale": 2.0}  # the scales are eval's own: not shown
    policy.config.env.body_kwargs = {"Hopper": {"termination": {"max_abs_pitch": 0.5}}}
    result = evaluate(policy, "mtnerve/Walker-Hopper-v0", episodes=1, max_steps=3, env_options={"frame_skip": 2})
    assert result.options_text() == (
        "frame skip 2 (control step 0.004 s); fall rule max_abs_pitch=0.5; the run's env options: ctrl_cost=0.1, "
        "termination.max_abs_pitch=0.5; --env-option: frame_skip=2"
    )
    assert f"\noptions:  {result.options_text()}\n" in result.summary()
    as_json = json.loads(json.dumps(result.to_dict()))
    assert as_json["frame_skip"] == 2 and as_json["termination"] == {"max_abs_pitch": 0.5}
    assert as_json["run_options"] == {"ctrl_cost": 0.1, "termination": {"max_abs_pitch": 0.5}}
    assert as_json["env_options"] == {"frame_skip": 2}
    # Hopper's own rule has an open bound (inf): the JSON stays strict, the open end written as null.
    text = json.dumps(evaluate(policy.path, "mtnerve/Walker-Hopper-v0", episodes=1, max_steps=3).to_dict())
    strict = json.loads(text, parse_constant=lambda name: pytest.fail(f"--json wrote {name}"))
    assert strict["termination"]["torso_z_range"] == [0.7, None]


def _corrupt(run: Path, tmp_path: Path) -> str:
    """A real checkpoint cut in half, as a full disk or a copy interrupted would leave it."""
    data = load_policy(run).path
    p = tmp_path / "corrupt.pt"
    p.write_bytes(Path(data).read_bytes()[:20000])
    return str(p)


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing", "no such checkpoint"),
        ("corrupt", "not a readable checkpoint"),
        ("unknown_env", "unknown env id"),
        ("gym_env", "not an mtnerve walker env"),
        ("reacher", "reacher.xml"),
        ("missing_xml", "no such MJCF file"),
        ("generic_without_xml", "needs a body"),
        ("mlp_foreign", "cannot drive body 'walker2d_v5'"),
        ("mass_bodies", "has no body ['tail']"),
    ],
)
def test_eval_fails_clearly_with_exit_code_2(case, message, nervenet_run, mlp_run, tmp_path, capsys):
    ckpt, target = str(nervenet_run), ["--env", "mtnerve/Walker-Hopper-v0"]
    if case == "missing":
        ckpt = str(tmp_path / "nope.pt")
    elif case == "corrupt":
        ckpt = _corrupt(nervenet_run, tmp_path)
    elif case == "unknown_env":
        target = ["--env", "mtnerve/Walker-Unicorn-v0"]
    elif case == "gym_env":
        target = ["--env", "Hopper-v5"]
    elif case == "reacher":
        target = ["--xml", str(ASSETS / "reacher.xml")]
    elif case == "missing_xml":
        target = ["--xml", str(tmp_path / "none.xml")]
    elif case == "generic_without_xml":
        target = ["--env", "mtnerve/Walker-v0"]
    elif case == "mlp_foreign":
        ckpt, target = str(mlp_run), ["--xml", str(ASSETS / "walker2d_v5.xml")]
    elif case == "mass_bodies":
        target += ["--mass-scale", "1.2", "--mass-bodies", "tail"]
    assert run_eval(eval_args("--checkpoint", ckpt, *target)) == 2
    err = capsys.readouterr().err
    assert err.startswith("mtnerve eval: error:") and message in err and "Traceback" not in err


def _cli_has_eval() -> bool:
    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return "eval" in sub.choices


def test_checkpoint_holding_pickled_code_is_refused_by_eval_without_running_it(tmp_path, capsys):
    marker = tmp_path / "pwned"
    bad = tmp_path / "evil.pt"
    write_hostile_checkpoint(bad, marker)
    assert run_eval(eval_args("--checkpoint", str(bad), "--env", "mtnerve/Walker-Hopper-v0")) == 2
    assert "refused" in capsys.readouterr().err
    commands = [[sys.executable, "-m", "mtnerve.evaluate"]]
    if _cli_has_eval():
        commands.append([sys.executable, "-m", "mtnerve.cli", "eval"])
    for cmd in commands:
        proc = subprocess.run([*cmd, "--checkpoint", str(bad), "--env", "mtnerve/Walker-Hopper-v0"],
                              cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
        assert proc.returncode == 2, proc.stderr
        assert "refused" in proc.stderr and "Traceback" not in proc.stderr
    assert not marker.exists()


@pytest.mark.skipif(not _cli_has_eval(), reason="mtnerve/cli.py has no eval subcommand wired yet")
def test_cli_eval_subcommand_runs_and_fails_cleanly(nervenet_run, tmp_path):
    ok = subprocess.run([sys.executable, "-m", "mtnerve.cli", "eval", "--checkpoint", str(nervenet_run), "--env",
                         "mtnerve/Walker-Hopper-v0", "--episodes", "1"], cwd=REPO, capture_output=True, text=True,
                        timeout=120)  # fmt: skip
    assert ok.returncode == 0 and "return:" in ok.stdout, ok.stderr
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "mtnerve.cli",
            "eval",
            "--checkpoint",
            str(tmp_path / "x.pt"),
            "--env",
            "mtnerve/Walker-Hopper-v0",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "no such checkpoint" in bad.stderr and "Traceback" not in bad.stderr


def test_evaluate_needs_exactly_one_target(nervenet_run):
    with pytest.raises(EvalError, match="exactly one"):
        evaluate(nervenet_run)
