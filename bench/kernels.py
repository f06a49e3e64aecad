"""Benchmark of the BIND kernels against the torch reference path (one JSON line per case).

Run on a GPU (one call, ~3 min including Warp's first compile):

    python bench/kernels.py                     # both shapes on cuda
    python bench/kernels.py --device cpu --small  # smoke test

Writes JSON lines to $OUT/kernels.jsonl when $OUT is set and prints a compact table at the end.

Cases, for the reference shape (B=16, N=2, P=56, D=32, C=32, 56x56 maps) and a larger one (B=64, P=64, C=64, 64x64
maps), all float32 and on realistic candidate volumes (a scene and a wrist camera per sample, jittered):

* copy: device-to-device copy bandwidth of this card, measured here (the bandwidth floor's denominator).
* gather/*: the gathers alone. ref = grid_sample per view (the grids precomputed, as in shared/bench/ref_gather.py),
  warp_cf / warp_cl = our kernel reading channel-first / channel-last maps; fwd, fwd+bwd (atomic backward), and
  fwd+bwd_det (deterministic binned backward). bytes = the forward's compulsory traffic (points, maps, samples,
  validity), frac_bw = bytes / (time * copy bandwidth).
* scorer/*: the whole candidate scoring (logits (B, 8, V) from maps, MLP 80->64->64->32 at the reference shape,
  loss = mean(logits^2)): ref (grid_sample + concat + MLP + einsum, like ref_gather.py; also under bf16 autocast),
  warp (our gather + the same torch MLP), fused (one Warp kernel forward, one backward), *_det (deterministic
  backward). fwd, bwd (backward alone on a retained graph), fwd+bwd, and peak memory of fwd+bwd (GiB, absolute
  as in ref_gather.py, and above the inputs).
* det/*: run-to-run bitwise equality of the feature-map gradients of the atomic and deterministic backwards (the
  fused ones also carry the relative error of logits and gradients against the unfused path, same weights).
* check/gather: relative error of the Warp gather forward and of both backwards against the torch path on this
  device (first two samples of the shape).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import benchlog  # bench/ is sys.path[0] when a bench script runs
import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bindgen.camera import extrinsics_from_mujoco, intrinsics_from_fovy, look_at_quat  # noqa: E402
from bindgen.rotation import quat_to_mat  # noqa: E402
from policy import bind_ops as ops  # noqa: E402
from policy.bind_ops import reference, warp_adapter  # noqa: E402

IMAGE = (224, 224)
N_QUERIES = 8
RESULTS: list[dict] = []


def emit(out_path: Path | None, **rec) -> None:
    RESULTS.append(rec)
    benchlog.emit(rec, out_path)


class Timer:
    """Median wall time [ms] of fn() after warm-up; CUDA events on GPU."""

    def __init__(self, device: torch.device, warmup: int, iters: int):
        self.device, self.warmup, self.iters = device, warmup, iters

    def __call__(self, fn) -> float:
        for _ in range(self.warmup):
            fn()
        ts = []
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            for _ in range(self.iters):
                start.record()
                fn()
                end.record()
                torch.cuda.synchronize()
                ts.append(start.elapsed_time(end))
        else:
            for _ in range(self.iters):
                t0 = time.perf_counter()
                fn()
                ts.append((time.perf_counter() - t0) * 1e3)
        ts.sort()
        return ts[len(ts) // 2]


def peak_gib(device, fn) -> tuple[float | None, float | None]:
    """(absolute peak, peak above what was allocated before) [GiB] of one fn() call; None on CPU."""
    if device.type != "cuda":
        fn()
        return None, None
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    fn()
    torch.cuda.synchronize()
    peak = torch.cuda.max_memory_allocated()
    return peak / 2**30, (peak - base) / 2**30


def cameras(B: int, device, gen) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample scene + wrist cameras (jittered around a tabletop rig)."""
    eye = np.array([[1.0, 0.3, 0.8], [0.45, 0.05, 0.35]])[None] + gen.normal(0, 0.02, (B, 2, 3))
    tgt = np.array([[0.4, 0.0, 0.05], [0.5, 0.05, 0.0]])[None] + gen.normal(0, 0.02, (B, 2, 3))
    R = quat_to_mat(look_at_quat(eye, tgt))
    T = extrinsics_from_mujoco(eye, R)
    K = intrinsics_from_fovy(np.broadcast_to(np.array([45.0, 70.0]), (B, 2)), IMAGE[1], IMAGE[0])
    return (torch.tensor(K, dtype=torch.float32, device=device), torch.tensor(T, dtype=torch.float32, device=device))


