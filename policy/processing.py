"""Processing outside the models: image and state/action normalization, rotation and gripper bins.

* `Processor` (an `nn.Module`, so its dataset stats are buffers saved in the policy's `state_dict`
  and restored by `load_state_dict`): uint8 images -> normalized float, state/action
  normalization by mean/std or min/max, and the inverse for predicted actions.
* `compute_stats`: dataset stats of the state/action arrays in the format `Processor` expects.
* `RotationBins` / `GripperBins`: categorical encodings used by BIND's rotation/gripper head.
* Batched torch rotation helpers consistent with `bindgen.rotation` (6-D = first two matrix columns).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Mapping

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from bindgen.errors import ConfigError, ShapeError, UnknownChoiceError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
STAT_KEYS = ("state", "action")
STAT_FIELDS = ("mean", "std", "min", "max")

# --------------------------------------------------------------------------------------------
# Rotations (torch, batched)
# --------------------------------------------------------------------------------------------


def fp32(fn):
    """Runs `fn` in float32 with autocast off (geometry must not drop to bf16 under the trainer's autocast).

    Floating tensor arguments are cast to float32 (float64 is kept); the device of the first tensor
    argument picks the autocast context to disable.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        dev = next((a.device.type for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor)), "cpu")

        def cast(a):
            return a.float() if isinstance(a, torch.Tensor) and a.dtype in (torch.float16, torch.bfloat16) else a

        with torch.autocast(dev, enabled=False):
            return fn(*[cast(a) for a in args], **{k: cast(v) for k, v in kwargs.items()})

    return wrapper


def rot6d_to_mat(r: torch.Tensor) -> torch.Tensor:
    """6-D rotations S + (6,) -> rotation matrices S + (3, 3) by Gram-Schmidt (as bindgen.rotation)."""
    a, b = r[..., :3], r[..., 3:]
    x = F.normalize(a, dim=-1, eps=1e-8)
    b = b - (x * b).sum(-1, keepdim=True) * x
    y = F.normalize(b, dim=-1, eps=1e-8)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], -1)


