"""Generation throughput: one JSON line per case (device, nworld, render variant).

For each case one batch of `nworld` episodes goes through the whole in-memory path (sample, expert,
IK, simulate + render, copy back, score) and the stages are timed separately:

  physics: the same batch in a simulator without rendering  -> world-steps/s
  render:  (simulate with rendering) - physics                -> images/s
  ik:      IK of the batch (mink on `--ik-workers` processes, or the Warp IK)
  demos/s: successful demos / (ik + simulate + copy + score), stages back to back; `pipelined`
           overlaps IK with simulation as the generator does (max of the two).

Render variants (`--variants`, see VARIANTS) share the planning, IK and physics timings. With --stream K, the
`Generator` itself is timed end to end over K batches after a warm-up one (pipelined: planning and IK of the
next batch in its thread, the next batch launched while this one is scored), frames rendered but not kept.
With --cli, the wall time of `just generate scene=cube n=50` (a subprocess; warm kernel cache); `--cli-n 4096
--cli-args nworld=2048` times the on-disk path at scale instead (demos/min on disk, start-up included).

  python bench/generate.py --device cuda --ik warp --nworld 8192 32768 --variants default flat
  python bench/generate.py --device cuda --ik warp --nworld 32768 --skip-stages --stream 2 --variants flat
  python bench/generate.py --device cpu --nworld 16 --cli
  python bench/generate.py --device cpu --nworld 13 --write    (the CPU path stage by stage, writing included)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import benchlog  # bench/ is sys.path[0] when a bench script runs
import numpy as np


def _sync():
    import warp as wp

    wp.synchronize()


def _free_bytes(device) -> int | None:
    return getattr(device, "free_memory", None) if device.is_cuda else None


VARIANTS = {
    "default": {},  # textures, no specular highlights
    "specular": {"specular": True},  # the look before 2026-12-13's change of default
    "flat": {"textures": False},
}
"""Render variants (SimConfig fields); physics is the same in all of them."""


def _timed(sim, params, ctrl) -> float:
    """Seconds of one whole-episode replay, after a warm-up replay of a few frames."""
    sim.load(params, ctrl)
    sim.reset()
    for _ in range(3):
        sim.observe()
        sim.act()
    _sync()
    sim.load(params, ctrl)
    t = time.perf_counter()
    sim.simulate()
    _sync()
    return time.perf_counter() - t


def import_seconds() -> float:
    """Seconds a fresh Python process takes to import Warp, mujoco-warp and the simulator module (what every
    simulator process pays before its first kernel loads)."""
    code = "import time; t = time.perf_counter(); import mujoco_warp, bindgen.sim; print(time.perf_counter() - t)"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1], check=True)
    return float(p.stdout.strip().splitlines()[-1])


def bench_nworld(task, device: str, nworld: int, res: int, ik_name: str, ik_workers: int, variants: list[str],
                 seed: int = 0, write: bool = False) -> list[dict]:
    """One JSON row per render variant for a batch of `nworld` episodes (planning, IK and physics shared).
    With `write`, the first variant's images are kept and the batch goes through the dataset writer too
    (PNG encoding and Parquet, one process: the CPU path's writer), timed as `copy_images` and `encode_write`."""
    import warp as wp

    from bindgen.generate import make_ik
    from bindgen.mjsim import plan_to_ctrl
    from bindgen.randomize import WIDE, sample_episodes
    from bindgen.sim import BatchSim, SimConfig

    dev = wp.get_device(device)
    t0 = time.perf_counter()
    params = sample_episodes(task, seed, range(nworld), cameras=WIDE)
    plan = task.expert(task, params)
    t_plan = time.perf_counter() - t0
    ik = make_ik(ik_name, task, ik_workers, device=device, nworld=nworld)
    q0 = np.tile(np.asarray(task.home_qpos), (nworld, 1))
    if ik_name == "mink" and ik_workers > 1:  # start the pool outside the timed region
        ik.solve(type(plan)(plan.pos[:ik_workers], plan.quat[:ik_workers], plan.gripper[:ik_workers],
                            plan.phase[:ik_workers]), q0[:ik_workers])
    elif ik_name != "mink":
        ik.solve(plan, q0)  # compile and capture
    t0 = time.perf_counter()
    ikr = ik.solve(plan, q0)
    t_ik = time.perf_counter() - t0
    close = getattr(ik, "close", None)
    if close:
        close()
    ctrl = plan_to_ctrl(task, plan, ikr)

    t0 = time.perf_counter()
    phys = BatchSim(task, SimConfig(nworld=nworld, device=device, render=False))
    t_init_phys = time.perf_counter() - t0  # the first simulator of the process: module loading included
    t_phys = _timed(phys, params, ctrl)
    del phys
    rows = []
    for name in variants:
        keep = write and name == variants[0]
        free0 = _free_bytes(dev)
        t0 = time.perf_counter()
        sim = BatchSim(task, SimConfig(nworld=nworld, device=device, res=(res, res), store_images=keep,
                                       **VARIANTS[name]))
        t_init = time.perf_counter() - t0
        free1 = _free_bytes(dev)
        t_sim = _timed(sim, params, ctrl)
        t0 = time.perf_counter()
        rollout = sim.rollout(plan, with_images=False)
        outcome = task.evaluate(task, rollout)
        t_eval = time.perf_counter() - t0
        ok = int((outcome.success & ikr.reachable & ~rollout.diverged & ~rollout.overflow).sum())
        extra = {}
        if keep:
            extra = _time_write(task, sim, plan, params, outcome)
        steps = nworld * task.n_frames * task.record_every * sim.substeps
        images = nworld * task.n_frames * len(task.cameras.names)
        t_render = max(t_sim - t_phys, 1e-9)
        total = t_plan + t_ik + t_sim + t_eval
        rows.append({
            "bench": "generate", "device": str(dev), "device_name": dev.name, "nworld": nworld, "res": res,
            "ik": ik_name, "ik_workers": ik_workers, "variant": name, **VARIANTS[name], "success": ok,
            "episodes": nworld, "demos_per_s": ok / total, "demos_per_min": 60 * ok / total,
            "demos_per_min_pipelined": 60 * ok / max(t_plan + t_ik, t_sim + t_eval),
            "physics_world_steps_per_s": steps / t_phys, "images_per_s": images / t_render,
            "share_ik": t_ik / total, "share_physics": t_phys / total, "share_render": t_render / total,
            "share_other": (t_plan + t_eval) / total,
            "seconds": {"plan": t_plan, "ik": t_ik, "simulate": t_sim, "physics_only": t_phys, "copy_score": t_eval,
                        "init_physics": t_init_phys, "init": t_init, **extra},
            "gpu_bytes_per_world": (free0 - free1) / nworld if free0 is not None else None,
        })
        del sim
    return rows


def _time_write(task, sim, plan, params, outcome) -> dict:
    """Seconds to bring a batch's images to the host and to write the batch as a dataset (in this process)."""
    from bindgen.dataset import DatasetWriter

    t0 = time.perf_counter()
    rollout = sim.rollout(plan, with_images=True)
    t_copy = time.perf_counter() - t0
    tmp = Path(tempfile.mkdtemp())
    try:
        t0 = time.perf_counter()
        with DatasetWriter(tmp / "ds", task) as writer:
            writer.add(rollout, params, outcome, copy=False)
        t_write = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"copy_images": t_copy, "encode_write": t_write}


