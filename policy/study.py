"""Studies, one command each: data scaling and viewpoint curricula (`just study data-scaling ...`).

A study is a list of cells; a cell is one training run plus its evaluations, each an ordinary
`bindgen train` / `bindgen eval` command (recorded verbatim, so every cell can be reproduced by hand).
Cells run as separate processes, `jobs` at a time on one device (small trainings share a GPU well).
A finished cell leaves `cells/NAME/cell.json` and is never recomputed; a killed study re-run with the
same command resumes: finished cells are read back, unfinished trainings continue from their last
checkpoint (`resume=true`).

Outputs in the study directory: `results.json`, `results.md` (tables, card, wall time, commands) and
figures (`data_scaling.png`, `viewpoint_heatmaps.png`), made from the cell records by `policy.study_report`.

Data scaling: for each policy x training-set size x seed, train on exactly the first N successful
demos of the seed (`source=stream pool=N`), evaluate in distribution on the same held-out episodes
(a fixed evaluation seed); plus the OOD-object cells (train `split=left`, evaluate on the mirrored
`split=right` and on `split=left`), on `ood_scenes` (default `cube_relative`, the paper's protocol: the
plate moves with the cube; `cube`, whose plate stays on the mirror line, is the harder variant).

Every evaluation runs under each of `protocols` (default both): "timed" (`eval-NAME`, the words as before)
and "servo" (`eval-NAME-servo`, the BIND reference's protocol, `policy.servo`); every table is written
for each. Extra `eval=` words that belong to one protocol only (episode_s, n_action_steps, last_action,
temporal_ensemble: timed; max_s, servo_tol, servo_ticks, servo_settle, servo_waypoints, servo_speed: servo) go to
that protocol's evaluations. A finished cell whose record lacks an evaluation (e.g. one made before the servo
protocol existed) gets that evaluation alone.

Viewpoint: for each policy x curriculum (fixed, wide, linear, adaptive), train from the endless stream
with the same demo budget and steps, evaluate on the 196-view grid (heatmap) and on random held-out
cameras from outside the training ranges (`cameras=heldout`).
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from bindgen.errors import ConfigError, Interrupted, choice
from bindgen.options import Option, boolean, parse_kv, positive_int, print_options, scene_name, wants_help
from bindgen.outdir import write_text_atomic
from bindgen.procs import PARENT_ENV
from policy.study_report import (
    aggregate_data_scaling,
    aggregate_viewpoint,
    eval_suffix,
    write_data_scaling,
    write_viewpoint,
)

STUDIES = ("data-scaling", "viewpoint")
PAPER_DEMOS = (3, 5, 10, 20, 30, 40, 50, 60, 70)


def _int_list(what: str):
    def parse(s: str) -> tuple[int, ...]:
        try:
            v = tuple(int(x) for x in s.split(",") if x)
        except ValueError:
            raise ConfigError(f"{what} must be comma-separated integers, got {s!r}") from None
        if not v or min(v) < 0:
            raise ConfigError(f"{what} must be comma-separated non-negative integers, got {s!r}")
        return v

    return parse


def _name_list(what: str, choices: tuple[str, ...]):
    def parse(s: str) -> tuple[str, ...]:
        v = tuple(x for x in s.split(",") if x)
        if not v:
            raise ConfigError(f"{what} must be a comma-separated list of {', '.join(choices)}; got {s!r}")
        for x in v:
            choice(what, x, choices)
        return v

    return parse


def _scene_list(what: str):
    def parse(s: str) -> tuple[str, ...]:
        v = tuple(dict.fromkeys(x for x in s.split(",") if x))
        if not v:
            raise ConfigError(f"{what} must be a comma-separated list of scenes, got {s!r}")
        return tuple(scene_name(x) for x in v)

    return parse


def _policies():
    from policy import POLICIES

    return tuple(POLICIES)


def _curricula():
    from policy.curriculum import CURRICULA

    return CURRICULA


STUDY_CONTROLLED = ("policy", "source", "pool", "seed", "split", "cameras", "steps", "batch", "res", "scene",
                    "device", "out", "resume", "overwrite", "progress", "curriculum", "budget", "refresh")
"""Training keys a study sets itself for every cell; `train=` may not override them."""


EVAL_CONTROLLED = ("ckpt", "out", "n", "seed", "split", "cameras", "device", "protocol")
"""Evaluation keys a study sets itself for every cell; `eval=` may not override them."""

PROTOCOL_KEYS = {"timed": ("episode_s", "n_action_steps", "last_action", "temporal_ensemble"),
                 "servo": ("max_s", "servo_tol", "servo_ticks", "servo_settle", "servo_waypoints", "servo_speed")}
"""`bindgen eval` keys that apply to one protocol only: an `eval=` word with one goes to that protocol's runs."""


