"""BIND's training step under torch.compile: the Warp geometry ops are torch custom ops, so the step traces as one
graph (a CUDA-graph capture of it, `compile=reduce-overhead`, then holds the whole step), and the compiled step
computes what the eager one does. CPU: dynamo + AOT autograd with the eager backend (the tracing, the fake
tensors and the custom ops' autograd are real; inductor's C++ compile is skipped)."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch
from policy_fixtures import make_batch
from test_kernels_gather import scene
from test_kernels_reference import IMAGE, random_rig

from policy import make_policy
from policy.bind_ops import warp_adapter
from policy.processing import compute_stats
from policy.train.config import compile_model

H = W = 32
T = 3
TINY = dict(backbone=dict(name="cnn", feature_dim=8, widths=(8, 16, 16), norm_groups=4, token_dim=16, stride=4),
            image_size=(H, W), chunk=T, pixel_grid=4, n_heights=4, scorer_hidden=(16,), phi_dim=8, head_hidden=(16,),
            query_hidden=16, z_range=(0.0, 0.45), cam_margin=0.05, query_cond="tcp_global")
TOL = 1e-5  # float32: max |compiled - eager| / max |eager|, loss and every gradient
# inductor's fused kernels reorder float32 sums (and its CUDA graphs replay them): a looser bound, still far below
# any bug's (a wrong sign or a dropped term is O(1))
TOL_INDUCTOR = 1e-4
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
DEVICES = ["cpu", pytest.param("cuda", marks=CUDA)]


@contextlib.contextmanager
def _no_tf32():
    """float32 GEMMs and convolutions on CUDA both ways (TF32's 10-bit mantissa would dwarf TOL_INDUCTOR)."""
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


@pytest.mark.parametrize("device", DEVICES)
def test_the_warp_ops_pass_torch_opcheck(device):
    """Schema, fake (meta) shapes and strides, and the gather's autograd registration agree with the real ops."""
    gen = np.random.default_rng(0)
    K, Tw = (x.float().to(device) for x in random_rig(2, gen))
    torch.library.opcheck(warp_adapter.warp_candidate_volume, (K, Tw, IMAGE[0], IMAGE[1], 4, 3, 0.0, 0.5, 0.05))
    pts, feats, K, Tw = (x.float().to(device) for x in scene(gen=gen))
    targets = pts[:, :5] + 0.01
    valid = (torch.rand(pts.shape[:2], generator=torch.Generator().manual_seed(0)) > 0.2).to(device)
    torch.library.opcheck(warp_adapter.warp_nearest, (pts, targets, valid))
    torch.library.opcheck(warp_adapter.warp_nearest, (pts, targets, None))
    for deterministic in (True, False):
        torch.library.opcheck(warp_adapter.warp_gather,
                              (feats.requires_grad_(), pts, K, Tw, IMAGE[0], IMAGE[1], deterministic))


@pytest.mark.parametrize("backend", ["factored+gsample", "torch", "factored+wgather"])
@pytest.mark.parametrize("device, compiler", [
    ("cpu", "aot_eager"),
    pytest.param("cuda", "aot_eager", marks=CUDA),
    # inductor with CUDA graphs (the trainer's compile=auto on a GPU): the custom ops are cudagraph-unsafe, so the
    # captured graphs are partitioned around them
    pytest.param("cuda", "reduce-overhead", marks=CUDA),
    # inductor alone (no CUDA graphs): beside the row above, it tells inductor's kernels from the graphs' replay
    # (the factored step failed under reduce-overhead on an H200, 2026-12-24: this row had not been run)
    pytest.param("cuda", "default", marks=CUDA),
])
def test_bind_step_compiles_as_one_graph_and_matches_eager(backend, device, compiler):
    batch = make_batch(2, T, H, W, seed=0)
    stats = compute_stats(batch["state"], batch["action"])
    batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    torch.manual_seed(0)
    be, *flags = backend.split("+")
    # both samplers by name (the default, "auto", is the Warp one on CUDA and grid_sample on the CPU)
    extra = {"scorer_sampler": "grid_sample" if "gsample" in flags else "warp"} if flags else {}
    pol = make_policy("bind", dict(TINY, backend=be, **extra), stats=stats).to(device).train()
    pol.backbone.eval()  # no dropout anywhere: both runs must see the same function (GroupNorm has no batch state)

    def step(m):
        pol.zero_grad(set_to_none=True)
        loss, _ = m(batch)
        loss.backward()
        return loss.detach().clone(), {n: p.grad.clone() for n, p in pol.named_parameters() if p.grad is not None}

    torch._dynamo.reset()
    # fullgraph: a graph break anywhere in the forward is an error
    if compiler == "aot_eager":
        compiled, tol = torch.compile(pol, backend="aot_eager", fullgraph=True), TOL
    else:
        compiled, tol = compile_model(pol, compiler, fullgraph=True), TOL_INDUCTOR  # as the trainer compiles
    with _no_tf32():
        for _ in range(3 if compiler == "reduce-overhead" else 1):  # warm-up, record, then a replayed graph
            loss_c, grads_c = step(compiled)
        loss_e, grads_e = step(pol)
    assert abs(loss_c - loss_e) <= tol * abs(loss_e)
    assert grads_c.keys() == grads_e.keys() and grads_e
    # every parameter's error, so that a failure says which part of the model is off, not only the first one
    off = []
    for name, g in grads_e.items():
        scale = g.abs().max().clamp_min(1e-12)
        err = float((grads_c[name] - g).abs().max())
        if err > tol * scale:
            off.append(f"{name} {err / scale:.3g} (max error {err:.3g}, scale {scale:.3g})")
    assert not off, f"{len(off)} of {len(grads_e)} gradients off by more than {tol} of their scale: " + "; ".join(off)
