"""Inverse kinematics behind one small interface: EEF targets in, arm joint commands out (mink's shape).

* `base`: `IKSolver`, the interface the generator and closed-loop evaluation call; `IKSettings`, the one
  settings type (QP weights, limits, tolerances); `arm_kinematic_model`.
* `mink`: `MinkIK`, mink itself on the CPU, one QP per tick and episode (`MinkSettings` adds mink's QP backend).
* `warp`: `WarpIK`, the same QP for every episode at once in one Warp kernel (se3, qp, kinematics, solver).

`WarpIK` is imported on first use, so a mink-only caller never starts Warp.
"""

from bindgen.ik.base import IKSettings, IKSolver, arm_kinematic_model
from bindgen.ik.mink import MinkIK, MinkSettings

__all__ = ["IKSettings", "IKSolver", "MinkIK", "MinkSettings", "WarpIK", "arm_kinematic_model"]


def __getattr__(name: str):
    if name == "WarpIK":
        from bindgen.ik.warp import WarpIK

        return WarpIK
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
