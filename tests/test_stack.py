"""The `stack` scene: MJCF and task, randomized base cube (position and yaw, mirrored splits), the yaw-aware
expert succeeding in plain MuJoCo and in mujoco-warp, and the stacking predicates."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import scenes
from bindgen.expert import PHASES, fold_yaw, home_tcp
from bindgen.ik import MinkIK
from bindgen.mjsim import SceneIndex, build_model, load_model, plan_to_ctrl, rollout_mujoco
from bindgen.randomize import min_object_target_distance, sample_episodes
from bindgen.rotation import quat_mul, quat_to_mat, rotation_angle, yaw_quat
from scenes.stack.predicates import STACK_CREDIT, STACK_STAGES, cube_yaw_and_tilt, stack_outcome

TASK = scenes.get_scene("stack")
N_EPISODES = 8
SEED = 0


def _episodes(n=N_EPISODES, split="full", seed=SEED):
    params = sample_episodes(TASK, seed, np.arange(n), split=split)
    plan = TASK.expert(TASK, params)
    sol = MinkIK(TASK).solve(plan, np.tile(TASK.home_qpos, (n, 1)))
    return params, plan, sol, plan_to_ctrl(TASK, plan, sol)


@pytest.fixture(scope="module")
def episodes():
    params, plan, sol, ctrl = _episodes()
    return params, plan, sol, ctrl, rollout_mujoco(TASK, params, ctrl, plan)


def _yaw_err(yaw, target_yaw):
    return np.abs(fold_yaw(np.asarray(yaw) - np.asarray(target_yaw)))


def test_registered_with_its_base_cube():
    assert "stack" in scenes.available_scenes() and TASK.name == "stack"
    assert TASK.stages == STACK_STAGES and TASK.evaluate is stack_outcome
    model = load_model(TASK)
    idx = SceneIndex(TASK, model)  # every name the task uses resolves
    assert set(TASK.contact_pairs) >= {"left_finger_cube", "right_finger_cube", "cube_base"}
    base = idx.target_body
    geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "base_cube_geom")
    assert model.body_parentid[base] == 0 and model.body_weldid[base] == 0  # static, moved by body_pos/body_quat
    np.testing.assert_array_equal(model.body_quat[base], [1, 0, 0, 0])  # the episode's yaw replaces it
    assert model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_BOX and model.geom_bodyid[geom] == base
    np.testing.assert_allclose(model.geom_size[geom], [TASK.object_half_size] * 3)
    np.testing.assert_allclose(model.geom_pos[geom, 2] + model.geom_size[geom, 2], TASK.target_top_z)
    assert TASK.target_radius == TASK.object_half_size
    # Same arm, gripper and cameras as cube.
    cube = scenes.get_scene("cube")
    assert (TASK.home_qpos, TASK.cameras, TASK.arm_joints) == (cube.home_qpos, cube.cameras, cube.arm_joints)


@pytest.mark.parametrize("split", ["full", "left", "right"])
def test_base_cube_moves_and_turns_every_episode(split):
    n = 300
    p = sample_episodes(TASK, 1, np.arange(n), split=split)
    r, t = TASK.object_region, TASK.target_region
    assert (p.target_pos[:, 0] >= t.x[0]).all() and (p.target_pos[:, 0] <= t.x[1]).all()
    assert (np.abs(p.target_pos[:, 1]) <= t.y[1]).all() and (p.target_pos[:, 2] == 0).all()
    lo, hi = TASK.target_yaw
    assert (p.target_yaw >= -hi).all() and (p.target_yaw <= hi).all() and lo == -hi
    assert np.std(p.target_yaw) > 0.3 and np.std(p.target_pos[:, 0]) > 0.05 and np.std(p.target_pos[:, 1]) > 0.08
    d = np.linalg.norm(p.object_pos[:, :2] - p.target_pos[:, :2], axis=1)
    assert (d >= min_object_target_distance(TASK)).all() and min_object_target_distance(TASK) == 0.10
    if split == "left":
        assert (p.object_pos[:, 1] > TASK.mirror_y).all()
    if split == "right":
        assert (p.object_pos[:, 1] < TASK.mirror_y).all()
    assert (p.object_pos[:, 0] >= r.x[0]).all() and (p.object_pos[:, 0] <= r.x[1]).all()


def test_right_is_the_mirror_of_left_and_episodes_are_pure():
    left = sample_episodes(TASK, 4, np.arange(30), split="left")
    right = sample_episodes(TASK, 4, np.arange(30), split="right")
    flip = np.array([1.0, -1.0, 1.0])
    np.testing.assert_allclose(right.object_pos, left.object_pos * flip)
    np.testing.assert_allclose(right.target_pos, left.target_pos * flip)
    np.testing.assert_allclose(right.object_yaw, -left.object_yaw)
    np.testing.assert_allclose(right.target_yaw, -left.target_yaw)
    order = np.random.default_rng().permutation(30)
    shuffled = sample_episodes(TASK, 4, order, split="left")
    for k in ("object_pos", "object_yaw", "target_pos", "target_yaw", "cam_pos"):
        np.testing.assert_array_equal(getattr(shuffled, k), getattr(left, k)[order], err_msg=k)
    # A scene without target_yaw draws none: cube's targets are never turned.
    assert (sample_episodes(scenes.get_scene("cube"), 4, np.arange(30)).target_yaw == 0).all()


def test_base_cube_pose_is_set_per_episode_in_mujoco(episodes):
    params = episodes[0]
    for b in range(3):
        model, data = build_model(TASK, params, b)
        xmat = data.xmat[SceneIndex(TASK, model).target_body].reshape(3, 3)
        np.testing.assert_allclose(xmat, quat_to_mat(yaw_quat(params.target_yaw[b])), atol=1e-12)
    np.testing.assert_allclose(episodes[4].target_yaw, params.target_yaw, atol=1e-12)


def test_plan_turns_the_cube_to_the_base_cubes_yaw(episodes):
    params, plan, sol, *_ = episodes
    B = len(params)
    _, home_q = home_tcp(TASK)
    R = quat_to_mat(plan.quat)
    ang = rotation_angle(quat_to_mat(home_q)[None, None], R)
    assert ang.max() <= np.pi / 2 + 1e-9  # the smallest turn: within 90 degrees of home
    np.testing.assert_allclose(R[..., :, 2], np.broadcast_to([0, 0, -1], R.shape[:-1]), atol=1e-6)  # top-down
    rows = np.arange(B)

    def tcp_yaw(tick):  # yaw of the TCP relative to home about world z
        rel = quat_mul(plan.quat[rows, tick], home_q * np.array([1, -1, -1, -1]))
        return 2 * np.arctan2(rel[:, 3], rel[:, 0])

    close = np.argmax(plan.phase == PHASES.index("close"), axis=1)
    release = np.argmax(plan.phase == PHASES.index("release"), axis=1)
    np.testing.assert_allclose(tcp_yaw(close), fold_yaw(params.object_yaw), atol=1e-9)  # grasped along a face
    # Released with the cube's faces on the base cube's: TCP yaw = target yaw modulo a quarter turn.
    assert _yaw_err(tcp_yaw(release), params.target_yaw).max() < 1e-9
    np.testing.assert_allclose(plan.pos[rows, release - 1, :2], params.target_pos[:, :2], atol=1e-3)
    assert sol.reachable.all() and sol.pos_err.max() < 1e-3


def test_expert_stacks_in_mujoco(episodes):
    params, plan, sol, ctrl, rollout = episodes
    assert not rollout.diverged.any() and not rollout.overflow.any()
    out = TASK.evaluate(TASK, rollout)
    assert out.success.all(), {k: int(v.sum()) for k, v in out.stages.items()}
    np.testing.assert_allclose(out.progress, STACK_CREDIT["aligned"])
    final = rollout.object_pos[:, -1]
    assert np.linalg.norm(final[:, :2] - params.target_pos[:, :2], axis=1).max() < 0.006
    np.testing.assert_allclose(final[:, 2], TASK.target_top_z + TASK.object_half_size, atol=2e-3)
    yaw, tilt = cube_yaw_and_tilt(rollout.object_quat[:, -1])
    assert _yaw_err(yaw, params.target_yaw).max() < np.deg2rad(2) and tilt.max() < np.deg2rad(2)
    assert rollout.contacts[:, -1, list(TASK.contact_pairs).index("cube_base")].all()  # resting on the base


@pytest.mark.slow
def test_expert_stacks_in_mujoco_warp(episodes):
    """mujoco-warp on the CPU, the same 8 episodes: the base cube collides where each world turns it (per-world
    body_quat, static geom poses written at reset), and every episode stacks."""
    from bindgen.sim import BatchSim, SimConfig

    params, plan, sol, ctrl, ref = episodes
    sim = BatchSim(TASK, SimConfig(nworld=N_EPISODES, device="cpu", render=False))
    sim.load(params, ctrl)
    sim.simulate()
    r = sim.rollout(plan, with_images=False)
    model = load_model(TASK)
    data = mujoco.MjData(model)
    geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "base_cube_geom")
    xpos, xmat = sim.d.geom_xpos.numpy()[:, geom], sim.d.geom_xmat.numpy()[:, geom]
    for b in range(N_EPISODES):
        model.body_pos[sim.idx.target_body] = params.target_pos[b]
        model.body_quat[sim.idx.target_body] = yaw_quat(params.target_yaw[b])
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(xpos[b], data.geom_xpos[geom], atol=1e-6)
        np.testing.assert_allclose(xmat[b].reshape(9), data.geom_xmat[geom], atol=1e-6)
    np.testing.assert_allclose(r.target_yaw, params.target_yaw)
    out = TASK.evaluate(TASK, r)
    assert not r.diverged.any() and not r.overflow.any()
    assert out.success.all(), {k: int(v.sum()) for k, v in out.stages.items()}
    final = r.object_pos[:, -1]  # on the base cube, as in MuJoCo (ref)
    assert np.linalg.norm(final[:, :2] - params.target_pos[:, :2], axis=1).max() < 0.006
    np.testing.assert_allclose(final[:, 2], ref.object_pos[:, -1, 2], atol=2e-3)


def test_cube_yaw_and_tilt_on_any_face():
    rng = np.random.default_rng(0)
    yaw = rng.uniform(-np.pi, np.pi, 50)
    # The cube on a side face: a quarter turn about its x axis (or y), then a yaw about world z.
    tip_x = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    tip_y = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
    for tip in (np.array([1.0, 0, 0, 0]), tip_x, tip_y):
        got, tilt = cube_yaw_and_tilt(quat_mul(yaw_quat(yaw), np.broadcast_to(tip, (50, 4))))
        assert _yaw_err(got, yaw).max() < 1e-9 and tilt.max() < 1e-6
    small = np.array([np.cos(0.05), np.sin(0.05), 0, 0])  # tilted 0.1 rad about x
    _, tilt = cube_yaw_and_tilt(small)
    np.testing.assert_allclose(tilt, 0.1, atol=1e-9)


def _turned(rollout, angle, frames=slice(-15, None)):
    out = rollout.take(slice(None))
    out.object_quat = out.object_quat.copy()
    out.object_quat[:, frames] = quat_mul(yaw_quat(angle), out.object_quat[:, frames])
    return out


def test_predicates_need_alignment_position_and_release(episodes):
    *_, rollout = episodes
    good = rollout.take(slice(0, 3))
    assert stack_outcome(TASK, good).success.all()
    # Turned 20 degrees off the base cube's yaw: placed, never aligned, not a success.
    out = stack_outcome(TASK, _turned(good, np.deg2rad(20), slice(None)))
    assert out.stages["placed"].all() and not out.stages["aligned"].any() and not out.success.any()
    np.testing.assert_allclose(out.progress, STACK_CREDIT["placed"])
    # A quarter turn is the same cube: still aligned.
    assert stack_outcome(TASK, _turned(good, np.pi / 2, slice(None))).success.all()
    # Turned only at the end (after it was aligned): aligned reached, but the end state fails.
    out = stack_outcome(TASK, _turned(good, np.deg2rad(20)))
    assert out.stages["aligned"].all() and not out.success.any()
    held = good.take(slice(None))
    held.contacts = held.contacts.copy()
    held.contacts[:, -1, list(TASK.contact_pairs).index("left_finger_cube")] = True
    assert not stack_outcome(TASK, held).success.any()
    off = good.take(slice(None))
    off.object_pos = off.object_pos.copy()
    off.object_pos[:, -1, 0] += 0.012  # on the base, but 12 mm off center
    assert not stack_outcome(TASK, off).success.any()
    low = good.take(slice(None))
    low.object_pos = low.object_pos.copy()
    low.object_pos[:, :, 2] -= TASK.target_top_z  # at table height beside where the base cube is
    out = stack_outcome(TASK, low)
    assert not out.stages["placed"].any() and not out.success.any()
    bad = good.take(slice(None))
    bad.diverged = np.array([True, False, False])
    out = stack_outcome(TASK, bad)
    assert out.progress[0] == 0 and not out.success[0] and out.success[1:].all()
    assert list(out.stages) == list(STACK_STAGES) and (out.first_frame["aligned"][1:] > 0).all()


def test_predicates_frozen_arm_scores_zero(episodes):
    params = episodes[0].take(slice(0, 2))
    ctrl = np.zeros((2, TASK.episode_ticks, 7))
    ctrl[..., :6] = TASK.home_qpos
    ctrl[..., 6] = TASK.gripper_open
    out = stack_outcome(TASK, rollout_mujoco(TASK, params, ctrl))
    np.testing.assert_array_equal(out.progress, 0.0)
    assert not out.success.any() and not any(v.any() for v in out.stages.values())


@pytest.mark.slow
def test_closed_loop_expert_and_outputs_carry_the_stack_stages(tmp_path):
    """The expert replayed through the closed-loop evaluator (chunks, IK per chunk) stacks too; the summary,
    the episode records and a generated dataset carry stack's stages and the base cube's yaw."""
    from bindgen.dataset import load_dataset
    from bindgen.generate import GenerateConfig, generate
    from policy.evaluate import EvalConfig, Evaluator, ExpertPolicy

    with Evaluator(EvalConfig(scene="stack", n=4, device="cpu", res=(16, 16))) as ev:
        params = ev.episodes()
        res = ev.run(ExpertPolicy(TASK, params))
    s = res.summary
    assert s["scene"] == "stack" and list(s["stage_rates"]) == list(STACK_STAGES)
    assert s["success_rate"] == 1.0 and s["ik_unreachable"] == 0, res.outcome.progress
    rows = res.episodes()
    assert [r["target_yaw"] for r in rows] == pytest.approx(params.target_yaw.tolist(), abs=1e-5)
    assert set(rows[0]["stages"]) == set(STACK_STAGES)

    got = generate(GenerateConfig(scene="stack", n=2, seed=3, nworld=2, device="cpu", res=(16, 16)), tmp_path / "ds",
                   progress=False, image_workers=0, sim_procs=1)
    store = load_dataset(got.out)
    ep = store.episodes
    sampled = sample_episodes(TASK, 3, ep["bindgen/episode_seed_index"])
    np.testing.assert_allclose(ep["bindgen/target_yaw"], sampled.target_yaw)
    for stage in STACK_STAGES:
        assert ep[f"bindgen/stage/{stage}"].all(), stage
    assert "bindgen/stage/centered" not in ep and store.bindgen["scene"] == "stack"


def test_scene_task_hooks_are_validated():
    import dataclasses

    with pytest.raises(ValueError, match=r"target_yaw must be \(lo, hi\)"):
        dataclasses.replace(TASK, target_yaw=(1.0, -1.0))
    with pytest.raises(ValueError, match="min_target_distance must be positive"):
        dataclasses.replace(TASK, min_target_distance=0.0)
    with pytest.raises(ValueError, match="stages must be distinct"):
        dataclasses.replace(TASK, stages=("touched", "touched"))
