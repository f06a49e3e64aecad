"""The generator: batches of randomized, scripted, simulated and rendered demonstrations.

Per batch of `nworld` episode indices (consecutive, starting at 0):
  sample_episodes -> expert plan (EEF) -> IK (joint commands) -> BatchSim (physics, recording,
  rendering) -> task predicates -> accept or reject (with a reason) -> sink (dataset writer, ...)

Accepted episodes are the successful ones, in index order; generation stops once `n` have been
accepted. Since every episode is a pure function of (seed, index), the written set is the same
whatever nworld or device. IK for the next batch runs in worker processes while the current batch
simulates.
"""

from __future__ import annotations

import collections
import dataclasses
import errno
import functools
import logging
import math
import os
import queue as queue_mod
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np

from bindgen.errors import ConfigError, choice
from bindgen.randomize import (
    FIXED,
    OBJECT_SPLITS,
    CameraSpec,
    camera_record,
    camera_spec,
    sample_episodes,
)
from bindgen.types import IMAGE_FORMATS, REJECT_REASONS, EEFPlan, EpisodeParams, IKResult, Outcome, Rollout, SceneTask

log = logging.getLogger(__name__)

IK_SOLVERS = ("auto", "mink", "warp")
"""IK solvers by name; auto = the batched Warp IK on CUDA, mink (the IK of record) on the CPU."""


