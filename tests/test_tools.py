"""The command-line tools: learning-curve plots, episode videos, the sweep CLI."""

import importlib.util
import json
from pathlib import Path

import pytest
from helpers import one_env_config

import mtnerve  # noqa: F401
from mtnerve.train import train

REPO = Path(__file__).resolve().parent.parent


def tool(name: str):
    spec = importlib.util.spec_from_file_location(f"tools_{name}", REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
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


def test_multitask_ratio_refuses_a_pattern_without_walker_and_a_missing_run(run, tmp_path, capsys):
    ratio = tool("multitask_ratio")
    with pytest.raises(SystemExit):
        ratio.main(["--pair", "x", str(run), str(tmp_path / "single")])
    assert "{walker}" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no metrics.jsonl"):
        ratio.main(["--pair", "x", str(run), str(tmp_path / "missing-{walker}")])
