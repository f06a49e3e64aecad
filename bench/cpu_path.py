"""The CPU path against plain MuJoCo on the same cores, back to back: one JSON line per round and a summary.

Each round runs, one after the other on an otherwise idle machine,
  baseline: `bench/baseline_mujoco.py` (one process per usable core, mj_step + mink + MuJoCo's renderer,
            both views at 128 x 128; no dataset written), n episodes split over the processes;
  bindgen:  `python -m bindgen.cli generate scene=cube n=N device=cpu` (the command the README gives: start-up,
            simulation, rendering and the LeRobot dataset on disk, warm kernel cache).
and reports both rates in demos/min and bindgen's over the baseline's, and the CPU seconds (user + system, all
processes and threads) each spent a demo: the figure a busy machine disturbs least. The baseline's rate is given
two ways: steady state (its own figure, start-up excluded: the stricter bar, the one the ratio uses) and wall clock
(start-up included, like bindgen's). Rounds alternate the order so drift in the machine's load falls on both.

  python bench/cpu_path.py --rounds 3 --n 50 [--jsonl docs/measurements/cpu-path-cpu2-DATE.jsonl]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import benchlog  # bench/ is sys.path[0] when a bench script runs

ROOT = Path(__file__).resolve().parents[1]


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)  # finished (waited-for) descendants, threads included
    return r.ru_utime + r.ru_stime


def run_baseline(n: int, procs: int) -> dict:
    per = math.ceil(n / procs)
    c0, t = _children_cpu_s(), time.perf_counter()
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "baseline_mujoco.py"), "--procs", str(procs),
                        "--episodes-per-proc", str(per)], capture_output=True, text=True, cwd=ROOT)
    wall, cpu = time.perf_counter() - t, _children_cpu_s() - c0
    if p.returncode:
        raise SystemExit(f"baseline failed (exit {p.returncode}): {p.stderr[-1500:]}")
    row = json.loads(p.stdout.strip().splitlines()[-1])
    return {"demos": row["demos"], "success": row["success"], "wall_s": wall,
            "demos_per_min": row["demos_per_min"], "demos_per_min_wall": 60 * row["demos"] / wall,
            "cpu_s_per_demo": cpu / row["demos"], "rendering": row["rendering"]}


def run_bindgen(n: int, extra: list[str]) -> dict:
    out = Path(tempfile.mkdtemp()) / "cube"
    cmd = [sys.executable, "-m", "bindgen.cli", "generate", "scene=cube", f"n={n}", "device=cpu", *extra,
           f"out={out}"]
    c0, t = _children_cpu_s(), time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall, cpu = time.perf_counter() - t, _children_cpu_s() - c0
    shutil.rmtree(out.parent, ignore_errors=True)
    if p.returncode:
        raise SystemExit(f"bindgen generate failed (exit {p.returncode}): {p.stderr[-1500:]}")
    summary = json.loads(p.stdout.strip().splitlines()[-1])["summary"]
    return {"demos": summary["written"], "simulated": summary["simulated"], "wall_s": wall,
            "demos_per_min": 60 * summary["written"] / wall, "cpu_s_per_demo": cpu / summary["written"],
            "timing": summary.get("timing")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--n", type=int, default=50, help="demos per run (both)")
    ap.add_argument("--procs", type=int, default=None, help="baseline processes (default: usable cores)")
    ap.add_argument("--bindgen-args", nargs="*", default=[], help="extra key=value words of the bindgen run")
    ap.add_argument("--jsonl", default=None, help="append every line to this file too")
    a = ap.parse_args()
    from bindgen.generate import usable_cpus

    procs = a.procs or usable_cpus()

    def emit(row: dict) -> None:
        benchlog.emit(row, a.jsonl)

    run_bindgen(2, list(a.bindgen_args))  # warms Warp's kernel cache (not timed)
    rows = []
    for r in range(a.rounds):
        order = ("baseline", "bindgen") if r % 2 == 0 else ("bindgen", "baseline")
        got = {}
        for name in order:
            got[name] = run_baseline(a.n, procs) if name == "baseline" else run_bindgen(a.n, list(a.bindgen_args))
        row = {"bench": "cpu_path", "round": r, "order": list(order), "n": a.n, "procs": procs,
               "cpu_count": os.cpu_count(), "load_avg_1m": os.getloadavg()[0], **got,
               "ratio": got["bindgen"]["demos_per_min"] / got["baseline"]["demos_per_min"],
               "ratio_vs_baseline_wall": got["bindgen"]["demos_per_min"] / got["baseline"]["demos_per_min_wall"]}
        rows.append(row)
        emit(row)
    med = statistics.median
    emit({"bench": "cpu_path_summary", "rounds": a.rounds, "n": a.n, "procs": procs,
          "date": time.strftime("%Y-%m-%d"),
          "bindgen_demos_per_min": med(r["bindgen"]["demos_per_min"] for r in rows),
          "bindgen_wall_s": med(r["bindgen"]["wall_s"] for r in rows),
          "baseline_demos_per_min": med(r["baseline"]["demos_per_min"] for r in rows),
          "baseline_demos_per_min_wall": med(r["baseline"]["demos_per_min_wall"] for r in rows),
          "bindgen_cpu_s_per_demo": med(r["bindgen"]["cpu_s_per_demo"] for r in rows),
          "baseline_cpu_s_per_demo": med(r["baseline"]["cpu_s_per_demo"] for r in rows),
          "ratio": med(r["ratio"] for r in rows),
          "ratio_vs_baseline_wall": med(r["ratio_vs_baseline_wall"] for r in rows)})


if __name__ == "__main__":
    main()
