"""Rewrite run directories and results made before runs stored portable paths, so they load from any clone.

    python tools/portable_results.py results checkpoints            # rewrite in place, list what changed
    python tools/portable_results.py results checkpoints --check    # only list; exit 1 if anything would change

A run made before mtnerve/assets.py stored its MJCF files, and its bodies' sources, by the absolute path
they had on the machine that trained it (a venv's gymnasium assets, a campaign's code directory, the
family cache), and a robustness sweep recorded its checkpoints the same way. Loading still finds them
(:func:`mtnerve.assets.locate_xml`), but the files name another machine's paths. This rewrites:

- each checkpoint's ``config.env.xml_files`` and ``bodies[].source`` (a walker or family body as
  ``mtnerve:<name>``, a file as :func:`mtnerve.assets.portable_path` writes it, relative to the repository)
  and a transferred checkpoint's ``transfer.source``; the weights and every other entry are kept as they are;
- ``config.yaml``'s ``env.xml_files`` likewise;
- text files (``results.csv``, ``cells.jsonl``, ``*.md``, ``*.json``): the repository's own absolute
  prefix, and gymnasium asset paths, wherever they appear.

Paths are made relative to the repository (this file's parent's parent), the directory every study runs from.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path
from typing import Any

import torch
import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mtnerve.assets import REGISTRY_PREFIX, portable_path  # noqa: E402
from mtnerve.files import atomic_write_bytes  # noqa: E402

TEXT = {".csv", ".jsonl", ".json", ".md", ".yaml", ".txt"}
# An absolute path: a slash-led run of path characters that is not part of a URL or of a relative path.
ABSOLUTE = re.compile(r"(?<![\w.:/~-])/(?:[\w.+-]+/)+[\w.+-]+")


def _portable(path: str) -> str:
    return portable_path(path, base=REPO) if os.path.isabs(path) else path


def portable_config(cfg: dict[str, Any]) -> dict[str, Any]:
    env = cfg.get("env", {})
    if env.get("xml_files"):
        env["xml_files"] = [_portable(x) for x in env["xml_files"]]
    return cfg


def portable_checkpoint(state: dict[str, Any]) -> dict[str, Any]:
    """The checkpoint ``state`` with its config, bodies and transfer record in portable form."""
    portable_config(state["config"])
    env = state["config"].get("env", {})
    walkers, files = list(env.get("walkers", [])), list(env.get("xml_files", []))
    bodies = state.get("bodies", [])
    if len(bodies) == len(walkers) + len(files):
        sources = [REGISTRY_PREFIX + w for w in walkers] + files
        for body, source in zip(bodies, sources, strict=True):
            body["source"] = source
    else:  # a checkpoint whose bodies are not its config's tasks: keep each source, made relative
        for body in bodies:
            body["source"] = _portable(body.get("source", ""))
    if isinstance(state.get("transfer"), dict) and state["transfer"].get("source"):
        state["transfer"]["source"] = _portable(state["transfer"]["source"])
    return state


def portable_text(text: str) -> str:
    return ABSOLUTE.sub(lambda m: _portable(m.group(0)), text)


def rewrite(path: Path, check: bool) -> bool:
    """Make ``path`` portable (unless ``check``); whether it changed or would."""
    if path.suffix == ".pt":
        before = torch.load(path, map_location="cpu", weights_only=True)
        meta = repr({k: before.get(k) for k in ("config", "bodies", "transfer")})
        after = portable_checkpoint(before)
        changed = repr({k: after.get(k) for k in ("config", "bodies", "transfer")}) != meta
        if changed and not check:
            atomic_write_bytes(path, lambda f: torch.save(after, f))
        return changed
    if path.name == "config.yaml":
        text = path.read_text()
        data = yaml.safe_load(text) or {}
        new = yaml.safe_dump(portable_config(data), sort_keys=False)
        changed = yaml.safe_load(new) != yaml.safe_load(text)
    elif path.suffix in TEXT:
        text = path.read_text()
        new = portable_text(text)
        changed = new != text
    else:
        return False
    if changed and not check:
        atomic_write_bytes(path, lambda f: f.write(new.encode()))
    return changed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", type=Path, help="run directories, result directories or files")
    parser.add_argument("--check", action="store_true", help="only list the files that hold absolute paths")
    args = parser.parse_args(argv)
    files = sorted({f for p in args.paths for f in ([p] if p.is_file() else p.rglob("*")) if f.is_file()})
    ignored = ("train.log", ".campaign.lock")
    # A running campaign may replace a checkpoint meanwhile: a file gone by now is skipped.
    changed = [f for f in files if f.name not in ignored and f.is_file() and rewrite(f, args.check)]
    for f in changed:
        print(f"{'holds absolute paths' if args.check else 'rewritten'}: {f}")
    print(f"portable_files={len(files) - len(changed)} {'to_rewrite' if args.check else 'rewritten'}={len(changed)}")
    return 1 if args.check and changed else 0


if __name__ == "__main__":
    sys.exit(main())
