"""The resumable campaign runner (tools/campaign.py): runs walked in order, finished ones skipped, a
SIGKILL of the runner at any moment survived, every run trained by its commit's code."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parent.parent
TOOL = REPO / "tools" / "campaign.py"

sys.path.insert(0, str(REPO / "tools"))  # the tools are scripts, imported by path
import campaign  # noqa: E402

TINY = {
    "model": {"kind": "mlp", "mlp_layers": [8]},
    "env": {"walkers": ["Hopper"], "envs_per_walker": 2},
    "ppo": {"steps_per_env": 32, "epochs": 1, "minibatch_size": 64},
    "train": {"total_steps": 320, "seed": 0, "torch_threads": 1, "checkpoint_every": 1},
}


def write_campaign(tmp_path: Path, runs: list[dict], **extra) -> Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    for r in runs:
        r.setdefault("config", str(cfg))
    path = tmp_path / "campaign.yaml"
    path.write_text(yaml.safe_dump({"results_dir": str(tmp_path / "results"), "runs": runs, **extra}))
    return path


# The PyTorch path: each new commit's snapshot would otherwise build the C++ kernels first (a minute).
ENV = dict(os.environ, WANDB_MODE="disabled", MTNERVE_KERNELS="torch")


def run_tool(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = ENV
    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True, timeout=timeout, env=env)


def rows(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_campaign_file_errors_name_the_entry(tmp_path):
    bad = tmp_path / "c.yaml"
    for text, expect in [
        ("runs: []\nresults_dir: r\n", "non-empty list runs"),
        ("results_dir: r\nruns: [{name: a, config: configs/default.yaml, sed: 1}]\n", "unknown keys ['sed']"),
        ("results_dir: r\nruns: [{name: a, config: nope.yaml}]\n", "config nope.yaml does not exist"),
        (
            "results_dir: r\nruns: [{name: a, config: configs/default.yaml}, {name: a, config: configs/default.yaml}]\n",
            "repeated",
        ),
        ("results_dir: r\ncommit: 0000000\nruns: [{name: a, config: configs/default.yaml}]\n", "is not a commit"),
    ]:
        bad.write_text(text)
        with pytest.raises(campaign.CampaignError, match=expect.replace("[", r"\[").replace("]", r"\]")):
            campaign.load_campaign(bad)


def test_runs_finish_from_the_commits_code_and_a_second_call_trains_nothing(tmp_path):
    runs = [
        {"name": "a", "seed": 0},
        {"name": "b", "seed": 1, "overrides": ["ppo.lr=1e-3"]},
        {"name": "c", "init_from": str(tmp_path / "results" / "a")},
    ]  # waits for a to finish, then starts from it
    path = write_campaign(tmp_path, runs, commit="HEAD")
    out = run_tool("run", str(path), "--jobs", "2")
    assert out.returncode == 0, out.stdout + out.stderr
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    for name, seed in [("a", 0), ("b", 1), ("c", 0)]:
        run_dir = tmp_path / "results" / name
        info = json.loads((run_dir / "campaign.json").read_text())
        assert info["commit"] == head and info["seed"] == seed
        assert (
            f"mtnerve code: {campaign.CODE_CACHE / head / 'mtnerve' / '__init__.py'}"
            in (run_dir / "train.log").read_text()
        )
        finished = json.loads((run_dir / "finished.json").read_text())
        assert finished["global_step"] == 320 == rows(run_dir)[-1]["global_step"]
        assert [p.name for p in (run_dir / "checkpoints").glob("ckpt_*.pt")] == ["ckpt_0000005.pt"]  # newest only
    assert yaml.safe_load((tmp_path / "results" / "b" / "config.yaml").read_text())["ppo"]["lr"] == 1e-3
    assert "--init-from" in json.loads((tmp_path / "results" / "c" / "campaign.json").read_text())["command"]
    assert "initialised from" in (tmp_path / "results" / "c" / "train.log").read_text()
    before = (tmp_path / "results" / "a" / "metrics.jsonl").read_bytes()
    again = run_tool("run", str(path))
    assert again.returncode == 0 and "every run is finished" in again.stdout
    assert (tmp_path / "results" / "a" / "metrics.jsonl").read_bytes() == before
    status = run_tool("status", str(path))
    assert "3/3 runs finished" in status.stdout and status.stdout.count("finished ") >= 2


def test_a_sigkilled_campaign_takes_its_run_down_and_resumes_it_to_the_same_end(tmp_path):
    long = dict(TINY, train=dict(TINY["train"], total_steps=3200))
    path = write_campaign(tmp_path, [{"name": "a"}])
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(long))
    run_dir = tmp_path / "results" / "a"
    proc = subprocess.Popen([sys.executable, str(TOOL), "run", str(path)], env=ENV, stdout=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not list((run_dir / "checkpoints").glob("ckpt_*.pt")) and time.time() < deadline:
        time.sleep(0.5)
    assert time.time() < deadline, "no checkpoint within 240 s"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 30
    while campaign.is_running(run_dir) and time.time() < deadline:  # the training process dies with it
        time.sleep(0.2)
    assert not campaign.is_running(run_dir)
    assert not (run_dir / "finished.json").exists()
    out = run_tool("run", str(path))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "resuming a" in out.stdout
    steps = [r["global_step"] for r in rows(run_dir)]
    assert steps == list(range(64, 3201, 64))  # every iteration once, none lost or repeated
    assert "--resume" in (run_dir / "train.log").read_text()


def test_table2_ratio_is_multi_over_single_as_multitask_ratio_computes_it(tmp_path):
    """tools/table2.py and tools/multitask_ratio.py read the same run directories the same way."""
    import table2
    from multitask_ratio import final_returns

    walkers = table2.WALKERS
    runs = [{"name": "mt", "config": "configs/nervenet_multitask.yaml"}]
    runs += [{"name": f"st-{w}", "config": "configs/nervenet_single.yaml"} for w in walkers]
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"results_dir": str(tmp_path / "r"), "runs": runs}))
    for r in runs:
        d = tmp_path / "r" / r["name"]
        d.mkdir(parents=True)
        ws = walkers if r["name"] == "mt" else [r["name"][3:]]
        cfg = yaml.safe_load((REPO / r["config"]).read_text())
        cfg["env"]["walkers"] = ws
        (d / "config.yaml").write_text(yaml.safe_dump(cfg))
        lines = []
        for it in range(1, 61):  # returns rise with the iteration, differently per walker and run
            row = {"global_step": it * 1000, "iteration": it}
            for k, w in enumerate(ws):
                row[f"return/{w}"] = (it * (k + 1) + (0 if r["name"] == "mt" else 500)) if it > 3 else None
                row[f"distance/{w}"] = it / 10
            lines.append(json.dumps(row))
        (d / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    runs = table2.read_runs(path)
    for r in runs:
        r.done = 1.0  # as if each had reached its total (ratios wait for finished single-task runs)
    text, mean = table2.tables(runs, last=40)
    _, multi = final_returns(tmp_path / "r" / "mt", 40)
    expect = []
    for w in walkers:
        _, single = final_returns(tmp_path / "r" / f"st-{w}", 40)
        expect.append(100 * multi[w] / single[w])
        assert f"{multi[w]:.0f} (4.0 m), {100 * multi[w] / single[w]:.0f}%" in text
    assert mean == pytest.approx(sum(expect) / len(expect))
    # A second seed still training is listed per seed but stays out of the mean until it finishes.
    young = table2.Run("mt-s1", "nervenet", walkers, 1, [{**row, **{f"return/{w}": 0.0 for w in walkers}}
                                                          for row in runs[0].rows], 0.2)  # fmt: skip
    text2, mean2 = table2.tables(runs + [young], last=40)
    assert mean2 == mean and "NerveNet multi-task, seed 0 (seed 1 training: per seed below)" in text2
    assert "| mt-s1 | 0 (4.0 m)" in text2


def test_several_campaign_files_are_one_queue_in_their_order(tmp_path):
    """With two jobs, the first file's two runs take both; the second file's run starts only once one
    of them has finished, and when the first file's last run waits for its init_from, the idle job
    goes to the second file."""
    first = write_campaign(tmp_path / "one", [{"name": "a"}, {"name": "b", "seed": 1}], commit="HEAD")
    second = write_campaign(tmp_path / "two", [{"name": "x"}], commit="HEAD")
    out = run_tool("run", str(first), str(second), "--jobs", "2")
    assert out.returncode == 0, out.stdout + out.stderr

    def stamp(d: Path, file: str, key: str) -> str:
        return json.loads((d / file).read_text())[key]

    one, two = tmp_path / "one" / "results", tmp_path / "two" / "results"
    assert stamp(two / "x", "campaign.json", "started") >= min(
        stamp(one / n, "finished.json", "finished") for n in ("a", "b")
    )
    first_done = min(out.stdout.index("a: finished"), out.stdout.index("b: finished"))
    assert out.stdout.index("starting x") > first_done

    third = write_campaign(tmp_path / "three", [{"name": "p"}, {"name": "q", "init_from": str(tmp_path / "three" / "results" / "p")}], commit="HEAD")  # fmt: skip
    fourth = write_campaign(tmp_path / "four", [{"name": "y"}], commit="HEAD")
    out = run_tool("run", str(third), str(fourth), "--jobs", "2")
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.index("starting y") < out.stdout.index("p: finished") < out.stdout.index("starting q")
    status = run_tool("status", str(third), str(fourth))
    assert status.stdout.count("== ") == 2 and "2/2 runs finished" in status.stdout


def test_pause_stops_a_runs_training_process_and_unpause_continues_it(tmp_path):
    """pause/unpause signal the process holding a run's lock file (a stand-in with a trainer's command
    line here), and status shows the run paused while it is stopped."""
    path = write_campaign(tmp_path, [{"name": "a", "seed": 0}])
    camp = campaign.load_campaign(path)
    run_dir = camp.run_dir(camp.runs[0])
    run_dir.mkdir(parents=True)
    holder = (
        "import fcntl, sys, time; f = open(sys.argv[1], 'a'); fcntl.flock(f, fcntl.LOCK_EX); "
        "print('locked', flush=True); time.sleep(60)  # mtnerve.cli"
    )
    proc = subprocess.Popen([sys.executable, "-c", holder, str(run_dir / campaign.LOCK_NAME)], stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"locked"
        assert campaign.trainer_pids(run_dir) == [proc.pid]
        assert campaign.pause_runs([camp], pause=True) == [("a", proc.pid)]
        deadline = time.time() + 5
        while not campaign.is_paused(proc.pid) and time.time() < deadline:
            time.sleep(0.05)
        assert campaign.campaign_status(camp, 1)[0]["state"] == "paused"
        assert campaign.pause_runs([camp], pause=False) == [("a", proc.pid)]
        deadline = time.time() + 5
        while campaign.is_paused(proc.pid) and time.time() < deadline:
            time.sleep(0.05)
        assert campaign.campaign_status(camp, 1)[0]["state"] == "running"
    finally:
        proc.kill()
        proc.wait()
    assert campaign.trainer_pids(run_dir) == [] and campaign.pause_runs([camp], pause=True) == []


def test_table2_divides_by_the_better_single_task_run_and_shows_the_linear_reading_beside_it():
    """Where a walker has finished single-task runs under both schedules, the ratio takes the better one
    as its denominator (the conservative reading) and gives the ratio to the linear run as /linear."""
    import table2

    walkers = table2.WALKERS

    def run(name, ws, ret, schedule="linear"):
        row = {"global_step": 1000}
        for w in ws:
            row.update({f"return/{w}": ret, f"distance/{w}": 1.0})
        rows = [row]
        return table2.Run(name, "nervenet", list(ws), 0, rows, 1.0, schedule)

    runs = [run("mt", walkers, 1200.0)]
    runs += [run(f"st-{w}", [w], 1000.0) for w in walkers]
    runs += [run(f"st-kl-{w}", [w], 1500.0 if w == "Ostrich" else 800.0, "kl_adaptive") for w in walkers]
    text, mean = table2.tables(runs, last=40)
    row = next(line for line in text.splitlines() if line.startswith("| NerveNet multi-task"))
    assert "1200 (1.0 m), 80% (/linear 120%)" in row  # Ostrich: the KL run is better, 1200 / 1500
    assert row.count("120% (/linear 120%)") == 4  # elsewhere the linear run is the better one
    assert mean == pytest.approx((80 + 4 * 120) / 5)
    assert "| NerveNet (KL-adaptive lr) single-task, seed 0 |" in text
