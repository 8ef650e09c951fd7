"""The command-line tools: learning-curve plots, episode videos, the sweep CLI."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
from helpers import one_env_config

import mtnerve  # noqa: F401
from mtnerve.train import train

REPO = Path(__file__).resolve().parent.parent


def tool(name: str):
    spec = importlib.util.spec_from_file_location(f"tools_{name}", REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # a tool's dataclasses look their module up while being defined
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    cfg = one_env_config(total_steps=192, seed=5)
    train(cfg, run)
    return run


def test_plot_runs_draws_one_panel_per_walker_from_metrics(run, tmp_path):
    out = tmp_path / "curves.png"
    assert tool("plot_runs").main([str(run), str(run), "--out", str(out)]) == 0
    assert out.stat().st_size > 5000
    label, curves = tool("plot_runs").read_run(run, "return")
    assert label.startswith("nervenet (") and set(curves) <= {"Hopper", "Wolf"}
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    for xs, _ in curves.values():
        assert set(xs) <= {r["global_step"] for r in rows}


def test_plot_runs_gives_every_run_one_colour_and_a_legend_entry(run, tmp_path):
    """A run with curves only in a later panel (its Hopper returns relabelled as Wolf's, as a
    single-task Wolf run beside a Hopper run) is in the legend, in a colour of its own."""
    import matplotlib.pyplot as plt

    wolf = tmp_path / "wolf-only"
    wolf.mkdir()
    (wolf / "config.yaml").write_text((run / "config.yaml").read_text())
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    relabel = lambda r: {k.replace("Hopper", "Wolf"): v for k, v in r.items() if "Wolf" not in k}  # noqa: E731
    (wolf / "metrics.jsonl").write_text("".join(json.dumps(relabel(r)) + "\n" for r in rows))
    plot = tool("plot_runs")
    assert set(plot.read_run(run, "return")[1]) == {"Hopper"}  # the fixture's short run finishes Hopper episodes only
    fig = plot.figure([run, wolf])
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [plot.read_run(d, "return")[0] for d in (run, wolf)]
    hopper, wolf_panel = (ax for ax in fig.axes if ax.lines)
    assert (hopper.get_title(), wolf_panel.get_title()) == ("Hopper", "Wolf")
    assert hopper.lines[0].get_color() != wolf_panel.lines[0].get_color()
    assert [h.get_color() for h in fig.legends[0].legend_handles] == [
        hopper.lines[0].get_color(),
        wolf_panel.lines[0].get_color(),
    ]
    plt.close(fig)


def test_plot_runs_fails_cleanly_on_a_folder_without_metrics(tmp_path, capsys):
    assert tool("plot_runs").main([str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "no metrics.jsonl" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_render_writes_a_short_clip(run, tmp_path, suffix):
    render = tool("render")
    if suffix == ".mp4" and not render.ffmpeg_available():
        pytest.skip("imageio-ffmpeg not installed")
    out = tmp_path / f"clip{suffix}"
    argv = ["--checkpoint", str(run), "--env", "mtnerve/Walker-Wolf-v0", "--out", str(out), "--steps", "20",
            "--width", "64", "--height", "48"]  # fmt: skip
    assert render.main(argv) == 0
    assert out.stat().st_size > 100


def test_render_falls_back_to_gif_without_ffmpeg(run, tmp_path, monkeypatch, capsys):
    render = tool("render")
    monkeypatch.setattr(render, "ffmpeg_available", lambda: False)
    out = tmp_path / "clip.mp4"
    argv = ["--checkpoint", str(run), "--xml", str(mtnerve.WALKER_SPECS["Hopper"].xml_path), "--out", str(out),
            "--steps", "10", "--width", "64", "--height", "48"]  # fmt: skip
    assert render.main(argv) == 0
    assert not out.exists() and (tmp_path / "clip.gif").stat().st_size > 100
    assert "writing a GIF instead" in capsys.readouterr().err


def test_render_and_sweep_fail_cleanly_on_a_missing_checkpoint(tmp_path, capsys):
    assert tool("render").main(["--checkpoint", str(tmp_path / "no.pt"), "--env", "mtnerve/Walker-Hopper-v0",
                                "--out", str(tmp_path / "x.gif")]) == 2  # fmt: skip
    assert tool("robustness_sweep").main(["--checkpoint", str(tmp_path / "no.pt"), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert err.count("no such checkpoint") == 2 and "Traceback" not in err


def test_robustness_sweep_cli_writes_results(run, tmp_path):
    out = tmp_path / "sweep"
    argv = ["--checkpoint", str(run), "--walkers", "Hopper", "--episodes", "1", "--out", str(out), "--workers", "1",
            "--grid", "1.0", "--no-study", "--max-steps", "10"]  # fmt: skip
    assert tool("robustness_sweep").main(argv) == 0
    assert {p.name for p in out.iterdir()} >= {"results.csv", "summary.md", "robustness.png", "cells.jsonl"}


def test_multitask_ratio_is_one_for_a_run_against_itself_and_uses_the_last_rows(run, tmp_path, capsys):
    for walker in ("Hopper", "Wolf"):
        (tmp_path / walker).symlink_to(run, target_is_directory=True)
    ratio = tool("multitask_ratio")
    out = tmp_path / "table.md"
    assert ratio.main(["--pair", "self", str(run), str(tmp_path / "{walker}"), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "mean_ratio=1.00"
    assert "| **mean** | | | **100%** |" in out.read_text()
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    last = [r["return/Hopper"] for r in rows if r.get("return/Hopper") is not None][-1]
    assert ratio.final_returns(run, 1)[1]["Hopper"] == pytest.approx(last)


def test_multitask_ratio_shows_a_walker_without_finished_episodes_and_leaves_it_out_of_the_mean(run, tmp_path, capsys):
    short = tmp_path / "short"
    short.mkdir()
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    (short / "metrics.jsonl").write_text("".join(json.dumps({**r, "return/Wolf": None}) + "\n" for r in rows))
    for walker in ("Hopper", "Wolf"):
        (tmp_path / walker).symlink_to(run, target_is_directory=True)
    ratio = tool("multitask_ratio")
    assert ratio.main(["--pair", "short", str(short), str(tmp_path / "{walker}")]) == 0
    out, err = capsys.readouterr()
    assert "| Wolf | – |" in out and "n/a (no finished episode in the multi-task" in out
    assert out.strip().splitlines()[-1] == "mean_ratio=1.00"  # Hopper against itself only
    assert "no finished Wolf episode in the multi-task" in err and "left out of the mean" in err


def test_multitask_ratio_prints_each_pairs_mean_labelled_and_the_first_pairs_as_the_headline(run, tmp_path, capsys):
    half = tmp_path / "half"  # the run's returns halved: a multi-task run at half its single-task return
    half.mkdir()
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    halved = lambda r: {k: v / 2 if k.startswith("return/") and v is not None else v for k, v in r.items()}
    (half / "metrics.jsonl").write_text("".join(json.dumps(halved(r)) + "\n" for r in rows))
    for walker in ("Hopper", "Wolf"):
        (tmp_path / walker).symlink_to(run, target_is_directory=True)
    ratio = tool("multitask_ratio")
    single = str(tmp_path / "{walker}")
    assert ratio.main(["--pair", "NerveNet", str(run), single, "--pair", "MLP Sharing", str(half), single]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-3:] == [
        "mean_ratio[NerveNet]=1.00",
        "mean_ratio[MLP Sharing]=0.50",
        "mean_ratio=1.00",
    ]
    with pytest.raises(SystemExit):  # two pairs of one label would print two lines of one key
        ratio.main(["--pair", "x", str(run), single, "--pair", "x", str(half), single])
    assert "a label of its own" in capsys.readouterr().err


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:  # gone already
        return ""


def test_a_sigterm_stops_the_sweep_and_its_workers(run, tmp_path):
    """SIGTERM (a scheduler, ``kill``) ends the sweep as Ctrl-C does: exit 130, no worker left running."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "sweep"
    proc = subprocess.Popen([sys.executable, str(REPO / "tools" / "robustness_sweep.py"), "--checkpoint", str(run),
                             "--walkers", "Hopper", "Wolf", "--episodes", "2", "--out", str(out), "--workers", "2"],
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.time() + 120
    workers: list[int] = []
    while time.time() < deadline and len(workers) < 2:  # the pool is up once both workers exist
        time.sleep(0.5)
        found = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        # the pool's workers, not multiprocessing's resource tracker (which ends once its parent has)
        workers = [int(x) for x in found if "spawn_main" in _cmdline(int(x))]
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "rerun the same command" in err
    time.sleep(1.0)
    alive = []
    for pid in workers:
        try:
            os.kill(pid, 0)
            alive.append(pid)
        except ProcessLookupError:
            pass
    assert len(workers) == 2 and alive == []


def test_multitask_ratio_refuses_a_pattern_without_walker_and_a_missing_run(run, tmp_path, capsys):
    ratio = tool("multitask_ratio")
    with pytest.raises(SystemExit):
        ratio.main(["--pair", "x", str(run), str(tmp_path / "single")])
    assert "{walker}" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no metrics.jsonl"):
        ratio.main(["--pair", "x", str(run), str(tmp_path / "missing-{walker}")])


def _venv_with_logging_pip(path: Path) -> Path:
    """A venv whose Python is this one (torch, and mtnerve installed from this checkout) except that
    ``python -m pip`` only logs its arguments and exits with $FAKE_PIP_RC: the real editable install takes a
    minute and would rewrite the venv these tests run in."""
    (path / "bin").mkdir(parents=True)
    python = path / "bin" / "python"
    python.write_text(
        "#!/usr/bin/env bash\n"
        'if [ "${1:-}" = -m ] && [ "${2:-}" = pip ]; then\n'
        f'    echo "${{*:3}}" >> {path}/pip.log\n'
        '    exit "${FAKE_PIP_RC:-0}"\n'
        "fi\n"
        f'exec {sys.executable} "$@"\n'
    )
    python.chmod(0o755)
    return path


def test_setup_env_installs_once_and_again_only_when_what_the_install_depends_on_changed(tmp_path):
    import importlib.util
    import os
    import subprocess

    if Path(importlib.util.find_spec("mtnerve").origin).resolve() != REPO / "mtnerve" / "__init__.py":
        pytest.skip("mtnerve is not installed from this checkout (a wheel test?)")
    venv = _venv_with_logging_pip(tmp_path / "venv")
    stamp, log = venv / ".mtnerve-install-stamp", venv / "pip.log"

    def setup(pip_rc: int = 0) -> subprocess.CompletedProcess:
        env = {**os.environ, "MTNERVE_VENV": str(venv), "FAKE_PIP_RC": str(pip_rc)}
        cmd = ["bash", str(REPO / "tools" / "setup_env.sh")]
        return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)

    first = setup()
    assert first.returncode == 0, first.stderr
    assert (
        first.stderr == f"setup_env: installing mtnerve into {venv} (first time: no stamp of an earlier install) ...\n"
    )
    assert log.read_text() == "install -q -e .[dev,bench]\n" and stamp.is_file()
    again = setup()
    assert (again.returncode, again.stdout, again.stderr) == (0, "", "") and log.read_text().count("install") == 1

    recorded = json.loads(stamp.read_text())
    stamp.write_text(json.dumps({**recorded, "pyproject.toml": "0" * 64}))  # as an edit of pyproject.toml leaves it
    changed = setup(pip_rc=1)  # and this install fails: the stamp stays stale, so the next call tries again
    assert changed.returncode == 1 and "(pyproject.toml changed) ..." in changed.stderr
    assert log.read_text().count("install") == 2 and json.loads(stamp.read_text())["pyproject.toml"] == "0" * 64
    retried = setup()
    assert retried.returncode == 0 and "(pyproject.toml changed) ..." in retried.stderr
    assert log.read_text().count("install") == 3 and json.loads(stamp.read_text()) == recorded
    assert setup().stderr == ""


