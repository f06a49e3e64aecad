"""Noise schedules, forward noising and the DDIM sampler of the diffusion policy (diffusers' conventions).

Notation (DDPM / DDIM): N training noise levels t = 0 .. N-1 with betas beta_t, alpha_t = 1 - beta_t and
alpha_bar_t = prod_{s <= t} alpha_s (`alphas_cumprod`). A clean sample x0 is noised to

    x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) eps,   eps ~ N(0, I).

Schedules:

* "squaredcos_cap_v2" (Nichol & Dhariwal's cosine schedule, diffusion policy's default):
  alpha_bar(s) = cos^2((s + 0.008) / 1.008 * pi / 2), beta_t = min(1 - alpha_bar((t + 1) / N) / alpha_bar(t / N),
  0.999), so alphas_cumprod[t] = alpha_bar((t + 1) / N) / alpha_bar(0) wherever the cap is not hit.
* "linear": beta_t evenly spaced from beta_start to beta_end (DDPM's 1e-4 .. 0.02).

DDIM (Song et al., eta = 0: deterministic given the initial noise) on `infer_steps` S of the N levels with
diffusers' "leading" spacing: timesteps (S - 1) k, ..., k, 0 with k = N // S; from t to t' = t - k
(alpha_bar at t' < 0 is 1, diffusers' `set_alpha_to_one`):

    x0_hat = model output ("x0") or (x_t - sqrt(1 - a_t) eps_hat) / sqrt(a_t) ("epsilon"), optionally clipped
    eps_hat = (x_t - sqrt(a_t) x0_hat) / sqrt(1 - a_t)
    sigma = eta sqrt((1 - a_t') / (1 - a_t)) sqrt(1 - a_t / a_t')
    x_t' = sqrt(a_t') x0_hat + sqrt(1 - a_t' - sigma^2) eps_hat + sigma z

The last step lands on t' < 0 (a_t' = 1), so the sampler returns x0_hat of its last model call.
Everything here runs in float32 (also under the trainer's bf16 autocast).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from bindgen.errors import UnknownChoiceError
from policy.config import BETA_SCHEDULES, PREDICTIONS

MAX_BETA = 0.999
"""Cap of the cosine schedule's betas (diffusers' `betas_for_alpha_bar`)."""


def cosine_alpha_bar(s: torch.Tensor | float) -> torch.Tensor:
    """The cosine schedule's continuous alpha_bar(s), s in [0, 1] (s = t / N)."""
    s = torch.as_tensor(s, dtype=torch.float64)
    return torch.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2


def make_betas(schedule: str, n: int, beta_start: float = 1e-4, beta_end: float = 0.02) -> torch.Tensor:
    """The (n,) betas of a schedule, float64.

    Args:
        schedule: One of BETA_SCHEDULES.
        n: Training noise levels N.
        beta_start, beta_end: First and last beta of the "linear" schedule.
    """
    if schedule == "linear":
        betas = torch.linspace(beta_start, beta_end, n, dtype=torch.float64)
    elif schedule == "squaredcos_cap_v2":
        s = torch.arange(n + 1, dtype=torch.float64) / n
        ab = cosine_alpha_bar(s)
        betas = (1 - ab[1:] / ab[:-1]).clamp(max=MAX_BETA)
    else:
        raise UnknownChoiceError("beta_schedule", schedule, BETA_SCHEDULES)
    return betas


