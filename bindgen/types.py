"""Data types shared across the engine. Array shapes are documented on every field.

Batch arrays are numpy with a leading batch dim B (episodes) and, for per-frame records, a time
dim T (recorded frames). Units: positions [m], angles [rad] unless named `_deg`, time [s].
Camera conventions are in `bindgen.camera`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# --------------------------------------------------------------------------------------------
# Scene / task definition
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Region:
    """Axis-aligned box on the table plane.

    Attributes:
        x: (lo, hi) [m] in the world (= robot base) frame.
        y: (lo, hi) [m].
    """

    x: tuple[float, float]
    y: tuple[float, float]

    def __post_init__(self):
        for name in ("x", "y"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"Region.{name} must be (lo, hi) with lo <= hi, got {(lo, hi)}")


@dataclass(frozen=True)
class CameraRig:
    """The scene camera's nominal pose, as a spherical pose around a look-at point.

    Azimuth is measured in the world xy-plane from +X toward +Y; elevation is the angle above the
    table plane; the camera's optical axis points at `look_at`.

    Attributes:
        scene_camera: Name of the randomized (scene) camera in the MJCF; it must be a fixed camera
            on the world body.
        wrist_camera: Name of the camera mounted on the hand (moves with the arm), or None.
        look_at: (3,) [m] point the scene camera looks at.
        azimuth_deg: Nominal azimuth [deg].
        elevation_deg: Nominal elevation [deg].
        distance: Nominal distance from `look_at` [m].
        fovy_deg: Nominal vertical field of view [deg].
    """

    scene_camera: str
    wrist_camera: str | None
    look_at: tuple[float, float, float]
    azimuth_deg: float
    elevation_deg: float
    distance: float
    fovy_deg: float

    @property
    def names(self) -> tuple[str, ...]:
        """Recorded cameras in the order they appear in every (…, ncam, …) array."""
        return (self.scene_camera,) + ((self.wrist_camera,) if self.wrist_camera else ())


STAGES = ("touched", "grasped", "lifted", "over_target", "placed", "centered")
"""Progress stages of pick-and-place, in order (the default `SceneTask.stages`)."""

STAGE_CREDIT = {"touched": 10.0, "grasped": 25.0, "lifted": 40.0, "over_target": 60.0, "placed": 85.0,
                "centered": 100.0}
"""Progress score [0, 100] for reaching each stage (the score is the highest stage reached)."""


@dataclass(frozen=True)
class SceneTask:
    """A scene: an MJCF plus the small task definition the generator needs.

    The generator reads only these fields, so adding a scene never touches it.

    Attributes:
        name: Registry name (`scene=NAME`).
        mjcf: Path to the MJCF file.
        instruction: Natural-language task (LeRobot's `task`).
        object_body: Body of the manipulated free object.
        object_joint: Free joint of the object.
        object_half_size: Half edge of the (cubic) object [m].
        target_body: Body of the target (plate); its position is set per episode via `body_pos`.
        target_radius: Radius of the target's flat top [m].
        target_top_z: Height of the target's top surface [m].
        tcp_site: Site at the tool center point (between the fingertips).
        arm_joints: Arm joint names, in actuator order.
        arm_actuators: Position actuators of the arm joints, same order.
        gripper_joints: Finger joint names (slide joints; opening = sum of their positions).
        gripper_actuator: Position actuator driving the fingers.
        gripper_open: Gripper actuator command for "open".
        gripper_closed: Gripper actuator command for "closed".
        home_qpos: (n_arm,) [rad] arm configuration at the start of every episode.
        object_region: Region of object (center) positions for split `full`.
        target_region: Region of target positions (a point for a fixed target).
        mirror_y: The `left` split is y > mirror_y, `right` its mirror image y < mirror_y.
        contact_pairs: name -> (geoms A, geoms B); the recorder flags a frame when any geom of A
            touches any geom of B.
        cameras: The camera rig.
        control_dt: Control period [s] (one IK solve and one ctrl write per tick).
        record_every: Record a frame every this many control ticks.
        episode_ticks: Control ticks per episode (fixed, so batches are rectangular).
        expert: `expert(task, params) -> EEFPlan`, the scripted demonstration.
        evaluate: `evaluate(task, rollout) -> Outcome`, the progress and success predicates.
        target_offset: None (default): the target is drawn from `target_region`. Otherwise the target
            is placed relative to the object: target xy = object xy + an offset uniform in this region
            [m] (`target_region` unused), so the carry from object to target has the same
            distribution wherever the object starts; the OOD-object split then shifts the pick
            position alone. Every offset must keep the minimum object-target distance.
        z_range: None (default), or the scene's TCP height range (lo, hi) [m], world frame: what an endless
            training stream of this scene gives BIND's candidate volume when its config leaves the range to
            the data (`policy.train.resolve_height_range`; a dataset or a fixed pool uses its own demos).
        target_yaw: None (default): the target keeps its MJCF orientation (yaw 0) and the expert places
            the object with the yaw it grasped it at. Otherwise (lo, hi) [rad]: the target's yaw about +Z
            is uniform in this range per episode (its own random stream, mirrored with the `right` split)
            and set as a per-world `body_quat`; the expert turns the object to the target's yaw (modulo a
            quarter turn, the cubic object's symmetry) on the way there.
        min_target_distance: Smallest xy distance between object and target centers at the start [m];
            None (default): target_radius + sqrt(2) * object_half_size + 0.02 (no overlap). A target the
            open gripper could hit while grasping (a tall one) needs more.
        stages: Names of the progress stages `evaluate` reports, in order (dataset columns
            `bindgen/stage/NAME`, evaluation `stage_rates`).
    """

    name: str
    mjcf: Path
    instruction: str
    object_body: str
    object_joint: str
    object_half_size: float
    target_body: str
    target_radius: float
    target_top_z: float
    tcp_site: str
    arm_joints: tuple[str, ...]
    arm_actuators: tuple[str, ...]
    gripper_joints: tuple[str, ...]
    gripper_actuator: str
    gripper_open: float
    gripper_closed: float
    home_qpos: tuple[float, ...]
    object_region: Region
    target_region: Region
    mirror_y: float
    contact_pairs: dict[str, tuple[tuple[str, ...], tuple[str, ...]]]
    cameras: CameraRig
    control_dt: float
    record_every: int
    episode_ticks: int
    expert: Callable[[SceneTask, EpisodeParams], EEFPlan] = field(repr=False)
    evaluate: Callable[[SceneTask, Rollout], Outcome] = field(repr=False)
    target_offset: Region | None = None
    z_range: tuple[float, float] | None = None
    target_yaw: tuple[float, float] | None = None
    min_target_distance: float | None = None
    stages: tuple[str, ...] = STAGES

    def __post_init__(self):
        if self.target_yaw is not None and not self.target_yaw[0] <= self.target_yaw[1]:
            raise ValueError(f"SceneTask.target_yaw must be (lo, hi) with lo <= hi, got {self.target_yaw}")
        if self.min_target_distance is not None and not self.min_target_distance > 0:
            raise ValueError(f"SceneTask.min_target_distance must be positive, got {self.min_target_distance}")
        if not self.stages or len(set(self.stages)) != len(self.stages):
            raise ValueError(f"SceneTask.stages must be distinct names, got {self.stages}")

    @property
    def frame_dt(self) -> float:
        """Time between recorded frames [s]."""
        return self.control_dt * self.record_every

    @property
    def fps(self) -> float:
        """Recorded frames per second."""
        return 1.0 / self.frame_dt

    @property
    def n_frames(self) -> int:
        """Recorded frames per episode (frame f is taken after tick f * record_every)."""
        return self.episode_ticks // self.record_every


# --------------------------------------------------------------------------------------------
# Per-episode randomization
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeParams:
    """Everything random about a batch of B episodes; row b is a pure function of (seed, index[b]).

    Attributes:
        seed: Dataset seed.
        index: (B,) int64 episode indices.
        object_pos: (B, 3) [m] initial object center.
        object_yaw: (B,) [rad] initial object yaw.
        target_pos: (B, 3) [m] target (plate) body position.
        cam_pos: (B, 3) [m] scene camera position.
        cam_quat: (B, 4) scene camera orientation, MuJoCo convention (wxyz, looks down -Z).
        cam_fovy: (B,) [deg] scene camera vertical field of view.
        approach_height: (B,) [m] height above the object of the pre-grasp and pre-place poses.
        speed: (B,) time scale of the expert's motions (1 = nominal; > 1 slower).
        target_yaw: (B,) [rad] target yaw about +Z (`SceneTask.target_yaw`); None at construction means
            0 for every episode (a target that is not rotated).
    """

    seed: int
    index: np.ndarray
    object_pos: np.ndarray
    object_yaw: np.ndarray
    target_pos: np.ndarray
    cam_pos: np.ndarray
    cam_quat: np.ndarray
    cam_fovy: np.ndarray
    approach_height: np.ndarray
    speed: np.ndarray
    target_yaw: np.ndarray | None = None

    def __post_init__(self):
        if self.target_yaw is None:
            object.__setattr__(self, "target_yaw", np.zeros(np.shape(self.index)[:1]))

    def __len__(self) -> int:
        return len(self.index)

    def take(self, rows: np.ndarray | slice) -> EpisodeParams:
        """The params of a subset of rows."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v[rows] if isinstance(v, np.ndarray) else v
        return EpisodeParams(**out)

    @staticmethod
    def concat(parts: list[EpisodeParams]) -> EpisodeParams:
        """Concatenates batches along B (all from the same seed)."""
        out = {}
        for f in dataclasses.fields(EpisodeParams):
            vals = [getattr(p, f.name) for p in parts]
            out[f.name] = np.concatenate(vals) if isinstance(vals[0], np.ndarray) else vals[0]
        return EpisodeParams(**out)


@dataclass(frozen=True)
class EEFPlan:
    """A scripted end-effector trajectory, one row per control tick.

    Attributes:
        pos: (B, N, 3) [m] TCP target position per tick (N = task.episode_ticks).
        quat: (B, N, 4) TCP target orientation (wxyz) per tick.
        gripper: (B, N) gripper actuator command per tick.
        phase: (B, N) int8 index of the expert phase at each tick (see `bindgen.expert.PHASES`).
    """

    pos: np.ndarray
    quat: np.ndarray
    gripper: np.ndarray
    phase: np.ndarray


@dataclass(frozen=True)
class IKResult:
    """Joint-space solution of an EEF plan.

    Attributes:
        qpos: (B, N, n_arm) [rad] arm joint commands per tick.
        pos_err: (B, N) [m] TCP position error after each solve.
        rot_err: (B, N) [rad] TCP orientation error after each solve.
        reachable: (B,) bool, False when any tick's error exceeded the solver's tolerance.
    """

    qpos: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    reachable: np.ndarray


# --------------------------------------------------------------------------------------------
# Recorded rollouts and their outcomes
# --------------------------------------------------------------------------------------------


@dataclass
class Rollout:
    """Per-frame record of B episodes with T frames each (numpy).

    Frame f shows the state at time f / fps, i.e. after f * record_every control ticks; frame 0 is
    the initial state. The action at frame f is the command applied during the ticks that follow it.

    Attributes:
        tcp_pos: (B, T, 3) [m] measured TCP position.
        tcp_quat: (B, T, 4) measured TCP orientation (wxyz).
        gripper: (B, T) [m] measured gripper opening (sum of finger joint positions).
        qpos: (B, T, n_arm) [rad] measured arm joint positions.
        object_pos: (B, T, 3) [m] object center.
        object_quat: (B, T, 4) object orientation (wxyz).
        object_linvel: (B, T, 3) [m/s] object linear velocity.
        target_pos: (B, 3) [m] target position.
        contacts: (B, T, n_pairs) bool; [b, f, k] is True when pair k touched during any physics
            step since frame f - 1 (frame 0: at the initial state). Pair order = task.contact_pairs.
        action: (B, T, 10) commanded TCP [pos (3), rot6d (6), gripper command (1)] at the frame.
        intrinsics: (B, T, ncam, 3, 3) [px] per camera.
        extrinsics: (B, T, ncam, 4, 4) world-to-camera (OpenCV) per camera.
        images: camera name -> (B, T, H, W, 3) uint8, or empty when not rendered.
        image_hist: camera name -> (B, 3, 256) int64, each episode's count of every value of every channel
            over its frames, when computed with the images (on the device, `BatchSim.rollout(image_hist=True)`;
            the dataset writer then takes its image stats from them), else empty.
        diverged: (B,) bool, NaN/Inf in the state during the episode (None: not checked).
        overflow: (B,) bool, contact or constraint capacity overflow during the episode.
        target_yaw: (B,) [rad] target yaw about +Z (None: not recorded, i.e. 0).
    """

    tcp_pos: np.ndarray
    tcp_quat: np.ndarray
    gripper: np.ndarray
    qpos: np.ndarray
    object_pos: np.ndarray
    object_quat: np.ndarray
    object_linvel: np.ndarray
    target_pos: np.ndarray
    contacts: np.ndarray
    action: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    images: dict[str, np.ndarray] = field(default_factory=dict)
    image_hist: dict[str, np.ndarray] = field(default_factory=dict)
    diverged: np.ndarray | None = None
    overflow: np.ndarray | None = None
    target_yaw: np.ndarray | None = None

    def __len__(self) -> int:
        return self.tcp_pos.shape[0]

    def take(self, rows: np.ndarray | slice) -> Rollout:
        """The rollouts of a subset of rows."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                out[f.name] = v[rows]
            elif isinstance(v, dict):
                out[f.name] = {k: a[rows] for k, a in v.items()}
            else:
                out[f.name] = v
        return Rollout(**out)


@dataclass(frozen=True)
class Outcome:
    """Scores of B episodes.

    Attributes:
        stages: stage name -> (B,) bool, the stage was reached at some frame.
        progress: (B,) float in [0, 100].
        success: (B,) bool, object resting on the target within tolerance at the end.
        first_frame: stage name -> (B,) int, the first recorded frame at which the stage was reached
            (-1: never); empty where the scene's predicates do not say.
    """

    stages: dict[str, np.ndarray]
    progress: np.ndarray
    success: np.ndarray
    first_frame: dict[str, np.ndarray] = field(default_factory=dict)

    def take(self, rows: np.ndarray | slice) -> Outcome:
        """The outcomes of a subset of rows."""
        return Outcome({k: v[rows] for k, v in self.stages.items()}, self.progress[rows], self.success[rows],
                       {k: v[rows] for k, v in self.first_frame.items()})


IMAGE_FORMATS = ("png", "jpeg")
"""Frame encodings of a written dataset: PNG (lossless, the default) or JPEG (lossy, cheaper to encode)."""
MAX_SEED = 2**63 - 1
"""Largest seed (generation, training, evaluation): a dataset stores it as an int64 (`bindgen/seed`)."""

REJECT_REASONS = ("ik_unreachable", "diverged", "contact_overflow", "task_failed")
"""Why an episode was not written, as counted in the generation summary."""


def as_path(p: str | Path) -> Path:
    return Path(p).expanduser()
