"""`train`: the training loop, one function that reads top to bottom (see `policy.train`)."""

from __future__ import annotations

import gc
import json
import signal
import time
from contextlib import nullcontext
from pathlib import Path

import torch

from bindgen.errors import ConfigError, Interrupted
from bindgen.outdir import json_safe, write_text_atomic
from policy.checkpoint import LAST, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from policy.train.augment import Augment, parse_augment
from policy.train.config import (
    TrainConfig,
    check_resumable,
    compile_model,
    default_run_dir,
    find_resume,
    resolve_compile,
)
from policy.train.run import (
    StopSignal,
    _all_gather,
    _broadcast,
    _clear_run,
    _shard_info,
    _trim_metrics,
    adapt_policy_config,
    build_curriculum,
    build_source,
    data_info,
    lr_factor,
    make_optimizer,
    resolve_height_range,
    setup_distributed,
    wrap_ddp,
)


def train(cfg: TrainConfig, source=None) -> Path:
    """Trains `cfg.policy` on `cfg.source` (see `policy.train`); returns the run directory.

    Args:
        cfg: The run.
        source: Optional prebuilt source matching `cfg` (e.g. one stream shared by several benchmark
            runs); it is used as is (its sampler state restored on resume) and left open.
    """
    from bindgen.dataset import _mkdirs
    from policy import make_policy
    from policy.config import config_from_dict, config_to_dict, model_fields, stored_config

    t_call = time.perf_counter()
    dist = setup_distributed(cfg.device)
    run_dir = Path(cfg.out) if cfg.out else default_run_dir(cfg)
    if isinstance(cfg.resume, str) and not cfg.out:
        run_dir = Path(cfg.resume) if Path(cfg.resume).is_dir() else Path(cfg.resume).parent
    own_source = source is None
    stop = StopSignal()
    tf32_before = None  # torch's TF32 matmul flag as it was, while this run changed it
    created: list[Path] = []
    try:
        stop.__enter__()
        # ---- resume? ----------------------------------------------------------------------------
        ckpt_path = find_resume(cfg, run_dir)
        ckpt = load_checkpoint(ckpt_path, map_location="cpu") if ckpt_path is not None else None
        start = 0
        if ckpt is not None:
            check_resumable(ckpt.get("train_config"), cfg, ckpt_path)
            start = int(ckpt["step"])
            if start >= cfg.steps:
                if dist.main:
                    print(f"{ckpt_path} is already at step {start} >= steps={cfg.steps}; nothing to do")
                return run_dir
        if dist.main:
            created = _mkdirs(run_dir)  # removed again if the run fails before writing anything there
            if ckpt is None:
                _clear_run(run_dir)
            else:
                _trim_metrics(run_dir / "metrics.jsonl", start)

        # ---- data and policy ----------------------------------------------------------------------
        torch.manual_seed(cfg.seed)
        base_cfg = config_from_dict(cfg.policy, cfg.overrides)
        chunk, stride = base_cfg.chunk, base_cfg.chunk_stride
        curriculum = build_curriculum(cfg, dist, ckpt)
        if own_source:
            source = build_source(cfg, dist, chunk, ckpt, curriculum, start, stride)
        elif source.chunk != chunk:
            raise ConfigError(f"the given source yields chunks of {source.chunk} actions, the policy predicts {chunk}")
        elif getattr(source, "stride", 1) != stride:
            raise ConfigError(f"the given source yields chunks {getattr(source, 'stride', 1)} frames apart, the "
                              f"policy's chunk_stride is {stride}")
        pcfg = adapt_policy_config(cfg, source)
        stats = _broadcast(source.stats(), dist)  # every rank normalizes with rank 0's shard stats
        pcfg, height_info = resolve_height_range(cfg, pcfg, source, stats, ckpt)
        if ckpt is not None:
            # A checkpoint written before a config field existed has it as it was trained (`stored_config`); how
            # the policy computes (`policy.config.COMPUTE_FIELDS`, e.g. the scorer backend) may change.
            name = ckpt.get("policy", cfg.policy)
            old_pcfg = config_to_dict(stored_config(name, ckpt["policy_config"]))
            if json_safe(model_fields(name, old_pcfg)) != json_safe(model_fields(name, config_to_dict(pcfg))):
                raise ConfigError(f"cannot resume from {ckpt_path}: its policy config differs from this data's "
                                  f"({ckpt['policy_config']} vs {config_to_dict(pcfg)})")
        policy = make_policy(cfg.policy, pcfg, stats=stats).to(dist.device)
        if ckpt is not None:
            policy.load_state_dict(ckpt["model"])
        torch.manual_seed(cfg.seed + 1000 * dist.rank + start)  # per-rank dropout streams
        model = wrap_ddp(policy, dist) if dist.enabled else policy
        compile_mode = resolve_compile(cfg.compile, dist.device, dist.enabled)
        if compile_mode != "off":  # the step's model only: checkpoints, evaluations and the curriculum use `policy`
            model = compile_model(model, compile_mode)
        optimizer = make_optimizer(policy, cfg)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg))
        if ckpt is not None:
            optimizer.load_state_dict(ckpt["optimizer"])
            scheduler.load_state_dict(ckpt["scheduler"])
            extra = ckpt.get("extra") or {}
            rngs, samplers = extra.get("rng_states") or [], extra.get("sampler_states") or []
            same_world = len(rngs) == len(samplers) == dist.world_size
            set_rng_state(rngs[dist.rank] if same_world else ckpt["rng"])
            if same_world:  # else each rank keeps its fresh sampler seed
                source.sample_rng.set_state(samplers[dist.rank])
        amp = cfg.amp == "bf16" or (cfg.amp == "auto" and dist.device.type == "cuda")
        autocast = (lambda: torch.autocast(dist.device.type, dtype=torch.bfloat16)) if amp else nullcontext
        if amp and dist.device.type == "cuda":
            # Mixed precision also lets the float32 GEMMs autocast leaves (the scorer's logits, kept float32) run
            # on TF32 tensor cores: 1.16 ms of the graphed B64 P56 step without, 52.00 -> 49.93 ms eager (H200,
            # 2026-12-24, docs/kernels.md). Restored when the run ends (`finally` below).
            tf32_before = torch.backends.cuda.matmul.allow_tf32
            torch.backends.cuda.matmul.allow_tf32 = True
        train_dict = cfg.to_dict()
        if dist.main:
            write_text_atomic(run_dir / "config.json", json.dumps(json_safe(
                {"train": train_dict, "policy": cfg.policy, "policy_config": config_to_dict(pcfg),
                 "source": source.describe(), "height_range": height_info, "world_size": dist.world_size}),
                indent=2) + "\n")

        # Wall seconds of this run's training calls so far (setup, data, steps, checkpoints), summed over resumes.
        seconds_before = float((ckpt.get("extra") or {}).get("train_seconds", 0.0)) if ckpt is not None else 0.0

        def train_seconds() -> float:
            return seconds_before + time.perf_counter() - t_call

        def curriculum_state():
            return json_safe(curriculum.state_dict()) if curriculum is not None else None

        def update_curriculum(step: int) -> None:
            """Adaptive curriculum: rank 0 evaluates the policy in closed loop, every rank takes its weights."""
            rec = None
            if dist.main:
                rec = curriculum.update(policy, step)
                if metrics_file is not None:
                    metrics_file.write(json.dumps(json_safe({"step": step, "curriculum": rec})) + "\n")
                    metrics_file.flush()
            curriculum.load_state_dict(_broadcast(curriculum_state(), dist))
            model.train()

        def checkpoint(step: int) -> None:
            states = _all_gather((rng_state(), source.sample_rng.get_state()), dist)  # collective: all ranks
            if dist.main:
                save_checkpoint(run_dir / LAST, policy=policy, optimizer=optimizer, scheduler=scheduler, step=step,
                                train_config=train_dict,
                                extra={"source": json_safe(source.describe()), "data": json_safe(data_info(cfg)),
                                       "world_size": dist.world_size, "curriculum": curriculum_state(),
                                       "train_seconds": train_seconds(),
                                       "rng_states": [r for r, _ in states], "sampler_states": [g for _, g in states]})

        # ---- loop ---------------------------------------------------------------------------------
        bar = None
        if dist.main and cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=start, desc=f"train {cfg.policy}", dynamic_ncols=True)
        metrics_file = open(run_dir / "metrics.jsonl", "a") if dist.main else None  # noqa: SIM115
        params = [p for p in policy.parameters() if p.requires_grad]
        max_norm = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
        keys: list[str] | None = None
        window = None  # device-side sums of [loss, *logs, grad_norm] since the last log line
        n_window, t_window, last, done = 0, time.perf_counter(), {}, start
        model.train()
        kinds = parse_augment(cfg.augment)
        augment = Augment(kinds, cfg.aug_shift_px, cfg.aug_color, cfg.seed * 1009 + dist.rank) if kinds else None
        for step in range(start, cfg.steps):
            batch = next(source)
            if augment is not None:
                batch = augment(batch, step)
            with autocast():
                loss, logs = model(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
            optimizer.step()
            scheduler.step()

            if keys is None:
                keys = ["loss"] + [k for k in logs if k != "loss"] + ["grad_norm"]
            vals = torch.stack([loss.detach().float()] + [logs[k].float() for k in keys[1:-1]] + [grad_norm.float()])
            window = vals if window is None else window + vals
            n_window += 1
            done = step + 1
            if bar is not None:
                bar.update(1)
            stopping = stop.signum is not None and not dist.enabled  # DDP: decided below, at a log step
            if done % cfg.log_every == 0 or done == cfg.steps:
                # the stop flag rides along (under DDP > 0 after the sum if any rank was signalled)
                window = torch.cat([window, window.new_tensor([float(stop.signum is not None)])])
                if dist.enabled:
                    torch.distributed.all_reduce(window)
                    window = window / dist.world_size
                *means, n_stop = (window / n_window).tolist()  # the one host sync of the window
                if n_stop > 0:
                    stopping = True
                    stop.signum = stop.signum or signal.SIGTERM
                now = time.perf_counter()
                last = {"step": done, **{k: v for k, v in zip(keys, means, strict=True)},
                        "lr": cfg.lr * lr_factor(done - 1, cfg),  # the LR of this step
                        "samples_per_s": n_window * cfg.batch_size * dist.world_size / max(now - t_window, 1e-9)}
                if metrics_file is not None:
                    metrics_file.write(json.dumps(last) + "\n")
                    metrics_file.flush()
                if bar is not None:
                    bar.set_postfix(loss=f"{last['loss']:.4f}", sps=f"{last['samples_per_s']:.0f}")
                window, n_window, t_window = None, 0, time.perf_counter()
            if curriculum is not None and curriculum.wants_update(done):
                update_curriculum(done)
                t_window = time.perf_counter() if n_window == 0 else t_window
            if (cfg.ckpt_every and done % cfg.ckpt_every == 0) or done == cfg.steps or stopping:
                checkpoint(done)
                t_window = time.perf_counter() if n_window == 0 else t_window
            if stopping:
                break
        if bar is not None:
            bar.close()
        if metrics_file is not None:
            metrics_file.close()
        if done < cfg.steps:
            raise Interrupted(f"{signal.Signals(stop.signum).name} at step {done} of {cfg.steps}; checkpoint "
                              f"{run_dir / LAST} saved; the same command with resume=true goes on from there",
                              stop.signum)

        # ---- summary -------------------------------------------------------------------------------
        ranks = _all_gather(_shard_info(source, dist, done, policy), dist)
        if dist.main:
            summary = {"run_dir": str(run_dir), "policy": cfg.policy, "steps": cfg.steps, "resumed_from": start,
                       "world_size": dist.world_size, "compile": compile_mode, "train_seconds": train_seconds(),
                       "final": last, "ranks": ranks}
            write_text_atomic(run_dir / "summary.json", json.dumps(json_safe(summary)) + "\n")
        return run_dir
    except BaseException:
        for d in reversed(created):  # a bad source or policy option leaves no empty run directory behind
            try:
                d.rmdir()
            except OSError:  # not empty: the run wrote something there
                break
        raise
    finally:
        stop.__exit__()
        if tf32_before is not None:
            torch.backends.cuda.matmul.allow_tf32 = tf32_before
        if own_source and source is not None:
            source.close()
        if dist.enabled and torch.distributed.is_initialized():
            # DDP's reducer holds the process group. This frame can outlive the call (an import made during
            # training may keep its frames, and their `f_back` chain, alive: PyOpenGL's does under
            # MUJOCO_GL=egl), and DDP sits in a reference cycle; left so, the group's gloo threads outlive
            # `destroy_process_group` and race the interpreter's exit (an occasional SIGABRT). Freed here,
            # the group is destroyed, its threads joined, by `destroy_process_group`.
            model = None  # noqa: F841 - the closures' cell too
            gc.collect()
            torch.distributed.destroy_process_group()
