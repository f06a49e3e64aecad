"""Candidate volume (policy.bind_ops.candidate_volume, policy.bind_ops.kernels.volume) against the BIND reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_kernels_reference import IMAGE, devices, random_rig, ref_unproject

from bindgen.camera import extrinsics_from_mujoco, intrinsics_from_fovy, look_at_quat, project
from bindgen.errors import ShapeError
from bindgen.rotation import quat_to_mat
from policy import bind_ops as ops

TOL_POS = 1e-5  # [m] float32 positions of a ~1 m scene
TOL_REL = 5e-6  # float32 positions relative to their distance from the camera


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_volume_matches_reference(device, backend):
    gen = np.random.default_rng()
    K, T = random_rig(3, gen)
    P, D = 5, 4
    pts_ref, z_ref, valid_ref = ref_unproject(K, T, IMAGE, P, D, 0.0, 0.5, 0.05)
    K32, T32 = K.float().to(device), T.float().to(device)
    pts, z, valid = ops.candidate_volume(K32, T32, IMAGE, P, D, 0.0, 0.5, 0.05, backend=backend)
    assert pts.shape == (3, 2 * D * P * P, 3) and z.shape == pts.shape[:2] and valid.dtype == torch.bool
    assert torch.equal(valid.cpu(), valid_ref) and float(valid_ref.float().mean()) > 0.5
    assert bool(torch.isfinite(pts).all())
    # float32 positions: relative to the distance from the camera, on rays that are not grazing the planes
    centers = torch.linalg.inv(T)[:, :, :3, 3].repeat_interleave(D * P * P, dim=1)  # (B, V, 3)
    dist = (pts_ref - centers).norm(dim=-1)
    steep = valid_ref & ((pts_ref - centers)[..., 2].abs() > 0.2 * dist)
    err = (pts.cpu().double() - pts_ref).norm(dim=-1)
    assert float(steep.float().mean()) > 0.5
    assert float((err / dist)[steep].max()) < TOL_REL
    assert float((err / dist)[valid_ref].max()) < 100 * TOL_REL
    assert float((z.cpu().double() - z_ref).abs().max()) < TOL_POS
    # the wrist camera (view 1) caps its planes just below itself
    cam_z = torch.linalg.inv(T[:, 1])[:, 2, 3]
    assert bool((z_ref[:, D * P * P :].amax(1) < cam_z - 0.05).all())


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_project_then_unproject_returns_the_point(device, backend):
    """Random world points: project into a view, unproject that pixel's ray at the point's height."""
    gen = np.random.default_rng()
    B = 4
    K, T = random_rig(B, gen)
    H, W = IMAGE
    X = np.stack([gen.uniform(0.3, 0.6, B), gen.uniform(-0.15, 0.15, B), gen.uniform(0.0, 0.2, B)], -1)
    uv, depth = project(X, K[:, 0].numpy(), T[:, 0].numpy())
    assert (depth > 0).all()
    # grid=1: the only pixel center is (W/2, H/2); shift the principal point so it sees (u, v) of the point.
    Ks = K[:, :1].clone()
    Ks[:, 0, 0, 2] += W / 2 - torch.tensor(uv[:, 0])
    Ks[:, 0, 1, 2] += H / 2 - torch.tensor(uv[:, 1])
    z = torch.tensor(X[:, 2])
    pts = []
    for b in range(B):  # one sample at a time: the height range is per call
        p, zz, valid = ops.candidate_volume(
            Ks[b : b + 1].float().to(device), T[b : b + 1, :1].float().to(device), IMAGE, 1, 1,
            float(z[b]) - 0.1, float(z[b]) + 0.1, 0.0, backend=backend,
        )  # fmt: skip
        assert bool(valid.all())
        pts.append(p[0, 0].cpu().double())
    assert float((torch.stack(pts) - torch.tensor(X)).abs().max()) < TOL_POS


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_parallel_and_behind_rays_are_invalid_and_finite(device, backend):
    H, W = IMAGE
    eyes = np.array([[[0.0, 0.0, 0.3], [0.0, 0.0, 0.3]]])
    # view 0 looks horizontally (its middle row is parallel to the planes), view 1 looks straight up.
    tgts = np.array([[[1.0, 0.0, 0.3], [0.0, 0.0, 1.3]]])
    R = quat_to_mat(look_at_quat(eyes, tgts))
    T = torch.tensor(extrinsics_from_mujoco(eyes, R)).float().to(device)
    K = torch.tensor(intrinsics_from_fovy(np.full((1, 2), 60.0), W, H)).float().to(device)
    P, D = 4, 3
    pts, z, valid = ops.candidate_volume(K, T, IMAGE, P, D, 0.0, 0.2, 0.05, backend=backend)
    assert bool(torch.isfinite(pts).all()) and bool(torch.isfinite(z).all())
    v0 = valid[0, : D * P * P].reshape(D, P, P)
    # planes below a horizontal camera: top rows (looking up) never hit them, bottom rows do
    assert not bool(v0[:, : P // 2].any()) and bool(v0[:, P // 2 :].all())
    assert not bool(valid[0, D * P * P :].any())  # looking up at planes below: behind the camera
    inv = ~valid[0]
    assert torch.allclose(pts[0, inv, :2].cpu(), torch.zeros(int(inv.sum()), 2), atol=1e-6)  # (cam_x, cam_y)
    assert torch.allclose(pts[0, inv, 2], z[0, inv])


def test_volume_kernel_writes_every_element():
    """The host function fills outputs that start as NaN."""
    import warp as wp

    from policy.bind_ops import kernels

    K, T = random_rig(2, np.random.default_rng())
    P, D = 3, 2
    V = 2 * D * P * P
    points = torch.full((2, V, 3), float("nan"))
    z = torch.full((2, V), float("nan"))
    valid = torch.zeros(2, V, dtype=torch.bool)
    kernels.candidate_volume(
        wp.from_torch(K.float()), wp.from_torch(T.float()), IMAGE, P, D, 0.0, 0.5, 0.05,
        wp.from_torch(points), wp.from_torch(z), wp.from_torch(valid),
    )  # fmt: skip
    assert bool(torch.isfinite(points).all()) and bool(torch.isfinite(z).all())
    # Validity is written too (random rigs can look above the horizon: compare with the reference).
    _, _, ref_valid = ref_unproject(K, T, IMAGE, P, D, 0.0, 0.5, 0.05)
    assert torch.equal(valid, ref_valid.bool())


def test_volume_bad_inputs_raise_shape_error():
    K, T = random_rig(2, np.random.default_rng())
    K, T = K.float(), T.float()
    with pytest.raises(ShapeError, match=r"T_w2c.*\(B=2, N=2, 4, 4\)"):
        ops.candidate_volume(K, T[:1], IMAGE, 3, 2, 0.0, 0.5)
    with pytest.raises(ShapeError, match=r"K.*\(B, N, 3, 3\)"):
        ops.candidate_volume(K[..., :2], T, IMAGE, 3, 2, 0.0, 0.5)
    with pytest.raises(ShapeError, match=r"T_w2c.*float32"):
        ops.candidate_volume(K, T.double(), IMAGE, 3, 2, 0.0, 0.5)
    with pytest.raises(ShapeError, match="image_size"):
        ops.candidate_volume(K, T, (48,), 3, 2, 0.0, 0.5)
    with pytest.raises(ShapeError, match="backend='warp' needs float32"):
        ops.candidate_volume(K.double(), T.double(), IMAGE, 3, 2, 0.0, 0.5, backend="warp")
