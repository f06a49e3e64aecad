"""Put a committed study record's finished cells back where the device queue carries them from (developer tooling).

    R=docs/measurements/study-headline-rows-cells-h100-2026-12-23.json
    python3 dev/device/uncarry.py $R ds --match '[am]*'; python3 dev/device/uncarry.py $R bind5 --match 'bind-*'

`.device/` is git-ignored and does not outlive a checkout, but the cells' records are committed (a JSON whose
"cells" maps a cell's name to its cell.json). This writes each as `.device/FOLDER/cells/NAME/cell.json`, the
layout `jobs.resumable` copies onto the machine, so a study on a new checkout's first machine goes on from the
cells an earlier one finished. A cell.json already there is left alone."""

from __future__ import annotations

import argparse
import fnmatch
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("record", type=Path, help="a committed JSON with a 'cells' mapping (name -> cell.json)")
    ap.add_argument("folder", help="the queue job's folder under .device/ (ds, vp, bind5, cg, head, ...)")
    ap.add_argument("--match", default="*", help="only cells whose name matches this glob (e.g. 'bind-*')")
    a = ap.parse_args(argv)
    try:
        cells = json.loads(a.record.read_text())["cells"]
    except (OSError, ValueError, KeyError) as e:
        print(f"uncarry: {a.record} is not a record with a 'cells' mapping ({e})", file=sys.stderr)
        return 2
    root = Path(__file__).resolve().parents[2] / ".device" / a.folder / "cells"
    for name, cell in cells.items():
        if not fnmatch.fnmatchcase(name, a.match):
            continue
        path = root / name / "cell.json"
        if path.exists():
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(cell, indent=1))
        print(path.relative_to(root.parents[1]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
