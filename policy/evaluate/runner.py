"""The closed-loop evaluator: `Evaluator` (batched mujoco-warp + IK, timed or servo protocol) and `evaluate`."""

from __future__ import annotations

import contextlib
import dataclasses
import time
from pathlib import Path

import numpy as np

from bindgen.errors import ConfigError, ShapeError
from bindgen.randomize import (
    GRID_SIZE,
    sample_episodes,
)
from bindgen.rotation import mat_to_quat, rot6d_to_mat
from bindgen.types import EEFPlan, EpisodeParams, Outcome, Rollout
from policy.evaluate.config import MAX_NWORLD, EvalConfig, EvalResult
from policy.evaluate.execution import (
    IKShortfall,
    TemporalEnsemble,
    check_chunk,
    chunk_to_ticks,
    prediction_record,
    shortfall_causes,
)
from policy.evaluate.report import write_rerun
from policy.servo import run_servo_batch


def _spec(policy) -> tuple[int, tuple[str, ...], tuple[int, int] | None]:
    """(chunk, views, image_size (H, W) or None) of a policy (its `config`; the stride: `_stride`)."""
    c = getattr(policy, "config", None)
    if c is None or not hasattr(c, "chunk") or not hasattr(c, "views"):
        raise ConfigError(f"{type(policy).__name__} has no config with chunk and views (a PolicyConfig or "
                          f"ScriptedConfig)")
    size = getattr(c, "image_size", None)
    return int(c.chunk), tuple(c.views), (tuple(size) if size is not None else None)


def _stride(policy) -> int:
    """K, frames between the actions of the policy's chunks (`chunk_stride`; 1 for configs without it)."""
    return int(getattr(getattr(policy, "config", None), "chunk_stride", 1) or 1)


def _torch_device(wp_device) -> str:
    import warp as wp

    return str(wp.device_to_torch(wp_device))


