"""Diffusion policy (the paper's "Diffusion-x0" baseline) on the shared backbone.

The chunk's T x 10 normalized actions (TCP position, 6-D rotation, gripper command: the vector ACT
regresses) are denoised by a 1-D temporal U-Net (Chi et al.'s diffusion policy, as in LeRobot): convolutions
over the T steps with the 10 action dims as channels, every residual block FiLM-conditioned (per-channel
scale and bias) on [global token, normalized state, timestep embedding]. Training noises the chunk at a
random level t of the `train_steps`-level schedule (`policy.ddim`) and regresses the clean chunk
(`prediction="x0"`, default) or the noise (`"epsilon"`) with an MSE that ignores padded steps; inference runs
DDIM for `infer_steps` steps (eta = 0 by default), clipping the clean-chunk estimate to the training actions'
per-dimension [min, max] (`clip_sample`). Predicted 6-D rotations are orthonormalized before they are returned.

Reproducible inference: the initial noise (and eta > 0's step noise) of observation row b is drawn from a CPU
`torch.Generator` seeded by (`sample_seed`, obs["episode_index"][b], obs["frame"][b]) when the observation
carries them (closed-loop evaluation does), else by `sample_seed` alone: a chunk is a pure function of the
weights, the observation and (seed, episode, frame), whatever the batch it was evaluated in.

Padded steps (past an episode's end) hold the last real action in the batch contract; here they are set to it
explicitly before noising, so whatever a padded step holds changes neither the input nor the loss.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from policy.base import Policy, masked_mean, orthonormal_rot6d
from policy.config import DiffusionConfig
from policy.ddim import NoiseSchedule, ddim_sample, to_x0

ACTION_DIM = 10


# --------------------------------------------------------------------------------------------
# 1-D temporal U-Net
# --------------------------------------------------------------------------------------------


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding (B,) levels -> (B, dim) float32 (half sin, half cos; periods up to 10^4)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / max(1, half - 1))
    arg = t.float()[:, None] * freq[None]
    return torch.cat([arg.sin(), arg.cos()], -1)


class ConvBlock(nn.Sequential):
    """Conv1d (same length) -> GroupNorm -> Mish, on (B, C, T)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two ConvBlocks; the first's output is scaled and shifted per channel by a linear map of the condition."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1 = ConvBlock(c_in, c_out, kernel, groups)
        self.block2 = ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, c_in, T), cond (B, cond_dim) -> (B, c_out, T)."""
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)
        h = self.block1(x) * scale + bias
        return self.block2(h) + self.skip(x)


class TemporalUNet(nn.Module):
    """Denoiser: (noisy chunk (B, T, A), level t (B,), condition (B, C)) -> (B, T, A).

    Levels of `down_dims` widths; every level but the last halves T (strided conv), the up path mirrors it
    with skip connections. T is padded (repeating its last step) to a multiple of 2^(levels - 1) and cropped
    back, so any chunk length works.

    Args:
        action_dim: A, channels of the chunk.
        cond_dim: C, size of the global condition (token and state).
        down_dims: Channel widths of the levels.
        kernel: Temporal kernel size (odd).
        groups: GroupNorm groups (divide every width).
        time_dim: Size of the timestep embedding.
    """

    def __init__(self, action_dim: int, cond_dim: int, down_dims: tuple[int, ...], kernel: int, groups: int,
                 time_dim: int):
        super().__init__()
        self.time_dim = time_dim
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, 4 * time_dim), nn.Mish(), nn.Linear(4 * time_dim, time_dim))
        c = cond_dim + time_dim
        dims = (action_dim,) + tuple(down_dims)
        n = len(down_dims)
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == n - 1
            down = nn.Conv1d(b, b, 3, stride=2, padding=1) if not last else nn.Identity()
            self.down.append(nn.ModuleList([FiLMResBlock(a, b, c, kernel, groups),
                                            FiLMResBlock(b, b, c, kernel, groups), down]))
        w = down_dims[-1]
        self.mid = nn.ModuleList([FiLMResBlock(w, w, c, kernel, groups), FiLMResBlock(w, w, c, kernel, groups)])
        self.up = nn.ModuleList()
        for a, b in reversed(list(zip(dims[1:-1], dims[2:], strict=True))):  # skips of all levels but the first
            self.up.append(nn.ModuleList([FiLMResBlock(2 * b, a, c, kernel, groups),
                                          FiLMResBlock(a, a, c, kernel, groups),
                                          nn.ConvTranspose1d(a, a, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(ConvBlock(down_dims[0], down_dims[0], kernel, groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))
        self.multiple = 2 ** (n - 1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        T = x.shape[1]
        pad = -T % self.multiple
        h = x.transpose(1, 2)  # (B, A, T)
        if pad:
            h = F.pad(h, (0, pad), mode="replicate")
        g = torch.cat([cond, self.time_mlp(timestep_embedding(t, self.time_dim).to(cond.dtype))], -1)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, g), g)
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, g)
        for res1, res2, up in self.up:
            h = up(res2(res1(torch.cat([h, skips.pop()], 1), g), g))
        return self.final(h)[..., :T].transpose(1, 2)


# --------------------------------------------------------------------------------------------
# Policy
# --------------------------------------------------------------------------------------------


def row_seed(seed: int, episode: int, frame: int) -> int:
    """A 63-bit generator seed of (seed, episode index, frame) (numpy's SeedSequence hashing)."""
    s = np.random.SeedSequence([int(seed), int(episode), int(frame)]).generate_state(2, np.uint32)
    return (int(s[0]) << 31) ^ int(s[1])


class DiffusionPolicy(Policy):
    """Global token + state -> DDIM-denoised action chunk (1-D temporal U-Net with FiLM conditioning)."""

    name = "diffusion"
    uses_maps = False

    config: DiffusionConfig

    def __init__(self, config: DiffusionConfig):
        super().__init__(config)
        cond = self.backbone.token_dim + (config.state_dim if config.use_state else 0)
        self.unet = TemporalUNet(ACTION_DIM, cond, config.down_dims, config.kernel_size, config.n_groups,
                                 config.time_embed_dim)
        self.schedule = NoiseSchedule(config.beta_schedule, config.train_steps, config.beta_start, config.beta_end)

    def condition(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, token_dim [+ 10]) global condition: the backbone's token and the normalized state."""
        _, token = self.encode(batch)
        if self.config.use_state:
            token = torch.cat([token, self.processor.normalize("state", batch["state"].float()).to(token.dtype)], -1)
        return token

    def targets(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, T, 10) normalized clean chunk, padded steps set to the last real step before them."""
        x0 = self.processor.normalize("action", batch["action"].float())
        real = ~batch["action_is_pad"]
        steps = torch.arange(x0.shape[1], device=x0.device).expand_as(real)
        src = torch.where(real, steps, torch.zeros_like(steps)).cummax(1).values  # latest real step <= t
        return x0.gather(1, src[..., None].expand_as(x0))

    def clip_range(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Normalized per-dimension [min, max] of the training actions (None when clip_sample is off)."""
        if not self.config.clip_sample:
            return None
        p = self.processor
        return p.normalize("action", p.action_min), p.normalize("action", p.action_max)

    def decode(self, x0: torch.Tensor) -> dict[str, torch.Tensor]:
        act = self.processor.unnormalize("action", x0.float())
        return {"pos": act[..., :3], "rot6d": orthonormal_rot6d(act[..., 3:9]), "gripper": act[..., 9]}

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        self.check_batch(batch, train=True)
        cfg = self.config
        x0 = self.targets(batch)
        B = x0.shape[0]
        noise = torch.randn(x0.shape, device=x0.device)
        t = torch.randint(0, cfg.train_steps, (B,), device=x0.device)
        x_t = self.schedule.add_noise(x0, noise, t)
        out = self.unet(x_t, t, self.condition(batch)).float()
        target = x0 if cfg.prediction == "x0" else noise
        mask = ~batch["action_is_pad"]
        loss = masked_mean(F.mse_loss(out, target, reduction="none").mean(-1), mask)
        with torch.no_grad():  # the one-step clean-chunk estimate at the sampled noise level
            a = self.schedule.alphas_cumprod[t].view(B, 1, 1)
            x0_hat = out if cfg.prediction == "x0" else (x_t - (1 - a).sqrt() * out) / a.sqrt()
            act = self.processor.unnormalize("action", x0_hat)
            action = batch["action"].float()
            pos_err = (act[..., :3] - action[..., :3]).norm(dim=-1)
            grip_err = (act[..., 9] - action[..., 9]).abs()
        logs = {"loss": loss.detach(), "x0_pos_err": masked_mean(pos_err, mask),
                "x0_grip_err": masked_mean(grip_err, mask)}
        return loss, logs

    def initial_noise(self, obs: dict[str, torch.Tensor], n: int) -> torch.Tensor:
        """(n, B, T, 10) standard normal noise on obs' device, seeded per row (see module docstring)."""
        B, T = obs["state"].shape[0], self.config.chunk
        seed = self.config.sample_seed
        if "episode_index" in obs and "frame" in obs:
            eps, frames = obs["episode_index"].tolist(), obs["frame"].tolist()
            rows = [torch.randn((n, T, ACTION_DIM), generator=torch.Generator().manual_seed(row_seed(seed, e, f)))
                    for e, f in zip(eps, frames, strict=True)]
            z = torch.stack(rows, 1)
        else:
            z = torch.randn((n, B, T, ACTION_DIM), generator=torch.Generator().manual_seed(seed))
        return z.to(obs["state"].device)

    @torch.no_grad()
    def sample(self, obs: dict[str, torch.Tensor], noise: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T, 10) normalized chunk by DDIM; `noise` (1 + S if eta > 0, B, T, 10) defaults to `initial_noise`."""
        cfg = self.config
        n = 1 + (cfg.infer_steps if cfg.eta > 0 else 0)
        z = self.initial_noise(obs, n) if noise is None else noise
        cond = self.condition(obs)
        return ddim_sample(lambda x, t: self.unet(x, t, cond), self.schedule, z[0], cfg.infer_steps,
                           cfg.prediction, cfg.eta, self.clip_range(), z[1:] if cfg.eta > 0 else None)

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        self.check_batch(obs, train=False)
        return self.decode(self.sample(obs))


__all__ = ["DiffusionPolicy", "FiLMResBlock", "TemporalUNet", "row_seed", "timestep_embedding", "to_x0"]
