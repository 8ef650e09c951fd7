"""A campaign: a list of training runs walked in order, resumable at any moment.

    python tools/campaign.py run configs/campaigns/table2.yaml [--jobs 2]
    python tools/campaign.py status configs/campaigns/table2.yaml
    python tools/campaign.py run configs/campaigns/table2.yaml configs/campaigns/examples.yaml --jobs 2
    python tools/campaign.py pause configs/campaigns/table2.yaml     # SIGSTOP its training processes
    python tools/campaign.py unpause configs/campaigns/table2.yaml   # and SIGCONT them

Several campaign files form one queue, in the order given: a run of a later file starts only when no
run of an earlier one can (every earlier run is finished, training, waiting for its ``init_from`` or
failed), so the first campaign keeps its priority and a job it leaves idle goes to the next.

``run`` starts every run of the campaign file that has not finished, resumes the ones that stopped
(from their newest checkpoint) and skips the finished ones; with ``--jobs K`` it keeps K runs going
at once, each a ``mtnerve train`` process of its own. It is idempotent and safe to kill with SIGKILL
at any moment: a training process dies with the campaign (``PR_SET_PDEATHSIG``), every run is
resumable from its newest checkpoint, and a run still held by another campaign process (an exclusive
``flock`` on its directory's lock file, held by the training process itself) is left to it.

One version of the training code per run. A new run records the campaign file's ``commit`` (or, if
it names none, ``HEAD``) in its ``campaign.json`` and trains from that commit's ``mtnerve/``,
``morphologies/`` and ``configs/``, extracted with ``git archive`` under
``runs/.campaign-code/<commit>/`` — never from the working tree, so editing (or committing) the code
while the campaign runs changes no run already started, and a fresh clone resumes each run with the
exact code that began it. A pinned ``commit`` gives every run of the campaign the same code.

A run directory under the campaign's ``results_dir`` holds what training writes (``config.yaml``,
``metrics.jsonl``, ``checkpoints/`` with only the newest checkpoint: ``train.keep_checkpoints=1``),
``campaign.json`` (commit, command, config source) and, once done, ``finished.json`` (steps, wall
time, final returns). Commit the directory; ``train.log`` and the lock file are ignored by git.
"""

from __future__ import annotations

import argparse
import ctypes
import fcntl
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parent.parent
CODE_CACHE = REPO / "runs" / ".campaign-code"
LOCK_NAME = ".campaign.lock"
POLL_S = 10.0
# The training process's entry point: mtnerve's CLI imported from the code snapshot given as its first
# argument. An editable install puts a finder ahead of sys.path that would import the working tree's
# mtnerve instead, so that finder is dropped first.
BOOTSTRAP = (
    "import sys; sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, '__module__', '').startswith('__editable__')]; "
    "sys.path.insert(0, sys.argv.pop(1)); import mtnerve; print('mtnerve code:', mtnerve.__file__, flush=True); "
    "from mtnerve.cli import main; sys.exit(main(sys.argv[1:]))"
)


class CampaignError(RuntimeError):
    """A campaign file or run directory that cannot be used; the message names what and why."""


# ---------------------------------------------------------------------- the campaign file
@dataclass
class RunSpec:
    name: str
    config: Path
    seed: int
    overrides: list[str] = field(default_factory=list)
    est_sps: float | None = None  # steps/s to expect before the run has measured its own
    init_from: Path | None = None  # a run dir or checkpoint whose weights a new run starts from (fine-tuning)

    def fresh_args(self, run_dir: Path, code: Path) -> list[str]:
        """A new run's training arguments; a config inside the repository is read from the code snapshot."""
        config = code / self.config.relative_to(REPO) if self.config.is_relative_to(REPO) else self.config
        if not config.is_file():
            raise CampaignError(f"{self.config.relative_to(REPO)} is not in the commit {code.name[:12]}")
        return [
            "--config", str(config), "--run-dir", str(run_dir), "--seed", str(self.seed),
            *(["--init-from", str(self.init_from)] if self.init_from else []),
            *self.overrides, "train.keep_checkpoints=1", "train.progress=false",
        ]  # fmt: skip


@dataclass
class Campaign:
    path: Path
    results_dir: Path
    runs: list[RunSpec]
    commit: str | None = None  # the code every new run trains with; None: HEAD when the run starts

    def run_dir(self, spec: RunSpec) -> Path:
        return self.results_dir / spec.name


