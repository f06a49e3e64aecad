"""`TrainConfig` (validated on construction), the run directory and the resume checks."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bindgen.errors import ConfigError, OutputExistsError, UnknownChoiceError, choice
from bindgen.options import is_int, is_number
from bindgen.outdir import json_safe
from bindgen.randomize import OBJECT_SPLITS, CameraSpec, camera_label, camera_record, camera_spec
from policy.checkpoint import LAST
from policy.train.augment import parse_augment

AMP_MODES = ("auto", "bf16", "off")
COMPILE_MODES = ("auto", "off", "default", "reduce-overhead", "max-autotune")
"""`compile=`: auto (`resolve_compile`), off, or a `torch.compile` mode (reduce-overhead adds CUDA graphs: no
launch cost per op)."""


def resolve_compile(mode: str, device, distributed: bool = False) -> str:
    """The `torch.compile` mode a run uses: `mode` itself, or for "auto" "reduce-overhead" (CUDA graphs) on a CUDA
    device whose torch has its inductor's GPU compiler (triton), else "off" (the CPU: the eager step is not
    launch-bound there, and the CPU build compiles C++ on first use; DDP: graphs around its gradient all-reduce
    are not measured here, so a multi-GPU run names its mode)."""
    if mode != "auto":
        return mode
    if distributed:
        return "off"
    import importlib.util

    import torch

    cuda = torch.device(device).type == "cuda"
    return "reduce-overhead" if cuda and importlib.util.find_spec("triton") is not None else "off"


MIX_ORDER_ENV = "TORCHINDUCTOR_MIX_ORDER_REDUCTION"


def compile_model(model, mode: str, **kwargs):
    """`torch.compile(model, mode=mode, **kwargs)` as a training run compiles its step (the trainer, the speed bench
    and the compile tests all call this): with inductor's mix-order reduction off, unless TORCHINDUCTOR_MIX_ORDER_
    REDUCTION is set in the environment (then inductor's own reading of it stands).

    Why: that fusion (two reductions of one tensor, along rows and along columns, in one GPU kernel; inductor's
    default since torch 2.10, GPU only) has silently miscomputed gradients, e.g. pytorch/pytorch#190796 (a conv
    bias beside a broadcast per-channel add, BIND's `view_embed` pattern) and #193061, whose fix (#193103) the
    torch 2.13 code here does not have. BIND's compiled factored step on an H200 (2026-12-24) gave `view_embed` a
    gradient 6 % off eager's under reduce-overhead; measured since (H200, torch 2.11): the same with the fusion off
    and on, and inductor without CUDA graphs matches, so the fusion is not that failure's cause (docs/kernels.md);
    it stays off as a guard against the bugs above. Inductor's global config: it holds for the process."""
    import os

    import torch

    if MIX_ORDER_ENV not in os.environ:
        import torch._inductor.config as inductor_config

        inductor_config.triton.mix_order_reduction = False
    return torch.compile(model, mode=mode, **kwargs)


RUN_FILES = ("config.json", "metrics.jsonl", "summary.json", LAST)
DEFAULT_RES = (128, 128)

# Train-config fields that may change between a checkpoint and its resumption (the rest must match).
RESUMABLE_CHANGES = ("steps", "out", "resume", "overwrite", "device", "log_every", "ckpt_every", "progress",
                     "amp", "ik_workers", "nworld", "refresh", "compile")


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
        amp: "auto" (bf16 autocast on CUDA, off on CPU), "bf16" or "off". On CUDA, mixed precision also
            runs the float32 matrix products autocast leaves on TF32 tensor cores (for the run's duration).
        scene: Registered scene of the stream source.
        pool: Stream: a fixed pool of exactly this many demos (the first successful ones of the
            seed, the same every run), or None for an endless stream of new demos.
        episodes: Dataset: use only the first N episodes (None: all).
        split: Stream: object split ("full", "left", "right"; None: "full").
        cameras: Stream: scene-camera spec (`bindgen.randomize.CameraSpec`; a name such as "wide" is resolved
            here, once; None: FIXED).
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
        compile: "auto" (default: "reduce-overhead" on CUDA where torch's inductor can run, "off" on the CPU and under
            DDP; `resolve_compile`), "off", or wrap the model in `torch.compile` with this mode (COMPILE_MODES; the
            first steps pay the compilation; "reduce-overhead" replays CUDA graphs, for a step bound by its launches).
            Measured on an H100 in one call (bench/policy_speed.py, B64, 2026-12-23): BIND factored + bf16 keep 19.4
            against 46.4 ms a step eager, ACT 4.2 against 11.6, Motion Tracks 4.3 against 12.6, diffusion 8.6 against
            35.2; a study cell trained that way beside an eager one scored level (88 / 66 against 84 / 70, loss 3.894
            against 3.887) at 1.74x its samples/s (docs/results.md). The evaluations run eager; checkpoints are the same
            either way.
        augment: Training-time image augmentation (`policy.train.augment`): a comma list of "shift" (random
            translations up to `aug_shift_px` with the intrinsics moved to match) and "color" (brightness,
            contrast and saturation jitter of up to `aug_color`), or "off". Default "shift,color" since
            2026-12-23: BIND, 50 demos, 4,000 steps (H100, docs/results.md), against the same seeds without it:
            in distribution 95.5 / 92.5 / 98.7 against 88.5 / 96.0 / 95.3 progress (timed), on the 196-view grid
            55.8 / 60.6 against 43.0 / 44.8 (seeds 1, 2), from 5 demos 69 / 63 against 57 / 46 (seeds 1, 2,
            4,000 steps, the earlier whole-chunk evaluation). The shift is what moves the scores: 3 seeds each
            (2026-12-23/24, timed; "off" on an H100, the others on an H200), in distribution / grid / OOD
            object (`cube_relative`'s mirrored half): "shift,color" 94.7 / 58.7 / 84.5, "color" 92.1 / 46.1 /
            92.1, "off" 93.3 / 44.8 / 93.5. Half the shift (`aug_shift_px` 3, the default since 2026-12-24,
            H200, 3 seeds) keeps both: 94.7 / 54.5 / 97.9 timed, 86.9 / 57.6 / 91.1 servo, the only measured
            setting that meets all three of issue 16's targets (timed).
            A checkpoint from before the field resumes as "off" (`EARLIER_DEFAULTS`).
        aug_shift_px: Largest shift [px of the training images]. 3 by default (6, DrQ's 4 at 84 px scaled to
            128 px, until 2026-12-24: +4 on the grid, -13 on the OOD object's mirrored half, docs/results.md).
        aug_color: Largest relative brightness / contrast / saturation change, in (0, 1).
        overrides: Policy-config fields, e.g. {"pixel_grid": 16, "n_heights": 16, "chunk": 8, "backend": "warp",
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
    cameras: CameraSpec | None = None
    res: tuple[int, int] | None = None
    nworld: int | None = None
    curriculum: str | None = None
    budget: int | None = None
    ik_workers: int = 1
    refresh: int = 50
    progress: bool = True
    compile: str = "auto"
    augment: str = "shift,color"
    aug_shift_px: int = 3
    aug_color: float = 0.2
    overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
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
            if not is_int(getattr(self, name), numpy=False) or getattr(self, name) < 1:
                raise bad(name, "expected an integer >= 1")
        for name in ("warmup", "seed", "ckpt_every", "ik_workers"):
            if not is_int(getattr(self, name), numpy=False) or getattr(self, name) < 0:
                raise bad(name, "expected an integer >= 0")
        if not is_number(self.lr, numpy=False) or self.lr <= 0:
            raise bad("lr", "expected a finite number > 0")
        for name in ("weight_decay", "grad_clip"):
            if not is_number(getattr(self, name), numpy=False) or getattr(self, name) < 0:
                raise bad(name, "expected a finite number >= 0")
        if not is_number(self.min_lr_ratio, numpy=False) or not 0 <= self.min_lr_ratio <= 1:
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
        choice("compile", self.compile, COMPILE_MODES)
        parse_augment(self.augment)
        if not is_int(self.aug_shift_px, numpy=False) or not 1 <= self.aug_shift_px <= 64:
            raise bad("aug_shift_px", "expected an integer number of pixels in [1, 64]")
        if not is_number(self.aug_color, numpy=False) or not 0 < self.aug_color < 1:
            raise bad("aug_color", "expected a number in (0, 1)")
        stream = self.source == "stream"
        for name in ("pool", "nworld", "budget"):
            v = getattr(self, name)
            if v is not None and (not is_int(v, numpy=False) or v < 1):
                raise bad(name, "expected an integer >= 1 or None")
        if self.episodes is not None and (not is_int(self.episodes, numpy=False) or self.episodes < 1):
            raise bad("episodes", "expected an integer >= 1 or None")
        if isinstance(self.res, list):
            self.res = tuple(self.res)
        if self.res is not None and not (isinstance(self.res, tuple) and len(self.res) == 2
                                         and all(is_int(r, numpy=False) and r >= 8 for r in self.res)):
            raise bad("res", "expected (width, height) [px], each >= 8, or None")
        if self.split is not None:
            choice("split", self.split, OBJECT_SPLITS)
        if self.cameras is not None:
            self.cameras = camera_spec(self.cameras)  # a name (old names too) -> its spec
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
                raise ConfigError(f"give either cameras={camera_label(self.cameras)} or curriculum={self.curriculum}, "
                                  f"not both (the curriculum picks the cameras)")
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
        d = dataclasses.asdict(self)
        d["cameras"] = None if self.cameras is None else camera_record(self.cameras)
        return d

    @property
    def stream(self) -> bool:
        return self.source == "stream"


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


EARLIER_DEFAULTS: dict[str, Any] = {"augment": "off"}
"""A TrainConfig field's value for a run whose saved config predates the field, where that is no longer the
field's default (augment: "off" until 2026-12-23)."""


def check_resumable(saved: dict[str, Any] | None, cfg: TrainConfig, ckpt_path: Path) -> None:
    """ConfigError naming every field where the checkpoint's train config differs from `cfg`."""
    if saved is None:
        raise ConfigError(f"checkpoint {ckpt_path} was not written by the trainer (no train config); "
                          f"load it with policy.checkpoint.load_policy instead")
    diff = config_changes(saved, cfg)
    if diff:
        raise ConfigError(f"cannot resume from {ckpt_path}: it was trained with a different config ("
                          + "; ".join(diff) + "); use another out= or overwrite=true")


def config_changes(saved: dict[str, Any], cfg: TrainConfig) -> list[str]:
    """`FIELD: checkpoint A vs now B` for every field (but RESUMABLE_CHANGES) where a run's saved train config
    (its checkpoint's, or a study cell's record of it) differs from `cfg`: what the run trained with, against what
    the same words mean now (a default may have changed since)."""
    from bindgen.randomize import OLD_CAMERA_NAMES
    from policy.config import model_fields, renamed_fields

    now = cfg.to_dict()
    # A field the checkpoint's config lacks did not exist when it trained: it trained with the behavior from
    # before the field (its first default, or EARLIER_DEFAULTS where the default has changed since).
    saved = {**{f.name: EARLIER_DEFAULTS.get(f.name, f.default) for f in dataclasses.fields(TrainConfig)
                if f.default is not dataclasses.MISSING}, **saved}
    # A run from before a rename: its policy-config keys and camera name under their current names; how the
    # policy computes (its COMPUTE_FIELDS, e.g. the scorer backend) may change on resume.
    if isinstance(saved.get("overrides"), dict):
        name = saved.get("policy", cfg.policy)
        saved = {**saved, "overrides": model_fields(name, renamed_fields(name, saved["overrides"]))}
    if isinstance(now.get("overrides"), dict):
        now = {**now, "overrides": model_fields(cfg.policy, now["overrides"])}
    if saved.get("cameras") in OLD_CAMERA_NAMES:
        saved = {**saved, "cameras": OLD_CAMERA_NAMES[saved["cameras"]]}
    return [f"{k}: checkpoint {saved.get(k)!r} vs now {now[k]!r}" for k in now
            if k not in RESUMABLE_CHANGES and json_safe(saved.get(k)) != json_safe(now[k])]
