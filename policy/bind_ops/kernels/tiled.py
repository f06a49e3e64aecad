"""The factored BIND scorer in Warp tiles: one kernel per direction, hidden activations on chip, GEMMs on tensor cores.

`policy.bind_ops.factored` splits the first layer along the candidate volume's structure (view n, height d,
pixel p of a P x P grid):

    a1[b, n, d, p] = A_own[b, n, p] + A_pe[b, n, d] + W1_m F_m(u_m(x[b, n, d, p]))     (m = 1 - n, two views)

with the own-view term per ray and the height term per plane computed by torch (small GEMMs), and folds the last
layer into the queries (logit = h2 . Qw[b, t] + Qb[b, t]). What is left per candidate, the other view's bilinear
sample, its (C -> H1) GEMM, GELU, the (H1 -> H2) GEMM, GELU and the (H2 -> T) GEMM, runs here in one kernel: a
block owns M pixels of one (sample, view) and walks the D heights of their rays, so the own-view tile is loaded
once and its gradient accumulated on chip; activations are (features, M) tiles (feature-major: thread `lane`
owns candidate `lane` for the per-candidate work, `wp.tile` / `wp.untile` move columns between threads and
tiles). GEMM operands are cast to `CDT` (bf16 on CUDA: tensor cores through cuBLASDx; float32 for the exactness
tests) and accumulate in float32.

Forward writes the raw logits (B, T, V) (torch masks the invalid ones, so their gradient is zero). Its fused
cross-entropy variant (`ce=True`, the training loss) writes none: each lane keeps, over its ray's D candidates
and per chunk step, the running max of the masked logits (invalid candidates at INVALID_LOGIT, as the caller's
mask), the sum of exp(logit - max) and the first candidate at the max, stored per ray (B, T, N * P2, 32x fewer
values than the logits) for torch to combine in a fixed order into the log-sum-exp and the argmax, and the
target's logit (B, T). Its backward recomputes the logits on chip (one more T x H2 x M GEMM per tile) and takes
dL/dlogit = grad_ce * (softmax - one-hot) there, zero for invalid candidates. Backward
recomputes each tile's activations from its inputs and writes, per block, partial gradients reduced by torch in
a fixed order (W1 of the other view, W2, b2, the folded queries, the height term); the own-view gradient is
stored once per block (each pixel belongs to one block); the feature-map gradient of the other view is added
with float atomics (its order, and so its last bits, vary run to run on CUDA, as grid_sample's do).

Shapes (B samples, N = 2 views, P2 = P * P pixels, D heights, V = N * D * P2, C channels, H1 / H2 hidden,
T chunk steps; every array float32 and contiguous):

    points (B, V, 3) [m]; K (B, N, 3, 3) [px]; T_w2c (B, N, 4, 4); feats_cl (B * N * h * w * C,) channel-last
    a_own (B * N, H1, P2); a_pe (B * N, D, H1); W1o (N, H1, C); W2 (H2, H1); b2 (H2, 1)
    Qw (B, T, H2); Qb (B, T, 1); logits (B, T, V); W1o, W2 and Qw in the GEMM dtype (bf16 or float32)
    cross-entropy variant: valid (B, V) uint8; target (B, T) int32; pmax, psum (B, T, N * P2); parg (B, T, N * P2)
    int32; tlogit (B, T); lse, grad_ce (B, T)
    partials, per block (n_blocks = B * N * ceil(P2 / M)): dW1o (n_blocks, H1, C), dW2 (n_blocks, H2, H1),
    db2 (n_blocks, H2), dQw (n_blocks, T, H2), dQb (n_blocks, T), dA_pe (n_blocks, D, H1)
"""

from __future__ import annotations

import warp as wp

from policy.bind_ops.kernels.fused import INVALID_LOGIT, gelu, gelu_grad
from policy.bind_ops.kernels.geometry import bilinear_weights, corner_inside, load_mat33, load_rt, map_coords

N_VIEWS = 2
"""The views the kernels handle (the tasks' two cameras); other counts keep the torch factored path."""
FLT_BIG = wp.constant(3.0e38)

