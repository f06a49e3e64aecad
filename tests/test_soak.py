"""bench/soak.py: a `just generate` to disk sampled every batch (the GPU soak of issue 18, here tiny on the CPU)."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import soak  # noqa: E402


def test_drift_is_the_largest_rise_after_the_reference():
    assert soak.drift_pct([50, 100, 100, 104, 103], 1) == 4.0
    assert soak.drift_pct([50, 100, 99, 98], 1) == -1.0  # shrinking after warm-up: negative drift
    assert soak.drift_pct([100], 0) is None  # nothing after the reference


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_tree_rss_counts_the_children():
    child = subprocess.Popen([sys.executable, "-c", "import time; b = bytearray(64 << 20); time.sleep(30)"])
    try:
        deadline = time.monotonic() + 30
        while soak._rss(child.pid) < 64 << 20 and time.monotonic() < deadline:
            time.sleep(0.05)
        total, own = soak.tree_rss()
        assert own > 0 and total - own >= 64 << 20
    finally:
        child.kill()
        child.wait()


@pytest.mark.slow
def test_soak_of_a_tiny_run_on_the_cpu(tmp_path):
    jsonl = tmp_path / "m" / "soak.jsonl"
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, str(ROOT / "bench/soak.py"), "--jsonl", str(jsonl), "--warmup", "1",
                        "--scratch", str(scratch), "n=3", "nworld=2", "res=16", "device=cpu"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    rows = [json.loads(ln) for ln in jsonl.read_text().splitlines()]
    batches, summary = rows[:-1], rows[-1]
    assert summary == json.loads(p.stdout.strip().splitlines()[-1])
    assert len(batches) >= 2 and all(r["kind"] == "batch" for r in batches) and summary["kind"] == "summary"
    assert [r["batch"] for r in batches] == list(range(len(batches)))
    assert all(r["rss_bytes"] >= r["rss_main_bytes"] > 0 and r["gpu_used_bytes"] is None for r in batches)
    assert batches[-1]["queued"] == 3 and summary["written"] == 3
    assert all(a["t_s"] <= b["t_s"] and a["written"] <= b["written"] for a, b in itertools.pairwise(batches))
    assert summary["rss_drift_pct"] is not None and summary["gpu_drift_pct"] is None
    assert summary["demos_per_min_end_to_end"] > 0 and summary["flat"] in (True, False)
    assert list(scratch.iterdir()) == []  # the scratch dataset is removed
