"""Correctness of the batched simulator on a GPU, against CPU references (one JSON line per check).

The CPU reference is made here (`--make-ref`, Warp's CPU device) and carried to the GPU machine:

  python bench/cuda_check.py --make-ref .device/ref.npz          # on the CPU
  python bench/cuda_check.py --ref .device/ref.npz               # on the GPU

Checks: CUDA vs CPU trajectories of the same episodes (float32 on both devices; contact-rich phases
are chaotic, so the first second is compared pointwise and the outcome over the whole episode);
nworld/order invariance on CUDA (default and deterministic mode); the cube's projection lands on red
pixels of the scene camera.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

SEED, N = 11, 8
FIRST_SECOND = 10  # frames


def _batch(device: str, index, nworld: int, res: int = 64, deterministic: bool = False, cameras=None):
    from bindgen.ik import MinkIK
    from bindgen.mjsim import plan_to_ctrl
    from bindgen.randomize import WIDE, sample_episodes
    from bindgen.sim import BatchSim, SimConfig
    from scenes import get_scene

    task = get_scene("cube")
    params = sample_episodes(task, SEED, index, cameras=cameras or WIDE)
    plan = task.expert(task, params)
    ik = MinkIK(task).solve(plan, np.tile(task.home_qpos, (len(params), 1)))
    sim = BatchSim(task, SimConfig(nworld=nworld, device=device, res=(res, res), deterministic=deterministic))
    sim.load(params, plan_to_ctrl(task, plan, ik))
    sim.simulate()
    r = sim.rollout(plan)
    return task, params, r, task.evaluate(task, r)


def make_ref(path: str) -> None:
    _, _, r, o = _batch("cpu", range(N), N)
    np.savez_compressed(path, tcp_pos=r.tcp_pos, object_pos=r.object_pos, progress=o.progress, success=o.success)
    print(json.dumps({"ref": path, "success": int(o.success.sum()), "n": N}))


def check(ref_path: str | None, device: str) -> None:
    from bindgen.camera import project

    task, params, r, o = _batch(device, range(N), N)
    if ref_path:
        ref = np.load(ref_path)
        d1 = np.abs(r.tcp_pos[:, :FIRST_SECOND] - ref["tcp_pos"][:, :FIRST_SECOND]).max()
        dall = np.abs(r.object_pos - ref["object_pos"]).max(axis=(1, 2))
        print(json.dumps({"check": "cuda_vs_cpu", "max_tcp_diff_first_second_m": float(d1),
                          "max_object_diff_whole_episode_m": dall.tolist(),
                          "success_cuda": o.success.tolist(), "success_cpu": ref["success"].tolist(),
                          "progress_cuda": o.progress.tolist(), "progress_cpu": ref["progress"].tolist()}),
              flush=True)
    for det in (False, True):
        _, _, ra, _ = _batch(device, range(N), N, deterministic=det)
        order = np.array([5, 2, 7, 0])
        _, _, rb, _ = _batch(device, order, 13, deterministic=det)
        diff = {k: float(np.abs(getattr(rb, k) - getattr(ra, k)[order]).max()) for k in ("tcp_pos", "object_pos")}
        print(json.dumps({"check": "nworld_and_order_invariance", "deterministic": det, "max_abs_diff": diff}),
              flush=True)
    hits = 0
    for b in range(N):
        K, T = r.intrinsics[b, 0, 0].astype(float), r.extrinsics[b, 0, 0].astype(float)
        uv, depth = project(r.object_pos[b, 0], K, T)
        px = r.images["scene"][b, 0, int(uv[1]), int(uv[0])].astype(int)
        hits += int(px[0] > 80 and px[0] > 2 * px[1] and px[0] > 2 * px[2])
    print(json.dumps({"check": "projection_hits_cube", "hits": hits, "n": N}), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--make-ref", default=None)
    ap.add_argument("--ref", default=None)
    ap.add_argument("--device", default="cuda")
    a = ap.parse_args()
    if a.make_ref:
        make_ref(a.make_ref)
    else:
        check(a.ref, a.device)


if __name__ == "__main__":
    main()
