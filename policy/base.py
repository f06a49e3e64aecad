"""What the three policies share: batch checks, the backbone, the processor and the action queue.

Interface of every policy (LeRobot-ACT-like):

* `forward(batch) -> (loss, logs)`: training loss (scalar tensor) and a dict of detached scalar
  tensors (never synced to the host here; the trainer decides when to `.item()`).
* `predict_action_chunk(obs) -> {"pos": (B, T, 3), "rot6d": (B, T, 6), "gripper": (B, T), ...}`
  under `torch.no_grad()`; `obs` is a batch without "action" / "action_is_pad".
* `select_action(obs) -> {"pos": (B, 3), "rot6d": (B, 6), "gripper": (B,)}`: one step at a time
  from a queue refilled with a new chunk when empty; `reset()` empties it (call it at every new
  episode).

Batch format (see `check_batch`): images uint8 (B, N, H, W, 3), intrinsics (B, N, 3, 3) [px],
extrinsics (B, N, 4, 4) world -> camera (OpenCV), state (B, 10), action (B, T, 10),
action_is_pad bool (B, T).
"""

from __future__ import annotations

from collections import deque

import torch
import torch.nn as nn

from bindgen.errors import ShapeError
from policy.backbone import make_backbone
from policy.config import PolicyConfig
from policy.processing import Processor, mat_to_rot6d, rot6d_to_mat

OBS_KEYS = ("images", "intrinsics", "extrinsics", "state")
TRAIN_KEYS = ("action", "action_is_pad")


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, dropout: float = 0.0,
        zero_last: bool = False) -> nn.Sequential:
    """Linear-GELU stack; `zero_last` starts the output at zero (a residual-friendly init)."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.GELU()]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        d = h
    last = nn.Linear(d, out_dim)
    if zero_last:
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of `x` (B, T) over the True entries of `mask` (B, T); 0 when there are none (no host sync)."""
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def orthonormal_rot6d(r: torch.Tensor) -> torch.Tensor:
    """Projects raw 6-D outputs onto valid 6-D rotations (Gram-Schmidt)."""
    return mat_to_rot6d(rot6d_to_mat(r))


class Policy(nn.Module):
    """Base of BIND, ACT and Motion Tracks: config, processor (normalization) and shared backbone."""

    name = "base"
    uses_maps = True
    """Whether the head reads the backbone's feature maps / global token (unused outputs are not built)."""
    uses_token = True

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = config
        self.processor = Processor(dim=config.state_dim, mode=config.normalization)
        self.backbone = make_backbone(config.backbone, config.n_views, config.image_size, maps=self.uses_maps,
                                      token=self.uses_token)
        self._queue: deque[dict[str, torch.Tensor]] = deque()

    # ---------------------------------------------------------------------------------------
    # Batch handling
    # ---------------------------------------------------------------------------------------

    def check_batch(self, batch: dict[str, torch.Tensor], train: bool) -> None:
        """Raises ShapeError naming the first key with a wrong shape/dtype (shape checks only: no sync)."""
        cfg = self.config
        keys = OBS_KEYS + (TRAIN_KEYS if train else ())
        missing = [k for k in keys if k not in batch]
        if missing:
            raise ShapeError(f"batch lacks {missing}; a {'training batch' if train else 'observation'} has {keys}")
        im = batch["images"]
        B, N = im.shape[0], cfg.n_views
        H, W = cfg.image_size
        T = cfg.chunk
        want = {
            "images": (B, N, H, W, 3),
            "intrinsics": (B, N, 3, 3),
            "extrinsics": (B, N, 4, 4),
            "state": (B, cfg.state_dim),
            "action": (B, T, 10),
            "action_is_pad": (B, T),
        }
        for k in keys:
            if tuple(batch[k].shape) != want[k]:
                raise ShapeError(f"batch[{k!r}] has shape {tuple(batch[k].shape)}, expected {want[k]} "
                                 f"(B={B}, N={N} views {cfg.views}, H x W = {H} x {W}, T = {T})")
        if im.dtype != torch.uint8:
            raise ShapeError(f"batch['images'] must be uint8, got {im.dtype}")
        if train and batch["action_is_pad"].dtype != torch.bool:
            raise ShapeError(f"batch['action_is_pad'] must be bool, got {batch['action_is_pad'].dtype}")

    def encode(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalized images -> backbone -> (feats (B, N, C, h, w), token (B, D))."""
        return self.backbone(self.processor.images(batch["images"], self.config.image_size))

    @staticmethod
    def cameras(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        return batch["intrinsics"].float(), batch["extrinsics"].float()

    # ---------------------------------------------------------------------------------------
    # Acting
    # ---------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forgets the queued actions of the current chunk (call at the start of every episode)."""
        self._queue.clear()

    def predict_action_chunk(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    @torch.no_grad()
    def select_action(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The next action of the current chunk, predicting a new chunk when the queue is empty."""
        if not self._queue:
            out = self.predict_action_chunk(obs)
            for t in range(self.config.chunk):
                self._queue.append({k: out[k][:, t] for k in ("pos", "rot6d", "gripper")})
        return self._queue.popleft()
