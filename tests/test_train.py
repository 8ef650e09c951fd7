"""The training loop end to end: metrics, determinism, kill + resume, failure handling, CLI."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from helpers import tiny_config, whole_and_resumed

from mtnerve import cli, precision
from mtnerve.checkpoint import CheckpointError, latest_checkpoint, list_checkpoints, load_checkpoint
from mtnerve.config import load_config, save_config
from mtnerve.ppo.ppo import NonFiniteError, PPOUpdater
from mtnerve.precision import bf16_units
from mtnerve.rundir import TrainingError, resume_config
from mtnerve.train import train

REPO = Path(__file__).resolve().parent.parent
BATCH = 128  # env steps per iteration of tiny_config


def read_metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def assert_continuous(rows: list[dict], total: int) -> None:
    steps = [r["global_step"] for r in rows]
    assert steps == list(range(BATCH, total + 1, BATCH)), steps
    assert [r["iteration"] for r in rows] == list(range(1, len(rows) + 1))


def test_training_writes_config_metrics_and_checkpoints(tmp_path):
    result = train(tiny_config(), tmp_path / "run")
    run = tmp_path / "run"
    assert result.global_step == 512
    assert load_config(run / "config.yaml") == tiny_config()
    rows = read_metrics(run)
    assert_continuous(rows, 512)
    for key in ("return/Hopper", "length/Wolf", "distance/Hopper", "policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac",
                "explained_variance", "sps", "lr", "time/env_s", "time/policy_s", "time/update_s"):  # fmt: skip
        assert key in rows[-1]
    assert load_checkpoint(run)["global_step"] == 512


def test_total_steps_count_env_steps_over_all_bodies_rounded_to_whole_steps(tmp_path):
    # 4 envs: 302 is rounded up to 76 control steps of every env = 304; the last iteration is shorter.
    result = train(tiny_config("train.total_steps=302"), tmp_path / "run")
    assert result.global_step == 304
    assert [r["global_step"] for r in read_metrics(tmp_path / "run")] == [128, 256, 304]


def test_same_seed_and_config_give_the_same_first_iteration_losses(tmp_path):
    a = train(tiny_config(), tmp_path / "a", max_iterations=1).last_row
    b = train(tiny_config(), tmp_path / "b", max_iterations=1).last_row
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance"):
        assert a[key] == b[key], key
    c = train(tiny_config("train.seed=4"), tmp_path / "c", max_iterations=1).last_row
    assert c["value_loss"] != a["value_loss"]


def test_stopped_run_resumes_to_the_requested_total_with_continuous_metrics(tmp_path):
    run = tmp_path / "run"
    cfg = tiny_config("train.checkpoint_every=2")
    train(cfg, run, max_iterations=3)  # checkpoint at iteration 2, metrics row 3 is past it
    assert load_checkpoint(run)["iteration"] == 2
    assert len(read_metrics(run)) == 3
    torn = run / "checkpoints" / ".ckpt_0000003.pt.tmp.999999"  # what a kill in the middle of a write leaves
    torn.write_bytes(b"half a checkpoint")
    result = train(resume_config(run), run, resume=True)
    assert result.global_step == 512
    rows = read_metrics(run)
    assert_continuous(rows, 512)
    # the run's training time counts on from the checkpoint's, not from 0 again
    assert all(b["time/total_s"] > a["time/total_s"] for a, b in zip(rows, rows[1:]))
    assert not torn.exists()


def test_resuming_a_finished_run_with_a_smaller_total_says_so_and_changes_nothing(tmp_path, capsys):
    run = tmp_path / "run"
    train(tiny_config(total_steps=256), run)
    before = read_metrics(run)
    result = train(resume_config(run, ["train.total_steps=128"]), run, resume=True)
    assert result.global_step == 256 and read_metrics(run) == before
    assert "already has 256 env steps" in capsys.readouterr().err


def test_a_finished_run_extended_after_a_short_last_iteration_ends_at_the_new_total(tmp_path):
    """200 steps are one iteration of 128 and a short one of 72; extended to 400 the run must add
    128 + 72 more, counted from the steps done (counting from the iteration number it stopped at 344)."""
    run = tmp_path / "run"
    assert train(tiny_config(total_steps=200), run).global_step == 200
    result = train(resume_config(run, ["train.total_steps=400"]), run, resume=True)
    assert result.global_step == 400
    assert [r["global_step"] for r in read_metrics(run)] == [128, 200, 328, 400]
    assert load_checkpoint(run)["global_step"] == 400


@pytest.mark.parametrize(
    "override", ["model.hidden=32", "env.envs_per_walker=3", "ppo.norm_obs=false", "ppo.norm_reward=false"]
)
def test_a_refused_resume_leaves_the_run_as_it_was(tmp_path, override):
    """A resume whose overrides do not fit the checkpoint (another model, or another env count or
    normalisation than its saved normalisers, reward scaler and env states were made for) is refused
    naming the key, and the run's config.yaml is not rewritten with them (a plain resume afterwards
    must still work)."""
    run = tmp_path / "run"
    train(tiny_config(total_steps=256), run)
    saved = (run / "config.yaml").read_text()
    with pytest.raises(CheckpointError, match=override.split("=")[0].replace(".", r"\.")):
        train(resume_config(run, [override, "train.total_steps=384"]), run, resume=True)
    assert (run / "config.yaml").read_text() == saved
    assert train(resume_config(run, ["train.total_steps=384"]), run, resume=True).global_step == 384


def test_a_run_whose_config_file_was_emptied_resumes_with_the_checkpoints_config(tmp_path, capsys):
    """An empty config.yaml (a full disk, a kill in an old non-atomic write) must not resume with the
    built-in defaults under this run's name: the newest checkpoint holds the run's config."""
    run = tmp_path / "run"
    train(tiny_config(total_steps=256), run)
    want = resume_config(run)
    (run / "config.yaml").write_text("")
    assert resume_config(run) == want
    assert "missing or empty; resuming with the config saved in" in capsys.readouterr().err
    (run / "config.yaml").unlink()
    assert resume_config(run, ["train.total_steps=384"]).train.total_steps == 384


def test_run_killed_with_sigkill_resumes_and_ends_at_the_same_total(tmp_path):
    run = tmp_path / "run"
    config = tmp_path / "tiny.yaml"
    save_config(tiny_config("train.total_steps=2560"), config)
    env = dict(os.environ, WANDB_MODE="disabled")
    cmd = [sys.executable, "-m", "mtnerve.cli", "train", "--config", str(config), "--run-dir", str(run)]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not list_checkpoints(run) and time.time() < deadline:
            time.sleep(0.05)
        assert list_checkpoints(run), "no checkpoint appeared"
        time.sleep(0.3)  # kill somewhere in the middle of a later iteration
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    killed_at = load_checkpoint(run)["global_step"]
    assert killed_at < 2560, "the run finished before it was killed; make it longer"

    resumed = subprocess.run([sys.executable, "-m", "mtnerve.cli", "train", "--resume", str(run)], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=300)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert load_checkpoint(latest_checkpoint(run))["global_step"] == 2560
    assert_continuous(read_metrics(run), 2560)


def test_starting_over_an_existing_run_is_refused(tmp_path):
    train(tiny_config("train.total_steps=128"), tmp_path / "run")
    with pytest.raises(TrainingError, match="--resume"):
        train(tiny_config("train.total_steps=128"), tmp_path / "run")


def test_non_finite_update_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    real_update = PPOUpdater.update
    calls = {"n": 0}

    def update(self, batches, value_only=False):
        calls["n"] += 1
        if calls["n"] == 3:
            raise NonFiniteError("PPO loss is nan")
        return real_update(self, batches)

    monkeypatch.setattr(PPOUpdater, "update", update)
    with pytest.raises(TrainingError, match=r"iteration 3.*nan.*Last good checkpoint: .*ckpt_0000002\.pt"):
        train(tiny_config(), tmp_path / "run")
    assert load_checkpoint(tmp_path / "run")["iteration"] == 2


def test_cli_refuses_a_bad_config_naming_the_key(tmp_path, capsys):
    config = tmp_path / "bad.yaml"
    config.write_text(yaml.safe_dump({"ppo": {"lr": "fast"}}))
    assert cli.main(["train", "--config", str(config), "--run-dir", str(tmp_path / "run")]) == 2
    assert "ppo.lr" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.filterwarnings("error::UserWarning")
def test_cli_trains_with_overrides(tmp_path):
    config = tmp_path / "tiny.yaml"
    save_config(tiny_config(kind="mlp"), config)  # an MLP's options only: mlp_sharing reads the same ones
    rc = cli.main(["train", "--config", str(config), "--run-dir", str(tmp_path / "run"), "--total-steps", "256",
                   "--seed", "5", "ppo.lr=1e-4", "model.kind=mlp_sharing"])  # fmt: skip
    assert rc == 0
    cfg = load_config(tmp_path / "run" / "config.yaml")
    assert (cfg.train.total_steps, cfg.train.seed, cfg.ppo.lr, cfg.model.kind) == (256, 5, 1e-4, "mlp_sharing")


def test_init_from_starts_a_run_on_other_bodies_from_a_checkpoints_shared_weights(tmp_path, capsys):
    import torch

    train(tiny_config(), tmp_path / "source")
    source = load_checkpoint(tmp_path / "source")["policy"]
    # A new body, and an lr so small the weights cannot move: what the run ends with is what it started from.
    config = tmp_path / "ostrich.yaml"
    save_config(tiny_config("env.walkers=[Ostrich]", "ppo.lr=1e-12", "ppo.lr_schedule=constant"), config)
    for run, extra in (("tuned", ["--init-from", str(tmp_path / "source")]), ("fresh", [])):
        rc = cli.main(
            ["train", "--config", str(config), "--run-dir", str(tmp_path / run), "--total-steps", "64", *extra]
        )
        assert rc == 0
    assert "initialised from" in capsys.readouterr().err
    tuned = load_checkpoint(tmp_path / "tuned")["policy"]
    fresh = load_checkpoint(tmp_path / "fresh")["policy"]
    shared = [k for k in source if not k.startswith(("value_mlps", "log_std_task"))]
    assert shared and all(k in tuned for k in shared)
    for k in shared:
        torch.testing.assert_close(tuned[k], source[k], rtol=0, atol=1e-6)
    assert any(not torch.allclose(fresh[k], source[k]) for k in shared)


def test_init_from_together_with_resume_is_refused(tmp_path):
    train(tiny_config(), tmp_path / "run", max_iterations=1)
    with pytest.raises(TrainingError, match="--init-from starts a new run"):
        train(tiny_config(), tmp_path / "run", resume=True, init_from=tmp_path / "run")


@pytest.mark.filterwarnings("error::UserWarning")
def test_cli_takes_overrides_before_and_after_options(tmp_path):
    config = tmp_path / "tiny.yaml"
    save_config(tiny_config(kind="mlp"), config)
    rc = cli.main(["train", "--config", str(config), "ppo.lr=1e-4", "--run-dir", str(tmp_path / "run"),
                   "--total-steps", "128", "model.kind=mlp_sharing"])  # fmt: skip
    assert rc == 0
    cfg = load_config(tmp_path / "run" / "config.yaml")
    assert (cfg.ppo.lr, cfg.model.kind, cfg.train.total_steps) == (1e-4, "mlp_sharing", 128)
    with pytest.raises(SystemExit):
        cli.main(["train", "--config", str(config), "--run-dir", str(tmp_path / "other"), "--bogus"])


def test_a_resumed_run_computes_exactly_what_the_uninterrupted_run_computes(tmp_path):
    """The checkpoint holds every env's physics, reset generator, time-limit clock and running
    episode, so stop + resume reproduces the uninterrupted run bit for bit. A 20-step time limit
    makes episodes end (and restart) on both sides of the checkpoint."""
    cfg = tiny_config("env.env_kwargs.max_episode_steps=20", "train.checkpoint_every=1")
    whole_and_resumed(cfg, tmp_path)
    rows_a, rows_b = read_metrics(tmp_path / "whole"), read_metrics(tmp_path / "part")
    assert len(rows_a) == len(rows_b) == 4 and sum(r["episodes"] for r in rows_a) > 8
    for ra, rb in zip(rows_a, rows_b):
        same = {k: v for k, v in ra.items() if not k.startswith("time/") and k != "sps"}
        assert same == {k: rb[k] for k in same}, ra["iteration"]


def test_bfloat16_precision_changes_only_the_update_and_leaves_the_process_setting_alone(tmp_path):
    before = torch.get_float32_matmul_precision()
    exact = train(tiny_config(), tmp_path / "fp32", max_iterations=1).last_row
    low = train(tiny_config("train.precision=bfloat16"), tmp_path / "bf16", max_iterations=1).last_row
    assert torch.get_float32_matmul_precision() == before
    # The rollout is exact in both, so the same episodes finish; the update's losses differ by rounding.
    assert low["episodes"] == exact["episodes"] and low["return/Hopper"] == exact["return/Hopper"]
    assert low["value_loss"] == pytest.approx(exact["value_loss"], rel=0.05)
    assert low["policy_loss"] == pytest.approx(exact["policy_loss"], rel=0.05, abs=1e-3)
    if bf16_units():  # the propagation (policy) ran in bf16; the per-task value MLPs stay float32
        assert low["policy_loss"] != exact["policy_loss"]


@pytest.mark.parametrize("native", [True, False])
def test_a_bfloat16_run_warns_exactly_where_the_cpu_has_no_bf16_arithmetic(tmp_path, capsys, monkeypatch, native):
    # The CPU's flags are a hardware fact; both answers are forced here so that both branches run on any CPU.
    monkeypatch.setattr(precision, "bf16_units", lambda: True)
    monkeypatch.setattr(precision, "bf16_native", lambda: native)
    train(tiny_config("train.precision=bfloat16"), tmp_path / "bf16", max_iterations=1)
    low = capsys.readouterr().err
    train(tiny_config(), tmp_path / "fp32", max_iterations=1)
    exact = capsys.readouterr().err
    assert ("emulated and slower than float32" in low) is not native
    assert "bfloat16" not in exact


def test_cli_refuses_an_mjcf_body_it_cannot_train_without_a_traceback(tmp_path, capsys):
    import gymnasium

    reacher = Path(gymnasium.__file__).parent / "envs/mujoco/assets/reacher.xml"
    config = tmp_path / "tiny.yaml"
    save_config(tiny_config(), config)
    argv = ["train", "--config", str(config), "--run-dir", str(tmp_path / "run"), f"env.xml_files=[{reacher}]"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "mtnerve train: error:" in err and "reacher.xml" in err and "Traceback" not in err


def test_wandb_that_cannot_start_online_is_a_clear_error(tmp_path, monkeypatch):
    """Online mode without an API key fails at once with a hint to the modes that need none."""
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.netrc key
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "wandb-config"))
    cfg = tiny_config("wandb.mode=online")
    with pytest.raises(TrainingError, match="wandb could not start in mode 'online'.*WANDB_MODE=offline"):
        train(cfg, tmp_path / "run")
