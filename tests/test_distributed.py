"""Data-parallel training on torch.distributed (gloo, 2 real processes): the same update as one
process, merged normaliser statistics, kill + resume, a failing rank, and the devices a config names."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from helpers import tiny_config
from torch import Tensor

from mtnerve.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, restore_policy
from mtnerve.config import Config, ConfigError, check_world, save_config
from mtnerve.distributed import SINGLE, Comm, resolve_device
from mtnerve.envs.group import build_tasks, reset_tasks, task_morphologies
from mtnerve.models import build_model
from mtnerve.ppo.buffer import RolloutBuffer, TaskBatch
from mtnerve.ppo.gae import compute_gae
from mtnerve.ppo.normalizer import ObsNormalizer, RewardScaler
from mtnerve.ppo.ppo import PPOUpdater
from mtnerve.ppo.rollout import collect_rollout
from mtnerve.train import train

REPO = Path(__file__).resolve().parent.parent
BATCH = 128  # env steps per iteration of tiny_config (2 bodies × 2 envs × 32 steps)
ENV = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "tests")}


# ---------------------------------------------------------------------- one update, 2 ranks vs 1 process
def rollout_batches(cfg: Config) -> list[TaskBatch]:
    """A real rollout of every env of ``cfg`` (2 per body) with a fresh policy, GAE included."""
    torch.manual_seed(0)
    tasks = build_tasks(cfg.env, envs=cfg.env.envs_per_walker)
    reset_tasks(tasks, seed=11)
    policy = build_model(cfg.model, [t.morphology for t in tasks])
    p = cfg.ppo
    buf = RolloutBuffer(p.steps_per_env, cfg.env.envs_per_walker, [t.morphology.obs_dim for t in tasks],
                        [t.morphology.act_dim for t in tasks])  # fmt: skip
    collect_rollout(
        policy, tasks, buf, ObsNormalizer(), RewardScaler(len(tasks), cfg.env.envs_per_walker, p.gamma), p.steps_per_env
    )
    buf.advantages, buf.returns = compute_gae(buf.rewards, buf.values, buf.terminated, buf.truncated, buf.final_values,
                                              buf.last_values, p.gamma, p.gae_lambda)  # fmt: skip
    for t in tasks:
        t.close()
    return buf.task_batches()


def rank_share(batches: list[TaskBatch], rank: int, world: int, steps: int) -> list[TaskBatch]:
    """The rows of envs ``rank·m … rank·m + m − 1`` (row ``t · n + c`` is step ``t`` of env ``c``)."""
    out = []
    for b in batches:
        fields = {}
        for k, v in vars(b).items():
            v = v.view(steps, -1, *v.shape[1:])
            m = v.shape[1] // world
            fields[k] = v[:, rank * m : (rank + 1) * m].reshape(steps * m, *v.shape[2:]).clone()
        out.append(TaskBatch(**fields))
    return out


def updated_state(cfg: Config, batches: list[TaskBatch], comm: Comm = SINGLE, envs: int = 0) -> dict:
    """Parameters and Adam state after one update (two epochs of minibatches) from fixed weights."""
    torch.manual_seed(5)
    policy = build_model(cfg.model, task_morphologies(cfg.env))
    updater = PPOUpdater(policy, cfg.ppo, comm, envs)
    stats = updater.update(batches)
    return {"params": {k: v.detach().clone() for k, v in policy.state_dict().items()},
            "adam": updater.optimizer.state_dict()["state"], "stats": stats}  # fmt: skip


def normaliser_parts(cfg: Config, comm: Comm) -> list[tuple[dict, dict, Tensor, Tensor]]:
    """After each of 7 steps of fixed data: a rank's (or one process's) observation and reward
    statistics, its normalised observations and scaled rewards (2 envs per body: rank r holds env r)."""
    bodies = task_morphologies(cfg.env)
    g = torch.Generator().manual_seed(1)
    obs_norm, scaler = ObsNormalizer(), RewardScaler(len(bodies), 2 // comm.world, 0.99)
    if comm.world > 1:
        obs_norm.share(lambda x: torch.stack(comm.gather(x)).sum(0))
        scaler.share(lambda x: torch.stack(comm.gather(x)).sum(0))
    out = []
    for t in range(7):
        obs = [torch.randn(2, b.obs_dim, generator=g) * 3 + 1 for b in bodies]
        rewards = torch.rand(len(bodies), 2, generator=g)
        done = torch.zeros(len(bodies), 2, dtype=torch.bool)
        done[:, 1] = t == 3  # env 1 of every body ends an episode at step 3
        if comm.world > 1:
            obs, rewards, done = [x[comm.rank : comm.rank + 1] for x in obs], rewards[:, comm.rank], done[:, comm.rank]
        obs_norm.update(obs, bodies)
        scaled = scaler(rewards.reshape(-1), done.reshape(-1))
        normed = torch.cat([obs_norm.normalize(x, b).reshape(-1) for x, b in zip(obs, bodies)])
        out.append((obs_norm.rms.state_dict(), scaler.rms.state_dict(), normed, scaled))
    return out


def _rank_worker(rank: int, world: int, store: str, out_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        torch.set_num_threads(1)
        comm = Comm(rank, world)
        cfg = tiny_config()
        batches = torch.load(Path(out_dir) / "batches.pt", weights_only=False)
        share = rank_share(batches, rank, world, cfg.ppo.steps_per_env)
        result = {"update": updated_state(cfg, share, comm, envs=cfg.env.envs_per_walker // world),
                  "normaliser": normaliser_parts(cfg, comm)}  # fmt: skip
        torch.save(result, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory) -> tuple[dict, list[dict]]:
    """``(one process's results, each of 2 ranks' results)`` on the same real rollout."""
    out = tmp_path_factory.mktemp("dp")
    cfg = tiny_config()
    batches = rollout_batches(cfg)
    torch.save(batches, out / "batches.pt")
    mp.start_processes(_rank_worker, args=(2, str(out / "store"), str(out)), nprocs=2, start_method="spawn")
    single = {"update": updated_state(cfg, batches), "normaliser": normaliser_parts(cfg, SINGLE)}
    return single, [torch.load(out / f"rank{r}.pt", weights_only=False) for r in range(2)]


def assert_close_tree(a, b, **tol) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_close_tree(a[k], b[k], **tol)
    elif isinstance(a, torch.Tensor):
        torch.testing.assert_close(a, b, **tol)
    else:
        assert a == pytest.approx(b, rel=1e-4, abs=1e-6)


def test_two_ranks_make_the_update_of_one_process_holding_all_envs(two_ranks):
    single, ranks = two_ranks
    for r in ranks:
        assert_close_tree(r["update"]["params"], single["update"]["params"], rtol=1e-4, atol=1e-5)
        assert_close_tree(r["update"]["adam"], single["update"]["adam"], rtol=1e-3, atol=1e-7)
    # The ranks agree exactly: the same summed gradients, clip and Adam step on each.
    assert_close_tree(ranks[0]["update"]["params"], ranks[1]["update"]["params"], rtol=0, atol=0)
    stats, one = ranks[0]["update"]["stats"], single["update"]["stats"]
    for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance", "grad_norm"):
        assert stats[k] == pytest.approx(one[k], rel=1e-3, abs=1e-5), k
    assert stats == ranks[1]["update"]["stats"]


def test_each_ranks_normalisers_hold_the_statistics_of_all_the_data_at_every_step(two_ranks):
    single, ranks = two_ranks
    for r, rank in enumerate(ranks):
        for step, (mine, whole) in enumerate(zip(rank["normaliser"], single["normaliser"], strict=True)):
            for stats, stats_whole in zip(mine[:2], whole[:2]):  # observation and reward statistics
                assert_close_tree(stats, stats_whole, rtol=1e-10, atol=1e-12)
            # what the rank hands the policy and the buffer: its envs' rows of the one process's
            n_obs = [b.obs_dim for b in task_morphologies(tiny_config().env)]
            rows = torch.cat([x.view(2, -1)[r] for x in whole[2].split([2 * d for d in n_obs])])
            torch.testing.assert_close(mine[2], rows, rtol=1e-6, atol=1e-6, msg=f"step {step}")
            torch.testing.assert_close(mine[3], whole[3].view(-1, 2)[:, r], rtol=1e-6, atol=1e-7, msg=f"step {step}")


# ---------------------------------------------------------------------- torchrun runs
def torchrun(*args: str) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", *args]


def launch(cmd: list[str]) -> subprocess.Popen:
    """Start ``cmd`` in its own process group (so a test that gives up can stop torchrun and its workers)."""
    return subprocess.Popen(
        cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )


def finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str]:
    """``(exit code, stderr)`` of ``proc``; past ``timeout`` seconds the whole group is killed and the test fails."""
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        pytest.fail(f"{' '.join(proc.args)} still running after {timeout} s (a hang):\n{err[-3000:]}")
    return proc.returncode, err


def worker_pids(parent: int) -> list[int]:
    """The processes torchrun started (its children)."""
    children = Path(f"/proc/{parent}/task/{parent}/children")
    return [int(x) for x in children.read_text().split()] if children.exists() else []


def read_metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def killed_and_resumed(tmp_path_factory) -> Path:
    """A 2-rank run (8 iterations) whose rank 1 is SIGKILLed after the first checkpoint, then resumed with 2 ranks."""
    tmp = tmp_path_factory.mktemp("killed")
    save_config(tiny_config("train.total_steps=1024"), tmp / "tiny.yaml")
    run = tmp / "run"
    proc = launch(torchrun("-m", "mtnerve", "train", "--config", str(tmp / "tiny.yaml"), "--run-dir", str(run)))
    deadline = time.monotonic() + 240
    while latest_checkpoint(run) is None and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    pids = worker_pids(proc.pid)
    if proc.poll() is not None or len(pids) != 2:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"no 2-rank run to kill (workers {pids}):\n{proc.communicate()[1][-3000:]}")
    os.kill(pids[1], signal.SIGKILL)
    code, err = finish(proc, 60)  # torchrun stops the other rank and exits
    assert code != 0, err
    assert load_checkpoint(run)["global_step"] < 1024
    code, err = finish(launch(torchrun("-m", "mtnerve", "train", "--resume", str(run))), 240)
    assert code == 0, err
    return run


def test_a_killed_two_rank_run_resumes_and_ends_at_its_total_steps(killed_and_resumed):
    rows = read_metrics(killed_and_resumed)
    assert [r["global_step"] for r in rows] == list(range(BATCH, 1024 + 1, BATCH))
    assert [r["iteration"] for r in rows] == list(range(1, 9))
    ckpt = load_checkpoint(killed_and_resumed)
    assert ckpt["global_step"] == 1024 and ckpt["world_size"] == 2
    assert len(ckpt["rank_rng"]) == 2
    assert [len(e["envs"]) for e in ckpt["envs"]] == [2, 2]  # every rank's envs, in run-wide order


def test_a_killed_and_resumed_two_rank_run_replays_the_uninterrupted_one_process_run(killed_and_resumed, tmp_path):
    # Each rank acts with its envs' rows of the one process's exploration noise and normalises with
    # every rank's statistics of each step, so 2 ranks train the 1-process run: the same episodes,
    # losses and weights up to float rounding (the summed gradients' order), killed or not.
    one = tmp_path / "one"
    train(tiny_config("train.total_steps=1024"), one)
    rows_one, rows_two = read_metrics(one), read_metrics(killed_and_resumed)
    assert len(rows_one) == len(rows_two) == 8
    for a, b in zip(rows_one, rows_two):
        assert a["episodes"] == b["episodes"], a["iteration"]
        for key in ("return/Hopper", "length/Hopper", "return/Wolf", "policy_loss", "value_loss", "approx_kl", "lr"):
            assert (a[key] is None) == (b[key] is None), key
            if a[key] is not None:
                assert b[key] == pytest.approx(a[key], rel=1e-5, abs=1e-7), (a["iteration"], key)
    p_one, p_two = load_checkpoint(one)["policy"], load_checkpoint(killed_and_resumed)["policy"]
    assert_close_tree(p_two, p_one, rtol=1e-4, atol=1e-5)


def test_a_two_rank_checkpoint_evaluates_in_one_process(killed_and_resumed):
    policy, normalizer, cfg = restore_policy(killed_and_resumed)
    assert normalizer is not None and cfg.env.envs_per_walker == 2
    done = subprocess.run([sys.executable, "-m", "mtnerve", "eval", "--checkpoint", str(killed_and_resumed), "--env",
                           "mtnerve/Walker-Hopper-v0", "--episodes", "1", "--max-steps", "20"], env=ENV,
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "return" in done.stdout


def test_a_resume_with_another_number_of_processes_is_refused_naming_it(killed_and_resumed):
    with pytest.raises(CheckpointError, match=r"trained by 2 processes .*this resume has 1"):
        train(tiny_config("train.total_steps=2048"), killed_and_resumed, resume=True)


FAILING_RANK = """
import os
import sys
import time
from pathlib import Path

