"""LeRobot v3.0 dataset writer/reader: schema, round trip, stats, roll-over, errors.

LeRobot itself cannot be installed beside our torch, so the schema is checked here against what
its loader reads (huggingface/lerobot `src/lerobot/datasets/`: `utils.py` get_hf_features_from_features,
`io_utils.py` load_info / load_tasks / load_episodes, `dataset_metadata.py`, `compute_stats.py`).
`test_lerobot_loader` runs the real `LeRobotDataset` where lerobot is importable (skipped here).
"""

from __future__ import annotations

import dataclasses
import glob
import json
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import bindgen.dataset as dataset_mod
from bindgen.camera import extrinsics_from_mujoco, intrinsics_from_fovy, look_at_quat
from bindgen.dataset import (
    CODEBASE_VERSION,
    DEFAULT_FEATURES,
    QUANTILE_KEYS,
    QUANTILES,
    STAT_KEYS,
    DatasetError,
    DatasetWriter,
    extrinsics_key,
    image_key,
    intrinsics_key,
    load_dataset,
)
from bindgen.errors import ShapeError, UnknownChoiceError
from bindgen.features import OBJECT_POSE_KEY, legacy_name, lerobot_policy_keys
from bindgen.rotation import quat_to_mat
from bindgen.types import STAGES, CameraRig, EpisodeParams, Outcome, Region, Rollout, SceneTask

# Tolerances: float32 storage of float64 inputs; float64 stats recomputed by numpy.
F32_RTOL = 1e-6
STATS_ATOL = 1e-9

# The fields of LeRobot's `DatasetInfo` (utils.py); its `from_dict` warns about any other key.
LEROBOT_INFO_KEYS = {"codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks",
                     "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path",
                     "robot_type", "splits"}


def make_task(cameras=("scene", "wrist"), n_arm=6, control_dt=0.02, record_every=5) -> SceneTask:
    """A SceneTask with the fields the writer reads (the MJCF is never opened)."""
    return SceneTask(
        name="synthetic", mjcf=Path("/nonexistent.xml"), instruction="put the cube on the plate",
        object_body="cube", object_joint="cube_free", object_half_size=0.02, target_body="plate",
        target_radius=0.06, target_top_z=0.01, tcp_site="tcp",
        arm_joints=tuple(f"joint{i + 1}" for i in range(n_arm)),
        arm_actuators=tuple(f"act{i + 1}" for i in range(n_arm)), gripper_joints=("finger_l", "finger_r"),
        gripper_actuator="gripper", gripper_open=0.04, gripper_closed=0.0, home_qpos=(0.0,) * n_arm,
        object_region=Region((0.3, 0.5), (-0.2, 0.2)), target_region=Region((0.4, 0.4), (0.25, 0.25)),
        mirror_y=0.0, contact_pairs={}, control_dt=control_dt, record_every=record_every, episode_ticks=100,
        cameras=CameraRig(scene_camera=cameras[0], wrist_camera=cameras[1] if len(cameras) > 1 else None,
                          look_at=(0.4, 0.0, 0.0), azimuth_deg=0.0, elevation_deg=45.0, distance=1.0, fovy_deg=45.0),
        expert=lambda task, params: None, evaluate=lambda task, rollout: None,
    )


