"""Warp functions shared by the BIND kernels: projection and the grid_sample bilinear stencil.

Every kernel that projects a world point into a feature map goes through `map_coords` and `bilinear_weights`, so the
forward, the backward and the fused kernels agree bit for bit on where a point samples. The arithmetic mirrors
`torch.nn.functional.grid_sample(align_corners=False)` applied to the grid ``2 u / W - 1`` (clamped to [-4, 4]),
which is what the torch reference in `policy.bind_ops.reference` computes.
"""

from __future__ import annotations

import warp as wp

from policy.bind_ops import constants

MIN_DEPTH = wp.constant(constants.MIN_DEPTH)  # [m] smallest depth that counts as in front of a camera
PARALLEL_EPS = wp.constant(constants.PARALLEL_EPS)  # |dir_z| <= PARALLEL_EPS |dir|: ray parallel to the height planes
GRID_CLAMP = wp.constant(4.0)  # normalized grid coordinates are clamped to [-GRID_CLAMP, GRID_CLAMP]


@wp.func
def load_mat33(a: wp.array4d(dtype=float), b: int, n: int) -> wp.mat33:
    return wp.mat33(
        a[b, n, 0, 0], a[b, n, 0, 1], a[b, n, 0, 2],
        a[b, n, 1, 0], a[b, n, 1, 1], a[b, n, 1, 2],
        a[b, n, 2, 0], a[b, n, 2, 1], a[b, n, 2, 2],
    )  # fmt: skip


@wp.func
def load_rt(a: wp.array4d(dtype=float), b: int, n: int) -> wp.mat44:
    return wp.mat44(
        a[b, n, 0, 0], a[b, n, 0, 1], a[b, n, 0, 2], a[b, n, 0, 3],
        a[b, n, 1, 0], a[b, n, 1, 1], a[b, n, 1, 2], a[b, n, 1, 3],
        a[b, n, 2, 0], a[b, n, 2, 1], a[b, n, 2, 2], a[b, n, 2, 3],
        0.0, 0.0, 0.0, 1.0,
    )  # fmt: skip


@wp.func
def map_coords(K: wp.mat33, T: wp.mat44, p: wp.vec3, img_w: float, img_h: float, map_w: int, map_h: int) -> wp.vec4:
    """Projects world point `p` [m] into a feature map.

    Returns:
        (ix, iy, front, inside): continuous feature-map pixel coordinates (grid_sample's unnormalized source
        index), front = 1 if depth > MIN_DEPTH, inside = 1 if front and 0 <= u < W, 0 <= v < H (image pixels).
    """
    xc = T[0, 0] * p[0] + T[0, 1] * p[1] + T[0, 2] * p[2] + T[0, 3]
    yc = T[1, 0] * p[0] + T[1, 1] * p[1] + T[1, 2] * p[2] + T[1, 3]
    zc = T[2, 0] * p[0] + T[2, 1] * p[1] + T[2, 2] * p[2] + T[2, 3]
    pu = K[0, 0] * xc + K[0, 1] * yc + K[0, 2] * zc
    pv = K[1, 0] * xc + K[1, 1] * yc + K[1, 2] * zc
    pw = K[2, 0] * xc + K[2, 1] * yc + K[2, 2] * zc
    u = -2.0 * img_w
    v = -2.0 * img_h
    front = float(0.0)  # noqa: UP018 (Warp: dynamic variables)
    inside = float(0.0)  # noqa: UP018
    if zc > MIN_DEPTH:
        front = 1.0
        u = pu / pw
        v = pv / pw
        if u >= 0.0 and u < img_w and v >= 0.0 and v < img_h:
            inside = 1.0
    gx = wp.clamp(2.0 * u / img_w - 1.0, -GRID_CLAMP, GRID_CLAMP)
    gy = wp.clamp(2.0 * v / img_h - 1.0, -GRID_CLAMP, GRID_CLAMP)
    ix = ((gx + 1.0) * float(map_w) - 1.0) * 0.5
    iy = ((gy + 1.0) * float(map_h) - 1.0) * 0.5
    return wp.vec4(ix, iy, front, inside)


@wp.func
def bilinear_weights(ix: float, iy: float) -> wp.vec4:
    """grid_sample's weights (nw, ne, sw, se) of corners (x0, y0), (x0+1, y0), (x0, y0+1), (x0+1, y0+1)."""
    x0 = wp.floor(ix)
    y0 = wp.floor(iy)
    x1 = x0 + 1.0
    y1 = y0 + 1.0
    return wp.vec4((x1 - ix) * (y1 - iy), (ix - x0) * (y1 - iy), (x1 - ix) * (iy - y0), (ix - x0) * (iy - y0))


@wp.func
def corner_inside(x: int, y: int, map_w: int, map_h: int) -> bool:
    return x >= 0 and x < map_w and y >= 0 and y < map_h