def grids_for(points, K, T):
    """grid_sample grids (B, 1, V, 2) per view, from our points (behind the camera -> outside), precomputed."""
    u, v, front, _ = reference._project_torch(points, K, T, *IMAGE)
    gx = torch.where(front, 2 * u / IMAGE[1] - 1, torch.full_like(u, 5.0)).clamp(-5, 5)
    gy = torch.where(front, 2 * v / IMAGE[0] - 1, torch.full_like(v, 5.0)).clamp(-5, 5)
    return [torch.stack([gx[:, n], gy[:, n]], -1)[:, None].contiguous() for n in range(K.shape[1])]


def bench_shape(name, B, N, P, D, C, hw, device, timer, out_path, quick):
    gen = np.random.default_rng(0)
    torch.manual_seed(0)
    K, T = cameras(B, device, gen)
    points, z, valid = ops.candidate_volume(K, T, IMAGE, P, D, 0.0, 0.5, 0.05, backend="warp")
    V = points.shape[1]
    grids = grids_for(points, K, T)
    feats_cf = torch.randn(B, N, C, hw, hw, device=device)
    queries = torch.randn(B, N_QUERIES, 32, device=device)
    shape = dict(shape=name, B=B, N=N, P=P, D=D, C=C, map=hw, V=V)
    el = 4
    gather_bytes = B * V * 3 * el + B * N * C * hw * hw * el + B * V * N * C * el + B * V * N
    # backward: read the sample gradients and the points, zero and write the map gradients
    gather_bwd_bytes = B * V * N * C * el + B * V * 3 * el + 2 * B * N * C * hw * hw * el
    scorer_bytes = B * V * (3 * el + el + 1) + B * N * 64 * hw * hw * el + B * N_QUERIES * V * el

    # ---- gathers alone ---------------------------------------------------------------------------------------------
    maps_ref = [feats_cf[:, n].contiguous().requires_grad_() for n in range(N)]

    def ref_gather_fwd():
        return [F.grid_sample(maps_ref[n], grids[n], mode="bilinear", padding_mode="zeros", align_corners=False)
                for n in range(N)]  # fmt: skip

    def ref_gather_fb():
        out = ref_gather_fwd()
        torch.autograd.grad(sum(o.sum() for o in out), maps_ref)

    t_f = timer(ref_gather_fwd)
    t_fb = timer(ref_gather_fb)
    emit(out_path, case="gather/ref_grid_sample", **shape, fwd_ms=t_f, fwdbwd_ms=t_fb, bwd_ms=t_fb - t_f,
         bytes=gather_bytes, frac_bw=frac(gather_bytes, t_f))  # fmt: skip
    maps_ref.clear()
    for layout, feats in (("cf", feats_cf), ("cl", feats_cf)):
        f = channel_last(feats) if layout == "cl" else feats.detach().clone().requires_grad_()
        fwd = lambda f=f: ops.gather_features(points, f, K, T, IMAGE, backend="warp")
        rec = dict(case=f"gather/warp_{layout}", **shape, fwd_ms=timer(fwd), bytes=gather_bytes)
        if layout == "cl":  # the forward variant with one quad (4 channels) per thread (default: two)
            from policy.bind_ops.kernels import gather as gather_kernels

            default_quads, gather_kernels.VEC_QUADS = gather_kernels.VEC_QUADS, 1
            rec["fwd_1quad_ms"] = timer(fwd)
            rec["frac_bw_1quad"] = frac(gather_bytes, rec["fwd_1quad_ms"])
            gather_kernels.VEC_QUADS = default_quads
        for det in (False, True):
            g = torch.ones(B, V, N * C, device=device)

            def fb(f=f, det=det, g=g):
                out, _ = ops.gather_features(points, f, K, T, IMAGE, backend="warp", deterministic=det)
                torch.autograd.grad(out, f, g)

            rec["fwdbwd_det_ms" if det else "fwdbwd_ms"] = timer(fb)
        rec["bwd_ms"] = rec["fwdbwd_ms"] - rec["fwd_ms"]
        rec["bwd_det_ms"] = rec["fwdbwd_det_ms"] - rec["fwd_ms"]
        rec["frac_bw"] = frac(gather_bytes, rec["fwd_ms"])
        rec["bwd_bytes"] = gather_bwd_bytes
        rec["frac_bw_bwd"] = frac(gather_bwd_bytes, rec["bwd_ms"])
        rec["scatter_plan"] = scatter_plan(device, B, V, N, C, hw)
        emit(out_path, **rec)
        del f
    release(device)
    try:  # (on CPU Warp's activity timing records nothing: every stage is untimed)
        binned_stages(shape, points, channel_last(feats_cf), K, T, timer, out_path)
    except Exception as e:  # a diagnostic case: report it and go on with the rest of the bench
        emit(out_path, case="gather/binned_stages", **shape, error=repr(e))
    release(device)

    # ---- determinism of the backward ------------------------------------------------------------------------------
    f = channel_last(feats_cf)
    g = torch.randn(B, V, N * C, device=device)
    for det in (False, True):
        grads = []
        for _ in range(2):
            out, _ = ops.gather_features(points, f, K, T, IMAGE, backend="warp", deterministic=det)
            grads.append(torch.autograd.grad(out, f, g)[0])
        emit(out_path, case=f"det/gather_{'binned' if det else 'atomic'}", **shape,
             bitwise_equal=bool(torch.equal(grads[0], grads[1])),
             max_abs_diff=float((grads[0] - grads[1]).abs().max()))  # fmt: skip
        if not det:
            atomic_grad = grads[0]
    # correctness on this device at this shape (the tests run tiny shapes): the Warp gather against the torch path,
    # on the first two samples (the gradients of a sample depend on its own inputs only)
    del out
    s2 = slice(0, 2)
    f_ref = feats_cf[s2].detach().clone().requires_grad_()
    ref_out, _ = ops.gather_features(points[s2], f_ref, K[s2], T[s2], IMAGE, backend="torch")
    (ref_grad,) = torch.autograd.grad(ref_out, f_ref, g[s2])
    out, _ = ops.gather_features(points[s2], f[s2], K[s2], T[s2], IMAGE, backend="warp")
    emit(out_path, case="check/gather", **shape, fwd_rel_err=rel_err(out, ref_out),
         bwd_rel_err=rel_err(atomic_grad[s2], ref_grad), bwd_det_rel_err=rel_err(grads[0][s2], ref_grad))  # fmt: skip
    del f, g, grads, out, f_ref, ref_out, ref_grad, atomic_grad  # (B, V, N*C) tensors must not stay in the peaks
    release(device)

    # ---- whole scorer ---------------------------------------------------------------------------------------------
    pe = ops.height_encoding(z, 0.0, 0.5, 16)
    for variant in ("ref", "ref_bf16", "warp", "warp_det", "fused", "fused_det"):
        if quick and variant in ("ref_bf16", "warp_det"):
            continue
        if variant == "warp":  # the reference's own inputs (grids, height encoding) are not held in its peaks
            del pe, grids
            release(device)
        backend = {"ref": "torch", "ref_bf16": "torch"}.get(variant, variant.removesuffix("_det"))
        scorer = ops.CandidateScorer(N, C, (64, 64), 32, 16, 0.0, 0.5, backend=backend,
                                     deterministic=variant.endswith("_det")).to(device)  # fmt: skip
        f = feats_cf.detach().clone().requires_grad_() if variant.startswith("ref") else channel_last(feats_cf)
        params = [f, *scorer.parameters()]
        if variant.startswith("ref"):
            maps = [f[:, n] for n in range(N)]

            def fwd(scorer=scorer, maps=maps):
                s = [F.grid_sample(maps[n], grids[n], mode="bilinear", padding_mode="zeros", align_corners=False)
                     .squeeze(2).transpose(1, 2) for n in range(N)]  # fmt: skip
                x = torch.cat(s + [pe], -1)
                return torch.einsum("btc,bvc->btv", queries, scorer.mlp(x))
        else:

            def fwd(scorer=scorer, f=f):
                return scorer(points, z, valid, f, K, T, IMAGE, queries)

        ctx = torch.autocast(device.type, dtype=torch.bfloat16) if variant == "ref_bf16" else contextlib.nullcontext()

        def fb(fwd=fwd, params=params, ctx=ctx):
            with ctx:
                out = fwd()
            torch.autograd.grad(out.float().square().mean(), params)

        try:
            with ctx:
                t_f = timer(fwd)
            t_fb = timer(fb)
            with ctx:
                loss = fwd().float().square().mean()
            t_b = timer(lambda loss=loss, params=params: torch.autograd.grad(loss, params, retain_graph=True))
            del loss
            release(device)
            peak, extra = peak_gib(device, fb)
            emit(out_path, case=f"scorer/{variant}", **shape, fwd_ms=t_f, bwd_ms=t_b, fwdbwd_ms=t_fb,
                 peak_GiB=peak, peak_above_inputs_GiB=extra, bytes=scorer_bytes,
                 frac_bw_fwd=frac(scorer_bytes, t_f))  # fmt: skip
        except torch.OutOfMemoryError as e:
            emit(out_path, case=f"scorer/{variant}", **shape, error=f"OOM: {str(e)[:120]}")
        del scorer, f, params, fwd, fb
        release(device)

    # fused path, piece by piece (kernels called directly)
    try:
        fused_parts(shape, points, z, valid, feats_cf, K, T, queries, device, timer, out_path)
    except Exception as e:  # noqa: BLE001 - a breakdown failure must not stop the run
        emit(out_path, case="fused/parts", **shape, error=repr(e)[:200])
    release(device)

    # fused determinism, and the fused path against the unfused one (same weights) on this device
    unfused = ops.CandidateScorer(N, C, (64, 64), 32, 16, 0.0, 0.5, backend="warp").to(device)
    f = channel_last(feats_cf)
    logits_u = unfused(points, z, valid, f, K, T, IMAGE, queries)
    grads_u = torch.autograd.grad(logits_u.square().mean(), [f, *unfused.parameters()])
    for det in (False, True):
        scorer = ops.CandidateScorer(N, C, (64, 64), 32, 16, 0.0, 0.5, backend="fused", deterministic=det).to(device)
        scorer.load_state_dict(unfused.state_dict())
        grads = []
        for _ in range(2):
            logits = scorer(points, z, valid, f, K, T, IMAGE, queries)
            grads.append(torch.autograd.grad(logits.square().mean(), [f, *scorer.parameters()]))
        eq = all(torch.equal(a, b) for a, b in zip(*grads, strict=True))
        diff = max(float((a - b).abs().max()) for a, b in zip(*grads, strict=True))
        worst = max(rel_err(a, b) for a, b in zip(grads[0], grads_u, strict=True))
        emit(out_path, case=f"det/fused_{'binned' if det else 'atomic'}", **shape, bitwise_equal=eq,
             max_abs_diff=diff, logits_rel_err_vs_unfused=rel_err(logits, logits_u),
             max_grad_rel_err_vs_unfused=worst)  # fmt: skip
        del scorer, grads, logits
        release(device)
    del unfused, f, logits_u, grads_u
    release(device)


