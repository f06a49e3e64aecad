"""Plain-MuJoCo baseline for generation throughput: one process per core, each running whole demos
one after another with mink IK and `mujoco.mj_step` (the same episodes, expert and scoring as the
batched generator), rendering both cameras at 128 x 128 on every recorded frame with MuJoCo's own
OpenGL renderer (headless through `MUJOCO_GL=egl`, set here unless given). Where no OpenGL backend
works, it says so in the JSON line and runs physics + IK only (a lower bound on the real cost);
`--no-render` forces that. One JSON line.

  python bench/baseline_mujoco.py --episodes-per-proc 8 [--procs N] [--no-render]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time

import numpy as np


def _worker(args) -> dict:
    rank, n, seed, render = args
    from bindgen.ik import MinkIK
    from bindgen.mjsim import plan_to_ctrl, rollout_mujoco
    from bindgen.randomize import WIDE, sample_episodes
    from scenes import get_scene

    task = get_scene("cube")
    ik = MinkIK(task)
    t_ik = t_sim = 0.0
    ok = 0
    t0 = time.perf_counter()
    for i in range(n):
        params = sample_episodes(task, seed, [rank * n + i], cameras=WIDE)
        plan = task.expert(task, params)
        t = time.perf_counter()
        res = ik.solve(plan, np.tile(task.home_qpos, (1, 1)))
        t_ik += time.perf_counter() - t
        t = time.perf_counter()
        r = rollout_mujoco(task, params, plan_to_ctrl(task, plan, res), plan, render=render)
        t_sim += time.perf_counter() - t
        ok += int(task.evaluate(task, r).success[0] and res.reachable[0])
    return {"demos": n, "success": ok, "seconds": time.perf_counter() - t0, "ik_s": t_ik, "sim_s": t_sim}


def _probe_renderer() -> None:
    import mujoco

    from bindgen.mjsim import load_model
    from scenes import get_scene

    mujoco.Renderer(load_model(get_scene("cube")), 16, 16).close()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--procs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--episodes-per-proc", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-render", action="store_true", help="physics + IK only")
    a = ap.parse_args()
    render = not a.no_render
    if render:
        os.environ.setdefault("MUJOCO_GL", "egl")  # inherited by the spawned workers
        rendering = f"mujoco.Renderer (MUJOCO_GL={os.environ['MUJOCO_GL']}), 2 cameras at 128 x 128"
        try:
            _probe_renderer()
        except Exception as e:  # no OpenGL backend here: the workers must not try it either
            render, rendering = False, f"none: MuJoCo's renderer failed here ({type(e).__name__}: {e})"
            os.environ.pop("MUJOCO_GL")
    else:
        rendering = "none (--no-render)"
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(a.procs) as pool:
        rows = pool.map(_worker, [(r, a.episodes_per_proc, a.seed, render) for r in range(a.procs)])
    wall = time.perf_counter() - t0
    demos = sum(r["demos"] for r in rows)
    per_proc = float(np.mean([r["seconds"] / r["demos"] for r in rows]))
    out = {
        "bench": "baseline_mujoco", "procs": a.procs, "demos": demos, "success": sum(r["success"] for r in rows),
        "wall_s": wall, "seconds_per_demo_per_proc": per_proc,
        "demos_per_min": 60.0 * a.procs / per_proc,  # steady state, start-up excluded
        "share_ik": sum(r["ik_s"] for r in rows) / sum(r["seconds"] for r in rows),
        "rendering": rendering,
    }
    print(json.dumps(out))
    if os.environ.get("OUT"):
        with open(os.path.join(os.environ["OUT"], "baseline.jsonl"), "a") as f:
            f.write(json.dumps(out) + "\n")


if __name__ == "__main__":
    main()
