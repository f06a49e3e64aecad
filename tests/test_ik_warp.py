"""WarpIK against MinkIK (mink + daqp) and MuJoCo's kinematics, on Warp's CPU device.

Tolerances (float32 Warp vs float64 mink):
- JOINT_TOL: joint trajectories of reachable plans; observed <= 2.6e-6 rad (median 4e-8) over 32
  400-tick expert plans, <= 1.2e-6 rad over 64 random reaches.
- QP_TOL: one tick's step from the same configuration, including ticks with bounds active (the QPs
  have the same unique minimizer; ours is float32 and exactly on active bounds).
- Unreachable targets are chaotic (mink's step is huge once the target is out of reach and
  flips the arm between configurations from tick to tick; see test_unreachable_targets): there
  both solvers must saturate and report unreachable, but the joint paths are not compared tightly.
"""

import mujoco
import numpy as np
import pytest
import warp as wp

import scenes
from bindgen.errors import ConfigError, ShapeError
from bindgen.expert import home_tcp, min_jerk, pick_place_expert
from bindgen.ik import MinkIK, WarpIK, arm_kinematic_model
from bindgen.randomize import sample_episodes
from bindgen.rotation import mat_to_quat, quat_mul, quat_to_mat, rotation_angle, yaw_quat
from bindgen.types import EEFPlan

TASK = scenes.get_scene("cube")
N_MOVE, N_HOLD = 50, 20
JOINT_TOL = 1e-4  # [rad]
QP_TOL = 2e-5  # [rad]
CONVERGED_POS, CONVERGED_ROT = 1e-3, 1e-2  # [m], [rad]
ERR_TOL = 2e-6  # [m] / [rad]: float32 errors vs float64 forward kinematics of the returned qpos


@pytest.fixture(scope="module")
def ik():
    return WarpIK(TASK, nworld_max=16, device="cpu")


@pytest.fixture(scope="module")
def mink_ik():
    return MinkIK(TASK)


def _home(B):
    return np.tile(np.asarray(TASK.home_qpos, np.float64), (B, 1))


def _line_plan(goals: np.ndarray, yaws: np.ndarray, n_move: int = N_MOVE, n_hold: int = N_HOLD) -> EEFPlan:
    """Min-jerk lines from the home TCP to each goal (B, 3) with a yaw ramp (B,) [rad], then a hold."""
    B, N = len(goals), n_move + n_hold
    p0, q0 = home_tcp(TASK)
    s = min_jerk(np.arange(1, N + 1) / n_move)[None, :, None]
    pos = p0 + s * (goals[:, None] - p0)
    quat = quat_mul(yaw_quat(s[..., 0] * yaws[:, None]), q0)
    return EEFPlan(pos=pos, quat=quat, gripper=np.zeros((B, N)), phase=np.zeros((B, N), np.int8))


def _random_targets(rng, B):
    goals = np.stack([rng.uniform(0.35, 0.62, B), rng.uniform(-0.22, 0.22, B), rng.uniform(0.02, 0.28, B)], -1)
    return goals, np.deg2rad(rng.uniform(-45, 45, B))


def _expert(k, seed=3):
    plan = pick_place_expert(TASK, sample_episodes(TASK, seed, range(k)))
    return plan, _home(k)


def _full_scene():
    model = mujoco.MjModel.from_xml_path(str(TASK.mjcf))
    qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in TASK.arm_joints])
    dadr = np.array([model.jnt_dofadr[model.joint(n).id] for n in TASK.arm_joints])
    return model, mujoco.MjData(model), qadr, dadr


def _limits():
    m = arm_kinematic_model(TASK)
    return m.jnt_range[:, 0].copy(), m.jnt_range[:, 1].copy()


def test_site_kinematics_match_mujoco(ik):
    """Own forward kinematics and Jacobian vs mj_kinematics / mj_jacSite on the full scene MJCF."""
    lower, upper = _limits()
    q = np.random.default_rng(0).uniform(lower, upper, (40, 6))
    pos, quat, jac = ik.site_kinematics(q)
    model, data, qadr, dadr = _full_scene()
    sid = model.site(TASK.tcp_site).id
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for b in range(len(q)):
        data.qpos[qadr] = q[b]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, sid)
        np.testing.assert_allclose(pos[b], data.site_xpos[sid], atol=2e-6)
        ref = mat_to_quat(data.site_xmat[sid].reshape(3, 3))
        np.testing.assert_allclose(quat[b] * np.sign(quat[b] @ ref), ref, atol=2e-6)
        np.testing.assert_allclose(jac[b, :3], jacp[:, dadr], atol=5e-6)
        np.testing.assert_allclose(jac[b, 3:], jacr[:, dadr], atol=5e-6)


