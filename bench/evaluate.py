"""Closed-loop evaluation throughput: one JSON line per case (device, policy, nworld, ik).

Each case builds an `Evaluator` (simulator + IK; build time reported separately), runs one warm-up
evaluation, then times `Evaluator.run` on `nworld` episodes (one batch): total episodes/s and the
time spent in the simulator (observe + act + copy back), the policy and the IK. On CUDA the split is
approximate (launches are asynchronous; the policy/IK times include waiting for the simulator).

Policies: expert (scripted plan, no network), frozen (home pose), bind (an untrained BindPolicy at
its default size: 2 views, 32 x 32 grid, 32 heights; `--res` sets the image size).

  python bench/evaluate.py --device cuda --nworld 50 196 1024 --policy expert bind --ik mink warp --res 128
  python bench/evaluate.py --device cpu --nworld 6 --policy expert bind --res 32
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo's policy package, whatever is installed


def make(policy: str, task, params, res: int, device: str):
    from policy.evaluate import ExpertPolicy, FrozenPolicy

    if policy == "expert":
        return ExpertPolicy(task, params)
    if policy == "frozen":
        return FrozenPolicy(task)
    import torch

    from bindgen.expert import plan_action
    from policy import make_policy
    from policy.processing import compute_stats

    torch.manual_seed(0)
    a = plan_action(task.expert(task, params), task.record_every, task.n_frames)
    pol = make_policy("bind", {"image_size": (res, res), "views": tuple(task.cameras.names)},
                      stats=compute_stats(a, a))
    return pol.to(device)


def bench_case(device: str, policy: str, nworld: int, ik: str, res: int, seed: int) -> dict:
    import warp as wp

    from policy.evaluate import EvalConfig, Evaluator

    cfg = EvalConfig(n=nworld, nworld=nworld, device=device, res=(res, res), ik=ik, seed=seed)
    t0 = time.perf_counter()
    ev = Evaluator(cfg)
    t_build = time.perf_counter() - t0
    pol = make(policy, ev.task, ev.episodes(), res, str(wp.device_to_torch(ev.sim.device)))
    ev.run(pol)  # warm-up (first replays, torch kernels, IK pool)
    wp.synchronize()
    r = ev.run(pol)
    ev.close()
    s = r.summary
    return {"device": device, "policy": policy, "nworld": nworld, "ik": ik, "res": res, "build_s": round(t_build, 2),
            "seconds": s["seconds"], "episodes_per_s": s["episodes_per_s"], "sim_s": s["sim_seconds"],
            "policy_s": s["policy_seconds"], "ik_s": s["ik_seconds"], "mean_progress": s["mean_progress"],
            "frames": ev.task.n_frames, "card": wp.get_device(device).name}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--nworld", type=int, nargs="+", default=[6])
    ap.add_argument("--policy", nargs="+", default=["expert"], choices=["expert", "frozen", "bind"])
    ap.add_argument("--ik", nargs="+", default=["mink"], choices=["mink", "warp"])
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--seed", type=int, default=10_000)
    a = ap.parse_args()
    for nw in a.nworld:
        for pol in a.policy:
            for ik in a.ik:
                print(json.dumps(bench_case(a.device, pol, nw, ik, a.res, a.seed)), flush=True)


if __name__ == "__main__":
    main()
