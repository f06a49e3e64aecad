"""The factored candidate scorer (policy/bind_ops/factored.py) against the BIND reference scoring path.

Tolerances: float32 against the float64 reference, relative error ||err|| / ||ref|| < 1e-5 and
max |err| / max |ref| < 1e-4 (the same as the other scorer backends); bf16 (autocast) against the float64
reference, cosine similarity >= 0.999 and max |err| / max |ref| < 3e-2 for the logits and every gradient.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from test_kernels_reference import IMAGE, devices, max_rel_err, random_rig, ref_logits, rel_err

from bindgen.errors import ConfigError, ShapeError
from policy import bind_ops as ops
from policy.bind_ops import factored

N, C, HID, OUT, PE, NQ = 2, 5, (16, 16), 8, 4, 3
P, D = 6, 5
Z_LO, Z_HI = 0.0, 0.5
TOL, TOL_MAX = 1e-5, 1e-4
BF16_COS, BF16_MAX = 0.999, 3e-2


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double().flatten(), b.detach().double().flatten()
    return float((a @ b) / (a.norm() * b.norm()).clamp_min(1e-300))


def setup(device, seed=0, hidden=HID, h=12, w=16, c=C, grid=P, heights=D):
    gen = np.random.default_rng(seed)
    torch.manual_seed(seed)
    scorer = ops.CandidateScorer(N, c, hidden, OUT, PE, Z_LO, Z_HI, backend="torch").to(device)
    K, T = random_rig(2, gen)
    K, T = K.float().to(device), T.float().to(device)
    points, z, valid = ops.candidate_volume(K, T, IMAGE, grid, heights, Z_LO, Z_HI, 0.05, backend="torch")
    feats = torch.tensor(gen.normal(size=(2, N, c, h, w)), dtype=torch.float32, device=device)
    queries = torch.tensor(gen.normal(size=(2, NQ, OUT)), dtype=torch.float32, device=device)
    grad = torch.tensor(gen.normal(size=(2, NQ, points.shape[1])), dtype=torch.float32, device=device)
    return scorer, points, z, valid, feats, K, T, queries, grad


def factored_run(scorer, points, z, valid, feats, K, T, queries, grad, amp=False, grid=P, heights=D, **kw):
    f = feats.clone().requires_grad_()
    q = queries.clone().requires_grad_()
    dev = points.device.type
    with torch.autocast(dev, dtype=torch.bfloat16, enabled=amp):
        logits = factored.score_volume(scorer, points, z, valid, f, K, T, IMAGE, q, grid, heights, **kw)
    grads = torch.autograd.grad(logits, [f, q, *scorer.parameters()], grad)
    return logits, grads


def reference_run(scorer, points, z, valid, feats, K, T, queries, grad):
    mlp = copy.deepcopy(scorer.mlp).double().cpu()
    f = feats.double().cpu().requires_grad_()
    q = queries.double().cpu().requires_grad_()
    args = [x.double().cpu() for x in (points, z)] + [valid.cpu(), f] + [x.double().cpu() for x in (K, T)]
    logits = ref_logits(mlp, *args, IMAGE, q, Z_LO, Z_HI, PE)
    grads = torch.autograd.grad(logits, [f, q, *mlp.parameters()], grad.double().cpu())
    return logits, grads


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("recompute", [True, False])
@pytest.mark.parametrize("hidden", [HID, (16,), (12, 16, 8)])
def test_float32_matches_reference(device, recompute, hidden):
    scorer, points, z, valid, feats, K, T, queries, grad = setup(device, hidden=hidden)
    ref, ref_grads = reference_run(scorer, points, z, valid, feats, K, T, queries, grad)
    # chunk_elems small enough that the heights split into several chunks
    logits, grads = factored_run(scorer, points, z, valid, feats, K, T, queries, grad, recompute=recompute,
                                 chunk_elems=2 * P * P * 16 * 2)
    ok = valid[:, None].expand_as(logits).cpu()
    assert ok.any() and (~ok).any()
    assert bool((logits.cpu()[~ok] == ops.INVALID_LOGIT).all())
    assert rel_err(logits.cpu()[ok], ref[ok]) < TOL and max_rel_err(logits.cpu()[ok], ref[ok]) < TOL_MAX
    names = ["feats", "queries"] + [n for n, _ in scorer.named_parameters()]
    for name, g, gr in zip(names, grads, ref_grads, strict=True):
        assert rel_err(g.cpu(), gr) < TOL, name
        assert max_rel_err(g.cpu(), gr) < TOL_MAX, name


@pytest.mark.parametrize("device", devices())
def test_bf16_within_named_tolerance(device):
    scorer, points, z, valid, feats, K, T, queries, grad = setup(device, seed=3)
    ref, ref_grads = reference_run(scorer, points, z, valid, feats, K, T, queries, grad)
    logits, grads = factored_run(scorer, points, z, valid, feats, K, T, queries, grad, amp=True)
    assert logits.dtype == torch.float32
    ok = valid[:, None].expand_as(logits).cpu()
    assert cosine(logits.cpu()[ok], ref[ok]) >= BF16_COS
    assert max_rel_err(logits.cpu()[ok], ref[ok]) < BF16_MAX
    names = ["feats", "queries"] + [n for n, _ in scorer.named_parameters()]
    for name, g, gr in zip(names, grads, ref_grads, strict=True):
        assert cosine(g.cpu(), gr) >= BF16_COS, name
        assert max_rel_err(g.cpu(), gr) < BF16_MAX, name


@pytest.mark.parametrize("device", devices())
def test_invalid_candidates_take_no_gradient(device):
    scorer, points, z, valid, feats, K, T, queries, _ = setup(device, seed=1)
    grad = (~valid[:, None].expand(-1, NQ, -1)).float()  # only the invalid candidates' logits are differentiated
    _, grads = factored_run(scorer, points, z, valid, feats, K, T, queries, grad)
    for g in grads:
        assert float(g.abs().max()) == 0.0


@pytest.mark.parametrize("device", devices())
def test_sampling_coordinates_ignore_a_bf16_autocast(device):
    """The other view's sampling coordinates stay float32 under the scorer's bf16 autocast (the triton backend
    takes them as they are: computed in bf16 they moved its samples and its logits were 3.6 % off, CUDA)."""
    _, points, _, _, _, K, T, _, _ = setup(device, seed=3)
    gx, gy = factored._other_coords(points, K, T, 1, *IMAGE)
    with torch.autocast(points.device.type, dtype=torch.bfloat16):
        bx, by = factored._other_coords(points, K, T, 1, *IMAGE)
    assert bx.dtype == torch.float32 and torch.equal(bx, gx) and torch.equal(by, gy)


def test_recompute_and_chunking_change_only_the_summation_order():
    data = setup("cpu", seed=2)
    a, ga = factored_run(*data, recompute=True, chunk_elems=1)  # one height per chunk
    b, gb = factored_run(*data, recompute=False)  # one chunk per view
    # The logits of a candidate do not depend on its chunk, up to float32 rounding: BLAS picks its kernel (and so
    # its summation order) by the GEMM's shape, which differs from CPU to CPU; 1e-5 is well above that (~6e-7 seen)
    # and far below what a wrong chunk boundary gives. Invalid candidates hold the same sentinel either way.
    valid = data[3][:, None, :].expand_as(b)  # the volume's own mask, (B, V) -> (B, T, V)
    assert torch.equal(a[~valid], b[~valid])
    assert max_rel_err(a[valid], b[valid]) < 1e-5
    for x, y in zip(ga, gb, strict=True):  # weight gradients are summed over chunks in another order
        assert rel_err(x, y) < 1e-6


def test_rejects_points_that_are_not_a_volume():
    scorer, points, z, valid, feats, K, T, queries, _ = setup("cpu")
    with pytest.raises(ShapeError, match="N \\* D \\* P \\* P"):
        factored.score_volume(scorer, points[:, :-1], z[:, :-1], valid[:, :-1], feats, K, T, IMAGE, queries, P, D)
    with pytest.raises(ShapeError, match="queries"):
        factored.score_volume(scorer, points, z, valid, feats, K, T, IMAGE, queries[..., :-1], P, D)


@pytest.mark.parametrize("hw", [(12, 16), (3, 5)])
def test_gather_sampling_equals_grid_sample(hw):
    """The deterministic sampler is grid_sample(bilinear, zeros, align_corners=False), values and map gradient,
    inside and outside the map (float64: to 1e-12); its coordinates take no gradient."""
    torch.manual_seed(0)
    f = torch.randn(3, 4, *hw, dtype=torch.float64, requires_grad=True)
    gx, gy = (torch.rand(2, 3, 200, dtype=torch.float64) * 3.0 - 1.5).unbind(0)  # a third outside [-1, 1]
    gx[0, :4] = torch.tensor([-1.0, 1.0, 0.0, -1.0 + 1.0 / hw[1]], dtype=torch.float64)  # edges, a pixel center
    a, b = factored._sample(f, gx, gy), factored._sample(f, gx, gy, deterministic=True)
    assert float((a - b).detach().abs().max()) < 1e-12
    g = torch.randn_like(a)
    (ga,), (gb,) = torch.autograd.grad(a, [f], g), torch.autograd.grad(b, [f], g)
    assert float((ga - gb).abs().max()) < 1e-12
    assert not torch.are_deterministic_algorithms_enabled()  # the backward restored torch's setting


@pytest.mark.parametrize("device", devices())
def test_deterministic_scoring_matches_the_default_path(device):
    """deterministic=True changes how the maps are sampled and their gradient summed, not the result."""
    data = setup(device, seed=4)
    a, ga = factored_run(*data, sampler="grid_sample")  # deterministic applies to grid_sample's sampling
    b, gb = factored_run(*data, sampler="grid_sample", deterministic=True)
    valid = data[3][:, None, :].expand_as(a)
    assert torch.equal(a[~valid], b[~valid])
    assert max_rel_err(b[valid].cpu(), a[valid].cpu()) < 1e-5
    for x, y in zip(gb, ga, strict=True):
        assert rel_err(x.cpu(), y.cpu()) < 1e-5


@pytest.mark.parametrize("device", devices())
def test_warp_sampler_matches_grid_sample_and_the_reference(device):
    """sampler="warp" samples the other view with the Warp gather (projection in the kernel, binned backward):
    the grid_sample path's logits and gradients up to float rounding, and the float64 reference's."""
    data = setup(device, seed=6)
    a, ga = factored_run(*data, sampler="grid_sample")
    b, gb = factored_run(*data, sampler="warp")
    ref, gref = reference_run(*data)
    valid = data[3][:, None, :].expand_as(a)
    assert torch.equal(a[~valid], b[~valid])
    # each bound's measured value in its message: a CUDA failure (H200, 2026-12-24) came back without one
    err = max_rel_err(b[valid].cpu(), a[valid].cpu())
    assert err < 1e-5, f"logits, Warp against grid_sample: max rel. error {err:.3g}"
    err = rel_err(b[valid].cpu().double(), ref[valid])
    assert err < TOL, f"logits, Warp against the float64 reference: rel. error {err:.3g}"
    names = ["feats", "queries"] + [n for n, _ in data[0].named_parameters()]
    for name, x, y, r in zip(names, gb, ga, gref, strict=True):
        err = rel_err(x.cpu(), y.cpu())
        assert err < 1e-5, f"d/d{name}, Warp against grid_sample: rel. error {err:.3g}"
        err = rel_err(x.cpu().double(), r)
        assert err < TOL, f"d/d{name}, Warp against the float64 reference: rel. error {err:.3g}"


@pytest.mark.parametrize("device", devices())
def test_auto_sampler_is_warp_on_cuda_and_grid_sample_on_the_cpu(device):
    """The default, "auto", is the faster sampler of each device (measured: docs/kernels.md): bit for bit."""
    data = setup(device, seed=7)
    a, ga = factored_run(*data)
    b, gb = factored_run(*data, sampler="warp" if device == "cuda" else "grid_sample")
    assert torch.equal(a, b) and all(torch.equal(x, y) for x, y in zip(ga, gb, strict=True))


def test_an_unknown_sampler_is_refused():
    data = setup("cpu")
    with pytest.raises(ConfigError, match="'bilinear' is not one of auto, grid_sample, warp"):
        factored_run(*data, sampler="bilinear")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("kw", [dict(deterministic=True, sampler="grid_sample"), dict(sampler="warp")])
def test_deterministic_backward_is_bitwise_reproducible_on_cuda(kw):
    """On CUDA grid_sample's backward adds with atomics; deterministic=True, and the Warp sampler's binned
    backward, give the same gradients bit for bit run to run (at a size where many candidates share map pixels)."""
    gen = np.random.default_rng(5)
    torch.manual_seed(5)
    scorer = ops.CandidateScorer(N, C, HID, OUT, PE, Z_LO, Z_HI, backend="torch").cuda()
    K, T = (x.float().cuda() for x in random_rig(4, gen))
    P2, D2 = 16, 8
    points, z, valid = ops.candidate_volume(K, T, IMAGE, P2, D2, Z_LO, Z_HI, 0.05, backend="torch")
    feats = torch.randn(4, N, C, 6, 8, device="cuda")
    queries = torch.randn(4, NQ, OUT, device="cuda")
    grad = torch.randn(4, NQ, points.shape[1], device="cuda")

    def run():
        f = feats.clone().requires_grad_()
        with torch.autocast("cuda", dtype=torch.bfloat16):
            logits = factored.score_volume(scorer, points, z, valid, f, K, T, IMAGE, queries, P2, D2, **kw)
        return torch.autograd.grad(logits, [f, *scorer.parameters()], grad)

    first = run()
    for _ in range(3):
        for x, y in zip(run(), first, strict=True):
            assert torch.equal(x, y)
