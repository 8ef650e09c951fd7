"""The ``mtnerve`` command line. Subcommands register themselves in :func:`build_parser`.

mtnerve train --config configs/default.yaml [--run-dir DIR] [--total-steps N] [--seed S] [key=value ...]
mtnerve train --resume DIR [key=value ...]
mtnerve train --config F --init-from CKPT   (fine-tune from another run's weights)
torchrun --nproc_per_node=K -m mtnerve train --config F --run-dir DIR   (K data-parallel processes)
mtnerve eval --checkpoint C (--env ID | --xml PATH) [--episodes N] [--seed S] [--mass-scale X] [--strength-scale Y]
mtnerve skills --checkpoint RUN --env ID [--episodes N] --out DIR   (a DIAYN run's skills report)
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

from mtnerve.config import ConfigError

RUNS_DIR = Path("runs")


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a policy with multi-task PPO",
        description="Train one shared policy with multi-task PPO, or continue a run with --resume.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", type=Path, help="YAML config file (see configs/)")
    src.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR from its newest checkpoint")
    p.add_argument("--run-dir", type=Path, help="where the run writes config.yaml, metrics.jsonl and checkpoints/")
    p.add_argument("--total-steps", type=int, help="env steps summed over all bodies (= train.total_steps=N)")
    p.add_argument("--seed", type=int, help="= train.seed=S")
    p.add_argument(
        "--init-from",
        type=Path,
        metavar="CKPT",
        help="start the policy and observation statistics from a checkpoint (file or run dir); bodies may differ",
    )
    p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted config overrides, e.g. ppo.lr=1e-4")
    p.set_defaults(func=_run_train)


@contextlib.contextmanager
def warnings_as_lines(command: str) -> Iterator[None]:
    """mtnerve's own warnings (a setting with no effect, ...) as one ``mtnerve <command>: warning: …`` line
    each, instead of Python's ``file:line: UserWarning`` and the source line under it."""
    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, UserWarning) and not issubclass(category, DeprecationWarning):
            print(f"mtnerve {command}: warning: {message}", file=sys.stderr if file is None else file)
        else:
            shown(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = shown


def check_kernels() -> None:
    """Refuse an ``MTNERVE_KERNELS`` the fast path does not know, before anything is built or written."""
    from mtnerve.fast.build import mode

    try:
        mode()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _run_train(args: argparse.Namespace) -> int:
    with warnings_as_lines("train"):
        return _train_command(args)


def _train_command(args: argparse.Namespace) -> int:
    from mtnerve.checkpoint import CheckpointError
    from mtnerve.config import load_config
    from mtnerve.distributed import launched_world
    from mtnerve.morphology import MorphologyError
    from mtnerve.progress import done_text
    from mtnerve.rundir import TrainingError, resume_config
    from mtnerve.train import train

    overrides = list(args.overrides)
    if args.total_steps is not None:
        overrides.append(f"train.total_steps={args.total_steps}")
    if args.seed is not None:
        overrides.append(f"train.seed={args.seed}")
    try:
        check_kernels()
        if args.resume is not None:
            if args.run_dir is not None and args.run_dir != args.resume:
                raise ConfigError("--run-dir: a resumed run stays in its own directory (given by --resume)")
            cfg = resume_config(args.resume, overrides)
            run_dir = args.resume
        else:
            cfg = load_config(args.config, overrides)
            if args.run_dir is None and launched_world() > 1:
                # Each rank would stamp its own time: they must agree on one directory.
                raise ConfigError("--run-dir: a data-parallel run (torchrun) needs one given explicitly")
            run_dir = args.run_dir or RUNS_DIR / f"{args.config.stem}-{time.strftime('%Y%m%d-%H%M%S')}"
        if os.environ.get("RANK", "0") == "0":
            print(f"run dir: {run_dir}", file=sys.stderr)
        result = train(cfg, run_dir, resume=args.resume is not None, init_from=args.init_from)
    except (ConfigError, CheckpointError, TrainingError, MorphologyError) as exc:
        print(f"mtnerve train: error: {exc}", file=sys.stderr)
        # 2: input that cannot be used (a config, a body, a checkpoint that does not fit); 1: a run that failed.
        return 2 if isinstance(exc, ConfigError | MorphologyError | CheckpointError) else 1
    if os.environ.get("RANK", "0") != "0":
        return 0
    print(done_text(result.global_step, result.iteration, result.run_dir), file=sys.stderr)
    return 0


def _add_eval(sub: argparse._SubParsersAction) -> None:
    from mtnerve.evaluate import add_eval_arguments, run_eval

    p = sub.add_parser(
        "eval",
        help="evaluate a checkpoint on a walker or any MJCF body",
        description="Run episodes of a checkpoint's policy; print mean ± std return, episode length and distance.",
    )
    add_eval_arguments(p)

    def _run_eval(args: argparse.Namespace) -> int:
        try:
            check_kernels()
        except ConfigError as exc:
            print(f"mtnerve eval: error: {exc}", file=sys.stderr)
            return 2
        with warnings_as_lines("eval"):
            return run_eval(args)

    p.set_defaults(func=_run_eval)


def _add_skills(sub: argparse._SubParsersAction) -> None:
    from mtnerve.skills import add_arguments, run_skills

    p = sub.add_parser(
        "skills",
        help="what each skill of a DIAYN run does, and whether its discriminator tells them apart",
        description="Run every skill of a DIAYN checkpoint; write skills.csv, torso_x.png and skills.png.",
    )
    add_arguments(p)

    def _run(args: argparse.Namespace) -> int:
        with warnings_as_lines("skills"):
            return run_skills(args)

    p.set_defaults(func=_run)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mtnerve", description="One shared graph policy for many robot bodies.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_train(sub)
    _add_eval(sub)
    _add_skills(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    # argparse stops collecting a positional list at the first option, so `key=value` overrides given
    # after an option (`... --total-steps N ppo.lr=1e-4`) come back unrecognised: take them here.
    args, extra = parser.parse_known_args(argv)
    stray = [a for a in extra if a.startswith("-") or "=" not in a or not hasattr(args, "overrides")]
    if stray:
        parser.error(f"unrecognized arguments: {' '.join(stray)}")
    if extra:
        args.overrides = [*args.overrides, *extra]
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
