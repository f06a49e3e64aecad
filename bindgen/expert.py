"""Scripted pick-and-place expert in end-effector space.

The expert is a fixed sequence of phases (`PHASES`) between waypoints of the tool center point
(TCP), each a minimum-jerk interpolation whose duration is the nominal one times the episode's
`speed`. It is generic over any `SceneTask` with a free cubic object and a target: it reads only
the task's fields and the episode params, and its output is an `EEFPlan` of task.episode_ticks
rows, one target per control tick. Joint commands come from an `bindgen.ik.IKSolver`.

Orientation: a top-down grasp. The TCP orientation is the home orientation rotated about world +Z
by the object's yaw folded to the nearest face, in [-pi/4, pi/4], so the wrist never turns more
than 45 degrees from home. For a scene whose target is rotated (`SceneTask.target_yaw`), the
transport turns the TCP by the target's yaw relative to the grasp yaw, folded to [-pi/4, pi/4), so
the grasped cube (whose faces the fingers hold) ends aligned with the target's faces modulo a quarter
turn, after the smallest turn (the wrist then ends within 90 degrees of home).
"""

from __future__ import annotations

import functools

import numpy as np

from bindgen.errors import ConfigError, ShapeError
from bindgen.rotation import mat_to_rot6d, quat_mul, quat_to_mat, yaw_quat
from bindgen.types import EEFPlan, EpisodeParams, SceneTask

PHASES = ("approach", "descend", "close", "lift", "transport", "lower", "release", "retreat", "hold")
"""Expert phases in order; `EEFPlan.phase` holds indices into this tuple."""

NOMINAL_DURATION = {
    "approach": 1.2,
    "descend": 0.8,
    "close": 0.5,
    "lift": 0.8,
    "transport": 1.2,
    "lower": 0.8,
    "release": 0.4,
    "retreat": 0.6,
}
"""Duration of each moving phase at speed 1 [s]; `hold` fills the rest of the episode."""

GRASP_DZ = 0.0
"""Height of the grasp TCP above the object center [m]."""

PLACE_CLEARANCE = 0.003
"""Gap between the object's bottom and the target's top when the gripper opens [m]."""


def fold_yaw(yaw: np.ndarray) -> np.ndarray:
    """Folds a cube's yaw to the nearest face: yaw modulo pi/2, in [-pi/4, pi/4) [rad]."""
    q = 0.5 * np.pi
    return np.mod(np.asarray(yaw, dtype=np.float64) + 0.5 * q, q) - 0.5 * q


@functools.lru_cache(maxsize=8)
def _home_tcp_cached(mjcf: str, tcp_site: str, arm_joints: tuple[str, ...], home_qpos: tuple[float, ...]):
    import mujoco

    model = mujoco.MjModel.from_xml_path(mjcf)
    data = mujoco.MjData(model)
    for name, q in zip(arm_joints, home_qpos, strict=True):
        data.qpos[model.jnt_qposadr[model.joint(name).id]] = q
    mujoco.mj_kinematics(model, data)
    site = data.site(tcp_site)
    from bindgen.rotation import mat_to_quat

    return site.xpos.copy(), mat_to_quat(site.xmat.reshape(3, 3))


