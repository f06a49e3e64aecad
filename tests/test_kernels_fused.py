"""CandidateScorer (torch / warp / fused backends) against the BIND reference scoring path."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from test_kernels_gather import scene
from test_kernels_reference import IMAGE, devices, max_rel_err, ref_gather, ref_logits, ref_pe, rel_err

from bindgen.errors import ConfigError, ShapeError, UnknownChoiceError
from policy import bind_ops as ops
from policy.bind_ops import warp_adapter

TOL = 1e-5  # float32 relative error ||err|| / ||ref||
TOL_MAX = 1e-4  # float32 max |err| / max |ref|
N, C, HID, OUT, PE, NQ = 2, 5, (16, 16), 8, 4, 3  # one fused kernel configuration for all tests
Z_LO, Z_HI = 0.0, 0.5


def make(device, backend, deterministic=False, seed=0):
    torch.manual_seed(seed)
    scorer = ops.CandidateScorer(N, C, HID, OUT, PE, Z_LO, Z_HI, backend=backend, deterministic=deterministic)
    return scorer.to(device)


def inputs(device, channel_last=False):
    gen = np.random.default_rng()
    pts, feats, K, T = scene(B=2, C=C, gen=gen, channel_last=channel_last)
    z = pts[..., 2].clone()
    valid = torch.tensor(gen.uniform(size=z.shape) > 0.1)
    queries = torch.tensor(gen.normal(size=(2, NQ, OUT)))
    return pts, z, valid, feats, K, T, queries


def run(scorer, pts, z, valid, feats, K, T, queries, grad_logits, device):
    """logits and the gradients of <grad_logits, logits> w.r.t. feats, queries and the MLP parameters."""
    f = feats.float().to(device).requires_grad_()
    q = queries.float().to(device).requires_grad_()
    args = [x.float().to(device) for x in (pts, z)] + [valid.to(device), f] + [x.float().to(device) for x in (K, T)]
    logits = scorer(*args, IMAGE, q)
    grads = torch.autograd.grad(logits, [f, q, *scorer.parameters()], grad_logits.float().to(device))
    return logits, grads


def reference(scorer, pts, z, valid, feats, K, T, queries, grad_logits):
    mlp = copy.deepcopy(scorer.mlp).double().cpu()
    f = feats.clone().requires_grad_()
    q = queries.clone().requires_grad_()
    logits = ref_logits(mlp, pts, z, valid, f, K, T, IMAGE, q, Z_LO, Z_HI, PE)
    grads = torch.autograd.grad(logits, [f, q, *mlp.parameters()], grad_logits)
    return logits, grads


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend,deterministic", [("torch", False), ("warp", False), ("warp", True),
                                                   ("fused", False), ("fused", True)])  # fmt: skip
def test_scorer_forward_backward_match_reference(device, backend, deterministic):
    data = inputs(device, channel_last=backend == "warp" and deterministic)
    scorer = make(device, backend, deterministic)
    grad_logits = torch.randn(2, NQ, data[0].shape[1], dtype=torch.float64)
    ref, ref_grads = reference(scorer, *data, grad_logits)
    logits, grads = run(scorer, *data, grad_logits, device)
    valid = data[2]
    assert logits.shape == ref.shape
    assert bool((logits.cpu()[~valid[:, None].expand_as(ref)] == ops.INVALID_LOGIT).all())
    ok = valid[:, None].expand_as(ref)
    assert rel_err(logits.cpu()[ok], ref[ok]) < TOL and max_rel_err(logits.cpu()[ok], ref[ok]) < TOL_MAX
    names = ["feats", "queries"] + [n for n, _ in scorer.named_parameters()]
    for name, g, gr in zip(names, grads, ref_grads, strict=True):
        assert rel_err(g, gr) < TOL, name
        assert max_rel_err(g, gr) < TOL_MAX, name


@pytest.mark.parametrize("device", devices())
def test_fused_is_exact_against_unfused(device):
    """Same weights and inputs: the fused kernel equals the unfused gather + MLP (float32 rounding only); the
    identity W1 [F_1(u_1) | ... | pe] = sum_n sample(W1_n F_n)(u_n) + W1_pe pe holds to float64 precision."""
    data = inputs(device)
    grad_logits = torch.randn(2, NQ, data[0].shape[1], dtype=torch.float64)
    out_u, grads_u = run(make(device, "warp"), *data, grad_logits, device)
    out_f, grads_f = run(make(device, "fused"), *data, grad_logits, device)
    assert rel_err(out_f, out_u) < 2e-6
    for g_f, g_u in zip(grads_f, grads_u, strict=True):
        assert rel_err(g_f, g_u) < 5e-6
    # the algebra, in float64
    pts, z, valid, feats, K, T, queries = data
    W1 = make("cpu", "torch").mlp[0].weight.detach().double()
    unfused = torch.cat([ref_gather(pts, feats, K, T, IMAGE)[0], ref_pe(z, Z_LO, Z_HI, PE)], -1) @ W1.T
    G = torch.einsum("onc,bnchw->bnohw", W1[:, : N * C].reshape(-1, N, C), feats)
    sampled = ref_gather(pts, G, K, T, IMAGE)[0].unflatten(-1, (N, -1)).sum(-2)
    commuted = sampled + ref_pe(z, Z_LO, Z_HI, PE) @ W1[:, N * C :].T
    assert rel_err(commuted, unfused) < 1e-13


@pytest.mark.parametrize("device", devices())
def test_fused_deterministic_backward_is_bitwise_reproducible(device):
    data = inputs(device)
    grad_logits = torch.randn(2, NQ, data[0].shape[1], dtype=torch.float64)
    scorer = make(device, "fused", deterministic=True)
    first = run(scorer, *data, grad_logits, device)
    for _ in range(2):
        again = run(scorer, *data, grad_logits, device)
        assert torch.equal(again[0], first[0])
        assert all(torch.equal(a, b) for a, b in zip(again[1], first[1], strict=True))


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend", ["torch", "fused"])
def test_invalid_candidates_take_no_gradient(device, backend):
    data = inputs(device)
    valid = data[2]
    g1 = torch.randn(2, NQ, valid.shape[1], dtype=torch.float64)
    g2 = g1.clone()
    g2[~valid[:, None].expand_as(g1)] = 1e3  # gradient arriving at invalid candidates only
    scorer = make(device, backend)
    _, grads1 = run(scorer, *data, g1, device)
    _, grads2 = run(scorer, *data, g2, device)
    # Not bitwise: the CUDA backward (atomic scatter) is not run-to-run deterministic, and the maps' gradients
    # accumulate in float32 there (on an H100 two runs differed by up to 6e-8 absolute, 1e-5 relative).
    # A leak of the 1e3 gradients would be many orders of magnitude above this tolerance.
    for a, b in zip(grads1, grads2, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend", ["torch", "warp", "fused"])
def test_features_at_matches_reference(device, backend):
    pts, z, _, feats, K, T, _ = inputs(device)
    scorer = make(device, backend)
    idx = torch.tensor([[0, 3, 7], [1, 2, 9]])
    p_sel, z_sel = pts.gather(1, idx[..., None].expand(-1, -1, 3)), z.gather(1, idx)
    phi = scorer.features_at(*[x.float().to(device) for x in (p_sel, z_sel, feats, K, T)], IMAGE)
    mlp = copy.deepcopy(scorer.mlp).double().cpu()
    ref = mlp(torch.cat([ref_gather(p_sel, feats, K, T, IMAGE)[0], ref_pe(z_sel, Z_LO, Z_HI, PE)], -1))
    assert phi.shape == (2, 3, OUT) and rel_err(phi, ref) < TOL


@pytest.mark.parametrize("deterministic", [False, True])
def test_fused_block_tiling_on_cpu_blocks(monkeypatch, deterministic):
    """The CUDA tiling (a block of M = H1 threads, lane = candidate and lane = channel, partial last tiles) run by
    Warp's cooperative CPU blocks: same results as the reference."""
    import warp as wp

    from policy.bind_ops.kernels import fused

    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    monkeypatch.setattr(fused, "CPU_TILE_BLOCKS", True)
    data = inputs("cpu")
    if data[0].shape[1] % HID[0] == 0:  # keep a partial last tile per sample
        pts, z, valid, *rest = data
        data = (pts[:, 1:], z[:, 1:], valid[:, 1:], *rest)
    scorer = make("cpu", "fused", deterministic)
    grad_logits = torch.randn(2, NQ, data[0].shape[1], dtype=torch.float64)
    ref, ref_grads = reference(scorer, *data, grad_logits)
    logits, grads = run(scorer, *data, grad_logits, "cpu")
    ok = data[2][:, None].expand_as(ref)
    assert rel_err(logits[ok], ref[ok]) < TOL
    for g, gr in zip(grads, ref_grads, strict=True):
        assert rel_err(g, gr) < TOL


