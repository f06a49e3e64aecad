"""Progress and success predicates of pick-and-place, computed from a `Rollout` only.

Because they read nothing but Rollout fields, the same code scores plain-MuJoCo, mujoco-warp and
closed-loop policy rollouts. All conditions are per recorded frame; stage k is reached at frame f
when its condition holds at f and stage k - 1 was reached at some frame <= f (so progress is
monotone in the stage order `bindgen.types.STAGES`):

* touched: a finger touches the object.
* grasped: both fingers touch the object.
* lifted: grasped, and the object center is `lift_height` above its initial height.
* over_target: grasped, the object is `hover_height` above its resting height on the target and
  its center is within target_radius of the target center (in xy).
* placed: the object rests on the target: center height within `z_tol` of target_top_z + half
  size, xy within target_radius.
* centered: placed with the xy distance below `center_tol`.

Success (last frame): the object rests on the target (as in `placed`) with its center within
`success_tol` of the target center, speed below `rest_speed`, and no finger touches it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bindgen.errors import ConfigError, ShapeError
from bindgen.types import STAGE_CREDIT, STAGES, Outcome, Rollout, SceneTask

FINGER_PAIRS = ("left_finger_cube", "right_finger_cube")
"""Contact pairs (task.contact_pairs keys) between each finger and the object."""


@dataclass(frozen=True)
class PickPlaceTolerances:
    """Thresholds of the pick-and-place predicates.

    Attributes:
        lift_height: Object rise above its initial height that counts as lifted [m].
        hover_height: Height above the resting height on the target that counts as "over" [m].
        z_tol: Tolerance of the resting height on the target [m].
        center_tol: xy distance to the target center that counts as centered [m].
        success_tol: xy distance to the target center allowed for success [m]; None = target_radius
            minus the object's half size (the whole object within the target's outline).
        rest_speed: Object speed below which it counts as resting [m/s].
    """

    lift_height: float = 0.03
    hover_height: float = 0.01
    z_tol: float = 0.005
    center_tol: float = 0.02
    success_tol: float | None = None
    rest_speed: float = 0.05


DEFAULT_TOLERANCES = PickPlaceTolerances()


def _pair_index(task: SceneTask, name: str) -> int:
    names = list(task.contact_pairs)
    if name not in names:
        raise ConfigError(f"scene {task.name!r} lacks contact pair {name!r} needed by pick_place_outcome; "
                          f"it has: {', '.join(names) or '(none)'}")
    return names.index(name)


def _reached_after(cond: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """(B, T) frames where `cond` holds and `prev` held at this or an earlier frame."""
    return cond & np.logical_or.accumulate(prev, axis=1)


def finger_contacts(task: SceneTask, rollout: Rollout) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) finger-object contact flags, (B, T) bool each (contact pairs `FINGER_PAIRS`).

    Raises:
        ShapeError: object_pos is not (B, T, 3) or contacts not (B, T, n_pairs).
        ConfigError: the scene lacks a finger contact pair.
    """
    obj = np.asarray(rollout.object_pos)
    if obj.ndim != 3 or obj.shape[-1] != 3:
        raise ShapeError(f"Rollout.object_pos must be (B, T, 3), got {obj.shape}")
    B, T, _ = obj.shape
    contacts = np.asarray(rollout.contacts, dtype=bool)
    if contacts.shape != (B, T, len(task.contact_pairs)):
        raise ShapeError(f"Rollout.contacts must be (B, T, n_pairs) = {(B, T, len(task.contact_pairs))}, "
                         f"got {contacts.shape}")
    return contacts[..., _pair_index(task, FINGER_PAIRS[0])], contacts[..., _pair_index(task, FINGER_PAIRS[1])]


def valid_episodes(rollout: Rollout) -> np.ndarray:
    """(B,) bool: the episode neither diverged nor overflowed (where the rollout says)."""
    ok = np.ones((len(rollout.object_pos),), dtype=bool)
    for flag in (rollout.diverged, rollout.overflow):
        if flag is not None:
            ok &= ~np.asarray(flag, dtype=bool)
    return ok