def bench_stream(task_name: str, device: str, nworld: int, res: int, variant: str, batches: int) -> dict:
    """End to end in memory: the `Generator` (planning + IK of the next batch in its thread, simulation and
    rendering on the device, records to the host, scoring), `batches` batches after a warm-up one, images
    rendered on the device and not retained (`store_images=False`: what the throughput bound is)."""
    import warp as wp

    from bindgen.generate import GenerateConfig, Generator

    cfg = GenerateConfig(scene=task_name, n=1, nworld=nworld, res=(res, res), device=device, cameras="wide",
                         **VARIANTS[variant])
    t0 = time.perf_counter()
    gen = Generator(cfg, store_images=False)
    it = gen.batches()
    next(it)  # compile, capture, first batch
    t_warm = time.perf_counter() - t0
    ok, t0 = 0, time.perf_counter()
    for _ in range(batches):
        ok += int(next(it).accepted.sum())
    dt = time.perf_counter() - t0
    gen.close()
    return {"bench": "generate_stream", "device": device, "device_name": wp.get_device(device).name,
            "nworld": nworld, "res": res, "variant": variant,
            "ik": gen.cfg.ik, "batches": batches, "accepted": ok, "episodes": batches * nworld, "seconds": dt,
            "demos_per_min": 60 * ok / dt, "warmup_s": t_warm}


