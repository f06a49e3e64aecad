"""The LeRobot v3.0 layout of a bindgen dataset: format constants and path templates, feature names
(`image_key`, `intrinsics_key`, `extrinsics_key`) and the `info.json` feature descriptions (`build_features`).

The constants and the chunk/file roll-over follow LeRobot's `src/lerobot/datasets/utils.py`.
"""

from __future__ import annotations

from collections.abc import Mapping

from bindgen.errors import BindgenError
from bindgen.features import (
    ACTION_NAMES,
    CAMERAS_PREFIX,
    OBJECT_POSE_KEY,
    OBJECT_POSE_NAMES,
    QUAT_NAMES,
    STATE_NAMES,
    describe,
)
from bindgen.types import SceneTask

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