def _extra_words(command: str, s: str, table: dict, controlled: tuple[str, ...]) -> tuple[str, ...]:
    """Extra `bindgen COMMAND` words for every cell, checked against the command's keys."""
    words = tuple(shlex.split(s))
    for w in words:
        k = w.split("=", 1)[0]
        if k in controlled:
            free = ", ".join(k for k in table if k not in controlled)
            raise ConfigError(f"{command}: {k!r} is set by the study for every cell; the keys {command}= may set: "
                              f"{free}")
    parse_kv(command, list(words), table)  # unknown keys and bad values fail here, before any cell runs
    return words


def _protocols():
    from policy.evaluate import PROTOCOLS

    return PROTOCOLS


def _eval_extra(s: str) -> tuple[str, ...]:
    """`eval="episode_s=12"`: extra `bindgen eval` words for every evaluation of every cell."""
    from policy.evaluate.cli import eval_options

    return _extra_words("eval", s, eval_options(), EVAL_CONTROLLED)


def _train_words(s: str) -> tuple[str, ...]:
    """`train="grid=48 heights=48"`: extra `bindgen train` words for every cell (an ablation of the model)."""
    from policy.train.cli import train_options

    return _extra_words("train", s, {k: o for k, (o, _) in train_options().items()}, STUDY_CONTROLLED)


COMMON = {
    "out": Option(str, None, "study directory (default: runs/study-KIND)"),
    "scene": Option(scene_name, "cube", "scene of every cell (cube_relative: plate placed relative to the cube)"),
    "steps": Option(positive_int("steps"), 3000, "training steps per cell"),
    "batch": Option(positive_int("batch"), 64, "training batch size"),
    "eval_n": Option(positive_int("eval_n"), 100, "evaluation episodes per cell and split"),
    "jobs": Option(positive_int("jobs"), 1, "cells trained at the same time"),
    "device": Option(str, "auto", "device for training and evaluation"),
    "res": Option(positive_int("res"), 128, "image size"),
    "dry_run": Option(boolean("dry_run"), False, "print the cells' commands and stop"),
    "grid_n": Option(positive_int("grid_n"), 196, "viewpoint-grid episodes per evaluation (196 = one per view)"),
    "train": Option(_train_words, (), 'extra training words for every cell, e.g. train="grid=48 heights=48"'),
    "eval": Option(_eval_extra, (), 'extra evaluation words for every evaluation, e.g. eval="episode_s=12"'),
    "protocols": Option(lambda s: _name_list("protocols", _protocols())(s), ("timed", "servo"),
                        "evaluation protocols of every evaluation: timed, servo (the BIND reference's) or both"),
}

