"""The one trainer for every policy: dataset or streaming simulator in, checkpoints and metrics out.

What lives where: `config` (TrainConfig, run directory, resume checks), `run` (the run's pieces: distributed
setup, source, policy config from the data, optimizer and schedule, collectives, stop signal), `loop`
(`train`, the loop itself), `cli` (`bindgen train` and `python -m policy.train`).

    just train policy=bind source=stream pool=50 steps=20000
    just train policy=act source=data/cube batch=64
    torchrun --nproc_per_node 4 -m policy.train policy=bind source=stream   # DDP, one shard per rank

`train(TrainConfig(...)) -> run_dir` reads top to bottom:

    source  <- make_source(...)                      stream (simulator on the trainer's device) or dataset
    policy  <- make_policy(name, config adapted to the data's views / image size / gripper commands and, for
               BIND, its TCP height range: resolve_height_range)
               policy.processor.set_stats(source.stats())
    AdamW (weight decay on matrices only) + linear warmup -> cosine decay to min_lr_ratio * lr
    for step in range(start, steps):
        batch = next(source); with autocast(bf16): loss, logs = policy(batch)
        backward; clip grad norm; optimizer step; scheduler step
        every log_every steps: one host sync -> progress bar + metrics.jsonl (window means)
        every ckpt_every steps and at the end: run_dir/last.pt

Nothing is synced to the host between log/checkpoint steps: losses, logs and the grad norm are summed
on the device and read once per log window.

Run directory: config.json (train + policy config, and where BIND's height range came from), metrics.jsonl
(one JSON line per log step), last.pt (latest checkpoint, see `policy.checkpoint`), summary.json (final
metrics and, per rank, steps taken, data shard and a parameter fingerprint).

SIGTERM or Ctrl-C (SIGINT) stops the run after the current step with a checkpoint of that step (a
second Ctrl-C stops at once; repeated SIGTERMs do not): a preempted or timed-out run loses nothing, and
`resume=true` goes on.
The command exits with 128 + the signal's number. Under DDP the ranks agree on stopping at a log
step (the window's all-reduce carries the flag), so a stop waits at most `log_every` steps.

Resume (`resume=True` or a checkpoint path) restores the step count, model, optimizer, scheduler,
RNG and sampler states: k steps + resume to 2k give the same parameters as 2k straight (dataset and
fixed-pool sources). An endless stream resumes on fresh episodes (after the ones already simulated).

DDP: under `torchrun` (RANK / WORLD_SIZE / LOCAL_RANK set) every rank trains on its own shard
(stream: disjoint episode-index ranges; dataset: a rank-dependent sampling seed) for the same
number of steps with the per-rank `batch_size` (global batch = batch_size x world size); rank 0
writes the run directory and shows the bar.
"""

from policy.train.cli import cmd_train, config_from_words, main, train_options
from policy.train.config import (
    AMP_MODES,
    DEFAULT_RES,
    RESUMABLE_CHANGES,
    RUN_FILES,
    TrainConfig,
    check_resumable,
    default_run_dir,
    find_resume,
)
from policy.train.loop import train
from policy.train.run import (
    BUDGET_SPREAD,
    Dist,
    StopSignal,
    adapt_policy_config,
    budget_nworld,
    build_curriculum,
    build_source,
    data_info,
    lr_factor,
    make_optimizer,
    param_fingerprint,
    resolve_height_range,
    setup_distributed,
    wrap_ddp,
)

__all__ = [
    "AMP_MODES", "BUDGET_SPREAD", "DEFAULT_RES", "RESUMABLE_CHANGES", "RUN_FILES", "Dist", "StopSignal",
    "TrainConfig", "adapt_policy_config", "budget_nworld", "build_curriculum", "build_source", "check_resumable",
    "cmd_train", "config_from_words", "data_info", "default_run_dir", "find_resume", "lr_factor", "main",
    "make_optimizer", "param_fingerprint", "resolve_height_range", "setup_distributed", "train", "train_options",
    "wrap_ddp",
]
