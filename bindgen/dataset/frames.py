"""Image encoding (PNG/JPEG, in worker processes when the writer has workers) and the shared-memory
frame batches the encoder processes read from (`FrameBuffer`, `SHM_DIR`, `remove_stale_frames`).
"""

from __future__ import annotations

import math
import mmap
import os
import tempfile
import weakref
from collections.abc import Mapping, Sequence
from io import BytesIO

import numpy as np

from bindgen.dataset.format import image_key
from bindgen.dataset.stats import image_stats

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
