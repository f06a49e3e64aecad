"""The LeRobot dataset writer's bad input and failure paths: an existing output without overwrite, a directory that
is not a dataset, an unwritable parent, malformed batches, an error mid-write, a dropped writer, shared-memory and
frame buffers; after each, nothing half-written is left (the round trip and schema: tests/test_dataset.py)."""

from __future__ import annotations

import dataclasses
import glob
import os
from pathlib import Path

import numpy as np
import pytest
import test_dataset
from test_dataset import make_batch, tree_bytes, write

import bindgen.dataset as dataset_mod
from bindgen.dataset import DatasetWriter, check_output, load_dataset
from bindgen.errors import BindgenError, OutputExistsError, ShapeError

task, batches = test_dataset.task, test_dataset.batches  # its fixtures


def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir())


def test_existing_output_without_overwrite(tmp_path, task, batches):
    root = write(tmp_path / "ds", task, batches)
    before = tree_bytes(root)
    with pytest.raises(OutputExistsError, match=f"{root}.*overwrite=true"):
        check_output(root, overwrite=False)
    with pytest.raises(OutputExistsError, match="overwrite=true"):
        DatasetWriter(root, task)
    assert tree_bytes(root) == before and leftovers(tmp_path) == ["ds"]
    # overwrite=true replaces it, and only once the new dataset is complete.
    new = [make_batch(task, [0], seed=8)]
    with DatasetWriter(root, task, overwrite=True) as w:
        w.add(*new[0])
        assert tree_bytes(root) == before  # still the old one while writing
    store = load_dataset(root)
    assert len(store) == 1 and store.episodes["bindgen/seed"].tolist() == [8]
    assert leftovers(tmp_path) == ["ds"]


