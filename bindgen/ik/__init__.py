"""Inverse kinematics behind one small interface: EEF targets in, arm joint commands out.

`IKSolver` is what the generator and closed-loop evaluation call; `MinkIK` (`bindgen.ik.mink`) solves with
mink on the CPU, `WarpIK` (`bindgen.ik.warp`) the same QP batched in Warp. `WarpIK` is imported on first use,
so a mink-only caller never starts Warp.
"""

from bindgen.ik.mink import IKSolver, MinkIK, MinkSettings, arm_kinematic_model

__all__ = ["IKSolver", "MinkIK", "MinkSettings", "WarpIK", "arm_kinematic_model"]


def __getattr__(name: str):
    if name == "WarpIK":
        from bindgen.ik.warp import WarpIK

        return WarpIK
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