def home_tcp(task: SceneTask) -> tuple[np.ndarray, np.ndarray]:
    """TCP pose at the task's home configuration: (position (3,) [m], quaternion wxyz (4,))."""
    pos, quat = _home_tcp_cached(str(task.mjcf), task.tcp_site, tuple(task.arm_joints), tuple(task.home_qpos))
    return pos.copy(), quat.copy()


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 on tau in [0, 1]."""
    t = np.clip(tau, 0.0, 1.0)
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


def _check_params(task: SceneTask, params: EpisodeParams) -> int:
    B = len(params)
    shapes = {
        "object_pos": (B, 3), "object_yaw": (B,), "target_pos": (B, 3), "approach_height": (B,), "speed": (B,),
        "target_yaw": (B,),
    }
    for name, shape in shapes.items():
        got = np.shape(getattr(params, name))
        if got != shape:
            raise ShapeError(f"EpisodeParams.{name} must have shape {shape}, got {got}")
    total = sum(NOMINAL_DURATION.values())
    episode = task.episode_ticks * task.control_dt
    too_slow = params.speed * total > episode
    if too_slow.any():
        raise ConfigError(
            f"expert phases at speed {params.speed[too_slow].max():.3f} take "
            f"{params.speed[too_slow].max() * total:.2f} s > the episode's {episode:.2f} s; "
            f"speed must be <= {episode / total:.3f}"
        )
    return B


def pick_place_expert(task: SceneTask, params: EpisodeParams) -> EEFPlan:
    """Plans the scripted pick-and-place demonstration of B episodes.

    Waypoints (TCP): home -> above the object (approach_height) -> grasp (object center +
    GRASP_DZ) -> close -> lift back above -> above the target -> place (object bottom
    PLACE_CLEARANCE above the target top) -> open -> retreat approach_height up -> hold. The TCP yaw
    is the object's folded yaw from the approach on; with `task.target_yaw` set, the transport turns it
    by the folded difference to the target's yaw, kept to the end.

    Args:
        task: The scene.
        params: B episodes (object pose, target position and yaw, approach height, speed are used).

    Returns:
        EEFPlan with N = task.episode_ticks rows; tick i targets time (i + 1) * control_dt [s].
    """
    B = _check_params(task, params)
    N = task.episode_ticks
    P = len(PHASES)
    h = task.object_half_size
    home_pos, home_quat = home_tcp(task)

    up = np.zeros((B, 3))
    up[:, 2] = params.approach_height
    grasp = params.object_pos + np.array([0.0, 0.0, GRASP_DZ])
    place = params.target_pos.copy()
    place[:, 2] = task.target_top_z + h + PLACE_CLEARANCE + GRASP_DZ
    home = np.broadcast_to(home_pos, (B, 3))
    # Waypoint k is where phase k ends (phase k starts at waypoint k - 1, phase 0 at home).
    ends = np.stack(
        [grasp + up, grasp, grasp, grasp + up, place + up, place, place, place + up, place + up], axis=1
    )  # (B, P, 3)
    starts = np.concatenate([home[:, None], ends[:, :-1]], axis=1)

    g_open, g_closed = task.gripper_open, task.gripper_closed
    g_end = np.array([g_open, g_open, g_closed, g_closed, g_closed, g_closed, g_open, g_open, g_open])
    g_start = np.concatenate([[g_open], g_end[:-1]])
    yaw = fold_yaw(params.object_yaw)
    yaw_end = np.repeat(yaw[:, None], P, axis=1)
    if task.target_yaw is not None:  # align with the target from the end of the transport on
        yaw_end[:, PHASES.index("transport"):] = (yaw + fold_yaw(params.target_yaw - yaw))[:, None]
    yaw_start = np.concatenate([np.zeros((B, 1)), yaw_end[:, :-1]], axis=1)

    dur = np.array([NOMINAL_DURATION[p] for p in PHASES[:-1]])[None, :] * params.speed[:, None]  # (B, P-1)
    t_end = np.cumsum(dur, axis=1)
    t_start = np.concatenate([np.zeros((B, 1)), t_end], axis=1)  # (B, P): start of each phase, hold last
    t = (np.arange(N) + 1.0) * task.control_dt  # (N,)
    phase = (t[None, :, None] >= t_end[:, None, :]).sum(-1)  # (B, N) in [0, P-1]
    t0 = np.take_along_axis(t_start, phase, 1)
    d = np.take_along_axis(np.concatenate([dur, np.ones((B, 1))], 1), phase, 1)
    s = np.where(phase == P - 1, 1.0, min_jerk((t[None, :] - t0) / d))  # (B, N)

    rows = np.arange(B)[:, None]
    p0, p1 = starts[rows, phase], ends[rows, phase]  # (B, N, 3)
    pos = p0 + s[..., None] * (p1 - p0)
    gripper = g_start[phase] + s * (g_end[phase] - g_start[phase])
    y0, y1 = yaw_start[rows, phase], yaw_end[rows, phase]
    quat = quat_mul(yaw_quat(y0 + s * (y1 - y0)), home_quat)
    return EEFPlan(pos=pos, quat=quat, gripper=gripper, phase=phase.astype(np.int8))


def plan_action(plan: EEFPlan, record_every: int, n_frames: int, dtype=np.float32) -> np.ndarray:
    """Per-frame commanded action (B, T, 10): TCP pos [m], rot6d, gripper command at ticks f * record_every.

    This is the `action` of every recorded frame (datasets, rollouts, the scripted reference policy).
    """
    ticks = np.arange(n_frames) * record_every
    rot6d = mat_to_rot6d(quat_to_mat(plan.quat[:, ticks]))
    return np.concatenate([plan.pos[:, ticks], rot6d, plan.gripper[:, ticks, None]], -1).astype(dtype)