def test_bench_scaling_splits_the_configs_own_envs_when_every_rank_count_divides_them():
    bench = tool("bench_scaling")
    for wanted, ranks in [(8, [1, 2]), (8, [1, 2, 4, 8, 16]), (5, [1, 2, 3]), (1, [1])]:
        envs = bench.envs_for(wanted, ranks)
        assert envs >= wanted and all(envs % k == 0 for k in ranks)
        assert envs - math.lcm(*ranks) < wanted  # the smallest such count
    assert bench.envs_for(8, [1, 2]) == 8 == bench.config_envs(REPO / "configs/nervenet_multitask.yaml")


def test_table3_combines_sweeps_and_its_gap_is_the_difference_of_the_two_models_averages(tmp_path, capsys):
    """Two sweeps in two folders (a NerveNet checkpoint that keeps 90% under the study's perturbations and
    60% when the whole of Horse, Wolf or Ostrich is heavier, an MLP Sharing one that keeps 40% under all):
    the section lists both, and the last line is 90 − 40 = 50 points for mass and strength, and for the
    whole-body mass (0.9 · 2 + 0.6 · 3) / 5 − 0.4 = 32 points (Hopper and HalfHumanoid's whole body is
    the study's)."""
    from mtnerve.robustness import STUDY_LEVELS, STUDY_MASS_BODIES

    table3 = tool("table3")
    for name, model, keep, whole in (("nn", "nervenet", 0.9, 0.6), ("mlp", "mlp_sharing", 0.4, 0.4)):
        cells = []
        for walker, levels in STUDY_LEVELS.items():
            parts = STUDY_MASS_BODIES.get(walker)
            places = [(1.0, 1.0, None, 1.0)] + [(f, 1.0, parts, keep) for f in levels["mass"]]
            places += [(1.0, f, None, keep) for f in levels["strength"]]
            places += [(f, 1.0, None, whole) for f in levels["mass"] if parts]
            for m, s, bodies, kept in places:
                r = 1000.0 * kept
                cells.append({"checkpoint": f"/r/{name}/checkpoints/ckpt_0000001.pt", "model": model, "walker": walker, "mass": m,
                              "mass_bodies": bodies and list(bodies), "strength": s, "episodes": 2, "seed": 0,
                              "max_steps": None, "mean": r, "std": 0.0, "returns": [r, r], "lengths": [1000, 1000],
                              "distances": [1.0, 1.0]})  # fmt: skip
        (tmp_path / "sweeps" / name).mkdir(parents=True)
        (tmp_path / "sweeps" / name / "cells.jsonl").write_text("".join(json.dumps(c) + "\n" for c in cells))
    doc = tmp_path / "RESULTS.md"
    doc.write_text("before\n<!-- table3:begin -->\nold\n<!-- table3:end -->\nafter\n")
    assert table3.main([str(tmp_path / "sweeps"), "--doc", str(doc)]) == 0
    text = doc.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old" not in text
    assert text.count("| nervenet (nn) | 90.0% | 90.0% | 90.0% | 90.0% | 90.0% | 90.0% ± 0.0 |") == 2
    assert "| nervenet (nn) | 90.0% | 90.0% | 60.0% | 60.0% | 60.0% | 72.0% ± 0.0 |" in text  # HalfH, Hopper first
    assert text.count("| mlp_sharing (mlp) | 40.0% |") == 3
    assert capsys.readouterr().out.splitlines()[-1] == "nervenet_minus_mlp_sharing=50.0 50.0 32.0"
    # Horse, Wolf and Ostrich alone, into a section of another name: the averages are over those three.
    doc.write_text("<!-- hwo:begin -->\n<!-- hwo:end -->\n" + doc.read_text())
    args = [str(tmp_path / "sweeps"), "--walkers", "Horse", "Wolf", "Ostrich", "--doc", str(doc), "--section", "hwo"]
    assert table3.main(args) == 0
    hwo = doc.read_text().split("<!-- hwo:end -->")[0]
    assert (
        "| nervenet (nn) | 60.0% | 60.0% | 60.0% | 60.0% ± 0.0 |" in hwo and "| model | Horse | Ostrich | Wolf |" in hwo
    )
    assert capsys.readouterr().out.splitlines()[-1] == "nervenet_minus_mlp_sharing=50.0 50.0 20.0"
    assert "| nervenet (nn) | 90.0% | 90.0% | 60.0% |" in doc.read_text()  # the table3 section is untouched


