"""Per-episode randomization: object positions, scene cameras and expert timing.

Every row of `sample_episodes` is a pure function of (seed, episode index, distribution): each
episode draws from its own generator, seeded by `np.random.SeedSequence([seed, index, stream])`,
with one stream per factor. So the same (seed, index) gives the same object placement whatever
camera distribution is chosen, and the same camera whatever the object split; the batch size,
batch order and device play no part.

Object splits (the paper's OOD-position study): `full` is uniform over the task's object region;
`left` is its half with y > mirror_y; `right` is the mirror image of `left` (episode i of `right`
is episode i of `left` reflected about y = mirror_y, yaw reflected too, the target's with it). A scene
with `SceneTask.target_yaw` draws the target's yaw from a stream of its own, so the other scenes'
episodes do not change.

Camera specs for the scene camera, around the task's nominal rig (one type, `CameraSpec`; every
sampler takes it, and a name is resolved into one once, by `camera_spec`, where it enters: the command
line or a config's constructor): `fixed` (the single training camera, `FIXED`), `wide` (the widest
training distribution, `WIDE`), `viewgrid` (`VIEWGRID`: 14 x 14 = 196 held-out viewpoints; episode i
takes cell i mod 196; formerly `grid`, still read with a deprecation line), `heldout` (`HELDOUT`: random
cameras from outside the `wide` ranges), any `CameraDistribution` (e.g. `WIDE.scaled(0.5, task=...)`
for a curriculum) or a `CameraMixture` of them.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass

import numpy as np

from bindgen.camera import look_at_quat
from bindgen.errors import ConfigError, choice
from bindgen.types import EpisodeParams, SceneTask

OBJECT_SPLITS = ("full", "left", "right")

# One independent random stream per randomized factor (see module docstring).
_STREAM_OBJECT, _STREAM_CAMERA, _STREAM_EXPERT, _STREAM_MIXTURE, _STREAM_TARGET_YAW = 1, 2, 3, 4, 5

GRID_SIZE = 14
"""The held-out viewpoint grid is GRID_SIZE x GRID_SIZE (azimuth x elevation)."""


def _rng(seed: int, index: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), stream]))


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraDistribution:
    """Uniform ranges of the scene camera's pose, as offsets from the task's nominal rig.

    Attributes:
        azimuth_deg: (lo, hi) offset of the azimuth around the look-at point [deg].
        elevation_deg: (lo, hi) absolute elevation above the table plane [deg]; None keeps nominal.
        distance_scale: (lo, hi) factor on the nominal distance.
        roll_deg: (lo, hi) roll about the optical axis [deg].
        fovy_deg: (lo, hi) absolute vertical field of view [deg]; None keeps nominal.
        look_at_jitter: Half-width of a uniform offset of the look-at point in x, y, z [m].
    """

    azimuth_deg: tuple[float, float] = (0.0, 0.0)
    elevation_deg: tuple[float, float] | None = None
    distance_scale: tuple[float, float] = (1.0, 1.0)
    roll_deg: tuple[float, float] = (0.0, 0.0)
    fovy_deg: tuple[float, float] | None = None
    look_at_jitter: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple) and not v[0] <= v[1]:
                raise ConfigError(f"CameraDistribution.{f.name} must be (lo, hi) with lo <= hi, got {v}")
        if self.elevation_deg is not None and not (0.0 < self.elevation_deg[0] and self.elevation_deg[1] < 90.0):
            raise ConfigError(f"CameraDistribution.elevation_deg must lie in (0, 90), got {self.elevation_deg}")
        if self.fovy_deg is not None and not (5.0 <= self.fovy_deg[0] and self.fovy_deg[1] <= 120.0):
            raise ConfigError(f"CameraDistribution.fovy_deg must lie in [5, 120], got {self.fovy_deg}")
        if self.distance_scale[0] <= 0:
            raise ConfigError(f"CameraDistribution.distance_scale must be positive, got {self.distance_scale}")

    def scaled(self, alpha: float, *, task: SceneTask | None = None) -> CameraDistribution:
        """Interpolates every range from the fixed camera (alpha = 0) to this distribution (alpha = 1).

        Args:
            alpha: Interpolation factor in [0, 1].
            task: Needed when this distribution gives absolute elevation or fovy ranges (their
                alpha = 0 end is the task's nominal value).
        """
        if not 0.0 <= alpha <= 1.0:
            raise ConfigError(f"curriculum alpha must be in [0, 1], got {alpha}")

        def lerp(rng, center):
            return (center + alpha * (rng[0] - center), center + alpha * (rng[1] - center))

        rig = task.cameras if task is not None else None
        if (self.elevation_deg is not None or self.fovy_deg is not None) and rig is None:
            raise ConfigError("CameraDistribution.scaled needs task= for absolute elevation/fovy ranges")
        return CameraDistribution(
            azimuth_deg=lerp(self.azimuth_deg, 0.0),
            elevation_deg=None if self.elevation_deg is None else lerp(self.elevation_deg, rig.elevation_deg),
            distance_scale=lerp(self.distance_scale, 1.0),
            roll_deg=lerp(self.roll_deg, 0.0),
            fovy_deg=None if self.fovy_deg is None else lerp(self.fovy_deg, rig.fovy_deg),
            look_at_jitter=alpha * self.look_at_jitter,
        )

    def sample(self, task: SceneTask, seed: int, index: np.ndarray):
        """(cam_pos (B, 3) [m], cam_quat (B, 4) wxyz, cam_fovy (B,) [deg]): uniform in every range."""
        rig = task.cameras
        B = len(index)
        u = np.stack([_rng(seed, i, _STREAM_CAMERA).random(8) for i in index]) if B else np.zeros((0, 8))

        def uni(rng, col):
            return rng[0] + (rng[1] - rng[0]) * u[:, col]

        az = uni(self.azimuth_deg, 0)
        el = uni(self.elevation_deg, 1) if self.elevation_deg is not None else np.full(B, rig.elevation_deg)
        dist = rig.distance * uni(self.distance_scale, 2)
        roll = uni(self.roll_deg, 3)
        fovy = uni(self.fovy_deg, 4) if self.fovy_deg is not None else np.full(B, rig.fovy_deg)
        look_at = _look_at(task, B) + self.look_at_jitter * (2.0 * u[:, 5:8] - 1.0)
        pos, quat = _spherical_camera(task, az, el, dist, roll, look_at)
        return pos, quat, fovy


FIXED = CameraDistribution()
WIDE = CameraDistribution(
    azimuth_deg=(-60.0, 60.0),
    elevation_deg=(25.0, 70.0),
    distance_scale=(0.85, 1.2),
    roll_deg=(-8.0, 8.0),
    fovy_deg=(38.0, 52.0),
    look_at_jitter=0.03,
)
GRID_AZIMUTH_DEG = (-75.0, 75.0)
GRID_ELEVATION_DEG = (15.0, 80.0)
"""Extent of the held-out 14 x 14 grid (azimuth offsets and absolute elevations, inclusive)."""

CAMERA_DISTRIBUTIONS = ("fixed", "wide", "viewgrid", "heldout")

OLD_CAMERA_NAMES = {"grid": "viewgrid"}
"""Old camera-distribution names -> current ones (read for one more release, with a deprecation line)."""
_told_old_names: set[str] = set()


def camera_name(name: str, what: str = "cameras") -> str:
    """A camera distribution's current name: one of CAMERA_DISTRIBUTIONS (UnknownChoiceError listing them
    otherwise), an old name (OLD_CAMERA_NAMES) mapped to its new one after one line on stderr per process."""
    new = OLD_CAMERA_NAMES.get(name)
    if new is not None:
        if name not in _told_old_names:
            _told_old_names.add(name)
            print(f"cameras={name} is deprecated and goes in the next release; use cameras={new}", file=sys.stderr)
        return new
    return choice(what, name, CAMERA_DISTRIBUTIONS)


@dataclass(frozen=True)
class CameraMixture:
    """A weighted mixture of camera distributions: each episode draws a component by weight (its own
    random stream), then its camera from that component.

    Attributes:
        components: The distributions.
        weights: Non-negative weights, one per component (normalized when sampling).
    """

    components: tuple[CameraDistribution, ...]
    weights: tuple[float, ...]

    def __post_init__(self):
        if not self.components or len(self.components) != len(self.weights):
            raise ConfigError(f"CameraMixture needs one weight per component, got {len(self.components)} "
                              f"components and {len(self.weights)} weights")
        w = np.asarray(self.weights, dtype=np.float64)
        if not (np.isfinite(w).all() and (w >= 0).all() and w.sum() > 0):
            raise ConfigError(f"CameraMixture weights must be finite, >= 0 and not all 0, got {self.weights}")

    def component_of(self, seed: int, index: np.ndarray) -> np.ndarray:
        """The component each episode draws from, (B,) int."""
        cdf = np.cumsum(np.asarray(self.weights, dtype=np.float64))
        cdf /= cdf[-1]
        u = np.array([_rng(seed, i, _STREAM_MIXTURE).random() for i in np.asarray(index, dtype=np.int64)])
        return np.minimum(np.searchsorted(cdf, u, side="right"), len(cdf) - 1)

    def sample(self, task: SceneTask, seed: int, index: np.ndarray):
        """(cam_pos (B, 3) [m], cam_quat (B, 4) wxyz, cam_fovy (B,) [deg]): each episode from its component."""
        B = len(index)
        comp = self.component_of(seed, index)
        pos, quat, fovy = np.zeros((B, 3)), np.zeros((B, 4)), np.zeros(B)
        for k in np.unique(comp):
            rows = comp == k
            pos[rows], quat[rows], fovy[rows] = self.components[k].sample(task, seed, index[rows])
        return pos, quat, fovy


@dataclass(frozen=True)
class ViewGrid:
    """The held-out 14 x 14 viewpoint grid (`grid_viewpoints`): episode i takes cell i mod 196, at the
    nominal distance and fovy, no roll."""

    def sample(self, task: SceneTask, seed: int, index: np.ndarray):
        """(cam_pos (B, 3) [m], cam_quat (B, 4) wxyz, cam_fovy (B,) [deg]); `seed` plays no part."""
        rig = task.cameras
        B = len(index)
        az_all, el_all = grid_viewpoints()
        cell = index % (GRID_SIZE * GRID_SIZE)
        pos, quat = _spherical_camera(task, az_all[cell], el_all[cell], np.full(B, rig.distance), np.zeros(B),
                                      _look_at(task, B))
        return pos, quat, np.full(B, rig.fovy_deg)


@dataclass(frozen=True)
class HeldOut:
    """Random cameras outside the `wide` ranges: azimuth offset beyond +-60 deg (up to +-85) or elevation
    outside [25, 70] deg (15-25 or 70-82), nominal distance and fovy."""

    def sample(self, task: SceneTask, seed: int, index: np.ndarray):
        """(cam_pos (B, 3) [m], cam_quat (B, 4) wxyz, cam_fovy (B,) [deg])."""
        rig = task.cameras
        B = len(index)
        u = np.stack([_rng(seed, i, _STREAM_CAMERA).random(4) for i in index]) if B else np.zeros((0, 4))
        side = np.where(u[:, 0] < 0.5, -1.0, 1.0)
        mode = u[:, 1] < 0.5  # True: out-of-range azimuth, in-range elevation; False: the converse
        az_out = side * (WIDE.azimuth_deg[1] + 25.0 * u[:, 2])
        az_in = WIDE.azimuth_deg[0] + (WIDE.azimuth_deg[1] - WIDE.azimuth_deg[0]) * u[:, 2]
        el_in = WIDE.elevation_deg[0] + (WIDE.elevation_deg[1] - WIDE.elevation_deg[0]) * u[:, 3]
        el_out = np.where(u[:, 3] < 0.5, 15.0 + 20.0 * u[:, 3], 70.0 + 24.0 * (u[:, 3] - 0.5))
        az = np.where(mode, az_out, az_in)
        el = np.where(mode, el_in, el_out)
        pos, quat = _spherical_camera(task, az, el, np.full(B, rig.distance), np.zeros(B), _look_at(task, B))
        return pos, quat, np.full(B, rig.fovy_deg)


VIEWGRID = ViewGrid()
HELDOUT = HeldOut()
CameraSpec = CameraDistribution | CameraMixture | ViewGrid | HeldOut
"""What every camera sampler takes: a named spec (NAMED_CAMERAS) or a custom distribution or mixture."""
CAMERA_SPECS = (CameraDistribution, CameraMixture, ViewGrid, HeldOut)
NAMED_CAMERAS: dict[str, CameraSpec] = {"fixed": FIXED, "wide": WIDE, "viewgrid": VIEWGRID, "heldout": HELDOUT}
"""The camera specs by name, in CAMERA_DISTRIBUTIONS' order."""


