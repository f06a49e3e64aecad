"""Soak: one `just generate` of many demos to disk, with memory and rate sampled after every batch.

Runs `bindgen.generate.generate` exactly as `just generate KEY=VALUE ...` does (the same words, parsed by the
same option table) and after each batch the writer takes (`DatasetWriter.add`, called once a batch from the
main loop) appends one JSON line to `--jsonl`:

    {"kind": "batch", "batch": k, "t_s": seconds since start, "queued": demos handed to the writer,
     "written": demos in the data files, "demos_per_min": written / t, "demos_per_min_last": over the last
     batch, "rss_bytes": host RSS of this process and all its descendants (encoders, simulator workers),
     "rss_main_bytes", "shm_used_bytes": /dev/shm in use (the frame buffers), "disk_free_bytes": at out=,
     "gpu_used_bytes": device total - free (CUDA only)}

and at the end one {"kind": "summary", ...} line (also printed): the run's own summary, the memory drift
after the first `--warmup` batches (max over the later samples against the sample at the end of warm-up, in
percent: "flat" when host RSS and GPU memory both stay within `--flat-pct`), and the steady-state on-disk
rate (demos written per minute from the end of warm-up to the last batch, before the final drain) next to
the end-to-end rate (n over the whole wall time, start-up and close included).

  python bench/soak.py --jsonl docs/measurements/soak-h100-DATE.jsonl -- n=20000 image_format=jpeg
  python bench/soak.py --jsonl /tmp/soak.jsonl -- n=2 nworld=2 res=16 device=cpu      # CPU smoke run

The dataset goes to a scratch directory (removed at the end unless --keep) unless the words name out=.
Disk: about 2 cameras x 81 frames x (~5 kB JPEG / ~20 kB PNG at res=128) a demo: 20,000 demos need
~16 GB as JPEG, ~65 GB as PNG.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path


def _rss(pid: int) -> int:
    """Resident set size of process `pid` [bytes] (0 if gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def tree_rss(root: int | None = None) -> tuple[int, int]:
    """(RSS of `root` and all its descendants, RSS of `root`) [bytes], from /proc (Linux; else the peak RSS of
    this process from getrusage, twice)."""
    root = os.getpid() if root is None else root
    if not os.path.isdir("/proc/self"):
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return peak, peak
    from bindgen.procs import parent_pids

    parent = parent_pids()
    tree, frontier = {root}, [root]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p and c not in tree]
        tree.update(kids)
        frontier.extend(kids)
    own = _rss(root)
    return own + sum(_rss(p) for p in tree - {root}), own


def _used(path: str) -> int | None:
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return (st.f_blocks - st.f_bfree) * st.f_frsize


def _free(path: Path) -> int | None:
    while not path.exists():
        path = path.parent
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def drift_pct(values: list[float], ref_index: int) -> float | None:
    """Largest rise of `values` after `ref_index` over `values[ref_index]`, in percent (None: too few)."""
    if ref_index >= len(values) - 1 or not values[ref_index]:
        return None
    ref = values[ref_index]
    return round(100.0 * (max(values[ref_index + 1:]) - ref) / ref, 2)


