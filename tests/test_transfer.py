"""Size transfer: MLPAA/MLPP built from a trained MLP, zero-shot evaluation of graph checkpoints on
body sizes they never saw, and the transferred checkpoints' round trip through eval and --init-from."""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import small_model

import mtnerve
from mtnerve.config import config_from_dict
from mtnerve.evaluate import evaluate
from mtnerve.inference import UnsupportedBodyError, init_from_checkpoint, load_policy
from mtnerve.models import build_model
from mtnerve.models.config import ModelConfig
from mtnerve.train import train
from mtnerve.transfer import action_keys, evaluate_random, obs_keys, transfer_checkpoint, transfer_mlp


def transfer_tool():
    """``tools/transfer.py`` as a module (tools/ is not a package)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "tools_transfer", Path(__file__).parent.parent / "tools" / "transfer.py"
    )
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


def body(name: str):
    return gym.make(mtnerve.env_id(name), disable_env_checker=True).unwrapped.morphology


def trained_like_mlp(src, seed: int = 0):
    """An MLP policy for ``src`` with every weight random and of order one (a fresh one's output layer
    is tiny, which would make equal actions an easy test)."""
    torch.manual_seed(seed)
    policy = build_model(ModelConfig(kind="mlp", mlp_layers=[16, 16]), [src])
    with torch.no_grad():
        for p in policy.parameters():
            p.copy_(torch.randn_like(p) * 0.5)
    return policy


@pytest.mark.parametrize("target", ["Centipede-8", "Centipede-12", "CpCentipede-8"])
def test_mlpaa_drives_the_source_joints_exactly_as_the_source_mlp(target):
    """On a larger (or crippled) body whose old observation entries read as the source body's, the
    MLPAA copy gives the source MLP's actions on every actuator the source has, whatever the new
    entries hold, and the source's log stds there."""
    src, dst = body("Centipede-6"), body(target)
    policy = trained_like_mlp(src)
    new = transfer_mlp(policy, 0, dst, "mlpaa")
    rng = np.random.default_rng(1)
    x_src = torch.from_numpy(rng.normal(size=(5, src.obs_dim)).astype(np.float32))
    x_dst = torch.from_numpy(rng.normal(size=(5, dst.obs_dim)).astype(np.float32) * 3)
    where = {k: i for i, k in enumerate(obs_keys(src))}
    for j, k in enumerate(obs_keys(dst)):
        if k in where:
            x_dst[:, j] = x_src[:, where[k]]
    with torch.no_grad():
        a, b = policy([x_src], [0], with_value=False), new([x_dst], [0], with_value=False)
    src_act = {name: i for i, (name, _) in enumerate(action_keys(src))}
    pairs = [(src_act[name], j) for j, (name, _) in enumerate(action_keys(dst)) if name in src_act]
    assert len(pairs) == (src.act_dim if target != "CpCentipede-8" else src.act_dim - 4)
    i, j = map(list, zip(*pairs))
    assert torch.allclose(a.mean[0][:, i], b.mean[0][:, j], atol=1e-6, rtol=0)
    assert torch.equal(a.log_std[0][i], b.log_std[0][j])


def test_a_new_actuator_takes_the_mean_of_its_joint_types_source_rows():
    src, dst = body("Centipede-6"), body("Centipede-8")
    policy = trained_like_mlp(src, seed=2)
    for method in ("mlpaa", "mlpp"):
        new = transfer_mlp(policy, 0, dst, method)
        out_src, out_dst = policy.pi[0][-1], new.pi[0][-1]
        stems = [s for _, s in action_keys(src)]
        for j, (name, stem) in enumerate(action_keys(dst)):
            if name.endswith("_3"):  # torso 3 is new: its hips, ankles and body joints
                rows = [i for i, s in enumerate(stems) if s == stem]
                assert torch.allclose(out_dst.weight[j], out_src.weight[rows].mean(0))
                assert torch.allclose(new.log_std[0][j], policy.log_std[0][rows].mean())
        hidden = [(a, b) for a, b in zip(policy.pi[0], new.pi[0]) if isinstance(a, torch.nn.Linear)][1:-1]
        assert hidden and all(torch.equal(a.weight, b.weight) for a, b in hidden)
    mlpp = transfer_mlp(policy, 0, dst, "mlpp", seed=5)
    first = mlpp.pi[0][0].weight
    assert first.shape == (16, dst.obs_dim) and not torch.equal(first[:, :5], policy.pi[0][0].weight[:, :5])


def test_mlp_transfer_refuses_a_model_of_another_kind():
    src = body("Snake-3")
    graph = build_model(ModelConfig(**small_model("nervenet")), [src])
    with pytest.raises(ValueError, match="transfers a model of kind 'mlp'"):
        transfer_mlp(graph, 0, body("Snake-4"), "mlpaa")