def random_quat(rng, shape):
    q = rng.normal(size=shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def make_batch(task: SceneTask, index, t=6, hw=(12, 16), seed=7, images=True):
    """A synthetic accepted batch (rollout, params, outcome); row b depends only on (seed, index[b])."""
    index = np.asarray(index, dtype=np.int64)
    rows = [np.random.default_rng([seed, int(i)]) for i in index]
    cams = task.cameras.names
    n_arm = len(task.arm_joints)

    def stack(fn):
        return np.stack([fn(r) for r in rows]) if rows else np.zeros((0,))

    eye = stack(lambda r: r.uniform([0.8, -0.5, 0.4], [1.2, 0.5, 0.9], size=(t, len(cams), 3)))
    quat = look_at_quat(eye, np.array([0.4, 0.0, 0.0]))
    ext = extrinsics_from_mujoco(eye, quat_to_mat(quat))
    fovy = stack(lambda r: r.uniform(30.0, 60.0, size=(1, len(cams)))) * np.ones((1, t, 1))
    h, w = hw
    rollout = Rollout(
        tcp_pos=stack(lambda r: r.normal(size=(t, 3))),
        tcp_quat=stack(lambda r: random_quat(r, (t,))),
        gripper=stack(lambda r: r.uniform(0, 0.08, size=t)),
        qpos=stack(lambda r: r.normal(size=(t, n_arm))),
        object_pos=stack(lambda r: r.normal(size=(t, 3))),
        object_quat=stack(lambda r: random_quat(r, (t,))),
        object_linvel=stack(lambda r: r.normal(size=(t, 3))),
        target_pos=stack(lambda r: r.normal(size=3)),
        contacts=np.zeros((len(index), t, 0), dtype=bool),
        action=stack(lambda r: r.normal(size=(t, 10))),
        intrinsics=intrinsics_from_fovy(fovy, w, h),
        extrinsics=ext,
        images={c: stack(lambda r: r.integers(0, 256, size=(t, h, w, 3), dtype=np.uint8)) for c in cams}
        if images else {},
    )
    params = EpisodeParams(
        seed=seed, index=index, object_pos=stack(lambda r: r.normal(size=3)), object_yaw=stack(lambda r: r.normal()),
        target_pos=stack(lambda r: r.normal(size=3)), cam_pos=stack(lambda r: r.normal(size=3)),
        cam_quat=stack(lambda r: random_quat(r, ())), cam_fovy=stack(lambda r: r.uniform(30, 60)),
        approach_height=stack(lambda r: r.uniform(0.05, 0.1)), speed=stack(lambda r: r.uniform(0.8, 1.2)))
    stages = {s: stack(lambda r: r.random() < 0.5) for s in STAGES}
    outcome = Outcome(stages=stages, progress=stack(lambda r: r.uniform(0, 100)),
                      success=stack(lambda r: r.random() < 0.5))
    return rollout, params, outcome


def write(root, task, batches, **kw):
    with DatasetWriter(root, task, **kw) as w:
        for b in batches:
            w.add(*b)
        w.set_summary({"written": sum(len(b[0]) for b in batches), "rejected": {"task_failed": 3}})
    return root


def concat_rollouts(batches):
    rs = [b[0] for b in batches]
    out = {}
    for name in ("tcp_pos", "tcp_quat", "gripper", "qpos", "object_pos", "object_quat", "action", "intrinsics",
                 "extrinsics"):
        out[name] = np.concatenate([getattr(r, name) for r in rs])
    out["images"] = {c: np.concatenate([r.images[c] for r in rs]) for c in rs[0].images}
    return out


@pytest.fixture
def task():
    return make_task()


@pytest.fixture
def batches(task):
    # Two batches with gaps in the episode indices (rejected episodes).
    return [make_batch(task, [0, 2, 3]), make_batch(task, [5, 9])]


# --------------------------------------------------------------------------------------------
# Round trip
# --------------------------------------------------------------------------------------------


def mujoco_rot6d(quat: np.ndarray) -> np.ndarray:
    """Reference 6-D rotation from MuJoCo's own quaternion -> matrix (mju_quat2Mat)."""
    out = np.empty(quat.shape[:-1] + (6,))
    for idx in np.ndindex(quat.shape[:-1]):
        m = np.empty(9)
        mujoco.mju_quat2Mat(m, quat[idx] / np.linalg.norm(quat[idx]))
        m = m.reshape(3, 3)
        out[idx] = np.concatenate([m[:, 0], m[:, 1]])
    return out


def test_round_trip_arrays_equal(tmp_path, task, batches):
    root = write(tmp_path / "ds", task, batches)
    store = load_dataset(root)
    ref = concat_rollouts(batches)
    n_ep = 5
    assert len(store) == n_ep and store.num_frames == n_ep * 6
    assert store.tasks == [task.instruction]
    assert store.camera_names == ["scene", "wrist"]
    expect_state = np.concatenate([ref["tcp_pos"], mujoco_rot6d(ref["tcp_quat"]), ref["gripper"][..., None]], -1)
    for e in range(n_ep):
        ep = store.episode(e)
        np.testing.assert_allclose(ep["observation.state"], expect_state[e], rtol=F32_RTOL, atol=1e-6)
        np.testing.assert_array_equal(ep["observation.eef_quat"], ref["tcp_quat"][e].astype(np.float32))
        np.testing.assert_array_equal(ep["observation.joints"], ref["qpos"][e].astype(np.float32))
        np.testing.assert_array_equal(ep[OBJECT_POSE_KEY],
                                      np.concatenate([ref["object_pos"][e], ref["object_quat"][e]], -1)
                                      .astype(np.float32))
        np.testing.assert_array_equal(ep["action"], ref["action"][e].astype(np.float32))
        for c, cam in enumerate(task.cameras.names):
            np.testing.assert_array_equal(ep[intrinsics_key(cam)], ref["intrinsics"][e, :, c].astype(np.float32))
            np.testing.assert_array_equal(ep[extrinsics_key(cam)], ref["extrinsics"][e, :, c].astype(np.float32))
            assert ep[image_key(cam)].dtype == np.uint8
            np.testing.assert_array_equal(ep[image_key(cam)], ref["images"][cam][e])  # PNG is bit-exact
        np.testing.assert_array_equal(ep["frame_index"], np.arange(6))
        np.testing.assert_array_equal(ep["episode_index"], np.full(6, e))
        np.testing.assert_array_equal(ep["index"], np.arange(6 * e, 6 * e + 6))
        np.testing.assert_array_equal(ep["task_index"], np.zeros(6))
        np.testing.assert_allclose(ep["timestamp"], np.arange(6) / task.fps, rtol=1e-6)
        assert ep["timestamp"].dtype == np.float32
    # The wrist camera's extrinsics differ between frames (they are per frame, not per episode).
    wrist = store.get(extrinsics_key("wrist"), 0)
    assert not np.allclose(wrist[0], wrist[1])
    # Which (seed, index) each episode came from.
    np.testing.assert_array_equal(store.episodes["bindgen/episode_seed_index"], [0, 2, 3, 5, 9])
    np.testing.assert_array_equal(store.episodes["bindgen/seed"], [7] * 5)
    params = EpisodeParams.concat([b[1] for b in batches])
    outcome_success = np.concatenate([b[2].success for b in batches])
    np.testing.assert_array_equal(store.episodes["bindgen/object_pos"], params.object_pos)
    np.testing.assert_array_equal(store.episodes["bindgen/cam_quat"], params.cam_quat)
    np.testing.assert_array_equal(store.episodes["bindgen/cam_fovy"], params.cam_fovy)
    np.testing.assert_array_equal(store.episodes["bindgen/success"], outcome_success)
    for s in STAGES:
        np.testing.assert_array_equal(store.episodes[f"bindgen/stage/{s}"],
                                      np.concatenate([b[2].stages[s] for b in batches]))
    assert store.bindgen["summary"] == {"written": 5, "rejected": {"task_failed": 3}}
    assert store.bindgen["seed"] == 7 and store.bindgen["cameras"] == ["scene", "wrist"]


def test_frame_access_and_chunks(tmp_path, task, batches):
    store = load_dataset(write(tmp_path / "ds", task, batches))
    ref = concat_rollouts(batches)
    # Single frame, arbitrary frames, and action chunks clamped at the episode end like LeRobot.
    np.testing.assert_array_equal(store.get(image_key("wrist"), 3, 4), ref["images"]["wrist"][3, 4])
    np.testing.assert_array_equal(store.images("scene", 1, [5, 0, 2]), ref["images"]["scene"][1, [5, 0, 2]])
    actions, pad = store.chunk("action", 2, 3, 5)
    np.testing.assert_array_equal(actions, ref["action"][2, [3, 4, 5, 5, 5]].astype(np.float32))
    np.testing.assert_array_equal(pad, [False, False, False, True, True])
    with pytest.raises(IndexError, match="out of range"):
        store.get("action", 5)
    with pytest.raises(IndexError, match="out of range"):
        store.get("action", 0, [6])
    with pytest.raises(KeyError, match="unknown feature"):
        store.get("observation.nope", 0)
    eager = load_dataset(store.root, images="eager")
    np.testing.assert_array_equal(eager.images("wrist", 4), ref["images"]["wrist"][4])
    none = load_dataset(store.root, images="none")
    assert image_key("scene") not in none.episode(0)
    with pytest.raises(DatasetError, match="images='none'"):
        none.images("scene", 0)
    # A torch DataLoader worker gets a pickled copy: it reads the same frames with a cache of its own.
    import pickle

    store.images("scene", 2)
    assert len(store._cache) > 0
    copy = pickle.loads(pickle.dumps(store))
    assert len(copy._cache) == 0 and len(store._cache) > 0
    np.testing.assert_array_equal(copy.images("scene", 2), ref["images"]["scene"][2])
    np.testing.assert_array_equal(copy.data["action"], store.data["action"])


def test_jpeg_round_trip_is_close(tmp_path, task):
    # Smooth images (JPEG's domain); random noise would not survive any lossy codec.
    rollout, params, outcome = make_batch(task, [0, 1], hw=(32, 48))
    yy, xx = np.mgrid[0:32, 0:48]
    for c in task.cameras.names:
        img = np.stack([xx * 5, yy * 7, xx + yy * 2], -1).clip(0, 255).astype(np.uint8)
        rollout.images[c][:] = img
    store = load_dataset(write(tmp_path / "ds", task, [(rollout, params, outcome)], image_format="jpeg"))
    got = store.images("scene", 1).astype(np.float64)
    assert np.abs(got - rollout.images["scene"][1]).mean() < 2.0  # quality 95
    with pytest.raises(UnknownChoiceError, match="valid choices: jpeg, png"):
        DatasetWriter(tmp_path / "x", task, image_format="webp")
    assert not (tmp_path / "x").exists()


def test_without_images(tmp_path, task):
    batch = make_batch(task, [0, 1], images=False)
    store = load_dataset(write(tmp_path / "ds", task, [batch]))
    assert store.image_keys == []
    np.testing.assert_array_equal(store.get("action", 1), batch[0].action[1].astype(np.float32))


# --------------------------------------------------------------------------------------------
# Stats
# --------------------------------------------------------------------------------------------


def test_stats_match_numpy(tmp_path, task, batches):
    store = load_dataset(write(tmp_path / "ds", task, batches))
    ref = concat_rollouts(batches)
    n_ep, t = 5, 6
    for key in ("observation.state", "action", intrinsics_key("scene"), extrinsics_key("wrist"), "timestamp",
                "frame_index", "index"):
        allf = store.data[key].astype(np.float64)
        s = store.stats[key]
        assert set(s) == set(STAT_KEYS)
        shape = store.features[key]["shape"]
        for k in ("min", "max", "mean", "std") + QUANTILE_KEYS:
            assert s[k].shape == tuple(shape), (key, k)
        np.testing.assert_allclose(s["min"], allf.min(0).reshape(shape), atol=STATS_ATOL)
        np.testing.assert_allclose(s["max"], allf.max(0).reshape(shape), atol=STATS_ATOL)
        np.testing.assert_allclose(s["mean"], allf.mean(0).reshape(shape), rtol=1e-9, atol=STATS_ATOL)
        np.testing.assert_allclose(s["std"], allf.std(0).reshape(shape), rtol=1e-9, atol=STATS_ATOL)
        assert s["count"].tolist() == [n_ep * t]
        # Episode quantiles are exact; dataset quantiles are their count-weighted mean (LeRobot's rule).
        per_ep = allf.reshape((n_ep, t) + allf.shape[1:])
        exact = np.quantile(per_ep, QUANTILES, axis=1)  # (5, n_ep, ...)
        for qi, qk in enumerate(QUANTILE_KEYS):
            np.testing.assert_allclose(store.episode_stats[key][qk], exact[qi].reshape((n_ep,) + tuple(shape)),
                                       atol=STATS_ATOL)
            np.testing.assert_allclose(s[qk], exact[qi].mean(0).reshape(shape), atol=STATS_ATOL)
    state = np.concatenate([ref["tcp_pos"], mujoco_rot6d(ref["tcp_quat"]), ref["gripper"][..., None]], -1)
    np.testing.assert_allclose(store.stats["observation.state"]["mean"], state.reshape(-1, 10).mean(0), atol=1e-6)
    for cam in task.cameras.names:
        px = ref["images"][cam].reshape(-1, 3).astype(np.float64) / 255.0
        s = store.stats[image_key(cam)]
        for k in ("min", "max", "mean", "std") + QUANTILE_KEYS:
            assert s[k].shape == (3, 1, 1)
        np.testing.assert_allclose(s["mean"].ravel(), px.mean(0), rtol=1e-9)
        np.testing.assert_allclose(s["std"].ravel(), px.std(0), rtol=1e-9)
        np.testing.assert_allclose(s["min"].ravel(), px.min(0))
        np.testing.assert_allclose(s["max"].ravel(), px.max(0))
        per_ep = ref["images"][cam].reshape(n_ep, -1, 3).astype(np.float64) / 255.0
        q = np.quantile(per_ep, QUANTILES, axis=1)  # (5, n_ep, 3)
        for qi, qk in enumerate(QUANTILE_KEYS):
            np.testing.assert_allclose(store.episode_stats[image_key(cam)][qk].reshape(n_ep, 3), q[qi], atol=1e-12)
        assert s["count"].tolist() == [n_ep * t]  # images counted per frame, as LeRobot counts sampled frames


# --------------------------------------------------------------------------------------------
# Schema as LeRobot's loader reads it
# --------------------------------------------------------------------------------------------


def test_lerobot_schema(tmp_path, task, batches):
    root = write(tmp_path / "ds", task, batches, config={"scene": "synthetic", "n": 5})
    info = json.loads((root / "meta/info.json").read_text())
    assert set(info) == LEROBOT_INFO_KEYS
    assert info["codebase_version"] == CODEBASE_VERSION == "v3.0"
    assert info["fps"] == 10 and isinstance(info["fps"], int)  # 1 / (0.02 s * 5)
    assert info["total_episodes"] == 5 and info["total_frames"] == 30 and info["total_tasks"] == 1
    assert info["splits"] == {"train": "0:5"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (1000, 100, 200)
    feats = info["features"]
    for cam in ("scene", "wrist"):
        assert {k: v for k, v in feats[image_key(cam)].items() if k != "description"} == {
            "dtype": "image", "shape": [12, 16, 3], "names": ["height", "width", "channels"]}
        assert feats[intrinsics_key(cam)]["dtype"] == "float32" and feats[intrinsics_key(cam)]["shape"] == [3, 3]
        assert feats[extrinsics_key(cam)]["shape"] == [4, 4]
    assert feats["observation.state"]["shape"] == [10] and len(feats["observation.state"]["names"]) == 10
    assert feats["observation.eef_quat"]["shape"] == [4]
    assert feats["observation.joints"] == {"dtype": "float32", "shape": [6], "names": list(task.arm_joints),
                                           "description": "Measured arm joint positions [rad], in the order of the "
                                                          "names."}
    assert feats[OBJECT_POSE_KEY]["shape"] == [7]
    assert feats["action"]["shape"] == [10] and feats["action"]["dtype"] == "float32"
    for k, v in DEFAULT_FEATURES.items():
        assert feats[k] == {"dtype": v["dtype"], "shape": [1], "names": None}
    assert all("/" not in k for k in feats)  # LeRobot's _validate_feature_names

    # Data file: exactly the features' columns, with the arrow types of LeRobot's HF features.
    data = pq.ParquetFile(root / "data/chunk-000/file-000.parquet")
    schema = data.schema_arrow
    assert schema.names == list(feats)
    image_struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # datasets.Image()
    for k, ft in feats.items():
        typ = schema.field(k).type
        if ft["dtype"] == "image":
            assert typ == image_struct
        elif ft["shape"] == [1]:
            assert typ == pa.from_numpy_dtype(np.dtype(ft["dtype"]))  # datasets.Value
        elif len(ft["shape"]) == 1:
            assert typ == pa.list_(pa.float32(), ft["shape"][0])  # datasets.Sequence(length=n)
        else:
            assert typ == pa.list_(pa.list_(pa.float32()))  # datasets.Array2D storage
    hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert hf[image_key("scene")] == {"_type": "Image"}
    assert hf["timestamp"] == {"dtype": "float32", "_type": "Value"}
    assert hf["action"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 10, "_type": "Sequence"}
    assert hf[intrinsics_key("wrist")] == {"shape": [3, 3], "dtype": "float32", "_type": "Array2D"}
    assert data.metadata.num_row_groups == 5  # one row group per episode
    first = data.read_row_group(0, columns=[image_key("scene")]).column(0)[0].as_py()
    assert first["path"] == "frame-000000.png" and first["bytes"][:8] == b"\x89PNG\r\n\x1a\n"

    # Episodes metadata.
    ep = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    required = {"episode_index": pa.int64(), "tasks": pa.list_(pa.string()), "length": pa.int64(),
                "data/chunk_index": pa.int64(), "data/file_index": pa.int64(), "dataset_from_index": pa.int64(),
                "dataset_to_index": pa.int64(), "meta/episodes/chunk_index": pa.int64(),
                "meta/episodes/file_index": pa.int64()}
    for name, typ in required.items():
        assert ep.schema.field(name).type == typ, name
    rows = ep.to_pylist()
    assert [r["episode_index"] for r in rows] == list(range(5))
    assert [r["tasks"] for r in rows] == [[task.instruction]] * 5
    assert [(r["dataset_from_index"], r["dataset_to_index"]) for r in rows] == [(6 * i, 6 * i + 6) for i in range(5)]
    for k in feats:
        for s in STAT_KEYS:
            assert f"stats/{k}/{s}" in ep.column_names
    assert rows[0]["stats/observation.images.scene/mean"].__len__() == 3  # (3, 1, 1) nested lists
    assert rows[0]["stats/action/count"] == [6]
    assert rows[3]["bindgen/episode_seed_index"] == 5

    # Tasks: pandas restores the task string as the index (LeRobot: tasks.iloc[i].name, tasks.loc[task]).
    tasks = pq.read_table(root / "meta/tasks.parquet")
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["__index_level_0__"]
    assert tasks.column("__index_level_0__").to_pylist() == [task.instruction]
    assert tasks.column("task_index").to_pylist() == [0]

    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(feats)
    assert all(set(v) == set(STAT_KEYS) for v in stats.values())
    bindgen = json.loads((root / "meta/bindgen.json").read_text())
    assert bindgen["config"] == {"scene": "synthetic", "n": 5}
    # Nothing but the LeRobot layout and our metadata file.
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/bindgen.json", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/stats.json", "meta/tasks.parquet"]


def test_non_integer_fps_is_recorded_as_float(tmp_path):
    task = make_task(control_dt=0.03, record_every=1)  # 33.33 fps
    root = write(tmp_path / "ds", task, [make_batch(task, [0])])
    info = json.loads((root / "meta/info.json").read_text())
    assert info["fps"] == pytest.approx(1 / 0.03)
    ts = load_dataset(root).get("timestamp", 0)
    np.testing.assert_allclose(ts, np.arange(6) * 0.03, rtol=1e-6)


def test_data_files_roll_over_by_size(tmp_path, task):
    # 64x64 random images do not compress: ~25 KiB per frame, 20 frames per episode -> ~0.5 MiB per
    # episode, so a 1 MiB limit gives 2 episodes per file and chunks_size=2 gives 2 files per chunk.
    batches = [make_batch(task, np.arange(i * 4, i * 4 + 4), t=20, hw=(64, 64)) for i in range(2)]
    root = write(tmp_path / "ds", task, batches, data_files_size_in_mb=1, chunks_size=2)
    files = sorted(str(p.relative_to(root)) for p in (root / "data").rglob("*.parquet"))
    assert files == ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                     "data/chunk-001/file-000.parquet", "data/chunk-001/file-001.parquet"]
    for f in files:
        assert (root / f).stat().st_size < 1.2 * 1024**2
    store = load_dataset(root)
    assert list(zip(store.episodes["data/chunk_index"], store.episodes["data/file_index"], strict=True)) == [
        (0, 0), (0, 0), (0, 1), (0, 1), (1, 0), (1, 0), (1, 1), (1, 1)]
    ref = concat_rollouts(batches)
    for e in (0, 3, 4, 7):
        np.testing.assert_array_equal(store.images("wrist", e), ref["images"]["wrist"][e])
        np.testing.assert_array_equal(store.get("action", e), ref["action"][e].astype(np.float32))
    # Each data file's rows are the consecutive global indices of its episodes.
    for f in files:
        idx = pq.read_table(root / f, columns=["index"]).column(0).to_numpy()
        np.testing.assert_array_equal(idx, np.arange(idx[0], idx[0] + len(idx)))


