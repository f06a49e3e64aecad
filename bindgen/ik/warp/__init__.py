"""Batched differential IK in Warp with mink's task formulation: every episode at once, on CUDA or Warp's CPU.

`WarpIK` is an `bindgen.ik.IKSolver` that solves, per world and per control tick, the same QP as
`bindgen.ik.MinkIK` (mink's `solve_ik` with a FrameTask on the TCP site, a PostureTask toward the
home configuration and a ConfigurationLimit, optionally a VelocityLimit):

    min_dq  1/2 dq^T H dq + c^T dq   s.t.  lo <= dq <= hi
    H = A^T C^2 A + (damping + lm_damping |C e|^2 + w_p^2) I,   c = -A^T C^2 e + w_p^2 (q - q_home)
    lo = max(-g (q - q_lower), -v_max dt),   hi = min(g (q_upper - q), v_max dt)

with e = log(T_bt) the frame error (SE(3) log of the current-to-target transform, a body twist
[v; w]), A = jlog(T_tb) J_b (mink's frame Jacobian is -A: J_b the site's body Jacobian, jlog the
right-Jacobian inverse of SE(3) at log(T_tb)), C = diag(position_cost I3, orientation_cost I3),
w_p the posture cost and g the configuration limit's gain; then q += dq (= v dt). mink's
small-angle branch is kept: jlog is the identity when |w|^2 < 1e-10.

Precision: float32, like mujoco-warp (mink runs in float64). A world's result is a function of
its own inputs only (one thread per world, no atomics), so it is bitwise the same whatever
nworld, batch padding or chunking; CPU and CUDA agree to float32 rounding, not bitwise.

Unreachable targets: like mink, the QP saturates silently; after every tick the TCP error at the
new configuration is measured and an episode with any tick beyond `pos_tol`/`rot_tol` is marked
unreachable. A tick whose box is empty (only possible with velocity limits from outside the joint
range; mink raises NoSolutionFound there) keeps q and reports an infinite error.

Modules: `se3` (SE(3)/SO(3) functions), `kinematics` (the site's pose and Jacobian from the arm's chain),
`qp` (Cholesky and the box QP), `solver` (the kernels and `WarpIK`, the host class).
"""

from bindgen.ik.warp.solver import WarpIK, WarpIKOutputs

__all__ = ["WarpIK", "WarpIKOutputs"]