def test_random_reachable_targets_match_mink(ik, mink_ik):
    goals, yaws = _random_targets(np.random.default_rng(1), 12)
    plan = _line_plan(goals, yaws)
    w, m = ik.solve(plan, _home(12)), mink_ik.solve(plan, _home(12))
    assert m.reachable.all() and w.reachable.all()
    assert np.isfinite(w.qpos).all() and np.isfinite(w.pos_err).all() and np.isfinite(w.rot_err).all()
    assert w.pos_err[:, -1].max() < CONVERGED_POS and w.rot_err[:, -1].max() < CONVERGED_ROT
    np.testing.assert_allclose(w.qpos, m.qpos, atol=JOINT_TOL)
    np.testing.assert_allclose(w.pos_err, m.pos_err, atol=1e-5)
    np.testing.assert_allclose(w.rot_err, m.rot_err, atol=1e-5)


def test_expert_plans_match_mink_and_errors_are_forward_kinematics(ik, mink_ik):
    plan, q0 = _expert(6)
    w, m = ik.solve(plan, q0), mink_ik.solve(plan, q0)
    np.testing.assert_array_equal(w.reachable, m.reachable)
    assert w.reachable.all()
    np.testing.assert_allclose(w.qpos, m.qpos, atol=JOINT_TOL)
    # After convergence (the expert's final hold), both are within 1 mm / 0.01 rad.
    assert w.pos_err[:, -1].max() < CONVERGED_POS and w.rot_err[:, -1].max() < CONVERGED_ROT
    # Reported errors are the TCP errors of the returned qpos in the full scene (float64 FK).
    model, data, qadr, _ = _full_scene()
    site = data.site(TASK.tcp_site)
    for b in range(2):
        for i in range(0, plan.pos.shape[1], 37):
            data.qpos[qadr] = w.qpos[b, i]
            mujoco.mj_kinematics(model, data)
            assert abs(w.pos_err[b, i] - np.linalg.norm(site.xpos - plan.pos[b, i])) < ERR_TOL
            ang = rotation_angle(site.xmat.reshape(3, 3), quat_to_mat(plan.quat[b, i]))
            assert abs(w.rot_err[b, i] - ang) < 2e-5  # arccos in float64 loses ~1e-8; ours is atan2 in float32


def test_one_tick_qp_matches_daqp_with_active_bounds(ik, mink_ik):
    """From configurations near the joint limits toward targets past them: the box is active."""
    rng = np.random.default_rng(2)
    lower, upper = _limits()
    B = 16
    side = rng.integers(0, 2, (B, 6))
    q = np.where(side, upper - rng.uniform(0.0, 0.05, (B, 6)), lower + rng.uniform(0.0, 0.05, (B, 6)))
    q[:, 2] = rng.uniform(0.8, 1.8, B)  # keep the elbow bent (away from the stretched-arm singularity)
    beyond = q + np.where(side, 1, -1) * rng.uniform(0.02, 0.2, (B, 6))
    pos, quat, _ = ik.site_kinematics(beyond)
    w, m = ik.solve_tick(q, pos, quat), mink_ik.solve_tick(q, pos, quat)
    np.testing.assert_allclose(w.qpos[:, 0], m.qpos[:, 0], atol=QP_TOL)
    gain = 0.95
    at_bound = (np.abs(m.qpos[:, 0] - (q + gain * (upper - q))) < 1e-7) | \
               (np.abs(m.qpos[:, 0] - (q - gain * (q - lower))) < 1e-7)
    assert at_bound.sum() >= B, f"only {at_bound.sum()} active bounds in {B} ticks"
    assert at_bound.any(axis=1).all()
    assert (w.qpos[:, 0] <= upper + 1e-6).all() and (w.qpos[:, 0] >= lower - 1e-6).all()


