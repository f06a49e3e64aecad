"""The scripted expert succeeds in plain MuJoCo; IK reaches its targets; predicates score correctly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from cube_episodes import sample_params

import scenes
from bindgen.errors import ConfigError
from bindgen.expert import NOMINAL_DURATION, PHASES, fold_yaw, home_tcp, pick_place_expert
from bindgen.ik import MinkIK
from bindgen.mjsim import plan_to_ctrl, rollout_mujoco
from bindgen.predicates import pick_place_outcome
from bindgen.rotation import quat_to_mat, rotation_angle
from bindgen.types import STAGE_CREDIT, STAGES, EEFPlan

TASK = scenes.get_scene("cube")
N_EPISODES = 40
SUCCESS_RATE = 0.95


@pytest.fixture(scope="module")
def episodes():
    params = sample_params(TASK, N_EPISODES, seed=0)
    plan = pick_place_expert(TASK, params)
    ik = MinkIK(TASK)
    sol = ik.solve(plan, np.tile(TASK.home_qpos, (N_EPISODES, 1)))
    ctrl = plan_to_ctrl(TASK, plan, sol)
    rollout = rollout_mujoco(TASK, params, ctrl, plan)
    return params, plan, sol, ctrl, rollout


def test_expert_succeeds_in_mujoco(episodes):
    params, plan, sol, ctrl, rollout = episodes
    assert not rollout.diverged.any() and not rollout.overflow.any()
    out = TASK.evaluate(TASK, rollout)
    counts = {k: int(v.sum()) for k, v in out.stages.items()}
    assert out.success.mean() >= SUCCESS_RATE, (out.success.mean(), counts)
    for stage in STAGES:
        assert counts[stage] >= SUCCESS_RATE * N_EPISODES, counts
    np.testing.assert_allclose(out.progress[out.success], 100.0)
    # Where the cube ends: on the plate, near its center.
    final = rollout.object_pos[out.success, -1]
    dxy = np.linalg.norm(final[:, :2] - params.target_pos[out.success, :2], axis=1)
    assert dxy.max() < 0.02
    np.testing.assert_allclose(final[:, 2], TASK.target_top_z + TASK.object_half_size, atol=2e-3)


@pytest.mark.parametrize("split", ["left", "right"])
def test_expert_succeeds_with_the_plate_relative_to_the_cube(split):
    """cube_relative (plate = cube + offset) on both halves of the OOD-object split, plain MuJoCo."""
    from bindgen.randomize import sample_episodes

    task, n = scenes.get_scene("cube_relative"), 16
    params = sample_episodes(task, 0, np.arange(n), split=split)
    plan = task.expert(task, params)
    sol = MinkIK(task).solve(plan, np.tile(task.home_qpos, (n, 1)))
    assert sol.reachable.all()
    rollout = rollout_mujoco(task, params, plan_to_ctrl(task, plan, sol), plan)
    out = task.evaluate(task, rollout)
    assert out.success.mean() >= SUCCESS_RATE, {k: int(v.sum()) for k, v in out.stages.items()}
    final = rollout.object_pos[out.success, -1, :2]
    assert np.linalg.norm(final - params.target_pos[out.success, :2], axis=1).max() < 0.02


def test_ik_reaches_every_target(episodes):
    params, plan, sol, ctrl, rollout = episodes
    ik = MinkIK(TASK)
    assert sol.reachable.all()
    assert np.isfinite(sol.qpos).all()
    assert sol.pos_err.max() <= ik.pos_tol and sol.rot_err.max() <= ik.rot_tol
    assert sol.pos_err.max() < 1e-3  # one solve per 50 Hz tick tracks the smooth plan within 1 mm
    np.testing.assert_array_equal(ctrl[..., -1], plan.gripper)  # gripper actuator is last in the MJCF


def test_plan_structure(episodes):
    params, plan, *_ = episodes
    B, N = plan.phase.shape
    assert (B, N) == (N_EPISODES, TASK.episode_ticks)
    assert (np.diff(plan.phase.astype(int), axis=1) >= 0).all()
    for b in range(B):
        assert set(np.unique(plan.phase[b])) == set(range(len(PHASES)))  # every phase, hold included
    np.testing.assert_allclose(np.linalg.norm(plan.quat, axis=-1), 1.0)
    # Smooth: no jumps in the targets (min-jerk peak speed < 2 * distance / duration).
    assert np.abs(np.diff(plan.pos, axis=1)).max() < 0.02
    # The wrist turns at most 45 degrees from home about world z, and stays top-down.
    _, home_q = home_tcp(TASK)
    ang = rotation_angle(quat_to_mat(home_q)[None, None], quat_to_mat(plan.quat))
    assert ang.max() <= np.pi / 4 + 1e-9
    np.testing.assert_allclose(quat_to_mat(plan.quat)[..., :, 2], np.broadcast_to([0, 0, -1], (B, N, 3)), atol=1e-6)
    # At the end of `descend` the TCP is at the object center; at the end of `lower` above the plate.
    end_descend = np.argmax(plan.phase == PHASES.index("close"), axis=1) - 1
    np.testing.assert_allclose(plan.pos[np.arange(B), end_descend], params.object_pos, atol=1e-3)
    end_lower = np.argmax(plan.phase == PHASES.index("release"), axis=1) - 1
    np.testing.assert_allclose(plan.pos[np.arange(B), end_lower, :2], params.target_pos[:, :2], atol=1e-3)
    # Gripper open until `close`, closed while carrying, open after `release`.
    carry = np.isin(plan.phase, [PHASES.index(p) for p in ("lift", "transport", "lower")])
    assert (plan.gripper[carry] == TASK.gripper_closed).all()
    assert (plan.gripper[plan.phase <= PHASES.index("descend")] == TASK.gripper_open).all()
    assert (plan.gripper[:, -1] == TASK.gripper_open).all()


def test_phase_durations_scale_with_speed():
    params = sample_params(TASK, 2, seed=3)
    params = dataclasses.replace(params, speed=np.array([1.0, 1.15]))
    plan = pick_place_expert(TASK, params)
    first_hold = np.argmax(plan.phase == PHASES.index("hold"), axis=1)
    total = sum(NOMINAL_DURATION.values())
    np.testing.assert_allclose(first_hold + 1, np.ceil(np.array([1.0, 1.15]) * total / TASK.control_dt - 1e-9),
                               atol=1)
    with pytest.raises(ConfigError, match="speed"):
        pick_place_expert(TASK, dataclasses.replace(params, speed=np.array([1.0, 1.5])))


def test_fold_yaw():
    yaw = np.linspace(-np.pi, np.pi, 1001)
    f = fold_yaw(yaw)
    assert (f >= -np.pi / 4).all() and (f < np.pi / 4).all()
    k = (yaw - f) / (np.pi / 2)
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)  # same face orientation


def test_mink_workers_match(episodes):
    params, plan, sol, *_ = episodes
    rows = slice(0, 4)
    sub = EEFPlan(pos=plan.pos[rows], quat=plan.quat[rows], gripper=plan.gripper[rows], phase=plan.phase[rows])
    with MinkIK(TASK, workers=2) as ik:
        par = ik.solve(sub, np.tile(TASK.home_qpos, (4, 1)))
    np.testing.assert_allclose(par.qpos, sol.qpos[rows], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(par.reachable, sol.reachable[rows])


def _frozen_rollout(params):
    ctrl = np.zeros((len(params), TASK.episode_ticks, 7))
    ctrl[..., :6] = TASK.home_qpos
    ctrl[..., 6] = TASK.gripper_open
    return rollout_mujoco(TASK, params, ctrl)


def test_predicates_frozen_arm_scores_zero(episodes):
    params = episodes[0].take(slice(0, 3))
    out = pick_place_outcome(TASK, _frozen_rollout(params))
    np.testing.assert_array_equal(out.progress, 0.0)
    assert not out.success.any()
    assert not any(v.any() for v in out.stages.values())


def test_predicates_successful_rollout_all_stages(episodes):
    *_, rollout = episodes
    out = pick_place_outcome(TASK, rollout.take(slice(0, 5)))
    assert out.success.all()
    np.testing.assert_allclose(out.progress, STAGE_CREDIT["centered"])
    assert all(out.stages[s].all() for s in STAGES)


def test_predicates_early_release_drops_the_cube(episodes):
    """Opening the gripper halfway through the transport: lifted, but never placed."""
    params, plan, sol, ctrl, _ = episodes
    rows = slice(0, 3)
    ctrl = ctrl[rows].copy()
    phase = plan.phase[rows]
    for b in range(3):
        transport = np.flatnonzero(phase[b] == PHASES.index("transport"))
        ctrl[b, transport[len(transport) // 2]:, -1] = TASK.gripper_open
    out = pick_place_outcome(TASK, rollout_mujoco(TASK, params.take(rows), ctrl))
    assert out.stages["lifted"].all() and not out.stages["placed"].any() and not out.success.any()
    assert ((out.progress == STAGE_CREDIT["lifted"]) | (out.progress == STAGE_CREDIT["over_target"])).all()


def test_predicates_success_conditions(episodes):
    """Success needs the cube released, at rest, on the plate; diverged episodes score 0."""
    *_, rollout = episodes
    good = rollout.take(slice(0, 2))
    assert pick_place_outcome(TASK, good).success.all()
    held = good.take(slice(None))
    held.contacts = held.contacts.copy()
    held.contacts[:, -1, 0] = True  # a finger still touches the cube at the end
    assert not pick_place_outcome(TASK, held).success.any()
    moving = good.take(slice(None))
    moving.object_linvel = moving.object_linvel.copy()
    moving.object_linvel[:, -1] = [0.0, 0.0, 0.2]
    assert not pick_place_outcome(TASK, moving).success.any()
    off = good.take(slice(None))
    off.object_pos = off.object_pos.copy()
    off.object_pos[:, -1, 0] += TASK.target_radius  # beside the plate
    assert not pick_place_outcome(TASK, off).success.any()
    bad = good.take(slice(None))
    bad.diverged = np.array([True, False])
    out = pick_place_outcome(TASK, bad)
    assert out.progress[0] == 0 and not out.success[0] and out.success[1]
    # Stage order: a cube that merely rests on the plate at the end, never grasped, is not "placed".
    teleported = good.take(slice(None))
    teleported.contacts = np.zeros_like(teleported.contacts)
    out = pick_place_outcome(TASK, teleported)
    assert not any(v.any() for v in out.stages.values())
