"""Reference implementation for the kernel tests (the BIND reference's torch path) and shared fixtures.

The functions below follow cameronosmith/BIND `bind/model.py` (`_unproject_grid`, `_v4_per_view_bin_centers`,
`_sample_view_feat`, `_v4_fourier_pe_meters`, the voxel MLP and the einsum scoring), written independently of
`policy.bind_ops` and run in float64. The tests in this file check the reference itself against hand-made cases.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bindgen.camera import extrinsics_from_mujoco, intrinsics_from_fovy, look_at_quat, project
from bindgen.rotation import quat_to_mat

MIN_DEPTH = 1e-4  # [m], policy.bind_ops.MIN_DEPTH
IMAGE = (48, 64)  # (H, W) [px]


def devices() -> list[str]:
    out = ["cpu"]
    if torch.cuda.is_available():
        out.append("cuda")
    return out


def random_rig(B: int, gen: np.random.Generator, H: int = IMAGE[0], W: int = IMAGE[1]):
    """Per-sample cameras: a scene camera high above a table, and a low wrist-like camera looking down.

    Returns K (B, 2, 3, 3) [px], T_w2c (B, 2, 4, 4), float64 torch tensors.
    """
    az = gen.uniform(-0.8, 0.8, B)
    el = gen.uniform(0.5, 1.1, B)
    dist = gen.uniform(0.8, 1.3, B)
    look = np.stack([gen.uniform(0.35, 0.5, B), gen.uniform(-0.1, 0.1, B), np.zeros(B)], -1)
    eye0 = look + dist[:, None] * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    eye1 = np.stack([gen.uniform(0.35, 0.5, B), gen.uniform(-0.1, 0.1, B), gen.uniform(0.25, 0.4, B)], -1)
    tgt1 = eye1 + np.stack([gen.uniform(-0.1, 0.1, B), gen.uniform(-0.1, 0.1, B), -np.ones(B)], -1)
    eyes = np.stack([eye0, eye1], 1)
    tgts = np.stack([look, tgt1], 1)
    R = quat_to_mat(look_at_quat(eyes, tgts, gen.uniform(-20, 20, (B, 2))))
    T = extrinsics_from_mujoco(eyes, R)
    K = intrinsics_from_fovy(gen.uniform(45, 75, (B, 2)), W, H)
    K[..., 0, 2] += gen.uniform(-2, 2, (B, 2))
    return torch.tensor(K), torch.tensor(T)


def ref_unproject(K, T_w2c, image_size, P, D, z_lo, z_hi, cam_margin):
    """(B, V, 3) points, (B, V) z, (B, V) valid; per view: BIND's `_unproject_grid` with per-view bin centers."""
    H, W = image_size
    B, N = K.shape[:2]
    pts, zs, valid = [], [], []
    for n in range(N):
        T_c2w = torch.linalg.inv(T_w2c[:, n])
        cam_o = T_c2w[:, :3, 3]
        z_top = torch.minimum(cam_o[:, 2] - cam_margin, torch.full_like(cam_o[:, 2], z_hi))
        span = (z_top - z_lo).clamp(min=0.0)
        centers = z_lo + ((torch.arange(D, dtype=K.dtype) + 0.5) / D)[None] * span[:, None]  # (B, D)
        u = (torch.arange(P, dtype=K.dtype) + 0.5) * (W / P)
        v = (torch.arange(P, dtype=K.dtype) + 0.5) * (H / P)
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        pix = torch.stack([uu, vv, torch.ones_like(uu)], -1)
        ray_cam = torch.einsum("bij,hwj->bhwi", torch.linalg.inv(K[:, n]), pix)
        ray = torch.einsum("bij,bhwj->bhwi", T_c2w[:, :3, :3], ray_cam)
        lam = (centers[:, :, None, None] - cam_o[:, 2, None, None, None]) / ray[:, None, ..., 2]  # (B, D, P, P)
        world = cam_o[:, None, None, None] + lam[..., None] * ray[:, None]
        ok = (lam * ray_cam[:, None, ..., 2] > MIN_DEPTH) & (
            ray[:, None, ..., 2].abs() > 1e-6 * ray.norm(dim=-1)[:, None]
        )
        pts.append(world.reshape(B, -1, 3))
        zs.append(centers[:, :, None, None].expand(B, D, P, P).reshape(B, -1))
        valid.append(ok.reshape(B, -1))
    return torch.cat(pts, 1), torch.cat(zs, 1), torch.cat(valid, 1)


