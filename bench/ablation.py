"""BIND's fidelity levers, one `just study data-scaling` per lever against the earlier defaults (issue 16).

Each lever is one study directory `ROOT/LEVER` holding BIND cells (50 demos, one seed by default) trained with
the lever's extra words. `--jobs` trainings run at a time on one device: studies side by side, or one study's
cells side by side when there are fewer levers than jobs. Each study is resumable: the same command on the same
machine, or with the finished `cells/*/cell.json` carried to another one, goes on. Then the table is written
from the cell records: `ROOT/ablation.md` and `ROOT/ablation.json`, one row per lever, one column per
evaluation (in distribution, OOD object, OOD viewpoint, each protocol).

    python bench/ablation.py --root runs/ablation --device cuda --jobs 6          # every lever
    python bench/ablation.py --root runs/ablation --levers baseline tcp_query     # some
    python bench/ablation.py --root runs/ablation --table                         # only the table
    python bench/ablation.py --list

SIGTERM / Ctrl-C is forwarded once to the running studies (their trainings save their step), then the table
of what finished is written.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

COMMON = ["policies=bind", "demos=50", "seeds=0", "batch=32"]
"""Study words shared by every lever (the previous H100/H200 runs' setting)."""

EAGER = ["compile=off", "scorer_recompute=true"]
"""How every lever's cells trained before 2026-12-23 made the CUDA-graph step (and activations kept) the default:
each lever but `defaults_cgraph` names them, so its row reproduces its record."""

NO_AUG = ["augment=off"]
"""How every cell trained before 2026-12-23 (third session) made image augmentation the default: each lever but
`augment` and `defaults` names it, so its row reproduces its record."""

OLD = ["z_range=0,0.45", "cam_margin=0.05", "query_cond=gripper", "chunk_stride=1", "backend=torch", *EAGER,
       *NO_AUG]
"""The earlier defaults (before 2026-12-21's ablation picked today's): fixed heights 0-0.45 m, 5 cm below each
camera, queries from the gripper opening, consecutive frames, the torch scorer in float32, the eager step. Every
lever but `defaults_*` and `all*` starts from them, so each row changes one thing against the baseline whatever
today's defaults are."""


def _train(*words: str) -> list[str]:
    """OLD with `words` on top; a later word replaces an earlier one with the same key."""
    merged = {w.split("=", 1)[0]: w for w in (*OLD, *words)}
    return list(merged.values())


LEVERS: dict[str, dict] = {
    # name: study words (on top of COMMON and --study-words) and training words (train="...")
    "baseline": {"study": [], "train": _train(), "what": "the earlier defaults (backend torch, fixed heights)"},
    "factored": {"study": [], "train": _train("backend=factored", "scorer_amp=true"),
                 "what": "the factored scorer in bf16 (speed lever; its loss must track the baseline's)"},
    "height_data": {"study": [], "train": ["query_cond=gripper", "chunk_stride=1", "backend=torch", *EAGER, *NO_AUG],
                    "what": "heights from the data (TCP z +-5 %, 1 cm below cameras)"},
    "tcp_query": {"study": [], "train": _train("query_cond=tcp_global"), "what": "queries from the TCP's features"},
    "stride2": {"study": [], "train": _train("chunk_stride=2"), "what": "chunk of 8 waypoints 0.2 s apart"},
    "grid48": {"study": [], "train": _train("pixel_grid=48"), "what": "P = 48"},
    "grid56": {"study": [], "train": _train("pixel_grid=56"), "what": "P = 56 (the reference's)"},
    "lr_ref": {"study": [], "train": _train("lr=5e-5", "warmup=0", "min_lr_ratio=1", "weight_decay=0.0001"),
               "what": "the reference's AdamW 5e-5 constant, weight decay 1e-4"},
    "steps2x": {"study": [], "steps_factor": 2, "train": _train(), "what": "twice the steps"},
    "all": {"study": [], "train": ["backend=factored", "scorer_amp=true", "query_cond=tcp_global", "chunk_stride=2",
                                   *EAGER, *NO_AUG],
            "what": "the levers together (heights from the data, factored, TCP queries, stride 2)"},
    "all_grid56": {"study": [], "train": ["backend=factored", "scorer_amp=true", "scorer_recompute=false",
                                          "query_cond=tcp_global", "chunk_stride=2", "pixel_grid=56", "compile=off",
                                          *NO_AUG],
                   "what": "the levers together at P = 56 (factored scorer keeping its activations: 79 against "
                           "176 ms a B64 step recomputing, docs/kernels.md)"},
    "defaults_cgraph": {"study": [], "train": ["scorer_recompute=false", "compile=reduce-overhead", *NO_AUG],
                        "what": "the defaults of 2026-12-23 (second session): activations kept and the step in CUDA "
                                "graphs (torch.compile reduce-overhead: 15.97 against 38.05 ms a B64 step eager, H200 "
                                "2026-12-21), no augmentation"},
    "augment": {"study": [], "train": ["scorer_recompute=false", "compile=reduce-overhead", "augment=shift,color"],
                "what": "defaults_cgraph with random image shifts (intrinsics moved to match, up to 6 px) and color "
                        "jitter (20 %): today's defaults since 2026-12-23 (third session)"},
    "defaults": {"study": [], "train": [], "what": "today's defaults, whatever they are"},
    "augment_color": {"study": [], "train": ["augment=color"],
                      "what": "today's defaults with color jitter alone, no shifts (2026-12-23, fourth session: with "
                              "shifts the OOD-object half fell to 84.5 against 93.5 without augmentation, while the "
                              "grid rose to 58.7 from 44.8; is the shift the part that costs it?)"},
    "augment_shift3": {"study": [], "train": ["aug_shift_px=3"],
                       "what": "today's defaults with shifts of up to 3 px instead of 6 (2026-12-24, fifth session, "
                               "3 seeds, timed: color alone 92.1 / 46.1 / 92.1 in distribution / grid / OOD object, "
                               "shifts and color 94.7 / 58.7 / 84.5; does half the shift keep some of each?)"},
    "defaults_2x": {"study": [], "steps_factor": 2, "train": [],
                    "what": "today's defaults trained twice as long (2026-12-24: with augmentation the seeds' spread "
                            "widened, 77-94 on the OOD-object half against 93-94 without, and the weak seeds were "
                            "weaker on the half they trained on too; does an augmented run need more steps?)"},
    "defaults_eager": {"study": [], "train": [*EAGER, *NO_AUG],
                       "what": "2026-12-21's defaults (heights from the data, TCP queries, stride 2, backend auto: "
                               "factored in bf16 on CUDA, recomputing; the eager step); the row `defaults` of "
                               "bind-cgraph-check-h100-2026-12-23"},
}


def study_words(lever: str, root: Path, extra: list[str], steps: int, device: str, cell_jobs: int = 1) -> list[str]:
    """The lever's study command, `cell_jobs` of its cells at a time; later words replace earlier ones with the
    same key (COMMON < extra < lever)."""
    spec = LEVERS[lever]
    merged: dict[str, str] = {}
    steps *= spec.get("steps_factor", 1)  # steps2x: twice this run's --steps (its other rows' length)
    for w in [*COMMON, f"steps={steps}", f"device={device}", f"jobs={cell_jobs}", *extra, *spec["study"]]:
        merged[w.split("=", 1)[0]] = w
    words = ["study", "data-scaling", f"out={root / lever}", *merged.values()]
    if spec["train"]:
        words.append("train=" + " ".join(spec["train"]))
    return words


def run(levers: list[str], root: Path, extra: list[str], steps: int, device: str, jobs: int) -> None:
    """Runs the levers' studies, `jobs` trainings at a time on the device: min(jobs, levers) studies at once,
    each running jobs // that many of its cells at a time (the 3-seed headline is one study of 6 cells)."""
    pending, running = list(levers), {}
    cell_jobs = max(1, jobs // max(1, min(jobs, len(levers))))
    stopping = []

    def stop(signum, frame):
        if stopping:
            return
        stopping.append(signum)
        for p, _ in running.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    root.mkdir(parents=True, exist_ok=True)
    while pending or running:
        while pending and len(running) < jobs and not stopping:
            lever = pending.pop(0)
            words = study_words(lever, root, extra, steps, device, cell_jobs)
            (root / lever).mkdir(parents=True, exist_ok=True)
            log = open(root / lever / "study.log", "a")  # noqa: SIM115
            print(f"start {lever}: bindgen " + " ".join(shlex.quote(w) for w in words), flush=True)
            p = subprocess.Popen([sys.executable, "-m", "bindgen.cli", *words], stdout=log, stderr=subprocess.STDOUT,
                                 start_new_session=True)
            running[lever] = (p, time.time())
        if stopping:
            pending.clear()
        for lever, (p, t0) in list(running.items()):
            if p.poll() is not None:
                print(f"done {lever}: exit {p.returncode} after {time.time() - t0:.0f} s", flush=True)
                del running[lever]
        time.sleep(1.0)


def table(root: Path) -> dict:
    rows = {}
    for lever in LEVERS:
        for path in sorted((root / lever / "cells").glob("*/cell.json")):
            rec = json.loads(path.read_text())
            res = {k: {"progress": v["mean_progress"], "success": 100 * v["success_rate"],
                       "protocol": v.get("protocol", "timed")} for k, v in rec["results"].items()}
            rows.setdefault(lever, {})[rec["name"]] = {
                "results": res, "device": rec.get("device"),
                "train_s": round(rec["seconds"]["train"], 1),
                "final": {k: rec.get("train", {}).get("final", {}).get(k)
                          for k in ("loss", "loss_trans", "pos_err", "quant_err", "samples_per_s")}}
    cols = sorted({k for r in rows.values() for c in r.values() for k in c["results"]})
    lines = ["# BIND lever ablation", "", f"From `{root}/*/cells/*/cell.json` (bench/ablation.py). "
             "Mean progress / success rate [%] per evaluation; one seed.", "",
             "| lever | what | cell | card | " + " | ".join(cols) + " | train s | final loss | samples/s |",
             "| --- | --- | --- | --- | " + " | ".join("---:" for _ in cols) + " | ---: | ---: | ---: |"]
    for lever, cells in rows.items():
        for name, c in cells.items():
            vals = [f"{c['results'][k]['progress']:.0f} / {c['results'][k]['success']:.0f}" if k in c["results"]
                    else "-" for k in cols]
            fl, sps = c["final"]["loss"], c["final"]["samples_per_s"]
            lines.append(f"| {lever} | {LEVERS[lever]['what']} | {name} | {c['device']} | " + " | ".join(vals)
                         + f" | {c['train_s']:.0f} | {'-' if fl is None else f'{fl:.3f}'} | "
                         + f"{'-' if sps is None else f'{sps:.0f}'} |")
    (root / "ablation.md").write_text("\n".join(lines) + "\n")
    (root / "ablation.json").write_text(json.dumps(rows, indent=1))
    print("\n".join(lines))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=Path("runs/ablation"))
    ap.add_argument("--levers", nargs="+", default=list(LEVERS), choices=list(LEVERS))
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--jobs", type=int, default=4, help="studies at the same time")
    ap.add_argument("--study-words", default="", help='more study words for every lever, e.g. "eval_n=100"')
    ap.add_argument("--table", action="store_true", help="only write the table")
    ap.add_argument("--list", action="store_true")
    args = ap.parse_args()
    if args.list:
        for k, v in LEVERS.items():
            print(f"{k:10s} {v['what']}: study {v['study']} train {v['train']}")
        return 0
    if not args.table:
        run(args.levers, args.root, shlex.split(args.study_words), args.steps, args.device, args.jobs)
    table(args.root)
    return 0


if __name__ == "__main__":
    sys.exit(main())