def binned_stages(shape, points, f, K, T, timer, out_path, reps: int = 10) -> None:
    """Device time of each launch of the deterministic (binned) gather backward, from Warp's activity timing
    (CUDA events around every kernel, memset and memcpy); `untimed_ms` is the rest of the backward's time
    (the radix sort's CUB kernels, which Warp's timing does not see, and launch gaps)."""
    import warp as wp

    B, V = points.shape[:2]
    g = torch.ones(B, V, f.shape[1] * f.shape[2], device=points.device)

    def bwd():
        warp_adapter._scatter_to_maps(points, K, T, g, f.shape[2], IMAGE, tuple(f.shape), f.stride(), True)

    from policy.bind_ops.kernels import binned

    default = binned.CELL_UNROLL
    try:
        for unroll in (1, 4):  # samples loaded per step of the walk over a cell (bit-identical results)
            binned.CELL_UNROLL = unroll
            total = timer(bwd)
            wp.timing_begin(cuda_filter=wp.TIMING_ALL)
            for _ in range(reps):
                bwd()
            stages: dict[str, float] = {}
            for r in wp.timing_end():
                stages[r.name] = stages.get(r.name, 0.0) + r.elapsed / reps
            emit(out_path, case="gather/binned_stages", **shape, cell_unroll=unroll, total_ms=total,
                 stages_ms={k: round(v, 4) for k, v in stages.items()},
                 untimed_ms=total - sum(stages.values()))  # fmt: skip
    finally:
        binned.CELL_UNROLL = default


