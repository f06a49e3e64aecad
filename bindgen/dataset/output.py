"""The output directory and the metadata files: `check_output` before any heavy work, mkdir -p that
remembers what it created, and the writers of meta/*.json and meta/tasks.parquet.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bindgen.dataset.format import INFO_PATH
from bindgen.errors import BindgenError, OutputExistsError
from bindgen.outdir import remove_stale
from bindgen.types import as_path

# --------------------------------------------------------------------------------------------
# Output checks
# --------------------------------------------------------------------------------------------


def check_output(root: str | Path, overwrite: bool) -> Path:
    """Checks that a dataset can be written at `root`, before any heavy work.

    Args:
        root: Output directory.
        overwrite: Replace an existing dataset at `root`.

    Returns:
        The absolute output path.

    Raises:
        OutputExistsError: `root` exists and `overwrite` is False.
        BindgenError: `root` exists but is not a dataset directory that may be replaced, or its
            parent cannot be created or written.
    """
    root = as_path(root).absolute()
    remove_stale(root)  # temp dirs of dead runs for this output; finishes an interrupted overwrite first
    if root.exists() or root.is_symlink():
        if not overwrite:
            raise OutputExistsError(f"output {root} already exists; pass overwrite=true to replace it")
        if root.is_symlink() or not root.is_dir():
            raise BindgenError(f"cannot overwrite output {root}: it is not a directory")
        if any(root.iterdir()) and not (root / INFO_PATH).is_file():
            raise BindgenError(f"refusing to overwrite {root}: it is a non-empty directory without {INFO_PATH}, "
                               "so it is not a dataset")
    ancestor = root.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise BindgenError(f"cannot write output {root}: {ancestor} is not a directory")
    try:
        probe = tempfile.mkdtemp(prefix=".bindgen-probe-", dir=ancestor)
        os.rmdir(probe)
    except OSError as err:
        raise BindgenError(f"cannot write output {root}: {ancestor} is not writable ({err.strerror})") from None
    return root


def _mkdirs(path: Path) -> list[Path]:
    """mkdir -p that returns the directories it created, outermost first."""
    created = []
    p = path
    while not p.exists():
        created.append(p)
        p = p.parent
    created.reverse()
    for d in created:
        d.mkdir()
    return created



def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serializable")


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        json.dump(data, f, indent=4, ensure_ascii=False, default=_json_default)


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """Writes the tasks table exactly as `pandas.DataFrame({"task_index": ...}, index=tasks).to_parquet`.

    The `pandas` schema metadata makes `pd.read_parquet` restore the task strings as the index
    (LeRobot's `load_tasks`, then `tasks.loc[task].task_index` and `tasks.iloc[i].name`).
    """
    table = pa.table({"task_index": pa.array(range(len(tasks)), type=pa.int64()),
                      "__index_level_0__": pa.array(tasks, type=pa.string())})
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(table, path)
