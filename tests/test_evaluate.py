"""Closed-loop evaluation: scripted references through the executor, grid mapping and heatmap, outputs, rerun
log and a tiny untrained BIND end to end (CPU, 32 x 32 images, a few episodes; every bad option:
tests/test_evaluate_options.py)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bindgen.errors import ConfigError, ShapeError, UnknownChoiceError
from bindgen.expert import home_tcp
from bindgen.ik import MinkIK
from bindgen.mjsim import plan_to_ctrl
from bindgen.randomize import GRID_SIZE, VIEWGRID, grid_viewpoints, sample_cameras
from bindgen.rotation import quat_mul, quat_to_mat, rotation_angle, yaw_quat
from bindgen.types import STAGES
from policy import make_policy
from policy.evaluate import (
    EvalConfig,
    Evaluator,
    ExpertPolicy,
    FrozenPolicy,
    TemporalEnsemble,
    chunk_to_ticks,
    evaluate,
    grid_axes,
    grid_progress,
    slerp,
    write_heatmap,
    write_summary,
)
from policy.processing import compute_stats
from scenes import get_scene

TASK = get_scene("cube")
RES = (32, 32)
N = 6

# The expert replayed through the executor with n_action_steps = chunk - 1 (every tick interpolated
# between consecutive frame targets) follows its open-loop rollout; the remaining difference is the
# linear interpolation of the min-jerk profile between 10 Hz frames (measured: 1.7 mm TCP, 1.0 mm cube).
REPLAY_TCP_TOL = 4e-3  # [m]
REPLAY_OBJECT_TOL = 3e-3  # [m]
# The frozen policy commands the home pose: the arm's PD actuators hold it to within this [m].
HOME_HOLD_TOL = 5e-3


@pytest.fixture(scope="module")
def ev():
    with Evaluator(EvalConfig(n=N, device="cpu", res=RES)) as e:
        yield e


@pytest.fixture(scope="module")
def expert_result(ev):
    return ev.run(ExpertPolicy(TASK, ev.episodes()), keep_rollout=True)


# --------------------------------------------------------------------------------------------
# Scripted references through the full closed-loop executor
# --------------------------------------------------------------------------------------------


def test_expert_policy_scores_about_100(expert_result):
    s = expert_result.summary
    assert s["n"] == N and len(expert_result.outcome.progress) == N
    assert s["mean_progress"] >= 95.0, expert_result.outcome.progress
    assert s["success_rate"] >= 0.9, expert_result.outcome.success
    assert s["diverged"] == 0 and s["overflow"] == 0 and s["ik_unreachable"] == 0
    np.testing.assert_array_equal(expert_result.params.index, np.arange(N))
    assert expert_result.params.seed == 10_000


# The timed protocol's TCP path of episodes 0-2 at frames 20, 40, 60 and 79 (the expert, chunk 8, extrapolated),
# recorded before the servo protocol and chunk_stride were added: the timed executor is unchanged by them (the
# branch reproduced these bit for bit; the tolerance leaves room for another CPU's floating point only).
TIMED_TCP = np.array([
    [[0.487169, 0.154411, 0.020144], [0.316241, 0.029168, 0.123577], [0.279562, 0.000173, 0.120244],
     [0.280276, 0.000170, 0.127769]],
    [[0.536222, -0.133142, 0.046475], [0.531874, -0.131181, 0.123997], [0.280607, 0.000170, 0.035400],
     [0.280264, 0.000231, 0.137572]],
    [[0.506332, -0.060876, 0.025734], [0.447359, -0.045498, 0.119869], [0.279924, -0.000213, 0.032803],
     [0.280271, -0.000265, 0.131746]]])


def test_timed_protocol_is_unchanged(expert_result):
    r = expert_result
    np.testing.assert_allclose(r.rollout.tcp_pos[:3, [20, 40, 60, 79]], TIMED_TCP, atol=2e-5)
    assert r.summary["protocol"] == "timed" and r.summary["chunk_stride"] == 1 and r.end_frame is None
    assert r.summary["n_action_steps"] == 8 and r.summary["last_action"] == "extrapolate"


def test_timed_protocol_executes_a_strided_chunk_at_its_frames(ev):
    """chunk_stride = 2: action k of the chunk predicted at frame f is frame f + 2k; the executor spreads each
    action over 2 frames' ticks (linearly), so 4 actions executed whole (n_action_steps=8) cover the same 8 frames
    as the unstrided chunk of 8 (a new chunk every 8 frames), and the expert sampled every other frame still
    succeeds."""
    pol = ExpertPolicy(TASK, ev.episodes(), chunk=4, stride=2)
    rec = Recorder(pol)
    targets = []
    ev.cfg, cfg = dataclasses.replace(ev.cfg, n_action_steps=8), ev.cfg

    class Spy:
        settings = ev.ik.settings

        def solve(self, plan, q0):
            targets.append(plan.pos.copy())
            return inner.solve(plan, q0)

    inner, ev.ik = ev.ik, Spy()
    try:
        r = ev.run(rec)
    finally:
        ev.ik, ev.cfg = inner, cfg
    frames = [int(c["frame"][0]) for c in rec.calls]
    assert frames == list(range(0, TASK.n_frames - 1, 8))
    assert r.summary["chunk_stride"] == 2 and r.summary["n_action_steps"] == 8
    assert r.summary["mean_progress"] >= 95.0
    R = TASK.record_every
    for f, tp in zip(frames, targets, strict=True):
        assert tp.shape == (N, 8 * R, 3)
        for k in range(4):  # tick 2k R of the chunk is frame f + 2k: the plan's action there
            np.testing.assert_allclose(tp[:, 2 * k * R], pol.actions[:, min(f + 2 * k, TASK.n_frames - 1), :3],
                                       atol=1e-6)
        mid = 0.5 * (pol.actions[:, f + 2, :3] + pol.actions[:, min(f + 4, TASK.n_frames - 1), :3])
        np.testing.assert_allclose(tp[:, 3 * R], mid, atol=1e-6)  # frame f + 3: halfway between f + 2 and f + 4
    ev.cfg, old = dataclasses.replace(ev.cfg, n_action_steps=13), ev.cfg
    try:
        with pytest.raises(ConfigError, match=r"exceeds the policy's chunk of 4 actions 3 frames apart \(12 frames"):
            ev.run(ExpertPolicy(TASK, ev.episodes(), chunk=4, stride=3), ev.episodes().take([0]))
        ev.cfg = dataclasses.replace(old, temporal_ensemble=0.01)
        with pytest.raises(ConfigError, match="temporal_ensemble averages chunks frame by frame"):
            ev.run(ExpertPolicy(TASK, ev.episodes(), chunk=4, stride=2), ev.episodes().take([0]))
    finally:
        ev.cfg = old


def test_timed_default_replans_every_chunk_frames_whatever_the_stride(ev):
    """n_action_steps=None re-plans every `chunk` frames: a stride-2 chunk of 4 actions (8 frames) runs its first 4
    frames (its first 2 actions), and the expert still succeeds."""
    rec = Recorder(ExpertPolicy(TASK, ev.episodes(), chunk=4, stride=2))
    assert ev.cfg.n_action_steps is None
    r = ev.run(rec)
    assert [int(c["frame"][0]) for c in rec.calls] == list(range(0, TASK.n_frames - 1, 4))
    assert r.summary["chunk_stride"] == 2 and r.summary["n_action_steps"] == 4
    assert r.summary["mean_progress"] >= 95.0


def test_stage_times_follow_the_expert(expert_result, tmp_path):
    """Each stage is first reached no earlier than the one before it, and the expert's cube reaches the plate
    during its lowering (4.8-6.1 s at speeds 0.9-1.15); times are in the summary and per episode."""
    first = expert_result.outcome.first_frame
    assert set(first) == set(STAGES)
    for a, b in zip(STAGES[:-1], STAGES[1:], strict=True):
        assert np.all(first[b][first[b] >= 0] >= first[a][first[b] >= 0]), (a, b)
    for s in STAGES:
        np.testing.assert_array_equal(first[s] >= 0, expert_result.outcome.stages[s])
    frame_s = TASK.control_dt * TASK.record_every
    placed_s = first["placed"] * frame_s
    assert np.all((placed_s >= 4.0) & (placed_s <= 7.0)), placed_s
    write_summary(expert_result, tmp_path)
    rows = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert [r["stage_s"]["placed"] for r in rows] == pytest.approx(placed_s.tolist())
    assert expert_result.summary["stage_median_s"]["placed"] == pytest.approx(np.median(placed_s))


def test_expert_replay_matches_open_loop_rollout(ev):
    """Reference: the generator's open-loop path (plan -> IK over all ticks -> ctrl table) in the same simulator."""
    params = ev.episodes()
    plan = TASK.expert(TASK, params)
    ik = MinkIK(TASK).solve(plan, np.tile(TASK.home_qpos, (N, 1)))
    ev.sim.load(params, plan_to_ctrl(TASK, plan, ik, ev.sim.mjm))
    ev.sim.simulate()
    ref = ev.sim.rollout(plan, with_images=False)

    chunk = 8
    ev_cfg = ev.cfg
    ev.cfg = dataclasses.replace(ev_cfg, n_action_steps=chunk - 1)
    try:
        r = ev.run(ExpertPolicy(TASK, params, chunk=chunk), keep_rollout=True)
    finally:
        ev.cfg = ev_cfg
    tcp = np.linalg.norm(r.rollout.tcp_pos - ref.tcp_pos, axis=-1).max()
    obj = np.linalg.norm(r.rollout.object_pos - ref.object_pos, axis=-1).max()
    assert tcp < REPLAY_TCP_TOL, f"closed-loop expert TCP deviates {tcp * 1e3:.2f} mm from the open loop"
    assert obj < REPLAY_OBJECT_TOL, f"cube deviates {obj * 1e3:.2f} mm from the open loop"
    assert r.summary["n_action_steps"] == chunk - 1
    np.testing.assert_array_equal(r.outcome.progress, TASK.evaluate(TASK, ref).progress)