# --------------------------------------------------------------------------------------------
# Determinism and the process pool
# --------------------------------------------------------------------------------------------


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_output_independent_of_workers_and_batching(tmp_path, task):
    b1 = [make_batch(task, [0, 1, 4, 6, 7])]
    b2 = [make_batch(task, [0, 1]), make_batch(task, [4]), make_batch(task, [6, 7])]
    a = write(tmp_path / "a", task, b1, workers=0)
    b = write(tmp_path / "b", task, b2, workers=2, max_pending=1)  # process pool, frames in shared memory
    c = write(tmp_path / "c", task, b2, workers=1, start_method="fork")
    d = write(tmp_path / "d", task, b1, workers=2, pool="thread")
    with pytest.MonkeyPatch.context() as mp:  # no room in shared memory: frames pickled per episode
        mp.setattr(dataset_mod.frames, "SHM_HEADROOM", 0.0)
        e = write(tmp_path / "e", task, b2, workers=2)
    ta = tree_bytes(a)
    for other in (tree_bytes(b), tree_bytes(c), tree_bytes(d), tree_bytes(e)):
        assert ta.keys() == other.keys()
        for k in ta:
            assert ta[k] == other[k], k


# --------------------------------------------------------------------------------------------
# Validation on load
# --------------------------------------------------------------------------------------------


