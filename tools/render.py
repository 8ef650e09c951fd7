#!/usr/bin/env python
"""Video of one deterministic episode of a checkpoint on a walker or any MJCF body.

    python tools/render.py --checkpoint C (--env ID | --xml PATH) --out FILE.mp4|FILE.gif [--steps N] [--seed S]

Renders ``WalkerEnv(..., render_mode="rgb_array")`` offscreen (MUJOCO_GL=egl) at 640×480 with a
camera that tracks the torso from the side, over the whole episode (1000 control steps, 8 s on a
walker) unless --steps cuts it short, and plays back in real time (every k-th control step at
--fps). The walkers and the family bodies are drawn over a checkered floor of 0.5 m squares under a
sky, so a body that moves can be told from one that stands. --width and --height go up to the
model's offscreen buffer: 1280×960 for those bodies, MuJoCo's default 640×480 for a file that does
not set ``<visual><global offwidth offheight>``. MP4 needs ffmpeg (the ``imageio-ffmpeg`` package);
without it the video is written as a GIF beside the requested path, and the message says so.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def ffmpeg_available() -> bool:
    try:
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # not installed, or no binary for this platform
        return False
    return True


def write_video(frames: list[np.ndarray], out: Path, fps: float) -> Path:
    """Write ``frames`` (H, W, 3 uint8) to ``out``; an .mp4 without ffmpeg becomes a .gif. Returns the path written."""
    import imageio.v2 as imageio

    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".mp4":
        if ffmpeg_available():
            imageio.mimwrite(out, frames, fps=fps, macro_block_size=1)
            return out
        gif = out.with_suffix(".gif")
        print(
            f"render: ffmpeg is not available (pip install imageio-ffmpeg); writing a GIF instead: {gif}",
            file=sys.stderr,
        )
        out = gif
    imageio.mimwrite(out, frames, duration=1000.0 / fps, loop=0)  # duration: ms per frame (pillow)
    return out


def render(
    checkpoint, out: Path, env_id=None, xml_file=None, steps=1000, seed=0, fps=25.0, width=640, height=480
) -> Path:
    from mtnerve.evaluate import make_eval_env, run_episode
    from mtnerve.inference import load_policy

    policy = load_policy(checkpoint)
    env = make_eval_env(policy, env_id, xml_file, render_mode="rgb_array", width=width, height=height)
    stride = max(1, round(1.0 / (env.unwrapped.dt * fps)))  # control steps per video frame, for real time
    frames: list[np.ndarray] = []
    count = [0]

    def grab(e) -> None:
        if count[0] % stride == 0:
            frames.append(e.render().copy())
        count[0] += 1

    try:
        ret, length, dist = run_episode(policy, env, seed, deterministic=True, max_steps=steps, on_frame=grab)
    finally:
        env.close()
    written = write_video(frames, out, 1.0 / (env.unwrapped.dt * stride))
    print(
        f"render: {length} steps, return {ret:.1f}, distance {dist:.2f} m; {len(frames)} frames → {written}",
        file=sys.stderr,
    )
    return written


def main(argv: list[str] | None = None) -> int:
    import mtnerve  # noqa: F401  (sets MUJOCO_GL=egl, registers the envs)
    from mtnerve.checkpoint import CheckpointError
    from mtnerve.evaluate import EvalError
    from mtnerve.inference import UnsupportedBodyError
    from mtnerve.morphology import MorphologyError

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path)
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("--env", metavar="ID")
    target.add_argument("--xml", type=Path, metavar="PATH")
    p.add_argument("--out", required=True, type=Path, help=".mp4 or .gif")
    p.add_argument("--steps", type=int, default=1000, help="at most this many control steps (default 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fps", type=float, default=25.0)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    args = p.parse_args(argv)
    import torch

    # One thread: these networks are tiny, and a second torch thread spinning against the offscreen
    # renderer's threads made each step ~100x slower on 2 cores.
    torch.set_num_threads(1)
    if min(args.steps, args.width, args.height) < 1 or not args.fps > 0:
        print("render: error: --steps, --width and --height must be at least 1 and --fps positive", file=sys.stderr)
        return 2
    if args.out.suffix.lower() not in (".mp4", ".gif"):
        print(f"render: error: --out must end in .mp4 or .gif, got {args.out}", file=sys.stderr)
        return 2
    try:
        render(args.checkpoint, args.out, args.env, args.xml, args.steps, args.seed, args.fps, args.width, args.height)
    except (CheckpointError, EvalError, MorphologyError, UnsupportedBodyError) as exc:
        print(f"render: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
