"""Runs here, on the CPU, the evaluations a device call had no time for (developer tooling).

    python3 dev/device/evals_here.py /tmp/rN/q /work/.device/N [--only NAME ...] [--jobs 2] [--dry-run]

Q: the returned queue folder (its studies' `cells/CELL/partial.json`: a cell trained, its evaluations partly
made, `policy.study.run_cell`); CKPTS: the folder of the call's files, with the weights-only checkpoints
`gpu_queue.py --ckpt-mib` brought back (`ck-FOLDER-...-CELL.pt`). For every partial cell with its checkpoint,
every evaluation its record's commands name and its results lack runs with the study's own words, but
`ckpt=` the returned weights, `out=` beside the cell's record and `device=cpu`; its result goes into the
record (`evaluated_here`: which evaluations, on what), and a cell with all of them gets its `cell.json`, so
`collect.py` and the study's tables read it as any finished cell. The same cell's evaluations on the GPU and
here use the same episodes (seed, split, cameras): only the device differs, recorded per evaluation.
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import shutil
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from gpu_queue import ck_name  # noqa: E402

from bindgen.outdir import write_text_atomic  # noqa: E402
from policy.study import eval_result  # noqa: E402


def _words(command: str, ckpt: Path, out: Path) -> list[str]:
    """`just eval k=v ...` of a record -> bindgen eval's words with ckpt=, out= and device= replaced."""
    words = shlex.split(command)[2:]
    keep = [w for w in words if w.split("=", 1)[0] not in ("ckpt", "out", "device")]
    return [f"ckpt={ckpt}", f"out={out}", *keep, "device=cpu"]


def plan(q: Path, ckpts: Path, only: list[str] | None) -> list[tuple[Path, str, list[str]]]:
    """(cell folder, evaluation name, words) of every evaluation to run, servo ones last (as the study orders)."""
    todo = []
    for partial in sorted(q.glob("**/cells/*/partial.json")):
        cdir = partial.parent
        rec = json.loads(partial.read_text())
        ck = ckpts / ck_name(cdir.relative_to(q))
        if not ck.is_file() or "commands" not in rec:
            continue
        for key, cmd in rec["commands"].items():
            name = key.removeprefix("eval_")
            if key == "train" or name in rec["results"] or (only and name not in only):
                continue
            todo.append((cdir, name, _words(cmd, ck, cdir / f"eval-{name}")))
    return sorted(todo, key=lambda t: t[1].endswith("servo"))


def run_one(cdir: Path, name: str, words: list[str]) -> int:
    out = cdir / f"eval-{name}"
    if (out / "summary.json").is_file():  # an earlier try's, finished but not merged (stopped right then)
        return 0
    if out.exists():  # an earlier try's, stopped part-way: eval refuses an existing out=
        shutil.rmtree(out)
    with open(cdir / f"eval-{name}-here.log", "w") as log:
        return subprocess.call([sys.executable, "-m", "bindgen.cli", "eval", *words], stdout=log,
                               stderr=subprocess.STDOUT)


def merge(cdir: Path, name: str, where: str) -> bool:
    """The evaluation's result into the cell's record; cell.json once every evaluation is there."""
    path = cdir / "partial.json"
    rec = json.loads(path.read_text())
    rec["results"][name] = eval_result(cdir / f"eval-{name}")
    rec.setdefault("evaluated_here", {})[name] = where
    evals = [k.removeprefix("eval_") for k in rec["commands"] if k != "train"]
    finished = all(e in rec["results"] for e in evals)
    if finished:
        rec.pop("partial", None)
        write_text_atomic(cdir / "cell.json", json.dumps(rec, indent=1, default=float))
        path.unlink()
    else:
        write_text_atomic(path, json.dumps(rec, indent=1, default=float))
    return finished


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("q", type=Path)
    ap.add_argument("ckpts", type=Path)
    ap.add_argument("--only", nargs="*", default=None, help="these evaluation names (e.g. full_servo)")
    ap.add_argument("--jobs", type=int, default=1, help="evaluations at once")
    ap.add_argument("--dry-run", action="store_true")
    a = ap.parse_args(argv)
    todo = plan(a.q, a.ckpts, a.only)
    for cdir, name, words in todo:
        print(f"{cdir.relative_to(a.q)} {name}: bindgen eval {' '.join(words)}")
    if a.dry_run or not todo:
        return 0
    where = f"CPU here ({platform.processor() or platform.machine()})"

    lock = threading.Lock()  # two evaluations of one cell never rewrite its record at once

    def one(t) -> int:
        cdir, name, _ = t
        rc = run_one(*t)
        print(f"{cdir.name} {name}: exit {rc}", flush=True)
        if rc == 0:
            with lock:
                if merge(cdir, name, where):
                    print(f"{cdir.name}: every evaluation made, cell.json written", flush=True)
        return rc

    with ThreadPoolExecutor(a.jobs) as pool:
        rcs = list(pool.map(one, todo))
    return 1 if any(rcs) else 0


if __name__ == "__main__":
    sys.exit(main())