@dataclass(frozen=True)
class GenerateConfig:
    """What to generate.

    Attributes:
        scene: Registered scene name.
        n: Number of accepted (successful) demonstrations to produce.
        seed: Dataset seed; episode i is a pure function of (seed, i).
        nworld: Worlds simulated in parallel; None picks a default for the device.
        split: Object split, one of OBJECT_SPLITS.
        cameras: The scene-camera spec (`bindgen.randomize.CameraSpec`); a name (one of CAMERA_DISTRIBUTIONS)
            is resolved into its spec here, once.
        res: Image size (width, height) [px].
        device: Warp device; None = CUDA when present, else CPU.
        ik: IK solver, one of IK_SOLVERS (auto: Warp IK on CUDA, mink on the CPU).
        ik_workers: Processes for per-episode IK (0 = in this process).
        deterministic: mujoco-warp deterministic mode (bitwise reproducible on CUDA).
        textures: Render the MJCF's textures (False: flat material colors, ~5% faster on an H100).
        specular: Specular highlights (False, the default: diffuse and ambient light only; rendering
            is 1.45x faster on an H100 without them).
        max_episodes: Give up after simulating this many episodes (default 4 n + nworld).
        first_index: Index of the first episode (streaming shards use disjoint ranges).
    """

    scene: str = "cube"
    n: int = 50
    seed: int = 0
    nworld: int | None = None
    split: str = "full"
    cameras: CameraSpec = FIXED
    res: tuple[int, int] = (128, 128)
    device: str | None = None
    ik: str = "auto"
    ik_workers: int = 1
    deterministic: bool = False
    textures: bool = True
    specular: bool = False
    max_episodes: int | None = None
    first_index: int = 0

    def __post_init__(self):
        if not isinstance(self.n, (int, np.integer)) or isinstance(self.n, bool) or self.n < 1:
            raise ConfigError(f"n must be a positive integer, got {self.n!r}")
        from bindgen.types import MAX_SEED

        if not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"seed must be an integer in [0, {MAX_SEED}], got {self.seed!r}")
        if self.nworld is not None and (not isinstance(self.nworld, (int, np.integer)) or self.nworld < 1):
            raise ConfigError(f"nworld must be a positive integer, got {self.nworld!r}")
        choice("split", self.split, OBJECT_SPLITS)
        object.__setattr__(self, "cameras", camera_spec(self.cameras))  # a name (old names too) -> its spec
        choice("ik", self.ik, IK_SOLVERS)
        if self.ik_workers < 0:
            raise ConfigError(f"ik_workers must be >= 0, got {self.ik_workers}")
        if isinstance(self.device, str) and self.device.startswith("cuda"):
            from bindgen.warp_runtime import require_cuda

            require_cuda(self.device)  # one line saying so, before anything starts

    def resolved_nworld(self, device: str, task: SceneTask | None = None, store_images: bool = True) -> int:
        """nworld, or by default: on the CPU one batch covering n at the expert's success rate; on a GPU
        as many worlds as 60% of the free device memory holds (see `bytes_per_world`), capped by host
        memory when images come back to the host (up to four batches of frames are there at once while
        writing: the batch being written, its shared-memory copy, the next batch and its copy), by
        MAX_AUTO_NWORLD, and by what n needs."""
        if self.nworld is not None:
            return int(self.nworld)
        need = int(np.ceil(self.n * 1.05)) + 2  # the expert succeeds in > 98% of episodes
        if device == "cpu" or task is None:
            return min(64, need)
        import warp as wp

        per_world = bytes_per_world(task, self.res, store_images)
        budget = 0.6 * wp.get_device(device).free_memory
        if store_images:  # the dataset path copies a batch's images to the host (four batches at the peak)
            budget = min(budget, 0.1 * os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        fit = int(budget // per_world)
        return int(max(1, min(fit, MAX_AUTO_NWORLD, max(64, need))))

    def to_dict(self) -> dict:
        return {**asdict(self), "cameras": camera_record(self.cameras)}


MAX_AUTO_NWORLD = 32768
"""Cap of the default nworld: physics throughput still grows up to here on an H100 (5.8 M world-steps/s at
8,192 worlds, 8.1 M at 32,768), rendering is saturated from 4,096."""
SIM_BYTES_PER_WORLD = 256 * 1024
"""Device memory of one world without stored images [bytes] (214 kB measured at 4,096 worlds on an H100:
model, data, contact and constraint buffers, render context, records), rounded up."""


def bytes_per_world(task: SceneTask, res: tuple[int, int], store_images: bool) -> int:
    """Device memory one world of a BatchSim needs [bytes]."""
    images = len(task.cameras.names) * task.n_frames * res[0] * res[1] * 3 if store_images else 0
    return SIM_BYTES_PER_WORLD + images


@dataclass
class Batch:
    """One simulated batch: everything about its episodes, accepted or not."""

    params: EpisodeParams
    plan: EEFPlan
    ik: IKResult
    rollout: Rollout
    outcome: Outcome
    reason: np.ndarray  # (B,) object: None when accepted, else one of REJECT_REASONS
    seconds: dict = field(default_factory=dict)  # "ik", "sim": time spent on this batch

    @property
    def accepted(self) -> np.ndarray:
        return np.array([r is None for r in self.reason])


@dataclass
class Summary:
    """Counts and rates of a generation run."""

    written: int = 0
    simulated: int = 0
    rejected: Counter = field(default_factory=Counter)
    seconds: float = 0.0
    sim_seconds: float = 0.0
    ik_seconds: float = 0.0
    images: int = 0
    out: str | None = None
    timing: dict = field(default_factory=dict)
    """Where the caller's wall time went [s]: "first_batch" (start-up: compile, capture, the first batch),
    "wait_batches" (blocked on later batches), "write_add" (in `DatasetWriter.add`, which waits for the
    previous batch's encoding), "write_close" (the last encodings, metadata, rename); plus "simulation" and
    "ik", the simulator's own time (summed over simulator processes, overlapping the caller's)."""

    def as_dict(self) -> dict:
        return {
            "written": self.written, "simulated": self.simulated,
            "rejected": {r: int(self.rejected.get(r, 0)) for r in REJECT_REASONS},
            "seconds": round(self.seconds, 3), "demos_per_s": round(self.written / max(self.seconds, 1e-9), 3),
            "images_per_s": round(self.images / max(self.seconds, 1e-9), 1), "out": self.out,
            **({"timing": {k: round(v, 3) for k, v in self.timing.items()}} if self.timing else {}),
        }


def make_ik(name: str, task: SceneTask, workers: int, *, device: str | None = None, nworld: int | None = None):
    """The IK solver named `name` (one of IK_SOLVERS) for batches of up to `nworld` episodes."""
    choice("ik", name, IK_SOLVERS)
    if name == "auto":
        name = "mink" if (device or "cpu") == "cpu" else "warp"
    if name == "warp":
        from bindgen.ik import WarpIK

        return WarpIK(task, nworld_max=nworld or 1024, device=device)
    from bindgen.ik import MinkIK

    return MinkIK(task, workers=max(1, workers))


def reject_reasons(ik: IKResult, rollout: Rollout, outcome: Outcome) -> np.ndarray:
    """The first reason each episode is rejected (None when accepted), in REJECT_REASONS order."""
    B = len(outcome.success)
    reason = np.full(B, None, dtype=object)
    checks = [
        ("ik_unreachable", ~ik.reachable),
        ("diverged", rollout.diverged if rollout.diverged is not None else np.zeros(B, bool)),
        ("contact_overflow", rollout.overflow if rollout.overflow is not None else np.zeros(B, bool)),
        ("task_failed", ~outcome.success),
    ]
    for name, bad in checks:
        reason[(reason == None) & bad] = name  # noqa: E711 (elementwise)
    return reason


class Generator:
    """Produces batches of simulated episodes for one configuration (see module docstring)."""

    def __init__(self, cfg: GenerateConfig, *, render: bool = True, store_images: bool = True,
                 nworld: int | None = None, stride: int | None = None, prefetch: bool | None = None,
                 may_plan: Callable[[int], bool] | None = None):
        """Args:
            cfg: What to generate.
            render, store_images: See `SimConfig`.
            nworld: Overrides `cfg.resolved_nworld`.
            stride: Episode-index step between consecutive batches (default nworld); processes that
                share a run interleave their batches with stride = processes x nworld.
            prefetch: `batches` launches the next batch from a thread while the caller consumes this one
                (default: on CUDA; on the CPU the simulation would compete with the caller for the cores).
            may_plan: Called with k before the k-th batch (0, 1, ...) is planned (its IK started): False holds
                it back until a later call says True (`ParallelBatches`: no simulator process works on a batch
                the run will not need). Default: always.
        """
        from bindgen.mjsim import plan_to_ctrl
        from bindgen.sim import BatchSim, SimConfig, default_device
        from scenes import get_scene

        self.cfg = cfg
        self.task = get_scene(cfg.scene)
        self.device = cfg.device or default_device()
        self.nworld = nworld or cfg.resolved_nworld(self.device, self.task, store_images)
        self.stride = stride or self.nworld
        self._plan_to_ctrl = plan_to_ctrl
        self.ik = make_ik(cfg.ik, self.task, cfg.ik_workers, device=self.device, nworld=self.nworld)
        self._pool = ThreadPoolExecutor(max_workers=1)  # drives IK for the next batch meanwhile
        self._launcher = ThreadPoolExecutor(max_workers=1)  # enqueues the next batch's graphs (`batches`)
        self._next_index = cfg.first_index
        self._may_plan, self._planned = may_plan, 0
        self._pending = self._submit_plan()  # IK of batch 0 overlaps the simulator's compile
        self.sim = BatchSim(self.task, SimConfig(nworld=self.nworld, device=self.device, res=cfg.res, render=render,
                                                 store_images=store_images, deterministic=cfg.deterministic,
                                                 textures=cfg.textures, specular=cfg.specular))
        self.timing = Counter()
        self.prefetch = self.sim.device.is_cuda if prefetch is None else bool(prefetch)
        self.on_frame = None  # BatchSim.simulate's callback (progress on the CPU, where frames run synchronously)

    def _submit_plan(self) -> Future | None:
        if self._may_plan is not None and not self._may_plan(self._planned):
            return None
        self._planned += 1
        index = np.arange(self._next_index, self._next_index + self.nworld)
        self._next_index += self.stride
        return self._pool.submit(self._plan, index)

    def _plan(self, index: np.ndarray):
        t0 = time.perf_counter()
        cfg, task = self.cfg, self.task
        params = sample_episodes(task, cfg.seed, index, split=cfg.split, cameras=cfg.cameras)
        plan = task.expert(task, params)
        q0 = np.tile(np.asarray(task.home_qpos), (len(params), 1))
        ik = self.ik.solve(plan, q0)
        ctrl = self._plan_to_ctrl(task, plan, ik)
        return params, plan, ik, ctrl, time.perf_counter() - t0

    def launch(self) -> None:
        """Starts simulating the next batch (asynchronous on CUDA; `harvest` waits for it)."""
        while self._pending is None:  # held back by `may_plan`
            time.sleep(0.02)
            self._pending = self._submit_plan()
        params, plan, ik, ctrl, t_ik = self._pending.result()
        self.timing["ik"] += t_ik
        self._t_ik = t_ik
        self._pending = self._submit_plan()
        self._t_launch = time.perf_counter()
        self.sim.load(params, ctrl)
        self.sim.simulate(self.on_frame)
        self._inflight = (params, plan, ik)

    def launch_async(self) -> Future:
        """`launch` from the launcher thread: enqueueing a batch's graphs blocks for most of its simulation once
        the device's launch queue is full, and the caller (a trainer) goes on meanwhile. Wait for the future
        before `harvest`; the batch is the same as `launch`'s."""
        return self._launcher.submit(self._launch_on_device)

    def harvest(self, host_images: bool = True) -> Batch:
        """Waits for the launched batch; its records (and images, if `host_images`) come to the host.

        Without host images the images stay in `self.sim` (`torch_views()["images"]`) until the next
        `launch`.
        """
        return self._score(*self._collect(host_images))

    def _collect(self, host_images: bool, image_out=None, image_hist: bool = False):
        params, plan, ik = self._inflight
        rollout = self.sim.rollout(plan, with_images=host_images, image_out=image_out() if image_out else None,
                                   image_hist=image_hist)
        t_sim = time.perf_counter() - self._t_launch
        self.timing["sim"] += t_sim
        return params, plan, ik, rollout, {"ik": self._t_ik, "sim": t_sim}

    def _score(self, params, plan, ik, rollout, timing) -> Batch:
        outcome = self.task.evaluate(self.task, rollout)
        return Batch(params, plan, ik, rollout, outcome, reject_reasons(ik, rollout, outcome), timing)

    def batches(self, image_out=None, image_hist: bool = False) -> Iterator[Batch]:
        """Endless iterator over simulated batches (episode indices increase), images on the host.

        With `prefetch` (default on CUDA): as soon as a batch's records and images are on the host, the next
        batch is launched from the launcher thread (enqueueing a batch's graphs blocks for most of its
        simulation once the device's launch queue is full), so the device simulates it while the caller
        scores and consumes (writes) this one. Without, batches are made one at a time, when asked for.
        The batches are the same either way.

        Args:
            image_out: Called once per batch, just before its images come to the host, in order: returns
                where they go (see `BatchSim.rollout`: camera -> (>= nworld, T, H, W, 3) uint8) or None.
            image_hist: Count each episode's pixel values on the device too (`Rollout.image_hist`).
        """
        self.launch()
        launched = None
        while True:
            if launched is not None:
                launched.result()
            collected = self._collect(host_images=True, image_out=image_out, image_hist=image_hist)
            if self.prefetch:
                launched = self._launcher.submit(self._launch_on_device)
            yield self._score(*collected)
            if not self.prefetch:
                self.launch()

    def _launch_on_device(self) -> None:
        import warp as wp

        with wp.ScopedDevice(self.sim.device):
            self.launch()

    def set_cameras(self, cameras: CameraSpec) -> None:
        """Changes the scene-camera distribution of batches planned from now on (curricula).

        The batch already being planned keeps its cameras; episode identity (seed, index) and the object
        placement are unaffected (independent random streams).
        """
        self.cfg = dataclasses.replace(self.cfg, cameras=camera_spec(cameras))

    def close(self):
        self._launcher.shutdown(wait=True)  # a batch being enqueued finishes enqueueing
        if self._pending is not None:
            self._pending.cancel()
        self._pool.shutdown(wait=False, cancel_futures=True)
        close = getattr(self.ik, "close", None)
        if close:
            close()


def _batch_worker(cfg: GenerateConfig, nworld: int, rank: int, procs: int, queue, frames=None,
                  parent_pid: int | None = None, allowed=None) -> None:
    """Process `rank` of `procs`: simulates batches rank, rank + procs, ... and queues them; `frames[rank]`
    (shared memory) is -1 while it starts, then the frames its current batch has simulated; a batch is only
    planned once its number is below `allowed.value` (shared memory; None: no limit); exits when the
    process `parent_pid` dies (`bindgen.procs.die_with_parent`)."""
    if parent_pid is not None:
        from bindgen.procs import die_with_parent

        die_with_parent(parent_pid, at_once=True)  # `generate` starts and stops them in one call
    try:
        may_plan = None if allowed is None else (lambda k: rank + k * procs < allowed.value)
        gen = Generator(dataclasses.replace(cfg, first_index=cfg.first_index + rank * nworld), nworld=nworld,
                        stride=procs * nworld, may_plan=may_plan)
        if frames is not None:
            gen.on_frame = functools.partial(frames.__setitem__, rank)
            frames[rank] = 0
        for batch in gen.batches():
            queue.put(batch)
    except BaseException as e:  # noqa: BLE001 - reported to the parent, which raises
        queue.put(e)


class ParallelBatches:
    """Batches of one configuration simulated by `procs` processes (one simulator each; Warp's CPU
    kernels use one core per process), yielded in episode-index order, so the accepted set is the
    same as with one process.

    Args:
        allowed: Batches the processes may plan and simulate ahead of being asked (None: no limit); `allow`
            raises it. With a limit, no core is spent on batches a run does not need (on a 2-core machine
            they would compete with the dataset writer).
    """

    def __init__(self, cfg: GenerateConfig, procs: int, nworld: int, allowed: int | None = None):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.nworld, self.procs = nworld, procs
        self.queues = [ctx.Queue(maxsize=1) for _ in range(procs)]
        self.frames = ctx.Array("i", [-1] * procs, lock=False)  # per worker: -1 starting, else frames simulated
        self._allowed = None if allowed is None else ctx.Value("i", int(allowed), lock=False)
        self.workers = [ctx.Process(target=_batch_worker,
                                    args=(cfg, nworld, r, procs, q, self.frames, os.getpid(), self._allowed),
                                    daemon=True)
                        for r, q in enumerate(self.queues)]
        for w in self.workers:
            w.start()
        self.timing = Counter()

    def batches(self, waiting=None) -> Iterator[Batch]:
        """Batches in episode-index order; while one is not ready, `waiting(frames)` is called every 0.25 s
        with its worker's frames simulated (-1: still starting)."""
        b = 0
        while True:
            item = self._next(b % self.procs, waiting)
            if isinstance(item, BaseException):
                raise item
            self.timing.update(item.seconds)
            yield item
            b += 1

    @property
    def allowed(self) -> int | None:
        """Batches the processes may simulate (None: no limit)."""
        return None if self._allowed is None else int(self._allowed.value)

    def allow(self, batches: int) -> None:
        """Lets the processes plan and simulate the first `batches` batches (never lowers the limit)."""
        if self._allowed is not None and batches > self._allowed.value:
            self._allowed.value = int(batches)

    def plan_more(self, batches_in: int, written: int, n: int) -> None:
        """Allows more batches when those already allowed but not yet in are not expected to bring the run from
        `written` to n demos at EXPECTED_SUCCESS (no limit: nothing to do)."""
        if self._allowed is None:
            return
        short = n - written - (self.allowed - batches_in) * self.nworld * EXPECTED_SUCCESS
        if short > 0:
            self.allow(self.allowed + math.ceil(short / (self.nworld * EXPECTED_SUCCESS)))

    def _next(self, rank: int, waiting):
        while True:
            try:
                return self.queues[rank].get(timeout=0.25 if waiting else None)
            except queue_mod.Empty:
                waiting(self.frames[rank])

    def close(self) -> None:
        for w in self.workers:
            w.terminate()
        for w in self.workers:
            w.join(timeout=5)


CGROUP_CPU_MAX = "/sys/fs/cgroup/cpu.max"
"""cgroup v2 CPU quota file ("QUOTA PERIOD" in microseconds, or "max PERIOD" without a limit)."""


def usable_cpus(cpu_max: str = CGROUP_CPU_MAX) -> int:
    """CPUs this process may actually use: the cores it may run on (affinity), capped by a container's CPU
    quota (cgroup v2 `cpu.max`, rounded up). `os.cpu_count()` reports the host's cores, which in a container
    limited to fewer would start more encoder processes than there are CPUs to run them."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        n = os.cpu_count() or 1
    try:
        quota, period = open(cpu_max).read().split()[:2]
        if quota != "max":
            n = min(n, max(1, math.ceil(int(quota) / int(period))))
    except (OSError, ValueError):  # no cgroup v2 quota file, or an unreadable one
        pass
    return max(1, n)


CPU_BATCH_MAX = 16
"""Largest default batch of one CPU simulator process. A CPU batch costs the same per world at any size (Warp runs
a launch's threads one after another), and smaller ones let the dataset writer encode a batch while the
simulators make the next, instead of after the last."""

EXPECTED_SUCCESS = 0.98
"""The expert's success rate a run plans with (cube and stack: 100 of 100 in the tests' seeds)."""


def planned_episodes(n: int) -> int:
    """Episodes a CPU run plans to simulate for n demos: n and 2 % more (at least 2) for the expert's failures;
    a run that falls short plans more as it goes (`ParallelBatches.plan_more`)."""
    return n + max(2, math.ceil(round((1 - EXPECTED_SUCCESS) * n, 6)))


def cpu_batches(n: int, procs: int, nworld: int | None = None) -> tuple[int, int]:
    """(worlds per batch, batches planned up front) of a run of n demos on `procs` CPU simulator processes:
    the planned episodes in as few rounds of at most CPU_BATCH_MAX worlds a process as they fit, split
    evenly (n = 50 on 2 processes: 4 batches of 13); `nworld` fixes the batch size instead."""
    need = planned_episodes(n)
    if nworld is None:
        rounds = math.ceil(need / (procs * CPU_BATCH_MAX))
        nworld = math.ceil(need / (procs * rounds))
    return int(nworld), max(procs, math.ceil(need / nworld))


def default_sim_procs(device: str) -> int:
    """Simulator processes: one per core (at most 2) on the CPU, where Warp runs a launch on one core; one
    on a GPU."""
    return max(1, min(2, usable_cpus())) if device == "cpu" else 1


def generate(cfg: GenerateConfig, out, *, overwrite: bool = False, rerun: str | None = None,
             progress: bool = True, image_workers: int | None = None, sim_procs: int | None = None,
             extra_meta: dict | None = None, image_format: str = "png", jpeg_quality: int = 95,
             image_hist: bool | None = None) -> Summary:
    """Generates `cfg.n` accepted demonstrations into a LeRobot v3 dataset at `out`.

    Nothing is left at `out` unless the run completes (the writer renames a temp directory).

    Args:
        image_workers: Image encoder processes (default: all cores but two on GPU hosts; on the CPU one thread a
            usable core, in this process: the encode of a batch overlaps the next batch's simulation and the
            last batch's encode uses both cores).
        sim_procs: Simulator processes (default `default_sim_procs`); the written set is the same.
        image_format: "png" (lossless) or "jpeg" (lossy; about 2.7x less encoder CPU a demo, which bounds
            the on-disk rate on GPU hosts: docs/benchmarks.md).
        jpeg_quality: JPEG quality 1..95.
        image_hist: Count the frames' pixel values for the image stats on the simulator's device instead of in
            the encoders (default: on a GPU, where it costs a few ms a batch and takes 7 ms a demo off every
            encoder; the stats are the same exact counts either way). One simulator process only.
    """
    from bindgen.dataset import DatasetWriter, check_output
    from bindgen.preflight import check_device, check_memory, check_rrd_path, check_scene_model

    check_output(out, overwrite)
    choice("image_format", image_format, IMAGE_FORMATS)
    if rerun is not None:
        check_rrd_path(rerun)
    from scenes import get_scene

    t_start = time.perf_counter()
    summary = Summary(out=str(out))
    task = get_scene(cfg.scene)
    device = check_device(cfg.device)  # before any simulation: the device, the MJCF, the memory of a batch
    check_scene_model(task)
    procs = sim_procs or default_sim_procs(device)
    allowed = None
    if procs > 1 and device == "cpu":  # batches of the planned episodes, no more simulated unless needed
        nworld, allowed = cpu_batches(cfg.n, procs, cfg.nworld)
    elif procs > 1:  # each process takes an equal share of one batch's worth of episodes
        nworld = cfg.nworld or max(1, -(-cfg.resolved_nworld(device, task) // procs))
    else:
        nworld = cfg.resolved_nworld(device, task)
    nworld = check_memory(task, cfg.res, device, nworld, procs, bytes_per_world(task, cfg.res, True),
                          given=cfg.nworld is not None)
    bar = GenerationProgress(cfg.n, task.n_frames, task.fps, progress)  # after the checks: a refusal is one line
    try:
        if procs > 1:
            gen = ParallelBatches(cfg, procs, nworld, allowed)
        else:
            gen = Generator(cfg, nworld=nworld)
            bar.simulating(None)  # the simulator is up (compiled in Generator)
            if not gen.sim.device.is_cuda:  # frames run synchronously: the bar can follow them
                gen.on_frame = bar.simulating
    except BaseException:
        bar.close()
        raise
    pool = "process"
    if image_workers is None:
        if device == "cpu":  # encoder threads (Pillow's encoders release the GIL): no process to start
            image_workers, pool = usable_cpus(), "thread"
        else:  # encoder processes where cores are plentiful (GPU hosts)
            image_workers = max(0, usable_cpus() - 2)
    if image_hist is None:  # on a GPU the encoders' pixel counts are made on the device
        image_hist = not str(device).startswith("cpu")
    max_episodes = cfg.max_episodes or 4 * cfg.n + procs * nworld
    logged = []
    try:
        # A batch encodes while the next one simulates (its frames wait in shared memory); `add` of the next
        # batch blocks until the previous one is written, which bounds host memory (`resolved_nworld`).
        pending = nworld * procs if image_workers else None
        timing = dict.fromkeys(("first_batch", "wait_batches", "write_add", "write_close"), 0.0)
        with DatasetWriter(out, task, overwrite=overwrite, workers=image_workers, max_pending=pending, pool=pool,
                           image_format=image_format, jpeg_quality=jpeg_quality,
                           config={"config": cfg.to_dict(), "sim_procs": procs, **(extra_meta or {})}) as writer:
            # One simulator process with encoder processes (GPU hosts): frames go from the device straight
            # into the writer's shared memory, which the encoders read; two buffers are allocated while the
            # simulator compiles and are reused from then on (batch k encodes while batch k + 1 fills).
            buffers: collections.deque = collections.deque()
            image_out = None
            if procs == 1 and writer.shares_frames:
                H, W = cfg.res[1], cfg.res[0]
                shapes = {c: (nworld, task.n_frames, H, W, 3) for c in task.cameras.names}
                writer.reserve_frames(shapes, count=2)

                def image_out():
                    buffers.append(writer.frame_buffer(shapes))
                    return None if buffers[-1] is None else buffers[-1].images

            batches = (gen.batches(image_out=image_out, image_hist=image_hist) if procs == 1
                       else gen.batches(waiting=bar.simulating))
            t = time.perf_counter()
            for batch in batches:
                timing["wait_batches" if summary.simulated else "first_batch"] += time.perf_counter() - t
                frames = buffers.popleft() if image_out else None
                acc = np.flatnonzero(batch.accepted)[: cfg.n - summary.written]
                B = len(batch.reason)
                summary.simulated += B
                summary.rejected.update(r for r in batch.reason if r is not None)
                summary.images += B * task.n_frames * len(task.cameras.names)
                if rerun is not None and not logged and len(acc):
                    logged.append((batch.rollout.take(acc[:4]), batch.params.take(acc[:4]),
                                   batch.outcome.take(acc[:4])))  # copies (fancy indexing)
                t = time.perf_counter()
                if frames is not None:
                    no_images = dataclasses.replace(batch.rollout, images={})
                    writer.add(no_images.take(acc), batch.params.take(acc), batch.outcome.take(acc),
                               frames=frames, rows=acc)  # no accepted episode: the buffer goes back
                elif len(acc):
                    rows = slice(0, len(acc)) if np.array_equal(acc, np.arange(len(acc))) else acc  # views
                    writer.add(batch.rollout.take(rows), batch.params.take(rows), batch.outcome.take(rows),
                               copy=False)  # a batch's arrays are fresh and never reused
                timing["write_add"] += time.perf_counter() - t
                summary.written += len(acc)
                if allowed is not None:
                    gen.plan_more(summary.simulated // nworld, summary.written, cfg.n)
                bar.written(len(acc), summary.simulated, sum(summary.rejected.values()))
                if summary.written >= cfg.n:
                    break
                if summary.simulated >= max_episodes:
                    raise ConfigError(
                        f"only {summary.written} of n={cfg.n} demos succeeded after {summary.simulated} episodes "
                        f"(rejections: {dict(summary.rejected)}); nothing was written")
                t = time.perf_counter()
            summary.seconds = time.perf_counter() - t_start
            writer.set_summary(summary.as_dict())
            t = time.perf_counter()
        timing["write_close"] = time.perf_counter() - t
        summary.timing = timing
    except OSError as err:  # the writer has removed its temporary directory (and nothing is at `out`)
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            raise ConfigError(f"no space left on the file system of out={str(out)!r} ({os.strerror(err.errno)}); "
                              "nothing was written: free some space there or choose another out=") from None
        raise
    finally:
        bar.close()
        gen.close()
    summary.seconds = time.perf_counter() - t_start
    summary.sim_seconds, summary.ik_seconds = gen.timing["sim"], gen.timing["ik"]
    summary.timing.update(simulation=summary.sim_seconds, ik=summary.ik_seconds)  # summed over processes
    if rerun is not None and logged:
        from bindgen.viz import log_episodes

        rollout, params, outcome = logged[0]
        log_episodes(rerun, task, rollout, params, outcome)
    return summary


class GenerationProgress:
    """The progress bar of `generate`: demos written of n, and until each batch is in, what the run is doing:
    starting (loading the scene, compiling Warp kernels: minutes on a first run, seconds once Warp's kernel
    cache holds them), then the batch being simulated, per simulated second where the frames can be followed
    (the CPU; on CUDA a batch's frames are only enqueued).

    Args:
        total: n.
        n_frames: Frames per episode.
        fps: Frames per simulated second.
        enabled: False: no output.
    """

    STARTING = "starting: loading the scene, compiling Warp kernels (the first run: minutes)"

    def __init__(self, total: int, n_frames: int, fps: float, enabled: bool):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, desc=self.STARTING, unit="demo", disable=not enabled, dynamic_ncols=True)
        self.n_frames, self.fps = int(n_frames), float(fps)
        self.batches = 0  # batches in
        self.shown = self.STARTING

    def simulating(self, frames: int | None) -> None:
        """Frames of the awaited batch simulated so far (-1: its simulator is still starting; None: not known)."""
        which = "first batch" if self.batches == 0 else f"batch {self.batches + 1}"
        if frames is None:
            text = f"{which}: simulating"
        elif frames < 0:
            text = self.STARTING
        else:
            text = f"{which}: {int(frames / self.fps)} of {self.n_frames / self.fps:g} s simulated"
        if text != self.shown:
            self.shown = text
            self.bar.set_description_str(text)
        else:
            self.bar.refresh()  # the elapsed time moves

    def written(self, n: int, simulated: int, rejected: int) -> None:
        """A batch is in: `n` of its demos were written."""
        self.batches += 1
        self.shown = "demos"
        self.bar.set_description_str("demos", refresh=False)
        self.bar.set_postfix(simulated=simulated, rejected=rejected, refresh=False)
        self.bar.update(n)
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()