def test_unreachable_targets(ik, mink_ik):
    """Past joint6's limit (180 deg yaw) and beyond the arm's reach: both saturate, both report unreachable.

    Past the limit, both park joint6 at the limit (the 0.95 gain shrinks the gap 20x per tick; ours ends on
    float32(2.9), 1e-7 rad past the float64 limit) and agree to < 1e-6 rad. Beyond reach the stretched arm
    is singular: with the small damping each QP step is huge and flips the arm between configurations
    from tick to tick (in mink too), a chaotic map that grows float32 vs float64 rounding to ~0.1 rad
    within 70 ticks, so only saturation, limits and the verdict are compared there.
    """
    p0, _ = home_tcp(TASK)
    goals = np.array([p0, p0, [1.2, 0.0, 0.2], [0.5, 0.1, 0.1]])
    plan = _line_plan(goals, np.array([np.pi, -np.pi, 0.0, 0.3]))
    w, m = ik.solve(plan, _home(4)), mink_ik.solve(plan, _home(4))
    np.testing.assert_array_equal(m.reachable, [False, False, False, True])
    np.testing.assert_array_equal(w.reachable, m.reachable)
    lower, upper = _limits()
    np.testing.assert_allclose(w.qpos[0, -1, 5], lower[5], atol=1e-6)
    np.testing.assert_allclose(w.qpos[1, -1, 5], upper[5], atol=1e-6)
    np.testing.assert_allclose(w.qpos[[0, 1, 3]], m.qpos[[0, 1, 3]], atol=JOINT_TOL)
    np.testing.assert_allclose(w.rot_err[:2, -1], m.rot_err[:2, -1], atol=1e-5)
    assert w.rot_err[:2, -1].min() > 0.1 and w.pos_err[2, -1] > 0.2
    assert (w.qpos >= lower - 1e-6).all() and (w.qpos <= upper + 1e-6).all()
    assert np.isfinite(w.qpos).all()


