"""Command line: `bindgen COMMAND key=value ...` (what the justfile recipes call).

Every command takes `key=value` words only. Unknown keys, malformed words and bad values end with
one line on stderr naming the value and the valid choices, and exit status 2; nothing is written.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from bindgen.errors import BindgenError, ConfigError, Interrupted
from bindgen.types import IMAGE_FORMATS, MAX_SEED


@dataclass(frozen=True)
class Option:
    """One key of a command: a parser from the string value and a default (None: unset)."""

    parse: Callable[[str], object]
    default: object
    help: str


def _int_in(what: str, lo: int, hi: float, expected: str) -> Callable[[str], int]:
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            v = lo - 1
        if not lo <= v <= hi:
            raise ConfigError(f"{what} must be {expected}, got {s!r}")
        return v

    return parse


def positive_int(what: str) -> Callable[[str], int]:
    return _int_in(what, 1, math.inf, "a positive integer")


def nonneg_int(what: str) -> Callable[[str], int]:
    return _int_in(what, 0, math.inf, "a non-negative integer")


def int_in(what: str, lo: int, hi: int) -> Callable[[str], int]:
    return _int_in(what, lo, hi, f"an integer in [{lo}, {hi}]")


def _float_at_least(what: str, lo: float, strict: bool) -> Callable[[str], float]:
    rel = ">" if strict else ">="

    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and (v > lo if strict else v >= lo)):
            raise ConfigError(f"{what} must be a number {rel} {lo:g}, got {s!r}")
        return v

    return parse


def positive_float(what: str) -> Callable[[str], float]:
    return _float_at_least(what, 0.0, strict=True)


def nonneg_float(what: str) -> Callable[[str], float]:
    return _float_at_least(what, 0.0, strict=False)


def boolean(what: str) -> Callable[[str], bool]:
    def parse(s: str) -> bool:
        t = s.strip().lower()
        if t in ("1", "true", "yes", "on"):
            return True
        if t in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{what} must be true or false, got {s!r}")

    return parse


def one_of(what: str, choices: tuple[str, ...]) -> Callable[[str], str]:
    from bindgen.errors import choice

    return lambda s: choice(what, s, choices)


def resolution(s: str) -> tuple[int, int]:
    """'128' -> (128, 128); '160x120' -> (160, 120) (width x height)."""
    try:
        parts = [int(p) for p in s.lower().split("x")]
    except ValueError:
        raise ConfigError(f"res must be N or WxH in pixels (e.g. 128 or 160x120), got {s!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or not all(8 <= p <= 2048 for p in parts):
        raise ConfigError(f"res must be N or WxH with each in [8, 2048], got {s!r}")
    return parts[0], parts[1]


def device_name(s: str) -> str | None:
    if s == "auto":
        return None
    if s == "cpu" or s == "cuda" or (s.startswith("cuda:") and s[5:].isdigit()):
        return s
    raise ConfigError(f"device must be one of auto, cpu, cuda, cuda:N; got {s!r}")


HELP_WORDS = ("-h", "--help", "help")


def wants_help(words: list[str]) -> bool:
    """Whether a command's words ask for its help (the first word is -h, --help or help)."""
    return bool(words) and words[0] in HELP_WORDS


def print_options(usage: str, options: dict[str, Option]) -> int:
    """Prints a command's usage line, then each key with its default and what it does; returns 0."""
    print(f"usage: {usage}")
    for k, o in options.items():
        print(f"  {k}={o.default!r}: {o.help}")
    return 0


def parse_kv(command: str, words: list[str], options: dict[str, Option]) -> dict[str, object]:
    """Parses `key=value` words against `options`; returns every option (defaults filled)."""
    values: dict[str, object] = {k: o.default for k, o in options.items()}
    seen = set()
    for w in words:
        if "=" not in w:
            raise ConfigError(f"{command}: expected key=value, got {w!r}; valid keys: {', '.join(options)}")
        k, v = w.split("=", 1)
        if k not in options:
            raise ConfigError(f"{command}: unknown key {k!r}; valid keys: {', '.join(options)}")
        if k in seen:
            raise ConfigError(f"{command}: key {k!r} given twice")
        seen.add(k)
        values[k] = options[k].parse(v)
    return values