def mat_to_rot6d(m: torch.Tensor) -> torch.Tensor:
    """Rotation matrices S + (3, 3) -> 6-D rotations S + (6,)."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], -1)


def euler_zyx_to_mat(angles: torch.Tensor) -> torch.Tensor:
    """(roll, pitch, yaw) S + (3,) [rad] -> Rz(yaw) Ry(pitch) Rx(roll), S + (3, 3)."""
    r, p, y = angles.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    row0 = torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = torch.stack([-sp, cp * sr, cp * cr], -1)
    return torch.stack([row0, row1, row2], -2)


def mat_to_euler_zyx(m: torch.Tensor) -> torch.Tensor:
    """Inverse of `euler_zyx_to_mat`: S + (3, 3) -> (roll, pitch, yaw) S + (3,) [rad], pitch in [-pi/2, pi/2]."""
    yaw = torch.atan2(m[..., 1, 0], m[..., 0, 0])
    pitch = torch.asin((-m[..., 2, 0]).clamp(-1.0, 1.0))
    roll = torch.atan2(m[..., 2, 1], m[..., 2, 2])
    return torch.stack([roll, pitch, yaw], -1)


def rotation_angle(m_a: torch.Tensor, m_b: torch.Tensor) -> torch.Tensor:
    """Angle [rad] of the relative rotation between two stacks of rotation matrices."""
    cos = ((m_a * m_b).sum((-2, -1)) - 1.0) / 2.0
    return torch.arccos(cos.clamp(-1.0, 1.0))


# --------------------------------------------------------------------------------------------
# Bins
# --------------------------------------------------------------------------------------------


def _centers(lo: float, hi: float, n: int) -> tuple[torch.Tensor, bool]:
    """Bin centers of [lo, hi] and whether the range wraps (a full turn in degrees)."""
    wrap = abs((hi - lo) - 360.0) < 1e-9
    if n == 1:
        c = torch.tensor([0.5 * (lo + hi)], dtype=torch.float64)
    elif wrap:
        c = lo + torch.arange(n, dtype=torch.float64) * (360.0 / n)
    else:
        c = torch.linspace(lo, hi, n, dtype=torch.float64)
    return c, wrap


class RotationBins(nn.Module):
    """Rotation <-> per-axis Euler bins relative to a reference orientation.

    R = Rz(yaw) Ry(pitch) Rx(roll) R_ref, axes in the world frame. Each axis has its own bin
    centers (see `BindConfig.rot_bins` / `rot_range_deg`); encoding picks the nearest center
    (angles beyond a non-wrapping range land in its end bin), decoding returns the centers.
    Axes with a single bin are fixed and carry no logits.
    """

    def __init__(self, bins: tuple[int, int, int], range_deg, reference_rot6d):
        super().__init__()
        self.bins = tuple(int(b) for b in bins)
        self.wrap = []
        for axis, (n, (lo, hi)) in enumerate(zip(self.bins, range_deg, strict=True)):
            c, wrap = _centers(float(lo), float(hi), n)
            self.register_buffer(f"centers{axis}", torch.deg2rad(c).float(), persistent=False)
            self.wrap.append(wrap)
        ref = rot6d_to_mat(torch.tensor(reference_rot6d, dtype=torch.float64)).float()
        self.register_buffer("reference", ref, persistent=False)
        self.active = tuple(i for i, n in enumerate(self.bins) if n > 1)

    @property
    def n_logits(self) -> int:
        """Logits per timestep (sum of the bin counts of the non-fixed axes)."""
        return sum(self.bins[i] for i in self.active)

    def centers(self, axis: int) -> torch.Tensor:
        return getattr(self, f"centers{axis}")

    @fp32
    def encode(self, rot6d: torch.Tensor) -> torch.Tensor:
        """6-D rotations S + (6,) -> bin indices S + (3,) int64 (one per axis; 0 for fixed axes)."""
        rel = rot6d_to_mat(rot6d.float()) @ self.reference.transpose(0, 1)
        ang = mat_to_euler_zyx(rel)
        out = []
        for axis in range(3):
            d = ang[..., axis, None] - self.centers(axis)
            if self.wrap[axis]:
                d = torch.remainder(d + math.pi, 2 * math.pi) - math.pi
            out.append(d.abs().argmin(-1))
        return torch.stack(out, -1)

    @fp32
    def decode(self, idx: torch.Tensor) -> torch.Tensor:
        """Bin indices S + (3,) -> 6-D rotations S + (6,)."""
        ang = torch.stack([self.centers(a)[idx[..., a]] for a in range(3)], -1)
        return mat_to_rot6d(euler_zyx_to_mat(ang) @ self.reference)

    def split_logits(self, logits: torch.Tensor) -> list[tuple[int, torch.Tensor]]:
        """S + (n_logits,) -> [(axis, S + (bins[axis],)), ...] for the non-fixed axes."""
        out, start = [], 0
        for a in self.active:
            out.append((a, logits[..., start:start + self.bins[a]]))
            start += self.bins[a]
        return out

    def argmax(self, logits: torch.Tensor) -> torch.Tensor:
        """S + (n_logits,) -> bin indices S + (3,)."""
        idx = torch.zeros(logits.shape[:-1] + (3,), dtype=torch.long, device=logits.device)
        for a, lg in self.split_logits(logits):
            idx[..., a] = lg.argmax(-1)
        return idx


class GripperBins(nn.Module):
    """Gripper command <-> bins evenly spaced over [lo, hi] (both ends included)."""

    def __init__(self, n_bins: int, values: tuple[float, float]):
        super().__init__()
        self.register_buffer("values", torch.linspace(float(values[0]), float(values[1]), n_bins), persistent=False)

    def encode(self, g: torch.Tensor) -> torch.Tensor:
        return (g[..., None].float() - self.values).abs().argmin(-1)

    def decode(self, idx: torch.Tensor) -> torch.Tensor:
        return self.values[idx]


# --------------------------------------------------------------------------------------------
# Normalization
# --------------------------------------------------------------------------------------------


def compute_stats(state: torch.Tensor | np.ndarray, action: torch.Tensor | np.ndarray,
                  action_is_pad: torch.Tensor | np.ndarray | None = None) -> dict[str, dict[str, np.ndarray]]:
    """Dataset stats for `Processor.set_stats`.

    Args:
        state: (..., 10) states of the dataset (any leading shape).
        action: (..., 10) actions.
        action_is_pad: Optional bool mask of action's leading shape; padded actions are ignored.

    Returns:
        {"state": {"mean", "std", "min", "max"}, "action": {...}}, float32 arrays of shape (10,).
    """
    out = {}
    for key, x, pad in (("state", state, None), ("action", action, action_is_pad)):
        x = torch.as_tensor(x, dtype=torch.float64).detach().cpu()
        if pad is not None:
            x = x[~torch.as_tensor(pad, dtype=torch.bool).cpu()]
        x = x.reshape(-1, x.shape[-1])
        if x.shape[0] == 0:
            raise ShapeError(f"compute_stats: no {key} rows to compute stats from")
        out[key] = {"mean": x.mean(0), "std": x.std(0, unbiased=False), "min": x.amin(0), "max": x.amax(0)}
        out[key] = {k: v.numpy().astype(np.float32) for k, v in out[key].items()}
    return out


class Processor(nn.Module):
    """Image normalization and state/action (un)normalization from dataset stats.

    The stats live in buffers (part of the owning policy's `state_dict`); `has_stats` says whether
    they were set (by `set_stats` or by loading a checkpoint that had them).

    Args:
        dim: Size of state and action vectors.
        mode: "mean_std" (x - mean) / std or "min_max" to [-1, 1].
        eps: Floor of std / half-range (dims that are constant in the data, e.g. parts of rot6d for a
            top-down grasp, would otherwise blow up).
        image_mean, image_std: Per-channel image normalization after scaling to [0, 1].
    """

    def __init__(self, dim: int = 10, mode: str = "mean_std", eps: float = 1e-3,
                 image_mean: Iterable[float] = IMAGENET_MEAN, image_std: Iterable[float] = IMAGENET_STD):
        super().__init__()
        if mode not in ("mean_std", "min_max"):
            raise UnknownChoiceError("normalization", mode, ("mean_std", "min_max"))
        self.dim, self.mode, self.eps = dim, mode, eps
        self.register_buffer("image_mean", torch.tensor(list(image_mean), dtype=torch.float32).view(3, 1, 1),
                             persistent=False)
        self.register_buffer("image_std", torch.tensor(list(image_std), dtype=torch.float32).view(3, 1, 1),
                             persistent=False)
        for key in STAT_KEYS:
            for f in STAT_FIELDS:
                self.register_buffer(f"{key}_{f}", torch.full((dim,), float("nan")))
        self.register_buffer("stats_set", torch.zeros((), dtype=torch.bool))
        self._has_stats = False

    @property
    def has_stats(self) -> bool:
        return self._has_stats

    def set_stats(self, stats: Mapping[str, Mapping[str, object]]) -> None:
        """Sets the dataset stats ({"state"|"action": {"mean", "std", "min", "max"}}, see `compute_stats`)."""
        for key in STAT_KEYS:
            if key not in stats:
                raise ConfigError(f"dataset stats lack {key!r}; expected keys {STAT_KEYS} with fields {STAT_FIELDS}")
            for f in STAT_FIELDS:
                if f not in stats[key]:
                    raise ConfigError(f"dataset stats[{key!r}] lacks {f!r}; expected fields {STAT_FIELDS}")
                v = torch.as_tensor(np.asarray(stats[key][f]), dtype=torch.float32).reshape(-1)
                if v.shape != (self.dim,) or not torch.isfinite(v).all():
                    raise ShapeError(f"dataset stats[{key!r}][{f!r}] must be {self.dim} finite numbers, got {v}")
                getattr(self, f"{key}_{f}").copy_(v)
        self.stats_set.fill_(True)
        self._has_stats = True

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        flag = state_dict.get(prefix + "stats_set")
        self._has_stats = bool(flag) if flag is not None else self._has_stats

    def _require(self) -> None:
        if not self._has_stats:
            raise ConfigError("this policy needs dataset stats for normalization and none were set: pass stats= to "
                              "make_policy or call policy.processor.set_stats(compute_stats(...))")

    def images(self, images: torch.Tensor, image_size: tuple[int, int] | None = None) -> torch.Tensor:
        """uint8 (B, N, H, W, 3) -> normalized float (B, N, 3, H, W)."""
        if images.dim() != 5 or images.shape[-1] != 3:
            raise ShapeError(f"images must be uint8 (B, N, H, W, 3), got {tuple(images.shape)} {images.dtype}")
        if image_size is not None and tuple(images.shape[2:4]) != tuple(image_size):
            raise ShapeError(f"images are {tuple(images.shape[2:4])} but the policy is configured for (H, W) = "
                             f"{tuple(image_size)}")
        x = images.permute(0, 1, 4, 2, 3).float()
        if images.dtype == torch.uint8:
            x = x / 255.0
        return (x - self.image_mean) / self.image_std

    def _scale(self, key: str) -> tuple[torch.Tensor, torch.Tensor]:
        self._require()
        if self.mode == "mean_std":
            return getattr(self, f"{key}_mean"), getattr(self, f"{key}_std").clamp_min(self.eps)
        lo, hi = getattr(self, f"{key}_min"), getattr(self, f"{key}_max")
        return 0.5 * (lo + hi), (0.5 * (hi - lo)).clamp_min(self.eps)

    def normalize(self, key: str, x: torch.Tensor, dims: slice = slice(None)) -> torch.Tensor:
        """Normalizes the last axis of `x` (dims `dims` of the `key` vector, "state" or "action")."""
        center, scale = self._scale(key)
        return (x - center[dims]) / scale[dims]

    def unnormalize(self, key: str, x: torch.Tensor, dims: slice = slice(None)) -> torch.Tensor:
        center, scale = self._scale(key)
        return x * scale[dims] + center[dims]
