"""Projection + bilinear gathering (policy.bind_ops.gather_features, kernels.gather) against grid_sample."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_kernels_reference import IMAGE, devices, max_rel_err, random_rig, ref_gather, ref_unproject, rel_err

from bindgen.errors import ShapeError
from policy import bind_ops as ops
from policy.bind_ops import warp_adapter

TOL = 1e-5  # float32 relative error ||err|| / ||ref||
TOL_MAX = 1e-4  # float32 max |err| / max |ref|


def scene(B=2, C=5, h=12, w=16, gen=None, channel_last=False, device="cpu"):
    """Random cameras, candidate points (plus jitter, some outside the images) and feature maps."""
    gen = gen or np.random.default_rng()
    K, T = random_rig(B, gen)
    pts, _, valid = ref_unproject(K, T, IMAGE, 4, 3, 0.0, 0.5, 0.05)
    pts = pts[:, valid.all(0)]
    pts = pts + torch.tensor(gen.normal(0, 0.02, pts.shape))
    extra = torch.tensor(gen.uniform([-0.5, -1.0, -0.2], [1.5, 1.0, 1.2], (B, 40, 3)))  # in and out of view
    pts = torch.cat([pts, extra], 1)
    if channel_last:
        feats = torch.tensor(gen.normal(size=(B, 2, h, w, C))).permute(0, 1, 4, 2, 3)
    else:
        feats = torch.tensor(gen.normal(size=(B, 2, C, h, w)))
    return [x.to(device) for x in (pts, feats, K, T)]


def f32(*xs):
    return [x.float() for x in xs]


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend", ["torch", "warp"])
@pytest.mark.parametrize("channel_last", [False, True])
@pytest.mark.parametrize("C", [5, 8])  # 5: the generic strided kernel; 8: the vectorized channel-last kernel
def test_gather_forward_matches_grid_sample(device, backend, channel_last, C):
    pts, feats, K, T = scene(C=C, channel_last=channel_last, device=device)
    ref, valid_ref = ref_gather(*[x.cpu() for x in (pts, feats, K, T)], IMAGE)
    out, valid = ops.gather_features(*f32(pts, feats, K, T), IMAGE, backend=backend)
    assert out.shape == ref.shape and out.dtype == torch.float32
    assert rel_err(out, ref) < TOL and max_rel_err(out, ref) < TOL_MAX
    assert torch.equal(valid.cpu(), valid_ref)
    assert 0.2 < float(valid_ref.float().mean()) < 0.95  # both in- and out-of-image points are exercised


@pytest.mark.parametrize("device", devices())
def test_gather_forward_one_quad_per_thread(device, monkeypatch):
    """The vectorized forward variant with 4 channels per thread (one quad; the default is two) matches
    grid_sample."""
    from policy.bind_ops.kernels import gather

    monkeypatch.setattr(gather, "VEC_QUADS", 1)
    pts, feats, K, T = scene(C=16, device=device)
    ref, valid_ref = ref_gather(*[x.cpu() for x in (pts, feats, K, T)], IMAGE)
    out, valid = ops.gather_features(*f32(pts, feats, K, T), IMAGE, backend="warp")
    assert rel_err(out, ref) < TOL and max_rel_err(out, ref) < TOL_MAX
    assert torch.equal(valid.cpu(), valid_ref)


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("channel_last", [False, True])
@pytest.mark.parametrize("deterministic", [False, True])
def test_gather_backward_matches_autograd(device, channel_last, deterministic):
    pts, feats, K, T = scene(channel_last=channel_last, device=device)
    feats64 = feats.detach().cpu().requires_grad_()
    ref, _ = ref_gather(pts.cpu(), feats64, K.cpu(), T.cpu(), IMAGE)
    grad_out = torch.randn(ref.shape, dtype=torch.float64)
    (g_ref,) = torch.autograd.grad(ref, feats64, grad_out)
    feats32 = feats.float().requires_grad_()
    out, _ = ops.gather_features(*f32(pts), feats32, *f32(K, T), IMAGE, backend="warp", deterministic=deterministic)
    (g,) = torch.autograd.grad(out, feats32, grad_out.float().to(device))
    assert g.stride() == feats32.stride()  # the gradient keeps the maps' memory layout
    assert rel_err(g, g_ref) < TOL and max_rel_err(g, g_ref) < TOL_MAX


@pytest.mark.parametrize("channel_last", [False, True])
@pytest.mark.parametrize("smem_bytes", [None, 2 * 208 * 4])  # None: one tile of 8 channels; else 2-channel tiles
def test_shared_scatter_block_logic_on_cpu_blocks(monkeypatch, channel_last, smem_bytes):
    """The CUDA scatter (blocks of 32 threads, candidates split over 3 blocks per (b, n, group), channel groups,
    barrier-free shared adds, flush in both orders) run by Warp's cooperative CPU blocks matches autograd of the
    reference; vector (16-byte) and scalar gradient loads."""
    import warp as wp

    from policy.bind_ops.kernels import gather

    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    monkeypatch.setattr(gather, "CPU_SCATTER_BLOCK", 32)
    monkeypatch.setattr(gather, "CPU_SCATTER_SPLITS", 3)
    if smem_bytes is not None:
        monkeypatch.setattr(gather, "SCATTER_SMEM_BYTES", smem_bytes)
    C = 8 if smem_bytes is None else 5  # 5: groups of 2 channels, the last one partial
    pts, feats, K, T = scene(C=C, channel_last=channel_last)
    plan = gather.scatter_plan(wp.get_device("cpu"), 2, pts.shape[1], 2, C, 12, 16)
    assert plan[0] == (8 if smem_bytes is None else 2) and plan[4] == 3
    feats64 = feats.detach().requires_grad_()
    ref, _ = ref_gather(pts, feats64, K, T, IMAGE)
    grad_out = torch.randn(ref.shape, dtype=torch.float64)
    (g_ref,) = torch.autograd.grad(ref, feats64, grad_out)
    for grad32 in (grad_out.float(), grad_out.float()[..., None].expand(-1, -1, -1, 2)[..., 0]):  # dense, strided
        feats32 = feats.float().requires_grad_()
        out, _ = ops.gather_features(*f32(pts), feats32, *f32(K, T), IMAGE, backend="warp")
        (g,) = torch.autograd.grad(out, feats32, grad32)
        assert rel_err(g, g_ref) < TOL and max_rel_err(g, g_ref) < TOL_MAX


def test_gather_gradcheck_float64_torch_backend():
    pts, feats, K, T = scene(B=1, C=2, h=4, w=5)
    feats = feats.requires_grad_()
    fn = lambda f: ops.gather_features(pts, f, K, T, IMAGE, backend="torch")[0]
    assert torch.autograd.gradcheck(fn, (feats,), eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("device", devices())
def test_gather_deterministic_backward_is_bitwise_reproducible(device):
    pts, feats, K, T = scene(B=2, C=8, device=device)
    feats = feats.float().requires_grad_()
    grad_out = torch.randn(pts.shape[0], pts.shape[1], 2 * 8, device=device)
    grads = []
    for _ in range(3):
        out, _ = ops.gather_features(*f32(pts), feats, *f32(K, T), IMAGE, backend="warp", deterministic=True)
        grads.append(torch.autograd.grad(out, feats, grad_out)[0])
    assert torch.equal(grads[0], grads[1]) and torch.equal(grads[0], grads[2])


@pytest.mark.parametrize("device", devices())
def test_binned_backward_unrolled_walk_is_bitwise_equal(device, monkeypatch):
    """The binned backward's 4-sample walk adds in the same order as the 1-sample walk: identical bits. Coarse
    3 x 4 maps put many samples (and every remainder of 4) into each cell."""
    from policy.bind_ops.kernels import binned

    pts, feats, K, T = scene(B=2, C=8, h=3, w=4, device=device)
    feats = feats.float().requires_grad_()
    grad_out = torch.randn(pts.shape[0], pts.shape[1], 2 * 8, device=device)
    grads = {}
    for unroll in (1, 4):
        monkeypatch.setattr(binned, "CELL_UNROLL", unroll)
        out, _ = ops.gather_features(*f32(pts), feats, *f32(K, T), IMAGE, backend="warp", deterministic=True)
        grads[unroll] = torch.autograd.grad(out, feats, grad_out)[0]
    assert torch.equal(grads[1], grads[4]) and float(grads[1].abs().sum()) > 0
    ref = ops.gather_features(*f32(pts), feats, *f32(K, T), IMAGE, backend="torch")[0]
    (ref_grad,) = torch.autograd.grad(ref, feats, grad_out)
    assert rel_err(grads[4], ref_grad) < TOL


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_candidate_at_known_point_samples_planted_feature(device, backend):
    """A scene point seen at feature pixel (x, y)'s center samples exactly the vector planted there."""
    gen = np.random.default_rng()
    K, T = random_rig(1, gen)
    H, W = IMAGE
    h, w, C = 12, 16, 4
    x, y = int(gen.integers(0, w)), int(gen.integers(0, h))
    planted = torch.tensor(gen.normal(size=C))
    feats = torch.zeros(1, 2, C, h, w, dtype=torch.float64)
    feats[0, 1, :, y, x] = planted
    # the point: on view 1's ray through (x, y)'s center, at depth 0.4 [m]
    pix = torch.tensor([(x + 0.5) * W / w, (y + 0.5) * H / h, 1.0], dtype=torch.float64)
    T_c2w = torch.linalg.inv(T[0, 1])
    p = T_c2w[:3, :3] @ (torch.linalg.inv(K[0, 1]) @ pix * 0.4) + T_c2w[:3, 3]
    out, valid = ops.gather_features(*f32(p[None, None], feats, K, T), IMAGE, backend=backend)
    assert torch.allclose(out[0, 0, C:].cpu().double(), planted, atol=1e-4)
    assert bool(valid[0, 0, 1])


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_out_of_image_and_behind_camera_give_zero_and_invalid(device, backend):
    gen = np.random.default_rng()
    K, T = random_rig(1, gen)
    feats = torch.ones(1, 2, 3, 6, 8, dtype=torch.float64)
    T_c2w = torch.linalg.inv(T[0, 0])
    cam = T_c2w[:3, 3]
    fwd, right = T_c2w[:3, 2], T_c2w[:3, 0]
    pts = torch.stack([cam - 0.5 * fwd, cam - 0.5 * fwd + 0.1 * right, cam + 0.5 * fwd + 5.0 * right, cam])[None]
    out, valid = ops.gather_features(*f32(pts, feats, K, T), IMAGE, backend=backend)
    assert float(out[0, :, :3].abs().max()) == 0.0
    assert not bool(valid[0, :, 0].any())
    assert bool(torch.isfinite(out).all())


