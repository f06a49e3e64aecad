"""Runs the scripted expert's joint commands in mujoco-warp and in plain MuJoCo and scores both.

A physics cross-check of the scene (not a benchmark of the batched generator): B seeded episodes
(tests/cube_episodes.py), mink IK on the host, then the same ctrl stepped eagerly in mujoco-warp
(one world per episode, per-world target position through a batched `body_pos`) and with
`mujoco.mj_step`. Contacts are read back after every physics step, so it is slow; keep B small.
Prints one JSON line per simulator with success, stages, divergence/overflow and the largest
object-position difference between the two.

    python bench/mjwarp_expert_check.py --episodes 4 --device cpu
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def rollout_mjwarp(task, params, ctrl, device: str, nconmax: int, njmax: int):
    import mujoco
    import mujoco_warp as mjw
    import warp as wp

    wp.config.quiet = True
    from bindgen.camera import extrinsics_from_mujoco, intrinsics_from_fovy
    from bindgen.mjsim import SceneIndex, initial_qpos, load_model, set_episode
    from bindgen.rotation import mat_to_quat
    from bindgen.types import Rollout

    mjm = load_model(task)
    mjd = mujoco.MjData(mjm)
    set_episode(task, mjm, mjd, params, 0)
    idx = SceneIndex(task, mjm)
    B, T, R = len(params), task.n_frames, task.record_every
    substeps = int(round(task.control_dt / mjm.opt.timestep))
    with wp.ScopedDevice(device):
        m = mjw.put_model(mjm, batch_sizes={"body_pos": B})
        body_pos = np.repeat(mjm.body_pos[None], B, axis=0)
        body_pos[:, idx.target_body] = params.target_pos
        m.body_pos = wp.array(body_pos, dtype=wp.vec3)
        d = mjw.put_data(mjm, mjd, nworld=B, nconmax=nconmax, njmax=njmax)
        d.qpos = wp.array(initial_qpos(task, mjm, params), dtype=float)
        d.qvel.zero_()
        mjw.forward(m, d)
        ctrl_wp = wp.array(ctrl[:, 0], dtype=float)

        bits = 1 << np.arange(idx.n_pairs)
        out = {k: np.full(s, np.nan) for k, s in dict(
            tcp_pos=(B, T, 3), tcp_quat=(B, T, 4), gripper=(B, T), qpos=(B, T, 6), object_pos=(B, T, 3),
            object_quat=(B, T, 4), object_linvel=(B, T, 3), extrinsics=(B, T, 2, 4, 4)).items()}
        contacts = np.zeros((B, T, idx.n_pairs), dtype=bool)
        overflow = np.zeros(B, dtype=np.int64)

        def touching():
            n = min(int(d.nacon.numpy()[0]), d.naconmax)
            mask = np.zeros(B, dtype=np.int64)
            if n:
                g = d.contact.geom.numpy()[:n]
                w = d.contact.worldid.numpy()[:n]
                np.bitwise_or.at(mask, w, idx.pair_lut[g[:, 0], g[:, 1]])
            return mask

        def record(f, mask):
            qpos, qvel = d.qpos.numpy(), d.qvel.numpy()
            sx, sm = d.site_xpos.numpy()[:, idx.tcp_site], d.site_xmat.numpy()[:, idx.tcp_site]
            out["tcp_pos"][:, f], out["tcp_quat"][:, f] = sx, mat_to_quat(sm)
            out["gripper"][:, f] = qpos[:, idx.finger_qadr].sum(-1)
            out["qpos"][:, f] = qpos[:, idx.arm_qadr]
            out["object_pos"][:, f] = qpos[:, idx.obj_qadr:idx.obj_qadr + 3]
            out["object_quat"][:, f] = qpos[:, idx.obj_qadr + 3:idx.obj_qadr + 7]
            out["object_linvel"][:, f] = qvel[:, idx.obj_vadr:idx.obj_vadr + 3]
            out["extrinsics"][:, f] = extrinsics_from_mujoco(d.cam_xpos.numpy()[:, idx.cams],
                                                             d.cam_xmat.numpy()[:, idx.cams])
            contacts[:, f] = (mask[:, None] & bits) != 0

        record(0, touching())
        mask = np.zeros(B, dtype=np.int64)
        for i in range((T - 1) * R):
            ctrl_wp.assign(ctrl[:, i])
            wp.copy(d.ctrl, ctrl_wp)
            for _ in range(substeps):
                mjw.step(m, d)
                mask |= touching()
            overflow |= d.overflow.numpy()
            if (i + 1) % R == 0:
                record((i + 1) // R, mask)
                mask[:] = 0
    K = intrinsics_from_fovy(mjm.cam_fovy[idx.cams], 128, 128)
    diverged = ~np.isfinite(out["object_pos"]).all((1, 2)) | (overflow != 0)
    return Rollout(target_pos=params.target_pos.copy(), contacts=contacts, action=np.zeros((B, T, 10)),
                   intrinsics=np.broadcast_to(K, (B, T) + K.shape).copy(), diverged=diverged, **out), overflow


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--nconmax", type=int, default=24)
    ap.add_argument("--njmax", type=int, default=128)
    args = ap.parse_args()

    from cube_episodes import sample_params

    from bindgen.ik import MinkIK
    from bindgen.mjsim import plan_to_ctrl, rollout_mujoco
    from scenes import get_scene

    task = get_scene("cube")
    params = sample_params(task, args.episodes, seed=args.seed)
    plan = task.expert(task, params)
    ik = MinkIK(task).solve(plan, np.tile(task.home_qpos, (len(params), 1)))
    ctrl = plan_to_ctrl(task, plan, ik)
    results = {}
    t0 = time.perf_counter()
    results["mujoco"] = (rollout_mujoco(task, params, ctrl, plan), None, time.perf_counter() - t0)
    t0 = time.perf_counter()
    ro, overflow = rollout_mjwarp(task, params, ctrl, args.device, args.nconmax, args.njmax)
    results["mujoco_warp"] = (ro, overflow, time.perf_counter() - t0)
    ref = results["mujoco"][0]
    for name, (ro, overflow, wall) in results.items():
        o = task.evaluate(task, ro)
        line = {
            "sim": name, "device": args.device if name == "mujoco_warp" else "cpu", "episodes": len(params),
            "success": float(o.success.mean()), "stages": {k: int(v.sum()) for k, v in o.stages.items()},
            "diverged": int(np.sum(ro.diverged)), "wall_s": round(wall, 2),
            "max_object_pos_diff_vs_mujoco_m": float(np.nanmax(np.abs(ro.object_pos - ref.object_pos))),
            "final_object_pos": np.round(ro.object_pos[:, -1], 4).tolist(),
        }
        if overflow is not None:
            line["overflow_bits"] = overflow.tolist()
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
