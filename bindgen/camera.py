"""Camera conventions shared by the generator, the kernels and the policy.

Conventions (everything downstream relies on these; tests/test_render_projection.py checks them
against rendered images):

* World frame = robot base frame. The robot base sits at the world origin, so BIND's
  "robot-to-camera" extrinsics are the world-to-camera extrinsics recorded here.
* Camera frame is OpenCV's: +X right, +Y down, +Z forward (along the optical axis).
  MuJoCo cameras look down their local -Z with +Y up; the conversion is `diag(1, -1, -1)`.
* Extrinsics `T` (4, 4) map world points to camera points: `x_cam = T @ [x_world, 1]`.
* Intrinsics `K` (3, 3) map camera points to pixels: `[u, v, 1] ~ K @ x_cam`, in pixels of the
  rendered image (width W, height H). Pixel (i, j) (column i, row j) covers [i, i+1) x [j, j+1),
  so its center is at (i + 0.5, j + 0.5); row 0 is the top of the image. This is the convention
  of `torch.nn.functional.grid_sample(align_corners=False)` with `x_n = 2 u / W - 1`,
  `y_n = 2 v / H - 1`, and of mujoco-warp's ray generation.
* A feature map of size (h, w) computed from an image of size (H, W) covers the same area: its
  pixel coordinates are `u * w / W`, `v * h / H`.
"""

from __future__ import annotations

import numpy as np

# MuJoCo camera axes (x right, y up, z backward) -> OpenCV camera axes (x right, y down, z forward).
MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def intrinsics_from_fovy(fovy_deg: np.ndarray | float, width: int, height: int) -> np.ndarray:
    """Pinhole intrinsics of a MuJoCo perspective camera given its vertical field of view.

    Args:
        fovy_deg: Vertical field of view [deg], any shape S.
        width: Image width [px].
        height: Image height [px].

    Returns:
        K of shape S + (3, 3) [px], square pixels, principal point at the image center.
    """
    fovy = np.asarray(fovy_deg, dtype=np.float64)
    f = 0.5 * height / np.tan(0.5 * np.deg2rad(fovy))
    K = np.zeros(fovy.shape + (3, 3))
    K[..., 0, 0] = f
    K[..., 1, 1] = f
    K[..., 0, 2] = 0.5 * width
    K[..., 1, 2] = 0.5 * height
    K[..., 2, 2] = 1.0
    return K


def extrinsics_from_mujoco(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """World-to-camera (OpenCV) extrinsics from MuJoCo's camera pose.

    Args:
        cam_xpos: Camera position in the world, shape S + (3,) [m].
        cam_xmat: Camera orientation (columns = camera axes in world), shape S + (3, 3) or S + (9,).

    Returns:
        T of shape S + (4, 4).
    """
    pos = np.asarray(cam_xpos, dtype=np.float64)
    rot = np.asarray(cam_xmat, dtype=np.float64).reshape(pos.shape[:-1] + (3, 3))
    r_cw = MJ_TO_CV @ np.swapaxes(rot, -1, -2)  # world -> camera rotation
    T = np.zeros(pos.shape[:-1] + (4, 4))
    T[..., :3, :3] = r_cw
    T[..., :3, 3] = -np.einsum("...ij,...j->...i", r_cw, pos)
    T[..., 3, 3] = 1.0
    return T


def project(points: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projects world points into a camera.

    Args:
        points: World points, shape S + (3,) [m].
        K: Intrinsics, broadcastable to S + (3, 3) [px].
        T: World-to-camera extrinsics, broadcastable to S + (4, 4).

    Returns:
        (uv, depth): pixel coordinates S + (2,) [px] and depth along +Z S [m]
        (negative behind the camera).
    """
    p = np.asarray(points, dtype=np.float64)
    x_cam = np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]
    depth = x_cam[..., 2]
    pix = np.einsum("...ij,...j->...i", K, x_cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = pix[..., :2] / pix[..., 2:3]
    return uv, depth


def look_at_quat(eye: np.ndarray, target: np.ndarray, roll_deg: np.ndarray | float = 0.0) -> np.ndarray:
    """MuJoCo camera orientation (quaternion wxyz) looking from `eye` at `target`.

    The camera's -Z points at the target and +Y is as close to world +Z as possible, then the
    image is rolled by `roll_deg` about the optical axis (positive = counter-clockwise in the image).

    Args:
        eye: Camera positions, shape S + (3,) [m].
        target: Look-at points, broadcastable to S + (3,) [m].
        roll_deg: Roll about the optical axis [deg], broadcastable to S.

    Returns:
        Quaternions wxyz, shape S + (4,).
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.broadcast_to(np.asarray(target, dtype=np.float64), eye.shape)
    back = eye - target
    back = back / np.linalg.norm(back, axis=-1, keepdims=True)  # camera +Z (backward)
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), back.shape).copy()
    # Straight-down views: use world +X as the up hint.
    degenerate = np.abs(np.einsum("...i,...i->...", back, up)) > 0.999
    up[degenerate] = np.array([1.0, 0.0, 0.0])
    right = np.cross(up, back)
    right = right / np.linalg.norm(right, axis=-1, keepdims=True)  # camera +X
    cam_up = np.cross(back, right)  # camera +Y
    roll = np.deg2rad(np.broadcast_to(np.asarray(roll_deg, dtype=np.float64), back.shape[:-1]))
    c, s = np.cos(roll)[..., None], np.sin(roll)[..., None]
    right, cam_up = c * right + s * cam_up, -s * right + c * cam_up
    mat = np.stack([right, cam_up, back], axis=-1)  # columns are the camera axes
    from bindgen.rotation import mat_to_quat

    return mat_to_quat(mat)