def camera_spec(cameras: str | CameraSpec, what: str = "cameras") -> CameraSpec:
    """The one resolver: a name (one of CAMERA_DISTRIBUTIONS, or an old name, `camera_name`) -> its spec; a
    spec -> itself. Anything else: ConfigError naming it and the choices."""
    if isinstance(cameras, CAMERA_SPECS):
        return cameras
    if isinstance(cameras, str):
        return NAMED_CAMERAS[camera_name(cameras, what)]
    raise ConfigError(f"{what} must be one of {', '.join(CAMERA_DISTRIBUTIONS)}, a CameraDistribution or a "
                      f"CameraMixture, got {type(cameras).__name__} {cameras!r}")


def camera_label(cameras: CameraSpec) -> str:
    """The spec's name (a distribution equal to a named one takes its name), or `custom`."""
    for name, spec in NAMED_CAMERAS.items():
        if type(spec) is type(cameras) and spec == cameras:
            return name
    return "custom"


def camera_record(cameras: CameraSpec) -> str | dict:
    """How a spec is written into configs, datasets and checkpoints: its name, or its fields (asdict)."""
    name = camera_label(cameras)
    return name if name != "custom" else dataclasses.asdict(cameras)


def viewpoint_cells(rows: int, cols: int, base: CameraDistribution | None = None) -> list[CameraDistribution]:
    """The `wide` azimuth x elevation box cut into rows x cols cells (row = elevation band), each keeping
    `base`'s (default `wide`'s) distance, roll, fovy and look-at ranges. For adaptive curricula."""
    base = base or WIDE
    az = np.linspace(*base.azimuth_deg, cols + 1)
    el = np.linspace(*base.elevation_deg, rows + 1)
    return [dataclasses.replace(base, azimuth_deg=(float(az[c]), float(az[c + 1])),
                                elevation_deg=(float(el[r]), float(el[r + 1])))
            for r in range(rows) for c in range(cols)]


