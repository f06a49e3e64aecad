"""Rerun logging of generated episodes and, later, of policy rollouts.

`import rerun` happens inside the functions, so bindgen imports and runs without rerun.

Entity layout (world = robot base frame, Z up)::

    world                                    ViewCoordinates RIGHT_HAND_Z_UP (static)
    world/episode_<seed index>/tcp           Points3D: the TCP at the current frame
    world/episode_<i>/tcp/trajectory         LineStrips3D: the whole TCP path (static*)
    world/episode_<i>/object                 Transform3D per frame (object pose)
    world/episode_<i>/object/box             Boxes3D (static*, the cube in its own frame)
    world/episode_<i>/target                 Cylinders3D (static*, the plate top)
    world/episode_<i>/cameras/<cam>          Transform3D per frame: camera-to-world (the wrist moves)
    world/episode_<i>/cameras/<cam>/image    Pinhole (K, image size, RDF = OpenCV) + Image per frame
    plots/episode_<i>/gripper                Scalars: gripper opening [m]
    world/policy/candidates                  Points3D colored by probability (`log_candidates`)
    world/policy/trajectories/<name>         LineStrips3D (`log_trajectory`)

(*) static in evaluation logs; at the episode's first step when episodes are logged one after another.

Timelines: `step` (recorded frame index) and `time` (duration step / fps [s]). Datasets and generated
batches (`log_dataset`, `log_episodes`) are logged one episode after another: episode k starts at the step
where episode k - 1 ended, its trajectory, box and target appear at its first step and everything under
`world/episode_<i>` and `plots/episode_<i>` is cleared after its last, so scrubbing the timeline steps
through the episodes and the 3D view shows only the current episode's cameras, frustums and trajectory.
Evaluation logs (`log_episode` without `start`) keep every episode at steps 0..T-1 with static paths.

Rerun's Pinhole maps camera points to image coordinates with the same K as `bindgen.camera`
(pixel (i, j) covers [i, i+1) x [j, j+1)); the viewer's half-pixel convention may differ by 0.5 px.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bindgen.errors import BindgenError, ShapeError
from bindgen.types import EpisodeParams, Outcome, Rollout, SceneTask, as_path

if TYPE_CHECKING:
    import rerun as rr

    from bindgen.dataset import EpisodeStore

WORLD = "world"
POLICY = "world/policy"

# Viridis anchors (matplotlib's colormap at 0, 0.25, 0.5, 0.75, 1), RGB.
_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)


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


@dataclass(frozen=True)
class EpisodeArrays:
    """One episode in the form the logger needs (from a Rollout row or a saved dataset).

    Attributes:
        tcp_pos: (T, 3) [m].
        gripper: (T,) [m] opening.
        object_pos: (T, 3) [m].
        object_quat: (T, 4) wxyz.
        target_pos: (3,) [m].
        intrinsics: (T, ncam, 3, 3) [px].
        extrinsics: (T, ncam, 4, 4) world-to-camera (OpenCV).
        cameras: ncam camera names.
        images: camera name -> (T, H, W, 3) uint8 (cameras without images are logged as poses only).
        fps: Frames per second.
        object_half_size: [m].
        target_radius: [m].
        target_top_z: [m].
        text: Optional text logged with the episode (e.g. its outcome).
    """

    tcp_pos: np.ndarray
    gripper: np.ndarray
    object_pos: np.ndarray
    object_quat: np.ndarray
    target_pos: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    cameras: tuple[str, ...]
    images: dict[str, np.ndarray]
    fps: float
    object_half_size: float
    target_radius: float
    target_top_z: float
    text: str | None = None


def episode_from_rollout(task: SceneTask, rollout: Rollout, row: int, outcome: Outcome | None = None) -> EpisodeArrays:
    """The `EpisodeArrays` of row `row` of a batch."""
    text = None
    if outcome is not None:
        text = f"progress {float(outcome.progress[row]):.0f}, success {bool(outcome.success[row])}"
    return EpisodeArrays(
        tcp_pos=rollout.tcp_pos[row], gripper=rollout.gripper[row], object_pos=rollout.object_pos[row],
        object_quat=rollout.object_quat[row], target_pos=rollout.target_pos[row],
        intrinsics=rollout.intrinsics[row], extrinsics=rollout.extrinsics[row], cameras=tuple(task.cameras.names),
        images={c: rollout.images[c][row] for c in task.cameras.names if c in rollout.images}, fps=float(task.fps),
        object_half_size=float(task.object_half_size), target_radius=float(task.target_radius),
        target_top_z=float(task.target_top_z), text=text)


def log_episode(rec: rr.RecordingStream, ep: EpisodeArrays, name: int | str, *,
                jpeg_quality: int | None = None, start: int | None = None) -> str:
    """Logs one episode into `rec` under `world/episode_<name>`; returns that entity path.

    Args:
        rec: Recording stream (see `open_recording`).
        ep: The episode.
        name: Episode index (formatted %06d) or name used in the entity paths.
        jpeg_quality: Log images JPEG-compressed at this quality (None: raw, lossless).
        start: Step of the episode's first frame when episodes are logged one after another (see the
            module docstring): its trajectory, box and target are logged at `start` and everything it
            logged is cleared at `start + T`. None: frames at steps 0..T-1, trajectory, box and target static.
    """
    rr = _rerun()
    label = f"{int(name):06d}" if isinstance(name, (int, np.integer)) else str(name)
    ent = f"{WORLD}/episode_{label}"
    tcp = np.asarray(ep.tcp_pos, dtype=np.float64)
    t = tcp.shape[0]
    h = float(ep.object_half_size)
    static = start is None
    s0 = 0 if static else int(start)
    if not static:
        rec.set_time("step", sequence=s0)
        rec.set_time("time", duration=s0 / ep.fps)
    rec.log(f"{ent}/tcp/trajectory", rr.LineStrips3D([tcp], colors=[[255, 140, 0]], radii=0.002), static=static)
    rec.log(f"{ent}/object/box", rr.Boxes3D(half_sizes=[[h, h, h]], colors=[[200, 40, 40]],
                                            fill_mode="solid"), static=static)
    target = np.asarray(ep.target_pos, dtype=np.float64)
    rec.log(f"{ent}/target", rr.Cylinders3D(lengths=[0.004], radii=[ep.target_radius],
                                            centers=[[target[0], target[1], ep.target_top_z - 0.002]],
                                            colors=[[60, 120, 220]]), static=static)
    if ep.text:
        rec.log(f"{ent}/outcome", rr.TextDocument(ep.text), static=static)
    c2w = camera_to_world(ep.extrinsics)  # (T, ncam, 4, 4)
    for f in range(t):
        rec.set_time("step", sequence=s0 + f)
        rec.set_time("time", duration=(s0 + f) / ep.fps)
        rec.log(f"{ent}/tcp", rr.Points3D([tcp[f]], radii=0.008, colors=[[255, 140, 0]]))
        rec.log(f"{ent}/object", rr.Transform3D(translation=ep.object_pos[f],
                                                quaternion=rr.Quaternion(xyzw=_xyzw(ep.object_quat[f]))))
        rec.log(f"plots/episode_{label}/gripper", rr.Scalars(float(ep.gripper[f])))
        for c, cam in enumerate(ep.cameras):
            cam_ent = f"{ent}/cameras/{cam}"
            rec.log(cam_ent, rr.Transform3D(translation=c2w[f, c, :3, 3], mat3x3=c2w[f, c, :3, :3]))
            if cam in ep.images:
                img = np.asarray(ep.images[cam][f], dtype=np.uint8)
                hh, ww = img.shape[:2]
                rec.log(f"{cam_ent}/image", rr.Pinhole(image_from_camera=ep.intrinsics[f, c], resolution=[ww, hh],
                                                       camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1))
                im = rr.Image(img)
                rec.log(f"{cam_ent}/image", im.compress(jpeg_quality) if jpeg_quality else im)
    if not static:  # the next episode starts here: this one's entities (cameras, frustums, path) go away
        rec.set_time("step", sequence=s0 + t)
        rec.set_time("time", duration=(s0 + t) / ep.fps)
        rec.log(ent, rr.Clear(recursive=True))
        rec.log(f"plots/episode_{label}", rr.Clear(recursive=True))
    return ent


def _write_rrd(path: str | Path, application_id: str, fill) -> Path:
    """Runs `fill(rec)` on a recording saved to a temp file next to `path`, renamed when complete."""
    path = as_path(path).absolute()
    if path.suffix != ".rrd":
        raise BindgenError(f"rerun output must be a .rrd file, got {str(path)!r}")
    if not path.parent.is_dir():
        raise BindgenError(f"cannot write {path}: {path.parent} is not a directory")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".rrd", dir=path.parent)
    os.close(fd)
    try:
        rec = open_recording(tmp, application_id=application_id)
        try:
            fill(rec)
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


def _check_max_episodes(max_episodes: int) -> None:
    if isinstance(max_episodes, bool) or not isinstance(max_episodes, int) or max_episodes < 1:
        raise BindgenError(f"max_episodes must be a positive integer, got {max_episodes!r}")


def log_episodes(path: str | Path, task: SceneTask, rollout: Rollout, params: EpisodeParams | None = None,
                 outcome: Outcome | None = None, max_episodes: int = 8, *, jpeg_quality: int | None = None) -> Path:
    """Writes the first `max_episodes` episodes of a batch to a .rrd file, one after another on the timeline.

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
    _check_max_episodes(max_episodes)
    if params is not None and len(params) != len(rollout):
        raise ShapeError(f"params has {len(params)} episodes, rollout has {len(rollout)}")

    def fill(rec):
        for b in range(min(len(rollout), max_episodes)):
            name = int(params.index[b]) if params is not None else b
            log_episode(rec, episode_from_rollout(task, rollout, b, outcome), name, jpeg_quality=jpeg_quality,
                        start=b * rollout.tcp_pos.shape[1])

    return _write_rrd(path, f"bindgen_{task.name}", fill)


