"""One committed record from the study folders a device call brought back (developer tooling).

    python3 dev/device/collect.py /tmp/r/q/head3 docs/measurements/study-NAME-cells-CARD-DATE.json \
        --what "queue job ... (what ran, the words, what stopped it)" --card "NVIDIA H200 (driver ...)"

Every `cells/NAME/cell.json` under FOLDER goes under "cells" and every `cells/NAME/partial.json` (a cell
stopped mid-way: its training summary and the evaluations it finished, `policy.study.run_cell`) under
"partial", keyed by the cell's name, prefixed with its study's folder when FOLDER holds several studies (an
ablation's levers). `uncarry.py` puts a record's "cells" back where the queue resumes from."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path


def collect(folder: Path) -> tuple[dict, dict]:
    cells, partial = {}, {}
    for path in sorted(folder.rglob("cells/*/*.json")):
        if path.name not in ("cell.json", "partial.json"):
            continue
        study = path.parent.parent.parent.relative_to(folder)
        key = path.parent.name if str(study) == "." else f"{study}/{path.parent.name}"
        (cells if path.name == "cell.json" else partial)[key] = json.loads(path.read_text())
    return cells, partial


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="a folder holding one study (cells/) or several (*/cells/)")
    ap.add_argument("record", type=Path, help="the JSON to write (refused if it exists)")
    ap.add_argument("--what", required=True, help="what ran: the job, its words, what stopped it")
    ap.add_argument("--card", required=True, help="the card and driver, as nvidia-smi named them")
    a = ap.parse_args(argv)
    if a.record.exists():
        print(f"collect: {a.record} exists; name another record", file=sys.stderr)
        return 2
    cells, partial = collect(a.folder)
    if not cells and not partial:
        print(f"collect: no cells/*/cell.json or partial.json under {a.folder}", file=sys.stderr)
        return 2
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    rec = {"what": a.what, "card": a.card, "commit": commit, "cells": cells, "partial": partial}
    a.record.write_text(json.dumps(rec, indent=1) + "\n")
    print(f"{a.record}: {len(cells)} finished cells, {len(partial)} partial")
    return 0


if __name__ == "__main__":
    sys.exit(main())