# [m] The ensemble of identical predictions is the prediction up to float64 rounding of the weighted mean,
# which can move a float32 target of the simulator by one ulp (6e-8 m at 0.5 m; measured 6e-8).
ENSEMBLE_TOL = 1e-6


def test_temporal_ensemble_matches_a_brute_force_average():
    """Each frame's target is the exp(-m i)-weighted mean (i = 0: oldest) of what every chunk covering it
    predicted, quaternions sign-aligned; chunks that no longer cover any frame are dropped."""
    rng = np.random.default_rng()
    B, T, m, F = 3, 4, 0.3, 9
    ens = TemporalEnsemble(m, T)
    chunks = {}
    for g in range(F):
        pos, grip = rng.normal(size=(B, T, 3)), rng.uniform(0, 1, (B, T))
        quat = quat_mul(yaw_quat(rng.uniform(-0.3, 0.3, (B, T))), np.array([0.0, 1.0, 0.0, 0.0]))
        quat = quat * rng.choice([-1.0, 1.0], (B, T, 1))  # q and -q are the same rotation
        chunks[g] = (pos, quat, grip)
        ens.add(g, pos, quat, grip)
        for t in (g, g + 1):
            gs = [h for h in range(g + 1) if h <= t < h + T]
            w = np.exp(-m * np.arange(len(gs)))
            w /= w.sum()
            p_ref = sum(wi * chunks[h][0][:, t - h] for wi, h in zip(w, gs, strict=True))
            g_ref = sum(wi * chunks[h][2][:, t - h] for wi, h in zip(w, gs, strict=True))
            ref = chunks[gs[-1]][1][:, t - gs[-1]]
            q_ref = sum(wi * chunks[h][1][:, t - h] * np.sign(np.sum(chunks[h][1][:, t - h] * ref, -1))[:, None]
                        for wi, h in zip(w, gs, strict=True))
            q_ref /= np.linalg.norm(q_ref, axis=-1, keepdims=True)
            p, q, gr = ens.target(t)
            np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-12)
            np.testing.assert_allclose(gr, g_ref, rtol=0, atol=1e-12)
            np.testing.assert_allclose(q, q_ref, rtol=0, atol=1e-12)
        assert set(ens.chunks) == set(range(max(0, g - T + 1), g + 1))
    with pytest.raises(ConfigError, match="no recorded chunk covers frame 20"):
        ens.target(20)


