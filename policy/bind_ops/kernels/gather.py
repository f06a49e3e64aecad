"""Projection + bilinear feature gathering, forward and backward (w.r.t. the feature maps).

Layout: feature maps are one 4D array (B * N, C, h, w) with arbitrary strides, so channel-first (contiguous
(B, N, C, h, w)) and channel-last (a (B, N, h, w, C) tensor permuted to (B, N, C, h, w)) memory both work.

Forward, two kernels:

* `gather_forward_vec_kernel` (channel-last contiguous maps, C % 4 == 0, 16-byte aligned; `policy.bind_ops` makes the
  small channel-last copy when needed): one thread per (b, v, n, quad of 4 channels), quad fastest; 16-byte loads
  of each corner pixel's quad and one 16-byte store, so a warp reads 128 contiguous bytes per corner (C = 32) and
  writes 512 contiguous bytes of samples.
* `gather_forward_kernel` (any strides, any C): one thread per (b, v, n, group of GROUP channels), scalar.

Backward (scatter-add into grad_feats), three implementations:

* `gather_backward_scatter` (default): shared-memory accumulation. One block per (b, n, group of `group` channels,
  split of the candidates) zeroes a channel-major shared tile of view n's map (group x hw_pad floats, <= 100 KB:
  two blocks per H100 SM), adds its candidates' bilinear contributions with a barrier-free compare-and-swap loop
  (`smem_add`; sm_90 has no native shared-memory float add, the loop keeps the 8 channel addresses in flight
  together), then adds the tile into grad_feats with one global atomic per nonzero element. Global atomics drop
  from B * V * N * C * 4 to about B * N * C * h * w * n_splits. Not run-to-run deterministic on CUDA (the order of
  the shared and global adds varies). Maps with h * w > 25,600 take the global-atomic kernel (`scatter_plan`).
* `gather_backward_atomic`: one thread per (b, v, n, c), c fastest, four global `atomic_add`s (one per corner).
* `gather_backward_binned` (`binned.py`): deterministic, gather-based (samples sorted by bilinear cell, summed
  in a fixed order); no float atomics, bit-reproducible.

The scatter and the binned kernels also serve the fused path (view stride 0: one gradient row shared by every
view).
"""

from __future__ import annotations

import warp as wp

from policy.bind_ops.kernels.geometry import bilinear_weights, corner_inside, load_mat33, load_rt, map_coords

GROUP = 4  # channels per thread in the generic (strided) forward
VEC_RUN = wp.constant(8)  # candidates per thread in the vectorized forward
VEC_QUADS = 2  # quads of 4 channels per thread in the vectorized forward (half the projections per output of 1;
# on an H100 0.80 vs 0.90 ms at the reference shape, 5.96 vs 7.10 ms at B64 P64 C64: bench/kernels.py)

SCATTER_BLOCK = 256  # threads per block of the shared-memory scatter on CUDA
SCATTER_SMEM_BYTES = 100 * 1024  # largest shared map tile of the scatter: 2 blocks fit an H100/H200 SM (227 KB)
SCATTER_GROUPS = (8, 4, 2, 1)  # channels per shared tile, largest first
SM_SHARED_BYTES = 227 * 1024  # shared memory per SM usable by blocks (sm_90)
SCATTER_REGS = 128  # registers per thread of the scatter, rounded up (sm_90 NVRTC: 124 for group 8, 96 for group 4)
CPU_SCATTER_BLOCK = 1  # block size of the scatter on CPU (Warp CPU tile semantics); tests set > 1 with cpu blocks
CPU_SCATTER_SPLITS = 1  # candidate splits per (b, n, group) on CPU; tests set > 1 to exercise the CUDA split logic

vec8 = wp.types.vector(length=8, dtype=float)

wp.set_module_options({"enable_backward": False})  # hand-written backward; halves compile time


# ---------------------------------------------------------------------------------------------------------------
# Native helpers: 16-byte vector loads/stores and a shared-memory scatter-add without block barriers
# ---------------------------------------------------------------------------------------------------------------

_LOAD4 = """
const float* p = &wp::index(a, i, j, k);
#if defined(__CUDA_ARCH__)
const float4 q = *reinterpret_cast<const float4*>(p);
return wp::vec4(q.x, q.y, q.z, q.w);
#else
return wp::vec4(p[0], p[1], p[2], p[3]);
#endif
"""


@wp.func_native(_LOAD4)
def load4(a: wp.array3d(dtype=float), i: int, j: int, k: int) -> wp.vec4:
    """a[i, j, k:k+4] as one 16-byte load on CUDA (caller guarantees contiguity and 16-byte alignment)."""
    ...