def _tiny_run(tmp_path, kind: str, walker: str, **model):
    cfg = config_from_dict({
        "model": {**small_model(kind), **model}, "env": {"walkers": [walker], "envs_per_walker": 1},
        "ppo": {"steps_per_env": 16, "epochs": 1, "minibatch_size": 16},
        "train": {"total_steps": 16, "checkpoint_every": 1, "progress": False, "seed": 0}, "wandb": {"mode": "disabled"},
    })  # fmt: skip
    run = tmp_path / "-".join([kind, walker, *model])
    train(cfg, run)
    return run


def test_a_nervenet_checkpoint_drives_centipedes_and_snakes_it_never_saw(tmp_path):
    """Trained (briefly) on Centipede-4 only, NerveNet runs zero-shot on Centipede-8, -20 and the
    crippled CpCentipede-8; trained on Snake-3, on Snake-6."""
    centipede, snake = _tiny_run(tmp_path, "nervenet", "Centipede-4"), _tiny_run(tmp_path, "nervenet", "Snake-3")
    for run, target in [
        (centipede, "Centipede-8"),
        (centipede, "Centipede-20"),
        (centipede, "CpCentipede-8"),
        (snake, "Snake-6"),
    ]:
        r = evaluate(run, env_id=mtnerve.env_id(target), episodes=2, max_steps=15)
        assert len(r.returns) == 2 and np.isfinite(r.returns).all() and all(n >= 1 for n in r.lengths)


def test_a_role_embedding_nervenet_drives_a_longer_centipede_and_refuses_a_snake(tmp_path):
    run = _tiny_run(tmp_path, "nervenet", "Centipede-4", role_embedding=True)
    r = evaluate(run, env_id=mtnerve.env_id("Centipede-8"), episodes=1, max_steps=10)
    assert np.isfinite(r.returns).all()
    with pytest.raises(UnsupportedBodyError, match="spine"):
        evaluate(run, env_id=mtnerve.env_id("Snake-4"), episodes=1, max_steps=10)


def test_falls_names_what_ended_each_episode_and_agrees_with_evaluate(tmp_path):
    tool = transfer_tool()
    run = _tiny_run(tmp_path, "nervenet", "Centipede-4")
    rows = tool.episode_falls(run, "Centipede-8", episodes=2, seed=3)
    ref = evaluate(run, env_id=mtnerve.env_id("Centipede-8"), episodes=2, seed=3)
    assert [r["length"] for r in rows] == ref.lengths
    assert [r["distance"] for r in rows] == pytest.approx(ref.distances)
    for r in rows:
        assert list(r["mean_z"]) == [f"torso_{k}" for k in range(4)]
        assert list(r["mean_pitch_deg"]) == [f"body_pitch_{k}" for k in range(1, 4)]
        if r["length"] < 1000:
            assert re.fullmatch(r"torso_\d height \d\.\d\d m|side fold", r["cause"])
    with pytest.raises(ValueError, match="height bands"):
        tool.episode_falls(run, "Snake-4", episodes=1)


def test_a_transferred_mlp_checkpoint_evaluates_and_fine_tunes_on_the_new_body(tmp_path):
    run = _tiny_run(tmp_path, "mlp", "Centipede-4")
    with pytest.raises(UnsupportedBodyError, match="cannot drive body 'Centipede-6'"):
        evaluate(run, env_id=mtnerve.env_id("Centipede-6"), episodes=1, max_steps=5)
    out = tmp_path / "init-mlpaa"
    transfer_checkpoint(run, "Centipede-6", "mlpaa", out)
    loaded = load_policy(out)
    assert [m.name for m in loaded.morphologies] == ["Centipede-6"] and loaded.model_kind == "mlp"
    r = evaluate(loaded, env_id=mtnerve.env_id("Centipede-6"), episodes=1, max_steps=10)
    assert np.isfinite(r.returns).all()
    fresh = build_model(loaded.config.model, loaded.morphologies)
    report = init_from_checkpoint(fresh, out)
    assert report.skipped == [] and all(
        torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), loaded.policy.state_dict().values())
    )


def test_the_random_baseline_draws_uniform_actions_reproducibly():
    a = evaluate_random(mtnerve.env_id("Snake-3"), episodes=2, seed=4, max_steps=30)
    b = evaluate_random(mtnerve.env_id("Snake-3"), episodes=2, seed=4, max_steps=30)
    assert a.returns == b.returns and a.lengths == [30, 30] and a.model == "random"