def test_overwrite_refuses_a_directory_that_is_not_a_dataset(tmp_path, task):
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "notes.txt").write_text("keep me")
    with pytest.raises(BindgenError, match="not a dataset"):
        check_output(tmp_path / "home", overwrite=True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(BindgenError, match="not a directory"):
        check_output(tmp_path / "file", overwrite=True)
    assert (tmp_path / "home" / "notes.txt").read_text() == "keep me"


def test_unwritable_parent(tmp_path, task):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(BindgenError, match=f"cannot write output .*{tmp_path / 'afile'} is not a directory"):
        check_output(tmp_path / "afile" / "ds", overwrite=False)
    if os.geteuid() != 0:  # root can write into a read-only directory
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(BindgenError, match="not writable"):
            check_output(ro / "ds", overwrite=False)
    if os.access("/proc", os.F_OK):
        with pytest.raises(BindgenError, match="not writable"):
            check_output("/proc/bindgen-test/ds", overwrite=False)


def _shm_files() -> set[str]:
    return set(glob.glob(os.path.join(dataset_mod.SHM_DIR, f"bindgen-frames-{os.getpid()}-*")))


def test_shared_memory_batches_are_removed_when_written_or_aborted(tmp_path, task, batches):
    before = _shm_files()
    with DatasetWriter(tmp_path / "ok", task, workers=2) as w:
        w.add(*batches[0])
        assert len(_shm_files() - before) == 1  # the batch's frames, read by the encoder processes
    assert _shm_files() == before
    with pytest.raises(KeyboardInterrupt):
        with DatasetWriter(tmp_path / "aborted", task, workers=2, max_pending=100) as w:
            w.add(*batches[0])
            w.add(*batches[1])
            raise KeyboardInterrupt
    assert _shm_files() == before
    assert leftovers(tmp_path) == ["ok"]


def _frames_batch(task, index, capacity, rows, seed):
    """A batch of `len(rows)` episodes whose frames are rows `rows` of a (capacity, ...) frame array, plus
    that array and the same batch with its images inline (the reference)."""
    full = make_batch(task, list(range(1000 * seed, 1000 * seed + capacity)))
    ref = (full[0].take(rows), full[1].take(rows), full[2].take(rows))
    ref = (ref[0], dataclasses.replace(ref[1], index=np.asarray(index)), ref[2])
    return full[0].images, ref


def test_frame_buffers_write_the_same_dataset_and_are_reused(tmp_path, task):
    """Frames handed over in the writer's shared-memory buffers (rows chosen out of a larger batch, as the
    generator does with its accepted episodes) give the same bytes as frames passed inline, and the buffers
    are reused: two buffers serve four batches, and none is left afterwards."""
    rows_per_batch = [np.array([0, 2, 3]), np.array([1]), np.array([], dtype=int), np.array([0, 1, 2, 3])]
    batches, frames, start = [], [], 0
    for k, rows in enumerate(rows_per_batch):
        imgs, ref = _frames_batch(task, list(range(start, start + len(rows))), 4, rows, seed=k + 1)
        start += len(rows)
        batches.append(ref)
        frames.append(imgs)
    a = write(tmp_path / "a", task, [b for b in batches if len(b[0])], workers=0)
    before = _shm_files()
    shapes = {c: frames[0][c].shape for c in task.cameras.names}
    with DatasetWriter(tmp_path / "b", task, workers=2, max_pending=3) as w:
        assert w.shares_frames
        w.reserve_frames(shapes, count=2)
        paths = set()
        for (rollout, params, outcome), imgs, rows in zip(batches, frames, rows_per_batch, strict=True):
            buf = w.frame_buffer(shapes)
            assert buf is not None and buf.capacity == 4
            paths.add(buf._shared.path)
            for c in task.cameras.names:
                buf.images[c][:] = imgs[c]
            w.add(dataclasses.replace(rollout, images={}), params, outcome, frames=buf, rows=rows)
        assert len(paths) == 2 and len(_shm_files() - before) == 2  # reused, never more than two
        w.set_summary({"written": start, "rejected": {"task_failed": 3}})  # as `write` records
    assert _shm_files() == before
    tb, ta = tree_bytes(tmp_path / "b"), tree_bytes(a)
    assert ta.keys() == tb.keys() and [k for k in ta if ta[k] != tb[k]] == []


def test_frame_buffer_misuse_and_cleanup(tmp_path, task, batches):
    before = _shm_files()
    imgs, (rollout, params, outcome) = _frames_batch(task, [0, 1], 3, np.array([0, 2]), seed=1)
    shapes = {c: imgs[c].shape for c in task.cameras.names}
    with DatasetWriter(tmp_path / "none", task, workers=0) as w:  # no process pool: nothing to share
        assert not w.shares_frames and w.frame_buffer(shapes) is None
        w.reserve_frames(shapes, count=2)
        w.add(*batches[0])
    with pytest.raises(ShapeError, match="every camera"):
        with DatasetWriter(tmp_path / "x", task, workers=2) as w:
            buf = w.frame_buffer(shapes)
            w.release_frames(buf)
            with pytest.raises(BindgenError, match="not lent out"):
                w.release_frames(buf)
            bigger = w.frame_buffer({c: (5, *shp[1:]) for c, shp in shapes.items()})
            assert bigger.capacity == 5 and len(_shm_files() - before) == 1  # the free one of 3 rows went first
            w.frame_buffer({"scene": shapes["scene"]})
    with pytest.raises(KeyboardInterrupt):  # buffers lent out, reserved or pending: all removed on abort
        with DatasetWriter(tmp_path / "y", task, workers=2) as w:
            w.reserve_frames(shapes, count=1)
            buf = w.frame_buffer(shapes)
            with pytest.raises(BindgenError, match="either in rollout.images or as frames="):
                w.add(rollout, params, outcome, frames=buf, rows=[0, 2])
            with pytest.raises(ShapeError, match="increasing buffer rows in \\[0, 3\\)"):
                w.add(dataclasses.replace(rollout, images={}), params, outcome, frames=buf, rows=[0, 3])
            with pytest.raises(BindgenError, match="rows= goes with frames="):
                w.add(rollout, params, outcome, rows=[0, 1])
            w.frame_buffer(shapes)  # a second one, lent and never added
            w.add(dataclasses.replace(rollout, images={}), params, outcome, frames=buf, rows=[0, 2])
            with pytest.raises(BindgenError, match="not yet added"):
                w.add(dataclasses.replace(rollout, images={}), params, outcome, frames=buf, rows=[0, 2])
            raise KeyboardInterrupt
    assert _shm_files() == before
    assert leftovers(tmp_path) == ["none"]


def test_missing_parents_are_created_and_removed_on_abort(tmp_path, task, batches):
    root = tmp_path / "a" / "b" / "ds"
    with pytest.raises(KeyboardInterrupt):
        with DatasetWriter(root, task, workers=1) as w:
            w.add(*batches[0])
            assert w.temp_dir.parent == root.parent and w.temp_dir.exists()
            raise KeyboardInterrupt
    assert leftovers(tmp_path) == []
    write(root, task, batches)
    assert load_dataset(root).num_frames == 30


def test_error_mid_write_leaves_nothing(tmp_path, task, batches):
    bad = make_batch(task, [11])
    bad[0].qpos = bad[0].qpos[..., :5]
    with pytest.raises(ShapeError, match=r"rollout.qpos must have shape \(1, 6, 6\).*6 arm joints.*got \(1, 6, 5\)"):
        with DatasetWriter(tmp_path / "ds", task) as w:
            w.add(*batches[0])
            w.add(*bad)
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("case", ["missing_camera", "unknown_camera", "image_dtype", "image_size_changes",
                                  "index_not_increasing", "params_length", "nan_state", "seed_changes"])
def test_bad_batches(tmp_path, task, case):
    good = make_batch(task, [0, 1])
    w = DatasetWriter(tmp_path / "ds", task)
    try:
        if case == "missing_camera":
            r, p, o = make_batch(task, [2, 3])
            del r.images["wrist"]
            err, msg = ShapeError, r"every camera \['scene', 'wrist'\] or none"
        elif case == "unknown_camera":
            r, p, o = make_batch(task, [2, 3])
            r.images["top"] = r.images["scene"]
            err, msg = ShapeError, r"unknown cameras \['top'\]"
        elif case == "image_dtype":
            r, p, o = make_batch(task, [2, 3])
            r.images["scene"] = r.images["scene"].astype(np.float32)
            err, msg = ShapeError, r"images\['scene'\] must be uint8"
        elif case == "image_size_changes":
            w.add(*good)
            r, p, o = make_batch(task, [2, 3], hw=(8, 8))
            err, msg = ShapeError, r"must be \(12, 16\) \(H, W\) as in the first batch, got \(8, 8\)"
        elif case == "index_not_increasing":
            w.add(*good)
            r, p, o = make_batch(task, [1, 2])
            err, msg = BindgenError, r"episode indices must increase .* got \[1, 2\] after 1"
        elif case == "params_length":
            r, _, o = make_batch(task, [2, 3])
            p = make_batch(task, [2])[1]
            err, msg = ShapeError, "params has 1 episodes, rollout has 2"
        elif case == "nan_state":
            r, p, o = make_batch(task, [2, 3])
            r.tcp_pos[1, 2, 0] = np.nan
            err, msg = ShapeError, "rollout.tcp_pos has NaN"
        else:
            w.add(*good)
            r, p, o = make_batch(task, [2, 3], seed=9)
            err, msg = BindgenError, "one seed; got seed 9 after 7"
        with pytest.raises(err, match=msg):
            w.add(r, p, o)
    finally:
        w.abort()
    assert leftovers(tmp_path) == []


def test_dropped_writer_removes_its_temp_dir(tmp_path, task, batches):
    import gc

    w = DatasetWriter(tmp_path / "ds", task)
    w.add(*batches[0])
    tmp = w.temp_dir
    assert tmp.is_dir()
    del w
    gc.collect()
    assert not tmp.exists() and leftovers(tmp_path) == []


def test_closing_without_episodes_is_an_error(tmp_path, task):
    with pytest.raises(BindgenError, match="no episodes were added"):
        with DatasetWriter(tmp_path / "ds", task):
            pass
    assert leftovers(tmp_path) == []
