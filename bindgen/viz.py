"""Rerun logging of generated episodes and, later, of policy rollouts.

`import rerun` happens inside the functions, so bindgen imports and runs without rerun.

Entity layout (world = robot base frame, Z up)::

    world                                    ViewCoordinates RIGHT_HAND_Z_UP (static)
    world/episode_<seed index>/tcp           Points3D: the TCP at the current frame
    world/episode_<i>/tcp/trajectory         LineStrips3D: the whole TCP path (static)
    world/episode_<i>/object                 Transform3D per frame (object pose)
    world/episode_<i>/object/box             Boxes3D (static, the cube in its own frame)
    world/episode_<i>/target                 Cylinders3D (static, the plate top)
    world/episode_<i>/cameras/<cam>          Transform3D per frame: camera-to-world (the wrist moves)
    world/episode_<i>/cameras/<cam>/image    Pinhole (K, image size, RDF = OpenCV) + Image per frame
    plots/episode_<i>/gripper                Scalars: gripper opening [m]
    world/policy/candidates                  Points3D colored by probability (`log_candidates`)
    world/policy/trajectories/<name>         LineStrips3D (`log_trajectory`)

Timelines: `step` (recorded frame index) and `time` (duration f / fps [s]).

Rerun's Pinhole maps camera points to image coordinates with the same K as `bindgen.camera`
(pixel (i, j) covers [i, i+1) x [j, j+1)); the viewer's half-pixel convention may differ by 0.5 px.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bindgen.errors import BindgenError, ShapeError
from bindgen.types import EpisodeParams, Outcome, Rollout, SceneTask, as_path

if TYPE_CHECKING:
    import rerun as rr

WORLD = "world"
POLICY = "world/policy"

# Viridis anchors (matplotlib's colormap at 0, 0.25, 0.5, 0.75, 1), RGB.
_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)


def episode_entity(seed_index: int) -> str:
    """Entity path of an episode's subtree."""
    return f"{WORLD}/episode_{int(seed_index):06d}"


def _rerun():
    try:
        import rerun
    except ImportError:
        raise BindgenError("rerun logging needs the rerun-sdk package (pip install 'rerun-sdk>=0.41,<0.42')") from None
    return rerun


def open_recording(path: str | Path, application_id: str = "bindgen", recording_id: str | None = None):
    """A rerun recording stream that writes to `path` (.rrd).

    Call `rec.disconnect()` (or use `closing_recording`) to finish the file.
    """
    rr = _rerun()
    path = as_path(path)
    if path.suffix != ".rrd":
        raise BindgenError(f"rerun output must be a .rrd file, got {str(path)!r}")
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.save(path)
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def camera_to_world(extrinsics: np.ndarray) -> np.ndarray:
    """Inverse of world-to-camera rigid transforms (..., 4, 4)."""
    T = np.asarray(extrinsics, dtype=np.float64)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros(T.shape)
    out[..., :3, :3] = R
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


def probability_colors(probs: np.ndarray) -> np.ndarray:
    """RGBA uint8 colors (V, 4) for probabilities (V,), viridis over [0, max(probs)].

    Zero-probability points are transparent-ish (alpha 40) so the mass stands out.
    """
    p = np.asarray(probs, dtype=np.float64).reshape(-1)
    if p.size == 0:
        return np.zeros((0, 4), dtype=np.uint8)
    top = p.max()
    x = np.clip(p / top, 0.0, 1.0) if top > 0 else np.zeros_like(p)
    pos = x * (len(_VIRIDIS) - 1)
    lo = np.minimum(pos.astype(int), len(_VIRIDIS) - 2)
    frac = (pos - lo)[:, None]
    rgb = _VIRIDIS[lo] * (1 - frac) + _VIRIDIS[lo + 1] * frac
    alpha = 40 + 215 * x
    return np.concatenate([rgb, alpha[:, None]], -1).round().astype(np.uint8)


