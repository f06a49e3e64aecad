"""Closed-loop evaluation's bad options: every EvalConfig refusal, a policy that does not fit the task, and `just
eval`'s words (bad ones: one line, exit 2; an end-to-end run of a saved and of a real checkpoint)."""

from __future__ import annotations

import dataclasses
import json
import sys
import types

import pytest
import test_evaluate
from test_evaluate import RES, TASK, _tiny_bind

from bindgen.cli import main
from bindgen.errors import ConfigError, ShapeError
from policy.evaluate import EvalConfig, FrozenPolicy

ev = test_evaluate.ev  # its module-scoped fixture (a second evaluator for this module)


@pytest.mark.parametrize("kw, message", [
    (dict(split="middle"), "unknown split 'middle'; valid choices: full, left, right"),
    (dict(cameras="orbit"), "unknown cameras 'orbit'; valid choices: fixed, heldout, viewgrid, wide"),
    (dict(scene="pyramid"), "unknown scene 'pyramid'; valid choices: cube"),
    (dict(n=0), "EvalConfig.n must be a positive integer or None, got 0"),
    (dict(nworld=-1), "EvalConfig.nworld must be a positive integer or None, got -1"),
    (dict(seed=-2), "EvalConfig.seed must be a non-negative integer, got -2"),
    (dict(ik="ikfast"), "unknown ik 'ikfast'; valid choices: mink, warp"),
    (dict(ik=3), "EvalConfig.ik must be one of mink, warp or an IKSolver, got int"),
    (dict(n_action_steps=0), "EvalConfig.n_action_steps must be a positive integer or None, got 0"),
    (dict(last_action="coast"), "unknown last_action 'coast'; valid choices: extrapolate, hold"),
    (dict(res=(4, 32)), "EvalConfig.res must be (width, height) with each >= 8 px, got (4, 32)"),
    (dict(device="tpu"), "EvalConfig.device must be cpu, cuda, cuda:N or None, got 'tpu'"),
    (dict(rerun="x.txt"), "rerun must be a path ending in .rrd, got 'x.txt'"),
    (dict(max_rerun_episodes=0), "EvalConfig.max_rerun_episodes must be a positive integer, got 0"),
    (dict(episode_s=float("inf")), "EvalConfig.episode_s must be a number of seconds >= 0.2"),
    (dict(temporal_ensemble=-0.1), "temporal_ensemble must be a number >= 0, got -0.1"),
    (dict(temporal_ensemble=0.01, n_action_steps=4), "n_action_steps must be 1 or None with it, got 4"),
    (dict(protocol="fast"), "unknown protocol 'fast'; valid choices: servo, timed"),
    (dict(protocol="servo", n_action_steps=2), "n_action_steps is an option of the timed protocol"),
    (dict(protocol="servo", episode_s=12.0), "episode_s is an option of the timed protocol"),
    (dict(protocol="servo", max_s=0.1), "EvalConfig.max_s must be >= 0.2 s"),
    (dict(servo_waypoints=4), "servo_waypoints is an option of protocol=servo"),
    (dict(protocol="servo", servo_waypoints=0), "EvalConfig.servo_waypoints must be a positive integer or None"),
    (dict(protocol="servo", servo_tol=0.0), "EvalConfig.servo_tol must be a positive number, got 0.0"),
    (dict(protocol="servo", servo_ticks=0), "EvalConfig.servo_ticks must be a positive integer, got 0"),
])
def test_bad_config(kw, message):
    with pytest.raises(ConfigError) as e:
        EvalConfig(**kw)
    assert message in str(e.value)


def test_policy_mismatch_errors(ev):
    with pytest.raises(ConfigError, match=r"n_action_steps=9 exceeds the policy's chunk of 8 actions"):
        ev.cfg, old = dataclasses.replace(ev.cfg, n_action_steps=9), ev.cfg
        try:
            ev.run(FrozenPolicy(TASK))
        finally:
            ev.cfg = old
    pol = FrozenPolicy(TASK)
    pol.config = dataclasses.replace(pol.config, views=("scene", "top"))
    with pytest.raises(ConfigError, match=r"views \['top'\] are not cameras of scene 'cube'; cameras: scene, wrist"):
        ev.run(pol)
    pol.config = dataclasses.replace(pol.config, views=("scene",), image_size=(64, 64))
    with pytest.raises(ConfigError, match=r"takes 64 x 64 \(H x W\) images but the evaluator renders 32 x 32"):
        ev.run(pol)

    class Short(FrozenPolicy):
        def predict_action_chunk(self, obs):
            out = super().predict_action_chunk(obs)
            return {**out, "pos": out["pos"][:, :2]}

    with pytest.raises(ShapeError, match=r"\['pos'\] has shape \(6, 2, 3\), expected \(6, 8, 3\)"):
        ev.run(Short(TASK))


def _fake_checkpoint(monkeypatch, meta):
    """policy.checkpoint.load_policy stand-in (the checkpoint module is written separately)."""
    calls = []

    def load_policy(path, device):
        calls.append((str(path), device))
        pol = FrozenPolicy(TASK)
        pol.config = dataclasses.replace(pol.config, image_size=(RES[1], RES[0]))
        return pol, meta

    monkeypatch.setitem(sys.modules, "policy.checkpoint", types.SimpleNamespace(load_policy=load_policy))
    return calls


