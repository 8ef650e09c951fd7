#!/usr/bin/env bash
# Create .venv (if missing) and install mtnerve into it. The CPU build of torch goes in first, so that the
# package's own torch range is already met and pip never pulls a multi-GB CUDA build. GPU users: install
# your own torch into the venv before running this, and it will be kept.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${MTNERVE_VENV:-.venv}"
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
PY="$VENV/bin/python"
if ! "$PY" -c "import torch" 2>/dev/null; then
    # PyTorch's CPU index holds the CPU build for any machine (PyPI's Linux torch is the CUDA one); a local
    # wheel that pip's find-links offer is taken as well. Without that index, the default one.
    if ! "$PY" -m pip install -q --retries 1 --timeout 30 "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu; then
        echo "setup_env: PyTorch's CPU index is unreachable; installing torch 2.13.0 from the default index" >&2
        "$PY" -m pip install -q "torch==2.13.0"
    fi
fi
# dev: pytest and ruff; bench: Stable-Baselines3, the peer of tools/bench_peer.py (tests/test_bench_peer.py).
"$PY" -m pip install -q -e ".[dev,bench]"
