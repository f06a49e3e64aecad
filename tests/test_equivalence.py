"""bench/equivalence.py: the comparison of loss curves, and a tiny CPU run of the whole bench."""

from __future__ import annotations

import json
import math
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
    assert equivalence.compare(ref, ref, 0.02) == {"final_rel_diff": 0.0, "max_rel_diff": 0.0, "curve_gap": 0.0,
                                                    "tol": 0.02, "within_tol": True}
    r = equivalence.compare([20.0, 8.4, 5.05], ref, 0.02)  # the first window (warm-up) does not count for the max
    assert r["final_rel_diff"] == 0.01 and r["max_rel_diff"] == 0.05 and r["within_tol"]
    assert not equivalence.compare([10.0, 8.0, 5.2], ref, 0.02)["within_tol"]  # 4 % off at the end
    with pytest.raises(ValueError, match="3 and 2 windows"):
        equivalence.compare(ref, ref[:2], 0.02)


def test_curve_gap_and_the_verdict_against_a_second_reference_run(tmp_path):
    ref = [10.0, 8.0, 5.0]
    gap = equivalence.compare([10.0, 8.0 * math.e ** 0.1, 5.0 / math.e ** 0.3], ref, 0.02)["curve_gap"]
    assert gap == pytest.approx(0.2, abs=1e-5)  # mean |log ratio| of the windows after the first: (0.1 + 0.3) / 2

    def row(backend, curve):
        return {"bench": "equivalence", "backend": backend, "card": "cpu", "seed": 1, "curve": curve}

    rows = [row("torch", ref), row("fac", [10.0, 8.1, 5.1]), row("torch", [10.0, 8.4, 4.6]), row("keep", [9, 9, 6])]
    path = tmp_path / "eq.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"bench": "other"}\n')
    out = equivalence.recompare(str(path), 0.02)
    verdict = out[-1]
    assert [r["backend"] for r in out[:-1]] == ["torch", "fac", "torch", "keep"] and "curve_gap" not in out[0]
    assert verdict["bench"] == "equivalence_verdict" and verdict["noise_curve_gap"] == out[2]["curve_gap"]
    assert set(verdict["backends"]) == {"fac", "keep"}  # the repeat is the yardstick, not a contestant
    assert verdict["backends"]["fac"]["within_noise"] and not verdict["backends"]["keep"]["within_noise"]
    assert equivalence.noise_verdict(out[:2]) is None  # no second reference run, no verdict
    p = subprocess.run([sys.executable, str(ROOT / "bench/equivalence.py"), "--records", str(path)], cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and [json.loads(x) for x in p.stdout.splitlines()] == out
    p = subprocess.run([sys.executable, str(ROOT / "bench/equivalence.py"), "--records", str(tmp_path / "none")],
                       cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 2 and "--records" in p.stderr and "Traceback" not in p.stderr


def test_tiny_run_on_the_cpu_starts_every_backend_from_the_reference_weights(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OUT": str(tmp_path)}
    cmd = [sys.executable, str(ROOT / "bench/equivalence.py"), "--small", "--device", "cpu", "--steps", "4",
           "--log-every", "2", "--batch", "2", "--pool", "2", "--backends", "torch", "factored", "torch"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    rows = [json.loads(ln) for ln in (tmp_path / "equivalence.jsonl").read_text().splitlines()]
    assert rows == [json.loads(ln) for ln in p.stdout.splitlines()]
    ref, fac, again, verdict = rows
    assert again["backend"] == "torch" and again["curve_gap"] == 0.0  # fp32 on the CPU: torch repeats exactly
    assert verdict["bench"] == "equivalence_verdict" and set(verdict["backends"]) == {"factored"}
    assert ref["reference"] is True and ref["card"] == "cpu" and len(ref["curve"]) == 2 and not ref["autocast"]
    assert fac["reference"] == "torch" and fac["same_init"] and fac["within_tol"]
    assert fac["final_rel_diff"] < 1e-4  # fp32 on both sides: the same function up to summation order


def test_a_bad_backend_is_one_line_and_a_non_zero_exit():
    p = subprocess.run([sys.executable, str(ROOT / "bench/equivalence.py"), "--backends", "torch", "nonsense"],
                       cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 2 and "nonsense" in p.stderr and "factored" in p.stderr and "Traceback" not in p.stderr