def test_fused_chunked_shared_scatter_on_cpu_blocks(monkeypatch):
    """The non-deterministic fused backward one sample at a time (dL/da1 of one sample, shared-memory scatter with
    view stride 0 run by cooperative CPU blocks of 32 threads, candidates split over 2 blocks): same gradients."""
    import warp as wp

    from policy.bind_ops.kernels import gather

    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    monkeypatch.setattr(gather, "CPU_SCATTER_BLOCK", 32)
    monkeypatch.setattr(gather, "CPU_SCATTER_SPLITS", 2)
    monkeypatch.setattr(warp_adapter, "FUSED_DA1_BYTES", 1)  # one sample per chunk
    data = inputs("cpu")
    scorer = make("cpu", "fused")
    grad_logits = torch.randn(2, NQ, data[0].shape[1], dtype=torch.float64)
    ref, ref_grads = reference(scorer, *data, grad_logits)
    logits, grads = run(scorer, *data, grad_logits, "cpu")
    ok = data[2][:, None].expand_as(ref)
    assert rel_err(logits[ok], ref[ok]) < TOL
    names = ["feats", "queries"] + [n for n, _ in scorer.named_parameters()]
    for name, g, gr in zip(names, grads, ref_grads, strict=True):
        assert rel_err(g, gr) < TOL and max_rel_err(g, gr) < TOL_MAX, name