@pytest.mark.parametrize("words, message", [
    ([], "eval: ckpt=PATH is required"),
    (["ckpt=CKPT", "split=middle"], "unknown split 'middle'; valid choices: full, left, right"),
    (["ckpt=CKPT", "cameras=orbit"], "unknown cameras 'orbit'"),
    (["ckpt=CKPT", "n=0"], "n must be a positive integer, got '0'"),
    (["ckpt=CKPT", "seed=x"], "seed must be an integer in [0, 9223372036854775807], got 'x'"),
    (["ckpt=CKPT", "nworld=-4"], "nworld must be a positive integer, got '-4'"),
    (["ckpt=CKPT", "device=tpu"], "device must be one of auto, cpu, cuda, cuda:N; got 'tpu'"),
    (["ckpt=CKPT", "ik=ikfast"], "unknown ik 'ikfast'; valid choices: mink, warp"),
    (["ckpt=CKPT", "n_action_steps=0"], "n_action_steps must be a positive integer, got '0'"),
    (["ckpt=CKPT", "episode_s=long"], "episode_s must be a number > 0, got 'long'"),
    (["ckpt=CKPT", "temporal_ensemble=-1"], "temporal_ensemble must be a number >= 0, got '-1'"),
    (["ckpt=CKPT", "last_action=coast"], "unknown last_action 'coast'"),
    (["ckpt=CKPT", "protocol=fast"], "unknown protocol 'fast'; valid choices: servo, timed"),
    (["ckpt=CKPT", "protocol=servo", "episode_s=12"], "episode_s is an option of the timed protocol"),
    (["ckpt=CKPT", "servo_ticks=0"], "servo_ticks must be a positive integer, got '0'"),
    (["ckpt=CKPT", "max_s=-1"], "max_s must be a number > 0, got '-1'"),
    (["ckpt=CKPT", "rerun=log.txt"], "rerun must be a path ending in .rrd"),
    (["ckpt=CKPT", "colour=red"], "unknown key 'colour'; valid keys: ckpt, scene, split"),
    (["ckpt=MISSING"], "nope.pt' does not exist (give a checkpoint file or a run directory)"),
    (["ckpt=CKPT", "seed=0"], "seed=0 is the checkpoint's training seed"),
    (["ckpt=CKPT", "out=CKPT/sub"], "last.pt' is not a directory"),
])
def test_cmd_eval_bad_options(tmp_path, capsys, monkeypatch, words, message):
    ckpt = tmp_path / "run" / "last.pt"
    ckpt.parent.mkdir()
    ckpt.write_bytes(b"x")
    _fake_checkpoint(monkeypatch, {"data": {"seed": 0, "split": "full", "cameras": "fixed"}})
    words = [w.replace("CKPT", str(ckpt)).replace("MISSING", str(tmp_path / "nope.pt")) for w in words]
    assert main(["eval", *words]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("error: "), err
    assert message in err
    assert sorted(p.name for p in ckpt.parent.iterdir()) == ["last.pt"]  # nothing written


def test_cmd_eval_end_to_end(tmp_path, capsys, monkeypatch):
    ckpt = tmp_path / "run" / "last.pt"
    ckpt.parent.mkdir()
    ckpt.write_bytes(b"x")
    calls = _fake_checkpoint(monkeypatch, {"data": {"seed": 0, "split": "left", "cameras": "fixed"}})
    assert main(["eval", f"ckpt={ckpt}", "n=2", "device=cpu", "split=right"]) == 0
    assert calls == [(str(ckpt), "cpu")]
    out = capsys.readouterr().out.strip().splitlines()
    line = json.loads(out[-1])
    s = line["summary"]
    assert s["n"] == 2 and s["split"] == "right" and s["cameras"] == "fixed" and s["mean_progress"] == 0.0
    assert s["seed"] == 10_000 and s["ckpt"] == str(ckpt)
    out_dir = ckpt.parent / "eval-right-fixed"
    assert line["out"] == str(out_dir)
    doc = json.loads((out_dir / "summary.json").read_text())
    assert doc["summary"]["n"] == 2 and doc["config"]["split"] == "right"
    assert (out_dir / "episodes.jsonl").read_text().count("\n") == 2


def test_cmd_eval_real_checkpoint(tmp_path, capsys):
    """A tiny BIND saved by policy.checkpoint, evaluated by `bindgen eval` with the training data's defaults."""
    ckpt_mod = pytest.importorskip("policy.checkpoint")
    from bindgen.randomize import sample_episodes

    pol = _tiny_bind(sample_episodes(TASK, 0, range(2)))
    run = tmp_path / "runs" / "bind-tiny"
    path = ckpt_mod.save_checkpoint(run / "last.pt", policy=pol, step=1, extra={
        "data": {"scene": "cube", "split": "left", "cameras": "fixed", "res": [RES[0], RES[1]], "seed": 0}})
    assert main(["eval", f"ckpt={path}", "n=2", "device=cpu", "n_action_steps=2"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    s = line["summary"]
    assert s["policy"] == "bind" and s["split"] == "left" and s["cameras"] == "fixed" and s["n"] == 2
    assert s["chunk"] == 4 and s["n_action_steps"] == 2 and 0.0 <= s["mean_progress"] <= 100.0
    assert line["out"] == str(run / "eval-left-fixed")
    assert sorted(p.name for p in (run / "eval-left-fixed").iterdir()) == ["episodes.jsonl", "summary.json"]
    assert main(["eval", f"ckpt={path}", "seed=0"]) == 2
    assert "seed=0 is the checkpoint's training seed" in capsys.readouterr().err
