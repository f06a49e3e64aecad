"""Closed-loop evaluation of a policy in batched mujoco-warp (`just eval ckpt=... split=... cameras=...`).

What lives where: `config` (EvalConfig, EvalResult, defaults), `scripted` (ExpertPolicy, FrozenPolicy),
`execution` (a chunk to per-tick targets, temporal ensembling), `runner` (the Evaluator loop, `evaluate`),
`report` (summary.json, episodes.jsonl, grid.png, the rerun log), `cli` (`bindgen eval`). The servo
protocol is `policy.servo`.

All evaluation episodes run in parallel (`nworld` worlds; more episodes run in consecutive batches).
Per batch:

  load + reset -> per frame f: observe (record + render frame f) ->
      every `n_action_steps` frames: obs from the device records (no host copy of images) ->
          policy.predict_action_chunk(obs) -> the chunk's TCP targets, one per control tick ->
          IK (warm-started, kinematic) -> actuator commands
      -> set_ctrl(the frame's record_every ticks) -> act
  -> rollout -> task.evaluate -> progress (0-100), success, stages per episode.

Execution of a chunk: the policy's action a_k (k = 0 .. T-1, predicted at frame f) is the commanded
TCP pose at frame f + k, i.e. the target of tick (f + k) * record_every (the training data's
convention, `policy.data`). The ticks between two frames interpolate between consecutive actions:
tick (f + k) * R + j, j = 0 .. R-1, targets a_k + (j / R) (a_{k+1} - a_k) (position and gripper
command linearly, orientation by slerp). Nothing follows the chunk's last action (k = T-1): it is
held for its R ticks (`last_action="hold"`, the default: only predicted targets are commanded) or
continued at the chunk's last velocity (`"extrapolate"`: a_T = 2 a_{T-1} - a_{T-2}, orientation
likewise, gripper clipped to the task's range). `n_action_steps < chunk` interpolates every executed
step. Holding stalls the target for one frame per chunk: the scripted expert replayed this way
deviates from its open-loop rollout by up to ~2 cm (TCP) at chunk 8, ~5 mm extrapolating and
~2 mm with n_action_steps = chunk - 1.

IK keeps a commanded (kinematic) arm configuration per world, starting at `task.home_qpos` and
warm-started tick to tick, like the expert's open-loop IK; the measured state never enters it, so
the executed ticks of a chunk are solved by one `IKSolver.solve` call right after the prediction
(the same as one `solve_tick` per tick, in one host round trip). ctrl = [arm joints from IK, gripper
actuator from the interpolated gripper command].

Observation (`policy.base` format) at frame f, for the policy's views (by camera name):
images uint8 (B, N, H, W, 3) (a strided view of the simulator's image buffer when the views are the
task's cameras in order), intrinsics (B, N, 3, 3) [px], extrinsics (B, N, 4, 4) world -> camera
(the wrist camera moves), state (B, 10) = [TCP pos, rot6d, gripper opening] measured at frame f,
plus "frame" (B,) and "episode_index" (B,) int64 (used by scripted policies, and by the diffusion policy to
seed its sampling noise per episode and frame, so repeated evaluations give the same episodes).

Outputs (`write_summary`): summary.json, episodes.jsonl and, for the viewpoint grid, grid.png, a
14 x 14 heatmap of mean progress indexed [elevation row, azimuth column] as `grid_viewpoints`.
With `rerun=PATH.rrd`, the first `max_rerun_episodes` episodes are logged (`bindgen.viz` layout):
world/episode_<i>/... cameras (pose, Pinhole, image per frame), object, target and the executed
(measured) TCP path; world/episode_<i>/policy/predicted/chunk the predicted TCP chunk at every
prediction; for BIND world/episode_<i>/policy/candidates the candidate volume (at most
MAX_CANDIDATE_POINTS: the most probable tenth, then a strided subset) colored by the probability of
the chunk's first step.

Protocols (`protocol=`): "timed" is the above (waypoint k of a chunk at its time, `chunk_stride` K frames
apart: waypoint k is frame f + k K, the ticks in between interpolated over K * record_every ticks);
"servo" is the BIND reference's (`policy.servo`): each waypoint is tracked until the TCP is within 5 mm of it
or 25 ticks have passed, a new chunk after the last, up to `max_s` = 30 s, and an episode stops once it has
succeeded. Both score the stages over the whole episode and success on its last frame.

On CUDA the simulator's graphs, the torch policy and the copies all run on torch's current stream,
so no explicit synchronization is needed between them.
"""

from policy.evaluate.cli import cmd_eval, eval_options, train_setting
from policy.evaluate.config import (
    DEFAULT_N,
    DEFAULT_SEED,
    IK_CHOICES,
    MAX_NWORLD,
    PROTOCOLS,
    EvalConfig,
    EvalResult,
)
from policy.evaluate.execution import (
    LAST_ACTION,
    MAX_CANDIDATE_POINTS,
    TemporalEnsemble,
    check_chunk,
    chunk_to_ticks,
    prediction_record,
    slerp,
)
from policy.evaluate.report import grid_axes, write_heatmap, write_rerun, write_summary
from policy.evaluate.runner import Evaluator, concat_rollouts, evaluate, grid_progress
from policy.evaluate.scripted import ExpertPolicy, FrozenPolicy, ScriptedConfig

__all__ = [
    "DEFAULT_N", "DEFAULT_SEED", "IK_CHOICES", "LAST_ACTION", "MAX_CANDIDATE_POINTS", "MAX_NWORLD", "PROTOCOLS",
    "EvalConfig", "EvalResult", "Evaluator", "ExpertPolicy", "FrozenPolicy", "ScriptedConfig", "TemporalEnsemble",
    "check_chunk", "chunk_to_ticks", "cmd_eval", "concat_rollouts", "eval_options", "evaluate", "grid_axes",
    "grid_progress", "prediction_record", "slerp", "train_setting", "write_heatmap", "write_rerun", "write_summary",
]