def test_gather_kernels_write_every_element():
    """Forward outputs and the binned backward's gradient start as NaN and come back finite."""
    import warp as wp

    from policy.bind_ops import kernels

    pts, feats, K, T = [x.float() for x in scene(B=2, C=3)]
    B, V = pts.shape[:2]
    w = lambda t: wp.from_torch(t)
    for maps in (feats, warp_adapter._channel_last(feats.repeat(1, 1, 4, 1, 1))):  # generic (C=3), vectorized (C=12)
        vectorized = kernels.gather._channel_last_flat(w(maps.flatten(0, 1))) is not None
        assert vectorized == (maps.shape[2] == 12)
        samples = torch.full((B, V, 2 * maps.shape[2]), float("nan"))
        valid = torch.zeros(B, V, 2, dtype=torch.bool)
        kernels.gather_forward(w(pts), w(K), w(T), w(maps.flatten(0, 1)), IMAGE, w(samples), w(valid))
        assert bool(torch.isfinite(samples).all()) and bool(valid.any())
    grad_feats = torch.full(feats.shape, float("nan"))
    sizes = kernels.binned_scratch_sizes(B, V, 2, 3, feats.shape[3], feats.shape[4])
    floats = ("partial", "weights")
    scratch = {k: torch.zeros(s, dtype=torch.float32 if k in floats else torch.int32) for k, s in sizes.items()}
    kernels.gather_backward_binned(
        w(pts), w(K), w(T), w(torch.randn(B, V, 6)), 3, IMAGE, w(scratch["keys"]), w(scratch["values"]),
        wp.from_torch(scratch["weights"], dtype=wp.vec4),
        w(scratch["start"]), w(scratch["end"]), w(scratch["partial"]), w(grad_feats.flatten(0, 1)),
    )  # fmt: skip
    assert bool(torch.isfinite(grad_feats).all())


def test_gather_bad_inputs_raise_shape_error():
    pts, feats, K, T = f32(*scene(B=2, C=3))
    with pytest.raises(ShapeError, match=r"feats.*\(B=2, N, C, h, w\)"):
        ops.gather_features(pts, feats[:1], K, T, IMAGE)
    with pytest.raises(ShapeError, match=r"feats.*instead of 5"):
        ops.gather_features(pts, feats[:, 0], K, T, IMAGE)
    with pytest.raises(ShapeError, match=r"points.*\(B, V, 3\)"):
        ops.gather_features(pts[..., :2], feats, K, T, IMAGE)
    with pytest.raises(ShapeError, match=r"K.*\(B=2, N=2, 3, 3\)"):
        ops.gather_features(pts, feats, K[:, :1], T, IMAGE)
    with pytest.raises(ShapeError, match=r"feats.*float32"):
        ops.gather_features(pts, feats.half(), K, T, IMAGE)
    with pytest.raises(ShapeError, match=r"points.*float32/float64"):
        ops.gather_features(pts.half(), feats, K, T, IMAGE)
    if torch.cuda.is_available():
        with pytest.raises(ShapeError, match=r"feats.*on cpu"):
            ops.gather_features(pts, feats.cuda(), K, T, IMAGE)
