"""bench/ablation.py: every lever's study command is one the study accepts (a typo would otherwise surface on the
GPU), levers change one thing against the earlier defaults, and steps2x doubles the run's own length."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import ablation  # noqa: E402

from policy.study import cmd_study  # noqa: E402


@pytest.mark.parametrize("lever", list(ablation.LEVERS))
def test_every_lever_is_a_valid_study(lever, tmp_path, capsys):
    words = ablation.study_words(lever, tmp_path, ["eval_n=50", "grid_n=98", "ood=false"], 2000, "cpu", 2)
    assert words[:2] == ["study", "data-scaling"] and f"out={tmp_path / lever}" in words
    assert cmd_study(words[1:] + ["dry_run=true"]) == 0
    trains = [line for line in capsys.readouterr().out.splitlines() if "just train" in line]
    assert len(trains) == 1 and " pool=50 " in trains[0] and " batch=32 " in trains[0]
    assert f" steps={4000 if lever in ('steps2x', 'defaults_2x') else 2000} " in trains[0]


def test_levers_change_one_thing_against_the_earlier_defaults():
    assert ablation.LEVERS["baseline"]["train"] == ablation.OLD
    stride2 = ablation._train("chunk_stride=2")  # a lever's word replaces the earlier default of its key
    assert stride2 == [w if not w.startswith("chunk_stride=") else "chunk_stride=2" for w in ablation.OLD]
    for lever in ("factored", "tcp_query", "stride2", "grid48", "grid56", "lr_ref"):
        keys = [w.split("=", 1)[0] for w in ablation.LEVERS[lever]["train"]]
        assert len(keys) == len(set(keys)) and set(ablation.OLD) & set(ablation.LEVERS[lever]["train"]), lever
    together = set(ablation.LEVERS["all"]["train"]) - {"scorer_recompute=true"}
    assert together | {"scorer_recompute=false", "pixel_grid=56"} == set(ablation.LEVERS["all_grid56"]["train"])
    for lever, spec in ablation.LEVERS.items():  # every row trains as its record did (eager, no augmentation)
        # today's defaults, whatever they are, and one change of them
        today = ("defaults", "augment_color", "augment_shift3", "defaults_2x")
        assert ("compile=off" in spec["train"]) == (lever not in ("defaults_cgraph", "augment", *today)), lever
        assert ("augment=off" in spec["train"]) == (lever not in ("augment", *today)), lever
