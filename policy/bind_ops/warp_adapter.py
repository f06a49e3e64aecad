"""Warp adapter of the BIND ops: the one place where torch tensors become Warp arrays (zero-copy), launches
join torch's current stream, and the kernels (`kernels/`, imported lazily so `import policy.bind_ops` stays free
of Warp) get torch entry points: the geometry ops of every BIND step (candidate volume, gather, nearest
candidate) as torch custom ops, which torch.compile traces without a graph break, and the opt-in scorers
(`_WarpFusedScorer`, the tiled ones) as autograd Functions."""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from policy.bind_ops.scorer import CandidateScorer

FUSED_DA1_BYTES = 128 << 20
"""Fused backward: dL/da1 (samples, V, H1) is kept for at most this many bytes of samples at a time."""


def _kernels():
    import policy.bind_ops.kernels as kernels  # lazy: `import policy.bind_ops` stays free of Warp

    return kernels


def _wp(t: torch.Tensor, dtype=None):
    """Zero-copy Warp view of a torch tensor (any strides; Warp arrays have at most 4 dims)."""
    import warp as wp

    from bindgen.warp_runtime import init_warp

    init_warp()  # starts Warp quietly if nothing did yet (a no-op after the first call)
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


@contextlib.contextmanager
def _torch_stream(device: torch.device):
    """Runs Warp launches on torch's current stream of `device` (no-op on CPU)."""
    if device.type != "cuda":
        yield
        return
    import warp as wp

    wp.init()  # idempotent; stream_from_torch needs Warp's runtime, which a custom op may be first to use
    stream = wp.stream_from_torch(torch.cuda.current_stream(device))
    with wp.ScopedStream(stream, sync_enter=False):
        yield


# ---- the geometry ops as torch custom ops -----------------------------------------------------------------------
# torch.compile treats a custom op as one opaque node with a known output shape (its fake), so a compiled training
# step traces through the candidate volume, the gather and the nearest candidate instead of breaking its graph at
# every Warp call (35 graph breaks in BIND's default step before). Tagged cudagraph-unsafe: under
# compile=reduce-overhead inductor partitions the CUDA graphs around them and they launch eagerly (on torch's
# stream) between the captured parts, as they did at the graph breaks; whether they may be captured too (the binned
# backward's radix sort owns a cached scratch buffer) has not been tried on a GPU. Eager calls run the same kernels.
_EAGER_ON_CUDA_GRAPHS = (torch.Tag.cudagraph_unsafe,)