def load_campaign(path: str | Path) -> Campaign:
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise CampaignError(f"{path}: cannot read the campaign file ({exc})") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("runs"), list) or not raw["runs"]:
        raise CampaignError(f"{path}: a campaign file is a mapping with results_dir and a non-empty list runs")
    unknown = set(raw) - {"results_dir", "runs", "commit"}
    if unknown:
        raise CampaignError(f"{path}: unknown keys {sorted(unknown)} (allowed: results_dir, runs, commit)")
    if "results_dir" not in raw:
        raise CampaignError(f"{path}: results_dir is missing")
    runs, seen = [], set()
    for i, entry in enumerate(raw["runs"]):
        where = f"{path}: runs[{i}]"
        if not isinstance(entry, dict) or "name" not in entry or "config" not in entry:
            raise CampaignError(f"{where}: each run needs a name and a config")
        allowed = {"name", "config", "seed", "overrides", "est_sps", "init_from"}
        if extra := set(entry) - allowed:
            raise CampaignError(f"{where}: unknown keys {sorted(extra)} (allowed: {', '.join(sorted(allowed))})")
        name = str(entry["name"])
        if name in seen or "/" in name or name.startswith("."):
            raise CampaignError(f"{where}: run name {name!r} is repeated or not a plain directory name")
        seen.add(name)
        config = REPO / entry["config"]
        if not config.is_file():
            raise CampaignError(f"{where}: config {entry['config']} does not exist")
        overrides = entry.get("overrides", [])
        if not isinstance(overrides, list) or not all(isinstance(o, str) and "=" in o for o in overrides):
            raise CampaignError(f"{where}: overrides must be a list of key=value strings")
        init_from = REPO / entry["init_from"] if entry.get("init_from") else None  # may not exist yet: checked at start
        runs.append(RunSpec(name, config, int(entry.get("seed", 0)), overrides, entry.get("est_sps"), init_from))
    commit = None
    if raw.get("commit") is not None:
        try:
            commit = git("rev-parse", "--verify", f"{raw['commit']}^{{commit}}")
        except subprocess.CalledProcessError:
            raise CampaignError(f"{path}: commit {raw['commit']} is not a commit of this repository") from None
    return Campaign(path, REPO / raw["results_dir"], runs, commit)


