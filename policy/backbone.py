"""Image encoders: per-view pixel-aligned feature maps (B, N, C, h, w) and a global token (B, D).

Both encoders share weights across views and add a learned per-view embedding, and train end to end.
Feature maps follow `bindgen.camera`: map pixel (i, j) covers image pixels [i s, (i + 1) s) x
[j s, (j + 1) s) for stride s, so sampling a map at `u * w / W` (grid_sample, align_corners=False)
reads the feature of image pixel u. The CNN keeps this exact: its stride-2 convolutions have kernel
4 and padding 1 (output pixel i is centered on input pixels 2i, 2i + 1) and upsampling is bilinear
with align_corners=False.

* `CNNBackbone` ("cnn", default): a small CNN trained from scratch, residual stages at strides 2, 4,
  8, ... and a light FPN (top-down bilinear upsampling + lateral 1x1 convs) down to the output stride.
* `ViTBackbone` ("vit"): a timm ViT (DINOv2/DINOv3 ...) whose patch tokens are projected to C channels
  and upsampled to the output stride; the global token is the class token. timm is imported lazily.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from bindgen.errors import ConfigError, ShapeError, UnknownChoiceError
from policy.config import BackboneConfig


class Backbone(nn.Module):
    """Interface: `forward(images (B, N, 3, H, W) normalized float) -> (feats (B, N, C, h, w), token (B, D))`.

    A policy that needs only one of the outputs builds the backbone with `maps=False` or `token=False`;
    that output is then None and its layers are not built (so every parameter gets a gradient, as DDP
    without `find_unused_parameters` requires).

    Attributes:
        feature_dim: C.
        token_dim: D.
        stride: H / h.
    """

    feature_dim: int
    token_dim: int
    stride: int

    def _check(self, images: torch.Tensor) -> None:
        if images.dim() != 5 or images.shape[1] != self.n_views or images.shape[2] != 3:
            raise ShapeError(f"backbone expects images (B, {self.n_views}, 3, H, W), got {tuple(images.shape)}")
        if images.shape[3] % self.stride or images.shape[4] % self.stride:
            raise ShapeError(f"image size {tuple(images.shape[3:])} is not a multiple of the stride {self.stride}")


class _ResBlock(nn.Module):
    def __init__(self, c: int, groups: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(c, c, 3, padding=1, bias=False), nn.GroupNorm(groups, c), nn.GELU(),
            nn.Conv2d(c, c, 3, padding=1, bias=False), nn.GroupNorm(groups, c),
        )
        self.act = nn.GELU()

    def forward(self, x):
        return self.act(x + self.body(x))


def _down(cin: int, cout: int, groups: int) -> nn.Module:
    # Kernel 4, stride 2, padding 1: output pixel i is centered between input pixels 2i and 2i + 1.
    return nn.Sequential(nn.Conv2d(cin, cout, 4, stride=2, padding=1, bias=False), nn.GroupNorm(groups, cout),
                         nn.GELU())


class CNNBackbone(Backbone):
    """Small CNN from scratch with an FPN to the output stride, shared across views.

    Args:
        config: Backbone config (widths per stride-2 stage, feature_dim, stride, token_dim).
        n_views: Number N of views.
        maps: Build the FPN and return feature maps.
        token: Build the token MLP and return the global token.
    """

    def __init__(self, config: BackboneConfig, n_views: int, maps: bool = True, token: bool = True):
        super().__init__()
        g, widths = config.norm_groups, config.widths
        self.n_views, self.stride = n_views, config.stride
        self.feature_dim, self.token_dim = config.feature_dim, config.token_dim
        self.stem = _down(3, widths[0], g)
        self.view_embed = nn.Parameter(torch.zeros(n_views, widths[0]))
        stages, cin = [], widths[0]
        for k, w in enumerate(widths):
            stages.append(nn.Sequential(nn.Identity() if k == 0 else _down(cin, w, g), _ResBlock(w, g)))
            cin = w
        self.stages = nn.ModuleList(stages)
        # FPN over the stages at stride >= output stride.
        self.first = config.stride.bit_length() - 2  # stage index of the output stride (stride 2 ** (k + 1))
        C = config.feature_dim
        self.lateral = self.out = self.token = None
        if maps:
            self.lateral = nn.ModuleList(nn.Conv2d(widths[k], C, 1) for k in range(self.first, len(widths)))
            self.out = nn.Sequential(nn.Conv2d(C, C, 3, padding=1, bias=False), nn.GroupNorm(g, C), nn.GELU(),
                                     nn.Conv2d(C, C, 3, padding=1))
        if token:
            self.token = nn.Sequential(nn.Linear(n_views * widths[-1], config.token_dim), nn.GELU(),
                                       nn.Linear(config.token_dim, config.token_dim))

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._check(images)
        B, N = images.shape[:2]
        x = self.stem(images.flatten(0, 1))  # (B N, w0, H/2, W/2)
        x = x + self.view_embed.repeat(B, 1)[:, :, None, None]
        levels = []
        for stage in self.stages:
            x = stage(x)
            levels.append(x)
        feats = token = None
        if self.out is not None:
            y = self.lateral[-1](levels[-1])
            for k in range(len(levels) - 2, self.first - 1, -1):
                y = F.interpolate(y, size=levels[k].shape[-2:], mode="bilinear", align_corners=False)
                y = y + self.lateral[k - self.first](levels[k])
            feats = self.out(y).unflatten(0, (B, N))
        if self.token is not None:
            token = self.token(levels[-1].mean((-2, -1)).reshape(B, N * levels[-1].shape[1]))
        return feats, token


def _import_timm():
    try:
        import timm
    except ImportError as e:
        raise ConfigError("backbone 'vit' needs the timm package, which is not installed: `pip install timm` "
                          "(or use backbone name 'cnn')") from e
    return timm


class ViTBackbone(Backbone):
    """A timm ViT (DINOv2/DINOv3, ...) turned into pixel-aligned maps plus a class-token global token.

    Images are resized to `input_size` (a multiple of the patch size; resizing keeps the image area,
    so patch-token maps stay aligned), the patch tokens (h', w') are projected to C channels,
    bilinearly upsampled to (H / stride, W / stride) and refined by a 3x3 conv.

    Args:
        config: Backbone config (vit_model, pretrained / pretrained_path, vit_input_size ...).
        n_views: Number N of views.
        image_size: (H, W) [px] of the policy's images.
        model: An already built timm-like model (`forward_features`, `num_prefix_tokens`, `embed_dim`,
            `patch_embed.patch_size`); None builds `config.vit_model` with timm.
        maps: Build the map head and return feature maps.
        token: Build the token MLP and return the global token.
    """

    def __init__(self, config: BackboneConfig, n_views: int, image_size: tuple[int, int],
                 model: nn.Module | None = None, maps: bool = True, token: bool = True):
        super().__init__()
        self.n_views, self.stride = n_views, config.stride
        self.feature_dim, self.token_dim = config.feature_dim, config.token_dim
        H, W = image_size
        if model is None:
            model = self._build(config)
        patch = model.patch_embed.patch_size
        patch = patch[0] if isinstance(patch, (tuple, list)) else int(patch)
        size = config.vit_input_size or max(patch, round(H / patch) * patch)
        if size % patch:
            raise ConfigError(f"BackboneConfig.vit_input_size = {size} is invalid: must be a multiple of the "
                              f"patch size {patch} of {config.vit_model}")
        self.vit, self.patch, self.input_size = model, patch, size
        self.n_prefix = int(getattr(model, "num_prefix_tokens", 1))
        E, C = int(model.embed_dim), config.feature_dim
        self.view_embed = nn.Parameter(torch.zeros(n_views, E))
        self.proj = self.refine = self.token = None
        if maps:
            self.proj = nn.Conv2d(E, C, 1)
            self.refine = nn.Sequential(nn.Conv2d(C, C, 3, padding=1), nn.GELU(), nn.Conv2d(C, C, 3, padding=1))
        if token:
            self.token = nn.Sequential(nn.Linear(n_views * E, config.token_dim), nn.GELU(),
                                       nn.Linear(config.token_dim, config.token_dim))

    @staticmethod
    def _build(config: BackboneConfig) -> nn.Module:
        path = None
        if config.pretrained_path is not None:
            path = Path(config.pretrained_path).expanduser()
            if not path.is_file():
                raise ConfigError(f"BackboneConfig.pretrained_path: weights file {str(path)!r} does not exist")
        timm = _import_timm()
        # dynamic_img_size: the position embedding is resampled to whatever input size is used.
        kwargs = dict(num_classes=0, dynamic_img_size=True)
        try:
            if path is not None:
                return timm.create_model(config.vit_model, pretrained=True, pretrained_cfg_overlay=dict(file=str(path)),
                                         **kwargs)
            return timm.create_model(config.vit_model, pretrained=config.pretrained, **kwargs)
        except RuntimeError as e:
            if "Unknown model" in str(e) or "Invalid pretrained" in str(e):
                raise UnknownChoiceError("timm model", config.vit_model, timm.list_models("*dino*")) from e
            raise

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._check(images)
        B, N, _, H, W = images.shape
        x = images.flatten(0, 1)
        if (H, W) != (self.input_size, self.input_size):
            x = F.interpolate(x, size=(self.input_size, self.input_size), mode="bilinear", align_corners=False,
                              antialias=self.input_size < max(H, W))
        tokens = self.vit.forward_features(x)  # (B N, prefix + h' w', E)
        g = self.input_size // self.patch
        view = self.view_embed.repeat(B, 1)  # (B N, E)
        feats = token = None
        if self.proj is not None:
            patches = tokens[:, self.n_prefix:]
            if patches.shape[1] != g * g:
                raise ShapeError(f"ViT returned {patches.shape[1]} patch tokens, expected {g} x {g}")
            patches = patches + view[:, None, :]
            fmap = self.proj(patches.transpose(1, 2).reshape(B * N, -1, g, g))
            fmap = F.interpolate(fmap, size=(H // self.stride, W // self.stride), mode="bilinear",
                                 align_corners=False)
            feats = (fmap + self.refine(fmap)).unflatten(0, (B, N))
        if self.token is not None:
            token = self.token((tokens[:, 0] + view).reshape(B, -1))
        return feats, token


def make_backbone(config: BackboneConfig, n_views: int, image_size: tuple[int, int], maps: bool = True,
                  token: bool = True) -> Backbone:
    """The encoder named by `config.name` ("cnn" | "vit"), with the outputs the policy uses."""
    if config.name == "cnn":
        return CNNBackbone(config, n_views, maps=maps, token=token)
    if config.name == "vit":
        return ViTBackbone(config, n_views, image_size, maps=maps, token=token)
    raise UnknownChoiceError("backbone", config.name, ("cnn", "vit"))
