"""The public BIND geometry ops: candidate volume, height encoding, feature gathering, nearest candidate.
Each checks its inputs (`checks`), then runs the torch reference (`reference`) or the Warp adapter
(`warp_adapter`) by `backend`."""

from __future__ import annotations

import math

import torch

from bindgen.errors import ShapeError, UnknownChoiceError
from policy.bind_ops.checks import _check, _check_cameras, _check_image_size, _float_dtypes, _resolve_backend
from policy.bind_ops.constants import GATHER_BACKENDS
from policy.bind_ops.reference import _candidate_volume_torch, _gather_torch, _nearest_torch
from policy.bind_ops.warp_adapter import warp_candidate_volume, warp_gather, warp_nearest


def candidate_volume(
    K: torch.Tensor,
    T_w2c: torch.Tensor,
    image_size: tuple[int, int],
    grid: int,
    n_heights: int,
    z_lo: float,
    z_hi: float,
    cam_margin: float = 0.05,
    *,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Unprojects the P x P pixel grid of every view to `n_heights` world-height planes.

    Args:
        K: Intrinsics (B, N, 3, 3) [px].
        T_w2c: World->camera extrinsics (B, N, 4, 4).
        image_size: (H, W) [px] of the images K refers to.
        grid: P, grid cells per image side.
        n_heights: D, height planes per view.
        z_lo: Lowest plane height [m].
        z_hi: Highest plane height [m] (capped per view at cam_z - cam_margin).
        cam_margin: Distance [m] kept between a view's highest plane and its camera.
        backend: "auto", "torch" or "warp".

    Returns:
        points (B, V, 3) [m], z (B, V) [m], valid (B, V) bool; V = N * D * P * P, view-major, then height, row,
        column.
    """
    H, W = _check_image_size(image_size)
    dims: dict[str, int] = {}
    _check_cameras(K, T_w2c, dims)
    P, D = int(grid), int(n_heights)
    if P <= 0 or D <= 0:
        raise ShapeError(f"grid and n_heights must be positive ints, got grid={grid!r}, n_heights={n_heights!r}")
    if backend not in GATHER_BACKENDS:
        raise UnknownChoiceError("backend", backend, GATHER_BACKENDS)
    be = _resolve_backend(backend, K.dtype)
    if be == "warp":
        return warp_candidate_volume(K, T_w2c, H, W, P, D, float(z_lo), float(z_hi), float(cam_margin))
    return _candidate_volume_torch(K, T_w2c, H, W, P, D, float(z_lo), float(z_hi), float(cam_margin))


def height_encoding(z: torch.Tensor, z_lo: float, z_hi: float, dim: int = 16) -> torch.Tensor:
    """Sin/cos encoding of world height (BIND reference: normalized by the global [z_lo, z_hi]).

    Args:
        z: Heights (...) [m].
        z_lo: Bottom of the normalization range [m].
        z_hi: Top of the normalization range [m].
        dim: Even encoding size.

    Returns:
        (..., dim): sin(pi 2^k zn) for k < dim/2, then cos(pi 2^k zn).
    """
    if dim <= 0 or dim % 2:
        raise ShapeError(f"height_encoding dim must be a positive even int, got {dim!r}")
    span = max(float(z_hi) - float(z_lo), 1e-6)
    zn = (z - float(z_lo)) / span
    freqs = (2.0 ** torch.arange(dim // 2, dtype=z.dtype, device=z.device)) * math.pi
    args = zn[..., None] * freqs
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


def gather_features(
    points: torch.Tensor,
    feats: torch.Tensor,
    K: torch.Tensor,
    T_w2c: torch.Tensor,
    image_size: tuple[int, int],
    *,
    backend: str = "auto",
    deterministic: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Projects points into every view and bilinearly samples its feature map.

    Args:
        points: World points (B, V, 3) [m].
        feats: Feature maps (B, N, C, h, w) (any strides; channel-last memory is fastest on Warp).
        K: Intrinsics (B, N, 3, 3) [px].
        T_w2c: World->camera extrinsics (B, N, 4, 4).
        image_size: (H, W) [px] of the images the feature maps were computed from.
        backend: "auto", "torch" or "warp".
        deterministic: Warp only: bit-reproducible backward (sort-based gather, no float atomics; the default,
            and the faster one on a GPU). False: the shared-memory atomic scatter.

    Returns:
        samples (B, V, N * C) (view-major: [F_1 | ... | F_N]) and valid (B, V, N) bool.
    """
    H, W = _check_image_size(image_size)
    dims: dict[str, int] = {}
    dt = _float_dtypes(points) if isinstance(points, torch.Tensor) else None
    dev = points.device if isinstance(points, torch.Tensor) else None
    _check("points", points, ("B", "V", 3), dims, dtype=dt, device=dev)
    _check("feats", feats, ("B", "N", "C", "h", "w"), dims, dtype=dt, device=dev)
    _check_cameras(K, T_w2c, dims, dtypes=dt, device=dev)
    be = _resolve_backend(backend, points.dtype)
    if be == "warp":
        return warp_gather(feats, points, K, T_w2c, H, W, bool(deterministic))
    return _gather_torch(points, feats, K, T_w2c, H, W)


def nearest_candidate(
    points: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor | None = None, *, backend: str = "auto"
) -> torch.Tensor:
    """Index of the nearest valid candidate for every target, without a (B, T, V, 3) temporary.

    Args:
        points: Candidates (B, V, 3) [m].
        targets: Query positions (B, T, 3) [m].
        valid: Optional (B, V) bool; invalid candidates are never chosen.
        backend: "auto", "torch" or "warp".

    Returns:
        (B, T) int64 indices into V (lowest index among exact ties; -1 if a sample has no valid candidate).
    """
    dims: dict[str, int] = {}
    dt = _float_dtypes(points) if isinstance(points, torch.Tensor) else None
    dev = points.device if isinstance(points, torch.Tensor) else None
    _check("points", points, ("B", "V", 3), dims, dtype=dt, device=dev)
    _check("targets", targets, ("B", "T", 3), dims, dtype=dt, device=dev)
    if valid is not None:
        _check("valid", valid, ("B", "V"), dims, dtype=torch.bool, device=dev)
    be = _resolve_backend(backend, points.dtype)
    if be == "warp":
        return warp_nearest(points, targets, valid)
    return _nearest_torch(points, targets, valid)