def fused_parts(shape, points, z, valid, feats, K, T, queries, device, timer, out_path) -> None:
    """Times the pieces of the fused path: premultiplied maps (torch einsum), forward kernel, backward kernel
    (atomic scatter), backward kernel storing dL/da1 + the binned scatter (deterministic)."""
    import warp as wp

    from policy.bind_ops.kernels import fused

    B, V = points.shape[:2]
    scorer = ops.CandidateScorer(shape["N"], shape["C"], (64, 64), 32, 16, 0.0, 0.5, backend="fused").to(device)
    f = channel_last(feats)
    with torch.no_grad():
        G, params = warp_adapter._fused_weights(scorer, f)
    w = lambda t: wp.from_torch(t)
    wts = warp_adapter._fused_wp_weights(list(params))
    h, wd = G.shape[2], G.shape[3]
    logits = torch.empty(B, N_QUERIES, V, device=device)
    grad_logits = torch.randn_like(logits)
    n_blocks, n_tiles = fused.backward_sizes(wp.device_from_torch(points.device), B, V, 64)  # with its index
    zeros = lambda *sz: torch.zeros(*sz, device=device)
    parts = {"dWpe": zeros(n_blocks, 64, 16), "db1": zeros(n_blocks, 64), "dW2": zeros(n_blocks, 64, 64),
             "db2": zeros(n_blocks, 64), "dW3": zeros(n_blocks, 32, 64), "db3": zeros(n_blocks, 32),
             "dq": zeros(n_tiles, N_QUERIES, 32)}  # fmt: skip
    parts = {k: w(v) for k, v in parts.items()}
    grad_G = torch.zeros_like(G)
    da1 = torch.empty(B, V, 64, device=device)
    common = [w(points), w(z), w(valid), w(K), w(T), w(G.view(-1)), (h, wd), IMAGE, 0.0, 0.5]

    def run_fwd():
        with warp_adapter._torch_stream(device):
            fused.fused_forward(*common, wts, w(queries), w(logits))

    def run_bwd(store):
        with warp_adapter._torch_stream(device):
            fused.fused_backward(*common, wts, w(queries), w(grad_logits), store, w(grad_G.view(-1)), w(da1), parts)

    def run_binned():
        cl = G.permute(0, 1, 4, 2, 3)
        warp_adapter._scatter_to_maps(points, K, T, da1, 0, IMAGE, tuple(cl.shape), cl.stride(), True)

    def run_shared():
        cl = grad_G.permute(0, 1, 4, 2, 3).flatten(0, 1)
        with warp_adapter._torch_stream(device):
            warp_adapter._kernels().gather_backward_scatter(w(points), w(K), w(T), w(da1), 0, IMAGE, w(cl))

    def run_premultiply():
        with torch.no_grad():
            warp_adapter._fused_weights(scorer, f)

    emit(out_path, case="fused/parts", **shape, premultiply_ms=timer(run_premultiply), fwd_kernel_ms=timer(run_fwd),
         bwd_kernel_atomic_ms=timer(lambda: run_bwd(False)), bwd_kernel_store_da1_ms=timer(lambda: run_bwd(True)),
         shared_scatter_ms=timer(run_shared), binned_scatter_ms=timer(run_binned))  # fmt: skip