def test_temporal_ensemble_of_the_expert_is_the_expert(ev):
    """The expert's chunks all agree on every frame's target, so ensembling them (any m) executes exactly what
    predicting every frame without ensembling does."""
    ev_cfg = ev.cfg
    try:
        ev.cfg = dataclasses.replace(ev_cfg, n_action_steps=1)
        plain = ev.run(ExpertPolicy(TASK, ev.episodes()), keep_rollout=True)
        ev.cfg = dataclasses.replace(ev_cfg, temporal_ensemble=0.5)
        ens = ev.run(ExpertPolicy(TASK, ev.episodes()), keep_rollout=True)
    finally:
        ev.cfg = ev_cfg
    assert ens.summary["temporal_ensemble"] == 0.5 and ens.summary["n_action_steps"] == 1
    assert np.abs(ens.rollout.tcp_pos - plain.rollout.tcp_pos).max() < ENSEMBLE_TOL
    assert ens.summary["mean_progress"] >= 95.0


def test_frozen_policy_scores_exactly_zero(ev):
    r = ev.run(FrozenPolicy(TASK), keep_rollout=True)
    np.testing.assert_array_equal(r.outcome.progress, np.zeros(N))
    assert not r.outcome.success.any()
    for s in STAGES:
        assert not r.outcome.stages[s].any(), s
    assert r.summary["mean_progress"] == 0.0 and r.summary["success_rate"] == 0.0
    home, _ = home_tcp(TASK)
    dev = np.linalg.norm(r.rollout.tcp_pos - home, axis=-1).max()
    assert dev < HOME_HOLD_TOL, f"the frozen arm drifted {dev * 1e3:.1f} mm from home"
    # The cube was never moved.
    np.testing.assert_allclose(r.rollout.object_pos, r.rollout.object_pos[:, :1].repeat(TASK.n_frames, 1),
                               atol=1e-3)


