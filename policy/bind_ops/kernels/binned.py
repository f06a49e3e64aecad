"""The deterministic backward of the projection + bilinear gathering (`gather.py` has the forward and the
atomic backwards): keys = bilinear cell (b, n, y0 + 1, x0 + 1) of every (b, v, n); a stable radix sort groups the
samples by cell in ascending (b, v, n) order; one thread per (cell, c) sums its cell's samples into four corner
partials in that fixed order; one thread per (b, n, c, y, x) adds the four partials of the cells touching its
pixel in a fixed order. No float atomics, bit-reproducible; it also serves the fused path (view stride 0).
"""

from __future__ import annotations

import warp as wp

from policy.bind_ops.kernels.gather import sample_point
from policy.bind_ops.kernels.geometry import bilinear_weights, load_mat33, load_rt, map_coords

CELL_UNROLL = 1  # samples loaded per step of the binned backward's walk over a cell: 1 or 4 (bit-identical results;
# bench/kernels.py times both, `gather/binned_stages`, until a GPU run picks the default)

wp.set_module_options({"enable_backward": False})  # hand-written backward; halves compile time


@wp.kernel
def bin_keys_kernel(
    # In:
    points_in: wp.array3d(dtype=float),
    K_in: wp.array4d(dtype=float),
    T_w2c_in: wp.array4d(dtype=float),
    n_views: int,
    map_w: int,
    map_h: int,
    img_w: float,
    img_h: float,
    # Out:
    keys_out: wp.array(dtype=wp.int32),
    values_out: wp.array(dtype=wp.int32),
    weights_out: wp.array(dtype=wp.vec4),
):
    b, v, n = wp.tid()
    n_points = points_in.shape[1]
    q = (b * n_points + v) * n_views + n
    co = map_coords(load_mat33(K_in, b, n), load_rt(T_w2c_in, b, n), sample_point(points_in, b, v), img_w, img_h,
                    map_w, map_h)  # fmt: skip
    x0 = int(wp.floor(co[0]))
    y0 = int(wp.floor(co[1]))
    n_cells = points_in.shape[0] * n_views * (map_h + 1) * (map_w + 1)
    key = n_cells  # sentinel: touches no pixel
    if co[2] > 0.5 and x0 >= -1 and x0 < map_w and y0 >= -1 and y0 < map_h:
        key = ((b * n_views + n) * (map_h + 1) + (y0 + 1)) * (map_w + 1) + (x0 + 1)
    keys_out[q] = key
    values_out[q] = q
    weights_out[q] = bilinear_weights(co[0], co[1])


