"""Chunk execution on the host (numpy): a chunk's actions to per-tick TCP targets (`chunk_to_ticks`, `slerp`),
ACT temporal ensembling (`TemporalEnsemble`), and the checks and host copies of a prediction shared by both
protocols (`policy.evaluate.runner`, `policy.servo`)."""

from __future__ import annotations

import math

import numpy as np

from bindgen.errors import ConfigError, ShapeError, choice

MAX_CANDIDATE_POINTS = 20_000
"""Candidate points logged to rerun per prediction (`prediction_record`): the most probable ones first, then a
strided subset."""

LAST_ACTION = ("hold", "extrapolate")
"""How the last action of an executed chunk reaches the next frame (see `policy.evaluate`)."""


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (wxyz) along the shorter arc.

    Args:
        q0, q1: S + (4,) endpoints.
        s: S interpolation factors in [0, 1] (broadcast against S).

    Returns:
        S + (4,) unit quaternions.
    """
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64)
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    s = np.asarray(s, np.float64)[..., None]
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-6  # (nearly) identical: linear interpolation is exact to rounding
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / np.where(small, 1.0, sin))
    w1 = np.where(small, s, np.sin(s * theta) / np.where(small, 1.0, sin))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def chunk_to_ticks(pos: np.ndarray, quat: np.ndarray, gripper: np.ndarray, n_steps: int, record_every: int,
                   last: str = "hold", gripper_range: tuple[float, float] | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-tick targets of the first `n_steps` actions of chunks (see `policy.evaluate`).

    Args:
        pos: (B, T, 3) [m] TCP positions, one per frame.
        quat: (B, T, 4) TCP orientations (wxyz).
        gripper: (B, T) gripper commands.
        n_steps: Actions executed (1 <= n_steps <= T).
        record_every: Control ticks R per frame.
        last: After the last action: "hold" it, or "extrapolate" a_T = 2 a_{T-1} - a_{T-2} (orientation:
            q_{T-1} q_{T-2}^-1 q_{T-1}); a chunk of one action is always held.
        gripper_range: (lo, hi) the extrapolated gripper command is clipped to.

    Returns:
        pos (B, n_steps * R, 3), quat (B, n_steps * R, 4), gripper (B, n_steps * R): tick k * R + j
        interpolates actions k and k + 1 at j / R (k + 1 = T: held or extrapolated).
    """
    from bindgen.rotation import quat_mul

    choice("last_action", last, LAST_ACTION)
    T = pos.shape[1]
    if not 1 <= n_steps <= T:
        raise ConfigError(f"n_action_steps must be in [1, chunk={T}], got {n_steps}")
    if last == "extrapolate" and T >= 2 and n_steps == T:
        g_next = 2.0 * gripper[:, -1:] - gripper[:, -2:-1]
        if gripper_range is not None:
            g_next = np.clip(g_next, *gripper_range)
        inv = quat[:, -2:-1] * np.array([1.0, -1.0, -1.0, -1.0])
        pos = np.concatenate([pos, 2.0 * pos[:, -1:] - pos[:, -2:-1]], 1)
        quat = np.concatenate([quat, quat_mul(quat_mul(quat[:, -1:], inv), quat[:, -1:])], 1)
        gripper = np.concatenate([gripper, g_next], 1)
        T += 1
    R = record_every
    k = np.repeat(np.arange(n_steps), R)
    k1 = np.minimum(k + 1, T - 1)
    s = np.tile(np.arange(R) / R, n_steps)
    p = pos[:, k] + s[None, :, None] * (pos[:, k1] - pos[:, k])
    g = gripper[:, k] + s[None] * (gripper[:, k1] - gripper[:, k])
    q = slerp(quat[:, k], quat[:, k1], np.broadcast_to(s, quat.shape[:1] + s.shape))
    return p, q, g