def test_load_validation(tmp_path, task, batches):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    root = write(tmp_path / "ds", task, batches)
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(DatasetError, match="codebase_version 'v2.1'.*'v3.0'"):
        load_dataset(root)
    info_path.write_text(json.dumps({**info, "total_frames": 31}))
    with pytest.raises(DatasetError, match="total_frames=31"):
        load_dataset(root)
    info_path.write_text(json.dumps(info))
    (root / "data/chunk-000/file-000.parquet").rename(root / "moved.parquet")
    with pytest.raises(DatasetError, match="file-000.parquet is missing"):
        load_dataset(root)
    (root / "moved.parquet").rename(root / "data/chunk-000/file-000.parquet")
    assert len(load_dataset(root)) == 5
    info_path.unlink()
    with pytest.raises(DatasetError, match="info.json is missing"):
        load_dataset(root)
    with pytest.raises(UnknownChoiceError, match="valid choices: eager, lazy, none"):
        load_dataset(root, images="some")


def to_legacy_names(root: Path) -> None:
    """Rewrites a dataset in place as bindgen wrote it before the `cameras.*` / `privileged.*` layout: camera
    matrices under `observation.cameras.<cam>.*`, the object pose as `observation.environment_state`, no
    feature descriptions (the data files keep their row groups)."""
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    old = {k: legacy_name(k) or k for k in info["features"]}
    info["features"] = {old[k]: {f: v for f, v in ft.items() if f != "description"}
                        for k, ft in info["features"].items()}
    info_path.write_text(json.dumps(info))
    stats_path = root / "meta/stats.json"
    stats_path.write_text(json.dumps({old.get(k, k): v for k, v in json.loads(stats_path.read_text()).items()}))

    def rename(name: str) -> str:
        if name.startswith("stats/"):
            key, stat = name[len("stats/"):].rsplit("/", 1)
            return f"stats/{old.get(key, key)}/{stat}"
        return old.get(name, name)

    for path in glob.glob(str(root / "meta/episodes/*/*.parquet")):
        table = pq.read_table(path)
        pq.write_table(table.rename_columns([rename(c) for c in table.column_names]), path)
    for path in glob.glob(str(root / "data/*/*.parquet")):
        pf = pq.ParquetFile(path)
        groups = [pf.read_row_group(g) for g in range(pf.metadata.num_row_groups)]
        hf = json.loads(pf.schema_arrow.metadata[b"huggingface"])
        hf["info"]["features"] = {old.get(k, k): v for k, v in hf["info"]["features"].items()}
        schema = pa.schema([pa.field(old.get(f.name, f.name), f.type) for f in pf.schema_arrow],
                           metadata={b"huggingface": json.dumps(hf).encode()})
        pf.close()
        with pq.ParquetWriter(path, schema) as w:
            for t in groups:
                w.write_table(pa.Table.from_arrays(t.columns, schema=schema))


