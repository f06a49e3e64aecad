"""Closed-loop evaluation of a policy in batched mujoco-warp (`just eval ckpt=... split=... cameras=...`).

All evaluation episodes run in parallel (`nworld` worlds; more episodes run in consecutive batches).
Per batch:

  load + reset -> per frame f: observe (record + render frame f) ->
      every `n_action_steps` frames: obs from the device records (no host copy of images) ->
          policy.predict_action_chunk(obs) -> the chunk's TCP targets, one per control tick ->
          IK (warm-started, kinematic) -> actuator commands
      -> set_ctrl(the frame's record_every ticks) -> act
  -> rollout -> task.evaluate -> progress (0-100), success, stages per episode.

Execution of a chunk: the policy's action a_k (k = 0 .. T-1, predicted at frame f) is the commanded
TCP pose at frame f + k, i.e. the target of tick (f + k) * record_every (the training data's
convention, `policy.data`). The ticks between two frames interpolate between consecutive actions:
tick (f + k) * R + j, j = 0 .. R-1, targets a_k + (j / R) (a_{k+1} - a_k) (position and gripper
command linearly, orientation by slerp). Nothing follows the chunk's last action (k = T-1): it is
held for its R ticks (`last_action="hold"`, the default: only predicted targets are commanded) or
continued at the chunk's last velocity (`"extrapolate"`: a_T = 2 a_{T-1} - a_{T-2}, orientation
likewise, gripper clipped to the task's range). `n_action_steps < chunk` interpolates every executed
step. Holding stalls the target for one frame per chunk: the scripted expert replayed this way
deviates from its open-loop rollout by up to ~2 cm (TCP) at chunk 8, ~5 mm extrapolating and
~2 mm with n_action_steps = chunk - 1.

IK keeps a commanded (kinematic) arm configuration per world, starting at `task.home_qpos` and
warm-started tick to tick, like the expert's open-loop IK; the measured state never enters it, so
the executed ticks of a chunk are solved by one `IKSolver.solve` call right after the prediction
(the same as one `solve_tick` per tick, in one host round trip). ctrl = [arm joints from IK, gripper
actuator from the interpolated gripper command].

Observation (`policy.base` format) at frame f, for the policy's views (by camera name):
images uint8 (B, N, H, W, 3) (a strided view of the simulator's image buffer when the views are the
task's cameras in order), intrinsics (B, N, 3, 3) [px], extrinsics (B, N, 4, 4) world -> camera
(the wrist camera moves), state (B, 10) = [TCP pos, rot6d, gripper opening] measured at frame f,
plus "frame" (B,) and "episode_index" (B,) int64 (used by scripted policies, and by the diffusion policy to
seed its sampling noise per episode and frame, so repeated evaluations give the same episodes).

Outputs (`write_summary`): summary.json, episodes.jsonl and, for the viewpoint grid, grid.png, a
14 x 14 heatmap of mean progress indexed [elevation row, azimuth column] as `grid_viewpoints`.
With `rerun=PATH.rrd`, the first `max_rerun_episodes` episodes are logged (`bindgen.viz` layout):
world/episode_<i>/... cameras (pose, Pinhole, image per frame), object, target and the executed
(measured) TCP path; world/episode_<i>/policy/predicted/chunk the predicted TCP chunk at every
prediction; for BIND world/episode_<i>/policy/candidates the candidate volume (at most
MAX_CANDIDATE_POINTS: the most probable tenth, then a strided subset) colored by the probability of
the chunk's first step.

Protocols (`protocol=`): "timed" is the above (waypoint k of a chunk at its time, `chunk_stride` K frames
apart: waypoint k is frame f + k K, the ticks in between interpolated over K * record_every ticks);
"servo" is the BIND reference's (`policy.servo`): each waypoint is tracked until the TCP is within 5 mm of it
or 25 ticks have passed, a new chunk after the last, up to `max_s` = 30 s, and an episode stops once it has
succeeded. Both score the stages over the whole episode and success on its last frame.

On CUDA the simulator's graphs, the torch policy and the copies all run on torch's current stream,
so no explicit synchronization is needed between them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bindgen.errors import ConfigError, ShapeError, choice
from bindgen.outdir import atomic_write, json_safe, write_text_atomic
from bindgen.randomize import (
    CAMERA_DISTRIBUTIONS,
    GRID_SIZE,
    OBJECT_SPLITS,
    CameraDistribution,
    grid_viewpoints,
    sample_episodes,
)
from bindgen.rotation import mat_to_quat, mat_to_rot6d, quat_to_mat, rot6d_to_mat
from bindgen.types import EEFPlan, EpisodeParams, Outcome, Rollout, SceneTask
from policy.servo import SERVO_MAX_S, SERVO_TICKS, SERVO_TOL, check_servo_config, run_servo_batch

log = logging.getLogger(__name__)

DEFAULT_SEED = 10_000
"""Evaluation seed: held out from the training seeds (which start at 0)."""

DEFAULT_N = 50
"""Episodes evaluated by default (the viewpoint grid: one per cell, GRID_SIZE ** 2)."""

MAX_NWORLD = {"cpu": 64, "cuda": 1024}
"""Largest default batch per device type; more episodes run in consecutive batches."""

MAX_CANDIDATE_POINTS = 20_000
"""Candidate points logged to rerun per prediction (the most probable ones first, then a strided subset)."""

IK_CHOICES = ("mink", "warp")
"""IK solvers by name (an `IKSolver` instance is accepted too)."""

LAST_ACTION = ("hold", "extrapolate")
"""How the last action of an executed chunk reaches the next frame (see the module docstring)."""

PROTOCOLS = ("timed", "servo")
"""How a chunk is executed: at its frames' times, or waypoint by waypoint to within a distance (`policy.servo`)."""


