"""Checks that run before any simulation: the device exists, the scene's MJCF compiles, a batch fits in memory.

Each raises `ConfigError` with one line naming the bad value and what to do, so a run that cannot finish
fails in seconds, not after its simulation.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from bindgen.errors import ConfigError
from bindgen.types import SceneTask

log = logging.getLogger(__name__)

MEMORY_HEADROOM = 0.9
"""A batch may take at most this fraction of the free memory (host or device)."""
CGROUP_MEMORY = "/sys/fs/cgroup"
"""cgroup v2 root of this process's container (memory.max, memory.current)."""


def check_device(device: str | None, *, torch_too: bool = False) -> str:
    """The Warp device a run will use: `device`, or CUDA when present else the CPU (None).

    Args:
        device: "cpu", "cuda", "cuda:N" or None (auto).
        torch_too: Also require torch to see that CUDA device (evaluation and training run the policy there).

    Raises:
        ConfigError: CUDA was asked for and Warp (or torch) sees no CUDA device, or cuda:N does not exist.
    """
    if device == "cpu":  # Warp is not even loaded here: on the CPU path the simulator processes load it
        return device
    from bindgen.warp_runtime import init_warp, require_cuda

    init_warp()  # Warp's own missing-driver line is ours to say, once, and only where CUDA was asked for
    import warp as wp

    if device is None:
        return "cuda" if wp.is_cuda_available() else "cpu"
    require_cuda(device)  # the one CUDA check (warp_runtime): no CUDA at all, or no such cuda:N
    index = int(device[5:]) if device.startswith("cuda:") else 0
    if torch_too:
        import torch

        if not torch.cuda.is_available() or index >= torch.cuda.device_count():
            raise ConfigError(f"device={device!r} but torch sees no such CUDA device (a CPU-only torch build?); "
                              "use device=cpu or install a CUDA build of torch")
    return device


def check_scene_model(task: SceneTask):
    """Compiles the scene's MJCF (`bindgen.mjsim.load_model`: a malformed one raises ConfigError there);
    returns the model."""
    from bindgen.mjsim import load_model

    return load_model(task)


def host_available_bytes() -> int:
    """Memory this process can still take [bytes]: the kernel's MemAvailable, capped by the container's cgroup
    v2 limit (memory.max - memory.current) when there is one."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if avail is None:
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    try:
        limit = (Path(CGROUP_MEMORY) / "memory.max").read_text().strip()
        if limit != "max":
            used = int((Path(CGROUP_MEMORY) / "memory.current").read_text())
            avail = min(avail, max(0, int(limit) - used))
    except (OSError, ValueError):
        pass
    return int(avail)


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.0f} MB"


def image_bytes_per_world(task: SceneTask, res: tuple[int, int]) -> int:
    """One episode's frames, every camera [bytes]: cameras x frames x W x H x 3."""
    return len(task.cameras.names) * task.n_frames * res[0] * res[1] * 3


def memory_estimate(task: SceneTask, res: tuple[int, int], device: str, nworld: int, procs: int,
                    sim_per_world: int) -> dict:
    """What `generate` holds at its peak for `procs` simulator processes of `nworld` worlds each [bytes].

    On a GPU: the simulator's device memory (`sim_per_world`, `bindgen.generate.bytes_per_world`: buffers and
    stored frames),
    and on the host up to four batches of frames (the batch being written, its shared-memory copy, the next
    batch and its copy). On the CPU the simulator's memory is host memory too, and each world's frames are
    held twice (the simulator's records and their host copy), four times with several simulator processes
    (plus the batch queued to the parent and the parent's unpickled copy).

    Returns:
        {"host": bytes, "device": bytes (0 on the CPU), "host_per_world": bytes, "device_per_world": bytes,
         "copies": frame copies on the host}.
    """
    images = image_bytes_per_world(task, res)
    sim = int(sim_per_world)
    worlds = nworld * procs
    if str(device).startswith("cpu"):
        copies = 4 if procs > 1 else 2
        per_world = sim + (copies - 1) * images
        return {"host": worlds * per_world, "device": 0, "host_per_world": per_world, "device_per_world": 0,
                "copies": copies}
    return {"host": 4 * worlds * images, "device": worlds * sim, "host_per_world": 4 * images,
            "device_per_world": sim, "copies": 4}


