#!/usr/bin/env bash
# Create .venv (if missing) and install mtnerve into it. The CPU build of torch goes in first, so that the
# package's own torch range is already met and pip never pulls a multi-GB CUDA build. GPU users: install
# your own torch into the venv before running this, and it will be kept.
#
# The editable install takes about a minute even when nothing changed, so it runs only when what it was made
# from has: a stamp in the venv, written after a successful install, records pyproject.toml, setup.py, this
# script and the Python version. Without a stamp, with any of them changed, or with mtnerve resolving to
# another checkout than this one (a venv shared between clones), it installs again and says why.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${MTNERVE_VENV:-.venv}"
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
PY="$VENV/bin/python"
STAMP="$VENV/.mtnerve-install-stamp"

# stamp check: prints why the install must run (nothing: it is up to date); stamp write: records its inputs.
# Python runs isolated (-I): the working directory is not on its path, so mtnerve is found only as installed.
stamp() {
    "$PY" -I - "$1" "$STAMP" <<'PYTHON'
import hashlib, importlib.util, json, os, sys

mode, path = sys.argv[1:]
now = {name: hashlib.sha256(open(name, "rb").read()).hexdigest()
       for name in ("pyproject.toml", "setup.py", "tools/setup_env.sh")}
now["python"] = sys.version
if mode == "write":
    with open(path, "w") as f:
        json.dump(now, f, indent=1)
    sys.exit()
try:
    with open(path) as f:
        old = json.load(f)
except (OSError, ValueError):
    old = None
mtnerve = importlib.util.find_spec("mtnerve")  # locates the package without importing it
if not isinstance(old, dict):
    print("first time: no stamp of an earlier install")
elif changed := [name for name in now if old.get(name) != now[name]]:
    print(" and ".join(changed) + " changed")
elif mtnerve is None or os.path.realpath(mtnerve.origin or "") != os.path.realpath("mtnerve/__init__.py"):
    print("mtnerve is not installed from this checkout")
elif importlib.util.find_spec("torch") is None:
    print("torch is missing")
PYTHON
}

why="$(stamp check)" || why="the stamp could not be checked"
if [ -z "$why" ]; then
    exit 0
fi
if ! "$PY" -c "import torch" 2>/dev/null; then
    echo "setup_env: installing torch 2.13.0 (the CPU build) into $VENV ..." >&2
    # PyTorch's CPU index holds the CPU build for any machine (PyPI's Linux torch is the CUDA one); a local
    # wheel that pip's find-links offer is taken as well. Without that index, the default one.
    if ! "$PY" -m pip install -q --retries 1 --timeout 30 "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu; then
        echo "setup_env: PyTorch's CPU index is unreachable; installing torch 2.13.0 from the default index" >&2
        "$PY" -m pip install -q "torch==2.13.0"
    fi
fi
# dev: pytest and ruff; bench: Stable-Baselines3, the peer of tools/bench_peer.py (tests/test_bench_peer.py).
echo "setup_env: installing mtnerve into $VENV ($why) ..." >&2
"$PY" -m pip install -q -e ".[dev,bench]"
stamp write