_LOAD4_FLAT = """
const float* p = a.data + off;
#if defined(__CUDA_ARCH__)
const float4 q = *reinterpret_cast<const float4*>(p);
return wp::vec4(q.x, q.y, q.z, q.w);
#else
return wp::vec4(p[0], p[1], p[2], p[3]);
#endif
"""


@wp.func_native(_LOAD4_FLAT)
def load4_flat(a: wp.array(dtype=float), off: int) -> wp.vec4:
    """a[off:off+4] of a contiguous array as one 16-byte load on CUDA (off % 4 == 0, 16-byte aligned data)."""
    ...


_STORE4_ROW = """
float* p = a.data + static_cast<long long>(i) * a.shape[1] + j;
#if defined(__CUDA_ARCH__)
float4 q;
q.x = x[0]; q.y = x[1]; q.z = x[2]; q.w = x[3];
*reinterpret_cast<float4*>(p) = q;
#else
p[0] = x[0]; p[1] = x[1]; p[2] = x[2]; p[3] = x[3];
#endif
"""


@wp.func_native(_STORE4_ROW)
def store4_row(a: wp.array2d(dtype=float), i: int, j: int, x: wp.vec4):
    """a[i, j:j+4] = x of a contiguous 2D array as one 16-byte store on CUDA (64-bit row offset)."""
    ...


# Adds w * vals[q] to tile[base + q * stride] for q < count. CUDA: shared-memory float atomics are compare-and-swap
# loops on sm_90 (no native ATOMS.ADD.F32); this issues all `count` loads and CASes back to back (instruction-level
# parallelism across the 8 addresses) and retries only the lanes that lost a race. No barrier. CPU: the lanes of a
# cooperative block run one at a time between barriers, so a plain add is exact.
_SMEM_ADD = """
#if defined(__CUDA_ARCH__)
unsigned long long gen = reinterpret_cast<unsigned long long>(t.data.ptr + base);
unsigned long long sh;
asm("cvta.to.shared.u64 %0, %1;" : "=l"(sh) : "l"(gen));
const unsigned addr0 = static_cast<unsigned>(sh);
const unsigned step = 4u * static_cast<unsigned>(stride);
float add[8];
float old[8];
unsigned pending = 0u;
#pragma unroll
for (int q = 0; q < 8; ++q) {
    add[q] = w * vals[q];
    old[q] = 0.0f;
    if (q < count) {
        asm volatile("ld.shared.f32 %0, [%1];" : "=f"(old[q]) : "r"(addr0 + q * step) : "memory");
        pending |= 1u << q;
    }
}
while (pending) {
#pragma unroll
    for (int q = 0; q < 8; ++q) {
        if (pending & (1u << q)) {
            const unsigned assumed = __float_as_uint(old[q]);
            const unsigned desired = __float_as_uint(old[q] + add[q]);
            unsigned got;
            asm volatile("atom.shared.cas.b32 %0, [%1], %2, %3;"
                         : "=r"(got) : "r"(addr0 + q * step), "r"(assumed), "r"(desired) : "memory");
            if (got == assumed)
                pending &= ~(1u << q);
            else
                old[q] = __uint_as_float(got);
        }
    }
}
#else
for (int q = 0; q < count; ++q)
    t.data.ptr[base + q * stride] += w * vals[q];
#endif
"""


@wp.func_native(_SMEM_ADD)
def smem_add(t: wp.tile(dtype=float, shape=tuple[int, ...]), base: int, stride: int, vals: vec8, count: int, w: float):
    """tile[base + q * stride] += w * vals[q] for q < count (count <= 8), concurrent-safe, no barrier."""
    ...


@wp.func_native("WP_TILE_SYNC();")
def block_sync():
    """Barrier of the block (CUDA __syncthreads; a fiber switch on Warp's cooperative CPU blocks)."""
    ...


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


_VEC_CACHE: dict[int, wp.Kernel] = {}


def vec_forward_kernel(quads: int) -> wp.Kernel:
    """The vectorized forward with `quads` quads of 4 channels per thread (1: this module's kernel)."""
    if quads == 1:
        return gather_forward_vec_kernel
    if quads not in _VEC_CACHE:
        _VEC_CACHE[quads] = _build_vec_forward(quads, "unique")
    return _VEC_CACHE[quads]


