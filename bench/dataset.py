"""On-disk write throughput of `DatasetWriter` alone: demos/min per encoder process, one JSON line per case.

The on-disk generation path is simulation (GPU) overlapped with the writer (host: numeric columns and
stats in the main thread, PNG encoding in a pool of processes, parquet appends in the main thread). This
bench takes the simulator out: it simulates one real batch of `--batch` episodes once (CPU by default,
real rendered frames, so the PNGs compress as they do in a dataset), then feeds it to a fresh writer
`--repeat` times under new episode indices and times `add` + `close`. The result is the writer's bound on
this host: the on-disk rate cannot exceed it whatever the GPU, and it scales with the encoder
processes until the main thread is the limit (`add_s`: time inside `add`, blocked included).

Two hand-offs of the frames (`--handoff`), as `generate` does them: `inline`, the frames of each batch
arriving in fresh host arrays (what a device-to-host copy into new memory costs the host: `handoff_s` is
that copy here) and copied by `add` into a new shared-memory file for the encoders; `shared`, the frames
copied into one of the writer's reusable shared-memory buffers (`DatasetWriter.frame_buffer`, where the
generator's device-to-host copy lands) and handed over without another copy. `main_ms_per_demo` is the
main thread's time (hand-off + `add` + `close`, waiting for encoders included) per demo and
`main_cpu_ms_per_demo` its CPU time (no waiting): the main thread's own bound where encoders are plentiful.

  python bench/dataset.py                               # workers 1 and cpu_count - 1, both hand-offs
  python bench/dataset.py --workers 1 2 4 8 14 --repeat 32
  python bench/dataset.py --workers 2 --handoff shared --image-format png jpeg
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


def time_writer(task, rollout, params, outcome, workers: int, repeat: int, handoff: str,
                image_format: str = "png") -> dict | None:
    import numpy as np

    from bindgen.dataset import DatasetWriter
    from bindgen.generate import usable_cpus  # affinity, capped by the container's CPU quota

    root = Path(tempfile.mkdtemp(prefix="bindgen-bench-ds-"))
    b = len(params)
    images, bare = rollout.images, dataclasses.replace(rollout, images={})
    shapes = {c: a.shape for c, a in images.items()}
    t_add = t_handoff = 0.0
    t0, cpu0 = time.perf_counter(), time.thread_time()
    with DatasetWriter(root / "ds", task, workers=workers, image_format=image_format) as w:
        if handoff == "shared":
            if not w.shares_frames:
                w.abort()
                shutil.rmtree(root, ignore_errors=True)
                return None  # no process pool: frames are not shared
            w.reserve_frames(shapes, count=2)
        for k in range(repeat):
            p = dataclasses.replace(params, index=params.index - params.index[0] + k * b)
            t = time.perf_counter()
            if handoff == "shared":
                buf = w.frame_buffer(shapes)
                for c, a in images.items():
                    np.copyto(buf.images[c], a)
            else:
                fresh = {c: np.array(a) for c, a in images.items()}
            t_handoff += time.perf_counter() - t
            t = time.perf_counter()
            if handoff == "shared":
                w.add(bare, p, outcome, frames=buf)
            else:
                w.add(dataclasses.replace(rollout, images=fresh), p, outcome, copy=False)
            t_add += time.perf_counter() - t
        t = time.perf_counter()
    t_close = time.perf_counter() - t
    wall, cpu = time.perf_counter() - t0, time.thread_time() - cpu0
    size = sum(f.stat().st_size for f in (root / "ds").rglob("*") if f.is_file())
    shutil.rmtree(root, ignore_errors=True)
    demos = b * repeat
    return {"bench": "dataset_writer", "handoff": handoff, "image_format": image_format, "workers": workers,
            "demos": demos,
            "frames": demos * rollout.tcp_pos.shape[1], "images": demos * rollout.tcp_pos.shape[1] * len(images),
            "wall_s": wall, "handoff_s": t_handoff, "add_s": t_add, "close_s": t_close,
            "main_ms_per_demo": 1e3 * (t_handoff + t_add + t_close) / demos,
            "main_cpu_ms_per_demo": 1e3 * cpu / demos, "demos_per_min": 60.0 * demos / wall,
            "demos_per_min_per_worker": 60.0 * demos / wall / max(workers, 1),
            "bytes_per_demo": size / demos, "cpu_count": os.cpu_count(), "usable_cpus": usable_cpus()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=16, help="episodes simulated once and written repeatedly")
    ap.add_argument("--repeat", type=int, default=8, help="times the batch is written (demos = batch x repeat)")
    ap.add_argument("--workers", type=int, nargs="+", default=None,
                    help="encoder processes per case (default: 1 and cpu_count - 1)")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--device", default="cpu", help="warp device simulating the batch")
    ap.add_argument("--handoff", nargs="+", default=["inline", "shared"], choices=["inline", "shared"],
                    help="how the frames reach the writer (see above)")
    ap.add_argument("--image-format", nargs="+", default=["png"], choices=["png", "jpeg"],
                    help="frame encodings to time (jpeg: generate's image_format=jpeg)")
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
        for handoff in a.handoff:
            for fmt in a.image_format:
                row = time_writer(task, rollout, params, outcome, w, a.repeat, handoff, fmt)
                if row is not None:
                    print(json.dumps({**row, "res": a.res, "accepted_in_batch": len(params), "simulate_s": sim_s}),
                          flush=True)


if __name__ == "__main__":
    main()
