"""An output directory's temporary siblings: locked temp dirs, stale ones removed, atomic replacement.

A dataset is written to `.NAME.tmp-XXXX/` next to its output `NAME` and renamed into place once complete.
Each such directory has a lock file `.NAME.tmp-XXXX.lock` (holding the writer's pid, for people) on which the
writer holds an exclusive `flock` for as long as it lives: the kernel drops the lock when the process dies,
however it dies (also SIGKILL), and a pid reused by another process holds no lock. So a later run for the same
output removes every temp dir whose lock nobody holds (`remove_stale`), and never one being written.

Replacing an existing output (`replace_dir`) swaps the two directories in one `renameat2(RENAME_EXCHANGE)`
(Linux >= 3.15, glibc >= 2.28, on file systems that support it): at every instant `NAME` is either the old or
the new dataset. Elsewhere it is the two-step fallback

    1. make `.NAME.old-XXXX/` (locked) and write into it the file `new`, naming the new dataset's temp dir;
    2. rename `NAME` -> `.NAME.old-XXXX/old`;
    3. rename the temp dir -> `NAME`;
    4. remove `.NAME.old-XXXX/`.

A process killed between 2 and 3 leaves no `NAME`; the next run for that output (`remove_stale`) finishes the
swap (the new dataset was complete before step 1) or, if the new one is gone, puts the old one back, and says
which on stderr.

A single output file is replaced the same way, by `atomic_write` / `write_text_atomic` (temp file in the same
directory, then one rename): reports, metrics, checkpoints, study records. `json_safe` makes a value
JSON-writable (arrays and tensors as lists, NaN and infinities as null).
"""

from __future__ import annotations

import errno
import fcntl
import glob
import json
import logging
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

RENAME_EXCHANGE = 2
"""renameat2(2) flag: atomically exchange the two paths."""
AT_FDCWD = -100
"""*at(2) dirfd meaning the current directory (paths here are absolute anyway)."""
LOCK_SUFFIX = ".lock"
JOURNAL = "new"
"""File in a `.NAME.old-*` dir naming the new dataset's temp dir (the two-step swap's journal)."""


class LockedDir:
    """A temporary directory next to an output, locked by this process until `release` or `remove`.

    Attributes:
        path: The directory.
        lock: Its lock file (`path` + ".lock"), flock'ed by this process.
    """

    def __init__(self, root: Path, kind: str = "tmp"):
        """Creates `.ROOT_NAME.KIND-XXXX/` next to `root` and its lock file, the lock file first (a directory
        seen without one by `remove_stale` is never one being created)."""
        root = Path(root)
        while True:
            fd, lock = tempfile.mkstemp(prefix=f".{root.name}.{kind}-", suffix=LOCK_SUFFIX, dir=root.parent)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                os.write(fd, f"{os.getpid()}\n".encode())
                path = Path(lock[: -len(LOCK_SUFFIX)])
                path.mkdir()
            except FileExistsError:  # a lock-less leftover of that name: try another name
                os.close(fd)
                os.unlink(lock)
                continue
            except BaseException:
                os.close(fd)
                os.unlink(lock)
                raise
            break
        self.path, self.lock, self._fd = path, Path(lock), fd

    def release(self) -> None:
        """Drops the lock and its file (after the directory was renamed away or removed)."""
        if self._fd is not None:
            try:
                os.unlink(self.lock)
            except FileNotFoundError:
                pass
            os.close(self._fd)
            self._fd = None

    def remove(self) -> None:
        """Removes the directory (if still there), then the lock."""
        shutil.rmtree(self.path, ignore_errors=True)
        self.release()


def _lock_is_free(lock: Path) -> bool:
    """Whether no live process holds `lock` (a missing lock file counts as free)."""
    try:
        fd = os.open(lock, os.O_RDWR)
    except FileNotFoundError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError as err:
        if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            return False
        raise
    finally:
        os.close(fd)  # also drops the lock this test took


def _siblings(root: Path, kind: str) -> list[Path]:
    pattern = os.path.join(glob.escape(str(root.parent)), glob.escape(f".{root.name}.{kind}-") + "*")
    return sorted(Path(p) for p in glob.glob(pattern) if not p.endswith(LOCK_SUFFIX) and os.path.isdir(p))


