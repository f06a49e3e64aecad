"""Warp starts quietly: no missing-CUDA-driver line on CPU-only machines, one line of ours when CUDA was asked for."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import warp as wp

import bindgen.warp_runtime as wr
from bindgen.cli import main
from bindgen.errors import ConfigError

WARP_LINE = ("Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU execution will not be "
             "available.\n")


def _has_cuda() -> bool:
    wr.init_warp()
    return wp.get_cuda_device_count() > 0


def test_init_drops_only_the_missing_driver_line(monkeypatch, capfd):
    """What the native library prints on file descriptor 2 during wp.init() comes back, less that one line."""
    def fake_init():
        os.write(2, WARP_LINE.encode())
        os.write(2, b"Warp CUDA error: something else\n")

    monkeypatch.setattr(wr, "_state", {"started": False, "driver_missing": False})
    monkeypatch.setattr(wp, "init", fake_init)
    wr.init_warp()
    err = capfd.readouterr().err
    assert err == "Warp CUDA error: something else\n"
    assert wr._state == {"started": True, "driver_missing": True}
    wr.init_warp()  # once per process
    assert capfd.readouterr().err == ""

    monkeypatch.setattr(wr, "_state", {"started": False, "driver_missing": False})
    monkeypatch.setattr(wp, "init", lambda: None)
    wr.init_warp()
    assert capfd.readouterr().err == "" and wr._state["driver_missing"] is False


def test_a_process_that_starts_warp_prints_nothing():
    """The modules that start Warp (simulator, kernels, Warp IK) go through init_warp: stderr stays empty."""
    code = ("import bindgen.sim, policy.bind_ops.kernels, bindgen.ik.warp, warp as wp; wp.zeros(3); "
            "print(wp.get_device())")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[1])  # this checkout's bindgen
    assert res.returncode == 0, res.stderr
    assert res.stderr == ""
    assert res.stdout.strip() in ("cpu", "cuda:0")


def test_device_cuda_without_cuda_is_one_line_of_ours(tmp_path, capsys):
    if _has_cuda():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ConfigError, match=r"^device=cuda: no NVIDIA CUDA driver .* valid here: auto, cpu$"):
        wr.require_cuda("cuda")
    out = tmp_path / "ds"
    assert main(["generate", "n=1", "device=cuda:1", f"out={out}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: device=cuda:1: no NVIDIA CUDA driver was found")
    assert "Warp CUDA warning" not in err and not out.exists() and list(tmp_path.iterdir()) == []


def test_device_index_beyond_the_machine(monkeypatch):
    monkeypatch.setattr(wp, "get_cuda_device_count", lambda: 2)
    wr.require_cuda("cuda:1")
    with pytest.raises(ConfigError, match=r"device=cuda:2: this machine has 2 CUDA device\(s\); valid here: auto, "
                                          r"cpu, cuda, cuda:0, cuda:1$"):
        wr.require_cuda("cuda:2")
