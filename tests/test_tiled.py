"""The tiled scorer (policy/bind_ops/kernels/tiled.py, `factored.score_volume(..., tiled=True)`, backend "tiled")
against the float64 BIND reference scoring path.

Tolerances as tests/test_factored.py: float32 relative error < 1e-5 and max error < 1e-4 of the scale; bf16 GEMM
operands (under a bf16 autocast) cosine similarity >= 0.999 and max error < 3e-2 of the scale, for the logits
and every gradient. On the CPU a block is one thread unless Warp's cooperative CPU blocks are on; the CUDA tiling
(a block of several pixels, a partial last tile) is run that way here with a block of 16 (36 pixels: 16 + 16 + 4).
"""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from test_factored import (
    BF16_COS,
    BF16_MAX,
    IMAGE,
    PE,
    TOL,
    TOL_MAX,
    Z_HI,
    Z_LO,
    D,
    P,
    cosine,
    factored_run,
    reference_run,
    setup,
)
from test_kernels_reference import max_rel_err, ref_logits, rel_err

from bindgen.errors import ConfigError, ShapeError
from policy import bind_ops as ops
from policy.bind_ops import factored

wp = pytest.importorskip("warp")
from policy.bind_ops.kernels import tiled  # noqa: E402

NAMES = ("feats", "queries", "W1", "b1", "W2", "b2", "W3", "b3")


def _assert_close(pairs, amp: bool):
    """Each (name, value, reference) within the named tolerance: float32's, or bf16's under amp."""
    for name, a, b in pairs:
        if amp:
            assert cosine(a, b) >= BF16_COS, name
            assert max_rel_err(a, b) < BF16_MAX, name
        else:
            assert rel_err(a, b) < TOL and max_rel_err(a, b) < TOL_MAX, name


def _compare(scorer, inputs, amp: bool):
    ref, ref_grads = reference_run(scorer, *inputs)
    logits, grads = factored_run(scorer, *inputs, amp=amp, tiled=True)
    valid = inputs[2]
    ok = valid[:, None].expand_as(logits).cpu()
    assert ok.any() and (~ok).any()
    assert bool((logits.cpu()[~ok] == ops.INVALID_LOGIT).all())
    pairs = [("logits", logits.cpu()[ok], ref[ok])] + [
        (n, g.cpu(), gr) for n, g, gr in zip(NAMES, grads, ref_grads, strict=True)]
    _assert_close(pairs, amp)


