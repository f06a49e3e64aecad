"""Projection + bilinear feature gathering, forward and backward (w.r.t. the feature maps).

Layout: feature maps are one 4D array (B * N, C, h, w) with arbitrary strides, so channel-first (contiguous
(B, N, C, h, w)) and channel-last (a (B, N, h, w, C) tensor permuted to (B, N, C, h, w)) memory both work without
a copy. The forward launches one thread per (b, v, n, group of GROUP channels) with the channel group fastest, so
with channel-last memory the threads of a warp read and write contiguous channels.

Backward (scatter-add into grad_feats), two implementations:

* `gather_backward_atomic`: one thread per (b, v, n, c), c fastest, four `atomic_add`s (one per bilinear corner).
  With channel-last memory a warp's atomics hit one or two 128 B lines. Not run-to-run deterministic on CUDA
  (float atomics commute only up to rounding); deterministic on CPU (serial).
* `gather_backward_binned`: deterministic gather-based backward. Keys = bilinear cell (b, n, y0 + 1, x0 + 1) of
  every (b, v, n); a stable radix sort groups the samples by cell in ascending (b, v, n) order; one thread per
  (cell, c) sums its cell's samples into four corner partials in that fixed order; one thread per (b, n, c, y, x)
  adds the four partials of the cells touching its pixel in a fixed order. No float atomics, bit-reproducible.
  The same kernels serve the fused path (view stride 0: one gradient row shared by every view).
"""

from __future__ import annotations

import warp as wp

from bindgen.kernels.geometry import bilinear_weights, corner_inside, load_mat33, load_rt, map_coords

GROUP = 4  # channels per thread in the forward


wp.set_module_options({"enable_backward": False})  # hand-written backward; halves compile time


@wp.func
def sample_point(points_in: wp.array3d(dtype=float), b: int, v: int) -> wp.vec3:
    return wp.vec3(points_in[b, v, 0], points_in[b, v, 1], points_in[b, v, 2])


@wp.kernel
def gather_forward_kernel(
    # In:
    points_in: wp.array3d(dtype=float),
    K_in: wp.array4d(dtype=float),
    T_w2c_in: wp.array4d(dtype=float),
    feats_in: wp.array4d(dtype=float),
    n_views: int,
    n_channels: int,
    n_groups: int,
    img_w: float,
    img_h: float,
    # Out:
    samples_out: wp.array3d(dtype=float),
    valid_out: wp.array3d(dtype=wp.bool),
):
    b, v, k = wp.tid()
    n = k // n_groups
    g = k % n_groups
    map_h = feats_in.shape[2]
    map_w = feats_in.shape[3]
    co = map_coords(load_mat33(K_in, b, n), load_rt(T_w2c_in, b, n), sample_point(points_in, b, v), img_w, img_h,
                    map_w, map_h)  # fmt: skip
    if g == 0:
        valid_out[b, v, n] = co[3] > 0.5
    wts = bilinear_weights(co[0], co[1])
    x0 = int(wp.floor(co[0]))
    y0 = int(wp.floor(co[1]))
    in_nw = co[2] > 0.5 and corner_inside(x0, y0, map_w, map_h)
    in_ne = co[2] > 0.5 and corner_inside(x0 + 1, y0, map_w, map_h)
    in_sw = co[2] > 0.5 and corner_inside(x0, y0 + 1, map_w, map_h)
    in_se = co[2] > 0.5 and corner_inside(x0 + 1, y0 + 1, map_w, map_h)
    bn = b * n_views + n
    for q in range(GROUP):
        c = g * GROUP + q
        if c < n_channels:
            acc = float(0.0)  # noqa: UP018 (Warp: dynamic variable)
            if in_nw:
                acc += wts[0] * feats_in[bn, c, y0, x0]
            if in_ne:
                acc += wts[1] * feats_in[bn, c, y0, x0 + 1]
            if in_sw:
                acc += wts[2] * feats_in[bn, c, y0 + 1, x0]
            if in_se:
                acc += wts[3] * feats_in[bn, c, y0 + 1, x0 + 1]
            samples_out[b, v, n * n_channels + c] = acc


