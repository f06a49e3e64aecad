"""BIND's candidate scorer, factored along the candidate volume's structure (backend "factored").

The candidate volume is V = N * D * P * P points: view n's P x P pixel grid unprojected along its rays to D
heights. The first MLP layer of the scorer is linear in its input [F_1(u_1) | ... | F_N(u_N) | pe(z)], so it
splits into terms that depend on less than a whole candidate:

    a1[b, n, d, j, i] = W1_n F_n(pixel (i, j))          own view: the same for the D heights of a ray
                      + W1_pe pe(z[b, n, d]) + b1       height: the same for the P * P pixels of a plane
                      + sum_{m != n} W1_m F_m(u_m(x))   other views: the only per-candidate gather

(a candidate of view n lies on the ray of its pixel, so it projects back onto that pixel's center). The own-view
term is computed once per ray (D times fewer samples than the generic path), the height term once per
(sample, view, height), and only the other views are sampled per candidate. The last layer folds into the
queries: <q_t, W3 h2 + b3> = h2 . (W3^T q_t) + q_t . b3, so phi (B, V, out_dim) is never formed.

The hidden activations run in the autocast dtype when autocast is on (bf16 on CUDA: tensor-core GEMMs with
fp32 accumulation), else in the inputs' float dtype; projection, sampling coordinates, the height encoding and
the output logits stay float32. With `recompute=True` the candidates are processed in chunks of heights whose
activations are recomputed in the backward (`torch.utils.checkpoint`), so nothing of size (B, V, hidden) is
kept between forward and backward; `recompute=False` keeps them (faster, more memory).

The result equals `CandidateScorer(backend="torch")` with the same weights up to float rounding
(tests/test_factored.py: float32 to 1e-5 relative, bf16 to a cosine similarity >= 0.999).
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from bindgen.errors import ConfigError, ShapeError
from policy import bind_ops as ops
from policy.bind_ops.reference import _project_torch
from policy.config import SCORER_SAMPLERS

CHUNK_ELEMS = 1 << 25
"""Hidden activations (B * candidates * width) processed per chunk when recomputing (64 MiB in bf16)."""


def _grid_coords(P: int, dtype, device) -> torch.Tensor:
    """(P, P, 2) normalized grid_sample coordinates (x, y) of the P x P pixel-grid centers, indexed [j, i]."""
    c = (2.0 * torch.arange(P, dtype=dtype, device=device) + 1.0) / P - 1.0
    gy, gx = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([gx, gy], dim=-1)


def _sample(feats_m: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
    """Bilinear zero-padded samples of maps (B, C, h, w) at normalized coords (B, L) -> (B, L, C) (a view);
    `deterministic`: by `_GatherSample` (bit-reproducible map gradient on CUDA too)."""
    if deterministic:
        return _GatherSample.apply(feats_m, gx, gy)
    grid = torch.stack([gx, gy], dim=-1)[:, None]  # (B, 1, L, 2)
    s = F.grid_sample(feats_m, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return s[:, :, 0].transpose(1, 2)


@contextmanager
def _deterministic_algorithms():
    """Within: torch's deterministic algorithms (the previous setting comes back on exit)."""
    prev = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(prev, warn_only=warn_only)


