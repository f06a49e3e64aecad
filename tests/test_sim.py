"""The batched mujoco-warp simulator against plain MuJoCo, its determinism, and the render/camera link.

All on Warp's CPU device at a small image size; one simulator per configuration is shared by the tests
of this module (compiling and capturing is the expensive part).
"""

import numpy as np
import pytest

from bindgen.camera import project
from bindgen.expert import PHASES
from bindgen.generate import GenerateConfig, Generator
from bindgen.ik import MinkIK
from bindgen.mjsim import plan_to_ctrl, rollout_mujoco
from bindgen.randomize import FIXED, WIDE, sample_episodes
from bindgen.sim import BatchSim, SimConfig
from scenes import get_scene

TASK = get_scene("cube")
RES = (64, 64)

# mujoco-warp computes in float32 and MuJoCo in float64; over the first second (500 steps, the
# arm moving toward the pre-grasp pose, the cube resting on the table) they agree to well under a
# millimetre; contact-rich phases are chaotic and are not compared pointwise.
WARP_VS_MUJOCO_POS_TOL = 1e-3  # [m]
WARP_VS_MUJOCO_QPOS_TOL = 5e-3  # [rad]
COMPARE_FRAMES = 10  # frames at 10 Hz = 1 s


def _episodes(index, cameras=WIDE):
    params = sample_episodes(TASK, 11, index, cameras=cameras)
    plan = TASK.expert(TASK, params)
    ik = MinkIK(TASK).solve(plan, np.tile(TASK.home_qpos, (len(params), 1)))
    return params, plan, plan_to_ctrl(TASK, plan, ik)


@pytest.fixture(scope="module")
def sim4():
    return BatchSim(TASK, SimConfig(nworld=4, device="cpu", res=RES))


@pytest.fixture(scope="module")
def batch4(sim4):
    params, plan, ctrl = _episodes(range(4))
    sim4.load(params, ctrl)
    sim4.simulate()
    return params, plan, ctrl, sim4.rollout(plan)


def test_matches_plain_mujoco_over_first_second(batch4):
    params, plan, ctrl, r = batch4
    ref = rollout_mujoco(TASK, params, ctrl, plan, width=RES[0], height=RES[1])
    f = slice(0, COMPARE_FRAMES)
    for name, tol in [("tcp_pos", WARP_VS_MUJOCO_POS_TOL), ("object_pos", WARP_VS_MUJOCO_POS_TOL),
                      ("qpos", WARP_VS_MUJOCO_QPOS_TOL), ("gripper", WARP_VS_MUJOCO_POS_TOL)]:
        err = np.abs(getattr(r, name)[:, f] - getattr(ref, name)[:, f]).max()
        assert err < tol, f"{name}: max |warp - mujoco| = {err:.2e} over {COMPARE_FRAMES} frames"
    # Camera records agree on every frame (the wrist camera moves with the arm).
    np.testing.assert_allclose(r.intrinsics, ref.intrinsics, rtol=1e-6)
    np.testing.assert_allclose(r.extrinsics[:, f], ref.extrinsics[:, f], atol=2e-3)
    np.testing.assert_allclose(r.action, ref.action, atol=1e-6)  # float32 vs float64
    # The whole episode succeeds in both simulators (the expert is the same).
    assert TASK.evaluate(TASK, r).success.all() and TASK.evaluate(TASK, ref).success.all()
    assert not r.diverged.any() and not r.overflow.any()


def test_same_episode_whatever_nworld_and_order(batch4):
    params, plan, ctrl, r4 = batch4
    sim6 = BatchSim(TASK, SimConfig(nworld=6, device="cpu", res=RES))
    order = np.array([2, 0, 3])  # a subset, reordered, in a larger padded batch
    sim6.load(params.take(order), ctrl[order])
    sim6.simulate()
    r6 = sim6.rollout(TASK.expert(TASK, params.take(order)))
    for name in ("tcp_pos", "qpos", "object_pos", "object_quat", "gripper", "contacts", "extrinsics", "action"):
        np.testing.assert_array_equal(getattr(r6, name), getattr(r4, name)[order], err_msg=name)
    for cam in TASK.cameras.names:
        np.testing.assert_array_equal(r6.images[cam], r4.images[cam][order], err_msg=cam)


