"""The `cube` scene: pick up a 4 cm red cube and place it on a green plate.

Layout (world = robot base frame, table top at z = 0): the cube starts anywhere in x in [0.40,
0.60] m, y in [-0.20, 0.20] m with any yaw; the plate (radius 6 cm) sits at (0.28, 0) on the
mirror line y = 0, 12 cm from the nearest cube position, so cube and plate never overlap (the
sampler's minimum xy distance, target_radius + sqrt(2) * half size + 0.02 = 0.108 m, always
holds). The nominal scene camera faces the robot from the front (azimuth 0 = camera on +x),
45 degrees up, 0.9 m from the workspace center.
"""

from pathlib import Path

from bindgen.expert import pick_place_expert
from bindgen.predicates import pick_place_outcome
from bindgen.types import CameraRig, Region, SceneTask

TASK = SceneTask(
    name="cube",
    mjcf=Path(__file__).with_name("cube.xml"),
    instruction="pick up the red cube and place it on the green plate",
    object_body="cube",
    object_joint="cube_free",
    object_half_size=0.02,
    target_body="plate",
    target_radius=0.06,
    target_top_z=0.01,
    tcp_site="tcp",
    arm_joints=("joint1", "joint2", "joint3", "joint4", "joint5", "joint6"),
    arm_actuators=("act1", "act2", "act3", "act4", "act5", "act6"),
    gripper_joints=("finger_left", "finger_right"),
    gripper_actuator="gripper",
    gripper_open=0.08,
    gripper_closed=0.0,
    # TCP at (0.45, 0, 0.25) m pointing down, fingers closing along world y.
    home_qpos=(0.0, 0.419649, 1.7604127, 0.0, 0.961531, 0.0),
    object_region=Region(x=(0.40, 0.60), y=(-0.20, 0.20)),
    target_region=Region(x=(0.28, 0.28), y=(0.0, 0.0)),
    mirror_y=0.0,
    contact_pairs={
        "left_finger_cube": (("finger_left_geom",), ("cube_geom",)),
        "right_finger_cube": (("finger_right_geom",), ("cube_geom",)),
        "cube_plate": (("cube_geom",), ("plate_geom",)),
        "cube_table": (("cube_geom",), ("table",)),
    },
    cameras=CameraRig(
        scene_camera="scene",
        wrist_camera="wrist",
        look_at=(0.40, 0.0, 0.10),
        azimuth_deg=0.0,
        elevation_deg=45.0,
        distance=0.9,
        fovy_deg=45.0,
    ),
    control_dt=0.02,
    record_every=5,
    episode_ticks=400,
    expert=pick_place_expert,
    evaluate=pick_place_outcome,
    # TCP heights of an endless training stream's candidate volume: the expert's commanded TCP z over episodes
    # 0-1999 of seed 0 spans 0.020 (grasp) - 0.250 m (home), +- 5 % of that span, rounded outwards to 5 mm.
    z_range=(0.005, 0.265),
)
