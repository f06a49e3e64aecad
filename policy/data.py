"""Training data: episodes held as tensors on the trainer's device, from disk or straight from the simulator.

`EpisodeBuffer` keeps E episodes of F frames as torch tensors (images uint8) on one device and samples
training batches in the policy batch format (see `policy.base`): a random (episode, frame) pair per row,
the observation at that frame and the chunk of T commanded actions at frames t, t + K, ..., t + (T - 1) K
(K = the chunk stride, `PolicyConfig.chunk_stride`; 1: the next T frames), padded past the episode's end
(repeating its last action, `action_is_pad` True).

Sources (both yield batches from an EpisodeBuffer, so every policy trains on the same sampler):

* `DatasetSource(root)`: a LeRobot v3 dataset written by `just generate` (decoded once, held in memory).
* `StreamSource(GenerateConfig)`: the batched simulator on the same device, no disk and no host copy of
  images. `pool=N` generates exactly the first N successful episodes of the seed once (the same N demos
  every run: data-scaling studies); `pool=None` is an endless stream that keeps a ring of the most recent
  episodes and simulates the next batch while the trainer trains on the current ring (on CUDA the batch is
  launched from a thread, `prefetch`, since enqueueing it blocks for most of its simulation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bindgen.errors import ConfigError
from policy.processing import mat_to_rot6d


@dataclass
class EpisodeBuffer:
    """E episodes of up to F frames on one device.

    Attributes:
        images: (E, N, F, H, W, 3) uint8, N views in the task's camera order.
        intrinsics: (E, F, N, 3, 3) float32 [px].
        extrinsics: (E, F, N, 4, 4) float32 world -> camera (OpenCV).
        state: (E, F, 10) float32 TCP pos, rot6d, gripper opening.
        action: (E, F, 10) float32 commanded TCP pos, rot6d, gripper command.
        length: (E,) int64 valid frames per episode (0 = empty slot).
        episode_id: (E,) int64 (seed, index) episode index of each slot (-1 = empty).
    """

    images: torch.Tensor
    intrinsics: torch.Tensor
    extrinsics: torch.Tensor
    state: torch.Tensor
    action: torch.Tensor
    length: torch.Tensor
    episode_id: torch.Tensor

    @staticmethod
    def empty(capacity: int, n_views: int, n_frames: int, hw: tuple[int, int], device) -> EpisodeBuffer:
        H, W = hw
        z = dict(device=device)
        return EpisodeBuffer(
            images=torch.zeros((capacity, n_views, n_frames, H, W, 3), dtype=torch.uint8, **z),
            intrinsics=torch.zeros((capacity, n_frames, n_views, 3, 3), **z),
            extrinsics=torch.zeros((capacity, n_frames, n_views, 4, 4), **z),
            state=torch.zeros((capacity, n_frames, 10), **z),
            action=torch.zeros((capacity, n_frames, 10), **z),
            length=torch.zeros(capacity, dtype=torch.int64, **z),
            episode_id=torch.full((capacity,), -1, dtype=torch.int64, **z),
        )

    @property
    def capacity(self) -> int:
        return self.images.shape[0]

    @property
    def device(self) -> torch.device:
        return self.images.device

    @property
    def n_episodes(self) -> int:
        """Filled slots (host sync; not for hot loops)."""
        return int((self.length > 0).sum())

    def write(self, slots: torch.Tensor, **fields: torch.Tensor) -> None:
        """Writes episodes into `slots` (every field of the dataclass but capacity-shaped ones given per slot)."""
        for k, v in fields.items():
            getattr(self, k)[slots] = v.to(getattr(self, k).dtype)

    def sample(self, batch_size: int, chunk: int, generator: torch.Generator, stride: int = 1
               ) -> dict[str, torch.Tensor]:
        """A training batch (no host sync): uniform over the valid frames t of all episodes.

        Args:
            batch_size: B rows.
            chunk: T actions per row.
            generator: The sampling stream.
            stride: K [frames]: action k of a row is the commanded action of frame t + k K; those at or past
                the episode's end repeat its last action and are flagged in action_is_pad.

        Returns:
            images (B, N, H, W, 3) uint8, intrinsics (B, N, 3, 3), extrinsics (B, N, 4, 4), state (B, 10),
            action (B, T, 10), action_is_pad (B, T) bool, episode (B,), frame (B,).
        """
        dev = self.device
        w = self.length.to(torch.float32)
        e = torch.multinomial(w, batch_size, replacement=True, generator=generator)
        L = self.length[e]
        t = (torch.rand(batch_size, device=dev, generator=generator) * L).long().clamp_max(L - 1)
        k = t[:, None] + stride * torch.arange(chunk, device=dev)[None]
        pad = k >= L[:, None]
        k = torch.minimum(k, (L - 1)[:, None])
        views = torch.arange(self.images.shape[1], device=dev)
        return {
            "images": self.images[e[:, None], views[None], t[:, None]],
            "intrinsics": self.intrinsics[e, t],
            "extrinsics": self.extrinsics[e, t],
            "state": self.state[e, t],
            "action": self.action[e[:, None], k],
            "action_is_pad": pad,
            "episode": self.episode_id[e],
            "frame": t,
        }

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """Per-dimension mean/std/min/max of state and action over the valid frames (for the Processor)."""
        valid = torch.arange(self.state.shape[1], device=self.device)[None] < self.length[:, None]
        out = {}
        for key in ("state", "action"):
            x = getattr(self, key)[valid].double()
            out[key] = {"mean": x.mean(0).cpu().numpy(), "std": x.std(0, unbiased=False).cpu().numpy(),
                        "min": x.min(0).values.cpu().numpy(), "max": x.max(0).values.cpu().numpy()}
        return out


class Source:
    """An endless iterator of training batches with a fixed batch size, chunk and chunk stride [frames].

    Attributes:
        sample_rng: The `torch.Generator` batches are sampled with (its state is checkpointed).
    """

    buffer: EpisodeBuffer

    def __init__(self, batch_size: int, chunk: int, seed: int, device, stride: int = 1):
        if batch_size < 1 or chunk < 1 or stride < 1:
            raise ConfigError(f"batch_size, chunk and stride must be positive, got {batch_size}, {chunk}, {stride}")
        self.batch_size, self.chunk, self.stride = int(batch_size), int(chunk), int(stride)
        self.device = torch.device(device)
        self.sample_rng = torch.Generator(device=self.device)
        self.sample_rng.manual_seed(int(seed))

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, torch.Tensor]:
        return self.buffer.sample(self.batch_size, self.chunk, self.sample_rng, self.stride)

    def stats(self):
        return self.buffer.stats()

    def describe(self) -> dict:
        return {"episodes": self.buffer.n_episodes}

    def close(self) -> None:
        pass


class DatasetSource(Source):
    """Batches from a dataset written by `just generate` (all decoded into memory on `device`).

    Args:
        root: Dataset directory.
        views: Camera names in the policy's view order (default: the dataset's cameras).
        episodes: Use only the first `episodes` episodes (None: all).
    """

    def __init__(self, root, *, batch_size: int, chunk: int, seed: int = 0, device="cpu",
                 views: tuple[str, ...] | None = None, episodes: int | None = None, stride: int = 1):
        super().__init__(batch_size, chunk, seed, device, stride)
        from bindgen.dataset import extrinsics_key, image_key, intrinsics_key, load_dataset

        store = load_dataset(root, images="lazy")
        cams = tuple(views or store.bindgen.get("cameras") or _cameras_of(store))
        for c in cams:
            if image_key(c) not in store.features:
                raise ConfigError(f"dataset {root} has no camera {c!r}; cameras: {', '.join(_cameras_of(store))}")
        E = len(store.lengths) if episodes is None else min(int(episodes), len(store.lengths))
        if E < 1:
            raise ConfigError(f"dataset {root} has no episodes")
        F = int(max(store.lengths[:E]))
        H, W = store.features[image_key(cams[0])]["shape"][:2]
        buf = EpisodeBuffer.empty(E, len(cams), F, (H, W), self.device)
        for e in range(E):
            L = int(store.lengths[e])
            f = np.arange(L)
            sl = (e, slice(0, L))
            buf.images[e, :, :L] = torch.from_numpy(np.stack([store.images(c, e, f) for c in cams])).to(self.device)
            buf.intrinsics[sl] = _t(np.stack([store.get(intrinsics_key(c), e, f) for c in cams], 1), self.device)
            buf.extrinsics[sl] = _t(np.stack([store.get(extrinsics_key(c), e, f) for c in cams], 1), self.device)
            buf.state[sl] = _t(store.get("observation.state", e, f), self.device)
            buf.action[sl] = _t(store.get("action", e, f), self.device)
            buf.length[e] = L
            buf.episode_id[e] = int(store.episodes["bindgen/episode_seed_index"][e]) \
                if "bindgen/episode_seed_index" in store.episodes else e
        self.buffer = buf
        self.views = cams
        self.root = str(root)

    def describe(self) -> dict:
        return {"source": self.root, "episodes": int(self.buffer.capacity), "views": list(self.views)}


def _cameras_of(store) -> list[str]:
    pre = "observation.images."
    return [k[len(pre):] for k in store.features if k.startswith(pre)]


def _t(x: np.ndarray, device) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32, device=device)


class StreamSource(Source):
    """Batches straight from the batched simulator (see module docstring).

    Args:
        gen: What to generate (scene, seed, split, cameras, res, nworld, device = the trainer's).
        pool: Fixed pool of exactly this many successful demos (the first ones of `gen.seed`), or None
            for an endless stream.
        capacity: Ring size of the endless stream [episodes] (default 4 x nworld).
        refresh: Training batches drawn between two simulated batches of the endless stream.
        rank, world_size: DDP shard: rank r draws episode indices from its own disjoint range.
        camera_schedule: Optional callable `step -> CameraDistribution` (curricula); evaluated at every
            refresh with the number of batches drawn so far.
        budget: Endless stream only: stop simulating once this many demos were accepted (then keep
            training on the ring), so runs with different curricula see the same number of demos.
        prefetch: Endless stream: launch each batch from the generator's launcher thread, so the trainer's
            steps go on while it is enqueued and simulated (default: on CUDA, as `Generator`'s). The batches,
            and the steps at which they join the ring, are the same either way.

    Attributes:
        demos: The `bindgen.generate.Generator` simulating the demos (None once closed, or once a fixed pool
            or the budget is filled).
    """

    SHARD_STRIDE = 1 << 40  # rank r uses episode indices [r * stride, (r + 1) * stride)

    def __init__(self, gen, *, batch_size: int, chunk: int, seed: int = 0, pool: int | None = None,
                 capacity: int | None = None, refresh: int = 50, rank: int = 0, world_size: int = 1,
                 camera_schedule=None, budget: int | None = None, stride: int = 1, prefetch: bool | None = None):
        import dataclasses

        from bindgen.generate import Generator
        from bindgen.sim import camera_intrinsics

        dev = torch.device(gen.device or ("cuda" if torch.cuda.is_available() else "cpu"))
        super().__init__(batch_size, chunk, seed + 7919 * rank, dev, stride)
        if pool is not None and pool < 1:
            raise ConfigError(f"pool must be a positive number of demos, got {pool}")
        if not 0 <= rank < world_size:
            raise ConfigError(f"rank {rank} outside world_size {world_size}")
        warp_device = "cpu" if dev.type == "cpu" else f"cuda:{dev.index or 0}"
        first = gen.first_index if pool is not None else gen.first_index + rank * self.SHARD_STRIDE
        nworld = gen.nworld or (min(64, (pool or 64) + 8) if dev.type == "cpu" else
                                min(1024, 2 * (pool or 512)))
        self.gen_cfg = dataclasses.replace(gen, device=warp_device, first_index=first, nworld=nworld)
        self.demos = Generator(self.gen_cfg, store_images=True, prefetch=prefetch)
        self._launched = None  # the launcher thread's future of the batch in flight (prefetch)
        self._intrinsics = camera_intrinsics
        self.task = self.demos.task
        if budget is not None and budget < 1:
            raise ConfigError(f"budget must be a positive number of demos, got {budget}")
        self.pool, self.refresh, self.rank, self.budget = pool, int(refresh), rank, budget
        self.camera_schedule = camera_schedule
        T, ncam = self.task.n_frames, len(self.task.cameras.names)
        W, H = self.gen_cfg.res
        cap = pool if pool is not None else (capacity or (budget if budget else 4 * nworld))
        self.buffer = EpisodeBuffer.empty(cap, ncam, T, (H, W), dev)
        self._slot = 0
        self.simulated = 0
        self.accepted = 0
        self.episode_ids: list[int] = []
        self._drawn = 0
        self.demos.launch()
        if pool is not None:
            while self.accepted < pool:
                self._harvest()
                if self.accepted < pool:
                    self.demos.launch()
                if self.simulated > 4 * pool + 4 * nworld:
                    raise ConfigError(f"only {self.accepted} of pool={pool} demos succeeded after "
                                      f"{self.simulated} episodes")
            self.demos.close()
            self.demos = None
        else:
            self._harvest()  # first batch fills part of the ring
            self._launch()

    def _launch(self):
        if self.camera_schedule is not None:
            self.demos.set_cameras(self.camera_schedule(self._drawn))
        if self.demos.prefetch:
            self._launched = self.demos.launch_async()
        else:
            self.demos.launch()

    def _harvest(self) -> None:
        """Waits for the launched batch and copies its accepted episodes into the buffer (device to device)."""
        g = self.demos
        if self._launched is not None:
            self._launched.result()
            self._launched = None
        batch = g.harvest(host_images=False)
        acc = np.flatnonzero(batch.accepted)
        limit = self.pool if self.pool is not None else self.budget
        if limit is not None:
            acc = acc[: limit - self.accepted]
        self.simulated += len(batch.reason)
        if len(acc):
            views = g.sim.torch_views()
            a = torch.as_tensor(acc, device=self.device)
            cap = self.buffer.capacity
            slots = (torch.arange(len(acc), device=self.device) + self._slot) % cap
            self._slot = (self._slot + len(acc)) % cap
            rot6d = mat_to_rot6d(views["tcp_mat"][a])
            state = torch.cat([views["tcp_pos"][a], rot6d, views["gripper"][a][..., None]], -1)
            K = self._intrinsics(g.sim.mjm, g.sim.idx, batch.params.take(acc), self.gen_cfg.res)  # (A, ncam, 3, 3)
            T = self.buffer.state.shape[1]
            self.buffer.write(
                slots,
                images=views["images"][:, a].transpose(0, 1),
                intrinsics=torch.as_tensor(K, dtype=torch.float32, device=self.device)[:, None].expand(-1, T, -1, -1,
                                                                                                    -1),
                extrinsics=views["extrinsics"][a],
                state=state,
                action=torch.as_tensor(batch.rollout.action[acc], device=self.device),
                length=torch.full((len(acc),), T, dtype=torch.int64, device=self.device),
                episode_id=torch.as_tensor(batch.params.index[acc], device=self.device),
            )
            if self.device.type == "cuda":
                torch.cuda.current_stream(self.device).synchronize()  # copies done before the sim reuses buffers
            self.episode_ids.extend(int(i) for i in batch.params.index[acc])
            self.accepted += len(acc)

    def __next__(self) -> dict[str, torch.Tensor]:
        if self.demos is not None and self._drawn > 0 and self._drawn % self.refresh == 0:
            self._harvest()
            if self.budget is not None and self.accepted >= self.budget:
                self.close()  # demo budget spent: train on the ring from now on
            else:
                self._launch()
        self._drawn += 1
        return super().__next__()

    def describe(self) -> dict:
        return {"source": "stream", "pool": self.pool, "budget": self.budget, "simulated": self.simulated,
                "accepted": self.accepted,
                "rank": self.rank, "first_index": self.gen_cfg.first_index, "nworld": self.gen_cfg.nworld}

    def close(self) -> None:
        if self._launched is not None:  # a batch still being enqueued finishes first
            self._launched.exception()
            self._launched = None
        if self.demos is not None:
            self.demos.close()
            self.demos = None


def make_source(spec: str, *, batch_size: int, chunk: int, seed: int = 0, device="cpu", views=None,
                gen=None, pool: int | None = None, episodes: int | None = None, rank: int = 0,
                world_size: int = 1, refresh: int = 50, camera_schedule=None, budget: int | None = None,
                stride: int = 1) -> Source:
    """`spec` is "stream" (the simulator, configured by `gen`) or a dataset directory; `stride`: the chunk
    stride [frames] (`PolicyConfig.chunk_stride`)."""
    if spec == "stream":
        if gen is None:
            raise ConfigError("source=stream needs a generation config")
        return StreamSource(gen, batch_size=batch_size, chunk=chunk, seed=seed, pool=pool, rank=rank,
                            world_size=world_size, refresh=refresh, camera_schedule=camera_schedule, budget=budget,
                            stride=stride)
    from pathlib import Path

    if not Path(spec).is_dir():
        raise ConfigError(f"source must be 'stream' or a dataset directory; {spec!r} is neither")
    return DatasetSource(spec, batch_size=batch_size, chunk=chunk, seed=seed + 7919 * rank, device=device,
                         views=views, episodes=episodes, stride=stride)

