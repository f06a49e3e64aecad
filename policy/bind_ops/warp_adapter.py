"""Torch-facing BIND geometry ops: candidate volume, feature gathering, nearest candidate, candidate scorer.

Every op has a pure-torch implementation (``backend="torch"``, any float dtype, CPU or CUDA, differentiable by
autograd) and a Warp implementation (``backend="warp"``; the candidate scorer also has ``"fused"``), float32 only,
on CPU and CUDA, zero-copy on torch's current stream. ``backend="auto"`` picks Warp for float32 inputs when
``bindgen.kernels`` is importable, else torch. See docs/kernels.md for the kernel design and determinism.

Conventions (``bindgen.camera``): world = robot base frame; ``K`` (B, N, 3, 3) intrinsics in pixels of the image
of size ``image_size = (H, W)`` [px], pixel centers at ``i + 0.5``; ``T_w2c`` (B, N, 4, 4) world->camera (OpenCV:
+X right, +Y down, +Z forward). A feature map of size (h, w) covers the whole image: a point at image pixel
coordinates (u, v) is sampled at feature-map coordinates (u * w / W - 0.5, v * h / H - 0.5) (the
``grid_sample(align_corners=False)`` convention with ``x_n = 2u/W - 1``), bilinearly, with zero padding.

Public API:

* ``candidate_volume(K, T_w2c, image_size, grid, n_heights, z_lo, z_hi, cam_margin=0.05, *, backend="auto")``
  -> ``points`` (B, V, 3) [m], ``z`` (B, V) [m], ``valid`` (B, V) bool with V = N * D * P * P ordered
  (view, height, row j, column i). Pixel (i, j) of the P x P grid is the image point ((i + 0.5) W / P,
  (j + 0.5) H / P). Heights of view n are the bin centers ``z_lo + (d + 0.5) / D * span`` with
  ``span = max(min(z_hi, cam_z[n] - cam_margin) - z_lo, 0)`` (the BIND reference's per-view cap). A ray
  (nearly) parallel to the planes (``|dir_z| <= 1e-6 |dir|``) or meeting a plane at depth <= ``MIN_DEPTH`` gives
  ``valid=False`` and the placeholder point (cam_x, cam_y, z_d) (finite).
* ``height_encoding(z, z_lo, z_hi, dim=16)`` -> (..., dim): ``[sin(pi 2^k zn), cos(pi 2^k zn)]`` for
  k < dim / 2, ``zn = (z - z_lo) / (z_hi - z_lo)`` (sin block first, then cos block; the reference's layout).
* ``gather_features(points, feats, K, T_w2c, image_size, *, backend="auto", deterministic=True)`` ->
  ``(samples (B, V, N * C), valid (B, V, N) bool)``. ``feats`` is (B, N, C, h, w); its memory may be
  channel-first (contiguous) or channel-last (``feats_cl.permute(0, 1, 4, 2, 3)`` of a contiguous
  (B, N, h, w, C) tensor); the Warp kernels read any strides, and channel-last is the faster layout (see
  docs/kernels.md). ``valid[b, v, n]``: depth > ``MIN_DEPTH`` and 0 <= u < W, 0 <= v < H. Samples follow
  grid_sample exactly (a point just outside the image still gets its zero-padded partial sample), points
  behind the camera sample zero. Gradients flow to ``feats`` only. ``deterministic=True`` (the default) makes
  the Warp backward bit-reproducible run to run (sort-based gather instead of atomics); on an H100 it is also
  the faster one (docs/kernels.md), on the CPU ~20 % slower than ``False``'s shared-memory scatter.
* ``nearest_candidate(points, targets, valid=None, *, backend="auto")`` -> (B, T) int64: index of the nearest
  (Euclidean) valid candidate, the lowest index among exact ties, -1 where a sample has no valid candidate.
  Never materializes (B, T, V, 3).
* ``CandidateScorer(n_views, feat_dim, hidden=(64, 64), out_dim=32, pe_dim=16, z_lo=0.0, z_hi=0.5,
  backend="torch", deterministic=True)``: phi(x) = MLP([F_1(u_1) | ... | F_N(u_N) | pe(z)]) with GELU (exact
  erf) between layers, logits l[b, t, v] = <q[b, t], phi(x_v)>.
  ``forward(points, z, valid, feats, K, T_w2c, image_size, queries)`` -> logits (B, T, V), where invalid
  candidates (``valid`` False) get ``INVALID_LOGIT`` (-1e9, finite so a softmax never sees all -inf).
  ``features_at(points_sel (B, T, 3), z_sel (B, T), feats, K, T_w2c, image_size)`` -> phi (B, T, out_dim).
  Backends: "torch" (the reference path), "warp" (Warp gather + torch MLP), "fused" (one Warp kernel per pass,
  exactly two hidden layers; activations recomputed in the backward). `self.mlp` holds the layers in every case.

Errors: a bad tensor (shape, dtype, device, batch mismatch) raises one ``bindgen.errors.ShapeError`` naming the
tensor and the expected shape.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from bindgen.errors import ConfigError, ShapeError, UnknownChoiceError

MIN_DEPTH = 1e-4
"""Smallest depth [m] in front of a camera that counts as visible."""

PARALLEL_EPS = 1e-6
"""A ray with |dir_z| <= PARALLEL_EPS * |dir| is treated as parallel to the height planes."""

INVALID_LOGIT = -1e9
"""Logit given to invalid candidates by `CandidateScorer.forward`."""

FUSED_DA1_BYTES = 128 << 20
"""Fused backward: dL/da1 (samples, V, H1) is kept for at most this many bytes of samples at a time."""

GATHER_BACKENDS = ("auto", "torch", "warp")
SCORER_BACKENDS = ("torch", "warp", "fused")


# --------------------------------------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------------------------------------


def _fmt_shape(pattern: Sequence[int | str], dims: dict[str, int]) -> str:
    parts = []
    for p in pattern:
        if isinstance(p, str) and p in dims:
            parts.append(f"{p}={dims[p]}")
        else:
            parts.append(str(p))
    return "(" + ", ".join(parts) + ")"


def _check(
    name: str,
    t: object,
    pattern: Sequence[int | str],
    dims: dict[str, int],
    *,
    dtype: torch.dtype | Sequence[torch.dtype] | None = None,
    device: torch.device | None = None,
) -> torch.Tensor:
    """Checks one tensor against a shape pattern; binds unbound symbolic dims into `dims`.

    Raises:
        ShapeError: naming `name`, the expected shape (with the already-bound dims), dtype and device.
    """
    dtypes = (dtype,) if isinstance(dtype, torch.dtype) else (tuple(dtype) if dtype is not None else None)

    def fail(why: str) -> ShapeError:
        exp = _fmt_shape(pattern, dims)
        if dtypes is not None:
            exp += " " + "/".join(str(d).replace("torch.", "") for d in dtypes)
        if device is not None:
            exp += f" on {device}"
        if isinstance(t, torch.Tensor):
            got = f"shape {tuple(t.shape)} {str(t.dtype).replace('torch.', '')} on {t.device}"
        else:
            got = type(t).__name__
        return ShapeError(f"{name}: expected a tensor of shape {exp}, got {got} ({why})")

    if not isinstance(t, torch.Tensor):
        raise fail("not a torch.Tensor")
    if t.dim() != len(pattern):
        raise fail(f"{t.dim()} dims instead of {len(pattern)}")
    new = {}
    for size, p in zip(t.shape, pattern, strict=True):
        if isinstance(p, int):
            if size != p:
                raise fail(f"dim of size {size} should be {p}")
        else:
            want = dims.get(p, new.get(p))
            if want is None:
                new[p] = int(size)
            elif size != want:
                raise fail(f"{p} is {size} here but {want} elsewhere")
    if dtypes is not None and t.dtype not in dtypes:
        raise fail(f"dtype {t.dtype}")
    if device is not None and t.device != device:
        raise fail(f"device {t.device}")
    dims.update(new)
    return t


def _float_dtypes(ref: torch.Tensor) -> tuple[torch.dtype, ...]:
    if ref.dtype not in (torch.float32, torch.float64):
        return (torch.float32, torch.float64)
    return (ref.dtype,)


def _check_image_size(image_size) -> tuple[int, int]:
    try:
        H, W = (int(s) for s in image_size)
    except (TypeError, ValueError):
        raise ShapeError(f"image_size: expected (H, W) of two positive ints [px], got {image_size!r}") from None
    if H <= 0 or W <= 0:
        raise ShapeError(f"image_size: expected (H, W) of two positive ints [px], got {image_size!r}")
    return H, W


def _check_cameras(K, T_w2c, dims: dict[str, int], dtypes=None, device=None) -> None:
    if dtypes is None and isinstance(K, torch.Tensor):
        dtypes = _float_dtypes(K)
    if device is None and isinstance(K, torch.Tensor):
        device = K.device
    _check("K", K, ("B", "N", 3, 3), dims, dtype=dtypes, device=device)
    _check("T_w2c", T_w2c, ("B", "N", 4, 4), dims, dtype=dtypes, device=device)


def _resolve_backend(backend: str, dtype: torch.dtype, choices=GATHER_BACKENDS) -> str:
    if backend not in choices:
        raise UnknownChoiceError("backend", backend, choices)
    if backend == "auto":
        return "warp" if dtype == torch.float32 and _warp_available() else "torch"
    if backend == "warp" and dtype != torch.float32:
        raise ShapeError(f"backend='warp' needs float32 tensors, got {dtype}; use backend='torch' for {dtype}")
    if backend == "warp" and not _warp_available():
        raise UnknownChoiceError("backend (bindgen.kernels is not importable)", backend, ["auto", "torch"])
    return backend


def _warp_available() -> bool:
    try:
        import bindgen.kernels  # noqa: F401
    except ImportError:
        return False
    return True


# --------------------------------------------------------------------------------------------------------------------
# Pure-torch implementations (reference semantics; also the float64 / fallback path)
# --------------------------------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------------------------------
# Public ops
# --------------------------------------------------------------------------------------------------------------------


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
        return _warp_candidate_volume(K, T_w2c, H, W, P, D, float(z_lo), float(z_hi), float(cam_margin))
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
        return _WarpGather.apply(feats, points, K, T_w2c, (H, W), bool(deterministic))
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
        return _warp_nearest(points, targets, valid)
    return _nearest_torch(points, targets, valid)


# --------------------------------------------------------------------------------------------------------------------
# Warp adapter: the one place where torch tensors become Warp arrays (zero-copy) and launches join torch's stream
# --------------------------------------------------------------------------------------------------------------------


def _kernels():
    import bindgen.kernels as kernels  # lazy: `import policy.ops` stays free of Warp

    return kernels


def _wp(t: torch.Tensor, dtype=None):
    """Zero-copy Warp view of a torch tensor (any strides; Warp arrays have at most 4 dims)."""
    import warp as wp

    from bindgen.warp_runtime import init_warp

    init_warp()  # starts Warp quietly if nothing did yet (a no-op after the first call)
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


@contextlib.contextmanager
def _torch_stream(device: torch.device):
    """Runs Warp launches on torch's current stream of `device` (no-op on CPU)."""
    if device.type != "cuda":
        yield
        return
    import warp as wp

    stream = wp.stream_from_torch(torch.cuda.current_stream(device))
    with wp.ScopedStream(stream, sync_enter=False):
        yield