@torch.library.custom_op("bindgen::candidate_volume", mutates_args=(), tags=_EAGER_ON_CUDA_GRAPHS)
def warp_candidate_volume(K: torch.Tensor, T_w2c: torch.Tensor, H: int, W: int, P: int, D: int, z_lo: float,
                          z_hi: float, cam_margin: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """points (B, V, 3), z (B, V), valid (B, V) of `functional.candidate_volume`, on Warp."""
    points, z, valid = _candidate_volume_like(K, P, D)
    with _torch_stream(K.device):
        _kernels().candidate_volume(
            _wp(K), _wp(T_w2c), (H, W), P, D, z_lo, z_hi, cam_margin, _wp(points), _wp(z), _wp(valid)
        )
    return points, z, valid


def _candidate_volume_like(K: torch.Tensor, P: int, D: int):
    B, N = K.shape[:2]
    V = N * D * P * P
    return (K.new_empty(B, V, 3), K.new_empty(B, V), torch.empty(B, V, dtype=torch.bool, device=K.device))


@warp_candidate_volume.register_fake
def _(K, T_w2c, H, W, P, D, z_lo, z_hi, cam_margin):
    return _candidate_volume_like(K, P, D)


@torch.library.custom_op("bindgen::nearest_candidate", mutates_args=(), tags=_EAGER_ON_CUDA_GRAPHS)
def warp_nearest(points: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """(B, T) int64 index of `functional.nearest_candidate`, on Warp."""
    k = _kernels()
    B, V = points.shape[:2]
    T = targets.shape[1]
    best_d = torch.empty(B, T, k.n_chunks(V), dtype=torch.float32, device=points.device)
    best_i = torch.empty(B, T, k.n_chunks(V), dtype=torch.int32, device=points.device)
    index = torch.empty(B, T, dtype=torch.int64, device=points.device)
    use_valid = valid is not None
    if valid is None:
        valid = torch.ones(1, 1, dtype=torch.bool, device=points.device)
    with _torch_stream(points.device):
        k.nearest_candidate(_wp(points), _wp(targets), _wp(valid), use_valid, _wp(best_d), _wp(best_i), _wp(index))
    return index


@warp_nearest.register_fake
def _(points, targets, valid):
    return torch.empty(points.shape[0], targets.shape[1], dtype=torch.int64, device=points.device)


def _empty_like_layout(shape, stride, dtype, device, zero: bool) -> torch.Tensor:
    """A tensor with the given shape and (dense) strides, zeroed if asked."""
    t = torch.empty_strided(shape, stride, dtype=dtype, device=device)
    return t.zero_() if zero else t


def _scatter_to_maps(points, K, T_w2c, grad, view_stride, image_size, shape, stride, deterministic):
    """Backward of the bilinear gather: (B, V, *) row gradients -> feature-map gradient of `shape`/`stride`.

    Row (n * view_stride + c) of `grad` is the gradient of view n, channel c (view_stride 0: shared by all views).
    """
    import warp as wp

    k = _kernels()
    B, N, C, h, w = shape
    V = points.shape[1]
    dev = points.device
    grad_maps = _empty_like_layout(shape, stride, torch.float32, dev, zero=not deterministic)
    with _torch_stream(dev):
        if deterministic:
            sizes = k.binned_scratch_sizes(B, V, N, C, h, w)
            keys = torch.empty(sizes["keys"], dtype=torch.int32, device=dev)
            values = torch.empty(sizes["values"], dtype=torch.int32, device=dev)
            weights = torch.empty(sizes["weights"], dtype=torch.float32, device=dev)
            start = torch.zeros(sizes["start"], dtype=torch.int32, device=dev)
            end = torch.zeros(sizes["end"], dtype=torch.int32, device=dev)
            partial = torch.empty(sizes["partial"], dtype=torch.float32, device=dev)
            k.gather_backward_binned(
                _wp(points), _wp(K), _wp(T_w2c), _wp(grad), view_stride, image_size, _wp(keys), _wp(values),
                _wp(weights, wp.vec4), _wp(start), _wp(end), _wp(partial), _wp(grad_maps.flatten(0, 1)),
            )  # fmt: skip
        else:
            k.gather_backward_scatter(
                _wp(points), _wp(K), _wp(T_w2c), _wp(grad), view_stride, image_size, _wp(grad_maps.flatten(0, 1))
            )
    return grad_maps


def _dense_stride(t: torch.Tensor) -> tuple[int, ...]:
    """t's strides if they are a permutation of a dense layout whose dims 0, 1 merge, else contiguous strides."""
    if t.is_contiguous():
        return t.stride()
    if t.stride(0) != t.shape[1] * t.stride(1):
        return torch.empty(t.shape).stride()
    order = sorted(range(t.dim()), key=lambda i: t.stride(i))
    expect, ok = 1, True
    for i in order:
        if t.stride(i) != expect and t.shape[i] != 1:
            ok = False
            break
        expect *= t.shape[i]
    return t.stride() if ok else torch.empty(t.shape).stride()


def _channel_last(feats: torch.Tensor) -> torch.Tensor:
    """feats (B, N, C, h, w) with channel-last dense memory: itself if it already is, else a permuted copy (the
    maps are small next to the (B, V, N * C) samples)."""
    B, N, C, h, w = feats.shape
    if feats.stride() == (N * h * w * C, h * w * C, 1, w * C, C):
        return feats
    return feats.detach().permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)


@torch.library.custom_op("bindgen::gather_forward", mutates_args=(), tags=_EAGER_ON_CUDA_GRAPHS)
def warp_gather(feats: torch.Tensor, points: torch.Tensor, K: torch.Tensor, T_w2c: torch.Tensor, H: int, W: int,
                deterministic: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """samples (B, V, N * C) and valid (B, V, N) of `functional.gather_features`, on Warp; differentiable in
    `feats` (backward: the scatter-add to the maps, binned when `deterministic`, else float atomics)."""
    k = _kernels()
    samples, valid = _gather_like(feats, points)
    C = feats.shape[2]
    maps = _channel_last(feats) if C % 4 == 0 else feats  # the vectorized kernel's layout (a small copy)
    with _torch_stream(points.device):
        k.gather_forward(_wp(points), _wp(K), _wp(T_w2c), _wp(maps.flatten(0, 1)), (H, W), _wp(samples), _wp(valid))
    return samples, valid


def _gather_like(feats: torch.Tensor, points: torch.Tensor):
    B, V = points.shape[:2]
    N, C = feats.shape[1], feats.shape[2]
    return (torch.empty(B, V, N * C, dtype=torch.float32, device=points.device),
            torch.empty(B, V, N, dtype=torch.bool, device=points.device))


@warp_gather.register_fake
def _(feats, points, K, T_w2c, H, W, deterministic):
    return _gather_like(feats, points)


@torch.library.custom_op("bindgen::gather_backward", mutates_args=(), tags=_EAGER_ON_CUDA_GRAPHS)
def _warp_gather_backward(points: torch.Tensor, K: torch.Tensor, T_w2c: torch.Tensor, grad: torch.Tensor, H: int,
                          W: int, shape: list[int], stride: list[int], deterministic: bool) -> torch.Tensor:
    """dL/dfeats of `warp_gather` (`shape`/`stride`: the maps'), from dL/dsamples `grad`."""
    return _scatter_to_maps(points, K, T_w2c, grad, shape[2], (H, W), tuple(shape), tuple(stride), deterministic)


@_warp_gather_backward.register_fake
def _(points, K, T_w2c, grad, H, W, shape, stride, deterministic):
    return torch.empty_strided(shape, stride, dtype=torch.float32, device=points.device)


def _gather_setup(ctx, inputs, output) -> None:
    feats, points, K, T_w2c, H, W, deterministic = inputs
    ctx.save_for_backward(points, K, T_w2c)
    ctx.meta = (list(feats.shape), list(_dense_stride(feats)), H, W, deterministic)


def _gather_backward(ctx, grad_samples, _grad_valid):
    if not ctx.needs_input_grad[0] or grad_samples is None:
        return (None,) * 7
    points, K, T_w2c = ctx.saved_tensors
    shape, stride, H, W, deterministic = ctx.meta
    grad = _warp_gather_backward(points, K, T_w2c, grad_samples, H, W, shape, stride, deterministic)
    return (grad,) + (None,) * 6


warp_gather.register_autograd(_gather_backward, setup_context=_gather_setup)


def _fused_weights(scorer: CandidateScorer, feats: torch.Tensor):
    """Premultiplied maps G (B, N, h, w, H1) channel-last and the remaining layer parameters of `scorer.mlp`."""
    lin1, lin2, lin3 = scorer.mlp[0], scorer.mlp[2], scorer.mlp[4]
    N, C = scorer.n_views, scorer.feat_dim
    W1 = lin1.weight
    H1 = W1.shape[0]
    G = torch.einsum("onc,bnchw->bnhwo", W1[:, : N * C].reshape(H1, N, C), feats).contiguous()
    return G, (lin1.bias, W1[:, N * C :], lin2.weight, lin2.bias, lin3.weight, lin3.bias)


class _WarpFusedScorer(torch.autograd.Function):
    """Fused candidate scorer on Warp. Inputs: G, b1, Wpe, W2, b2, W3, b3, queries (differentiable), then geometry."""

    @staticmethod
    def forward(ctx, G, b1, Wpe, W2, b2, W3, b3, queries, points, z, valid, K, T_w2c, image_size, z_lo, z_span,
                deterministic):  # fmt: skip
        from policy.bind_ops.kernels import fused

        B, V = points.shape[:2]
        NQ = queries.shape[1]
        h, w = G.shape[2], G.shape[3]
        params = [b1, Wpe, W2, b2, W3, b3]
        logits = torch.empty(B, NQ, V, dtype=torch.float32, device=points.device)
        with _torch_stream(points.device):
            fused.fused_forward(
                _wp(points), _wp(z), _wp(valid), _wp(K), _wp(T_w2c), _wp(G.view(-1)), (h, w), image_size, z_lo, z_span,
                _fused_wp_weights(params), _wp(queries), _wp(logits),
            )  # fmt: skip
        ctx.save_for_backward(G, *params, queries, points, z, valid, K, T_w2c)
        ctx.meta = (image_size, z_lo, z_span, deterministic)
        return logits

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_logits):
        from policy.bind_ops.kernels import fused

        G, b1, Wpe, W2, b2, W3, b3, queries, points, z, valid, K, T_w2c = ctx.saved_tensors
        image_size, z_lo, z_span, deterministic = ctx.meta
        dev = points.device
        B, V = points.shape[:2]
        N, h, w, H1 = G.shape[1:]
        H2, OUT, PE, NQ = W2.shape[0], W3.shape[0], Wpe.shape[1], queries.shape[1]
        import warp as wp

        wdev = wp.device_from_torch(dev)
        weights = _fused_wp_weights([b1, Wpe, W2, b2, W3, b3])
        grad_logits = grad_logits.contiguous()
        # dL/dG: deterministic -> dL/da1 of the whole batch, binned scatter; else dL/da1 of a few samples at a time
        # (FUSED_DA1_BYTES), shared-memory scatter; maps too large for it -> atomics in the fused kernel.
        shared = not deterministic and _kernels().scatter_plan(wdev, B, V, N, H1, h, w) is not None
        chunk = max(1, min(B, FUSED_DA1_BYTES // (V * H1 * 4))) if shared else B
        zeros = lambda *s: torch.zeros(*s, dtype=torch.float32, device=dev)
        grad_G = zeros(G.shape) if not deterministic else None
        da1_buf = torch.empty(chunk, V, H1, dtype=torch.float32, device=dev) if deterministic or shared else None
        dummy = zeros(1, 1, 1)
        names = ("db1", "dWpe", "dW2", "db2", "dW3", "db3")
        grads, dqs = [0.0] * len(names), []
        for b0 in range(0, B, chunk):
            sl = slice(b0, min(B, b0 + chunk))
            Bc = sl.stop - b0
            n_blocks, n_tiles = fused.backward_sizes(wdev, Bc, V, H1)
            parts = {"dWpe": zeros(n_blocks, H1, PE), "db1": zeros(n_blocks, H1), "dW2": zeros(n_blocks, H2, H1),
                     "db2": zeros(n_blocks, H2), "dW3": zeros(n_blocks, OUT, H2), "db3": zeros(n_blocks, OUT),
                     "dq": torch.empty(n_tiles, NQ, OUT, dtype=torch.float32, device=dev)}  # fmt: skip
            da1 = da1_buf[:Bc] if da1_buf is not None else dummy
            gG = grad_G[sl] if not (deterministic or shared) else dummy
            with _torch_stream(dev):
                fused.fused_backward(
                    _wp(points[sl]), _wp(z[sl]), _wp(valid[sl]), _wp(K[sl]), _wp(T_w2c[sl]), _wp(G[sl].reshape(-1)),
                    (h, w), image_size, z_lo, z_span, weights, _wp(queries[sl]), _wp(grad_logits[sl]),
                    da1_buf is not None, _wp(gG.reshape(-1)), _wp(da1), {k: _wp(v) for k, v in parts.items()},
                )  # fmt: skip
                if shared:  # logical (Bc * N, H1, h, w) view of the channel-last gradient memory
                    cl = grad_G[sl].permute(0, 1, 4, 2, 3).flatten(0, 1)
                    _kernels().gather_backward_scatter(
                        _wp(points[sl]), _wp(K[sl]), _wp(T_w2c[sl]), _wp(da1), 0, image_size, _wp(cl)
                    )
            if deterministic:
                cl = G.permute(0, 1, 4, 2, 3)  # logical (B, N, H1, h, w) view of the channel-last memory
                grad_G = _scatter_to_maps(
                    points, K, T_w2c, da1, 0, image_size, tuple(cl.shape), cl.stride(), True
                ).permute(0, 1, 3, 4, 2)
            dqs.append(parts["dq"].view(Bc, n_tiles // Bc, NQ, OUT).sum(1))
            grads = [g + parts[k].sum(0) for g, k in zip(grads, names, strict=True)]
        dq = torch.cat(dqs) if len(dqs) > 1 else dqs[0]
        return (grad_G, *grads, dq) + (None,) * 9


def _fused_wp_weights(params):
    b1, Wpe, W2, b2, W3, b3 = params
    return {"b1": _wp(b1.detach().reshape(-1, 1).contiguous()), "Wpe": _wp(Wpe.detach().contiguous()),
            "W2": _wp(W2.detach().contiguous()), "b2": _wp(b2.detach().reshape(-1, 1).contiguous()),
            "W3": _wp(W3.detach().contiguous()), "b3": _wp(b3.detach().reshape(-1, 1).contiguous())}  # fmt: skip


def _tiled_keep(a_own, a_pe, feats, W1o, W2, b2, Qw, Qb, points, K, T_w2c, bf16: bool) -> dict:
    """The tiled kernels' inputs (module docstring of `kernels/tiled.py`) as contiguous torch tensors: float32,
    the map channel-last, the GEMM weights in bf16 (bf16 True) or float32."""
    f32 = lambda t: t.detach().float().contiguous()  # noqa: E731
    gemm = lambda t: t.detach().to(torch.bfloat16 if bf16 else torch.float32).contiguous()  # noqa: E731
    return {"points": f32(points), "K": f32(K), "T_w2c": f32(T_w2c),
            "feats": feats.detach().float().permute(0, 1, 3, 4, 2).contiguous(),
            "a_own": f32(a_own).flatten(0, 1), "a_pe": f32(a_pe).flatten(0, 1), "W1o": gemm(W1o), "W2": gemm(W2),
            "b2": f32(b2).view(-1, 1), "Qw": gemm(Qw), "Qb": f32(Qb).unsqueeze(-1)}  # fmt: skip


def _tiled_backward(ctx, launch) -> tuple:
    """The gradients of the tiled kernels' differentiable inputs (a_own, a_pe, feats, W1o, W2, b2, Qw, Qb): zeroed
    per-block outputs, `launch(arrays, outs)` (the backward kernel of either variant), then the partials summed by
    torch in a fixed order."""
    from policy.bind_ops.kernels import tiled

    names, map_hw, image_size, D, bf16, fshape, fdtype, own_shape = ctx.meta
    keep = dict(zip(names, ctx.saved_tensors[: len(names)], strict=True))
    dev = keep["points"].device
    B, N, C, h, w = fshape
    T, H2 = keep["Qw"].shape[1:]
    H1, P2 = own_shape[2], own_shape[3]
    import warp as wp

    nb, _ = tiled.n_blocks(B, P2, tiled.block_dim(wp.device_from_torch(dev), "backward"))
    z = lambda *s: torch.zeros(*s, dtype=torch.float32, device=dev)  # noqa: E731
    outs = {"grad_feats": z(B, N, h, w, C), "d_own": z(B * N, H1, P2), "d_pe": z(nb, D, H1), "dW1o": z(nb, H1, C),
            "dW2": z(nb, H2, H1), "db2": z(nb, H2), "dQw": z(nb, T, H2), "dQb": z(nb, T)}  # fmt: skip
    with _torch_stream(dev):
        launch(_tiled_arrays(keep), {k: _wp(v.view(-1) if k == "grad_feats" else v) for k, v in outs.items()})
    per_bn = nb // (B * N)  # blocks are ordered (sample, view, tile): partials summed in that fixed order
    dW1o = outs["dW1o"].view(B, N, per_bn, H1, C).sum((0, 2)).flip(0)  # a view-n block's W1o is view 1 - n's
    d_pe = outs["d_pe"].view(B, N, per_bn, D, H1).sum(2)
    dQw = outs["dQw"].view(B, N * per_bn, T, H2).sum(1)
    dQb = outs["dQb"].view(B, N * per_bn, T).sum(1)
    grad_feats = outs["grad_feats"].permute(0, 1, 4, 2, 3).to(fdtype)
    return (outs["d_own"].view(own_shape), d_pe, grad_feats, dW1o, outs["dW2"].sum(0), outs["db2"].sum(0), dQw, dQb)


class _WarpTiledScorer(torch.autograd.Function):
    """The factored scorer's per-candidate part in Warp tiles (`kernels/tiled.py`). Differentiable inputs: a_own
    (B, N, H1, P2), a_pe (B, N, D, H1), feats (B, N, C, h, w), W1o (N, H1, C), W2 (H2, H1), b2 (H2,), Qw (B, T, H2),
    Qb (B, T); then the geometry. Returns the raw logits (B, T, V) (the caller masks invalid candidates)."""

    @staticmethod
    def forward(ctx, a_own, a_pe, feats, W1o, W2, b2, Qw, Qb, points, K, T_w2c, image_size, bf16):
        from policy.bind_ops.kernels import tiled

        B, N, C, h, w = feats.shape
        D, T = a_pe.shape[2], Qw.shape[1]
        keep = _tiled_keep(a_own, a_pe, feats, W1o, W2, b2, Qw, Qb, points, K, T_w2c, bf16)
        logits = torch.empty(B, T, points.shape[1], dtype=torch.float32, device=points.device)
        with _torch_stream(points.device):
            tiled.tiled_forward(_tiled_arrays(keep), (h, w), image_size, D, bf16, _wp(logits))
        ctx.save_for_backward(*keep.values())
        ctx.meta = (tuple(keep), (h, w), image_size, D, bf16, feats.shape, feats.dtype, a_own.shape)
        return logits

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_logits):
        from policy.bind_ops.kernels import tiled

        _, map_hw, image_size, D, bf16 = ctx.meta[:5]
        g = _wp(grad_logits.float().contiguous())
        grads = _tiled_backward(ctx, lambda arrays, outs: tiled.tiled_backward(arrays, map_hw, image_size, D, bf16,
                                                                               g, outs))
        return grads + (None,) * 5


class _WarpTiledCE(torch.autograd.Function):
    """The tiled scorer with its cross-entropy fused (`kernels/tiled.py`, `tiled_forward_ce`): the inputs of
    `_WarpTiledScorer`, then valid (B, V) bool and target (B, T) int64 (a candidate per chunk step, >= 0). Returns
    ce (B, T) = logsumexp_v(logit) - logit[target] over the masked logits (invalid candidates at INVALID_LOGIT) and
    the argmax (B, T) int64, without writing the (B, T, V) logits; the backward recomputes them on chip."""

    @staticmethod
    def forward(ctx, a_own, a_pe, feats, W1o, W2, b2, Qw, Qb, points, K, T_w2c, valid, target, image_size, bf16):
        from policy.bind_ops.kernels import tiled

        B, N, C, h, w = feats.shape
        D, T = a_pe.shape[2], Qw.shape[1]
        dev = points.device
        keep = _tiled_keep(a_own, a_pe, feats, W1o, W2, b2, Qw, Qb, points, K, T_w2c, bf16)
        rays = N * a_own.shape[3]
        valid_u8 = valid.to(torch.uint8).contiguous()
        target_i = target.to(torch.int32).contiguous()
        outs = {"pmax": torch.empty(B, T, rays, device=dev), "psum": torch.empty(B, T, rays, device=dev),
                "parg": torch.empty(B, T, rays, dtype=torch.int32, device=dev),
                "tlogit": torch.empty(B, T, device=dev)}  # fmt: skip
        with _torch_stream(dev):
            tiled.tiled_forward_ce(_tiled_arrays(keep), (h, w), image_size, D, bf16, _wp(valid_u8), _wp(target_i),
                                   {k: _wp(v) for k, v in outs.items()})
        # the rays' partials combined in a fixed order: log-sum-exp, and the first ray at the max
        top = outs["pmax"].max(-1, keepdim=True)
        lse = top.values[..., 0] + (outs["psum"] * torch.exp(outs["pmax"] - top.values)).sum(-1).log()
        argmax = outs["parg"].gather(-1, top.indices)[..., 0].long()
        ctx.save_for_backward(*keep.values(), valid_u8, target_i, lse)
        ctx.meta = (tuple(keep), (h, w), image_size, D, bf16, feats.shape, feats.dtype, a_own.shape)
        ctx.mark_non_differentiable(argmax)
        return lse - outs["tlogit"], argmax

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_ce, _grad_argmax):
        from policy.bind_ops.kernels import tiled

        _, map_hw, image_size, D, bf16 = ctx.meta[:5]
        valid_u8, target_i, lse = ctx.saved_tensors[-3:]
        g = grad_ce.float().contiguous()
        w = [_wp(t) for t in (valid_u8, target_i, lse, g)]
        grads = _tiled_backward(ctx, lambda arrays, outs: tiled.tiled_backward_ce(arrays, map_hw, image_size, D,
                                                                                  bf16, *w, outs))
        return grads + (None,) * 7


def _tiled_arrays(keep: dict) -> dict:
    return {k: _wp(v.view(-1) if k == "feats" else v) for k, v in keep.items()}


def tiled_logits(a_own, a_pe, feats, W1o, W2, b2, Qw, Qb, points, K, T_w2c, image_size, bf16: bool):
    """Raw logits (B, T, V) of the factored scorer's per-candidate part on Warp tiles (autograd included)."""
    return _WarpTiledScorer.apply(a_own, a_pe, feats, W1o, W2, b2, Qw, Qb, points, K, T_w2c, tuple(image_size), bf16)


def tiled_cross_entropy(a_own, a_pe, feats, W1o, W2, b2, Qw, Qb, points, K, T_w2c, valid, target, image_size,
                        bf16: bool):
    """(ce (B, T), argmax (B, T)) of the masked logits against target (B, T), on Warp tiles, the (B, T, V) logits
    never written (autograd through ce)."""
    return _WarpTiledCE.apply(a_own, a_pe, feats, W1o, W2, b2, Qw, Qb, points, K, T_w2c, valid, target,
                              tuple(image_size), bf16)
