"""The one trainer for every policy: dataset or streaming simulator in, checkpoints and metrics out.

    just train policy=bind source=stream pool=50 steps=20000
    just train policy=act source=data/cube batch=64
    torchrun --nproc_per_node 4 -m policy.train policy=bind source=stream   # DDP, one shard per rank

`train(TrainConfig(...)) -> run_dir` reads top to bottom:

    source  <- make_source(...)                      stream (simulator on the trainer's device) or dataset
    policy  <- make_policy(name, config adapted to the data's views / image size / gripper commands and, for
               BIND, its TCP height range: resolve_height_range)
               policy.processor.set_stats(source.stats())
    AdamW (weight decay on matrices only) + linear warmup -> cosine decay to min_lr_ratio * lr
    for step in range(start, steps):
        batch = next(source); with autocast(bf16): loss, logs = policy(batch)
        backward; clip grad norm; optimizer step; scheduler step
        every log_every steps: one host sync -> progress bar + metrics.jsonl (window means)
        every ckpt_every steps and at the end: run_dir/last.pt

Nothing is synced to the host between log/checkpoint steps: losses, logs and the grad norm are summed
on the device and read once per log window.

Run directory: config.json (train + policy config, and where BIND's height range came from), metrics.jsonl
(one JSON line per log step), last.pt (latest checkpoint, see `policy.checkpoint`), summary.json (final
metrics and, per rank, steps taken, data shard and a parameter fingerprint).

SIGTERM or Ctrl-C (SIGINT) stops the run after the current step with a checkpoint of that step (a
second Ctrl-C stops at once; repeated SIGTERMs do not): a preempted or timed-out run loses nothing, and
`resume=true` goes on.
The command exits with 128 + the signal's number. Under DDP the ranks agree on stopping at a log
step (the window's all-reduce carries the flag), so a stop waits at most `log_every` steps.

Resume (`resume=True` or a checkpoint path) restores the step count, model, optimizer, scheduler,
RNG and sampler states: k steps + resume to 2k give the same parameters as 2k straight (dataset and
fixed-pool sources). An endless stream resumes on fresh episodes (after the ones already simulated).

DDP: under `torchrun` (RANK / WORLD_SIZE / LOCAL_RANK set) every rank trains on its own shard
(stream: disjoint episode-index ranges; dataset: a rank-dependent sampling seed) for the same
number of steps with the per-rank `batch_size` (global batch = batch_size x world size); rank 0
writes the run directory and shows the bar.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import signal
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from bindgen.errors import ConfigError, Interrupted, OutputExistsError, UnknownChoiceError, choice
from bindgen.outdir import json_safe, write_text_atomic
from policy.checkpoint import LAST, load_checkpoint, rng_state, save_checkpoint, set_rng_state, unwrap
from policy.curriculum import LINEAR_RAMP

AMP_MODES = ("auto", "bf16", "off")
RUN_FILES = ("config.json", "metrics.jsonl", "summary.json", LAST)
DEFAULT_RES = (128, 128)

# Train-config fields that may change between a checkpoint and its resumption (the rest must match).
RESUMABLE_CHANGES = ("steps", "out", "resume", "overwrite", "device", "log_every", "ckpt_every", "progress",
                     "amp", "ik_workers", "nworld", "refresh")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass
class TrainConfig:
    """Everything a training run depends on (validated on construction).

    Attributes:
        policy: "bind", "act", "motion_tracks" or "diffusion".
        source: "stream" (the batched simulator on the trainer's device) or a dataset directory
            written by `just generate`.
        steps: Optimizer steps in total (resume continues up to this count).
        batch_size: Samples per step and rank.
        lr: Peak learning rate (AdamW).
        weight_decay: AdamW weight decay on weight matrices (not on biases, norms, embeddings).
        warmup: Linear warmup steps, then cosine decay to `min_lr_ratio * lr` at `steps`.
        min_lr_ratio: Final learning rate as a fraction of `lr`.
        grad_clip: Max global grad norm (0: no clipping; the norm is still logged).
        seed: Seed of the model init, the sampler and (stream) the demos.
        out: Run directory (None: runs/{policy}-{stream|dataset name}-seed{seed}).
        log_every: Steps between two log lines (the only host syncs).
        ckpt_every: Steps between two checkpoints (0: only at the end).
        resume: True: continue from the run directory's last checkpoint (start fresh when there is
            none); a path: continue from that checkpoint file or run directory.
        overwrite: Replace a run directory that already has a checkpoint (instead of an error).
        device: "cpu", "cuda", "cuda:N" or None (CUDA when available); under torchrun cuda:LOCAL_RANK.
        amp: "auto" (bf16 autocast on CUDA, off on CPU), "bf16" or "off".
        scene: Registered scene of the stream source.
        pool: Stream: a fixed pool of exactly this many demos (the first successful ones of the
            seed, the same every run), or None for an endless stream of new demos.
        episodes: Dataset: use only the first N episodes (None: all).
        split: Stream: object split ("full", "left", "right"; None: "full").
        cameras: Stream: scene-camera distribution ("fixed", "wide", "grid", "heldout"; None: "fixed").
        res: Stream: image (width, height) [px] (None: 128 x 128).
        nworld: Stream: worlds simulated per batch (None: the source's default for the device).
        curriculum: Endless stream: viewpoint curriculum ("fixed", "wide", "linear", "adaptive"; see
            `policy.curriculum`), instead of a fixed `cameras` distribution. None: no curriculum.
        budget: Endless stream: stop simulating after this many accepted demos (then train on them). Unless
            `nworld` is given, the demos arrive spread over the first BUDGET_SPREAD of training (batches of
            `budget_nworld` worlds every `refresh` steps), so a curriculum's schedule shapes all of them and
            every run with the same budget sees its demos arrive at the same pace.
        ik_workers: Stream: IK worker processes (0: in the trainer's process).
        refresh: Endless stream: training steps between two simulated batches.
        progress: Show a tqdm progress bar (rank 0).
        overrides: Policy-config fields, e.g. {"grid": 16, "n_heights": 16, "chunk": 8, "backend": "warp",
            "backbone": {"name": "vit"}}. views, image_size and gripper_values come from the data.
    """

    policy: str = "bind"
    source: str = "stream"
    steps: int = 20000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup: int = 500
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    seed: int = 0
    out: str | None = None
    log_every: int = 50
    ckpt_every: int = 2000
    resume: bool | str = False
    overwrite: bool = False
    device: str | None = None
    amp: str = "auto"
    scene: str = "cube"
    pool: int | None = None
    episodes: int | None = None
    split: str | None = None
    cameras: str | None = None
    res: tuple[int, int] | None = None
    nworld: int | None = None
    curriculum: str | None = None
    budget: int | None = None
    ik_workers: int = 1
    refresh: int = 50
    progress: bool = True
    overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        from bindgen.randomize import CAMERA_DISTRIBUTIONS, OBJECT_SPLITS
        from policy import POLICIES
        from policy.config import config_from_dict

        def bad(name: str, valid: str) -> ConfigError:
            return ConfigError(f"TrainConfig.{name} = {getattr(self, name)!r} is invalid: {valid}")

        if self.policy not in POLICIES:
            raise UnknownChoiceError("policy", self.policy, POLICIES)
        if not isinstance(self.source, str) or not self.source:
            raise bad("source", "expected 'stream' or a dataset directory")
        if self.source != "stream" and not Path(self.source).is_dir():
            raise ConfigError(f"source {self.source!r} is neither 'stream' nor an existing dataset directory")
        for name in ("steps", "batch_size", "log_every", "refresh"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 1:
                raise bad(name, "expected an integer >= 1")
        for name in ("warmup", "seed", "ckpt_every", "ik_workers"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 0:
                raise bad(name, "expected an integer >= 0")
        if not _is_num(self.lr) or self.lr <= 0:
            raise bad("lr", "expected a finite number > 0")
        for name in ("weight_decay", "grad_clip"):
            if not _is_num(getattr(self, name)) or getattr(self, name) < 0:
                raise bad(name, "expected a finite number >= 0")
        if not _is_num(self.min_lr_ratio) or not 0 <= self.min_lr_ratio <= 1:
            raise bad("min_lr_ratio", "expected a number in [0, 1]")
        if self.out is not None and (not isinstance(self.out, str) or not self.out):
            raise bad("out", "expected a directory path or None")
        if not (isinstance(self.resume, bool) or (isinstance(self.resume, str) and self.resume)):
            raise bad("resume", "expected true, false or a checkpoint path")
        if isinstance(self.resume, str) and not Path(self.resume).exists():
            raise ConfigError(f"resume={self.resume!r}: no such checkpoint file or run directory")
        if self.device is not None and not (self.device in ("cpu", "cuda") or (
                isinstance(self.device, str) and self.device.startswith("cuda:") and self.device[5:].isdigit())):
            raise bad("device", "expected cpu, cuda, cuda:N or None (auto)")
        choice("amp", self.amp, AMP_MODES)
        stream = self.source == "stream"
        for name in ("pool", "nworld", "budget"):
            v = getattr(self, name)
            if v is not None and (not _is_int(v) or v < 1):
                raise bad(name, "expected an integer >= 1 or None")
        if self.episodes is not None and (not _is_int(self.episodes) or self.episodes < 1):
            raise bad("episodes", "expected an integer >= 1 or None")
        if isinstance(self.res, list):
            self.res = tuple(self.res)
        if self.res is not None and not (isinstance(self.res, tuple) and len(self.res) == 2
                                         and all(_is_int(r) and r >= 8 for r in self.res)):
            raise bad("res", "expected (width, height) [px], each >= 8, or None")
        if self.split is not None:
            choice("split", self.split, OBJECT_SPLITS)
        if self.cameras is not None:
            choice("cameras", self.cameras, CAMERA_DISTRIBUTIONS)
        if self.curriculum is not None:
            from policy.curriculum import CURRICULA

            choice("curriculum", self.curriculum, CURRICULA)
        if stream:
            if self.episodes is not None:
                raise ConfigError("episodes applies to a dataset source; for source=stream use pool=N")
            if self.pool is not None and (self.curriculum is not None or self.budget is not None):
                raise ConfigError("curriculum and budget apply to the endless stream; pool=N fixes the demos (and "
                                  "their cameras) up front: drop pool or them")
            if self.curriculum is not None and self.cameras is not None:
                raise ConfigError(f"give either cameras={self.cameras} or curriculum={self.curriculum}, not both "
                                  f"(the curriculum picks the cameras)")
        else:
            given = [n for n in ("pool", "split", "cameras", "res", "nworld", "curriculum", "budget")
                     if getattr(self, n) is not None]
            if given:
                raise ConfigError(f"{', '.join(given)} apply to source=stream only; a dataset's demos, cameras and "
                                  f"image size are fixed when it is generated (use episodes=N to take fewer)")
        if not isinstance(self.overrides, dict):
            raise bad("overrides", "expected a dict of policy-config fields")
        for k in ("image_size", "gripper_values"):
            if k in self.overrides:
                raise ConfigError(f"policy override {k!r} is not allowed: it comes from the training data")
        config_from_dict(self.policy, self.overrides)  # unknown / bad policy fields fail here, before any data

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def stream(self) -> bool:
        return self.source == "stream"


# -------------------------------------------------------------------------------------------------
# Pieces of the run (each small; `train` below reads top to bottom)
# -------------------------------------------------------------------------------------------------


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
        torch.distributed.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo",
                                             **({"device_id": dev} if dev.type == "cuda" else {}))
    return Dist(rank, world, local, dev)


def default_run_dir(cfg: TrainConfig) -> Path:
    tag = "stream" if cfg.stream else Path(cfg.source).resolve().name
    return Path("runs") / f"{cfg.policy}-{tag}-seed{cfg.seed}"


def find_resume(cfg: TrainConfig, run_dir: Path) -> Path | None:
    """The checkpoint to resume from, or None for a fresh run (raises if a fresh run would clobber one)."""
    last = run_dir / LAST
    if isinstance(cfg.resume, str):
        p = Path(cfg.resume)
        return p / LAST if p.is_dir() else p
    if cfg.resume:
        return last if last.is_file() else None
    if last.is_file() and not cfg.overwrite:
        raise OutputExistsError(f"run directory {run_dir} already has a checkpoint; pass resume=true to continue it "
                                f"or overwrite=true to start over")
    return None


def check_resumable(saved: dict[str, Any] | None, cfg: TrainConfig, ckpt_path: Path) -> None:
    """ConfigError naming every field where the checkpoint's train config differs from `cfg`."""
    if saved is None:
        raise ConfigError(f"checkpoint {ckpt_path} was not written by the trainer (no train config); "
                          f"load it with policy.checkpoint.load_policy instead")
    now = cfg.to_dict()
    diff = [f"{k}: checkpoint {saved.get(k)!r} vs now {now[k]!r}" for k in now
            if k not in RESUMABLE_CHANGES and json_safe(saved.get(k)) != json_safe(now[k])]
    if diff:
        raise ConfigError(f"cannot resume from {ckpt_path}: it was trained with a different config ("
                          + "; ".join(diff) + "); use another out= or overwrite=true")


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
        cameras = cfg.cameras or "fixed"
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
        cameras = cfg.cameras or ("fixed" if cfg.curriculum in (None, "fixed") else "wide")  # widest seen
        return {"scene": cfg.scene, "split": cfg.split or "full", "cameras": cameras,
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


# -------------------------------------------------------------------------------------------------
# The training loop
# -------------------------------------------------------------------------------------------------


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


def train(cfg: TrainConfig, source=None) -> Path:
    """Trains `cfg.policy` on `cfg.source` (see module docstring); returns the run directory.

    Args:
        cfg: The run.
        source: Optional prebuilt source matching `cfg` (e.g. one stream shared by several benchmark
            runs); it is used as is (its sampler state restored on resume) and left open.
    """
    from bindgen.dataset import _mkdirs
    from policy import make_policy
    from policy.config import config_from_dict, config_to_dict

    dist = setup_distributed(cfg.device)
    run_dir = Path(cfg.out) if cfg.out else default_run_dir(cfg)
    if isinstance(cfg.resume, str) and not cfg.out:
        run_dir = Path(cfg.resume) if Path(cfg.resume).is_dir() else Path(cfg.resume).parent
    own_source = source is None
    stop = StopSignal()
    created: list[Path] = []
    try:
        stop.__enter__()
        # ---- resume? ----------------------------------------------------------------------------
        ckpt_path = find_resume(cfg, run_dir)
        ckpt = load_checkpoint(ckpt_path, map_location="cpu") if ckpt_path is not None else None
        start = 0
        if ckpt is not None:
            check_resumable(ckpt.get("train_config"), cfg, ckpt_path)
            start = int(ckpt["step"])
            if start >= cfg.steps:
                if dist.main:
                    print(f"{ckpt_path} is already at step {start} >= steps={cfg.steps}; nothing to do")
                return run_dir
        if dist.main:
            created = _mkdirs(run_dir)  # removed again if the run fails before writing anything there
            if ckpt is None:
                _clear_run(run_dir)
            else:
                _trim_metrics(run_dir / "metrics.jsonl", start)

        # ---- data and policy ----------------------------------------------------------------------
        torch.manual_seed(cfg.seed)
        base_cfg = config_from_dict(cfg.policy, cfg.overrides)
        chunk, stride = base_cfg.chunk, base_cfg.chunk_stride
        curriculum = build_curriculum(cfg, dist, ckpt)
        if own_source:
            source = build_source(cfg, dist, chunk, ckpt, curriculum, start, stride)
        elif source.chunk != chunk:
            raise ConfigError(f"the given source yields chunks of {source.chunk} actions, the policy predicts {chunk}")
        elif getattr(source, "stride", 1) != stride:
            raise ConfigError(f"the given source yields chunks {getattr(source, 'stride', 1)} frames apart, the "
                              f"policy's chunk_stride is {stride}")
        pcfg = adapt_policy_config(cfg, source)
        stats = _broadcast(source.stats(), dist)  # every rank normalizes with rank 0's shard stats
        pcfg, height_info = resolve_height_range(cfg, pcfg, source, stats, ckpt)
        # A checkpoint written before a config field existed has it at its default (config_from_dict fills it).
        old_pcfg = (config_to_dict(config_from_dict(ckpt.get("policy", cfg.policy), ckpt["policy_config"]))
                    if ckpt is not None else None)
        if ckpt is not None and json_safe(old_pcfg) != json_safe(config_to_dict(pcfg)):
            raise ConfigError(f"cannot resume from {ckpt_path}: its policy config differs from this data's "
                              f"({ckpt['policy_config']} vs {config_to_dict(pcfg)})")
        policy = make_policy(cfg.policy, pcfg, stats=stats).to(dist.device)
        if ckpt is not None:
            policy.load_state_dict(ckpt["model"])
        torch.manual_seed(cfg.seed + 1000 * dist.rank + start)  # per-rank dropout streams
        model = wrap_ddp(policy, dist) if dist.enabled else policy
        optimizer = make_optimizer(policy, cfg)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg))
        if ckpt is not None:
            optimizer.load_state_dict(ckpt["optimizer"])
            scheduler.load_state_dict(ckpt["scheduler"])
            extra = ckpt.get("extra") or {}
            rngs, samplers = extra.get("rng_states") or [], extra.get("sampler_states") or []
            same_world = len(rngs) == len(samplers) == dist.world_size
            set_rng_state(rngs[dist.rank] if same_world else ckpt["rng"])
            if same_world:  # else each rank keeps its fresh sampler seed
                source.generator.set_state(samplers[dist.rank])
        amp = cfg.amp == "bf16" or (cfg.amp == "auto" and dist.device.type == "cuda")
        autocast = (lambda: torch.autocast(dist.device.type, dtype=torch.bfloat16)) if amp else nullcontext
        train_dict = cfg.to_dict()
        if dist.main:
            write_text_atomic(run_dir / "config.json", json.dumps(json_safe(
                {"train": train_dict, "policy": cfg.policy, "policy_config": config_to_dict(pcfg),
                 "source": source.describe(), "height_range": height_info, "world_size": dist.world_size}),
                indent=2) + "\n")

        def curriculum_state():
            return json_safe(curriculum.state_dict()) if curriculum is not None else None

        def update_curriculum(step: int) -> None:
            """Adaptive curriculum: rank 0 evaluates the policy in closed loop, every rank takes its weights."""
            rec = None
            if dist.main:
                rec = curriculum.update(policy, step)
                if metrics_file is not None:
                    metrics_file.write(json.dumps(json_safe({"step": step, "curriculum": rec})) + "\n")
                    metrics_file.flush()
            curriculum.load_state_dict(_broadcast(curriculum_state(), dist))
            model.train()

        def checkpoint(step: int) -> None:
            states = _all_gather((rng_state(), source.generator.get_state()), dist)  # collective: all ranks
            if dist.main:
                save_checkpoint(run_dir / LAST, policy=policy, optimizer=optimizer, scheduler=scheduler, step=step,
                                train_config=train_dict,
                                extra={"source": json_safe(source.describe()), "data": json_safe(data_info(cfg)),
                                       "world_size": dist.world_size, "curriculum": curriculum_state(),
                                       "rng_states": [r for r, _ in states], "sampler_states": [g for _, g in states]})

        # ---- loop ---------------------------------------------------------------------------------
        bar = None
        if dist.main and cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=start, desc=f"train {cfg.policy}", dynamic_ncols=True)
        metrics_file = open(run_dir / "metrics.jsonl", "a") if dist.main else None  # noqa: SIM115
        params = [p for p in policy.parameters() if p.requires_grad]
        max_norm = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
        keys: list[str] | None = None
        window = None  # device-side sums of [loss, *logs, grad_norm] since the last log line
        n_window, t_window, last, done = 0, time.perf_counter(), {}, start
        model.train()
        for step in range(start, cfg.steps):
            batch = next(source)
            with autocast():
                loss, logs = model(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
            optimizer.step()
            scheduler.step()

            if keys is None:
                keys = ["loss"] + [k for k in logs if k != "loss"] + ["grad_norm"]
            vals = torch.stack([loss.detach().float()] + [logs[k].float() for k in keys[1:-1]] + [grad_norm.float()])
            window = vals if window is None else window + vals
            n_window += 1
            done = step + 1
            if bar is not None:
                bar.update(1)
            stopping = stop.signum is not None and not dist.enabled  # DDP: decided below, at a log step
            if done % cfg.log_every == 0 or done == cfg.steps:
                # the stop flag rides along (under DDP > 0 after the sum if any rank was signalled)
                window = torch.cat([window, window.new_tensor([float(stop.signum is not None)])])
                if dist.enabled:
                    torch.distributed.all_reduce(window)
                    window = window / dist.world_size
                *means, n_stop = (window / n_window).tolist()  # the one host sync of the window
                if n_stop > 0:
                    stopping = True
                    stop.signum = stop.signum or signal.SIGTERM
                now = time.perf_counter()
                last = {"step": done, **{k: v for k, v in zip(keys, means, strict=True)},
                        "lr": cfg.lr * lr_factor(done - 1, cfg),  # the LR of this step
                        "samples_per_s": n_window * cfg.batch_size * dist.world_size / max(now - t_window, 1e-9)}
                if metrics_file is not None:
                    metrics_file.write(json.dumps(last) + "\n")
                    metrics_file.flush()
                if bar is not None:
                    bar.set_postfix(loss=f"{last['loss']:.4f}", sps=f"{last['samples_per_s']:.0f}")
                window, n_window, t_window = None, 0, time.perf_counter()
            if curriculum is not None and curriculum.wants_update(done):
                update_curriculum(done)
                t_window = time.perf_counter() if n_window == 0 else t_window
            if (cfg.ckpt_every and done % cfg.ckpt_every == 0) or done == cfg.steps or stopping:
                checkpoint(done)
                t_window = time.perf_counter() if n_window == 0 else t_window
            if stopping:
                break
        if bar is not None:
            bar.close()
        if metrics_file is not None:
            metrics_file.close()
        if done < cfg.steps:
            raise Interrupted(f"{signal.Signals(stop.signum).name} at step {done} of {cfg.steps}; checkpoint "
                              f"{run_dir / LAST} saved; the same command with resume=true goes on from there",
                              stop.signum)

        # ---- summary -------------------------------------------------------------------------------
        ranks = _all_gather(_shard_info(source, dist, done, policy), dist)
        if dist.main:
            summary = {"run_dir": str(run_dir), "policy": cfg.policy, "steps": cfg.steps, "resumed_from": start,
                       "world_size": dist.world_size, "final": last, "ranks": ranks}
            write_text_atomic(run_dir / "summary.json", json.dumps(json_safe(summary)) + "\n")
        return run_dir
    except BaseException:
        for d in reversed(created):  # a bad source or policy option leaves no empty run directory behind
            try:
                d.rmdir()
            except OSError:  # not empty: the run wrote something there
                break
        raise
    finally:
        stop.__exit__()
        if own_source and source is not None:
            source.close()
        if dist.enabled and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


# -------------------------------------------------------------------------------------------------
# Command line: bindgen train key=value ...
# -------------------------------------------------------------------------------------------------


def _resume(s: str) -> bool | str:
    t = s.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    if not Path(s).exists():
        raise ConfigError(f"resume must be true, false or an existing checkpoint path, got {s!r}")
    return s


def _source(s: str) -> str:
    if s != "stream" and not Path(s).is_dir():
        raise ConfigError(f"source must be 'stream' or an existing dataset directory, got {s!r}")
    return s


def _views(s: str) -> tuple[str, ...]:
    v = tuple(x for x in s.split(",") if x)
    if not v:
        raise ConfigError(f"views must be comma-separated camera names, got {s!r}")
    return v


def _z_range(s: str) -> tuple[float, float]:
    parts = s.split(",")
    try:
        lo, hi = (float(p) for p in parts) if len(parts) == 2 else (None, None)
    except ValueError:
        lo = hi = None
    if lo is None or not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"z_range must be LO,HI in meters with LO < HI (e.g. 0,0.45), got {s!r}; "
                          "leave it out for the training data's range")
    return (lo, hi)