class JumpingPolicy(FrozenPolicy):
    """Holds the home pose, but every chunk it is asked for points `offset` [m] away from it, alternately."""

    def __init__(self, task, offset):
        super().__init__(task)
        self.home, self.offset, self.calls = self.action.copy(), np.asarray(offset, np.float32), 0

    def predict_action_chunk(self, obs):
        self.action = self.home.copy()
        self.action[:3] += self.offset * (self.calls % 2)
        self.calls += 1
        return super().predict_action_chunk(obs)


def test_ik_unreachable_means_off_target_at_the_end_of_a_chunk(ev):
    """A 10 cm jump at every chunk boundary exceeds the IK's per-tick tolerance on its first tick (11 mm) but is
    reached within the chunk: not unreachable. A point 1.5 m away is never reached: unreachable."""
    near = ev.run(JumpingPolicy(TASK, (0.0, 0.10, 0.0)))
    assert near.summary["ik_unreachable"] == 0 and not near.ik_unreachable.any()
    assert (near.ik_shortfall[:, 0] == -1).all() and all(e["ik_short"] is None for e in near.episodes())
    far = ev.run(JumpingPolicy(TASK, (1.5, 0.0, 0.0)))
    assert far.ik_unreachable.all() and far.summary["ik_unreachable"] == N
    # Each episode's first shortfall: the first chunk at home is reached, the second (frame n_act) points 1.5 m
    # out along x, far past the arm's reach, and is short in position by more than the tolerance's hundredfold.
    home = home_tcp(TASK)[0]
    n_act = far.summary["n_action_steps"]
    rows = far.ik_shortfall
    assert (rows[:, 0] == n_act).all(), rows[:, 0]
    np.testing.assert_allclose(rows[:, 1:4], np.tile(home + [1.5, 0.0, 0.0], (N, 1)), atol=1e-5)
    assert (rows[:, 4] > 0.3).all(), rows[:, 4]
    assert far.summary["ik_short_cause"]["position"] + far.summary["ik_short_cause"]["both"] == N
    rec = far.episodes()[0]["ik_short"]
    assert rec["s"] == pytest.approx(n_act * TASK.frame_dt) and rec["pos_err_mm"] > 300, rec


class Recorder:
    """Wraps a policy and keeps a copy of every observation it is given."""

    def __init__(self, inner):
        self.inner, self.config, self.name = inner, inner.config, "recorder"
        self.calls, self.resets = [], 0

    def reset(self):
        self.resets += 1

    def predict_action_chunk(self, obs):
        self.calls.append({k: v.clone() for k, v in obs.items()})
        return self.inner.predict_action_chunk(obs)


class Late:
    """The expert, `delay` frames late: at frame f it acts as the expert does at frame f - delay."""

    def __init__(self, inner, delay: int):
        self.inner, self.config, self.name, self.delay = inner, inner.config, "late", delay

    def predict_action_chunk(self, obs):
        return self.inner.predict_action_chunk({**obs, "frame": (obs["frame"] - self.delay).clamp_min(0)})


@pytest.mark.slow
def test_longer_episodes_let_a_slow_policy_finish(ev):
    """The expert 3 s late releases the cube 8.1-9.6 s in: past the scene's 8 s, so it never places it; with
    episode_s=11 the same policy finishes (the expert's plan holds still after its last phase)."""
    late = Late(ExpertPolicy(TASK, ev.episodes()), delay=30)
    short = ev.run(late, keep_rollout=True)
    assert short.summary["episode_s"] == 8.0 and short.rollout.tcp_pos.shape[1] == TASK.n_frames
    assert short.summary["success_rate"] == 0.0 and not short.outcome.stages["placed"].any()
    with Evaluator(EvalConfig(n=N, device="cpu", res=RES, episode_s=11.0)) as e11:
        long = e11.run(late, keep_rollout=True)
    assert long.summary["episode_s"] == 11.0 and long.rollout.tcp_pos.shape[1] == 110
    assert long.summary["mean_progress"] >= 95.0 and long.summary["success_rate"] >= 0.9, long.outcome.progress


