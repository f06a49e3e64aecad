"""BIND's training step under torch.compile: the Warp geometry ops are torch custom ops, so the step traces as one
graph (a CUDA-graph capture of it, `compile=reduce-overhead`, then holds the whole step), and the compiled step
computes what the eager one does. CPU: dynamo + AOT autograd with the eager backend (the tracing, the fake
tensors and the custom ops' autograd are real; inductor's C++ compile is skipped)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_fixtures import make_batch
from test_kernels_gather import scene
from test_kernels_reference import IMAGE, random_rig

from policy import make_policy
from policy.bind_ops import warp_adapter
from policy.processing import compute_stats

H = W = 32
T = 3
TINY = dict(backbone=dict(name="cnn", feature_dim=8, widths=(8, 16, 16), norm_groups=4, token_dim=16, stride=4),
            image_size=(H, W), chunk=T, pixel_grid=4, n_heights=4, scorer_hidden=(16,), phi_dim=8, head_hidden=(16,),
            query_hidden=16, z_range=(0.0, 0.45), cam_margin=0.05, query_cond="tcp_global")
TOL = 1e-5  # float32: max |compiled - eager| / max |eager|, loss and every gradient


def test_the_warp_ops_pass_torch_opcheck():
    """Schema, fake (meta) shapes and strides, and the gather's autograd registration agree with the real ops."""
    gen = np.random.default_rng(0)
    K, Tw = (x.float() for x in random_rig(2, gen))
    torch.library.opcheck(warp_adapter.warp_candidate_volume, (K, Tw, IMAGE[0], IMAGE[1], 4, 3, 0.0, 0.5, 0.05))
    pts, feats, K, Tw = (x.float() for x in scene(gen=gen))
    targets = pts[:, :5] + 0.01
    valid = torch.rand(pts.shape[:2], generator=torch.Generator().manual_seed(0)) > 0.2
    torch.library.opcheck(warp_adapter.warp_nearest, (pts, targets, valid))
    torch.library.opcheck(warp_adapter.warp_nearest, (pts, targets, None))
    for deterministic in (True, False):
        torch.library.opcheck(warp_adapter.warp_gather,
                              (feats.requires_grad_(), pts, K, Tw, IMAGE[0], IMAGE[1], deterministic))


@pytest.mark.parametrize("backend", ["factored", "torch"])
def test_bind_step_compiles_as_one_graph_and_matches_eager(backend):
    batch = make_batch(2, T, H, W, seed=0)
    stats = compute_stats(batch["state"], batch["action"])
    torch.manual_seed(0)
    pol = make_policy("bind", dict(TINY, backend=backend), stats=stats).train()
    pol.backbone.eval()  # no dropout anywhere: both runs must see the same function (GroupNorm has no batch state)

    def step(m):
        pol.zero_grad(set_to_none=True)
        loss, _ = m(batch)
        loss.backward()
        return loss.detach(), {n: p.grad.clone() for n, p in pol.named_parameters() if p.grad is not None}

    torch._dynamo.reset()
    # fullgraph: a graph break anywhere in the forward is an error
    compiled = torch.compile(pol, backend="aot_eager", fullgraph=True)
    loss_c, grads_c = step(compiled)
    loss_e, grads_e = step(pol)
    assert abs(loss_c - loss_e) <= TOL * abs(loss_e)
    assert grads_c.keys() == grads_e.keys() and grads_e
    for name, g in grads_e.items():
        scale = g.abs().max().clamp_min(1e-12)
        assert (grads_c[name] - g).abs().max() <= TOL * scale, name
