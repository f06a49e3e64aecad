"""Command line: `bindgen COMMAND key=value ...` (what the justfile recipes call).

Every command takes `key=value` words only. Unknown keys, malformed words and bad values end with
one line on stderr naming the value and the valid choices, and exit status 2; nothing is written.

The commands are the table `COMMANDS`: the engine's (generate, view) here, the policy's (train, eval, study)
named "module:function" and imported only when run, so the engine imports no policy module. The option
parsers live in `bindgen.options`, which both sides import.
"""

from __future__ import annotations

import errno
import importlib
import json
import logging
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from bindgen.errors import BindgenError, ConfigError, Interrupted
from bindgen.options import (
    HELP_WORDS,
    Option,
    boolean,
    cameras,
    device_name,
    int_in,
    nonneg_int,
    one_of,
    parse_kv,
    positive_int,
    print_options,
    resolution,
    scene_name,
    split,
    wants_help,
)
from bindgen.procs import follow_parent
from bindgen.types import IMAGE_FORMATS, MAX_SEED

GENERATE_OPTIONS = {
    "scene": Option(scene_name, "cube", "registered scene"),
    "n": Option(positive_int("n"), 50, "number of successful demos to write"),
    "seed": Option(int_in("seed", 0, MAX_SEED), 0, "dataset seed (an int64)"),
    "nworld": Option(positive_int("nworld"), None, "parallel worlds (default: <= 64 on CPU, from free memory on GPU)"),
    "out": Option(str, None, "output dataset directory (default: data/SCENE)"),
    "split": Option(split, "full", "object positions: full, left, right"),
    "cameras": Option(cameras, "fixed", "scene camera: fixed, wide, viewgrid (the 14 x 14 viewpoints), heldout"),
    "res": Option(resolution, (128, 128), "image size N or WxH"),
    "device": Option(device_name, None, "auto, cpu, cuda, cuda:N"),
    "rerun": Option(str, None, "also log the first episodes to this .rrd file"),
    "overwrite": Option(boolean("overwrite"), False, "replace an existing output"),
    "ik": Option(one_of("ik", ("auto", "mink", "warp")), "auto",
                 "IK solver: auto (Warp IK on CUDA, mink on CPU), mink, warp"),
    "ik_workers": Option(nonneg_int("ik_workers"), 1, "mink IK worker processes"),
    "deterministic": Option(boolean("deterministic"), False, "mujoco-warp deterministic mode"),
    "textures": Option(boolean("textures"), True, "render the scene's textures"),
    "specular": Option(boolean("specular"), False, "render specular highlights (slower)"),
    "image_format": Option(one_of("image_format", IMAGE_FORMATS), "png",
                           "frames: png (lossless) or jpeg (lossy, ~2.7x cheaper to encode)"),
    "jpeg_quality": Option(int_in("jpeg_quality", 1, 95), 95, "JPEG quality 1..95 (image_format=jpeg)"),
}


def cmd_generate(words: list[str]) -> int:
    if wants_help(words):
        return print_options("bindgen generate key=value ...", GENERATE_OPTIONS)
    from bindgen.generate import GenerateConfig, generate

    v = parse_kv("generate", words, GENERATE_OPTIONS)
    out = Path(v["out"] or f"data/{v['scene']}")
    cfg = GenerateConfig(
        scene=v["scene"], n=v["n"], seed=v["seed"], nworld=v["nworld"], split=v["split"], cameras=v["cameras"],
        res=v["res"], device=v["device"], ik=v["ik"], ik_workers=v["ik_workers"], deterministic=v["deterministic"],
        textures=v["textures"], specular=v["specular"],
    )
    from bindgen.procs import sigterm_as_interrupt

    with sigterm_as_interrupt():  # SIGTERM (`timeout`, a scheduler) cleans up as Ctrl-C does; exit 143
        summary = generate(cfg, out, overwrite=v["overwrite"], rerun=v["rerun"], image_format=v["image_format"],
                           jpeg_quality=v["jpeg_quality"])
    d = summary.as_dict()
    rej = ", ".join(f"{k} {n}" for k, n in d["rejected"].items())
    print(f"wrote {d['written']} demos to {out} ({d['simulated']} simulated; rejected: {rej})")
    tm = summary.timing
    print(f"{d['seconds']:.1f} s: {d['demos_per_s']:.2f} demos/s, {d['images_per_s']:.0f} images/s "
          f"(simulation {summary.sim_seconds:.1f} s, IK {summary.ik_seconds:.1f} s; main thread: start-up and "
          f"first batch {tm['first_batch']:.1f} s, waiting for batches {tm['wait_batches']:.1f} s, writer "
          f"{tm['write_add']:.1f} s + {tm['write_close']:.1f} s to finish)")
    if v["rerun"]:
        print(f"rerun log: {v['rerun']} (open with: rerun {v['rerun']})")
    print(json.dumps({"summary": d}))
    return 0


