"""The device tooling that carries study results between machines (dev/device/): a call brings back the weights
of cells trained but not fully evaluated, and `evals_here.py` makes their missing evaluations on this machine
with the study's own words, merging them into the cell's record. A mistake here would mix two trainings' results
or evaluate a half-trained model, so it is tested though it is not the product."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from test_compile import TINY

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "dev" / "device"))

import evals_here  # noqa: E402
import gpu_queue  # noqa: E402

from policy import make_policy  # noqa: E402
from policy.checkpoint import load_policy, save_checkpoint  # noqa: E402


def _cell(q: Path, rel: str, *, trained: bool, finished: bool = False) -> Path:
    cdir = q / rel
    pol = make_policy("bind", TINY)
    opt = torch.optim.AdamW(pol.parameters())
    save_checkpoint(cdir / "run" / "last.pt", policy=pol, optimizer=opt, step=7)
    if trained:
        (cdir / "partial.json").write_text(json.dumps({"name": cdir.name, "commands": {
            "train": "just train x",
            "eval_full": f"just eval ckpt={cdir}/run/last.pt out={cdir}/eval-full n=5 seed=10000 split=full "
                         "cameras=fixed device=cuda ik=warp",
            "eval_full_servo": f"just eval ckpt={cdir}/run/last.pt out={cdir}/eval-full_servo n=5 seed=10000 "
                               "split=full cameras=fixed device=cuda ik=warp protocol=servo"},
            "results": {"full": {"mean_progress": 50.0}}, "partial": True}))
    if finished:
        (cdir / "cell.json").write_text("{}")
    return cdir


def test_only_finished_trainings_come_back_without_their_optimizer(tmp_path, monkeypatch):
    q, out = tmp_path / "q", tmp_path / "out"
    out.mkdir()
    monkeypatch.setattr(gpu_queue, "Q", q)
    _cell(q, "abl4/augment_color/cells/bind-d50-s0", trained=True)
    _cell(q, "abl4/augment_color/cells/bind-d50-s1", trained=False)  # still training: a periodic checkpoint
    _cell(q, "vp/cells/act-fixed-s0", trained=True, finished=True)  # evaluated: its record is enough
    assert gpu_queue.slim_checkpoints(out, 40) == ["ck-abl4-augment_color-bind-d50-s0.pt"]
    slim = torch.load(out / "ck-abl4-augment_color-bind-d50-s0.pt", weights_only=True)
    assert slim["optimizer"] is None and slim["rng"] is None and slim["step"] == 7
    pol, _ = load_policy(out / "ck-abl4-augment_color-bind-d50-s0.pt")
    full = torch.load(q / "abl4/augment_color/cells/bind-d50-s0/run/last.pt", weights_only=True)
    assert all(torch.allclose(v, full["model"][k], rtol=0, atol=0, equal_nan=True)  # stats unset: NaN
               for k, v in pol.state_dict().items())
    assert gpu_queue.slim_checkpoints(tmp_path / "out", 0.001) == []  # over the budget: nothing half-counted


def test_missing_evaluations_run_here_with_the_studys_words_and_complete_the_record(tmp_path):
    q, ck = tmp_path / "q", tmp_path / "ck"
    ck.mkdir()
    cdir = _cell(q, "abl4/augment_color/cells/bind-d50-s0", trained=True)
    (ck / gpu_queue.ck_name(cdir.relative_to(q))).write_bytes(b"weights")
    todo = evals_here.plan(q, ck, None)
    assert [(c, n) for c, n, _ in todo] == [(cdir, "full_servo")]  # "full" is in the record already
    words = todo[0][2]
    assert words[0] == f"ckpt={ck / 'ck-abl4-augment_color-bind-d50-s0.pt'}"
    assert f"out={cdir / 'eval-full_servo'}" in words and words[-1] == "device=cpu"
    assert "device=cuda" not in words and "protocol=servo" in words and "ik=warp" in words
    assert evals_here.plan(q, ck, ["full"]) == []
    (cdir / "eval-full_servo").mkdir()
    (cdir / "eval-full_servo" / "summary.json").write_text(json.dumps({"summary": {"mean_progress": 80.0}}))
    assert evals_here.merge(cdir, "full_servo", "CPU here")
    rec = json.loads((cdir / "cell.json").read_text())
    assert not (cdir / "partial.json").exists() and "partial" not in rec
    assert rec["results"]["full_servo"]["mean_progress"] == 80.0 and rec["results"]["full"]["mean_progress"] == 50
    assert rec["evaluated_here"] == {"full_servo": "CPU here"}