def test_joint_states_are_what_the_shared_output_network_reads(tmp_path):
    """The output network applied to ``joint_states`` of each actuator's joint gives ``act``'s action
    means, on the training body and on a larger one; an MLP has no joint states."""
    policy = load_policy(_tiny_run(tmp_path, "nervenet", "Centipede-4"))
    rng = np.random.default_rng(0)
    for target in ("Centipede-4", "Centipede-8"):
        m = body(target)
        obs = rng.normal(size=(3, m.obs_dim)).astype(np.float32)
        states = policy.joint_states(obs, m)
        assert states.shape == (3, m.num_nodes("joint"), policy.config.model.hidden)
        with torch.no_grad():
            mean = policy.policy.action_head(torch.as_tensor(states)).squeeze(-1).numpy()[:, m.action_to_joint]
        np.testing.assert_allclose(policy.act(obs, m, low=-np.inf, high=np.inf), mean, rtol=1e-5, atol=1e-6)
    with pytest.raises(UnsupportedBodyError, match="no per-joint states"):
        load_policy(_tiny_run(tmp_path, "mlp", "Centipede-4")).joint_states(obs, body("Centipede-4"))


def test_the_pca_picture_is_drawn_for_two_bodies(tmp_path):
    tool = transfer_tool()
    run = _tiny_run(tmp_path, "nervenet", "Snake-3")
    out = tool.joint_pca(run, ["Snake-3", "Snake-5"], tmp_path / "pca.png", steps=20)
    assert out.stat().st_size > 10_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [tool.joint_role(n) for n in ("left_hip_2", "right_ankle_0", "body_yaw_1", "rot_2")] == [
        "hip",
        "ankle",
        "body",
        "body",
    ]


def test_zero_shot_takes_no_cell_from_an_unfinished_run_and_resumes(tmp_path, capsys):
    """With no source run finished, ``zero-shot`` fills the Random cells alone (``--method mlp`` none),
    says which runs it waits for, leaves every other cell "not yet run", and a rerun adds no cell."""
    tool = transfer_tool()
    (tmp_path / "c6-mlp" / "checkpoints").mkdir(parents=True)  # started, not finished
    argv = ["zero-shot", "--results", str(tmp_path), "--family", "Centipede", "--episodes", "2"]
    cells_path = tmp_path / "zero_shot" / "cells-2ep.jsonl"  # not the study's 100 episodes: beside its files
    assert tool.main([*argv, "--method", "mlp"]) == 0
    assert tool.read_cells(cells_path) == [] and "c6-mlp has not finished" in capsys.readouterr().out
    assert tool.main(argv) == 0
    cells = tool.read_cells(cells_path)
    source, _, targets, _, _ = tool.FAMILIES["Centipede"]
    assert sorted(c["target"] for c in cells) == sorted([source, *targets])
    assert {c["method"] for c in cells} == {"random"} and all(c["episodes"] == 2 for c in cells)
    assert not (tmp_path / "zero_shot" / "cells.jsonl").exists() and not (tmp_path / "zero_shot" / "table.md").exists()
    assert "is not the study's 100" in capsys.readouterr().out
    table = (tmp_path / "zero_shot" / "table-2ep.md").read_text()
    for target in targets:
        row = next(line for line in table.splitlines() if line.startswith(f"| {source} → {target} |"))
        random_cell, *others = row.strip("|").split("|")[1:]
        assert "not yet run" not in random_cell and all("not yet run" in c for c in others)
    assert tool.main(argv) == 0
    assert len(tool.read_cells(cells_path)) == len(cells)


def test_the_adopted_variant_fills_the_papers_column_and_another_is_evaluated_only_when_named(tmp_path, capsys):
    """On the Centipedes the paper's NerveNet column comes from ``c6-nervenet-roles``: a plain ``zero-shot``
    evaluates it there (and waits for the adopted TreeNet), never for the Snakes, and does not wait for
    the contact-observation variant, which only ``--method nervenet_contacts`` evaluates. Columns of
    other variants appear only once they have cells."""
    tool = transfer_tool()
    run = _tiny_run(tmp_path, "nervenet", "Centipede-6", role_embedding=True)
    run.rename(tmp_path / "c6-nervenet-roles")
    (tmp_path / "c6-nervenet-roles" / "finished.json").write_text("{}")
    argv = ["zero-shot", "--results", str(tmp_path), "--family", "Centipede", "--episodes", "1"]
    assert tool.main([*argv, "--method", "random"]) == 0
    assert tool.main(argv) == 0
    out = capsys.readouterr().out
    assert "c6-treenet-roles has not finished" in out and "c6-nervenet-contacts" not in out
    cells = [c for c in tool.read_cells(tmp_path / "zero_shot" / "cells-1ep.jsonl") if c["method"] != "random"]
    source, _, targets, _, _ = tool.FAMILIES["Centipede"]
    assert {c["method"] for c in cells} == {"nervenet_roles"}
    assert sorted(c["target"] for c in cells) == sorted([source, *targets])
    assert all(c["checkpoint"].startswith(str(tmp_path / "c6-nervenet-roles")) for c in cells)
    lines = (tmp_path / "zero_shot" / "table-1ep.md").read_text().splitlines()
    headers = [line for line in lines if line.startswith("| task |")]
    assert headers == ["| task | Random | MLPAA | MLPP | TreeNet | NerveNet |"] * 2  # Centipede, Snake
    c8 = next(line for line in lines if line.startswith(f"| {source} → Centipede-8 |")).strip("|").split("|")
    nervenet = next(c for c in cells if c["target"] == "Centipede-8")
    assert c8[5].strip() == tool._fmt(nervenet) + " [1674.9]" and "not yet run" in c8[4]
    assert tool.main([*argv, "--method", "nervenet_contacts"]) == 0
    assert "c6-nervenet-contacts has not finished" in capsys.readouterr().out


