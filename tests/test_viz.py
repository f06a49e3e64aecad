"""Rerun logging: the .rrd verifies with the rerun CLI and holds the logged poses, K and images."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_dataset import make_batch, make_task, write  # noqa: E402

from bindgen.errors import BindgenError, ShapeError  # noqa: E402
from bindgen.viz import (  # noqa: E402
    camera_to_world,
    log_candidates,
    log_dataset,
    log_episodes,
    log_trajectory,
    open_recording,
    probability_colors,
    rrd_entity_paths,
)

rerun_chunk = pytest.importorskip("rerun.chunk")

F32_ATOL = 1e-5  # rerun stores transforms and K as float32


def rerun_cli() -> str:
    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else "rerun"


def verify(path: Path) -> None:
    res = subprocess.run([rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def read_chunks(path: Path) -> dict[str, list]:
    """entity path -> record batches of its chunks."""
    out: dict[str, list] = {}
    for ch in rerun_chunk.RrdReader(path).stream():
        out.setdefault(ch.entity_path.lstrip("/"), []).append(ch.to_record_batch())
    return out


def column(batches: list, name: str) -> tuple[np.ndarray, list]:
    """(step values, values) of a component column over an entity's chunks, sorted by step."""
    steps, vals = [], []
    for rb in batches:
        if name not in rb.schema.names:
            continue
        col = rb.column(name).to_pylist()
        st = rb.column("step").to_pylist() if "step" in rb.schema.names else [None] * len(col)
        steps += st
        vals += col
    order = np.argsort([s if s is not None else -1 for s in steps], kind="stable")
    return np.asarray(steps, dtype=object)[order], [vals[i] for i in order]


def test_log_episodes_verifies_and_holds_the_episode(tmp_path):
    task = make_task()
    rollout, params, outcome = make_batch(task, [3, 8, 11], t=5, hw=(12, 16))
    path = log_episodes(tmp_path / "demo.rrd", task, rollout, params, outcome, max_episodes=2)
    assert path == tmp_path / "demo.rrd" and path.stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo.rrd"]  # no temp file left
    verify(path)

    ents = set(rrd_entity_paths(path))
    for idx in ("000003", "000008"):
        ep = f"world/episode_{idx}"
        for sub in ("tcp", "tcp/trajectory", "object", "object/box", "target", "cameras/scene", "cameras/scene/image",
                    "cameras/wrist", "cameras/wrist/image"):
            assert f"{ep}/{sub}" in ents, f"{ep}/{sub}"
        assert f"plots/episode_{idx}/gripper" in ents
    assert not any("episode_000011" in e for e in ents)  # max_episodes=2

    chunks = read_chunks(path)
    b = 1  # second episode (seed index 8)
    ep = "world/episode_000008"
    for c, cam in enumerate(task.cameras.names):
        steps, mats = column(chunks[f"{ep}/cameras/{cam}"], "Transform3D:mat3x3")
        _, trans = column(chunks[f"{ep}/cameras/{cam}"], "Transform3D:translation")
        assert list(steps) == list(range(5, 10))  # after the first episode's 5 frames
        ref = np.linalg.inv(rollout.extrinsics[b, :, c])  # camera-to-world
        got_r = np.array([np.asarray(m[0]).reshape(3, 3, order="F") for m in mats])  # rerun: column-major
        np.testing.assert_allclose(got_r, ref[:, :3, :3], atol=F32_ATOL)
        np.testing.assert_allclose(np.array([t[0] for t in trans]), ref[:, :3, 3], atol=F32_ATOL)
        _, ks = column(chunks[f"{ep}/cameras/{cam}/image"], "Pinhole:image_from_camera")
        np.testing.assert_allclose(np.asarray(ks[0][0]).reshape(3, 3, order="F"), rollout.intrinsics[b, 0, c],
                                   atol=F32_ATOL)
        _, res = column(chunks[f"{ep}/cameras/{cam}/image"], "Pinhole:resolution")
        assert list(res[0][0]) == [16, 12]
        _, xyz = column(chunks[f"{ep}/cameras/{cam}/image"], "Pinhole:camera_xyz")
        assert list(xyz[0][0]) == [3, 2, 5]  # Right, Down, Forward (OpenCV)
        _, buffers = column(chunks[f"{ep}/cameras/{cam}/image"], "Image:buffer")
        assert len(buffers) == 5
        np.testing.assert_array_equal(np.asarray(buffers[2][0], dtype=np.uint8).reshape(12, 16, 3),
                                      rollout.images[cam][b, 2])
    # The wrist camera moves: its logged camera-to-world differs between frames.
    _, trans = column(chunks[f"{ep}/cameras/wrist"], "Transform3D:translation")
    assert not np.allclose(trans[0][0], trans[1][0])
    # TCP path (from the episode's first step) and object pose per frame.
    steps, strips = column(chunks[f"{ep}/tcp/trajectory"], "LineStrips3D:strips")
    assert list(steps) == [5]
    np.testing.assert_allclose(np.asarray(strips[0][0]), rollout.tcp_pos[b], atol=F32_ATOL)
    _, obj = column(chunks[f"{ep}/object"], "Transform3D:translation")
    np.testing.assert_allclose(np.array([t[0] for t in obj]), rollout.object_pos[b], atol=F32_ATOL)
    _, quats = column(chunks[f"{ep}/object"], "Transform3D:quaternion")
    q = rollout.object_quat[b]
    np.testing.assert_allclose(np.array([x[0] for x in quats]), np.concatenate([q[:, 1:], q[:, :1]], -1),
                               atol=F32_ATOL)  # rerun quaternions are xyzw


