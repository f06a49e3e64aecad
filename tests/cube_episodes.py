"""Test helper: seeded EpisodeParams for a pick-place SceneTask, independent of bindgen.randomize.

object_pos uniform in task.object_region at z = half size, object_yaw uniform in [-pi, pi),
target_pos uniform in task.target_region, approach_height U(0.08, 0.14) [m], speed U(0.9, 1.15),
the scene camera at the task's nominal rig.
"""

from __future__ import annotations

import numpy as np

from bindgen.camera import look_at_quat
from bindgen.types import EpisodeParams, SceneTask


def nominal_camera(task: SceneTask) -> tuple[np.ndarray, np.ndarray, float]:
    """Scene camera (pos (3,), quat (4,), fovy [deg]) of the nominal rig: pos = look_at + distance *
    (cos el cos az, cos el sin az, sin el)."""
    rig = task.cameras
    az, el = np.deg2rad(rig.azimuth_deg), np.deg2rad(rig.elevation_deg)
    look_at = np.asarray(rig.look_at, dtype=np.float64)
    pos = look_at + rig.distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return pos, look_at_quat(pos, look_at), rig.fovy_deg


def sample_params(task: SceneTask, n: int, seed: int = 0) -> EpisodeParams:
    rng = np.random.default_rng(seed)
    r, t = task.object_region, task.target_region
    obj = np.stack([rng.uniform(*r.x, n), rng.uniform(*r.y, n), np.full(n, task.object_half_size)], -1)
    tgt = np.stack([rng.uniform(*t.x, n), rng.uniform(*t.y, n), np.zeros(n)], -1)
    pos, quat, fovy = nominal_camera(task)
    return EpisodeParams(
        seed=seed, index=np.arange(n), object_pos=obj, object_yaw=rng.uniform(-np.pi, np.pi, n), target_pos=tgt,
        cam_pos=np.tile(pos, (n, 1)), cam_quat=np.tile(quat, (n, 1)), cam_fovy=np.full(n, fovy),
        approach_height=rng.uniform(0.08, 0.14, n), speed=rng.uniform(0.9, 1.15, n),
    )