def test_features_name_and_describe_their_conventions(tmp_path, task, batches):
    """A dataset explains itself: every feature bindgen writes has names or a description stating its frame,
    units and layout, and meta/bindgen.json repeats the conventions."""
    root = write(tmp_path / "ds", task, batches)
    feats = json.loads((root / "meta/info.json").read_text())["features"]
    for k, ft in feats.items():
        if k not in DEFAULT_FEATURES:
            assert ft["description"], k
    state = feats["observation.state"]
    assert state["names"] == ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21", "gripper"]
    assert "6-D rotation" in state["description"] and "first two columns" in state["description"]
    assert "robot base" in state["description"] and "[m]" in state["description"]
    action = feats["action"]
    assert action["names"] == state["names"][:9] + ["gripper_cmd"]
    assert "ABSOLUTE" in action["description"] and "not a delta" in action["description"]
    assert "0.04 = open, 0 = closed" in action["description"]  # the task's gripper commands
    for cam in task.cameras.names:
        ext = feats[extrinsics_key(cam)]["description"]
        assert "world (= robot base) to camera" in ext and "OpenCV" in ext and "x right, y down, z forward" in ext
        assert "pixels" in feats[intrinsics_key(cam)]["description"]
        assert intrinsics_key(cam) in feats[image_key(cam)]["description"]
    assert feats[OBJECT_POSE_KEY]["names"] == ["x", "y", "z", "qw", "qx", "qy", "qz"]
    assert "Privileged" in feats[OBJECT_POSE_KEY]["description"]
    conv = json.loads((root / "meta/bindgen.json").read_text())["conventions"]
    assert conv["observation.state"] == state["description"] and conv["action"] == action["description"]
    assert "OpenCV" in conv["frames"] and "robot base" in conv["frames"]
    assert set(conv) >= {"extrinsics", OBJECT_POSE_KEY, "policy_inputs", "cameras.scene", "cameras.wrist"}
    # Descriptions are stored in info.json only: the loader and the data files' HF features ignore them.
    assert load_dataset(root).features["action"]["description"] == action["description"]