def test_batches_give_the_same_episodes(ev, expert_result):
    """6 episodes in batches of 4 + 2 (the last one padded) = the same episodes in one batch of 6."""
    rec = Recorder(ExpertPolicy(TASK, ev.episodes()))
    with Evaluator(EvalConfig(n=N, nworld=4, device="cpu", res=RES)) as ev4:
        r = ev4.run(rec, keep_rollout=True)
    assert rec.resets == 2 and [len(c["state"]) for c in rec.calls[:1]] == [4] and len(rec.calls[-1]["state"]) == 2
    np.testing.assert_array_equal(r.params.index, expert_result.params.index)
    np.testing.assert_array_equal(r.outcome.progress, expert_result.outcome.progress)
    for name in ("tcp_pos", "object_pos", "qpos", "contacts"):
        np.testing.assert_array_equal(getattr(r.rollout, name), getattr(expert_result.rollout, name), err_msg=name)


def _check_observations(ev: Evaluator, n: int) -> None:
    """The policy sees frame f's rendered images, cameras and measured state, every n_action_steps frames."""
    params = ev.episodes()
    rec = Recorder(ExpertPolicy(TASK, params, chunk=5))
    r = ev.run(rec, params, keep_rollout=True)
    assert r.summary["mean_progress"] >= 95.0
    frames = [int(c["frame"][0]) for c in rec.calls]
    assert frames == list(range(0, TASK.n_frames - 1, 5)) and rec.resets == 1
    views = ev.sim.torch_views()
    K = r.rollout.intrinsics
    W, H = ev.res
    for c in rec.calls:
        f = int(c["frame"][0])
        c = {k: v.cpu() for k, v in c.items()}
        assert c["images"].shape == (n, 2, H, W, 3) and c["images"].dtype == torch.uint8
        # The buffer slot of frame f is only written by frame f's render: the policy saw it rendered.
        torch.testing.assert_close(c["images"], views["images"][:, :n, f].transpose(0, 1).cpu(), rtol=0, atol=0)
        assert c["images"].float().std() > 5.0  # a rendered scene, not an empty buffer
        np.testing.assert_allclose(c["state"][:, :3].numpy(), r.rollout.tcp_pos[:, f], atol=1e-6)
        np.testing.assert_allclose(c["state"][:, 9].numpy(), r.rollout.gripper[:, f], atol=1e-6)
        R = quat_to_mat(r.rollout.tcp_quat[:, f])
        np.testing.assert_allclose(c["state"][:, 3:9].numpy(), np.concatenate([R[..., 0], R[..., 1]], -1),
                                   atol=1e-5)
        np.testing.assert_allclose(c["extrinsics"].numpy(), r.rollout.extrinsics[:, f], atol=1e-6)
        np.testing.assert_allclose(c["intrinsics"].numpy(), K[:, f], rtol=1e-6)
        np.testing.assert_array_equal(c["episode_index"].numpy(), params.index)
    # Those checks discriminate frames: the TCP and the wrist camera move between calls.
    tcp = r.rollout.tcp_pos[:, frames]
    assert np.linalg.norm(np.diff(tcp, axis=1), axis=-1).max() > 0.02
    ex = r.rollout.extrinsics[:, frames, 1]
    assert np.abs(np.diff(ex, axis=1)).max() > 0.02


def test_observations_are_the_current_frame(ev):
    _check_observations(ev, N)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_closed_loop():
    """On CUDA (graphs, torch policy and copies on one stream): current observations, expert ~100, frozen 0."""
    with Evaluator(EvalConfig(n=16, device="cuda", res=(64, 64))) as e:
        _check_observations(e, 16)
        r = e.run(FrozenPolicy(TASK))
        np.testing.assert_array_equal(r.outcome.progress, np.zeros(16))
        r = e.run(ExpertPolicy(TASK, e.episodes()))
        assert r.summary["mean_progress"] >= 95.0 and r.summary["success_rate"] >= 0.9


# --------------------------------------------------------------------------------------------
# Chunk execution
# --------------------------------------------------------------------------------------------


def _chunk(B=2, T=4, seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(B, T, 3))
    quat = quat_mul(yaw_quat(rng.uniform(-1, 1, (B, T))), np.array([0.0, 1.0, 0.0, 0.0]))
    grip = rng.uniform(0, 0.08, (B, T))
    return pos, quat, grip