def train_options() -> dict:
    """The `bindgen train` keys: (option, where it goes: a TrainConfig field or an override path)."""
    from bindgen.options import (
        Option,
        boolean,
        device_name,
        int_in,
        nonneg_float,
        nonneg_int,
        one_of,
        positive_float,
        positive_int,
        resolution,
    )
    from bindgen.randomize import CAMERA_DISTRIBUTIONS, OBJECT_SPLITS
    from bindgen.types import MAX_SEED
    from policy import POLICIES
    from policy.config import BACKBONES, BETA_SCHEDULES, BIND_BACKENDS, NORMALIZATIONS, PREDICTIONS, QUERY_CONDITIONS
    from policy.curriculum import CURRICULA

    t = {  # key -> (Option, TrainConfig field)
        "policy": (Option(one_of("policy", tuple(POLICIES)), "bind", ", ".join(POLICIES)), "policy"),
        "source": (Option(_source, "stream", "stream or a dataset directory"), "source"),
        "steps": (Option(positive_int("steps"), 20000, "optimizer steps in total"), "steps"),
        "batch": (Option(positive_int("batch"), 64, "samples per step and rank"), "batch_size"),
        "lr": (Option(positive_float("lr"), 3e-4, "peak learning rate"), "lr"),
        "weight_decay": (Option(nonneg_float("weight_decay"), 0.01, "AdamW weight decay"), "weight_decay"),
        "warmup": (Option(nonneg_int("warmup"), 500, "linear warmup steps"), "warmup"),
        "min_lr_ratio": (Option(nonneg_float("min_lr_ratio"), 0.1, "final LR / lr (1: constant after warmup)"),
                         "min_lr_ratio"),
        "grad_clip": (Option(nonneg_float("grad_clip"), 1.0, "max grad norm (0: off)"), "grad_clip"),
        "seed": (Option(int_in("seed", 0, MAX_SEED), 0, "seed"), "seed"),
        "out": (Option(str, None, "run directory (default runs/POLICY-SOURCE-seedSEED)"), "out"),
        "device": (Option(device_name, None, "auto, cpu, cuda, cuda:N"), "device"),
        "amp": (Option(one_of("amp", AMP_MODES), "auto", "auto (bf16 on CUDA), bf16, off"), "amp"),
        "resume": (Option(_resume, False, "true, false or a checkpoint path"), "resume"),
        "overwrite": (Option(boolean("overwrite"), False, "replace an existing run"), "overwrite"),
        "log_every": (Option(positive_int("log_every"), 50, "steps between log lines"), "log_every"),
        "ckpt_every": (Option(nonneg_int("ckpt_every"), 2000, "steps between checkpoints (0: end)"), "ckpt_every"),
        "progress": (Option(boolean("progress"), True, "progress bar"), "progress"),
        "scene": (Option(str, "cube", "stream: scene"), "scene"),
        "pool": (Option(positive_int("pool"), None, "stream: fixed pool of N demos (default endless)"), "pool"),
        "episodes": (Option(positive_int("episodes"), None, "dataset: first N episodes"), "episodes"),
        "split": (Option(one_of("split", OBJECT_SPLITS), None, "stream: full, left, right"), "split"),
        "cameras": (Option(one_of("cameras", CAMERA_DISTRIBUTIONS), None, "stream: fixed, wide, grid, heldout"),
                    "cameras"),
        "res": (Option(resolution, None, "stream: image size N or WxH"), "res"),
        "nworld": (Option(positive_int("nworld"), None, "stream: worlds per simulated batch"), "nworld"),
        "curriculum": (Option(one_of("curriculum", CURRICULA), None, "endless stream: fixed, wide, linear, adaptive"),
                       "curriculum"),
        "budget": (Option(positive_int("budget"), None, "endless stream: demos to generate in all"), "budget"),
        "ik_workers": (Option(nonneg_int("ik_workers"), 1, "stream: IK processes"), "ik_workers"),
        "refresh": (Option(positive_int("refresh"), 50, "endless stream: steps per simulated batch"), "refresh"),
        # policy overrides (path into the policy config)
        "chunk": (Option(positive_int("chunk"), None, "actions per chunk"), ("chunk",)),
        "chunk_stride": (Option(positive_int("chunk_stride"), None, "frames between a chunk's actions (default 1)"),
                         ("chunk_stride",)),
        "views": (Option(_views, None, "dataset: cameras to use, comma-separated"), ("views",)),
        "normalization": (Option(one_of("normalization", NORMALIZATIONS), None, "mean_std, min_max"),
                          ("normalization",)),
        "backbone": (Option(one_of("backbone", BACKBONES), None, "cnn or vit"), ("backbone", "name")),
        "vit_model": (Option(str, None, "timm model name"), ("backbone", "vit_model")),
        "pretrained_path": (Option(str, None, "local ViT weights"), ("backbone", "pretrained_path")),
        "grid": (Option(positive_int("grid"), None, "bind: P x P pixel grid per view"), ("grid",)),
        "heights": (Option(positive_int("heights"), None, "bind: candidate heights D"), ("n_heights",)),
        "backend": (Option(one_of("backend", BIND_BACKENDS), None, "bind: " + ", ".join(BIND_BACKENDS)),
                    ("backend",)),
        "query_cond": (Option(one_of("query_cond", QUERY_CONDITIONS), None, "bind: query conditioning"),
                       ("query_cond",)),
        "z_range": (Option(_z_range, None, "bind: candidate heights LO,HI [m] (default: the data's TCP z +-5 %)"),
                    ("z_range",)),
        "cam_margin": (Option(nonneg_float("cam_margin"), None, "bind: top plane this far below each camera [m]"),
                       ("cam_margin",)),
        "offset": (Option(boolean("offset"), None, "bind: sub-candidate offset regression"), ("offset",)),
        "scorer_amp": (Option(boolean("scorer_amp"), None, "bind: candidate MLP under autocast (bf16 on CUDA)"),
                       ("scorer_amp",)),
        "scorer_recompute": (Option(boolean("scorer_recompute"), None,
                                    "bind, backend=factored: recompute activations in the backward"),
                             ("scorer_recompute",)),
        "prediction": (Option(one_of("prediction", PREDICTIONS), None, "diffusion: x0 or epsilon"), ("prediction",)),
        "beta_schedule": (Option(one_of("beta_schedule", BETA_SCHEDULES), None,
                                 "diffusion: squaredcos_cap_v2 or linear"), ("beta_schedule",)),
        "diffusion_steps": (Option(positive_int("diffusion_steps"), None, "diffusion: training noise levels"),
                            ("train_steps",)),
        "infer_steps": (Option(positive_int("infer_steps"), None, "diffusion: DDIM steps per chunk"),
                        ("infer_steps",)),
    }
    return t