def test_scorer_gradcheck_float64_torch_backend():
    pts, z, valid, feats, K, T, queries = inputs("cpu")
    pts, z, valid = pts[:1, :6], z[:1, :6], valid[:1, :6]
    feats, K, T, queries = feats[:1, :, :, :4, :5].contiguous(), K[:1], T[:1], queries[:1]
    scorer = make("cpu", "torch").double()
    fn = lambda f, q: scorer(pts, z, valid, f, K, T, IMAGE, q)
    assert torch.autograd.gradcheck(fn, (feats.requires_grad_(), queries.requires_grad_()), eps=1e-6, atol=1e-7)


def test_fused_kernel_writes_every_element():
    import warp as wp

    from policy.bind_ops.kernels import fused

    pts, z, valid, feats, K, T, queries = [x.float() if x.is_floating_point() else x for x in inputs("cpu")]
    scorer = make("cpu", "fused")
    G, params = warp_adapter._fused_weights(scorer, feats)
    logits = torch.full((2, NQ, pts.shape[1]), float("nan"))
    w = wp.from_torch
    fused.fused_forward(
        w(pts), w(z), w(valid), w(K), w(T), w(G.detach().reshape(-1)), feats.shape[3:], IMAGE, Z_LO, Z_HI - Z_LO,
        warp_adapter._fused_wp_weights(list(params)), w(queries), w(logits),
    )  # fmt: skip
    assert bool(torch.isfinite(logits).all())


def test_scorer_bad_inputs_raise():
    pts, z, valid, feats, K, T, queries = [x.float() if x.is_floating_point() else x for x in inputs("cpu")]
    scorer = make("cpu", "fused")
    with pytest.raises(ShapeError, match=r"queries.*\(B=2, T, D_out=8\)"):
        scorer(pts, z, valid, feats, K, T, IMAGE, queries[..., :4])
    with pytest.raises(ShapeError, match=r"feats.*\(B=2, N=2, C=5, h, w\)"):
        scorer(pts, z, valid, feats[:, :, :4], K, T, IMAGE, queries)
    with pytest.raises(ShapeError, match=r"valid.*bool"):
        scorer(pts, z, valid.float(), feats, K, T, IMAGE, queries)
    with pytest.raises(ShapeError, match=r"z.*\(B=2, V=\d+\)"):
        scorer(pts, z[:, :3], valid, feats, K, T, IMAGE, queries)
    with pytest.raises(UnknownChoiceError, match="fused, torch, warp"):
        ops.CandidateScorer(N, C, backend="cuda")
    with pytest.raises(ConfigError, match="exactly 2 hidden layers"):
        ops.CandidateScorer(N, C, hidden=(16, 16, 16), backend="fused")
