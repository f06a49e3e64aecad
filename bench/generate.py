"""Generation throughput: one JSON line per case (device, nworld).

For each case one batch of `nworld` episodes goes through the whole in-memory path (sample, expert,
IK, simulate + render, copy back, score) and the stages are timed separately:

  physics: the same batch in a simulator without rendering  -> world-steps/s
  render:  (simulate with rendering) - physics                -> images/s
  ik:      IK of the batch (mink on `--ik-workers` processes, or the Warp IK)
  demos/s: successful demos / (ik + simulate + copy + score), stages back to back; `pipelined`
           overlaps IK with simulation as the generator does (max of the two).

Also, with --cli, the wall time of `just generate scene=cube n=50` (a subprocess; warm kernel cache).

  python bench/generate.py --device cuda --nworld 64 1024 4096
  python bench/generate.py --device cpu --nworld 16 --cli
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

import numpy as np


def _sync():
    import warp as wp

    wp.synchronize()


def _free_bytes(device) -> int | None:
    return getattr(device, "free_memory", None) if device.is_cuda else None


def bench_case(task, device: str, nworld: int, res: int, ik_name: str, ik_workers: int, seed: int = 0,
               textures: bool = True) -> dict:
    import warp as wp

    from bindgen.generate import make_ik
    from bindgen.mjsim import plan_to_ctrl
    from bindgen.randomize import sample_episodes
    from bindgen.sim import BatchSim, SimConfig

    dev = wp.get_device(device)
    free0 = _free_bytes(dev)
    t0 = time.perf_counter()
    sim = BatchSim(task, SimConfig(nworld=nworld, device=device, res=(res, res), store_images=False,
                                   textures=textures))
    t_init = time.perf_counter() - t0
    free1 = _free_bytes(dev)
    phys = BatchSim(task, SimConfig(nworld=nworld, device=device, render=False))

    t0 = time.perf_counter()
    params = sample_episodes(task, seed, range(nworld), cameras="wide")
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
    ctrl = plan_to_ctrl(task, plan, ikr)

    def timed(s):
        s.load(params, ctrl)
        s.simulate()  # warm-up replay (first replays can be slower)
        _sync()
        s.load(params, ctrl)
        t = time.perf_counter()
        s.simulate()
        _sync()
        return time.perf_counter() - t

    t_sim = timed(sim)
    t_phys = timed(phys)
    t0 = time.perf_counter()
    rollout = sim.rollout(plan, with_images=False)
    outcome = task.evaluate(task, rollout)
    t_eval = time.perf_counter() - t0
    ok = int((outcome.success & ikr.reachable & ~rollout.diverged & ~rollout.overflow).sum())
    close = getattr(ik, "close", None)
    if close:
        close()

    steps = nworld * task.n_frames * task.record_every * sim.substeps
    images = nworld * task.n_frames * len(task.cameras.names)
    t_render = max(t_sim - t_phys, 1e-9)
    total = t_plan + t_ik + t_sim + t_eval
    return {
        "bench": "generate", "device": str(dev), "device_name": dev.name, "nworld": nworld, "res": res,
        "ik": ik_name, "ik_workers": ik_workers, "textures": textures, "success": ok, "episodes": nworld,
        "demos_per_s": ok / total, "demos_per_min": 60 * ok / total,
        "demos_per_s_pipelined": ok / max(t_plan + t_ik, t_sim + t_eval),
        "physics_world_steps_per_s": steps / t_phys, "images_per_s": images / t_render,
        "share_ik": t_ik / total, "share_physics": t_phys / total, "share_render": t_render / total,
        "share_other": (t_plan + t_eval) / total,
        "seconds": {"plan": t_plan, "ik": t_ik, "simulate": t_sim, "physics_only": t_phys, "copy_score": t_eval,
                    "init": t_init},
        "gpu_bytes_per_world": (free0 - free1) / nworld if free0 is not None else None,
    }


def bench_cli(n: int = 50) -> dict:
    out = Path(tempfile.mkdtemp()) / "cube"
    just = shutil.which("just")
    cmd = [just, "generate", "scene=cube", f"n={n}", f"out={out}"] if just else \
        [sys.executable, "-m", "bindgen.cli", "generate", "scene=cube", f"n={n}", f"out={out}"]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    wall = time.perf_counter() - t
    shutil.rmtree(out.parent, ignore_errors=True)
    summary = json.loads(p.stdout.strip().splitlines()[-1])["summary"] if p.returncode == 0 else None
    return {"bench": "just_generate", "command": " ".join(["just", *cmd[1:-1]]), "n": n, "wall_s": wall,
            "returncode": p.returncode, "summary": summary, "cpu_count": os.cpu_count(),
            **({"stderr_tail": p.stderr[-2000:]} if p.returncode else {})}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None, help="warp device (default: cuda if present, else cpu)")
    ap.add_argument("--nworld", type=int, nargs="+", default=None)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--ik", default="mink")
    ap.add_argument("--ik-workers", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    ap.add_argument("--cli", action="store_true", help="also time `just generate scene=cube n=50`")
    ap.add_argument("--scene", default="cube")
    ap.add_argument("--no-textures", action="store_true", help="render flat material colors")
    args = ap.parse_args()

    from bindgen.sim import default_device
    from scenes import get_scene

    device = args.device or default_device()
    nworlds = args.nworld or ([16] if device == "cpu" else [64, 1024, 4096])
    task = get_scene(args.scene)
    rows = []
    out_dir = os.environ.get("OUT")
    for nw in nworlds:
        row = bench_case(task, device, nw, args.res, args.ik, args.ik_workers, textures=not args.no_textures)
        rows.append(row)
        line = json.dumps(row)
        print(line, flush=True)
        if out_dir:
            with open(Path(out_dir) / "generate.jsonl", "a") as f:
                f.write(line + "\n")
    if args.cli:
        row = bench_cli()
        print(json.dumps(row), flush=True)
    print(f"{'nworld':>7} {'demos/min':>10} {'steps/s':>10} {'img/s':>9} {'ik%':>5} {'phys%':>6} {'rend%':>6}")
    for r in rows:
        print(f"{r['nworld']:>7} {r['demos_per_min']:>10.0f} {r['physics_world_steps_per_s']:>10.3g} "
              f"{r['images_per_s']:>9.3g} {100 * r['share_ik']:>5.1f} {100 * r['share_physics']:>6.1f} "
              f"{100 * r['share_render']:>6.1f}")


if __name__ == "__main__":
    main()
