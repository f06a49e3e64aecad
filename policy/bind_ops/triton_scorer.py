"""The factored scorer's per-candidate part as one Triton kernel per direction (backend "triton").

What it computes is `factored.score_volume`'s chunk: for every candidate l of view n (two views, the other one m),

    a1 = a_own[b, n, pixel(l)] + a_pe[b, n, height(l)] + s_l W_m^T      (s_l: view m's maps sampled at l, C)
    h1 = gelu(a1),  h2 = gelu(h1 W2^T + b2),  logit[t] = h2 . Qw[b, t] + Qb[b, t]

with the first layer's own-view and height terms and the folded last layer precomputed by torch (`factored._terms`).
A program owns `TUNING["block"]` pixels of one (sample, view) and walks the D heights of their rays, so the a1, h1
and h2 tiles stay in registers, the three GEMMs run on tensor cores (`tl.dot` on bf16 operands under a bf16
autocast, float32 accumulators), and neither (B, V, H1) nor (B, V, H2) is ever written. The backward recomputes
the forward per tile; the own-view term's gradient is summed over the heights in registers and written once (a
program owns its pixels); the height term's, the weights' and the queries' gradients are summed per program and
added with atomics; the maps' gradient is scattered to the four bilinear corners with float32 atomics (so not
bit-reproducible run to run).

Shapes (all contiguous, float32 unless said):
    a_own (B, N, PP, H1) [any float], a_pe (B, N, D, H1), maps (B, N, h, w, C) channel-last,
    xy (B, V, 2): each candidate's pixel coordinates in the other view's map (align_corners=False; out of the map
    samples zero), Wt (N, C, H1): view m's first-layer weight transposed, W2t (H1, H2), b2 (H2),
    Qt (B, H2, TP), Qb (B, TP): the folded queries padded to TP >= 16 steps with zeros,
    logits (B, T, V) with V = N * D * PP ordered (view, height, pixel).

Tensor-core shapes: C, H1, H2 powers of two >= 16 (`check_dims`). On the CPU the kernels run only under Triton's
interpreter (TRITON_INTERPRET=1, float32 dots only: its bfloat16 emulation is wrong), which the tests use.
"""

from __future__ import annotations

import triton
import triton.language as tl

from bindgen.errors import ConfigError

DEFAULT_TUNING = {"block": 64, "warps": 4}
TUNING = dict(DEFAULT_TUNING)
"""Pixels per program (one tile of candidates per height; a power of two >= 16) and warps per program, of both
kernels. Measured on an H200 (2026-12-24, bf16, forward + backward, B16 P56 / B64 P32): 64 and 4 warps 12.38 /
13.57 ms, 8 warps 15.05 / 17.44, tiles of 128 (8 warps) 12.72 / 13.75, of 32 (4 warps) 15.30 / 18.23
(docs/kernels.md); `bench/scorer.py`'s triton_bf16_* cases set others to compare them."""


def check_dims(C: int, H1: int, H2: int) -> None:
    """Refuses widths the tensor-core dots cannot tile (tl.dot needs powers of two >= 16)."""
    for name, n in (("feature dim", C), ("first hidden width", H1), ("second hidden width", H2)):
        if n < 16 or n & (n - 1):
            raise ConfigError(f"backend 'triton': the {name} must be a power of two >= 16, got {n}; use 'factored'")


@triton.jit
def _gelu(x):
    return 0.5 * x * (1.0 + tl.math.erf(x * 0.7071067811865476))


@triton.jit
def _gelu_grad(x):
    return 0.5 * (1.0 + tl.math.erf(x * 0.7071067811865476)) + x * 0.3989422804014327 * tl.exp(-0.5 * x * x)


@triton.jit
def _mm(a, b, BF16: tl.constexpr):
    """a @ b with a float32 accumulator: bf16 operands (tensor cores), or float32 ones with exact products (no TF32)."""
    if BF16:
        return tl.dot(a.to(tl.bfloat16), b.to(tl.bfloat16))
    else:
        return tl.dot(a, b, input_precision="ieee")


