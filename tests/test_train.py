"""The trainer (policy/train/) and checkpoints (policy/checkpoint.py), on CPU.

Real data throughout: the streaming simulator (fixed pools of 2 demos at 32 x 32) and a dataset
written by `bindgen.cli generate`. Tiny policy configs keep the file within a few CPU minutes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import policy.train.loop as train_module  # the loop looks build_source up here
from bindgen import cli
from bindgen.errors import ConfigError, Interrupted, OutputExistsError
from bindgen.generate import GenerateConfig
from policy import make_policy
from policy.checkpoint import LAST, load_checkpoint, load_policy, save_checkpoint
from policy.data import make_source
from policy.train import StopSignal, TrainConfig, config_from_words, lr_factor, train
from policy.train.config import resolve_compile

REPO = Path(__file__).resolve().parents[1]
RES = (32, 32)
TINY_BACKBONE = dict(name="cnn", feature_dim=16, widths=(16, 32, 32), norm_groups=4, token_dim=16, stride=4)
TINY = {
    "bind": dict(backbone=TINY_BACKBONE, chunk=4, pixel_grid=8, n_heights=8, scorer_hidden=(32, 32), phi_dim=16,
                 head_hidden=(32,), query_hidden=16, query_cond="gripper", offset=False),
    "act": dict(backbone=TINY_BACKBONE, chunk=4, hidden=(32,)),
    "motion_tracks": dict(backbone=TINY_BACKBONE, chunk=4, hidden=(32,)),
    "diffusion": dict(backbone=TINY_BACKBONE, chunk=4, down_dims=(16, 32), n_groups=4, time_embed_dim=16,
                      train_steps=20, infer_steps=4),
}
STREAM = dict(source="stream", res=RES, nworld=4, ik_workers=0)


def tiny_cfg(tmp: Path, policy: str = "bind", **kw) -> TrainConfig:
    base = dict(policy=policy, steps=6, batch_size=8, lr=1e-3, warmup=2, log_every=2, ckpt_every=0, device="cpu",
                out=str(tmp), progress=False, overrides=TINY[policy])
    base.update(kw)
    return TrainConfig(**base)


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(ln) for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]


def all_frames(buf, chunk: int, stride: int = 1) -> dict[str, torch.Tensor]:
    """Every (episode, frame) of a buffer with its action chunk (actions `stride` frames apart), padded as
    EpisodeBuffer.sample pads."""
    E = buf.capacity
    L = buf.length
    e = torch.cat([torch.full((int(L[i]),), i) for i in range(E)])
    t = torch.cat([torch.arange(int(L[i])) for i in range(E)])
    k = t[:, None] + stride * torch.arange(chunk)[None]
    pad = k >= L[e][:, None]
    k = torch.minimum(k, (L[e] - 1)[:, None])
    views = torch.arange(buf.images.shape[1])
    return {"images": buf.images[e[:, None], views[None], t[:, None]], "intrinsics": buf.intrinsics[e, t],
            "extrinsics": buf.extrinsics[e, t], "state": buf.state[e, t], "action": buf.action[e[:, None], k],
            "action_is_pad": pad}


def obs(batch):
    return {k: batch[k] for k in ("images", "intrinsics", "extrinsics", "state")}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """A 2-demo 32 x 32 dataset written by the CLI (`just generate`)."""
    out = tmp_path_factory.mktemp("data") / "cube"
    rc = cli.main(["generate", "n=2", "res=32", "nworld=4", "device=cpu", "ik_workers=0", f"out={out}"])
    assert rc == 0 and (out / "meta" / "bindgen.json").is_file()
    return out


# ------------------------------------------------------------------------------------------------
# (a) BIND overfits 2 streamed demos
# ------------------------------------------------------------------------------------------------


def test_bind_overfits_two_streamed_demos(tmp_path):
    """train() on a fixed pool of 2 simulated demos: translation CE falls > 10x on every training frame
    and the argmax candidate is, on average, within the candidate spacing of the demonstrated position
    (an untrained model is several spacings off). Without augmentation (on by default): it is there to keep a
    policy from memorizing its demos, which is what this test asks for."""
    cfg = tiny_cfg(tmp_path / "run", steps=300, batch_size=32, lr=3e-3, warmup=10, log_every=50, pool=2,
                   augment="off", **STREAM)
    run = train(cfg)
    lines = metrics(run)
    assert [m["step"] for m in lines] == list(range(50, 301, 50))
    assert all(math.isfinite(m["loss"]) and m["samples_per_s"] > 0 and m["grad_norm"] > 0 for m in lines)
    assert lines[-1]["lr"] == pytest.approx(cfg.lr * lr_factor(cfg.steps - 1, cfg), rel=1e-9)
    assert lines[-1]["lr"] == pytest.approx(cfg.lr * cfg.min_lr_ratio, rel=1e-3)  # end of the cosine
    assert lr_factor(0, cfg) == pytest.approx(0.1) and lr_factor(cfg.warmup, cfg) == pytest.approx(1.0)

    pol, meta = load_policy(run)
    assert meta["step"] == 300 and meta["policy"] == "bind" and meta["source"]["accepted"] == 2
    assert meta["data"]["split"] == "full" and meta["data"]["cameras"] == "fixed"
    assert json.loads((run / "config.json").read_text())["height_range"]["from"].endswith(
        "all frames of its pool of demos, +-5 % of the span")
    assert tuple(pol.config.image_size) == RES and pol.config.views == ("scene", "wrist")
    # The same 2 demos again (a fixed pool is a pure function of the seed).
    src = make_source("stream", batch_size=1, chunk=pol.config.chunk, seed=0, pool=2,
                      gen=GenerateConfig(scene="cube", n=2, res=RES, nworld=4, ik_workers=0, device="cpu"))
    batch = all_frames(src.buffer, pol.config.chunk, pol.config.chunk_stride)
    fresh = make_policy("bind", meta["policy_config"], stats=src.stats()).eval()
    with torch.no_grad():
        _, before = fresh(batch)
        _, after = pol(batch)
    spacing = (pol.config.z_range[1] - pol.config.z_range[0]) / pol.config.n_heights
    out = pol.predict_action_chunk(obs(batch))
    err = (out["pos"] - batch["action"][..., :3]).norm(dim=-1)[~batch["action_is_pad"]]
    assert after["loss_trans"] < before["loss_trans"] / 10, (before["loss_trans"], after["loss_trans"])
    assert before["pos_err"] > 2 * spacing  # the bound below is not met by chance
    assert err.mean() < spacing, (err.mean(), spacing)
    torch.testing.assert_close(err.mean(), after["pos_err"])
    # Most steps pick exactly the nearest candidate (the error is the volume's quantization).
    assert after["pos_err"] < after["quant_err"] + 0.25 * spacing


# ------------------------------------------------------------------------------------------------
# (b) checkpoints and resume
# ------------------------------------------------------------------------------------------------


def test_checkpoint_round_trip_identical_predictions(tmp_path, dataset):
    src = make_source(str(dataset), batch_size=4, chunk=4, seed=0)
    for name in ("bind", "act", "motion_tracks", "diffusion"):
        pol = make_policy(name, {**TINY[name], "image_size": RES}, stats=src.stats()).eval()
        opt = torch.optim.AdamW(pol.parameters(), lr=1e-3)
        batch = next(src)
        loss, _ = pol(batch)
        loss.backward()
        opt.step()
        path = save_checkpoint(tmp_path / name / LAST, policy=pol, optimizer=opt, step=7,
                               train_config={"policy": name}, extra={"source": src.describe()})
        assert sorted(p.name for p in path.parent.iterdir()) == [LAST]  # temp file renamed away
        loaded, meta = load_policy(path.parent, "cpu")
        assert type(loaded) is type(pol) and meta["step"] == 7 and meta["source"]["episodes"] == 2
        assert loaded.processor.has_stats and not loaded.training
        a, b = pol.predict_action_chunk(obs(batch)), loaded.predict_action_chunk(obs(batch))
        for k in ("pos", "rot6d", "gripper"):
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
        ck = load_checkpoint(path)
        assert ck["optimizer"]["state"] and ck["policy_config"]["image_size"] == RES


def test_not_a_checkpoint_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no checkpoint"):
        load_policy(tmp_path)
    (tmp_path / LAST).write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="not a readable checkpoint"):
        load_policy(tmp_path)
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ConfigError, match="not a bindgen policy checkpoint"):
        load_policy(tmp_path / "other.pt")


@pytest.mark.parametrize("name", ["bind", "act"])
def test_resume_continues_step_optimizer_and_schedule(tmp_path, dataset, name):
    """k straight steps == k/2 steps + resume to k (parameters, optimizer moments, step count).

    The LR is still warming up at step k (warmup > k), so a scheduler restarted from 0 would change
    the result; ACT has dropout, so the RNG state matters too.
    """
    common = dict(source=str(dataset), warmup=10, min_lr_ratio=0.1, log_every=2, ckpt_every=2)
    straight = train(tiny_cfg(tmp_path / "straight", name, steps=6, **common))
    half = train(tiny_cfg(tmp_path / "split", name, steps=3, **common))
    assert load_checkpoint(half)["step"] == 3
    first_s = load_checkpoint(half)["extra"]["train_seconds"]
    t0 = time.perf_counter()
    resumed = train(tiny_cfg(tmp_path / "split", name, steps=6, resume=True, **common))
    second_s = time.perf_counter() - t0
    a, b = load_checkpoint(straight), load_checkpoint(resumed)
    # the run's wall time adds up over its calls: more than the second call took on its own
    total_s = json.loads((resumed / "summary.json").read_text())["train_seconds"]
    assert 0 < first_s < b["extra"]["train_seconds"] <= total_s and total_s > second_s
    assert a["step"] == b["step"] == 6
    for k, v in a["model"].items():
        torch.testing.assert_close(b["model"][k], v, rtol=1e-5, atol=1e-6, msg=k)
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys() and all(int(sa[i]["step"]) == 6 == int(sb[i]["step"]) for i in sa)
    for i in sa:
        torch.testing.assert_close(sb[i]["exp_avg_sq"], sa[i]["exp_avg_sq"], rtol=1e-4, atol=1e-10)
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 6
    assert [m["step"] for m in metrics(resumed)] == [2, 3, 4, 6]  # steps 1-3, then 4-6 appended
    m_a, m_b = metrics(straight), metrics(resumed)
    assert m_b[-1]["loss"] == pytest.approx(m_a[-1]["loss"], rel=1e-4)
    # A third, already finished run returns at once and touches nothing.
    before = (resumed / LAST).stat().st_mtime_ns, (resumed / "metrics.jsonl").read_text()
    assert train(tiny_cfg(tmp_path / "split", name, steps=6, resume=True, **common)) == resumed
    assert before == ((resumed / LAST).stat().st_mtime_ns, (resumed / "metrics.jsonl").read_text())


def test_stop_signal_sets_a_flag_then_interrupts_and_restores_handlers():
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    seen = []
    with StopSignal(on_signal=seen.append) as stop:
        assert stop.signum is None
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signum == signal.SIGTERM and seen == [signal.SIGTERM]
        os.kill(os.getpid(), signal.SIGTERM)  # repeated SIGTERMs (a dying study's threads) change nothing
        assert stop.signum == signal.SIGTERM and seen == [signal.SIGTERM]
        with pytest.raises(KeyboardInterrupt):  # a second Ctrl-C does not wait
            os.kill(os.getpid(), signal.SIGINT)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


def test_sigterm_saves_the_current_step_and_resume_matches_a_straight_run(tmp_path, dataset, monkeypatch):
    """A SIGTERM during step 3 ends the run after step 3 with its checkpoint (ckpt_every=0: none otherwise);
    resuming gives the parameters of the uninterrupted run."""
    common = dict(source=str(dataset), warmup=10, log_every=2, ckpt_every=0)
    straight = train(tiny_cfg(tmp_path / "straight", "act", steps=6, **common))
    build = train_module.build_source

    class SignalOnThirdBatch:
        def __init__(self, src):
            self._src, self._n = src, 0

        def __getattr__(self, k):
            return getattr(self._src, k)

        def __next__(self):
            self._n += 1
            if self._n == 3:
                os.kill(os.getpid(), signal.SIGTERM)
            return next(self._src)

    monkeypatch.setattr(train_module, "build_source", lambda *a, **k: SignalOnThirdBatch(build(*a, **k)))
    handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Interrupted, match=r"SIGTERM at step 3 of 6.*resume=true") as err:
        train(tiny_cfg(tmp_path / "split", "act", steps=6, **common))
    assert err.value.signum == signal.SIGTERM and signal.getsignal(signal.SIGTERM) == handler
    assert load_checkpoint(tmp_path / "split")["step"] == 3
    assert not (tmp_path / "split" / "summary.json").exists()
    monkeypatch.setattr(train_module, "build_source", build)
    resumed = train(tiny_cfg(tmp_path / "split", "act", steps=6, resume=True, **common))
    a, b = load_checkpoint(straight), load_checkpoint(resumed)
    assert a["step"] == b["step"] == 6
    for k, v in a["model"].items():
        torch.testing.assert_close(b["model"][k], v, rtol=1e-5, atol=1e-6, msg=k)


def test_resume_refuses_other_configs_and_fresh_runs_refuse_to_clobber(tmp_path, dataset):
    common = dict(source=str(dataset), steps=2, log_every=1)
    run = train(tiny_cfg(tmp_path / "r", **common))
    with pytest.raises(OutputExistsError, match="resume=true"):
        train(tiny_cfg(tmp_path / "r", **common))
    with pytest.raises(ConfigError, match=r"lr: checkpoint 0\.001 vs now 0\.002"):
        train(tiny_cfg(tmp_path / "r", **{**common, "lr": 2e-3, "steps": 4}, resume=True))
    with pytest.raises(ConfigError, match="policy: checkpoint 'bind' vs now 'act'"):
        train(tiny_cfg(tmp_path / "r", "act", **{**common, "steps": 4}, resume=True))
    with pytest.raises(ConfigError, match="overrides"):
        train(tiny_cfg(tmp_path / "r", **{**common, "steps": 4}, resume=True,
                       overrides={**TINY["bind"], "pixel_grid": 4}))
    assert load_checkpoint(run)["step"] == 2  # untouched
    again = train(tiny_cfg(tmp_path / "r", **common, overwrite=True))
    assert [m["step"] for m in metrics(again)] == [1, 2]


def test_resume_under_another_scorer_backend(tmp_path, dataset):
    """How BIND computes (backend, scorer_amp, ...: policy.config.COMPUTE_FIELDS) is not what it learned: a run
    trained with backend "torch" (the default before "auto") resumes under today's default and under another
    backend, and the model fields are still checked."""
    common = dict(source=str(dataset), log_every=1)
    old = {**TINY["bind"], "backend": "torch", "scorer_amp": False}
    run = train(tiny_cfg(tmp_path / "r", **common, steps=2, overrides=old))
    train(tiny_cfg(tmp_path / "r", **common, steps=3, resume=True))  # today's default: backend auto
    assert load_checkpoint(run)["step"] == 3 and load_checkpoint(run)["policy_config"]["backend"] == "auto"
    train(tiny_cfg(tmp_path / "r", **common, steps=4, resume=True, overrides={**TINY["bind"], "backend": "factored"}))
    assert load_checkpoint(run)["step"] == 4
    with pytest.raises(ConfigError, match="overrides"):
        train(tiny_cfg(tmp_path / "r", **common, steps=5, resume=True,
                       overrides={**TINY["bind"], "backend": "factored", "phi_dim": 8}))


# ------------------------------------------------------------------------------------------------
# (c) command line
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("words, needle", [
    (["colour=red"], "unknown key 'colour'"),
    (["policy=dp"], "unknown policy 'dp'; valid choices: act, bind, diffusion, motion_tracks"),
    (["policy=diffusion", "prediction=v"], "unknown prediction 'v'; valid choices: epsilon, x0"),
    (["policy=diffusion", "beta_schedule=sigmoid"], "unknown beta_schedule 'sigmoid'"),
    (["policy=diffusion", "diffusion_steps=10", "infer_steps=20"], "DiffusionConfig.infer_steps = 20 is invalid"),
    (["policy=act", "prediction=x0"], "unknown ACTConfig field(s) ['prediction']"),
    (["steps=0"], "steps must be a positive integer, got '0'"),
    (["source=/no/such/dataset"], "'/no/such/dataset'"),
    (["lr=-1"], "lr must be a number > 0"),
    (["policy=act", "pixel_grid=8"], "unknown ACTConfig field(s) ['pixel_grid']"),
    (["source=stream", "episodes=3"], "episodes applies to a dataset source"),
    (["backend=cuda"], "unknown backend 'cuda'"),
    (["res=7"], "res must be"),
    (["steps"], "expected key=value"),
    (["curriculum=linear", "pool=5"], "curriculum and budget apply to the endless stream"),
    (["curriculum=linear", "cameras=wide"], "give either cameras=wide or curriculum=linear"),
    (["curriculum=spiral"], "unknown curriculum 'spiral'"),
    (["z_range=0.4,0.1"], "z_range must be LO,HI"),
    (["z_range=auto"], "z_range must be LO,HI"),
])
def test_bad_options_exit_2_with_one_line(capsys, words, needle):
    assert cli.main(["train", *words]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and needle in err, err


def test_dataset_only_options_on_a_dataset(capsys, dataset):
    assert cli.main(["train", f"source={dataset}", "pool=2", "res=64"]) == 2
    err = capsys.readouterr().err
    assert "pool, res apply to source=stream only" in err


def test_cli_words_map_to_train_config():
    cfg = config_from_words(["policy=bind", "steps=10", "batch=4", "pixel_grid=16", "heights=12", "chunk=6",
                             "backbone=vit", "res=64x48", "pool=50", "resume=false", "amp=off"])
    assert (cfg.steps, cfg.batch_size, cfg.res, cfg.pool, cfg.resume, cfg.amp) == (10, 4, (64, 48), 50, False, "off")
    assert cfg.overrides == {"pixel_grid": 16, "n_heights": 12, "chunk": 6, "backbone": {"name": "vit"}}


def test_old_grid_word_still_works_with_one_deprecation_line(capsys):
    """`grid=` was renamed `pixel_grid=` (BIND's P x P grid, not the 14 x 14 viewpoint grid); kept one release."""
    cfg = config_from_words(["policy=bind", "grid=16"])
    assert cfg.overrides == {"pixel_grid": 16}
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["train: grid= is deprecated and goes in the next release; use pixel_grid="], err
    with pytest.raises(ConfigError, match="given twice"):
        config_from_words(["grid=16", "pixel_grid=16"])


def test_resume_accepts_a_checkpoint_with_the_old_grid_key(tmp_path):
    """Runs saved before the rename store overrides {"grid": P}: the same run resumes."""
    from policy.train import check_resumable

    cfg = TrainConfig(policy="bind", overrides={"pixel_grid": 8})
    saved = {**cfg.to_dict(), "overrides": {"grid": 8}}
    check_resumable(saved, cfg, tmp_path / "last.pt")  # no error


def test_cli_height_range_words():
    cfg = config_from_words(["z_range=0,0.45", "cam_margin=0.05", "query_cond=tcp_global"])
    assert cfg.overrides == {"z_range": (0.0, 0.45), "cam_margin": 0.05, "query_cond": "tcp_global"}
    assert config_from_words([]).overrides == {}  # the default: the data's range


def test_chunk_stride_trains_on_strided_chunks_and_old_checkpoints_load_with_1(tmp_path, dataset, monkeypatch):
    """`chunk_stride=2` reaches the sampler; a checkpoint written before the field loads, and resumes, with 1."""
    from policy.data import EpisodeBuffer

    assert config_from_words(["chunk_stride=2"]).overrides == {"chunk_stride": 2}
    strides, sample = [], EpisodeBuffer.sample

    def spy(self, batch_size, chunk, generator, stride=1):
        strides.append(stride)
        return sample(self, batch_size, chunk, generator, stride)

    monkeypatch.setattr(EpisodeBuffer, "sample", spy)
    over = {**TINY["act"], "chunk_stride": 2}
    run = train(tiny_cfg(tmp_path / "run", "act", source=str(dataset), steps=2, batch_size=4, overrides=over))
    assert strides and set(strides) == {2}
    assert load_policy(run)[0].config.chunk_stride == 2
    old = train(tiny_cfg(tmp_path / "old", "act", source=str(dataset), steps=2, batch_size=4))
    ck = load_checkpoint(old)
    del ck["policy_config"]["chunk_stride"]  # as written before the field existed
    torch.save(ck, old / LAST)
    assert load_policy(old)[0].config.chunk_stride == 1
    strides.clear()
    train(tiny_cfg(tmp_path / "old", "act", source=str(dataset), steps=3, batch_size=4, resume=True))
    assert load_checkpoint(old)["step"] == 3 and set(strides) == {1}


def test_cli_process_exit_status():
    """A real `python -m policy.train` process: exit status 2 and one error line."""
    r = subprocess.run([sys.executable, "-m", "policy.train", "steps=0"], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == "error: steps must be a positive integer, got '0'", r.stderr


def test_just_train_process_exit_status():
    """`python -m bindgen.cli train` (what `just train` runs)."""
    r = subprocess.run([sys.executable, "-m", "bindgen.cli", "train", "policy=act", "pixel_grid=8"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith("error: unknown ACTConfig field(s) ['pixel_grid']"), r.stderr


def test_curriculum_drives_stream_cameras_from_the_resumed_step():
    """A linear curriculum sets the stream's cameras at the run's (resumed) step, not at 0."""
    from policy.train import Dist, build_curriculum, build_source

    cfg = TrainConfig(policy="bind", steps=10, curriculum="linear", overrides=TINY["bind"], device="cpu", **STREAM)
    cur = build_curriculum(cfg, Dist(), None)
    src = build_source(cfg, Dist(), 4, None, cur, start=5)
    try:
        assert cur.cameras(5) != cur.cameras(0)
        assert src.gen_cfg.cameras == cur.cameras(5) and src.camera_schedule(2) == cur.cameras(7)
    finally:
        src.close()


@pytest.mark.slow
def test_adaptive_curriculum_re_evaluates_inside_the_training_loop_and_resumes(tmp_path, monkeypatch):
    """curriculum=adaptive through `train`: the closed-loop re-evaluation runs at its steps (the policy back in
    train mode after it), its record lands in metrics.jsonl and the checkpoint, and a resumed run keeps the
    history and goes on re-evaluating. (The weighting itself: test_data's test with a policy that solves some
    cells.)"""
    import policy.curriculum as curriculum_module

    seen_modes = []
    real_update = curriculum_module.AdaptiveCurriculum.update

    def update(self, policy, step):
        rec = real_update(self, policy, step)
        seen_modes.append(policy.training)  # restored by update itself; the loop then calls model.train()
        return rec

    def small(name, task, steps, **kw):  # 2 cells, 1 episode each, every 2 steps: 2 CPU episodes an update
        assert name == "adaptive" and kw["eval_kwargs"] == {"device": "cpu"}
        return curriculum_module.AdaptiveCurriculum(task, steps, rows=1, cols=2, every=2, episodes_per_cell=1,
                                                    eval_kwargs={**kw["eval_kwargs"], "res": RES})

    monkeypatch.setattr(curriculum_module, "make_curriculum", small)
    monkeypatch.setattr(curriculum_module.AdaptiveCurriculum, "update", update)
    run = tmp_path / "run"
    train(tiny_cfg(run, steps=3, curriculum="adaptive", ckpt_every=0, **STREAM))
    recs = [m["curriculum"] for m in metrics(run) if "curriculum" in m]
    assert [r["step"] for r in recs] == [2] and len(recs[0]["cell_progress"]) == 2
    assert math.isclose(sum(recs[0]["weights"]), 1.0, abs_tol=1e-3)
    state = load_checkpoint(run)["extra"]["curriculum"]
    assert state["name"] == "adaptive" and [h["step"] for h in state["history"]] == [2]

    train(tiny_cfg(run, steps=5, curriculum="adaptive", ckpt_every=0, resume=True, **STREAM))
    state = load_checkpoint(run)["extra"]["curriculum"]
    assert [h["step"] for h in state["history"]] == [2, 4]  # restored from the checkpoint, then one more
    assert [r["curriculum"]["step"] for r in metrics(run) if "curriculum" in r] == [2, 4]
    assert seen_modes == [True, True]


# ------------------------------------------------------------------------------------------------
# (d) DDP: 2 gloo processes under torchrun
# ------------------------------------------------------------------------------------------------


def test_ddp_two_ranks_gloo(tmp_path):
    """torchrun on 2 CPU processes (endless stream), through `policy.train`'s main: both ranks take every
    step, their episode ids are disjoint, their parameters end bit-identical, and no gloo thread is left
    once training has returned (a group that outlives `destroy_process_group` races the interpreter's exit:
    an occasional SIGABRT); the checkpoint then resumes on 1 process."""
    run = tmp_path / "ddp"
    entry = tmp_path / "train_entry.py"  # `python -m policy.train`, then a look at the threads still running
    entry.write_text("import glob, json, sys\n"
                     "from policy.train.cli import main\n"
                     "rc = main(sys.argv[1:])\n"
                     "names = [open(p).read().strip() for p in glob.glob('/proc/self/task/*/comm')]\n"
                     # one write of a whole line (the two ranks share one stderr pipe; print's two writes interleave)
                     "sys.stderr.write('THREADS_LEFT ' + json.dumps(sorted(n for n in names if 'gloo' in n)) + '\\n')\n"
                     "sys.stderr.flush()\n"
                     "raise SystemExit(rc)\n")
    words = ["policy=bind", "source=stream", "steps=4", "batch=4", "log_every=2", "ckpt_every=2", "device=cpu",
             "res=32", "nworld=4", "ik_workers=0", "refresh=2", "chunk=4", "pixel_grid=8", "heights=8",
             "progress=false", f"out={run}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                        str(entry), *words], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    if Path("/proc/self/task").is_dir():  # Linux: each rank names the gloo threads it still runs
        left = [json.loads(x) for x in re.findall(r"THREADS_LEFT (\[[^\]]*\])", r.stderr)]
        assert left == [[], []], left
    final = json.loads(r.stdout.strip().splitlines()[-1])
    assert final["world_size"] == 2 and final["steps"] == 4
    r0, r1 = final["ranks"]
    assert (r0["rank"], r1["rank"]) == (0, 1) and r0["steps"] == r1["steps"] == 4
    assert r0["params"] == r1["params"]
    lo0, hi0 = r0["episode_id_range"]
    lo1, hi1 = r1["episode_id_range"]
    assert r0["episodes_held"] > 0 and r1["episodes_held"] > 0 and (hi0 < lo1 or hi1 < lo0)
    assert r0["source"]["simulated"] > r0["source"]["nworld"]  # refreshed mid-run
    m = metrics(run)
    assert [x["step"] for x in m] == [2, 4]
    assert m[-1]["samples_per_s"] > 0  # global: 2 ranks x batch 4 per step
    ck = load_checkpoint(run)
    assert ck["extra"]["world_size"] == 2 and len(ck["extra"]["sampler_states"]) == 2
    assert not any(k.startswith("module.") for k in ck["model"])  # the unwrapped policy's state
    # Resume on a single process.
    cfg = config_from_words([w for w in words if not w.startswith("steps=")] + ["steps=6", "resume=true"])
    train(cfg)
    assert load_checkpoint(run)["step"] == 6 and [x["step"] for x in metrics(run)] == [2, 4, 6]


# ------------------------------------------------------------------------------------------------
# (e) dataset written by `bindgen.cli generate`
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["act", "motion_tracks", "diffusion"])
def test_train_from_generated_dataset(tmp_path, dataset, name, capsys):
    words = [f"policy={name}", f"source={dataset}", "steps=4", "batch=4", "log_every=2", "device=cpu",
             "episodes=1", "chunk=4", "progress=false", f"out={tmp_path / 'run'}"]
    # the tiny backbone is not a CLI option: go through TrainConfig for it, and check the CLI parse agrees
    cfg = config_from_words(words)
    assert (cfg.source, cfg.episodes, cfg.overrides) == (str(dataset), 1, {"chunk": 4})
    run = train(tiny_cfg(tmp_path / "run", name, source=str(dataset), steps=4, batch_size=4, episodes=1))
    pol, meta = load_policy(run)
    assert meta["source"]["episodes"] == 1 and meta["source"]["views"] == ["scene", "wrist"]
    assert meta["data"]["scene"] == "cube" and meta["data"]["res"] == [32, 32]
    assert tuple(pol.config.image_size) == RES and pol.config.gripper_values == (0.0, 0.08)
    cfgjson = json.loads((run / "config.json").read_text())
    assert cfgjson["policy"] == name and cfgjson["train"]["episodes"] == 1
    assert [m["step"] for m in metrics(run)] == [2, 4]
    # the CLI end to end (prints the run directory, then the final metrics as JSON)
    assert cli.main(["train", *words[:-1], f"out={tmp_path / 'cli'}"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-2] == f"run directory: {tmp_path / 'cli'}"
    final = json.loads(out[-1])
    assert final["final"]["step"] == 4 and math.isfinite(final["final"]["loss"])


# ------------------------------------------------------------------------------------------------
# (f) BIND's height range from the training data
# ------------------------------------------------------------------------------------------------


def test_data_height_range_covers_every_demo_frame():
    """An EpisodeBuffer built by hand: the range holds the TCP z of every valid frame (state and action), padded by
    5 % of the span, and ignores the frames past each episode's length."""
    from policy.config import Z_PAD, height_range
    from policy.data import EpisodeBuffer

    g = torch.Generator().manual_seed(0)
    lengths = [6, 4, 5]
    buf = EpisodeBuffer.empty(3, 2, 6, (8, 8), "cpu")
    buf.state[..., 2], buf.action[..., 2] = 5.0, -5.0  # past every length: must not count
    for e, L in enumerate(lengths):
        buf.state[e, :L, 2] = 0.03 + 0.2 * torch.rand(L, generator=g)
        buf.action[e, :L, 2] = 0.015 + 0.25 * torch.rand(L, generator=g)
        buf.length[e] = L
    lo, hi = height_range(buf.stats())
    zs = torch.cat([torch.cat([buf.state[e, :L, 2], buf.action[e, :L, 2]]) for e, L in enumerate(lengths)]).double()
    zmin, zmax = zs.min().item(), zs.max().item()
    assert lo < zmin and zmax < hi
    assert lo == pytest.approx(zmin - Z_PAD * (zmax - zmin), abs=1.01e-4)  # rounded outwards to 0.1 mm
    assert hi == pytest.approx(zmax + Z_PAD * (zmax - zmin), abs=1.01e-4)
    # the action's own extremes count too (the classification targets), not only the state's
    buf.action[0, 0, 2] = 0.4
    assert height_range(buf.stats())[1] > 0.4


def test_bind_height_range_from_the_dataset_in_the_checkpoint(tmp_path, dataset):
    """Default BIND config on a generated dataset: the trainer resolves z_range from every frame of the episodes
    it trains on before the policy is built; the checkpoint and config.json hold the numbers, resume keeps them,
    an explicit z_range (and the old fixed one) is kept as given."""
    from policy.config import height_range

    run = train(tiny_cfg(tmp_path / "run", source=str(dataset), steps=2, batch_size=4, ckpt_every=2))
    src = make_source(str(dataset), batch_size=1, chunk=4, seed=0)
    lo, hi = height_range(src.stats())
    pol, meta = load_policy(run)
    assert pol.config.z_range == (lo, hi) and tuple(meta["policy_config"]["z_range"]) == (lo, hi)
    assert pol.config.cam_margin == 0.01
    info = json.loads((run / "config.json").read_text())["height_range"]
    assert info["z_range"] == [lo, hi] and info["from"].startswith("data: TCP z of state and action")
    buf = src.buffer
    for e in range(buf.capacity):
        L = int(buf.length[e])
        z = torch.cat([buf.state[e, :L, 2], buf.action[e, :L, 2]])
        assert lo < z.min() and z.max() < hi, (e, z.min(), z.max(), lo, hi)
    assert 0.0 < lo < 0.03 and 0.2 < hi < 0.3  # the cube task: grasp near the table, home at 0.25 m
    # resume: the same range, and the config check passes
    again = train(tiny_cfg(tmp_path / "run", source=str(dataset), steps=4, batch_size=4, resume=True))
    assert load_policy(again)[0].config.z_range == (lo, hi)
    # explicit: kept as given (the ablation's old fixed volume)
    fixed = train(tiny_cfg(tmp_path / "fixed", source=str(dataset), steps=1, batch_size=4,
                           overrides={**TINY["bind"], "z_range": (0.0, 0.45), "cam_margin": 0.05}))
    pf, _ = load_policy(fixed)
    assert pf.config.z_range == (0.0, 0.45) and pf.config.cam_margin == 0.05
    assert json.loads((fixed / "config.json").read_text())["height_range"]["from"] == "z_range= (given)"


def test_height_range_sources_in_order_checkpoint_scene_data():
    """resolve_height_range: a resumed run keeps its checkpoint's range; an endless stream of a scene with
    SceneTask.z_range takes the scene's; a pool (or a scene without one) its demos'; an explicit range is kept."""
    import types

    from policy.config import BindConfig, height_range
    from policy.train import resolve_height_range
    from scenes import get_scene

    task = get_scene("cube")
    assert task.z_range == (0.005, 0.265) and get_scene("cube_relative").z_range == task.z_range
    z = {"min": [0.0, 0.0, 0.05] + [0.0] * 7, "max": [0.0, 0.0, 0.15] + [0.0] * 7}
    stats = {k: {f: torch.tensor(v).numpy() for f, v in z.items()} for k in ("state", "action")}
    data = height_range(stats)
    assert data == pytest.approx((0.045, 0.155), abs=1.01e-4)
    src = types.SimpleNamespace(task=task)
    endless = TrainConfig(policy="bind", source="stream", device="cpu")
    pool = TrainConfig(policy="bind", source="stream", pool=5, device="cpu")
    cfg = BindConfig()
    got, info = resolve_height_range(endless, cfg, src, stats, None)
    assert got.z_range == (0.005, 0.265) and info == {"z_range": [0.005, 0.265],
                                                      "from": "scene 'cube' (SceneTask.z_range)"}
    got, info = resolve_height_range(pool, cfg, src, stats, None)
    assert got.z_range == data and "its pool of demos" in info["from"]
    bare = types.SimpleNamespace(task=dataclasses.replace(task, z_range=None))
    got, info = resolve_height_range(endless, cfg, bare, stats, None)
    assert got.z_range == data and "its first simulated batch" in info["from"]
    ckpt = {"policy_config": {"z_range": [0.01, 0.3]}}
    got, info = resolve_height_range(endless, cfg, src, stats, ckpt)
    assert got.z_range == (0.01, 0.3) and info["from"] == "the checkpoint resumed from"
    given = TrainConfig(policy="bind", source="stream", device="cpu", overrides={"z_range": (0.0, 0.45)})
    got, info = resolve_height_range(given, BindConfig(z_range=(0.0, 0.45)), src, stats, ckpt)
    assert got.z_range == (0.0, 0.45) and info["from"] == "z_range= (given)"


def test_scene_height_ranges_hold_their_experts_tcp():
    """Every scene's SceneTask.z_range (what an endless stream's volume spans) holds the expert's commanded TCP z
    of 300 episodes (both object splits), with room for the measured TCP (a few mm off the command)."""
    from bindgen.expert import plan_action
    from bindgen.randomize import sample_episodes
    from scenes import available_scenes, get_scene

    checked = 0
    for name in available_scenes():
        task = get_scene(name)
        if task.z_range is None:
            continue
        lo, hi = task.z_range
        for split in ("left", "right"):
            a = plan_action(task.expert(task, sample_episodes(task, 0, range(150), split=split)), task.record_every,
                            task.n_frames)
            z = a[..., 2]
            assert lo + 0.002 < z.min() and z.max() < hi - 0.002, (name, split, z.min(), z.max(), task.z_range)
        checked += 1
    assert checked >= 2


def test_budget_arrives_spread_over_training_and_before_its_end():
    """A demo budget reaches the trainer in batches spread over training, so a curriculum's schedule
    shapes every demo (one batch of 1024 worlds would spend a budget of 200 at step 0)."""
    from policy.train import BUDGET_SPREAD, budget_nworld

    for budget, steps, refresh in [(200, 4000, 50), (95, 4000, 50), (127, 4000, 50), (10, 100, 5), (3, 4000, 50),
                                   (5000, 100, 50), (1, 1, 1), (999, 3000, 7)]:
        n = budget_nworld(budget, steps, refresh)
        batches = -(-budget // n)
        assert n >= 1
        assert batches * refresh <= max(steps, refresh), (budget, steps, refresh, n)  # spent before the end
        if budget >= 2 * (steps // refresh):  # enough demos to spread: the last batch comes late
            assert batches * refresh >= 0.5 * BUDGET_SPREAD * steps, (budget, steps, refresh, n)
    assert budget_nworld(200, 4000, 50) == 3  # 67 batches: the last at step 3350 of 4000


def test_compile_wraps_the_step_model_and_leaves_the_checkpoint_as_eager(tmp_path, dataset, monkeypatch):
    """compile=MODE runs the steps through torch.compile (here dynamo with the eager backend: the tracing is
    real, the CPU build skips inductor's C++ compile); the checkpoint holds the plain policy's weights."""
    seen, real = [], torch.compile

    def spy(model, **kw):
        seen.append((model, kw))
        return real(model, backend="eager")

    monkeypatch.setattr(torch, "compile", spy)
    run = train(tiny_cfg(tmp_path / "c", "act", steps=2, source=str(dataset), compile="reduce-overhead"))
    assert len(seen) == 1 and isinstance(seen[0][0], torch.nn.Module) and seen[0][1] == {"mode": "reduce-overhead"}
    ckpt = load_checkpoint(run / LAST)
    assert ckpt["step"] == 2 and not any(k.startswith("_orig_mod") for k in ckpt["model"])
    assert ckpt["train_config"]["compile"] == "reduce-overhead"
    assert len(metrics(run)) == 1 and math.isfinite(metrics(run)[0]["loss"])
    assert config_from_words(["policy=act", "compile=default"]).compile == "default"
    assert config_from_words(["policy=act"]).compile == "auto"
    assert resolve_compile("auto", "cpu") == "off" and resolve_compile("default", "cpu") == "default"
    assert resolve_compile("auto", "cuda", distributed=True) == "off"
    assert json.loads((run / "summary.json").read_text())["compile"] == "reduce-overhead"
    with pytest.raises(ConfigError, match="compile 'true'; valid choices: auto, default, max-autotune, off, reduce-"):
        config_from_words(["policy=act", "compile=true"])
    with pytest.raises(ConfigError, match="compile"):
        TrainConfig(policy="act", compile="fast")


def test_augment_trains_and_a_checkpoint_from_before_it_resumes(tmp_path, dataset):
    """augment (default shift,color) trains (finite loss); resuming under augment=off is refused naming the field;
    a checkpoint whose train config predates the augment fields trained without it: resuming it under today's
    default is refused, under augment=off it goes on."""
    assert TrainConfig(policy="bind").augment == "shift,color"
    run = train(tiny_cfg(tmp_path / "a", "bind", steps=2, source=str(dataset)))
    assert all(math.isfinite(m["loss"]) for m in metrics(run))
    with pytest.raises(ConfigError, match="augment: checkpoint 'shift,color' vs now 'off'"):
        train(tiny_cfg(tmp_path / "a", "bind", steps=3, source=str(dataset), resume=True, augment="off"))
    old = train(tiny_cfg(tmp_path / "old", "act", steps=2, source=str(dataset), augment="off"))
    ckpt = torch.load(old / LAST, weights_only=False)
    for key in ("augment", "aug_shift_px", "aug_color"):
        del ckpt["train_config"][key]
    torch.save(ckpt, old / LAST)
    assert load_checkpoint(old / LAST)["step"] == 2
    with pytest.raises(ConfigError, match="augment: checkpoint 'off' vs now 'shift,color'"):
        train(tiny_cfg(tmp_path / "old", "act", steps=3, source=str(dataset), resume=True))
    resumed = train(tiny_cfg(tmp_path / "old", "act", steps=3, source=str(dataset), resume=True, augment="off"))
    assert load_checkpoint(resumed / LAST)["step"] == 3


def test_compile_model_turns_inductor_mix_order_reduction_off_unless_the_environment_names_it(monkeypatch):
    """The trainer's compile (`compile_model`) disables inductor's mix-order reduction (a GPU fusion with known silent
    gradient bugs in this torch), and leaves it to TORCHINDUCTOR_MIX_ORDER_REDUCTION when that is set."""
    import torch._inductor.config as inductor_config

    from policy.train.config import MIX_ORDER_ENV, compile_model

    monkeypatch.setattr(inductor_config.triton, "mix_order_reduction", True)
    monkeypatch.delenv(MIX_ORDER_ENV, raising=False)
    lin = torch.nn.Linear(2, 2)
    compiled = compile_model(lin, "default")
    assert inductor_config.triton.mix_order_reduction is False
    assert isinstance(compiled, torch.nn.Module) and compiled._orig_mod is lin
    monkeypatch.setattr(inductor_config.triton, "mix_order_reduction", True)
    monkeypatch.setenv(MIX_ORDER_ENV, "1")
    compile_model(lin, "reduce-overhead")
    assert inductor_config.triton.mix_order_reduction is True
