"""How a benchmark writes its records: one JSON line on stdout, appended (and flushed) to a file when given.

    from benchlog import emit, out_path   # bench/ is on sys.path when a bench script runs
    emit({"bench": "ik", ...}, out_path("ik.jsonl"))   # $OUT/ik.jsonl on a device call, else stdout only
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def out_path(name: str) -> Path | None:
    """$OUT/name when $OUT is set (a device call packs what is there), else None."""
    out = os.environ.get("OUT")
    return Path(out) / name if out else None


def emit(rec: dict, path: str | Path | None = None) -> None:
    """Prints `rec` as one JSON line and appends it to `path` (None: stdout only)."""
    line = json.dumps(rec)
    print(line, flush=True)
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as f:
            f.write(line + "\n")