def test_velocity_limits_match_mink(mink_ik):
    import mink

    vmax, dt = 1.0, TASK.control_dt
    wik = WarpIK(TASK, nworld_max=4, device="cpu", max_velocity=vmax)
    goals, yaws = _random_targets(np.random.default_rng(4), 3)
    plan = _line_plan(goals, yaws, n_move=12, n_hold=30)  # too fast for 1 rad/s: the limit is active
    w = wik.solve(plan, _home(3))
    model = arm_kinematic_model(TASK)
    cfg = mink.Configuration(model)
    frame = mink.FrameTask(TASK.tcp_site, "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-3)
    posture = mink.PostureTask(model, cost=1e-2)
    posture.set_target(np.asarray(TASK.home_qpos))
    limits = [mink.ConfigurationLimit(model), mink.VelocityLimit(model, {j: vmax for j in TASK.arm_joints})]
    ref = np.zeros_like(w.qpos)
    for b in range(3):
        cfg.update(_home(1)[0])
        for i in range(plan.pos.shape[1]):
            frame.set_target(mink.SE3.from_rotation_and_translation(
                mink.SO3.from_matrix(quat_to_mat(plan.quat[b, i])), plan.pos[b, i]))
            cfg.integrate_inplace(mink.solve_ik(cfg, [frame, posture], dt, "daqp", damping=1e-3, limits=limits), dt)
            ref[b, i] = cfg.q
    np.testing.assert_allclose(w.qpos, ref, atol=JOINT_TOL)
    steps = np.abs(np.diff(np.concatenate([_home(3)[:, None], w.qpos], 1), axis=1))
    assert steps.max() <= vmax * dt * (1 + 1e-5)
    assert (steps > vmax * dt * (1 - 1e-4)).sum() >= 3  # the limit was active
    assert w.pos_err[:, -1].max() < CONVERGED_POS  # and the hold converges


def test_deterministic_across_nworld_padding_and_order(ik):
    plan, q0 = _expert(5, seed=7)
    ref = ik.solve(plan, q0)
    small = WarpIK(TASK, nworld_max=2, device="cpu").solve(plan, q0)  # 3 chunks
    np.testing.assert_array_equal(small.qpos, ref.qpos)
    np.testing.assert_array_equal(small.pos_err, ref.pos_err)
    # Inside a larger, shuffled batch (other episodes around it, different padding).
    other, q_other = _expert(9, seed=8)
    order = np.random.default_rng(0).permutation(14)
    cat = lambda a, b: np.concatenate([a, b])[order]  # noqa: E731
    big = EEFPlan(pos=cat(plan.pos, other.pos), quat=cat(plan.quat, other.quat),
                  gripper=cat(plan.gripper, other.gripper), phase=cat(plan.phase, other.phase))
    res = ik.solve(big, cat(q0, q_other))
    back = np.argsort(order)[:5]
    np.testing.assert_array_equal(res.qpos[back], ref.qpos)
    np.testing.assert_array_equal(res.rot_err[back], ref.rot_err)


def test_solve_tick_matches_solve(ik):
    goals, yaws = _random_targets(np.random.default_rng(5), 3)
    plan = _line_plan(goals, yaws, n_move=20, n_hold=0)
    full = ik.solve(plan, _home(3))
    q = _home(3).astype(np.float32).astype(np.float64)
    for i in range(20):
        step = ik.solve_tick(q, plan.pos[:, i], plan.quat[:, i])
        assert step.qpos.shape == (3, 1, 6) and step.pos_err.shape == (3, 1) and step.reachable.shape == (3,)
        q = step.qpos[:, 0]
        np.testing.assert_array_equal(q, full.qpos[:, i])


def test_staged_host_path_matches(ik):
    """The host API's CUDA path (staging buffers, counted copies, fill kernel), exercised on the CPU device."""
    plan, q0 = _expert(3, seed=10)
    ref = WarpIK(TASK, nworld_max=4, device="cpu").solve(plan, q0)
    staged = WarpIK(TASK, nworld_max=4, device="cpu")
    staged._host = staged._staging_buffers()
    res = staged.solve(plan, q0)
    np.testing.assert_array_equal(res.qpos, ref.qpos)
    np.testing.assert_array_equal(res.rot_err, ref.rot_err)


def test_device_api(ik):
    plan, q0 = _expert(3, seed=9)
    ref = ik.solve(plan, q0)
    N, B = plan.pos.shape[1], 3
    f = lambda a: wp.array(np.ascontiguousarray(a, np.float32), dtype=float, device="cpu")  # noqa: E731
    out = ik.solve_device(f(plan.pos.transpose(1, 0, 2)), f(plan.quat.transpose(1, 0, 2)), f(q0))
    assert out.qpos.shape == (N, B, 6) and out.pos_err.shape == (N, B) and out.reachable.shape == (B,)
    np.testing.assert_array_equal(out.qpos.numpy().transpose(1, 0, 2), ref.qpos)
    np.testing.assert_array_equal(out.reachable.numpy().astype(bool), ref.reachable)
    # Zero-copy: targets written straight into the solver's buffers.
    pos, quat, q0_view = ik.input_views(N, B)
    pos.numpy()[:] = plan.pos.transpose(1, 0, 2)
    quat.numpy()[:] = plan.quat.transpose(1, 0, 2)
    q0_view.numpy()[:] = q0
    out = ik.solve_device(pos, quat, q0_view)
    np.testing.assert_array_equal(out.rot_err.numpy().T, ref.rot_err.astype(np.float32))


def test_bad_input(ik):
    plan, q0 = _expert(2)
    with pytest.raises(ShapeError, match="q must be"):
        ik.solve(plan, np.zeros((2, 5)))
    with pytest.raises(ShapeError, match="targets"):
        ik.solve(plan, _home(3))
    with pytest.raises(ShapeError, match="max_ticks=400"):
        long = EEFPlan(pos=np.zeros((1, 401, 3)), quat=np.zeros((1, 401, 4)), gripper=np.zeros((1, 401)),
                       phase=np.zeros((1, 401), np.int8))
        ik.solve(long, _home(1))
    with pytest.raises(ShapeError, match="targets"):
        ik.solve_tick(_home(2), np.zeros((2, 3)), np.zeros((2, 3)))
    empty = ik.solve(EEFPlan(pos=np.zeros((0, 5, 3)), quat=np.zeros((0, 5, 4)), gripper=np.zeros((0, 5)),
                             phase=np.zeros((0, 5), np.int8)), np.zeros((0, 6)))
    assert empty.qpos.shape == (0, 5, 6) and empty.reachable.shape == (0,)
    f = lambda *s: wp.zeros(s, dtype=float, device="cpu")  # noqa: E731
    with pytest.raises(ShapeError, match="nworld_max=16"):
        ik.solve_device(f(10, 17, 3), f(10, 17, 4), f(17, 6))
    with pytest.raises(ShapeError, match=r"q0 \(B, 6\)"):
        ik.solve_device(f(10, 4, 3), f(10, 4, 4), f(4, 7))
    with pytest.raises(ShapeError, match="float32 wp.array"):
        ik.solve_device(np.zeros((10, 4, 3)), f(10, 4, 4), f(4, 6))
    with pytest.raises(ShapeError, match="float32 wp.array"):
        ik.solve_device(wp.zeros((10, 4, 3), dtype=wp.float64, device="cpu"), f(10, 4, 4), f(4, 6))
    for kwargs, match in [(dict(nworld_max=0), "nworld_max"), (dict(nworld_max=4, pos_tol=0.0), "pos_tol"),
                          (dict(nworld_max=4, limit_gain=1.5), "limit_gain"),
                          (dict(nworld_max=4, damping=-1.0), "damping"),
                          (dict(nworld_max=4, max_velocity=[1.0, 2.0]), "max_velocity"),
                          (dict(nworld_max=4, max_velocity=-1.0), "max_velocity"),
                          (dict(nworld_max=4, block_dim=48), "block_dim"),
                          (dict(nworld_max=4, device="tpu"), "valid choices: cpu")]:
        with pytest.raises(ConfigError, match=match):
            WarpIK(TASK, **kwargs)


_SYNTHETIC_ARM = """
<mujoco model="synthetic_arm">
  <compiler angle="radian" autolimits="true"/>
  <default><geom type="capsule" size="0.02" mass="0.5"/></default>
  <worldbody>
    <body name="b1" pos="0.1 -0.05 0.05" quat="0.9659 0 0 0.2588">
      <joint name="j1" axis="0 0 1" range="-3 3"/>
      <geom fromto="0 0 0 0 0 0.3"/>
      <body name="b2" pos="0 0 0.3" euler="0.3 0 0">
        <joint name="j2" axis="0 1 0" pos="0 0.01 0.02" range="-2 2" ref="0.2"/>
        <geom fromto="0 0 0 0.05 0 0.3"/>
        <body name="b3" pos="0.05 0 0.3" euler="0 0.4 0.1">
          <joint name="j3" type="slide" axis="0 0.6 0.8" range="-0.1 0.1" ref="0.02"/>
          <geom fromto="0 0 0 0 0 0.1"/>
          <body name="b4" pos="0 0 0.1">
            <joint name="j4" axis="1 0 0" range="-2 2"/>
            <joint name="j5" axis="0 1 0" pos="0.01 0 0"/>
            <geom fromto="0 0 0 0 0 0.12"/>
            <body name="b5" pos="0 0 0.12" quat="0.9 0.1 0.2 0.3">
              <joint name="j6" axis="0 0 1" range="-2.5 2.5"/>
              <geom fromto="0 0 0 0 0 0.05"/>
              <site name="tip" pos="0.01 0 0.05" quat="0.9 -0.1 0.2 0.3"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_kinematics_of_a_general_chain(tmp_path, mink_ik):
    """Rotated bodies, joint anchors, a slide joint, joint refs, two joints on one body, an unlimited joint."""
    import dataclasses

    path = tmp_path / "arm.xml"
    path.write_text(_SYNTHETIC_ARM)
    home = (0.3, 0.5, 0.0, -0.4, 0.6, 0.2)
    task = dataclasses.replace(TASK, name="synthetic", mjcf=path, tcp_site="tip", arm_joints=tuple(f"j{i}" for i in
                               range(1, 7)), home_qpos=home, episode_ticks=40)
    wik = WarpIK(task, nworld_max=8, device="cpu")
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(6)
    lower, upper = model.jnt_range[:, 0], model.jnt_range[:, 1]
    lower[4], upper[4] = -2.0, 2.0  # j5 is unlimited (range 0 0)
    q = rng.uniform(lower, upper, (20, 6))
    pos, quat, jac = wik.site_kinematics(q)
    jacp, jacr = np.zeros((3, 6)), np.zeros((3, 6))
    for b in range(len(q)):
        data.qpos[:] = q[b]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, 0)
        np.testing.assert_allclose(pos[b], data.site_xpos[0], atol=2e-6)
        ref = mat_to_quat(data.site_xmat[0].reshape(3, 3))
        np.testing.assert_allclose(quat[b] * np.sign(quat[b] @ ref), ref, atol=2e-6)
        np.testing.assert_allclose(jac[b], np.concatenate([jacp, jacr]), atol=5e-6)
    # IK along reachable paths (targets = FK of an interpolated joint path) agrees with mink.
    q_start = np.asarray(home) + rng.uniform(-0.3, 0.3, (4, 6)) * [1, 1, 0.1, 1, 1, 1]
    q_goal = q_start + rng.uniform(-0.4, 0.4, (4, 6)) * [1, 1, 0.1, 1, 1, 1]
    s = min_jerk(np.arange(1, 41) / 30)[None, :, None]
    pos, quat, _ = wik.site_kinematics((q_start[:, None] + s * (q_goal - q_start)[:, None]).reshape(-1, 6))
    plan = EEFPlan(pos=pos.reshape(4, 40, 3), quat=quat.reshape(4, 40, 4), gripper=np.zeros((4, 40)),
                   phase=np.zeros((4, 40), np.int8))
    w, m = wik.solve(plan, q_start), MinkIK(task).solve(plan, q_start)
    np.testing.assert_allclose(w.qpos, m.qpos, atol=JOINT_TOL)
    np.testing.assert_allclose(w.pos_err, m.pos_err, atol=1e-5)
    assert w.pos_err.max() < 5e-3 and w.rot_err.max() < 5e-3  # tracking lag of a fast path, no divergence
