"""How a benchmark writes its records: one JSON line on stdout, appended (and flushed) to a file when given.

    from benchlog import emit, out_path   # bench/ is on sys.path when a bench script runs
    emit({"bench": "ik", ...}, out_path("ik.jsonl"))   # $OUT/ik.jsonl on a device call, else stdout only

and, for a record that says where the time goes, `profile_steps` (torch.profiler's ops with the most self time).
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def out_path(name: str) -> Path | None:
    """$OUT/name when $OUT is set (a device call packs what is there), else None."""
    out = os.environ.get("OUT")
    return Path(out) / name if out else None


def emit(rec: dict, path: str | Path | None = None) -> None:
    """Prints `rec` as one JSON line and appends it to `path` (None: stdout only)."""
    line = json.dumps(rec)
    print(line, flush=True)
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as f:
            f.write(line + "\n")


def profile_steps(step, n: int, cuda: bool, top: int = 12) -> tuple[list[dict], str]:
    """Runs `step` n times under torch.profiler -> the `top` ops by self time [ms per step] and the full table."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=acts) as prof:
        for _ in range(n):
            step()
        if cuda:
            torch.cuda.synchronize()
    ev = prof.key_averages()
    attr = "self_device_time_total" if cuda else "self_cpu_time_total"
    sort = "self_cuda_time_total" if cuda else "self_cpu_time_total"
    rows = sorted(ev, key=lambda e: getattr(e, attr), reverse=True)[:top]
    ops = [{"op": e.key[:80], "ms": round(getattr(e, attr) / 1e3 / n, 3), "calls": e.count // n} for e in rows]
    return ops, ev.table(sort_by=sort, row_limit=40)