def test_chunk_to_ticks_interpolates_consecutive_actions():
    pos, quat, grip = _chunk()
    R = 5
    p, q, g = chunk_to_ticks(pos, quat, grip, 3, R)
    assert p.shape == (2, 15, 3) and q.shape == (2, 15, 4) and g.shape == (2, 15)
    for k in range(3):
        for j in range(R):
            s = j / R
            np.testing.assert_allclose(p[:, k * R + j], pos[:, k] + s * (pos[:, k + 1] - pos[:, k]), atol=1e-12)
            np.testing.assert_allclose(g[:, k * R + j], grip[:, k] + s * (grip[:, k + 1] - grip[:, k]), atol=1e-12)
            # slerp: the angle from a_k is the fraction s of the angle between a_k and a_{k+1}, on the arc.
            Rk, Rk1, Rt = quat_to_mat(quat[:, k]), quat_to_mat(quat[:, k + 1]), quat_to_mat(q[:, k * R + j])
            total = rotation_angle(Rk, Rk1)
            np.testing.assert_allclose(rotation_angle(Rk, Rt), s * total, atol=1e-9)
            np.testing.assert_allclose(rotation_angle(Rt, Rk1), (1 - s) * total, atol=1e-9)
    # Tick 0 of each step is the action itself.
    np.testing.assert_allclose(p[:, ::R], pos[:, :3], atol=1e-12)


def test_chunk_last_action_hold_and_extrapolate():
    pos, quat, grip = _chunk(T=3)
    R = 4
    p, q, g = chunk_to_ticks(pos, quat, grip, 3, R, last="hold")
    np.testing.assert_allclose(p[:, 2 * R:], np.repeat(pos[:, 2:3], R, 1), atol=1e-12)
    np.testing.assert_allclose(g[:, 2 * R:], np.repeat(grip[:, 2:3], R, 1), atol=1e-12)
    p, q, g = chunk_to_ticks(pos, quat, grip, 3, R, last="extrapolate", gripper_range=(0.0, 0.08))
    step = pos[:, 2] - pos[:, 1]
    for j in range(R):
        np.testing.assert_allclose(p[:, 2 * R + j], pos[:, 2] + (j / R) * step, atol=1e-12)
    assert ((g >= 0.0) & (g <= 0.08)).all()
    # The orientation keeps turning by the last step's rotation.
    a12 = rotation_angle(quat_to_mat(quat[:, 1]), quat_to_mat(quat[:, 2]))
    np.testing.assert_allclose(rotation_angle(quat_to_mat(quat[:, 2]), quat_to_mat(q[:, 2 * R + 2])), 0.5 * a12,
                               atol=1e-9)
    # With steps left in the chunk, the next predicted action is used either way.
    np.testing.assert_allclose(chunk_to_ticks(pos, quat, grip, 2, R, last="extrapolate")[0],
                               chunk_to_ticks(pos, quat, grip, 2, R, last="hold")[0])
    with pytest.raises(ConfigError, match=r"n_action_steps must be in \[1, chunk=3\], got 4"):
        chunk_to_ticks(pos, quat, grip, 4, R)
    with pytest.raises(UnknownChoiceError, match="valid choices: extrapolate, hold"):
        chunk_to_ticks(pos, quat, grip, 1, R, last="coast")


