"""Randomization: purity in (seed, index), splits, camera distributions and the held-out grid."""

import numpy as np
import pytest

from bindgen.camera import extrinsics_from_mujoco, project
from bindgen.errors import ConfigError, UnknownChoiceError
from bindgen.randomize import (
    FIXED,
    GRID_SIZE,
    HELDOUT,
    NAMED_CAMERAS,
    VIEWGRID,
    WIDE,
    CameraDistribution,
    camera_label,
    camera_record,
    camera_spec,
    grid_viewpoints,
    min_object_target_distance,
    sample_episodes,
)
from bindgen.rotation import quat_to_mat
from scenes import get_scene

TASK = get_scene("cube")
ANGLE_TOL = 1e-9


def _fields(p):
    return {k: getattr(p, k) for k in ("object_pos", "object_yaw", "target_pos", "cam_pos", "cam_quat", "cam_fovy",
                                        "approach_height", "speed")}


@pytest.mark.parametrize("cameras", [FIXED, WIDE, VIEWGRID, HELDOUT], ids=list(NAMED_CAMERAS))
def test_episode_is_pure_function_of_seed_and_index(cameras):
    full = sample_episodes(TASK, 7, range(40), cameras=cameras, split="full")
    order = np.random.default_rng().permutation(40)  # fresh order every run
    shuffled = sample_episodes(TASK, 7, order, cameras=cameras, split="full")
    for k, v in _fields(full).items():
        np.testing.assert_array_equal(getattr(shuffled, k), v[order], err_msg=k)
    # Batch boundaries do not matter either.
    parts = [sample_episodes(TASK, 7, range(a, b), cameras=cameras) for a, b in [(0, 3), (3, 17), (17, 40)]]
    for k, v in _fields(full).items():
        np.testing.assert_array_equal(np.concatenate([getattr(p, k) for p in parts]), v, err_msg=k)
    other_seed = sample_episodes(TASK, 8, range(40), cameras=cameras)
    assert not np.allclose(other_seed.object_pos, full.object_pos)


def test_factors_use_independent_streams():
    a = sample_episodes(TASK, 3, range(20), cameras=FIXED)
    b = sample_episodes(TASK, 3, range(20), cameras=WIDE)
    np.testing.assert_array_equal(a.object_pos, b.object_pos)
    np.testing.assert_array_equal(a.speed, b.speed)
    assert not np.allclose(a.cam_pos, b.cam_pos)


@pytest.mark.parametrize("scene", ["cube", "cube_relative"])
def test_splits_and_mirror(scene):
    n = 200
    task = get_scene(scene)
    full = sample_episodes(task, 1, range(n), split="full")
    left = sample_episodes(task, 1, range(n), split="left")
    right = sample_episodes(task, 1, range(n), split="right")
    r, m = task.object_region, task.mirror_y
    for p in (full, left, right):
        assert (p.object_pos[:, 0] >= r.x[0]).all() and (p.object_pos[:, 0] <= r.x[1]).all()
        assert (p.object_pos[:, 1] >= r.y[0]).all() and (p.object_pos[:, 1] <= r.y[1]).all()
        d = np.linalg.norm(p.object_pos[:, :2] - p.target_pos[:, :2], axis=1)
        assert (d >= min_object_target_distance(task) - 1e-12).all()
        np.testing.assert_allclose(p.object_pos[:, 2], task.object_half_size)
    assert (left.object_pos[:, 1] > m).all()
    assert (right.object_pos[:, 1] < m).all()
    assert (full.object_pos[:, 1] > m).any() and (full.object_pos[:, 1] < m).any()
    np.testing.assert_allclose(right.object_pos[:, 1], 2 * m - left.object_pos[:, 1])
    np.testing.assert_allclose(right.object_pos[:, 0], left.object_pos[:, 0])
    np.testing.assert_allclose(right.object_yaw, -left.object_yaw)
    np.testing.assert_allclose(right.target_pos[:, 1], 2 * m - left.target_pos[:, 1])


def test_relative_target_follows_the_object():
    """cube_relative: target = object + an offset in target_offset, in every split; the plain cube scene
    keeps its fixed plate, drawn from the same per-episode stream (its datasets do not change)."""
    rel, cube = get_scene("cube_relative"), TASK
    off = rel.target_offset
    for split in ("full", "left", "right"):
        p = sample_episodes(rel, 4, range(300), split=split)
        d = p.target_pos[:, :2] - p.object_pos[:, :2]
        if split == "right":  # mirrored with the object: the y offset flips sign
            d[:, 1] *= -1
        assert (d[:, 0] >= off.x[0]).all() and (d[:, 0] <= off.x[1]).all()
        assert (d[:, 1] >= off.y[0]).all() and (d[:, 1] <= off.y[1]).all()
        assert d[:, 0].std() > 0.005 and d[:, 1].std() > 0.01  # drawn, not constant
        np.testing.assert_array_equal(p.target_pos[:, 2], 0.0)
    q = sample_episodes(cube, 4, range(300), split="full")
    np.testing.assert_array_equal(q.object_pos, sample_episodes(rel, 4, range(300), split="full").object_pos)
    np.testing.assert_array_equal(q.target_pos[:, :2], np.tile([0.28, 0.0], (300, 1)))


