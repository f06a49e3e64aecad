"""Nearest candidate to each target, without materializing (B, T, V, 3).

Two launches: (1) one thread per (b, chunk of CHUNK candidates, t), t fastest so the threads of a target group
share the candidate loads, keeps the chunk's best squared distance and index; (2) one thread per (b, t) scans the
chunks in ascending order. Strict `<` in both keeps the lowest index among exact ties, matching `torch.argmin`.
Run-to-run deterministic (no atomics).
"""

from __future__ import annotations

import warp as wp

CHUNK = 256


wp.set_module_options({"enable_backward": False})  # hand-written backward; halves compile time


@wp.kernel
def nearest_chunk_kernel(
    # In:
    points_in: wp.array3d(dtype=float),
    targets_in: wp.array3d(dtype=float),
    valid_in: wp.array2d(dtype=wp.bool),
    use_valid: int,
    # Out:
    best_d_out: wp.array3d(dtype=float),
    best_i_out: wp.array3d(dtype=wp.int32),
):
    b, k, t = wp.tid()
    n_points = points_in.shape[1]
    tx = targets_in[b, t, 0]
    ty = targets_in[b, t, 1]
    tz = targets_in[b, t, 2]
    best = float(wp.inf)
    best_i = int(-1)  # noqa: UP018 (Warp: dynamic variable)
    for v in range(k * CHUNK, wp.min((k + 1) * CHUNK, n_points)):
        ok = True
        if use_valid != 0:
            ok = valid_in[b, v]
        if ok:
            dx = points_in[b, v, 0] - tx
            dy = points_in[b, v, 1] - ty
            dz = points_in[b, v, 2] - tz
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < best or best_i < 0:
                best = d2
                best_i = v
    best_d_out[b, t, k] = best
    best_i_out[b, t, k] = best_i


@wp.kernel
def nearest_reduce_kernel(
    # In:
    best_d_in: wp.array3d(dtype=float),
    best_i_in: wp.array3d(dtype=wp.int32),
    # Out:
    index_out: wp.array2d(dtype=wp.int64),
):
    b, t = wp.tid()
    best = float(wp.inf)
    best_i = int(-1)  # noqa: UP018
    for k in range(best_d_in.shape[2]):
        i = best_i_in[b, t, k]
        if i >= 0:
            d = best_d_in[b, t, k]
            if d < best or best_i < 0:
                best = d
                best_i = i
    index_out[b, t] = wp.int64(best_i)


def n_chunks(n_points: int) -> int:
    return (n_points + CHUNK - 1) // CHUNK


def nearest_candidate(
    points: wp.array3d,
    targets: wp.array3d,
    valid: wp.array2d,
    use_valid: bool,
    best_d: wp.array3d,
    best_i: wp.array3d,
    index: wp.array2d,
) -> None:
    """index (B, T) int64 of the nearest point (valid ones only if `use_valid`; else `valid` is not read).

    Scratch best_d, best_i: (B, T, n_chunks(V)).
    """
    B, V = points.shape[0], points.shape[1]
    T = targets.shape[1]
    wp.launch(
        nearest_chunk_kernel,
        dim=(B, n_chunks(V), T),
        inputs=[points, targets, valid, int(use_valid)],
        outputs=[best_d, best_i],
        device=points.device,
    )
    wp.launch(nearest_reduce_kernel, dim=(B, T), inputs=[best_d, best_i], outputs=[index], device=points.device)
