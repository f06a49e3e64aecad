"""Feature keys of a bindgen dataset, what each one means, and the names older datasets used.

Which keys a LeRobot policy sees: LeRobot (`lerobot.datasets.utils.dataset_to_policy_features`) makes every
image/video feature a VISUAL input, `observation.environment_state` an ENV input (ACT feeds it to its
encoder), every other key starting with `observation` a STATE input (normalized with the dataset's stats),
keys starting with `action` the ACTION output, and skips every other key. So only what a robot would have
at test time lives under `observation.*`: the images, the TCP state, its quaternion and the joints. The
calibration (each camera's K and extrinsics) and the object's pose (privileged: the policy must not see it)
are stored under `cameras.*` and `privileged.*`, which LeRobot loads and batches but feeds to no policy;
bindgen's own BIND trainer reads the camera matrices from there.

Datasets written before this layout used `observation.cameras.<cam>.*` and `observation.environment_state`;
`legacy_renames` maps those to today's names, and `bindgen.dataset.load_dataset` renames them on load, so old
datasets still train and view.
"""

from __future__ import annotations

from collections.abc import Mapping

CAMERAS_PREFIX = "cameras."
"""Camera calibration: `cameras.<cam>.intrinsics` (3, 3) and `cameras.<cam>.extrinsics` (4, 4)."""
OBJECT_POSE_KEY = "privileged.object_pose"
"""The manipulated object's pose (7,): position [m] and wxyz quaternion; privileged (simulator-only)."""

LEGACY_CAMERAS_PREFIX = "observation.cameras."
LEGACY_OBJECT_POSE_KEY = "observation.environment_state"

LEROBOT_POLICY_PREFIXES = ("observation", "action")
"""Key prefixes LeRobot turns into policy inputs / outputs (`dataset_to_policy_features`)."""

STATE_NAMES = ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21", "gripper"]
ACTION_NAMES = STATE_NAMES[:9] + ["gripper_cmd"]
QUAT_NAMES = ["qw", "qx", "qy", "qz"]
OBJECT_POSE_NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz"]

FRAMES = ("World = the robot base frame (Z up), in meters. Cameras follow OpenCV: x right, y down, z forward; "
          "pixel (u, v) covers [u, u+1) x [v, v+1), so pixel centers are at u + 0.5 (grid_sample with "
          "align_corners=False).")
ROT6D = ("r00..r21 are the 6-D rotation: the first two columns of the TCP's rotation matrix in the world frame, "
         "r<row><column>, column 0 (r00, r10, r20) then column 1 (r01, r11, r21); the third column is their cross "
         "product (bindgen.rotation.rot6d_to_mat re-orthonormalizes).")


def intrinsics_description(camera: str) -> str:
    return (f"Intrinsics K (3, 3) of camera '{camera}' in pixels of its images: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
            "OpenCV convention, pixel centers at u + 0.5. Calibration, not a policy input.")


def extrinsics_description(camera: str) -> str:
    return (f"Extrinsics (4, 4) of camera '{camera}': world (= robot base) to camera, OpenCV camera frame (x right, "
            "y down, z forward), meters; p_cam = T @ [p_world, 1]. Per frame (the wrist camera moves). Calibration, "
            "not a policy input.")


def describe(key: str, gripper_open: float | None = None, gripper_closed: float | None = None) -> str:
    """The description of feature `key` (written to `meta/info.json`), '' for LeRobot's bookkeeping columns."""
    if key.startswith("observation.images."):
        cam = key[len("observation.images."):]
        return (f"RGB image of camera '{cam}', uint8 (height, width, 3); its calibration is in "
                f"{CAMERAS_PREFIX}{cam}.intrinsics / .extrinsics.")
    if key.startswith(CAMERAS_PREFIX) and key.endswith(".intrinsics"):
        return intrinsics_description(key[len(CAMERAS_PREFIX):-len(".intrinsics")])
    if key.startswith(CAMERAS_PREFIX) and key.endswith(".extrinsics"):
        return extrinsics_description(key[len(CAMERAS_PREFIX):-len(".extrinsics")])
    grip = ""
    if gripper_open is not None and gripper_closed is not None:
        grip = f" ({gripper_open:g} = open, {gripper_closed:g} = closed)"
    return {
        "observation.state": ("Measured TCP pose and gripper: x, y, z position [m] in the world (= robot base) frame; "
                              + ROT6D + " gripper = measured opening [m] (sum of the finger joints)."),
        "observation.eef_quat": "Measured TCP orientation as a unit quaternion (w, x, y, z), world frame.",
        "observation.joints": "Measured arm joint positions [rad], in the order of the names.",
        "action": ("Commanded ABSOLUTE TCP pose (not a delta) applied during the ticks after this frame: x, y, z [m] "
                   "in the world (= robot base) frame and the 6-D rotation r00..r21 as in observation.state; "
                   f"gripper_cmd = gripper actuator position command{grip}."),
        OBJECT_POSE_KEY: ("Pose of the manipulated object: center x, y, z [m] and orientation (w, x, y, z), world "
                          "frame. Privileged simulator state: kept for analysis and viewing, not a policy input."),
    }.get(key, "")


def conventions(cameras, gripper_open: float, gripper_closed: float) -> dict[str, str]:
    """The conventions block of `meta/bindgen.json`: what every non-obvious feature means."""
    out = {
        "frames": FRAMES,
        "observation.state": describe("observation.state"),
        "action": describe("action", gripper_open, gripper_closed),
        "extrinsics": ("cameras.<cam>.extrinsics: world (= robot base) to camera, OpenCV camera frame; "
                       "cameras.<cam>.intrinsics: K in pixels of observation.images.<cam>."),
        OBJECT_POSE_KEY: describe(OBJECT_POSE_KEY),
        "policy_inputs": ("LeRobot feeds observation.* (images: VISUAL, the rest: STATE) to a policy and predicts "
                          "action; cameras.* and privileged.* are stored but are no policy input."),
    }
    for cam in cameras:
        out[f"{CAMERAS_PREFIX}{cam}"] = intrinsics_description(cam) + " " + extrinsics_description(cam)
    return out


def legacy_name(key: str) -> str | None:
    """The name feature `key` had in datasets written before the `cameras.*` / `privileged.*` layout."""
    if key == OBJECT_POSE_KEY:
        return LEGACY_OBJECT_POSE_KEY
    if key.startswith(CAMERAS_PREFIX):
        return LEGACY_CAMERAS_PREFIX + key[len(CAMERAS_PREFIX):]
    return None


def current_name(key: str) -> str:
    """Today's name of a (possibly legacy) feature key; other keys are returned unchanged."""
    if key == LEGACY_OBJECT_POSE_KEY:
        return OBJECT_POSE_KEY
    if key.startswith(LEGACY_CAMERAS_PREFIX):
        return CAMERAS_PREFIX + key[len(LEGACY_CAMERAS_PREFIX):]
    return key


def legacy_renames(features: Mapping[str, object]) -> dict[str, str]:
    """old -> new for every legacy key among `features` (empty for a dataset written with today's names)."""
    return {k: current_name(k) for k in features if current_name(k) != k}


def lerobot_policy_keys(features: Mapping[str, Mapping]) -> list[str]:
    """Keys LeRobot would feed to a policy (inputs) or train it to predict: those under `observation` or `action`."""
    return [k for k in features if k.startswith(LEROBOT_POLICY_PREFIXES)]