def test_relative_target_too_close_is_rejected():
    import dataclasses

    from bindgen.types import Region

    bad = dataclasses.replace(get_scene("cube_relative"), target_offset=Region(x=(-0.05, 0.05), y=(0.0, 0.0)))
    with pytest.raises(ConfigError, match=r"target_offset .* must keep at least 0\.108 m"):
        sample_episodes(bad, 0, range(3))


def _look_at_error(p):
    """Angle between each camera's optical axis and the direction to the rig's look-at point."""
    R = quat_to_mat(p.cam_quat)
    axis = -R[:, :, 2]
    to = np.asarray(TASK.cameras.look_at) - p.cam_pos
    to /= np.linalg.norm(to, axis=1, keepdims=True)
    return np.arccos(np.clip(np.sum(axis * to, 1), -1, 1))


def test_fixed_camera_is_the_nominal_rig():
    p = sample_episodes(TASK, 0, range(5), cameras=FIXED)
    assert np.ptp(p.cam_pos, axis=0).max() == 0 and np.ptp(p.cam_quat, axis=0).max() == 0
    rig = TASK.cameras
    np.testing.assert_allclose(np.linalg.norm(p.cam_pos - rig.look_at, axis=1), rig.distance)
    np.testing.assert_allclose(p.cam_fovy, rig.fovy_deg)
    assert _look_at_error(p).max() < ANGLE_TOL


def test_grid_has_196_distinct_viewpoints_that_see_the_workspace():
    az, el = grid_viewpoints()
    assert az.shape == (GRID_SIZE * GRID_SIZE,) and len(set(zip(az, el, strict=False))) == 196
    p = sample_episodes(TASK, 0, range(196), cameras=VIEWGRID)
    assert len(np.unique(np.round(p.cam_pos, 9), axis=0)) == 196
    assert _look_at_error(p).max() < 1e-6
    # The look-at point projects to the image center, and the workspace corners are in view.
    from bindgen.camera import intrinsics_from_fovy

    K = intrinsics_from_fovy(p.cam_fovy, 128, 128)
    T = extrinsics_from_mujoco(p.cam_pos, quat_to_mat(p.cam_quat))
    uv, depth = project(np.broadcast_to(TASK.cameras.look_at, (196, 3)), K, T)
    np.testing.assert_allclose(uv, 64.0, atol=1e-6)
    r = TASK.object_region
    for x in r.x:
        for y in r.y:
            uv, depth = project(np.broadcast_to([x, y, 0.0], (196, 3)), K, T)
            assert (depth > 0).all() and (uv >= 0).all() and (uv <= 128).all()
    # Episode i takes cell i mod 196.
    q = sample_episodes(TASK, 5, [3, 199], cameras=VIEWGRID)
    np.testing.assert_allclose(q.cam_pos[0], q.cam_pos[1])


def test_old_name_grid_is_the_viewgrid_with_one_deprecation_line(capsys):
    """`cameras=grid` was renamed `viewgrid` (BIND's pixel grid is `pixel_grid`); read for one more release."""
    import bindgen.randomize as randomize

    randomize._told_old_names.clear()
    old = sample_episodes(TASK, 5, range(4), cameras=camera_spec("grid"))
    assert camera_spec("grid") is VIEWGRID
    new = sample_episodes(TASK, 5, range(4), cameras=VIEWGRID)
    np.testing.assert_array_equal(old.cam_pos, new.cam_pos)
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["cameras=grid is deprecated and goes in the next release; use cameras=viewgrid"], err


def test_wide_within_ranges_and_heldout_outside():
    p = sample_episodes(TASK, 0, range(300), cameras=WIDE)
    rig = TASK.cameras
    off = p.cam_pos - rig.look_at
    dist = np.linalg.norm(off, axis=1)
    assert (dist >= rig.distance * WIDE.distance_scale[0] - 0.1).all()
    assert (p.cam_fovy >= WIDE.fovy_deg[0]).all() and (p.cam_fovy <= WIDE.fovy_deg[1]).all()
    assert np.ptp(p.cam_fovy) > 5.0
    h = sample_episodes(TASK, 0, range(300), cameras=HELDOUT)
    off = h.cam_pos - np.asarray(rig.look_at)
    el = np.degrees(np.arcsin(off[:, 2] / np.linalg.norm(off, axis=1)))
    az = np.degrees(np.arctan2(off[:, 1], off[:, 0])) - rig.azimuth_deg
    az = (az + 180) % 360 - 180
    outside = (np.abs(az) > WIDE.azimuth_deg[1] + 1e-6) | (el < WIDE.elevation_deg[0]) | (el > WIDE.elevation_deg[1])
    assert outside.all()


