"""Studies, one command each: data scaling and viewpoint curricula (`just study data-scaling ...`).

A study is a list of cells; a cell is one training run plus its evaluations, each an ordinary
`bindgen train` / `bindgen eval` command (recorded verbatim, so every cell can be reproduced by hand).
Cells run as separate processes, `jobs` at a time on one device (small trainings share a GPU well).
A finished cell leaves `cells/NAME/cell.json` and is never recomputed; a killed study re-run with the
same command resumes: finished cells are read back, unfinished trainings continue from their last
checkpoint (`resume=true`).

Outputs in the study directory: `results.json`, `results.md` (tables, card, wall time, commands) and
figures (`data_scaling.png`, `viewpoint_heatmaps.png`).

Data scaling: for each policy x training-set size x seed, train on exactly the first N successful
demos of the seed (`source=stream pool=N`), evaluate in distribution on the same held-out episodes
(a fixed evaluation seed); plus the OOD-object cells (train `split=left`, evaluate on the mirrored
`split=right` and on `split=left`), on `ood_scenes` (default `cube_relative`, the paper's protocol: the
plate moves with the cube; `cube`, whose plate stays on the mirror line, is the harder variant).

Every evaluation runs under each of `protocols` (default both): "timed" (`eval-NAME`, the words as before)
and "servo" (`eval-NAME-servo`, the BIND reference's protocol, `policy.servo`); every table is written
for each. Extra `eval=` words that belong to one protocol only (episode_s, n_action_steps, last_action,
temporal_ensemble: timed; max_s, servo_tol, servo_ticks, servo_settle: servo) go to that protocol's evaluations. A
finished cell whose record lacks an evaluation (e.g. one made before the servo protocol existed) gets that
evaluation alone.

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
import warnings
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bindgen.errors import ConfigError, Interrupted, choice
from bindgen.options import Option, boolean, parse_kv, positive_int, print_options, scene_name, wants_help
from bindgen.outdir import write_text_atomic
from bindgen.procs import PARENT_ENV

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
                 "servo": ("max_s", "servo_tol", "servo_ticks", "servo_settle")}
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
    return {(name if p == "timed" else f"{name}-{p}"): _eval_words(v, n, p, **kw) for p in v["protocols"]}


def _suffix(protocol: str) -> str:
    return "" if protocol == "timed" else f"-{protocol}"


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


def run_cell(cell: Cell, root: Path, log, device: str = "") -> dict:
    """Trains and evaluates one cell unless its cell.json exists (then reads it back).

    `device` (the card's name) is recorded with the cell, so a study whose cells were run on different
    machines (its cells/*/cell.json carried from one to the next) says which card produced each."""
    cdir = root / "cells" / cell.name
    done = cdir / "cell.json"
    run = cdir / "run"
    train_words = ["train", *cell.train, f"out={run}", "resume=true", "progress=false"]
    commands = {"train": _shell("train", train_words[1:])}
    eval_words = {name: ["eval", f"ckpt={run / 'last.pt'}", f"out={cdir / f'eval-{name}'}", *words]
                  for name, words in cell.evals.items()}
    commands.update({f"eval_{name}": _shell("eval", ew[1:]) for name, ew in eval_words.items()})
    old = json.loads(done.read_text()) if done.is_file() else None
    if old is not None and old["commands"]["train"] != commands["train"]:
        raise ConfigError(f"cell {cell.name} in {root} was trained with other options:\n  "
                          f"{old['commands']['train']}\nnot\n  {commands['train']}\n"
                          f"give the study another out= directory")
    if old is not None and old["commands"] == commands:
        return old
    if old is not None and not (run / "last.pt").is_file():
        # Carried without its checkpoint (cell.json alone): an evaluation it lacks (e.g. the servo protocol's)
        # needs the model, so the cell is trained again and every evaluation is made from that training; results
        # of two trainings are never mixed in one record.
        missing = sorted(k for k in commands if old["commands"].get(k) != commands[k])
        log(f"{cell.name}: its record lacks {', '.join(missing)} and its checkpoint is not here: training it again")
        old = None
    # New, or trained with these options but evaluated otherwise (e.g. eval= or view_eval= changed): the
    # training is kept (resume=true finds it finished) and only the evaluations not made yet are run.
    cdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    _run(train_words, cdir / "train.log", cell.name)
    t_train = time.perf_counter() - t0
    results = {}
    for name, ew in eval_words.items():
        key = f"eval_{name}"
        if old is not None and old["commands"].get(key) == commands[key] and name in old["results"]:
            results[name] = old["results"][name]
            continue
        _run(ew, cdir / f"eval-{name}.log", cell.name)
        doc = json.loads((cdir / f"eval-{name}" / "summary.json").read_text())
        results[name] = {**doc["summary"], "grid": doc.get("grid", {}).get("progress")}
    record = {"name": cell.name, "meta": cell.meta, "device": device if old is None else old.get("device", device),
              "commands": commands, "results": results,
              "seconds": {"train": t_train if old is None else old["seconds"]["train"],
                          "total": time.perf_counter() - t0 + (0.0 if old is None else old["seconds"]["total"])}}
    train_summary = run / "summary.json"
    if train_summary.is_file():
        record["train"] = json.loads(train_summary.read_text())
        # the training's own wall time, summed over the calls a resumed cell took (the timer above sees the last);
        # the total then counts that training whole, plus the evaluations (this call's and any kept)
        summed = record["train"].get("train_seconds")
        if summed is not None:
            if old is None:
                record["seconds"]["total"] += max(0.0, summed - t_train)
            record["seconds"]["train"] = summed
    _atomic_json(done, record)
    log(f"done {cell.name} in {record['seconds']['total']:.0f} s")
    return record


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


def _run(words: list[str], log_path: Path, name: str) -> None:
    with open(log_path, "a") as f:
        rc = CHILDREN.run(_cmd(words), f, name)
    CHILDREN.check(name)
    if rc != 0:
        tail = log_path.read_text()[-1500:]
        raise ConfigError(f"cell {name}: `bindgen {' '.join(words[:1])}` failed (exit {rc}); "
                          f"log {log_path}:\n{tail}")


def _device_name(device: str) -> str:
    try:
        import torch

        if device != "cpu" and torch.cuda.is_available():
            return torch.cuda.get_device_name(0)
    except Exception:  # pragma: no cover
        pass
    import platform

    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def _ms(x) -> tuple[float, float]:
    a = np.asarray(x, dtype=np.float64)
    return float(a.mean()), float(a.std()) if len(a) > 1 else 0.0


def aggregate_data_scaling(records: list[dict], protocol: str = "timed") -> dict:
    """The data-scaling tables of one protocol: in_distribution[policy][demos], ood_object[policy][scene][split],
    ood_viewpoint[policy] (mean and std over seeds)."""
    x = _suffix(protocol)
    table: dict = {}
    ood: dict = {}
    for r in records:
        m, res = r["meta"], r["results"]
        if m["split"] == "full":
            table.setdefault(m["policy"], {}).setdefault(m["demos"], []).append(res["full" + x])
        else:
            scene = m.get("scene", "cube")  # cells recorded before ood_scenes ran on the study's scene
            d = ood.setdefault(m["policy"], {}).setdefault(scene, {"left": [], "right": []})
            d["left"].append(res["left" + x])
            d["right"].append(res["right" + x])

    def cell(summaries):
        p = _ms([s["mean_progress"] for s in summaries])
        sr = _ms([100 * s["success_rate"] for s in summaries])
        return {"progress_mean": p[0], "progress_std": p[1], "success_mean": sr[0], "success_std": sr[1],
                "seeds": len(summaries)}

    grid: dict = {}
    for r in records:
        if "grid" + x in r["results"]:
            grid.setdefault(r["meta"]["policy"], []).append(r["results"]["grid" + x])
    return {
        "in_distribution": {pol: {str(n): cell(v) for n, v in sorted(d.items())} for pol, d in table.items()},
        "ood_object": {pol: {sc: {k: cell(v) for k, v in sd.items() if v} for sc, sd in d.items()}
                       for pol, d in ood.items()},
        "ood_viewpoint": {pol: cell(v) for pol, v in grid.items()},
    }


def aggregate_viewpoint(records: list[dict], protocol: str = "timed") -> dict:
    """Per policy and curriculum, one entry per seed: grid, held-out and in-distribution (the fixed training
    camera) progress and success; `full_*` is None for a cell recorded before the in-distribution evaluation."""
    x = _suffix(protocol)
    out: dict = {}
    for r in records:
        m = r["meta"]
        g, h, f = r["results"]["grid" + x], r["results"]["heldout" + x], r["results"].get("full" + x)
        out.setdefault(m["policy"], {}).setdefault(m["curriculum"], []).append({
            "grid_progress": g["mean_progress"], "grid_success": 100 * g["success_rate"],
            "heldout_progress": h["mean_progress"], "heldout_success": 100 * h["success_rate"],
            "full_progress": None if f is None else f["mean_progress"],
            "full_success": None if f is None else 100 * f["success_rate"],
            "grid": g.get("grid"), "seed": m["seed"]})
    return out


def _fmt(c: dict) -> str:
    pm, ps, sm = c["progress_mean"], c["progress_std"], c["success_mean"]
    return f"{pm:.0f} ± {ps:.0f} / {sm:.0f}%" if c["seeds"] > 1 else f"{pm:.0f} / {sm:.0f}%"


PROTOCOL_TITLES = {"timed": "timed protocol (each waypoint at its time, episodes as long as the demos)",
                   "servo": "servo protocol (the BIND reference's: waypoints to 5 mm / 25 ticks, up to 30 s; "
                            "what the paper's numbers compare with)"}


def write_data_scaling(root: Path, aggs: dict[str, dict], records: list[dict], header: str) -> None:
    """results.md (every table once per protocol) and data_scaling.png from `aggs` (protocol -> aggregate)."""
    lines = [header]
    for protocol, agg in aggs.items():
        t = f" — {PROTOCOL_TITLES.get(protocol, protocol)}"
        pols = list(agg["in_distribution"])
        sizes = sorted({int(n) for d in agg["in_distribution"].values() for n in d})
        lines += ["", f"## In distribution: mean progress ± std over seeds / success{t}", "",
                  "| demos | " + " | ".join(pols) + " |", "| ---: |" + " ---: |" * len(pols)]
        for n in sizes:
            row = [(_fmt(agg["in_distribution"][p][str(n)]) if str(n) in agg["in_distribution"][p] else "not run")
                   for p in pols]
            lines.append(f"| {n} | " + " | ".join(row) + " |")
        if agg["ood_object"]:
            lines += ["", f"## OOD object position (trained on `left`, evaluated on the mirrored `right`){t}", "",
                      "| policy | scene | left (in dist.) | right (OOD) |", "| --- | --- | ---: | ---: |"]
            for p, by_scene in agg["ood_object"].items():
                for sc, d in by_scene.items():
                    lines.append(f"| {p} | {sc} | {_fmt(d['left']) if 'left' in d else '-'} | "
                                 f"{_fmt(d['right']) if 'right' in d else '-'} |")
        if agg["ood_viewpoint"]:
            lines += ["", f"## OOD viewpoint (trained on the fixed camera, evaluated on the 196-view grid){t}", "",
                      "| policy | grid |", "| --- | ---: |"]
            lines += [f"| {p} | {_fmt(c)} |" for p, c in agg["ood_viewpoint"].items()]
        lines += _stages_md(records, protocol)
    lines += _commands_md(records)
    (root / "results.md").write_text("\n".join(lines) + "\n")
    _plot_data_scaling(root / "data_scaling.png", aggs)


def _split_eval(name: str) -> tuple[str, str]:
    """An evaluation's record name -> (its name under the timed protocol, its protocol): "grid-servo" ->
    ("grid", "servo"); the timed protocol's names carry no suffix (`_evals`)."""
    for p in _protocols():
        if _suffix(p) and name.endswith(_suffix(p)):
            return name.removesuffix(_suffix(p)), p
    return name, "timed"


def _stages_md(records: list[dict], protocol: str) -> list[str]:
    """Where the episodes end: per cell (seeds pooled) and evaluation of `protocol`, the share of episodes that
    reached each stage of the scene's progress score and the share whose IK fell short of a predicted waypoint
    (`ik_unreachable`), as markdown lines; [] when no evaluation recorded its stages."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        group = r["name"].replace(f"-s{r['meta'].get('seed')}", "", 1)
        for ev, summ in r["results"].items():
            base, ev_protocol = _split_eval(ev)
            if summ.get("stage_rates") and ev_protocol == protocol:
                groups.setdefault((group, base), []).append(summ)
    if not groups:
        return []
    stages = list(dict.fromkeys(k for ss in groups.values() for s in ss for k in s["stage_rates"]))
    lines = ["", f"### Where the episodes end — {protocol}: share of episodes that reached each stage [%], "
                 "seeds pooled; IK short: episodes whose IK fell short of a predicted waypoint", "",
             "| cell | evaluation | seeds | " + " | ".join(stages) + " | IK short |",
             "| --- | --- | ---: |" + " ---: |" * (len(stages) + 1)]
    for (group, ev), ss in groups.items():
        rates = [f"{100 * np.mean([s['stage_rates'][k] for s in ss if k in s['stage_rates']]):.0f}"
                 if any(k in s["stage_rates"] for s in ss) else "-" for k in stages]
        short = 100 * np.mean([s.get("ik_unreachable", 0) / max(1, s.get("n", 1)) for s in ss])
        lines.append(f"| {group} | {ev} | {len(ss)} | " + " | ".join(rates) + f" | {short:.0f} |")
    return lines


def _commands_md(records: list[dict]) -> list[str]:
    """The exact commands of every cell, as markdown lines."""
    return ["", "## Commands", ""] + [
        f"- `{r['name']}`: `{r['commands']['train']}`; "
        + "; ".join(f"`{c}`" for k, c in r["commands"].items() if k != "train") for r in records]


def _plot_data_scaling(path: Path, aggs: dict[str, dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    styles = {"timed": "-", "servo": "--"}
    for protocol, agg in aggs.items():
        for i, (pol, d) in enumerate(agg["in_distribution"].items()):
            n = np.array(sorted(int(k) for k in d))
            m = np.array([d[str(k)]["progress_mean"] for k in n])
            s = np.array([d[str(k)]["progress_std"] for k in n])
            color = f"C{i}"
            ax.plot(n, m, styles.get(protocol, ":"), marker="o", color=color,
                    label=pol if len(aggs) == 1 else f"{pol} ({protocol})")
            ax.fill_between(n, m - s, m + s, alpha=0.15, color=color)
    ax.set_xlabel("training demos")
    ax.set_ylabel("mean progress (0-100)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def write_viewpoint(root: Path, aggs: dict[str, dict], records: list[dict], header: str) -> None:
    """results.md (the table once per protocol) and viewpoint_heatmaps.png (timed; viewpoint_heatmaps-servo.png)."""
    lines = [header]
    for protocol, agg in aggs.items():
        lines += ["", f"## Mean progress ± std over seeds / success: 196-view grid, held-out random cameras and "
                      f"the training camera — {PROTOCOL_TITLES.get(protocol, protocol)}", "",
                  "| policy | curriculum | seeds | grid mean | held-out mean | in-distribution |",
                  "| --- | --- | ---: | ---: | ---: | ---: |"]
        for pol, d in agg.items():
            for cur, runs in d.items():
                cols = [_fmt_runs(runs, k) for k in ("grid", "heldout", "full")]
                lines.append(f"| {pol} | {cur} | {len(runs)} | " + " | ".join(cols) + " |")
        lines += _stages_md(records, protocol)
    lines += _commands_md(records)
    (root / "results.md").write_text("\n".join(lines) + "\n")
    for protocol, agg in aggs.items():
        _plot_heatmaps(root / f"viewpoint_heatmaps{_suffix(protocol)}.png", agg)


def _fmt_runs(runs: list[dict], key: str) -> str:
    """`key`_progress / `key`_success over the seeds of one viewpoint row ("not run" where a seed lacks it)."""
    p, s = [r[f"{key}_progress"] for r in runs], [r[f"{key}_success"] for r in runs]
    if any(x is None for x in p):
        return "not run"
    pm, sm = _ms(p), _ms(s)
    return _fmt({"progress_mean": pm[0], "progress_std": pm[1], "success_mean": sm[0], "seeds": len(runs)})


def _plot_heatmaps(path: Path, agg: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bindgen.randomize import GRID_AZIMUTH_DEG, GRID_ELEVATION_DEG

    rows = [(pol, cur, runs) for pol, d in agg.items() for cur, runs in d.items() if runs[0].get("grid")]
    if not rows:
        return
    pols = list(dict.fromkeys(r[0] for r in rows))
    curs = list(dict.fromkeys(r[1] for r in rows))
    fig, axes = plt.subplots(len(pols), len(curs), figsize=(3.2 * len(curs), 3.0 * len(pols)), dpi=100,
                             squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for pol, cur, runs in rows:
        ax = axes[pols.index(pol), curs.index(cur)]
        ax.axis("on")
        with warnings.catch_warnings():  # cells no run visited stay NaN (blank)
            warnings.simplefilter("ignore", RuntimeWarning)
            g = np.nanmean([np.array([[np.nan if x is None else x for x in row] for row in r["grid"]], dtype=float)
                            for r in runs], axis=0)
        im = ax.imshow(g, origin="lower", vmin=0, vmax=100, cmap="viridis", aspect="auto",
                       extent=[*GRID_AZIMUTH_DEG, *GRID_ELEVATION_DEG])
        ax.set_title(f"{pol} / {cur}: {np.nanmean(g):.0f}", fontsize=9)
        ax.set_xlabel("azimuth offset [deg]", fontsize=8)
        ax.set_ylabel("elevation [deg]", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.8, label="progress")
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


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
    device = _device_name(v["device"])
    from policy.train import StopSignal

    with StopSignal(on_signal=CHILDREN.forward), ThreadPoolExecutor(max_workers=v["jobs"]) as pool:
        records = list(pool.map(lambda c: run_cell(c, root, log, device), cells))
    wall = time.perf_counter() - t0
    cards = Counter(r.get("device") or "unrecorded" for r in records)
    ran_on = "; ".join(f"{n} cells on {d}" for d, n in cards.most_common())
    header = (f"# Study: {kind}\n\nThis invocation ran on {device}; {len(cells)} cells, {v['jobs']} at a time; "
              f"it took {wall:.0f} s (cells finished earlier were read back, not recomputed). Cells: {ran_on}."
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