@triton.jit
def _corner(xy_x, xy_y, DX: tl.constexpr, DY: tl.constexpr, h, w, rows_ok):
    """One bilinear corner of every row: flat pixel index (clamped), weight (zero outside the map)."""
    x0 = tl.floor(xy_x)
    y0 = tl.floor(xy_y)
    fx = xy_x - x0
    fy = xy_y - y0
    xi = x0 + DX
    yi = y0 + DY
    wx = fx if DX == 1 else 1.0 - fx
    wy = fy if DY == 1 else 1.0 - fy
    inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1) & rows_ok
    flat = tl.minimum(tl.maximum(yi, 0.0), h - 1.0).to(tl.int32) * w + tl.minimum(tl.maximum(xi, 0.0), w - 1.0).to(
        tl.int32)
    return flat, tl.where(inside, wx * wy, 0.0), inside


@triton.jit
def _tile_forward(a_own_t, ape_ptr, maps_ptr, xy_ptr, wt_m, w2t, b2, d, v0, rows, rows_ok, cols_c, cols_h1, h, w,
                  map_base, C: tl.constexpr, H1: tl.constexpr, BLOCK: tl.constexpr, BF16: tl.constexpr):
    """One height's tile: the other view's sample s (BLOCK, C) at pixel coordinates (x, y), the pre-activations
    a1 (BLOCK, H1) and z2 (BLOCK, H2)."""
    v = v0 + rows
    x = tl.load(xy_ptr + v * 2, mask=rows_ok, other=-8.0)
    y = tl.load(xy_ptr + v * 2 + 1, mask=rows_ok, other=-8.0)
    s = tl.zeros((BLOCK, C), dtype=tl.float32)
    for k in tl.static_range(4):
        flat, wt, inside = _corner(x, y, k % 2, k // 2, h, w, rows_ok)
        vals = tl.load(maps_ptr + map_base + flat[:, None] * C + cols_c[None, :], mask=inside[:, None], other=0.0)
        s += vals * wt[:, None]
    a_pe = tl.load(ape_ptr + d * H1 + cols_h1)
    a1 = a_own_t + a_pe[None, :] + _mm(s, wt_m, BF16)
    z2 = _mm(_gelu(a1), w2t, BF16) + b2[None, :]
    return s, a1, z2, x, y


@triton.jit
def _program(a_own_ptr, wt_ptr, w2t_ptr, b2_ptr, qt_ptr, N, PP, C: tl.constexpr, H1: tl.constexpr,
             H2: tl.constexpr, TP: tl.constexpr, BLOCK: tl.constexpr):
    """This program's (sample, view) bn = (b, n), the other view m, its pixel rows (and which are real), and what
    it reads once: its own-view terms (BLOCK, H1), view m's first-layer weight (C, H1), the second layer (H1, H2),
    (H2,) and its sample's folded queries (H2, TP)."""
    bn = tl.program_id(0)
    b = bn // N
    n = bn % N
    m = 1 - n
    rows = tl.program_id(1) * BLOCK + tl.arange(0, BLOCK)
    rows_ok = rows < PP
    cols_c = tl.arange(0, C)
    cols_h1 = tl.arange(0, H1)
    cols_h2 = tl.arange(0, H2)
    cols_t = tl.arange(0, TP)
    a_own_t = tl.load(a_own_ptr + (bn * PP + rows[:, None]) * H1 + cols_h1[None, :], mask=rows_ok[:, None],
                      other=0.0).to(tl.float32)
    wt_m = tl.load(wt_ptr + m * C * H1 + cols_c[:, None] * H1 + cols_h1[None, :])
    w2t = tl.load(w2t_ptr + cols_h1[:, None] * H2 + cols_h2[None, :])
    b2 = tl.load(b2_ptr + cols_h2)
    qt = tl.load(qt_ptr + b * H2 * TP + cols_h2[:, None] * TP + cols_t[None, :])
    return bn, b, n, m, rows, rows_ok, a_own_t, wt_m, w2t, b2, qt


@triton.jit
def _score_fwd(
    # In:
    a_own_ptr, a_pe_ptr, maps_ptr, xy_ptr, wt_ptr, w2t_ptr, b2_ptr, qt_ptr, qb_ptr,
    # Out:
    out_ptr,
    # sizes:
    N, PP, T, h, w,
    D: tl.constexpr, C: tl.constexpr, H1: tl.constexpr, H2: tl.constexpr, TP: tl.constexpr, BLOCK: tl.constexpr,
    BF16: tl.constexpr,
):
    bn, b, n, m, rows, rows_ok, a_own_t, wt_m, w2t, b2, qt = _program(a_own_ptr, wt_ptr, w2t_ptr, b2_ptr, qt_ptr, N,
                                                                      PP, C, H1, H2, TP, BLOCK)
    cols_c = tl.arange(0, C)
    cols_h1 = tl.arange(0, H1)
    cols_t = tl.arange(0, TP)
    V = N * D * PP
    qb = tl.load(qb_ptr + b * TP + cols_t)
    map_base = (b * N + m) * h * w * C
    xy_b = xy_ptr + b * V * 2
    ape_bn = a_pe_ptr + bn * D * H1
    out_mask = rows_ok[:, None] & (cols_t[None, :] < T)
    for d in range(D):
        v0 = (n * D + d) * PP
        s, a1, z2, _, _ = _tile_forward(a_own_t, ape_bn, maps_ptr, xy_b, wt_m, w2t, b2, d, v0, rows, rows_ok,
                                        cols_c, cols_h1, h, w, map_base, C, H1, BLOCK, BF16)
        logits = _mm(_gelu(z2), qt, BF16) + qb[None, :]
        tl.store(out_ptr + b * T * V + cols_t[None, :] * V + (v0 + rows)[:, None], logits, mask=out_mask)


@triton.jit
def _score_bwd(
    # In:
    a_own_ptr, a_pe_ptr, maps_ptr, xy_ptr, wt_ptr, w2t_ptr, b2_ptr, qt_ptr, grad_ptr,
    # Out (zeroed by the caller, except d_a_own, which every program writes for its pixels):
    d_a_own_ptr, d_a_pe_ptr, d_maps_ptr, d_wt_ptr, d_w2t_ptr, d_b2_ptr, d_qt_ptr, d_qb_ptr,
    # sizes:
    N, PP, T, h, w,
    D: tl.constexpr, C: tl.constexpr, H1: tl.constexpr, H2: tl.constexpr, TP: tl.constexpr, BLOCK: tl.constexpr,
    BF16: tl.constexpr,
):
    bn, b, n, m, rows, rows_ok, a_own_t, wt_m, w2t, b2, qt = _program(a_own_ptr, wt_ptr, w2t_ptr, b2_ptr, qt_ptr, N,
                                                                      PP, C, H1, H2, TP, BLOCK)
    cols_c = tl.arange(0, C)
    cols_h1 = tl.arange(0, H1)
    cols_h2 = tl.arange(0, H2)
    cols_t = tl.arange(0, TP)
    V = N * D * PP
    map_base = (b * N + m) * h * w * C
    xy_b = xy_ptr + b * V * 2
    ape_bn = a_pe_ptr + bn * D * H1
    g_mask = rows_ok[:, None] & (cols_t[None, :] < T)

    d_own = tl.zeros((BLOCK, H1), dtype=tl.float32)
    d_wt = tl.zeros((C, H1), dtype=tl.float32)
    d_w2t = tl.zeros((H1, H2), dtype=tl.float32)
    d_b2 = tl.zeros((H2,), dtype=tl.float32)
    d_qt = tl.zeros((H2, TP), dtype=tl.float32)
    d_qb = tl.zeros((TP,), dtype=tl.float32)
    for d in range(D):
        v0 = (n * D + d) * PP
        s, a1, z2, x, y = _tile_forward(a_own_t, ape_bn, maps_ptr, xy_b, wt_m, w2t, b2, d, v0, rows, rows_ok,
                                        cols_c, cols_h1, h, w, map_base, C, H1, BLOCK, BF16)
        h1 = _gelu(a1)
        h2 = _gelu(z2)
        g = tl.load(grad_ptr + b * T * V + cols_t[None, :] * V + (v0 + rows)[:, None], mask=g_mask, other=0.0)
        d_qt += _mm(tl.trans(h2), g, BF16)
        d_qb += tl.sum(g, axis=0)
        dz2 = _mm(g, tl.trans(qt), BF16) * _gelu_grad(z2)
        d_w2t += _mm(tl.trans(h1), dz2, BF16)
        d_b2 += tl.sum(dz2, axis=0)
        da1 = _mm(dz2, tl.trans(w2t), BF16) * _gelu_grad(a1)
        da1 = tl.where(rows_ok[:, None], da1, 0.0)
        d_own += da1
        tl.atomic_add(d_a_pe_ptr + bn * D * H1 + d * H1 + cols_h1, tl.sum(da1, axis=0))
        d_wt += _mm(tl.trans(s), da1, BF16)
        ds = _mm(da1, tl.trans(wt_m), BF16)
        for k in tl.static_range(4):
            flat, wt, inside = _corner(x, y, k % 2, k // 2, h, w, rows_ok)
            tl.atomic_add(d_maps_ptr + map_base + flat[:, None] * C + cols_c[None, :], ds * wt[:, None],
                          mask=inside[:, None])
    tl.store(d_a_own_ptr + (bn * PP + rows[:, None]) * H1 + cols_h1[None, :], d_own, mask=rows_ok[:, None])
    tl.atomic_add(d_wt_ptr + m * C * H1 + cols_c[:, None] * H1 + cols_h1[None, :], d_wt)
    tl.atomic_add(d_w2t_ptr + cols_h1[:, None] * H2 + cols_h2[None, :], d_w2t)
    tl.atomic_add(d_b2_ptr + cols_h2, d_b2)
    tl.atomic_add(d_qt_ptr + b * H2 * TP + cols_h2[:, None] * TP + cols_t[None, :], d_qt)
    tl.atomic_add(d_qb_ptr + b * TP + cols_t, d_qb)


def launch_forward(a_own, a_pe, maps, xy, Wt, W2t, b2, Qt, Qb, out, T: int, bf16: bool) -> None:
    """Writes the logits (B, T, V) of the valid and invalid candidates alike into `out` (see the module doc)."""
    B, N, PP, H1 = a_own.shape
    D, (h, w, C), H2, TP = a_pe.shape[2], maps.shape[2:], W2t.shape[1], Qt.shape[2]
    block, warps = TUNING["block"], TUNING["warps"]
    grid = (B * N, triton.cdiv(PP, block))
    _score_fwd[grid](a_own, a_pe, maps, xy, Wt, W2t, b2, Qt, Qb, out, N, PP, T, h, w, D=D, C=C, H1=H1, H2=H2, TP=TP,
                     BLOCK=block, BF16=bf16, num_warps=warps)


def launch_backward(a_own, a_pe, maps, xy, Wt, W2t, b2, Qt, grad, grads, T: int, bf16: bool) -> None:
    """Adds the gradients into `grads` = (d_a_own, d_a_pe, d_maps, d_Wt, d_W2t, d_b2, d_Qt, d_Qb); all but d_a_own
    must be zero on entry."""
    B, N, PP, H1 = a_own.shape
    D, (h, w, C), H2, TP = a_pe.shape[2], maps.shape[2:], W2t.shape[1], Qt.shape[2]
    block, warps = TUNING["block"], TUNING["warps"]
    grid = (B * N, triton.cdiv(PP, block))
    _score_bwd[grid](a_own, a_pe, maps, xy, Wt, W2t, b2, Qt, grad, *grads, N, PP, T, h, w, D=D, C=C, H1=H1, H2=H2,
                     TP=TP, BLOCK=block, BF16=bf16, num_warps=warps)
