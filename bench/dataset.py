"""On-disk write throughput of `DatasetWriter` alone: demos/min per encoder process, one JSON line per case.

The on-disk generation path is simulation (GPU) overlapped with the writer (host: numeric columns and
stats in the main thread, PNG encoding in a pool of processes, parquet appends in the main thread). This
bench takes the simulator out: it simulates one real batch of `--batch` episodes once (CPU by default,
real rendered frames, so the PNGs compress as they do in a dataset), then feeds it to a fresh writer
`--repeat` times under new episode indices and times `add` + `close`. The result is the writer's bound on
this host: the on-disk rate cannot exceed it whatever the GPU, and it scales with the encoder
processes until the main thread is the limit (`add_s`: time inside `add`, blocked included).

  python bench/dataset.py                               # workers 1 and cpu_count - 1
  python bench/dataset.py --workers 1 2 4 8 14 --repeat 32
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import tempfile
import time
from pathlib import Path


def simulate_batch(batch: int, res: int, device: str):
    """One generated batch with its frames on the host: (rollout, params, outcome) of accepted episodes."""
    import numpy as np

    from bindgen.generate import GenerateConfig, Generator

    cfg = GenerateConfig(scene="cube", n=batch, nworld=batch, res=(res, res), device=device)
    gen = Generator(cfg, store_images=True)
    try:
        b = next(gen.batches())
    finally:
        gen.close()
    rows = np.flatnonzero(b.accepted)
    if len(rows) == 0:
        raise SystemExit("no episode of the batch was accepted; nothing to write")
    return b.rollout.take(rows), b.params.take(rows), b.outcome.take(rows)


def time_writer(task, rollout, params, outcome, workers: int, repeat: int) -> dict:
    from bindgen.dataset import DatasetWriter

    root = Path(tempfile.mkdtemp(prefix="bindgen-bench-ds-"))
    b = len(params)
    t_add = 0.0
    t0 = time.perf_counter()
    with DatasetWriter(root / "ds", task, workers=workers) as w:
        for k in range(repeat):
            p = dataclasses.replace(params, index=params.index - params.index[0] + k * b)
            t = time.perf_counter()
            w.add(rollout, p, outcome)
            t_add += time.perf_counter() - t
        t = time.perf_counter()
    t_close = time.perf_counter() - t
    wall = time.perf_counter() - t0
    size = sum(f.stat().st_size for f in (root / "ds").rglob("*") if f.is_file())
    shutil.rmtree(root, ignore_errors=True)
    demos = b * repeat
    return {"bench": "dataset_writer", "workers": workers, "demos": demos, "frames": demos * rollout.tcp_pos.shape[1],
            "images": demos * rollout.tcp_pos.shape[1] * len(rollout.images), "wall_s": wall,
            "add_s": t_add, "close_s": t_close, "demos_per_min": 60.0 * demos / wall,
            "demos_per_min_per_worker": 60.0 * demos / wall / max(workers, 1),
            "bytes_per_demo": size / demos, "cpu_count": os.cpu_count()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=16, help="episodes simulated once and written repeatedly")
    ap.add_argument("--repeat", type=int, default=8, help="times the batch is written (demos = batch x repeat)")
    ap.add_argument("--workers", type=int, nargs="+", default=None,
                    help="encoder processes per case (default: 1 and cpu_count - 1)")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--device", default="cpu", help="warp device simulating the batch")
    a = ap.parse_args()
    for name in ("batch", "repeat", "res"):
        if getattr(a, name) < 1:
            raise SystemExit(f"--{name} must be a positive integer, got {getattr(a, name)}")
    workers = a.workers or sorted({1, max(1, (os.cpu_count() or 2) - 1)})
    if any(w < 0 for w in workers):
        raise SystemExit(f"--workers must be non-negative, got {workers}")
    from scenes import get_scene

    task = get_scene("cube")
    t = time.perf_counter()
    rollout, params, outcome = simulate_batch(a.batch, a.res, a.device)
    sim_s = time.perf_counter() - t
    for w in workers:
        row = time_writer(task, rollout, params, outcome, w, a.repeat)
        print(json.dumps({**row, "res": a.res, "accepted_in_batch": len(params), "simulate_s": sim_s}), flush=True)


if __name__ == "__main__":
    main()