# --------------------------------------------------------------------------------------------
# Configuration and result
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate on.

    Attributes:
        scene: Registered scene name.
        split: Object split: "full", "left" or "right" (OOD position: train left, evaluate right).
        cameras: Scene camera: "fixed", "wide", "grid" (the 14 x 14 held-out viewpoints; episode i takes
            cell i % 196), "heldout" or a `CameraDistribution`.
        n: Episodes; None = 196 for the grid (one per cell), else DEFAULT_N.
        seed: Episode seed (held out from training: DEFAULT_SEED).
        first_index: Index of the first episode (episodes are first_index .. first_index + n - 1).
        nworld: Parallel worlds; None = min(n, MAX_NWORLD[device type]).
        device: Warp/torch device ("cpu", "cuda", "cuda:N"); None = CUDA when present, else CPU.
        res: Rendered (width, height) [px]; None = the policy's image size.
        ik: "mink", "warp" or an `bindgen.ik.IKSolver` instance (used as is).
        ik_workers: Processes of the mink IK (1 = in this process).
        n_action_steps: Frames executed per predicted chunk; None = the policy's chunk.
        last_action: "hold" or "extrapolate" the chunk's last action over its ticks (module docstring).
        rerun: Write a rerun log (.rrd) of the first episodes here.
        max_rerun_episodes: Episodes logged to `rerun`.
        temporal_ensemble: ACT's temporal ensembling with weight decay m (`TemporalEnsemble`): a chunk is
            predicted every frame and each frame's target averages all chunks covering it; None = off
            (chunks executed `n_action_steps` at a time). Needs n_action_steps None or 1.
        episode_s: Episode length [s], rounded to whole recorded frames; None = the scene's (the length of
            its demos, whose expert finishes 0.7-2.3 s before the end). Longer gives a slower policy time to
            finish; the stages are scored on the whole episode and success on its last frame.
        protocol: "timed" (the above) or "servo" (`policy.servo`: the BIND reference's waypoint servoing;
            n_action_steps, temporal_ensemble and episode_s do not apply to it).
        max_s: Servo: longest episode [s], rounded to whole recorded frames (an episode stops earlier once it
            has succeeded).
        servo_tol: Servo: a waypoint is reached when the TCP is within this distance of it [m].
        servo_ticks: Servo: control ticks a waypoint is tracked at most before the next.
    """

    scene: str = "cube"
    split: str = "full"
    cameras: str | CameraDistribution = "fixed"
    n: int | None = None
    seed: int = DEFAULT_SEED
    first_index: int = 0
    nworld: int | None = None
    device: str | None = None
    res: tuple[int, int] | None = None
    ik: Any = "mink"
    ik_workers: int = 1
    n_action_steps: int | None = None
    last_action: str = "extrapolate"
    rerun: str | None = None
    max_rerun_episodes: int = 4
    temporal_ensemble: float | None = None
    episode_s: float | None = None
    protocol: str = "timed"
    max_s: float = SERVO_MAX_S
    servo_tol: float = SERVO_TOL
    servo_ticks: int = SERVO_TICKS

    def __post_init__(self):
        from scenes import get_scene

        task = get_scene(self.scene)  # UnknownChoiceError listing the scenes
        choice("split", self.split, OBJECT_SPLITS)
        if not isinstance(self.cameras, CameraDistribution):
            choice("cameras", self.cameras, CAMERA_DISTRIBUTIONS)
        for name in ("n", "nworld", "n_action_steps"):
            v = getattr(self, name)
            if v is not None and not _is_int(v, 1):
                raise ConfigError(f"EvalConfig.{name} must be a positive integer or None, got {v!r}")
        for name in ("seed", "first_index"):
            if not _is_int(getattr(self, name), 0):
                raise ConfigError(f"EvalConfig.{name} must be a non-negative integer, got {getattr(self, name)!r}")
        if not _is_int(self.ik_workers, 1):
            raise ConfigError(f"EvalConfig.ik_workers must be a positive integer, got {self.ik_workers!r}")
        if not _is_int(self.max_rerun_episodes, 1):
            raise ConfigError(f"EvalConfig.max_rerun_episodes must be a positive integer, got "
                              f"{self.max_rerun_episodes!r}")
        if self.episode_s is not None:
            ok = isinstance(self.episode_s, (int, float)) and not isinstance(self.episode_s, bool)
            if not (ok and math.isfinite(self.episode_s) and self.episode_s >= 2 * task.frame_dt):
                raise ConfigError(f"EvalConfig.episode_s must be a number of seconds >= {2 * task.frame_dt:g} (two "
                                  f"recorded frames of {self.scene!r}) or None, got {self.episode_s!r}")
        if self.temporal_ensemble is not None:
            TemporalEnsemble(self.temporal_ensemble, 1)  # validates m
            if self.n_action_steps not in (None, 1):
                raise ConfigError(f"temporal_ensemble predicts a chunk every frame: n_action_steps must be 1 or "
                                  f"None with it, got {self.n_action_steps}")
        choice("last_action", self.last_action, LAST_ACTION)
        choice("protocol", self.protocol, PROTOCOLS)
        if self.protocol == "servo":
            check_servo_config(self)
            if self.max_s < 2 * task.frame_dt:
                raise ConfigError(f"EvalConfig.max_s must be >= {2 * task.frame_dt:g} s (two recorded frames of "
                                  f"{self.scene!r}), got {self.max_s!r}")
        if self.res is not None:
            ok = isinstance(self.res, tuple) and len(self.res) == 2 and all(_is_int(r, 8) for r in self.res)
            if not ok:
                raise ConfigError(f"EvalConfig.res must be (width, height) with each >= 8 px, got {self.res!r}")
        if isinstance(self.ik, str):
            choice("ik", self.ik, IK_CHOICES)
        else:
            from bindgen.ik import IKSolver

            if not isinstance(self.ik, IKSolver):
                raise ConfigError(f"EvalConfig.ik must be one of {', '.join(IK_CHOICES)} or an IKSolver, "
                                  f"got {type(self.ik).__name__}")
        if self.device is not None and not (self.device in ("cpu", "cuda") or
                                            (self.device.startswith("cuda:") and self.device[5:].isdigit())):
            raise ConfigError(f"EvalConfig.device must be cpu, cuda, cuda:N or None, got {self.device!r}")
        if self.rerun is not None and Path(self.rerun).suffix != ".rrd":
            raise ConfigError(f"rerun must be a path ending in .rrd, got {self.rerun!r}")

    def scene_task(self) -> SceneTask:
        """The scene, with `episode_s` (servo: `max_s`) applied (episode_ticks a whole number of recorded frames)."""
        from scenes import get_scene

        task = get_scene(self.scene)
        length = self.max_s if self.protocol == "servo" else self.episode_s
        if length is None:
            return task
        frames = round(length / task.frame_dt)
        return dataclasses.replace(task, episode_ticks=frames * task.record_every)

    @property
    def is_grid(self) -> bool:
        return isinstance(self.cameras, str) and self.cameras == "grid"

    @property
    def n_episodes(self) -> int:
        if self.n is not None:
            return int(self.n)
        return GRID_SIZE * GRID_SIZE if self.is_grid else DEFAULT_N

    @property
    def cameras_name(self) -> str:
        return self.cameras if isinstance(self.cameras, str) else "custom"

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if isinstance(self.cameras, CameraDistribution):
            d["cameras"] = dataclasses.asdict(self.cameras)
        if not isinstance(self.ik, str):
            d["ik"] = type(self.ik).__name__
        d["res"] = list(self.res) if self.res is not None else None
        return d


def _is_int(v, lo: int) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo


@dataclass
class EvalResult:
    """Scores of an evaluation.

    Attributes:
        config: What was evaluated.
        params: The n episodes' randomization (index, object, target, camera, ...).
        outcome: stages (name -> (n,) bool), progress (n,) in [0, 100], success (n,) bool.
        diverged: (n,) bool, NaN/Inf in the physics state (scored 0).
        overflow: (n,) bool, contact/constraint overflow (scored 0).
        ik_unreachable: (n,) bool, the IK was still beyond its tolerances at the end of some executed
            chunk (the arm could not reach where the policy pointed; transient lag after a jump at a chunk
            boundary does not count).
        summary: JSON-safe aggregate: mean_progress, success_rate, stage_rates, n, timings, ...
        grid: (14, 14) mean progress per viewpoint cell [elevation row, azimuth column] (NaN: cell not
            evaluated), for cameras="grid"; else None.
        grid_count: (14, 14) episodes per cell (grid only).
        timing: Seconds spent in the simulator, the policy and the IK, and in total.
        rollout: The n recorded episodes without images, when `run(..., keep_rollout=True)` (servo: the frames
            up to the last one its batch recorded; an episode that stopped earlier ends at `end_frame`).
        end_frame: (n,) int, servo: the frame each episode ended at (success or max_s); None for timed.
        chunks: (n,) int, servo: chunks each episode predicted; None for timed.
    """

    config: EvalConfig
    params: EpisodeParams
    outcome: Outcome
    diverged: np.ndarray
    overflow: np.ndarray
    ik_unreachable: np.ndarray
    summary: dict
    grid: np.ndarray | None = None
    grid_count: np.ndarray | None = None
    timing: dict = field(default_factory=dict)
    rollout: Rollout | None = None
    end_frame: np.ndarray | None = None
    chunks: np.ndarray | None = None

    def episodes(self) -> list[dict]:
        """One JSON-safe record per episode (what episodes.jsonl holds)."""
        p, o = self.params, self.outcome
        az, el = grid_viewpoints() if self.grid is not None else (None, None)
        task = self.config.scene_task()
        frame_s = task.frame_dt
        rows = []
        for i in range(len(p)):
            r = {
                "index": int(p.index[i]), "progress": float(o.progress[i]), "success": bool(o.success[i]),
                "stages": {s: bool(o.stages[s][i]) for s in task.stages},
                **({"stage_s": {s: (round(float(f[i]) * frame_s, 3) if f[i] >= 0 else None)
                                for s, f in o.first_frame.items()}} if o.first_frame else {}),
                "diverged": bool(self.diverged[i]), "overflow": bool(self.overflow[i]),
                "ik_unreachable": bool(self.ik_unreachable[i]),
                "object_pos": p.object_pos[i].round(5).tolist(), "object_yaw": round(float(p.object_yaw[i]), 5),
                "target_pos": p.target_pos[i].round(5).tolist(), "cam_pos": p.cam_pos[i].round(5).tolist(),
                "cam_fovy": round(float(p.cam_fovy[i]), 4),
            }
            if self.end_frame is not None:
                r.update(end_s=round(float(self.end_frame[i]) * frame_s, 3), chunks=int(self.chunks[i]))
            if task.target_yaw is not None:
                r["target_yaw"] = round(float(p.target_yaw[i]), 5)
            if az is not None:
                cell = int(p.index[i]) % (GRID_SIZE * GRID_SIZE)
                r.update(cell=cell, row=cell // GRID_SIZE, col=cell % GRID_SIZE,
                         azimuth_offset_deg=float(az[cell]), elevation_deg=float(el[cell]))
            rows.append(r)
        return rows


# --------------------------------------------------------------------------------------------
# Scripted reference policies
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScriptedConfig:
    """What the evaluator reads of a scripted policy (the `PolicyConfig` fields it needs)."""

    chunk: int
    views: tuple[str, ...]
    image_size: tuple[int, int] | None = None
    chunk_stride: int = 1


class ExpertPolicy:
    """The scripted expert as a policy: predicts the expert plan's actions at the current frames.

    Action k of the chunk predicted at frame f is the plan's commanded TCP pose and gripper command at
    frame f + k K (the training data's action, `bindgen.expert.plan_action`; K = `stride`), held at the
    last frame. Episodes are identified by obs["episode_index"], the current frame by obs["frame"].

    Args:
        task: The scene.
        params: The episodes it will be asked about (a superset of every evaluated batch).
        chunk: Actions per predicted chunk.
        stride: K, frames between a chunk's actions (`PolicyConfig.chunk_stride`).
    """

    def __init__(self, task: SceneTask, params: EpisodeParams, chunk: int = 8, stride: int = 1):
        from bindgen.expert import plan_action

        if not _is_int(chunk, 1):
            raise ConfigError(f"ExpertPolicy chunk must be a positive integer, got {chunk!r}")
        if not _is_int(stride, 1):
            raise ConfigError(f"ExpertPolicy stride must be a positive integer, got {stride!r}")
        self.name = "expert"
        self.config = ScriptedConfig(chunk=int(chunk), views=tuple(task.cameras.names), chunk_stride=int(stride))
        self.actions = plan_action(task.expert(task, params), task.record_every, task.n_frames)  # (E, F, 10)
        self._row = {int(i): r for r, i in enumerate(params.index)}

    def reset(self) -> None:
        pass

    def predict_action_chunk(self, obs: dict) -> dict:
        import torch

        index = obs["episode_index"].cpu().numpy()
        missing = [int(i) for i in index if int(i) not in self._row]
        if missing:
            raise ConfigError(f"ExpertPolicy has no plan for episodes {missing[:5]}; it was built for "
                              f"{len(self._row)} episodes")
        rows = np.array([self._row[int(i)] for i in index])
        F = self.actions.shape[1]
        k = self.config.chunk_stride * np.arange(self.config.chunk)
        frames = np.minimum(obs["frame"].cpu().numpy()[:, None] + k, F - 1)
        a = torch.as_tensor(self.actions[rows[:, None], frames], device=obs["state"].device)
        return {"pos": a[..., :3], "rot6d": a[..., 3:9], "gripper": a[..., 9]}


class FrozenPolicy:
    """Holds the home pose with the gripper open (scores 0: the reference floor)."""

    def __init__(self, task: SceneTask, chunk: int = 8):
        from bindgen.expert import home_tcp

        if not _is_int(chunk, 1):
            raise ConfigError(f"FrozenPolicy chunk must be a positive integer, got {chunk!r}")
        self.name = "frozen"
        self.config = ScriptedConfig(chunk=int(chunk), views=tuple(task.cameras.names))
        pos, quat = home_tcp(task)
        self.action = np.concatenate([pos, mat_to_rot6d(quat_to_mat(quat)), [task.gripper_open]]).astype(np.float32)

    def reset(self) -> None:
        pass

    def predict_action_chunk(self, obs: dict) -> dict:
        import torch

        B = obs["state"].shape[0]
        a = torch.as_tensor(self.action, device=obs["state"].device).expand(B, self.config.chunk, 10)
        return {"pos": a[..., :3], "rot6d": a[..., 3:9], "gripper": a[..., 9]}


# --------------------------------------------------------------------------------------------
# Chunk execution (host, numpy)
# --------------------------------------------------------------------------------------------


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (wxyz) along the shorter arc.

    Args:
        q0, q1: S + (4,) endpoints.
        s: S interpolation factors in [0, 1] (broadcast against S).

    Returns:
        S + (4,) unit quaternions.
    """
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64)
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    s = np.asarray(s, np.float64)[..., None]
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-6  # (nearly) identical: linear interpolation is exact to rounding
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / np.where(small, 1.0, sin))
    w1 = np.where(small, s, np.sin(s * theta) / np.where(small, 1.0, sin))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def chunk_to_ticks(pos: np.ndarray, quat: np.ndarray, gripper: np.ndarray, n_steps: int, record_every: int,
                   last: str = "hold", gripper_range: tuple[float, float] | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-tick targets of the first `n_steps` actions of chunks (see the module docstring).

    Args:
        pos: (B, T, 3) [m] TCP positions, one per frame.
        quat: (B, T, 4) TCP orientations (wxyz).
        gripper: (B, T) gripper commands.
        n_steps: Actions executed (1 <= n_steps <= T).
        record_every: Control ticks R per frame.
        last: After the last action: "hold" it, or "extrapolate" a_T = 2 a_{T-1} - a_{T-2} (orientation:
            q_{T-1} q_{T-2}^-1 q_{T-1}); a chunk of one action is always held.
        gripper_range: (lo, hi) the extrapolated gripper command is clipped to.

    Returns:
        pos (B, n_steps * R, 3), quat (B, n_steps * R, 4), gripper (B, n_steps * R): tick k * R + j
        interpolates actions k and k + 1 at j / R (k + 1 = T: held or extrapolated).
    """
    from bindgen.rotation import quat_mul

    choice("last_action", last, LAST_ACTION)
    T = pos.shape[1]
    if not 1 <= n_steps <= T:
        raise ConfigError(f"n_action_steps must be in [1, chunk={T}], got {n_steps}")
    if last == "extrapolate" and T >= 2 and n_steps == T:
        g_next = 2.0 * gripper[:, -1:] - gripper[:, -2:-1]
        if gripper_range is not None:
            g_next = np.clip(g_next, *gripper_range)
        inv = quat[:, -2:-1] * np.array([1.0, -1.0, -1.0, -1.0])
        pos = np.concatenate([pos, 2.0 * pos[:, -1:] - pos[:, -2:-1]], 1)
        quat = np.concatenate([quat, quat_mul(quat_mul(quat[:, -1:], inv), quat[:, -1:])], 1)
        gripper = np.concatenate([gripper, g_next], 1)
        T += 1
    R = record_every
    k = np.repeat(np.arange(n_steps), R)
    k1 = np.minimum(k + 1, T - 1)
    s = np.tile(np.arange(R) / R, n_steps)
    p = pos[:, k] + s[None, :, None] * (pos[:, k1] - pos[:, k])
    g = gripper[:, k] + s[None] * (gripper[:, k1] - gripper[:, k])
    q = slerp(quat[:, k], quat[:, k1], np.broadcast_to(s, quat.shape[:1] + s.shape))
    return p, q, g


class TemporalEnsemble:
    """ACT's temporal ensembling: a chunk is predicted at every frame and the target of frame t is the
    weighted mean of what every chunk still covering t predicted for it.

    The chunk predicted at frame g covers frames g .. g + T - 1 (action k is frame g + k). Chunk weights are
    exp(-m i), i = 0 for the oldest covering chunk (ACT's convention: m = 0.01 weighs them nearly equally,
    larger m favors the oldest). Positions and gripper commands are averaged linearly, orientations as
    sign-aligned quaternions (to the newest chunk's), then normalized.

    Args:
        m: The weight decay (>= 0).
        chunk: T, actions per chunk.
    """

    def __init__(self, m: float, chunk: int):
        if not (isinstance(m, (int, float)) and not isinstance(m, bool) and math.isfinite(m) and m >= 0):
            raise ConfigError(f"temporal_ensemble must be a number >= 0, got {m!r}")
        self.m, self.T = float(m), int(chunk)
        self.chunks: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # frame g -> (pos, quat, grip)

    def add(self, g: int, pos: np.ndarray, quat: np.ndarray, gripper: np.ndarray) -> None:
        """Records the chunk predicted at frame g: pos (B, T, 3), quat (B, T, 4) wxyz, gripper (B, T)."""
        self.chunks[g] = (np.asarray(pos, np.float64), np.asarray(quat, np.float64), np.asarray(gripper, np.float64))
        for old in [k for k in self.chunks if k <= g - self.T]:  # covers no frame >= g any more
            del self.chunks[old]

    def target(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ensembled (pos (B, 3), quat (B, 4), gripper (B,)) of frame t from the chunks recorded so far."""
        gs = sorted(g for g in self.chunks if g <= t < g + self.T)
        if not gs:
            raise ConfigError(f"no recorded chunk covers frame {t}")
        w = np.exp(-self.m * np.arange(len(gs)))
        w = w / w.sum()
        pos = sum(wi * self.chunks[g][0][:, t - g] for wi, g in zip(w, gs, strict=True))
        grip = sum(wi * self.chunks[g][2][:, t - g] for wi, g in zip(w, gs, strict=True))
        ref = self.chunks[gs[-1]][1][:, t - gs[-1]]
        quat = np.zeros_like(ref)
        for wi, g in zip(w, gs, strict=True):
            q = self.chunks[g][1][:, t - g]
            quat += wi * np.where(np.sum(q * ref, -1, keepdims=True) < 0, -q, q)
        quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
        return pos, quat, grip


# --------------------------------------------------------------------------------------------
# Evaluator
# --------------------------------------------------------------------------------------------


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
            from bindgen.ik_warp import WarpIK
        except ImportError as e:
            raise ConfigError(f"ik=warp needs bindgen.ik_warp ({e}); use ik=mink") from None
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
        n_act = 1 if self.cfg.temporal_ensemble is not None else (self.cfg.n_action_steps or chunk * stride)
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
        diverged, overflow, unreachable = (np.concatenate([f[k] for f in flags]) for k in range(3))
        timing["seconds"] = time.perf_counter() - t_start
        grid = count = None
        if self.cfg.is_grid:
            grid, count = grid_progress(params.index, outcome.progress)
        end_frame = np.concatenate([e[0] for e in ends]) if servo else None
        nchunks = np.concatenate([e[1] for e in ends]) if servo else None
        summary = _summary(self, policy, params, outcome, diverged, overflow, unreachable, chunk, n_act, timing,
                           end_frame, nchunks)
        result = EvalResult(config=self.cfg, params=params, outcome=outcome, diverged=diverged, overflow=overflow,
                            ik_unreachable=unreachable, summary=summary, grid=grid, grid_count=count, timing=timing,
                            rollout=_concat_rollouts(rollouts) if keep_rollout else None, end_frame=end_frame,
                            chunks=nchunks)
        if logged:
            _write_rerun(self.cfg.rerun, self.task, logged)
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
        unreachable = np.zeros(B, bool)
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
                _check_chunk(out, B, chunk)
                pos = out["pos"].double().cpu().numpy()
                rot6d = out["rot6d"].double().cpu().numpy()
                grip = out["gripper"].double().cpu().numpy()
                if log_rows:
                    preds.append(_prediction_record(f, out, pos, log_rows))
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
                tol = self.ik.settings
                unreachable |= (ik.pos_err[:, -1] > tol.pos_tol) | (ik.rot_err[:, -1] > tol.rot_tol)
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
        return outcome, (rollout.diverged.copy(), rollout.overflow.copy(), unreachable), rec, rollout


_PER_EPISODE = ("target_pos", "target_yaw", "diverged", "overflow")


def _concat_rollouts(parts: list[Rollout]) -> Rollout:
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


def _check_chunk(out: dict, B: int, T: int) -> None:
    want = {"pos": (B, T, 3), "rot6d": (B, T, 6), "gripper": (B, T)}
    for k, shape in want.items():
        if k not in out:
            raise ShapeError(f"predict_action_chunk must return {list(want)}; {k!r} is missing")
        if tuple(out[k].shape) != shape:
            raise ShapeError(f"predict_action_chunk()[{k!r}] has shape {tuple(out[k].shape)}, expected {shape} "
                             f"(B={B} episodes, chunk T={T})")


def _prediction_record(f: int, out: dict, pos: np.ndarray, rows: list[int]):
    """Host copies, for the logged episodes only, of a prediction: its chunk and candidate cloud."""
    cand = probs = None
    if "candidates" in out and "probs" in out:
        import torch

        c, p = out["candidates"][rows], out["probs"][rows, 0].float()  # (L, V, 3), (L, V): the chunk's first step
        V = p.shape[-1]
        if V > MAX_CANDIDATE_POINTS:
            top = torch.topk(p, MAX_CANDIDATE_POINTS // 10, dim=-1).indices
            stride = -(-V // (MAX_CANDIDATE_POINTS - top.shape[-1]))
            rest = torch.arange(0, V, stride, device=p.device).expand(len(rows), -1)
            sel = torch.cat([top, rest], -1)
            c, p = c.gather(1, sel[..., None].expand(-1, -1, 3)), p.gather(1, sel)
        cand, probs = c.float().cpu().numpy(), p.cpu().numpy()
    return f, pos[rows], cand, probs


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


def _summary(ev: Evaluator, policy, params, outcome, diverged, overflow, unreachable, chunk, n_act, timing,
             end_frame=None, chunks=None) -> dict:
    cfg, task = ev.cfg, ev.task
    n = len(params)
    servo = cfg.protocol == "servo"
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
        "diverged": int(diverged.sum()), "overflow": int(overflow.sum()), "ik_unreachable": int(unreachable.sum()),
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
                 servo_ticks=cfg.servo_ticks, end_median_s=round(float(np.median(end_frame)) * task.frame_dt, 3),
                 chunks_mean=round(float(np.mean(chunks)), 3), score_seconds=round(timing.get("score", 0.0), 3))
    return s


def evaluate(policy, cfg: EvalConfig, params: EpisodeParams | None = None) -> EvalResult:
    """Closed-loop evaluation of `policy` on `cfg` (see the module docstring).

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


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------


def write_summary(result: EvalResult, out_dir: str | Path) -> dict[str, Path]:
    """Writes summary.json, episodes.jsonl and, for the viewpoint grid, grid.png into `out_dir`.

    Each file is written to a temp file and renamed into place. summary.json holds the summary, the
    configuration and, for the grid, `grid_progress` (14 x 14, null for empty cells) with the axes.

    Returns:
        name -> path of every file written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"summary": result.summary, "config": result.config.to_dict()}
    paths = {}
    if result.grid is not None:
        az, el = grid_axes(result.config.scene)
        doc["grid"] = {"progress": result.grid.round(3).tolist(), "count": result.grid_count.tolist(),
                       "azimuth_deg": az.tolist(), "elevation_deg": el.tolist(),
                       "index": "[elevation row][azimuth column]"}
        paths["grid.png"] = out / "grid.png"
        write_heatmap(result.grid, paths["grid.png"], az, el,
                      title=f"{result.summary['policy']}: progress over the viewpoint grid "
                            f"(mean {result.summary['mean_progress']:.1f})")
    paths["episodes.jsonl"] = out / "episodes.jsonl"
    write_text_atomic(paths["episodes.jsonl"], "".join(json.dumps(json_safe(r)) + "\n" for r in result.episodes()))
    paths["summary.json"] = out / "summary.json"
    write_text_atomic(paths["summary.json"], json.dumps(json_safe(doc), indent=1) + "\n")
    return paths


def grid_axes(scene: str) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth (14,) [deg] absolute, elevation (14,) [deg]) of the grid's columns and rows for a scene."""
    from scenes import get_scene

    az, el = grid_viewpoints()
    return get_scene(scene).cameras.azimuth_deg + az[:GRID_SIZE], el[::GRID_SIZE]


def write_heatmap(grid: np.ndarray, path: str | Path, azimuth_deg: np.ndarray, elevation_deg: np.ndarray,
                  title: str = "progress") -> Path:
    """A heatmap PNG of a (rows, cols) progress grid, elevation up the rows, azimuth along the columns.

    Args:
        grid: (n_el, n_az) values in [0, 100] (NaN: not evaluated, drawn blank with a dash).
        path: Output .png (written atomically).
        azimuth_deg: (n_az,) column labels [deg].
        elevation_deg: (n_el,) row labels [deg].
        title: Figure title.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    g = np.asarray(grid, np.float64)
    if g.shape != (len(elevation_deg), len(azimuth_deg)):
        raise ShapeError(f"grid must be (len(elevation_deg), len(azimuth_deg)) = "
                         f"{(len(elevation_deg), len(azimuth_deg))}, got {g.shape}")
    fig = Figure(figsize=(1.0 + 0.62 * g.shape[1], 1.2 + 0.5 * g.shape[0]), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    im = ax.imshow(np.ma.masked_invalid(g), origin="lower", cmap="viridis", vmin=0.0, vmax=100.0, aspect="auto")
    for r in range(g.shape[0]):
        for c in range(g.shape[1]):
            v = g[r, c]
            text, color = ("-", "gray") if not np.isfinite(v) else (f"{v:.0f}", "black" if v > 60 else "white")
            ax.text(c, r, text, ha="center", va="center", fontsize=7, color=color)
    ax.set_xticks(range(g.shape[1]), [f"{a:.0f}" for a in azimuth_deg], fontsize=7)
    ax.set_yticks(range(g.shape[0]), [f"{e:.0f}" for e in elevation_deg], fontsize=7)
    ax.set_xlabel("camera azimuth [deg]")
    ax.set_ylabel("camera elevation [deg]")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label="progress", fraction=0.04)
    fig.tight_layout()
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    return path


def _write_rerun(path: str, task: SceneTask, logged: list) -> Path:
    """Logs the recorded episodes, their predicted chunks and candidate clouds to `path` (atomic)."""
    from bindgen.viz import _write_rrd, episode_from_rollout, log_candidates, log_episode, log_trajectory

    def fill(rec):
        for rollout, params, outcome, preds in logged:
            for b in range(len(rollout)):
                ent = log_episode(rec, episode_from_rollout(task, rollout, b, outcome), int(params.index[b]))
                for f, pos, cand, probs in preds:
                    if np.isnan(pos[b]).all():  # servo: this episode did not predict at frame f
                        continue
                    log_trajectory("chunk", pos[b], f, entity_prefix=f"{ent}/policy/predicted", recording=rec)
                    if cand is not None:
                        log_candidates(cand[b], probs[b], f, entity=f"{ent}/policy/candidates", recording=rec)

    return _write_rrd(path, f"bindgen_eval_{task.name}", fill)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def _eval_options():
    from bindgen.options import (
        Option,
        cameras,
        device_name,
        int_in,
        nonneg_float,
        one_of,
        positive_float,
        positive_int,
        scene_name,
        split,
    )
    from bindgen.types import MAX_SEED

    return {
        "ckpt": Option(str, None, "checkpoint file or run directory (required)"),
        "scene": Option(scene_name, None, "scene (default: the checkpoint's)"),
        "split": Option(split, None, "object split full|left|right (default: the checkpoint's training split)"),
        "cameras": Option(cameras, None, "fixed|wide|grid|heldout (default: the checkpoint's training cameras)"),
        "n": Option(positive_int("n"), None, f"episodes (default {DEFAULT_N}; grid: {GRID_SIZE ** 2})"),
        "seed": Option(int_in("seed", 0, MAX_SEED), DEFAULT_SEED, "episode seed (must differ from the training seed)"),
        "nworld": Option(positive_int("nworld"), None, "parallel worlds (default: n, at most 64 CPU / 1024 GPU)"),
        "device": Option(device_name, None, "auto, cpu, cuda, cuda:N"),
        "out": Option(str, None, "output directory (default: RUN_DIR/eval-SPLIT-CAMERAS)"),
        "rerun": Option(str, None, "log the first episodes to this .rrd file"),
        "rerun_episodes": Option(positive_int("rerun_episodes"), 4, "episodes logged to rerun"),
        "n_action_steps": Option(positive_int("n_action_steps"), None, "frames executed per chunk (default: chunk)"),
        "last_action": Option(one_of("last_action", LAST_ACTION), "extrapolate", "after a chunk's last action: hold or "
                              "extrapolate"),
        "ik": Option(one_of("ik", IK_CHOICES), "mink", "IK solver: mink or warp"),
        "ik_workers": Option(positive_int("ik_workers"), 1, "mink IK processes"),
        "episode_s": Option(positive_float("episode_s"), None, "episode length [s] (default: the scene's, as "
                            "its demos)"),
        "temporal_ensemble": Option(nonneg_float("temporal_ensemble"), None, "ACT temporal ensembling with "
                                    "weight decay m, e.g. 0.01 (a chunk every frame; default off)"),
        "protocol": Option(one_of("protocol", PROTOCOLS), "timed", "timed (each waypoint at its time) or servo "
                           "(the BIND reference's: each waypoint to within servo_tol, at most servo_ticks ticks)"),
        "max_s": Option(positive_float("max_s"), SERVO_MAX_S, "servo: longest episode [s] (stops once succeeded)"),
        "servo_tol": Option(positive_float("servo_tol"), SERVO_TOL, "servo: waypoint reach distance [m]"),
        "servo_ticks": Option(positive_int("servo_ticks"), SERVO_TICKS, "servo: most control ticks per waypoint"),
    }


def train_setting(meta: dict, key: str):
    """A setting of the training demos from `policy.checkpoint.load_policy`'s meta: meta["data"][key] (scene,
    split, cameras, res, seed of the demos), else meta["train_config"][key]; None when neither has it."""
    for section in ("data", "train_config"):
        sub = meta.get(section) if isinstance(meta, dict) else None
        if isinstance(sub, dict) and sub.get(key) is not None:
            return sub[key]
    return None


def _check_writable(out: Path) -> None:
    """ConfigError unless `out` is (or can be made) a writable directory; checked before evaluating."""
    p = out.absolute()
    while not p.exists():
        p = p.parent
    if not p.is_dir() or (p == out.absolute() and not out.is_dir()):
        raise ConfigError(f"eval: cannot write to {str(out)!r}: {str(p)!r} is not a directory")
    if not os.access(p, os.W_OK):
        raise ConfigError(f"eval: cannot write to {str(out)!r}: {str(p)!r} is not writable")


def cmd_eval(words: list[str]) -> int:
    """`bindgen eval ckpt=PATH [split= cameras= n= seed= nworld= device= out= rerun= n_action_steps= ik=]`."""
    from bindgen.options import parse_kv, print_options, wants_help

    if wants_help(words):
        return print_options("bindgen eval ckpt=PATH [key=value ...]", _eval_options())
    v = parse_kv("eval", words, _eval_options())
    if v["ckpt"] is None:
        raise ConfigError("eval: ckpt=PATH is required (a checkpoint written by `just train`)")
    ckpt = Path(v["ckpt"])
    if not ckpt.exists():
        raise ConfigError(f"eval: checkpoint {str(ckpt)!r} does not exist (give a checkpoint file or a run directory)")
    if v["rerun"] is not None and Path(v["rerun"]).suffix != ".rrd":
        raise ConfigError(f"eval: rerun must be a path ending in .rrd, got {v['rerun']!r}")
    if v["rerun"] is not None:  # a directory, or one that does not exist: refused before the evaluation
        from bindgen.preflight import check_rrd_path

        check_rrd_path(v["rerun"])
    import torch

    from policy.checkpoint import load_policy

    if v["device"] is not None:  # before loading anything onto it: one line, not torch's traceback
        from bindgen.preflight import check_device

        check_device(v["device"], torch_too=True)
    device = v["device"] or ("cuda" if torch.cuda.is_available() else "cpu")
    policy, meta = load_policy(ckpt, device)
    meta = meta or {}
    split = v["split"] or train_setting(meta, "split") or "full"
    cameras = v["cameras"] or train_setting(meta, "cameras") or "fixed"
    if not isinstance(cameras, str):
        cameras = "wide"  # a training camera schedule/distribution: evaluate in the widest training distribution
        log.warning("the checkpoint trained on a custom camera distribution; evaluating on cameras=wide")
    train_seed = train_setting(meta, "seed")
    if train_seed is not None and int(train_seed) == v["seed"]:
        raise ConfigError(f"eval: seed={v['seed']} is the checkpoint's training seed (evaluation episodes would be "
                          f"training demos); pass another seed, e.g. seed={DEFAULT_SEED}")
    scene = v["scene"] or train_setting(meta, "scene") or "cube"
    cfg = EvalConfig(scene=scene, split=split, cameras=cameras, n=v["n"], seed=v["seed"], nworld=v["nworld"],
                     device=device, ik=v["ik"], ik_workers=v["ik_workers"], n_action_steps=v["n_action_steps"],
                     last_action=v["last_action"], rerun=v["rerun"], max_rerun_episodes=v["rerun_episodes"],
                     episode_s=v["episode_s"], temporal_ensemble=v["temporal_ensemble"], protocol=v["protocol"],
                     max_s=v["max_s"], servo_tol=v["servo_tol"], servo_ticks=v["servo_ticks"])
    run_dir = meta.get("run_dir")
    base = Path(run_dir) if isinstance(run_dir, str) and Path(run_dir).is_dir() else \
        (ckpt if ckpt.is_dir() else ckpt.parent)
    suffix = "-servo" if cfg.protocol == "servo" else ""
    out = Path(v["out"]) if v["out"] else base / f"eval-{split}-{cfg.cameras_name}{suffix}"
    _check_writable(out)
    result = evaluate(policy, cfg)
    result.summary["ckpt"] = str(ckpt)
    paths = write_summary(result, out)
    s = result.summary
    print(f"{s['policy']} on {s['n']} episodes (split {s['split']}, cameras {s['cameras']}, {s['protocol']}): progress "
          f"{s['mean_progress']:.1f}, success {100 * s['success_rate']:.0f}% -> {paths['summary.json']}"
          + (f", heatmap {paths['grid.png']}" if "grid.png" in paths else "")
          + (f", rerun {cfg.rerun}" if cfg.rerun else ""))
    print(json.dumps(json_safe({"summary": s, "out": str(out)})))
    return 0
