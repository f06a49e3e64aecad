"""The IK interface both solvers implement, their one settings type, and the arm's kinematic model.

`IKSolver` is what the generator and closed-loop evaluation call: EEF targets in, arm joint commands out.
`IKSettings` holds the QP both solve per control tick (mink's `solve_ik` with a FrameTask on the TCP site,
a PostureTask toward the home configuration, a ConfigurationLimit and optionally a VelocityLimit) and the
reachability tolerances; `bindgen.ik.mink.MinkSettings` adds mink's QP backend.

Both QPs saturate silently on unreachable targets (they return the best step within the joint limits), so
every solve is followed by a check of the TCP error against the tolerances, measured by forward kinematics
at the new configuration; an episode with any tick beyond them is marked unreachable.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from bindgen.errors import ConfigError, ShapeError
from bindgen.types import EEFPlan, IKResult, SceneTask


@dataclass(frozen=True, kw_only=True)
class IKSettings:
    """Weights, limits and tolerances of one differential-IK tick (the same QP in `MinkIK` and `WarpIK`).

    Attributes:
        pos_tol: Largest accepted TCP position error [m].
        rot_tol: Largest accepted TCP orientation error [rad].
        position_cost: FrameTask position cost [1/m].
        orientation_cost: FrameTask orientation cost [1/rad].
        posture_cost: PostureTask cost [1/rad].
        lm_damping: FrameTask Levenberg-Marquardt damping.
        damping: solve_ik's global damping.
        limit_gain: ConfigurationLimit gain in (0, 1] (mink's default 0.95; MinkIK always uses it).
        max_velocity: Joint speed limits [rad/s] per arm joint (mink's VelocityLimit), or None for none
            (MinkIK has none).
    """

    pos_tol: float = 2e-3
    rot_tol: float = 2e-2
    position_cost: float = 1.0
    orientation_cost: float = 0.5
    posture_cost: float = 1e-2
    lm_damping: float = 1e-3
    damping: float = 1e-3
    limit_gain: float = 0.95
    max_velocity: tuple[float, ...] | None = None


class IKSolver(ABC):
    """Maps TCP targets to arm joint commands for B episodes at once.

    Implementations keep their `IKSettings` (or a subclass) in `self.settings` and the arm's dof count in
    `self.n_arm`.
    """

    settings: IKSettings
    n_arm: int

    @property
    def pos_tol(self) -> float:
        return self.settings.pos_tol

    @property
    def rot_tol(self) -> float:
        return self.settings.rot_tol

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

    def close(self) -> None:  # noqa: B027 - an optional hook: a solver holding nothing keeps it
        """Releases what the solver holds (worker processes); nothing by default."""

    def __enter__(self) -> IKSolver:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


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
