"""Training throughput of the trainer (`policy.train.train`): one JSON line per (policy, source).

Sources, each built once and shared by the policies:

  buffer: a fixed pool of demos simulated up front and held in an in-memory EpisodeBuffer on the
          trainer's device (what `pool=N` and a dataset source train from): the training step alone.
  stream: the endless stream (the simulator renders new demos on the same device every `refresh`
          steps while the trainer trains): what `source=stream` costs end to end.

Each case runs `--steps` trainer steps with the default policy config (bf16 autocast on CUDA) and
reports samples/s over the log windows after the first (the first one holds compilation and
warm-up; it is reported separately), the final loss and the peak GPU memory.

  python bench/train.py                        # CUDA, 128 x 128, batch 64; < 3 minutes on an H100
  python bench/train.py --device cpu --small   # CPU smoke test (32 x 32, tiny configs)

Writes the lines to $OUT/train.jsonl as well when OUT is set.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from benchlog import emit, out_path  # bench/ is sys.path[0] when a bench script runs

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SMALL_BACKBONE = dict(name="cnn", feature_dim=16, widths=(16, 32, 32), norm_groups=4, token_dim=16, stride=4)
SMALL = {
    "bind": dict(backbone=SMALL_BACKBONE, pixel_grid=8, n_heights=8, scorer_hidden=(32, 32), phi_dim=16,
                 head_hidden=(32,),
                 query_hidden=16),
    "act": dict(backbone=SMALL_BACKBONE, hidden=(32,)),
    "motion_tracks": dict(backbone=SMALL_BACKBONE, hidden=(32,)),
    "diffusion": dict(backbone=SMALL_BACKBONE, down_dims=(16, 32), n_groups=4, time_embed_dim=16, infer_steps=4),
}


def device_name(device: str) -> str:
    import torch

    if device.startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, {torch.get_num_threads()} "\
           f"torch threads)"




def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None, help="cuda (default when present) or cpu")
    ap.add_argument("--small", action="store_true", help="tiny configs, 32 x 32, few steps (CPU smoke test)")
    ap.add_argument("--policies", nargs="+", default=["bind", "act", "motion_tracks", "diffusion"])
    ap.add_argument("--sources", nargs="+", default=["buffer", "stream"], choices=["buffer", "stream"])
    ap.add_argument("--bind-backends", nargs="*", default=[],
                    help="extra BIND cases with these backends (torch, warp, fused) besides the config default")
    ap.add_argument("--batch", type=int, default=None, help="samples per step (default 64; small: 8)")
    ap.add_argument("--res", type=int, default=None, help="image size (default 128; small: 32)")
    ap.add_argument("--steps", type=int, default=None, help="steps per case (default 150; small: 6)")
    ap.add_argument("--window", type=int, default=None, help="steps per log window (default 50; small: 2)")
    ap.add_argument("--pool", type=int, default=None, help="demos of the buffer source (default 64; small: 2)")
    ap.add_argument("--nworld", type=int, default=None, help="worlds per simulated batch (default 256; small: 4)")
    ap.add_argument("--refresh", type=int, default=50, help="stream: steps per simulated batch")
    ap.add_argument("--budget-s", type=float, default=170.0, help="skip the remaining cases after this many seconds")
    args = ap.parse_args()

    import torch

    from policy.config import config_from_dict
    from policy.train import TrainConfig, build_source, setup_distributed, train

    t_start = time.perf_counter()
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    small = args.small
    batch = args.batch or (8 if small else 64)
    res = args.res or (32 if small else 128)
    steps = args.steps or (6 if small else 150)
    window = args.window or (2 if small else 50)
    pool = args.pool or (2 if small else 64)
    nworld = args.nworld or (4 if small else 256)
    if steps < 2 * window:
        ap.error(f"--steps ({steps}) must cover at least two log windows of --window ({window})")
    out_file = out_path("train.jsonl")
    dist = setup_distributed(device)
    gpu = device_name(str(dist.device))
    cases = [(p, None) for p in args.policies] + [("bind", b) for b in args.bind_backends]
    common = dict(steps=steps, batch_size=batch, log_every=window, ckpt_every=0, device=device, progress=False,
                  res=(res, res), nworld=nworld, ik_workers=0 if small else 1, refresh=args.refresh, overwrite=True)

    def overrides(name: str, backend: str | None) -> dict:
        o = dict(SMALL[name]) if small else {}
        if backend is not None:
            o["backend"] = backend
        return o

    chunk = config_from_dict("bind", overrides("bind", None)).chunk
    assert all(config_from_dict(p, overrides(p, b)).chunk == chunk for p, b in cases)
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        for kind in args.sources:
            t0 = time.perf_counter()
            src_cfg = TrainConfig(policy="bind", source="stream", pool=pool if kind == "buffer" else None,
                                  overrides=overrides("bind", None), **common)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            source = build_source(src_cfg, dist, chunk, None)
            emit({"bench": "train", "case": "source", "source": kind, "device": gpu,
                  "seconds": round(time.perf_counter() - t0, 2), "describe": source.describe()}, out_file)
            try:
                for name, backend in cases:
                    if time.perf_counter() - t_start > args.budget_s:
                        emit({"bench": "train", "policy": name, "source": kind, "skipped": "time budget"}, out_file)
                        continue
                    cfg = TrainConfig(policy=name, source="stream", pool=src_cfg.pool,
                                      overrides=overrides(name, backend), out=str(Path(tmp) / f"{name}-{kind}"),
                                      **common)
                    if device.startswith("cuda"):
                        torch.cuda.reset_peak_memory_stats()
                    t0 = time.perf_counter()
                    run = train(cfg, source=source)
                    seconds = time.perf_counter() - t0
                    lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
                    lines = [ln for ln in lines if "samples_per_s" in ln]
                    later = [ln["samples_per_s"] for ln in lines[1:]]
                    pcfg = json.loads((run / "config.json").read_text())["policy_config"]
                    rec = {"bench": "train", "policy": name, "source": kind, "device": gpu,
                           "backend": pcfg.get("backend"), "amp": "bf16" if device.startswith("cuda") else "off",
                           "batch": batch, "res": res, "steps": steps, "window": window,
                           "samples_per_s": round(sum(later) / len(later), 1),
                           "samples_per_s_first_window": round(lines[0]["samples_per_s"], 1),
                           "steps_per_s": round(sum(later) / len(later) / batch, 2),
                           "final_loss": round(lines[-1]["loss"], 4), "seconds": round(seconds, 1),
                           "simulated": source.describe().get("simulated")}
                    if device.startswith("cuda"):
                        rec["peak_mem_gb"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
                    emit(rec, out_file)
            finally:
                source.close()
    emit({"bench": "train", "case": "total", "seconds": round(time.perf_counter() - t_start, 1)}, out_file)
    return 0


if __name__ == "__main__":
    sys.exit(main())