def check_memory(task: SceneTask, res: tuple[int, int], device: str, nworld: int, procs: int,
                 sim_per_world: int, *, given: bool = True, host_bytes: int | None = None,
                 device_bytes: int | None = None) -> int:
    """Checks that batches of `nworld` worlds (per process) at `res` fit (`memory_estimate` against
    MEMORY_HEADROOM of the free memory); returns the nworld to use.

    Args:
        sim_per_world: The simulator's memory a world, its frames included (`bindgen.generate.bytes_per_world`).
        given: The user chose `nworld`: too many is an error naming nworld= and res=. Else (the default
            nworld) it is lowered to what fits, which writes the same demos (a demo depends on (seed, index)
            only); only when not even one world fits is it an error naming res=.
        host_bytes, device_bytes: Free memory [bytes] (default: measured; for tests).

    Raises:
        ConfigError: The batches do not fit.
    """
    est = memory_estimate(task, res, device, nworld, procs, sim_per_world)
    cpu = str(device).startswith("cpu")
    free = {"host": host_available_bytes() if host_bytes is None else host_bytes}
    if not cpu:
        if device_bytes is None:
            import warp as wp

            device_bytes = wp.get_device(device).free_memory
        free["device"] = device_bytes
    fit = nworld
    for where in free:
        per_world = est[f"{where}_per_world"] * procs
        fit = min(fit, int(MEMORY_HEADROOM * free[where] // max(per_world, 1)))
    if fit >= nworld:
        return nworld
    where = next(w for w in free if est[w] > MEMORY_HEADROOM * free[w])
    memory = "host memory" if where == "host" else f"memory on {device}"
    what = (f"{len(task.cameras.names)} camera(s) x {task.n_frames} frames x {res[0]}x{res[1]}x3 bytes a world, "
            f"{est['copies']} copies" if where == "host" else
            f"{_gb(est['device_per_world'])} a world with its frames")
    worlds = f"nworld={nworld}" + (f" x {procs} simulator processes" if procs > 1 else "")
    if fit < 1:
        raise ConfigError(f"res={res[0]}x{res[1]} does not fit in {memory}: even one world needs about "
                          f"{_gb(est[f'{where}_per_world'] * procs)} ({what}), {_gb(free[where])} free; lower res=")
    if not given:
        log.warning(f"nworld={fit} (not {nworld}) so that a batch fits: {worlds} at res={res[0]}x{res[1]} would need "
                    f"about {_gb(est[where])} of {memory}, {_gb(free[where])} free; set nworld= to choose")
        return fit
    raise ConfigError(f"{worlds} at res={res[0]}x{res[1]} needs about {_gb(est[where])} of {memory} ({what}), "
                      f"{_gb(free[where])} free; lower nworld= (at most {fit} fit) or res=")


def check_rrd_path(path: str | Path, key: str = "rerun") -> None:
    """Checks that a rerun log can be written at `path` (given as `key=`), before anything is simulated: it
    ends in .rrd, is not a directory, and its directory exists and is writable."""
    p = Path(path)
    if p.suffix != ".rrd":
        raise ConfigError(f"{key} must be a path ending in .rrd, got {str(path)!r}")
    if p.is_dir():
        raise ConfigError(f"{key}={str(path)!r} is a directory; give a file path ending in .rrd")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise ConfigError(f"{key}={str(path)!r}: its directory {str(parent)!r} {what}; create it or give "
                          f"another {key}= path")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"{key}: cannot write {str(path)!r} (directory {str(parent)!r} is not writable)")