class _GatherSample(torch.autograd.Function):
    """`grid_sample(bilinear, zeros, align_corners=False)` as four explicit corner gathers from a channel-last
    copy of the maps. Its backward adds the map gradient with `index_put_(accumulate=True)` under torch's
    deterministic algorithms (sorted indices, a fixed summation order), where grid_sample's CUDA backward adds
    with atomics, whose order (and so the gradient's last bits) changes from run to run. The coordinates take
    no gradient (the candidates are not learned).

    Cost: the corner indices and weights (4, B, L) are kept for the backward, and the backward sorts 4 B L
    indices, so it is slower and needs more memory than grid_sample's (`bench/scorer.py`, `*_det` cases)."""

    @staticmethod
    def forward(ctx, feats_m, gx, gy):
        B, C, h, w = feats_m.shape
        x = ((gx + 1.0) * w - 1.0) * 0.5  # pixel coordinates, align_corners=False
        y = ((gy + 1.0) * h - 1.0) * 0.5
        x0, y0 = torch.floor(x), torch.floor(y)
        fx, fy = x - x0, y - y0
        base = (torch.arange(B, device=feats_m.device) * (h * w))[:, None]
        idx, wts = [], []
        # grid_sample's corner order (nw, ne, sw, se), so the sum is formed in the same order
        for dy, dx, wt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
            xi, yi = x0 + dx, y0 + dy
            inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
            flat = yi.clamp(0, h - 1).long() * w + xi.clamp(0, w - 1).long()
            idx.append(flat + base)
            wts.append(wt * inside)
        maps = feats_m.permute(0, 2, 3, 1).reshape(B * h * w, C)
        out = None
        for i, wt in zip(idx, wts, strict=True):
            term = maps[i] * wt[..., None]
            out = term if out is None else out + term
        ctx.save_for_backward(torch.stack(idx), torch.stack(wts))
        ctx.shape = (B, C, h, w)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        idx, wts = ctx.saved_tensors
        B, C, h, w = ctx.shape
        grad = grad_out.new_zeros(B * h * w, C)
        with _deterministic_algorithms():
            for i, wt in zip(idx, wts, strict=True):  # one corner after the other: a fixed order
                grad.index_put_((i.reshape(-1),), (grad_out * wt[..., None]).reshape(-1, C), accumulate=True)
        return grad.view(B, h, w, C).permute(0, 3, 1, 2).contiguous(), None, None


class _TritonScore(torch.autograd.Function):
    """The per-candidate part as the Triton kernels of `triton_scorer.py` (two views): logits (B, T, V) from
    the own-view and height terms, the channel-last float32 maps, the first layer's per-view weights (N, C, H1), the
    second layer (H1, H2), (H2,) and the padded folded queries (B, H2, TP), (B, TP). `xy` (no gradient) holds each
    candidate's pixel coordinates in the other view's map."""

    @staticmethod
    def forward(ctx, a_own, a_pe, maps, Wt, W2t, b2, Qt, Qb, xy, T: int, bf16: bool):
        from policy.bind_ops import triton_scorer

        B, N, PP, _ = a_own.shape
        out = torch.empty(B, T, N * a_pe.shape[2] * PP, dtype=torch.float32, device=a_own.device)
        ins = [x.contiguous() for x in (a_own, a_pe, maps, xy, Wt, W2t, b2, Qt, Qb)]
        triton_scorer.launch_forward(*ins, out, T, bf16)
        ctx.save_for_backward(*ins[:8])
        ctx.T, ctx.bf16 = T, bf16
        return out

    @staticmethod
    def backward(ctx, grad):
        from policy.bind_ops import triton_scorer

        a_own, a_pe, maps, xy, Wt, W2t, b2, Qt = ctx.saved_tensors
        grads = [torch.empty(a_own.shape, dtype=torch.float32, device=a_own.device)]
        grads += [torch.zeros(x.shape, dtype=torch.float32, device=x.device) for x in (a_pe, maps, Wt, W2t, b2, Qt)]
        grads.append(torch.zeros(Qt.shape[0], Qt.shape[2], dtype=torch.float32, device=Qt.device))
        triton_scorer.launch_backward(a_own, a_pe, maps, xy, Wt, W2t, b2, Qt, grad.contiguous(), grads, ctx.T,
                                      ctx.bf16)
        d_own, d_pe, d_maps, d_wt, d_w2t, d_b2, d_qt, d_qb = grads
        return d_own.to(a_own.dtype), d_pe, d_maps, d_wt, d_w2t, d_b2, d_qt, d_qb, None, None, None