def bench_cli(n: int = 50, extra: tuple[str, ...] = ()) -> dict:
    from bindgen.generate import usable_cpus  # affinity, capped by the container's CPU quota

    out = Path(tempfile.mkdtemp()) / "cube"
    just = shutil.which("just")
    words = ["generate", "scene=cube", f"n={n}", *extra, f"out={out}"]
    cmd = [just, *words] if just else [sys.executable, "-m", "bindgen.cli", *words]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    wall = time.perf_counter() - t
    shutil.rmtree(out.parent, ignore_errors=True)
    summary = json.loads(p.stdout.strip().splitlines()[-1])["summary"] if p.returncode == 0 else None
    # After the first batch is in, every demo (the first batch's too) still has to be written: the rate of that
    # part is what the pipeline sustains once filled, the figure a much longer run approaches if the simulator
    # keeps up (a diagnostic; the target is the end-to-end rate above it).
    first = (summary or {}).get("timing", {}).get("first_batch")
    after_first = 60 * n / (summary["seconds"] - first) if first is not None and summary["seconds"] > first else None
    return {"bench": "just_generate", "command": " ".join(["just", *words[:-1]]), "n": n, "wall_s": wall,
            "demos_per_min_on_disk": 60 * n / wall if p.returncode == 0 else None,
            "demos_per_min_after_first_batch": after_first,
            "returncode": p.returncode, "summary": summary, "cpu_count": os.cpu_count(), "usable_cpus": usable_cpus(),
            **({"stderr_tail": p.stderr[-2000:]} if p.returncode else {})}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None, help="warp device (default: cuda if present, else cpu)")
    ap.add_argument("--nworld", type=int, nargs="+", default=None)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--ik", default="mink")
    ap.add_argument("--ik-workers", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    ap.add_argument("--cli", action="store_true", help="also time `just generate scene=cube n=50`")
    ap.add_argument("--cli-n", type=int, default=50, help="demos of the --cli run")
    ap.add_argument("--cli-args", nargs="*", default=[], help="extra key=value words of the --cli run")
    ap.add_argument("--scene", default="cube")
    ap.add_argument("--stream", type=int, default=0, metavar="K",
                    help="also time K batches of the Generator end to end (pipelined, in memory) per case")
    ap.add_argument("--skip-stages", action="store_true", help="only the --stream measurement")
    ap.add_argument("--write", action="store_true",
                    help="also time the first variant's batch through the dataset writer, and the imports")
    ap.add_argument("--variants", nargs="+", default=["default"], choices=sorted(VARIANTS),
                    help="render variants to time (physics, planning and IK are shared)")
    args = ap.parse_args()

    from bindgen.sim import default_device
    from scenes import get_scene

    device = args.device or default_device()
    nworlds = args.nworld or ([16] if device == "cpu" else [64, 1024, 4096])
    task = get_scene(args.scene)
    rows = []

    def emit(row):
        benchlog.emit(row, benchlog.out_path("generate.jsonl"))

    if args.write:
        emit({"bench": "generate_imports", "seconds": import_seconds()})
    for nw in nworlds:
        if not args.skip_stages:
            for row in bench_nworld(task, device, nw, args.res, args.ik, args.ik_workers, args.variants,
                                    write=args.write):
                rows.append(row)
                emit(row)
        if args.stream:
            for v in args.variants:
                emit(bench_stream(args.scene, device, nw, args.res, v, args.stream))
    if args.cli:
        row = bench_cli(args.cli_n, tuple(args.cli_args))
        print(json.dumps(row), flush=True)
    print(f"{'nworld':>7} {'variant':>12} {'demos/min':>10} {'steps/s':>10} {'img/s':>9} {'ik%':>5} {'phys%':>6} "
          f"{'rend%':>6}")
    for r in rows:
        print(f"{r['nworld']:>7} {r['variant']:>12} {r['demos_per_min']:>10.0f} "
              f"{r['physics_world_steps_per_s']:>10.3g} {r['images_per_s']:>9.3g} {100 * r['share_ik']:>5.1f} "
              f"{100 * r['share_physics']:>6.1f} {100 * r['share_render']:>6.1f}")


if __name__ == "__main__":
    main()
