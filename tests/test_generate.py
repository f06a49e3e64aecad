"""`generate`: frames handed from the simulator straight into the writer's shared memory give the same dataset."""

import glob
import os

import numpy as np
import pytest

import bindgen.dataset as dataset_mod
from bindgen.dataset import DatasetWriter, load_dataset
from bindgen.generate import GenerateConfig, generate


@pytest.mark.slow
def test_frames_straight_to_shared_memory_write_the_same_dataset(tmp_path, monkeypatch):
    cfg = GenerateConfig(n=3, seed=5, nworld=4, device="cpu", res=(16, 16))  # 3 of a batch of 4: a row subset
    ref = generate(cfg, tmp_path / "inline", progress=False, image_workers=0, sim_procs=1)
    lent = []
    real = DatasetWriter.frame_buffer
    monkeypatch.setattr(DatasetWriter, "frame_buffer", lambda self, shapes: lent.append(real(self, shapes)) or lent[-1])
    before = set(glob.glob(os.path.join(dataset_mod.SHM_DIR, f"bindgen-frames-{os.getpid()}-*")))
    got = generate(cfg, tmp_path / "shared", progress=False, image_workers=2, sim_procs=1)
    assert lent and all(b is not None for b in lent)  # the frames did go through the writer's buffers
    assert set(glob.glob(os.path.join(dataset_mod.SHM_DIR, f"bindgen-frames-{os.getpid()}-*"))) == before
    assert got.written == ref.written == 3 and got.timing["write_close"] > 0
    a, b = load_dataset(tmp_path / "inline"), load_dataset(tmp_path / "shared")
    np.testing.assert_array_equal(a.episodes["bindgen/episode_seed_index"], b.episodes["bindgen/episode_seed_index"])
    for key in ("observation.state", "action"):
        np.testing.assert_array_equal(a.data[key], b.data[key], err_msg=key)
    for cam in ("scene", "wrist"):
        for e in range(3):
            frames = np.arange(a.lengths[e])
            np.testing.assert_array_equal(a.images(cam, e, frames), b.images(cam, e, frames), err_msg=f"{cam} {e}")
    assert a.images("scene", 0, np.arange(2)).std() > 1  # real rendered frames, not an all-zero buffer
    # image_format=jpeg: the same episodes, frames within JPEG's rounding of the lossless ones.
    jp = load_dataset(generate(cfg, tmp_path / "jpeg", progress=False, image_workers=2, sim_procs=1,
                               image_format="jpeg", jpeg_quality=95).out)
    np.testing.assert_array_equal(jp.data["action"], a.data["action"])
    x, y = (d.images("scene", 0, np.arange(a.lengths[0])).astype(np.float64) for d in (a, jp))
    assert 0 < np.abs(x - y).mean() < 4.0  # lossy (not the PNG bytes again) and close
    # Image stats from the simulator's device histograms (image_hist=True, the default on a GPU): the same.
    hs = generate(cfg, tmp_path / "hist", progress=False, image_workers=2, sim_procs=1, image_hist=True)
    ref_stats = (tmp_path / "inline" / "meta" / "stats.json").read_text()
    assert (tmp_path / "hist" / "meta" / "stats.json").read_text() == ref_stats
    assert "observation.images.scene" in ref_stats
    frames = np.arange(3)
    np.testing.assert_array_equal(load_dataset(hs.out).images("wrist", 1, frames), a.images("wrist", 1, frames))


@pytest.mark.slow
def test_a_failed_run_leaves_no_dataset_and_no_shared_memory(tmp_path, monkeypatch):
    """Every episode rejected (the task's predicates patched to fail): generate gives up with a clear error,
    and neither the output nor any of the writer's frame buffers (reserved, lent, released) is left."""
    import bindgen.generate as gen_mod
    from bindgen.errors import ConfigError

    def reject_all(ik, rollout, outcome):
        return np.array(["task_failed"] * len(rollout.tcp_pos), dtype=object)

    monkeypatch.setattr(gen_mod, "reject_reasons", reject_all)
    before = set(glob.glob(os.path.join(dataset_mod.SHM_DIR, f"bindgen-frames-{os.getpid()}-*")))
    cfg = GenerateConfig(n=2, seed=5, nworld=2, device="cpu", res=(16, 16), max_episodes=4)
    with pytest.raises(ConfigError, match="only 0 of n=2 demos succeeded after 4 episodes"):
        generate(cfg, tmp_path / "out", progress=False, image_workers=2, sim_procs=1)
    assert set(glob.glob(os.path.join(dataset_mod.SHM_DIR, f"bindgen-frames-{os.getpid()}-*"))) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_usable_cpus_follows_the_container_quota(tmp_path):
    """A cgroup CPU quota below the affinity mask caps the workers; no quota or no file leaves the mask."""
    import os

    from bindgen.generate import usable_cpus

    mask = len(os.sched_getaffinity(0))
    f = tmp_path / "cpu.max"
    f.write_text("150000 100000\n")  # 1.5 CPUs -> 2
    assert usable_cpus(str(f)) == min(mask, 2)
    f.write_text("50000 100000\n")  # half a CPU -> still 1
    assert usable_cpus(str(f)) == 1
    f.write_text("max 100000\n")
    assert usable_cpus(str(f)) == mask
    assert usable_cpus(str(tmp_path / "missing")) == mask
    f.write_text("garbage\n")
    assert usable_cpus(str(f)) == mask