def cell_center(cell: CameraDistribution) -> CameraDistribution:
    """The single camera at the center of a cell (nominal distance, no roll, nominal or mid fovy)."""
    mid = lambda r: ((r[0] + r[1]) / 2,) * 2  # noqa: E731
    return CameraDistribution(azimuth_deg=mid(cell.azimuth_deg),
                              elevation_deg=mid(cell.elevation_deg) if cell.elevation_deg else None,
                              fovy_deg=mid(cell.fovy_deg) if cell.fovy_deg else None)


def grid_viewpoints() -> tuple[np.ndarray, np.ndarray]:
    """The held-out grid: (azimuth offsets (196,) [deg], elevations (196,) [deg]), row-major with
    elevation as the row (cell = row * 14 + col)."""
    az = np.linspace(*GRID_AZIMUTH_DEG, GRID_SIZE)
    el = np.linspace(*GRID_ELEVATION_DEG, GRID_SIZE)
    el_g, az_g = np.meshgrid(el, az, indexing="ij")
    return az_g.reshape(-1), el_g.reshape(-1)


def _spherical_camera(task: SceneTask, azimuth_off, elevation, distance, roll, look_at):
    rig = task.cameras
    az = np.deg2rad(rig.azimuth_deg + azimuth_off)
    el = np.deg2rad(elevation)
    offset = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1) * distance[..., None]
    pos = look_at + offset
    return pos, look_at_quat(pos, look_at, roll)


