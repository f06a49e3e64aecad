"""Evaluation settings and results: `EvalConfig` (validated on construction), `EvalResult`, the defaults."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bindgen.errors import ConfigError, choice
from bindgen.options import is_int
from bindgen.randomize import (
    FIXED,
    GRID_SIZE,
    OBJECT_SPLITS,
    CameraSpec,
    ViewGrid,
    camera_label,
    camera_record,
    camera_spec,
    grid_viewpoints,
)
from bindgen.types import EpisodeParams, Outcome, Rollout, SceneTask
from policy.evaluate.execution import LAST_ACTION, TemporalEnsemble
from policy.servo import SERVO_MAX_S, SERVO_SETTLE, SERVO_SPEED, SERVO_TICKS, SERVO_TOL, check_servo_config

DEFAULT_SEED = 10_000
"""Evaluation seed: held out from the training seeds (which start at 0)."""

DEFAULT_N = 50
"""Episodes evaluated by default (the viewpoint grid: one per cell, GRID_SIZE ** 2)."""

MAX_NWORLD = {"cpu": 64, "cuda": 1024}
"""Largest default batch per device type; more episodes run in consecutive batches."""

IK_CHOICES = ("mink", "warp")
"""IK solvers by name (an `IKSolver` instance is accepted too)."""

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
        cameras: Scene-camera spec (`bindgen.randomize.CameraSpec`: FIXED, WIDE, VIEWGRID, the 14 x 14 held-out
            viewpoints with episode i in cell i % 196, HELDOUT, or a CameraDistribution); a name is resolved
            into its spec here, once.
        n: Episodes; None = 196 for the grid (one per cell), else DEFAULT_N.
        seed: Episode seed (held out from training: DEFAULT_SEED).
        first_index: Index of the first episode (episodes are first_index .. first_index + n - 1).
        nworld: Parallel worlds; None = min(n, MAX_NWORLD[device type]).
        device: Warp/torch device ("cpu", "cuda", "cuda:N"); None = CUDA when present, else CPU.
        res: Rendered (width, height) [px]; None = the policy's image size.
        ik: "mink", "warp" or an `bindgen.ik.IKSolver` instance (used as is).
        ik_workers: Processes of the mink IK (1 = in this process).
        n_action_steps: Frames executed per predicted chunk; None = as many frames as the chunk has actions (a
            new chunk every `chunk` frames: all of an unstrided chunk, the first half of a stride-2 one, which
            scored 94.6 / 94.8 against 84.1 / 88.3 running the whole 16 frames, and took the 3-seed headline
            from 88 ± 4 to 93 ± 3 in distribution, H100 2026-12-23; docs/results.md).
        last_action: "hold" or "extrapolate" the chunk's last action over its ticks (`policy.evaluate`).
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
        servo_settle: Servo: control ticks a reached gripper-closing waypoint is held before the next (0: none).
        servo_waypoints: Servo: waypoints of each chunk tracked before the next chunk is predicted; None = all
            (the reference's). The servo counterpart of the timed protocol's re-plan horizon.
        servo_speed: Servo: fastest the IK target approaches a waypoint [m/s] (the reference's 1 m/s); None = sent
            to it at once (the protocol until 2026-12-24).
    """

    scene: str = "cube"
    split: str = "full"
    cameras: CameraSpec = FIXED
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
    servo_settle: int = SERVO_SETTLE
    servo_waypoints: int | None = None
    servo_speed: float | None = SERVO_SPEED

    def __post_init__(self):
        from scenes import get_scene

        task = get_scene(self.scene)  # UnknownChoiceError listing the scenes
        choice("split", self.split, OBJECT_SPLITS)
        object.__setattr__(self, "cameras", camera_spec(self.cameras))  # a name (old names too) -> its spec
        for name in ("n", "nworld", "n_action_steps"):
            v = getattr(self, name)
            if v is not None and not is_int(v, 1):
                raise ConfigError(f"EvalConfig.{name} must be a positive integer or None, got {v!r}")
        for name in ("seed", "first_index"):
            if not is_int(getattr(self, name), 0):
                raise ConfigError(f"EvalConfig.{name} must be a non-negative integer, got {getattr(self, name)!r}")
        if not is_int(self.ik_workers, 1):
            raise ConfigError(f"EvalConfig.ik_workers must be a positive integer, got {self.ik_workers!r}")
        if not is_int(self.max_rerun_episodes, 1):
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
        elif self.servo_waypoints is not None:
            raise ConfigError(f"servo_waypoints is an option of protocol=servo (got protocol={self.protocol}); the "
                              f"timed protocol's re-plan horizon is n_action_steps")

        if self.res is not None:
            ok = isinstance(self.res, tuple) and len(self.res) == 2 and all(is_int(r, 8) for r in self.res)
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
        return isinstance(self.cameras, ViewGrid)

    @property
    def n_episodes(self) -> int:
        if self.n is not None:
            return int(self.n)
        return GRID_SIZE * GRID_SIZE if self.is_grid else DEFAULT_N

    @property
    def cameras_name(self) -> str:
        return camera_label(self.cameras)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["cameras"] = camera_record(self.cameras)
        if not isinstance(self.ik, str):
            d["ik"] = type(self.ik).__name__
        d["res"] = list(self.res) if self.res is not None else None
        return d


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
        ik_shortfall: (n, 6) the first such shortfall of each episode (`policy.evaluate.execution.IKShortfall`:
            chunk frame or -1, commanded TCP xyz [m], position error [m], rotation error [rad]); None when not
            recorded.
        summary: JSON-safe aggregate: mean_progress, success_rate, stage_rates, n, timings, ...
        grid: (14, 14) mean progress per viewpoint cell [elevation row, azimuth column] (NaN: cell not
            evaluated), for cameras="viewgrid"; else None.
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
    ik_shortfall: np.ndarray | None = None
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
                **({"ik_short": _shortfall_record(self.ik_shortfall[i], frame_s)} if self.ik_shortfall is not None
                   else {}),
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


def _shortfall_record(row: np.ndarray, frame_s: float) -> dict | None:
    """An episode's first IK shortfall (an IKShortfall row) for episodes.jsonl: None if there was none."""
    if row[0] < 0:
        return None
    return {"s": round(float(row[0]) * frame_s, 3), "target": [round(float(x), 5) for x in row[1:4]],
            "pos_err_mm": round(float(row[4]) * 1e3, 2), "rot_err_deg": round(math.degrees(float(row[5])), 2)}

