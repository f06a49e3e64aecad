"""The factored BIND scorer (policy/bind_ops/factored.py) against the torch reference path, at the kernel bench's
shapes.

One JSON line per case (also appended to $OUT/scorer.jsonl when OUT is set): median forward, forward+backward
[ms] (CUDA events on a GPU), peak memory above the inputs [GiB], and the error of its logits and feature-map
gradient against the float32 torch reference (relative error and cosine similarity). Cases:

* ref: `CandidateScorer(backend="torch")` in float32 (grid_sample per view + concat + MLP + einsum: the
  reference's path; `shared/bench/ref_gather.py` is the issue's baseline, run it in the same call);
* ref_bf16: the same under bf16 autocast;
* factored / factored_keep: policy/bind_ops/factored.py in float32, recomputing activations per chunk / keeping them;
* factored_bf16 / factored_bf16_keep: the same under bf16 autocast (tensor-core GEMMs);
* factored_bf16_det: factored_bf16 with `deterministic=True` (gather sampling, ordered backward): the cost of a
  bit-reproducible backward (`bitwise_repeat`: two backward passes gave the same map gradient bit for bit);
* factored_bf16_keep_wgather: factored_bf16_keep sampling the other view with the Warp gather (`sampler="warp"`:
  projection in the kernel, binned backward) instead of grid_sample;
* factored_bf16_keep_wgather_graphed: the same scorer as the trainer runs it on CUDA (`compile=auto`): its
  forward through `policy.train.config.compile_model(mode="reduce-overhead")` (inductor fuses the elementwise
  passes over the (B, V, hidden) activations; CUDA graphs on a GPU), the backward from autograd, graphed with it;
  fwd+bwd only (`fwd_ms` null: an inference graph would be a second compile), compile time in `compile_s`;
  factored_bf16_keep_graphed: the same with grid_sample (the sampler the CPU uses; needs no Warp);
* tiled / tiled_bf16: the factored scorer's per-candidate part as Warp tile kernels (policy/bind_ops/kernels/tiled.py),
  float32 / bf16 GEMM operands (tensor cores on CUDA);
* tiled_bf16_xent / tiled_bf16_ce: the training loss instead of the logits, against a random valid candidate per
  chunk step: tiled_bf16's logits and torch's cross-entropy, and the cross-entropy fused into the tiled kernels
  (`factored.cross_entropy_volume`: no (B, T, V) logits); the backward from the summed ce. The fused case's
  errors are against the unfused one (`ce_rel_err`, `dfeats_cos`);
* triton / triton_bf16: the same per-candidate part as Triton kernels (policy/bind_ops/triton_scorer.py:
  tiles in registers, float32 (IEEE) / bf16 dot operands); triton_bf16_graphed: through compile_model as
  factored_bf16_keep_graphed is; triton_bf16_b128 / _w8 / _w2 / _b32 (and _graphed): other tiles and warps
  (`TRITON_TUNING`).
  A Triton case that fails to compile or launch is recorded with its error.

    python bench/scorer.py                       # GPU: reference shape (B16 N2 P56 D32 C32, 56 x 56) and B64 P32
    python bench/scorer.py --device cpu --small  # smoke test
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import benchlog  # bench/ is sys.path[0] when a bench script runs
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from kernels import IMAGE, N_QUERIES, Timer, cameras, peak_gib  # noqa: E402

from policy import bind_ops as ops  # noqa: E402
from policy.bind_ops import factored  # noqa: E402
from policy.train.config import compile_model  # noqa: E402

SHAPES = {  # name: (B, N, P, D, C, map side)
    "reference": (16, 2, 56, 32, 32, 56),
    "train_b64_p32": (64, 2, 32, 32, 32, 32),
    "train_b64_p56": (64, 2, 56, 32, 32, 32),
}
SMALL = {"small": (2, 2, 8, 4, 16, 8)}  # C = 16: the smallest width the Triton dots tile
CPU = {"cpu_b4_p32_d8": (4, 2, 32, 8, 32, 32)}  # a CPU-sized shape (the training grid, fewer heights)
CASES = ("ref", "ref_bf16", "factored", "factored_keep", "factored_bf16", "factored_bf16_keep", "factored_bf16_det",
         "factored_bf16_keep_graphed", "factored_bf16_keep_wgather", "factored_bf16_keep_wgather_graphed", "tiled",
         "tiled_bf16", "tiled_bf16_xent", "tiled_bf16_ce", "triton", "triton_bf16", "triton_bf16_graphed",
         "triton_bf16_b128", "triton_bf16_b128_graphed", "triton_bf16_w8", "triton_bf16_w2", "triton_bf16_b32")
TRITON_TUNING = {"_b128": {"block": 128}, "_w8": {"warps": 8}, "_w2": {"warps": 2}, "_b32": {"block": 32}}
"""The Triton cases' tile size / warps other than the defaults (`triton_scorer.TUNING`), by case-name suffix (before
"_graphed"); each record names the tuning it ran."""


def emit(rec: dict) -> None:
    benchlog.emit(rec, benchlog.out_path("scorer.jsonl"))


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double().flatten(), b.detach().double().flatten()
    return float((a @ b) / (a.norm() * b.norm()).clamp_min(1e-300))


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).norm() / b.norm().clamp_min(1e-300))


def bench_shape(name, B, N, P, D, C, hw, device, timer, cases, profile_n: int = 0) -> None:
    gen = np.random.default_rng(0)
    torch.manual_seed(0)
    K, T = cameras(B, device, gen)
    points, z, valid = ops.candidate_volume(K, T, IMAGE, P, D, 0.0, 0.5, 0.05, backend="torch")
    V = points.shape[1]
    feats = torch.randn(B, N, C, hw, hw, device=device)
    queries = torch.randn(B, N_QUERIES, 32, device=device)
    grad = torch.randn(B, N_QUERIES, V, device=device) * valid[:, None]
    target = torch.multinomial(valid.float(), N_QUERIES, replacement=True)  # (B, T) valid candidates
    scorer = ops.CandidateScorer(N, C, (64, 64), 32, 16, 0.0, 0.5, backend="torch").to(device)
    shape = dict(shape=name, B=B, N=N, P=P, D=D, C=C, hw=hw, V=V, device=str(device),
                 card=torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu")
    ref_logits = ref_grad = xent = None
    for case in cases:
        if case.startswith("triton"):
            from policy.bind_ops import triton_scorer

            base = case.removesuffix("_graphed")
            tuning = next((t for sfx, t in TRITON_TUNING.items() if base.endswith(sfx)), {})
            triton_scorer.TUNING.update({**triton_scorer.DEFAULT_TUNING, **tuning})
            shape_t = dict(triton_tuning=dict(triton_scorer.TUNING))
        else:
            shape_t = {}
        amp = "bf16" in case
        keep = "_keep" in case
        det = case.endswith("_det")
        graphed = case.endswith("_graphed")
        sampler = "warp" if case.removesuffix("_graphed").endswith("_wgather") else "grid_sample"
        f = feats.clone().requires_grad_()

        loss = case.endswith(("_xent", "_ce"))

        def fwd(f=f, case=case, amp=amp, keep=keep, det=det, sampler=sampler):
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                if case.startswith("ref"):
                    return scorer(points, z, valid, f, K, T, IMAGE, queries).float()
                if case.endswith("_ce"):
                    return factored.cross_entropy_volume(scorer, points, z, valid, f, K, T, IMAGE, queries, P, D,
                                                         target)[0]
                out = factored.score_volume(scorer, points, z, valid, f, K, T, IMAGE, queries, P, D,
                                            recompute=not keep, deterministic=det, tiled=case.startswith("tiled"),
                                            sampler=sampler, triton=case.startswith("triton"))
                if case.endswith("_xent"):
                    return torch.nn.functional.cross_entropy(out.flatten(0, 1), target.flatten(),
                                                             reduction="none").view(B, -1)
                return out

        if graphed:
            fwd = compile_model(fwd, "reduce-overhead")

        def fb(fwd=fwd, f=f, loss=loss, graphed=graphed):
            if graphed:  # a new step: the graph's outputs of the last call may be overwritten now
                torch.compiler.cudagraph_mark_step_begin()
            out = fwd()
            (gf,) = torch.autograd.grad(out.sum() if loss else out, [f], None if loss else grad)
            if graphed:  # the graph's own buffers: the next replay writes over them
                out, gf = out.clone(), gf.clone()
            return out, gf

        try:
            acc = {}
            peak = None
            if graphed:
                # compile (cudagraph trees record on a later call than the first); the graph's memory pool is
                # allocated while it records and stays allocated, so its peak is measured over these calls (after
                # them memory_allocated already holds the pool and a replay allocates nothing)
                t0 = time.perf_counter()
                _, peak = peak_gib(device, lambda: [fb() for _ in range(3)])
                acc["compile_s"] = round(time.perf_counter() - t0, 1)
                t_f = None
            else:
                with torch.no_grad():
                    t_f = timer(fwd)
            t_fb = timer(fb)
            if profile_n and not graphed:  # where the time goes: the scorer's own kernels against the torch around them
                acc["top_ops"], _ = benchlog.profile_steps(fb, profile_n, device.type == "cuda")
            if device.type == "cuda" and not graphed:
                torch.cuda.synchronize()
                base = torch.cuda.memory_allocated()
                torch.cuda.reset_peak_memory_stats()
                out, gf = fb()
                torch.cuda.synchronize()
                peak = (torch.cuda.max_memory_allocated() - base) / 2**30
            else:
                out, gf = fb()
            if case == "ref":
                ref_logits, ref_grad = out.detach(), gf.detach()
            acc["bitwise_repeat"] = bool(torch.equal(gf, fb()[1]))  # the same map gradient, bit for bit?
            if case.endswith("_xent"):
                xent = out.detach(), gf.detach()
            if loss:
                if case.endswith("_ce") and xent is not None:
                    acc.update(ce_rel_err=rel(out, xent[0]), dfeats_rel_err=rel(gf, xent[1]),
                               dfeats_cos=cosine(gf, xent[1]))
            elif ref_logits is not None:
                ok = valid[:, None].expand_as(out)
                acc.update(logits_rel_err=rel(out[ok], ref_logits[ok]), logits_cos=cosine(out[ok], ref_logits[ok]),
                           dfeats_rel_err=rel(gf, ref_grad), dfeats_cos=cosine(gf, ref_grad))
            t_f = None if t_f is None else round(t_f, 3)
            emit({"case": f"scorer/{case}", **shape, **shape_t, "fwd_ms": t_f, "fwdbwd_ms": round(t_fb, 3),
                  "peak_above_inputs_GiB": None if peak is None else round(peak, 3), **acc})
            del out, gf
        except torch.cuda.OutOfMemoryError as e:
            emit({"case": f"scorer/{case}", **shape, "error": f"OOM: {str(e)[:120]}"})
        except Exception as e:  # a case that fails to compile or launch is a datum of the run, not its end
            if not case.startswith("triton"):
                raise
            emit({"case": f"scorer/{case}", **shape, "error": f"{type(e).__name__}: {str(e)[:300]}"})
        if device.type == "cuda":
            torch.cuda.empty_cache()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--small", action="store_true", help="tiny shape (smoke test)")
    ap.add_argument("--shapes", nargs="+", default=None, help=f"of {list(SHAPES) + list(CPU)}")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="also N forward + backward passes of each eager case under torch.profiler: its ops with the "
                         "most self time (top_ops, ms per pass)")
    args = ap.parse_args()
    device = torch.device(args.device)
    known = {**SHAPES, **CPU}
    shapes = SMALL if args.small else {k: known[k] for k in (args.shapes or SHAPES)}
    timer = Timer(device, warmup=2, iters=args.iters)
    t0 = time.perf_counter()
    for name, (B, N, P, D, C, hw) in shapes.items():
        bench_shape(name, B, N, P, D, C, hw, device, timer, args.cases, args.profile)
    print(f"# {time.perf_counter() - t0:.1f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