def _look_at(task: SceneTask, B: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(task.cameras.look_at, dtype=np.float64), (B, 3)).copy()


def sample_cameras(task: SceneTask, seed: int, index: np.ndarray, cameras: CameraSpec):
    """Scene-camera poses for episodes `index` from a spec (a name is refused: resolve it with `camera_spec`).

    Returns:
        (cam_pos (B, 3) [m], cam_quat (B, 4) wxyz MuJoCo, cam_fovy (B,) [deg]).
    """
    if not isinstance(cameras, CAMERA_SPECS):
        raise ConfigError(f"cameras must be a camera spec ({', '.join(t.__name__ for t in CAMERA_SPECS)}); resolve "
                          f"a name with bindgen.randomize.camera_spec, got {type(cameras).__name__} {cameras!r}")
    return cameras.sample(task, seed, np.asarray(index, dtype=np.int64))


# --------------------------------------------------------------------------------------------
# Objects and expert timing
# --------------------------------------------------------------------------------------------


def min_object_target_distance(task: SceneTask) -> float:
    """Smallest allowed xy distance between object and target centers [m] (no initial overlap):
    `task.min_target_distance`, by default target_radius + sqrt(2) * object_half_size + 0.02."""
    if task.min_target_distance is not None:
        return float(task.min_target_distance)
    return task.target_radius + np.sqrt(2.0) * task.object_half_size + 0.02


def _target_for(task: SceneTask, u: np.ndarray) -> np.ndarray:
    r = task.target_region
    return np.array([r.x[0] + (r.x[1] - r.x[0]) * u[0], r.y[0] + (r.y[1] - r.y[0]) * u[1]])