def config_from_words(words: list[str]) -> TrainConfig:
    """TrainConfig from `key=value` words (ConfigError naming the first bad option)."""
    from bindgen.options import parse_kv

    table = train_options()
    values = parse_kv("train", words, {k: o for k, (o, _) in table.items()})
    kwargs: dict[str, Any] = {}
    overrides: dict[str, Any] = {}
    for key, (_, dest) in table.items():
        v = values[key]
        if isinstance(dest, str):
            kwargs[dest] = v
        elif v is not None:
            d = overrides
            for part in dest[:-1]:
                d = d.setdefault(part, {})
            d[dest[-1]] = v
    return TrainConfig(**kwargs, overrides=overrides)


def cmd_train(words: list[str]) -> int:
    """`bindgen train key=value ...`: trains, prints the run directory and the final metrics as one JSON line."""
    from bindgen.options import print_options, wants_help

    if wants_help(words):
        return print_options("bindgen train key=value ...", {k: o for k, (o, _) in train_options().items()})
    cfg = config_from_words(words)
    run_dir = train(cfg)
    if int(os.environ.get("RANK", "0")) == 0:
        summary = run_dir / "summary.json"
        final = json.loads(summary.read_text()) if summary.is_file() else {"run_dir": str(run_dir)}
        print(f"run directory: {run_dir}")
        print(json.dumps(final))
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m policy.train key=value ...` (also under torchrun): `bindgen train` with its error handling."""
    import sys

    from bindgen.cli import main as bindgen_main

    return bindgen_main(["train", *(sys.argv[1:] if argv is None else argv)])


__all__ = ["StopSignal", "TrainConfig", "train", "cmd_train", "config_from_words", "lr_factor", "main"]

if __name__ == "__main__":
    raise SystemExit(main())