def test_per_world_cameras_differ_and_match_params(batch4):
    params, _, _, r = batch4
    T = r.extrinsics[:, 0, 0]  # scene camera, frame 0
    cam_center = -np.einsum("bji,bj->bi", T[:, :3, :3], T[:, :3, 3])
    np.testing.assert_allclose(cam_center, params.cam_pos, atol=1e-5)
    assert len(np.unique(np.round(cam_center, 4), axis=0)) == len(params)
    np.testing.assert_allclose(r.intrinsics[:, 0, 0, 1, 1], 0.5 * RES[1] / np.tan(np.radians(params.cam_fovy) / 2),
                               rtol=1e-5)
    scene = r.images[TASK.cameras.scene_camera][:, 0]
    for a in range(len(params)):
        for b in range(a):
            assert np.abs(scene[a].astype(int) - scene[b].astype(int)).mean() > 2.0


def _is_red(px):
    r, g, b = (int(c) for c in px)
    return r > 80 and r > 2.0 * g and r > 2.0 * b


def test_projection_hits_the_rendered_object(batch4):
    """BIND's core assumption: K and the extrinsics map a 3D point onto the pixel that shows it."""
    params, _, _, r = batch4
    hits, total = 0, 0
    cam = 0  # the scene camera sees the cube at frame 0 (the arm is above the table, clear of it)
    for b in range(len(params)):
        uv, depth = project(r.object_pos[b, 0], r.intrinsics[b, 0, cam].astype(float),
                            r.extrinsics[b, 0, cam].astype(float))
        assert depth > 0
        u, v = int(uv[0]), int(uv[1])
        assert 0 <= u < RES[0] and 0 <= v < RES[1]
        total += 1
        hits += _is_red(r.images["scene"][b, 0, v, u])
        # A pixel well away from the cube's projection is not cube-colored.
        far = (u + 12) % RES[0], (v + 12) % RES[1]
        assert not _is_red(r.images["scene"][b, 0, far[1], far[0]])
    assert hits == total
    # The wrist camera moves: while the hand hovers above the cube, the cube projects into the wrist
    # view and is seen there.
    descend = PHASES.index("descend")
    phase_frames = np.flatnonzero(TASK.expert(TASK, params).phase[0, :: TASK.record_every] == descend)
    f = int(phase_frames[0]) if len(phase_frames) else 20
    seen = 0
    for b in range(len(params)):
        uv, depth = project(r.object_pos[b, f], r.intrinsics[b, f, 1].astype(float),
                            r.extrinsics[b, f, 1].astype(float))
        u, v = int(uv[0]), int(uv[1])
        if depth > 0 and 0 <= u < RES[0] and 0 <= v < RES[1]:
            seen += _is_red(r.images["wrist"][b, f, v, u])
    assert seen == len(params)


def test_generator_batches_are_independent_of_nworld_and_prefetch():
    """The accepted set depends on (seed, index) only: nworld=3 and nworld=5 agree episode by episode, and so
    does nworld=3 with the next batch launched from the launcher thread while this one is consumed."""
    out = {}
    for nw, prefetch in ((3, False), (5, False), (3, True)):
        gen = Generator(GenerateConfig(n=5, seed=2, nworld=nw, device="cpu", res=(16, 16), ik_workers=1),
                        store_images=False, prefetch=prefetch)
        rows = {}
        for batch in gen.batches():
            for i, idx in enumerate(batch.params.index):
                rows[int(idx)] = batch.rollout.tcp_pos[i]
            if len(rows) >= 6:
                break
        gen.close()
        out[nw, prefetch] = rows
    for idx in range(6):
        np.testing.assert_array_equal(out[3, False][idx], out[5, False][idx], err_msg=f"episode {idx}")
        np.testing.assert_array_equal(out[3, False][idx], out[3, True][idx], err_msg=f"episode {idx}, prefetch")


