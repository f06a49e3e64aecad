"""`WarpIK`: the kernel that solves a whole plan per world (one thread per world, one launch per plan) and the
host class around it (buffers allocated once, a captured graph, device and host APIs).

The QP, its kinematics and its SE(3) algebra are in the sibling modules; the formulation is in the package
docstring (`bindgen.ik.warp`).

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
from bindgen.ik.warp.kinematics import site_chain, site_kinematics_func
from bindgen.ik.warp.qp import qp_funcs
from bindgen.ik.warp.se3 import JLOG_IDENTITY_THETA2, rotation_angle, se3_q, so3_ljacinv, so3_log, target_quat
from bindgen.types import EEFPlan, IKResult, SceneTask
from bindgen.warp_runtime import init_warp, require_cuda

_UNLIMITED = 1.0e10
"""Stand-in for an absent bound [rad] or [m] (mink uses mjMAXVAL = 1e10 for unlimited joints)."""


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


@functools.cache
def _kernels(nv: int) -> SimpleNamespace:
    """Kernels for an arm of `nv` dofs (fixed-size vector and matrix types)."""
    vecn = wp.types.vector(nv, float)
    site_kinematics = site_kinematics_func(nv)
    box_qp = qp_funcs(nv).box_qp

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
            r_t = target_quat(quat_in, t, worldid)

            # Frame error e = log(T_bt) = [V^-1 p_bt; omega] (body twist from the site to the target).
            r_inv = wp.quat_inverse(r)
            omega = so3_log(r_inv * r_t)
            linv = so3_ljacinv(omega)
            rho = linv @ wp.quat_rotate(r_inv, p_t - p)

            # A = jlog(T_tb) J_b; jlog = ljacinv_SE3(e) = [[L, -L Q L], [0, L]] (mink: I below its EPS).
            rt = wp.transpose(wp.quat_to_matrix(r))
            jbp = rt @ jacp
            jbr = rt @ jacr
            a_lin = jbp
            a_ang = jbr
            if wp.dot(omega, omega) >= JLOG_IDENTITY_THETA2:
                a_lin = linv @ jbp - (linv @ se3_q(rho, omega) @ linv) @ jbr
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
                rot_err = rotation_angle(r, r_t)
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
        pos_tol, rot_tol, position_cost, orientation_cost, posture_cost, lm_damping, damping, limit_gain:
            The `IKSettings` fields of the same name (tolerances [m], [rad]; costs; dampings; the
            ConfigurationLimit gain in (0, 1]).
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
        chain = site_chain(model, site_id)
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
