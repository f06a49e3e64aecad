"""Policy checkpoints: save (atomically), load, rebuild a policy for evaluation, resume training.

A checkpoint is one `torch.save` file (loadable with `weights_only=True`) holding:

    format          CHECKPOINT_FORMAT
    policy          policy name ("bind", "act", "motion_tracks", "diffusion")
    policy_config   the policy's config as a dict (`policy.config.config_to_dict`)
    model           the unwrapped module's state_dict (DDP's `.module`), processor stats included
    optimizer       optimizer state_dict (or None)
    scheduler       LR scheduler state_dict (or None)
    step            optimizer steps taken
    train_config    the trainer's config as a dict (or None)
    rng             torch CPU / CUDA, numpy and python RNG states at save time
    extra           free-form dict (the trainer stores the source's description and sampler states)
    versions        torch version that wrote it

`save_checkpoint` writes a temp file in the target directory and renames it into place, so a crash
never leaves a half-written checkpoint.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bindgen.errors import ConfigError
from bindgen.outdir import atomic_write

CHECKPOINT_FORMAT = "bindgen-policy-checkpoint/1"
LAST = "last.pt"
"""File name of the latest checkpoint inside a run directory."""


def unwrap(module: torch.nn.Module) -> torch.nn.Module:
    """The policy inside a DDP (or torch.compile) wrapper; the module itself otherwise."""
    while True:
        inner = getattr(module, "module", None) or getattr(module, "_orig_mod", None)
        if inner is None:
            return module
        module = inner


def rng_state() -> dict[str, Any]:
    """Torch (CPU and every CUDA device), numpy and python RNG states, as weights_only-loadable values."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)),
        "python": random.getstate(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restores `rng_state()`'s output (CUDA states only when the same number of devices is visible)."""
    torch.set_rng_state(state["torch"].cpu())
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in cuda])
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def save_checkpoint(path: str | Path, *, policy: torch.nn.Module, optimizer: torch.optim.Optimizer | None = None,
                    scheduler: Any = None, step: int = 0, train_config: dict | None = None,
                    extra: dict | None = None) -> Path:
    """Writes a checkpoint atomically (temp file in the same directory, then rename).

    Args:
        path: Checkpoint file to (re)place.
        policy: The policy (DDP-wrapped or not: the unwrapped module's state is saved, so a
            checkpoint written by n processes loads in one).
        optimizer: Its optimizer (state restored on resume).
        scheduler: Its LR scheduler.
        step: Optimizer steps taken.
        train_config: The trainer's config as a dict.
        extra: Anything else weights_only-loadable (tensors, numbers, strings, lists, dicts).

    Returns:
        The checkpoint path.
    """
    from policy.config import config_to_dict

    pol = unwrap(policy)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "policy": pol.name,
        "policy_config": config_to_dict(pol.config),
        "model": pol.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "step": int(step),
        "train_config": train_config,
        "rng": rng_state(),
        "extra": extra or {},
        "versions": {"torch": str(torch.__version__)},
    }
    return atomic_write(path, lambda tmp: torch.save(payload, tmp), fsync=True)


def checkpoint_path(path: str | Path) -> Path:
    """A checkpoint file, or a run directory's latest checkpoint (`LAST`); ConfigError if there is none."""
    p = Path(path)
    if p.is_dir():
        p = p / LAST
    if not p.is_file():
        raise ConfigError(f"no checkpoint at {str(path)!r} (expected a checkpoint file or a run directory "
                          f"with {LAST})")
    return p


ZIP_MAGIC = b"PK\x03\x04"
"""First bytes of a `torch.save` file (a zip archive since torch 1.6)."""


def unreadable_reason(path: Path, err: Exception) -> str:
    """Why `torch.load` failed on `path`, in words: empty, not a torch.save file at all, or a damaged one
    (torch's own messages are a bare 0-byte EOFError or a KeyError of the first byte)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        return f"it cannot be read ({e.strerror})"
    if size == 0:
        return "the file is empty (0 bytes: a copy or save that did not finish); delete it or use another checkpoint"
    if head != ZIP_MAGIC and not head.startswith(b"\x80"):  # neither a zip nor a legacy pickle
        kind = "text" if all(32 <= c < 127 or c in (9, 10, 13) for c in head) else "data"
        return (f"it is not a torch.save file ({size} bytes of {kind} starting with {head!r}); give a checkpoint "
                "written by `just train`")
    first = " ".join(str(err).split()) or type(err).__name__
    return f"the file ({size} bytes) is truncated or damaged ({type(err).__name__}: {first[:200]})"


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint's dict (see module docstring). `path`: a checkpoint file or a run directory.

    Raises:
        ConfigError: no checkpoint there, or not a bindgen policy checkpoint.
    """
    p = checkpoint_path(path)
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated / foreign file
        raise ConfigError(f"{str(p)!r} is not a readable checkpoint: {unreadable_reason(p, e)}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        fmt = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ConfigError(f"{str(p)!r} is not a bindgen policy checkpoint (format {fmt!r}, "
                          f"expected {CHECKPOINT_FORMAT!r})")
    return ckpt


def load_policy(path: str | Path, device: str | torch.device = "cpu"):
    """Rebuilds the policy of a checkpoint (its config, weights and normalization stats), in eval mode.

    Args:
        path: A checkpoint file or a run directory (its latest checkpoint).
        device: Where to put the policy.

    Returns:
        (policy, meta): meta has "policy", "policy_config", "step", "train_config", "extra", "source"
        (the training source's description, or None), "data" (scene, split, cameras, res and seed of
        the training demos, when known), "path" (the checkpoint file) and "run_dir" (its directory).
    """
    from policy import make_policy
    from policy.config import stored_config

    ckpt = load_checkpoint(path, map_location="cpu")
    pol = make_policy(ckpt["policy"], stored_config(ckpt["policy"], ckpt["policy_config"]))
    pol.load_state_dict(ckpt["model"])
    pol.to(device).eval()
    meta = {k: ckpt.get(k) for k in ("policy", "policy_config", "step", "train_config", "extra")}
    meta["source"] = (ckpt.get("extra") or {}).get("source")
    meta["path"] = str(checkpoint_path(path))
    meta["run_dir"] = str(checkpoint_path(path).parent)
    meta["data"] = (ckpt.get("extra") or {}).get("data")
    return pol, meta
