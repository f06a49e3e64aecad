"""Writing a dataset: `DatasetWriter` validates batches of accepted episodes, computes the numeric
features and stats, hands image encoding to a pool and appends finished episodes to the data files in the
order they were added; everything goes to a temporary directory renamed into place by `close()`.
"""

from __future__ import annotations

import collections
import math
import multiprocessing
import os
import weakref
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bindgen.dataset.checks import check_batch
from bindgen.dataset.format import (
    _MB,
    BINDGEN_PATH,
    BINDGEN_PREFIX,
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_DATA_FILE_SIZE_IN_MB,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    EPISODES_PATH,
    INFO_PATH,
    POOLS,
    START_METHODS,
    STAT_KEYS,
    STATS_PATH,
    TASKS_PATH,
    build_features,
    extrinsics_key,
    image_key,
    intrinsics_key,
    update_chunk_file_indices,
)
from bindgen.dataset.frames import (
    SHM_DIR,
    FrameBuffer,
    _encode_images,
    _encode_shared,
    _SharedFrames,
    remove_stale_frames,
)
from bindgen.dataset.output import _mkdirs, _write_json, _write_tasks, check_output
from bindgen.dataset.schema import _IMAGE_STRUCT, _column, data_schema
from bindgen.dataset.stats import aggregate_stats, numeric_stats
from bindgen.errors import BindgenError, OutputExistsError, ShapeError, choice
from bindgen.features import OBJECT_POSE_KEY, conventions
from bindgen.outdir import LockedDir, replace_dir
from bindgen.procs import die_with_parent
from bindgen.rotation import mat_to_rot6d, quat_to_mat
from bindgen.types import IMAGE_FORMATS, EpisodeParams, Outcome, Rollout, SceneTask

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
        cams = task.cameras.names
        b, given, image_hw = check_batch(task, r, params, outcome, frames)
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
