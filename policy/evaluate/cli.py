"""`bindgen eval key=value ...`: the option table, the checkpoint's training settings as defaults, the command."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from bindgen.errors import ConfigError
from bindgen.outdir import json_safe
from bindgen.randomize import GRID_SIZE, camera_spec
from policy.evaluate.config import DEFAULT_N, DEFAULT_SEED, IK_CHOICES, PROTOCOLS, EvalConfig
from policy.evaluate.execution import LAST_ACTION
from policy.evaluate.report import write_summary
from policy.evaluate.runner import evaluate
from policy.servo import SERVO_MAX_S, SERVO_SETTLE, SERVO_SPEED, SERVO_TICKS, SERVO_TOL

log = logging.getLogger(__name__)

def eval_options():
    from bindgen.options import (
        Option,
        cameras,
        device_name,
        int_in,
        nonneg_float,
        nonneg_int,
        one_of,
        positive_float,
        positive_int,
        scene_name,
        split,
    )
    from bindgen.types import MAX_SEED

    return {
        "ckpt": Option(str, None, "checkpoint file or run directory (required)"),
        "scene": Option(scene_name, None, "scene (default: the checkpoint's)"),
        "split": Option(split, None, "object split full|left|right (default: the checkpoint's training split)"),
        "cameras": Option(cameras, None, "fixed|wide|viewgrid|heldout (default: the checkpoint's training cameras)"),
        "n": Option(positive_int("n"), None, f"episodes (default {DEFAULT_N}; grid: {GRID_SIZE ** 2})"),
        "seed": Option(int_in("seed", 0, MAX_SEED), DEFAULT_SEED, "episode seed (must differ from the training seed)"),
        "nworld": Option(positive_int("nworld"), None, "parallel worlds (default: n, at most 64 CPU / 1024 GPU)"),
        "device": Option(device_name, None, "auto, cpu, cuda, cuda:N"),
        "out": Option(str, None, "output directory (default: RUN_DIR/eval-SPLIT-CAMERAS)"),
        "rerun": Option(str, None, "log the first episodes to this .rrd file"),
        "rerun_episodes": Option(positive_int("rerun_episodes"), 4, "episodes logged to rerun"),
        "n_action_steps": Option(positive_int("n_action_steps"), None, "frames executed per chunk (default: chunk)"),
        "last_action": Option(one_of("last_action", LAST_ACTION), "extrapolate", "after a chunk's last action: hold or "
                              "extrapolate"),
        "ik": Option(one_of("ik", IK_CHOICES), "mink", "IK solver: mink or warp"),
        "ik_workers": Option(positive_int("ik_workers"), 1, "mink IK processes"),
        "episode_s": Option(positive_float("episode_s"), None, "episode length [s] (default: the scene's, as "
                            "its demos)"),
        "temporal_ensemble": Option(nonneg_float("temporal_ensemble"), None, "ACT temporal ensembling with "
                                    "weight decay m, e.g. 0.01 (a chunk every frame; default off)"),
        "protocol": Option(one_of("protocol", PROTOCOLS), "timed", "timed (each waypoint at its time) or servo "
                           "(the BIND reference's: each waypoint to within servo_tol, at most servo_ticks ticks)"),
        "max_s": Option(positive_float("max_s"), SERVO_MAX_S, "servo: longest episode [s] (stops once succeeded)"),
        "servo_tol": Option(positive_float("servo_tol"), SERVO_TOL, "servo: waypoint reach distance [m]"),
        "servo_ticks": Option(positive_int("servo_ticks"), SERVO_TICKS, "servo: most control ticks per waypoint"),
        "servo_settle": Option(nonneg_int("servo_settle"), SERVO_SETTLE, "servo: ticks held at a reached waypoint "
                               "that closes the gripper (the reference's grasp_settle; 0: none)"),
        "servo_waypoints": Option(positive_int("servo_waypoints"), None, "servo: waypoints tracked per chunk before "
                                  "the next is predicted (default: all, the reference's)"),
        "servo_speed": Option(nonneg_float("servo_speed"), SERVO_SPEED, "servo: fastest the IK target approaches "
                              "a waypoint [m/s] (the reference's 1; 0: sent to it at once, as before 2026-12-24)"),
    }


def train_setting(meta: dict, key: str):
    """A setting of the training demos from `policy.checkpoint.load_policy`'s meta: meta["data"][key] (scene,
    split, cameras, res, seed of the demos), else meta["train_config"][key]; None when neither has it."""
    for section in ("data", "train_config"):
        sub = meta.get(section) if isinstance(meta, dict) else None
        if isinstance(sub, dict) and sub.get(key) is not None:
            return sub[key]
    return None


def _check_writable(out: Path) -> None:
    """ConfigError unless `out` is (or can be made) a writable directory; checked before evaluating."""
    p = out.absolute()
    while not p.exists():
        p = p.parent
    if not p.is_dir() or (p == out.absolute() and not out.is_dir()):
        raise ConfigError(f"eval: cannot write to {str(out)!r}: {str(p)!r} is not a directory")
    if not os.access(p, os.W_OK):
        raise ConfigError(f"eval: cannot write to {str(out)!r}: {str(p)!r} is not writable")


def cmd_eval(words: list[str]) -> int:
    """`bindgen eval ckpt=PATH [split= cameras= n= seed= nworld= device= out= rerun= n_action_steps= ik=]`."""
    from bindgen.options import parse_kv, print_options, wants_help

    if wants_help(words):
        return print_options("bindgen eval ckpt=PATH [key=value ...]", eval_options())
    v = parse_kv("eval", words, eval_options())
    if v["ckpt"] is None:
        raise ConfigError("eval: ckpt=PATH is required (a checkpoint written by `just train`)")
    ckpt = Path(v["ckpt"])
    if not ckpt.exists():
        raise ConfigError(f"eval: checkpoint {str(ckpt)!r} does not exist (give a checkpoint file or a run directory)")
    if v["rerun"] is not None and Path(v["rerun"]).suffix != ".rrd":
        raise ConfigError(f"eval: rerun must be a path ending in .rrd, got {v['rerun']!r}")
    if v["rerun"] is not None:  # a directory, or one that does not exist: refused before the evaluation
        from bindgen.preflight import check_rrd_path

        check_rrd_path(v["rerun"])
    import torch

    from policy.checkpoint import load_policy

    if v["device"] is not None:  # before loading anything onto it: one line, not torch's traceback
        from bindgen.preflight import check_device

        check_device(v["device"], torch_too=True)
    device = v["device"] or ("cuda" if torch.cuda.is_available() else "cpu")
    policy, meta = load_policy(ckpt, device)
    meta = meta or {}
    split = v["split"] or train_setting(meta, "split") or "full"
    cameras = v["cameras"]  # a CameraSpec, or None: the training cameras
    if cameras is None:
        trained = train_setting(meta, "cameras") or "fixed"
        if not isinstance(trained, str):  # a training camera schedule/distribution: the widest training one
            log.warning("the checkpoint trained on a custom camera distribution; evaluating on cameras=wide")
            trained = "wide"
        cameras = camera_spec(trained)
    train_seed = train_setting(meta, "seed")
    if train_seed is not None and int(train_seed) == v["seed"]:
        raise ConfigError(f"eval: seed={v['seed']} is the checkpoint's training seed (evaluation episodes would be "
                          f"training demos); pass another seed, e.g. seed={DEFAULT_SEED}")
    scene = v["scene"] or train_setting(meta, "scene") or "cube"
    cfg = EvalConfig(scene=scene, split=split, cameras=cameras, n=v["n"], seed=v["seed"], nworld=v["nworld"],
                     device=device, ik=v["ik"], ik_workers=v["ik_workers"], n_action_steps=v["n_action_steps"],
                     last_action=v["last_action"], rerun=v["rerun"], max_rerun_episodes=v["rerun_episodes"],
                     episode_s=v["episode_s"], temporal_ensemble=v["temporal_ensemble"], protocol=v["protocol"],
                     max_s=v["max_s"], servo_tol=v["servo_tol"], servo_ticks=v["servo_ticks"],
                     servo_settle=v["servo_settle"], servo_waypoints=v["servo_waypoints"],
                     servo_speed=v["servo_speed"] or None)
    run_dir = meta.get("run_dir")
    base = Path(run_dir) if isinstance(run_dir, str) and Path(run_dir).is_dir() else \
        (ckpt if ckpt.is_dir() else ckpt.parent)
    suffix = "-servo" if cfg.protocol == "servo" else ""
    out = Path(v["out"]) if v["out"] else base / f"eval-{split}-{cfg.cameras_name}{suffix}"
    _check_writable(out)
    result = evaluate(policy, cfg)
    result.summary["ckpt"] = str(ckpt)
    paths = write_summary(result, out)
    s = result.summary
    print(f"{s['policy']} on {s['n']} episodes (split {s['split']}, cameras {s['cameras']}, {s['protocol']}): progress "
          f"{s['mean_progress']:.1f}, success {100 * s['success_rate']:.0f}% -> {paths['summary.json']}"
          + (f", heatmap {paths['grid.png']}" if "grid.png" in paths else "")
          + (f", rerun {cfg.rerun}" if cfg.rerun else ""))
    print(json.dumps(json_safe({"summary": s, "out": str(out)})))
    return 0