DATA_SCALING_OPTIONS = {
    **COMMON,
    "policies": Option(lambda s: _name_list("policies", _policies())(s), ("bind", "act", "motion_tracks"),
                       "comma-separated policies"),
    "demos": Option(_int_list("demos"), PAPER_DEMOS, "comma-separated training-set sizes"),
    "seeds": Option(_int_list("seeds"), (0, 1, 2), "comma-separated seeds"),
    "ood": Option(boolean("ood"), True, "also the OOD-object cells (train left, evaluate right) at ood_demos"),
    "ood_demos": Option(positive_int("ood_demos"), 50, "training-set size of the OOD-object cells"),
    "ood_scenes": Option(_scene_list("ood_scenes"), ("cube_relative",), "comma-separated scenes of the "
                         "OOD-object cells (cube_relative: the paper's protocol; cube: the fixed plate, harder)"),
    "view_eval": Option(boolean("view_eval"), True,
                        "also evaluate the ood_demos in-distribution cells on the 196-view grid (OOD viewpoint)"),
}

VIEW_SIM_BATCHES = 16
"""A viewpoint cell's stream simulates a batch every steps / 16 training steps (the trainer's `refresh`), so
its demo budget, spread over the first 80 % of training, arrives in about 13 batches. Training waits for each
batch, and on a GPU a batch's time is set more by the episode's physics steps, run one after another, than by
its width (expected, not yet measured at these sizes). At the trainer's default, a batch of 3 worlds every 50
steps, eight cells on one H100 trained at 58 samples/s each in windows with a batch and 120 without
(docs/measurements/study-viewpoint-partial-h100-2026-12-21.jsonl)."""

VIEWPOINT_OPTIONS = {
    **COMMON,
    "policies": Option(lambda s: _name_list("policies", _policies())(s), ("bind", "act"), "comma-separated policies"),
    "curricula": Option(lambda s: _name_list("curricula", _curricula())(s), ("fixed", "wide", "linear", "adaptive"),
                        "comma-separated curricula"),
    "budget": Option(positive_int("budget"), 200, "demos generated per training run"),
    "seeds": Option(_int_list("seeds"), (0,), "comma-separated seeds"),
    "heldout_n": Option(positive_int("heldout_n"), 100, "held-out random cameras per cell"),
    "refresh": Option(positive_int("refresh"), None, "training steps between two simulated batches of a cell's "
                      f"stream (default: steps / {VIEW_SIM_BATCHES}; the budget arrives over the first 80 % "
                      "of training, so in about 13 batches)"),
}

EVAL_SEED = 10_000
"""Seed of every evaluation episode set (never a training seed), so all cells see the same episodes."""


@dataclass
class Cell:
    """One training run and its evaluations, as CLI words."""

    name: str
    meta: dict
    train: list[str]
    evals: dict[str, list[str]] = field(default_factory=dict)


def _common_train(v: dict, scene: str | None = None) -> list[str]:
    words = [f"steps={v['steps']}", f"batch={v['batch']}", f"res={v['res']}"]
    scene = scene or v["scene"]
    if scene != "cube":  # the evaluations read the scene from the checkpoint
        words.append(f"scene={scene}")
    if v["device"] != "auto":
        words.append(f"device={v['device']}")
    return words + list(v["train"])


def _eval_words(v: dict, n: int, protocol: str = "timed", **kw) -> list[str]:
    words = [f"n={n}", f"seed={EVAL_SEED}"] + [f"{k}={x}" for k, x in kw.items()]
    if v["device"] != "auto":
        words.append(f"device={v['device']}")
    other = [k for p, keys in PROTOCOL_KEYS.items() if p != protocol for k in keys]
    words += [w for w in v["eval"] if w.split("=", 1)[0] not in other]
    if protocol != "timed":  # the timed evaluations keep their words of before (finished cells stay finished)
        words.append(f"protocol={protocol}")
    return words


def _evals(v: dict, n: int, name: str, **kw) -> dict[str, list[str]]:
    """One evaluation per protocol: NAME (timed) and NAME-servo."""
    return {f"{name}{eval_suffix(p)}": _eval_words(v, n, p, **kw) for p in v["protocols"]}


