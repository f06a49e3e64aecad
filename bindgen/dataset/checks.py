"""The shape and value checks of a batch handed to `DatasetWriter.add`: one ShapeError naming the field, the
shape it must have and the one it has."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from bindgen.dataset.frames import FrameBuffer
from bindgen.errors import ShapeError
from bindgen.types import EpisodeParams, Outcome, Rollout, SceneTask


def check_batch(task: SceneTask, r: Rollout, params: EpisodeParams, outcome: Outcome,
                frames: FrameBuffer | None = None) -> tuple[int, Mapping[str, np.ndarray], dict[str, tuple[int, int]]]:
    """Checks B episodes of T frames against the task (cameras, arm joints) and each other.

    Returns:
        (B, the images by camera (the rollout's, or `frames`' shared buffers), (H, W) of each camera's images).
    """
    b = len(r)
    if r.tcp_pos.ndim != 3:
        raise ShapeError(f"rollout.tcp_pos must be (B, T, 3), got {r.tcp_pos.shape}")
    t = r.tcp_pos.shape[1]
    cams = task.cameras.names
    n_arm = len(task.arm_joints)
    expect = {"tcp_pos": (b, t, 3), "tcp_quat": (b, t, 4), "gripper": (b, t), "qpos": (b, t, n_arm),
              "object_pos": (b, t, 3), "object_quat": (b, t, 4), "action": (b, t, 10),
              "intrinsics": (b, t, len(cams), 3, 3), "extrinsics": (b, t, len(cams), 4, 4)}
    for name, shape in expect.items():
        got = np.shape(getattr(r, name))
        if got != shape:
            raise ShapeError(f"rollout.{name} must have shape {shape} (B, T = {b}, {t}; cameras {list(cams)}; "
                             f"{n_arm} arm joints), got {got}")
        if not np.all(np.isfinite(getattr(r, name))):
            raise ShapeError(f"rollout.{name} has NaN or Inf values")
    if len(params) != b:
        raise ShapeError(f"params has {len(params)} episodes, rollout has {b}")
    if np.shape(outcome.progress) != (b,) or np.shape(outcome.success) != (b,):
        raise ShapeError(f"outcome.progress and outcome.success must be ({b},), got "
                         f"{np.shape(outcome.progress)} and {np.shape(outcome.success)}")
    if t < 1 and b > 0:
        raise ShapeError("episodes must have at least one frame")
    given = r.images if frames is None else frames.images
    extra = sorted(set(given) - set(cams))
    if extra:
        raise ShapeError(f"images of unknown cameras {extra}; the task's cameras are {list(cams)}")
    if r.image_hist and (set(r.image_hist) != set(given) or
                         any(np.shape(h) != (b, 3, 256) for h in r.image_hist.values())):
        raise ShapeError(f"image_hist must hold ({b}, 3, 256) counts for each camera with images "
                         f"{sorted(given)}, got { {k: np.shape(h) for k, h in r.image_hist.items()} }")
    image_hw = {}
    for cam in cams:
        if cam not in given:
            continue
        img = given[cam]
        lead = (b, t) if frames is None else (frames.capacity, t)
        if img.dtype != np.uint8 or img.ndim != 5 or img.shape[:2] != lead or img.shape[-1] != 3:
            raise ShapeError(f"images[{cam!r}] must be uint8 ({lead[0]}, {t}, H, W, 3), got {img.dtype} "
                             f"{img.shape}")
        image_hw[cam] = img.shape[2:4]
    return b, given, image_hw
