"""Fused BIND candidate scorer: projection, sampling of premultiplied maps, height encoding, MLP, logits.

The first MLP layer commutes with bilinear sampling:
``W1 [F_1(u_1) | ... | F_N(u_N) | pe(z)] + b1 = sum_n sample(G_n)(u_n) + W_pe pe(z) + b1`` with the premultiplied
maps ``G_n = W1_n F_n`` (computed by torch, channel-last (B, N, h, w, H1)). The kernels therefore never form the
(B, V, N*C) features: per tile of M candidates (one block), they sample G (H1 channels instead of N*C), add the
height encoding through W_pe, run the rest of the MLP with `wp.tile_matmul` on shared-memory tiles and write only
the logits (B, T, V). The backward recomputes every activation (nothing of size (B, V, hidden) is saved between
forward and backward) and produces

* the gradient w.r.t. G (scatter-add; torch then backprops G = W1_n F_n to W1_n and F_n),
* per-block partial gradients of W_pe, b1, W2, b2, W3, b3 (summed by the caller in a fixed order),
* per-tile partial gradients of the queries (summed per sample by the caller).

Block layout (CUDA): block_dim = M = H1 threads. Thread `lane` owns candidate `lane` of the tile for the
per-candidate work (projection, height encoding, `wp.tile`/`wp.untile`) and channel `lane` of H1 for the sampling
of G and the scatter of its gradient, so those loads/atomics are coalesced across the warp (G is channel-last).
Blocks are persistent (a grid-stride loop over tiles) so weights are loaded and weight gradients accumulated once
per block. On CPU block_dim = M = 1 (Warp's CPU tile semantics); the same code runs one candidate per block.

Determinism: the forward has no atomics (deterministic). Weight and query gradients are written per block / per
tile and reduced by the caller in a fixed order (deterministic for a fixed launch configuration). The gradient
w.r.t. G uses float atomics (not run-to-run deterministic on CUDA) unless `deterministic`: then the kernel stores
dL/da1 (B, V, H1) and the binned gather of `policy.bind_ops.kernels.gather` scatters it without atomics.
"""

from __future__ import annotations

import math

import warp as wp

from policy.bind_ops import constants
from policy.bind_ops.kernels.geometry import bilinear_weights, corner_inside, load_mat33, load_rt, map_coords

INV_SQRT2 = wp.constant(0.7071067811865476)
INV_SQRT_2PI = wp.constant(0.3989422804014327)
INVALID_LOGIT = wp.constant(constants.INVALID_LOGIT)
PI = wp.constant(math.pi)


@wp.func
def gelu(x: float) -> float:
    return 0.5 * x * (1.0 + wp.erf(x * INV_SQRT2))


@wp.func
def gelu_grad(x: float, g: float) -> float:
    cdf = 0.5 * (1.0 + wp.erf(x * INV_SQRT2))
    return g * (cdf + x * wp.exp(-0.5 * x * x) * INV_SQRT_2PI)


# Persistent CUDA blocks per SM: with H1 = 64 the forward needs ~81 KB of shared memory per block (2 fit in an
# H100 SM's 227 KB), the backward ~144 KB (1 fits).
BLOCKS_PER_SM_FORWARD = 2
BLOCKS_PER_SM_BACKWARD = 1
CPU_BLOCKS = 64  # persistent blocks on CPU
CPU_TILE_BLOCKS = False  # True: CPU runs the CUDA tiling (block = M = H1); needs wp.config.enable_cpu_blocks

_CACHE: dict[tuple, tuple] = {}


def _row_chunk(rows: int) -> int:
    return next(r for r in (16, 8, 4, 2, 1) if rows % r == 0)


def fused_kernels(n_views: int, h1: int, h2: int, out_dim: int, pe_dim: int, n_queries: int, block: int):
    """(forward, backward) kernels specialized for the given sizes (compile-time constants) and block size."""
    key = (n_views, h1, h2, out_dim, pe_dim, n_queries, block)
    if key not in _CACHE:
        _CACHE[key] = _build(*key)
    return _CACHE[key]