@wp.kernel
def gather_backward_atomic_kernel(
    # In:
    points_in: wp.array3d(dtype=float),
    K_in: wp.array4d(dtype=float),
    T_w2c_in: wp.array4d(dtype=float),
    grad_in: wp.array3d(dtype=float),
    n_views: int,
    n_channels: int,
    view_stride: int,
    img_w: float,
    img_h: float,
    # Out:
    grad_feats_out: wp.array4d(dtype=float),
):
    b, v, k = wp.tid()
    n = k // n_channels
    c = k % n_channels
    map_h = grad_feats_out.shape[2]
    map_w = grad_feats_out.shape[3]
    co = map_coords(load_mat33(K_in, b, n), load_rt(T_w2c_in, b, n), sample_point(points_in, b, v), img_w, img_h,
                    map_w, map_h)  # fmt: skip
    if co[2] > 0.5:
        g = grad_in[b, v, n * view_stride + c]
        wts = bilinear_weights(co[0], co[1])
        x0 = int(wp.floor(co[0]))
        y0 = int(wp.floor(co[1]))
        bn = b * n_views + n
        if corner_inside(x0, y0, map_w, map_h):
            wp.atomic_add(grad_feats_out, bn, c, y0, x0, wts[0] * g)
        if corner_inside(x0 + 1, y0, map_w, map_h):
            wp.atomic_add(grad_feats_out, bn, c, y0, x0 + 1, wts[1] * g)
        if corner_inside(x0, y0 + 1, map_w, map_h):
            wp.atomic_add(grad_feats_out, bn, c, y0 + 1, x0, wts[2] * g)
        if corner_inside(x0 + 1, y0 + 1, map_w, map_h):
            wp.atomic_add(grad_feats_out, bn, c, y0 + 1, x0 + 1, wts[3] * g)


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
    # Out:
    partial_out: wp.array3d(dtype=float),
):
    cell, c = wp.tid()
    acc = wp.vec4(0.0)
    for i in range(start_in[cell], end_in[cell]):
        q = values_in[i]
        n = q % n_views
        v = (q // n_views) % n_points
        b = q // (n_views * n_points)
        acc += weights_in[q] * grad_in[b, v, n * view_stride + c]
    partial_out[cell, 0, c] = acc[0]
    partial_out[cell, 1, c] = acc[1]
    partial_out[cell, 2, c] = acc[2]
    partial_out[cell, 3, c] = acc[3]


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


def gather_forward(
    points: wp.array3d,
    K: wp.array4d,
    T_w2c: wp.array4d,
    feats: wp.array4d,
    image_size: tuple[int, int],
    samples: wp.array3d,
    valid: wp.array3d,
) -> None:
    """samples (B, V, N * C), valid (B, V, N) from points (B, V, 3) and feats (B * N, C, h, w)."""
    B, V = points.shape[0], points.shape[1]
    N = K.shape[1]
    C = feats.shape[1]
    n_groups = (C + GROUP - 1) // GROUP
    H, W = image_size
    wp.launch(
        gather_forward_kernel,
        dim=(B, V, N * n_groups),
        inputs=[points, K, T_w2c, feats, N, C, n_groups, float(W), float(H)],
        outputs=[samples, valid],
        device=points.device,
    )


def gather_backward_atomic(
    points: wp.array3d,
    K: wp.array4d,
    T_w2c: wp.array4d,
    grad: wp.array3d,
    view_stride: int,
    image_size: tuple[int, int],
    grad_feats: wp.array4d,
) -> None:
    """grad_feats (B * N, C, h, w) += scatter of grad (B, V, *) (zero it first); row n*view_stride + c is (n, c)."""
    B, V = points.shape[0], points.shape[1]
    N = K.shape[1]
    C = grad_feats.shape[1]
    H, W = image_size
    wp.launch(
        gather_backward_atomic_kernel,
        dim=(B, V, N * C),
        inputs=[points, K, T_w2c, grad, N, C, view_stride, float(W), float(H)],
        outputs=[grad_feats],
        device=points.device,
    )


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
        inputs=[grad, values, weights, start, end, N, V, view_stride],
        outputs=[partial],
        device=device,
    )
    wp.launch(cell_combine_kernel, dim=(B * N, C, map_h, map_w), inputs=[partial], outputs=[grad_feats],
              device=device)  # fmt: skip
