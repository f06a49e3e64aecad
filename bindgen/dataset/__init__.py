"""Writing and reading bindgen datasets in the LeRobot v3.0 layout.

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

Modules (this package re-exports the names other modules use; patch an attribute on the module that
reads it, e.g. `bindgen.dataset.frames.SHM_HEADROOM`):

* `format`: constants and path templates of the layout, feature names, `build_features`, `DatasetError`.
* `schema`: the data files' Arrow schema and numpy <-> Arrow column conversion.
* `stats`: numeric and image statistics, their dataset-level aggregation.
* `frames`: PNG/JPEG encoding and the shared-memory frame batches the encoder processes read.
* `output`: `check_output`, and the writers of the JSON and tasks metadata files.
* `checks`: `check_batch`, the shape and value checks of a batch handed to the writer.
* `writer`: `DatasetWriter`.
* `reader`: `load_dataset` and `EpisodeStore`.
"""

from bindgen.dataset.format import (
    BINDGEN_PATH,
    BINDGEN_PREFIX,
    CHUNK_FILE_PATTERN,
    CODEBASE_VERSION,
    DATA_DIR,
    DATA_PATH,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_DATA_FILE_SIZE_IN_MB,
    DEFAULT_FEATURES,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    EPISODES_DIR,
    EPISODES_PATH,
    IMAGE_LOADING,
    INFO_PATH,
    POOLS,
    QUANTILE_KEYS,
    QUANTILES,
    START_METHODS,
    STAT_KEYS,
    STATS_PATH,
    TASKS_PATH,
    DatasetError,
    build_features,
    extrinsics_key,
    image_key,
    intrinsics_key,
    update_chunk_file_indices,
)
from bindgen.dataset.frames import SHM_DIR, SHM_HEADROOM, FrameBuffer, decode_image, remove_stale_frames
from bindgen.dataset.output import _mkdirs, check_output
from bindgen.dataset.reader import EpisodeStore, load_dataset
from bindgen.dataset.schema import data_schema
from bindgen.dataset.stats import aggregate_stats, channel_histograms, image_stats, numeric_stats
from bindgen.dataset.writer import DatasetWriter

__all__ = [
    "BINDGEN_PATH", "BINDGEN_PREFIX", "CHUNK_FILE_PATTERN", "CODEBASE_VERSION", "DATA_DIR", "DATA_PATH",
    "DEFAULT_CHUNK_SIZE", "DEFAULT_DATA_FILE_SIZE_IN_MB", "DEFAULT_FEATURES", "DEFAULT_VIDEO_FILE_SIZE_IN_MB",
    "EPISODES_DIR", "EPISODES_PATH", "IMAGE_LOADING", "INFO_PATH", "POOLS", "QUANTILE_KEYS", "QUANTILES",
    "SHM_DIR", "SHM_HEADROOM", "START_METHODS", "STAT_KEYS", "STATS_PATH", "TASKS_PATH",
    "DatasetError", "DatasetWriter", "EpisodeStore", "FrameBuffer",
    "_mkdirs", "aggregate_stats", "build_features", "channel_histograms", "check_output", "data_schema",
    "decode_image", "extrinsics_key", "image_key", "image_stats", "intrinsics_key", "load_dataset", "numeric_stats",
    "remove_stale_frames", "update_chunk_file_indices",
]