def _build_vec_forward(QPT: int, module) -> wp.Kernel:
    @wp.kernel(enable_backward=False, module=module)
    def gather_forward_vec_kernel(
        # In:
        points_in: wp.array3d(dtype=float),
        K_in: wp.array4d(dtype=float),
        T_w2c_in: wp.array4d(dtype=float),
        feats_in: wp.array(dtype=float),
        n_views: int,
        n_channels: int,
        map_w: int,
        map_h: int,
        img_w: float,
        img_h: float,
        # Out:
        samples_out: wp.array2d(dtype=float),
        valid_out: wp.array3d(dtype=wp.bool),
    ):
        # feats_in: flat channel-last (B * N, h, w, C) maps, C % (4 * QPT) == 0, 16-byte aligned; samples_out:
        # contiguous (B * V, N * C) rows. One thread per (b, run of VEC_RUN candidates, n, slot), slot fastest;
        # slot s owns the quads s, s + S, ... (S = C / (4 * QPT) slots per view), so each 16-byte load or store
        # instruction of a warp covers contiguous bytes of a corner pixel (128 per pixel at C = 32, QPT = 1) and of
        # a candidate row. The thread decodes its index and loads its camera once for VEC_RUN candidates; flat
        # 32-bit map offsets (one multiply-add per corner) instead of strided 4D indexing.
        b, r, k = wp.tid()
        n_slots = n_channels // (4 * QPT)
        n = k // n_slots
        c = (k % n_slots) * 4
        n_points = points_in.shape[1]
        Kb = load_mat33(K_in, b, n)
        Tb = load_rt(T_w2c_in, b, n)
        map_base = (b * n_views + n) * map_h * map_w * n_channels + c
        col = n * n_channels + c
        for j in range(VEC_RUN):
            v = r * VEC_RUN + j
            if v < n_points:
                co = map_coords(Kb, Tb, sample_point(points_in, b, v), img_w, img_h, map_w, map_h)
                if c == 0:
                    valid_out[b, v, n] = co[3] > 0.5
                wts = bilinear_weights(co[0], co[1])
                x0 = int(wp.floor(co[0]))
                y0 = int(wp.floor(co[1]))
                o = map_base + (y0 * map_w + x0) * n_channels
                for q in range(QPT):
                    d = q * n_slots * 4
                    acc = wp.vec4(0.0)
                    if co[2] > 0.5:
                        if corner_inside(x0, y0, map_w, map_h):
                            acc += wts[0] * load4_flat(feats_in, o + d)
                        if corner_inside(x0 + 1, y0, map_w, map_h):
                            acc += wts[1] * load4_flat(feats_in, o + d + n_channels)
                        if corner_inside(x0, y0 + 1, map_w, map_h):
                            acc += wts[2] * load4_flat(feats_in, o + d + map_w * n_channels)
                        if corner_inside(x0 + 1, y0 + 1, map_w, map_h):
                            acc += wts[3] * load4_flat(feats_in, o + d + (map_w + 1) * n_channels)
                    store4_row(samples_out, b * n_points + v, col + d, acc)

    return gather_forward_vec_kernel


gather_forward_vec_kernel = _build_vec_forward(1, None)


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


_SCATTER_CACHE: dict[tuple[int, int, int], wp.Kernel] = {}


def scatter_shared_kernel(group: int, hw_pad: int, block: int) -> wp.Kernel:
    """The shared-memory scatter specialized for `group` channels per tile of `hw_pad` floats per channel."""
    key = (group, hw_pad, block)
    if key not in _SCATTER_CACHE:
        _SCATTER_CACHE[key] = _build_scatter(*key)
    return _SCATTER_CACHE[key]


