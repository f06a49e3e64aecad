"""The pieces a training run is made of, each small: distributed setup, curriculum and data source, the policy
config adapted to the data (BIND's height range), optimizer and LR schedule, DDP collectives, the run
directory's files, and the stop signal (SIGTERM / Ctrl-C)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import signal
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from bindgen.errors import ConfigError
from bindgen.outdir import json_safe, write_text_atomic
from bindgen.randomize import FIXED, WIDE, camera_record
from policy.checkpoint import unwrap
from policy.curriculum import LINEAR_RAMP
from policy.train.config import DEFAULT_RES, RUN_FILES, TrainConfig


@dataclass
class Dist:
    """Process group info: rank, world size, this rank's device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str | None) -> Dist:
    """Inits the process group when launched by torchrun (nccl on CUDA, gloo on CPU); picks the device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    want = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if want.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={want!r} but torch sees no CUDA device; use device=cpu")
    if want == "cuda" or (want.startswith("cuda") and world > 1):
        dev = torch.device("cuda", local if world > 1 else torch.cuda.current_device())
        torch.cuda.set_device(dev)
    else:
        dev = torch.device(want)
    if world > 1 and not torch.distributed.is_initialized():
        # Imported first: `torch.distributed.nn` (which DDP imports) binds the default group as a default
        # argument of its functions when imported after `init_process_group`, and the group, with its gloo
        # threads, then outlives `destroy_process_group` and races the interpreter's exit.
        import torch.distributed.nn as _dist_nn  # noqa: F401

        torch.distributed.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo",
                                             **({"device_id": dev} if dev.type == "cuda" else {}))
    return Dist(rank, world, local, dev)


def build_curriculum(cfg: TrainConfig, dist: Dist, ckpt: dict | None):
    """The viewpoint curriculum of the run (None without one), its state restored on resume."""
    if cfg.curriculum is None:
        return None
    from policy.curriculum import make_curriculum
    from scenes import get_scene

    kwargs = {"eval_kwargs": {"device": str(dist.device)}} if cfg.curriculum == "adaptive" else {}
    cur = make_curriculum(cfg.curriculum, get_scene(cfg.scene), cfg.steps, **kwargs)
    state = (ckpt.get("extra") or {}).get("curriculum") if ckpt is not None else None
    if state:
        cur.load_state_dict(state)
    return cur


def build_source(cfg: TrainConfig, dist: Dist, chunk: int, ckpt: dict | None, curriculum=None, start: int = 0,
                 stride: int = 1):
    """The training source of this rank (see `policy.data.make_source`); `start`: the first step, `stride`: the
    chunk stride [frames]."""
    from policy.data import make_source

    gen = None
    if cfg.stream:
        from bindgen.generate import GenerateConfig

        first = 0
        if ckpt is not None and cfg.pool is None and cfg.budget is None:
            # endless stream: continue on episodes not seen yet (a budget regenerates the same demos instead)
            src = (ckpt.get("extra") or {}).get("source") or {}
            first = int(src.get("simulated", 0)) + int(src.get("nworld", 0) or 0)
        cameras = cfg.cameras or FIXED
        if curriculum is not None:
            cameras = curriculum.cameras(start)
            schedule = lambda drawn: curriculum.cameras(start + drawn)  # noqa: E731  (drawn batches = steps)
        nworld = cfg.nworld
        if nworld is None and cfg.budget is not None:
            nworld = budget_nworld(cfg.budget, cfg.steps, cfg.refresh)
        gen = GenerateConfig(scene=cfg.scene, n=cfg.pool or 1, seed=cfg.seed, nworld=nworld,
                             split=cfg.split or "full", cameras=cameras, res=cfg.res or DEFAULT_RES,
                             device=str(dist.device), ik_workers=cfg.ik_workers, first_index=first)
    views = tuple(cfg.overrides["views"]) if "views" in cfg.overrides else None
    return make_source(cfg.source, batch_size=cfg.batch_size, chunk=chunk, seed=cfg.seed, device=dist.device,
                       views=views, gen=gen, pool=cfg.pool, episodes=cfg.episodes, rank=dist.rank,
                       world_size=dist.world_size, refresh=cfg.refresh, budget=cfg.budget,
                       camera_schedule=schedule if curriculum is not None else None, stride=stride)


BUDGET_SPREAD = LINEAR_RAMP
"""Fraction of training over which a demo budget arrives: the linear curriculum's ramp, so its widest cameras
shape the last demos."""


def budget_nworld(budget: int, steps: int, refresh: int) -> int:
    """Worlds per simulated batch that spend `budget` demos over about the first BUDGET_SPREAD of `steps`
    training steps, one batch every `refresh` steps, and always before the end (at the expert's ~100% success
    rate; at least 1)."""
    refresh = max(1, int(refresh))
    spread = max(1, int(BUDGET_SPREAD * steps) // refresh)
    within = max(1, int(steps) // refresh)
    return max(1, round(budget / spread), -(-int(budget) // within))


def _dataset_meta(root: str) -> dict[str, Any]:
    """A dataset's meta/bindgen.json ({} if absent)."""
    from bindgen.dataset import BINDGEN_PATH

    p = Path(root) / BINDGEN_PATH
    return json.loads(p.read_text()) if p.is_file() else {}