def scatter_plan(device, B, V, N, C, hw) -> dict | None:
    """The shared-memory scatter's configuration for this shape (None: global-atomic fallback)."""
    import warp as wp

    from policy.bind_ops import kernels

    if device.type == "cuda" and device.index is None:  # Warp needs the index (a bare "cuda" failed on the H200)
        device = torch.device("cuda", torch.cuda.current_device())
    plan = kernels.scatter_plan(wp.device_from_torch(device), B, V, N, C, hw, hw)
    keys = ("group", "hw_pad", "block", "n_groups", "n_splits")
    return None if plan is None else dict(zip(keys, plan, strict=True))


def channel_last(feats: torch.Tensor) -> torch.Tensor:
    """A leaf copy of feats (B, N, C, h, w) whose memory is channel-last (B, N, h, w, C)."""
    return feats.detach().permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3).requires_grad_()


COPY_BW: dict[str, float] = {}


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """||a - b|| / ||b|| in float64."""
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def frac(nbytes: float, ms: float) -> float | None:
    bw = COPY_BW.get("bytes_per_s")
    return None if not bw or ms <= 0 else nbytes / (ms * 1e-3) / bw


def release(device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.empty_cache()


def bench_copy(device, timer, out_path, small):
    n = (64 << 20) if small else (1 << 30)
    a = torch.empty(n // 4, dtype=torch.float32, device=device).uniform_()
    b = torch.empty_like(a)
    t = timer(lambda: b.copy_(a))
    bw = 2 * n / (t * 1e-3)  # read + write
    COPY_BW["bytes_per_s"] = bw
    emit(out_path, case="copy", bytes=2 * n, ms=t, GBps=bw / 1e9)


def _num(r: dict, key: str, width: int = 9) -> str:
    v = r.get(key)
    return f"{v:>{width}.3f}" if isinstance(v, (int, float)) else f"{'-':>{width}}"


def table() -> None:
    """Compact summary of RESULTS, then the ratios against the issue's targets."""
    print("\n" + "=" * 110)
    heads = ("fwd ms", "bwd ms", "fwd+bwd", "det f+b")
    print(f"{'case':<24}{'shape':<7}" + "".join(f"{h:>9}" for h in heads) + f"{'peak GiB':>10}{'frac bw':>9}")
    for r in RESULTS:
        case, shape = r["case"], r.get("shape", "")
        if case == "device":
            print(f"device: {r['name']} (torch {r['torch']}, warp {r['warp']})")
        elif case == "copy":
            print(f"{'copy':<31}{r['ms']:>9.3f}  {r['GBps']:.0f} GB/s")
        elif case == "fused/parts":
            keys = ("premultiply_ms", "fwd_kernel_ms", "bwd_kernel_atomic_ms", "bwd_kernel_store_da1_ms",
                    "shared_scatter_ms", "binned_scatter_ms")  # fmt: skip
            print(f"{case:<24}{shape:<7}" + (r.get("error") or "  ".join(f"{k}={r[k]:.3f}" for k in keys)))
        elif case.startswith("det/"):
            extra = ""
            if "logits_rel_err_vs_unfused" in r:
                extra = (f"  vs unfused: logits {r['logits_rel_err_vs_unfused']:.1e}, "
                         f"grads <= {r['max_grad_rel_err_vs_unfused']:.1e}")  # fmt: skip
            print(f"{case:<24}{shape:<7}bitwise_equal={r['bitwise_equal']}  max|diff|={r['max_abs_diff']:.2e}{extra}")
        elif case.startswith("check/"):
            errs = "  ".join(f"{k}={v:.1e}" for k, v in r.items() if k.endswith("rel_err"))
            print(f"{case:<24}{shape:<7}{errs}")
        else:
            r = dict(r, frac=r.get("frac_bw", r.get("frac_bw_fwd")))
            cols = "".join(_num(r, k) for k in ("fwd_ms", "bwd_ms", "fwdbwd_ms", "fwdbwd_det_ms"))
            print(f"{case:<24}{shape:<7}{cols}{_num(r, 'peak_GiB', 10)}{_num(r, 'frac')}  {r.get('error', '')}")
    by = {(r["case"], r.get("shape")): r for r in RESULTS}
    for shape in ("ref", "large", "small"):
        ref, fused = by.get(("scorer/ref", shape), {}), by.get(("scorer/fused", shape), {})
        if "fwdbwd_ms" in ref and "fwdbwd_ms" in fused:
            line = f"[{shape}] fused fwd+bwd {ref['fwdbwd_ms'] / fused['fwdbwd_ms']:.2f}x faster than ref (target 5x)"
            if ref.get("peak_GiB") and fused.get("peak_GiB"):
                line += f", {ref['peak_GiB'] / fused['peak_GiB']:.2f}x less peak memory (target 4x)"
            print(line)
        g_ref, g_cl = by.get(("gather/ref_grid_sample", shape), {}), by.get(("gather/warp_cl", shape), {})
        if "bwd_ms" in g_ref and "bwd_ms" in g_cl:
            speed = g_ref["bwd_ms"] / max(g_cl["bwd_ms"], 1e-9)
            speed_det = g_ref["bwd_ms"] / max(g_cl["bwd_det_ms"], 1e-9)
            frac_bw = g_cl.get("frac_bw") or float("nan")
            frac_1q = g_cl.get("frac_bw_1quad") or float("nan")
            print(
                f"[{shape}] gather backward {speed:.2f}x (atomic) / {speed_det:.2f}x (deterministic) faster than "
                f"grid_sample's (target 5x); gather forward at {frac_bw:.2f} of copy bandwidth ({frac_1q:.2f} with "
                f"one quad per thread; target >= 0.5)"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--small", action="store_true", help="tiny shapes (CPU smoke test)")
    ap.add_argument("--only", choices=["ref", "large"], help="run one shape")
    args = ap.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("no CUDA device; use --device cpu --small")
    out_dir = os.environ.get("OUT")
    out_path = Path(out_dir) / "kernels.jsonl" if out_dir else None
    if out_path is not None:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text("")
    t0 = time.time()
    if device.type == "cuda":
        emit(out_path, case="device", name=torch.cuda.get_device_name(), torch=torch.__version__,
             warp=__import__("warp").__version__)  # fmt: skip
    timer = Timer(device, warmup=1 if args.small else 3, iters=3 if args.small else 15)
    bench_copy(device, timer, out_path, args.small)
    if args.small:
        shapes = [("small", 2, 2, 8, 4, 8, 8)]
    else:
        shapes = [("ref", 16, 2, 56, 32, 32, 56), ("large", 64, 2, 64, 32, 64, 64)]
        if args.only:
            shapes = [s for s in shapes if s[0] == args.only]
    for name, B, N, P, D, C, hw in shapes:
        if name == "large":
            timer.iters = 7  # ~0.2 s per reference iteration here (keeps the whole run under ~3 min)
        bench_shape(name, B, N, P, D, C, hw, device, timer, out_path, quick=args.small)
    table()
    print(f"total {time.time() - t0:.1f} s")


if __name__ == "__main__":
    main()