def _triton_logits(t, points, K, T_w2c, hidden) -> torch.Tensor:
    """`score_volume`'s logits (B, T, V) through `_TritonScore` (all but the masking of invalid candidates)."""
    B, N, P, D, H, W = t.B, t.N, t.P, t.D, t.H, t.W
    if N != 2 or len(hidden) != 1:
        raise ConfigError(f"backend 'triton' needs 2 views and 2 hidden layers, got {N} views and "
                          f"{len(hidden) + 1} hidden layers; use 'factored'")
    # before the kernels' module is first imported: Triton decides at decoration whether a kernel is interpreted
    if not points.is_cuda and os.environ.get("TRITON_INTERPRET") != "1":
        raise ConfigError("backend 'triton' runs on CUDA (on the CPU only under TRITON_INTERPRET=1, for tests); "
                          "use 'factored' on the CPU")
    try:
        from policy.bind_ops import triton_scorer
    except ImportError as e:
        raise ConfigError(f"backend 'triton' needs the triton package ({e}); use 'factored'") from None

    C, H1, H2 = t.f32.shape[2], t.lins[0].out_features, hidden[0].out_features
    triton_scorer.check_dims(C, H1, H2)
    bf16 = t.cdt == torch.bfloat16
    if bf16 and not points.is_cuda:
        raise ConfigError("backend 'triton' under Triton's CPU interpreter runs float32 dots only (its bfloat16 is "
                          "wrong); run it without the bf16 autocast (scorer_amp=false)")
    T = t.q_w.shape[1]
    TP = max(16, 1 << (T - 1).bit_length())
    with torch.no_grad():  # each candidate's pixel coordinates in the other view's map (the candidates are fixed)
        h, w = t.f32.shape[-2:]
        pts = points.view(B, N, D * P * P, 3)
        xy = []
        for n in range(N):
            gx, gy = _other_coords(pts[:, n], K, T_w2c, 1 - n, H, W)
            xy.append(torch.stack([((gx + 1.0) * w - 1.0) * 0.5, ((gy + 1.0) * h - 1.0) * 0.5], -1))
        xy = torch.cat(xy, 1).float()
    with torch.autocast(t.dev.type, enabled=False):
        maps = t.f32.float().permute(0, 1, 3, 4, 2)  # (B, N, h, w, C)
        Wt = t.W1_views.float().permute(1, 2, 0)  # (N, C, H1)
        lin2 = hidden[0]
        Qt = F.pad(t.q_w.float().transpose(1, 2), (0, TP - T))  # (B, H2, TP)
        Qb = F.pad(t.q_b.float(), (0, TP - T))
        return _TritonScore.apply(t.a_own, t.a_pe.float(), maps, Wt, lin2.weight.float().t(), lin2.bias.float(), Qt,
                                  Qb, xy, T, bf16)


def _other_coords(points_n, K, T_w2c, m: int, H: int, W: int):
    """Normalized sampling coordinates (B, L) of points (B, L, 3) in view m (zero sample behind the camera), in the
    points' dtype whatever the autocast (a bf16 projection would move a sample by up to 0.06 px of a 16 px map: the
    Triton scorer's logits were 3.6 % off the reference that way, its float32 path 1e-4)."""
    with torch.autocast(points_n.device.type, enabled=False):
        u, v, _, _ = _project_torch(points_n, K[:, m : m + 1], T_w2c[:, m : m + 1], H, W)
    gx = torch.clamp(2.0 * u[:, 0] / W - 1.0, -4.0, 4.0)
    gy = torch.clamp(2.0 * v[:, 0] / H - 1.0, -4.0, 4.0)
    return gx, gy


def _other_sample(points_n, f32, K, T_w2c, m: int, H: int, W: int, deterministic: bool, sampler: str):
    """View m's maps (f32: (B, N, C, h, w) float32) sampled at points (B, L, 3) -> (B, L, C), by `sampler`."""
    if sampler == "warp":
        s, _ = ops.gather_features(points_n, f32[:, m : m + 1], K[:, m : m + 1], T_w2c[:, m : m + 1], (H, W),
                                   backend="warp", deterministic=True)
        return s
    gx, gy = _other_coords(points_n, K, T_w2c, m, H, W)
    return _sample(f32[:, m], gx, gy, deterministic)


def _layers(mlp: torch.nn.Sequential) -> list[torch.nn.Linear]:
    lins = [m for m in mlp if isinstance(m, torch.nn.Linear)]
    acts = [m for m in mlp if not isinstance(m, torch.nn.Linear)]
    if len(lins) < 2 or not all(isinstance(a, torch.nn.GELU) and a.approximate == "none" for a in acts):
        raise ConfigError("backend 'factored' needs an MLP of Linear layers with exact GELUs between them")
    return lins


