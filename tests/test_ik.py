"""MinkIK: reachability checks, error thresholds, per-tick solves, bad input."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import scenes
from bindgen.errors import ConfigError, ShapeError
from bindgen.expert import home_tcp, min_jerk
from bindgen.ik import MinkIK, arm_kinematic_model
from bindgen.rotation import quat_mul, quat_to_mat, rotation_angle, yaw_quat
from bindgen.types import EEFPlan

TASK = scenes.get_scene("cube")
N = 60


def _line_plan(goals: np.ndarray, yaws: np.ndarray | None = None) -> EEFPlan:
    """Min-jerk straight lines from the home TCP to each goal (B, 3), with an optional yaw ramp (B,)."""
    B = len(goals)
    p0, q0 = home_tcp(TASK)
    s = min_jerk(np.arange(1, N + 1) / N)[None, :, None]
    pos = p0 + s * (goals[:, None] - p0)
    yaws = np.zeros(B) if yaws is None else yaws
    quat = quat_mul(yaw_quat(s[..., 0] * yaws[:, None]), q0)
    return EEFPlan(pos=pos, quat=quat, gripper=np.zeros((B, N)), phase=np.zeros((B, N), np.int8))


def _home(B):
    return np.tile(TASK.home_qpos, (B, 1))


def test_reachable_and_unreachable_targets():
    goals = np.array([[0.55, 0.15, 0.05], [1.20, 0.0, 0.20], [0.45, 0.0, 0.90]])  # ok, too far, too high
    res = MinkIK(TASK).solve(_line_plan(goals), _home(3))
    np.testing.assert_array_equal(res.reachable, [True, False, False])
    assert res.pos_err[0].max() < 1e-3
    assert res.pos_err[1, -1] > 0.2  # beyond the arm's reach: mink saturates, the check catches it
    assert np.isfinite(res.qpos).all()


def test_wrist_roll_beyond_the_joint_limit_is_unreachable():
    """A 180-degree yaw needs joint6 past its limit: mink stops there silently; the check catches it."""
    goals = np.tile(home_tcp(TASK)[0], (2, 1))
    res = MinkIK(TASK).solve(_line_plan(goals, yaws=np.array([np.pi / 4, np.pi])), _home(2))
    np.testing.assert_array_equal(res.reachable, [True, False])
    assert res.rot_err[0].max() < 1e-2 and res.rot_err[1, -1] > 0.1


def test_errors_are_forward_kinematics_errors_of_the_full_scene():
    """pos_err/rot_err equal the TCP error of the returned qpos in the full MJCF (not the reduced model)."""
    goals = np.array([[0.58, -0.18, 0.03], [0.30, 0.05, 0.15]])
    plan = _line_plan(goals, yaws=np.array([0.5, -0.7]))
    res = MinkIK(TASK).solve(plan, _home(2))
    model = mujoco.MjModel.from_xml_path(str(TASK.mjcf))
    data = mujoco.MjData(model)
    qadr = [model.jnt_qposadr[model.joint(n).id] for n in TASK.arm_joints]
    for b in range(2):
        for i in range(0, N, 7):
            data.qpos[qadr] = res.qpos[b, i]
            mujoco.mj_kinematics(model, data)
            site = data.site(TASK.tcp_site)
            np.testing.assert_allclose(res.pos_err[b, i], np.linalg.norm(site.xpos - plan.pos[b, i]), atol=1e-12)
            ang = rotation_angle(site.xmat.reshape(3, 3), quat_to_mat(plan.quat[b, i]))
            np.testing.assert_allclose(res.rot_err[b, i], ang, atol=1e-7)
    assert arm_kinematic_model(TASK).nv == len(TASK.arm_joints)


def test_tolerance_thresholds():
    plan = _line_plan(np.array([[0.60, 0.20, 0.02]]), yaws=np.array([-np.pi / 4]))
    base = MinkIK(TASK).solve(plan, _home(1))
    pmax, rmax = base.pos_err.max(), base.rot_err.max()
    assert 0 < pmax < 1e-3 and 0 < rmax
    assert MinkIK(TASK, pos_tol=pmax * 1.01, rot_tol=rmax * 1.01).solve(plan, _home(1)).reachable[0]
    assert not MinkIK(TASK, pos_tol=pmax * 0.99, rot_tol=1.0).solve(plan, _home(1)).reachable[0]
    assert not MinkIK(TASK, pos_tol=1.0, rot_tol=rmax * 0.99).solve(plan, _home(1)).reachable[0]


def test_solve_tick_matches_solve():
    plan = _line_plan(np.array([[0.5, 0.1, 0.1], [0.4, -0.1, 0.2]]), yaws=np.array([0.3, -0.3]))
    ik = MinkIK(TASK)
    full = ik.solve(plan, _home(2))
    q = _home(2)
    for i in range(N):
        step = ik.solve_tick(q, plan.pos[:, i], plan.quat[:, i])
        assert step.qpos.shape == (2, 1, 6) and step.pos_err.shape == (2, 1)
        q = step.qpos[:, 0]
        np.testing.assert_allclose(q, full.qpos[:, i], atol=1e-12)
    # A single tick toward a target 1 cm away gets within 1 mm.
    p0, q0 = home_tcp(TASK)
    step = ik.solve_tick(_home(1), (p0 + [0.01, 0, 0])[None], q0[None])
    assert step.reachable[0] and step.pos_err[0, 0] < 1e-3


def test_bad_input():
    with pytest.raises(ConfigError, match="workers"):
        MinkIK(TASK, workers=0)
    with pytest.raises(ConfigError, match="pos_tol"):
        MinkIK(TASK, pos_tol=0.0)
    with pytest.raises(ConfigError, match="daqp"):
        MinkIK(TASK, solver="nope")
    ik = MinkIK(TASK)
    plan = _line_plan(np.array([[0.5, 0.0, 0.1]]))
    with pytest.raises(ShapeError, match="q must be"):
        ik.solve(plan, np.zeros((1, 5)))
    with pytest.raises(ShapeError, match="targets"):
        ik.solve(plan, _home(2))
