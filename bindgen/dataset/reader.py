"""Reading a dataset: `load_dataset` validates the files against the metadata and returns an
`EpisodeStore` (numeric features in memory, images decoded eagerly or on demand).
"""

from __future__ import annotations

import collections
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bindgen.dataset.format import (
    BINDGEN_PATH,
    CODEBASE_VERSION,
    EPISODES_DIR,
    IMAGE_LOADING,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    DatasetError,
)
from bindgen.dataset.frames import decode_image
from bindgen.dataset.schema import _to_numpy
from bindgen.errors import choice
from bindgen.features import CAMERAS_PREFIX, legacy_renames
from bindgen.types import as_path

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
