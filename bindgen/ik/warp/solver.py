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

Kinematics: the kernel evaluates the TCP site's pose and Jacobian itself, from the chain of bodies
and hinge/slide joints between the world and the site, read from the model (`_site_chain`):
MuJoCo's `mj_kinematics` recursion (parent frame * body offset, then each joint's rotation about
its anchor) and `mj_jacSite`'s columns (hinge: [axis x (p - anchor); axis], slide: [axis; 0]).
This keeps a whole tick - kinematics, Jacobian, QP, integration, kinematics at the new q and the
TCP errors - in one thread per world (registers and ~200 B of local memory), and a whole plan in
ONE kernel launch that loops over its ticks, instead of several mujoco-warp launches per tick over
every body of the scene (`mjw.kinematics`, `mjw.com_pos`, `support.jac`) with their state in
global memory.
`tests/test_ik_warp.py` compares it with `mj_kinematics`/`mj_jacSite` on the full scene.

QP: a primal active-set method on the box (Nocedal & Wright, Alg. 16.3), exact for this strictly
convex QP: start at clip(0, lo, hi); solve the equality-constrained QP on the free variables (the
bound ones held at their bounds) by Cholesky of the masked 6x6 H; if the step leaves the box, go
as far as the first bound, fix it and repeat; else release the bound variable with the most
negative multiplier (gradient sign), if any. Most ticks have no active bound and cost one
Cholesky. It finds the same unique minimizer as mink's daqp (a dual active-set method); they
differ only by float32 vs float64 rounding, by daqp's primal tolerance (it may sit up to ~1e-6
outside a bound, ours is exactly on it) and by our multiplier tolerance (1e-6 of |c|_inf).
Iterations are capped at 4 n = 24 (expert plans need 1; at most 10 seen with all six joints pushed
past their limits); the iterate is feasible throughout.

Precision: float32, like mujoco-warp (mink runs in float64). A world's result is a function of
its own inputs only (one thread per world, no atomics), so it is bitwise the same whatever
nworld, batch padding or chunking; CPU and CUDA agree to float32 rounding, not bitwise.

Unreachable targets: like mink, the QP saturates silently; after every tick the TCP error at the
new configuration is measured and an episode with any tick beyond `pos_tol`/`rot_tol` is marked
unreachable. A tick whose box is empty (only possible with velocity limits from outside the joint
range; mink raises NoSolutionFound there) keeps q and reports an infinite error.