def _dataset_task(root: str):
    """The scene task recorded in a dataset's meta/bindgen.json (None if unknown)."""
    scene = _dataset_meta(root).get("scene")
    if not scene:
        return None
    from scenes import get_scene

    return get_scene(scene)


def data_info(cfg: TrainConfig) -> dict[str, Any]:
    """Scene, object split, cameras, resolution (W, H) and seed of the training demos (for evaluation)."""
    if cfg.stream:
        widest = cfg.cameras or (FIXED if cfg.curriculum in (None, "fixed") else WIDE)  # the widest seen
        return {"scene": cfg.scene, "split": cfg.split or "full", "cameras": camera_record(widest),
                "res": list(cfg.res or DEFAULT_RES), "seed": cfg.seed, "pool": cfg.pool, "budget": cfg.budget,
                "curriculum": cfg.curriculum}
    meta = _dataset_meta(cfg.source)
    gen = meta.get("config") or {}
    gen = gen.get("config", gen)  # the generator records {"config": GenerateConfig.to_dict(), ...}
    return {"scene": meta.get("scene"), "split": gen.get("split"), "cameras": gen.get("cameras"),
            "res": gen.get("res"), "seed": gen.get("seed", meta.get("seed")), "dataset": str(cfg.source),
            "episodes": cfg.episodes}


def adapt_policy_config(cfg: TrainConfig, source):
    """The policy config: `cfg.overrides` on the defaults, with the data's views, image size and gripper."""
    from policy.config import config_from_dict, with_task

    pcfg = config_from_dict(cfg.policy, cfg.overrides)
    task = source.task if cfg.stream else _dataset_task(cfg.source)
    if task is not None:
        pcfg = with_task(pcfg, task)
    views = tuple(getattr(source, "views", None) or (task.cameras.names if task is not None else pcfg.views))
    if "views" in cfg.overrides and tuple(cfg.overrides["views"]) != views:
        raise ConfigError(f"views={tuple(cfg.overrides['views'])} but the {cfg.source} source provides {views}")
    updates: dict[str, Any] = {"views": views, "image_size": tuple(source.buffer.images.shape[3:5])}
    if hasattr(pcfg, "track_view") and pcfg.track_view not in views:
        updates["track_view"] = views[0]
    return dataclasses.replace(pcfg, **updates)


def resolve_height_range(cfg: TrainConfig, pcfg, source, stats: dict, ckpt: dict | None):
    """The policy config with a concrete height range, and where it came from (for config.json).

    A config that leaves BIND's `z_range` to the data (None, the default) takes, in this order: the checkpoint's
    (resume: the same range whatever the stream simulates next), the scene's `SceneTask.z_range` (an endless
    stream of a scene that defines one), else `policy.config.height_range` of the data's stats: the TCP z of
    state and action over every frame of the demos the run trains on (a dataset's episodes, a stream's pool,
    an endless stream's first simulated batch; under DDP rank 0's, as the normalization stats), +- 5 % of the
    span. An explicit z_range (`z_range=LO,HI`) is kept.

    Returns:
        (config, {"z_range": [lo, hi] [m], "from": str}) ; the info is None for a policy without a height range.
    """
    from policy.config import height_range, needs_height_range, with_height_range

    if not needs_height_range(pcfg):
        z = getattr(pcfg, "z_range", None)
        if z is None:
            return pcfg, None
        given = "z_range" in cfg.overrides
        return pcfg, {"z_range": list(z), "from": "z_range= (given)" if given else f"{type(pcfg).__name__} default"}
    saved = ((ckpt or {}).get("policy_config") or {}).get("z_range")
    task_range = getattr(getattr(source, "task", None), "z_range", None) if cfg.stream and cfg.pool is None else None
    if saved is not None:
        z, origin = tuple(saved), "the checkpoint resumed from"
    elif task_range is not None:
        z, origin = tuple(task_range), f"scene {cfg.scene!r} (SceneTask.z_range)"
    else:
        z = height_range(stats)
        what = ("its pool of demos" if cfg.pool is not None else "its first simulated batch") if cfg.stream \
            else "every episode used"
        origin = f"data: TCP z of state and action over all frames of {what}, +-5 % of the span"
    pcfg = with_height_range(pcfg, z)
    return pcfg, {"z_range": list(pcfg.z_range), "from": origin}


