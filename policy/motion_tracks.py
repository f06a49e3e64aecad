"""Motion Tracks baseline (CLS -> UVZ): image-space tracks in the scene view plus ray height.

The global token (+ state) regresses, for every chunk step, the normalized pixel coordinates
(u_n, v_n) = (2 u / W - 1, 2 v / H - 1) of the TCP in the track view, its world height z
normalized over `z_range`, and the normalized 6-D rotation and gripper command (as ACT). Positions
are recovered by lifting: the pixel's ray (`bindgen.camera` conventions: K in pixels with pixel
centers at i + 0.5, world -> camera OpenCV extrinsics) intersected with the plane z = height.
Targets are the ground-truth positions projected into the same camera. L1 (or MSE) loss on all
normalized outputs, padded steps ignored.
"""

from __future__ import annotations

import torch

from policy.act import ACTPolicy
from policy.base import masked_mean, orthonormal_rot6d
from policy.config import MotionTracksConfig
from policy.processing import fp32


@fp32
def project_points(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World points -> pixels, batched torch version of `bindgen.camera.project`.

    Args:
        points: (B, M, 3) [m].
        K: (B, 3, 3) intrinsics [px].
        T: (B, 4, 4) world -> camera extrinsics.

    Returns:
        uv (B, M, 2) [px] and depth (B, M) [m] (depth <= 0: behind the camera; uv then uses |depth|
        clamped away from 0 and is meaningless).
    """
    x_cam = points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    depth = x_cam[..., 2]
    pix = x_cam @ K.transpose(1, 2)
    den = pix[..., 2:3]
    den = torch.where(den.abs() < 1e-9, torch.full_like(den, 1e-9), den)
    return pix[..., :2] / den, depth


@fp32
def lift_uvz(uv: torch.Tensor, z: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Pixels + world heights -> world points: the pixel's ray intersected with the plane z = height.

    Args:
        uv: (B, M, 2) [px].
        z: (B, M) world height [m] of the point on the ray.
        K: (B, 3, 3) intrinsics [px].
        T: (B, 4, 4) world -> camera extrinsics.

    Returns:
        (B, M, 3) [m]. Rays parallel to the plane (|dir_z| < 1e-6) are clamped to that slope.
    """
    T_c2w = torch.linalg.inv(T)  # exact inverse (robust to slightly non-orthonormal rotations)
    ones = torch.ones_like(uv[..., :1])
    d_cam = torch.cat([uv, ones], -1) @ torch.linalg.inv(K).transpose(1, 2)  # (B, M, 3) ray in the camera
    d_world = d_cam @ T_c2w[:, :3, :3].transpose(1, 2)
    center = T_c2w[:, :3, 3]  # (B, 3) camera center in the world
    dz = d_world[..., 2]
    dz = torch.where(dz.abs() < 1e-6, torch.where(dz < 0, -1e-6, 1e-6), dz)
    s = (z - center[:, None, 2]) / dz
    return center[:, None, :] + s[..., None] * d_world


class MotionTracksPolicy(ACTPolicy):
    """Global-token regression of (u, v, z) tracks in one view, lifted to xyz with its camera."""

    name = "motion_tracks"

    config: MotionTracksConfig

    def _track_camera(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        K, T = self.cameras(batch)
        i = self.config.track_index
        return K[:, i], T[:, i]

    def _uvz_norm(self, pos: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        H, W = self.config.image_size
        lo, hi = self.config.z_range
        uv, _ = project_points(pos, *self._track_camera(batch))
        scale = uv.new_tensor([2.0 / W, 2.0 / H])
        zn = 2.0 * (pos[..., 2:3] - lo) / (hi - lo) - 1.0
        return torch.cat([uv * scale - 1.0, zn], -1)

    def _targets(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        action = batch["action"].float()
        rest = self.processor.normalize("action", action[..., 3:], dims=slice(3, 10))
        return torch.cat([self._uvz_norm(action[..., :3], batch), rest], -1)

    def _decode(self, raw: torch.Tensor, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        H, W = self.config.image_size
        lo, hi = self.config.z_range
        uv = (raw[..., :2] + 1.0) * raw.new_tensor([0.5 * W, 0.5 * H])
        z = lo + 0.5 * (raw[..., 2] + 1.0) * (hi - lo)
        pos = lift_uvz(uv, z, *self._track_camera(batch))
        rest = self.processor.unnormalize("action", raw[..., 3:], dims=slice(3, 10))
        return {"pos": pos, "rot6d": orthonormal_rot6d(rest[..., :6]), "gripper": rest[..., 6]}

    def forward(self, batch):
        loss, logs = super().forward(batch)
        with torch.no_grad():
            _, depth = project_points(batch["action"][..., :3].float(), *self._track_camera(batch))
            logs["behind_camera"] = masked_mean((depth <= 0).float(), ~batch["action_is_pad"])
        return loss, logs


__all__ = ["MotionTracksPolicy", "lift_uvz", "project_points"]
