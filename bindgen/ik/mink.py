"""Inverse kinematics behind one small interface: EEF targets in, arm joint commands out.

`IKSolver` is what the generator and closed-loop evaluation call; `MinkIK` implements it with mink
(one differential-IK QP per control tick and episode, on the CPU). A batched GPU IK can replace it
without touching the expert's phases.

mink saturates silently on unreachable targets (the QP returns the best step within the joint
limits), so every solve is followed by a check of the TCP error against the tolerances, measured
by forward kinematics at the new configuration; an episode with any tick beyond them is marked
unreachable.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from bindgen.errors import ConfigError, ShapeError
from bindgen.rotation import quat_to_mat, rotation_angle
from bindgen.types import EEFPlan, IKResult, SceneTask


class IKSolver(ABC):
    """Maps TCP targets to arm joint commands for B episodes at once.

    Implementations keep their tolerances in `self.settings.pos_tol` [m] and `.rot_tol` [rad].
    """

    def _check(self, pos: np.ndarray, quat: np.ndarray, q: np.ndarray, what: str) -> tuple[int, int]:
        """(B, N) of targets pos (B, N, 3), quat (B, N, 4) and start configurations q (B, n_arm), or ShapeError."""
        B = q.shape[0] if q.ndim == 2 else -1
        if q.ndim != 2 or q.shape[1] != self.n_arm:
            raise ShapeError(f"{what}: q must be (B, {self.n_arm}), got {q.shape}")
        N = pos.shape[1] if pos.ndim == 3 else -1
        if pos.shape != (B, N, 3) or quat.shape != (B, N, 4):
            raise ShapeError(f"{what}: targets must be pos (B={B}, N, 3) and quat (B, N, 4), "
                             f"got {pos.shape} and {quat.shape}")
        return B, N

    def _result(self, qpos: np.ndarray, pos_err: np.ndarray, rot_err: np.ndarray) -> IKResult:
        """IKResult with per-episode reachability: every tick within both tolerances."""
        s = self.settings
        reachable = np.all((pos_err <= s.pos_tol) & (rot_err <= s.rot_tol), axis=1)
        return IKResult(qpos=qpos, pos_err=pos_err, rot_err=rot_err, reachable=reachable)

    @abstractmethod
    def solve(self, plan: EEFPlan, q0: np.ndarray) -> IKResult:
        """Solves a whole plan, tick by tick, each tick warm-started from the previous one.

        Args:
            plan: B plans of N ticks (pos (B, N, 3) [m], quat (B, N, 4) wxyz).
            q0: (B, n_arm) [rad] arm configuration before the first tick.

        Returns:
            IKResult with qpos (B, N, n_arm) [rad], per-tick errors and per-episode reachability.
        """

    @abstractmethod
    def solve_tick(self, q: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> IKResult:
        """One control tick: from the current configuration toward one target per episode.

        For closed-loop evaluation, where a policy issues TCP targets online.

        Args:
            q: (B, n_arm) [rad] current arm configuration (e.g. measured).
            pos: (B, 3) [m] TCP target positions.
            quat: (B, 4) TCP target orientations (wxyz).

        Returns:
            IKResult with N = 1: qpos (B, 1, n_arm) [rad], errors (B, 1), reachable (B,).
        """


@dataclass(frozen=True)
class MinkSettings:
    """Weights and tolerances of `MinkIK` (see its docstring)."""

    pos_tol: float
    rot_tol: float
    position_cost: float
    orientation_cost: float
    posture_cost: float
    lm_damping: float
    damping: float
    solver: str


def arm_kinematic_model(task: SceneTask):
    """The task's MJCF reduced to the arm's kinematics: only the arm joints keep their dofs.

    Every other joint (the object's free joint, the fingers) is removed, with the equalities,
    tendons, actuators, sensors, contact pairs/excludes and keyframes that could refer to them,
    so mink works on nv = n_arm and needs no frozen dofs. Bodies and sites keep their frames.

    Returns:
        mujoco.MjModel whose qpos is the arm configuration in `task.arm_joints` order.
    """
    import mujoco

    spec = mujoco.MjSpec.from_file(str(task.mjcf))
    for group in (spec.equalities, spec.actuators, spec.sensors, spec.tendons, spec.pairs, spec.excludes,
                  spec.keys):
        for element in list(group):
            spec.delete(element)
    names = [j.name for j in spec.joints]
    missing = [n for n in task.arm_joints if n not in names]
    if missing:
        raise ConfigError(f"scene {task.name!r}: arm joints {missing} not in the MJCF; it has {names}")
    for joint in list(spec.joints):
        if joint.name not in task.arm_joints:
            spec.delete(joint)
    model = spec.compile()
    order = [model.joint(i).name for i in range(model.njnt)]
    if tuple(order) != tuple(task.arm_joints):
        raise ConfigError(f"scene {task.name!r}: arm joints appear in the MJCF as {order}, "
                          f"but task.arm_joints is {task.arm_joints}")
    return model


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
        self.limits = [mink.ConfigurationLimit(self.model)]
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
        pos_tol: Largest accepted TCP position error [m].
        rot_tol: Largest accepted TCP orientation error [rad].
        position_cost: FrameTask position cost [1/m].
        orientation_cost: FrameTask orientation cost [1/rad].
        posture_cost: PostureTask cost [1/rad].
        lm_damping: FrameTask Levenberg-Marquardt damping.
        damping: solve_ik's global damping.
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

    @property
    def pos_tol(self) -> float:
        return self.settings.pos_tol

    @property
    def rot_tol(self) -> float:
        return self.settings.rot_tol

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

    def __enter__(self) -> MinkIK:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
