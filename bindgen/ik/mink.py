"""`MinkIK`: per-episode differential IK with mink (one QP per control tick and episode, on the CPU).

The solver builds its mink objects (arm model, Configuration, tasks, limits) once per process; with
`workers` > 1 episodes are solved in spawned worker processes, in contiguous chunks.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from dataclasses import dataclass

import numpy as np

from bindgen.errors import ConfigError
from bindgen.ik.base import IKSettings, IKSolver, arm_kinematic_model
from bindgen.rotation import quat_to_mat, rotation_angle
from bindgen.types import EEFPlan, IKResult, SceneTask


@dataclass(frozen=True, kw_only=True)
class MinkSettings(IKSettings):
    """`IKSettings` plus the QP backend mink hands the problem to (see `MinkIK`)."""

    solver: str = "daqp"


class _EpisodeSolver:
    """mink objects for one process: the arm model, a Configuration and the tasks, built once."""

    def __init__(self, task: SceneTask, settings: MinkSettings):
        import mink

        self._mink = mink
        self.model = arm_kinematic_model(task)
        self.site = task.tcp_site
        self.settings = s = settings
        self.config = mink.Configuration(self.model)
        self.frame = mink.FrameTask(self.site, "site", position_cost=s.position_cost,
                                    orientation_cost=s.orientation_cost, lm_damping=s.lm_damping)
        self.posture = mink.PostureTask(self.model, cost=s.posture_cost)
        self.posture.set_target(np.asarray(task.home_qpos, dtype=np.float64))
        self.limits = [mink.ConfigurationLimit(self.model, gain=s.limit_gain)]
        self.site_id = self.model.site(self.site).id

    def _step(self, pos: np.ndarray, rot: np.ndarray, dt: float) -> tuple[bool, np.ndarray, float, float]:
        mink = self._mink
        self.frame.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), pos))
        s = self.settings
        try:
            v = mink.solve_ik(self.config, [self.frame, self.posture], dt, s.solver, damping=s.damping,
                              limits=self.limits)
        except mink.exceptions.NoSolutionFound:
            return False, self.config.q.copy(), np.inf, np.inf
        self.config.integrate_inplace(v, dt)
        data = self.config.data
        pos_err = float(np.linalg.norm(data.site_xpos[self.site_id] - pos))
        rot_err = float(rotation_angle(data.site_xmat[self.site_id].reshape(3, 3), rot))
        return True, self.config.q.copy(), pos_err, rot_err

    def solve_episodes(self, pos: np.ndarray, quat: np.ndarray, q0: np.ndarray, dt: float):
        """pos (b, N, 3), quat (b, N, 4), q0 (b, n) -> qpos (b, N, n), pos_err (b, N), rot_err (b, N)."""
        b, N = pos.shape[:2]
        rot = quat_to_mat(quat)
        qpos = np.full((b, N, q0.shape[1]), np.nan)
        pos_err = np.full((b, N), np.nan)
        rot_err = np.full((b, N), np.nan)
        for e in range(b):
            self.config.update(np.asarray(q0[e], dtype=np.float64))
            for i in range(N):
                _, qpos[e, i], pos_err[e, i], rot_err[e, i] = self._step(pos[e, i], rot[e, i], dt)
        return qpos, pos_err, rot_err


_WORKER: _EpisodeSolver | None = None


def _init_worker(task: SceneTask, settings: MinkSettings, parent_pid: int | None = None) -> None:
    global _WORKER
    if parent_pid is not None:
        from bindgen.procs import die_with_parent

        die_with_parent(parent_pid)  # no IK worker outlives its parent (also one killed outright)
    _WORKER = _EpisodeSolver(task, settings)


def _worker_solve(pos, quat, q0, dt):
    return _WORKER.solve_episodes(pos, quat, q0, dt)


class MinkIK(IKSolver):
    """Per-episode differential IK with mink.

    Each control tick is one `mink.solve_ik` (FrameTask on the TCP site, PostureTask toward the
    home configuration, ConfigurationLimit), integrated over `task.control_dt` from the previous
    tick's solution. After every solve the TCP error is measured by forward kinematics; an episode
    is unreachable when any tick's error exceeds `pos_tol` or `rot_tol` (or the QP fails).

    Args:
        task: The scene (MJCF, TCP site, arm joints, home configuration, control_dt).
        workers: Processes solving episodes in parallel (1 = in this process). Each worker builds
            its own model and Configuration once; episodes are split into contiguous chunks, so
            results do not depend on `workers`.
        pos_tol, rot_tol, position_cost, orientation_cost, posture_cost, lm_damping, damping: The
            `IKSettings` fields of the same name (tolerances [m], [rad]; costs; dampings).
        solver: QP solver passed to mink (e.g. "daqp").
    """

    def __init__(self, task: SceneTask, *, workers: int = 1, pos_tol: float = 2e-3, rot_tol: float = 2e-2,
                 position_cost: float = 1.0, orientation_cost: float = 0.5, posture_cost: float = 1e-2,
                 lm_damping: float = 1e-3, damping: float = 1e-3, solver: str = "daqp"):
        if not isinstance(workers, (int, np.integer)) or workers < 1:
            raise ConfigError(f"MinkIK workers must be a positive integer, got {workers!r}")
        for name, v in (("pos_tol", pos_tol), ("rot_tol", rot_tol)):
            if not v > 0:
                raise ConfigError(f"MinkIK {name} must be positive, got {v!r}")
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise ConfigError(f"unknown QP solver {solver!r}; valid choices: {', '.join(qpsolvers.available_solvers)}")
        self.task = task
        self.workers = int(workers)
        self.settings = MinkSettings(pos_tol=pos_tol, rot_tol=rot_tol, position_cost=position_cost,
                                     orientation_cost=orientation_cost, posture_cost=posture_cost,
                                     lm_damping=lm_damping, damping=damping, solver=solver)
        self.n_arm = len(task.arm_joints)
        self._local: _EpisodeSolver | None = None
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None

    def _solver(self) -> _EpisodeSolver:
        if self._local is None:
            self._local = _EpisodeSolver(self.task, self.settings)
        return self._local

    def solve(self, plan: EEFPlan, q0: np.ndarray) -> IKResult:
        pos, quat = np.asarray(plan.pos, np.float64), np.asarray(plan.quat, np.float64)
        q0 = np.asarray(q0, np.float64)
        B, _ = self._check(pos, quat, q0, "MinkIK.solve")
        dt = self.task.control_dt
        if self.workers == 1 or B < 2:
            return self._result(*self._solver().solve_episodes(pos, quat, q0, dt))
        if self._pool is None:
            # spawn: safe even when the parent holds threads (Warp, torch).
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker, initargs=(self.task, self.settings, os.getpid()))
        chunks = np.array_split(np.arange(B), min(self.workers, B))
        futures = [self._pool.submit(_worker_solve, pos[c], quat[c], q0[c], dt) for c in chunks]
        parts = [f.result() for f in futures]
        return self._result(*(np.concatenate([p[k] for p in parts]) for k in range(3)))

    def solve_tick(self, q: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> IKResult:
        q = np.asarray(q, np.float64)
        pos, quat = np.asarray(pos, np.float64)[:, None], np.asarray(quat, np.float64)[:, None]
        self._check(pos, quat, q, "MinkIK.solve_tick")
        return self._result(*self._solver().solve_episodes(pos, quat, q, self.task.control_dt))

    def close(self) -> None:
        """Shuts the worker processes down (they are started by the first parallel solve)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