Threads and streams: `solve`/`solve_tick` (the host API) run on a private CUDA stream and, on the
CPU device, touch the buffers only through numpy views, so they may run in a worker thread while
another thread captures or replays `BatchSim` graphs on the same device (Warp's CPU capture is
global: any CPU launch or copy from any thread would be recorded into it). The graph is captured
once, in `__init__`. The host and device APIs share the buffers: synchronize after `solve_device`
before calling `solve` again.
"""

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from types import SimpleNamespace

import mujoco
import numpy as np
import warp as wp

from bindgen.errors import ConfigError, ShapeError
from bindgen.ik.base import IKSettings, IKSolver, arm_kinematic_model
from bindgen.types import EEFPlan, IKResult, SceneTask
from bindgen.warp_runtime import init_warp, require_cuda

_UNLIMITED = 1.0e10
"""Stand-in for an absent bound [rad] or [m] (mink uses mjMAXVAL = 1e10 for unlimited joints)."""

_CHAIN_BODY, _CHAIN_HINGE, _CHAIN_SLIDE = 0, 1, 2

_SERIES_THETA = 0.5
"""Below this rotation angle [rad] the SE(3) Jacobian coefficients use their Taylor series (float32)."""

_JLOG_IDENTITY_THETA2 = 1.0e-10
"""mink returns jlog = I when the squared rotation angle of T_tb is below this (its EPS) [rad^2]."""


@dataclass(frozen=True)
class WarpIKOutputs:
    """Device views written by `WarpIK.solve_device` (overwritten by the next solve).

    Attributes:
        qpos: (N, B, n_arm) float32 [rad] arm configuration after each tick.
        pos_err: (N, B) float32 [m] TCP position error after each tick.
        rot_err: (N, B) float32 [rad] TCP orientation error after each tick.
        reachable: (B,) int32, 1 when every tick was within the tolerances.
    """

    qpos: wp.array
    pos_err: wp.array
    rot_err: wp.array
    reachable: wp.array


# --------------------------------------------------------------------------------------------
# Kernels (generated per number of arm dofs)
# --------------------------------------------------------------------------------------------


@wp.func
def _series_or(theta: float, direct: float, s0: float, s1: float, s2: float, s3: float) -> float:
    if theta < _SERIES_THETA:
        t2 = theta * theta
        return s0 + t2 * (s1 + t2 * (s2 + t2 * s3))
    return direct


@wp.func
def _cot_coeff(theta: float) -> float:
    """(1 - (theta/2) cot(theta/2)) / theta^2, the W^2 coefficient of SO(3)'s ljacinv (= SE(3)'s V^-1)."""
    direct = 0.0
    if theta >= _SERIES_THETA:
        half = 0.5 * theta
        direct = (1.0 - half * wp.cos(half) / wp.sin(half)) / (theta * theta)
    return _series_or(theta, direct, 1.0 / 12.0, 1.0 / 720.0, 1.0 / 30240.0, 1.0 / 1209600.0)


@wp.func
def _so3_log(r: wp.quat) -> wp.vec3:
    """Rotation vector [rad] of a unit quaternion (mink's SO3.log: w >= 0, 2 atan2(|v|, w) v/|v|)."""
    v = wp.vec3(r[0], r[1], r[2])
    w = r[3]
    if w < 0.0:
        v = -v
        w = -w
    n = wp.length(v)
    if n < 1.0e-30:
        return wp.vec3(0.0)
    return (2.0 * wp.atan2(n, w) / n) * v


@wp.func
def _so3_ljacinv(omega: wp.vec3) -> wp.mat33:
    """SO(3) left-Jacobian inverse I - W/2 + k W^2 (also SE(3) log's V^-1)."""
    W = wp.skew(omega)
    return wp.identity(3, float) - 0.5 * W + _cot_coeff(wp.length(omega)) * (W @ W)


@wp.func
def _se3_q(rho: wp.vec3, omega: wp.vec3) -> wp.mat33:
    """The Q(rho, omega) block of SE(3)'s left Jacobian (mink's _getQ, Sola et al. eq. 180)."""
    theta = wp.length(omega)
    b = 0.0
    c = 0.0
    d = 0.0
    if theta >= _SERIES_THETA:
        t2 = theta * theta
        t4 = t2 * t2
        st = wp.sin(theta)
        ct = wp.cos(theta)
        b = (theta - st) / (t2 * theta)
        c = (1.0 - 0.5 * t2 - ct) / t4
        d = (2.0 * theta - 3.0 * st + theta * ct) / (2.0 * t4 * theta)
    b = _series_or(theta, b, 1.0 / 6.0, -1.0 / 120.0, 1.0 / 5040.0, -1.0 / 362880.0)
    c = _series_or(theta, c, -1.0 / 24.0, 1.0 / 720.0, -1.0 / 40320.0, 1.0 / 3628800.0)
    d = _series_or(theta, d, 1.0 / 120.0, -1.0 / 2520.0, 1.0 / 120960.0, -1.0 / 9979200.0)
    V = wp.skew(rho)
    W = wp.skew(omega)
    VW = V @ W
    WV = wp.transpose(VW)
    WVW = WV @ W
    VWW = VW @ W
    return 0.5 * V + b * (WV + VW + WVW) - c * (VWW - wp.transpose(VWW) - 3.0 * WVW) + d * (WVW @ W + W @ WVW)


@wp.func
def _target_quat(quat_in: wp.array3d[float], tick: int, worldid: int) -> wp.quat:
    """Target orientation (wxyz in memory) as a normalized Warp quaternion (xyzw)."""
    return wp.normalize(wp.quat(quat_in[tick, worldid, 1], quat_in[tick, worldid, 2], quat_in[tick, worldid, 3],
                                quat_in[tick, worldid, 0]))


@wp.func
def _rotation_angle(a: wp.quat, b: wp.quat) -> float:
    """Angle [rad] of the rotation between two unit quaternions, accurate near 0."""
    rel = wp.quat_inverse(a) * b
    return 2.0 * wp.atan2(wp.length(wp.vec3(rel[0], rel[1], rel[2])), wp.abs(rel[3]))


@functools.cache
def _kernels(nv: int) -> SimpleNamespace:
    """Kernels for an arm of `nv` dofs (fixed-size vector and matrix types)."""
    vecn = wp.types.vector(nv, float)
    veci = wp.types.vector(nv, int)
    matn = wp.types.matrix((nv, nv), float)
    mat3n = wp.types.matrix((3, nv), float)
    max_qp_iter = 4 * nv

    @wp.func
    def site_kinematics(
        # Model:
        chain_type: wp.array[int],
        chain_dof: wp.array[int],
        chain_pos: wp.array[wp.vec3],
        chain_axis: wp.array[wp.vec3],
        chain_quat: wp.array[wp.quat],
        chain_qpos0: wp.array[float],
        site_pos: wp.vec3,
        site_quat: wp.quat,
        # In:
        q: vecn,
    ):
        """Site position, orientation and world-aligned Jacobian (jacp, jacr) at q, as mj_kinematics/mj_jacSite."""
        p = wp.vec3(0.0)
        r = wp.quat_identity(float)
        jacp = mat3n()
        jacr = mat3n()
        for e in range(chain_type.shape[0]):
            kind = chain_type[e]
            if kind == _CHAIN_BODY:
                p = p + wp.quat_rotate(r, chain_pos[e])
                r = wp.normalize(r * chain_quat[e])
            else:
                dof = chain_dof[e]
                axis = wp.quat_rotate(r, chain_axis[e])
                anchor = p + wp.quat_rotate(r, chain_pos[e])
                angle = q[dof] - chain_qpos0[e]
                if kind == _CHAIN_HINGE:
                    r = wp.normalize(r * wp.quat_from_axis_angle(chain_axis[e], angle))
                    p = anchor - wp.quat_rotate(r, chain_pos[e])
                    lin = -wp.cross(axis, anchor)  # + axis x p_site, added below
                    for k in range(3):
                        jacp[k, dof] = lin[k]
                        jacr[k, dof] = axis[k]
                else:
                    p = p + angle * axis
                    for k in range(3):
                        jacp[k, dof] = axis[k]
        p_site = p + wp.quat_rotate(r, site_pos)
        r_site = wp.normalize(r * site_quat)
        for i in range(nv):
            lin = wp.cross(wp.vec3(jacr[0, i], jacr[1, i], jacr[2, i]), p_site)
            for k in range(3):
                jacp[k, i] = jacp[k, i] + lin[k]
        return p_site, r_site, jacp, jacr

    @wp.func
    def chol_solve(M: matn, b: vecn) -> vecn:
        """x = M^-1 b for a symmetric positive definite M (Cholesky, forward and back substitution)."""
        L = matn()
        for j in range(nv):
            s = M[j, j]
            for k in range(j):
                s = s - L[j, k] * L[j, k]
            djj = wp.sqrt(wp.max(s, 1.0e-30))
            L[j, j] = djj
            for i in range(j + 1, nv):
                t = M[i, j]
                for k in range(j):
                    t = t - L[i, k] * L[j, k]
                L[i, j] = t / djj
        y = vecn()
        for i in range(nv):
            s = b[i]
            for k in range(i):
                s = s - L[i, k] * y[k]
            y[i] = s / L[i, i]
        x = vecn()
        for ii in range(nv):
            i = nv - 1 - ii
            s = y[i]
            for k in range(i + 1, nv):
                s = s - L[k, i] * x[k]
            x[i] = s / L[i, i]
        return x

    @wp.func
    def solve_fixed(H: matn, c: vecn, x: vecn, fixed: veci) -> vecn:
        """Minimizer of 1/2 y^T H y + c^T y subject to y_i = x_i for every fixed i."""
        M = matn()
        b = vecn()
        for i in range(nv):
            if fixed[i] != 0:
                M[i, i] = 1.0
                b[i] = x[i]
            else:
                s = -c[i]
                for j in range(nv):
                    if fixed[j] != 0:
                        s = s - H[i, j] * x[j]
                    else:
                        M[i, j] = H[i, j]
                b[i] = s
        return chol_solve(M, b)

    @wp.func
    def box_qp(H: matn, c: vecn, lo: vecn, hi: vecn) -> vecn:
        """argmin 1/2 x^T H x + c^T x on lo <= x <= hi (lo <= hi), primal active set (module docstring)."""
        x = vecn()
        fixed = veci()  # 0 free, -1 at lo, +1 at hi
        cmax = wp.float32(0.0)
        for i in range(nv):
            cmax = wp.max(cmax, wp.abs(c[i]))
            if lo[i] > 0.0:
                x[i] = lo[i]
                fixed[i] = -1
            elif hi[i] < 0.0:
                x[i] = hi[i]
                fixed[i] = 1
        lam_tol = 1.0e-6 * cmax
        for _it in range(max_qp_iter):
            y = solve_fixed(H, c, x, fixed)
            alpha = wp.float32(1.0)
            block = wp.int32(-1)
            side = wp.int32(0)
            for i in range(nv):
                if fixed[i] == 0:
                    if y[i] < lo[i]:
                        a = (lo[i] - x[i]) / (y[i] - x[i])
                        if a < alpha:
                            alpha = a
                            block = i
                            side = -1
                    elif y[i] > hi[i]:
                        a = (hi[i] - x[i]) / (y[i] - x[i])
                        if a < alpha:
                            alpha = a
                            block = i
                            side = 1
            if block >= 0:
                for i in range(nv):
                    if fixed[i] == 0:
                        x[i] = x[i] + alpha * (y[i] - x[i])
                if side < 0:
                    x[block] = lo[block]
                else:
                    x[block] = hi[block]
                fixed[block] = side
                continue
            x = y
            # Optimality: the gradient must push every bound variable into its bound.
            g = H @ x + c
            worst = -lam_tol
            release = wp.int32(-1)
            for i in range(nv):
                lam = wp.float32(0.0)
                if fixed[i] < 0:
                    lam = g[i]
                elif fixed[i] > 0:
                    lam = -g[i]
                if lam < worst:
                    worst = lam
                    release = i
            if release < 0:
                break
            fixed[release] = 0
        return x

    @wp.kernel(module="unique", enable_backward=False)
    def solve_plan(
        # Model:
        chain_type: wp.array[int],
        chain_dof: wp.array[int],
        chain_pos: wp.array[wp.vec3],
        chain_axis: wp.array[wp.vec3],
        chain_quat: wp.array[wp.quat],
        chain_qpos0: wp.array[float],
        site_pos: wp.vec3,
        site_quat: wp.quat,
        q_lower: wp.array[float],
        q_upper: wp.array[float],
        # In:
        dims_in: wp.array[int],
        q_home_in: wp.array[float],
        dq_max_in: wp.array[float],
        position_cost: float,
        orientation_cost: float,
        posture_cost: float,
        lm_damping: float,
        damping: float,
        limit_gain: float,
        pos_tol: float,
        rot_tol: float,
        q0_in: wp.array2d[float],
        pos_in: wp.array3d[float],
        quat_in: wp.array3d[float],
        # Out:
        qpos_out: wp.array3d[float],
        pos_err_out: wp.array2d[float],
        rot_err_out: wp.array2d[float],
        reachable_out: wp.array[int],
    ):
        worldid = wp.tid()
        nticks = dims_in[0]
        if worldid >= dims_in[1]:
            return
        q = vecn()
        q_home = vecn()
        for i in range(nv):
            q[i] = q0_in[worldid, i]
            q_home[i] = q_home_in[i]
        p, r, jacp, jacr = site_kinematics(chain_type, chain_dof, chain_pos, chain_axis, chain_quat, chain_qpos0,
                                           site_pos, site_quat, q)
        wp2 = posture_cost * posture_cost
        reachable = wp.int32(1)
        for t in range(nticks):
            p_t = wp.vec3(pos_in[t, worldid, 0], pos_in[t, worldid, 1], pos_in[t, worldid, 2])
            r_t = _target_quat(quat_in, t, worldid)

            # Frame error e = log(T_bt) = [V^-1 p_bt; omega] (body twist from the site to the target).
            r_inv = wp.quat_inverse(r)
            omega = _so3_log(r_inv * r_t)
            linv = _so3_ljacinv(omega)
            rho = linv @ wp.quat_rotate(r_inv, p_t - p)

            # A = jlog(T_tb) J_b; jlog = ljacinv_SE3(e) = [[L, -L Q L], [0, L]] (mink: I below its EPS).
            rt = wp.transpose(wp.quat_to_matrix(r))
            jbp = rt @ jacp
            jbr = rt @ jacr
            a_lin = jbp
            a_ang = jbr
            if wp.dot(omega, omega) >= _JLOG_IDENTITY_THETA2:
                a_lin = linv @ jbp - (linv @ _se3_q(rho, omega) @ linv) @ jbr
                a_ang = linv @ jbr
            a_lin = position_cost * a_lin
            a_ang = orientation_cost * a_ang
            r_lin = position_cost * rho
            r_ang = orientation_cost * omega
            mu = lm_damping * (wp.dot(r_lin, r_lin) + wp.dot(r_ang, r_ang))

            H = wp.transpose(a_lin) @ a_lin + wp.transpose(a_ang) @ a_ang
            c = -(wp.transpose(a_lin) @ r_lin + wp.transpose(a_ang) @ r_ang)
            lo = vecn()
            hi = vecn()
            feasible = wp.int32(1)
            for i in range(nv):
                H[i, i] = H[i, i] + damping + mu + wp2
                c[i] = c[i] + wp2 * (q[i] - q_home[i])
                lo[i] = wp.max(-limit_gain * (q[i] - q_lower[i]), -dq_max_in[i])
                hi[i] = wp.min(limit_gain * (q_upper[i] - q[i]), dq_max_in[i])
                if lo[i] > hi[i]:
                    feasible = 0

            pos_err = float(wp.inf)
            rot_err = float(wp.inf)
            if feasible:
                q = q + box_qp(H, c, lo, hi)
                p, r, jacp, jacr = site_kinematics(chain_type, chain_dof, chain_pos, chain_axis, chain_quat,
                                                   chain_qpos0, site_pos, site_quat, q)
                pos_err = wp.length(p - p_t)
                rot_err = _rotation_angle(r, r_t)
            if not (pos_err <= pos_tol and rot_err <= rot_tol):
                reachable = 0
            for i in range(nv):
                qpos_out[t, worldid, i] = q[i]
            pos_err_out[t, worldid] = pos_err
            rot_err_out[t, worldid] = rot_err
        reachable_out[worldid] = reachable

    @wp.kernel(module="unique", enable_backward=False)
    def site_frames(
        # Model:
        chain_type: wp.array[int],
        chain_dof: wp.array[int],
        chain_pos: wp.array[wp.vec3],
        chain_axis: wp.array[wp.vec3],
        chain_quat: wp.array[wp.quat],
        chain_qpos0: wp.array[float],
        site_pos: wp.vec3,
        site_quat: wp.quat,
        # In:
        q_in: wp.array2d[float],
        # Out:
        site_pos_out: wp.array2d[float],
        site_quat_out: wp.array2d[float],
        jac_out: wp.array3d[float],
    ):
        worldid = wp.tid()
        q = vecn()
        for i in range(nv):
            q[i] = q_in[worldid, i]
        p, r, jacp, jacr = site_kinematics(chain_type, chain_dof, chain_pos, chain_axis, chain_quat, chain_qpos0,
                                           site_pos, site_quat, q)
        for k in range(3):
            site_pos_out[worldid, k] = p[k]
            site_quat_out[worldid, k + 1] = r[k]
            for i in range(nv):
                jac_out[worldid, k, i] = jacp[k, i]
                jac_out[worldid, k + 3, i] = jacr[k, i]
        site_quat_out[worldid, 0] = r[3]

    return SimpleNamespace(solve_plan=solve_plan, site_frames=site_frames)


@wp.kernel
def _fill_float(
    # In:
    value: float,
    # Out:
    out: wp.array[float],
):
    out[wp.tid()] = value


# --------------------------------------------------------------------------------------------
# Host side
# --------------------------------------------------------------------------------------------


def _site_chain(model: mujoco.MjModel, site_id: int) -> dict[str, np.ndarray]:
    """The bodies and joints from the world to a site's body, in kinematic order.

    Returns:
        type (E,) int (0 body offset, 1 hinge, 2 slide), dof (E,) int, pos (E, 3) (body offset or
        joint anchor in its body), axis (E, 3) (joint axis in its body), quat (E, 4) xyzw (body
        offset rotation), qpos0 (E,) (joint reference position).
    """
    path = []
    b = int(model.site_bodyid[site_id])
    while b != 0:
        path.append(b)
        b = int(model.body_parentid[b])
    rows = []
    for b in reversed(path):
        w, x, y, z = model.body_quat[b]
        rows.append((_CHAIN_BODY, -1, model.body_pos[b], np.zeros(3), (x, y, z, w), 0.0))
        for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
            kind = {int(mujoco.mjtJoint.mjJNT_HINGE): _CHAIN_HINGE, int(mujoco.mjtJoint.mjJNT_SLIDE): _CHAIN_SLIDE}.get(
                int(model.jnt_type[j]))
            if kind is None:
                raise ConfigError(f"WarpIK supports hinge and slide arm joints; joint {model.joint(j).name!r} "
                                  f"has type {mujoco.mjtJoint(model.jnt_type[j]).name}")
            rows.append((kind, int(model.jnt_dofadr[j]), model.jnt_pos[j], model.jnt_axis[j], (0.0, 0.0, 0.0, 1.0),
                         float(model.qpos0[model.jnt_qposadr[j]])))
    cols = list(zip(*rows, strict=True))
    return dict(type=np.array(cols[0], np.int32), dof=np.array(cols[1], np.int32),
                pos=np.array(cols[2], np.float32), axis=np.array(cols[3], np.float32),
                quat=np.array(cols[4], np.float32), qpos0=np.array(cols[5], np.float32))


def _positive_int(name: str, v) -> int:
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
        raise ConfigError(f"WarpIK {name} must be a positive integer, got {v!r}")
    return int(v)


def _device(device) -> wp.Device:
    init_warp()
    if isinstance(device, str) and device.startswith("cuda"):
        require_cuda(device)
    if device is None:
        return wp.get_device("cuda" if wp.is_cuda_available() else "cpu")
    try:
        return wp.get_device(device)
    except (RuntimeError, ValueError) as err:
        names = ", ".join(str(d) for d in wp.get_devices())
        raise ConfigError(f"unknown Warp device {device!r}; valid choices: {names}") from err


class WarpIK(IKSolver):
    """Batched differential IK on a Warp device with MinkIK's formulation (see the module docstring).

    Each control tick solves mink's QP (FrameTask on the TCP site, PostureTask toward the home
    configuration, ConfigurationLimit, optional VelocityLimit) for every world, integrates over
    `task.control_dt` and measures the TCP error at the new configuration; an episode is
    unreachable when any tick exceeds `pos_tol` or `rot_tol`. A whole plan is one replay of a
    graph captured at construction (one kernel launch looping over the ticks).

    Args:
        task: The scene (MJCF, TCP site, arm joints, home configuration, control_dt).
        nworld_max: Largest number of episodes solved in one launch; `solve` splits larger
            batches into chunks of this size (results do not depend on it).
        device: Warp device ('cpu', 'cuda', 'cuda:1'); None = CUDA when present, else CPU.
        max_ticks: Longest plan [ticks] (buffers are allocated for it); None = task.episode_ticks.
        pos_tol: Largest accepted TCP position error [m].
        rot_tol: Largest accepted TCP orientation error [rad].
        position_cost: FrameTask position cost [1/m].
        orientation_cost: FrameTask orientation cost [1/rad].
        posture_cost: PostureTask cost [1/rad].
        lm_damping: FrameTask Levenberg-Marquardt damping.
        damping: solve_ik's global damping.
        limit_gain: ConfigurationLimit gain in (0, 1] (mink's default 0.95).
        max_velocity: Joint speed limits [rad/s] (mink's VelocityLimit): a scalar for every arm
            joint, one per joint, or None for none (MinkIK has none).
        block_dim: CUDA threads per block. One thread runs a world's whole plan, so a batch is
            only nworld / 32 warps: small blocks spread them over more SMs (8192 worlds in blocks
            of 64 use all 132 SMs of an H100; Warp's default 256 would use 32).
    """

    def __init__(self, task: SceneTask, *, nworld_max: int, device: str | None = None, max_ticks: int | None = None,
                 pos_tol: float = 2e-3, rot_tol: float = 2e-2, position_cost: float = 1.0,
                 orientation_cost: float = 0.5, posture_cost: float = 1e-2, lm_damping: float = 1e-3,
                 damping: float = 1e-3, limit_gain: float = 0.95,
                 max_velocity: float | Sequence[float] | None = None, block_dim: int = 64):
        self.nworld_max = _positive_int("nworld_max", nworld_max)
        self.max_ticks = _positive_int("max_ticks", task.episode_ticks if max_ticks is None else max_ticks)
        for name, v in (("pos_tol", pos_tol), ("rot_tol", rot_tol)):
            if not v > 0:
                raise ConfigError(f"WarpIK {name} must be positive, got {v!r}")
        for name, v in (("position_cost", position_cost), ("orientation_cost", orientation_cost),
                        ("posture_cost", posture_cost), ("lm_damping", lm_damping), ("damping", damping)):
            if not v >= 0:
                raise ConfigError(f"WarpIK {name} must be >= 0, got {v!r}")
        if not isinstance(block_dim, (int, np.integer)) or not (32 <= block_dim <= 1024 and block_dim % 32 == 0):
            raise ConfigError(f"WarpIK block_dim must be a multiple of 32 in [32, 1024], got {block_dim!r}")
        self.block_dim = int(block_dim)
        if not 0.0 < limit_gain <= 1.0:
            raise ConfigError(f"WarpIK limit_gain must be in (0, 1], got {limit_gain!r}")
        self.task = task
        self.n_arm = n = len(task.arm_joints)
        if max_velocity is not None:
            vmax = np.broadcast_to(np.asarray(max_velocity, np.float64), (n,)) if np.ndim(max_velocity) == 0 \
                else np.asarray(max_velocity, np.float64)
            if vmax.shape != (n,) or not np.all(vmax > 0):
                raise ConfigError(f"WarpIK max_velocity must be a positive scalar or {n} positive values "
                                  f"(one per arm joint {task.arm_joints}), got {max_velocity!r}")
            max_velocity = tuple(float(v) for v in vmax)
        self.settings = IKSettings(pos_tol=float(pos_tol), rot_tol=float(rot_tol),
                                       position_cost=float(position_cost), orientation_cost=float(orientation_cost),
                                       posture_cost=float(posture_cost), lm_damping=float(lm_damping),
                                       damping=float(damping), limit_gain=float(limit_gain),
                                       max_velocity=max_velocity)
        self.device = _device(device)

        model = arm_kinematic_model(task)
        if model.nv != n or model.nq != n:
            raise ConfigError(f"scene {task.name!r}: the arm model has nq={model.nq}, nv={model.nv}; WarpIK needs "
                              f"both equal to the {n} arm joints")
        site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, task.tcp_site)
        if site_id < 0:
            raise ConfigError(f"scene {task.name!r}: TCP site {task.tcp_site!r} not in the MJCF")
        chain = _site_chain(model, site_id)
        lower = np.full(n, -_UNLIMITED)
        upper = np.full(n, _UNLIMITED)
        for j in range(model.njnt):
            if model.jnt_limited[j]:
                lower[model.jnt_dofadr[j]], upper[model.jnt_dofadr[j]] = model.jnt_range[j]
        dq_max = np.full(n, _UNLIMITED) if max_velocity is None else np.asarray(max_velocity) * task.control_dt
        w, x, y, z = model.site_quat[site_id]

        self._k = _kernels(n)
        d = self.device
        s = self.settings
        N, B = self.max_ticks, self.nworld_max
        f32 = np.float32
        self.stream = wp.Stream(d) if d.is_cuda else None
        self._model = [
            wp.array(chain["type"], dtype=int, device=d), wp.array(chain["dof"], dtype=int, device=d),
            wp.array(chain["pos"], dtype=wp.vec3, device=d), wp.array(chain["axis"], dtype=wp.vec3, device=d),
            wp.array(chain["quat"], dtype=wp.quat, device=d), wp.array(chain["qpos0"], dtype=float, device=d),
            wp.vec3(*model.site_pos[site_id].astype(f32)), wp.quat(f32(x), f32(y), f32(z), f32(w)),
        ]
        self._limits = [wp.array(lower.astype(f32), dtype=float, device=d),
                        wp.array(upper.astype(f32), dtype=float, device=d)]
        self._dims = wp.array(np.array([N, B], np.int32), dtype=int, device=d)
        self._params = [wp.array(np.asarray(task.home_qpos, f32), dtype=float, device=d),
                        wp.array(dq_max.astype(f32), dtype=float, device=d),
                        s.position_cost, s.orientation_cost, s.posture_cost, s.lm_damping, s.damping, s.limit_gain,
                        s.pos_tol, s.rot_tol]
        # Inputs and outputs, allocated once; a solve of (N', B') uses [:N', :B'].
        self._q0 = wp.zeros((B, n), dtype=float, device=d)
        self._pos = wp.zeros((N, B, 3), dtype=float, device=d)
        self._quat = wp.zeros((N, B, 4), dtype=float, device=d)
        self._qpos = wp.zeros((N, B, n), dtype=float, device=d)
        self._pos_err = wp.zeros((N, B), dtype=float, device=d)
        self._rot_err = wp.zeros((N, B), dtype=float, device=d)
        self._reachable = wp.zeros(B, dtype=int, device=d)
        self._host = self._staging_buffers() if d.is_cuda else None
        self._dims_cache: dict[tuple[int, int], wp.array] = {}
        # Compiled and loaded here (for the launch's block size), not inside the capture, nor in a
        # worker thread while another thread captures.
        wp.load_module(self._k.solve_plan.module, device=d, block_dim=self.block_dim if d.is_cuda else None)
        if d.is_cuda:
            wp.load_module(_fill_float.module, device=d)
        with wp.ScopedCapture(device=d, stream=self.stream, force_module_load=False) as cap:
            self._launch(self.stream)
        self.graph = cap.graph

    # ---------------------------------------------------------------- device API

    def _launch(self, stream) -> None:
        wp.launch(self._k.solve_plan, dim=self.nworld_max,
                  inputs=[*self._model, *self._limits, self._dims, *self._params, self._q0, self._pos, self._quat],
                  outputs=[self._qpos, self._pos_err, self._rot_err, self._reachable],
                  device=self.device, stream=stream, block_dim=self.block_dim)

    def _check_dims(self, N: int, B: int, what: str) -> None:
        if not 1 <= N <= self.max_ticks:
            raise ShapeError(f"{what}: plans must have 1 to max_ticks={self.max_ticks} ticks, got N={N} "
                             f"(construct WarpIK with a larger max_ticks)")
        if not 1 <= B <= self.nworld_max:
            raise ShapeError(f"{what}: batches must have 1 to nworld_max={self.nworld_max} episodes, got B={B}")

    def input_views(self, N: int, B: int) -> tuple[wp.array, wp.array, wp.array]:
        """The solver's own input buffers for a plan of N ticks and B episodes.

        Writing targets into them (e.g. from an expert kernel) and passing them back to
        `solve_device` skips the input copies.

        Returns:
            pos (N, B, 3) [m], quat (N, B, 4) wxyz and q0 (B, n_arm) [rad], float32 device views.
        """
        self._check_dims(N, B, "WarpIK.input_views")
        return self._pos[:N, :B], self._quat[:N, :B], self._q0[:B]

    def solve_device(self, pos: wp.array, quat: wp.array, q0: wp.array, stream: wp.Stream | None = None
                     ) -> WarpIKOutputs:
        """Solves B plans of N ticks on the device, with no host synchronization.

        Copies the inputs into the solver's buffers (unless they are `input_views`), then replays
        the captured graph, all on `stream` (default: the device's current stream, so it is
        ordered after the kernels that produced the inputs).

        Args:
            pos: (N, B, 3) float32 [m] TCP target positions, tick-major.
            quat: (N, B, 4) float32 TCP target orientations (wxyz).
            q0: (B, n_arm) float32 [rad] configuration before the first tick.
            stream: CUDA stream to run on (ignored on the CPU device).

        Returns:
            Device views into the solver's output buffers, valid until the next solve.
        """
        d = self.device
        for name, a, nd in (("pos", pos, 3), ("quat", quat, 3), ("q0", q0, 2)):
            if not isinstance(a, wp.array) or a.dtype != wp.float32 or a.ndim != nd or a.device != d:
                raise ShapeError(f"WarpIK.solve_device: {name} must be a {nd}-d float32 wp.array on {d}, got "
                                 f"{type(a).__name__} {getattr(a, 'dtype', None)} {getattr(a, 'shape', None)} on "
                                 f"{getattr(a, 'device', None)}")
        N, B = pos.shape[0], pos.shape[1]
        if pos.shape != (N, B, 3) or quat.shape != (N, B, 4) or q0.shape != (B, self.n_arm):
            raise ShapeError(f"WarpIK.solve_device: expected pos (N, B, 3), quat (N, B, 4), q0 (B, {self.n_arm}), "
                             f"got {pos.shape}, {quat.shape}, {q0.shape}")
        self._check_dims(N, B, "WarpIK.solve_device")
        if d.is_cuda and stream is None:
            stream = d.stream
        dims = self._dims_cache.get((N, B))
        if dims is None:
            dims = self._dims_cache[(N, B)] = wp.array(np.array([N, B], np.int32), dtype=int, device=d)
        wp.copy(self._dims, dims, stream=stream)
        for src, dst in zip((pos, quat, q0), self.input_views(N, B), strict=True):
            if src.ptr != dst.ptr or src.strides != dst.strides:
                wp.copy(dst, src, stream=stream)
        wp.capture_launch(self.graph, stream=stream)
        return WarpIKOutputs(self._qpos[:N, :B], self._pos_err[:N, :B], self._rot_err[:N, :B], self._reachable[:B])

    def site_kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """TCP site pose and Jacobian by the solver's own kinematics (for tests and debugging).

        Args:
            q: (B, n_arm) [rad] arm configurations.

        Returns:
            pos (B, 3) [m], quat (B, 4) wxyz, jac (B, 6, n_arm): rows 0-2 mj_jacSite's jacp, 3-5 its jacr.
        """
        q = np.asarray(q, np.float32)
        if q.ndim != 2 or q.shape[1] != self.n_arm:
            raise ShapeError(f"WarpIK.site_kinematics: q must be (B, {self.n_arm}), got {q.shape}")
        d, B = self.device, q.shape[0]
        outs = [wp.empty((B, 3), dtype=float, device=d), wp.empty((B, 4), dtype=float, device=d),
                wp.empty((B, 6, self.n_arm), dtype=float, device=d)]
        for o in outs:
            o.fill_(np.nan)
        wp.launch(self._k.site_frames, dim=B, inputs=[*self._model, wp.array(q, dtype=float, device=d)],
                  outputs=outs, device=d)
        return tuple(o.numpy().astype(np.float64) for o in outs)

    # ---------------------------------------------------------------- host API

    def _staging_buffers(self) -> SimpleNamespace:
        """Host staging buffers (pinned on CUDA) for the host API's copies; on CUDA the host API needs them."""
        N, B, n, pinned = self.max_ticks, self.nworld_max, self.n_arm, self.device.is_cuda
        e = lambda *shape, dtype=float: wp.empty(shape, dtype=dtype, device="cpu", pinned=pinned)  # noqa: E731
        return SimpleNamespace(dims=e(2, dtype=int), q0=e(B, n), pos=e(N, B, 3), quat=e(N, B, 4), qpos=e(N, B, n),
                               pos_err=e(N, B), rot_err=e(N, B))

    def _check(self, pos: np.ndarray, quat: np.ndarray, q: np.ndarray, what: str) -> tuple[int, int]:
        B, N = super()._check(pos, quat, q, what)
        if not 1 <= N <= self.max_ticks:
            raise ShapeError(f"{what}: plans must have 1 to max_ticks={self.max_ticks} ticks, got N={N} "
                             f"(construct WarpIK with a larger max_ticks)")
        return B, N

    def _fill_nan(self, a: wp.array) -> None:
        if self._host is None:
            a.numpy().fill(np.nan)
        else:
            flat = a.flatten()
            wp.launch(_fill_float, dim=flat.size, inputs=[float("nan")], outputs=[flat], device=self.device,
                      stream=self.stream)

    def _solve_chunk(self, pos: np.ndarray, quat: np.ndarray, q0: np.ndarray):
        """pos (b, N, 3), quat (b, N, 4), q0 (b, n) -> qpos (b, N, n), pos_err (b, N), rot_err (b, N) float64."""
        b, N = pos.shape[:2]
        B = self.nworld_max
        outs = (self._qpos, self._pos_err, self._rot_err)
        if self._host is None:
            # CPU device: numpy views only: no Warp call that a capture in another thread could record.
            self._dims.numpy()[:] = (N, b)
            self._q0.numpy()[:b] = q0
            self._pos.numpy()[:N, :b] = pos.transpose(1, 0, 2)
            self._quat.numpy()[:N, :b] = quat.transpose(1, 0, 2)
            for o in outs:
                self._fill_nan(o)
            wp.capture_launch(self.graph)
            res = [o.numpy()[:N, :b] for o in outs]
        else:
            h, s = self._host, self.stream
            h.dims.numpy()[:] = (N, b)
            h.q0.numpy()[:b] = q0
            h.pos.numpy()[:N, :b] = pos.transpose(1, 0, 2)
            h.quat.numpy()[:N, :b] = quat.transpose(1, 0, 2)
            wp.copy(self._dims, h.dims, stream=s)
            wp.copy(self._q0, h.q0, count=b * self.n_arm, stream=s)
            wp.copy(self._pos, h.pos, count=N * B * 3, stream=s)
            wp.copy(self._quat, h.quat, count=N * B * 4, stream=s)
            for o in outs:
                self._fill_nan(o)
            wp.capture_launch(self.graph, stream=s)
            wp.copy(h.qpos, self._qpos, count=N * B * self.n_arm, stream=s)
            wp.copy(h.pos_err, self._pos_err, count=N * B, stream=s)
            wp.copy(h.rot_err, self._rot_err, count=N * B, stream=s)
            wp.synchronize_stream(s)
            res = [h.qpos.numpy()[:N, :b], h.pos_err.numpy()[:N, :b], h.rot_err.numpy()[:N, :b]]
        qpos, pos_err, rot_err = (np.swapaxes(r, 0, 1).astype(np.float64) for r in res)
        return qpos, pos_err, rot_err

    def solve(self, plan: EEFPlan, q0: np.ndarray) -> IKResult:
        pos, quat = np.asarray(plan.pos, np.float64), np.asarray(plan.quat, np.float64)
        q0 = np.asarray(q0, np.float64)
        B, N = self._check(pos, quat, q0, "WarpIK.solve")
        if B == 0:
            return self._result(np.zeros((0, N, self.n_arm)), np.zeros((0, N)), np.zeros((0, N)))
        parts = [self._solve_chunk(pos[i:i + self.nworld_max], quat[i:i + self.nworld_max],
                                   q0[i:i + self.nworld_max]) for i in range(0, B, self.nworld_max)]
        return self._result(*(np.concatenate([p[k] for p in parts]) for k in range(3)))

    def solve_tick(self, q: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> IKResult:
        q = np.asarray(q, np.float64)
        pos, quat = np.asarray(pos, np.float64)[:, None], np.asarray(quat, np.float64)[:, None]
        self._check(pos, quat, q, "WarpIK.solve_tick")
        return self.solve(EEFPlan(pos=pos, quat=quat, gripper=np.zeros(pos.shape[:2]),
                                  phase=np.zeros(pos.shape[:2], np.int8)), q)