@wp.kernel
def cell_ranges_kernel(
    # In:
    keys_in: wp.array(dtype=wp.int32),
    count: int,
    n_cells: int,
    # Out:
    start_out: wp.array(dtype=wp.int32),
    end_out: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    k = keys_in[i]
    if k < n_cells:
        if i == 0:
            start_out[k] = i
        elif keys_in[i - 1] != k:
            start_out[k] = i
        if i == count - 1:
            end_out[k] = i + 1
        elif keys_in[i + 1] != k:
            end_out[k] = i + 1


@wp.func
def _cell_term(
    grad_in: wp.array3d(dtype=float),
    weights_in: wp.array(dtype=wp.vec4),
    q: int,
    c: int,
    n_views: int,
    n_points: int,
    view_stride: int,
):
    n = q % n_views
    v = (q // n_views) % n_points
    b = q // (n_views * n_points)
    return weights_in[q] * grad_in[b, v, n * view_stride + c]


@wp.kernel
def cell_accumulate_kernel(
    # In:
    grad_in: wp.array3d(dtype=float),
    values_in: wp.array(dtype=wp.int32),
    weights_in: wp.array(dtype=wp.vec4),
    start_in: wp.array(dtype=wp.int32),
    end_in: wp.array(dtype=wp.int32),
    n_views: int,
    n_points: int,
    view_stride: int,
    unroll: int,
    # Out:
    partial_out: wp.array3d(dtype=float),
):
    """Sums a cell's samples in sorted order. `unroll` = 4 loads four samples before adding them (same order:
    bit-identical sums), so four loads per lane are in flight instead of one (the walk is a chain of
    dependent loads); any other value walks one sample at a time."""
    cell, c = wp.tid()
    acc = wp.vec4(0.0)
    i = start_in[cell]
    end = end_in[cell]
    if unroll == 4:
        while i + 4 <= end:
            t0 = _cell_term(grad_in, weights_in, int(values_in[i]), c, n_views, n_points, view_stride)
            t1 = _cell_term(grad_in, weights_in, int(values_in[i + 1]), c, n_views, n_points, view_stride)
            t2 = _cell_term(grad_in, weights_in, int(values_in[i + 2]), c, n_views, n_points, view_stride)
            t3 = _cell_term(grad_in, weights_in, int(values_in[i + 3]), c, n_views, n_points, view_stride)
            acc += t0
            acc += t1
            acc += t2
            acc += t3
            i += 4
    while i < end:
        acc += _cell_term(grad_in, weights_in, int(values_in[i]), c, n_views, n_points, view_stride)
        i += 1
    for k in range(4):
        partial_out[cell, k, c] = acc[k]


@wp.kernel
def cell_combine_kernel(
    # In:
    partial_in: wp.array3d(dtype=float),
    # Out:
    grad_feats_out: wp.array4d(dtype=float),
):
    bn, c, y, x = wp.tid()
    map_h = grad_feats_out.shape[2]
    map_w = grad_feats_out.shape[3]
    row = bn * (map_h + 1)
    # pixel (x, y) is corner nw of cell (x, y), ne of (x - 1, y), sw of (x, y - 1), se of (x - 1, y - 1);
    # cell (x0, y0) is stored at (y0 + 1, x0 + 1).
    s = partial_in[(row + y + 1) * (map_w + 1) + x + 1, 0, c]
    s += partial_in[(row + y + 1) * (map_w + 1) + x, 1, c]
    s += partial_in[(row + y) * (map_w + 1) + x + 1, 2, c]
    s += partial_in[(row + y) * (map_w + 1) + x, 3, c]
    grad_feats_out[bn, c, y, x] = s


def binned_scratch_sizes(B: int, V: int, N: int, C: int, map_h: int, map_w: int) -> dict[str, tuple[int, ...]]:
    """Shapes of the scratch buffers `gather_backward_binned` needs (int32 except `weights`, `partial`: float32)."""
    count = B * V * N
    n_cells = B * N * (map_h + 1) * (map_w + 1)
    return {"keys": (2 * count,), "values": (2 * count,), "weights": (count, 4), "start": (n_cells,),
            "end": (n_cells,), "partial": (n_cells, 4, C)}  # fmt: skip


def gather_backward_binned(
    points: wp.array3d,
    K: wp.array4d,
    T_w2c: wp.array4d,
    grad: wp.array3d,
    view_stride: int,
    image_size: tuple[int, int],
    keys: wp.array,
    values: wp.array,
    weights: wp.array,
    start: wp.array,
    end: wp.array,
    partial: wp.array3d,
    grad_feats: wp.array4d,
) -> None:
    """Deterministic version of `gather_backward_atomic` (overwrites grad_feats; start/end must be zeroed).

    Scratch shapes: `binned_scratch_sizes`.
    """
    B, V = points.shape[0], points.shape[1]
    N = K.shape[1]
    C, map_h, map_w = grad_feats.shape[1], grad_feats.shape[2], grad_feats.shape[3]
    H, W = image_size
    count = B * V * N
    n_cells = B * N * (map_h + 1) * (map_w + 1)
    device = points.device
    wp.launch(
        bin_keys_kernel,
        dim=(B, V, N),
        inputs=[points, K, T_w2c, N, map_w, map_h, float(W), float(H)],
        outputs=[keys, values, weights],
        device=device,
    )
    wp.utils.radix_sort_pairs(keys, values, count, 0, max(1, n_cells.bit_length()))
    wp.launch(cell_ranges_kernel, dim=count, inputs=[keys, count, n_cells], outputs=[start, end], device=device)
    wp.launch(
        cell_accumulate_kernel,
        dim=(n_cells, C),
        inputs=[grad, values, weights, start, end, N, V, view_stride, CELL_UNROLL],
        outputs=[partial],
        device=device,
    )
    wp.launch(cell_combine_kernel, dim=(B * N, C, map_h, map_w), inputs=[partial], outputs=[grad_feats],
              device=device)  # fmt: skip