def _build_scatter(CG: int, HWP: int, BD: int) -> wp.Kernel:
    TILE = CG * HWP
    options = {"enable_backward": False, "block_dim": BD}

    @wp.kernel(enable_backward=False, module="unique", module_options=options)
    def gather_backward_shared_kernel(
        # In:
        points_in: wp.array3d(dtype=float),
        K_in: wp.array4d(dtype=float),
        T_w2c_in: wp.array4d(dtype=float),
        grad_in: wp.array3d(dtype=float),
        n_views: int,
        n_channels: int,
        view_stride: int,
        n_groups: int,
        n_splits: int,
        img_w: float,
        img_h: float,
        vec_loads: int,
        channel_fastest: int,
        # Out:
        grad_feats_out: wp.array4d(dtype=float),
    ):
        # One block per (b, n, channel group g, split s of the candidates): accumulate the block's candidates into
        # a shared (CG, HWP) tile of view n's map (channel-major, padded so that both the candidate-parallel adds
        # and the flush hit distinct banks), then add the tile to grad_feats_out with one global atomic per
        # nonzero element (the splits of one (b, n, g) meet there).
        tid = wp.tid()
        blk = tid // BD
        lane = tid % BD
        s = blk % n_splits
        r = blk // n_splits
        g = r % n_groups
        bn = r // n_groups
        n = bn % n_views
        b = bn // n_views
        map_h = grad_feats_out.shape[2]
        map_w = grad_feats_out.shape[3]
        n_points = points_in.shape[1]
        acc = wp.tile_zeros(shape=(TILE,), dtype=float, storage="shared")
        Kb = load_mat33(K_in, b, n)
        Tb = load_rt(T_w2c_in, b, n)
        c0 = g * CG
        n_c = wp.min(CG, n_channels - c0)
        row = n * view_stride + c0
        chunk = (n_points + n_splits - 1) // n_splits
        v_begin = s * chunk
        v_end = wp.min(n_points, v_begin + chunk)
        n_iter = (chunk + BD - 1) // BD
        for it in range(n_iter):
            v = v_begin + it * BD + lane
            if v < v_end:
                co = map_coords(Kb, Tb, sample_point(points_in, b, v), img_w, img_h, map_w, map_h)
                if co[2] > 0.5:
                    vals = vec8()
                    if wp.static(CG % 4 == 0):
                        if vec_loads != 0:
                            for q in range(wp.static(CG // 4)):
                                g4 = load4(grad_in, b, v, row + 4 * q)
                                vals[4 * q] = g4[0]
                                vals[4 * q + 1] = g4[1]
                                vals[4 * q + 2] = g4[2]
                                vals[4 * q + 3] = g4[3]
                        else:
                            for q in range(CG):
                                if q < n_c:
                                    vals[q] = grad_in[b, v, row + q]
                    else:
                        for q in range(CG):
                            if q < n_c:
                                vals[q] = grad_in[b, v, row + q]
                    wts = bilinear_weights(co[0], co[1])
                    x0 = int(wp.floor(co[0]))
                    y0 = int(wp.floor(co[1]))
                    for k in range(4):
                        x = x0 + k % 2
                        y = y0 + k // 2
                        if corner_inside(x, y, map_w, map_h) and wts[k] != 0.0:
                            smem_add(acc, y * map_w + x, HWP, vals, n_c, wts[k])
        block_sync()
        hw = map_h * map_w
        total = n_c * hw
        n_flush = (total + BD - 1) // BD
        for it in range(n_flush):
            e = it * BD + lane
            if e < total:
                c = e // hw
                p = e % hw
                if channel_fastest != 0:
                    c = e % n_c
                    p = e // n_c
                val = wp.tile_extract(acc, c * HWP + p)
                if val != 0.0:
                    wp.atomic_add(grad_feats_out, bn, c0 + c, p // map_w, p % map_w, val)

    return gather_backward_shared_kernel


def _channel_last_flat(feats: wp.array4d) -> wp.array | None:
    """Flat view of channel-last contiguous, 16-byte aligned maps (B * N, C, h, w) with C % 4 == 0, else None."""
    BN, C, h, w = feats.shape
    el = 4
    dense = feats.strides == (h * w * C * el, el, w * C * el, C * el)
    if not dense or C % 4 or feats.ptr % 16 or BN * h * w * C >= 2**31:
        return None
    return wp.array(ptr=feats.ptr, dtype=float, shape=(BN * h * w * C,), device=feats.device)


def _contiguous_rows(a: wp.array3d) -> wp.array2d | None:
    """(B * V, R) view of a contiguous (B, V, R) array with 16-byte aligned rows (R % 4 == 0), else None."""
    B, V, R = a.shape
    if a.strides != (V * R * 4, R * 4, 4) or R % 4 or a.ptr % 16:
        return None
    return wp.array(ptr=a.ptr, dtype=float, shape=(B * V, R), device=a.device)


def _rows_vectorizable(a: wp.array3d, *offsets: int) -> bool:
    """True if a[i, j, k:k+4] is 16-byte aligned for every i, j and the given row offsets k (multiples of 4)."""
    return (
        a.strides[2] == 4
        and a.strides[1] % 16 == 0
        and a.strides[0] % 16 == 0
        and a.ptr % 16 == 0
        and all(o % 4 == 0 for o in offsets)
    )


def gather_forward(
    points: wp.array3d,
    K: wp.array4d,
    T_w2c: wp.array4d,
    feats: wp.array4d,
    image_size: tuple[int, int],
    samples: wp.array3d,
    valid: wp.array3d,
) -> None:
    """samples (B, V, N * C), valid (B, V, N) from points (B, V, 3) and feats (B * N, C, h, w).

    Channel-last contiguous maps with C % 4 == 0 (and contiguous, aligned samples) take the vectorized kernel;
    any other layout the generic strided one.
    """
    B, V = points.shape[0], points.shape[1]
    N = K.shape[1]
    C, h, w = feats.shape[1], feats.shape[2], feats.shape[3]
    H, W = image_size
    flat = _channel_last_flat(feats)
    rows = _contiguous_rows(samples)
    if flat is not None and rows is not None:
        quads = VEC_QUADS if C % (4 * VEC_QUADS) == 0 else 1
        wp.launch(
            vec_forward_kernel(quads),
            dim=(B, (V + VEC_RUN - 1) // VEC_RUN, N * (C // (4 * quads))),
            inputs=[points, K, T_w2c, flat, N, C, w, h, float(W), float(H)],
            outputs=[rows, valid],
            device=points.device,
        )
        return
    n_groups = (C + GROUP - 1) // GROUP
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


def scatter_plan(device: wp.context.Device, B: int, V: int, N: int, C: int, map_h: int, map_w: int):
    """(group, hw_pad, block, n_groups, n_splits) of the shared-memory scatter, or None.

    group = channels per shared tile: the largest of SCATTER_GROUPS (at most C rounded up to a power of two) whose
    tile of group * hw_pad floats fits SCATTER_SMEM_BYTES; hw_pad = h * w padded to 32 / group (mod 32) so that
    a warp's adds (consecutive pixels, one channel) and its flush reads (group channels of 32 / group pixels) hit
    32 distinct banks. None when a single channel of the map does not fit (h * w > 25,600 floats): then the
    global-atomic kernel runs. n_splits: the candidates of one (b, n, group) are split over that many blocks so
    that one wave of resident blocks fills the device.
    """
    hw = map_h * map_w
    cap = 1 << max(0, (C - 1).bit_length())  # C rounded up to a power of two
    budget = SCATTER_SMEM_BYTES
    if device.is_cuda:  # smaller opt-in limits than sm_90's 227 KB (e.g. 99 KB on sm_86): leave 4 KB for the rest
        budget = min(budget, device.max_shared_memory_per_block - 4096)
    for group in SCATTER_GROUPS:
        if group > cap:
            continue
        hw_pad = hw + ((32 // group) % 32 - hw) % 32
        if group * hw_pad * 4 <= budget:
            break
    else:
        return None
    n_groups = (C + group - 1) // group
    if device.is_cuda:
        block = SCATTER_BLOCK
        tile_bytes = group * hw_pad * 4 + 4 * block + 1024  # + Warp's allocator offsets, + reserved
        per_sm = max(1, min(65536 // (block * SCATTER_REGS), SM_SHARED_BYTES // tile_bytes))
        base = B * N * n_groups
        n_splits = max(1, min((per_sm * device.sm_count) // base, V // (4 * block)))
    else:
        block = CPU_SCATTER_BLOCK
        n_splits = CPU_SCATTER_SPLITS
    return group, hw_pad, block, n_groups, n_splits


def gather_backward_scatter(
    points: wp.array3d,
    K: wp.array4d,
    T_w2c: wp.array4d,
    grad: wp.array3d,
    view_stride: int,
    image_size: tuple[int, int],
    grad_feats: wp.array4d,
) -> None:
    """grad_feats (B * N, C, h, w) += scatter of grad (B, V, *) (zero it first): shared-memory tiles
    (`scatter_plan`), or the global-atomic kernel when the map does not fit. Row n*view_stride + c is (n, c)."""
    B, V = points.shape[0], points.shape[1]
    N = K.shape[1]
    C, map_h, map_w = grad_feats.shape[1], grad_feats.shape[2], grad_feats.shape[3]
    plan = scatter_plan(points.device, B, V, N, C, map_h, map_w)
    if plan is None:
        gather_backward_atomic(points, K, T_w2c, grad, view_stride, image_size, grad_feats)
        return
    group, hw_pad, block, n_groups, n_splits = plan
    H, W = image_size
    vec = int(group % 4 == 0 and _rows_vectorizable(grad, view_stride))
    channel_fastest = int(grad_feats.strides[1] < grad_feats.strides[3])
    n_blocks = B * N * n_groups * n_splits
    wp.launch(
        scatter_shared_kernel(group, hw_pad, block),
        dim=n_blocks * block,
        inputs=[points, K, T_w2c, grad, N, C, view_stride, n_groups, n_splits, float(W), float(H), vec,
                channel_fastest],
        outputs=[grad_feats],
        block_dim=block,
        device=points.device,
    )  # fmt: skip