class TemporalEnsemble:
    """ACT's temporal ensembling: a chunk is predicted at every frame and the target of frame t is the
    weighted mean of what every chunk still covering t predicted for it.

    The chunk predicted at frame g covers frames g .. g + T - 1 (action k is frame g + k). Chunk weights are
    exp(-m i), i = 0 for the oldest covering chunk (ACT's convention: m = 0.01 weighs them nearly equally,
    larger m favors the oldest). Positions and gripper commands are averaged linearly, orientations as
    sign-aligned quaternions (to the newest chunk's), then normalized.

    Args:
        m: The weight decay (>= 0).
        chunk: T, actions per chunk.
    """

    def __init__(self, m: float, chunk: int):
        if not (isinstance(m, (int, float)) and not isinstance(m, bool) and math.isfinite(m) and m >= 0):
            raise ConfigError(f"temporal_ensemble must be a number >= 0, got {m!r}")
        self.m, self.T = float(m), int(chunk)
        self.chunks: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # frame g -> (pos, quat, grip)

    def add(self, g: int, pos: np.ndarray, quat: np.ndarray, gripper: np.ndarray) -> None:
        """Records the chunk predicted at frame g: pos (B, T, 3), quat (B, T, 4) wxyz, gripper (B, T)."""
        self.chunks[g] = (np.asarray(pos, np.float64), np.asarray(quat, np.float64), np.asarray(gripper, np.float64))
        for old in [k for k in self.chunks if k <= g - self.T]:  # covers no frame >= g any more
            del self.chunks[old]

    def target(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ensembled (pos (B, 3), quat (B, 4), gripper (B,)) of frame t from the chunks recorded so far."""
        gs = sorted(g for g in self.chunks if g <= t < g + self.T)
        if not gs:
            raise ConfigError(f"no recorded chunk covers frame {t}")
        w = np.exp(-self.m * np.arange(len(gs)))
        w = w / w.sum()
        pos = sum(wi * self.chunks[g][0][:, t - g] for wi, g in zip(w, gs, strict=True))
        grip = sum(wi * self.chunks[g][2][:, t - g] for wi, g in zip(w, gs, strict=True))
        ref = self.chunks[gs[-1]][1][:, t - gs[-1]]
        quat = np.zeros_like(ref)
        for wi, g in zip(w, gs, strict=True):
            q = self.chunks[g][1][:, t - g]
            quat += wi * np.where(np.sum(q * ref, -1, keepdims=True) < 0, -q, q)
        quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
        return pos, quat, grip


class IKShortfall:
    """Each world's first IK shortfall: the arm still off a commanded waypoint by more than the IK's tolerance
    at the end of an executed chunk (where the policy pointed outside what the arm reached).

    `rows` (B, 6) float64: [frame the chunk started at (-1: none), commanded TCP x, y, z [m] world frame,
    position error [m], rotation error [rad]] (NaN where none).
    """

    def __init__(self, B: int):
        self.rows = np.full((B, 6), np.nan)
        self.rows[:, 0] = -1.0

    def note(self, worlds: np.ndarray, frame, target: np.ndarray, pos_err: np.ndarray, rot_err: np.ndarray,
             tol) -> None:
        """Worlds `worlds` (m,) ended chunks started at `frame` (an int, or (m,) per world) off `target` (m, 3) [m]
        by `pos_err` (m,) [m] and `rot_err` (m,) [rad]; `tol`: the IK's settings (pos_tol [m], rot_tol [rad]).
        Keeps each world's first."""
        worlds = np.asarray(worlds)
        short = (pos_err > tol.pos_tol) | (rot_err > tol.rot_tol)
        new = short & (self.rows[worlds, 0] < 0)
        w = worlds[new]
        self.rows[w, 0] = np.broadcast_to(frame, worlds.shape)[new]
        self.rows[w, 1:4] = target[new]
        self.rows[w, 4], self.rows[w, 5] = pos_err[new], rot_err[new]


def shortfall_causes(rows: np.ndarray, tol) -> dict[str, int]:
    """How many first shortfalls (IKShortfall.rows) were in position alone, rotation alone, or both."""
    hit = rows[:, 0] >= 0
    pos, rot = hit & (rows[:, 4] > tol.pos_tol), hit & (rows[:, 5] > tol.rot_tol)
    return {"position": int((pos & ~rot).sum()), "rotation": int((rot & ~pos).sum()), "both": int((pos & rot).sum())}


def check_chunk(out: dict, B: int, T: int) -> None:
    want = {"pos": (B, T, 3), "rot6d": (B, T, 6), "gripper": (B, T)}
    for k, shape in want.items():
        if k not in out:
            raise ShapeError(f"predict_action_chunk must return {list(want)}; {k!r} is missing")
        if tuple(out[k].shape) != shape:
            raise ShapeError(f"predict_action_chunk()[{k!r}] has shape {tuple(out[k].shape)}, expected {shape} "
                             f"(B={B} episodes, chunk T={T})")


def prediction_record(f: int, out: dict, pos: np.ndarray, rows: list[int]):
    """Host copies, for the logged episodes only, of a prediction: its chunk and candidate cloud."""
    cand = probs = None
    if "candidates" in out and "probs" in out:
        import torch

        c, p = out["candidates"][rows], out["probs"][rows, 0].float()  # (L, V, 3), (L, V): the chunk's first step
        V = p.shape[-1]
        if V > MAX_CANDIDATE_POINTS:
            top = torch.topk(p, MAX_CANDIDATE_POINTS // 10, dim=-1).indices
            stride = -(-V // (MAX_CANDIDATE_POINTS - top.shape[-1]))
            rest = torch.arange(0, V, stride, device=p.device).expand(len(rows), -1)
            sel = torch.cat([top, rest], -1)
            c, p = c.gather(1, sel[..., None].expand(-1, -1, 3)), p.gather(1, sel)
        cand, probs = c.float().cpu().numpy(), p.cpu().numpy()
    return f, pos[rows], cand, probs