def make_optimizer(policy: torch.nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on >= 2-d weights only (nanoGPT's split); fused on CUDA."""
    params = [p for p in policy.parameters() if p.requires_grad]
    decay = [p for p in params if p.dim() >= 2]
    no_decay = [p for p in params if p.dim() < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    fused = bool(params) and params[0].device.type == "cuda"
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.95), fused=fused)


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """LR multiplier at `step` (0-based): linear warmup over `warmup` steps, then cosine to min_lr_ratio."""
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    progress = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def param_fingerprint(policy: torch.nn.Module) -> str:
    """SHA-256 of every parameter's bytes, in state_dict order (identical across DDP ranks in sync)."""
    h = hashlib.sha256()
    for name, p in unwrap(policy).named_parameters():
        h.update(name.encode())
        h.update(p.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:32]


def _all_gather(obj: Any, dist: Dist) -> list[Any]:
    if not dist.enabled:
        return [obj]
    out: list[Any] = [None] * dist.world_size
    torch.distributed.all_gather_object(out, obj)
    return out


def _shard_info(source, dist: Dist, step: int, policy) -> dict[str, Any]:
    """What a rank reports at the end: steps taken, its data shard and a parameter fingerprint."""
    ids = source.buffer.episode_id
    ids = ids[ids >= 0]
    return {"rank": dist.rank, "steps": step, "source": json_safe(source.describe()),
            "episode_id_range": [int(ids.min()), int(ids.max())] if len(ids) else None,
            "episodes_held": int(len(ids)), "params": param_fingerprint(policy)}


def _broadcast(obj: Any, dist: Dist) -> Any:
    """Rank 0's `obj` on every rank."""
    if not dist.enabled:
        return obj
    box = [obj]
    torch.distributed.broadcast_object_list(box, src=0)
    return box[0]


def wrap_ddp(policy: torch.nn.Module, dist: Dist) -> torch.nn.Module:
    """DDP around `policy`: rank 0's parameters (and buffers) broadcast once at init, not at every forward."""
    import inspect

    DDP = torch.nn.parallel.DistributedDataParallel
    no_resync = ({"forward_sync_buffers": False} if "forward_sync_buffers" in inspect.signature(DDP).parameters
                 else {"broadcast_buffers": False})
    return DDP(policy, device_ids=[dist.device.index] if dist.device.type == "cuda" else None, **no_resync)


def _clear_run(run_dir: Path) -> None:
    for f in RUN_FILES:
        (run_dir / f).unlink(missing_ok=True)


def _trim_metrics(path: Path, step: int) -> None:
    """Drops metric lines past `step` (logged after the checkpoint that a resumed run restarts from)."""
    if not path.is_file():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln).get("step", 0) <= step]
    write_text_atomic(path, "".join(ln + "\n" for ln in keep))


class StopSignal:
    """Turns SIGTERM and SIGINT into a flag the training loop reads between steps.

    Installed only in the main thread (signal handlers cannot be set elsewhere); the previous handlers
    come back on exit. A second Ctrl-C (SIGINT) while the flag is set raises `KeyboardInterrupt` at once;
    further SIGTERMs change nothing (a dying study's threads can deliver its cells several, see
    `bindgen.procs.follow_parent`, and the step must still be saved).

    Args:
        on_signal: Called with the signal's number on the first signal (the study forwards it to its
            cells' processes).
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, on_signal=None):
        self.signum: int | None = None
        self.on_signal = on_signal
        self._old: dict[int, Any] = {}

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        self.signum = signum
        if self.on_signal is not None:
            self.on_signal(signum)

    def __enter__(self) -> StopSignal:
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}