from mtnerve.config import load_config
from mtnerve.train import train

rank = int(os.environ["RANK"])
cfg = load_config(sys.argv[1])
# Rank 1 trains one iteration with the others, then fails; rank 0 would go on for a long run.
train(cfg, sys.argv[2], max_iterations=1 if rank == 1 else None)
if rank == 1:
    Path(sys.argv[3]).write_text(str(time.time()))
    raise RuntimeError("rank 1 fails on purpose")
"""


def test_a_rank_that_raises_stops_the_others(tmp_path):
    save_config(tiny_config("train.total_steps=1000000"), tmp_path / "tiny.yaml")
    (tmp_path / "fail.py").write_text(FAILING_RANK)
    failed_at = tmp_path / "failed_at"
    code, err = finish(
        launch(torchrun(*(str(tmp_path / x) for x in ("fail.py", "tiny.yaml", "run", "failed_at")))), 240
    )
    assert code != 0
    assert "rank 1 fails on purpose" in err
    assert time.time() - float(failed_at.read_text()) < 30  # not the collectives' 10-minute timeout
    assert len(read_metrics(tmp_path / "run")) < 20  # stopped long before its 1M steps


# ---------------------------------------------------------------------- devices and process counts
def test_auto_and_cpu_devices_resolve_to_the_cpu_here():
    if torch.cuda.is_available():
        pytest.skip("a GPU is visible: auto picks it")
    assert resolve_device("auto", "train.device") == torch.device("cpu")
    assert resolve_device("cpu", "train.device") == torch.device("cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is visible")
def test_cuda_without_a_gpu_is_refused_naming_the_key(tmp_path):
    with pytest.raises(ConfigError, match=r"^train\.rollout_device: 'cuda:0' needs a CUDA GPU"):
        train(tiny_config("train.device=cpu", "train.rollout_device=cuda:0"), tmp_path / "run")
    with pytest.raises(ConfigError, match=r"^train\.device: 'cuda' needs a CUDA GPU"):
        train(tiny_config("train.device=cuda"), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_a_device_that_is_not_a_device_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"^train\.device: must be 'auto', 'cpu', 'cuda' or 'cuda:N', got 'gpu'"):
        tiny_config("train.device=gpu")


def test_an_env_count_that_does_not_divide_over_the_processes_is_refused_naming_the_key():
    check_world(tiny_config(), 2)
    with pytest.raises(ConfigError, match=r"^env\.envs_per_walker: 2 envs per body do not divide over 3 processes"):
        check_world(tiny_config(), 3)


def test_an_explicit_cpu_device_trains_as_the_default(tmp_path):
    a = train(tiny_config(), tmp_path / "a", max_iterations=1).last_row
    b = train(tiny_config("train.device=cpu", "train.rollout_device=cpu"), tmp_path / "b", max_iterations=1).last_row
    for k in ("policy_loss", "value_loss", "approx_kl", "grad_norm"):
        assert a[k] == b[k]


def test_a_data_parallel_run_without_a_run_dir_is_refused(tmp_path, monkeypatch, capsys):
    from mtnerve import cli

    save_config(tiny_config(), tmp_path / "tiny.yaml")
    monkeypatch.setenv("WORLD_SIZE", "2")  # as torchrun sets it on every rank
    assert cli.main(["train", "--config", str(tmp_path / "tiny.yaml")]) == 2
    assert "--run-dir: a data-parallel run (torchrun) needs one given explicitly" in capsys.readouterr().err
