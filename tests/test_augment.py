"""Training-time augmentation (policy.train.augment): shifts keep the projection consistent, draws are a function
of (seed, step), color jitter stays in range, bad words are refused (a run training with it: tests/test_train.py)."""

from __future__ import annotations

import pytest
import torch

from bindgen.errors import ConfigError
from policy.train import TrainConfig, config_from_words
from policy.train.augment import Augment, color_jitter, parse_augment, shift

B, N, H, W = 3, 2, 24, 32


def _batch(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[30.0, 0.0, W / 2], [0.0, 30.0, H / 2], [0.0, 0.0, 1.0]]).expand(B, N, 3, 3).clone()
    return {"images": torch.randint(0, 256, (B, N, H, W, 3), generator=g, dtype=torch.uint8), "intrinsics": K,
            "extrinsics": torch.eye(4).expand(B, N, 4, 4), "state": torch.zeros(B, 10)}


def test_a_shifted_image_keeps_a_point_on_its_projection():
    """One bright pixel at a 3-D point's projection: after the shift it sits where the moved intrinsics project the
    point (every sample and view its own shift)."""
    K = _batch()["intrinsics"]
    X = torch.tensor([0.1, -0.1, 1.0])  # camera frame [m]; projects onto pixel (19, 9) exactly
    uv = (K @ X)[..., :2] / X[2]  # (B, N, 2)
    images = torch.zeros(B, N, H, W, 3, dtype=torch.uint8)
    u0, v0 = int(uv[0, 0, 0].round()), int(uv[0, 0, 1].round())
    images[:, :, v0, u0] = 255
    moved, K2 = shift(images, K, 4, torch.Generator().manual_seed(3))
    uv2 = (K2 @ X)[..., :2] / X[2]
    assert not torch.equal(K2, K) and torch.equal(K2[..., :2, :2], K[..., :2, :2])
    for b in range(B):
        for n in range(N):
            hot = (moved[b, n, ..., 0] == 255).nonzero()
            assert hot.shape[0] == 1, (b, n)
            v, u = hot[0].tolist()
            assert (u, v) == (int(uv2[b, n, 0].round()), int(uv2[b, n, 1].round())), (b, n)
            assert max(abs(u - u0), abs(v - v0)) <= 4


def test_shift_repeats_the_edges_into_the_border():
    images = torch.arange(W, dtype=torch.uint8).expand(1, 1, H, W)[..., None].expand(1, 1, H, W, 3).contiguous()
    K = torch.eye(3).expand(1, 1, 3, 3)
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        moved, K2 = shift(images, K, 5, g)
        dx = int(K2[0, 0, 0, 2])
        row = moved[0, 0, 0, :, 0].long()
        assert torch.equal(row, (torch.arange(W) - dx).clamp(0, W - 1))


def test_draws_are_a_function_of_seed_and_step():
    aug = Augment(("shift", "color"), 4, 0.3, seed=7)
    a, b, c = aug(_batch(), 5), aug(_batch(), 5), aug(_batch(), 6)
    assert torch.equal(a["images"], b["images"]) and torch.equal(a["intrinsics"], b["intrinsics"])
    assert not torch.equal(a["images"], c["images"])
    d = Augment(("shift", "color"), 4, 0.3, seed=8)(_batch(), 5)
    assert not torch.equal(a["images"], d["images"])
    assert torch.equal(a["extrinsics"], _batch()["extrinsics"])


def test_color_jitter_changes_values_not_geometry():
    batch = _batch()
    out = Augment(("color",), 4, 0.4, seed=0)(batch, 0)
    assert torch.equal(out["intrinsics"], batch["intrinsics"])
    assert out["images"].dtype == torch.uint8 and out["images"].shape == batch["images"].shape
    assert not torch.equal(out["images"], batch["images"])
    # a mid-gray image under brightness alone stays gray and within the factor's range
    gray = torch.full((1, 1, 4, 4, 3), 100, dtype=torch.uint8)
    j = color_jitter(gray, 0.2, torch.Generator().manual_seed(1)).float()
    assert (j == j[0, 0, 0, 0, 0]).all() and 80 - 1 <= j[0, 0, 0, 0, 0] <= 120 + 1


def test_bad_words_are_refused_with_the_valid_choices():
    assert parse_augment("off") == () and parse_augment("color,shift") == ("shift", "color")
    with pytest.raises(ConfigError, match=r"augment='blur': unknown 'blur'; valid: off, or a comma list of shift, "
                                          r"color"):
        config_from_words(["policy=act", "augment=blur"])
    with pytest.raises(ConfigError, match="a repeated entry"):
        parse_augment("shift,shift")
    with pytest.raises(ConfigError, match="aug_color"):
        TrainConfig(policy="act", augment="color", aug_color=1.5)
    with pytest.raises(ConfigError, match="aug_shift_px"):
        TrainConfig(policy="act", augment="shift", aug_shift_px=0)
    assert config_from_words(["policy=bind", "augment=shift,color", "aug_shift_px=3"]).aug_shift_px == 3

