"""Nearest-candidate targets (policy.bind_ops.nearest_candidate, kernels.nearest) against brute force."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_kernels_reference import devices

from bindgen.errors import ShapeError
from policy import bind_ops as ops


def brute_force(points, targets, valid):
    """(B, T, V) squared distances (fine for tiny V), inf where invalid."""
    d2 = ((points[:, None] - targets[:, :, None]) ** 2).sum(-1)
    return d2.masked_fill(~valid[:, None], float("inf"))


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_nearest_matches_brute_force(device, backend):
    gen = np.random.default_rng()
    B, V, T = 3, 700, 5  # V spans several chunks of the Warp kernel
    points = torch.tensor(gen.uniform(-1, 1, (B, V, 3)), dtype=torch.float32)
    targets = torch.tensor(gen.uniform(-1, 1, (B, T, 3)), dtype=torch.float32)
    valid = torch.tensor(gen.uniform(size=(B, V)) > 0.3)
    d2 = brute_force(points.double(), targets.double(), valid)
    idx = ops.nearest_candidate(points.to(device), targets.to(device), valid.to(device), backend=backend).cpu()
    assert idx.dtype == torch.int64 and idx.shape == (B, T)
    chosen = d2.gather(2, idx[..., None])[..., 0]
    assert torch.allclose(chosen, d2.min(2).values, rtol=1e-6, atol=1e-12)  # same distance (float32 ties aside)
    assert bool(valid.gather(1, idx).all())
    idx_all = ops.nearest_candidate(points.to(device), targets.to(device), backend=backend).cpu()
    d2_all = brute_force(points.double(), targets.double(), torch.ones_like(valid))
    assert torch.allclose(d2_all.gather(2, idx_all[..., None])[..., 0], d2_all.min(2).values, rtol=1e-6)


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_nearest_ties_take_lowest_index_and_no_valid_gives_minus_one(device, backend):
    points = torch.zeros(2, 600, 3)
    points[:, 5] = torch.tensor([1.0, 2.0, 3.0])
    points[:, 300] = torch.tensor([1.0, 2.0, 3.0])  # exact duplicate in another chunk
    points[:, 550] = torch.tensor([1.0, 2.0, 3.0])
    targets = torch.tensor([[[1.0, 2.0, 3.1]], [[1.0, 2.0, 3.1]]])
    valid = torch.ones(2, 600, dtype=torch.bool)
    valid[1] = False
    valid[0, 5] = False
    idx = ops.nearest_candidate(points.to(device), targets.to(device), valid.to(device), backend=backend).cpu()
    assert idx.tolist() == [[300], [-1]]


def test_nearest_kernel_writes_every_element():
    import warp as wp

    from policy.bind_ops import kernels

    points, targets = torch.rand(2, 300, 3), torch.rand(2, 4, 3)
    valid = torch.ones(2, 300, dtype=torch.bool)
    n = kernels.n_chunks(300)
    best_d = torch.full((2, 4, n), float("nan"))
    best_i = torch.full((2, 4, n), -7, dtype=torch.int32)
    index = torch.full((2, 4), -7, dtype=torch.int64)
    w = wp.from_torch
    kernels.nearest_candidate(w(points), w(targets), w(valid), True, w(best_d), w(best_i), w(index))
    assert bool(torch.isfinite(best_d).all()) and bool((best_i >= 0).all()) and bool((index >= 0).all())


def test_nearest_bad_inputs_raise_shape_error():
    points, targets = torch.rand(2, 10, 3), torch.rand(2, 4, 3)
    with pytest.raises(ShapeError, match=r"targets.*\(B=2, T, 3\)"):
        ops.nearest_candidate(points, targets[:1])
    with pytest.raises(ShapeError, match=r"valid.*\(B=2, V=10\) bool"):
        ops.nearest_candidate(points, targets, torch.ones(2, 10))
    with pytest.raises(ShapeError, match=r"targets.*float32"):
        ops.nearest_candidate(points, targets.double())