def data_scaling_cells(v: dict) -> list[Cell]:
    cells = []
    for pol in v["policies"]:
        for n in v["demos"]:
            for s in v["seeds"]:
                cells.append(Cell(
                    name=f"{pol}-d{n}-s{s}", meta={"policy": pol, "demos": n, "seed": s, "split": "full"},
                    train=[f"policy={pol}", "source=stream", f"pool={n}", f"seed={s}", "split=full",
                           "cameras=fixed", *_common_train(v)],
                    evals={**_evals(v, v["eval_n"], "full", split="full", cameras="fixed"),
                           **(_evals(v, v["grid_n"], "grid", split="full", cameras="viewgrid")
                              if v["view_eval"] and n == v["ood_demos"] else {})}))
        if v["ood"]:
            for scene in v["ood_scenes"]:
                for s in v["seeds"]:
                    n = v["ood_demos"]
                    tag = "" if scene == v["scene"] else f"-{scene}"
                    cells.append(Cell(
                        name=f"{pol}-left-d{n}-s{s}{tag}",
                        meta={"policy": pol, "demos": n, "seed": s, "split": "left", "scene": scene},
                        train=[f"policy={pol}", "source=stream", f"pool={n}", f"seed={s}", "split=left",
                               "cameras=fixed", *_common_train(v, scene)],
                        evals={**_evals(v, v["eval_n"], "left", split="left", cameras="fixed"),
                               **_evals(v, v["eval_n"], "right", split="right", cameras="fixed")}))
    return cells


def viewpoint_study_cells(v: dict) -> list[Cell]:
    cells = []
    for pol in v["policies"]:
        for cur in v["curricula"]:
            for s in v["seeds"]:
                cells.append(Cell(
                    name=f"{pol}-{cur}-s{s}", meta={"policy": pol, "curriculum": cur, "seed": s,
                                                    "budget": v["budget"]},
                    train=[f"policy={pol}", "source=stream", f"curriculum={cur}", f"budget={v['budget']}",
                           f"refresh={v['refresh'] or max(1, v['steps'] // VIEW_SIM_BATCHES)}",
                           f"seed={s}", "split=full", *_common_train(v)],
                    evals={**_evals(v, v["grid_n"], "grid", split="full", cameras="viewgrid"),
                           **_evals(v, v["heldout_n"], "heldout", split="full", cameras="heldout"),
                           **_evals(v, v["eval_n"], "full", split="full", cameras="fixed")}))
    return cells


def _check_cells(cells: list[Cell]) -> None:
    """Every cell's training words build a valid config (e.g. train=grid=48 with policies=act fails here)."""
    from policy.config import config_from_dict
    from policy.train.cli import config_from_words

    for pol in dict.fromkeys(c.meta["policy"] for c in cells):
        try:
            cfg = config_from_words(next(c.train for c in cells if c.meta["policy"] == pol))
            config_from_dict(cfg.policy, cfg.overrides)
        except ConfigError as e:
            raise ConfigError(f"study cells of policy {pol!r}: {e}") from None


def _cmd(words: list[str]) -> list[str]:
    return [sys.executable, "-m", "bindgen.cli", *words]


def _shell(cmd: str, words: list[str]) -> str:
    return "just " + cmd + " " + " ".join(shlex.quote(w) for w in words)


def _atomic_json(path: Path, obj) -> None:
    write_text_atomic(path, json.dumps(obj, indent=1, default=float))


