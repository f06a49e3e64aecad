"""Writing and reading bindgen datasets in the LeRobot v3.0 layout (the whole of it, before the split).

Layout (one directory; everything is written to a temporary sibling directory and renamed into
place only once complete)::

    meta/info.json                              codebase_version "v3.0", fps, features, counts
    meta/stats.json                             per feature: min, max, mean, std, count, q01..q99
    meta/tasks.parquet                          pandas frame: index = task string, column task_index
    meta/episodes/chunk-000/file-000.parquet    one row per episode (offsets, stats/..., bindgen/...)
    meta/bindgen.json                           generation config and rejection summary
    data/chunk-000/file-000.parquet             one row per frame, one row group per episode

The schema follows LeRobot's own writer and loader (huggingface/lerobot, `src/lerobot/datasets/`):
`utils.py` (DEFAULT_FEATURES, path templates, chunk/file roll-over `update_chunk_file_indices`,
`get_hf_features_from_features`), `io_utils.py` (`load_info`, `load_tasks`, `load_episodes`,
`load_nested_dataset`), `dataset_writer.py` (`_save_episode_data`: data file roll-over by size,
`dataset_from_index` / `dataset_to_index`), `dataset_metadata.py` (`save_episode`: `episode_index`,
`tasks`, `length`, `meta/episodes/*`, flattened `stats/<feature>/<stat>` columns) and
`compute_stats.py` (`compute_episode_stats`, `aggregate_feature_stats`, DEFAULT_QUANTILES). LeRobot
loads the data files with `datasets.Dataset.from_parquet(paths, features=F)` where F maps
`image` -> `datasets.Image()` (struct {bytes: binary, path: string}), shape (1,) -> `Value`,
(n,) -> `Sequence(length=n)` (fixed-size list) and (r, c) -> `Array2D` (storage list<list<.>>);
the data files are written with exactly these arrow types plus the `huggingface` schema metadata
that `datasets` writes, so they also load without F.

Deliberate differences from LeRobot's writer (none affects its loader):

* Stats of 2-D features (K, extrinsics) have the feature's shape (3, 3) / (4, 4), reduced over
  frames only; LeRobot's `RunningQuantileStats` would flatten them to (3,) / (4,).
* Quantiles are exact (`np.quantile`, linear) per episode instead of LeRobot's 5000-bin histogram
  estimate; dataset-level quantiles use LeRobot's aggregation (count-weighted mean of episode
  quantiles), so they are an approximation, exactly as in LeRobot.
* Image stats use every frame of the episode (LeRobot samples at most ~100 frames per episode).

Episode indices: LeRobot's `episode_index` must be 0..N-1 in row order, so it counts the written
episodes; the generator's (seed, episode index) pair that produced each episode is stored in the
episodes metadata as `bindgen/seed` and `bindgen/episode_seed_index`.
"""

from __future__ import annotations

import collections
import json
import math
import mmap
import multiprocessing
import os
import tempfile
import weakref
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bindgen.errors import BindgenError, OutputExistsError, ShapeError, choice
from bindgen.features import (
    ACTION_NAMES,
    CAMERAS_PREFIX,
    OBJECT_POSE_KEY,
    OBJECT_POSE_NAMES,
    QUAT_NAMES,
    STATE_NAMES,
    conventions,
    describe,
    legacy_renames,
)
from bindgen.outdir import LockedDir, remove_stale, replace_dir
from bindgen.procs import die_with_parent
from bindgen.rotation import mat_to_rot6d, quat_to_mat
from bindgen.types import IMAGE_FORMATS, EpisodeParams, Outcome, Rollout, SceneTask, as_path

# --------------------------------------------------------------------------------------------
# Format constants (LeRobot v3.0, `src/lerobot/datasets/utils.py`)
# --------------------------------------------------------------------------------------------

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000  # max files per chunk directory
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
BINDGEN_PATH = "meta/bindgen.json"
EPISODES_DIR = "meta/episodes"
DATA_DIR = "data"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = DATA_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"

DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count") + QUANTILE_KEYS

IMAGE_LOADING = ("lazy", "eager", "none")
START_METHODS = ("spawn", "forkserver", "fork")
POOLS = ("thread", "process")


BINDGEN_PREFIX = "bindgen/"

_MB = 1024.0**2


class DatasetError(BindgenError, ValueError):
    """A dataset directory is missing, incomplete, or not in the expected format."""


def image_key(camera: str) -> str:
    """Feature name of a camera's images."""
    return f"observation.images.{camera}"


def intrinsics_key(camera: str) -> str:
    """Feature name of a camera's intrinsics K (3, 3) [px] (not under `observation.`: see `bindgen.features`)."""
    return f"{CAMERAS_PREFIX}{camera}.intrinsics"


def extrinsics_key(camera: str) -> str:
    """Feature name of a camera's world-to-camera extrinsics (4, 4) (not under `observation.`)."""
    return f"{CAMERAS_PREFIX}{camera}.extrinsics"


def update_chunk_file_indices(chunk_index: int, file_index: int, chunks_size: int) -> tuple[int, int]:
    """The (chunk, file) after (chunk_index, file_index), as LeRobot's function of the same name."""
    if file_index == chunks_size - 1:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


def build_features(task: SceneTask, image_hw: Mapping[str, tuple[int, int]]) -> dict[str, dict]:
    """The `info.json` features of a dataset of `task`.

    Args:
        task: The scene task (cameras and arm joints).
        image_hw: camera name -> (height, width) [px] for each camera with images (may be empty).

    Returns:
        feature name -> {"dtype", "shape", "names", "description"} (`bindgen.features.describe`; LeRobot ignores
        the description), LeRobot's default columns last.
    """
    cams = task.cameras.names
    feats: dict[str, dict] = {}
    for cam in cams:
        if cam in image_hw:
            h, w = image_hw[cam]
            feats[image_key(cam)] = {"dtype": "image", "shape": [int(h), int(w), 3],
                                     "names": ["height", "width", "channels"]}
    feats["observation.state"] = {"dtype": "float32", "shape": [10], "names": list(STATE_NAMES)}
    feats["observation.eef_quat"] = {"dtype": "float32", "shape": [4], "names": list(QUAT_NAMES)}
    feats["observation.joints"] = {"dtype": "float32", "shape": [len(task.arm_joints)],
                                   "names": list(task.arm_joints)}
    feats[OBJECT_POSE_KEY] = {"dtype": "float32", "shape": [7], "names": list(OBJECT_POSE_NAMES)}
    for cam in cams:
        feats[intrinsics_key(cam)] = {"dtype": "float32", "shape": [3, 3], "names": ["rows", "cols"]}
        feats[extrinsics_key(cam)] = {"dtype": "float32", "shape": [4, 4], "names": ["rows", "cols"]}
    feats["action"] = {"dtype": "float32", "shape": [10], "names": list(ACTION_NAMES)}
    for k, ft in feats.items():
        ft["description"] = describe(k, task.gripper_open, task.gripper_closed)
    for k, v in DEFAULT_FEATURES.items():
        feats[k] = {"dtype": v["dtype"], "shape": list(v["shape"]), "names": v["names"]}
    return feats


# --------------------------------------------------------------------------------------------
# Arrow schema (what `datasets` writes for LeRobot's HF features)
# --------------------------------------------------------------------------------------------

_IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _arrow_type(ft: Mapping) -> pa.DataType:
    if ft["dtype"] == "image":
        return _IMAGE_STRUCT
    value = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    shape = list(ft["shape"])
    if shape == [1]:
        return value
    if len(shape) == 1:
        return pa.list_(value, shape[0])  # datasets.Sequence(length=n)
    out = value
    for _ in shape:  # datasets.ArrayXD storage: nested variable-size lists
        out = pa.list_(out)
    return out


def _hf_feature(ft: Mapping) -> dict:
    """The `datasets.Features` JSON of one LeRobot feature (`get_hf_features_from_features`)."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    shape = list(ft["shape"])
    if shape == [1]:
        return {"dtype": ft["dtype"], "_type": "Value"}
    if len(shape) == 1:
        return {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": shape[0], "_type": "Sequence"}
    if len(shape) > 5:
        raise ShapeError(f"feature shape {shape} has more than 5 dims; datasets supports Array2D..Array5D")
    return {"shape": shape, "dtype": ft["dtype"], "_type": f"Array{len(shape)}D"}


def data_schema(features: Mapping[str, Mapping]) -> pa.Schema:
    """Arrow schema of the data files, with the `huggingface` features metadata."""
    fields = [pa.field(k, _arrow_type(ft)) for k, ft in features.items()]
    hf = {"info": {"features": {k: _hf_feature(ft) for k, ft in features.items()}}}
    return pa.schema(fields, metadata={b"huggingface": json.dumps(hf).encode()})


def _column(values: np.ndarray, typ: pa.DataType) -> pa.Array:
    """Arrow array of per-frame values (T, *shape) for a numeric feature type."""
    if pa.types.is_fixed_size_list(typ):
        flat = np.ascontiguousarray(values).reshape(-1)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=typ.value_type), typ.list_size)
    if pa.types.is_list(typ):
        arr = np.ascontiguousarray(values)
        out = pa.array(arr.reshape(-1))
        for d in range(arr.ndim - 1, 0, -1):
            n = int(np.prod(arr.shape[:d]))
            offsets = pa.array(np.arange(n + 1, dtype=np.int32) * arr.shape[d], type=pa.int32())
            out = pa.ListArray.from_arrays(offsets, out)
        return out.cast(typ)
    return pa.array(np.ascontiguousarray(values).reshape(-1), type=typ)


def _to_numpy(col: pa.ChunkedArray | pa.Array, ft: Mapping) -> np.ndarray:
    """Inverse of `_column`: arrow column -> (N, *shape) numpy array of the feature dtype."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if isinstance(arr, pa.ExtensionArray):
        arr = arr.storage
    n = len(arr)
    shape = list(ft["shape"])
    while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        arr = arr.flatten()
    if arr.null_count:
        raise DatasetError(f"feature with shape {shape} has null values")
    out = arr.to_numpy(zero_copy_only=False).astype(ft["dtype"], copy=False)
    want = n * int(np.prod(shape))
    if out.size != want:
        raise DatasetError(f"feature with shape {shape} has {out.size} values for {n} rows, expected {want}")
    return out.reshape([n] + ([] if shape == [1] else shape))