def log_episode(rec: rr.RecordingStream, task: SceneTask, rollout: Rollout, row: int, *,
                seed_index: int | None = None, outcome: Outcome | None = None, jpeg_quality: int | None = None) -> str:
    """Logs one episode (row `row` of a batch) into `rec`; returns its entity path.

    Args:
        rec: Recording stream (see `open_recording`).
        task: The scene task (cameras, fps, object and target sizes).
        rollout: The batch.
        row: Episode row in the batch.
        seed_index: Episode index used in the entity path (default: `row`).
        outcome: If given, the episode's progress and success are logged as text.
        jpeg_quality: Log images JPEG-compressed at this quality (None: raw, lossless).
    """
    rr = _rerun()
    ent = episode_entity(row if seed_index is None else seed_index)
    cams = task.cameras.names
    t = rollout.tcp_pos.shape[1]
    tcp = np.asarray(rollout.tcp_pos[row], dtype=np.float64)
    h = float(task.object_half_size)
    rec.log(f"{ent}/tcp/trajectory", rr.LineStrips3D([tcp], colors=[[255, 140, 0]], radii=0.002), static=True)
    rec.log(f"{ent}/object/box", rr.Boxes3D(half_sizes=[[h, h, h]], colors=[[200, 40, 40]],
                                            fill_mode="solid"), static=True)
    target = np.asarray(rollout.target_pos[row], dtype=np.float64)
    rec.log(f"{ent}/target", rr.Cylinders3D(lengths=[0.004], radii=[task.target_radius],
                                            centers=[[target[0], target[1], task.target_top_z - 0.002]],
                                            colors=[[60, 120, 220]]), static=True)
    if outcome is not None:
        text = f"progress {float(outcome.progress[row]):.0f}, success {bool(outcome.success[row])}"
        rec.log(f"{ent}/outcome", rr.TextDocument(text), static=True)
    c2w = camera_to_world(rollout.extrinsics[row])  # (T, ncam, 4, 4)
    images = {c: rollout.images[c][row] for c in cams if c in rollout.images}
    for f in range(t):
        rec.set_time("step", sequence=f)
        rec.set_time("time", duration=f / task.fps)
        rec.log(f"{ent}/tcp", rr.Points3D([tcp[f]], radii=0.008, colors=[[255, 140, 0]]))
        rec.log(f"{ent}/object", rr.Transform3D(translation=rollout.object_pos[row, f],
                                                quaternion=rr.Quaternion(xyzw=_xyzw(rollout.object_quat[row, f]))))
        rec.log(f"plots/episode_{int(row if seed_index is None else seed_index):06d}/gripper",
                rr.Scalars(float(rollout.gripper[row, f])))
        for c, cam in enumerate(cams):
            cam_ent = f"{ent}/cameras/{cam}"
            rec.log(cam_ent, rr.Transform3D(translation=c2w[f, c, :3, 3], mat3x3=c2w[f, c, :3, :3]))
            if cam in images:
                img = images[cam][f]
                hh, ww = img.shape[:2]
                rec.log(f"{cam_ent}/image", rr.Pinhole(image_from_camera=rollout.intrinsics[row, f, c],
                                                       resolution=[ww, hh], camera_xyz=rr.ViewCoordinates.RDF,
                                                       image_plane_distance=0.1))
                im = rr.Image(img)
                rec.log(f"{cam_ent}/image", im.compress(jpeg_quality) if jpeg_quality else im)
    return ent