def test_slerp_endpoints_and_short_arc():
    _, quat, _ = _chunk(T=2)
    q0, q1 = quat[:, 0], -quat[:, 1]  # the sign flip must not take the long way round
    np.testing.assert_allclose(np.abs(np.sum(slerp(q0, q1, 0.0) * q0, -1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(slerp(q0, q1, 1.0) * q1, -1)), 1.0, atol=1e-12)
    mid = slerp(q0, q1, 0.5)
    a = rotation_angle(quat_to_mat(q0), quat_to_mat(q1))
    np.testing.assert_allclose(rotation_angle(quat_to_mat(q0), quat_to_mat(mid)), a / 2, atol=1e-9)
    np.testing.assert_allclose(slerp(q0, q0, 0.3), q0, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Viewpoint grid
# --------------------------------------------------------------------------------------------


def test_grid_progress_maps_episodes_to_cells():
    rng = np.random.default_rng(3)
    cells = GRID_SIZE * GRID_SIZE
    index = np.concatenate([np.arange(cells + 30), [5, 5 + cells]])  # repeats of some cells
    index = index[index % cells != 17]  # cell 17 unevaluated
    progress = rng.uniform(0, 100, len(index))
    mean, count = grid_progress(index, progress)
    assert mean.shape == count.shape == (GRID_SIZE, GRID_SIZE)
    ref = np.full(cells, np.nan)
    ref_n = np.zeros(cells, int)
    for c in range(cells):  # brute force
        sel = [progress[i] for i, e in enumerate(index) if e % cells == c]
        ref_n[c] = len(sel)
        if sel:
            ref[c] = np.mean(sel)
    np.testing.assert_allclose(mean.reshape(-1), ref, atol=1e-12)
    np.testing.assert_array_equal(count.reshape(-1), ref_n)
    assert np.isnan(mean[17 // GRID_SIZE, 17 % GRID_SIZE]) and count[1, 3] == 0
    # Row = elevation, column = azimuth, as grid_viewpoints.
    az_axis, el_axis = grid_axes("cube")
    az, el = grid_viewpoints()
    for cell in (0, 13, 14, 100, 195):
        r, c = divmod(cell, GRID_SIZE)
        assert el[cell] == el_axis[r] and az[cell] + TASK.cameras.azimuth_deg == az_axis[c]
    assert np.all(np.diff(el_axis) > 0) and np.all(np.diff(az_axis) > 0)
    with pytest.raises(ShapeError):
        grid_progress(np.arange(3), np.zeros(4))


def _png_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.size


def test_heatmap_png(tmp_path):
    from PIL import Image

    az, el = grid_axes("cube")
    g = np.tile(np.linspace(0, 100, GRID_SIZE), (GRID_SIZE, 1))
    g[3, 4] = np.nan
    a = write_heatmap(g, tmp_path / "a.png", az, el)
    b = write_heatmap(100.0 - g, tmp_path / "b.png", az, el)
    w, h = _png_size(a)
    assert w >= 600 and h >= 500
    ia, ib = (np.asarray(Image.open(p).convert("RGB"), dtype=int) for p in (a, b))
    assert ia.shape == ib.shape and np.abs(ia - ib).mean() > 5  # the values are drawn
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "b.png"]  # no temp files left
    with pytest.raises(ShapeError, match=r"grid must be .* \(14, 14\), got \(3, 14\)"):
        write_heatmap(g[:3], tmp_path / "c.png", az, el)


def test_grid_run_writes_heatmap_and_summary(tmp_path):
    n = 3
    cfg = EvalConfig(cameras="viewgrid", n=n, device="cpu", res=RES, first_index=GRID_SIZE * GRID_SIZE + 20)
    r = evaluate(FrozenPolicy(TASK), cfg)
    cells = (np.arange(n) + 20)
    # Episode i is viewed from grid cell i % 196.
    cam_pos, _, _ = sample_cameras(TASK, cfg.seed, cells, VIEWGRID)
    np.testing.assert_allclose(r.params.cam_pos, cam_pos, atol=1e-12)
    assert r.grid.shape == (GRID_SIZE, GRID_SIZE)
    for c in range(GRID_SIZE * GRID_SIZE):
        row, col = divmod(c, GRID_SIZE)
        if c in cells:
            assert r.grid[row, col] == 0.0 and r.grid_count[row, col] == 1
        else:
            assert np.isnan(r.grid[row, col]) and r.grid_count[row, col] == 0
    paths = write_summary(r, tmp_path / "out")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["episodes.jsonl", "grid.png", "summary.json"]
    _png_size(paths["grid.png"])
    doc = json.loads(paths["summary.json"].read_text())
    g = doc["grid"]
    assert len(g["progress"]) == GRID_SIZE and all(len(row) == GRID_SIZE for row in g["progress"])
    assert g["progress"][1][6] == 0.0 and g["progress"][0][0] is None  # cell 20 = row 1, col 6
    assert g["count"][1][6] == 1 and len(g["azimuth_deg"]) == len(g["elevation_deg"]) == GRID_SIZE
    eps = [json.loads(line) for line in paths["episodes.jsonl"].read_text().splitlines()]
    assert [e["cell"] for e in eps] == cells.tolist() and [(e["row"], e["col"]) for e in eps][0] == (1, 6)
    assert doc["summary"]["cameras"] == "viewgrid" and doc["summary"]["n"] == n


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------


def test_summary_schema(expert_result, tmp_path):
    paths = write_summary(expert_result, tmp_path)
    assert set(paths) == {"summary.json", "episodes.jsonl"}  # no heatmap outside the grid
    doc = json.loads(paths["summary.json"].read_text())
    s = doc["summary"]
    for key, typ in [("n", int), ("mean_progress", float), ("success_rate", float), ("stage_rates", dict),
                     ("seed", int), ("split", str), ("cameras", str), ("policy", str), ("seconds", float),
                     ("episodes_per_s", float), ("diverged", int), ("overflow", int), ("ik_unreachable", int),
                     ("chunk", int), ("n_action_steps", int)]:
        assert isinstance(s[key], typ), (key, s[key])
    assert list(s["stage_rates"]) == list(STAGES)
    o = expert_result.outcome
    assert s["mean_progress"] == pytest.approx(o.progress.mean(), abs=1e-3)
    assert s["success_rate"] == pytest.approx(o.success.mean(), abs=1e-4)
    for st in STAGES:
        assert s["stage_rates"][st] == pytest.approx(o.stages[st].mean(), abs=1e-4)
    assert doc["config"]["split"] == "full" and doc["config"]["n"] == N and "grid" not in doc
    eps = [json.loads(line) for line in paths["episodes.jsonl"].read_text().splitlines()]
    assert len(eps) == N
    assert [e["index"] for e in eps] == list(range(N))
    assert [e["progress"] for e in eps] == o.progress.tolist()
    assert set(eps[0]["stages"]) == set(STAGES) and len(eps[0]["object_pos"]) == 3


# --------------------------------------------------------------------------------------------
# A real (tiny, untrained) BIND policy, with the rerun log
# --------------------------------------------------------------------------------------------

TINY_BIND = dict(backbone=dict(name="cnn", feature_dim=8, widths=(8, 16, 16), norm_groups=4, token_dim=16, stride=4),
                 image_size=(RES[1], RES[0]), chunk=4, views=("scene", "wrist"), grid=4, n_heights=4,
                 scorer_hidden=(16,), phi_dim=8, head_hidden=(16,), query_hidden=16)


def _tiny_bind(params):
    from bindgen.expert import plan_action

    torch.manual_seed(0)
    a = plan_action(TASK.expert(TASK, params), TASK.record_every, TASK.n_frames)
    return make_policy("bind", TINY_BIND, stats=compute_stats(a, a))


def _rerun_cli() -> str:
    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else "rerun"


def test_untrained_bind_end_to_end_with_rerun_log(tmp_path):
    from bindgen.viz import rrd_entity_paths

    rrd = tmp_path / "eval.rrd"
    cfg = EvalConfig(n=2, device="cpu", rerun=str(rrd), max_rerun_episodes=1, n_action_steps=3)
    ev = Evaluator(cfg, res=RES)
    pol = _tiny_bind(ev.episodes())
    pol.train()
    r = ev.run(pol)
    assert r.outcome.progress.shape == (2,) and np.all((r.outcome.progress >= 0) & (r.outcome.progress <= 100))
    assert r.summary["policy"] == "bind" and r.summary["n_action_steps"] == 3 and r.summary["chunk"] == 4
    assert pol.training  # evaluation restores the training mode
    res = subprocess.run([_rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    ents = set(rrd_entity_paths(rrd))
    ep = "world/episode_000000"
    for e in (f"{ep}/policy/candidates", f"{ep}/policy/predicted/chunk", f"{ep}/cameras/scene/image",
              f"{ep}/cameras/wrist/image", f"{ep}/tcp/trajectory", f"{ep}/cameras/wrist"):
        assert e in ents, (e, sorted(ents))
    assert not any("episode_000001" in e for e in ents)  # max_rerun_episodes = 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.rrd"]


@pytest.mark.parametrize("name", ["act", "motion_tracks", "diffusion"])
def test_untrained_baselines_run(ev, name):
    from bindgen.expert import plan_action

    params = ev.episodes().take([0, 1])
    a = plan_action(TASK.expert(TASK, params), TASK.record_every, TASK.n_frames)
    torch.manual_seed(0)
    cfg = {k: v for k, v in TINY_BIND.items() if k in ("backbone", "image_size", "chunk", "views")}
    head = dict(down_dims=(16, 32), n_groups=4, time_embed_dim=16, train_steps=20, infer_steps=2) \
        if name == "diffusion" else dict(hidden=(32,))
    pol = make_policy(name, dict(cfg, **head), stats=compute_stats(a, a))
    r = ev.run(pol, params)
    assert r.summary["policy"] == name and r.summary["n"] == 2
    assert np.all((r.outcome.progress >= 0) & (r.outcome.progress <= 100))


def test_candidate_subsample_keeps_the_mass():
    from policy.evaluate import MAX_CANDIDATE_POINTS, prediction_record

    V, T = 70_000, 3
    g = torch.Generator().manual_seed(0)
    cand = torch.rand((2, V, 3), generator=g)
    probs = torch.rand((2, T, V), generator=g) ** 8
    probs = probs / probs.sum(-1, keepdim=True)
    pos = np.zeros((2, T, 3))
    f, p, c, pr = prediction_record(7, {"candidates": cand, "probs": probs}, pos, [1])
    assert f == 7 and p.shape == (1, T, 3) and c.shape[:2] == pr.shape and c.shape[2] == 3
    assert 0.9 * MAX_CANDIDATE_POINTS <= pr.shape[1] <= MAX_CANDIDATE_POINTS
    top = torch.topk(probs[1, 0], 100).indices
    for v in top[:5].tolist():  # the most probable candidates are logged, with their own points and probabilities
        i = np.flatnonzero(np.all(c[0] == cand[1, v].numpy(), -1))
        assert len(i) >= 1 and pr[0, i[0]] == probs[1, 0, v].item()
