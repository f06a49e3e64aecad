"""bench/equivalence.py: the comparison of loss curves, and a tiny CPU run of the whole bench."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import equivalence  # noqa: E402


def test_compare_takes_the_final_window_and_skips_the_first_for_the_maximum():
    ref = [10.0, 8.0, 5.0]
    assert equivalence.compare(ref, ref, 0.02) == {"final_rel_diff": 0.0, "max_rel_diff": 0.0, "tol": 0.02,
                                                    "within_tol": True}
    r = equivalence.compare([20.0, 8.4, 5.05], ref, 0.02)  # the first window (warm-up) does not count for the max
    assert r["final_rel_diff"] == 0.01 and r["max_rel_diff"] == 0.05 and r["within_tol"]
    assert not equivalence.compare([10.0, 8.0, 5.2], ref, 0.02)["within_tol"]  # 4 % off at the end
    with pytest.raises(ValueError, match="3 and 2 windows"):
        equivalence.compare(ref, ref[:2], 0.02)


def test_tiny_run_on_the_cpu_starts_every_backend_from_the_reference_weights(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OUT": str(tmp_path)}
    cmd = [sys.executable, str(ROOT / "bench/equivalence.py"), "--small", "--device", "cpu", "--steps", "4",
           "--log-every", "2", "--batch", "2", "--pool", "2", "--backends", "torch", "factored"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    rows = [json.loads(ln) for ln in (tmp_path / "equivalence.jsonl").read_text().splitlines()]
    assert rows == [json.loads(ln) for ln in p.stdout.splitlines()]
    ref, fac = rows
    assert ref["reference"] is True and ref["card"] == "cpu" and len(ref["curve"]) == 2 and not ref["autocast"]
    assert fac["reference"] == "torch" and fac["same_init"] and fac["within_tol"]
    assert fac["final_rel_diff"] < 1e-4  # fp32 on both sides: the same function up to summation order


def test_a_bad_backend_is_one_line_and_a_non_zero_exit():
    p = subprocess.run([sys.executable, str(ROOT / "bench/equivalence.py"), "--backends", "torch", "nonsense"],
                       cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 2 and "nonsense" in p.stderr and "factored" in p.stderr and "Traceback" not in p.stderr
