"""What a training run shows a person: the progress bar's figures and the per-body summary at the end.

The return is a poor sign of progress early in a run: it counts 1 per step alive, so a four-legged body
that stands still for 1000 steps earns about 1000, and its first learned gait (a lunge that falls after
about 100 steps) returns less while it goes further. The bar therefore shows the metres each body's
torso travelled per episode, which rises for every body as it learns to move; the summary gives both,
from the first iteration to the last, with the episode length.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from tqdm import tqdm


def bar_text(row: dict[str, Any], names: list[str]) -> str:
    """The progress bar's postfix for one metrics row: the metres per episode of each body that has
    finished an episode, by its whole name, e.g. ``metres per episode: HalfHumanoid 0.21, Wolf 1.30``
    (tqdm shows the speed; a line wider than the terminal is cut at its end, not wrapped)."""
    metres = [f"{n} {row[f'distance/{n}']:.2f}" for n in names if _number(row.get(f"distance/{n}"))]
    return "metres per episode: " + ", ".join(metres) if metres else "metres per episode: no episode finished yet"


class LineProgress:
    """The progress of a run whose output is not a terminal (``nohup``, a campaign's log): one compact line
    every ``every`` seconds, and one at the end, instead of a bar redrawn in place::

        step 12288/150000 (8%), 412 steps/s, 5m 34s left | metres per episode: Hopper 0.03, Wolf 0.41

    It takes the calls a tqdm bar takes (``update``, ``set_postfix_str``, ``close``)."""

    def __init__(self, total: int, initial: int = 0, every: float = 10.0, file: IO[str] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        self.total, self.n, self.every = total, initial, every
        self.file = file if file is not None else sys.stderr
        self.clock = clock
        self.start_n, self.start = initial, clock()
        self.last_print = self.start
        self.printed_n = initial
        self.postfix = ""

    def update(self, steps: int) -> None:
        self.n += steps

    def set_postfix_str(self, text: str) -> None:
        self.postfix = text
        if self.clock() - self.last_print >= self.every:
            self._print()

    def _print(self) -> None:
        now = self.clock()
        rate = (self.n - self.start_n) / max(now - self.start, 1e-9)
        left = (self.total - self.n) / rate if rate > 0 else math.inf
        eta = f"{int(left // 60)}m {int(left % 60):02d}s left" if math.isfinite(left) else "time left unknown"
        share = 100.0 * self.n / self.total if self.total else 100.0
        line = f"step {self.n}/{self.total} ({share:.0f}%), {rate:.0f} steps/s, {eta}"
        print(line + (f" | {self.postfix}" if self.postfix else ""), file=self.file, flush=True)
        self.last_print, self.printed_n = now, self.n

    def close(self) -> None:
        if self.n != self.printed_n:  # the end, unless the last line already showed it
            self._print()


def progress(total: int, initial: int, enabled: bool, file: IO[str] | None = None):
    """The run's progress display: tqdm's bar on a terminal, :class:`LineProgress` otherwise, nothing if
    not ``enabled`` (a disabled tqdm bar, which takes the same calls)."""
    file = file if file is not None else sys.stderr
    if enabled and not (hasattr(file, "isatty") and file.isatty()):
        return LineProgress(total, initial, file=file)
    return tqdm(total=total, initial=initial, unit="step", disable=not enabled, dynamic_ncols=True, file=file)


def plural(count: int, noun: str) -> str:
    """``1 iteration``, ``2 iterations``, ``0 iterations``: a count with its noun, in the singular for one."""
    return f"{count} {noun}" if count == 1 else f"{count} {noun}s"


def done_text(global_step: int, iterations: int, run_dir: str | Path) -> str:
    """The line that ends ``mtnerve train``: ``done: 2048 env steps in 1 iteration; run dir runs/x``."""
    return f"done: {plural(global_step, 'env step')} in {plural(iterations, 'iteration')}; run dir {run_dir}"


def summary(rows: list[dict[str, Any]], names: list[str], window: int) -> str:
    """A table of each body's return, metres per episode and episode length, first iteration → last,
    each the mean of the last ``window`` finished episodes at that iteration (``metrics.jsonl`` rows)."""

    def first_and_last(key: str, fmt: str) -> str:
        values = [r[key] for r in rows if _number(r.get(key))]
        return f"{values[0]:{fmt}} → {values[-1]:{fmt}}" if values else "no episode"

    header = ("body", "return", "metres per episode", "episode length")
    table = [header] + [
        (n, first_and_last(f"return/{n}", ".0f"), first_and_last(f"distance/{n}", ".2f"),
         first_and_last(f"length/{n}", ".0f"))
        for n in names
    ]  # fmt: skip
    widths = [max(len(line[i]) for line in table) for i in range(len(header))]
    steps = rows[-1].get("global_step") if rows else 0
    lines = [f"Per body at {steps} env steps, from the first iteration with a finished episode to the last "
             f"(each the mean of the last {window} episodes):"]  # fmt: skip
    lines += ["  " + "  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip() for line in table]
    lines.append("  The return counts 1 per step alive: a body that learns to walk may return less at first, as it")
    lines.append("  falls sooner while it goes further. The metres say whether it moves.")
    return "\n".join(lines)


def summary_from_metrics(path: str | Path, names: list[str], window: int) -> str:
    """:func:`summary` of a run's ``metrics.jsonl`` (every iteration of every session of the run)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line torn by a kill
    return summary(rows, names, window)


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


__all__ = ["bar_text", "done_text", "plural", "summary", "summary_from_metrics"]