def _warp_candidate_volume(K, T_w2c, H, W, P, D, z_lo, z_hi, cam_margin):
    B, N = K.shape[:2]
    V = N * D * P * P
    points = torch.empty(B, V, 3, dtype=K.dtype, device=K.device)
    z = torch.empty(B, V, dtype=K.dtype, device=K.device)
    valid = torch.empty(B, V, dtype=torch.bool, device=K.device)
    with _torch_stream(K.device):
        _kernels().candidate_volume(
            _wp(K), _wp(T_w2c), (H, W), P, D, z_lo, z_hi, cam_margin, _wp(points), _wp(z), _wp(valid)
        )
    return points, z, valid


def _warp_nearest(points, targets, valid):
    k = _kernels()
    B, V = points.shape[:2]
    T = targets.shape[1]
    best_d = torch.empty(B, T, k.n_chunks(V), dtype=torch.float32, device=points.device)
    best_i = torch.empty(B, T, k.n_chunks(V), dtype=torch.int32, device=points.device)
    index = torch.empty(B, T, dtype=torch.int64, device=points.device)
    use_valid = valid is not None
    if valid is None:
        valid = torch.ones(1, 1, dtype=torch.bool, device=points.device)
    with _torch_stream(points.device):
        k.nearest_candidate(_wp(points), _wp(targets), _wp(valid), use_valid, _wp(best_d), _wp(best_i), _wp(index))
    return index


