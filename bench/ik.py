"""IK throughput: WarpIK (batched, Warp) vs MinkIK (mink + daqp, one CPU core), one JSON line per case.

Plans are the cube scene's real expert plans (400 ticks) from `sample_episodes(task, 0, range(nworld))`.

  mink:  MinkIK in this process on a few episodes -> us per solve, solves/s per core.
  warp:  per (device, nworld), after compile and capture:
         device_ms  one whole plan batch with the inputs already on the device (`solve_device`:
                    one graph replay + synchronize), median of --reps -> solves/s = nworld * 400 / t;
         host_ms    the same through `solve(plan, q0)` from numpy (H2D, solve, D2H, float64);
         tick_ms    one closed-loop tick for all worlds (`solve_device` with N = 1);
         agreement  with the mink sample run on the same episodes: max joint difference [rad], and
                    max TCP error after the last tick [m].
         mink_cores_equiv = warp solves/s / mink solves/s per core.

  python bench/ik.py                        # CUDA nworld 64 1024 4096 8192 (+ 8192 in blocks of 256),
                                            # CPU 64, mink (H100: < 90 s)
  python bench/ik.py --device cpu --small   # CPU smoke test

JSON lines also go to $OUT/ik.jsonl when $OUT is set; a compact table is printed at the end.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from benchlog import emit, out_path  # bench/ is sys.path[0] when a bench script runs

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))




def _plans(task, n: int):
    from bindgen.randomize import sample_episodes

    plan = task.expert(task, sample_episodes(task, 0, range(n)))
    return plan, np.tile(np.asarray(task.home_qpos, np.float64), (n, 1))


def bench_mink(task, k: int) -> tuple[dict, object]:
    from bindgen.ik import MinkIK

    plan, q0 = _plans(task, k)
    ik = MinkIK(task)
    ik.solve(type(plan)(plan.pos[:1, :5], plan.quat[:1, :5], plan.gripper[:1, :5], plan.phase[:1, :5]), q0[:1])
    t0 = time.perf_counter()
    res = ik.solve(plan, q0)
    dt = time.perf_counter() - t0
    n = plan.pos.shape[0] * plan.pos.shape[1]
    rec = {"case": "mink", "device": "cpu (1 core)", "episodes": k, "solves": n, "us_per_solve": dt / n * 1e6,
           "solves_per_s_per_core": n / dt, "ms_per_plan": dt / k * 1e3, "reachable": int(res.reachable.sum())}
    return rec, res


def bench_warp(task, device: str, nworld: int, reps: int, mink_res, mink_k: int, block_dim: int = 64) -> dict:
    import warp as wp

    from bindgen.ik import WarpIK

    plan, q0 = _plans(task, nworld)
    N = plan.pos.shape[1]
    t0 = time.perf_counter()
    ik = WarpIK(task, nworld_max=nworld, device=device, block_dim=block_dim)
    t_init = time.perf_counter() - t0
    dev = ik.device

    # Device path: targets written once into the solver's own buffers; time graph replays only.
    pos, quat, q0_wp = ik.input_views(N, nworld)
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    pos.assign(f32(plan.pos.transpose(1, 0, 2)))
    quat.assign(f32(plan.quat.transpose(1, 0, 2)))
    q0_wp.assign(f32(q0))
    ik.solve_device(pos, quat, q0_wp)
    wp.synchronize_device(dev)
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        out = ik.solve_device(pos, quat, q0_wp)
        wp.synchronize_device(dev)
        times.append(time.perf_counter() - t)
    device_s = float(np.median(times))
    qpos_dev = out.qpos.numpy()

    # One closed-loop tick for every world (views of the plan's first tick).
    tp, tq, tq0 = ik.input_views(1, nworld)
    ik.solve_device(tp, tq, tq0)
    wp.synchronize_device(dev)
    ticks = []
    for _ in range(max(reps, 5)):
        t = time.perf_counter()
        ik.solve_device(tp, tq, tq0)
        wp.synchronize_device(dev)
        ticks.append(time.perf_counter() - t)

    # Host path (what the generator's solve(plan, q0) costs end to end).
    ik.solve(plan, q0)
    host = []
    for _ in range(max(1, reps // 3)):
        t = time.perf_counter()
        res = ik.solve(plan, q0)
        host.append(time.perf_counter() - t)
    host_s = float(np.median(host))
    assert np.array_equal(res.qpos.astype(np.float32), qpos_dev.transpose(1, 0, 2)), "host and device paths differ"

    k = min(mink_k, nworld)
    n_solves = nworld * N
    per_world = (N * (3 + 4 + ik.n_arm + 2) + ik.n_arm + 1) * 4
    return {
        "case": "warp", "device": str(dev), "device_name": dev.name, "nworld": nworld, "ticks": N,
        "block_dim": block_dim,
        "device_ms_per_plan": device_s * 1e3, "solves_per_s": n_solves / device_s,
        "host_ms_per_plan": host_s * 1e3, "host_solves_per_s": n_solves / host_s,
        "tick_ms": float(np.median(ticks)) * 1e3, "init_s": t_init, "buffer_bytes_per_world": per_world,
        "reachable": int(res.reachable.sum()),
        "max_joint_diff_vs_mink": float(np.abs(res.qpos[:k] - mink_res.qpos[:k]).max()),
        "reachable_equal_mink": bool(np.array_equal(res.reachable[:k], mink_res.reachable[:k])),
        "max_final_pos_err_m": float(res.pos_err[:, -1].max()),
        "max_final_rot_err_rad": float(res.rot_err[:, -1].max()),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", choices=("all", "cuda", "cpu"), default="all",
                    help="all: CUDA (when present) at --nworld plus CPU at 64")
    ap.add_argument("--nworld", type=int, nargs="+", default=[64, 1024, 4096, 8192], help="CUDA batch sizes")
    ap.add_argument("--cpu-nworld", type=int, default=64)
    ap.add_argument("--mink-episodes", type=int, default=8)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--small", action="store_true", help="smoke test: nworld 16, 2 mink episodes, 3 reps")
    args = ap.parse_args(argv)

    import warp as wp

    import scenes

    wp.config.quiet = True
    wp.init()
    if args.small:
        args.nworld, args.cpu_nworld, args.mink_episodes, args.reps = [16], 16, 2, 3
    task = scenes.get_scene("cube")
    cases = []
    if args.device in ("all", "cuda"):
        if not wp.is_cuda_available():
            if args.device == "cuda":
                raise SystemExit("no CUDA device visible to Warp; use --device cpu")
        else:
            cases += [("cuda", n, 64) for n in args.nworld]
            cases.append(("cuda", max(args.nworld), 256))  # Warp's default block size, for comparison
    if args.device in ("all", "cpu"):
        cases.append(("cpu", args.nworld[0] if args.device == "cpu" else args.cpu_nworld, 64))

    out_file = out_path("ik.jsonl")
    t_start = time.perf_counter()
    mink_rec, mink_res = bench_mink(task, args.mink_episodes)
    emit(mink_rec, out_file)
    recs = []
    for device, nworld, block_dim in cases:
        rec = bench_warp(task, device, nworld, args.reps, mink_res, args.mink_episodes, block_dim)
        rec["mink_cores_equiv"] = rec["solves_per_s"] / mink_rec["solves_per_s_per_core"]
        emit(rec, out_file)
        recs.append(rec)

    print(f"\nmink (1 core): {mink_rec['us_per_solve']:.1f} us/solve, {mink_rec['ms_per_plan']:.1f} ms/plan "
          f"({mink_rec['episodes']} episodes x 400 ticks)")
    print(f"{'device':<14}{'nworld':>7}{'block':>6}{'device ms':>11}{'Msolves/s':>11}{'host ms':>10}{'tick ms':>9}"
          f"{'x mink core':>13}{'dq vs mink':>12}")
    for r in recs:
        print(f"{r['device_name'][:13]:<14}{r['nworld']:>7}{r['block_dim']:>6}{r['device_ms_per_plan']:>11.2f}"
              f"{r['solves_per_s'] / 1e6:>11.2f}{r['host_ms_per_plan']:>10.1f}{r['tick_ms']:>9.3f}"
              f"{r['mink_cores_equiv']:>13.0f}{r['max_joint_diff_vs_mink']:>12.1e}")
    print(f"total {time.perf_counter() - t_start:.1f} s")


if __name__ == "__main__":
    main()