def _scene_name(s: str) -> str:
    from scenes import get_scene

    get_scene(s)  # raises UnknownChoiceError listing the scenes
    return s


def _cameras(s: str):
    from bindgen.randomize import CAMERA_DISTRIBUTIONS

    return one_of("cameras", CAMERA_DISTRIBUTIONS)(s)


def _split(s: str):
    from bindgen.randomize import OBJECT_SPLITS

    return one_of("split", OBJECT_SPLITS)(s)


GENERATE_OPTIONS = {
    "scene": Option(_scene_name, "cube", "registered scene"),
    "n": Option(positive_int("n"), 50, "number of successful demos to write"),
    "seed": Option(int_in("seed", 0, MAX_SEED), 0, "dataset seed (an int64)"),
    "nworld": Option(positive_int("nworld"), None, "parallel worlds (default: <= 64 on CPU, from free memory on GPU)"),
    "out": Option(str, None, "output dataset directory (default: data/SCENE)"),
    "split": Option(_split, "full", "object positions: full, left, right"),
    "cameras": Option(_cameras, "fixed", "scene camera: fixed, wide, grid, heldout"),
    "res": Option(resolution, (128, 128), "image size N or WxH"),
    "device": Option(device_name, None, "auto, cpu, cuda, cuda:N"),
    "rerun": Option(str, None, "also log the first episodes to this .rrd file"),
    "overwrite": Option(boolean("overwrite"), False, "replace an existing output"),
    "ik": Option(lambda s: one_of("ik", ("auto", "mink", "warp"))(s), "auto",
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


COMMANDS: dict[str, Callable[[list[str]], int]] = {"generate": cmd_generate, "view": cmd_view}


def register(name: str, fn: Callable[[list[str]], int]) -> None:
    """Adds a command (the policy package registers train, eval and study)."""
    COMMANDS[name] = fn


def _load_plugins():
    try:
        import policy.cli  # noqa: F401  (registers train/eval/study)
    except ModuleNotFoundError as e:  # policy package not installed or no CLI yet
        if e.name not in ("policy", "policy.cli"):
            raise


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    _load_plugins()
    if not argv or argv[0] in HELP_WORDS:
        print(f"usage: bindgen COMMAND key=value ...   (bindgen COMMAND --help lists its keys)\n"
              f"commands: {', '.join(COMMANDS)}")
        return 0 if argv else 2
    cmd, words = argv[0], argv[1:]
    if cmd not in COMMANDS:
        print(f"error: unknown command {cmd!r}; valid commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    try:
        return COMMANDS[cmd](words)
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


PARENT_ENV = "BINDGEN_PARENT_PID"
"""Set by a study for its cells' processes (they run in their own sessions, out of reach of a signal to the
study's process group): such a process gets SIGTERM when the study dies, also by SIGKILL."""


def follow_parent() -> None:
    """With `PARENT_ENV` set (to the parent's pid), asks Linux for SIGTERM when the parent dies
    (`PR_SET_PDEATHSIG`), so no cell outlives its study; a training then saves its step as on any SIGTERM.
    Linux sends it each time the thread that is the parent exits, so a multi-threaded parent dying can
    deliver it more than once. Elsewhere (not Linux, no libc) a no-op."""
    from bindgen.procs import set_pdeathsig

    pid = os.environ.get(PARENT_ENV)
    if not pid or not set_pdeathsig(signal.SIGTERM):
        return
    if os.getppid() != int(pid):  # the parent died before the request: too late for the kernel to tell
        os.kill(os.getpid(), signal.SIGTERM)


if __name__ == "__main__":
    # Run the imported module's main, not __main__'s: plugins register into `bindgen.cli`.
    from bindgen.cli import follow_parent as _follow_parent
    from bindgen.cli import main as _main

    _follow_parent()
    sys.exit(_main())
