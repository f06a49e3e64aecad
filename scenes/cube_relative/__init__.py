"""The `cube_relative` scene: the `cube` task with the plate placed relative to the cube.

Same arm, cube, plate, cameras, expert and TCP height range (`z_range`) as `cube`; only the target
distribution differs: the plate center is the cube's start position plus an offset uniform in x in
[-0.15, -0.12] m (toward the robot), y in [-0.03, 0.03] m, instead of the fixed point (0.28, 0). The
carry from cube to plate then has the same distribution in both halves of the workspace, so the
OOD-object split (train `left`, evaluate the mirrored `right`) tests the pick position alone, not
also a mirrored carry direction (on `cube` the right half needs carries toward +y that no left-half
demo shows). Plate centers span x in [0.25, 0.48] m, y in [-0.23, 0.23] m, all on the table and
within reach.
"""

import dataclasses

from bindgen.types import Region
from scenes.cube import TASK as CUBE

TASK = dataclasses.replace(CUBE, name="cube_relative", target_offset=Region(x=(-0.15, -0.12), y=(-0.03, 0.03)))
