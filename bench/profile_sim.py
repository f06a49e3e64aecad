"""Per-kernel GPU time of one physics step and of one render of the batched simulator.

Runs a batch of expert episodes to the middle of the episode (cube in the gripper, contacts active) through
the captured graphs, then replays physics steps and renders eagerly under `wp.timing_begin` (CUDA activity
timing), and prints one JSON line per stage with the kernels that take most of it. Use it to see what bounds
`bench/generate.py`.

  python bench/profile_sim.py --nworld 8192 --frames 40
"""

from __future__ import annotations

import argparse
import collections
import json
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nworld", type=int, default=8192)
    ap.add_argument("--frames", type=int, default=40, help="frames simulated before profiling (10 Hz)")
    ap.add_argument("--steps", type=int, default=20, help="physics steps profiled")
    ap.add_argument("--renders", type=int, default=5)
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--scene", default="cube")
    ap.add_argument("--no-textures", action="store_true")
    args = ap.parse_args()

    import mujoco_warp as mjw
    import warp as wp

    from bindgen.generate import make_ik
    from bindgen.mjsim import plan_to_ctrl
    from bindgen.randomize import WIDE, sample_episodes
    from bindgen.sim import BatchSim, SimConfig
    from scenes import get_scene

    task = get_scene(args.scene)
    nw = args.nworld
    sim = BatchSim(task, SimConfig(nworld=nw, store_images=False, textures=not args.no_textures))
    params = sample_episodes(task, 0, range(nw), cameras=WIDE)
    plan = task.expert(task, params)
    ik = make_ik("warp" if sim.device.is_cuda else "mink", task, 1, device=str(sim.device), nworld=nw)
    ikr = ik.solve(plan, np.tile(np.asarray(task.home_qpos), (nw, 1)))
    sim.load(params, plan_to_ctrl(task, plan, ikr))
    sim.reset()
    for _ in range(args.frames):
        sim.observe()
        sim.act()
    wp.synchronize()
    print(json.dumps({"bench": "profile_sim", "device": sim.device.name, "nworld": nw, "frame": args.frames,
                      "ncon_mean": float(sim.d.nacon.numpy()[0]) / nw,
                      "nefc_mean": float(sim.d.nefc.numpy().mean())}), flush=True)

    def profile(name, fn, reps, per):
        with wp.ScopedDevice(sim.device):
            fn()  # warm-up
            wp.synchronize()
            t = time.perf_counter()
            wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
            for _ in range(reps):
                fn()
            res = wp.timing_end()
            wall = time.perf_counter() - t
        agg = collections.defaultdict(lambda: [0, 0.0])
        for r in res:
            a = agg[r.name]
            a[0] += 1
            a[1] += r.elapsed
        total = sum(a[1] for a in agg.values())
        top = sorted(agg.items(), key=lambda kv: -kv[1][1])[: args.top]
        print(json.dumps({
            "bench": "profile_sim", "stage": name, "nworld": nw, "kernel_ms_per_" + per: total / reps,
            "launches_per_" + per: sum(a[0] for a in agg.values()) / reps, "eager_wall_ms": 1e3 * wall / reps,
            "rate_per_s": nw * reps / (total * 1e-3) if total else None,
            "top": [{"kernel": k, "share": round(a[1] / total, 4) if total else None, "ms": round(a[1] / reps, 4)}
                    for k, a in top],
        }), flush=True)

    profile("physics", lambda: mjw.step(sim.m, sim.d), args.steps, "step")
    if sim.rc is not None:
        def render():
            mjw.refit_bvh(sim.m, sim.d, sim.rc)
            mjw.render(sim.m, sim.d, sim.rc)
        profile("render", render, args.renders, "frame")


if __name__ == "__main__":
    main()