def run_cell(cell: Cell, root: Path, log, device: str = "", commit: str | None = None) -> dict:
    """Trains and evaluates one cell unless its cell.json exists (then reads it back).

    `device` (the card's name) and `commit` (the code's version, `code_version`) are recorded with the cell, so a
    study whose cells were run on different machines (its cells/*/cell.json carried from one to the next) says
    which card and which code produced each.

    The timed evaluations run before the servo ones (a servo evaluation costs several timed ones), and
    `partial.json` (cell.json's fields so far, "partial": true) is rewritten after the training and after every
    evaluation: a study stopped mid-cell leaves what it measured, and the same command on the same machine (the
    checkpoint still there) reuses those evaluations instead of repeating them. cell.json replaces it at the end."""
    cdir = root / "cells" / cell.name
    done = cdir / "cell.json"
    partial_path = cdir / "partial.json"
    run = cdir / "run"
    train_words = ["train", *cell.train, f"out={run}", "resume=true", "progress=false"]
    commands = {"train": _shell("train", train_words[1:])}
    eval_words = {name: ["eval", f"ckpt={run / 'last.pt'}", f"out={cdir / f'eval-{name}'}", *words]
                  for name, words in sorted(cell.evals.items(), key=lambda kv: kv[0].endswith(eval_suffix("servo")))}
    commands.update({f"eval_{name}": _shell("eval", ew[1:]) for name, ew in eval_words.items()})
    old = json.loads(done.read_text()) if done.is_file() else None
    if old is not None:
        # The same words, an earlier protocol: a servo evaluation made before servo_speed (the IK sent to each
        # waypoint at once) is made again, never mixed with the current protocol's
        made = old.get("results", {})
        stale = [n for n in eval_words if n in made and not same_servo(made[n], eval_words[n])]
        if stale:
            log(f"{cell.name}: {', '.join(stale)} ran under an earlier servo protocol (servo_speed): evaluating again")
            drop = {f"eval_{n}" for n in stale}
            old = {**old, "results": {k: v for k, v in made.items() if k not in stale},
                   "commands": {k: v for k, v in old["commands"].items() if k not in drop}}
    if old is not None and old["commands"]["train"] != commands["train"]:
        raise ConfigError(f"cell {cell.name} in {root} was trained with other options:\n  "
                          f"{old['commands']['train']}\nnot\n  {commands['train']}\n"
                          f"give the study another out= directory")
    if old is not None and old.get("train_config") is not None:
        # The same words, but what they mean may have changed since (a default, e.g. aug_shift_px 6 -> 3 on
        # 2026-12-24): the cell's record of its run's config says what it trained with.
        from policy.train.cli import config_from_words
        from policy.train.config import config_changes

        diff = config_changes(old["train_config"], config_from_words(train_words[1:]))
        if diff:
            raise ConfigError(f"cell {cell.name} in {root} was trained with a config its options no longer give ("
                              + "; ".join(diff) + "): a default has changed since; give the study another out= "
                              "directory")
    if old is not None and old["commands"] == commands:
        return old
    if old is not None and not (run / "last.pt").is_file():
        # Carried without its checkpoint (cell.json alone): an evaluation it lacks (e.g. the servo protocol's)
        # needs the model, so the cell is trained again and every evaluation is made from that training; results
        # of two trainings are never mixed in one record.
        missing = sorted(k for k in commands if old["commands"].get(k) != commands[k])
        log(f"{cell.name}: its record lacks {', '.join(missing)} and its checkpoint is not here: training it again")
        old = None
    if old is None and partial_path.is_file() and (run / "last.pt").is_file():
        # Stopped mid-cell on this machine: its evaluations were made from this checkpoint (they start only once
        # the training has finished), which the training below finds finished and leaves as it is.
        prev = json.loads(partial_path.read_text())
        if prev["commands"].get("train") == commands["train"]:
            old = prev
    # New, or trained with these options but evaluated otherwise (e.g. eval= or view_eval= changed): the
    # training is kept (resume=true finds it finished) and only the evaluations not made yet are run.
    cdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    _run(train_words, cdir / "train.log", cell.name)
    t_train = time.perf_counter() - t0
    results = {}
    train_summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else None
    # the run's own train config (every field, defaults resolved), so a later study can tell whether the same
    # words still mean the same run
    run_config = run / "config.json"
    train_config = json.loads(run_config.read_text()).get("train") if run_config.is_file() else None
    # the training's own wall time, summed over the calls a resumed cell took (the timer above sees the last); the
    # total then counts that training whole, plus the evaluations (this call's and any kept)
    summed = (train_summary or {}).get("train_seconds")
    train_s = summed if summed is not None else (t_train if old is None else old["seconds"]["train"])
    if old is not None:
        before = old["seconds"]["total"]
    else:
        before = max(0.0, summed - t_train) if summed is not None else 0.0

    def record() -> dict:
        rec = {"name": cell.name, "meta": cell.meta, "device": device if old is None else old.get("device", device),
               "commit": commit if old is None else old.get("commit"), "commands": commands, "results": results,
               "seconds": {"train": train_s, "total": time.perf_counter() - t0 + before}}
        if train_summary is not None:
            rec["train"] = train_summary
        if train_config is not None:
            rec["train_config"] = train_config
        return rec

    _atomic_json(partial_path, {**record(), "partial": True})
    for name, ew in eval_words.items():
        key = f"eval_{name}"
        if old is not None and old["commands"].get(key) == commands[key] and name in old["results"]:
            results[name] = old["results"][name]
            continue
        _run(ew, cdir / f"eval-{name}.log", cell.name)
        results[name] = eval_result(cdir / f"eval-{name}")
        _atomic_json(partial_path, {**record(), "partial": True})
    final = record()
    _atomic_json(done, final)
    partial_path.unlink(missing_ok=True)
    log(f"done {cell.name} in {final['seconds']['total']:.0f} s")
    return final


