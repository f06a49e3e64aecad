"""Candidate volume: unproject each view's P x P pixel grid to D world-height planes.

Candidate index v = ((n * D + d) * P + j) * P + i (view-major, then height, row, column), one thread each.
Run-to-run deterministic (no atomics, each output written by one thread).
"""

from __future__ import annotations

import warp as wp

from policy.bind_ops.kernels.geometry import MIN_DEPTH, PARALLEL_EPS, load_mat33, load_rt

wp.set_module_options({"enable_backward": False})  # hand-written backward; halves compile time


@wp.kernel
def candidate_volume_kernel(
    # In:
    K_in: wp.array4d(dtype=float),
    T_w2c_in: wp.array4d(dtype=float),
    n_views: int,
    grid: int,
    n_heights: int,
    cell_w: float,
    cell_h: float,
    z_lo: float,
    z_hi: float,
    cam_margin: float,
    # Out:
    points_out: wp.array3d(dtype=float),
    z_out: wp.array2d(dtype=float),
    valid_out: wp.array2d(dtype=wp.bool),
):
    b, v = wp.tid()
    i = v % grid
    j = (v // grid) % grid
    d = (v // (grid * grid)) % n_heights
    n = v // (grid * grid * n_heights)

    K = load_mat33(K_in, b, n)
    T = load_rt(T_w2c_in, b, n)
    R = wp.mat33(T[0, 0], T[0, 1], T[0, 2], T[1, 0], T[1, 1], T[1, 2], T[2, 0], T[2, 1], T[2, 2])
    R_inv = wp.inverse(R)
    K_inv = wp.inverse(K)
    center = -(R_inv * wp.vec3(T[0, 3], T[1, 3], T[2, 3]))
    pix = wp.vec3((float(i) + 0.5) * cell_w, (float(j) + 0.5) * cell_h, 1.0)
    d_cam = K_inv * pix
    ray = R_inv * d_cam

    z_top = wp.min(center[2] - cam_margin, z_hi)
    span = wp.max(z_top - z_lo, 0.0)
    frac = (float(d) + 0.5) / float(n_heights)
    z = z_lo + frac * span

    valid = False
    lam = float(0.0)  # noqa: UP018 (Warp: dynamic variable)
    if wp.abs(ray[2]) > PARALLEL_EPS * wp.length(ray):
        lam = (z - center[2]) / ray[2]
        if lam * d_cam[2] > MIN_DEPTH:
            valid = True
    if not valid:
        lam = 0.0
    points_out[b, v, 0] = center[0] + lam * ray[0]
    points_out[b, v, 1] = center[1] + lam * ray[1]
    if valid:
        points_out[b, v, 2] = center[2] + lam * ray[2]
    else:
        points_out[b, v, 2] = z
    z_out[b, v] = z
    valid_out[b, v] = valid


def candidate_volume(
    K: wp.array4d,
    T_w2c: wp.array4d,
    image_size: tuple[int, int],
    grid: int,
    n_heights: int,
    z_lo: float,
    z_hi: float,
    cam_margin: float,
    points: wp.array3d,
    z: wp.array2d,
    valid: wp.array2d,
) -> None:
    """Fills points (B, V, 3) [m], z (B, V) [m], valid (B, V) for V = N * D * P * P (see policy.bind_ops.functional)."""
    B, N = K.shape[0], K.shape[1]
    H, W = image_size
    V = N * n_heights * grid * grid
    wp.launch(
        candidate_volume_kernel,
        dim=(B, V),
        inputs=[K, T_w2c, N, grid, n_heights, W / grid, H / grid, z_lo, z_hi, cam_margin],
        outputs=[points, z, valid],
        device=K.device,
    )
