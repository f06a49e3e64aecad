"""Scripted reference policies for evaluation: the expert replayed through the policy interface
(`ExpertPolicy`) and a policy that holds one action (`FrozenPolicy`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bindgen.errors import ConfigError
from bindgen.options import is_int
from bindgen.rotation import mat_to_rot6d, quat_to_mat
from bindgen.types import EpisodeParams, SceneTask


@dataclass(frozen=True)
class ScriptedConfig:
    """What the evaluator reads of a scripted policy (the `PolicyConfig` fields it needs)."""

    chunk: int
    views: tuple[str, ...]
    image_size: tuple[int, int] | None = None
    chunk_stride: int = 1


class ExpertPolicy:
    """The scripted expert as a policy: predicts the expert plan's actions at the current frames.

    Action k of the chunk predicted at frame f is the plan's commanded TCP pose and gripper command at
    frame f + k K (the training data's action, `bindgen.expert.plan_action`; K = `stride`), held at the
    last frame. Episodes are identified by obs["episode_index"], the current frame by obs["frame"].

    Args:
        task: The scene.
        params: The episodes it will be asked about (a superset of every evaluated batch).
        chunk: Actions per predicted chunk.
        stride: K, frames between a chunk's actions (`PolicyConfig.chunk_stride`).
    """

    def __init__(self, task: SceneTask, params: EpisodeParams, chunk: int = 8, stride: int = 1):
        from bindgen.expert import plan_action

        if not is_int(chunk, 1):
            raise ConfigError(f"ExpertPolicy chunk must be a positive integer, got {chunk!r}")
        if not is_int(stride, 1):
            raise ConfigError(f"ExpertPolicy stride must be a positive integer, got {stride!r}")
        self.name = "expert"
        self.config = ScriptedConfig(chunk=int(chunk), views=tuple(task.cameras.names), chunk_stride=int(stride))
        self.actions = plan_action(task.expert(task, params), task.record_every, task.n_frames)  # (E, F, 10)
        self._row = {int(i): r for r, i in enumerate(params.index)}

    def reset(self) -> None:
        pass

    def predict_action_chunk(self, obs: dict) -> dict:
        import torch

        index = obs["episode_index"].cpu().numpy()
        missing = [int(i) for i in index if int(i) not in self._row]
        if missing:
            raise ConfigError(f"ExpertPolicy has no plan for episodes {missing[:5]}; it was built for "
                              f"{len(self._row)} episodes")
        rows = np.array([self._row[int(i)] for i in index])
        F = self.actions.shape[1]
        k = self.config.chunk_stride * np.arange(self.config.chunk)
        frames = np.minimum(obs["frame"].cpu().numpy()[:, None] + k, F - 1)
        a = torch.as_tensor(self.actions[rows[:, None], frames], device=obs["state"].device)
        return {"pos": a[..., :3], "rot6d": a[..., 3:9], "gripper": a[..., 9]}


class FrozenPolicy:
    """Holds the home pose with the gripper open (scores 0: the reference floor)."""

    def __init__(self, task: SceneTask, chunk: int = 8):
        from bindgen.expert import home_tcp

        if not is_int(chunk, 1):
            raise ConfigError(f"FrozenPolicy chunk must be a positive integer, got {chunk!r}")
        self.name = "frozen"
        self.config = ScriptedConfig(chunk=int(chunk), views=tuple(task.cameras.names))
        pos, quat = home_tcp(task)
        self.action = np.concatenate([pos, mat_to_rot6d(quat_to_mat(quat)), [task.gripper_open]]).astype(np.float32)

    def reset(self) -> None:
        pass

    def predict_action_chunk(self, obs: dict) -> dict:
        import torch

        B = obs["state"].shape[0]
        a = torch.as_tensor(self.action, device=obs["state"].device).expand(B, self.config.chunk, 10)
        return {"pos": a[..., :3], "rot6d": a[..., 3:9], "gripper": a[..., 9]}