class _Children:
    """The cells' running processes, so that a signal to the study reaches each of them exactly once.

    Cells run in their own sessions (a Ctrl-C or `timeout` hits the study alone, not its cells directly);
    the study forwards the signal, each training saves its current step and exits, and nothing new starts.
    A study killed outright (SIGKILL) takes its cells with it: they get SIGTERM from Linux
    (`bindgen.procs.follow_parent`).
    """

    def __init__(self):
        self.lock = threading.Lock()
        self.procs: set[subprocess.Popen] = set()
        self.signum: int | None = None

    def forward(self, signum: int) -> None:
        with self.lock:
            self.signum = signum
            for p in self.procs:
                p.send_signal(signum)

    def check(self, name: str) -> None:
        if self.signum is not None:
            raise Interrupted(f"{signal.Signals(self.signum).name}: cell {name} stopped (trainings keep their last "
                              f"step); the same command resumes the study", self.signum)

    def run(self, cmd: list[str], log_file, name: str = "new") -> int:
        with self.lock:
            self.check(name)
            p = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True,
                                 env={**os.environ, PARENT_ENV: str(os.getpid())})
            self.procs.add(p)
        try:
            return p.wait()
        finally:
            with self.lock:
                self.procs.discard(p)


CHILDREN = _Children()


def eval_result(out: Path) -> dict:
    """A cell's record of one evaluation: the summary.json `bindgen eval` wrote in `out`, with the grid's
    per-view progress when it evaluated a view grid."""
    doc = json.loads((out / "summary.json").read_text())
    return {**doc["summary"], "grid": doc.get("grid", {}).get("progress")}


def _run(words: list[str], log_path: Path, name: str) -> None:
    with open(log_path, "a") as f:
        rc = CHILDREN.run(_cmd(words), f, name)
    CHILDREN.check(name)
    if rc != 0:
        tail = log_path.read_text()[-1500:]
        raise ConfigError(f"cell {name}: `bindgen {' '.join(words[:1])}` failed (exit {rc}); "
                          f"log {log_path}:\n{tail}")


def same_servo(summary: dict, words: list[str]) -> bool:
    """Whether an evaluation's summary was made with the servo speed its words (`bindgen eval` words) give now: a
    timed one always; a servo one records `servo_speed` since it exists (a summary without it predates it: None)."""
    if summary.get("protocol") != "servo":
        return True
    from policy.evaluate.cli import eval_options

    want = parse_kv("eval", words[1:], eval_options())["servo_speed"] or None  # 0: at once, as `bindgen eval`
    return summary.get("servo_speed") == want