class NoiseSchedule(torch.nn.Module):
    """alphas_cumprod of N training levels (a non-persistent buffer: rebuilt from the config, not saved).

    Args:
        schedule, n, beta_start, beta_end: See `make_betas`.
    """

    def __init__(self, schedule: str, n: int, beta_start: float = 1e-4, beta_end: float = 0.02):
        super().__init__()
        betas = make_betas(schedule, n, beta_start, beta_end)
        self.n = int(n)
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("alphas_cumprod", torch.cumprod(1.0 - betas, 0).float(), persistent=False)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(a_t) x0 + sqrt(1 - a_t) noise; x0, noise (B, ...) float32, t (B,) int64 levels."""
        a = self.alphas_cumprod[t].view(-1, *([1] * (x0.dim() - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def alpha(self, t: int) -> float:
        """alpha_bar at level t; 1 for t < 0 (the clean end of the chain)."""
        return 1.0 if t < 0 else float(self.alphas_cumprod[t])


def ddim_timesteps(n: int, steps: int) -> list[int]:
    """The S = `steps` levels DDIM visits, highest first ("leading" spacing: (S - 1) k, ..., k, 0; k = n // S)."""
    k = n // steps
    return [i * k for i in reversed(range(steps))]


def to_x0(prediction: str, out: torch.Tensor, x_t: torch.Tensor, a_t: float) -> torch.Tensor:
    """The clean-sample estimate from a model output (`prediction`: "x0" or "epsilon")."""
    if prediction == "x0":
        return out
    if prediction == "epsilon":
        return (x_t - math.sqrt(1 - a_t) * out) / math.sqrt(a_t)
    raise UnknownChoiceError("prediction", prediction, PREDICTIONS)


def ddim_step(x_t: torch.Tensor, x0_hat: torch.Tensor, a_t: float, a_prev: float, eta: float = 0.0,
              noise: torch.Tensor | None = None) -> torch.Tensor:
    """One DDIM update from level t (alpha_bar a_t) to the previous visited level (a_prev), given x0_hat.

    Args:
        x_t: (B, ...) current sample.
        x0_hat: (B, ...) clean-sample estimate (already clipped if clipping is on).
        a_t, a_prev: alpha_bar at t and at the next (less noisy) level (1 past the end).
        eta: 0 = deterministic DDIM, 1 = DDPM-like ancestral noise.
        noise: (B, ...) standard normal noise, needed when eta > 0.
    """
    eps = (x_t - math.sqrt(a_t) * x0_hat) / math.sqrt(1 - a_t)
    sigma = eta * math.sqrt((1 - a_prev) / (1 - a_t)) * math.sqrt(1 - a_t / a_prev)
    x = math.sqrt(a_prev) * x0_hat + math.sqrt(max(0.0, 1 - a_prev - sigma * sigma)) * eps
    if sigma > 0:
        if noise is None:
            raise ValueError("ddim_step with eta > 0 needs noise")
        x = x + sigma * noise
    return x


def ddim_sample(model: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], schedule: NoiseSchedule,
                noise: torch.Tensor, steps: int, prediction: str = "x0", eta: float = 0.0,
                clip: tuple[torch.Tensor, torch.Tensor] | None = None,
                step_noise: torch.Tensor | None = None) -> torch.Tensor:
    """Runs DDIM from pure noise to a clean sample.

    Args:
        model: (x_t (B, ...), t (B,) int64) -> the model's output (x0 or epsilon, per `prediction`).
        schedule: The training schedule.
        noise: (B, ...) the initial sample x_{t_0} (standard normal).
        steps: S model calls (1 <= S <= N).
        prediction: "x0" or "epsilon".
        eta: DDIM's eta (0: deterministic).
        clip: Optional (lo, hi) tensors broadcastable to a sample: x0_hat is clamped to [lo, hi] each step.
        step_noise: (S, B, ...) standard normal noise of the steps, needed when eta > 0.

    Returns:
        (B, ...) float32, the last step's x0_hat (the chain ends at alpha_bar = 1).
    """
    x = noise.float()
    ts = ddim_timesteps(schedule.n, steps)
    for i, t in enumerate(ts):
        a_t = schedule.alpha(t)
        a_prev = schedule.alpha(ts[i + 1] if i + 1 < len(ts) else -1)
        tt = torch.full((x.shape[0],), t, dtype=torch.int64, device=x.device)
        x0 = to_x0(prediction, model(x, tt).float(), x, a_t)
        if clip is not None:
            x0 = torch.maximum(torch.minimum(x0, clip[1]), clip[0])
        x = ddim_step(x, x0, a_t, a_prev, eta, None if step_noise is None else step_noise[i])
    return x


__all__ = ["BETA_SCHEDULES", "PREDICTIONS", "NoiseSchedule", "cosine_alpha_bar", "ddim_sample", "ddim_step",
           "ddim_timesteps", "make_betas", "to_x0"]