def score_volume(
    scorer: ops.CandidateScorer,
    points: torch.Tensor,
    z: torch.Tensor,
    valid: torch.Tensor,
    feats: torch.Tensor,
    K: torch.Tensor,
    T_w2c: torch.Tensor,
    image_size: tuple[int, int],
    queries: torch.Tensor,
    grid: int,
    n_heights: int,
    *,
    recompute: bool = True,
    chunk_elems: int = CHUNK_ELEMS,
    deterministic: bool = False,
    tiled: bool = False,
    sampler: str = "auto",
    triton: bool = False,
) -> torch.Tensor:
    """Logits of every candidate of a candidate volume for every chunk step, with `scorer`'s weights.

    Args:
        scorer: The `ops.CandidateScorer` whose `mlp` (Linear, GELU, ..., Linear) scores the candidates.
        points: Candidates (B, V, 3) [m] from `ops.candidate_volume(..., grid, n_heights, ...)`,
            V = N * D * P * P ordered (view, height, row, column).
        z: Their heights (B, V) [m].
        valid: (B, V) bool; invalid candidates get `ops.INVALID_LOGIT` and no gradient.
        feats: Feature maps (B, N, C, h, w) (any float dtype; sampled in float32).
        K: Intrinsics (B, N, 3, 3) [px].
        T_w2c: World->camera extrinsics (B, N, 4, 4).
        image_size: (H, W) [px] of the images K refers to.
        queries: (B, T, out_dim).
        grid: P, the pixel grid the volume was built with.
        n_heights: D, its heights per ray.
        recompute: Recompute each chunk's activations in the backward instead of keeping them.
        chunk_elems: Activation elements per chunk (B * candidates * hidden width) when recomputing.
        deterministic: Sample the maps by explicit gathers whose backward adds in a fixed order
            (`_GatherSample`): the feature-map gradient is bit-reproducible on CUDA too, where grid_sample's
            backward adds with atomics. Slower; the same values up to float rounding.
        tiled: Run the per-candidate part (the other view's sample, the MLP, the folded last layer) as one Warp
            kernel per direction (`kernels/tiled.py`: activations on chip, GEMM operands in bf16 under a bf16
            autocast, else float32); two views and two hidden layers only. `recompute` and `deterministic` do not
            apply (the kernel recomputes per tile; its map gradient adds with atomics).
        triton: Run the per-candidate part (the other view's sample, the MLP, the folded last layer) as one Triton
            kernel per direction (`triton_scorer.py`: tiles in registers, the GEMMs on tensor cores with
            bf16 operands under a bf16 autocast, else float32); two views and two hidden layers, widths powers
            of two >= 16; CUDA (the CPU only under TRITON_INTERPRET=1). `recompute`, `deterministic` and `sampler`
            do not apply (the kernel recomputes per tile; its map gradient adds with atomics).
        sampler: How the other views are sampled per candidate: "auto" (the Warp gather on CUDA, grid_sample on
            the CPU: the faster of the two on each, measured), "grid_sample" (torch's; its CUDA backward adds
            the map gradient with float atomics, 24.8 % of the graphed B64 P56 step on an H200, 2026-12-24) or
            "warp" (`ops.gather_features` on Warp: the projection in the kernel, the map gradient by the binned,
            sort-based backward: bit-reproducible, and 1.4-2.1x grid_sample's fwd+bwd in `bench/kernels.py`,
            H100 2026-12-14). The same samples up to float rounding; `deterministic` then does not apply.

    Returns:
        logits (B, T, V) float32.
    """
    if sampler not in SCORER_SAMPLERS:
        raise ConfigError(f"sampler: {sampler!r} is not one of {', '.join(SCORER_SAMPLERS)}")
    if sampler == "auto":
        sampler = "warp" if feats.is_cuda else "grid_sample"
    t = _terms(scorer, points, z, valid, feats, K, T_w2c, image_size, queries, grid, n_heights, deterministic, tiled)
    H, W, dev, B, N, P, D, lins, cdt = t.H, t.W, t.dev, t.B, t.N, t.P, t.D, t.lins, t.cdt
    f32, W1_views, a_own, a_pe, q_w, q_b = t.f32, t.W1_views, t.a_own, t.a_pe, t.q_w, t.q_b
    hidden = lins[1:-1]
    H1 = lins[0].out_features
    if tiled:
        from policy.bind_ops.warp_adapter import tiled_logits

        with torch.autocast(dev.type, enabled=False):
            logits = tiled_logits(*_tiled_args(t), points, K, T_w2c, (H, W), cdt == torch.bfloat16)
        return logits.masked_fill(~valid[:, None, :], ops.INVALID_LOGIT)

    if triton:
        return _triton_logits(t, points, K, T_w2c, hidden).masked_fill(~valid[:, None, :], ops.INVALID_LOGIT)

    W_others = [W1_views[:, m].to(cdt) for m in range(N)]
    hid = [(lin.weight.to(cdt), lin.bias.to(cdt)) for lin in hidden]
    q_w_c = q_w.to(cdt)
    pts = points.view(B, N, D, P * P, 3)
    widest = max([H1] + [lin.out_features for lin in hidden])
    step = D if not recompute else max(1, min(D, chunk_elems // max(1, B * P * P * widest)))

    def chunk(n: int, d0: int, d1: int, f32, a_own_n, a_pe_n, q_w_c, q_b, *weights):
        """Logits (B, T, (d1 - d0) * P * P) of view n's heights [d0, d1)."""
        w_oth, w_hid = weights[: N - 1], weights[N - 1 :]
        p = pts[:, n, d0:d1].reshape(B, -1, 3)
        a1 = a_pe_n.to(cdt)[:, :, None, :] + a_own_n.to(cdt)[:, None, :, :]  # (B, Dc, P*P, H1), no fp32 copy
        a1 = a1.flatten(1, 2)
        for k, m in enumerate(mm for mm in range(N) if mm != n):
            with torch.autocast(dev.type, enabled=False):
                s = _other_sample(p, f32, K, T_w2c, m, H, W, deterministic, sampler)  # (B, L, C) float32
            a1 = torch.baddbmm(a1, s.to(cdt), w_oth[k].T.expand(B, -1, -1))
        h = F.gelu(a1)
        for i in range(0, len(w_hid), 2):
            h = F.gelu(F.linear(h, w_hid[i], w_hid[i + 1]))
        logits = torch.bmm(q_w_c, h.transpose(1, 2)).float()  # (B, T, L)
        return logits + q_b[:, :, None].float()

    out = []
    for n in range(N):
        w_oth = [W_others[m] for m in range(N) if m != n]
        weights = [*w_oth, *(t for pair in hid for t in pair)]
        for d0 in range(0, D, step):
            d1 = min(D, d0 + step)
            args = (n, d0, d1, f32, a_own[:, n], a_pe[:, n, d0:d1], q_w_c, q_b, *weights)
            if recompute and torch.is_grad_enabled():
                out.append(checkpoint(chunk, *args, use_reentrant=False))
            else:
                out.append(chunk(*args))
    logits = torch.cat(out, dim=-1) if len(out) > 1 else out[0]
    return logits.masked_fill(~valid[:, None, :], ops.INVALID_LOGIT)


@dataclass
class _Terms:
    """What the factored scorer's paths share: the checked shapes, the MLP's layers, the compute dtype, the
    float32 maps, the first layer's own-view and height terms and the folded last layer (q_w, q_b). A dataclass,
    which torch.compile traces (a SimpleNamespace breaks the compiled step's graph)."""

    H: int
    W: int
    dev: torch.device
    B: int
    N: int
    P: int
    D: int
    lins: list
    cdt: torch.dtype
    f32: torch.Tensor
    W1_views: torch.Tensor
    a_own: torch.Tensor
    a_pe: torch.Tensor
    q_w: torch.Tensor
    q_b: torch.Tensor


def _terms(scorer, points, z, valid, feats, K, T_w2c, image_size, queries, grid, n_heights, deterministic: bool,
           tiled: bool) -> _Terms:
    """The factored scorer's shared terms (`_Terms`) for these inputs."""
    H, W = scorer.check_score_inputs(points, z, valid, feats, K, T_w2c, image_size, queries)
    dev = points.device
    B, V = points.shape[:2]
    N, C, P, D = scorer.n_views, scorer.feat_dim, int(grid), int(n_heights)
    if V != N * D * P * P:
        raise ShapeError(f"points: backend 'factored' needs a candidate volume of N * D * P * P = {N} * {D} * {P}^2 = "
                         f"{N * D * P * P} points, got V = {V}")
    lins = _layers(scorer.mlp)
    if tiled and (N != 2 or len(lins) != 3):
        raise ConfigError(f"the tiled scorer needs 2 views and 2 hidden layers, got {N} views and "
                          f"{len(lins) - 1} hidden layers; use backend 'factored'")
    first, last = lins[0], lins[-1]
    cdt = torch.get_autocast_dtype(dev.type) if torch.is_autocast_enabled(dev.type) else points.dtype

    with torch.autocast(dev.type, enabled=False):
        f32 = feats.to(points.dtype)
        W1 = first.weight.to(points.dtype)
        W1_views, W1_pe = W1[:, : N * C].unflatten(1, (N, C)), W1[:, N * C :]
        # Own view: each ray's pixel, sampled once -> (B, N, P*P, H1).
        g = _grid_coords(P, points.dtype, dev).reshape(1, P * P, 2).expand(B, -1, -1)
        own = torch.stack([_sample(f32[:, n], g[..., 0], g[..., 1], deterministic) for n in range(N)], 1)  # (B,N,PP,C)
        # In the compute dtype: a_own only ever enters a1 in it, and its weight gradient is a long-K reduction
        # (K = B * P * P) that float32 runs on the FFMA path (2.2 ms of a 31 ms B64 step, H100 profile).
        if tiled:  # float32, feature-major (B, N, H1, P*P): the tiled kernels' layout
            a_own = torch.einsum("bnlc,onc->bnol", own, W1_views)
        else:
            a_own = torch.einsum("bnlc,onc->bnlo", own.to(cdt), W1_views.to(cdt))
        # Height: one encoding per (sample, view, height) -> (B, N, D, H1).
        z_nd = z.view(B, N, D, P * P)[..., 0]
        pe = ops.height_encoding(z_nd, scorer.z_lo, scorer.z_hi, scorer.pe_dim)
        a_pe = pe @ W1_pe.T + first.bias.to(points.dtype)
        # The last layer folded into the queries: (B, T, H_last) and (B, T).
        q = queries.to(points.dtype)
        q_w = q @ last.weight.to(points.dtype)
        q_b = q @ last.bias.to(points.dtype)
    return _Terms(H=H, W=W, dev=dev, B=B, N=N, P=P, D=D, lins=lins, cdt=cdt, f32=f32, W1_views=W1_views,
                  a_own=a_own, a_pe=a_pe, q_w=q_w, q_b=q_b)


def _tiled_args(t: _Terms) -> tuple:
    """The tiled kernels' differentiable inputs (a_own, a_pe, feats, W1o, W2, b2, Qw, Qb) from the shared terms."""
    return (t.a_own, t.a_pe, t.f32, t.W1_views.permute(1, 0, 2), t.lins[1].weight.float(), t.lins[1].bias.float(),
            t.q_w, t.q_b)


def cross_entropy_volume(
    scorer: ops.CandidateScorer,
    points: torch.Tensor,
    z: torch.Tensor,
    valid: torch.Tensor,
    feats: torch.Tensor,
    K: torch.Tensor,
    T_w2c: torch.Tensor,
    image_size: tuple[int, int],
    queries: torch.Tensor,
    grid: int,
    n_heights: int,
    target: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The cross-entropy of `score_volume(..., tiled=True)`'s logits against target, fused into the tiled kernels:
    the (B, T, V) logits are neither written nor read (each ray's D logits reduce on chip to a running max and
    sum of exponentials, combined by torch over the rays; the backward recomputes them).

    Args:
        The inputs of `score_volume`; target: (B, T) int64, a candidate index per chunk step (>= 0; a step to be
            masked may name any candidate: its ce is finite).

    Returns:
        ce (B, T) float32, equal to `F.cross_entropy(score_volume(...), target, reduction="none")` up to float
        rounding (autograd through it), and the argmax candidate (B, T) int64.
    """
    t = _terms(scorer, points, z, valid, feats, K, T_w2c, image_size, queries, grid, n_heights, False, True)
    if target.shape != t.q_w.shape[:2]:
        raise ShapeError(f"target: expected (B, T) = {tuple(t.q_w.shape[:2])}, got {tuple(target.shape)}")
    from policy.bind_ops.warp_adapter import tiled_cross_entropy

    with torch.autocast(t.dev.type, enabled=False):
        return tiled_cross_entropy(*_tiled_args(t), points, K, T_w2c, valid, target, (t.H, t.W),
                                   t.cdt == torch.bfloat16)
