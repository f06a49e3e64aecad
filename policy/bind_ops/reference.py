"""Pure-torch implementations of the BIND ops: the reference semantics (any float dtype, CPU or CUDA,
differentiable by autograd), also the float64 / no-Warp path. The Warp kernels (`kernels/`) are tested
against these."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from policy.bind_ops.constants import MIN_DEPTH, PARALLEL_EPS


def _pixel_grid(P: int, H: int, W: int, dtype, device) -> torch.Tensor:
    """(P, P, 3) homogeneous pixel centers [px] of the P x P grid, indexed [j, i]."""
    idx = torch.arange(P, dtype=dtype, device=device) + 0.5
    u = idx * (W / P)
    v = idx * (H / P)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)


def _candidate_volume_torch(K, T_w2c, H, W, P, D, z_lo, z_hi, cam_margin):
    B, N = K.shape[:2]
    R = T_w2c[..., :3, :3]
    t = T_w2c[..., :3, 3]
    R_inv = torch.linalg.inv(R)
    K_inv = torch.linalg.inv(K)
    center = -torch.einsum("bnij,bnj->bni", R_inv, t)  # (B, N, 3) camera centers in the world [m]
    pix = _pixel_grid(P, H, W, K.dtype, K.device)  # (P, P, 3)
    d_cam = torch.einsum("bnij,pqj->bnpqi", K_inv, pix)  # (B, N, P, P, 3)
    d = torch.einsum("bnij,bnpqj->bnpqi", R_inv, d_cam)  # ray directions in the world
    z_top = torch.clamp(center[..., 2] - cam_margin, max=z_hi)
    span = torch.clamp(z_top - z_lo, min=0.0)  # (B, N)
    frac = (torch.arange(D, dtype=K.dtype, device=K.device) + 0.5) / D
    zs = z_lo + frac * span[..., None]  # (B, N, D)
    dz = d[..., 2][:, :, None]  # (B, N, 1, P, P)
    dnorm = torch.linalg.norm(d, dim=-1)[:, :, None]
    parallel = dz.abs() <= PARALLEL_EPS * dnorm
    dz_safe = torch.where(parallel, torch.ones_like(dz), dz)
    lam = (zs[..., None, None] - center[..., 2, None, None, None]) / dz_safe  # (B, N, D, P, P)
    depth = lam * d_cam[..., 2][:, :, None]
    valid = ~parallel & (depth > MIN_DEPTH)
    lam = torch.where(valid, lam, torch.zeros_like(lam))
    pts = center[:, :, None, None, None, :] + lam[..., None] * d[:, :, None]  # (B, N, D, P, P, 3)
    # Placeholder for invalid candidates: above/below the camera at the plane's height.
    zfull = zs[..., None, None].expand(B, N, D, P, P)
    pts = torch.stack([pts[..., 0], pts[..., 1], torch.where(valid, pts[..., 2], zfull)], dim=-1)
    V = N * D * P * P
    return pts.reshape(B, V, 3), zfull.reshape(B, V).contiguous(), valid.reshape(B, V)


def _project_torch(points, K, T_w2c, H, W):
    """-> pixel coords u, v (B, N, V) [px] (finite), front (B, N, V), inside (B, N, V)."""
    R = T_w2c[..., :3, :3]
    t = T_w2c[..., :3, 3]
    xc = torch.einsum("bnij,bvj->bnvi", R, points) + t[:, :, None, :]
    pix = torch.einsum("bnij,bnvj->bnvi", K, xc)
    front = xc[..., 2] > MIN_DEPTH
    w = torch.where(front, pix[..., 2], torch.ones_like(pix[..., 2]))
    u = torch.where(front, pix[..., 0] / w, torch.full_like(w, -2.0 * W))
    v = torch.where(front, pix[..., 1] / w, torch.full_like(w, -2.0 * H))
    inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    return u, v, front, inside


def _gather_torch(points, feats, K, T_w2c, H, W):
    B, V, _ = points.shape
    N = feats.shape[1]
    u, v, front, inside = _project_torch(points, K, T_w2c, H, W)
    # Clamp far-away coordinates (same zero sample) so grid_sample never sees huge values.
    gx = torch.clamp(2.0 * u / W - 1.0, -4.0, 4.0)
    gy = torch.clamp(2.0 * v / H - 1.0, -4.0, 4.0)
    out = []
    for n in range(N):
        grid = torch.stack([gx[:, n], gy[:, n]], dim=-1)[:, None]  # (B, 1, V, 2)
        s = F.grid_sample(feats[:, n], grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        out.append(s[:, :, 0].transpose(1, 2))  # (B, V, C)
    return torch.cat(out, dim=-1), inside.permute(0, 2, 1)


def _nearest_torch(points, targets, valid):
    B, T = targets.shape[:2]
    out = torch.empty(B, T, dtype=torch.int64, device=points.device)
    for t in range(T):  # (B, V, 3) temporaries only
        d2 = ((points - targets[:, t, None, :]) ** 2).sum(-1)
        if valid is not None:
            d2 = d2.masked_fill(~valid, float("inf"))
        idx = d2.argmin(dim=1)
        if valid is not None:
            idx = torch.where(valid.any(dim=1), idx, torch.full_like(idx, -1))
        out[:, t] = idx
    return out