def sample_objects(task: SceneTask, seed: int, index: np.ndarray, split: str):
    """Object and target placements for episodes `index`.

    Returns:
        (object_pos (B, 3) [m], object_yaw (B,) [rad], target_pos (B, 3) [m]); the target's yaw is
        `sample_target_yaw`'s.
    """
    choice("object split", split, OBJECT_SPLITS)
    region, mirror = task.object_region, task.mirror_y
    min_d = min_object_target_distance(task)
    offset = task.target_offset
    if offset is not None:
        # The offset box's point nearest the object must keep the distance, so no draw is rejected.
        near = np.hypot(max(0.0, offset.x[0], -offset.x[1]), max(0.0, offset.y[0], -offset.y[1]))
        if near < min_d:
            raise ConfigError(f"scene {task.name!r}: target_offset {offset} comes {near:.3f} m from the object; "
                              f"it must keep at least {min_d:.3f} m")
    obj = np.zeros((len(index), 3))
    yaw = np.zeros(len(index))
    tgt = np.zeros((len(index), 3))
    for row, i in enumerate(np.asarray(index, dtype=np.int64)):
        rng = _rng(seed, i, _STREAM_OBJECT)
        u_t = rng.random(2)
        t_xy = _target_for(task, u_t) if offset is None else None
        # The target is drawn first and mirrored with the object, so `right` mirrors `left` exactly.
        for _attempt in range(1000):
            u = rng.random(3)
            x = region.x[0] + (region.x[1] - region.x[0]) * u[0]
            if split == "full":
                y = region.y[0] + (region.y[1] - region.y[0]) * u[1]
            else:  # left half, mirrored afterwards for `right`
                y = mirror + (region.y[1] - mirror) * u[1]
            if offset is not None:
                t_xy = np.array([x + offset.x[0] + (offset.x[1] - offset.x[0]) * u_t[0],
                                 y + offset.y[0] + (offset.y[1] - offset.y[0]) * u_t[1]])
                break
            if np.hypot(x - t_xy[0], y - t_xy[1]) >= min_d:
                break
        else:  # pragma: no cover - the task's regions leave no room
            raise ConfigError(f"scene {task.name!r}: no object position {min_d:.3f} m away from the target")
        a = -np.pi + 2.0 * np.pi * u[2]
        if split == "right":
            y, a = 2.0 * mirror - y, -a
            t_xy = np.array([t_xy[0], 2.0 * mirror - t_xy[1]])
        obj[row] = (x, y, task.object_half_size)
        yaw[row] = a
        tgt[row] = (t_xy[0], t_xy[1], 0.0)
    return obj, yaw, tgt


def sample_target_yaw(task: SceneTask, seed: int, index: np.ndarray, split: str) -> np.ndarray:
    """Target yaws (B,) [rad]: uniform in `task.target_yaw` (0 when None), negated for `right` (the mirror
    image of `left`'s target)."""
    choice("object split", split, OBJECT_SPLITS)
    index = np.asarray(index, dtype=np.int64)
    if task.target_yaw is None:
        return np.zeros(len(index))
    lo, hi = task.target_yaw
    yaw = np.array([lo + (hi - lo) * _rng(seed, i, _STREAM_TARGET_YAW).random() for i in index]).reshape(-1)
    return -yaw if split == "right" else yaw


def sample_expert(seed: int, index: np.ndarray):
    """Expert variations: (approach_height (B,) [m], speed (B,))."""
    u = np.stack([_rng(seed, i, _STREAM_EXPERT).random(2) for i in index]) if len(index) else np.zeros((0, 2))
    return 0.08 + 0.06 * u[:, 0], 0.9 + 0.25 * u[:, 1]


def sample_episodes(
    task: SceneTask,
    seed: int,
    index: np.ndarray | range,
    *,
    split: str = "full",
    cameras: CameraSpec = FIXED,
) -> EpisodeParams:
    """Samples the randomized parameters of episodes `index` (see module docstring).

    Args:
        task: The scene.
        seed: Dataset seed.
        index: Episode indices, any order.
        split: Object split, one of OBJECT_SPLITS.
        cameras: The scene-camera spec (resolve a name with `camera_spec`).
    """
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    index = np.asarray(index, dtype=np.int64).reshape(-1)
    if (index < 0).any():
        raise ConfigError(f"episode indices must be non-negative, got {index[index < 0][:3].tolist()}")
    obj, yaw, tgt = sample_objects(task, seed, index, split)
    tgt_yaw = sample_target_yaw(task, seed, index, split)
    cam_pos, cam_quat, fovy = sample_cameras(task, seed, index, cameras)
    height, speed = sample_expert(seed, index)
    return EpisodeParams(
        seed=int(seed), index=index, object_pos=obj, object_yaw=yaw, target_pos=tgt, cam_pos=cam_pos,
        cam_quat=cam_quat, cam_fovy=fovy, approach_height=height, speed=speed, target_yaw=tgt_yaw,
    )
