"""Policies: BIND and the ACT / Motion Tracks / diffusion baselines on a shared backbone.

    policy = make_policy("bind", {"pixel_grid": 32, "n_heights": 32}, stats=compute_stats(...))
    loss, logs = policy(batch)
    chunk = policy.predict_action_chunk(obs)

The policy modules (torch) are imported when a policy is made, so `import policy` and its configs
stay light.

What lives where: `config` (every policy's config), `bind` (BIND) with `bind_ops/` (its geometry ops,
scorers, torch reference and Warp kernels), `act`, `motion_tracks`, `diffusion` + `ddim`, shared by
`base` (the Policy interface) / `backbone` / `processing` (normalization, rotation and gripper bins);
`data` (dataset and streaming sources), `checkpoint`, `curriculum`, `train/` (the trainer), `evaluate/`
(closed-loop evaluation) with `servo` (the reference's protocol), `study` (the studies).
"""

from __future__ import annotations

import importlib
from typing import Any

from bindgen.errors import UnknownChoiceError
from policy.config import CONFIGS, PolicyConfig, config_from_dict, height_range, with_height_range

POLICIES: dict[str, str] = {
    "bind": "policy.bind:BindPolicy",
    "act": "policy.act:ACTPolicy",
    "motion_tracks": "policy.motion_tracks:MotionTracksPolicy",
    "diffusion": "policy.diffusion:DiffusionPolicy",
}
"""Registry: policy name -> "module:class". Configs: `policy.config.CONFIGS` (same names)."""

assert set(POLICIES) == set(CONFIGS)


def policy_class(name: str) -> type:
    """The policy class registered as `name`."""
    if name not in POLICIES:
        raise UnknownChoiceError("policy", name, POLICIES)
    module, cls = POLICIES[name].split(":")
    return getattr(importlib.import_module(module), cls)


def make_policy(name: str, config: PolicyConfig | dict[str, Any] | None = None, stats: dict | None = None):
    """Builds policy `name` from its config (a config object, a dict of fields, or None for defaults).

    Args:
        name: One of `POLICIES`.
        config: The policy's config (see `policy.config`).
        stats: Optional dataset stats (`policy.processing.compute_stats`) for the normalization; a config
            that leaves its height range to the data (BIND's default z_range None) takes it from them
            (`policy.config.height_range`).

    Raises:
        UnknownChoiceError: unknown policy name (the message lists the choices).
        ConfigError: bad config field, or a height range left to the data without stats.
    """
    cls = policy_class(name)
    config = config_from_dict(name, config)
    if stats is not None:
        config = with_height_range(config, height_range(stats))
    pol = cls(config)
    if stats is not None:
        pol.processor.set_stats(stats)
    return pol


__all__ = ["POLICIES", "make_policy", "policy_class"]