# ---------------------------------------------------------------------- one run's state on disk
def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _write_json(path: Path, obj: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def metrics_rows(run_dir: Path) -> list[dict[str, Any]]:
    rows = []
    try:
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    except OSError:
        return rows
    for line in lines:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line torn by a kill; training rewrites it on resume
    return rows


def target_steps(run_dir: Path) -> int | None:
    """The run's total env steps as training rounds them (whole control steps of every env)."""
    try:
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
        envs = cfg["env"]["envs_per_walker"] * (len(cfg["env"]["walkers"]) + len(cfg["env"].get("xml_files") or []))
        return math.ceil(cfg["train"]["total_steps"] / envs) * envs
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        return None


def has_checkpoint(run_dir: Path) -> bool:
    return any((run_dir / "checkpoints").glob("ckpt_*.pt"))


def init_ready(path: Path) -> bool:
    """Whether a fine-tuning run can start from ``path``: a checkpoint file, a finished campaign run,
    or a directory of checkpoints that no campaign is training."""
    if path.is_file():
        return True
    if (path / "campaign.json").is_file():
        return (path / "finished.json").is_file()
    return has_checkpoint(path)


def try_lock(run_dir: Path) -> int | None:
    """An fd holding the run's exclusive lock, or None when another process holds it."""
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def is_running(run_dir: Path) -> bool:
    if not (run_dir / LOCK_NAME).exists():
        return False
    fd = try_lock(run_dir)
    if fd is None:
        return True
    os.close(fd)
    return False


def trainer_pids(run_dir: Path) -> list[int]:
    """The training processes holding ``run_dir``'s lock file open (Linux: read from ``/proc``)."""
    lock = (run_dir / LOCK_NAME).resolve()
    out = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes()
            if b"mtnerve.cli" not in cmdline:  # the runner holds the lock file too; only its child trains
                continue
            if any(os.readlink(fd) == str(lock) for fd in (proc / "fd").iterdir()):
                out.append(int(proc.name))
        except OSError:  # a process that ended meanwhile, or one we may not inspect
            continue
    return sorted(out)


def is_paused(pid: int) -> bool:
    """Whether process ``pid`` is stopped (by SIGSTOP: state T in ``/proc/<pid>/stat``)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] in ("T", "t")


def pause_runs(campaigns: list[Campaign], pause: bool) -> list[tuple[str, int]]:
    """SIGSTOP (``pause``) or SIGCONT every training process of the campaigns' running runs: a
    benchmark or a sweep gets the cores while the runs wait, losing nothing (the runner waits on a
    stopped child as on a running one). Returns ``(run, pid)`` of each process signalled."""
    done = []
    for campaign in campaigns:
        for spec in campaign.runs:
            for pid in trainer_pids(campaign.run_dir(spec)):
                os.kill(pid, signal.SIGSTOP if pause else signal.SIGCONT)
                done.append((spec.name, pid))
    return done


# ---------------------------------------------------------------------- code snapshots
def git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], check=True, capture_output=True, text=True).stdout.strip()


SNAPSHOT_PARTS = ("mtnerve", "morphologies", "configs")


def code_snapshot(commit: str) -> Path:
    """``mtnerve/``, ``morphologies/`` and ``configs/`` of ``commit``, extracted once under ``runs/.campaign-code``.

    A snapshot made with fewer parts (an older campaign) gets the missing ones added in place, keeping
    its kernel build; the ``.parts`` file says what a finished extraction holds."""
    dest = CODE_CACHE / commit
    marker = dest / ".parts"
    if marker.is_file() and marker.read_text().split() == list(SNAPSHOT_PARTS):
        return dest
    target = dest if dest.is_dir() else CODE_CACHE / f".{commit}.{os.getpid()}"
    missing = [p for p in SNAPSHOT_PARTS if not (target / p).is_dir()]
    target.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", commit, *missing],
                             check=True, capture_output=True).stdout  # fmt: skip
    subprocess.run(["tar", "-x", "-C", str(target)], input=archive, check=True)
    (target / ".parts").write_text(" ".join(SNAPSHOT_PARTS) + "\n")
    if target != dest:
        try:
            os.rename(target, dest)
        except OSError:  # another campaign process extracted it first
            subprocess.run(["rm", "-rf", str(target)], check=True)
    return dest


def hold_snapshot(code: Path) -> int:
    """An fd holding a shared lock on the snapshot, for a training process to inherit.

    Its kernel build (``.torch_extensions``) is guarded by torch's lock file, which a process killed
    mid-build leaves behind, stalling every later build for ever. When no live process holds the
    snapshot (the exclusive lock is free), such lock files are stale and are removed first."""
    fd = os.open(code / ".users", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        for stale in (code / ".torch_extensions").glob("*/lock"):
            stale.unlink(missing_ok=True)
    except BlockingIOError:
        pass  # other training processes use it: a lock file there may be a live build
    fcntl.flock(fd, fcntl.LOCK_SH)
    return fd


def _shown(path: Path) -> str:
    """A path as the campaign records it: relative to the repository where it lies inside."""
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def _die_with_parent() -> None:
    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


@dataclass
class Child:
    spec: RunSpec
    run_dir: Path
    proc: subprocess.Popen
    lock_fd: int
    started: float


def start_run(campaign: Campaign, spec: RunSpec, lock_fd: int) -> Child:
    run_dir = campaign.run_dir(spec)
    info_path = run_dir / "campaign.json"
    info = _read_json(info_path)
    if has_checkpoint(run_dir):
        if info is None:
            raise CampaignError(f"{run_dir}: has checkpoints but no campaign.json, so its code version is unknown")
        args = ["--resume", str(run_dir)]
    else:  # a new run (or one killed before its first checkpoint): the campaign's commit, else HEAD's
        commit = campaign.commit or git("rev-parse", "HEAD")
        dirty = subprocess.run(["git", "-C", str(REPO), "diff", "--quiet", commit, "--", "mtnerve", "morphologies", "configs"]).returncode != 0  # fmt: skip
        if spec.init_from is not None and not init_ready(spec.init_from):
            raise CampaignError(f"init_from {_shown(spec.init_from)} is not ready: a campaign run must have finished, "
                                "another directory must hold a checkpoint")  # fmt: skip
        args = spec.fresh_args(run_dir, code_snapshot(commit))
        info = {
            "name": spec.name,
            "commit": commit,
            "config": _shown(spec.config),
            "seed": spec.seed,
            "overrides": spec.overrides,
            "started": datetime.now(UTC).isoformat(timespec="seconds"),
            "note": "trained from the commit's code and config (git archive), not the working tree"
            + (", which differed from it in mtnerve/, morphologies/ or configs/" if dirty else ""),
        }
        info["command"] = "mtnerve train " + " ".join(_shown(Path(a)) if a.startswith("/") else a for a in args)
        _write_json(info_path, info)
    code = code_snapshot(info["commit"])
    env = dict(os.environ)
    env["TORCH_EXTENSIONS_DIR"] = str(code / ".torch_extensions")  # the commit's kernels, built once
    env.setdefault("WANDB_MODE", "disabled")
    env.setdefault("MUJOCO_GL", "egl")
    users_fd = hold_snapshot(code)
    log = open(run_dir / "train.log", "a")
    log.write(f"\n=== {datetime.now(UTC).isoformat(timespec='seconds')} code {info['commit'][:12]}: {' '.join(args)}\n")
    log.flush()
    proc = subprocess.Popen(
        [sys.executable, "-c", BOOTSTRAP, str(code), "train", *args],
        cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        pass_fds=(lock_fd, users_fd),  # the training process holds the run's lock as long as it lives
        preexec_fn=_die_with_parent,
    )  # fmt: skip
    log.close()
    os.close(users_fd)  # the training process holds the snapshot now
    return Child(spec, run_dir, proc, lock_fd, time.time())


def finish_run(child: Child, rc: int) -> str:
    """Write ``finished.json`` when the run reached its total; say how the process ended."""
    os.close(child.lock_fd)
    rows = metrics_rows(child.run_dir)
    target = target_steps(child.run_dir)
    done = rows[-1]["global_step"] if rows else 0
    if rc != 0 or target is None or done < target or not has_checkpoint(child.run_dir):
        return f"stopped (exit {rc}, {done}/{target} steps; see {child.run_dir / 'train.log'})"
    last = rows[-1]
    # A run whose pinned code predates portable paths wrote this machine's own (its MJCF files, its
    # bodies' sources): make them portable before the run is committed.
    subprocess.run([sys.executable, str(REPO / "tools" / "portable_results.py"), str(child.run_dir)],
                   stdout=subprocess.DEVNULL, check=False)  # fmt: skip
    _write_json(child.run_dir / "finished.json", {
        "global_step": done,
        "iterations": last["iteration"],
        "train_seconds": last.get("time/total_s"),
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        "final": {k: v for k, v in last.items() if k.split("/")[0] in ("return", "length", "distance")},
    })  # fmt: skip
    return f"finished ({done} steps, {(last.get('time/total_s') or 0) / 3600:.2f} h of training)"


# ---------------------------------------------------------------------- run / status
def run_campaign(campaigns: Campaign | list[Campaign], jobs: int) -> int:
    """Train the runs of ``campaigns`` (one queue, in order) ``jobs`` at a time until none is left."""
    campaigns = [campaigns] if isinstance(campaigns, Campaign) else campaigns
    queue = [(c, spec) for c in campaigns for spec in c.runs]
    children: list[Child] = []
    failed: set[Path] = set()  # run dirs (unique across the queue: run names may repeat between files)

    def stop(signum, _frame):  # Ctrl-C / SIGTERM: the runs stop too (each resumes from its checkpoint)
        for c in children:
            c.proc.kill()
        sys.exit(128 + signum)

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    while True:
        for c in list(children):
            rc = c.proc.poll()
            if rc is not None:
                children.remove(c)
                msg = finish_run(c, rc)
                if not msg.startswith("finished"):
                    failed.add(c.run_dir)
                print(f"campaign: {c.spec.name}: {msg}", flush=True)
        busy = {c.run_dir for c in children}
        waiting = set()  # new runs whose init_from has not finished yet
        for campaign, spec in queue:
            if len(children) >= jobs:
                break
            run_dir = campaign.run_dir(spec)
            if run_dir in busy or run_dir in failed or (run_dir / "finished.json").exists():
                continue
            if spec.init_from is not None and not has_checkpoint(run_dir) and not init_ready(spec.init_from):
                waiting.add(spec.name)
                continue
            fd = try_lock(run_dir)
            if fd is None:
                continue  # another campaign process trains it
            what = "resuming" if has_checkpoint(run_dir) else "starting"
            try:
                children.append(start_run(campaign, spec, fd))
            except (CampaignError, subprocess.CalledProcessError) as exc:
                os.close(fd)
                failed.add(run_dir)
                print(f"campaign: {spec.name}: cannot start: {exc}", flush=True)
                continue
            print(f"campaign: {what} {spec.name} (pid {children[-1].proc.pid})", flush=True)
        if not children:
            left = [(c.run_dir(s), s.name) for c, s in queue if not (c.run_dir(s) / "finished.json").exists()]
            others = [n for d, n in left if d not in failed and n not in waiting]
            if others:
                print(f"campaign: {', '.join(others)} run in another campaign process", flush=True)
            if waiting:
                print(f"campaign: {', '.join(sorted(waiting))} wait for their init_from run to finish", flush=True)
            if failed or waiting:
                if failed:
                    print(f"campaign: not finished: {', '.join(sorted(d.name for d in failed))}", flush=True)
                return 1
            print(
                "campaign: every run is finished" if not others else "campaign: nothing left for this process",
                flush=True,
            )
            return 0
        time.sleep(POLL_S)


def _rate(rows: list[dict[str, Any]], window: int = 10) -> float | None:
    rates = [r["sps"] for r in rows[-window:] if r.get("sps")]
    return statistics.median(rates) if rates else None


def campaign_status(campaign: Campaign, jobs: int) -> list[dict[str, Any]]:
    """One dict per run: state, steps, returns, measured rate and seconds left."""
    out, rate_by_config = [], {}
    for spec in campaign.runs:
        run_dir = campaign.run_dir(spec)
        rows = metrics_rows(run_dir)
        if (rate := _rate(rows)) is not None:
            rate_by_config.setdefault(spec.config, rate)
    for spec in campaign.runs:
        run_dir = campaign.run_dir(spec)
        rows = metrics_rows(run_dir)
        target = target_steps(run_dir)
        if target is None:
            cfg = yaml.safe_load(spec.config.read_text())
            target = int(next((o.split("=", 1)[1] for o in spec.overrides if o.startswith("train.total_steps=")),
                              cfg["train"]["total_steps"]))  # fmt: skip
        done = rows[-1]["global_step"] if rows else 0
        if (run_dir / "finished.json").exists():
            state = "finished"
        elif is_running(run_dir):
            pids = trainer_pids(run_dir)
            state = "paused" if pids and all(is_paused(p) for p in pids) else "running"
        elif has_checkpoint(run_dir):
            state = "stopped"
        else:
            state = "pending"
        rate = _rate(rows) or rate_by_config.get(spec.config) or spec.est_sps
        left_s = 0.0 if state == "finished" else (max(target - done, 0) / rate if rate else math.nan)
        returns = {k.split("/", 1)[1]: v for k, v in (rows[-1] if rows else {}).items() if k.startswith("return/")}
        out.append({"name": spec.name, "state": state, "steps": done, "target": target, "sps": rate,
                    "left_s": left_s, "returns": returns})  # fmt: skip
    return out


def _hours(s: float) -> str:
    return "?" if math.isnan(s) else f"{s / 3600:.1f} h"


def print_status(campaign: Campaign, jobs: int) -> None:
    rows = campaign_status(campaign, jobs)
    width = max(len(r["name"]) for r in rows)
    print(f"{'run':<{width}}  {'state':<8} {'steps':>17} {'sps':>6} {'left':>7}  returns (last 10 episodes per walker)")
    for r in rows:
        rets = " ".join(f"{k[:5]} {v:.0f}" for k, v in r["returns"].items() if v is not None)
        sps = f"{r['sps']:.0f}" if r["sps"] else "?"
        print(
            f"{r['name']:<{width}}  {r['state']:<8} {r['steps']:>8}/{r['target']:<8} {sps:>6} {_hours(r['left_s']):>7}  {rets}"
        )
    left = sum(r["left_s"] for r in rows)
    n_done = sum(r["state"] == "finished" for r in rows)
    print(f"{n_done}/{len(rows)} runs finished; about {_hours(left)} of one process left, "
          f"{_hours(left / jobs)} with --jobs {jobs} (rates measured by each run, else by its config's runs, else est_sps)")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=["run", "status", "pause", "unpause"])
    parser.add_argument(
        "campaigns", type=Path, nargs="+", metavar="campaign",
        help="campaign file(s), e.g. configs/campaigns/table2.yaml; several form one queue in this order",
    )  # fmt: skip
    parser.add_argument("--jobs", type=int, default=1, help="runs trained at once (one process each; default 1)")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    try:
        campaigns = [load_campaign(path) for path in args.campaigns]
        if args.command == "status":
            signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `status | head` ends quietly, as other tools do
            for i, campaign in enumerate(campaigns):
                if len(campaigns) > 1:
                    print(("\n" if i else "") + f"== {_shown(campaign.path)}")
                print_status(campaign, args.jobs)
            return 0
        if args.command in ("pause", "unpause"):
            done = pause_runs(campaigns, args.command == "pause")
            for name, pid in done:
                print(f"campaign: {args.command}d {name} (pid {pid})")
            if not done:
                print("campaign: no run of these campaigns is training", file=sys.stderr)
            return 0
        return run_campaign(campaigns, args.jobs)
    except CampaignError as exc:
        print(f"campaign: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
