"""The servo evaluation protocol (`protocol=servo`): the BIND reference's waypoint servoing, batched over worlds.

The reference (cameronosmith/BIND, eval.py) executes a predicted chunk waypoint by waypoint: the arm is
servoed to waypoint i (here: the IK target is set to its pose and gripper command) until the TCP is within
`tol` (5 mm) of it or `max_ticks` (25) control ticks have passed, then to waypoint i + 1; after the chunk's
last waypoint a new chunk is predicted from a fresh observation (`servo_waypoints=K`: after its K-th, ours
alone); the episode ends at `max_s` (30 s) or as soon as the task has succeeded (its success check after
every waypoint). The chunk's timing is not used:
a chunk stride only spaces the waypoints further apart.

Per control tick and world (`WaypointServo`, host numpy):

  1. advance: while the current waypoint is within `tol` of the measured TCP, or it has been tracked for
     `max_ticks` ticks, move to the next (several in one tick when they are all within `tol`; a waypoint
     already reached costs no tick, as in the reference);
  2. the tick's IK target is the current waypoint; a world past its chunk's last waypoint keeps the last one.

With `servo_speed` (m/s), the tick's IK target is not the waypoint itself but a setpoint that moves toward it
by at most speed * control_dt a tick (`capped_step`; it starts at the episode's first TCP): the arm approaches
at a bounded speed, as under the reference's OSC controller (at most 0.05 m a step), instead of being sent to
the waypoint at once.

With `settle` > 0 (`servo_settle`), a waypoint that closes the gripper (its command nearer the scene's closed
value, the command in effect nearer the open one) is held for `settle` ticks once reached, before the next:
otherwise a grasp waypoint the TCP already sits at costs no tick, and the arm lifts while the fingers close.

Observations exist at the recorded frames (10 Hz, every `record_every` ticks, as a camera's frames), so a
world whose chunk ends between two frames is given its next chunk at the next frame: it keeps servoing its
last waypoint for at most record_every - 1 ticks (80 ms at 50 Hz / 10 Hz) meanwhile. This is the one
departure from the reference, whose simulator waits for the model; it also means a world always spends at
least one tick per chunk (a policy whose whole chunk lies within `tol` cannot stall the clock). Worlds are
independent: which ticks a world predicts at depends on its own trajectory only, so an episode's result does
not depend on the batch it runs in (up to the policy's own batch-size numerics).

Early stop (the reference's success check): at every recorded frame the episodes still running are scored
on their frames so far; one that has succeeded (for the pick-and-place scenes: the cube resting on the plate,
released) stops there, its outcome being that of the frames up to it. A batch ends when all its episodes have
stopped or at `max_s`. Stages are scored over each episode's frames, success on its last frame.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from bindgen.errors import ConfigError
from bindgen.options import is_int, is_number
from bindgen.types import EEFPlan, Outcome, Rollout

SERVO_TOL = 0.005
"""Distance [m] at which a waypoint counts as reached (the reference's 5 mm)."""

SERVO_TICKS = 25
"""Control ticks a waypoint is tracked at most (the reference's 25)."""

SERVO_MAX_S = 30.0
"""Episode length [s] of the servo protocol (the reference's 30 s)."""

SERVO_SPEED = 1.0
"""Fastest the servo's IK target moves toward its waypoint [m/s]: the reference's OSC controller moves its
setpoint at most 0.05 m per 20 Hz step (OSC_POS_SCALE, actions clipped to [-1, 1]), 1 m/s. None: the waypoint
itself at once, the protocol until 2026-12-24 (its servo scores were 8-10 points lower in distribution, the
misses nearly all placements off the plate's center; docs/results.md)."""

SERVO_SETTLE = 0
"""Control ticks a world holds still at a reached waypoint whose gripper command closes the gripper (the
reference's `grasp_settle`, 0 in its LIBERO evaluation; its cube simulation secured grasps by a grip tighten)."""


class WaypointServo:
    """Which waypoint each of B worlds tracks (see the module docstring). Host numpy, no simulator.

    Args:
        n_worlds: B.
        chunk: T waypoints per chunk.
        tol: Reach distance [m].
        max_ticks: Ticks a waypoint is tracked at most.
        settle: Ticks a reached gripper-closing waypoint is held (0: none).
        grip_open, grip_closed: The scene's gripper commands (needed with settle > 0); the command in
            effect starts open.

    Attributes:
        pos: (B, T, 3) [m], quat (B, T, 4) wxyz, gripper (B, T): the current chunks.
        index: (B,) int, the waypoint tracked (T: the chunk is done).
        ticks: (B,) int, ticks spent on the current waypoint.
        has_chunk: (B,) bool, a chunk was given.
        chunks: (B,) int, chunks given so far.
    """

    def __init__(self, n_worlds: int, chunk: int, tol: float = SERVO_TOL, max_ticks: int = SERVO_TICKS,
                 settle: int = SERVO_SETTLE, grip_open: float | None = None, grip_closed: float | None = None):
        B, T = int(n_worlds), int(chunk)
        self.tol, self.max_ticks, self.T = float(tol), int(max_ticks), T
        self.settle = int(settle)
        if self.settle > 0 and (grip_open is None or grip_closed is None):
            raise ValueError("WaypointServo: settle > 0 needs the scene's grip_open and grip_closed")
        self.grip_open, self.grip_closed = grip_open, grip_closed
        self.cmd = np.full(B, np.nan if grip_open is None else float(grip_open))  # the gripper command in effect
        self.hold = np.zeros(B, np.int64)  # settle ticks left at the current waypoint
        self.settled = np.zeros(B, bool)  # the current waypoint's settle has begun
        self.pos = np.zeros((B, T, 3))
        self.quat = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (B, T, 1))
        self.gripper = np.zeros((B, T))
        self.index = np.full(B, T, np.int64)
        self.ticks = np.zeros(B, np.int64)
        self.has_chunk = np.zeros(B, bool)
        self.chunks = np.zeros(B, np.int64)

    @property
    def needs_chunk(self) -> np.ndarray:
        """(B,) bool: the world has no chunk yet or is past its chunk's last waypoint."""
        return self.index >= self.T

    def set_chunk(self, rows: np.ndarray, pos: np.ndarray, quat: np.ndarray, gripper: np.ndarray) -> None:
        """New chunks for `rows` (R,): pos (R, T, 3), quat (R, T, 4), gripper (R, T); tracking starts at waypoint 0."""
        self.pos[rows], self.quat[rows], self.gripper[rows] = pos, quat, gripper
        self.index[rows] = 0
        self.ticks[rows] = 0
        self.hold[rows] = 0
        self.settled[rows] = False
        self.has_chunk[rows] = True
        self.chunks[rows] += 1

    def advance(self, tcp: np.ndarray) -> None:
        """Moves every world past the waypoints it has reached or tracked long enough; tcp (B, 3) [m] measured."""
        B = len(self.index)
        for _ in range(self.T + 1):
            live = np.flatnonzero(self.index < self.T)
            if not len(live):
                return
            d = np.linalg.norm(self.pos[live, self.index[live]] - tcp[live], axis=-1)
            ready = (d < self.tol) | (self.ticks[live] >= self.max_ticks)
            if self.settle > 0:
                g = self.gripper[live, self.index[live]]
                closing = self._closed(g) & ~self._closed(self.cmd[live])
                begin = ready & closing & ~self.settled[live]
                self.settled[live[begin]] = True
                self.hold[live[begin]] = self.settle
                ready &= self.hold[live] == 0
            go = live[ready]
            if not len(go):
                return
            self.cmd[go] = self.gripper[go, self.index[go]]
            self.index[go] += 1
            self.ticks[go] = 0
            self.settled[go] = False
        raise AssertionError(f"WaypointServo.advance did not settle for {B} worlds")  # pragma: no cover

    def target(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tick's IK targets: pos (B, 3), quat (B, 4), gripper (B,) (past the chunk: its last waypoint)."""
        b = np.arange(len(self.index))
        k = np.minimum(self.index, self.T - 1)
        return self.pos[b, k], self.quat[b, k], self.gripper[b, k]

    def _closed(self, g: np.ndarray) -> np.ndarray:
        """(n,) bool: the gripper command is nearer the closed value than the open one."""
        return np.abs(g - self.grip_closed) < np.abs(g - self.grip_open)

    def tick(self) -> None:
        """One control tick was run toward `target()`."""
        self.ticks[self.index < self.T] += 1
        np.maximum(self.hold - 1, 0, out=self.hold)


def capped_step(setpoint: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """The tick's IK target position: `target` (B, 3) [m], or the point `max_step` [m] from the last tick's
    setpoint (B, 3) toward it where it lies farther (`servo_speed`: the IK target moves toward a waypoint at a
    bounded speed, and the arm tracks it as it tracks a demo's trajectory, instead of being sent there at once).
    Stepping from the setpoint, not from the measured TCP: the arm's lag behind its target would otherwise slow
    it below the speed and leave it short of a waypoint it holds against gravity."""
    d = target - setpoint
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return np.where(n > max_step, setpoint + d * (max_step / np.maximum(n, 1e-12)), target)


def prefix(rollout: Rollout, n_frames: int) -> Rollout:
    """The first `n_frames` frames of a rollout (per-frame arrays cut, per-episode ones kept)."""
    T = rollout.tcp_pos.shape[1]
    out = {}
    for f in dataclasses.fields(Rollout):
        v = getattr(rollout, f.name)
        if isinstance(v, np.ndarray) and v.ndim >= 2 and v.shape[1] == T and f.name != "target_pos":
            v = v[:, :n_frames]
        elif f.name == "images":
            v = {k: a[:, :n_frames] for k, a in v.items()}
        out[f.name] = v
    return Rollout(**out)


def run_servo_batch(ev, policy, params, chunk: int, cams: list[int], log_rows: list[int], timing: dict):
    """One batch of the servo protocol in `ev.sim` (an `Evaluator`); returns what `Evaluator._run_batch` does,
    plus (B,) the frame each episode ended at and (B,) the chunks it predicted.

    Args:
        ev: The Evaluator (simulator, IK, configuration with protocol "servo").
        policy: The policy.
        params: B episodes.
        chunk: T, waypoints per chunk.
        cams: Simulator camera index of each policy view.
        log_rows: Episodes logged to rerun.
        timing: Seconds per part, accumulated.
    """
    import torch

    from bindgen.mjsim import plan_to_ctrl
    from bindgen.rotation import mat_to_quat, rot6d_to_mat
    from policy.evaluate.execution import IKShortfall, check_chunk

    cfg, task, sim = ev.cfg, ev.task, ev.sim
    B, R, F = len(params), task.record_every, task.n_frames
    dev = ev.torch_device
    views, K, index, q_cmd = ev.start_batch(policy, params, cams)
    track = cfg.servo_waypoints or chunk  # waypoints tracked per chunk (checked against the chunk by the runner)
    servo = WaypointServo(B, track, cfg.servo_tol, cfg.servo_ticks, cfg.servo_settle, task.gripper_open,
                          task.gripper_closed)
    tol = ev.ik.settings
    shortfall = IKShortfall(B)
    last_err = np.zeros((B, 2))  # IK position / rotation error of each world's last tick
    last_target = np.zeros((B, 3))  # and the TCP position it was commanded to [m]
    chunk_frame = np.zeros(B, np.int64)  # the frame each world's current chunk started at
    stopped = np.zeros(B, bool)
    end_frame = np.full(B, F - 1, np.int64)
    stop_outcome: Outcome | None = None  # per row, valid where stopped
    stop_flags = np.zeros((B, 2), bool)
    preds = []
    setpoint = None  # servo_speed: each world's IK target of the last tick (B, 3) [m]
    f = 0
    for t in range(F * R):
        boundary = t % R == 0
        t0 = time.perf_counter()
        if boundary:
            f = t // R
            sim.observe()
        tcp = sim.tcp_now()
        timing["sim"] += time.perf_counter() - t0
        servo.advance(tcp)
        if boundary:
            t0 = time.perf_counter()
            running = np.flatnonzero(~stopped)
            part = prefix(sim.rollout(with_images=False), f + 1).take(running) if f > 0 else None
            if part is not None:
                o = task.evaluate(task, part)
                done = running[o.success]
                if len(done):
                    rows = np.flatnonzero(o.success)
                    if stop_outcome is None:
                        stop_outcome = _empty_outcome(o, B)
                    _put(stop_outcome, done, o.take(rows))
                    stop_flags[done, 0] = np.asarray(part.diverged, bool)[rows]
                    stop_flags[done, 1] = np.asarray(part.overflow, bool)[rows]
                    stopped[done] = True
                    end_frame[done] = f
            timing["score"] = timing.get("score", 0.0) + time.perf_counter() - t0
            if f == F - 1 or stopped.all():
                end_frame[~stopped] = f
                break
            need = np.flatnonzero(servo.needs_chunk & ~stopped)
            if len(need):
                t0 = time.perf_counter()
                rows_t = torch.as_tensor(need, device=dev)
                obs = ev._observation(views, f, B, cams, K, index)
                obs = {k: v[rows_t] for k, v in obs.items()}
                out = policy.predict_action_chunk(obs)
                check_chunk(out, len(need), chunk)
                pos = out["pos"].double().cpu().numpy()
                quat = mat_to_quat(rot6d_to_mat(out["rot6d"].double().cpu().numpy()))
                grip = out["gripper"].double().cpu().numpy()
                logged = [i for i, r in enumerate(need) if r in log_rows]
                if logged:
                    _log_prediction(preds, f, out, pos, need, logged, log_rows)
                again = need[servo.has_chunk[need]]  # a chunk ends: was the arm still off its IK target?
                shortfall.note(again, chunk_frame[again], last_target[again], last_err[again, 0], last_err[again, 1],
                               tol)
                chunk_frame[need] = f
                servo.set_chunk(need, pos[:, :track], quat[:, :track], grip[:, :track])
                servo.advance(tcp)
                timing["policy"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        wp, q, g = servo.target()
        p = wp
        if cfg.servo_speed is not None:  # a setpoint moving toward the waypoint at the speed, from the start's TCP
            p = setpoint = capped_step(tcp if setpoint is None else setpoint, wp, cfg.servo_speed * task.control_dt)
        plan = EEFPlan(pos=p[:, None], quat=q[:, None], gripper=g[:, None], phase=np.zeros((B, 1), np.int8))
        ik = ev.ik.solve(plan, q_cmd)  # one tick (solve, not solve_tick: mink's ik_workers apply)
        q_cmd = ik.qpos[:, -1]
        last_err[:, 0], last_err[:, 1] = ik.pos_err[:, -1], ik.rot_err[:, -1]
        last_target[:] = wp  # a shortfall names the waypoint; its error is the IK's to the setpoint it was given
        ctrl = plan_to_ctrl(task, plan, ik, sim.mjm)
        timing["ik"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        sim.set_ctrl_tick(ctrl[:, 0])
        sim.act_tick()
        servo.tick()
        timing["sim"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    rollout = prefix(sim.rollout(with_images=False), f + 1)
    timing["sim"] += time.perf_counter() - t0
    outcome = task.evaluate(task, rollout)
    diverged, overflow = rollout.diverged.copy(), rollout.overflow.copy()
    if stop_outcome is not None:
        s = np.flatnonzero(stopped)
        _put(outcome, s, stop_outcome.take(s))
        diverged[s], overflow[s] = stop_flags[s, 0], stop_flags[s, 1]
    rec = None
    if log_rows:
        logged = rollout.take(log_rows)
        rows = torch.as_tensor(log_rows, device=dev)
        logged.images = {name: views["images"][c, rows, :f + 1].cpu().numpy()
                         for c, name in enumerate(task.cameras.names)}
        rec = (logged, params.take(log_rows), outcome.take(log_rows), preds)
    return outcome, (diverged, overflow, shortfall.rows), rec, rollout, end_frame, servo.chunks.copy()


def _empty_outcome(like: Outcome, B: int) -> Outcome:
    return Outcome(stages={k: np.zeros(B, v.dtype) for k, v in like.stages.items()},
                   progress=np.zeros(B, like.progress.dtype), success=np.zeros(B, bool),
                   first_frame={k: np.full(B, -1, v.dtype) for k, v in like.first_frame.items()})


def _put(dst: Outcome, rows: np.ndarray, src: Outcome) -> None:
    """dst[rows] = src (every field)."""
    for k in dst.stages:
        dst.stages[k][rows] = src.stages[k]
    dst.progress[rows] = src.progress
    dst.success[rows] = src.success
    for k in dst.first_frame:
        dst.first_frame[k][rows] = src.first_frame[k]


def _log_prediction(preds: list, f: int, out: dict, pos: np.ndarray, need: np.ndarray, logged: list[int],
                    log_rows: list[int]) -> None:
    """Records, for the logged episodes among `need`, a prediction in the rerun layout of the timed protocol
    (rows of all logged episodes; those that did not predict at this frame get NaN)."""
    from policy.evaluate.execution import prediction_record

    _, p, cand, probs = prediction_record(f, out, pos, logged)
    L = len(log_rows)
    full = np.full((L,) + p.shape[1:], np.nan)
    where = [log_rows.index(int(need[i])) for i in logged]
    full[where] = p
    c = pr = None
    if cand is not None:
        c = np.full((L,) + cand.shape[1:], np.nan, cand.dtype)
        pr = np.zeros((L,) + probs.shape[1:], probs.dtype)
        c[where], pr[where] = cand, probs
    preds.append((f, full, c, pr))


def check_servo_config(cfg) -> None:
    """ConfigError for options of the timed protocol given with protocol=servo, and for bad servo parameters."""

    for name in ("n_action_steps", "temporal_ensemble", "episode_s"):
        if getattr(cfg, name) is not None:
            raise ConfigError(f"{name} is an option of the timed protocol; protocol=servo tracks every waypoint and "
                              f"runs up to max_s (give one or the other)")
    for name in ("servo_tol", "max_s"):
        v = getattr(cfg, name)
        if not (is_number(v, numpy=False) and v > 0):
            raise ConfigError(f"EvalConfig.{name} must be a positive number, got {v!r}")
    v = cfg.servo_ticks
    if not is_int(v, 1):
        raise ConfigError(f"EvalConfig.servo_ticks must be a positive integer, got {v!r}")
    v = cfg.servo_settle
    if not is_int(v, 0):
        raise ConfigError(f"EvalConfig.servo_settle must be a non-negative integer, got {v!r}")
    v = cfg.servo_waypoints
    if v is not None and not is_int(v, 1):
        raise ConfigError(f"EvalConfig.servo_waypoints must be a positive integer or None, got {v!r}")
    v = cfg.servo_speed
    if v is not None and not (is_number(v, numpy=False) and v > 0):
        raise ConfigError(f"EvalConfig.servo_speed must be a positive number of m/s or None, got {v!r}")