def test_lerobot_feeds_a_policy_no_calibration_and_no_privileged_state(tmp_path, task, batches):
    """LeRobot's `dataset_to_policy_features` turns every `observation*` key into a policy input (the
    non-image ones STATE, `observation.environment_state` ENV) and `action*` into its output; the camera
    matrices and the object pose are stored under keys it skips."""
    root = write(tmp_path / "ds", task, batches)
    feats = json.loads((root / "meta/info.json").read_text())["features"]
    fed = lerobot_policy_keys(feats)
    assert sorted(fed) == sorted([image_key(c) for c in task.cameras.names]
                                 + ["observation.state", "observation.eef_quat", "observation.joints", "action"])
    assert "observation.environment_state" not in feats
    assert not [k for k in fed if "intrinsics" in k or "extrinsics" in k or "object" in k or "cameras" in k]
    for cam in task.cameras.names:  # still stored, and loaded by LeRobot (every feature is a data column)
        assert intrinsics_key(cam) == f"cameras.{cam}.intrinsics" and intrinsics_key(cam) in feats
        assert extrinsics_key(cam) == f"cameras.{cam}.extrinsics" and extrinsics_key(cam) in feats
    assert OBJECT_POSE_KEY == "privileged.object_pose" and OBJECT_POSE_KEY in feats
    names = pq.ParquetFile(root / "data/chunk-000/file-000.parquet").schema_arrow.names
    assert OBJECT_POSE_KEY in names and extrinsics_key("wrist") in names