def _empty_like_layout(shape, stride, dtype, device, zero: bool) -> torch.Tensor:
    """A tensor with the given shape and (dense) strides, zeroed if asked."""
    t = torch.empty_strided(shape, stride, dtype=dtype, device=device)
    return t.zero_() if zero else t


def _scatter_to_maps(points, K, T_w2c, grad, view_stride, image_size, shape, stride, deterministic):
    """Backward of the bilinear gather: (B, V, *) row gradients -> feature-map gradient of `shape`/`stride`.

    Row (n * view_stride + c) of `grad` is the gradient of view n, channel c (view_stride 0: shared by all views).
    """
    import warp as wp

    k = _kernels()
    B, N, C, h, w = shape
    V = points.shape[1]
    dev = points.device
    grad_maps = _empty_like_layout(shape, stride, torch.float32, dev, zero=not deterministic)
    with _torch_stream(dev):
        if deterministic:
            sizes = k.binned_scratch_sizes(B, V, N, C, h, w)
            keys = torch.empty(sizes["keys"], dtype=torch.int32, device=dev)
            values = torch.empty(sizes["values"], dtype=torch.int32, device=dev)
            weights = torch.empty(sizes["weights"], dtype=torch.float32, device=dev)
            start = torch.zeros(sizes["start"], dtype=torch.int32, device=dev)
            end = torch.zeros(sizes["end"], dtype=torch.int32, device=dev)
            partial = torch.empty(sizes["partial"], dtype=torch.float32, device=dev)
            k.gather_backward_binned(
                _wp(points), _wp(K), _wp(T_w2c), _wp(grad), view_stride, image_size, _wp(keys), _wp(values),
                _wp(weights, wp.vec4), _wp(start), _wp(end), _wp(partial), _wp(grad_maps.flatten(0, 1)),
            )  # fmt: skip
        else:
            k.gather_backward_scatter(
                _wp(points), _wp(K), _wp(T_w2c), _wp(grad), view_stride, image_size, _wp(grad_maps.flatten(0, 1))
            )
    return grad_maps


