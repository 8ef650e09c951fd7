"""Building and loading the fast backend's C++ extension (``propagation.cpp``, ``ppo.cpp``), and the choice of path.

``MTNERVE_KERNELS`` (or :func:`set_mode`) picks the path: ``auto`` (default: the C++ kernels if they
build, else the callers' PyTorch reference with one warning), ``cpp`` (a failed build is an error) or
``torch`` (PyTorch only, nothing is built). One line on stderr says which path runs.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import sys
import sysconfig
import threading
import warnings
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

from mtnerve.precision import cpu_flags_line

MODES = ("auto", "cpp", "torch")
HERE = Path(__file__).parent
SOURCES = (HERE / "extension.cpp",)  # one translation unit: it includes the parts
PARTS = (HERE / "propagation.cpp", HERE / "ppo.cpp", HERE / "check.h")
# -ffast-math lets GCC call glibc's vector expf/tanhf; the kernels test no value for NaN or inf, so a
# non-finite input still gives a non-finite output (tests/test_kernels.py checks it).
# -mprefer-vector-width=512: on AVX-512 CPUs GCC otherwise vectorizes 8 wide and calls glibc's AVX2
# tanhf/expf, about 3x slower per value; without AVX-512 the flag changes nothing.
CFLAGS = ("-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp")
LDFLAGS = ("-fopenmp",)

_mode = os.environ.get("MTNERVE_KERNELS", "auto")
_ext: ModuleType | None = None
_build_error: str | None = None
_announced = False


class KernelBuildError(RuntimeError):
    """``MTNERVE_KERNELS=cpp`` and the C++ kernels could not be compiled or loaded."""


def set_mode(mode: str) -> None:
    """Choose ``"auto"``, ``"cpp"`` or ``"torch"`` (see the module docstring)."""
    global _mode
    if mode not in MODES:
        raise ValueError(f"kernels must be one of {MODES}, got {mode!r}")
    _mode = mode


def mode() -> str:
    """The path chosen now: ``"auto"``, ``"cpp"`` or ``"torch"`` (``"torch"`` after a failed auto build)."""
    if _mode not in MODES:
        raise ValueError(f"MTNERVE_KERNELS must be one of {MODES}, got {_mode!r}")
    return _mode


def build_name(source: bytes | None = None) -> str:
    """The extension's name in torch's build cache, a hash of everything the build depends on: the
    sources and their path, torch's version and install path (torch's ninja file names both paths, so a
    clone or venv elsewhere would rebuild over it), Python, the compiler and its flags, and the CPU's
    instruction set (``-march=native``). Two venvs or clones that differ in any of these build apart
    instead of overwriting each other's build."""
    text = b"".join(f.read_bytes() for f in (*SOURCES, *PARTS)) if source is None else source
    key = "\n".join([
        hashlib.sha256(text).hexdigest(), *(str(f.resolve()) for f in SOURCES), torch.__version__,
        str(Path(torch.__file__).resolve().parent), sys.version, platform.machine(), cpu_flags_line(),
        os.environ.get("CXX", "c++"), " ".join(CFLAGS), " ".join(LDFLAGS),
    ])  # fmt: skip
    return f"mtnerve_kernels_{hashlib.sha256(key.encode()).hexdigest()[:16]}"


def _load() -> ModuleType:
    """Build (or load the cached build of) the sources with ``torch.utils.cpp_extension.load``, which
    keeps its builds under ``TORCH_EXTENSIONS_DIR`` where that is set (else ``~/.cache/torch_extensions``)."""
    from torch.utils.cpp_extension import load

    return load(name=build_name(), sources=[str(f) for f in SOURCES], extra_cflags=list(CFLAGS), extra_ldflags=list(LDFLAGS),
                verbose=False)  # fmt: skip


def _announce(line: str) -> None:
    """Say ``line`` on stderr, the first time only: the one line saying which path runs."""
    global _announced
    if not _announced:
        _announced = True
        print(f"mtnerve: {line}", file=sys.stderr, flush=True)


def extension() -> ModuleType | None:
    """The compiled kernels module, or ``None`` on the PyTorch path (built on the first call)."""
    global _ext, _build_error, _mode, _announced
    chosen = mode()
    if chosen == "torch":
        _announce("fast path off (MTNERVE_KERNELS=torch): PyTorch reference ops")
        return None
    if _ext is None and _build_error is None:
        try:
            if shutil.which("ninja") is None:  # the pip-installed ninja of an environment that was not activated
                os.environ["PATH"] = sysconfig.get_path("scripts") + os.pathsep + os.environ.get("PATH", "")
            # Said only when loading takes long, i.e. it compiles (a cached build loads in about a second).
            notice = threading.Timer(
                3.0, print, ["mtnerve: compiling the fused CPU kernels (first use of this build, about 30 s)..."],
                {"file": sys.stderr, "flush": True},
            )  # fmt: skip
            notice.start()
            try:
                _ext = _load()
            finally:
                notice.cancel()
        except Exception as exc:  # noqa: BLE001 -- no compiler, no ninja, a failed build: all fall back
            _build_error = f"{type(exc).__name__}: {exc}"
    if _ext is None:
        if chosen == "cpp":
            raise KernelBuildError(f"MTNERVE_KERNELS=cpp but the C++ kernels did not build: {_build_error}")
        warnings.warn(  # a failed auto build: this warning is the line saying which path runs
            f"mtnerve: fused CPU kernels unavailable, using PyTorch ops, the same math, slower ({_build_error}); "
            "MTNERVE_KERNELS=torch skips the build",
            stacklevel=2,
        )
        _announced = True
        _mode = "torch"  # stop trying (and warning) for the rest of the process
        return None
    if not _announced:
        _announce(f"fast path on (MTNERVE_KERNELS={chosen}): fused C++ CPU kernels, build {build_name()}")
    return _ext


def available() -> bool:
    """Whether the C++ kernels are in use (built on the first call; see the module docstring)."""
    return extension() is not None


def runs_on(*tensors: Tensor) -> bool:
    """Whether the kernels take these tensors: all float32 CPU tensors (a CUDA tensor, or float64 for
    ``gradcheck``, is for the caller's PyTorch reference), and the kernels in use."""
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors) and available()