def test_progress_says_what_start_up_does_then_follows_simulated_seconds(capsys):
    from bindgen.generate import GenerationProgress

    p = GenerationProgress(50, n_frames=80, fps=10.0, enabled=True)
    assert p.bar.desc == GenerationProgress.STARTING
    p.simulating(-1)  # the awaited simulator is still starting: same text, the elapsed time moves
    assert p.bar.desc == GenerationProgress.STARTING
    p.simulating(None)  # up, but its frames cannot be followed (CUDA)
    assert p.bar.desc == "first batch: simulating"
    p.simulating(0)
    assert p.bar.desc == "first batch: 0 of 8 s simulated"
    p.simulating(19)
    assert p.bar.desc == "first batch: 1 of 8 s simulated"
    p.written(28, simulated=28, rejected=0)
    assert p.bar.desc == "demos" and p.bar.n == 28 and p.bar.postfix == "rejected=0, simulated=28"
    p.simulating(40)
    assert p.bar.desc == "batch 2: 4 of 8 s simulated"
    p.written(22, simulated=56, rejected=1)
    assert p.bar.n == 50
    p.close()
    text = capsys.readouterr().err
    assert "compiling Warp kernels" in text and "first batch: 1 of 8 s simulated" in text and "50/50" in text


def test_cpu_runs_plan_the_episodes_they_need_in_even_batches():
    from bindgen.generate import CPU_BATCH_MAX, cpu_batches, planned_episodes

    assert planned_episodes(50) == 52 and planned_episodes(2) == 4 and planned_episodes(1000) == 1020
    assert cpu_batches(50, 2) == (13, 4)  # 52 episodes: two rounds of 13 a process, not 2 x 28
    assert cpu_batches(2, 2) == (2, 2)
    for n in (1, 7, 50, 333, 5000):
        for procs in (1, 2, 3):
            nworld, batches = cpu_batches(n, procs)
            assert 1 <= nworld <= CPU_BATCH_MAX and batches >= procs
            assert planned_episodes(n) <= nworld * batches < planned_episodes(n) + nworld
    assert cpu_batches(50, 2, nworld=8) == (8, 7)


def test_a_run_that_falls_short_plans_more_batches_early():
    from bindgen.generate import ParallelBatches

    class Shared:
        value = 4

    gen = ParallelBatches.__new__(ParallelBatches)
    gen._allowed, gen.nworld = Shared(), 13
    gen.plan_more(batches_in=1, written=13, n=50)  # on course: 3 more batches bring 38 of 37
    assert gen.allowed == 4
    gen.plan_more(batches_in=2, written=24, n=50)  # 2 failures: 2 x 13 x 0.98 < 26
    assert gen.allowed == 5
    gen.plan_more(batches_in=2, written=0, n=50)  # every episode failed so far
    assert gen.allowed == 2 + 4  # 50 / (13 x 0.98) = 3.9 -> 4 batches ahead
    gen.allow(3)  # never lowered
    assert gen.allowed == 6


def test_generate_config_takes_the_old_camera_name_for_one_release(capsys):
    from bindgen.randomize import VIEWGRID

    assert GenerateConfig(cameras="grid").cameras is VIEWGRID  # a name is resolved into its spec, once
    assert GenerateConfig(cameras="viewgrid").cameras is VIEWGRID
    assert GenerateConfig(cameras="grid").to_dict()["cameras"] == "viewgrid"
    with pytest.raises(Exception, match="viewgrid"):  # the valid choices are listed
        GenerateConfig(cameras="gird")
