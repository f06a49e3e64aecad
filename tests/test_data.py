"""Training data sources: the streaming simulator and datasets give the same episodes in the same format."""

import numpy as np
import pytest
import torch

from bindgen.cli import main as cli_main
from bindgen.errors import ConfigError
from bindgen.generate import GenerateConfig
from bindgen.randomize import FIXED
from policy.curriculum import AdaptiveCurriculum, LinearCurriculum, make_curriculum
from policy.data import DatasetSource, EpisodeBuffer, Source, StreamSource, make_source
from policy.evaluate import ExpertPolicy, FrozenPolicy
from scenes import get_scene

TASK = get_scene("cube")
GEN = GenerateConfig(n=1, seed=3, nworld=3, device="cpu", res=(16, 16))


@pytest.fixture(scope="module")
def pool2():
    return StreamSource(GEN, batch_size=16, chunk=8, pool=2)


def test_pool_is_the_first_successful_demos_and_reproducible(pool2):
    assert pool2.episode_ids == [0, 1]
    again = StreamSource(GEN, batch_size=16, chunk=8, pool=2)
    for k in ("images", "state", "action", "extrinsics", "intrinsics", "length"):
        assert torch.equal(getattr(again.buffer, k), getattr(pool2.buffer, k)), k


def test_stream_matches_dataset_written_by_generate(pool2, tmp_path):
    out = tmp_path / "ds"
    assert cli_main(["generate", "n=2", "seed=3", "nworld=3", "res=16", "device=cpu", f"out={out}"]) == 0
    ds = DatasetSource(out, batch_size=16, chunk=8)
    a, b = ds.buffer, pool2.buffer
    assert torch.equal(a.episode_id, b.episode_id)
    assert torch.equal(a.images, b.images)
    for k in ("state", "action", "extrinsics", "intrinsics"):
        torch.testing.assert_close(getattr(a, k), getattr(b, k), rtol=0, atol=1e-6, msg=k)
    # A dataset written with the old key names (camera matrices under observation.cameras.*) trains the same.
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_dataset import to_legacy_names

    to_legacy_names(out)
    old = DatasetSource(out, batch_size=16, chunk=8).buffer
    for k in ("images", "state", "action", "extrinsics", "intrinsics", "length", "episode_id"):
        assert torch.equal(getattr(old, k), getattr(a, k)), k


def test_sampler_chunks_and_padding():
    F, E, T = 6, 3, 4
    buf = EpisodeBuffer.empty(E, 2, F, (4, 4), "cpu")
    buf.action[:] = (100 * torch.arange(E)[:, None] + torch.arange(F)[None]).float()[..., None]  # 100 e + f
    buf.state[:] = buf.action
    buf.length[:] = torch.tensor([6, 3, 0])  # slot 2 empty, slot 1 short
    g = torch.Generator().manual_seed(0)
    b = buf.sample(4096, T, g)
    e, f = b["episode"], b["frame"]
    ep = b["state"][:, 0].long() // 100
    assert set(ep.tolist()) == {0, 1}  # never the empty slot
    assert (f < buf.length[ep]).all()
    want = torch.minimum(f[:, None] + torch.arange(T), (buf.length[ep] - 1)[:, None]) + 100 * ep[:, None]
    assert torch.equal(b["action"][..., 0].long(), want)
    assert torch.equal(b["action_is_pad"], f[:, None] + torch.arange(T) >= buf.length[ep][:, None])
    assert b["action_is_pad"].any() and not b["action_is_pad"][:, 0].any()
    # Frames are uniform over valid frames: episode 0 has 6 of the 9.
    assert abs((ep == 0).float().mean().item() - 6 / 9) < 0.03
    assert e.shape == (4096,)


@pytest.mark.parametrize("K", [2, 3])
def test_sampler_chunk_stride(K):
    """chunk_stride=K: action k of a row sampled at frame t is the frame t + k K action; those at or past the
    episode's end repeat its last action and are flagged as padding; the observation is still frame t's."""
    F, E, T = 10, 2, 4
    buf = EpisodeBuffer.empty(E, 1, F, (4, 4), "cpu")
    buf.action[:] = (100 * torch.arange(E)[:, None] + torch.arange(F)[None]).float()[..., None]  # 100 e + f
    buf.state[:] = buf.action
    buf.length[:] = torch.tensor([10, 7])
    b = buf.sample(4096, T, torch.Generator().manual_seed(1), stride=K)
    f, ep = b["frame"], b["state"][:, 0].long() // 100
    assert torch.equal(b["state"][:, 0].long() % 100, f)
    L = buf.length[ep][:, None]
    frames = f[:, None] + K * torch.arange(T)
    assert torch.equal(b["action"][..., 0].long(), torch.minimum(frames, L - 1) + 100 * ep[:, None])
    assert torch.equal(b["action_is_pad"], frames >= L)
    assert b["action_is_pad"].any() and (~b["action_is_pad"][:, -1]).any() and not b["action_is_pad"][:, 0].any()
    # Stride 1 is the original sampler, draw for draw.
    g1, g2 = torch.Generator().manual_seed(2), torch.Generator().manual_seed(2)
    a, c = buf.sample(64, T, g1), buf.sample(64, T, g2, stride=1)
    assert all(torch.equal(a[k], c[k]) for k in a)