def _dense_stride(t: torch.Tensor) -> tuple[int, ...]:
    """t's strides if they are a permutation of a dense layout whose dims 0, 1 merge, else contiguous strides."""
    if t.is_contiguous():
        return t.stride()
    if t.stride(0) != t.shape[1] * t.stride(1):
        return torch.empty(t.shape).stride()
    order = sorted(range(t.dim()), key=lambda i: t.stride(i))
    expect, ok = 1, True
    for i in order:
        if t.stride(i) != expect and t.shape[i] != 1:
            ok = False
            break
        expect *= t.shape[i]
    return t.stride() if ok else torch.empty(t.shape).stride()


def _channel_last(feats: torch.Tensor) -> torch.Tensor:
    """feats (B, N, C, h, w) with channel-last dense memory: itself if it already is, else a permuted copy (the
    maps are small next to the (B, V, N * C) samples)."""
    B, N, C, h, w = feats.shape
    if feats.stride() == (N * h * w * C, h * w * C, 1, w * C, C):
        return feats
    return feats.detach().permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)


class _WarpGather(torch.autograd.Function):
    """gather_features on Warp: forward kernel, backward scatter-add to the feature maps (atomic or binned)."""

    @staticmethod
    def forward(ctx, feats, points, K, T_w2c, image_size, deterministic):
        k = _kernels()
        B, V = points.shape[:2]
        N, C = feats.shape[1], feats.shape[2]
        samples = torch.empty(B, V, N * C, dtype=torch.float32, device=points.device)
        valid = torch.empty(B, V, N, dtype=torch.bool, device=points.device)
        maps = _channel_last(feats) if C % 4 == 0 else feats  # the vectorized kernel's layout (a small copy)
        with _torch_stream(points.device):
            k.gather_forward(
                _wp(points), _wp(K), _wp(T_w2c), _wp(maps.flatten(0, 1)), image_size, _wp(samples), _wp(valid)
            )
        ctx.save_for_backward(points, K, T_w2c)
        ctx.meta = (tuple(feats.shape), _dense_stride(feats), image_size, deterministic)
        ctx.mark_non_differentiable(valid)
        return samples, valid

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_samples, _grad_valid):
        points, K, T_w2c = ctx.saved_tensors
        shape, stride, image_size, deterministic = ctx.meta
        if not ctx.needs_input_grad[0] or grad_samples is None:
            return None, None, None, None, None, None
        grad_feats = _scatter_to_maps(
            points, K, T_w2c, grad_samples, shape[2], image_size, shape, stride, deterministic
        )
        return grad_feats, None, None, None, None, None


