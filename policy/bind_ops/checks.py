"""Input validation of the BIND ops: one `ShapeError` naming the tensor and its expected shape; backend choice."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from bindgen.errors import ShapeError, UnknownChoiceError
from policy.bind_ops.constants import GATHER_BACKENDS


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
        raise UnknownChoiceError("backend (policy.bind_ops.kernels is not importable)", backend, ["auto", "torch"])
    return backend


def _warp_available() -> bool:
    try:
        import policy.bind_ops.kernels  # noqa: F401
    except ImportError:
        return False
    return True
