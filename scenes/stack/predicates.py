"""Progress and success predicates of stacking, computed from a `Rollout` only.

Stages (in order, `STACK_STAGES`; stage k is reached at frame f when its condition holds at f and
stage k - 1 was reached at some frame <= f, as in `bindgen.predicates`):

* touched: a finger touches the cube.
* grasped: both fingers touch it.
* lifted: grasped, and the cube center is `lift_height` above its initial height.
* over_target: grasped, the cube is `hover_height` above its resting height on the base cube and its
  center within target_radius (the base cube's half size) of the base cube's center in xy.
* placed: the cube rests on the base cube: center height within `z_tol` of target_top_z + half size,
  xy within `place_tol` of the base's center, tilted less than `tilt_tol`.
* aligned: placed, with the cube's yaw within `yaw_tol` of the base cube's, modulo a quarter turn
  (a cube's faces repeat every 90 degrees).

Success (last frame): aligned, xy within `success_tol`, speed below `rest_speed`, and no finger
touches the cube (released). Diverged or overflowed episodes score 0 and fail.

The cube's yaw is that of whichever body axis lies flattest (the other two: one near vertical, one
horizontal), so a cube resting on any of its faces has a yaw; it is compared with the target's yaw
(`Rollout.target_yaw`) folded to [-45, 45) degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bindgen.expert import fold_yaw
from bindgen.predicates import carry_frames, score_stages, valid_episodes
from bindgen.rotation import quat_to_mat
from bindgen.types import Outcome, Rollout, SceneTask

STACK_STAGES = ("touched", "grasped", "lifted", "over_target", "placed", "aligned")
"""Progress stages of stacking, in order."""

STACK_CREDIT = {"touched": 10.0, "grasped": 25.0, "lifted": 40.0, "over_target": 60.0, "placed": 85.0,
                "aligned": 100.0}
"""Progress score [0, 100] for reaching each stage (the score is the highest stage reached)."""


@dataclass(frozen=True)
class StackTolerances:
    """Thresholds of the stacking predicates.

    Attributes:
        lift_height: Cube rise above its initial height that counts as lifted [m].
        hover_height: Height above the resting height on the base cube that counts as "over" [m].
        z_tol: Tolerance of the resting height on the base cube [m].
        place_tol: xy distance between the cube centers that counts as resting on the base [m].
        tilt_tol: Largest tilt of the cube (its most vertical axis from world z) that counts as flat [rad].
        yaw_tol: Largest yaw difference to the base cube, modulo 90 degrees, that counts as aligned [rad].
        success_tol: xy distance between the cube centers allowed for success [m].
        rest_speed: Cube speed below which it counts as resting [m/s].
    """

    lift_height: float = 0.03
    hover_height: float = 0.01
    z_tol: float = 0.005
    place_tol: float = 0.015
    tilt_tol: float = float(np.deg2rad(10.0))
    yaw_tol: float = float(np.deg2rad(10.0))
    success_tol: float = 0.01
    rest_speed: float = 0.05


DEFAULT_TOLERANCES = StackTolerances()


def cube_yaw_and_tilt(quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Yaw and tilt of cubes from their orientations.

    Args:
        quat: (..., 4) wxyz.

    Returns:
        (yaw (...,) [rad] of the flattest body axis projected on the table, tilt (...,) [rad] of the most
        vertical body axis from world +-z).
    """
    R = quat_to_mat(np.asarray(quat, dtype=np.float64))  # (..., 3, 3), columns = body axes in world
    up = np.abs(R[..., 2, :])  # (..., 3) |z| of each axis
    flat = np.argmin(up, axis=-1)[..., None, None]
    axis = np.take_along_axis(R, np.broadcast_to(flat, R.shape[:-1] + (1,)), axis=-1)[..., 0]  # (..., 3)
    with np.errstate(invalid="ignore"):
        tilt = np.arccos(np.clip(up.max(axis=-1), -1.0, 1.0))
    return np.arctan2(axis[..., 1], axis[..., 0]), tilt


def stack_outcome(task: SceneTask, rollout: Rollout, tolerances: StackTolerances = DEFAULT_TOLERANCES) -> Outcome:
    """Scores B stacking rollouts.

    Args:
        task: The scene (cube size, base cube top height and half size, contact pair names).
        rollout: B recorded episodes of T frames; target_yaw (B,) is the base cube's yaw (None: 0).
        tolerances: Predicate thresholds.

    Returns:
        Outcome with every stage of `STACK_STAGES`, progress in [0, 100] and success.
    """
    B = np.asarray(rollout.object_pos).shape[0]
    target_yaw = np.zeros(B) if rollout.target_yaw is None else np.asarray(rollout.target_yaw, dtype=np.float64)
    tol = tolerances
    rest_z = task.target_top_z + task.object_half_size
    yaw, tilt = cube_yaw_and_tilt(rollout.object_quat)
    f = carry_frames(task, rollout, rest_z, tol.lift_height, tol.hover_height)
    dxy, touch, speed = f.dxy, f.touch, f.speed
    with np.errstate(invalid="ignore"):
        placed = (np.abs(f.z - rest_z) < tol.z_tol) & (dxy < tol.place_tol) & (tilt < tol.tilt_tol)
        aligned = placed & (np.abs(fold_yaw(yaw - target_yaw[:, None])) < tol.yaw_tol)
    conds = {"touched": touch, "grasped": f.grasp, "lifted": f.lifted, "over_target": f.over, "placed": placed,
             "aligned": aligned}
    ok = valid_episodes(rollout)
    stages, first, progress = score_stages({name: conds[name] for name in STACK_STAGES}, STACK_CREDIT, ok)
    with np.errstate(invalid="ignore"):
        success = aligned[:, -1] & (dxy[:, -1] < tol.success_tol) & (speed[:, -1] < tol.rest_speed) \
            & ~touch[:, -1] & ok
    return Outcome(stages=stages, progress=progress, success=success, first_frame=first)