def test_source_passes_its_stride():
    buf = EpisodeBuffer.empty(1, 1, 8, (4, 4), "cpu")
    buf.action[0, :, 0] = torch.arange(8).float()
    buf.length[0] = 8
    src = Source(batch_size=16, chunk=3, seed=0, device="cpu", stride=2)
    src.buffer = buf
    b = next(src)
    assert torch.equal(b["action"][..., 0].long(), torch.clamp(b["frame"][:, None] + 2 * torch.arange(3), max=7))
    with pytest.raises(ConfigError, match="stride"):
        Source(batch_size=16, chunk=3, seed=0, device="cpu", stride=0)


def test_endless_stream_shards_refresh_and_budget():
    s0 = StreamSource(GEN, batch_size=4, chunk=4, refresh=2, rank=0, world_size=2)
    s1 = StreamSource(GEN, batch_size=4, chunk=4, refresh=2, rank=1, world_size=2)
    for _ in range(5):
        next(s0), next(s1)
    assert s0.accepted >= 6 and s0.episode_ids == sorted(s0.episode_ids)
    assert not set(s0.episode_ids) & set(s1.episode_ids)
    assert min(s1.episode_ids) >= StreamSource.SHARD_STRIDE
    s0.close(), s1.close()
    b = StreamSource(GEN, batch_size=4, chunk=4, refresh=1, budget=4)
    for _ in range(6):
        next(b)
    assert b.accepted == 4 and b.demos is None and b.buffer.n_episodes == 4


def test_a_prefetched_stream_gives_the_same_batches_at_the_same_steps():
    """prefetch (each simulated batch launched from the generator's thread, the default on CUDA) only moves
    the waiting: the same episodes join the ring at the same steps, so every drawn batch is identical."""
    runs = []
    for prefetch in (False, True):
        s = StreamSource(GEN, batch_size=4, chunk=4, refresh=2, prefetch=prefetch)
        assert s.demos.prefetch is prefetch
        batches = [next(s) for _ in range(5)]  # harvests at draws 2 and 4, a launch after each
        runs.append((batches, list(s.episode_ids), s.accepted))
        s.close()
        assert s.demos is None and s._launched is None
    (a, ids_a, n_a), (b, ids_b, n_b) = runs
    assert ids_a == ids_b and n_a == n_b >= 6
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)


def test_curricula():
    lin = LinearCurriculum(TASK, steps=100, ramp=0.5)
    assert lin.cameras(0).azimuth_deg == (0.0, 0.0)
    assert lin.cameras(25).azimuth_deg == (-30.0, 30.0)
    assert lin.cameras(80).azimuth_deg == (-60.0, 60.0)
    ad = AdaptiveCurriculum(TASK, steps=100, rows=2, cols=2, every=10, episodes_per_cell=1)
    assert ad.wants_update(10) and not ad.wants_update(5) and not ad.wants_update(0)
    p = ad.evaluation_params()
    assert len(p) == 4 and len(np.unique(np.round(p.cam_pos, 6), axis=0)) == 4
    assert make_curriculum("fixed", TASK, 10).cameras(5) is FIXED
    with pytest.raises(ConfigError, match="adaptive, fixed, linear, wide"):
        make_curriculum("spiral", TASK, 10)


class _CellMix:
    """The expert on the episodes of `good` curriculum cells, the frozen arm on the others (a policy that has
    learnt some viewpoints and not the rest), with a torch module's train/eval switches."""

    def __init__(self, params, good_index):
        self.expert, self.frozen = ExpertPolicy(TASK, params), FrozenPolicy(TASK)
        self.name, self.config, self.good, self.training = "mix", self.expert.config, set(good_index), True

    def train(self, mode=True):
        self.training = mode

    def eval(self):
        self.train(False)

    def reset(self):
        pass

    def predict_action_chunk(self, obs):
        a, f = self.expert.predict_action_chunk(obs), self.frozen.predict_action_chunk(obs)
        good = torch.tensor([int(i) in self.good for i in obs["episode_index"].cpu()])
        return {k: torch.where(good.view(-1, *([1] * (a[k].dim() - 1))), a[k], f[k]) for k in a}


@pytest.mark.slow
def test_adaptive_curriculum_weights_the_cells_the_policy_fails():
    """A closed-loop re-evaluation through the real evaluator: the cells where the policy fails gain weight,
    solved ones keep the floor, and the policy's train/eval mode is restored."""
    ad = AdaptiveCurriculum(TASK, steps=100, rows=2, cols=2, every=10, episodes_per_cell=1, floor=10.0,
                            eval_kwargs={"device": "cpu", "res": (32, 32)})
    params = ad.evaluation_params()
    pol = _CellMix(params, good_index=params.index[[0, 3]])
    rec = ad.update(pol, step=10)
    prog = np.asarray(rec["cell_progress"])
    assert prog[0] > 90 and prog[3] > 90 and prog[1] == 0 and prog[2] == 0, prog
    w = np.asarray(rec["weights"])
    np.testing.assert_allclose(w.sum(), 1.0, atol=1e-3)
    assert w[1] == w[2] and w[1] > 5 * w[0], w  # (10 + 100) vs (10 + ~0)
    assert pol.training and ad.history == [rec]
    mix = ad.cameras(11)
    np.testing.assert_allclose(np.asarray(mix.weights) / sum(mix.weights), w, atol=1e-3)


def test_bad_sources(tmp_path):
    with pytest.raises(ConfigError, match="neither"):
        make_source(str(tmp_path / "missing"), batch_size=2, chunk=2)
    with pytest.raises(ConfigError, match="pool"):
        StreamSource(GEN, batch_size=2, chunk=2, pool=0)
