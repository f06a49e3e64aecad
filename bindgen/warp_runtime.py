"""Starting Warp once per process, quietly on machines without CUDA, and saying so when CUDA was asked for.

Warp's native library prints "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU
execution will not be available." from `wp.init()` (warp/native/cuda_util.cpp, `init_cuda_driver`, a
plain `fprintf(stderr)` that no `warp.config` switch or log level silences) on every machine without an
NVIDIA driver, once per process: three times for a `just generate` on the CPU (the main process and
two simulator processes). On such a machine running on the CPU is what is expected, so `init_warp`
runs `wp.init()` with file descriptor 2 sent to a temporary file and writes back everything Warp printed
except that line; `require_cuda` says it once, in our words, when a `device=` asked for CUDA.

Every bindgen module that starts Warp calls `init_warp` first (`bindgen.sim`, `policy.bind_ops.kernels`,
`bindgen.ik.warp`); later `wp.init()` calls are no-ops.
"""

from __future__ import annotations

import os
import sys
import tempfile

from bindgen.errors import ConfigError

CUDA_DRIVER_MESSAGE = "Could not find or load the NVIDIA CUDA driver"
"""The part of Warp's line that `init_warp` drops."""

_state = {"started": False, "driver_missing": False}


def init_warp() -> None:
    """`wp.init()` with Warp's log level at warnings (no per-module load lines) and without its
    missing-CUDA-driver line; idempotent."""
    import warp as wp

    if _state["started"]:
        return
    wp.config.log_level = wp.LOG_WARNING
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no file descriptor 2 to borrow: let Warp print what it prints
        wp.init()
        _state["started"] = True
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        lines = tmp.read().decode(errors="replace").splitlines(keepends=True)
    kept = [line for line in lines if CUDA_DRIVER_MESSAGE not in line]
    _state["driver_missing"] = len(kept) < len(lines)
    _state["started"] = True
    if kept:
        sys.stderr.write("".join(kept))
        sys.stderr.flush()


def _no_driver_library() -> bool:
    """Whether this machine has no loadable NVIDIA driver library (libcuda), whoever started Warp."""
    import ctypes

    try:
        ctypes.CDLL("libcuda.so.1")
    except OSError:
        return True
    return False


def cuda_driver_missing() -> bool:
    """Whether Warp found no NVIDIA CUDA driver on this machine (starts Warp). Also right when something
    started Warp before `init_warp` could listen to it (then its line went out, and libcuda is asked)."""
    init_warp()
    return _state["driver_missing"] or (sys.platform.startswith("linux") and _no_driver_library())


def require_cuda(device: str) -> None:
    """Raises ConfigError, in one line, when `device` ('cuda' or 'cuda:N') names a CUDA device Warp does not have."""
    init_warp()
    import warp as wp

    n = wp.get_cuda_device_count()
    if n == 0:
        why = ("no NVIDIA CUDA driver was found on this machine" if cuda_driver_missing()
               else "Warp sees no CUDA device on this machine")
        raise ConfigError(f"device={device}: {why}, so it runs on the CPU only; valid here: auto, cpu")
    if device.startswith("cuda:") and device[5:].isdigit() and int(device[5:]) >= n:
        valid = ", ".join(["auto", "cpu", "cuda"] + [f"cuda:{i}" for i in range(n)])
        raise ConfigError(f"device={device}: this machine has {n} CUDA device(s); valid here: {valid}")
