"""`bindgen train key=value ...` (and `python -m policy.train`): the option table and the command."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from bindgen.errors import ConfigError
from policy.train.augment import parse_augment
from policy.train.config import AMP_MODES, COMPILE_MODES, TrainConfig
from policy.train.loop import train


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


def _augment(s: str) -> str:
    parse_augment(s)  # ConfigError naming the bad entry and the valid ones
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
        cameras,
        device_name,
        int_in,
        nonneg_float,
        nonneg_int,
        one_of,
        positive_float,
        positive_int,
        resolution,
    )
    from bindgen.randomize import OBJECT_SPLITS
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
        "compile": (Option(one_of("compile", COMPILE_MODES), "auto", "auto (CUDA graphs on CUDA, off on the CPU), "
                           "off or a torch.compile mode: default, reduce-overhead (+ CUDA graphs), max-autotune "
                           "(the first steps compile)"), "compile"),
        "augment": (Option(_augment, "shift,color", "a comma list of shift (intrinsics moved to match) and color, "
                                                    "or off"),
                    "augment"),
        "aug_shift_px": (Option(positive_int("aug_shift_px"), 3, "augment=shift: largest shift [px]"), "aug_shift_px"),
        "aug_color": (Option(nonneg_float("aug_color"), 0.2, "augment=color: largest relative change, in (0, 1)"),
                      "aug_color"),
        "scene": (Option(str, "cube", "stream: scene"), "scene"),
        "pool": (Option(positive_int("pool"), None, "stream: fixed pool of N demos (default endless)"), "pool"),
        "episodes": (Option(positive_int("episodes"), None, "dataset: first N episodes"), "episodes"),
        "split": (Option(one_of("split", OBJECT_SPLITS), None, "stream: full, left, right"), "split"),
        "cameras": (Option(cameras, None, "stream: fixed, wide, viewgrid, heldout"),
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
        "chunk_stride": (Option(positive_int("chunk_stride"), None,
                                "frames between a chunk's actions (default 2 for bind, 1 otherwise)"),
                         ("chunk_stride",)),
        "views": (Option(_views, None, "dataset: cameras to use, comma-separated"), ("views",)),
        "normalization": (Option(one_of("normalization", NORMALIZATIONS), None, "mean_std, min_max"),
                          ("normalization",)),
        "backbone": (Option(one_of("backbone", BACKBONES), None, "cnn or vit"), ("backbone", "name")),
        "vit_model": (Option(str, None, "timm model name"), ("backbone", "vit_model")),
        "pretrained_path": (Option(str, None, "local ViT weights"), ("backbone", "pretrained_path")),
        "pixel_grid": (Option(positive_int("pixel_grid"), None, "bind: P x P pixel grid per view"), ("pixel_grid",)),
        "grid": (Option(positive_int("grid"), None, "deprecated: pixel_grid", renamed_to="pixel_grid"),
                 ("pixel_grid",)),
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
        "scorer_deterministic": (Option(boolean("scorer_deterministic"), None,
                                        "bind, backend=factored: bit-reproducible backward on CUDA (slower)"),
                                 ("scorer_deterministic",)),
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