VIEW_OPTIONS = {
    "path": Option(str, None, "dataset directory or .rrd file"),
    "rrd": Option(str, None, "where to write the .rrd when viewing a dataset (default: PATH/episodes.rrd)"),
    "episodes": Option(positive_int("episodes"), 4, "episodes to log from a dataset, one after another on the "
                                                     "step timeline (each shown alone)"),
    "episode": Option(nonneg_int("episode"), None, "log only this dataset episode (0-based; overrides episodes=)"),
    "spawn": Option(boolean("spawn"), True, "open the rerun viewer"),
}


def cmd_view(words: list[str]) -> int:
    import subprocess

    if wants_help(words):
        return print_options("bindgen view path=DIR|FILE.rrd [key=value ...]", VIEW_OPTIONS)
    v = parse_kv("view", words, VIEW_OPTIONS)
    if v["path"] is None:
        raise ConfigError("view: path=... is required (a dataset directory or a .rrd file)")
    if v["rrd"] is not None and Path(v["rrd"]).suffix != ".rrd":
        raise ConfigError(f"view: rrd must be a path ending in .rrd, got {v['rrd']!r}")
    path = Path(v["path"])
    if not path.exists():
        raise ConfigError(f"view: {str(path)!r} does not exist")
    rrd = path
    if path.is_dir():
        from bindgen.dataset import load_dataset
        from bindgen.viz import log_dataset

        rrd = Path(v["rrd"] or path / "episodes.rrd")
        store = load_dataset(path)
        if v["episode"] is not None:
            log_dataset(store, rrd, episodes=[v["episode"]])
            print(f"logged episode {v['episode']} of {len(store)} to {rrd}")
        else:
            log_dataset(store, rrd, max_episodes=v["episodes"])
            print(f"logged {min(v['episodes'], len(store))} episodes to {rrd}, one after another on the step timeline")
    elif path.suffix != ".rrd":
        raise ConfigError(f"view: path must be a dataset directory or a .rrd file, got {str(path)!r}")
    elif v["rrd"] is not None:
        raise ConfigError(f"view: rrd= names where a dataset's log goes; {str(path)!r} is already a .rrd file")
    if v["spawn"]:
        subprocess.run([sys.executable, "-m", "rerun", str(rrd)], check=False)
    return 0


Command = Callable[[list[str]], int]

COMMANDS: dict[str, Command | str] = {
    "generate": cmd_generate,
    "view": cmd_view,
    # The policy's commands, imported only when run ("module:function"), so `bindgen generate` imports no torch.
    "train": "policy.train:cmd_train",
    "eval": "policy.evaluate:cmd_eval",
    "study": "policy.study:cmd_study",
}
"""Every command: its function, or "module:function" for one imported when it runs."""


def register(name: str, fn: Command | str) -> None:
    """Adds a command: a function, or "module:function" imported when it runs."""
    COMMANDS[name] = fn


def _command(name: str) -> Command:
    fn = COMMANDS[name]
    if isinstance(fn, str):
        module, _, attr = fn.partition(":")
        fn = getattr(importlib.import_module(module), attr)
    return fn


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if not argv or argv[0] in HELP_WORDS:
        print(f"usage: bindgen COMMAND key=value ...   (bindgen COMMAND --help lists its keys)\n"
              f"commands: {', '.join(COMMANDS)}")
        return 0 if argv else 2
    cmd, words = argv[0], argv[1:]
    if cmd not in COMMANDS:
        print(f"error: unknown command {cmd!r}; valid commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    try:
        return _command(cmd)(words)
    except Interrupted as e:
        print(f"interrupted: {e}", file=sys.stderr)
        return 128 + e.signum
    except BindgenError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM where a command turns it into this (`bindgen.procs`)
        signum = getattr(e, "signum", signal.SIGINT)
        print(f"interrupted ({signal.Signals(signum).name}); nothing was written", file=sys.stderr)
        return 128 + signum
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        print(f"error: no space left on the file system ({e.filename or e}); free some space and run again",
              file=sys.stderr)
        return 2
    except RuntimeError as e:  # torch.OutOfMemoryError and torch.AcceleratorError are RuntimeErrors
        if not _out_of_memory(e):
            raise
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"error: out of GPU memory ({first}); other processes may hold the card (nvidia-smi lists them): "
              "free it, or lower batch= / nworld= / a study's jobs=, and run again", file=sys.stderr)
        return 2


def _out_of_memory(e: BaseException) -> bool:
    """Whether `e` is a device allocation failure (torch's OutOfMemoryError, or the CUDA runtime's
    cudaErrorMemoryAllocation raised as torch.AcceleratorError by whichever call met it)."""
    return type(e).__name__ == "OutOfMemoryError" or "out of memory" in str(e).lower()


if __name__ == "__main__":
    # Run the imported module's main, not __main__'s: `register` adds commands to `bindgen.cli`'s table.
    from bindgen.cli import main as _main

    follow_parent()
    sys.exit(_main())