def score_stages(conds: dict[str, np.ndarray], credit: dict[str, float], ok: np.ndarray):
    """Stages reached in order, their first frames and the progress score.

    Stage k is reached at frame f when conds[k] holds at f and stage k - 1 was reached at some frame
    <= f; the score is the credit of the last stage reached (0: none).

    Args:
        conds: stage name -> (B, T) bool per-frame condition, in stage order.
        credit: stage name -> progress score [0, 100] for reaching it.
        ok: (B,) bool; False rows reach no stage (diverged, overflowed).

    Returns:
        (stages name -> (B,) bool, first_frame name -> (B,) int (-1: never), progress (B,) float).
    """
    B, T = next(iter(conds.values())).shape
    stages: dict[str, np.ndarray] = {}
    first: dict[str, np.ndarray] = {}
    progress = np.zeros(B)
    prev = np.ones((B, T), dtype=bool)
    for name, cond in conds.items():
        frames = _reached_after(cond, prev)
        stages[name] = frames.any(axis=1) & ok
        first[name] = np.where(stages[name], frames.argmax(axis=1), -1)
        progress = np.where(stages[name], credit[name], progress)
        prev = frames
    return stages, first, progress


@dataclass(frozen=True)
class CarryFrames:
    """The per-frame conditions every pick-and-carry scene shares, each (B, T).

    Attributes:
        dxy: xy distance of the object center to the target center [m].
        z: Object center height [m].
        speed: Object speed [m/s].
        touch: A finger touches the object.
        grasp: Both fingers touch it.
        lifted: Grasped and `lift_height` above its initial height.
        over: Grasped, `hover_height` above `rest_z` and within target_radius of the target in xy.
    """

    dxy: np.ndarray
    z: np.ndarray
    speed: np.ndarray
    touch: np.ndarray
    grasp: np.ndarray
    lifted: np.ndarray
    over: np.ndarray


def carry_frames(task: SceneTask, rollout: Rollout, rest_z: float, lift_height: float,
                 hover_height: float) -> CarryFrames:
    """The touched / grasped / lifted / over-target conditions of B rollouts (see `CarryFrames`).

    Args:
        rest_z: The object center's height when it rests on the target [m].
        lift_height: Rise above the initial height that counts as lifted [m].
        hover_height: Height above `rest_z` that counts as over the target [m].
    """
    left, right = finger_contacts(task, rollout)
    obj = np.asarray(rollout.object_pos, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        dxy = np.linalg.norm(obj[..., :2] - np.asarray(rollout.target_pos)[:, None, :2], axis=-1)
        z = obj[..., 2]
        grasp = left & right
        return CarryFrames(
            dxy=dxy, z=z, speed=np.linalg.norm(np.asarray(rollout.object_linvel), axis=-1), touch=left | right,
            grasp=grasp, lifted=grasp & (z - z[:, :1] > lift_height),
            over=grasp & (z - rest_z > hover_height) & (dxy < task.target_radius))


def pick_place_outcome(task: SceneTask, rollout: Rollout,
                       tolerances: PickPlaceTolerances = DEFAULT_TOLERANCES) -> Outcome:
    """Scores B pick-and-place rollouts.

    Args:
        task: The scene (object size, target geometry, contact pair names).
        rollout: B recorded episodes of T frames.
        tolerances: Predicate thresholds.

    Returns:
        Outcome with every stage of `STAGES`, progress in [0, 100] and success. Diverged or
        overflowed episodes (rollout.diverged, rollout.overflow) score 0 and fail.
    """
    tol = tolerances
    h = task.object_half_size
    rest_z = task.target_top_z + h
    f = carry_frames(task, rollout, rest_z, tol.lift_height, tol.hover_height)
    dxy, touch, speed = f.dxy, f.touch, f.speed
    with np.errstate(invalid="ignore"):
        on_target = (np.abs(f.z - rest_z) < tol.z_tol) & (dxy < task.target_radius)
        centered = on_target & (dxy < tol.center_tol)

    conds = {"touched": touch, "grasped": f.grasp, "lifted": f.lifted, "over_target": f.over, "placed": on_target,
             "centered": centered}
    ok = valid_episodes(rollout)
    stages, first, progress = score_stages({name: conds[name] for name in STAGES}, STAGE_CREDIT, ok)

    success_tol = task.target_radius - h if tol.success_tol is None else tol.success_tol
    last = (slice(None), -1)
    with np.errstate(invalid="ignore"):
        success = (on_target[last] & (dxy[last] < success_tol) & (speed[last] < tol.rest_speed) & ~touch[last]
                   & ok)
    return Outcome(stages=stages, progress=progress, success=success, first_frame=first)