# --------------------------------------------------------------------------------------------
# Statistics (LeRobot `compute_stats.py` conventions)
# --------------------------------------------------------------------------------------------


def numeric_stats(values: np.ndarray, batched: bool = False) -> dict[str, np.ndarray]:
    """Stats of one episode's values of a numeric feature, reduced over frames.

    Args:
        values: (T,) for shape-(1,) features or (T, *shape); with `batched`, (B, T) or (B, T, *shape):
            B episodes at once (one numpy call per statistic instead of B).

    Returns:
        min, max (feature dtype), mean, std, quantiles (float64), each of shape `shape` ((1,) for
        scalar features), and count = [T]; with `batched` each with a leading B.
    """
    v = np.asarray(values)
    if v.ndim == 1 + batched:
        v = v[..., None]
    ax = int(batched)
    x = v.astype(np.float64)
    count = np.full((*v.shape[:ax], 1), v.shape[ax], dtype=np.int64)
    out = {"min": v.min(axis=ax), "max": v.max(axis=ax), "mean": x.mean(axis=ax), "std": x.std(axis=ax),
           "count": count}
    qs = np.quantile(x, QUANTILES, axis=ax)
    for k, q in zip(QUANTILE_KEYS, qs, strict=True):
        out[k] = q
    return out


def _sorted_value_at(cum_counts: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Value (bin index) of the k-th smallest element (0-based) given cumulative bin counts."""
    return np.searchsorted(cum_counts, k, side="right").astype(np.float64)


_PAIR_CHANNELS = ((0, 1), (2, 0), (1, 2))
"""Channels of the low and high byte of each little-endian uint16 of a 6-byte (two-pixel) RGB group."""


def channel_histograms(images: np.ndarray) -> np.ndarray:
    """(3, 256) int64 counts of each value of each channel of uint8 RGB pixels (..., 3).

    Equal to ``[np.bincount(images[..., c].ravel(), minlength=256) for c in range(3)]`` and about twice as
    fast: the bytes are counted two at a time (one 65,536-bin bincount per uint16 column of the two-pixel
    groups, then the 256 x 256 table summed along each byte), half as many elements as three strided
    bincounts. It is 28 % of a PNG encoder's CPU time otherwise (docs/benchmarks.md).
    """
    b = np.ascontiguousarray(images).reshape(-1)
    n6 = b.size // 6 * 6
    out = np.zeros((3, 256), np.int64)
    pairs = b[:n6].view("<u2").reshape(-1, 3)
    for j, (lo, hi) in enumerate(_PAIR_CHANNELS):
        h = np.bincount(pairs[:, j], minlength=65536).reshape(256, 256)  # [high byte, low byte]
        out[lo] += h.sum(axis=0)
        out[hi] += h.sum(axis=1)
    rest = b[n6:].reshape(-1, 3)  # one pixel left over when the pixel count is odd
    for c in range(3):
        out[c] += np.bincount(rest[:, c], minlength=256)
    return out


def image_stats(images: np.ndarray, hist: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-channel stats of uint8 images (T, H, W, 3) normalized to [0, 1], shape (3, 1, 1).

    Quantiles are exact (numpy's linear interpolation) via 256-bin counts.

    Args:
        images: The episode's frames (T, H, W, 3) uint8.
        hist: Their per-channel value counts (3, 256) if already known (`channel_histograms`, or computed on
            the device by `BatchSim.rollout(image_hist=True)`); then the frames are not read.
    """
    imgs = np.asarray(images)
    if imgs.dtype != np.uint8 or imgs.ndim != 4 or imgs.shape[-1] != 3:
        raise ShapeError(f"images must be uint8 (T, H, W, 3), got {imgs.dtype} {imgs.shape}")
    n = imgs.size // 3
    if hist is None:
        hist = channel_histograms(imgs)
    elif np.shape(hist) != (3, 256) or int(np.asarray(hist).sum()) != 3 * n:
        raise ShapeError(f"hist must be (3, 256) counts summing to 3 x {n} pixels, got {np.shape(hist)}")
    stats: dict[str, list] = {k: [] for k in STAT_KEYS if k != "count"}
    levels = np.arange(256, dtype=np.float64)
    hist = np.asarray(hist, dtype=np.float64)
    for c in range(3):
        counts = hist[c]
        mean = (counts * levels).sum() / n
        var = (counts * (levels - mean) ** 2).sum() / n
        nz = np.nonzero(counts)[0]
        stats["min"].append(nz[0])
        stats["max"].append(nz[-1])
        stats["mean"].append(mean)
        stats["std"].append(math.sqrt(var))
        cum = np.cumsum(counts)
        for key, q in zip(QUANTILE_KEYS, QUANTILES, strict=True):
            h = (n - 1) * q
            lo = math.floor(h)
            a, b = _sorted_value_at(cum, np.array([lo, min(lo + 1, n - 1)]))
            stats[key].append(a + (h - lo) * (b - a))
    out = {k: (np.asarray(v, dtype=np.float64) / 255.0).reshape(3, 1, 1) for k, v in stats.items()}
    out["count"] = np.array([imgs.shape[0]], dtype=np.int64)
    return out


def aggregate_stats(stats_list: Sequence[Mapping[str, Mapping[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset stats from episode stats, with LeRobot's `aggregate_feature_stats` rule.

    min/max: elementwise extremes; mean: count-weighted; std: parallel-variance combination (exact);
    quantiles: count-weighted mean of the episode quantiles (an approximation, as in LeRobot).
    """
    out: dict[str, dict[str, np.ndarray]] = {}
    keys = list(dict.fromkeys(k for s in stats_list for k in s))
    for key in keys:
        fs = [s[key] for s in stats_list if key in s]
        counts = np.stack([s["count"] for s in fs]).astype(np.float64)  # (E, 1)
        total = counts.sum(axis=0)
        means = np.stack([s["mean"] for s in fs])
        w = counts.reshape((-1,) + (1,) * (means.ndim - 1))
        mean = (means * w).sum(axis=0) / total.reshape((1,) * (means.ndim - 1))
        var = ((np.stack([s["std"] for s in fs]) ** 2 + (means - mean) ** 2) * w).sum(axis=0)
        var = var / total.reshape((1,) * (means.ndim - 1))
        agg = {"min": np.min(np.stack([s["min"] for s in fs]), axis=0),
               "max": np.max(np.stack([s["max"] for s in fs]), axis=0),
               "mean": mean, "std": np.sqrt(var), "count": total.astype(np.int64)}
        for q in QUANTILE_KEYS:
            agg[q] = (np.stack([s[q] for s in fs]) * w).sum(axis=0) / total.reshape((1,) * (means.ndim - 1))
        out[key] = agg
    return out


# --------------------------------------------------------------------------------------------
# Image encoding (runs in worker processes when workers > 0)
# --------------------------------------------------------------------------------------------


def _encode_images(images: dict[str, np.ndarray], image_format: str, png_compress_level: int,
                   jpeg_quality: int, hists: dict[str, np.ndarray] | None = None
                   ) -> dict[str, tuple[list[bytes], dict[str, np.ndarray]]]:
    """Encodes one episode's frames per camera; returns key -> (encoded frames, image stats). `hists`: key ->
    the frames' (3, 256) value counts where known (the stats then come from them)."""
    from PIL import Image

    out = {}
    for key, frames in images.items():
        blobs = []
        for frame in frames:
            buf = BytesIO()
            if image_format == "png":
                Image.fromarray(frame, mode="RGB").save(buf, format="PNG", compress_level=png_compress_level)
            else:
                Image.fromarray(frame, mode="RGB").save(buf, format="JPEG", quality=jpeg_quality)
            blobs.append(buf.getvalue())
        out[key] = (blobs, image_stats(frames, None if hists is None else hists[key]))
    return out


SHM_DIR = "/dev/shm"
"""Where a process pool's batches of frames are shared with the encoders (tmpfs: memory, not disk)."""
SHM_HEADROOM = 0.8
"""A batch goes through shared memory only if it takes at most this fraction of the free space there."""


class _SharedFrames:
    """One `add` batch's frames in a file in shared memory, which encoder processes map instead of receiving
    pickled copies. Removed when every episode of it has been written (or on abort)."""

    def __init__(self, images: dict[str, np.ndarray], directory: str):
        fd, self.path = tempfile.mkstemp(prefix=_frames_prefix(), dir=directory)
        try:
            self.layout: dict[str, tuple[int, tuple[int, ...]]] = {}
            offset = 0
            with os.fdopen(fd, "wb", closefd=False) as f:  # write(): about 2x the speed of filling an mmap
                for key, a in images.items():
                    a = np.ascontiguousarray(a, dtype=np.uint8)
                    self.layout[key] = (offset, tuple(a.shape))
                    f.write(a.data)
                    offset += a.nbytes
        except BaseException:
            self.unlink()
            raise
        finally:
            os.close(fd)
        self.remaining = next(iter(images.values())).shape[0] if images else 0
        self.reusable = False
        self.images: dict[str, np.ndarray] = {}
        self._mmap: mmap.mmap | None = None

    @classmethod
    def allocate(cls, shapes: Mapping[str, tuple[int, ...]], directory: str) -> _SharedFrames:
        """An empty, writable, reusable batch of frames (uint8 arrays of `shapes`, keyed like `layout`).

        The pages are allocated by the kernel (`posix_fallocate` on tmpfs) and mapped with their page tables
        filled (`MAP_POPULATE`), so writing them later runs at memory speed instead of faulting page by page
        (26 against 3 GB/s on the 2-core development machine).
        """
        self = cls.__new__(cls)
        fd, self.path = tempfile.mkstemp(prefix=_frames_prefix(), dir=directory)
        try:
            self.layout, offset = {}, 0
            for key, shape in shapes.items():
                self.layout[key] = (offset, tuple(int(n) for n in shape))
                offset += math.prod(shape)
            size = max(offset, 1)
            try:
                os.posix_fallocate(fd, 0, size)
            except (AttributeError, OSError):  # not Linux, or a file system without fallocate
                os.ftruncate(fd, size)
            self._mmap = mmap.mmap(fd, size, flags=mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0))
        except BaseException:
            self.unlink()
            raise
        finally:
            os.close(fd)
        self.images = {key: np.ndarray(shape, np.uint8, buffer=self._mmap, offset=off)
                       for key, (off, shape) in self.layout.items()}
        self.remaining = 0
        self.reusable = True
        weakref.finalize(self, _remove_file, self.path)  # a buffer dropped without unlink() leaves no file
        return self

    @staticmethod
    def fits(images: dict[str, np.ndarray], directory: str) -> bool:
        return _SharedFrames.room_for(sum(a.nbytes for a in images.values()), directory)

    @staticmethod
    def room_for(nbytes: int, directory: str) -> bool:
        try:
            st = os.statvfs(directory)
        except OSError:
            return False
        return nbytes <= SHM_HEADROOM * st.f_bavail * st.f_frsize

    def written_one(self) -> bool:
        """Counts one episode written; after the last one, removes the file unless the buffer is reusable
        (returns True then)."""
        self.remaining -= 1
        if self.remaining <= 0 and not self.reusable:
            self.unlink()
        return self.remaining <= 0

    def unlink(self) -> None:
        self.images = {}
        if self._mmap is not None:
            try:
                self._mmap.close()
            except BufferError:  # a caller still holds a view; the mapping goes with the last one
                pass
            self._mmap = None
        _remove_file(self.path)


def _frames_prefix(pid: int | None = None) -> str:
    """Name prefix of a process's shared-memory frame files: its pid, so that what a killed writer left in
    `SHM_DIR` (memory, not disk) can be told apart and removed (`remove_stale_frames`)."""
    return f"bindgen-frames-{os.getpid() if pid is None else pid}-"


def remove_stale_frames(directory: str = SHM_DIR) -> list[str]:
    """Removes the frame files of writer processes that no longer exist (killed outright); returns them."""
    removed = []
    try:
        names = os.listdir(directory)
    except OSError:
        return removed
    for name in names:
        parts = name.split("-")
        if len(parts) < 4 or parts[:2] != ["bindgen", "frames"] or not parts[2].isdigit():
            continue
        try:
            os.kill(int(parts[2]), 0)
            continue  # alive (or a pid reused by a live process: kept, to be safe)
        except ProcessLookupError:
            pass
        except PermissionError:  # alive, someone else's
            continue
        _remove_file(os.path.join(directory, name))
        removed.append(name)
    return removed


def _remove_file(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


class FrameBuffer:
    """Writable frames of one batch in shared memory, from `DatasetWriter.frame_buffer`.

    Fill `images[camera]` ((B, T, H, W, 3) uint8, e.g. straight from the simulator's device memory), then
    pass the buffer to `DatasetWriter.add(..., frames=buffer, rows=...)`: the encoder processes read the
    frames where they are, nothing is copied or pickled, and the buffer is reused for a later batch once its
    episodes are written.
    """

    def __init__(self, shared: _SharedFrames, cameras: Sequence[str]):
        self._shared = shared
        self.images = {c: shared.images[image_key(c)] for c in cameras}

    @property
    def capacity(self) -> int:
        """Episodes (rows) the buffer holds."""
        return next(iter(self.images.values())).shape[0]


_MAPPED: dict[str, np.memmap] = {}  # encoder process: the shared batches it has mapped


def _encode_shared(path: str, layout: dict[str, tuple[int, tuple[int, ...]]], row: int, image_format: str,
                   png_compress_level: int, jpeg_quality: int, hists: dict[str, np.ndarray] | None = None):
    """`_encode_images` of episode `row` of a `_SharedFrames` batch (runs in an encoder process)."""
    for old in [p for p in _MAPPED if p != path and not os.path.exists(p)]:  # batches done: release them
        del _MAPPED[old]
    if path not in _MAPPED:
        _MAPPED[path] = np.memmap(path, dtype=np.uint8, mode="r")
    mm = _MAPPED[path]
    images = {key: np.ndarray(shape, np.uint8, buffer=mm, offset=off)[row] for key, (off, shape) in layout.items()}
    return _encode_images(images, image_format, png_compress_level, jpeg_quality, hists)


def decode_image(data: bytes) -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8."""
    from PIL import Image

    with Image.open(BytesIO(data)) as im:
        return np.asarray(im.convert("RGB") if im.mode != "RGB" else im, dtype=np.uint8)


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


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


@dataclass
class _Pending:
    """An episode whose images may still be encoding."""

    columns: dict[str, np.ndarray]  # numeric per-frame features (T, *shape)
    meta: dict[str, Any]  # bindgen/* episode metadata
    images: Future | dict  # key -> (blobs, stats), or a Future of it
    shared: _SharedFrames | None = None  # the shared-memory batch the frames are read from
    stats: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # numeric feature -> its stats


@dataclass
class _FileCursor:
    """Position of the data file being written (LeRobot's chunk/file roll-over)."""

    chunk_index: int = 0
    file_index: int = 0
    frames: int = 0  # frames in the current file
    writer: pq.ParquetWriter | None = None
    sink: pa.NativeFile | None = None
    files: list[str] = field(default_factory=list)


class DatasetWriter:
    """Writes accepted episodes as a LeRobot v3.0 dataset.

    `add` validates a batch, computes the numeric features and submits the image encoding (to a
    pool of `workers` threads or processes) and returns; finished episodes are appended to the data file in
    the order they were added. Everything goes to a temporary directory next to `root`, renamed into
    place by `close()`; on an exception (KeyboardInterrupt included) inside a `with` block, or on
    `abort()`, the temporary directory is removed and nothing is left at `root`.

    Example:
        with DatasetWriter(out, task, config=cfg) as w:
            for rollout, params, outcome in batches:
                w.add(rollout, params, outcome)
            w.set_summary(summary)
    """

    def __init__(self, root: str | Path, task: SceneTask, *, image_format: str = "png", overwrite: bool = False,
                 workers: int = 0, config: Mapping[str, Any] | None = None, png_compress_level: int = 1,
                 jpeg_quality: int = 95, chunks_size: int = DEFAULT_CHUNK_SIZE,
                 data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB, max_pending: int | None = None,
                 pool: str = "process", start_method: str = "spawn"):
        """Creates the writer and its temporary directory.

        Args:
            root: Output directory (must not exist unless `overwrite`).
            task: The scene task (name, instruction, fps, cameras, arm joints).
            image_format: "png" (lossless, default) or "jpeg".
            overwrite: Replace an existing dataset at `root` (only at `close()`).
            workers: Threads or processes (`pool`) encoding images; 0 encodes in the calling thread.
            config: Generation config recorded in meta/bindgen.json (JSON-serializable).
            png_compress_level: zlib level 0..9 of PNG encoding (1: fast, LeRobot uses 6).
            jpeg_quality: JPEG quality 1..95.
            chunks_size: Max files per chunk directory (LeRobot default 1000).
            data_files_size_in_mb: A data file rolls over to the next one past this size [MiB].
            max_pending: Max episodes waiting for encoding before `add` blocks (default 4 x workers
                + 2), bounding memory (each holds its images; a shared-memory batch is held until all its
                episodes are written). To keep simulating while a large
                batch encodes, call `add` from one writer thread (the writer is not thread-safe).
            pool: "process" (default) or "thread". A process pool reads each `add` batch's frames from one
                file in shared memory (`SHM_DIR`), so frames are neither pickled nor piped; where that has
                no room, each episode's frames are pickled to a worker. Threads need no copies but hold
                the GIL for much of PNG encoding (Pillow's Python-level chunk writing): they scale poorly.
            start_method: multiprocessing start method of a process pool. "spawn" (default) is safe with
                CUDA and threads in the parent but, like "forkserver", re-imports the `__main__`
                module in the workers: scripts need the `if __name__ == "__main__":` guard.
        """
        self.task = task
        self.root = check_output(root, overwrite)
        self.overwrite = bool(overwrite)
        self.image_format = choice("image_format", image_format, IMAGE_FORMATS)
        choice("start_method", start_method, START_METHODS)
        choice("pool", pool, POOLS)
        for name, val, lo, hi in (("workers", workers, 0, 1024), ("png_compress_level", png_compress_level, 0, 9),
                                  ("jpeg_quality", jpeg_quality, 1, 95), ("chunks_size", chunks_size, 1, 10**9)):
            if isinstance(val, bool) or not isinstance(val, int) or not lo <= val <= hi:
                raise BindgenError(f"{name} must be an integer in [{lo}, {hi}], got {val!r}")
        if not data_files_size_in_mb > 0:
            raise BindgenError(f"data_files_size_in_mb must be positive, got {data_files_size_in_mb!r}")
        self.workers = workers
        self.png_compress_level = png_compress_level
        self.jpeg_quality = jpeg_quality
        self.chunks_size = chunks_size
        self.data_files_size_in_mb = data_files_size_in_mb
        self.max_pending = max_pending if max_pending is not None else 4 * workers + 2
        self.config = dict(config) if config is not None else {}
        self.summary: dict[str, Any] = {}
        fps = float(task.fps)
        self.fps: int | float = int(round(fps)) if abs(fps - round(fps)) < 1e-9 else fps

        self.features: dict[str, dict] | None = None  # fixed by the first batch (image sizes)
        self._schema: pa.Schema | None = None
        self._pending: collections.deque[_Pending] = collections.deque()
        self._shared: set[_SharedFrames] = set()  # shared-memory batches not fully written yet
        self._free_frames: list[_SharedFrames] = []  # reusable frame buffers with no episode pending
        self._lent: set[_SharedFrames] = set()  # frame buffers handed out by frame_buffer, not added yet
        self._frame_limit = 2  # frame buffers beyond which frame_buffer waits for one to be written
        self._preparing: collections.deque[Future] = collections.deque()  # frame buffers being allocated
        self._prep_pool: ThreadPoolExecutor | None = None
        self._queued_episodes = 0  # episodes and frames added so far (written or pending)
        self._queued_frames = 0
        self._episode_rows: list[dict[str, Any]] = []
        self._episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        self._last_seed_index: int | None = None
        self._seed: int | None = None
        self.num_episodes = 0
        self.num_frames = 0
        self.num_images = 0
        self._cursor = _FileCursor()
        self._closed = False

        self._created = _mkdirs(self.root.parent)
        self._tmp_dir = LockedDir(self.root)  # locked while this process lives: see bindgen.outdir
        self._tmp = self._tmp_dir.path
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self._tmp, 0o777 & ~umask)  # mkdtemp makes it 0700; the dataset gets the usual mode
        # A writer dropped without close()/abort() (or at interpreter exit) still removes its temp dir.
        self._cleanup = weakref.finalize(self, self._tmp_dir.remove)
        self._pool: ProcessPoolExecutor | ThreadPoolExecutor | None = None
        if workers > 0 and pool == "thread":
            self._pool = ThreadPoolExecutor(workers, thread_name_prefix="bindgen-encode")
        elif workers > 0:
            remove_stale_frames()  # what a writer killed outright (SIGKILL) left in shared memory
            self._pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(start_method),
                                             initializer=die_with_parent, initargs=(os.getpid(),))

    # -- context manager ------------------------------------------------------------------

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- public API -----------------------------------------------------------------------

    @property
    def temp_dir(self) -> Path:
        """The temporary directory being written (renamed to `root` by `close`)."""
        return self._tmp

    def set_summary(self, summary: Mapping[str, Any]) -> None:
        """Records the generation summary (e.g. rejections by reason) in meta/bindgen.json."""
        self.summary = dict(summary)

    @property
    def shares_frames(self) -> bool:
        """True where encoders read frames from shared memory (a process pool): `frame_buffer` can help."""
        return isinstance(self._pool, ProcessPoolExecutor)

    def reserve_frames(self, shapes: Mapping[str, tuple[int, ...]], count: int) -> None:
        """Starts allocating `count` frame buffers of `shapes` (camera -> (B, T, H, W, 3)) in a background
        thread (~0.2 s per GB), so that `frame_buffer` need not wait for them later (e.g. while the simulator
        compiles). Does nothing where frames are not shared or there is no room for all of them."""
        shapes = self._frame_shapes(shapes)
        if not self.shares_frames or not _SharedFrames.room_for(count * sum(map(math.prod, shapes.values())),
                                                                SHM_DIR):
            return
        self._frame_limit = max(self._frame_limit, count)
        if self._prep_pool is None:
            self._prep_pool = ThreadPoolExecutor(1, thread_name_prefix="bindgen-frames")
        for _ in range(count):
            self._preparing.append(self._prep_pool.submit(_SharedFrames.allocate, shapes, SHM_DIR))

    def frame_buffer(self, shapes: Mapping[str, tuple[int, ...]]) -> FrameBuffer | None:
        """A shared-memory buffer for the frames of the next batch (camera -> (B, T, H, W, 3) uint8).

        Reuses a buffer whose episodes are all written, or one from `reserve_frames`, else allocates one; once
        two buffers (or the count reserved) exist, it first writes pending episodes, oldest first, until one
        is free, so shared memory holds a bounded number of batches whatever the acceptance rate.

        Returns:
            The buffer, or None where frames are not shared (no process pool) or shared memory has no room:
            then pass the images in `rollout.images` as usual.
        """
        shapes = self._frame_shapes(shapes)
        layout = {k: tuple(v) for k, v in shapes.items()}
        while self._preparing:
            try:
                self._free_frames.append(self._preparing.popleft().result())
            except OSError:  # no room after all: fall back to allocating below (or to no buffer)
                pass

        def free_match():
            return [i for i, sf in enumerate(self._free_frames)
                    if {k: shape for k, (_, shape) in sf.layout.items()} == layout]

        def buffers():
            return sum(sf.reusable for sf in self._shared) + len(self._free_frames) + len(self._lent)

        match = free_match()
        while not match and self._pending and buffers() >= self._frame_limit:
            self._write_next()  # back-pressure: write the oldest batch's episodes until its buffer frees
            match = free_match()
        if match:
            sf = self._free_frames.pop(match[0])
        else:
            for other in self._free_frames:  # free buffers of another layout: their memory goes first
                other.unlink()
            self._free_frames.clear()
            if not (self.shares_frames and _SharedFrames.room_for(sum(map(math.prod, shapes.values())), SHM_DIR)):
                return None
            sf = _SharedFrames.allocate(shapes, SHM_DIR)
        self._lent.add(sf)
        return FrameBuffer(sf, self.task.cameras.names)

    def release_frames(self, frames: FrameBuffer) -> None:
        """Hands back a buffer from `frame_buffer` that no `add` used (e.g. a batch with no accepted episode)."""
        if frames._shared not in self._lent:
            raise BindgenError("this frame buffer is not lent out by this writer (already added or released)")
        self._lent.discard(frames._shared)
        self._free_frames.append(frames._shared)

    def _frame_shapes(self, shapes: Mapping[str, tuple[int, ...]]) -> dict[str, tuple[int, ...]]:
        cams = self.task.cameras.names
        if set(shapes) != set(cams):
            raise ShapeError(f"frame buffers need every camera {list(cams)}, got {sorted(shapes)}")
        out = {}
        for c in cams:
            shape = tuple(int(n) for n in shapes[c])
            if len(shape) != 5 or shape[-1] != 3 or min(shape) < 1:
                raise ShapeError(f"frame buffer of {c!r} must be (B, T, H, W, 3), got {shape}")
            out[image_key(c)] = shape
        return out

    def add(self, rollout: Rollout, params: EpisodeParams, outcome: Outcome, *, copy: bool = True,
            frames: FrameBuffer | None = None, rows: np.ndarray | Sequence[int] | None = None) -> None:
        """Queues a batch of accepted episodes (episode indices increasing across calls).

        Args:
            rollout, params, outcome: The batch.
            copy: Copy the images, so the caller may reuse its buffers as soon as this returns. False: the
                caller leaves `rollout.images` untouched until the episodes are written (`close`).
            frames: The batch's images in a buffer from `frame_buffer` (then `rollout.images` must be empty):
                episode i of the batch is row `rows[i]` of the buffer. The buffer is the writer's again once
                its episodes are written; the caller must not touch it after this call.
            rows: With `frames`: the buffer row of each episode, increasing (default 0 .. B-1).

        Raises:
            ShapeError: An array has the wrong shape or dtype, or a camera's images are missing.
            BindgenError: The writer is closed, or episode indices do not increase.
        """
        if self._closed:
            raise BindgenError(f"dataset writer for {self.root} is closed")
        if frames is not None:
            rows = self._frame_rows(rollout, frames, rows)
        elif rows is not None:
            raise BindgenError("rows= goes with frames=; without a frame buffer pass a subset of the rollout")
        b = self._validate(rollout, params, outcome, frames)
        if b == 0:
            if frames is not None:
                self.release_frames(frames)
            return
        cols = self._numeric_columns(rollout)
        t = next(iter(cols.values())).shape[1]
        cols.update(self._index_columns(b, t))
        stats = {key: numeric_stats(col, batched=True) for key, col in cols.items()}
        metas = self._episode_meta(rollout, params, outcome)
        cams = [c for c in self.task.cameras.names if c in rollout.images]
        fmt = (self.image_format, self.png_compress_level, self.jpeg_quality)
        shared = None
        if frames is not None:
            shared, cams = frames._shared, list(self.task.cameras.names)
            shared.remaining = b
            self._lent.discard(shared)
            self._shared.add(shared)
        elif self.shares_frames and cams:
            batch = {image_key(c): rollout.images[c] for c in cams}
            if _SharedFrames.fits(batch, SHM_DIR):
                shared = _SharedFrames(batch, SHM_DIR)
                self._shared.add(shared)
        for i in range(b):
            hists = {image_key(c): rollout.image_hist[c][i] for c in cams} if rollout.image_hist else None
            if shared is not None:
                job = self._pool.submit(_encode_shared, shared.path, shared.layout,
                                        i if rows is None else int(rows[i]), *fmt, hists)
            else:
                imgs = {image_key(c): np.array(rollout.images[c][i], dtype=np.uint8, copy=copy) for c in cams}
                job = self._pool.submit(_encode_images, imgs, *fmt, hists) if self._pool is not None else \
                    _encode_images(imgs, *fmt, hists)
            self._pending.append(_Pending({k: v[i] for k, v in cols.items()}, metas[i], job, shared,
                                          {k: {s: a[i] for s, a in st.items()} for k, st in stats.items()}))
        self._queued_episodes += b
        self._queued_frames += b * t
        self._drain(block=False)
        while len(self._pending) > self.max_pending:
            self._write_next()

    def close(self) -> Path:
        """Finishes encoding, writes the metadata and renames the dataset into place.

        Returns:
            The dataset root.
        """
        if self._closed:
            return self.root
        try:
            if self.num_episodes == 0 and not self._pending:
                raise BindgenError(f"no episodes were added; nothing to write at {self.root}")
            self._drain(block=True)
            self._close_data_file()
            self._write_meta()
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None
            self._unlink_frames()
            self._rename_into_place()
        except BaseException:
            self.abort()
            raise
        self._closed = True
        return self.root

    def abort(self) -> None:
        """Discards everything written; nothing is left at `root` (an existing dataset is kept)."""
        self._closed = True
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        self._pending.clear()
        self._unlink_frames()
        try:
            if self._cursor.writer is not None:
                self._cursor.writer.close()
        except Exception:  # noqa: BLE001 - best effort: the file is deleted next
            pass
        self._cursor.writer = None
        self._cleanup()
        for d in reversed(self._created):
            try:
                d.rmdir()
            except OSError:
                break
        self._created = []

    # -- validation -----------------------------------------------------------------------

    def _unlink_frames(self) -> None:
        """Removes every shared-memory file of frames (pending, free or still being allocated)."""
        if self._prep_pool is not None:
            self._prep_pool.shutdown(wait=True, cancel_futures=True)
            self._prep_pool = None
        for fut in self._preparing:
            if fut.done() and not fut.cancelled() and fut.exception() is None:
                self._free_frames.append(fut.result())
        self._preparing.clear()
        for shared in [*self._shared, *self._free_frames, *self._lent]:
            shared.unlink()
        self._shared.clear()
        self._free_frames.clear()
        self._lent.clear()

    def _frame_rows(self, r: Rollout, frames: FrameBuffer, rows) -> np.ndarray:
        if not isinstance(frames, FrameBuffer) or frames._shared not in self._lent:
            raise BindgenError("frames must be a buffer from this writer's frame_buffer(), not yet added")
        if r.images:
            raise BindgenError("pass the images either in rollout.images or as frames=, not both")
        b = len(r)
        rows = np.arange(b) if rows is None else np.asarray(rows)
        if rows.shape != (b,) or (b and (rows.min() < 0 or rows.max() >= frames.capacity)) or \
                np.any(np.diff(rows) <= 0):
            raise ShapeError(f"rows must be {b} increasing buffer rows in [0, {frames.capacity}), got "
                             f"{rows.tolist()}")
        return rows

    def _validate(self, r: Rollout, params: EpisodeParams, outcome: Outcome,
                  frames: FrameBuffer | None = None) -> int:
        task = self.task
        b = len(r)
        if r.tcp_pos.ndim != 3:
            raise ShapeError(f"rollout.tcp_pos must be (B, T, 3), got {r.tcp_pos.shape}")
        t = r.tcp_pos.shape[1]
        cams = task.cameras.names
        n_arm = len(task.arm_joints)
        expect = {"tcp_pos": (b, t, 3), "tcp_quat": (b, t, 4), "gripper": (b, t), "qpos": (b, t, n_arm),
                  "object_pos": (b, t, 3), "object_quat": (b, t, 4), "action": (b, t, 10),
                  "intrinsics": (b, t, len(cams), 3, 3), "extrinsics": (b, t, len(cams), 4, 4)}
        for name, shape in expect.items():
            got = np.shape(getattr(r, name))
            if got != shape:
                raise ShapeError(f"rollout.{name} must have shape {shape} (B, T = {b}, {t}; cameras {list(cams)}; "
                                 f"{n_arm} arm joints), got {got}")
            if not np.all(np.isfinite(getattr(r, name))):
                raise ShapeError(f"rollout.{name} has NaN or Inf values")
        if len(params) != b:
            raise ShapeError(f"params has {len(params)} episodes, rollout has {b}")
        if np.shape(outcome.progress) != (b,) or np.shape(outcome.success) != (b,):
            raise ShapeError(f"outcome.progress and outcome.success must be ({b},), got "
                             f"{np.shape(outcome.progress)} and {np.shape(outcome.success)}")
        if t < 1 and b > 0:
            raise ShapeError("episodes must have at least one frame")
        given = r.images if frames is None else frames.images
        extra = sorted(set(given) - set(cams))
        if extra:
            raise ShapeError(f"images of unknown cameras {extra}; the task's cameras are {list(cams)}")
        if r.image_hist and (set(r.image_hist) != set(given) or
                             any(np.shape(h) != (b, 3, 256) for h in r.image_hist.values())):
            raise ShapeError(f"image_hist must hold ({b}, 3, 256) counts for each camera with images "
                             f"{sorted(given)}, got { {k: np.shape(h) for k, h in r.image_hist.items()} }")
        image_hw = {}
        for cam in cams:
            if cam not in given:
                continue
            img = given[cam]
            lead = (b, t) if frames is None else (frames.capacity, t)
            if img.dtype != np.uint8 or img.ndim != 5 or img.shape[:2] != lead or img.shape[-1] != 3:
                raise ShapeError(f"images[{cam!r}] must be uint8 ({lead[0]}, {t}, H, W, 3), got {img.dtype} "
                                 f"{img.shape}")
            image_hw[cam] = img.shape[2:4]
        if self.features is None:
            if given and set(given) != set(cams):
                raise ShapeError(f"images must cover every camera {list(cams)} or none, got {sorted(r.images)}")
            self.features = build_features(task, image_hw)
            self._schema = data_schema(self.features)
        else:
            for cam in cams:
                key = image_key(cam)
                want = tuple(self.features[key]["shape"][:2]) if key in self.features else None
                got = tuple(image_hw[cam]) if cam in image_hw else None
                if want != got:
                    raise ShapeError(f"images[{cam!r}] must be {want if want else 'absent'} (H, W) as in the first "
                                     f"batch, got {got if got else 'absent'}")
        idx = np.asarray(params.index)
        if b:
            if self._seed is not None and params.seed != self._seed:
                raise BindgenError(f"all episodes must come from one seed; got seed {params.seed} after {self._seed}")
            prev = [] if self._last_seed_index is None else [self._last_seed_index]
            seq = np.concatenate([np.asarray(prev, dtype=np.int64), idx.astype(np.int64)])
            if np.any(np.diff(seq) <= 0):
                raise BindgenError(f"episode indices must increase across add() calls, got {idx.tolist()} "
                                   f"after {self._last_seed_index}")
            self._seed = int(params.seed)
            self._last_seed_index = int(idx[-1])
        return b

    # -- per-batch computations -----------------------------------------------------------

    def _numeric_columns(self, r: Rollout) -> dict[str, np.ndarray]:
        f32 = np.float32
        rot6d = mat_to_rot6d(quat_to_mat(r.tcp_quat))
        cols = {
            "observation.state": np.concatenate([r.tcp_pos, rot6d, np.asarray(r.gripper)[..., None]], -1).astype(f32),
            "observation.eef_quat": np.array(r.tcp_quat, dtype=f32),
            "observation.joints": np.array(r.qpos, dtype=f32),
            OBJECT_POSE_KEY: np.concatenate([r.object_pos, r.object_quat], -1).astype(f32),
            "action": np.array(r.action, dtype=f32),
        }
        for c, cam in enumerate(self.task.cameras.names):
            cols[intrinsics_key(cam)] = np.array(r.intrinsics[:, :, c], dtype=f32)
            cols[extrinsics_key(cam)] = np.array(r.extrinsics[:, :, c], dtype=f32)
        return cols

    def _index_columns(self, b: int, t: int) -> dict[str, np.ndarray]:
        """LeRobot's per-frame bookkeeping columns, (b, t) each, for the next b episodes of t frames."""
        frames = np.arange(t, dtype=np.int64)
        first = self._queued_episodes + np.arange(b, dtype=np.int64)
        return {
            "timestamp": np.tile((frames / float(self.fps)).astype(np.float32), (b, 1)),
            "frame_index": np.tile(frames, (b, 1)),
            "episode_index": np.repeat(first[:, None], t, axis=1),
            "index": self._queued_frames + np.arange(b, dtype=np.int64)[:, None] * t + frames,
            "task_index": np.zeros((b, t), dtype=np.int64),
        }

    def _episode_meta(self, r: Rollout, params: EpisodeParams, outcome: Outcome) -> list[dict[str, Any]]:
        p = BINDGEN_PREFIX
        rows = []
        for i in range(len(r)):
            row = {
                p + "seed": int(params.seed),
                p + "episode_seed_index": int(params.index[i]),
                p + "object_pos": np.asarray(params.object_pos[i], dtype=np.float64),
                p + "object_yaw": float(params.object_yaw[i]),
                p + "target_pos": np.asarray(params.target_pos[i], dtype=np.float64),
                p + "cam_pos": np.asarray(params.cam_pos[i], dtype=np.float64),
                p + "cam_quat": np.asarray(params.cam_quat[i], dtype=np.float64),
                p + "cam_fovy": float(params.cam_fovy[i]),
                p + "approach_height": float(params.approach_height[i]),
                p + "speed": float(params.speed[i]),
                p + "progress": float(outcome.progress[i]),
                p + "success": bool(outcome.success[i]),
            }
            if self.task.target_yaw is not None:  # only scenes that turn their target: others' schema is unchanged
                row[p + "target_yaw"] = float(params.target_yaw[i])
            for s in self.task.stages:
                row[p + "stage/" + s] = bool(outcome.stages[s][i]) if s in outcome.stages else False
            rows.append(row)
        return rows

    # -- writing --------------------------------------------------------------------------

    def _drain(self, block: bool) -> None:
        while self._pending:
            job = self._pending[0].images
            if not block and isinstance(job, Future) and not job.done():
                return
            self._write_next()

    def _write_next(self) -> None:
        ep = self._pending.popleft()
        images = ep.images.result() if isinstance(ep.images, Future) else ep.images
        self._write_episode(ep.columns, ep.stats, ep.meta, images)
        if ep.shared is not None and ep.shared.written_one():
            self._shared.discard(ep.shared)
            if ep.shared.reusable:
                self._free_frames.append(ep.shared)

    def _write_episode(self, cols: dict[str, np.ndarray], numeric: dict[str, dict[str, np.ndarray]],
                       meta: dict[str, Any], images: dict[str, tuple[list[bytes], dict]]) -> None:
        assert self.features is not None and self._schema is not None
        t = next(iter(cols.values())).shape[0]
        ep_index = self.num_episodes
        start = self.num_frames
        assert cols["episode_index"][0] == ep_index and cols["index"][0] == start  # written in the order added

        ext = "png" if self.image_format == "png" else "jpg"
        arrays, stats = [], {}
        for key, ft in self.features.items():
            typ = self._schema.field(key).type
            if ft["dtype"] == "image":
                blobs, stats[key] = images[key]
                paths = pa.array([f"frame-{f:06d}.{ext}" for f in range(t)], type=pa.string())
                arrays.append(pa.StructArray.from_arrays([pa.array(blobs, type=pa.binary()), paths],
                                                         fields=list(_IMAGE_STRUCT)))
                self.num_images += t
            else:
                arrays.append(_column(cols[key], typ))
                stats[key] = numeric[key]
        table = pa.Table.from_arrays(arrays, schema=self._schema)

        cur = self._cursor
        if cur.writer is not None:
            size = cur.sink.tell() / _MB
            per_frame = size / cur.frames if cur.frames else 0.0
            if size + per_frame * t >= self.data_files_size_in_mb:
                self._close_data_file()
                cur.chunk_index, cur.file_index = update_chunk_file_indices(cur.chunk_index, cur.file_index,
                                                                            self.chunks_size)
        if cur.writer is None:
            rel = DATA_PATH.format(chunk_index=cur.chunk_index, file_index=cur.file_index)
            path = self._tmp / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            cur.sink = pa.OSFile(str(path), "wb")
            plain = [k for k, ft in self.features.items() if ft["dtype"] != "image"]  # no dictionary for images
            cur.writer = pq.ParquetWriter(cur.sink, self._schema, compression="snappy", use_dictionary=plain)
            cur.frames = 0
            cur.files.append(rel)
        cur.writer.write_table(table, row_group_size=max(t, 1))  # one row group per episode
        cur.frames += t

        row = {"episode_index": ep_index, "tasks": [self.task.instruction], "length": t,
               "data/chunk_index": cur.chunk_index, "data/file_index": cur.file_index,
               "dataset_from_index": start, "dataset_to_index": start + t}
        row.update(meta)
        self._episode_rows.append(row)
        self._episode_stats.append(stats)
        self.num_episodes += 1
        self.num_frames += t

    def _close_data_file(self) -> None:
        cur = self._cursor
        if cur.writer is not None:
            cur.writer.close()
            cur.sink.close()
            cur.writer = None
            cur.sink = None

    def _episodes_table(self) -> pa.Table:
        rows = [dict(r) for r in self._episode_rows]
        for row, st in zip(rows, self._episode_stats, strict=True):
            for key, s in st.items():
                for k in STAT_KEYS:
                    row[f"stats/{key}/{k}"] = s[k]
        names = list(rows[0])
        data = {}
        for name in names:
            vals = [r[name] for r in rows]
            if isinstance(vals[0], np.ndarray):
                vals = [v.tolist() for v in vals]
            data[name] = vals
        return pa.Table.from_pydict(data)

    def _write_meta(self) -> None:
        tmp = self._tmp
        (tmp / "meta").mkdir(parents=True, exist_ok=True)
        # Episodes metadata: meta/episodes/chunk-*/file-*.parquet, rolled over by size.
        episodes = self._episodes_table()
        per_row = episodes.nbytes / max(len(episodes), 1) / _MB
        rows_per_file = max(1, int(self.data_files_size_in_mb / per_row)) if per_row > 0 else len(episodes)
        chunk, file = 0, 0
        chunk_col, file_col = [], []
        for lo in range(0, len(episodes), rows_per_file):
            n = min(rows_per_file, len(episodes) - lo)
            chunk_col += [chunk] * n
            file_col += [file] * n
            chunk, file = update_chunk_file_indices(chunk, file, self.chunks_size)
        episodes = episodes.append_column("meta/episodes/chunk_index", pa.array(chunk_col, type=pa.int64()))
        episodes = episodes.append_column("meta/episodes/file_index", pa.array(file_col, type=pa.int64()))
        for lo in range(0, len(episodes), rows_per_file):
            part = episodes.slice(lo, rows_per_file)
            rel = EPISODES_PATH.format(chunk_index=chunk_col[lo], file_index=file_col[lo])
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(part, tmp / rel, compression="snappy")

        # Tasks: a pandas DataFrame indexed by the task string (LeRobot reads it with pd.read_parquet).
        _write_tasks(tmp / TASKS_PATH, [self.task.instruction])

        stats = aggregate_stats(self._episode_stats)
        _write_json(tmp / STATS_PATH, {k: {s: v[s] for s in STAT_KEYS} for k, v in stats.items()})

        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": f"bindgen_{self.task.name}",
            "total_episodes": self.num_episodes,
            "total_frames": self.num_frames,
            "total_tasks": 1,
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_files_size_in_mb,
            "video_files_size_in_mb": DEFAULT_VIDEO_FILE_SIZE_IN_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{self.num_episodes}"},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": self.features,
        }
        _write_json(tmp / INFO_PATH, info)
        bindgen = {
            "scene": self.task.name,
            "instruction": self.task.instruction,
            "fps": float(self.task.fps),
            "cameras": list(self.task.cameras.names),
            "arm_joints": list(self.task.arm_joints),
            "conventions": conventions(self.task.cameras.names, self.task.gripper_open, self.task.gripper_closed),
            "geometry": {"object_half_size": float(self.task.object_half_size),
                         "target_radius": float(self.task.target_radius),
                         "target_top_z": float(self.task.target_top_z)},
            "image_format": self.image_format,
            "seed": self._seed,
            "episodes": self.num_episodes,
            "frames": self.num_frames,
            "config": self.config,
            "summary": self.summary,
        }
        _write_json(tmp / BINDGEN_PATH, bindgen)

    def _rename_into_place(self) -> None:
        root = self.root
        if root.exists() or root.is_symlink():
            if not self.overwrite:
                raise OutputExistsError(f"output {root} already exists; pass overwrite=true to replace it")
        replace_dir(self._tmp_dir, root)  # one atomic exchange where the platform has it (bindgen.outdir)
        self._cleanup.detach()
        self._created = []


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


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------


@dataclass
class _DataFile:
    path: Path
    start: int  # global index of the file's first row
    rg_starts: np.ndarray  # (R + 1,) row offsets of the row groups within the file


class EpisodeStore:
    """A loaded dataset: numeric features in memory, images decoded eagerly or on demand.

    Numeric features are numpy arrays over all frames (`data[key]`, (N_frames, *shape)); episode e
    covers rows `from_index[e]:to_index[e]`. Images are decoded to uint8 (T, H, W, 3) when requested
    (`images="lazy"`, an LRU cache keeps the encoded bytes of recently read row groups), held
    decoded in memory (`images="eager"`), or not available (`images="none"`).

    Attributes:
        root: Dataset directory.
        info: meta/info.json.
        features: feature name -> {"dtype", "shape", "names"} (shapes as tuples).
        stats: feature -> stat -> array (meta/stats.json).
        episode_stats: feature -> stat -> (N_episodes, *stat shape) arrays (episodes metadata).
        episodes: episodes-metadata column -> (N_episodes, ...) array or list (non-stats columns).
        tasks: task strings by task_index.
        bindgen: meta/bindgen.json ({} if absent).
        data: numeric feature -> (N_frames, *shape) array.
    """

    def __init__(self, root: Path, info: dict, stats: dict, episodes: dict, episode_stats: dict, tasks: list[str],
                 bindgen: dict, data: dict[str, np.ndarray], files: list[_DataFile], file_of_episode: np.ndarray,
                 images: str, cache_size: int):
        self.root = root
        self.info = info
        self.features = info["features"]
        self.stats = stats
        self.episodes = episodes
        self.episode_stats = episode_stats
        self.tasks = tasks
        self.bindgen = bindgen
        self.data = data
        self.image_loading = images
        self._files = files
        self._file_of_episode = file_of_episode
        self._cache_size = cache_size
        self._cache: collections.OrderedDict = collections.OrderedDict()
        self._decoded: dict[str, np.ndarray] = {}
        if images == "eager":
            for key in self.image_keys:
                self._decoded[key] = np.concatenate([self._decode_range(key, e, np.arange(self.lengths[e]))
                                                     for e in range(len(self))])

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_cache"] = collections.OrderedDict()  # not shared with DataLoader workers
        return state

    def __len__(self) -> int:
        return len(self.lengths)

    def __repr__(self) -> str:
        return (f"EpisodeStore({str(self.root)!r}, episodes={len(self)}, frames={self.num_frames}, fps={self.fps}, "
                f"cameras={self.camera_names}, images={self.image_loading!r})")

    @property
    def fps(self) -> float:
        return self.info["fps"]

    @property
    def num_frames(self) -> int:
        return int(self.to_index[-1]) if len(self) else 0

    @property
    def lengths(self) -> np.ndarray:
        """(N_episodes,) frames per episode."""
        return self.episodes["length"]

    @property
    def from_index(self) -> np.ndarray:
        return self.episodes["dataset_from_index"]

    @property
    def to_index(self) -> np.ndarray:
        return self.episodes["dataset_to_index"]

    @property
    def image_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft["dtype"] == "image"]

    @property
    def camera_names(self) -> list[str]:
        """Cameras with intrinsics, in feature order."""
        pre, suf = CAMERAS_PREFIX, ".intrinsics"
        return [k[len(pre):-len(suf)] for k in self.features if k.startswith(pre) and k.endswith(suf)]

    def _check_episode(self, episode: int) -> int:
        if not 0 <= int(episode) < len(self):
            raise IndexError(f"episode {episode} out of range [0, {len(self)})")
        return int(episode)

    def _frames(self, episode: int, frames: np.ndarray | Sequence[int] | int | None) -> np.ndarray:
        n = int(self.lengths[episode])
        f = np.arange(n) if frames is None else np.asarray(frames, dtype=np.int64)
        if f.size and (f.min() < 0 or f.max() >= n):
            raise IndexError(f"frames {f.min()}..{f.max()} out of range [0, {n}) of episode {episode}")
        return f

    def get(self, key: str, episode: int, frames: np.ndarray | Sequence[int] | int | None = None) -> np.ndarray:
        """Values of feature `key` at `frames` (episode-relative; None: all) of `episode`.

        Returns:
            (len(frames), *shape) array ((len(frames),) for shape-(1,) features), or (*shape) for an
            int `frames`; images as uint8 (.., H, W, 3).
        """
        episode = self._check_episode(episode)
        if key not in self.features:
            raise KeyError(f"unknown feature {key!r}; features: {', '.join(self.features)}")
        scalar = np.ndim(frames) == 0 and frames is not None
        f = self._frames(episode, np.atleast_1d(frames) if scalar else frames)
        if self.features[key]["dtype"] == "image":
            out = self.images(key, episode, f)
        else:
            out = self.data[key][self.from_index[episode] + f]
        return out[0] if scalar else out

    def images(self, key: str, episode: int, frames: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        """Decoded images (len(frames), H, W, 3) uint8 of image feature `key` (or a camera name)."""
        if key not in self.features and f"observation.images.{key}" in self.features:
            key = f"observation.images.{key}"
        if key not in self.image_keys:
            raise KeyError(f"unknown image feature {key!r}; image features: {', '.join(self.image_keys)}")
        episode = self._check_episode(episode)
        f = self._frames(episode, frames)
        if self.image_loading == "none":
            raise DatasetError(f"images of {self.root} were not loaded (load_dataset(..., images='none'))")
        if key in self._decoded:
            return self._decoded[key][self.from_index[episode] + f]
        return self._decode_range(key, episode, f)

    def _decode_range(self, key: str, episode: int, frames: np.ndarray) -> np.ndarray:
        h, w, c = self.features[key]["shape"]
        out = np.empty((len(frames), h, w, c), dtype=np.uint8)
        file = self._files[self._file_of_episode[episode]]
        rows = self.from_index[episode] + frames - file.start
        groups = np.searchsorted(file.rg_starts, rows, side="right") - 1
        for g in np.unique(groups):
            blobs = self._row_group_bytes(self._file_of_episode[episode], int(g), key)
            sel = np.nonzero(groups == g)[0]
            for i in sel:
                img = decode_image(blobs[int(rows[i] - file.rg_starts[g])].as_py())
                if img.shape != (h, w, c):
                    raise DatasetError(f"{key} frame {frames[i]} of episode {episode} decodes to {img.shape}, "
                                       f"features say {(h, w, c)}")
                out[i] = img
        return out

    def _row_group_bytes(self, file_id: int, group: int, key: str) -> pa.Array:
        ck = (file_id, group, key)
        if ck in self._cache:
            self._cache.move_to_end(ck)
            return self._cache[ck]
        path = self._files[file_id].path
        table = _read_parquet(path, lambda p: pq.ParquetFile(p).read_row_group(group, columns=[key]))
        col = table.column(0).combine_chunks()
        if isinstance(col, pa.ExtensionArray):
            col = col.storage
        blobs = col.field("bytes")
        self._cache[ck] = blobs
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return blobs

    def chunk(self, key: str, episode: int, start: int, length: int) -> tuple[np.ndarray, np.ndarray]:
        """Values at frames start..start+length-1, clamped to the episode, with a padding mask.

        Same convention as LeRobot's delta timestamps: frames past the episode's end repeat its
        last frame (before its start: its first) and are flagged in `is_pad`.

        Returns:
            (values (length, *shape), is_pad (length,) bool).
        """
        episode = self._check_episode(episode)
        want = int(start) + np.arange(int(length))
        n = int(self.lengths[episode])
        return self.get(key, episode, np.clip(want, 0, n - 1)), (want < 0) | (want >= n)

    def episode(self, episode: int, images: bool = True) -> dict[str, np.ndarray]:
        """Every feature of one episode, (T, *shape) each (images decoded if `images`)."""
        episode = self._check_episode(episode)
        keys = [k for k in self.features if images or self.features[k]["dtype"] != "image"]
        if self.image_loading == "none":
            keys = [k for k in keys if self.features[k]["dtype"] != "image"]
        return {k: self.get(k, episode) for k in keys}

    def meta(self, episode: int) -> dict[str, Any]:
        """The episodes-metadata row of one episode (non-stats columns)."""
        episode = self._check_episode(episode)
        return {k: v[episode] for k, v in self.episodes.items()}


def _read_json(path: Path) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise DatasetError(f"incomplete dataset: {path} is missing") from None
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path} is not valid JSON: {err}") from None


def _read_parquet(path: Path, read):
    """`read(path)`, with a damaged file (truncated by a full disk or a killed copy) reported as one
    DatasetError naming it instead of pyarrow's ArrowInvalid/OSError."""
    try:
        return read(path)
    except (pa.ArrowException, OSError) as err:
        why = " ".join(str(err).split())[:200]
        raise DatasetError(f"{path} is unreadable, truncated or damaged ({why}); write the dataset again "
                           "(just generate ... overwrite=true)") from None


def _episodes_columns(table: pa.Table) -> tuple[dict, dict]:
    meta, stats = {}, {}
    for name in table.column_names:
        col = table.column(name)
        if name.startswith("stats/"):
            _, rest = name.split("/", 1)
            key, stat = rest.rsplit("/", 1)
            stats.setdefault(key, {})[stat] = np.asarray(col.to_pylist())
        elif pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type):
            vals = col.to_pylist()
            inner = col.type.value_type
            meta[name] = vals if pa.types.is_string(inner) or pa.types.is_large_string(inner) else np.asarray(vals)
        elif pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            meta[name] = col.to_pylist()
        else:
            meta[name] = col.to_numpy(zero_copy_only=False)
    return meta, stats


def load_dataset(root: str | Path, *, images: str = "lazy", cache_size: int = 64) -> EpisodeStore:
    """Loads and validates a LeRobot v3.0 dataset written by `DatasetWriter` (or LeRobot).

    Args:
        root: Dataset directory.
        images: "lazy" (decode on access), "eager" (decode everything now) or "none".
        cache_size: Row groups of encoded image bytes kept in the lazy cache.

    Raises:
        DatasetError: The directory or a metadata file is missing, the codebase version is not
            v3.0, or the files disagree with the metadata.
    """
    choice("images", images, IMAGE_LOADING)
    root = as_path(root).absolute()
    if not root.is_dir():
        raise DatasetError(f"no dataset at {root}: the directory does not exist")
    info = _read_json(root / INFO_PATH)
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise DatasetError(f"{root / INFO_PATH} has codebase_version {version!r}; only {CODEBASE_VERSION!r} "
                           "(LeRobot v3.0) is supported")
    for key in ("features", "fps", "total_episodes", "total_frames", "data_path"):
        if key not in info:
            raise DatasetError(f"{root / INFO_PATH} lacks {key!r}")
    features = info["features"]
    for ft in features.values():
        ft["shape"] = tuple(ft["shape"])
    stats_raw = _read_json(root / STATS_PATH) if (root / STATS_PATH).exists() else {}
    stats = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in stats_raw.items()}
    bindgen = _read_json(root / BINDGEN_PATH) if (root / BINDGEN_PATH).exists() else {}

    if not (root / TASKS_PATH).is_file():
        raise DatasetError(f"incomplete dataset: {root / TASKS_PATH} is missing")
    tasks_t = _read_parquet(root / TASKS_PATH, pq.read_table)
    task_col = next((c for c in ("__index_level_0__", "task") if c in tasks_t.column_names), None)
    if task_col is None or "task_index" not in tasks_t.column_names:
        raise DatasetError(f"{root / TASKS_PATH} must have a task string index and a task_index column")
    order = np.argsort(tasks_t.column("task_index").to_numpy())
    tasks = [tasks_t.column(task_col).to_pylist()[i] for i in order]

    ep_paths = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    if not ep_paths:
        raise DatasetError(f"incomplete dataset: no episodes metadata in {root / EPISODES_DIR}")
    ep_table = pa.concat_tables([_read_parquet(p, pq.read_table) for p in ep_paths], promote_options="default")
    ep_table = ep_table.sort_by("episode_index")
    episodes, episode_stats = _episodes_columns(ep_table)
    n_ep = len(ep_table)
    for col in ("episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
                "data/file_index"):
        if col not in episodes:
            raise DatasetError(f"episodes metadata in {root / EPISODES_DIR} lacks column {col!r}")
    if n_ep != info["total_episodes"] or not np.array_equal(episodes["episode_index"], np.arange(n_ep)):
        raise DatasetError(f"episodes metadata has episode indices {episodes['episode_index'][:5]}... "
                           f"({n_ep} rows); info.json says total_episodes={info['total_episodes']}")
    lengths = episodes["length"]
    if int(lengths.sum()) != info["total_frames"]:
        raise DatasetError(f"episode lengths sum to {int(lengths.sum())}, info.json says "
                           f"total_frames={info['total_frames']}")

    # Data files, in the order of the episodes that use them.
    file_keys = list(dict.fromkeys(zip(episodes["data/chunk_index"].tolist(), episodes["data/file_index"].tolist(),
                                       strict=True)))
    file_id = {k: i for i, k in enumerate(file_keys)}
    file_of_episode = np.array([file_id[k] for k in zip(episodes["data/chunk_index"].tolist(),
                                                        episodes["data/file_index"].tolist(), strict=True)])
    numeric = [k for k, ft in features.items() if ft["dtype"] not in ("image", "video")]
    if any(ft["dtype"] == "video" for ft in features.values()):
        raise DatasetError(f"{root} stores video features; this reader supports image features only")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in numeric}
    files = []
    for i, (chunk, file) in enumerate(file_keys):
        path = root / info["data_path"].format(chunk_index=chunk, file_index=file)
        if not path.is_file():
            raise DatasetError(f"incomplete dataset: {path} is missing")
        pf = _read_parquet(path, pq.ParquetFile)
        missing = [k for k in features if features[k]["dtype"] != "video" and k not in pf.schema_arrow.names]
        if missing:
            raise DatasetError(f"{path} lacks feature columns {missing}")
        table = _read_parquet(path, lambda _, pf=pf: pf.read(columns=numeric))
        for k in numeric:
            parts[k].append(_to_numpy(table.column(k), features[k]))
        rg_rows = [pf.metadata.row_group(g).num_rows for g in range(pf.metadata.num_row_groups)]
        eps = np.nonzero(file_of_episode == i)[0]
        start = int(episodes["dataset_from_index"][eps].min())
        if pf.metadata.num_rows != int(lengths[eps].sum()):
            raise DatasetError(f"{path} has {pf.metadata.num_rows} rows, its episodes have {int(lengths[eps].sum())}")
        files.append(_DataFile(path, start, np.concatenate([[0], np.cumsum(rg_rows)])))
    data = {k: np.concatenate(v) for k, v in parts.items()}

    # Consistency of the default columns with the episodes metadata.
    n = info["total_frames"]
    if "index" in data and not np.array_equal(data["index"], np.arange(n)):
        raise DatasetError(f"data 'index' column of {root} is not 0..{n - 1} in file order")
    ep_of_frame = np.repeat(np.arange(n_ep), lengths)
    if not np.array_equal(episodes["dataset_from_index"], np.concatenate([[0], np.cumsum(lengths)[:-1]])):
        raise DatasetError(f"episodes dataset_from_index of {root} does not match the episode lengths")
    if "episode_index" in data and not np.array_equal(data["episode_index"], ep_of_frame):
        raise DatasetError(f"data 'episode_index' column of {root} disagrees with the episodes metadata")
    if "frame_index" in data:
        want = np.arange(n) - np.repeat(episodes["dataset_from_index"], lengths)
        if not np.array_equal(data["frame_index"], want):
            raise DatasetError(f"data 'frame_index' column of {root} does not count 0..length-1 per episode")
    _rename_legacy_keys(info, stats, episode_stats, data)
    return EpisodeStore(root, info, stats, episodes, episode_stats, tasks, bindgen, data, files, file_of_episode,
                        images, cache_size)


def _rename_legacy_keys(info: dict, stats: dict, episode_stats: dict, data: dict) -> None:
    """Gives the numeric features of a dataset written with the old names (`observation.cameras.*`,
    `observation.environment_state`) today's names (`bindgen.features.legacy_renames`), in place and in
    feature order, so every reader asks for one name; `info["legacy_renames"]` records old -> new."""
    renames = legacy_renames(info["features"])
    if not renames:
        return
    info["features"] = {renames.get(k, k): ft for k, ft in info["features"].items()}
    for d in (stats, episode_stats, data):
        for old, new in renames.items():
            if old in d:
                d[new] = d.pop(old)
    info["legacy_renames"] = renames