def ref_gather(points, feats, K, T_w2c, image_size):
    """BIND's `_sample_view_feat` per view, concatenated: (B, V, N * C) and validity (B, V, N)."""
    H, W = image_size
    B, V, _ = points.shape
    out, valid = [], []
    xyz_h = torch.cat([points, torch.ones_like(points[..., :1])], -1)
    for n in range(feats.shape[1]):
        cam = torch.einsum("bij,bvj->bvi", T_w2c[:, n], xyz_h)[..., :3]
        behind = cam[..., 2] <= MIN_DEPTH
        z = torch.where(behind, torch.ones_like(cam[..., 2]), cam[..., 2])
        uv = torch.einsum("bij,bvj->bvi", K[:, n], cam)
        u, v = uv[..., 0] / z, uv[..., 1] / z
        nu = torch.where(behind, torch.full_like(u, 5.0), u / W * 2 - 1)
        nv = torch.where(behind, torch.full_like(v, 5.0), v / H * 2 - 1)
        grid = torch.stack([nu, nv], -1).clamp(-5.0, 5.0).unsqueeze(1)
        s = F.grid_sample(feats[:, n], grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        out.append(s.squeeze(2).transpose(1, 2))
        valid.append(~behind & (u >= 0) & (u < W) & (v >= 0) & (v < H))
    return torch.cat(out, -1), torch.stack(valid, -1)


def ref_pe(z, z_lo, z_hi, dim):
    """BIND's `_v4_fourier_pe_meters`."""
    zn = (z - z_lo) / max(z_hi - z_lo, 1e-6)
    freqs = 2.0 ** torch.arange(dim // 2, dtype=z.dtype)
    args = zn[..., None] * freqs * math.pi
    return torch.cat([torch.sin(args), torch.cos(args)], -1)


def ref_logits(mlp, points, z, valid, feats, K, T_w2c, image_size, queries, z_lo, z_hi, pe_dim):
    samples, _ = ref_gather(points, feats, K, T_w2c, image_size)
    phi = mlp(torch.cat([samples, ref_pe(z, z_lo, z_hi, pe_dim)], -1))
    logits = torch.einsum("btc,bvc->btv", queries, phi)
    return logits.masked_fill(~valid[:, None], -1e9)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """Relative error ||a - b|| / ||b|| of a against the reference b."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).norm() / b.norm().clamp_min(1e-300))


def max_rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b|: catches a few wrong elements that the norm-wise error would average out."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))


# --------------------------------------------------------------------------------------------------------------------
# The reference itself
# --------------------------------------------------------------------------------------------------------------------


def test_reference_samples_planted_pixel_and_zero_outside():
    """A point on the ray of feature pixel (x, y)'s center samples exactly that pixel; outside/behind give 0."""
    gen = np.random.default_rng()
    K, T = random_rig(1, gen)
    H, W = IMAGE
    h, w = 12, 16
    x, y = int(gen.integers(1, w - 1)), int(gen.integers(1, h - 1))
    feats = torch.zeros(1, 2, 3, h, w, dtype=torch.float64)
    feats[0, 0, :, y, x] = torch.tensor([1.0, -2.0, 3.0])
    u, v = (x + 0.5) * W / w, (y + 0.5) * H / h
    depth = 0.7
    p_cam = torch.linalg.inv(K[0, 0]) @ torch.tensor([u, v, 1.0], dtype=torch.float64) * depth
    T_c2w = torch.linalg.inv(T[0, 0])
    p = (T_c2w[:3, :3] @ p_cam + T_c2w[:3, 3])[None, None]
    uv, d = project(p.numpy(), K[0, 0].numpy(), T[0, 0].numpy())
    assert np.allclose(uv[0, 0], [u, v], atol=1e-9) and d[0, 0] > 0
    s, valid = ref_gather(p, feats, K, T, IMAGE)
    assert torch.allclose(s[0, 0, :3], feats[0, 0, :, y, x], atol=1e-12)
    assert bool(valid[0, 0, 0])
    behind = (T_c2w[:3, :3] @ (-p_cam) + T_c2w[:3, 3])[None, None]
    s, valid = ref_gather(behind, feats, K, T, IMAGE)
    assert float(s[0, 0, :3].abs().max()) == 0.0 and not bool(valid[0, 0, 0])


@pytest.mark.parametrize("P,D", [(3, 2)])
def test_reference_volume_lies_on_pixel_rays_and_planes(P, D):
    gen = np.random.default_rng()
    K, T = random_rig(2, gen)
    pts, z, valid = ref_unproject(K, T, IMAGE, P, D, 0.0, 0.5, 0.05)
    assert float(valid.float().mean()) > 0.5
    H, W = IMAGE
    for n in range(2):
        sl = slice(n * D * P * P, (n + 1) * D * P * P)
        uv, depth = project(pts[:, sl].numpy(), K[:, n, None].numpy(), T[:, n, None].numpy())
        i = np.arange(P)
        grid_u = np.tile((i + 0.5) * W / P, P * D)
        grid_v = np.tile(np.repeat((i + 0.5) * H / P, P), D)
        ok = valid[:, sl].numpy()
        du, dv = uv[..., 0] - grid_u, uv[..., 1] - grid_v
        assert np.abs(du[ok]).max() < 1e-7 and np.abs(dv[ok]).max() < 1e-7
        assert (depth[ok] > 0).all() and (depth[~ok] <= 0).all()
    assert torch.allclose(pts[..., 2], z, atol=1e-12)