def test_datasets_with_the_old_key_names_still_load(tmp_path, task, batches):
    new = load_dataset(write(tmp_path / "new", task, batches))
    root = write(tmp_path / "old", task, batches)
    to_legacy_names(root)
    assert "observation.cameras.wrist.extrinsics" in json.loads((root / "meta/info.json").read_text())["features"]
    old = load_dataset(root)
    assert list(old.features) == list(new.features)  # today's names, in the same order
    assert old.info["legacy_renames"] == {"observation.environment_state": OBJECT_POSE_KEY,
                                          **{f"observation.cameras.{c}.{m}": f"cameras.{c}.{m}"
                                             for c in task.cameras.names for m in ("intrinsics", "extrinsics")}}
    assert old.camera_names == new.camera_names == ["scene", "wrist"]
    for key in (OBJECT_POSE_KEY, intrinsics_key("scene"), extrinsics_key("wrist"), "observation.state"):
        np.testing.assert_array_equal(old.get(key, 3), new.get(key, 3), err_msg=key)
        np.testing.assert_array_equal(old.stats[key]["mean"], new.stats[key]["mean"], err_msg=key)
        np.testing.assert_array_equal(old.episode_stats[key]["max"], new.episode_stats[key]["max"], err_msg=key)
    np.testing.assert_array_equal(old.images("wrist", 4), new.images("wrist", 4))
    assert "observation.environment_state" not in old.features and "legacy_renames" not in new.info


