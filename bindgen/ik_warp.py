"""The old path of `bindgen.ik.warp`, kept only for `policy/evaluate.py` until it imports `bindgen.ik.WarpIK`."""

from bindgen.ik.warp import WarpIK, WarpIKOutputs

__all__ = ["WarpIK", "WarpIKOutputs"]
