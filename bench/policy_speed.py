"""Training throughput of the default policies (BIND, ACT, Motion Tracks, diffusion) on synthetic 128 x 128 batches.

One JSON line per case: samples/s of a full training step (forward, backward, AdamW step) under
bf16 autocast on CUDA (fp32 on CPU), the inference latency of one chunk for the whole batch
(`infer_chunk_ms`; diffusion: all its `infer_steps` DDIM steps), the peak GPU memory, and the parameter
count. Cameras are the cube scene's nominal scene camera and a wrist camera; images are random (speed
does not depend on content).

    PYTHONPATH=$PWD python bench/policy_speed.py                 # all policies, B = 64
    PYTHONPATH=$PWD python bench/policy_speed.py --batch 32 128 --policies bind --backend torch warp fused
    PYTHONPATH=$PWD python bench/policy_speed.py --policies bind --backend torch torch+amp   # scorer_amp
    PYTHONPATH=$PWD python bench/policy_speed.py --policies bind --profile 3   # + where a step's time goes
    PYTHONPATH=$PWD python bench/policy_speed.py --policies bind --backend factored+amp+keep+tf32+cgraph

A `+tf32` flag lets the case's float32 GEMMs run on TF32 tensor cores (`torch.backends.cuda.matmul.allow_tf32`;
a bf16 training run on CUDA turns it on too, `policy/train/loop.py`; cuDNN's convolutions use TF32 by default
already), for that case only.

`--profile N` records N more training steps with torch.profiler and adds the ops with the most self time
(device time on CUDA, CPU time on CPU) to the JSON line as `top_ops` [ms per step], and writes the whole table
to $OUT/profile-POLICY-BACKEND-bB.txt when OUT is set.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import benchlog  # bench/ is sys.path[0] when a bench script runs
import numpy as np
import torch

from bindgen.camera import extrinsics_from_mujoco, intrinsics_from_fovy, look_at_quat
from bindgen.rotation import quat_to_mat
from policy import make_policy
from policy.config import config_from_dict
from policy.processing import compute_stats
from policy.train.config import compile_model


def synthetic_batch(B: int, cfg, device, seed: int = 0) -> dict[str, torch.Tensor]:
    H, W = cfg.image_size
    T = cfg.chunk
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    look = np.array([0.42, 0.0, 0.05])
    eye = look + np.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4)])
    Ks, Ts = intrinsics_from_fovy(45.0, W, H), extrinsics_from_mujoco(eye, quat_to_mat(look_at_quat(eye, look)))
    a, b = 2 / np.sqrt(5), 1 / np.sqrt(5)
    wrist_xmat = np.array([[0.0, -a, b], [1.0, 0.0, 0.0], [0.0, b, a]])
    K = np.zeros((B, 2, 3, 3))
    Tw = np.zeros((B, 2, 4, 4))
    tcp = np.stack([rng.uniform(0.4, 0.6, B), rng.uniform(-0.2, 0.2, B), rng.uniform(0.05, 0.3, B)], -1)
    for i in range(B):
        K[i] = np.stack([Ks, intrinsics_from_fovy(75.0, W, H)])
        Tw[i] = np.stack([Ts, extrinsics_from_mujoco(tcp[i] + np.array([0.05, 0.0, 0.06]), wrist_xmat)])
    pos = tcp[:, None] + rng.normal(scale=0.03, size=(B, T, 3))
    rot = np.broadcast_to(np.array([-1.0, 0, 0, 0, 1, 0]), (B, T, 6))
    grip = rng.choice([0.0, 0.08], size=(B, T, 1))
    f = dict(dtype=torch.float32, device=device)
    return {
        "images": torch.randint(0, 256, (B, 2, H, W, 3), dtype=torch.uint8, generator=gen).to(device),
        "intrinsics": torch.tensor(K, **f),
        "extrinsics": torch.tensor(Tw, **f),
        "state": torch.tensor(np.concatenate([tcp, rot[:, 0], rng.uniform(0, 0.08, (B, 1))], -1), **f),
        "action": torch.tensor(np.concatenate([pos, rot, grip], -1), **f),
        "action_is_pad": torch.zeros(B, T, dtype=torch.bool, device=device),
    }


def policy_overrides(name: str, backend: str, grid: int | None = None) -> dict:
    """The config overrides a backend word names: BACKEND[+amp][+keep][+logits][+wgather|+gsample][+compile|+cgraph]
    (BIND's scorer; +wgather / +gsample: scorer_sampler "warp" / "grid_sample", where the default, "auto", is
    "warp" on CUDA; others: {})."""
    be, *flags = backend.split("+")
    cfg = {"backend": be, "scorer_amp": "amp" in flags} if name == "bind" else {}
    if name == "bind" and "keep" in flags:
        cfg["scorer_recompute"] = False
    if name == "bind" and "logits" in flags:
        cfg["scorer_fused_ce"] = False
    if name == "bind" and "wgather" in flags:
        cfg["scorer_sampler"] = "warp"
    if name == "bind" and "gsample" in flags:
        cfg["scorer_sampler"] = "grid_sample"
    if name == "bind" and grid:
        cfg["pixel_grid"] = grid
    return cfg


def bench(name: str, B: int, backend: str, device: torch.device, steps: int, warmup: int, profile_n: int = 0,
          grid: int | None = None) -> dict:
    flags = backend.split("+")[1:]
    before = torch.backends.cuda.matmul.allow_tf32
    if "tf32" in flags:
        torch.backends.cuda.matmul.allow_tf32 = True
    try:
        return _bench(name, B, backend, flags, device, steps, warmup, profile_n, grid)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = before


def _bench(name: str, B: int, backend: str, flags: list[str], device: torch.device, steps: int, warmup: int,
           profile_n: int, grid: int | None) -> dict:
    cfg = policy_overrides(name, backend, grid)
    batch = synthetic_batch(B, config_from_dict(name, cfg), device)
    # the stats also give BIND its (data-driven) height range
    pol = make_policy(name, cfg, stats=compute_stats(batch["state"], batch["action"])).to(device)
    # +compile: torch.compile's default mode; +cgraph: mode "reduce-overhead" (CUDA graphs), the trainer's compile=
    model = (compile_model(pol, "reduce-overhead") if "cgraph" in flags else
             compile_model(pol, "default") if "compile" in flags else pol)
    opt = torch.optim.AdamW(pol.parameters(), lr=1e-4)
    cuda = device.type == "cuda"

    def step():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cuda):
            loss, _ = model(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    t_first = time.perf_counter()
    for i in range(warmup):
        step()
        if i == 0:
            if cuda:
                torch.cuda.synchronize()
            first_s = time.perf_counter() - t_first  # with torch.compile: tracing, compiling and capturing
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    graphs = int(torch._dynamo.utils.counters["stats"]["unique_graphs"])
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if cuda:
        torch.cuda.synchronize()
    dt = (time.perf_counter() - t0) / steps
    pol.eval()
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cuda):
        obs = {k: v for k, v in batch.items() if not k.startswith("action")}
        pol.predict_action_chunk(obs)
        if cuda:
            torch.cuda.synchronize()
        t1 = time.perf_counter()
        for _ in range(max(1, steps // 2)):
            pol.predict_action_chunk(obs)
        if cuda:
            torch.cuda.synchronize()
    dt_inf = (time.perf_counter() - t1) / max(1, steps // 2)
    extra = {}
    if profile_n:
        pol.train()
        extra["top_ops"], table = benchlog.profile_steps(step, profile_n, cuda)
        if os.environ.get("OUT"):
            with open(os.path.join(os.environ["OUT"], f"profile-{name}-{backend}-b{B}.txt"), "w") as f:
                f.write(table)
    return {
        "policy": name, "backend": backend if name == "bind" else backend.replace("torch", "-"),
        "card": torch.cuda.get_device_name(device) if cuda else "cpu", "batch": B, "device": str(device),
        "train_step_ms": round(dt * 1e3, 2), "train_samples_per_s": round(B / dt, 1),
        "first_step_s": round(first_s, 2) if warmup else None, "compiled_graphs": graphs,
        "infer_chunk_ms": round(dt_inf * 1e3, 2),
        "peak_GiB": round(torch.cuda.max_memory_allocated() / 2**30, 2) if cuda else None,
        "params": sum(p.numel() for p in pol.parameters()),
        "candidates": pol.config.n_candidates if name == "bind" else None,
        "grid": pol.config.pixel_grid if name == "bind" else None,
        "infer_steps": pol.config.infer_steps if name == "diffusion" else None,
        **extra,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policies", nargs="+", default=["bind", "act", "motion_tracks", "diffusion"])
    ap.add_argument("--batch", nargs="+", type=int, default=[64])
    ap.add_argument("--backend", nargs="+", default=["torch"],
                    help="BIND scorer backends to time; BACKEND+amp runs its candidate MLP in bf16 (scorer_amp), "
                         "+keep keeps the factored scorer's activations (scorer_recompute=False), +logits scores "
                         "'tiled' with its logits kernel and torch's cross-entropy (scorer_fused_ce=False), +compile "
                         "wraps the policy in torch.compile, +cgraph in torch.compile(mode='reduce-overhead') with "
                         "its CUDA graphs (any policy)")
    ap.add_argument("--grid", type=int, default=None, help="BIND's pixel grid P (default: the config's)")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="profile N more steps (top ops in the JSON)")
    args = ap.parse_args()
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    for name in args.policies:
        for backend in args.backend if name == "bind" else sorted({"torch"} | {
                f"torch+{f}" for b in args.backend for f in ("compile", "cgraph") if f in b.split("+")}):
            for B in args.batch:
                try:
                    rec = bench(name, B, backend, device, args.steps, args.warmup, args.profile, args.grid)
                    print(json.dumps(rec), flush=True)
                except Exception as e:  # one failing case (e.g. OOM, missing Warp) must not hide the others
                    print(json.dumps({"policy": name, "backend": backend, "batch": B, "error": repr(e)[:300]}),
                          flush=True)
                if device.type == "cuda":
                    torch.cuda.empty_cache()


if __name__ == "__main__":
    main()
