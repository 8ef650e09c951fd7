"""What a run shows a person (mtnerve/progress.py): the bar's metres per episode and the end-of-run table."""

import json

from mtnerve.progress import bar_text, done_text, plural, summary, summary_from_metrics

WALKERS = ["HalfHumanoid", "Hopper", "Horse", "Ostrich", "Wolf"]


def _row(step, ret, dist, length, names=("Hopper", "Wolf")):
    row = {"global_step": step}
    for n, r, d, steps in zip(names, ret, dist, length):
        row.update({f"return/{n}": r, f"distance/{n}": d, f"length/{n}": steps})
    return row


def test_the_bar_names_every_body_by_its_whole_name():
    """No body's name is cut short ("HalfHu", "Ostric"), and bodies that share a prefix stay apart."""
    row = _row(512, [1.0] * 5, [0.5, 1.5, 2.5, 3.5, 4.5], [10.0] * 5, names=WALKERS)
    assert (
        bar_text(row, WALKERS)
        == "metres per episode: HalfHumanoid 0.50, Hopper 1.50, Horse 2.50, Ostrich 3.50, Wolf 4.50"
    )
    mine = ["my_robot_a", "my_robot_b", "CpCentipede-8"]
    row = _row(512, [1.0] * 3, [0.1, 0.2, 0.3], [10.0] * 3, names=mine)
    assert bar_text(row, mine) == "metres per episode: my_robot_a 0.10, my_robot_b 0.20, CpCentipede-8 0.30"


def test_the_bar_shows_labelled_metres_per_episode_for_bodies_with_a_finished_episode():
    row = _row(256, [40.0, None], [0.213, None], [33.0, None])
    assert bar_text(row, ["Hopper", "Wolf"]) == "metres per episode: Hopper 0.21"
    row = _row(256, [None, None], [None, None], [None, None])
    assert bar_text(row, ["Hopper", "Wolf"]) == "metres per episode: no episode finished yet"


def test_the_summary_gives_each_body_first_and_last_return_metres_and_length():
    """A Wolf whose return falls while its metres rise (the alive bonus) shows both, with the reason."""
    rows = [
        _row(128, [20.0, None], [0.03, None], [20.0, None]),
        _row(256, [25.0, 320.0], [0.05, 0.4], [21.0, 900.0]),
        _row(384, [980.0, 206.0], [0.2, 1.3], [1000.0, 150.0]),
    ]
    text = summary(rows, ["Hopper", "Wolf"], window=10)
    lines = text.splitlines()
    assert "384 env steps" in lines[0] and "last 10 episodes" in lines[0]
    assert lines[1].split() == ["body", "return", "metres", "per", "episode", "episode", "length"]
    assert lines[2].split() == ["Hopper", "20", "→", "980", "0.03", "→", "0.20", "20", "→", "1000"]
    assert lines[3].split() == ["Wolf", "320", "→", "206", "0.40", "→", "1.30", "900", "→", "150"]
    assert "1 per step alive" in text


def test_the_summary_reads_a_runs_metrics_file_and_skips_a_torn_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    rows = [_row(128, [1.0, 2.0], [0.1, 0.2], [10.0, 20.0]), _row(256, [3.0, 4.0], [0.3, 0.4], [30.0, 40.0])]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"global_step": 3')
    assert summary_from_metrics(path, ["Hopper", "Wolf"], 10) == summary(rows, ["Hopper", "Wolf"], 10)
    assert "no episode" in summary([_row(128, [None], [None], [None], names=("Hopper",))], ["Hopper"], 10)


def test_the_closing_line_counts_iterations_and_steps_in_words_that_agree():
    assert done_text(2048, 1, "runs/x") == "done: 2048 env steps in 1 iteration; run dir runs/x"
    assert done_text(4096, 2, "runs/x") == "done: 4096 env steps in 2 iterations; run dir runs/x"
    assert [plural(n, "iteration") for n in (0, 1, 2)] == ["0 iterations", "1 iteration", "2 iterations"]


def test_off_a_terminal_the_progress_is_a_compact_line_every_few_seconds_not_a_redrawn_bar():
    import io

    from mtnerve.progress import LineProgress, progress

    out = io.StringIO()  # not a terminal, as a nohup or campaign log
    assert isinstance(progress(1000, 0, True, file=out), LineProgress)
    now = [0.0]
    line = LineProgress(1000, 200, every=10.0, file=out, clock=lambda: now[0])
    for k in range(8):  # 100 steps a second: one line per 10 s, and one at the end
        now[0] += 1.0
        line.update(100)
        line.set_postfix_str(f"metres per episode: Hopper {k / 10:.2f}")
    assert out.getvalue() == ""
    now[0] += 2.0
    line.update(0)
    line.set_postfix_str("metres per episode: Hopper 0.90")
    line.close()
    lines = out.getvalue().splitlines()
    assert lines == ["step 1000/1000 (100%), 80 steps/s, 0m 00s left | metres per episode: Hopper 0.90"]
    assert all(len(x) < 120 and "\r" not in x for x in lines)