def test_rollout_owns_its_arrays(sim4, batch4):
    """A rollout must survive the next batch (on the CPU, warp arrays' .numpy() aliases device memory)."""
    params, plan, ctrl, r = batch4
    before = {k: getattr(r, k).copy() for k in ("tcp_pos", "extrinsics")}
    scene = r.images["scene"].copy()
    other = _episodes(range(10, 14))
    sim4.load(other[0], other[2])
    seen = []
    sim4.simulate(on_frame=seen.append)  # the progress bar's hook: frames done, one call per frame
    assert seen == list(range(1, TASK.n_frames + 1))
    for k, v in before.items():
        np.testing.assert_array_equal(getattr(r, k), v, err_msg=k)
    np.testing.assert_array_equal(r.images["scene"], scene)


# MuJoCo's rasterizer and mujoco-warp's ray tracer shade a little differently (measured: 2.7 levels mean at
# 64 x 64); the same frame seen from another episode's camera differs by 15-27 levels.
RENDERER_MEAN_ABS_TOL = 8.0  # [0-255 levels], mean over the image


def test_mujoco_renderer_sees_what_the_warp_renderer_sees(batch4):
    """The plain-MuJoCo reference renders the same camera views (the baseline in bench/baseline_mujoco.py)."""
    params, plan, ctrl, r = batch4
    try:
        ref = rollout_mujoco(TASK, params.take([0]), ctrl[:1], plan, width=RES[0], height=RES[1], render=True)
    except Exception as e:  # no OpenGL backend on this machine
        pytest.skip(f"MuJoCo's renderer is not available here: {e}")
    assert set(ref.images) == set(TASK.cameras.names)
    for name in TASK.cameras.names:
        assert ref.images[name].shape == (1, TASK.n_frames, RES[1], RES[0], 3)
        diff = np.abs(ref.images[name][0, 0].astype(float) - r.images[name][0, 0].astype(float)).mean()
        assert diff < RENDERER_MEAN_ABS_TOL, f"{name}: mean |mujoco - warp| = {diff:.1f} levels"
    uv, _ = project(r.object_pos[0, 0], r.intrinsics[0, 0, 0].astype(float), r.extrinsics[0, 0, 0].astype(float))
    assert _is_red(ref.images["scene"][0, 0, int(uv[1]), int(uv[0])])
    # The frames differ over time (the renderer follows the state, not a cached first frame).
    assert np.abs(ref.images["wrist"][0, 0].astype(float) - ref.images["wrist"][0, -1].astype(float)).mean() > 2.0


def _is_green(px):
    r, g, b = (int(c) for c in px)
    return g > r + 60 and g > b + 40


def test_target_is_placed_per_world_in_physics_and_images():
    """mujoco-warp computes static geom poses once (put_data) and kinematics never updates them; the
    plate, a static body moved per world through body_pos, must still collide and render where each
    episode puts it. Reference: MuJoCo C's geom poses for the same body_pos."""
    import mujoco

    from bindgen.mjsim import load_model

    task, n = get_scene("cube_relative"), 4
    params = sample_episodes(task, 0, np.arange(n), split="right", cameras=FIXED)
    plan = task.expert(task, params)
    ctrl = plan_to_ctrl(task, plan, MinkIK(task).solve(plan, np.tile(task.home_qpos, (n, 1))))
    sim = BatchSim(task, SimConfig(nworld=n, device="cpu", res=RES))
    sim.load(params, ctrl)
    sim.simulate()
    r = sim.rollout(plan)
    model = load_model(task)
    data = mujoco.MjData(model)
    geoms = np.flatnonzero(model.geom_bodyid == sim.idx.target_body)
    xpos, xmat = sim.d.geom_xpos.numpy()[:, geoms], sim.d.geom_xmat.numpy()[:, geoms]
    assert np.ptp(xpos[:, 0, :2], axis=0).min() > 0.05  # the worlds' plates really are apart
    for b in range(n):
        model.body_pos[sim.idx.target_body] = params.target_pos[b]
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(xpos[b], data.geom_xpos[geoms], atol=1e-6)
        np.testing.assert_allclose(xmat[b].reshape(len(geoms), 9), data.geom_xmat[geoms], atol=1e-6)
    # The cube comes to rest on each world's plate, not on the table where the nominal plate would be.
    assert task.evaluate(task, r).success.all()
    np.testing.assert_allclose(r.object_pos[:, -1, 2], task.target_top_z + task.object_half_size, atol=2e-3)
    # And each world renders its plate where it is: the projected plate center is plate-green in frame 0.
    for b in range(n):
        top = params.target_pos[b] + np.array([0.0, 0.0, task.target_top_z])
        uv, _ = project(top, r.intrinsics[b, 0, 0].astype(float), r.extrinsics[b, 0, 0].astype(float))
        assert _is_green(r.images["scene"][b, 0, int(uv[1]), int(uv[0])]), (b, uv)