class Sampler:
    """Appends one JSON line per batch to `path` (see module docstring); `summary` adds the last line."""

    def __init__(self, path: Path, out: Path, device: str):
        self.path, self.out = path, out
        self.cuda = not str(device).startswith("cpu")
        self.device = device
        self.t0 = time.perf_counter()
        self.rows: list[dict] = []
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = open(path, "w")  # noqa: SIM115 - closed by summary()

    def _gpu_used(self) -> int | None:
        if not self.cuda:
            return None
        import warp as wp

        d = wp.get_device(self.device)
        return int(d.total_memory - d.free_memory)

    def sample(self, writer) -> None:
        from bindgen.dataset import SHM_DIR

        t = time.perf_counter() - self.t0
        rss, own = tree_rss()
        written = int(writer.num_episodes)
        last = self.rows[-1] if self.rows else {"t_s": 0.0, "written": 0}
        dt = t - last["t_s"]
        row = {"kind": "batch", "batch": len(self.rows), "t_s": round(t, 3), "queued": int(writer._queued_episodes),
               "written": written, "demos_per_min": round(60 * written / max(t, 1e-9), 1),
               "demos_per_min_last": round(60 * (written - last["written"]) / dt, 1) if dt > 0 else None,
               "rss_bytes": rss, "rss_main_bytes": own, "shm_used_bytes": _used(SHM_DIR),
               "disk_free_bytes": _free(self.out), "gpu_used_bytes": self._gpu_used()}
        self.rows.append(row)
        self.file.write(json.dumps(row) + "\n")
        self.file.flush()

    def summary(self, run: dict, wall_s: float, warmup: int, flat_pct: float) -> dict:
        rows = self.rows
        ref = min(max(0, warmup - 1), max(0, len(rows) - 1))
        rss = drift_pct([r["rss_bytes"] for r in rows], ref)
        gpu = drift_pct([r["gpu_used_bytes"] for r in rows], ref) if self.cuda and rows else None
        steady = None
        if len(rows) > ref + 1 and rows[-1]["t_s"] > rows[ref]["t_s"]:
            steady = round(60 * (rows[-1]["written"] - rows[ref]["written"]) / (rows[-1]["t_s"] - rows[ref]["t_s"]), 1)
        drifts = [d for d in (rss, gpu) if d is not None]
        out = {"kind": "summary", "batches": len(rows), "warmup_batches": ref + 1, "wall_s": round(wall_s, 2),
               "written": run.get("written"), "demos_per_min_end_to_end": round(60 * (run.get("written") or 0)
                                                                                   / max(wall_s, 1e-9), 1),
               "demos_per_min_steady": steady, "rss_drift_pct": rss, "gpu_drift_pct": gpu,
               "rss_peak_bytes": max((r["rss_bytes"] for r in rows), default=None),
               "gpu_peak_bytes": max((r["gpu_used_bytes"] or 0 for r in rows), default=None) if self.cuda else None,
               "flat": (all(abs(d) <= flat_pct for d in drifts) if drifts else None), "flat_pct": flat_pct,
               "run": run}
        self.file.write(json.dumps(out) + "\n")
        self.file.close()
        return out


def soak(words: list[str], jsonl: Path, *, warmup: int = 3, flat_pct: float = 5.0, keep: bool = False,
         scratch: str | None = None) -> dict:
    """One `just generate WORDS` with a `Sampler` on every batch; returns the summary row."""
    from bindgen.cli import GENERATE_OPTIONS
    from bindgen.dataset import DatasetWriter
    from bindgen.generate import GenerateConfig, generate
    from bindgen.options import parse_kv
    from bindgen.preflight import check_device

    v = parse_kv("generate", words, GENERATE_OPTIONS)
    tmp = None
    if v["out"] is None:
        tmp = Path(tempfile.mkdtemp(prefix="bindgen-soak-", dir=scratch))
        out = tmp / v["scene"]
    else:
        out = Path(v["out"])
    cfg = GenerateConfig(
        scene=v["scene"], n=v["n"], seed=v["seed"], nworld=v["nworld"], split=v["split"], cameras=v["cameras"],
        res=v["res"], device=v["device"], ik=v["ik"], ik_workers=v["ik_workers"], deterministic=v["deterministic"],
        textures=v["textures"], specular=v["specular"])
    sampler = Sampler(jsonl, out, check_device(cfg.device))
    real_add = DatasetWriter.add

    def add(self, *a, **kw):
        real_add(self, *a, **kw)
        sampler.sample(self)

    DatasetWriter.add = add
    t0 = time.perf_counter()
    try:
        summary = generate(cfg, out, overwrite=v["overwrite"], rerun=v["rerun"], image_format=v["image_format"],
                           jpeg_quality=v["jpeg_quality"], progress=False)
        wall = time.perf_counter() - t0
        return sampler.summary(summary.as_dict(), wall, warmup, flat_pct)
    finally:
        DatasetWriter.add = real_add
        if not sampler.file.closed:
            sampler.file.close()
        if tmp is not None and not keep:
            shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jsonl", required=True, type=Path, help="where the per-batch samples and the summary go")
    ap.add_argument("--warmup", type=int, default=3, help="batches before the memory reference sample")
    ap.add_argument("--flat-pct", type=float, default=5.0, help="memory drift still called flat [%%]")
    ap.add_argument("--keep", action="store_true", help="keep the dataset (scratch out= only)")
    ap.add_argument("--scratch", default=None, help="parent of the scratch output (default: the temp dir)")
    ap.add_argument("words", nargs="*", help="`just generate` key=value words")
    args = ap.parse_args(argv)
    from bindgen.errors import BindgenError

    try:
        row = soak(args.words, args.jsonl, warmup=args.warmup, flat_pct=args.flat_pct, keep=args.keep,
                   scratch=args.scratch)
    except BindgenError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