_CACHE: dict[tuple, tuple] = {}


def tiled_kernels(c: int, h1: int, h2: int, n_steps: int, n_heights: int, block: int, bf16: bool, ce: bool = False):
    """(forward, backward) kernels for C channels, hidden sizes (h1, h2), T chunk steps, D heights, a block of
    `block` threads (= pixels per tile), bf16 (True) or float32 GEMM operands and the logits (ce False) or the
    fused cross-entropy (ce True: see the module docstring); compiled once per key."""
    key = (c, h1, h2, n_steps, n_heights, block, bf16, ce)
    if key not in _CACHE:
        _CACHE[key] = _build(*key)
    return _CACHE[key]


def _build(C: int, H1: int, H2: int, T: int, D: int, M: int, bf16: bool, CE: bool):
    CDT = wp.bfloat16 if bf16 else wp.float32
    vec_c = wp.types.vector(length=C, dtype=float)
    vec_t = wp.types.vector(length=T, dtype=float)
    vec_ti = wp.types.vector(length=T, dtype=int)
    options = {"enable_backward": False, "block_dim": M, "enable_mathdx_gemm": bf16, "max_unroll": 8}

    def kernel(f):
        return wp.kernel(f, enable_backward=False, module="unique", module_options=options)

    @wp.func
    def other_sample(
        points_in: wp.array3d(dtype=float),
        K_in: wp.array4d(dtype=float),
        T_in: wp.array4d(dtype=float),
        feats_in: wp.array(dtype=float),
        b: int,
        m: int,
        v: int,
        active: bool,
        map_w: int,
        map_h: int,
        img_w: float,
        img_h: float,
    ):
        """The bilinear, zero-padded sample (C channels) of view m's map at candidate v's projection, and the
        corners' flat channel-0 offsets and weights (weight 0: outside the map or an inactive lane)."""
        p = wp.vec3(points_in[b, v, 0], points_in[b, v, 1], points_in[b, v, 2])
        co = map_coords(load_mat33(K_in, b, m), load_rt(T_in, b, m), p, img_w, img_h, map_w, map_h)
        w4 = bilinear_weights(co[0], co[1])
        x0 = int(wp.floor(co[0]))
        y0 = int(wp.floor(co[1]))
        base = (b * N_VIEWS + m) * map_h
        s = vec_c()
        offs = wp.vec4i()
        wts = wp.vec4()
        for k in range(4):
            x = x0 + k % 2
            y = y0 + k // 2
            if active and co[2] > 0.5 and corner_inside(x, y, map_w, map_h):
                off = ((base + y) * map_w + x) * C
                offs[k] = off
                wts[k] = w4[k]
                for ch in range(C):
                    s[ch] += w4[k] * feats_in[off + ch]
        return s, offs, wts

    @wp.func
    def block_index(blk: int, tiles: int):
        """(sample, view, first pixel) of block `blk`."""
        b = blk // (N_VIEWS * tiles)
        n = (blk // tiles) % N_VIEWS
        return b, n, (blk % tiles) * M

    @kernel
    def tiled_forward(
        # In:
        points_in: wp.array3d(dtype=float),
        K_in: wp.array4d(dtype=float),
        T_in: wp.array4d(dtype=float),
        feats_in: wp.array(dtype=float),
        map_w: int,
        map_h: int,
        img_w: float,
        img_h: float,
        a_own_in: wp.array3d(dtype=float),
        a_pe_in: wp.array3d(dtype=float),
        W1o_in: wp.array3d(dtype=CDT),
        W2_in: wp.array2d(dtype=CDT),
        b2_in: wp.array2d(dtype=float),
        Qw_in: wp.array3d(dtype=CDT),
        Qb_in: wp.array3d(dtype=float),
        n_pix: int,
        tiles: int,
        valid_in: wp.array2d(dtype=wp.uint8),
        target_in: wp.array2d(dtype=int),
        # Out:
        logits_out: wp.array3d(dtype=float),
        pmax_out: wp.array3d(dtype=float),
        psum_out: wp.array3d(dtype=float),
        parg_out: wp.array3d(dtype=int),
        tlogit_out: wp.array2d(dtype=float),
    ):
        blk, lane = wp.tid()
        b, n, p0 = block_index(blk, tiles)
        m = 1 - n
        p = p0 + lane
        active = p < n_pix
        pc = wp.min(p, n_pix - 1)
        OWN = wp.tile_load(a_own_in[b * N_VIEWS + n], shape=(H1, M), offset=(0, p0), storage="shared")
        W1o = wp.tile_load(W1o_in[m], shape=(H1, C), storage="shared")
        W2 = wp.tile_load(W2_in, shape=(H2, H1), storage="shared")
        Qw = wp.tile_load(Qw_in[b], shape=(T, H2), storage="shared")
        B2 = wp.tile_broadcast(wp.tile_load(b2_in, shape=(H2, 1), storage="shared"), shape=(H2, M))
        QB = wp.tile_broadcast(wp.tile_load(Qb_in[b], shape=(T, 1), storage="shared"), shape=(T, M))
        # cross-entropy: this lane's running max, sum of exp(logit - max) and argmax over its ray's D candidates
        run_max = vec_t()
        run_sum = vec_t()
        run_arg = vec_ti()
        for t in range(T):
            run_max[t] = -FLT_BIG
        for d in range(D):
            v = (n * D + d) * n_pix + pc
            s, offs, wts = other_sample(points_in, K_in, T_in, feats_in, b, m, v, active, map_w, map_h, img_w, img_h)
            PE = wp.tile_broadcast(
                wp.tile_transpose(wp.tile_load(a_pe_in[b * N_VIEWS + n], shape=(1, H1), offset=(d, 0))), shape=(H1, M)
            )
            A1 = wp.tile_map(wp.add, OWN, PE)
            wp.tile_matmul(W1o, wp.tile_astype(wp.tile(s), CDT), A1)
            A2 = wp.tile_map(wp.add, B2, wp.tile_zeros(shape=(H2, M), dtype=float))
            wp.tile_matmul(W2, wp.tile_astype(wp.tile_map(gelu, A1), CDT), A2)
            L = wp.tile_map(wp.add, QB, wp.tile_zeros(shape=(T, M), dtype=float))
            wp.tile_matmul(Qw, wp.tile_astype(wp.tile_map(gelu, A2), CDT), L)
            lv = wp.untile(L)
            if active:
                if wp.static(CE):
                    ok = valid_in[b, v] != wp.uint8(0)
                    for t in range(T):
                        lt = wp.where(ok, lv[t], INVALID_LOGIT)  # as the caller's mask: finite, so it takes ~0 mass
                        if lt > run_max[t]:
                            run_sum[t] = run_sum[t] * wp.exp(run_max[t] - lt) + 1.0
                            run_max[t] = lt
                            run_arg[t] = v
                        else:
                            run_sum[t] += wp.exp(lt - run_max[t])
                        if v == target_in[b, t]:
                            tlogit_out[b, t] = lt
                else:
                    for t in range(T):
                        logits_out[b, t, v] = lv[t]
        if wp.static(CE):
            if active:
                for t in range(T):
                    pmax_out[b, t, n * n_pix + p] = run_max[t]
                    psum_out[b, t, n * n_pix + p] = run_sum[t]
                    parg_out[b, t, n * n_pix + p] = run_arg[t]

    @kernel
    def tiled_backward(
        # In:
        points_in: wp.array3d(dtype=float),
        K_in: wp.array4d(dtype=float),
        T_in: wp.array4d(dtype=float),
        feats_in: wp.array(dtype=float),
        map_w: int,
        map_h: int,
        img_w: float,
        img_h: float,
        a_own_in: wp.array3d(dtype=float),
        a_pe_in: wp.array3d(dtype=float),
        W1o_in: wp.array3d(dtype=CDT),
        W2_in: wp.array2d(dtype=CDT),
        b2_in: wp.array2d(dtype=float),
        Qw_in: wp.array3d(dtype=CDT),
        Qb_in: wp.array3d(dtype=float),
        n_pix: int,
        tiles: int,
        grad_logits_in: wp.array3d(dtype=float),
        valid_in: wp.array2d(dtype=wp.uint8),
        target_in: wp.array2d(dtype=int),
        lse_in: wp.array2d(dtype=float),
        grad_ce_in: wp.array2d(dtype=float),
        # Out:
        grad_feats_out: wp.array(dtype=float),
        d_own_out: wp.array3d(dtype=float),
        d_pe_out: wp.array3d(dtype=float),
        dW1o_out: wp.array3d(dtype=float),
        dW2_out: wp.array3d(dtype=float),
        db2_out: wp.array2d(dtype=float),
        dQw_out: wp.array3d(dtype=float),
        dQb_out: wp.array2d(dtype=float),
    ):
        blk, lane = wp.tid()
        b, n, p0 = block_index(blk, tiles)
        m = 1 - n
        p = p0 + lane
        active = p < n_pix
        pc = wp.min(p, n_pix - 1)
        OWN = wp.tile_load(a_own_in[b * N_VIEWS + n], shape=(H1, M), offset=(0, p0), storage="shared")
        W1o = wp.tile_load(W1o_in[m], shape=(H1, C), storage="shared")
        W2 = wp.tile_load(W2_in, shape=(H2, H1), storage="shared")
        Qw = wp.tile_load(Qw_in[b], shape=(T, H2), storage="shared")
        B2 = wp.tile_broadcast(wp.tile_load(b2_in, shape=(H2, 1), storage="shared"), shape=(H2, M))
        QB = wp.tile_broadcast(wp.tile_load(Qb_in[b], shape=(T, 1), storage="shared"), shape=(T, M))
        W1oT = wp.tile_transpose(W1o)
        W2T = wp.tile_transpose(W2)
        QwT = wp.tile_transpose(Qw)
        # this block's gradient accumulators (float32, stored once after the last height)
        D_OWN = wp.tile_zeros(shape=(H1, M), dtype=float, storage="shared")
        D_W1o = wp.tile_zeros(shape=(H1, C), dtype=float, storage="shared")
        D_W2 = wp.tile_zeros(shape=(H2, H1), dtype=float, storage="shared")
        D_QW = wp.tile_zeros(shape=(T, H2), dtype=float, storage="shared")
        D_B2 = wp.tile_zeros(shape=H2, dtype=float)
        D_QB = wp.tile_zeros(shape=T, dtype=float)
        for d in range(D):
            v = (n * D + d) * n_pix + pc
            s, offs, wts = other_sample(points_in, K_in, T_in, feats_in, b, m, v, active, map_w, map_h, img_w, img_h)
            S = wp.tile_astype(wp.tile(s), CDT)
            PE = wp.tile_broadcast(
                wp.tile_transpose(wp.tile_load(a_pe_in[b * N_VIEWS + n], shape=(1, H1), offset=(d, 0))), shape=(H1, M)
            )
            # recompute the forward
            A1 = wp.tile_map(wp.add, OWN, PE)
            wp.tile_matmul(W1o, S, A1)
            H1c = wp.tile_astype(wp.tile_map(gelu, A1), CDT)
            A2 = wp.tile_map(wp.add, B2, wp.tile_zeros(shape=(H2, M), dtype=float))
            wp.tile_matmul(W2, H1c, A2)
            H2c = wp.tile_astype(wp.tile_map(gelu, A2), CDT)
            # dL/dlogits of this tile's candidates (zero for inactive lanes)
            g = vec_t()
            if wp.static(CE):  # d ce[b, t] / d logit = softmax - one-hot (zero for invalid candidates)
                L = wp.tile_map(wp.add, QB, wp.tile_zeros(shape=(T, M), dtype=float))
                wp.tile_matmul(Qw, H2c, L)
                lv = wp.untile(L)
                if active:
                    if valid_in[b, v] != wp.uint8(0):
                        for t in range(T):
                            hot = wp.where(v == target_in[b, t], 1.0, 0.0)
                            g[t] = grad_ce_in[b, t] * (wp.exp(lv[t] - lse_in[b, t]) - hot)
            else:
                if active:
                    for t in range(T):
                        g[t] = grad_logits_in[b, t, v]
            DL = wp.tile(g)
            DLc = wp.tile_astype(DL, CDT)
            wp.tile_matmul(DLc, wp.tile_transpose(H2c), D_QW)
            D_QB += wp.tile_sum(DL, axis=1)
            DH2 = wp.tile_zeros(shape=(H2, M), dtype=float)
            wp.tile_matmul(QwT, DLc, DH2)
            DA2 = wp.tile_map(gelu_grad, A2, DH2)
            DA2c = wp.tile_astype(DA2, CDT)
            wp.tile_matmul(DA2c, wp.tile_transpose(H1c), D_W2)
            D_B2 += wp.tile_sum(DA2, axis=1)
            DH1 = wp.tile_zeros(shape=(H1, M), dtype=float)
            wp.tile_matmul(W2T, DA2c, DH1)
            DA1 = wp.tile_map(gelu_grad, A1, DH1)
            D_OWN += DA1
            wp.tile_store(d_pe_out[blk], wp.tile_reshape(wp.tile_sum(DA1, axis=1), shape=(1, H1)), offset=(d, 0))
            DA1c = wp.tile_astype(DA1, CDT)
            wp.tile_matmul(DA1c, wp.tile_transpose(S), D_W1o)
            DS = wp.tile_zeros(shape=(C, M), dtype=float)
            wp.tile_matmul(W1oT, DA1c, DS)
            ds = wp.untile(DS)
            for k in range(4):
                if wts[k] != 0.0:
                    for ch in range(C):
                        wp.atomic_add(grad_feats_out, offs[k] + ch, wts[k] * ds[ch])
        wp.tile_store(d_own_out[b * N_VIEWS + n], D_OWN, offset=(0, p0))
        wp.tile_store(dW1o_out[blk], D_W1o)
        wp.tile_store(dW2_out[blk], D_W2)
        wp.tile_store(dQw_out[blk], D_QW)
        wp.tile_store(db2_out[blk], D_B2)
        wp.tile_store(dQb_out[blk], D_QB)

    return tiled_forward, tiled_backward


CUDA_BLOCK = {"forward": 64, "backward": 32}
"""Pixels per tile (= threads per block) on CUDA. Shared memory per block, sm_90 with bf16 GEMMs: the backward's
tiles at 64 pixels came to 246,560 B, over an H100 SM's 232,448 (compiled on the CPU with NVRTC, 2026-12-23)."""
CPU_BLOCK = 1
"""Pixels per tile on the CPU: Warp's CPU tiles run one thread, unless `wp.config.enable_cpu_blocks` (the tests
run the CUDA tiling that way with a block of 16)."""


def block_dim(device, direction: str) -> int:
    """Pixels per tile (= threads per block) of the "forward" or "backward" kernel on `device` (a Warp device)."""
    return CUDA_BLOCK[direction] if device.is_cuda else CPU_BLOCK


def n_blocks(B: int, n_pix: int, M: int) -> tuple[int, int]:
    """(blocks, tiles per (sample, view)) of a launch."""
    tiles = -(-n_pix // M)
    return B * N_VIEWS * tiles, tiles


_DUMMY: dict[tuple, wp.array] = {}


def _dummy(device, dtype, ndim: int) -> wp.array:
    """A one-element array standing in for the other variant's arguments (allocated once per device)."""
    key = (str(device), dtype, ndim)
    if key not in _DUMMY:
        _DUMMY[key] = wp.zeros((1,) * ndim, dtype=dtype, device=device)
    return _DUMMY[key]


def _launch(direction: str, arrays: dict, map_hw, image_size, n_heights: int, bf16: bool, ce: bool, device,
            extra: list, outputs: list) -> None:
    """Launches the "forward" or "backward" kernel (the logits' or the fused cross-entropy's variant) over every
    block: `arrays` holds the inputs of the module docstring (Warp arrays), `extra` the direction's further
    inputs, `outputs` its outputs, in the kernel's order."""
    a = arrays
    B, T, _ = a["Qw"].shape
    H2, H1 = a["W2"].shape
    n_pix = a["a_own"].shape[2]
    M = block_dim(device, direction)
    kernel = tiled_kernels(a["W1o"].shape[2], H1, H2, T, n_heights, M, bf16, ce)[direction == "backward"]
    nb, tiles = n_blocks(B, n_pix, M)
    (h, w), (H, W) = map_hw, image_size
    inputs = [a["points"], a["K"], a["T_w2c"], a["feats"], int(w), int(h), float(W), float(H), a["a_own"], a["a_pe"],
              a["W1o"], a["W2"], a["b2"], a["Qw"], a["Qb"], int(n_pix), int(tiles), *extra]  # fmt: skip
    wp.launch_tiled(kernel, dim=[nb], inputs=inputs, outputs=outputs, block_dim=M, device=device)


def tiled_forward(arrays: dict, map_hw, image_size, n_heights: int, bf16: bool, logits) -> None:
    """Launches the forward: `arrays` holds the inputs of the module docstring (Warp arrays), `logits` the output."""
    dev = logits.device
    no_ce = [_dummy(dev, wp.uint8, 2), _dummy(dev, int, 2)]
    no_out = [_dummy(dev, float, 3), _dummy(dev, float, 3), _dummy(dev, int, 3), _dummy(dev, float, 2)]
    _launch("forward", arrays, map_hw, image_size, n_heights, bf16, False, dev, no_ce, [logits, *no_out])


def tiled_forward_ce(arrays: dict, map_hw, image_size, n_heights: int, bf16: bool, valid, target, outs: dict) -> None:
    """Launches the fused cross-entropy's forward: valid (B, V) uint8, target (B, T) int32 (a candidate index per
    chunk step); `outs` holds pmax, psum (B, T, N * P2) float32, parg (B, T, N * P2) int32 (per ray: the running
    max of its D logits, the sum of their exp(logit - max), the first candidate at the max) and tlogit (B, T)
    (the target's logit). Invalid candidates count with the logit INVALID_LOGIT, as the caller's mask gives them."""
    dev = valid.device
    outputs = [_dummy(dev, float, 3), outs["pmax"], outs["psum"], outs["parg"], outs["tlogit"]]
    _launch("forward", arrays, map_hw, image_size, n_heights, bf16, True, dev, [valid, target], outputs)


_BACKWARD_OUTS = ("grad_feats", "d_own", "d_pe", "dW1o", "dW2", "db2", "dQw", "dQb")


def tiled_backward(arrays: dict, map_hw, image_size, n_heights: int, bf16: bool, grad_logits, outs: dict) -> None:
    """Launches the backward: `outs` holds grad_feats (zeroed), d_own, d_pe, dW1o, dW2, db2, dQw, dQb (module
    docstring shapes)."""
    dev = grad_logits.device
    no_ce = [_dummy(dev, wp.uint8, 2), _dummy(dev, int, 2), _dummy(dev, float, 2), _dummy(dev, float, 2)]
    _launch("backward", arrays, map_hw, image_size, n_heights, bf16, False, dev, [grad_logits, *no_ce],
            [outs[k] for k in _BACKWARD_OUTS])


def tiled_backward_ce(arrays: dict, map_hw, image_size, n_heights: int, bf16: bool, valid, target, lse, grad_ce,
                      outs: dict) -> None:
    """Launches the fused cross-entropy's backward: the gradient of ce[b, t] = lse[b, t] - logit[b, t, target]
    scaled by grad_ce (B, T), from the logits recomputed on chip (valid, target as `tiled_forward_ce`; lse (B, T)
    its log-sum-exp); `outs` as `tiled_backward`."""
    dev = valid.device
    _launch("backward", arrays, map_hw, image_size, n_heights, bf16, True, dev,
            [_dummy(dev, float, 3), valid, target, lse, grad_ce], [outs[k] for k in _BACKWARD_OUTS])