def test_invalid_candidates_take_no_gradient():
    scorer, points, z, valid, feats, K, T, queries, grad = setup("cpu")
    noisy = grad.clone()
    noisy[~valid[:, None].expand_as(grad)] = 1e3
    _, g0 = factored_run(scorer, points, z, valid, feats, K, T, queries, grad, tiled=True)
    _, g1 = factored_run(scorer, points, z, valid, feats, K, T, queries, noisy, tiled=True)
    for a, b in zip(g0, g1, strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_refuses_what_it_does_not_handle():
    scorer, *inputs = setup("cpu", hidden=(16,))
    with pytest.raises(ConfigError, match="2 views and 2 hidden layers"):
        factored_run(scorer, *inputs, tiled=True)


# ---- the fused cross-entropy (factored.cross_entropy_volume) ------------------------------------------------------


def _targets(valid, T, seed=0):
    """(B, T) candidate indices: valid ones, but step 0 of the first sample with an invalid candidate names one (a
    step the trainer masks: it must stay finite and give no gradient to what the mask hides); that sample's
    index."""
    gen = torch.Generator().manual_seed(seed)
    B = valid.shape[0]
    tgt = torch.stack([torch.nonzero(valid[b].cpu())[:, 0][torch.randint(int(valid[b].sum()), (T,), generator=gen)]
                       for b in range(B)])
    b = int(torch.nonzero((~valid).any(1).cpu())[0, 0])
    tgt[b, 0] = int(torch.nonzero(~valid[b].cpu())[0, 0])
    return tgt.to(valid.device), b


def _ce_reference(scorer, points, z, valid, feats, K, T, queries, target, weight):
    """float64 on the CPU: the masked reference logits' cross-entropy, sum(weight * ce), its gradients."""
    mlp = copy.deepcopy(scorer.mlp).double().cpu()
    f = feats.double().cpu().requires_grad_()
    q = queries.double().cpu().requires_grad_()
    args = [x.double().cpu() for x in (points, z)] + [valid.cpu(), f] + [x.double().cpu() for x in (K, T)]
    logits = ref_logits(mlp, *args, IMAGE, q, Z_LO, Z_HI, PE)
    B, NQ, V = logits.shape
    ce = F.cross_entropy(logits.reshape(B * NQ, V), target.cpu().reshape(-1), reduction="none").view(B, NQ)
    grads = torch.autograd.grad((ce * weight.double().cpu()).sum(), [f, q, *mlp.parameters()])
    return ce, logits.argmax(-1), grads


def _ce_run(scorer, points, z, valid, feats, K, T, queries, target, weight, amp=False):
    f = feats.clone().requires_grad_()
    q = queries.clone().requires_grad_()
    with torch.autocast(points.device.type, dtype=torch.bfloat16, enabled=amp):
        ce, arg = factored.cross_entropy_volume(scorer, points, z, valid, f, K, T, IMAGE, q, P, D, target)
    grads = torch.autograd.grad((ce * weight).sum(), [f, q, *scorer.parameters()])
    return ce, arg, grads


def _compare_ce(scorer, inputs, amp: bool):
    points, z, valid, feats, K, T, queries, _ = inputs
    target, masked = _targets(valid, queries.shape[1])
    weight = torch.rand(target.shape, generator=torch.Generator().manual_seed(1)).to(points.device)
    weight[masked, 0] = 0.0  # the masked step
    ref_ce, ref_arg, ref_grads = _ce_reference(scorer, points, z, valid, feats, K, T, queries, target, weight)
    ce, arg, grads = _ce_run(scorer, points, z, valid, feats, K, T, queries, target, weight, amp)
    assert bool(torch.isfinite(ce).all())
    pairs = [("ce", ce.cpu(), ref_ce)] + [(n, g.cpu(), gr) for n, g, gr in zip(NAMES, grads, ref_grads, strict=True)]
    # b3 shifts every logit of a step alike, and a cross-entropy does not see a shift: its gradient is 0 up to
    # rounding (the softmax sums to 1 against the one-hot's 1), so it is held to an absolute bound instead
    (_, b3, ref_b3), pairs = pairs[-1], pairs[:-1]
    assert ref_b3.abs().max() < 1e-9 and b3.abs().max() < (1e-2 if amp else 1e-5) * weight.sum()
    _assert_close(pairs, amp)
    if not amp:  # ties aside (none in random inputs), the same argmax
        assert torch.equal(arg.cpu(), ref_arg)


def test_fused_cross_entropy_equals_the_logits_path():
    """The fused kernels against the tiled logits kernel + torch's cross-entropy: same ce, argmax and gradients."""
    scorer, points, z, valid, feats, K, T, queries, _ = setup("cpu", seed=2)
    target, _ = _targets(valid, queries.shape[1], seed=2)
    weight = torch.ones(target.shape)
    ce, arg, grads = _ce_run(scorer, points, z, valid, feats, K, T, queries, target, weight)
    f = feats.clone().requires_grad_()
    q = queries.clone().requires_grad_()
    logits = factored.score_volume(scorer, points, z, valid, f, K, T, IMAGE, q, P, D, tiled=True)
    B, NQ, V = logits.shape
    ce2 = F.cross_entropy(logits.reshape(B * NQ, V), target.reshape(-1), reduction="none").view(B, NQ)
    grads2 = torch.autograd.grad(ce2.sum(), [f, q, *scorer.parameters()])
    torch.testing.assert_close(ce, ce2, rtol=1e-5, atol=1e-5)
    assert torch.equal(arg, logits.argmax(-1))
    for name, a, b in list(zip(NAMES, grads, grads2, strict=True))[:-1]:  # b3's: 0 up to rounding, as above
        assert rel_err(a, b) < TOL, name


def test_fused_cross_entropy_refuses_a_bad_target():
    scorer, points, z, valid, feats, K, T, queries, _ = setup("cpu")
    with pytest.raises(ShapeError, match="target"):
        factored.cross_entropy_volume(scorer, points, z, valid, feats, K, T, IMAGE, queries, P, D,
                                      torch.zeros(2, 1, dtype=torch.long))


# ---- both variants (the logits; the fused cross-entropy) against the reference --------------------------------

COMPARE = {"logits": _compare, "ce": _compare_ce}


@pytest.mark.parametrize("what", list(COMPARE))
@pytest.mark.parametrize("amp", [False, True])
def test_matches_reference_one_thread_blocks(amp, what):
    scorer, *inputs = setup("cpu")
    COMPARE[what](scorer, inputs, amp)


@pytest.mark.parametrize("what", list(COMPARE))
@pytest.mark.parametrize("amp", [False, True])
def test_cuda_tiling_on_cooperative_cpu_blocks(amp, what, monkeypatch):
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    monkeypatch.setattr(tiled, "CPU_BLOCK", 16)
    scorer, *inputs = setup("cpu", seed=1)
    COMPARE[what](scorer, inputs, amp)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("what", list(COMPARE))
@pytest.mark.parametrize("amp", [False, True])
def test_matches_reference_on_cuda(amp, what):
    """The kernels as the GPU runs them: blocks of 64 pixels, bf16 GEMMs on tensor cores (cuBLASDx)."""
    scorer, *inputs = setup("cuda")
    COMPARE[what](scorer, inputs, amp)
