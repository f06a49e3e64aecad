"""Batched differential IK in Warp with mink's task formulation (see `bindgen.ik.warp.solver`)."""

from bindgen.ik.warp.solver import WarpIK, WarpIKOutputs

__all__ = ["WarpIK", "WarpIKOutputs"]