def log_episodes(path: str | Path, task: SceneTask, rollout: Rollout, params: EpisodeParams | None = None,
                 outcome: Outcome | None = None, max_episodes: int = 8, *, jpeg_quality: int | None = None) -> Path:
    """Writes the first `max_episodes` episodes of a batch to a .rrd file.

    The file is written next to `path` under a temporary name and renamed when complete.

    Args:
        path: Output .rrd file (replaced if it exists).
        task: The scene task.
        rollout: The batch (numpy, leading (B, T)).
        params: Their params (entity paths use `params.index`; default: row numbers).
        outcome: Their outcome (logged as text per episode).
        max_episodes: Most episodes to log.
        jpeg_quality: JPEG-compress images (None: raw).

    Returns:
        The .rrd path.
    """
    path = as_path(path).absolute()
    if path.suffix != ".rrd":
        raise BindgenError(f"rerun output must be a .rrd file, got {str(path)!r}")
    if not isinstance(max_episodes, int) or max_episodes < 1:
        raise BindgenError(f"max_episodes must be a positive integer, got {max_episodes!r}")
    if params is not None and len(params) != len(rollout):
        raise ShapeError(f"params has {len(params)} episodes, rollout has {len(rollout)}")
    if not path.parent.is_dir():
        raise BindgenError(f"cannot write {path}: {path.parent} is not a directory")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".rrd", dir=path.parent)
    os.close(fd)
    try:
        rec = open_recording(tmp, application_id=f"bindgen_{task.name}")
        try:
            for b in range(min(len(rollout), max_episodes)):
                idx = int(params.index[b]) if params is not None else b
                log_episode(rec, task, rollout, b, seed_index=idx, outcome=outcome, jpeg_quality=jpeg_quality)
        finally:
            rec.flush()
            rec.disconnect()
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def log_candidates(points: np.ndarray, probs: np.ndarray, step: int, *, entity: str = f"{POLICY}/candidates",
                   radius: float = 0.003, recording: rr.RecordingStream | None = None) -> None:
    """Logs a candidate point cloud colored by probability (viridis, scaled to the max) at `step`.

    Args:
        points: (V, 3) [m] candidate EEF positions in the world frame.
        probs: (V,) probabilities (or any non-negative scores).
        step: Value of the `step` timeline.
        entity: Entity path.
        radius: Point radius [m].
        recording: Recording stream (None: rerun's current one).
    """
    rr = _rerun()
    pts = np.asarray(points, dtype=np.float32)
    p = np.asarray(probs)
    if pts.ndim != 2 or pts.shape[1] != 3 or p.shape != (pts.shape[0],):
        raise ShapeError(f"points must be (V, 3) and probs (V,), got {pts.shape} and {p.shape}")
    rr.set_time("step", sequence=int(step), recording=recording)
    rr.log(entity, rr.Points3D(pts, colors=probability_colors(p), radii=radius), recording=recording)


def log_trajectory(name: str, points: np.ndarray, step: int, *, color: Sequence[int] = (0, 200, 255),
                   entity_prefix: str = f"{POLICY}/trajectories", radius: float = 0.003,
                   recording: rr.RecordingStream | None = None) -> None:
    """Logs a (predicted) trajectory as a line strip with its points at `step`.

    Args:
        name: Trajectory name (entity `<entity_prefix>/<name>`).
        points: (T, 3) [m] positions in the world frame.
        step: Value of the `step` timeline.
        color: RGB(A) color.
        entity_prefix: Parent entity path.
        radius: Line radius [m].
        recording: Recording stream (None: rerun's current one).
    """
    rr = _rerun()
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"trajectory points must be (T, 3), got {pts.shape}")
    if not name or "/" in name:
        raise BindgenError(f"trajectory name must be a non-empty entity name without '/', got {name!r}")
    rr.set_time("step", sequence=int(step), recording=recording)
    ent = f"{entity_prefix}/{name}"
    rr.log(ent, rr.LineStrips3D([pts], colors=[list(color)], radii=radius), recording=recording)
    rr.log(f"{ent}/points", rr.Points3D(pts, colors=[list(color)], radii=1.5 * radius), recording=recording)


def rrd_entity_paths(path: str | Path) -> list[str]:
    """Entity paths with data in an .rrd file, from `rerun rrd print` (the rerun CLI)."""
    import re
    import subprocess

    out = subprocess.run(_rerun_cli() + ["rrd", "print", str(path)], capture_output=True, text=True, check=True)
    return sorted({m.group(1).lstrip("/") for m in re.finditer(r" - (/\S*) - data columns", out.stdout)})


def _rerun_cli() -> list[str]:
    import shutil
    import sys

    exe = shutil.which("rerun", path=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]))
    if exe is None:
        raise BindgenError("the rerun CLI was not found next to the Python interpreter or on PATH")
    return [exe]

