"""The factored scorer's Triton kernels (backend "triton", policy/bind_ops/triton_scorer.py) against the
float64 reference scoring path and the factored torch path.

On the CPU the kernels run under Triton's interpreter (TRITON_INTERPRET=1, set before Triton is imported), in
float32: logits and every gradient within the float32 tolerances of the other backends (relative error
||err|| / ||ref|| < 1e-5, max |err| / max |ref| < 1e-4). On CUDA also in bf16 (autocast): cosine similarity
>= 0.999 and max |err| / max |ref| < 3e-2 against the float64 reference, the bf16 bounds of tests/test_factored.py.
The widths differ from one another (C 16, H1 16, H2 32) and the pixel grid spans two tiles with a ragged second one
(P = 9: 81 pixels, tiles of 64), so a swapped index or a missing mask shows."""

from __future__ import annotations

import os

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")  # before Triton is imported (its jit reads it)
pytest.importorskip("triton")

import test_factored  # noqa: E402
from test_factored import NQ, cosine  # noqa: E402
from test_factored import reference_run as reference  # noqa: E402  (float64, on the CPU; depends on no grid size)
from test_kernels_reference import max_rel_err, rel_err  # noqa: E402

from bindgen.errors import ConfigError  # noqa: E402

C, HID = 16, (16, 32)  # the views, queries, output width, height encoding and range are test_factored's
P, D = 9, 3
TOL, TOL_MAX = 1e-5, 1e-4
BF16_COS, BF16_MAX = 0.999, 3e-2
DEVICE = "cuda" if torch.cuda.is_available() else "cpu"


def setup(seed=0, hidden=HID, c=C):
    return test_factored.setup(DEVICE, seed, hidden, c=c, grid=P, heights=D)


def run(*data, **kw):
    return test_factored.factored_run(*data, grid=P, heights=D, **kw)


def names(scorer):
    return ["feats", "queries"] + [n for n, _ in scorer.named_parameters()]


@pytest.mark.parametrize("block", [64, 32])  # one ragged tile of 81 pixels, or three (32, 32, 17)
def test_float32_matches_the_reference_and_the_torch_path(block, monkeypatch):
    from policy.bind_ops import triton_scorer

    monkeypatch.setitem(triton_scorer.TUNING, "block", block)
    data = setup()
    ref, ref_grads = reference(*data)
    logits, grads = run(*data, triton=True)
    torch_logits, _ = run(*data)
    ok = data[3][:, None].expand_as(logits)
    assert ok.any() and (~ok).any()
    assert torch.equal(logits[~ok], torch_logits[~ok])  # the invalid candidates' sentinel
    lg = logits.cpu()[ok.cpu()]
    err, err_max = rel_err(lg, ref[ok.cpu()]), max_rel_err(lg, ref[ok.cpu()])
    assert err < TOL and err_max < TOL_MAX, f"logits: rel. error {err:.3g}, max {err_max:.3g}"
    for name, g, gr in zip(names(data[0]), grads, ref_grads, strict=True):
        err, err_max = rel_err(g.cpu(), gr), max_rel_err(g.cpu(), gr)
        assert err < TOL and err_max < TOL_MAX, f"d/d{name}: rel. error {err:.3g}, max {err_max:.3g}"


def test_invalid_candidates_take_no_gradient():
    scorer, points, z, valid, feats, K, T, queries, _ = setup(seed=1)
    grad = (~valid[:, None].expand(-1, NQ, -1)).float()  # only the invalid candidates' logits are differentiated
    _, grads = run(scorer, points, z, valid, feats, K, T, queries, grad, triton=True)
    for name, g in zip(names(scorer), grads, strict=True):
        assert float(g.abs().max()) == 0.0, name


@pytest.mark.skipif(not torch.cuda.is_available(), reason="bf16 dots need CUDA (the interpreter's bf16 is wrong)")
def test_bf16_within_named_tolerance_on_cuda():
    data = setup(seed=3)
    ref, ref_grads = reference(*data)
    logits, grads = run(*data, amp=True, triton=True)
    ok = data[3][:, None].expand_as(logits).cpu()
    lg = logits.cpu()[ok]
    assert cosine(lg, ref[ok]) >= BF16_COS and max_rel_err(lg, ref[ok]) < BF16_MAX
    for name, g, gr in zip(names(data[0]), grads, ref_grads, strict=True):
        cos, err_max = cosine(g.cpu(), gr), max_rel_err(g.cpu(), gr)
        assert cos >= BF16_COS and err_max < BF16_MAX, f"d/d{name}: cosine {cos:.5f}, max rel. error {err_max:.3g}"


def test_widths_the_dots_cannot_tile_are_refused():
    data = setup(c=12)
    with pytest.raises(ConfigError, match="feature dim must be a power of two >= 16, got 12; use 'factored'"):
        run(*data, triton=True)
    data = setup(hidden=(16, 16, 16))
    with pytest.raises(ConfigError, match="needs 2 views and 2 hidden layers, got 2 views and 3 hidden layers"):
        run(*data, triton=True)


def test_bind_policy_with_backend_triton_trains_as_factored_does():
    """BindPolicy(backend="triton"): the loss and every parameter's gradient of the factored backend's step, in
    float32 within TOL_MAX of their scale (the same weights: backends share one set)."""
    from policy_fixtures import make_batch

    from policy import make_policy
    from policy.processing import compute_stats

    cfg = dict(backbone=dict(name="cnn", feature_dim=16, widths=(8, 16, 16), norm_groups=4, token_dim=16, stride=4),
               image_size=(32, 32), chunk=3, pixel_grid=4, n_heights=4, scorer_hidden=(16, 16), phi_dim=16,
               head_hidden=(16,), query_hidden=16, z_range=(0.0, 0.45), cam_margin=0.05, scorer_amp=False)
    batch = make_batch(2, 3, 32, 32, seed=0)
    stats = compute_stats(batch["state"], batch["action"])
    batch = {k: v.to(DEVICE) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    out = {}
    for backend in ("factored", "triton"):
        torch.manual_seed(0)
        pol = make_policy("bind", dict(cfg, backend=backend), stats=stats).to(DEVICE).train()
        pol.backbone.eval()
        loss, _ = pol(batch)
        loss.backward()
        out[backend] = loss.detach(), {n: p.grad.clone() for n, p in pol.named_parameters() if p.grad is not None}
    (loss_f, grads_f), (loss_t, grads_t) = out["factored"], out["triton"]
    assert abs(float(loss_t - loss_f)) <= TOL_MAX * abs(float(loss_f))
    assert grads_t.keys() == grads_f.keys()
    for name, g in grads_f.items():
        err = float((grads_t[name] - g).abs().max() / g.abs().max().clamp_min(1e-12))
        assert err < TOL_MAX, f"{name}: {err:.3g} of its scale"


def test_the_cpu_without_the_interpreter_is_refused(monkeypatch):
    if torch.cuda.is_available():
        pytest.skip("the refusal is the CPU's")
    monkeypatch.delenv("TRITON_INTERPRET")
    with pytest.raises(ConfigError, match="backend 'triton' runs on CUDA .*use 'factored' on the CPU"):
        run(*setup(), triton=True)


def test_bf16_under_the_interpreter_is_refused():
    if torch.cuda.is_available():
        pytest.skip("the refusal is the CPU interpreter's")
    with pytest.raises(ConfigError, match="runs float32 dots only .* without the bf16 autocast"):
        run(*setup(), amp=True, triton=True)
