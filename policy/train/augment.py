"""Training-time image augmentation (`augment=`): random shifts with the intrinsics moved to match, and color
jitter. Applied to each batch in the training loop, before the (possibly compiled) model; evaluations never see it.

* `shift`: every view of every sample is translated by an integer (dx, dy) drawn uniformly from
  [-shift_px, shift_px] (DrQ's random shift: the edge pixels repeat into the uncovered border), and its
  intrinsics' principal point moves by the same (cx + dx, cy + dy), so a 3-D point projects onto the pixel its
  content moved to: BIND's candidate volume and TCP query, and Motion Tracks' image targets, stay consistent with
  the shifted image. Camera poses are untouched.
* `color`: per view and sample, brightness, contrast (about the image mean) and saturation (about the luma), each
  scaled by a factor drawn from [1 - color, 1 + color]; the result is clamped and rounded back to uint8.

Draws come from a generator seeded by (seed, rank, step), so a resumed run augments its later steps as an
uninterrupted one does.
"""

from __future__ import annotations

import torch

from bindgen.errors import ConfigError

AUGMENTS = ("shift", "color")
LUMA = (0.299, 0.587, 0.114)


def parse_augment(spec: str) -> tuple[str, ...]:
    """`augment=` words -> the augmentations, in AUGMENTS order: "off" -> (); "shift,color" -> both."""
    if not isinstance(spec, str) or not spec:
        raise ConfigError(f"augment={spec!r} is invalid: expected off or a comma list of {', '.join(AUGMENTS)}")
    if spec == "off":
        return ()
    kinds = spec.split(",")
    bad = [k for k in kinds if k not in AUGMENTS]
    if bad or len(set(kinds)) != len(kinds):
        what = f"unknown {', '.join(map(repr, bad))}" if bad else "a repeated entry"
        raise ConfigError(f"augment={spec!r}: {what}; valid: off, or a comma list of {', '.join(AUGMENTS)}")
    return tuple(k for k in AUGMENTS if k in kinds)


class Augment:
    """Augments a training batch (see the module docstring).

    Args:
        kinds: From `parse_augment` (non-empty).
        shift_px: Largest translation [px of the batch's images], for "shift".
        color: Largest relative change of brightness, contrast and saturation, in (0, 1), for "color".
        seed: The run's seed (with the rank folded in by the caller).
    """

    def __init__(self, kinds: tuple[str, ...], shift_px: int, color: float, seed: int):
        self.kinds, self.shift_px, self.color, self.seed = kinds, int(shift_px), float(color), int(seed)

    def __call__(self, batch: dict, step: int) -> dict:
        """A new batch dict with "images" (B, N, H, W, 3) uint8 and, for shifts, "intrinsics" (B, N, 3, 3) replaced."""
        images = batch["images"]
        gen = torch.Generator(device=images.device)
        gen.manual_seed(self.seed * 1_000_003 + int(step))
        out = dict(batch)
        if "shift" in self.kinds:
            out["images"], out["intrinsics"] = shift(images, batch["intrinsics"], self.shift_px, gen)
        if "color" in self.kinds:
            out["images"] = color_jitter(out["images"], self.color, gen)
        return out


def shift(images: torch.Tensor, K: torch.Tensor, shift_px: int, gen: torch.Generator):
    """Random integer translations of (B, N, H, W, 3) images, edges repeated, with (B, N, 3, 3) intrinsics [px] moved
    to match: output pixel (u, v) is input pixel (u - dx, v - dy), clamped into the image; cx += dx, cy += dy."""
    B, N, H, W, C = images.shape
    dev = images.device
    d = torch.randint(-shift_px, shift_px + 1, (2, B * N), device=dev, generator=gen)
    dx, dy = d[0], d[1]
    rows = (torch.arange(H, device=dev)[None] - dy[:, None]).clamp(0, H - 1)  # (BN, H)
    cols = (torch.arange(W, device=dev)[None] - dx[:, None]).clamp(0, W - 1)  # (BN, W)
    flat = images.reshape(B * N, H, W, C)
    idx = torch.arange(B * N, device=dev)[:, None, None]
    moved = flat[idx, rows[:, :, None], cols[:, None, :]].reshape(B, N, H, W, C)
    K2 = K.clone()
    K2[..., 0, 2] += dx.reshape(B, N).to(K.dtype)
    K2[..., 1, 2] += dy.reshape(B, N).to(K.dtype)
    return moved, K2


def color_jitter(images: torch.Tensor, strength: float, gen: torch.Generator) -> torch.Tensor:
    """Brightness, contrast and saturation of each (B, N) image scaled by factors in [1 - s, 1 + s]; uint8 out."""
    B, N = images.shape[:2]
    f = 1 + strength * (2 * torch.rand((3, B, N, 1, 1, 1), device=images.device, generator=gen) - 1)
    x = images.float() / 255 * f[0]
    mean = x.mean(dim=(2, 3, 4), keepdim=True)
    x = (x - mean) * f[1] + mean
    gray = (x * x.new_tensor(LUMA)).sum(-1, keepdim=True)
    x = (x - gray) * f[2] + gray
    return (x.clamp(0, 1) * 255).round().to(torch.uint8)