# --------------------------------------------------------------------------------------------
# The real LeRobot loader (where it can be installed; not in our env)
# --------------------------------------------------------------------------------------------


def test_lerobot_loader(tmp_path, task, batches):
    pytest.importorskip("lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = write(tmp_path / "ds", task, batches)
    ref = concat_rollouts(batches)
    fps = json.loads((root / "meta/info.json").read_text())["fps"]
    ds = LeRobotDataset("bindgen/synthetic", root=root, delta_timestamps={"action": [i / fps for i in range(4)]})
    assert ds.num_episodes == 5 and ds.num_frames == 30 and ds.fps == fps
    item = ds[6 * 2 + 4]  # episode 2, frame 4
    assert item["task"] == task.instruction
    assert int(item["episode_index"]) == 2 and int(item["frame_index"]) == 4
    img = item[image_key("wrist")].numpy()  # (3, H, W) float in [0, 1]
    np.testing.assert_allclose(img, ref["images"]["wrist"][2, 4].transpose(2, 0, 1) / 255.0, atol=1e-6)
    np.testing.assert_array_equal(item[extrinsics_key("wrist")].numpy(),
                                  ref["extrinsics"][2, 4, 1].astype(np.float32))
    np.testing.assert_array_equal(item["action"].numpy(), ref["action"][2, [4, 5, 5, 5]].astype(np.float32))
    np.testing.assert_array_equal(item["action_is_pad"].numpy(), [False, False, True, True])
    assert ds.meta.stats["observation.state"]["mean"].shape == (10,)


@pytest.mark.parametrize("shape", [(3, 5, 7, 3), (2, 4, 4, 3), (1, 1, 1, 3)])  # odd, even, one pixel
def test_channel_histograms_equal_per_channel_bincounts(shape):
    from bindgen.dataset import channel_histograms

    rng = np.random.default_rng(sum(shape))
    imgs = rng.integers(0, 256, shape, dtype=np.uint8)
    imgs.reshape(-1, 3)[0] = (0, 255, 7)  # extremes in every byte position of the first pair
    for x in (imgs, imgs[:, ::-1]):  # contiguous and not
        ref = np.stack([np.bincount(x[..., c].ravel(), minlength=256) for c in range(3)])
        np.testing.assert_array_equal(channel_histograms(x), ref)


def test_writer_takes_image_stats_from_given_histograms(task, tmp_path):
    """With `Rollout.image_hist` the episode image stats come from those counts (here deliberately not the
    frames'), and counts of the wrong shape are refused by name."""
    rollout, params, outcome = make_batch(task, [0, 1])
    cams = task.cameras.names
    fake = np.zeros((2, 3, 256), np.int64)
    t, h, w = rollout.images[cams[0]].shape[1:4]
    fake[:, :, 7] = t * h * w  # every pixel 7 in every channel
    hist = {c: fake.copy() for c in cams}
    store = load_dataset(write(tmp_path / "ds", task, [(dataclasses.replace(rollout, image_hist=hist), params,
                                                        outcome)]))
    for c in cams:
        s = store.episode_stats[image_key(c)]
        np.testing.assert_allclose(s["min"].reshape(2, 3), 7 / 255)
        np.testing.assert_allclose(s["max"].reshape(2, 3), 7 / 255)
    real = load_dataset(write(tmp_path / "ds2", task, [(rollout, params, outcome)]))
    assert real.episode_stats[image_key(cams[0])]["max"].max() > 200 / 255  # the frames' own stats differ
    bad = {c: fake[:, :, :128] for c in cams}
    with pytest.raises(ShapeError, match=r"image_hist must hold \(2, 3, 256\)"):
        write(tmp_path / "ds3", task, [(dataclasses.replace(rollout, image_hist=bad), params, outcome)])
    assert not (tmp_path / "ds3").exists()
