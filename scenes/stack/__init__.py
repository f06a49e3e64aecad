"""The `stack` scene: pick up a 4 cm red cube and stack it on a 4 cm blue base cube, faces aligned.

Same arm, gripper, cube, cameras and timing as `cube` (the MJCF is cube's with the plate replaced by
the base cube); the target moves every episode: the base cube's center is uniform in x in [0.30,
0.60] m, y in [-0.20, 0.20] m and its yaw uniform in [-45, 45) degrees (all a cube's orientations,
faces repeating every 90 degrees), at least 10 cm from the red cube's start (the open fingers reach 5
cm from the grasped cube's center, the base cube's corners 2.8 cm from its own). The red cube starts
as in `cube` (x in [0.40, 0.60] m, y in [-0.20, 0.20] m, any yaw). Splits: `left` has the red cube at
y > 0 (the base cube anywhere), `right` is its mirror image (both cubes and both yaws mirrored).

The base cube is static (welded to the world, moved per episode through body_pos and body_quat), so a
push cannot topple it. The scripted expert is the generic `pick_place_expert`: with
`SceneTask.target_yaw` set it turns the grasped cube to the base cube's yaw during the transport and
releases it 3 mm above the base's top. Predicates and success: `scenes.stack.predicates`.
"""

import dataclasses
from pathlib import Path

import numpy as np

from bindgen.types import Region
from scenes.cube import TASK as CUBE
from scenes.stack.predicates import STACK_STAGES, stack_outcome

TASK = dataclasses.replace(
    CUBE,
    name="stack",
    mjcf=Path(__file__).with_name("stack.xml"),
    instruction="pick up the red cube and stack it on the blue cube",
    target_body="base_cube",
    target_radius=0.02,  # the base cube's top: half size (its inscribed radius)
    target_top_z=0.04,
    target_region=Region(x=(0.30, 0.60), y=(-0.20, 0.20)),
    target_yaw=(-0.25 * np.pi, 0.25 * np.pi),
    min_target_distance=0.10,
    contact_pairs={
        "left_finger_cube": (("finger_left_geom",), ("cube_geom",)),
        "right_finger_cube": (("finger_right_geom",), ("cube_geom",)),
        "cube_base": (("cube_geom",), ("base_cube_geom",)),
        "cube_table": (("cube_geom",), ("table",)),
    },
    evaluate=stack_outcome,
    stages=STACK_STAGES,
)