class Evaluator:
    """A simulator and IK set up once for a configuration; `run(policy)` evaluates a policy.

    The simulator's image size and views come from the first policy (or `cfg.res`); later policies
    must match them. Reuse one Evaluator to evaluate several policies (e.g. periodically in training).

    Args:
        cfg: The evaluation configuration.
        res: (width, height) [px] of the simulator when cfg.res is None (default: 128 x 128).
    """

    def __init__(self, cfg: EvalConfig, res: tuple[int, int] | None = None):
        from bindgen.sim import BatchSim, SimConfig, default_device

        self.cfg = cfg
        self.task = task = cfg.scene_task()
        self.device = cfg.device or default_device()
        n = cfg.n_episodes
        cap = MAX_NWORLD["cpu" if self.device == "cpu" else "cuda"]
        self.nworld = int(cfg.nworld) if cfg.nworld is not None else min(n, cap)
        self.res = tuple(cfg.res or res or (128, 128))
        if cfg.rerun is not None:
            parent = Path(cfg.rerun).absolute().parent
            if not parent.is_dir():
                raise ConfigError(f"rerun: cannot write {cfg.rerun!r}: {str(parent)!r} is not a directory")
        self.sim = BatchSim(task, SimConfig(nworld=self.nworld, device=self.device, res=self.res))
        self.torch_device = _torch_device(self.sim.device)
        self.ik = cfg.ik if not isinstance(cfg.ik, str) else self._make_ik(cfg.ik)

    def _make_ik(self, name: str):
        if name == "mink":
            from bindgen.ik import MinkIK

            return MinkIK(self.task, workers=self.cfg.ik_workers)
        try:
            from bindgen.ik import WarpIK
        except ImportError as e:
            raise ConfigError(f"ik=warp needs bindgen.ik.warp ({e}); use ik=mink") from None
        return WarpIK(self.task, nworld_max=self.nworld, device=self.device)

    def close(self) -> None:
        if isinstance(self.cfg.ik, str):
            close = getattr(self.ik, "close", None)
            if close:
                close()

    def __enter__(self) -> Evaluator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def episodes(self) -> EpisodeParams:
        """The configured evaluation episodes."""
        c = self.cfg
        index = np.arange(c.first_index, c.first_index + c.n_episodes)
        return sample_episodes(self.task, c.seed, index, split=c.split, cameras=c.cameras)

    def _check_policy(self, policy) -> tuple[int, int, list[int]]:
        chunk, views, size = _spec(policy)
        names = list(self.task.cameras.names)
        unknown = [v for v in views if v not in names]
        if unknown:
            raise ConfigError(f"the policy's views {unknown} are not cameras of scene {self.task.name!r}; "
                              f"cameras: {', '.join(names)}")
        W, H = self.res
        if size is not None and tuple(size) != (H, W):
            raise ConfigError(f"the policy takes {size[0]} x {size[1]} (H x W) images but the evaluator renders "
                              f"{H} x {W}; set res=({size[1]}, {size[0]})")
        stride = _stride(policy)
        if self.cfg.temporal_ensemble is not None and stride > 1:
            raise ConfigError(f"temporal_ensemble averages chunks frame by frame; the policy's chunk_stride is "
                              f"{stride} (its actions are {stride} frames apart): evaluate it without it")
        # The default re-plans every `chunk` frames whatever the stride: a stride-2 chunk of 8 actions (16 frames) runs
        # its first 8 frames. Measured (docs/results.md, H100 2026-12-23, two checkpoints, 50 episodes): 94.6 / 94.8
        # progress against 84.1 / 88.3 running all 16 frames and 77.9 / 74.2 running 4.
        n_act = 1 if self.cfg.temporal_ensemble is not None else (self.cfg.n_action_steps or chunk)
        if self.cfg.protocol == "servo" and (self.cfg.servo_waypoints or 0) > chunk:
            raise ConfigError(f"servo_waypoints={self.cfg.servo_waypoints} exceeds the policy's chunk of {chunk} "
                              f"waypoints")
        if n_act > chunk * stride:
            raise ConfigError(f"n_action_steps={n_act} exceeds the policy's chunk of {chunk} actions"
                              + (f" {stride} frames apart ({chunk * stride} frames)" if stride > 1 else ""))
        params = [p for p in getattr(policy, "parameters", lambda: [])()]
        if params and str(params[0].device) != self.torch_device:
            raise ConfigError(f"the policy is on {params[0].device} but the simulator on {self.torch_device}; "
                              f"move it with policy.to({self.torch_device!r})")
        return chunk, n_act, [names.index(v) for v in views]

    def run(self, policy, params: EpisodeParams | None = None, *, keep_rollout: bool = False) -> EvalResult:
        """Evaluates `policy` closed loop on `params` (default: the configured episodes).

        Args:
            policy: Anything with `predict_action_chunk(obs)`, `reset()` and a `config` giving chunk,
                views and image_size (a `policy.base.Policy`, `ExpertPolicy`, `FrozenPolicy`).
            params: Episodes to evaluate (e.g. a coarse subset of the grid cells).
            keep_rollout: Return the recorded episodes (no images) in `EvalResult.rollout`.

        Returns:
            The per-episode scores and their summary.
        """
        import torch

        t_start = time.perf_counter()
        chunk, n_act, cams = self._check_policy(policy)
        params = self.episodes() if params is None else params
        n = len(params)
        if n < 1:
            raise ConfigError("no episodes to evaluate")
        training = getattr(policy, "training", None)
        if hasattr(policy, "eval"):
            policy.eval()
        outcomes, flags, logged, rollouts, ends = [], [], [], [], []
        servo = self.cfg.protocol == "servo"
        timing = {"sim": 0.0, "policy": 0.0, "ik": 0.0}
        n_log = self.cfg.max_rerun_episodes if self.cfg.rerun else 0
        try:
            with torch.no_grad(), self._stream_scope():
                for start in range(0, n, self.nworld):
                    batch = params.take(slice(start, start + self.nworld))
                    log_rows = list(range(max(0, min(len(batch), n_log - start))))
                    if servo:
                        out, flag, rec, rollout, end, nchunk = run_servo_batch(self, policy, batch, chunk, cams,
                                                                               log_rows, timing)
                        ends.append((end, nchunk))
                    else:
                        out, flag, rec, rollout = self._run_batch(policy, batch, chunk, n_act, cams, log_rows,
                                                                  timing, _stride(policy))
                    outcomes.append(out)
                    if keep_rollout:
                        rollout.images = {}
                        rollouts.append(rollout)
                    flags.append(flag)
                    if rec is not None:
                        logged.append(rec)
        finally:
            if training:
                policy.train()
        outcome = Outcome(stages={s: np.concatenate([o.stages[s] for o in outcomes]) for s in self.task.stages},
                          progress=np.concatenate([o.progress for o in outcomes]),
                          success=np.concatenate([o.success for o in outcomes]),
                          first_frame={s: np.concatenate([o.first_frame[s] for o in outcomes])
                                       for s in outcomes[0].first_frame})
        diverged, overflow, shortfall = (np.concatenate([f[k] for f in flags]) for k in range(3))
        unreachable = shortfall[:, 0] >= 0
        timing["seconds"] = time.perf_counter() - t_start
        grid = count = None
        if self.cfg.is_grid:
            grid, count = grid_progress(params.index, outcome.progress)
        end_frame = np.concatenate([e[0] for e in ends]) if servo else None
        nchunks = np.concatenate([e[1] for e in ends]) if servo else None
        summary = _summary(self, policy, params, outcome, diverged, overflow, shortfall, chunk, n_act, timing,
                           end_frame, nchunks)
        result = EvalResult(config=self.cfg, params=params, outcome=outcome, diverged=diverged, overflow=overflow,
                            ik_unreachable=unreachable, ik_shortfall=shortfall, summary=summary, grid=grid,
                            grid_count=count, timing=timing,
                            rollout=concat_rollouts(rollouts) if keep_rollout else None, end_frame=end_frame,
                            chunks=nchunks)
        if logged:
            write_rerun(self.cfg.rerun, self.task, logged)
        return result

    def _stream_scope(self):
        """On CUDA: run the simulator's graphs and copies on torch's current stream (ordered with the policy)."""
        import warp as wp

        if not self.sim.device.is_cuda:
            return contextlib.nullcontext()
        import torch

        return wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(self.torch_device)))

    def _observation(self, views: dict, f: int, B: int, cams: list[int], K, index) -> dict:
        import torch

        ncam = views["images"].shape[0]
        if cams == list(range(ncam)):
            images = views["images"][:, :B, f].transpose(0, 1)  # (B, N, H, W, 3), a strided view
        else:
            images = views["images"][cams, :B, f].transpose(0, 1)
        m = views["tcp_mat"][:B, f]
        state = torch.cat([views["tcp_pos"][:B, f], m[..., :, 0], m[..., :, 1], views["gripper"][:B, f, None]], -1)
        return {
            "images": images,
            "intrinsics": K,
            "extrinsics": views["extrinsics"][:B, f][:, cams],
            "state": state,
            "frame": torch.full((B,), f, dtype=torch.int64, device=state.device),
            "episode_index": index,
        }

    def start_batch(self, policy, params: EpisodeParams, cams: list[int]):
        """Loads and resets the batch's worlds and the policy -> (views, K (B, N, 3, 3) of the policy's views on
        its device, episode indices (B,) there, joint commands (B, nq) at the home pose); every protocol's start."""
        import torch

        from bindgen.sim import camera_intrinsics

        sim, dev = self.sim, self.torch_device
        sim.load(params)
        sim.reset()
        if hasattr(policy, "reset"):
            policy.reset()
        K_all = camera_intrinsics(sim.mjm, sim.idx, params, self.res)
        K = torch.as_tensor(K_all[:, cams], dtype=torch.float32, device=dev)
        index = torch.as_tensor(np.asarray(params.index, np.int64), device=dev)
        q_cmd = np.tile(np.asarray(self.task.home_qpos, np.float64), (len(params), 1))
        return sim.torch_views(), K, index, q_cmd

    def _run_batch(self, policy, params: EpisodeParams, chunk: int, n_act: int, cams: list[int],
                   log_rows: list[int], timing: dict, stride: int = 1):
        import torch

        from bindgen.mjsim import plan_to_ctrl

        task, sim = self.task, self.sim
        B, R, F = len(params), task.record_every, task.n_frames
        dev = self.torch_device
        views, K, index, q_cmd = self.start_batch(policy, params, cams)
        grip_range = tuple(sorted((task.gripper_closed, task.gripper_open)))
        shortfall = IKShortfall(B)
        preds = []  # (frame, pos (L, T, 3), candidates (L, v, 3) or None, probs (L, v) or None) of logged rows
        ctrl = None
        chunk_frame = 0
        ensemble = TemporalEnsemble(self.cfg.temporal_ensemble, chunk) if self.cfg.temporal_ensemble is not None \
            else None
        if ensemble is not None and chunk < 2:
            raise ConfigError("temporal_ensemble needs chunks of at least 2 actions (frame f and f + 1)")
        for f in range(F):
            t0 = time.perf_counter()
            sim.observe()
            timing["sim"] += time.perf_counter() - t0
            if f == F - 1:
                break  # the last frame is recorded; nothing after it is scored
            if ctrl is None or f - chunk_frame == n_act:
                t0 = time.perf_counter()
                obs = self._observation(views, f, B, cams, K, index)
                out = policy.predict_action_chunk(obs)
                check_chunk(out, B, chunk)
                pos = out["pos"].double().cpu().numpy()
                rot6d = out["rot6d"].double().cpu().numpy()
                grip = out["gripper"].double().cpu().numpy()
                if log_rows:
                    preds.append(prediction_record(f, out, pos, log_rows))
                t1 = time.perf_counter()
                quat = mat_to_quat(rot6d_to_mat(rot6d))
                if ensemble is not None:  # this frame's ticks go from the ensembled target of f to that of f + 1
                    ensemble.add(f, pos, quat, grip)
                    pos, quat, grip = (np.stack(x, 1) for x in zip(ensemble.target(f), ensemble.target(f + 1),
                                                                   strict=True))
                # Action k is frame f + k * stride: the first ceil(n_act / stride) actions cover the n_act frames.
                tp, tq, tg = chunk_to_ticks(pos, quat, grip, -(-n_act // stride), R * stride,
                                            last=self.cfg.last_action, gripper_range=grip_range)
                if stride > 1:
                    tp, tq, tg = tp[:, :n_act * R], tq[:, :n_act * R], tg[:, :n_act * R]
                ik = self.ik.solve(EEFPlan(pos=tp, quat=tq, gripper=tg, phase=np.zeros(tg.shape, np.int8)), q_cmd)
                q_cmd = ik.qpos[:, -1]
                # Unreachable = still off target at the end of the executed actions. Per-tick errors are
                # not used: the first ticks after a chunk boundary lag a jump in the commanded position
                # (the candidate grid is discrete) and catch up; that is tracking, not saturation.
                shortfall.note(np.arange(B), f, tp[:, -1], ik.pos_err[:, -1], ik.rot_err[:, -1], self.ik.settings)
                ctrl = plan_to_ctrl(task, EEFPlan(pos=tp, quat=tq, gripper=tg, phase=None), ik, sim.mjm)
                chunk_frame = f
                t2 = time.perf_counter()
                timing["policy"] += t1 - t0
                timing["ik"] += t2 - t1
            k = f - chunk_frame
            t0 = time.perf_counter()
            sim.set_ctrl(ctrl[:, k * R:(k + 1) * R])
            sim.act()
            timing["sim"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        rollout = sim.rollout(with_images=False)
        timing["sim"] += time.perf_counter() - t0
        outcome = task.evaluate(task, rollout)
        rec = None
        if log_rows:  # images to the host for the logged episodes only
            logged = rollout.take(log_rows)
            rows = torch.as_tensor(log_rows, device=dev)
            logged.images = {name: views["images"][c, rows].cpu().numpy() for c, name in enumerate(task.cameras.names)}
            rec = (logged, params.take(log_rows), outcome.take(log_rows), preds)
        return outcome, (rollout.diverged.copy(), rollout.overflow.copy(), shortfall.rows), rec, rollout


_PER_EPISODE = ("target_pos", "target_yaw", "diverged", "overflow")


def concat_rollouts(parts: list[Rollout]) -> Rollout:
    """The batches' rollouts in one; batches of fewer frames (servo: all its episodes stopped early) are padded
    with their last frame."""
    T = max(p.tcp_pos.shape[1] for p in parts)
    out = {}
    for f in dataclasses.fields(Rollout):
        vals = [getattr(p, f.name) for p in parts]
        if isinstance(vals[0], np.ndarray):
            if f.name not in _PER_EPISODE and vals[0].ndim >= 2:
                vals = [np.concatenate([v, np.repeat(v[:, -1:], T - v.shape[1], 1)], 1) if v.shape[1] < T else v
                        for v in vals]
            out[f.name] = np.concatenate(vals)
        else:
            out[f.name] = vals[0]
    return Rollout(**out)


def grid_progress(index: np.ndarray, progress: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean progress per viewpoint-grid cell (episode i -> cell i % 196).

    Args:
        index: (n,) episode indices.
        progress: (n,) progress of each episode.

    Returns:
        (mean (14, 14) [elevation row, azimuth column] as `grid_viewpoints` (NaN: no episode in the
        cell), count (14, 14) int64).
    """
    index = np.asarray(index, np.int64)
    progress = np.asarray(progress, np.float64)
    if index.shape != progress.shape or index.ndim != 1:
        raise ShapeError(f"index and progress must both be (n,), got {index.shape} and {progress.shape}")
    cells = GRID_SIZE * GRID_SIZE
    cell = index % cells
    count = np.bincount(cell, minlength=cells)
    total = np.bincount(cell, weights=progress, minlength=cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return mean.reshape(GRID_SIZE, GRID_SIZE), count.reshape(GRID_SIZE, GRID_SIZE)


def _rate(x: np.ndarray) -> float:
    return round(float(np.mean(x)), 4) if len(x) else float("nan")


def _summary(ev: Evaluator, policy, params, outcome, diverged, overflow, shortfall, chunk, n_act, timing,
             end_frame=None, chunks=None) -> dict:
    cfg, task = ev.cfg, ev.task
    n = len(params)
    servo = cfg.protocol == "servo"
    causes = shortfall_causes(shortfall, ev.ik.settings)  # every episode that fell short counts once
    s = {
        "protocol": cfg.protocol,
        "scene": task.name, "policy": getattr(policy, "name", type(policy).__name__), "split": cfg.split,
        "cameras": cfg.cameras_name, "seed": int(params.seed), "n": n,
        "mean_progress": round(float(np.mean(outcome.progress)), 3),
        "progress_std": round(float(np.std(outcome.progress)), 3),
        "success_rate": _rate(outcome.success),
        "stage_rates": {st: _rate(outcome.stages[st]) for st in task.stages},
        "stage_median_s": {st: (round(float(np.median(f[f >= 0])) * task.frame_dt, 3)
                                if (f >= 0).any() else None) for st, f in outcome.first_frame.items()},
        "diverged": int(diverged.sum()), "overflow": int(overflow.sum()),
        "ik_unreachable": sum(causes.values()), "ik_short_cause": causes,
        "chunk": chunk, "chunk_stride": _stride(policy), "n_action_steps": None if servo else n_act,
        "last_action": None if servo else cfg.last_action, "temporal_ensemble": cfg.temporal_ensemble,
        "episode_s": round(task.episode_ticks * task.control_dt, 6),
        "nworld": ev.nworld, "device": ev.device, "res": list(ev.res),
        "ik": cfg.ik if isinstance(cfg.ik, str) else type(cfg.ik).__name__,
        "seconds": round(timing["seconds"], 3), "episodes_per_s": round(n / max(timing["seconds"], 1e-9), 3),
        "sim_seconds": round(timing["sim"], 3), "policy_seconds": round(timing["policy"], 3),
        "ik_seconds": round(timing["ik"], 3),
    }
    if servo:
        s.update(max_s=round(task.episode_ticks * task.control_dt, 6), servo_tol=cfg.servo_tol,
                 servo_ticks=cfg.servo_ticks, servo_settle=cfg.servo_settle,
                 servo_waypoints=cfg.servo_waypoints or chunk, servo_speed=cfg.servo_speed,
                 end_median_s=round(float(np.median(end_frame)) * task.frame_dt, 3),
                 chunks_mean=round(float(np.mean(chunks)), 3), score_seconds=round(timing.get("score", 0.0), 3))
    return s


def evaluate(policy, cfg: EvalConfig, params: EpisodeParams | None = None) -> EvalResult:
    """Closed-loop evaluation of `policy` on `cfg` (see `policy.evaluate`).

    Builds an `Evaluator` (simulator + IK) at the policy's image size and runs it once; reuse an
    Evaluator to evaluate several policies on the same configuration.

    Args:
        policy: A `policy.base.Policy` (on the evaluation device), `ExpertPolicy` or `FrozenPolicy`.
        cfg: What to evaluate on.
        params: Episodes to evaluate instead of the configured ones.
    """
    _, _, size = _spec(policy)
    res = (size[1], size[0]) if size is not None else None
    with Evaluator(cfg, res=res) as ev:
        return ev.run(policy, params)