def test_static_targets_that_cannot_be_placed_per_world_are_refused():
    import mujoco

    from bindgen.errors import ConfigError
    from bindgen.sim import _static_target_geoms

    def compiled(edit):
        spec = mujoco.MjSpec.from_file(str(TASK.mjcf))
        edit(spec)
        m = spec.compile()
        return m, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "plate")

    m, plate = compiled(lambda s: None)
    np.testing.assert_array_equal(_static_target_geoms(TASK, m, plate).numpy(), np.flatnonzero(m.geom_bodyid == plate))
    m, plate = compiled(lambda s: s.body("plate").add_body(name="rim").add_geom(
        type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0]))
    with pytest.raises(ConfigError, match=r"bodies with geoms below it \['rim'\]"):
        _static_target_geoms(TASK, m, plate)

    def nest(s):  # the plate moved under a static stand body
        stand = s.worldbody.add_body(name="stand", pos=[0.1, 0, 0])
        stand.add_body(name="plate2").add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.06, 0.005, 0])
    m, _ = compiled(nest)
    with pytest.raises(ConfigError, match="must be a child of the world body"):
        _static_target_geoms(TASK, m, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "plate2"))


def _cuda() -> bool:
    import warp as wp

    return wp.get_cuda_device_count() > 0


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if _cuda() else []))
def test_device_image_histograms_equal_the_host_counts(sim4, device):
    """rollout(image_hist=True): the per-episode, per-channel value counts the kernel makes on the device are
    exactly those of the frames that come to the host (what the dataset writer's image stats count)."""
    from bindgen.dataset import channel_histograms

    if device != "cpu":
        sim4 = BatchSim(TASK, SimConfig(nworld=4, device=device, res=RES))
    params, plan, ctrl = _episodes(range(20, 24))
    sim4.load(params, ctrl)
    sim4.simulate()
    r = sim4.rollout(plan, image_hist=True)
    assert set(r.image_hist) == set(r.images) == set(TASK.cameras.names)
    for cam, frames in r.images.items():
        h = r.image_hist[cam]
        assert h.shape == (4, 3, 256) and h.dtype == np.int64
        for b in range(4):
            np.testing.assert_array_equal(h[b], channel_histograms(frames[b]), err_msg=f"{cam} {b}")
        assert (h > 0).sum() > 4 * 3 * 8  # real frames: many distinct values, not one background run
    assert sim4.rollout(plan).image_hist == {}  # off by default


def test_stepping_tick_by_tick_is_stepping_frame_by_frame(sim4, batch4):
    """act_tick x record_every (commands from set_ctrl_tick) = act (set_ctrl), bit for bit; tcp_now is the TCP the
    next frame records; observing between frames is refused."""
    from bindgen.errors import ConfigError

    params, plan, ctrl, ref = batch4
    R, frames = TASK.record_every, 12
    sim4.load(params)
    sim4.reset()
    for f in range(frames):
        sim4.observe()
        np.testing.assert_allclose(sim4.tcp_now(), sim4.rollout(with_images=False).tcp_pos[:, f], atol=1e-6)
        for j in range(R):
            sim4.set_ctrl_tick(ctrl[:, f * R + j])
            sim4.act_tick()
            if f == 0 and j == 0:
                with pytest.raises(ConfigError, match="observe at tick 1, between frames"):
                    sim4.observe()
                with pytest.raises(ConfigError, match="act at tick 1, between frames"):
                    sim4.act()
        assert sim4.frame == f + 1 and sim4.ticks == (f + 1) * R
    sim4.observe()
    got = sim4.rollout(with_images=False)
    for name in ("tcp_pos", "qpos", "object_pos", "contacts"):
        np.testing.assert_array_equal(getattr(got, name)[:, :frames + 1], getattr(ref, name)[:, :frames + 1], name)
    with pytest.raises(ConfigError, match=r"set_ctrl_tick expects shape \(4, "):
        sim4.set_ctrl_tick(ctrl[:2, 0])
