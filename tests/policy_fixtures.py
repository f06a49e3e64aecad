"""Synthetic but geometrically consistent batches for the policy tests (cameras from bindgen.camera).

The scene camera is the cube scene's nominal rig (azimuth 0, 45 deg up, 1 m from (0.42, 0, 0.05),
fovy 45); the wrist camera has the cube scene's wrist mount orientation at the home pose, placed
(0.05, 0, 0.06) m from the TCP, fovy 75.
"""

from __future__ import annotations

import numpy as np
import torch

from bindgen.camera import extrinsics_from_mujoco, intrinsics_from_fovy, look_at_quat, project
from bindgen.rotation import mat_to_rot6d, quat_to_mat

# MuJoCo xmat of the cube scene's wrist camera at the home pose (columns = camera axes).
_A, _B = 2 / np.sqrt(5), 1 / np.sqrt(5)
WRIST_XMAT = np.array([[0.0, -_A, _B], [1.0, 0.0, 0.0], [0.0, _B, _A]])
WRIST_OFFSET = np.array([0.05, 0.0, 0.06])
HOME_R = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
LOOK_AT = np.array([0.42, 0.0, 0.05])


def scene_camera(H: int, W: int, azimuth_deg=0.0, elevation_deg=45.0, distance=1.0, fovy=45.0):
    """(K (3, 3), T (4, 4)) of a look-at scene camera."""
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    eye = LOOK_AT + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return intrinsics_from_fovy(fovy, W, H), extrinsics_from_mujoco(eye, quat_to_mat(look_at_quat(eye, LOOK_AT)))


def wrist_camera(tcp: np.ndarray, H: int, W: int):
    """(K, T) of the wrist camera for a TCP at `tcp` in the home orientation."""
    return intrinsics_from_fovy(75.0, W, H), extrinsics_from_mujoco(np.asarray(tcp) + WRIST_OFFSET, WRIST_XMAT)


def yaw_rot6d(yaw: np.ndarray) -> np.ndarray:
    """6-D rotation of the home (top-down) orientation turned by `yaw` [rad] about world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.zeros(np.shape(yaw) + (3, 3))
    Rz[..., 0, 0], Rz[..., 0, 1], Rz[..., 1, 0], Rz[..., 1, 1], Rz[..., 2, 2] = c, -s, s, c, 1.0
    return mat_to_rot6d(Rz @ HOME_R)


def blob_image(H: int, W: int, uvs: list[np.ndarray], colors: list[tuple[int, int, int]], sigma: float = 1.2):
    """A dark-gray uint8 image with one Gaussian blob of each color at each pixel position [px]."""
    img = np.full((H, W, 3), 40.0)
    jj, ii = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    for uv, col in zip(uvs, colors, strict=True):
        g = np.exp(-((ii - uv[0]) ** 2 + (jj - uv[1]) ** 2) / (2 * sigma**2))
        img = img * (1 - g[..., None]) + g[..., None] * np.asarray(col, dtype=np.float64)
    return np.clip(img, 0, 255).astype(np.uint8)


COLORS = [(255, 40, 40), (40, 255, 40), (40, 40, 255), (255, 255, 40), (255, 40, 255), (40, 255, 255)]


def make_batch(B: int, T: int, H: int = 32, W: int = 32, seed: int = 0, pad_last: bool = True,
               gripper_values=(0.0, 0.08)) -> dict[str, torch.Tensor]:
    """B samples whose chunk positions are marked in both views by one colored blob per step.

    Positions are random in the workspace (x in [0.38, 0.52], y in [-0.1, 0.1], z in [0.04, 0.22]),
    the wrist camera follows a TCP 8 cm above the first target, rotations are yaw-only top-down,
    grippers alternate between the two commands. The last step of sample 0 is padding when
    `pad_last`.
    """
    rng = np.random.default_rng(seed)
    pos = np.stack([rng.uniform(0.38, 0.52, (B, T)), rng.uniform(-0.1, 0.1, (B, T)), rng.uniform(0.04, 0.22, (B, T))],
                   -1)
    tcp = pos[:, 0] + np.array([0.0, 0.0, 0.08])
    Ks, Ts = scene_camera(H, W)
    K = np.zeros((B, 2, 3, 3))
    Tw = np.zeros((B, 2, 4, 4))
    images = np.zeros((B, 2, H, W, 3), dtype=np.uint8)
    for b in range(B):
        Kw, Tww = wrist_camera(tcp[b], H, W)
        K[b], Tw[b] = np.stack([Ks, Kw]), np.stack([Ts, Tww])
        for n in range(2):
            uv, _ = project(pos[b], K[b, n], Tw[b, n])
            images[b, n] = blob_image(H, W, list(uv), COLORS[:T])
    yaw = rng.uniform(-np.pi / 4, np.pi / 4, (B, T))
    grip = np.where(rng.random((B, T)) < 0.5, gripper_values[0], gripper_values[1])
    action = np.concatenate([pos, yaw_rot6d(yaw), grip[..., None]], -1)
    state = np.concatenate([tcp, yaw_rot6d(yaw[:, 0]), rng.uniform(0.0, 0.08, (B, 1))], -1)
    pad = np.zeros((B, T), dtype=bool)
    if pad_last and T > 1:
        pad[0, -1] = True
        action[0, -1] = action[0, -2]
    f = dict(dtype=torch.float32)
    return {
        "images": torch.from_numpy(images),
        "intrinsics": torch.tensor(K, **f),
        "extrinsics": torch.tensor(Tw, **f),
        "state": torch.tensor(state, **f),
        "action": torch.tensor(action, **f),
        "action_is_pad": torch.from_numpy(pad),
    }


def obs_of(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}