def test_curriculum_scaling():
    half = WIDE.scaled(0.5, task=TASK)
    assert half.azimuth_deg == (-30.0, 30.0)
    assert WIDE.scaled(0.0, task=TASK).azimuth_deg == (0.0, 0.0)
    p0 = sample_episodes(TASK, 0, range(4), cameras=WIDE.scaled(0.0, task=TASK))
    pf = sample_episodes(TASK, 0, range(4), cameras=FIXED)
    np.testing.assert_allclose(p0.cam_pos, pf.cam_pos, atol=1e-12)
    with pytest.raises(ConfigError, match="alpha"):
        WIDE.scaled(1.5, task=TASK)


def test_bad_inputs():
    with pytest.raises(UnknownChoiceError, match="left, right"):
        sample_episodes(TASK, 0, range(2), split="middle")
    with pytest.raises(UnknownChoiceError, match="fixed, heldout, viewgrid, wide"):
        camera_spec("orbit")
    with pytest.raises(ConfigError, match="got int 3"):
        camera_spec(3)
    with pytest.raises(ConfigError, match="resolve a name with bindgen.randomize.camera_spec"):
        sample_episodes(TASK, 0, range(2), cameras="wide")  # a name is resolved where it enters, not here
    with pytest.raises(ConfigError, match="seed"):
        sample_episodes(TASK, -1, range(2))
    with pytest.raises(ConfigError, match="lo <= hi"):
        CameraDistribution(azimuth_deg=(10.0, -10.0))


def test_camera_mixture_follows_weights_and_components():
    from bindgen.randomize import CameraMixture, cell_center, viewpoint_cells

    cells = viewpoint_cells(2, 3)
    assert len(cells) == 6
    az_edges = sorted({c.azimuth_deg for c in cells})
    assert az_edges[0][0] == WIDE.azimuth_deg[0] and az_edges[-1][1] == WIDE.azimuth_deg[1]
    mix = CameraMixture(tuple(cells), (0.0, 0.0, 3.0, 0.0, 1.0, 0.0))
    idx = np.arange(400)
    comp = mix.component_of(4, idx)
    assert set(np.unique(comp)) == {2, 4}
    assert 0.65 < np.mean(comp == 2) < 0.85  # 3 : 1
    p = sample_episodes(TASK, 4, idx, cameras=mix)
    off = p.cam_pos - np.asarray(TASK.cameras.look_at)
    el = np.degrees(np.arcsin(off[:, 2] / np.linalg.norm(off, axis=1)))
    for k in (2, 4):  # each camera lies in its component's elevation band (look-at jitter aside)
        lo, hi = cells[k].elevation_deg
        assert (el[comp == k] > lo - 3).all() and (el[comp == k] < hi + 3).all()
    # Pure in (seed, index): the same episodes in another order.
    q = sample_episodes(TASK, 4, idx[::-1], cameras=mix)
    np.testing.assert_array_equal(q.cam_pos, p.cam_pos[::-1])
    c = cell_center(cells[0])
    assert c.azimuth_deg[0] == c.azimuth_deg[1] == np.mean(cells[0].azimuth_deg)
    with pytest.raises(ConfigError, match="one weight per component"):
        CameraMixture(tuple(cells), (1.0,))
    with pytest.raises(ConfigError, match="not all 0"):
        CameraMixture(tuple(cells[:2]), (0.0, 0.0))


def test_camera_specs_resolve_once_and_record_by_name():
    """A name resolves to its spec (a spec to itself); configs record a named spec by name (a distribution
    equal to a named one included), any other by its fields."""
    for name, spec in NAMED_CAMERAS.items():
        assert camera_spec(name) is spec and camera_spec(spec) is spec
        assert camera_label(spec) == name and camera_record(spec) == name
    assert camera_label(CameraDistribution()) == "fixed" and camera_record(WIDE.scaled(1.0, task=TASK)) == "wide"
    half = WIDE.scaled(0.5, task=TASK)
    assert camera_label(half) == "custom"
    assert CameraDistribution(**{k: tuple(v) if isinstance(v, list) else v
                                 for k, v in camera_record(half).items()}) == half