def cleared_at(chunks: dict, entity: str) -> list:
    """Steps at which `entity` was cleared recursively (`rr.Clear(recursive=True)`)."""
    steps, vals = column(chunks.get(entity, []), "Clear:is_recursive")
    return [s for s, v in zip(steps, vals, strict=True) if v and v[0]]


def test_episodes_play_one_after_another_each_alone(tmp_path):
    """A dataset's episodes follow each other on the step timeline; each one's entities (cameras, frustums,
    trajectory, box, plots) exist from its first step and are cleared where the next one starts."""
    task = make_task()
    root = write(tmp_path / "ds", task, [make_batch(task, [2, 5], t=4), make_batch(task, [6], t=3)])
    chunks = read_chunks(log_dataset(root, tmp_path / "all.rrd", max_episodes=10))
    spans = {"000002": (0, 4), "000005": (4, 8), "000006": (8, 11)}  # [first step, first step of the next)
    for label, (lo, hi) in spans.items():
        ent = f"world/episode_{label}"
        for cam in task.cameras.names:
            steps, _ = column(chunks[f"{ent}/cameras/{cam}"], "Transform3D:translation")
            assert list(steps) == list(range(lo, hi)), (label, cam)
            steps, _ = column(chunks[f"{ent}/cameras/{cam}/image"], "Pinhole:image_from_camera")
            assert list(steps) == list(range(lo, hi))
        for sub, comp in (("tcp/trajectory", "LineStrips3D:strips"), ("object/box", "Boxes3D:half_sizes"),
                          ("target", "Cylinders3D:radii"), ("outcome", "TextDocument:text")):
            steps, _ = column(chunks[f"{ent}/{sub}"], comp)
            assert list(steps) == [lo], (label, sub)  # not static: gone with its episode
        assert cleared_at(chunks, ent) == [hi] and cleared_at(chunks, f"plots/episode_{label}") == [hi]
    _, text = column(chunks["world/episode_000005/outcome"], "TextDocument:text")
    assert text[0][0].startswith("dataset episode 1 of 3 (seed 7, episode index 5)")
    # episode= in the CLI logs one episode alone, from step 0.
    chunks = read_chunks(log_dataset(root, tmp_path / "one.rrd", episodes=[2]))
    assert not any("episode_000002" in e or "episode_000005" in e for e in chunks)
    steps, _ = column(chunks["world/episode_000006/cameras/wrist"], "Transform3D:translation")
    assert list(steps) == [0, 1, 2]


