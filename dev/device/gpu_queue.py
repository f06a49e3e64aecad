"""The device queue: on a warm GPU machine, runs the most valuable unfinished GPU work in priority order until
the call's time is nearly spent, then packs every result into $OUT (developer tooling, not the product).

    . dev/device/inst.sh && python3 dev/device/gpu_queue.py --budget 540 [--only NAME ...] [--skip NAME ...]

Jobs are listed in dev/device/jobs.py (name, estimated seconds, shell command, the file that marks it done).
A job whose marker already exists in the checkout (a record committed after an earlier call) is skipped; a job
whose estimate no longer fits the time left is skipped too (the next call takes it). Each job runs in its own
process session with its output in /tmp/q/NAME.log; SIGTERM (the call's limit, a `timeout`) is forwarded to
the running job once (studies and trainings save their step on it), then everything is packed: /tmp/q ->
$OUT/q.tgz, and the last lines of each log to stdout.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from jobs import JOBS  # noqa: E402

Q = Path("/tmp/q")
GRACE_S = 25  # left for a stopped job to save and for packing


class Runner:
    def __init__(self, deadline: float):
        self.deadline, self.child, self.stopping = deadline, None, False
        signal.signal(signal.SIGTERM, self._stop)
        signal.signal(signal.SIGINT, self._stop)

    def _stop(self, signum, frame) -> None:
        if self.stopping:
            return
        self.stopping = True
        if self.child is not None and self.child.poll() is None:
            os.killpg(self.child.pid, signal.SIGTERM)

    def run(self, name: str, cmd: str) -> int | None:
        log = open(Q / f"{name}.log", "w")  # noqa: SIM115
        # The checkout is not installed on the device: its root goes on the path of every job (a bench script's
        # sys.path[0] is bench/, so `import bindgen` would fail on a call that did not source inst.sh).
        path = os.pathsep.join(p for p in (os.environ.get("PYTHONPATH"), os.getcwd()) if p)
        env = dict(os.environ, Q=str(Q), PYTHONUNBUFFERED="1", PYTHONPATH=path)
        self.child = subprocess.Popen(["bash", "-c", cmd], stdout=log, stderr=subprocess.STDOUT, env=env,
                                      start_new_session=True)
        killed = False
        while self.child.poll() is None:
            left = self.deadline - time.time()
            if (left < GRACE_S or self.stopping) and not killed:
                os.killpg(self.child.pid, signal.SIGTERM)
                killed = True
                hard = time.time() + GRACE_S - 5
            if killed and time.time() > hard:
                os.killpg(self.child.pid, signal.SIGKILL)
            time.sleep(0.5)
        log.close()
        return self.child.returncode


def _small(info: tarfile.TarInfo) -> tarfile.TarInfo | None:
    """Records and logs travel back; checkpoints and other large files (> 4 MB) stay on the machine."""
    return None if info.isfile() and (info.name.endswith(".pt") or info.size > 4 << 20) else info


def ck_name(cell: Path) -> str:
    """The returned file name of a cell's weights: FOLDER/.../cells/CELL -> ck-FOLDER-...-CELL.pt."""
    return "ck-" + "-".join(p for p in cell.parts if p != "cells") + ".pt"


def slim_checkpoints(out: Path, budget_mib: float) -> list[str]:
    """Weights-only copies (optimizer, scheduler and RNG states dropped: a BIND one is ~11.5 MB of 35) of the
    checkpoints of cells trained but not yet fully evaluated (a partial.json, no cell.json), as flat files
    $OUT/ck-FOLDER-...-CELL.pt, within `budget_mib` and a file's 16 MiB: they come back, so the evaluations the
    call had no time for run on this machine's CPUs (`bindgen.cli eval ckpt=... device=cpu`) instead of costing
    GPU time in a later call (a later call would train the cell again: the machine and its checkpoints are gone)."""
    import torch

    done, left = [], budget_mib * 2**20
    for ck in sorted(Q.glob("**/cells/*/run/last.pt")):
        cell = ck.parent.parent
        # partial.json is first written once the training has finished (policy.study.run_cell): without it,
        # last.pt is a training's periodic checkpoint, not the cell's model
        if (cell / "cell.json").is_file() or not (cell / "partial.json").is_file():
            continue
        dst = out / ck_name(cell.relative_to(Q))
        try:
            c = torch.load(ck, map_location="cpu", weights_only=True)
            c.update(optimizer=None, scheduler=None, rng=None)
            torch.save(c, dst)
        except Exception as e:  # a checkpoint being written right now, a full disk: the record still packs
            print(f"slim {ck}: {e}")
            dst.unlink(missing_ok=True)
            continue
        size = dst.stat().st_size
        if size > min(left, 16 * 2**20):
            dst.unlink()
            continue
        left -= size
        done.append(dst.name)
    return done


def pack(out: Path, ckpt_mib: float = 0) -> None:
    if ckpt_mib > 0:
        print("checkpoints back:", ", ".join(slim_checkpoints(out, ckpt_mib)) or "none")
    with tarfile.open(out / "q.tgz", "w:gz") as tar:
        tar.add(Q, arcname="q", filter=_small)
    for log in sorted(Q.glob("*.log")):
        lines = log.read_text(errors="replace").splitlines()
        print(f"==== {log.name} (last 6 of {len(lines)} lines)")
        print("\n".join(x[:300] for x in lines[-6:]))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", type=float, default=540, help="seconds this call may use")
    ap.add_argument("--only", nargs="*", default=None, help="these jobs, in this order")
    ap.add_argument("--skip", nargs="*", default=[])
    ap.add_argument("--ckpt-mib", type=float, default=0,
                    help="bring back weights-only checkpoints of unfinished cells, this many MiB at most")
    args = ap.parse_args()
    t0 = time.time()
    Q.mkdir(parents=True, exist_ok=True)
    out = Path(os.environ.get("OUT", "/tmp/out"))
    out.mkdir(parents=True, exist_ok=True)
    runner = Runner(t0 + args.budget)
    status = []
    if not os.environ.get("BINDGEN_COMMIT") and not Path(".git").exists():
        # the machine's copy of the checkout has no .git: a study's cells would record no code version
        status.append("code: unrecorded (start the command with BINDGEN_COMMIT=$(git describe --always --dirty) "
                      "as run here)")
    try:
        by_name = {j["name"]: j for j in JOBS}
        unknown = [n for n in (args.only or []) + args.skip if n not in by_name]
        if unknown:
            raise SystemExit(f"unknown job(s) {unknown}; jobs: {', '.join(by_name)}")
        order = [by_name[n] for n in args.only] if args.only is not None else JOBS  # --only: in its order
        for job in order:
            name = job["name"]
            if name in args.skip:
                continue
            if job.get("done") and Path(job["done"]).exists():
                status.append(f"{name}: done earlier")
                continue
            left = runner.deadline - time.time()
            if runner.stopping or job["est_s"] > left - GRACE_S:
                status.append(f"{name}: skipped ({job['est_s']} s estimated, {left:.0f} s left)")
                continue
            s = time.time()
            rc = runner.run(name, job["cmd"])
            status.append(f"{name}: rc={rc} in {time.time() - s:.0f} s")
            print(status[-1], flush=True)
    finally:
        (Q / "status.txt").write_text("\n".join(status) + f"\ntotal {time.time() - t0:.0f} s\n")
        pack(out, args.ckpt_mib)
        print("\n".join(status))
    return 0


if __name__ == "__main__":
    sys.exit(main())