def code_version() -> str | None:
    """The code a cell runs: $BINDGEN_COMMIT when set (a copy of a checkout without its .git, e.g. a lent machine:
    the device queue sets it), else `git describe --always --dirty` of this checkout, else None."""
    if os.environ.get("BINDGEN_COMMIT"):
        return os.environ["BINDGEN_COMMIT"]
    try:
        out = subprocess.run(["git", "-C", str(Path(__file__).resolve().parents[1]), "describe", "--always", "--dirty",
                              "--abbrev=12"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return (out.stdout.strip() or None) if out.returncode == 0 else None


def _device_name(device: str) -> str:
    try:
        import torch

        if device != "cpu" and torch.cuda.is_available():
            return torch.cuda.get_device_name(0)
    except Exception:  # pragma: no cover
        pass
    import platform

    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def cmd_study(words: list[str]) -> int:
    if wants_help(words):
        print(f"usage: bindgen study {{{','.join(STUDIES)}}} key=value ...\n"
              "  (bindgen study KIND --help lists the keys of that study)")
        return 0
    if not words or "=" in words[0]:
        raise ConfigError(f"study: first word must be the study, one of {', '.join(STUDIES)}")
    kind = choice("study", words[0], STUDIES)
    options = DATA_SCALING_OPTIONS if kind == "data-scaling" else VIEWPOINT_OPTIONS
    if wants_help(words[1:]):
        return print_options(f"bindgen study {kind} key=value ...", options)
    v = parse_kv(f"study {kind}", words[1:], options)
    cells = data_scaling_cells(v) if kind == "data-scaling" else viewpoint_study_cells(v)
    _check_cells(cells)
    root = Path(v["out"] or f"runs/study-{kind}")
    if v["dry_run"]:
        for c in cells:
            print(c.name, _shell("train", c.train), *(_shell("eval", e) for e in c.evals.values()), sep="\n  ")
        return 0
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def log(msg):
        print(f"[study {kind} {time.perf_counter() - t0:7.0f} s] {msg}", flush=True)

    log(f"{len(cells)} cells, {v['jobs']} at a time, in {root}")
    device, commit = _device_name(v["device"]), code_version()
    from policy.train import StopSignal

    with StopSignal(on_signal=CHILDREN.forward), ThreadPoolExecutor(max_workers=v["jobs"]) as pool:
        records = list(pool.map(lambda c: run_cell(c, root, log, device, commit), cells))
    wall = time.perf_counter() - t0
    cards = Counter(r.get("device") or "unrecorded" for r in records)
    ran_on = "; ".join(f"{n} cells on {d}" for d, n in cards.most_common())
    codes = Counter(r.get("commit") or "unrecorded" for r in records)
    code = "; ".join(f"{n} cells at {c}" for c, n in codes.most_common())
    header = (f"# Study: {kind}\n\nThis invocation ran on {device}; {len(cells)} cells, {v['jobs']} at a time; "
              f"it took {wall:.0f} s (cells finished earlier were read back, not recomputed). Cells: {ran_on}. "
              f"Code: {code}."
              f"\n\nReproduce: `{_shell('study', list(words))}`")
    aggregate = aggregate_data_scaling if kind == "data-scaling" else aggregate_viewpoint
    aggs = {p: aggregate(records, p) for p in v["protocols"]}
    # "results": the first protocol's tables (the timed ones by default, as before protocols existed).
    _atomic_json(root / "results.json", {"study": kind, "options": {k: v[k] for k in v}, "device": device,
                                         "wall_s": wall, "results": next(iter(aggs.values())),
                                         "results_by_protocol": aggs, "cells": records})
    (write_data_scaling if kind == "data-scaling" else write_viewpoint)(root, aggs, records, header)
    log(f"wrote {root / 'results.md'}")
    return 0


