"""Viewpoint curricula: which scene-camera distribution the streaming generator draws from at each step.

A curriculum is a schedule `cameras(step) -> camera distribution` that `StreamSource` consults every
time it simulates a new batch; the adaptive one also re-evaluates the current policy now and then
(`wants_update(step)` / `update(policy, step)`, called by the trainer).

* `fixed`: the single training camera throughout.
* `wide`: the widest training distribution (`bindgen.randomize.WIDE`) from the start.
* `linear`: widening linearly from the fixed camera (alpha = 0) to `wide` (alpha = 1) over the first
  `ramp` fraction of training.
* `adaptive`: the `wide` box cut into rows x cols cells; every `every` steps the policy is evaluated
  in closed loop at each cell's center camera and cells are then drawn with weight
  `floor + (100 - progress)`, so poorly solved viewpoints are seen more often.
"""

from __future__ import annotations

import numpy as np

from bindgen.errors import ConfigError, choice
from bindgen.randomize import FIXED, WIDE, CameraMixture, cell_center, sample_episodes, viewpoint_cells

CURRICULA = ("fixed", "wide", "linear", "adaptive")
LINEAR_RAMP = 0.8
"""Default fraction of training over which the linear curriculum widens to `wide`."""


class Curriculum:
    """A constant distribution, never re-evaluated (the `fixed` and `wide` curricula)."""

    def __init__(self, name: str, cameras):
        self.name = name
        self._cameras = cameras

    def cameras(self, step: int):
        return self._cameras

    def wants_update(self, step: int) -> bool:
        return False

    def update(self, policy, step: int) -> dict:
        return {}

    def state_dict(self) -> dict:
        return {"name": self.name}

    def load_state_dict(self, state: dict) -> None:
        pass


class LinearCurriculum(Curriculum):
    def __init__(self, task, steps: int, ramp: float = LINEAR_RAMP):
        if not 0.0 < ramp <= 1.0:
            raise ConfigError(f"linear curriculum ramp must be in (0, 1], got {ramp}")
        super().__init__("linear", None)
        self.task, self.steps, self.ramp = task, int(steps), float(ramp)

    def alpha(self, step: int) -> float:
        return float(min(1.0, step / max(1.0, self.ramp * self.steps)))

    def cameras(self, step: int):
        return WIDE.scaled(self.alpha(step), task=self.task)


class AdaptiveCurriculum(Curriculum):
    """See module docstring.

    Args:
        task: The scene.
        steps: Total training steps.
        rows, cols: Cells of the `wide` box (elevation bands x azimuth sectors).
        every: Steps between re-evaluations (the first at `every`).
        episodes_per_cell: Closed-loop episodes per cell center at each re-evaluation.
        floor: Weight added to every cell (keeps solved cells in the mix).
        seed: Seed of the evaluation episodes (distinct from training seeds).
        eval_kwargs: Extra `EvalConfig` fields (device, nworld, ...).
    """

    def __init__(self, task, steps: int, *, rows: int = 3, cols: int = 4, every: int | None = None,
                 episodes_per_cell: int = 2, floor: float = 10.0, seed: int = 20_000, eval_kwargs=None):
        if rows < 1 or cols < 1 or episodes_per_cell < 1 or floor <= 0:
            raise ConfigError(f"adaptive curriculum needs rows, cols, episodes_per_cell >= 1 and floor > 0, got "
                              f"{rows}, {cols}, {episodes_per_cell}, {floor}")
        super().__init__("adaptive", None)
        self.task, self.steps = task, int(steps)
        self.cells = viewpoint_cells(rows, cols)
        self.every = int(every or max(1, steps // 5))
        self.episodes_per_cell, self.floor, self.seed = int(episodes_per_cell), float(floor), int(seed)
        self.eval_kwargs = dict(eval_kwargs or {})
        self.weights = np.ones(len(self.cells))
        self.progress: np.ndarray | None = None
        self.history: list[dict] = []

    def cameras(self, step: int):
        return CameraMixture(tuple(self.cells), tuple(float(w) for w in self.weights))

    def wants_update(self, step: int) -> bool:
        return step > 0 and step % self.every == 0 and step < self.steps

    def evaluation_params(self):
        """The evaluation episodes: `episodes_per_cell` at each cell's center camera, cell-major."""
        from bindgen.types import EpisodeParams

        k = self.episodes_per_cell
        parts = [sample_episodes(self.task, self.seed, np.arange(c * k, (c + 1) * k), cameras=cell_center(cell))
                 for c, cell in enumerate(self.cells)]
        return EpisodeParams.concat(parts)

    def update(self, policy, step: int) -> dict:
        from policy.evaluate import EvalConfig, evaluate

        params = self.evaluation_params()
        cfg = EvalConfig(scene=self.task.name, n=len(params), seed=self.seed, **self.eval_kwargs)
        was_training = policy.training
        policy.eval()
        try:
            res = evaluate(policy, cfg, params=params)
        finally:
            policy.train(was_training)
        k = self.episodes_per_cell
        prog = np.asarray(res.outcome.progress, dtype=np.float64).reshape(len(self.cells), k).mean(1)
        self.progress = prog
        self.weights = self.floor + (100.0 - prog)
        rec = {"step": int(step), "cell_progress": prog.round(1).tolist(),
               "weights": (self.weights / self.weights.sum()).round(4).tolist()}
        self.history.append(rec)
        return rec

    def state_dict(self) -> dict:
        return {"name": self.name, "weights": self.weights.tolist(), "history": self.history}

    def load_state_dict(self, state: dict) -> None:
        self.weights = np.asarray(state["weights"], dtype=np.float64)
        self.history = list(state.get("history", []))


def make_curriculum(name: str, task, steps: int, **kwargs) -> Curriculum:
    """The curriculum `name` (one of CURRICULA) for a run of `steps` training steps."""
    choice("curriculum", name, CURRICULA)
    if name == "fixed":
        return Curriculum("fixed", FIXED)
    if name == "wide":
        return Curriculum("wide", WIDE)
    if name == "linear":
        return LinearCurriculum(task, steps, **kwargs)
    return AdaptiveCurriculum(task, steps, **kwargs)
