"""The tiled scorer (policy/bind_ops/kernels/tiled.py, `factored.score_volume(..., tiled=True)`, backend "tiled")
against the float64 BIND reference scoring path.

Tolerances as tests/test_factored.py: float32 relative error < 1e-5 and max error < 1e-4 of the scale; bf16 GEMM
operands (under a bf16 autocast) cosine similarity >= 0.999 and max error < 3e-2 of the scale, for the logits
and every gradient. On the CPU a block is one thread unless Warp's cooperative CPU blocks are on; the CUDA tiling
(a block of several pixels, a partial last tile) is run that way here with a block of 16 (36 pixels: 16 + 16 + 4).
"""

from __future__ import annotations

import pytest
import torch
from test_factored import (
    BF16_COS,
    BF16_MAX,
    TOL,
    TOL_MAX,
    cosine,
    factored_run,
    reference_run,
    setup,
)
from test_kernels_reference import max_rel_err, rel_err

from bindgen.errors import ConfigError
from policy import bind_ops as ops

wp = pytest.importorskip("warp")
from policy.bind_ops.kernels import tiled  # noqa: E402

NAMES = ("feats", "queries", "W1", "b1", "W2", "b2", "W3", "b3")


def _compare(scorer, inputs, amp: bool):
    ref, ref_grads = reference_run(scorer, *inputs)
    logits, grads = factored_run(scorer, *inputs, amp=amp, tiled=True)
    valid = inputs[2]
    ok = valid[:, None].expand_as(logits).cpu()
    assert ok.any() and (~ok).any()
    assert bool((logits.cpu()[~ok] == ops.INVALID_LOGIT).all())
    pairs = [("logits", logits.cpu()[ok], ref[ok])] + [
        (n, g.cpu(), gr) for n, g, gr in zip(NAMES, grads, ref_grads, strict=True)]
    for name, a, b in pairs:
        if amp:
            assert cosine(a, b) >= BF16_COS, name
            assert max_rel_err(a, b) < BF16_MAX, name
        else:
            assert rel_err(a, b) < TOL and max_rel_err(a, b) < TOL_MAX, name


@pytest.mark.parametrize("amp", [False, True])
def test_matches_reference_one_thread_blocks(amp):
    scorer, *inputs = setup("cpu")
    _compare(scorer, inputs, amp)


@pytest.mark.parametrize("amp", [False, True])
def test_cuda_tiling_on_cooperative_cpu_blocks(amp, monkeypatch):
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    monkeypatch.setattr(tiled, "CPU_BLOCK", 16)
    scorer, *inputs = setup("cpu", seed=1)
    _compare(scorer, inputs, amp)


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


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("amp", [False, True])
def test_matches_reference_on_cuda(amp):
    """The kernels as the GPU runs them: blocks of 64 pixels, bf16 GEMMs on tensor cores (cuBLASDx)."""
    scorer, *inputs = setup("cuda")
    _compare(scorer, inputs, amp)