def test_a_dataset_with_the_old_key_names_views(tmp_path):
    from test_dataset import to_legacy_names

    task = make_task()
    batch = make_batch(task, [2, 5], t=4)
    root = write(tmp_path / "ds", task, [batch])
    to_legacy_names(root)
    path = log_dataset(root, tmp_path / "old.rrd")
    verify(path)
    chunks = read_chunks(path)
    _, obj = column(chunks["world/episode_000005/object"], "Transform3D:translation")
    np.testing.assert_allclose(np.array([t[0] for t in obj]), batch[0].object_pos[1], atol=F32_ATOL)
    _, trans = column(chunks["world/episode_000005/cameras/wrist"], "Transform3D:translation")
    ref = np.linalg.inv(batch[0].extrinsics[1, :, 1].astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(np.array([t[0] for t in trans]), ref[:, :3, 3], atol=F32_ATOL)


def test_log_dataset_from_disk(tmp_path):
    task = make_task()
    batches = [make_batch(task, [2, 5], t=4), make_batch(task, [6], t=4)]
    root = write(tmp_path / "ds", task, batches)
    path = log_dataset(root, tmp_path / "view.rrd", max_episodes=2)
    verify(path)
    ents = set(rrd_entity_paths(path))
    assert {"world/episode_000002/cameras/wrist/image", "world/episode_000005/object/box"} <= ents
    assert not any("episode_000006" in e for e in ents)
    chunks = read_chunks(path)
    rollout = batches[0][0]
    _, trans = column(chunks["world/episode_000005/cameras/wrist"], "Transform3D:translation")
    ref = np.linalg.inv(rollout.extrinsics[1, :, 1].astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(np.array([t[0] for t in trans]), ref[:, :3, 3], atol=F32_ATOL)
    _, buffers = column(chunks["world/episode_000005/cameras/scene/image"], "Image:buffer")
    np.testing.assert_array_equal(np.asarray(buffers[3][0], dtype=np.uint8).reshape(12, 16, 3),
                                  rollout.images["scene"][1, 3])
    _, strips = column(chunks["world/episode_000002/tcp/trajectory"], "LineStrips3D:strips")
    np.testing.assert_allclose(np.asarray(strips[0][0]), rollout.tcp_pos[0], atol=F32_ATOL)
    _, half = column(chunks["world/episode_000002/object/box"], "Boxes3D:half_sizes")
    np.testing.assert_allclose(half[0][0], [task.object_half_size] * 3, atol=F32_ATOL)
    with pytest.raises(BindgenError, match=r"episode 3 out of range \[0, 3\)"):
        log_dataset(root, tmp_path / "bad.rrd", episodes=[3])
    assert not (tmp_path / "bad.rrd").exists()


def test_camera_to_world_matches_matrix_inverse():
    task = make_task()
    rollout, _, _ = make_batch(task, [0, 1], t=3)
    np.testing.assert_allclose(camera_to_world(rollout.extrinsics), np.linalg.inv(rollout.extrinsics), atol=1e-12)


def test_policy_helpers(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "policy.rrd"
    rec = open_recording(path)
    pts = rng.normal(size=(40, 3))
    probs = rng.random(40)
    log_candidates(pts, probs, 7, recording=rec)
    log_trajectory("predicted", rng.normal(size=(8, 3)), 7, recording=rec)
    with pytest.raises(ShapeError, match=r"points must be \(V, 3\) and probs \(V,\), got \(40, 3\) and \(39,\)"):
        log_candidates(pts, probs[:39], 7, recording=rec)
    with pytest.raises(ShapeError, match=r"must be \(T, 3\)"):
        log_trajectory("bad", np.zeros((8, 2)), 7, recording=rec)
    rec.flush()
    rec.disconnect()
    verify(path)
    chunks = read_chunks(path)
    steps, colors = column(chunks["world/policy/candidates"], "Points3D:colors")
    assert list(steps) == [7]
    np.testing.assert_array_equal(np.asarray(colors[0], dtype=np.uint32),
                                  probability_colors(probs).astype(np.uint32) @ np.array([1 << 24, 1 << 16, 1 << 8, 1],
                                                                                          dtype=np.uint32))
    assert "world/policy/trajectories/predicted" in chunks
    assert "world/policy/trajectories/predicted/points" in chunks


def test_probability_colors():
    c = probability_colors(np.array([0.0, 0.5, 2.0]))
    assert c.dtype == np.uint8 and c.shape == (3, 4)
    np.testing.assert_array_equal(c[2], [253, 231, 37, 255])  # the max maps to viridis' top
    np.testing.assert_array_equal(c[0], [68, 1, 84, 40])  # zero: viridis' bottom, faint
    np.testing.assert_array_equal(c[1, :3], [59, 82, 139])  # 0.25 of the max: the 0.25 anchor
    np.testing.assert_array_equal(probability_colors(np.zeros(2))[:, 3], [40, 40])


def test_bad_paths_leave_nothing(tmp_path):
    task = make_task()
    rollout, params, outcome = make_batch(task, [0, 1], t=2)
    with pytest.raises(BindgenError, match=r"must be a \.rrd file"):
        log_episodes(tmp_path / "x.txt", task, rollout, params)
    with pytest.raises(BindgenError, match="is not a directory"):
        log_episodes(tmp_path / "nope" / "x.rrd", task, rollout, params)
    with pytest.raises(ShapeError, match="params has 1 episodes, rollout has 2"):
        log_episodes(tmp_path / "x.rrd", task, rollout, params.take(slice(0, 1)))
    with pytest.raises(BindgenError, match="max_episodes must be a positive integer"):
        log_episodes(tmp_path / "x.rrd", task, rollout, params, max_episodes=0)
    assert list(tmp_path.iterdir()) == []


def test_bindgen_imports_and_writes_datasets_without_rerun(tmp_path):
    # A meta-path hook makes `import rerun` fail, as on a GPU machine without rerun-sdk.
    code = f"""
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == "rerun" or name.startswith("rerun."):
            raise ImportError("blocked")
sys.meta_path.insert(0, Block())
sys.path.insert(0, {str(Path(__file__).parent)!r})
import bindgen, bindgen.viz, bindgen.dataset
from test_dataset import make_task, make_batch, write
task = make_task()
write({str(tmp_path / 'ds')!r}, task, [make_batch(task, [0])])
try:
    bindgen.viz.log_episodes({str(tmp_path / 'x.rrd')!r}, task, *make_batch(task, [0])[:2])
except bindgen.errors.BindgenError as e:
    print("ERR", e)
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent)})
    assert res.returncode == 0, res.stderr
    assert "ERR rerun logging needs the rerun-sdk package" in res.stdout
    assert (tmp_path / "ds" / "meta" / "info.json").is_file()