def test_dp_learning_check_paired_difference_matches_the_statistics_module():
    import statistics

    diffs = [-96.0, -189.0, -350.0, 40.0]
    mean, se = tool("dp_learning_check").paired(diffs)
    assert mean == pytest.approx(statistics.mean(diffs))
    assert se == pytest.approx(statistics.stdev(diffs) / math.sqrt(len(diffs)))
    assert math.isnan(tool("dp_learning_check").paired([3.0])[1])  # one seed has no spread


def test_gait_check_standard_replay_matches_evaluate_and_finer_integration_keeps_the_control_step(run, capsys):
    from mtnerve.evaluate import evaluate
    from mtnerve.inference import load_policy

    gait = tool("gait_check")
    policy = load_policy(run)
    env = "mtnerve/Walker-Hopper-v0"
    ref = evaluate(policy, env, episodes=2, seed=3)
    std = gait.replay(policy, env, "standard", episodes=2, seed=3, contacts=True)
    assert (std.ret, std.length, std.distance) == pytest.approx(
        (ref.mean_return, ref.mean_length, ref.mean_distance), rel=1e-9
    )
    assert std.speed == pytest.approx(sum(ref.distances) / (sum(ref.lengths) * ref.dt))
    assert 0.0 <= std.flight <= 1.0 and std.slip >= 0.0
    with pytest.raises(ValueError, match="substeps"):
        gait.replay(policy, env, "bad", substeps=0)
    assert gait.main(["--checkpoint", str(run), "--env", env, "--substeps", "2", "--friction", "0.5"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("speed_ratio_finest=") and math.isfinite(float(last.split("=")[1]))


def test_run_stats_window_and_at_read_metrics_as_a_direct_reading_does(run, capsys):
    stats = tool("run_stats")
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r["global_step"] for r in rows]
    lo, hi = steps[1], steps[-1]
    direct = [r["approx_kl"] for r in rows if lo <= r["global_step"] <= hi]
    assert stats.window_mean(rows, "approx_kl", lo, hi) == (pytest.approx(sum(direct) / len(direct)), len(direct))
    assert stats.value_at(rows, "entropy", steps[1] + 1) == (rows[1]["entropy"], steps[1])
    assert math.isnan(stats.value_at(rows, "entropy", steps[0] - 1)[0])
    assert stats.main(["at", str(run), "--key", "entropy", "--step", str(steps[-1])]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"entropy={rows[-1]['entropy']:.4g}"
    assert stats.main(["window", str(run), "--key", "no_such_metric"]) == 2
    assert "no metric 'no_such_metric'" in capsys.readouterr().err


def test_run_stats_std_is_the_policys_log_std_and_full_counts_time_limit_episodes(run, tmp_path):
    import torch

    from mtnerve.inference import load_policy

    stats = tool("run_stats")
    policy = load_policy(run).policy
    stds = stats.action_stds(run)
    assert list(stds) == [m.name for m in policy.morphologies]
    for m in policy.morphologies:
        assert stds[m.name] == pytest.approx(torch.exp(policy.log_std).expand(m.act_dim).tolist())
    cells = tmp_path / "cells.jsonl"
    rows = [{"walker": "Hopper", "mass": 1.0, "strength": 1.0, "lengths": [1000, 40, 1000]},
            {"walker": "Hopper", "mass": 1.0, "strength": 1.0, "mass_bodies": ["torso"], "lengths": [1000, 1000, 1000]},
            {"walker": "Wolf", "mass": 1.2, "strength": 1.0, "lengths": [300, 999, 12]}]  # fmt: skip
    cells.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert [(c["walker"], full, n) for c, full, n in stats.full_episodes(cells)] == [
        ("Hopper", 2, 3), ("Hopper", 3, 3), ("Wolf", 0, 3)
    ]  # fmt: skip
    assert [full for _, full, _ in stats.full_episodes(cells, mass=1.0, mass_bodies=[])] == [2]
    assert [full for _, full, _ in stats.full_episodes(cells, mass_bodies=["torso"])] == [3]