def log_dataset(root: str | Path | EpisodeStore, path: str | Path, max_episodes: int = 4, *,
                episodes: Sequence[int] | None = None, jpeg_quality: int | None = None) -> Path:
    """Writes episodes of a saved dataset (see `bindgen.dataset`) to a .rrd file, one after another on the
    `step` timeline (episode k from the step where episode k - 1 ended), each with only its own entities.

    Args:
        root: Dataset directory, or a store already loaded by `bindgen.dataset.load_dataset`.
        path: Output .rrd file.
        max_episodes: Most episodes to log (the first ones, unless `episodes` is given).
        episodes: Dataset episode indices to log.
        jpeg_quality: JPEG-compress images (None: raw).
    """
    from bindgen.dataset import EpisodeStore, extrinsics_key, image_key, intrinsics_key, load_dataset
    from bindgen.features import OBJECT_POSE_KEY

    _check_max_episodes(max_episodes)
    store = root if isinstance(root, EpisodeStore) else load_dataset(root)
    sel = list(range(len(store))) if episodes is None else [int(e) for e in episodes]
    for e in sel:
        if not 0 <= e < len(store):
            raise BindgenError(f"episode {e} out of range [0, {len(store)}) of {store.root}")
    sel = sel[:max_episodes]
    geo = store.bindgen.get("geometry", {})
    cams = tuple(store.camera_names)
    seed_index = store.episodes.get("bindgen/episode_seed_index")
    target = store.episodes.get("bindgen/target_pos")

    def fill(rec):
        start = 0
        for e in sel:
            d = store.episode(e, images=False)
            state, env = d["observation.state"], d[OBJECT_POSE_KEY]
            ep = EpisodeArrays(
                tcp_pos=state[:, :3], gripper=state[:, 9], object_pos=env[:, :3], object_quat=env[:, 3:],
                target_pos=target[e] if target is not None else np.zeros(3),
                intrinsics=np.stack([d[intrinsics_key(c)] for c in cams], 1),
                extrinsics=np.stack([d[extrinsics_key(c)] for c in cams], 1), cameras=cams,
                images={c: store.images(c, e) for c in cams if image_key(c) in store.features},
                fps=float(store.fps), object_half_size=float(geo.get("object_half_size", 0.02)),
                target_radius=float(geo.get("target_radius", 0.05)), target_top_z=float(geo.get("target_top_z", 0.0)),
                text=_dataset_text(store, e))
            log_episode(rec, ep, int(seed_index[e]) if seed_index is not None else e, jpeg_quality=jpeg_quality,
                        start=start)
            start += int(store.lengths[e])

    return _write_rrd(path, f"bindgen_{store.bindgen.get('scene', 'dataset')}", fill)


def _dataset_text(store, e: int) -> str:
    meta = store.episodes
    text = f"dataset episode {e} of {len(store)}"
    if "bindgen/episode_seed_index" in meta:
        text += f" (seed {store.bindgen.get('seed')}, episode index {int(meta['bindgen/episode_seed_index'][e])})"
    if "bindgen/progress" in meta:
        text += f": progress {float(meta['bindgen/progress'][e]):.0f}, success {bool(meta['bindgen/success'][e])}"
    return text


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

