"""The servo protocol (`protocol=servo`, `policy.servo`): its timing rules one by one (5 mm reach, 25-tick cap,
max_s), the scripted expert through it, a fixed waypoint list reached in order, early stop on success and batch
independence (CPU, 32 x 32 images, a few episodes)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bindgen.errors import ConfigError
from bindgen.expert import home_tcp
from policy.evaluate import EvalConfig, Evaluator, ExpertPolicy, FrozenPolicy
from policy.servo import SERVO_TICKS, SERVO_TOL, WaypointServo, capped_step, prefix
from scenes import get_scene

TASK = get_scene("cube")
RES = (32, 32)
N = 3
MAX_S = 12.0
F = round(MAX_S / TASK.frame_dt)  # recorded frames of a full servo episode (the last at MAX_S - 0.1 s)
R = TASK.record_every


@pytest.fixture(scope="module")
def ev():
    with Evaluator(EvalConfig(n=N, device="cpu", res=RES, protocol="servo", max_s=MAX_S)) as e:
        yield e


@pytest.fixture(scope="module")
def expert(ev):
    return ev.run(ExpertPolicy(TASK, ev.episodes()), keep_rollout=True)


# --------------------------------------------------------------------------------------------
# The rules, without a simulator
# --------------------------------------------------------------------------------------------


def _servo(waypoints, B=1, **kw) -> WaypointServo:
    w = np.asarray(waypoints, np.float64)
    s = WaypointServo(B, len(w), **kw)
    s.set_chunk(np.arange(B), np.tile(w, (B, 1, 1)), np.tile([1.0, 0, 0, 0], (B, len(w), 1)),
                np.zeros((B, len(w))))
    return s


def test_a_waypoint_within_5_mm_is_passed_and_its_successor_becomes_the_target():
    s = _servo([[0.1, 0, 0], [0.2, 0, 0]], B=2)
    tcp = np.array([[0.1 + 0.0049, 0, 0], [0.1 + 0.0051, 0, 0]])  # 4.9 mm and 5.1 mm from waypoint 0
    s.advance(tcp)
    np.testing.assert_array_equal(s.index, [1, 0])
    np.testing.assert_allclose(s.target()[0], [[0.2, 0, 0], [0.1, 0, 0]])
    assert SERVO_TOL == 0.005 and not s.needs_chunk.any()


def test_waypoints_already_reached_cost_no_tick_and_the_last_is_held():
    s = _servo([[0.0, 0, 0], [0.001, 0, 0], [0.002, 0, 0]])
    s.advance(np.zeros((1, 3)))  # all three within 5 mm: passed in one go
    assert s.needs_chunk.all() and s.index[0] == 3
    np.testing.assert_allclose(s.target()[0], [[0.002, 0, 0]])  # past the chunk: its last waypoint
    s.tick()
    assert s.ticks[0] == 0  # no tick counted past the chunk


def test_25_tick_cap_moves_past_an_unreachable_waypoint():
    s = _servo([[1.0, 0, 0], [2.0, 0, 0]])
    far = np.zeros((1, 3))
    for _ in range(SERVO_TICKS - 1):
        s.advance(far)
        s.tick()
    s.advance(far)
    assert s.index[0] == 0 and s.ticks[0] == SERVO_TICKS - 1  # 24 ticks: still on waypoint 0
    s.tick()
    s.advance(far)
    assert s.index[0] == 1 and s.ticks[0] == 0  # the 25th tick done: waypoint 1
    assert SERVO_TICKS == 25
    s3 = _servo([[1.0, 0, 0]], max_ticks=3)
    for _ in range(3):
        s3.advance(far)
        s3.tick()
    s3.advance(far)
    assert s3.needs_chunk.all()


def test_worlds_advance_independently():
    s = _servo([[0.0, 0, 0], [1.0, 0, 0]], B=3)
    s.ticks[:] = [0, SERVO_TICKS, 0]
    s.index[:] = [0, 1, 0]
    s.advance(np.array([[0.0, 0, 0], [0.0, 0, 0], [0.5, 0, 0]]))
    np.testing.assert_array_equal(s.index, [1, 2, 0])


def test_a_reached_gripper_closing_waypoint_is_held_for_settle_ticks():
    """servo_settle = 3: the grasp waypoint (open -> closed) already under the TCP holds 3 ticks, then the lift;
    the waypoints that keep the gripper closed (or open) pass at once, and settle = 0 holds nothing."""
    w = np.array([[0.0, 0, 0], [0.0, 0, 0], [0.001, 0, 0], [0.3, 0, 0]])
    grip = np.array([[0.08, 0.0, 0.0, 0.0]])  # open, close (the grasp), closed, closed (lift)
    s = WaypointServo(1, 4, settle=3, grip_open=0.08, grip_closed=0.0)
    s.set_chunk(np.arange(1), w[None], np.tile([1.0, 0, 0, 0], (1, 4, 1)), grip)
    at = np.zeros((1, 3))
    held = []
    for _ in range(6):
        s.advance(at)
        held.append(int(s.index[0]))
        s.tick()
    assert held == [1, 1, 1, 3, 3, 3]  # 3 ticks on the grasp waypoint, then past the closed one to the lift
    assert s.target()[2][0] == 0.0
    s0 = WaypointServo(1, 4, grip_open=0.08, grip_closed=0.0)  # settle 0: today's rule
    s0.set_chunk(np.arange(1), w[None], np.tile([1.0, 0, 0, 0], (1, 4, 1)), grip)
    s0.advance(at)
    assert s0.index[0] == 3
    # A new chunk whose first waypoint keeps the gripper closed (the command in effect) is not held again.
    s.set_chunk(np.arange(1), w[None], np.tile([1.0, 0, 0, 0], (1, 4, 1)), np.zeros((1, 4)))
    s.advance(at)
    assert s.index[0] == 3
    with pytest.raises(ValueError, match="grip_open and grip_closed"):
        WaypointServo(1, 4, settle=2)


def test_capped_step_moves_at_most_the_cap_toward_a_far_target_and_reaches_a_near_one():
    setpoint = np.zeros((3, 3))
    target = np.array([[0.1, 0.0, 0.0], [0.003, 0.004, 0.0], [0.0, 0.0, 0.0]])  # 100 mm, 5 mm, here
    out = capped_step(setpoint, target, 0.01)
    np.testing.assert_allclose(out[0], [0.01, 0.0, 0.0])  # 10 mm along the way
    np.testing.assert_array_equal(out[1:], target[1:])  # within the cap: the target itself


# --------------------------------------------------------------------------------------------
# Through the simulator
# --------------------------------------------------------------------------------------------


def test_expert_chunks_succeed_and_stop_at_the_first_successful_frame(ev, expert):
    """The scripted expert's own 8-step chunks, servoed: every episode succeeds and stops at the first frame
    at which the cube rests on the plate, released, long before max_s."""
    r = expert
    assert r.outcome.success.all() and (r.outcome.progress == 100).all(), r.outcome.progress
    assert r.summary["success_rate"] == 1.0 and r.summary["ik_unreachable"] == 0
    assert (r.end_frame < F - 1).all() and (r.end_frame > 30).all(), r.end_frame
    for b in range(N):
        one = r.rollout.take([b])
        assert TASK.evaluate(TASK, prefix(one, r.end_frame[b] + 1)).success[0]
        assert not TASK.evaluate(TASK, prefix(one, r.end_frame[b])).success[0]
    s = r.summary
    assert s["protocol"] == "servo" and s["max_s"] == MAX_S and s["servo_tol"] == SERVO_TOL
    assert s["servo_ticks"] == SERVO_TICKS and s["n_action_steps"] is None and s["chunk_stride"] == 1
    assert s["end_median_s"] == pytest.approx(np.median(r.end_frame) * TASK.frame_dt)
    rows = r.episodes()
    assert [x["end_s"] for x in rows] == pytest.approx((r.end_frame * TASK.frame_dt).tolist())
    assert all(x["chunks"] == c for x, c in zip(rows, r.chunks, strict=True))


def test_a_strided_chunk_is_servoed_waypoint_by_waypoint(ev, expert):
    """chunk_stride = 2: the expert's waypoints 2 frames apart are tracked in order, their times unused; the
    episodes still succeed and stop early."""
    r = ev.run(ExpertPolicy(TASK, ev.episodes(), chunk=4, stride=2))
    assert r.outcome.success.all() and r.summary["chunk_stride"] == 2
    assert (r.end_frame < F - 1).all()


def test_an_episode_does_not_depend_on_its_batch(ev, expert):
    """The same episodes in another batch (other rows, an idle world) give the same result."""
    params = ev.episodes()
    r = ev.run(ExpertPolicy(TASK, params), params.take([2, 0]), keep_rollout=True)
    for i, b in enumerate([2, 0]):
        assert r.end_frame[i] == expert.end_frame[b] and r.chunks[i] == expert.chunks[b]
        assert r.outcome.progress[i] == expert.outcome.progress[b]
        e = expert.end_frame[b] + 1
        np.testing.assert_array_equal(r.rollout.tcp_pos[i, :e], expert.rollout.tcp_pos[b, :e])


class WaypointList(FrozenPolicy):
    """Chunks of `chunk` waypoints taken in order from a fixed list (then its last one, repeated); records the
    TCP and frame at every prediction."""

    def __init__(self, task, waypoints, chunk=1):
        super().__init__(task, chunk=chunk)
        self.waypoints = np.asarray(waypoints, np.float32)
        self.next = {}
        self.seen = []  # (episode, frame, tcp, waypoints given)

    def predict_action_chunk(self, obs):
        import torch

        out = super().predict_action_chunk(obs)
        pos = out["pos"].clone()
        for r, (e, f) in enumerate(zip(obs["episode_index"].tolist(), obs["frame"].tolist(), strict=True)):
            k = self.next.get(e, 0)
            idx = np.minimum(np.arange(k, k + self.config.chunk), len(self.waypoints) - 1)
            pos[r] = torch.as_tensor(self.waypoints[idx])
            self.next[e] = k + self.config.chunk
            self.seen.append((e, f, obs["state"][r, :3].cpu().numpy().astype(np.float64), self.waypoints[idx]))
        return {**out, "pos": pos}


def test_a_fixed_waypoint_list_is_reached_in_order(ev):
    """One waypoint per chunk: each new chunk is asked for once the TCP is within 5 mm of the previous waypoint
    (measured at the tick it was reached; the prediction waits for the next frame), well before the 25-tick cap."""
    home, _ = home_tcp(TASK)
    wps = home + np.array([[0.04, 0, 0], [0.04, 0.04, 0], [0.04, 0.04, -0.04], [0, 0, -0.04], [0, 0, 0]])
    pol = WaypointList(TASK, wps, chunk=1)
    r = ev.run(pol, ev.episodes().take([0]))
    seen = [x for x in pol.seen if x[0] == 0]
    assert len(seen) == r.chunks[0] and len(seen) > len(wps)
    for (_, f0, _, given), (_, f1, tcp, _) in zip(seen[:len(wps)], seen[1:len(wps) + 1], strict=True):
        d = np.linalg.norm(tcp - given[-1])
        assert d < SERVO_TOL + 1e-3, f"asked again at frame {f1} with the TCP {d * 1e3:.1f} mm from its waypoint"
        assert 1 <= f1 - f0 < SERVO_TICKS // R, (f0, f1)  # reached, not timed out
    assert r.end_frame[0] == F - 1  # never succeeds: runs to max_s


def test_25_tick_cap_in_the_simulator(ev):
    """Waypoints 1.5 m away are never reached: each is left after exactly servo_ticks ticks, so a chunk of 2
    lasts 2 x servo_ticks ticks and the next prediction comes at that frame."""
    far = home_tcp(TASK)[0] + np.array([1.5, 0, 0])
    for ticks in (SERVO_TICKS, 10):
        # no speed cap: the setpoint is the waypoint, so the shortfall's error is the waypoint's (under a cap it
        # is the IK's error to the setpoint it was given)
        ev.cfg, old = dataclasses.replace(ev.cfg, servo_ticks=ticks, servo_speed=None), ev.cfg
        try:
            pol = WaypointList(TASK, [far], chunk=2)
            r = ev.run(pol, ev.episodes().take([0]))
        finally:
            ev.cfg = old
        frames = [f for _, f, _, _ in pol.seen]
        step = 2 * ticks // R
        assert frames == list(range(0, F - 1, step)), (ticks, frames)
        assert r.ik_unreachable.all() and r.summary["servo_ticks"] == ticks
        # the first chunk's end is the first shortfall: at frame 0, the waypoint 1.5 m out, most of it missed
        row = r.ik_shortfall[0]
        assert row[0] == 0 and np.allclose(row[1:4], far, atol=1e-6) and row[4] > 0.3, row


def test_settle_holds_the_expert_at_its_grasp_and_it_still_succeeds(ev, expert):
    """servo_settle = 10 ticks: the expert's episodes still all succeed, each later by at least the hold (the
    grasp waypoint is reached, then held), and the summary names the setting."""
    cfg = dataclasses.replace(ev.cfg, servo_settle=10)
    with Evaluator(cfg) as e:
        r = e.run(ExpertPolicy(TASK, e.episodes()), keep_rollout=True)
    assert r.outcome.success.all() and r.summary["servo_settle"] == 10 and expert.summary["servo_settle"] == 0
    assert (r.end_frame >= expert.end_frame).all() and (r.end_frame > expert.end_frame).any()
    with pytest.raises(Exception, match="servo_settle must be a non-negative integer"):
        EvalConfig(n=1, device="cpu", res=RES, protocol="servo", servo_settle=-1)


def test_servo_waypoints_replans_after_the_first_k_and_the_expert_still_succeeds(ev, expert):
    """servo_waypoints = 4 of the expert's chunks of 8: a new chunk after every 4th waypoint, so more chunks per
    episode, every episode still succeeds, and the summary names the setting; out-of-range values are refused."""
    cfg = dataclasses.replace(ev.cfg, servo_waypoints=4)
    with Evaluator(cfg) as e:
        r = e.run(ExpertPolicy(TASK, e.episodes()), keep_rollout=True)
        with pytest.raises(ConfigError, match="servo_waypoints=9 exceeds the policy's chunk of 8 waypoints"):
            e.cfg = dataclasses.replace(cfg, servo_waypoints=9)
            e.run(ExpertPolicy(TASK, e.episodes()), e.episodes().take([0]))
    assert r.outcome.success.all() and r.summary["servo_waypoints"] == 4 and expert.summary["servo_waypoints"] == 8
    assert (r.chunks > expert.chunks).all(), (r.chunks, expert.chunks)
    with pytest.raises(ConfigError, match="servo_waypoints must be a positive integer"):
        EvalConfig(n=1, device="cpu", res=RES, protocol="servo", servo_waypoints=0)
    with pytest.raises(ConfigError, match="servo_waypoints is an option of protocol=servo"):
        EvalConfig(n=1, device="cpu", res=RES, servo_waypoints=4)


def test_servo_speed_bounds_the_tcp_speed_and_the_expert_still_succeeds(ev, expert):
    """servo_speed = 0.15 m/s: the TCP never moves faster than the cap between two recorded frames (a few mm of
    the controller's lag aside), the expert's episodes still all succeed, later than at the default 1 m/s and
    than with no cap (None); the summary names it, and a bad value is refused."""
    runs = {}
    for speed in (0.15, None):
        with Evaluator(dataclasses.replace(ev.cfg, servo_speed=speed)) as e:
            runs[speed] = e.run(ExpertPolicy(TASK, e.episodes()), keep_rollout=True)
    r, free = runs[0.15], runs[None]
    assert r.outcome.success.all() and free.outcome.success.all()
    assert r.summary["servo_speed"] == 0.15 and expert.summary["servo_speed"] == 1.0 and free.summary[
        "servo_speed"] is None
    assert (r.end_frame > expert.end_frame).all() and (r.end_frame > free.end_frame).all(), r.end_frame

    def fastest(run):  # the TCP's largest move between two recorded frames [m]
        return max(float(np.linalg.norm(np.diff(run.rollout.tcp_pos[b, : run.end_frame[b] + 1], axis=0),
                                        axis=-1).max()) for b in range(N))

    assert fastest(r) <= 0.15 * TASK.frame_dt + 2e-3 < fastest(free), (fastest(r), fastest(free))
    with pytest.raises(ConfigError, match="servo_speed must be a positive number"):
        EvalConfig(n=1, device="cpu", res=RES, protocol="servo", servo_speed=0.0)


def test_max_s_ends_the_episode():
    """max_s = 1 s: 10 recorded frames, the expert (which needs ~6 s) is cut off; a never-succeeding policy
    runs to max_s in the 12 s evaluator too (`test_a_fixed_waypoint_list_is_reached_in_order`)."""
    with Evaluator(EvalConfig(n=1, device="cpu", res=RES, protocol="servo", max_s=1.0)) as e:
        assert e.task.n_frames == 10
        r = e.run(ExpertPolicy(TASK, e.episodes()), keep_rollout=True)
    assert r.end_frame.tolist() == [9] and r.rollout.tcp_pos.shape[1] == 10
    assert not r.outcome.success.any() and r.summary["max_s"] == 1.0 and r.summary["end_median_s"] == 0.9


def test_cmd_eval_servo(tmp_path, capsys, monkeypatch):
    """`just eval ... protocol=servo max_s=1`: the summary names the protocol and its parameters, in its own
    directory beside the timed one."""
    import json
    import sys
    import types

    from bindgen.cli import main

    ckpt = tmp_path / "run" / "last.pt"
    ckpt.parent.mkdir()
    ckpt.write_bytes(b"x")

    def load_policy(path, device):
        pol = FrozenPolicy(TASK)
        pol.config = dataclasses.replace(pol.config, image_size=(RES[1], RES[0]))
        return pol, {"data": {"seed": 0, "split": "full", "cameras": "fixed"}}

    monkeypatch.setitem(sys.modules, "policy.checkpoint", types.SimpleNamespace(load_policy=load_policy))
    assert main(["eval", f"ckpt={ckpt}", "n=1", "device=cpu", "protocol=servo", "max_s=1", "servo_ticks=10",
                 "servo_settle=4"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    s = line["summary"]
    assert line["out"] == str(ckpt.parent / "eval-full-fixed-servo")
    assert (s["protocol"], s["max_s"], s["servo_ticks"], s["servo_tol"]) == ("servo", 1.0, 10, SERVO_TOL)
    assert s["servo_settle"] == 4
    doc = json.loads((ckpt.parent / "eval-full-fixed-servo" / "summary.json").read_text())
    assert doc["config"]["protocol"] == "servo" and doc["config"]["max_s"] == 1.0
    row = json.loads((ckpt.parent / "eval-full-fixed-servo" / "episodes.jsonl").read_text())
    assert row["end_s"] == 0.9 and row["chunks"] >= 1 and row["progress"] == 0.0


def test_batches_of_different_lengths_concatenate_padded_with_their_last_frame(expert):
    from policy.evaluate import concat_rollouts

    a, b = prefix(expert.rollout.take([0]), 10), prefix(expert.rollout.take([1, 2]), 20)
    c = concat_rollouts([a, b])
    assert c.tcp_pos.shape == (3, 20, 3) and c.contacts.shape[:2] == (3, 20) and c.target_pos.shape == (3, 3)
    np.testing.assert_array_equal(c.tcp_pos[0, :10], a.tcp_pos[0])
    np.testing.assert_array_equal(c.tcp_pos[0, 10:], np.repeat(a.tcp_pos[0, -1:], 10, 0))
    np.testing.assert_array_equal(c.object_pos[1:], b.object_pos)
    np.testing.assert_array_equal(c.diverged, np.concatenate([a.diverged, b.diverged]))


def test_the_batched_warp_ik_servoes_the_expert_as_mink_does(expert):
    """ik=warp (batched, on the simulator's device) in place of mink: the expert's chunks end at the same frames
    with the same scores (the queue's `ikwarp` lever measures it on learned policies, where mink's CPU IK is a
    third of a servo evaluation's time)."""
    with Evaluator(EvalConfig(n=N, device="cpu", res=RES, protocol="servo", max_s=MAX_S, ik="warp")) as e:
        r = e.run(ExpertPolicy(TASK, e.episodes()), keep_rollout=True)
    assert r.summary["success_rate"] == 1.0 and r.summary["ik_unreachable"] == 0
    np.testing.assert_array_equal(r.end_frame, expert.end_frame)
    np.testing.assert_array_equal(r.outcome.progress, expert.outcome.progress)