def _fused_weights(scorer: CandidateScorer, feats: torch.Tensor):
    """Premultiplied maps G (B, N, h, w, H1) channel-last and the remaining layer parameters of `scorer.mlp`."""
    lin1, lin2, lin3 = scorer.mlp[0], scorer.mlp[2], scorer.mlp[4]
    N, C = scorer.n_views, scorer.feat_dim
    W1 = lin1.weight
    H1 = W1.shape[0]
    G = torch.einsum("onc,bnchw->bnhwo", W1[:, : N * C].reshape(H1, N, C), feats).contiguous()
    return G, (lin1.bias, W1[:, N * C :], lin2.weight, lin2.bias, lin3.weight, lin3.bias)


class _WarpFusedScorer(torch.autograd.Function):
    """Fused candidate scorer on Warp. Inputs: G, b1, Wpe, W2, b2, W3, b3, queries (differentiable), then geometry."""

    @staticmethod
    def forward(ctx, G, b1, Wpe, W2, b2, W3, b3, queries, points, z, valid, K, T_w2c, image_size, z_lo, z_span,
                deterministic):  # fmt: skip
        from bindgen.kernels import fused

        B, V = points.shape[:2]
        NQ = queries.shape[1]
        h, w = G.shape[2], G.shape[3]
        params = [b1, Wpe, W2, b2, W3, b3]
        logits = torch.empty(B, NQ, V, dtype=torch.float32, device=points.device)
        with _torch_stream(points.device):
            fused.fused_forward(
                _wp(points), _wp(z), _wp(valid), _wp(K), _wp(T_w2c), _wp(G.view(-1)), (h, w), image_size, z_lo, z_span,
                _fused_wp_weights(params), _wp(queries), _wp(logits),
            )  # fmt: skip
        ctx.save_for_backward(G, *params, queries, points, z, valid, K, T_w2c)
        ctx.meta = (image_size, z_lo, z_span, deterministic)
        return logits

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_logits):
        from bindgen.kernels import fused

        G, b1, Wpe, W2, b2, W3, b3, queries, points, z, valid, K, T_w2c = ctx.saved_tensors
        image_size, z_lo, z_span, deterministic = ctx.meta
        dev = points.device
        B, V = points.shape[:2]
        N, h, w, H1 = G.shape[1:]
        H2, OUT, PE, NQ = W2.shape[0], W3.shape[0], Wpe.shape[1], queries.shape[1]
        import warp as wp

        wdev = wp.device_from_torch(dev)
        weights = _fused_wp_weights([b1, Wpe, W2, b2, W3, b3])
        grad_logits = grad_logits.contiguous()
        # dL/dG: deterministic -> dL/da1 of the whole batch, binned scatter; else dL/da1 of a few samples at a time
        # (FUSED_DA1_BYTES), shared-memory scatter; maps too large for it -> atomics in the fused kernel.
        shared = not deterministic and _kernels().scatter_plan(wdev, B, V, N, H1, h, w) is not None
        chunk = max(1, min(B, FUSED_DA1_BYTES // (V * H1 * 4))) if shared else B
        zeros = lambda *s: torch.zeros(*s, dtype=torch.float32, device=dev)
        grad_G = zeros(G.shape) if not deterministic else None
        da1_buf = torch.empty(chunk, V, H1, dtype=torch.float32, device=dev) if deterministic or shared else None
        dummy = zeros(1, 1, 1)
        names = ("db1", "dWpe", "dW2", "db2", "dW3", "db3")
        grads, dqs = [0.0] * len(names), []
        for b0 in range(0, B, chunk):
            sl = slice(b0, min(B, b0 + chunk))
            Bc = sl.stop - b0
            n_blocks, n_tiles = fused.backward_sizes(wdev, Bc, V, H1)
            parts = {"dWpe": zeros(n_blocks, H1, PE), "db1": zeros(n_blocks, H1), "dW2": zeros(n_blocks, H2, H1),
                     "db2": zeros(n_blocks, H2), "dW3": zeros(n_blocks, OUT, H2), "db3": zeros(n_blocks, OUT),
                     "dq": torch.empty(n_tiles, NQ, OUT, dtype=torch.float32, device=dev)}  # fmt: skip
            da1 = da1_buf[:Bc] if da1_buf is not None else dummy
            gG = grad_G[sl] if not (deterministic or shared) else dummy
            with _torch_stream(dev):
                fused.fused_backward(
                    _wp(points[sl]), _wp(z[sl]), _wp(valid[sl]), _wp(K[sl]), _wp(T_w2c[sl]), _wp(G[sl].reshape(-1)),
                    (h, w), image_size, z_lo, z_span, weights, _wp(queries[sl]), _wp(grad_logits[sl]),
                    da1_buf is not None, _wp(gG.reshape(-1)), _wp(da1), {k: _wp(v) for k, v in parts.items()},
                )  # fmt: skip
                if shared:  # logical (Bc * N, H1, h, w) view of the channel-last gradient memory
                    cl = grad_G[sl].permute(0, 1, 4, 2, 3).flatten(0, 1)
                    _kernels().gather_backward_scatter(
                        _wp(points[sl]), _wp(K[sl]), _wp(T_w2c[sl]), _wp(da1), 0, image_size, _wp(cl)
                    )
            if deterministic:
                cl = G.permute(0, 1, 4, 2, 3)  # logical (B, N, H1, h, w) view of the channel-last memory
                grad_G = _scatter_to_maps(
                    points, K, T_w2c, da1, 0, image_size, tuple(cl.shape), cl.stride(), True
                ).permute(0, 1, 3, 4, 2)
            dqs.append(parts["dq"].view(Bc, n_tiles // Bc, NQ, OUT).sum(1))
            grads = [g + parts[k].sum(0) for g, k in zip(grads, names, strict=True)]
        dq = torch.cat(dqs) if len(dqs) > 1 else dqs[0]
        return (grad_G, *grads, dq) + (None,) * 9


def _fused_wp_weights(params):
    b1, Wpe, W2, b2, W3, b3 = params
    return {"b1": _wp(b1.detach().reshape(-1, 1).contiguous()), "Wpe": _wp(Wpe.detach().contiguous()),
            "W2": _wp(W2.detach().contiguous()), "b2": _wp(b2.detach().reshape(-1, 1).contiguous()),
            "W3": _wp(W3.detach().contiguous()), "b3": _wp(b3.detach().reshape(-1, 1).contiguous())}  # fmt: skip


# --------------------------------------------------------------------------------------------------------------------
# Candidate scorer
# --------------------------------------------------------------------------------------------------------------------


class CandidateScorer(torch.nn.Module):
    """The per-candidate MLP of BIND and the per-timestep dot-product logits.

    phi(x) = MLP([F_1(u_1(x)) | ... | F_N(u_N(x)) | pe(z)]) in R^out_dim (Linear, GELU, ..., Linear), and
    l[b, t, v] = <q[b, t], phi(x_v)>. The layers are `self.mlp` (an nn.Sequential, like the reference's
    `voxel_mlp`), whatever the backend:

    * "torch": gather with grid_sample, concat, MLP, einsum (the reference implementation).
    * "warp": Warp gather kernel (B, V, N*C), then the same torch MLP.
    * "fused": premultiplied maps G_k = W1_k F_k (torch), then one Warp kernel projects, samples G_k, adds the
      height encoding through W1_pe and runs the rest of the MLP and the dot products; its backward recomputes
      activations. Nothing of size (B, V, N*C) or (B, V, hidden) is kept between forward and backward.

    Args:
        n_views: N.
        feat_dim: C, channels of each view's feature map.
        hidden: Hidden widths of the MLP.
        out_dim: Size of phi (= the query size).
        pe_dim: Height-encoding size.
        z_lo: Height-encoding range bottom [m].
        z_hi: Height-encoding range top [m].
        backend: "torch", "warp" or "fused".
        deterministic: Bit-reproducible backward for the Warp paths (default; also the faster one on an H100).
    """

    def __init__(
        self,
        n_views: int,
        feat_dim: int,
        hidden: Sequence[int] = (64, 64),
        out_dim: int = 32,
        pe_dim: int = 16,
        z_lo: float = 0.0,
        z_hi: float = 0.5,
        backend: str = "torch",
        deterministic: bool = True,
    ):
        super().__init__()
        if backend not in SCORER_BACKENDS:
            raise UnknownChoiceError("CandidateScorer backend", backend, SCORER_BACKENDS)
        if n_views <= 0 or feat_dim <= 0 or out_dim <= 0 or pe_dim <= 0 or pe_dim % 2 or not len(hidden):
            raise ShapeError(
                f"CandidateScorer: need n_views, feat_dim, out_dim > 0, an even pe_dim > 0 and >= 1 hidden layer; "
                f"got n_views={n_views}, feat_dim={feat_dim}, hidden={tuple(hidden)}, out_dim={out_dim}, "
                f"pe_dim={pe_dim}"
            )
        if backend == "fused" and len(hidden) != 2:
            raise ConfigError(f"CandidateScorer backend 'fused' needs exactly 2 hidden layers, got {tuple(hidden)}")
        self.n_views, self.feat_dim, self.out_dim, self.pe_dim = int(n_views), int(feat_dim), int(out_dim), pe_dim
        self.hidden = tuple(int(h) for h in hidden)
        self.z_lo, self.z_hi = float(z_lo), float(z_hi)
        self.backend = backend
        self.deterministic = bool(deterministic)
        layers: list[torch.nn.Module] = []
        widths = [self.n_views * self.feat_dim + pe_dim, *self.hidden]
        for a, b in zip(widths[:-1], widths[1:], strict=True):
            layers += [torch.nn.Linear(a, b), torch.nn.GELU()]
        layers.append(torch.nn.Linear(widths[-1], self.out_dim))
        self.mlp = torch.nn.Sequential(*layers)

    def _check_inputs(self, points, feats, K, T_w2c, dims, points_name="points"):
        dt = _float_dtypes(points) if isinstance(points, torch.Tensor) else None
        dev = points.device if isinstance(points, torch.Tensor) else None
        dims.update(N=self.n_views, C=self.feat_dim)
        _check(points_name, points, ("B", "V", 3), dims, dtype=dt, device=dev)
        _check("feats", feats, ("B", "N", "C", "h", "w"), dims, dtype=dt, device=dev)
        _check_cameras(K, T_w2c, dims, dtypes=dt, device=dev)
        return dt, dev

    def _phi(self, points, z, feats, K, T_w2c, image_size):
        """phi (B, V, out_dim). Geometry and sampling run in the inputs' dtype whatever the autocast state;
        only the MLP follows an enclosing autocast (its output may then be bf16)."""
        backend = "torch" if self.backend == "torch" or points.dtype != torch.float32 else "warp"
        with torch.autocast(points.device.type, enabled=False):
            samples, _ = gather_features(
                points, feats, K, T_w2c, image_size, backend=backend, deterministic=self.deterministic
            )
            x = torch.cat([samples, height_encoding(z, self.z_lo, self.z_hi, self.pe_dim)], dim=-1)
        return self.mlp(x)

    def check_score_inputs(self, points, z, valid, feats, K, T_w2c, image_size, queries) -> tuple[int, int]:
        """Validates `forward`'s arguments (one ShapeError naming the tensor and its expected shape); -> (H, W)."""
        H, W = _check_image_size(image_size)
        dims: dict[str, int] = {}
        dt, dev = self._check_inputs(points, feats, K, T_w2c, dims)
        _check("z", z, ("B", "V"), dims, dtype=dt, device=dev)
        _check("valid", valid, ("B", "V"), dims, dtype=torch.bool, device=dev)
        dims["D_out"] = self.out_dim
        _check("queries", queries, ("B", "T", "D_out"), dims, dtype=dt, device=dev)
        return H, W

    def forward(
        self,
        points: torch.Tensor,
        z: torch.Tensor,
        valid: torch.Tensor,
        feats: torch.Tensor,
        K: torch.Tensor,
        T_w2c: torch.Tensor,
        image_size: tuple[int, int],
        queries: torch.Tensor,
    ) -> torch.Tensor:
        """Scores every candidate for every timestep.

        Args:
            points: Candidates (B, V, 3) [m].
            z: Their heights (B, V) [m] (the height encoding's input).
            valid: (B, V) bool; invalid candidates get INVALID_LOGIT.
            feats: Feature maps (B, N, C, h, w).
            K: Intrinsics (B, N, 3, 3) [px].
            T_w2c: World->camera extrinsics (B, N, 4, 4).
            image_size: (H, W) [px].
            queries: Per-timestep queries (B, T, out_dim).

        Returns:
            logits (B, T, V).
        """
        self.check_score_inputs(points, z, valid, feats, K, T_w2c, image_size, queries)
        if self.backend == "fused" and points.dtype == torch.float32:
            G, params = _fused_weights(self, feats)
            z_span = max(self.z_hi - self.z_lo, 1e-6)
            return _WarpFusedScorer.apply(
                G,
                *params,
                queries,
                points,
                z,
                valid,
                K,
                T_w2c,
                _check_image_size(image_size),
                self.z_lo,
                z_span,
                self.deterministic,
            )
        phi = self._phi(points, z, feats, K, T_w2c, image_size)
        with torch.autocast(points.device.type, enabled=False):
            logits = torch.einsum("btc,bvc->btv", queries, phi.to(queries.dtype))
        return logits.masked_fill(~valid[:, None, :], INVALID_LOGIT)

    def features_at(
        self,
        points_sel: torch.Tensor,
        z_sel: torch.Tensor,
        feats: torch.Tensor,
        K: torch.Tensor,
        T_w2c: torch.Tensor,
        image_size: tuple[int, int],
    ) -> torch.Tensor:
        """phi at a few chosen candidates (e.g. the ground-truth or argmax one per timestep).

        Args:
            points_sel: (B, T, 3) [m].
            z_sel: (B, T) [m].
            feats, K, T_w2c, image_size: As in `forward`.

        Returns:
            phi (B, T, out_dim).
        """
        _check_image_size(image_size)
        dims: dict[str, int] = {}
        dt, dev = self._check_inputs(points_sel, feats, K, T_w2c, dims, points_name="points_sel")
        _check("z_sel", z_sel, ("B", "V"), dims, dtype=dt, device=dev)
        return self._phi(points_sel, z_sel, feats, K, T_w2c, image_size)