def _build(NV: int, H1: int, H2: int, OUT: int, PE: int, NQ: int, BD: int):
    if BD != 1 and (BD != H1 or H1 % 4):
        raise ValueError(f"fused kernels need block size 1 (CPU) or H1={H1} (a multiple of 4), got {BD}")
    NCORNER = NV * 4
    vec_corner_i = wp.types.vector(length=NCORNER, dtype=wp.int32)
    vec_corner_f = wp.types.vector(length=NCORNER, dtype=float)
    vec_pe = wp.types.vector(length=PE, dtype=float)
    vec_h1 = wp.types.vector(length=H1, dtype=float)
    vec_q = wp.types.vector(length=NQ, dtype=float)
    # max_unroll 8: unroll the corner loops, keep the candidate loops rolled (bounded code size and registers)
    options = {"enable_backward": False, "block_dim": BD, "enable_mathdx_gemm": False, "max_unroll": 8}

    @wp.func
    def candidate_geometry(
        points_in: wp.array3d(dtype=float),
        K_in: wp.array4d(dtype=float),
        T_w2c_in: wp.array4d(dtype=float),
        b: int,
        v: int,
        active: bool,
        map_w: int,
        map_h: int,
        img_w: float,
        img_h: float,
    ):
        """Flat channel-0 offsets into G and bilinear weights of the 4 corners per view (0, 0: no contribution)."""
        offs = vec_corner_i()
        wts = vec_corner_f()
        p = wp.vec3(points_in[b, v, 0], points_in[b, v, 1], points_in[b, v, 2])
        for n in range(NV):
            co = map_coords(load_mat33(K_in, b, n), load_rt(T_w2c_in, b, n), p, img_w, img_h, map_w, map_h)
            w4 = bilinear_weights(co[0], co[1])
            x0 = int(wp.floor(co[0]))
            y0 = int(wp.floor(co[1]))
            base = (b * NV + n) * map_h
            for k in range(4):
                x = x0 + k % 2
                y = y0 + k // 2
                off = int(0)  # noqa: UP018 (Warp: dynamic variable)
                wt = float(0.0)  # noqa: UP018
                if active and co[2] > 0.5 and corner_inside(x, y, map_w, map_h):
                    off = ((base + y) * map_w + x) * H1
                    wt = w4[k]
                offs[n * 4 + k] = off
                wts[n * 4 + k] = wt
        return offs, wts

    @wp.func
    def height_pe(z: float, z_lo: float, z_span: float):
        zn = (z - z_lo) / z_span
        pe = vec_pe()
        freq = float(1.0)  # noqa: UP018 (Warp: dynamic variable)
        for k in range(PE // 2):
            a = zn * (freq * PI)
            pe[k] = wp.sin(a)
            pe[PE // 2 + k] = wp.cos(a)
            freq = freq * 2.0
        return pe

    def kernel(f):
        return wp.kernel(f, enable_backward=False, module="unique", module_options=options)

    M = BD  # candidates per tile
    # elementwise maps run over row chunks of the (rows, M) tiles: fewer live registers per thread
    R1, R2, R3 = _row_chunk(H1), _row_chunk(H2), _row_chunk(OUT)

    @wp.func
    def add(a: float, b: float) -> float:
        return a + b

    @wp.func
    def gelu_bias(a: float, b: float) -> float:
        return gelu(a + b)

    @kernel
    def fused_forward(
        # In:
        points_in: wp.array3d(dtype=float),
        z_in: wp.array2d(dtype=float),
        valid_in: wp.array2d(dtype=wp.bool),
        K_in: wp.array4d(dtype=float),
        T_w2c_in: wp.array4d(dtype=float),
        G_in: wp.array(dtype=float),
        map_w: int,
        map_h: int,
        img_w: float,
        img_h: float,
        z_lo: float,
        z_span: float,
        b1_in: wp.array2d(dtype=float),
        Wpe_in: wp.array2d(dtype=float),
        W2_in: wp.array2d(dtype=float),
        b2_in: wp.array2d(dtype=float),
        W3_in: wp.array2d(dtype=float),
        b3_in: wp.array2d(dtype=float),
        queries_in: wp.array3d(dtype=float),
        n_tiles: int,
        tiles_per_b: int,
        n_blocks: int,
        n_iter: int,
        # Out:
        logits_out: wp.array3d(dtype=float),
    ):
        tid = wp.tid()
        blk = tid // BD
        lane = tid % BD
        n_points = points_in.shape[1]
        Wpe = wp.tile_load(Wpe_in, shape=(H1, PE), storage="shared")
        W2 = wp.tile_load(W2_in, shape=(H2, H1), storage="shared")
        W3 = wp.tile_load(W3_in, shape=(OUT, H2), storage="shared")
        B2 = wp.tile_broadcast(wp.tile_load(b2_in, shape=(H2, 1), storage="shared"), shape=(H2, M))
        B3 = wp.tile_broadcast(wp.tile_load(b3_in, shape=(OUT, 1), storage="shared"), shape=(OUT, M))
        # activation buffers, reused by every tile (first layer is stored transposed: candidate-major)
        XT = wp.tile_zeros(shape=(M, H1), dtype=float, storage="shared")
        Y = wp.tile_zeros(shape=(H2, M), dtype=float, storage="shared")
        Z = wp.tile_zeros(shape=(OUT, M), dtype=float, storage="shared")
        PEs = wp.tile_zeros(shape=(PE, M), dtype=float, storage="shared")
        Ls = wp.tile_zeros(shape=(NQ, M), dtype=float, storage="shared")
        X = wp.tile_transpose(XT)
        for it in range(n_iter):
            tile = blk + it * n_blocks
            if tile < n_tiles:
                b = tile // tiles_per_b
                v = (tile % tiles_per_b) * M + lane
                active = v < n_points
                vc = wp.min(v, n_points - 1)
                offs, wts = candidate_geometry(points_in, K_in, T_w2c_in, b, vc, active, map_w, map_h, img_w, img_h)
                wp.tile_assign(PEs, wp.tile(height_pe(z_in[b, vc], z_lo, z_span)))
                if wp.static(M == 1):
                    acc = vec_h1()
                    for c in range(H1):
                        acc[c] = b1_in[c, 0]
                        for k in range(NCORNER):
                            acc[c] += wts[k] * G_in[offs[k] + c]
                    wp.tile_assign(X, wp.tile(acc))
                else:
                    # thread `lane` gathers channel `lane` of all M candidates (coalesced over the warp)
                    OFF = wp.tile(offs)
                    WT = wp.tile(wts)
                    bias = b1_in[lane, 0]
                    acc = vec_h1()
                    for m0 in range(0, M, 4):  # 4 candidates per step: 4 * NCORNER independent loads in flight
                        s4 = wp.vec4(bias)
                        for j in range(wp.static(4)):
                            for k in range(NCORNER):
                                o = wp.tile_extract(OFF, k, m0 + j)
                                s4[j] += wp.tile_extract(WT, k, m0 + j) * G_in[o + lane]
                        for j in range(wp.static(4)):
                            acc[m0 + j] = s4[j]
                    wp.tile_assign(XT, wp.tile(acc))
                wp.tile_matmul(Wpe, PEs, X)  # X += Wpe pe
                for r in range(H1 // R1):
                    wp.tile_assign(
                        X, wp.tile_map(gelu, wp.tile_view(X, offset=(r * R1, 0), shape=(R1, M))), offset=(r * R1, 0)
                    )
                wp.tile_matmul(W2, X, Y, 1.0, 0.0)
                for r in range(H2 // R2):
                    wp.tile_assign(
                        Y,
                        wp.tile_map(
                            gelu_bias,
                            wp.tile_view(Y, offset=(r * R2, 0), shape=(R2, M)),
                            wp.tile_view(B2, offset=(r * R2, 0), shape=(R2, M)),
                        ),
                        offset=(r * R2, 0),
                    )
                wp.tile_matmul(W3, Y, Z, 1.0, 0.0)
                for r in range(OUT // R3):
                    wp.tile_assign(
                        Z,
                        wp.tile_map(
                            add,
                            wp.tile_view(Z, offset=(r * R3, 0), shape=(R3, M)),
                            wp.tile_view(B3, offset=(r * R3, 0), shape=(R3, M)),
                        ),
                        offset=(r * R3, 0),
                    )
                Qb = wp.tile_load(queries_in[b], shape=(NQ, OUT), storage="shared")
                wp.tile_matmul(Qb, Z, Ls, 1.0, 0.0)
                lv = wp.untile(Ls)
                if active:
                    ok = valid_in[b, v]
                    for t in range(NQ):
                        if ok:
                            logits_out[b, t, v] = lv[t]
                        else:
                            logits_out[b, t, v] = INVALID_LOGIT

    @kernel
    def fused_backward(
        # In:
        points_in: wp.array3d(dtype=float),
        z_in: wp.array2d(dtype=float),
        valid_in: wp.array2d(dtype=wp.bool),
        K_in: wp.array4d(dtype=float),
        T_w2c_in: wp.array4d(dtype=float),
        G_in: wp.array(dtype=float),
        map_w: int,
        map_h: int,
        img_w: float,
        img_h: float,
        z_lo: float,
        z_span: float,
        b1_in: wp.array2d(dtype=float),
        Wpe_in: wp.array2d(dtype=float),
        W2_in: wp.array2d(dtype=float),
        b2_in: wp.array2d(dtype=float),
        W3_in: wp.array2d(dtype=float),
        b3_in: wp.array2d(dtype=float),
        queries_in: wp.array3d(dtype=float),
        grad_logits_in: wp.array3d(dtype=float),
        n_tiles: int,
        tiles_per_b: int,
        n_blocks: int,
        n_iter: int,
        store_da1: int,
        # Out:
        grad_G_out: wp.array(dtype=float),
        da1_out: wp.array3d(dtype=float),
        dWpe_out: wp.array3d(dtype=float),
        db1_out: wp.array2d(dtype=float),
        dW2_out: wp.array3d(dtype=float),
        db2_out: wp.array2d(dtype=float),
        dW3_out: wp.array3d(dtype=float),
        db3_out: wp.array2d(dtype=float),
        dq_out: wp.array3d(dtype=float),
    ):
        tid = wp.tid()
        blk = tid // BD
        lane = tid % BD
        n_points = points_in.shape[1]
        Wpe = wp.tile_load(Wpe_in, shape=(H1, PE), storage="shared")
        W2 = wp.tile_load(W2_in, shape=(H2, H1), storage="shared")
        W3 = wp.tile_load(W3_in, shape=(OUT, H2), storage="shared")
        B2 = wp.tile_broadcast(wp.tile_load(b2_in, shape=(H2, 1), storage="shared"), shape=(H2, M))
        B3 = wp.tile_broadcast(wp.tile_load(b3_in, shape=(OUT, 1), storage="shared"), shape=(OUT, M))
        XAT = wp.tile_zeros(shape=(M, H1), dtype=float, storage="shared")  # a1, candidate-major
        XH = wp.tile_zeros(shape=(H1, M), dtype=float, storage="shared")  # h1 -> dL/dh1 -> dL/da1
        YA = wp.tile_zeros(shape=(H2, M), dtype=float, storage="shared")  # a2
        YH = wp.tile_zeros(shape=(H2, M), dtype=float, storage="shared")  # h2 -> dL/dh2 -> dL/da2
        Z = wp.tile_zeros(shape=(OUT, M), dtype=float, storage="shared")  # phi -> dL/dphi
        PEs = wp.tile_zeros(shape=(PE, M), dtype=float, storage="shared")
        DLs = wp.tile_zeros(shape=(NQ, M), dtype=float, storage="shared")
        DQ = wp.tile_zeros(shape=(NQ, OUT), dtype=float, storage="shared")
        # weight-gradient accumulators of this block (stored once, after its last tile)
        acc_dW3 = wp.tile_zeros(shape=(OUT, H2), dtype=float, storage="shared")
        acc_dW2 = wp.tile_zeros(shape=(H2, H1), dtype=float, storage="shared")
        acc_dWpe = wp.tile_zeros(shape=(H1, PE), dtype=float, storage="shared")
        acc_db3 = wp.tile_zeros(shape=OUT, dtype=float)
        acc_db2 = wp.tile_zeros(shape=H2, dtype=float)
        acc_db1 = wp.tile_zeros(shape=H1, dtype=float)
        XA = wp.tile_transpose(XAT)
        for it in range(n_iter):
            tile = blk + it * n_blocks
            if tile < n_tiles:
                b = tile // tiles_per_b
                v0 = (tile % tiles_per_b) * M
                v = v0 + lane
                active = v < n_points
                vc = wp.min(v, n_points - 1)
                offs, wts = candidate_geometry(points_in, K_in, T_w2c_in, b, vc, active, map_w, map_h, img_w, img_h)
                wp.tile_assign(PEs, wp.tile(height_pe(z_in[b, vc], z_lo, z_span)))
                # recompute the forward
                OFF = wp.tile(offs)
                WT = wp.tile(wts)
                if wp.static(M == 1):
                    acc = vec_h1()
                    for c in range(H1):
                        acc[c] = b1_in[c, 0]
                        for k in range(NCORNER):
                            acc[c] += wts[k] * G_in[offs[k] + c]
                    wp.tile_assign(XA, wp.tile(acc))
                else:
                    bias = b1_in[lane, 0]
                    acc = vec_h1()
                    for m0 in range(0, M, 4):  # 4 candidates per step: 4 * NCORNER independent loads in flight
                        s4 = wp.vec4(bias)
                        for j in range(wp.static(4)):
                            for k in range(NCORNER):
                                o = wp.tile_extract(OFF, k, m0 + j)
                                s4[j] += wp.tile_extract(WT, k, m0 + j) * G_in[o + lane]
                        for j in range(wp.static(4)):
                            acc[m0 + j] = s4[j]
                    wp.tile_assign(XAT, wp.tile(acc))
                wp.tile_matmul(Wpe, PEs, XA)
                for r in range(H1 // R1):
                    wp.tile_assign(
                        XH, wp.tile_map(gelu, wp.tile_view(XA, offset=(r * R1, 0), shape=(R1, M))), offset=(r * R1, 0)
                    )
                wp.tile_matmul(W2, XH, YA, 1.0, 0.0)
                for r in range(H2 // R2):
                    wp.tile_assign(
                        YA,
                        wp.tile_map(
                            add,
                            wp.tile_view(YA, offset=(r * R2, 0), shape=(R2, M)),
                            wp.tile_view(B2, offset=(r * R2, 0), shape=(R2, M)),
                        ),
                        offset=(r * R2, 0),
                    )
                for r in range(H2 // R2):
                    wp.tile_assign(
                        YH, wp.tile_map(gelu, wp.tile_view(YA, offset=(r * R2, 0), shape=(R2, M))), offset=(r * R2, 0)
                    )
                wp.tile_matmul(W3, YH, Z, 1.0, 0.0)
                for r in range(OUT // R3):
                    wp.tile_assign(
                        Z,
                        wp.tile_map(
                            add,
                            wp.tile_view(Z, offset=(r * R3, 0), shape=(R3, M)),
                            wp.tile_view(B3, offset=(r * R3, 0), shape=(R3, M)),
                        ),
                        offset=(r * R3, 0),
                    )
                # backward: logits -> phi -> queries, W3, b3
                dl = vec_q()
                if active:
                    if valid_in[b, v]:
                        for t in range(NQ):
                            dl[t] = grad_logits_in[b, t, v]
                wp.tile_assign(DLs, wp.tile(dl))
                Qb = wp.tile_load(queries_in[b], shape=(NQ, OUT), storage="shared")
                wp.tile_matmul(DLs, wp.tile_transpose(Z), DQ, 1.0, 0.0)
                wp.tile_store(dq_out[tile], DQ)
                wp.tile_matmul(wp.tile_transpose(Qb), DLs, Z, 1.0, 0.0)  # Z = dL/dphi
                wp.tile_matmul(Z, wp.tile_transpose(YH), acc_dW3)
                acc_db3 += wp.tile_sum(Z, axis=1)
                # -> a2 -> W2, b2
                wp.tile_matmul(wp.tile_transpose(W3), Z, YH, 1.0, 0.0)  # YH = dL/dh2
                for r in range(H2 // R2):  # YH = dL/da2
                    wp.tile_assign(
                        YH,
                        wp.tile_map(
                            gelu_grad,
                            wp.tile_view(YA, offset=(r * R2, 0), shape=(R2, M)),
                            wp.tile_view(YH, offset=(r * R2, 0), shape=(R2, M)),
                        ),
                        offset=(r * R2, 0),
                    )
                wp.tile_matmul(YH, wp.tile_transpose(XH), acc_dW2)
                acc_db2 += wp.tile_sum(YH, axis=1)
                # -> a1 -> Wpe, b1, G
                wp.tile_matmul(wp.tile_transpose(W2), YH, XH, 1.0, 0.0)  # XH = dL/dh1
                for r in range(H1 // R1):  # XH = dL/da1
                    wp.tile_assign(
                        XH,
                        wp.tile_map(
                            gelu_grad,
                            wp.tile_view(XA, offset=(r * R1, 0), shape=(R1, M)),
                            wp.tile_view(XH, offset=(r * R1, 0), shape=(R1, M)),
                        ),
                        offset=(r * R1, 0),
                    )
                wp.tile_matmul(XH, wp.tile_transpose(PEs), acc_dWpe)
                acc_db1 += wp.tile_sum(XH, axis=1)
                if store_da1 != 0:
                    wp.tile_store(da1_out[b], wp.tile_transpose(XH), offset=(v0, 0))
                else:
                    if wp.static(M == 1):
                        da1 = wp.untile(XH)
                        for c in range(H1):
                            for k in range(NCORNER):
                                if wts[k] != 0.0:
                                    wp.atomic_add(grad_G_out, offs[k] + c, wts[k] * da1[c])
                    else:
                        for m in range(M):
                            g = wp.tile_extract(XH, lane, m)
                            for k in range(NCORNER):
                                wt = wp.tile_extract(WT, k, m)
                                if wt != 0.0:
                                    wp.atomic_add(grad_G_out, wp.tile_extract(OFF, k, m) + lane, wt * g)
        wp.tile_store(dW3_out[blk], acc_dW3)
        wp.tile_store(dW2_out[blk], acc_dW2)
        wp.tile_store(dWpe_out[blk], acc_dWpe)
        wp.tile_store(db3_out[blk], acc_db3)
        wp.tile_store(db2_out[blk], acc_db2)
        wp.tile_store(db1_out[blk], acc_db1)

    return fused_forward, fused_backward


def _tiling(device, B: int, V: int, h1: int, per_sm: int) -> tuple[int, int, int, int, int]:
    """(block, tiles_per_b, n_tiles, n_blocks, n_iter): M = block candidates per tile, persistent blocks."""
    block = h1 if device.is_cuda or CPU_TILE_BLOCKS else 1
    tiles_per_b = (V + block - 1) // block
    n_tiles = B * tiles_per_b
    n_blocks = min(n_tiles, per_sm * device.sm_count if device.is_cuda else CPU_BLOCKS)
    return block, tiles_per_b, n_tiles, n_blocks, (n_tiles + n_blocks - 1) // n_blocks


def backward_sizes(device: wp.context.Device, B: int, V: int, h1: int) -> tuple[int, int]:
    """(n_blocks, n_tiles): leading sizes of the per-block weight and per-tile query gradient partials."""
    _, _, n_tiles, n_blocks, _ = _tiling(device, B, V, h1, BLOCKS_PER_SM_BACKWARD)
    return n_blocks, n_tiles


def fused_forward(
    points: wp.array3d,
    z: wp.array2d,
    valid: wp.array2d,
    K: wp.array4d,
    T_w2c: wp.array4d,
    G: wp.array,
    map_size: tuple[int, int],
    image_size: tuple[int, int],
    z_lo: float,
    z_span: float,
    weights: dict[str, wp.array2d],
    queries: wp.array3d,
    logits: wp.array3d,
) -> None:
    """logits (B, T, V) from the premultiplied maps G (flat channel-last (B, N, h, w, H1)).

    `weights`: b1 (H1, 1), Wpe (H1, PE), W2 (H2, H1), b2 (H2, 1), W3 (OUT, H2), b3 (OUT, 1), contiguous.
    """
    B, V = points.shape[0], points.shape[1]
    N, NQ, OUT = K.shape[1], queries.shape[1], queries.shape[2]
    H1, PE = weights["Wpe"].shape
    H2 = weights["W2"].shape[0]
    block, tiles_per_b, n_tiles, n_blocks, n_iter = _tiling(points.device, B, V, H1, BLOCKS_PER_SM_FORWARD)
    fwd, _ = fused_kernels(N, H1, H2, OUT, PE, NQ, block)
    h, w = map_size
    H, W = image_size
    wp.launch(
        fwd,
        dim=n_blocks * block,
        inputs=[points, z, valid, K, T_w2c, G, w, h, float(W), float(H), z_lo, z_span, weights["b1"],
                weights["Wpe"], weights["W2"], weights["b2"], weights["W3"], weights["b3"], queries, n_tiles,
                tiles_per_b, n_blocks, n_iter],
        outputs=[logits],
        block_dim=block,
        device=points.device,
    )  # fmt: skip


def fused_backward(
    points: wp.array3d,
    z: wp.array2d,
    valid: wp.array2d,
    K: wp.array4d,
    T_w2c: wp.array4d,
    G: wp.array,
    map_size: tuple[int, int],
    image_size: tuple[int, int],
    z_lo: float,
    z_span: float,
    weights: dict[str, wp.array2d],
    queries: wp.array3d,
    grad_logits: wp.array3d,
    store_da1: bool,
    grad_G: wp.array,
    da1: wp.array3d,
    partials: dict[str, wp.array],
) -> None:
    """Backward of `fused_forward`.

    Outputs: grad_G (flat like G, zeroed first; atomics) unless `store_da1`, then da1 (B, V, H1) = dL/d(first
    pre-activation) for the binned scatter; partials (leading dim from `backward_sizes`): dWpe (n_blocks, H1, PE),
    db1 (n_blocks, H1), dW2 (n_blocks, H2, H1), db2 (n_blocks, H2), dW3 (n_blocks, OUT, H2), db3 (n_blocks, OUT),
    dq (n_tiles, T, OUT).
    """
    B, V = points.shape[0], points.shape[1]
    N, NQ, OUT = K.shape[1], queries.shape[1], queries.shape[2]
    H1, PE = weights["Wpe"].shape
    H2 = weights["W2"].shape[0]
    block, tiles_per_b, n_tiles, n_blocks, n_iter = _tiling(points.device, B, V, H1, BLOCKS_PER_SM_BACKWARD)
    _, bwd = fused_kernels(N, H1, H2, OUT, PE, NQ, block)
    h, w = map_size
    H, W = image_size
    wp.launch(
        bwd,
        dim=n_blocks * block,
        inputs=[points, z, valid, K, T_w2c, G, w, h, float(W), float(H), z_lo, z_span, weights["b1"],
                weights["Wpe"], weights["W2"], weights["b2"], weights["W3"], weights["b3"], queries, grad_logits,
                n_tiles, tiles_per_b, n_blocks, n_iter, int(store_da1)],
        outputs=[grad_G, da1, partials["dWpe"], partials["db1"], partials["dW2"], partials["db2"], partials["dW3"],
                 partials["db3"], partials["dq"]],
        block_dim=block,
        device=points.device,
    )  # fmt: skip