def _unlink(path: Path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def remove_stale(root: str | Path) -> list[str]:
    """Cleans up after runs for the output `root` that died: finishes or undoes an interrupted two-step
    overwrite (see the module docstring), then removes the temp dirs and lock files no live process holds.

    Returns:
        One line per thing done (also logged as warnings).
    """
    root = Path(root).absolute()
    done: list[str] = []
    if not root.parent.is_dir():
        return done
    for trash in _siblings(root, "old"):
        lock = Path(str(trash) + LOCK_SUFFIX)
        if not _lock_is_free(lock):
            continue
        if not (root.exists() or root.is_symlink()):
            journal = trash / JOURNAL
            new = root.parent / journal.read_text().strip() if journal.is_file() else None
            if new is not None and new.is_dir():
                os.rename(new, root)
                _unlink(Path(str(new) + LOCK_SUFFIX))
                done.append(f"finished an interrupted overwrite of {root}: it now holds the new dataset")
            elif (trash / "old").is_dir():
                os.rename(trash / "old", root)
                done.append(f"undid an interrupted overwrite of {root}: it holds the previous dataset again")
        shutil.rmtree(trash, ignore_errors=True)
        _unlink(lock)
    for tmp in _siblings(root, "tmp"):
        lock = Path(str(tmp) + LOCK_SUFFIX)
        if _lock_is_free(lock):
            shutil.rmtree(tmp, ignore_errors=True)
            _unlink(lock)
            done.append(f"removed {tmp}, the temporary output of a run that did not finish")
    for kind in ("tmp", "old"):  # lock files left without their directory
        pattern = os.path.join(glob.escape(str(root.parent)), glob.escape(f".{root.name}.{kind}-") + "*" + LOCK_SUFFIX)
        for lock in map(Path, glob.glob(pattern)):
            if not Path(str(lock)[: -len(LOCK_SUFFIX)]).exists() and _lock_is_free(lock):
                _unlink(lock)
    for line in done:
        log.warning(line)
    return done


def exchange(a: str | Path, b: str | Path) -> bool:
    """Atomically swaps the paths `a` and `b` (both must exist) with `renameat2(RENAME_EXCHANGE)`.

    Returns:
        False where the platform or the file system cannot (not Linux, an old libc or kernel, a file
        system without exchange); nothing changed then.

    Raises:
        OSError: Any other failure of the call.
    """
    import ctypes

    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def replace_dir(new: LockedDir, root: str | Path, *, two_step: bool = False) -> None:
    """Moves the complete directory `new.path` to `root`, replacing what is there (see the module docstring:
    one atomic exchange, else the two-step fallback, also with `two_step`), and releases `new`'s lock.

    Raises:
        OSError: A rename failed (nothing lost: `remove_stale` recovers what a dead process left).
    """
    root = Path(root)
    if not (root.exists() or root.is_symlink()):
        os.rename(new.path, root)
    elif not two_step and exchange(new.path, root):
        shutil.rmtree(new.path, ignore_errors=True)  # it holds the old dataset now
    else:
        trash = LockedDir(root, "old")
        (trash.path / JOURNAL).write_text(new.path.name + "\n")
        os.rename(root, trash.path / "old")
        os.rename(new.path, root)
        trash.remove()
    new.release()


def atomic_write(path: str | Path, write: Callable[[str], object], *, fsync: bool = False) -> Path:
    """Calls `write(tmp)` on a temp file next to `path`, then renames it over `path` in one step.

    A reader sees the old file or the new one, never a part; a failing `write` (or Ctrl-C) removes the temp
    file. The file gets the permissions of a plain `open` (0o666 less the umask). With `fsync`, its data are
    on disk before the rename (checkpoints). Returns `path`.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Writes `text` to `path` through `atomic_write`."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def json_safe(x: Any) -> Any:
    """`x` as plain JSON values: arrays, tensors and NumPy scalars as lists/numbers (`tolist`), tuples as
    lists, other objects as their `str`, and non-finite floats (NaN, +-inf) as None, so `json.dumps` of the
    result is strict JSON and two results compare equal when their JSON does."""

    def finite(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: finite(w) for k, w in v.items()}
        if isinstance(v, list):
            return [finite(w) for w in v]
        return v

    return finite(json.loads(json.dumps(x, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))))
