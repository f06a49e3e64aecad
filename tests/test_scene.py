"""The cube scene: MJCF compiles, required names exist, physics set-up, registry, camera rig."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from cube_episodes import nominal_camera, sample_params

import scenes
from bindgen.camera import extrinsics_from_mujoco, intrinsics_from_fovy, project
from bindgen.errors import UnknownChoiceError
from bindgen.expert import home_tcp
from bindgen.mjsim import SceneIndex, build_model, initial_ctrl
from bindgen.types import SceneTask

TASK = scenes.get_scene("cube")
J, B, G, S, C, A = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM,
                    mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_CAMERA, mujoco.mjtObj.mjOBJ_ACTUATOR)


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(str(TASK.mjcf))


def _id(model, kind, name):
    i = mujoco.mj_name2id(model, kind, name)
    assert i >= 0, f"{name} missing"
    return i


def test_registry():
    assert {"cube", "cube_relative"} <= set(scenes.available_scenes())
    assert isinstance(TASK, SceneTask) and TASK.name == "cube"
    assert scenes.get_scene("cube") is TASK
    with pytest.raises(UnknownChoiceError) as err:
        scenes.get_scene("sphere")
    assert "sphere" in str(err.value) and "cube" in str(err.value)
    assert err.value.choices == scenes.available_scenes()


def test_required_names(model):
    for j in [f"joint{i}" for i in range(1, 7)]:
        assert model.jnt_type[_id(model, J, j)] == mujoco.mjtJoint.mjJNT_HINGE
    for j in ("finger_left", "finger_right"):
        assert model.jnt_type[_id(model, J, j)] == mujoco.mjtJoint.mjJNT_SLIDE
    for k, a in enumerate([f"act{i}" for i in range(1, 7)]):
        i = _id(model, A, a)
        assert model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
        assert model.actuator_trnid[i, 0] == _id(model, J, f"joint{k + 1}")
        assert model.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_AFFINE  # position servo
    assert model.nu == 7 and _id(model, A, "gripper") >= 0
    assert model.jnt_type[_id(model, J, "cube_free")] == mujoco.mjtJoint.mjJNT_FREE
    cube = _id(model, G, "cube_geom")
    assert model.geom_bodyid[cube] == _id(model, B, "cube")
    np.testing.assert_allclose(model.geom_size[cube], [0.02] * 3)
    assert TASK.object_half_size == 0.02
    plate = _id(model, G, "plate_geom")
    assert model.geom_type[plate] == mujoco.mjtGeom.mjGEOM_CYLINDER
    assert model.geom_bodyid[plate] == _id(model, B, "plate") and model.body_parentid[_id(model, B, "plate")] == 0
    assert model.body_jntnum[_id(model, B, "plate")] == 0  # static: moved through body_pos
    np.testing.assert_allclose(model.geom_size[plate, 0], TASK.target_radius)
    np.testing.assert_allclose(model.geom_pos[plate, 2] + model.geom_size[plate, 1], TASK.target_top_z)
    _id(model, S, "tcp")
    scene_cam = _id(model, C, "scene")
    assert model.cam_bodyid[scene_cam] == 0 and model.cam_mode[scene_cam] == mujoco.mjtCamLight.mjCAMLIGHT_FIXED
    wrist = _id(model, C, "wrist")
    assert model.cam_bodyid[wrist] == _id(model, B, "hand")
    assert not (model.geom_type == mujoco.mjtGeom.mjGEOM_MESH).any() and model.nmesh == 0
    assert model.nlight >= 1
    # Every name the task refers to resolves (SceneIndex raises otherwise).
    idx = SceneIndex(TASK, model)
    assert idx.n_pairs == len(TASK.contact_pairs)
    assert {"left_finger_cube", "right_finger_cube"} <= set(TASK.contact_pairs)


def test_timing(model):
    assert model.opt.timestep == 0.002 and TASK.control_dt == 0.02
    assert TASK.record_every == 5 and TASK.episode_ticks == 400 and TASK.fps == 10.0
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and model.opt.impratio == 10


def _can_collide(model, g1, g2):
    return bool((model.geom_contype[g1] & model.geom_conaffinity[g2]) or
                (model.geom_contype[g2] & model.geom_conaffinity[g1]))


def test_collision_filter(model):
    g = {n: _id(model, G, n) for n in ("cube_geom", "finger_left_geom", "finger_right_geom", "palm", "table",
                                       "plate_geom", "floor")}
    colliders = set(g.values())
    for i in range(model.ngeom):
        if i not in colliders:
            assert model.geom_contype[i] == 0 and model.geom_conaffinity[i] == 0, model.geom(i).name
    assert not _can_collide(model, g["finger_left_geom"], g["finger_right_geom"])
    for other in ("finger_left_geom", "finger_right_geom", "palm", "table", "plate_geom", "floor"):
        assert _can_collide(model, g["cube_geom"], g[other]), other
    for env in ("table", "plate_geom", "floor"):
        assert _can_collide(model, g["finger_left_geom"], g[env]), env
    for k in ("cube_geom", "finger_left_geom", "finger_right_geom"):
        assert model.geom_condim[g[k]] == 4 and model.geom_friction[g[k], 0] == 1.5


def test_home_pose_is_top_down(model):
    qadr = [model.jnt_qposadr[_id(model, J, n)] for n in TASK.arm_joints]
    lo, hi = model.jnt_range[[_id(model, J, n) for n in TASK.arm_joints]].T
    assert np.all((lo < TASK.home_qpos) & (np.asarray(TASK.home_qpos) < hi))
    data = mujoco.MjData(model)
    data.qpos[qadr] = TASK.home_qpos
    mujoco.mj_kinematics(model, data)
    rot = data.site("tcp").xmat.reshape(3, 3)
    np.testing.assert_allclose(rot[:, 2], [0, 0, -1], atol=1e-3)  # TCP z points down
    np.testing.assert_allclose(np.abs(rot[:, 1]), [0, 1, 0], atol=1e-3)  # fingers close along world y
    pos, _ = home_tcp(TASK)
    np.testing.assert_allclose(pos, data.site("tcp").xpos)
    assert 0.15 < pos[2] < 0.35 and TASK.object_region.x[0] - 0.1 < pos[0] < TASK.object_region.x[1]


def test_object_region_never_overlaps_target():
    r, t = TASK.object_region, TASK.target_region
    # Closest object position to any target position (both axis-aligned boxes).
    dx = max(0.0, r.x[0] - t.x[1], t.x[0] - r.x[1])
    dy = max(0.0, r.y[0] - t.y[1], t.y[0] - r.y[1])
    assert np.hypot(dx, dy) >= TASK.target_radius + np.sqrt(2) * TASK.object_half_size + 0.02
    assert r.y[0] < TASK.mirror_y < r.y[1] and t.y[0] <= TASK.mirror_y <= t.y[1]
    assert np.isclose(r.y[0] + r.y[1], 2 * TASK.mirror_y)  # left and right halves mirror each other


def test_mujoco_warp_supports_the_model(model):
    mjw = pytest.importorskip("mujoco_warp")
    import warp as wp

    with wp.ScopedDevice("cpu"):
        m = mjw.put_model(model)
        d = mjw.put_data(model, mujoco.MjData(model), nworld=2, nconmax=16, njmax=64)
    assert m.nq == model.nq and d.qpos.shape == (2, model.nq)


def test_gripper_coupling_and_opening():
    """One actuator drives both fingers symmetrically; its ctrl is the opening [m]."""
    model, data = build_model(TASK)
    idx = SceneIndex(TASK, model)
    for command in (TASK.gripper_closed, 0.05, TASK.gripper_open):
        data.ctrl[:] = initial_ctrl(TASK, model)
        data.ctrl[idx.ctrl_gripper] = command
        for _ in range(500):
            mujoco.mj_step(model, data)
        left, right = data.qpos[idx.finger_qadr]
        assert abs(left - right) < 1e-3
        assert abs(left + right - command) < 2e-3, (command, left + right)


def test_nominal_camera_sees_the_workspace():
    params = sample_params(TASK, 1)
    pos, quat, fovy = nominal_camera(TASK)
    np.testing.assert_allclose(params.cam_pos[0], pos)
    model, data = build_model(TASK, params, 0)
    idx = SceneIndex(TASK, model)
    W = H = 128
    K = intrinsics_from_fovy(fovy, W, H)
    T = extrinsics_from_mujoco(data.cam_xpos[idx.scene_cam], data.cam_xmat[idx.scene_cam])
    r, t = TASK.object_region, TASK.target_region
    points = [(x, y, z) for x in r.x for y in r.y for z in (0.0, 0.04)]
    points += [(t.x[0] + dx, t.y[0] + dy, 0.01) for dx in (-0.06, 0.06) for dy in (-0.06, 0.06)]
    points += [tuple(home_tcp(TASK)[0] + [0, 0, 0.08])]
    uv, depth = project(np.array(points), K, T)
    assert (depth > 0).all()
    assert ((uv > 4) & (uv < W - 4)).all(), uv


def test_wrist_camera_sees_the_object_below_the_tcp():
    params = sample_params(TASK, 1)
    model, data = build_model(TASK, params, 0)
    idx = SceneIndex(TASK, model)
    wrist = int(idx.cams[1])
    K = intrinsics_from_fovy(model.cam_fovy[wrist], 128, 128)
    T = extrinsics_from_mujoco(data.cam_xpos[wrist], data.cam_xmat[wrist])
    tcp = data.site_xpos[idx.tcp_site]
    for height in (0.14, 0.08, 0.02):  # approaching: cube center this far below the TCP
        uv, depth = project(tcp - [0, 0, height], K, T)
        assert depth > 0 and ((uv > 8) & (uv < 120)).all(), (height, uv)