def test_the_finetuning_summary_finds_where_a_trailing_mean_reaches_the_from_scratch_final_return(tmp_path):
    """From-scratch NerveNet on Snake-4 climbs 0, 10, ..., 190 (final: the mean of its last 10 rows, 145);
    a fine-tuned run that climbs 130, 140, ... first has a trailing mean (of up to 10 rows) of at least
    145 at its 4th row (mean 145), step 4 * 512: a fifth of the from-scratch run's 20 * 512 steps. A
    pilot setting's runs (suffix ``-kla``) are judged against the same from-scratch run; a setting
    without any run has no rows."""
    import json

    tool = transfer_tool()

    def write(name: str, returns: list[float], done: bool = True) -> None:
        run = tmp_path / name
        run.mkdir()
        rows = [{"global_step": 512 * (k + 1), "return/Snake-4": r, "distance/Snake-4": r / 25} for k, r in
                enumerate(returns)]  # fmt: skip
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        if done:
            (run / "finished.json").write_text("{}")

    write("s4-scratch-nervenet", [10.0 * k for k in range(20)])
    write("s4-ft-nervenet", [130.0 + 10.0 * k for k in range(20)])
    write("s4-ft-mlpaa", [1.0] * 5)  # its from-scratch MLP has not finished
    write("s4-scratch-mlp", [50.0] * 3, done=False)
    write("s4-ft-nervenet-kla", [100.0] * 12 + [150.0] * 10)  # trailing mean 145 at its 21st row
    assert tool.trailing_means([1.0, 3.0, 5.0], window=2) == [1.0, 2.0, 4.0]
    path = tool.curves(tmp_path, plot=False)
    table = path.read_text()
    # the study's thresholds by default, into summary.md
    assert path.name == "summary.md"
    assert table.splitlines()[0].endswith("| steps to 200 | steps to 380 | steps to 400 | steps to 800 |")
    row = {line.split(" | ")[1]: line.strip("| ").split(" | ") for line in table.splitlines()[2:]}
    assert row["s4-ft-nervenet"][2:7] == ["275.0", "11.00", "2048 (goal 145.0)", "0.200", "10240"]
    assert row["s4-scratch-nervenet"][2:4] == ["145.0", "5.80"]
    assert row["s4-ft-mlpaa"][4] == "from-scratch run not finished"
    assert row["c8-ft-nervenet"][2] == "not yet run"
    assert row["s4-ft-nervenet-kla"][2:6] == ["150.0", "6.00", f"{21 * 512} (goal 145.0)", "1.050"]
    assert row["s4-ft-mlpp-kla"][2] == "not yet run"
    assert not any(name.endswith("-lowlr") for name in row)
    # thresholds add columns after the others: the trailing mean first reaches 150 at the 5th row
    study = path.read_text()
    other = tool.curves(tmp_path, plot=False, thresholds=(150.0, 1000.0))
    assert other.name == "summary-thresholds-150-1000.md" and path.read_text() == study  # the study's is kept
    table = other.read_text()
    assert table.splitlines()[0].endswith("| total steps | steps to 150 | steps to 1000 |")
    row = {line.split(" | ")[1]: line.strip("| ").split(" | ") for line in table.splitlines()[2:]}
    assert row["s4-ft-nervenet"][2:] == ["275.0", "11.00", "2048 (goal 145.0)", "0.200", "10240", f"{5 * 512}",
                                         "not reached"]  # fmt: skip
    not_run = next(line for line in table.splitlines() if "| c8-ft-nervenet |" in line)
    assert not_run.count("|") == table.splitlines()[0].count("|") == 10  # every column, empty ones too


def test_reproduce_refuses_a_results_dir_the_campaigns_do_not_train_into(tmp_path, capsys):
    """The campaigns write results/transfer whatever --results says: rather than train there and then look
    for the runs elsewhere, reproduce stops first and names both."""
    tool = transfer_tool()
    assert tool.main(["reproduce", "--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"--results {tmp_path}" in err and "results/transfer" in err
    assert list(tmp_path.iterdir()) == []
