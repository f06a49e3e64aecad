"""Studies: cells run through the real train/eval commands, results are aggregated, finished cells resume."""

import json
import shlex
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from bindgen.errors import ConfigError, Interrupted
from policy.study import _Children, cmd_study, code_version

TINY = ["steps=3", "batch=4", "res=16", "jobs=2", "device=cpu"]


@pytest.mark.slow
def test_data_scaling_study_end_to_end_and_resume(tmp_path):
    out = tmp_path / "ds"
    words = ["data-scaling", "policies=act", "demos=1,2", "seeds=0,1", "eval_n=2", "ood=true", "ood_demos=1",
             "ood_scenes=cube", "grid_n=3", f"out={out}", "train=ckpt_every=100 log_every=1", "protocols=timed",
             *TINY]
    assert cmd_study(words) == 0
    res = json.loads((out / "results.json").read_text())
    cells = {c["name"]: c for c in res["cells"]}
    assert set(cells) == {"act-d1-s0", "act-d1-s1", "act-d2-s0", "act-d2-s1", "act-left-d1-s0", "act-left-d1-s1"}
    table = res["results"]["in_distribution"]["act"]
    assert set(table) == {"1", "2"} and table["1"]["seeds"] == 2
    for c in cells.values():
        for name, summary in c["results"].items():
            assert 0 <= summary["mean_progress"] <= 100 and summary["n"] == (3 if name == "grid" else 2)
        assert c["commands"]["train"].startswith("just train policy=act source=stream pool=")
        assert c["seconds"]["train"] == c["train"]["train_seconds"] > 0  # the training's own, summed over resumes
        assert c["commit"] == code_version()  # the code that ran it (this checkout's git describe)
        # the run's own config, every default resolved (what a later study checks its words against)
        assert c["train_config"] == json.loads((out / "cells" / c["name"] / "run" / "config.json").read_text())["train"]
    assert "split=right" in cells["act-left-d1-s0"]["commands"]["eval_right"]
    assert "cameras=viewgrid" in cells["act-d1-s0"]["commands"]["eval_grid"] and "eval_grid" not in cells["act-d2-s0"][
        "commands"]
    assert res["results"]["ood_viewpoint"]["act"]["seeds"] == 2
    md = (out / "results.md").read_text()
    assert "| 1 |" in md and "OOD object position" in md and "OOD viewpoint" in md and "ran on CPU" in md
    # The reproduce line is a shell command that gives back these exact words (a value with a space quoted).
    line = next(ln for ln in md.splitlines() if ln.startswith("Reproduce: "))
    assert shlex.split(line.removeprefix("Reproduce: ").strip("`")) == ["just", "study", *words]
    assert (out / "data_scaling.png").stat().st_size > 1000
    # A second run reads every finished cell back instead of recomputing it.
    logs = {p: p.stat().st_mtime_ns for p in out.glob("cells/*/train.log")}
    assert cmd_study(words) == 0
    assert {p: p.stat().st_mtime_ns for p in out.glob("cells/*/train.log")} == logs
    # A killed study: a cell without cell.json is trained again (resuming its run), the others are kept.
    (out / "cells" / "act-d2-s1" / "cell.json").unlink()
    assert cmd_study(words) == 0
    assert (out / "cells" / "act-d2-s1" / "cell.json").is_file()
    again = json.loads((out / "cells" / "act-d2-s1" / "cell.json").read_text())["seconds"]
    assert again["total"] > again["train"] > 0  # the whole training counts, not only the resumed call's
    assert {p: m for p, m in logs.items() if "act-d2-s1" not in str(p)} == \
        {p: p.stat().st_mtime_ns for p in out.glob("cells/*/train.log") if "act-d2-s1" not in str(p)}
    # Other evaluation options on finished cells: the trainings are kept, only the evaluations run again.
    logs = {p: len(p.read_text()) for p in out.glob("cells/*/train.log")}
    assert cmd_study([*words, "eval=episode_s=9"]) == 0
    res = json.loads((out / "results.json").read_text())
    for c in res["cells"]:
        assert all(s["episode_s"] == 9.0 for s in c["results"].values()), c["name"]
        assert all(cmd.endswith("episode_s=9") for k, cmd in c["commands"].items() if k.startswith("eval_"))
    for p in out.glob("cells/*/train.log"):  # resume=true found each run finished and trained no further
        assert "nothing to do" in p.read_text()[logs[p]:], p
    # Cells carried from another machine (cell.json alone, no checkpoint) are read back with their card.
    import shutil

    carried = out / "cells" / "act-d1-s0"
    shutil.rmtree(carried / "run")
    rec = json.loads((carried / "cell.json").read_text())
    assert rec["device"].startswith("CPU")
    (carried / "cell.json").write_text(json.dumps({**rec, "device": "Carried card"}))
    assert cmd_study([*words, "eval=episode_s=9"]) == 0
    assert not (carried / "run").exists()
    md = (out / "results.md").read_text()
    assert "5 cells on CPU" in md and "1 cells on Carried card" in md and f"Code: 6 cells at {code_version()}" in md
    # The servo protocol added to the finished cells: only its evaluations run; the timed ones are read back.
    timed = {c["name"]: c["results"] for c in res["cells"]}
    logs = {p: len(p.read_text()) for p in out.glob("cells/*/train.log")}
    both = [w for w in words if not w.startswith("protocols=")] + ["protocols=timed,servo", "eval=episode_s=9 max_s=1"]
    assert cmd_study(both) == 0
    res = json.loads((out / "results.json").read_text())
    for c in res["cells"]:
        names = {n for n in c["results"] if not n.endswith("-servo")}
        if c["name"] != carried.name:
            assert {n: c["results"][n] for n in names} == timed[c["name"]], c["name"]
        assert {f"{n}-servo" for n in names} == set(c["results"]) - names
        for n in names:
            s = c["results"][f"{n}-servo"]
            assert s["protocol"] == "servo" and s["max_s"] == 1.0 and 0 <= s["mean_progress"] <= 100
            assert c["commands"][f"eval_{n}-servo"].endswith("max_s=1 protocol=servo")
            assert "max_s" not in c["commands"][f"eval_{n}"] and "episode_s" not in c["commands"][f"eval_{n}-servo"]
    for p, n in logs.items():  # the carried cell has no checkpoint to evaluate: trained again
        assert ("nothing to do" in p.read_text()[n:]) == (p.parent != carried), p
    rec = next(c for c in res["cells"] if c["name"] == carried.name)
    assert rec["device"].startswith("CPU") and (carried / "run" / "last.pt").is_file()
    assert set(res["results_by_protocol"]) == {"timed", "servo"}
    assert res["results_by_protocol"]["timed"] == res["results"]
    assert res["results"]["ood_object"]["act"]["cube"]["right"]["seeds"] == 2
    md = (out / "results.md").read_text()
    assert md.count("## In distribution") == 2 and "servo protocol (the BIND reference's" in md
    assert md.count("### Where the episodes end") == 2 and "| act-d1 | full | 2 |" in md
    # A servo evaluation recorded before servo_speed existed (no servo_speed in its summary): made again, the
    # others read back.
    old_cell = out / "cells" / "act-d2-s0"
    rec = json.loads((old_cell / "cell.json").read_text())
    assert rec["results"]["full-servo"]["servo_speed"] == 1.0
    del rec["results"]["full-servo"]["servo_speed"]
    (old_cell / "cell.json").write_text(json.dumps(rec))
    logs = {p: p.stat().st_mtime_ns for p in out.glob("cells/*/eval-*.log")}
    assert cmd_study(both) == 0
    again = {p for p in out.glob("cells/*/eval-*.log") if p.stat().st_mtime_ns != logs.get(p)}
    assert again == {old_cell / "eval-full-servo.log"}, again
    rec = json.loads((old_cell / "cell.json").read_text())
    assert rec["results"]["full-servo"]["servo_speed"] == 1.0


def test_stage_table_pools_seeds_per_cell_and_keeps_protocols_apart():
    from policy.study_report import _stages_md

    def summ(rates, short):
        return {"n": 10, "ik_unreachable": short, "stage_rates": dict(zip(("touched", "placed"), rates, strict=True))}

    records = [{"name": f"bind-d5-s{s}", "meta": {"seed": s},
                "results": {"full": summ((1.0, 0.5 + 0.2 * s), s), "full-servo": summ((1.0, 0.1), 5)}}
               for s in (0, 1)]
    timed, servo = _stages_md(records, "timed"), _stages_md(records, "servo")
    assert timed[-1] == "| bind-d5 | full | 2 | 100 | 60 | 5 |"  # placed: (50 + 70) / 2; IK short: (0 + 10) / 2
    assert servo[-1] == "| bind-d5 | full | 2 | 100 | 10 | 50 |"
    assert _stages_md([{"name": "x-s0", "meta": {"seed": 0}, "results": {"full": {"n": 1}}}], "timed") == []
    # With the shortfalls' causes recorded: their shares, pooled over the seeds' episodes
    for s, r in enumerate(records):
        r["results"]["full"]["ik_short_cause"] = {"position": s, "rotation": 0, "both": 0}
    assert _stages_md(records, "timed")[-1] == "| bind-d5 | full | 2 | 100 | 60 | 5 (5 / 0 / 0) |"


@pytest.mark.slow
def test_viewpoint_study_end_to_end(tmp_path):
    out = tmp_path / "vp"
    words = ["viewpoint", "policies=act", "curricula=fixed,linear", "budget=2", "grid_n=3", "heldout_n=2", "eval_n=2",
             f"out={out}", "eval=max_s=1", *TINY]
    assert cmd_study(words) == 0
    doc = json.loads((out / "results.json").read_text())
    res = doc["results"]["act"]
    servo = doc["results_by_protocol"]["servo"]["act"]
    assert set(servo) == {"fixed", "linear"} and len(servo["linear"][0]["grid"]) == 14
    assert set(res) == {"fixed", "linear"}
    g = res["linear"][0]["grid"]
    assert len(g) == 14 and len(g[0]) == 14
    assert (out / "viewpoint_heatmaps.png").stat().st_size > 1000
    assert (out / "viewpoint_heatmaps-servo.png").stat().st_size > 1000
    cell = json.loads((out / "cells" / "act-linear-s0" / "cell.json").read_text())
    assert "curriculum=linear" in cell["commands"]["train"] and "budget=2" in cell["commands"]["train"]
    assert "cameras=fixed" in cell["commands"]["eval_full"] and cell["results"]["full"]["n"] == 2  # eval_n
    for runs in list(res.values()) + list(servo.values()):
        assert 0 <= runs[0]["full_progress"] <= 100 and 0 <= runs[0]["full_success"] <= 100
    md = (out / "results.md").read_text()
    assert md.count("| in-distribution |") == 2 and "not run" not in md


def test_viewpoint_cells_simulate_their_budget_in_few_batches(capsys):
    assert cmd_study(["viewpoint", "policies=act", "curricula=fixed", "steps=4000", "dry_run=true"]) == 0
    trains = [line for line in capsys.readouterr().out.splitlines() if "just train" in line]
    assert len(trains) == 1 and " refresh=250 " in trains[0]  # steps / VIEW_SIM_BATCHES
    assert cmd_study(["viewpoint", "policies=act", "curricula=fixed", "refresh=50", "dry_run=true"]) == 0
    assert " refresh=50 " in capsys.readouterr().out
    with pytest.raises(ConfigError, match="'refresh' is set by the study"):
        cmd_study(["viewpoint", "train=refresh=50"])
    from policy.train.run import budget_nworld

    assert budget_nworld(200, 4000, 250) * (int(0.8 * 4000) // 250) >= 200  # 13 batches of 17 worlds


def test_viewpoint_table_says_not_run_for_a_cell_recorded_before_its_in_distribution_evaluation(tmp_path):
    from policy.study_report import aggregate_viewpoint, write_viewpoint

    def summary(p):
        return {"mean_progress": p, "success_rate": p / 100}

    records = [{"name": f"bind-fixed-s{s}", "meta": {"policy": "bind", "curriculum": "fixed", "seed": s},
                "commands": {"train": "just train"},
                "results": {"grid": summary(40 + 2 * s), "heldout": summary(50),
                            **({"full": summary(90)} if s else {})}}
               for s in (0, 1)]
    agg = aggregate_viewpoint(records)
    assert [r["full_progress"] for r in agg["bind"]["fixed"]] == [None, 90]
    write_viewpoint(tmp_path, {"timed": agg}, records, "# header")
    row = next(line for line in (tmp_path / "results.md").read_text().splitlines() if line.startswith("| bind"))
    assert row == "| bind | fixed | 2 | 41 ± 1 / 41% | 50 ± 0 / 50% | not run |"


def test_what_this_shows_names_the_demos_to_90_percent_the_margin_and_the_goals(tmp_path):
    """The data-scaling paragraph from the cell records: demos to reach 90 % of the largest size's score, BIND's
    least margin over ACT, BIND from 5 demos against 80; the figure has progress and success panels."""
    from policy.study_report import aggregate_data_scaling, write_data_scaling

    score = {"bind": {5: 60, 20: 85, 70: 92}, "act": {5: 10, 20: 30, 70: 50}}
    records = [{"name": f"{p}-d{n}-s{seed}", "meta": {"policy": p, "demos": n, "seed": seed, "split": "full"},
                "commands": {"train": "just train"},
                "results": {"full": {"mean_progress": v + seed, "success_rate": v / 200}}}
               for p, d in score.items() for n, v in d.items() for seed in (0, 1)]
    agg = aggregate_data_scaling(records)
    write_data_scaling(tmp_path, {"timed": agg}, records, "# header")
    md = (tmp_path / "results.md").read_text()
    assert "- bind: 92 at 70 demos; 90 % of it (83) first at 20 demos." in md
    assert "- act: 50 at 70 demos; 90 % of it (45) first at 70 demos." in md
    assert "- BIND - ACT: at least 42 points at every size run for both (the least at 70 demos; the goal, >= 20: " \
           "met)." in md
    assert "- BIND from 5 demos: 60 (the goal, >= 80: missed)." in md
    assert (tmp_path / "data_scaling.png").stat().st_size > 0


def test_what_this_shows_names_the_best_curriculum_and_its_margin_over_wide(tmp_path):
    from policy.study_report import aggregate_viewpoint, write_viewpoint

    def summary(p):
        return {"mean_progress": p, "success_rate": p / 100}

    held = {"fixed": 30, "wide": 60, "adaptive": 70}
    records = [{"name": f"bind-{c}-s0", "meta": {"policy": "bind", "curriculum": c, "seed": 0},
                "commands": {"train": "just train"},
                "results": {"grid": summary(h + 5), "heldout": summary(h), "full": summary(90 - (c != "fixed"))}}
               for c, h in held.items()]
    write_viewpoint(tmp_path, {"timed": aggregate_viewpoint(records)}, records, "# header")
    md = (tmp_path / "results.md").read_text()
    assert ("- bind: `adaptive` is best on the held-out cameras (70, +10 over `wide`); on the grid 75 (the goal, "
            ">= 75: met); in distribution 89 against `fixed`'s 90.") in md


def test_scene_reaches_every_training_command(capsys):
    assert cmd_study(["data-scaling", "policies=bind", "demos=5", "seeds=0", "scene=cube_relative",
                      "dry_run=true"]) == 0
    trains = [line for line in capsys.readouterr().out.splitlines() if "just train" in line]
    assert len(trains) == 2 and all("scene=cube_relative" in t for t in trains)  # full and left cells
    with pytest.raises(ConfigError, match="unknown scene 'sphere'"):
        cmd_study(["viewpoint", "scene=sphere"])


def test_every_evaluation_runs_under_both_protocols_with_its_own_words(capsys):
    assert cmd_study(["data-scaling", "policies=bind", "demos=5", "seeds=0", "ood_demos=5",
                      "eval=episode_s=12 max_s=20 servo_settle=5 ik=warp", "dry_run=true"]) == 0
    evals = [line.strip() for line in capsys.readouterr().out.splitlines() if "just eval" in line]
    timed = [e for e in evals if "protocol=" not in e]
    servo = [e for e in evals if e.endswith("protocol=servo")]
    assert len(timed) == len(servo) == 4 and len(evals) == 8  # full, grid, left, right
    assert all(e.endswith("episode_s=12 ik=warp") for e in timed)
    assert all(e.endswith("max_s=20 servo_settle=5 ik=warp protocol=servo") for e in servo)
    with pytest.raises(ConfigError, match="'protocol' is set by the study"):
        cmd_study(["viewpoint", "eval=protocol=servo"])
    with pytest.raises(ConfigError, match="unknown protocols 'fast'; valid choices: servo, timed"):
        cmd_study(["viewpoint", "protocols=timed,fast"])
    assert cmd_study(["viewpoint", "policies=act", "curricula=fixed", "protocols=servo", "dry_run=true"]) == 0
    evals = [line for line in capsys.readouterr().out.splitlines() if "just eval" in line]
    assert len(evals) == 3 and all(e.endswith("protocol=servo") for e in evals)  # grid, held-out, training camera


def test_ood_object_cells_run_on_cube_relative_and_cube_beside_it_when_asked(capsys):
    assert cmd_study(["data-scaling", "policies=bind", "demos=5", "seeds=0", "protocols=timed", "dry_run=true"]) == 0
    out = capsys.readouterr().out.splitlines()
    names = [line for line in out if not line.startswith(" ")]
    assert names == ["bind-d5-s0", "bind-left-d50-s0-cube_relative"]
    trains = [line for line in out if "just train" in line]
    assert "scene=" not in trains[0] and "split=left" in trains[1] and "scene=cube_relative" in trains[1]
    assert cmd_study(["data-scaling", "policies=bind", "demos=5", "seeds=0", "protocols=timed",
                      "ood_scenes=cube_relative,cube", "dry_run=true"]) == 0
    names = [line for line in capsys.readouterr().out.splitlines() if not line.startswith(" ")]
    assert names == ["bind-d5-s0", "bind-left-d50-s0-cube_relative", "bind-left-d50-s0"]  # cube: the study's scene
    with pytest.raises(ConfigError, match="unknown scene 'sphere'"):
        cmd_study(["data-scaling", "ood_scenes=cube,sphere"])


def test_bad_study_options():
    with pytest.raises(ConfigError, match="valid choices: data-scaling, viewpoint"):
        cmd_study(["scaling"])
    with pytest.raises(ConfigError, match="unknown key 'demoss'"):
        cmd_study(["data-scaling", "demoss=3"])
    with pytest.raises(ConfigError, match="unknown policies 'dp'"):
        cmd_study(["data-scaling", "policies=bind,dp"])
    with pytest.raises(ConfigError, match="comma-separated"):
        cmd_study(["viewpoint", "seeds=a,b"])


def test_train_words_reach_every_cell_and_are_validated(capsys):
    assert cmd_study(["data-scaling", "policies=bind", "demos=5", "seeds=0", "train=grid=48 heights=40",
                      "dry_run=true"]) == 0
    trains = [line for line in capsys.readouterr().out.splitlines() if "just train" in line]
    assert len(trains) == 2 and all(t.endswith("grid=48 heights=40") for t in trains)
    with pytest.raises(ConfigError, match="unknown key 'gird'"):
        cmd_study(["viewpoint", "train=gird=48"])
    with pytest.raises(ConfigError, match="'steps' is set by the study.*grid"):
        cmd_study(["viewpoint", "train=steps=10"])
    with pytest.raises(ConfigError, match="grid"):
        cmd_study(["viewpoint", "train=grid=0"])
    with pytest.raises(ConfigError, match="policy 'act'.*unknown ACTConfig field.*grid"):
        cmd_study(["data-scaling", "policies=bind,act", "train=grid=48", "dry_run=true"])


def test_diffusion_cells_take_its_training_words(capsys):
    assert cmd_study(["data-scaling", "policies=diffusion", "demos=5", "seeds=0", "ood=false",
                      "train=infer_steps=5 prediction=epsilon", "dry_run=true"]) == 0
    trains = [line for line in capsys.readouterr().out.splitlines() if "just train" in line]
    assert len(trains) == 1 and "policy=diffusion" in trains[0]
    assert trains[0].endswith("infer_steps=5 prediction=epsilon")
    with pytest.raises(ConfigError, match="infer_steps"):
        cmd_study(["data-scaling", "policies=diffusion", "train=infer_steps=0"])


def test_eval_words_reach_every_evaluation_and_are_validated(capsys):
    assert cmd_study(["viewpoint", "policies=act", "curricula=fixed", "eval=episode_s=12", "protocols=timed",
                      "dry_run=true"]) == 0
    evals = [line for line in capsys.readouterr().out.splitlines() if "just eval" in line]
    assert len(evals) == 3 and all(e.endswith("episode_s=12") for e in evals)  # grid, held-out, training camera
    with pytest.raises(ConfigError, match="'seed' is set by the study.*episode_s"):
        cmd_study(["viewpoint", "eval=seed=3"])
    with pytest.raises(ConfigError, match="episode_s must be a number > 0"):
        cmd_study(["viewpoint", "eval=episode_s=-1"])


def test_finished_cell_with_other_options_is_refused(tmp_path):
    from policy.study import Cell, run_cell

    cell = Cell(name="bind-d5-s0", meta={}, train=["policy=bind", "grid=48"])
    cdir = tmp_path / "cells" / cell.name
    cdir.mkdir(parents=True)
    (cdir / "cell.json").write_text(json.dumps({"commands": {"train": "just train policy=bind grid=32"}}))
    with pytest.raises(ConfigError, match="(?s)trained with other options.*grid=32.*another out="):
        run_cell(cell, tmp_path, print)


def test_same_servo_compares_the_recorded_servo_speed_with_the_words():
    from policy.study import same_servo

    assert same_servo({"protocol": "timed"}, ["eval", "protocol=timed"])
    assert same_servo({"protocol": "servo", "servo_speed": 1.0}, ["eval", "protocol=servo"])  # the default
    assert not same_servo({"protocol": "servo"}, ["eval", "protocol=servo"])  # before servo_speed: at once
    assert same_servo({"protocol": "servo", "servo_speed": None}, ["eval", "protocol=servo", "servo_speed=0"])
    assert not same_servo({"protocol": "servo", "servo_speed": 1.0}, ["eval", "protocol=servo", "servo_speed=0.3"])


def test_code_version_is_the_environment_s_where_set(monkeypatch):
    """A copy of the checkout without its .git (a lent machine) names its code through BINDGEN_COMMIT."""
    monkeypatch.setenv("BINDGEN_COMMIT", "abc123-dirty")
    assert code_version() == "abc123-dirty"
    monkeypatch.delenv("BINDGEN_COMMIT")
    monkeypatch.setattr("subprocess.run", lambda *a, **k: (_ for _ in ()).throw(FileNotFoundError("git")))
    assert code_version() is None  # no git: unrecorded, not an error


def test_finished_cell_trained_under_a_changed_default_is_refused(tmp_path):
    """The same words, but the cell's record of its run's config says it trained with another default (augment's
    shifts were 6 px until 2026-12-24): refused, naming the field; with the config the words give now it is read
    back as it is."""
    from policy.study import Cell, _shell, run_cell
    from policy.train.cli import config_from_words

    cell = Cell(name="act-d5-s0", meta={}, train=["policy=act", "pool=5"])
    cdir = tmp_path / "cells" / cell.name
    cdir.mkdir(parents=True)
    words = [*cell.train, f"out={cdir / 'run'}", "resume=true", "progress=false"]
    now = config_from_words(words).to_dict()
    rec = {"commands": {"train": _shell("train", words)}, "results": {}, "train_config": {**now, "aug_shift_px": 6}}
    (cdir / "cell.json").write_text(json.dumps(rec))
    with pytest.raises(ConfigError, match="(?s)no longer give.*aug_shift_px: checkpoint 6 vs now 3.*another out="):
        run_cell(cell, tmp_path, print)
    rec["train_config"] = json.loads(json.dumps(now))
    (cdir / "cell.json").write_text(json.dumps(rec))
    assert run_cell(cell, tmp_path, print) == rec


def test_a_signal_to_the_study_reaches_each_cell_once_and_nothing_new_starts(tmp_path):
    """The cells run in their own sessions; the study forwards the signal once and refuses new cells."""
    script = ("import signal, sys, time\n"
              "n = []\n"
              "signal.signal(signal.SIGTERM, lambda s, f: n.append(s))\n"
              "open(sys.argv[1], 'w').write('up')\n"
              "t = time.time()\n"
              "while not n and time.time() - t < 30: time.sleep(0.01)\n"
              "time.sleep(0.3)\n"
              "open(sys.argv[1], 'w').write(str(len(n)))\n"
              "sys.exit(128 + 15)\n")
    children = _Children()
    marks = [tmp_path / f"c{i}" for i in range(2)]
    rcs = {}
    with open(tmp_path / "log", "w") as log:
        threads = [threading.Thread(target=lambda m=m: rcs.update({m.name: children.run(
            [sys.executable, "-c", script, str(m)], log)})) for m in marks]
        for t in threads:
            t.start()
        deadline = time.time() + 30
        while not all(m.is_file() for m in marks) and time.time() < deadline:
            time.sleep(0.02)
        assert len(children.procs) == 2
        children.forward(signal.SIGTERM)
        for t in threads:
            t.join()
        assert rcs == {"c0": 143, "c1": 143} and [m.read_text() for m in marks] == ["1", "1"]
        assert not children.procs
        with pytest.raises(Interrupted, match="SIGTERM") as err:
            children.run([sys.executable, "-c", "open('never', 'w')"], log)
        assert err.value.signum == signal.SIGTERM


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_cell_gets_sigterm_when_its_study_is_killed(tmp_path):
    """A study killed by SIGKILL cannot forward anything; its cells (own sessions) get SIGTERM from the kernel."""
    mark = tmp_path / "child"
    # The mark is replaced atomically: the test polls it, and a plain open(..., "w") shows it empty between
    # the truncate and the write (CI once read that empty file and failed to parse it).
    child = ("import os, signal, sys, time\n"
             "got = []\n"
             "signal.signal(signal.SIGTERM, lambda s, f: got.append(s))\n"
             "def put(text):\n"
             "    open(sys.argv[1] + '.tmp', 'w').write(text)\n"
             "    os.replace(sys.argv[1] + '.tmp', sys.argv[1])\n"
             "from bindgen.cli import follow_parent\n"
             "follow_parent()\n"
             "put('up')\n"
             "t = time.time()\n"
             "while not got and time.time() - t < 30: time.sleep(0.02)\n"
             "time.sleep(0.3)\n"
             "put(str(got))\n")
    parent = ("import sys, threading, time\n"
              "from policy.study import _Children\n"
              "c = _Children()\n"
              "threading.Thread(target=c.run, args=([sys.executable, '-c', sys.argv[1], sys.argv[2]],\n"
              "                 open(sys.argv[3], 'w')), daemon=True).start()\n"
              "time.sleep(60)\n")
    import subprocess

    p = subprocess.Popen([sys.executable, "-c", parent, child, str(mark), str(tmp_path / "log")])
    deadline = time.time() + 60
    while not (mark.is_file() and mark.read_text() == "up") and time.time() < deadline:
        time.sleep(0.02)
    assert mark.read_text() == "up"
    p.kill()
    p.wait()
    while mark.read_text() == "up" and time.time() < deadline:
        time.sleep(0.02)
    got = json.loads(mark.read_text())  # one SIGTERM per exiting parent thread: once or twice here
    assert got and set(got) == {int(signal.SIGTERM)}


def test_a_failing_cell_names_itself_its_exit_status_and_its_log(tmp_path, monkeypatch):
    """A cell whose training exits non-zero stops with its name, the command, the status and the log's tail,
    and leaves no cell.json (so the next invocation runs it again)."""
    import policy.study as study
    from policy.study import Cell, run_cell

    monkeypatch.setattr(study, "_cmd", lambda words: [sys.executable, "-c",
                                                      "import sys; print('CUDA out of memory'); sys.exit(3)"])
    cell = Cell(name="bind-d5-s0", meta={}, train=["policy=bind"], evals={"full": ["split=full"]})
    with pytest.raises(ConfigError, match=r"(?s)cell bind-d5-s0: `bindgen train` failed \(exit 3\); "
                                          r"log .*train\.log:\nCUDA out of memory"):
        run_cell(cell, tmp_path, print)
    assert not (tmp_path / "cells" / "bind-d5-s0" / "cell.json").exists()


def test_a_cell_stopped_mid_evaluation_keeps_what_it_measured_and_resumes_there(tmp_path, monkeypatch):
    """Timed evaluations run before servo ones; partial.json holds the training and every finished evaluation
    of a cell that was stopped, the same call on the same machine runs only the evaluations still missing, and
    without the checkpoint (another machine) nothing of the partial record is reused."""
    import policy.study as study
    from policy.study import Cell, run_cell

    calls: list[str] = []
    stop_at = {"n": None}

    def fake_run(words, log_path, name):
        kw = dict(w.split("=", 1) for w in words[1:] if "=" in w)
        if words[0] == "train":
            run = tmp_path / "cells" / name / "run"
            run.mkdir(parents=True, exist_ok=True)
            (run / "last.pt").write_bytes(b"ckpt")
            (run / "summary.json").write_text(json.dumps({"train_seconds": 5.0}))
            calls.append("train")
            return
        out = kw["out"].rsplit("/", 1)[-1]
        if stop_at["n"] is not None and len([c for c in calls if c != "train"]) == stop_at["n"]:
            raise Interrupted("SIGTERM", signal.SIGTERM)
        calls.append(out)
        Path(kw["out"]).mkdir(parents=True, exist_ok=True)
        (Path(kw["out"]) / "summary.json").write_text(json.dumps({"summary": {"mean_progress": float(len(calls))}}))

    monkeypatch.setattr(study, "_run", fake_run)
    cell = Cell(name="bind-d50-s0", meta={}, train=["policy=bind"],
                evals={"full": ["split=full"], "full-servo": ["split=full", "protocol=servo"],
                       "grid": ["cameras=viewgrid"], "grid-servo": ["cameras=viewgrid", "protocol=servo"]})
    cdir = tmp_path / "cells" / cell.name
    stop_at["n"] = 3  # stopped in the fourth evaluation
    with pytest.raises(Interrupted):
        run_cell(cell, tmp_path, print)
    assert calls == ["train", "eval-full", "eval-grid", "eval-full-servo"]  # timed first
    part = json.loads((cdir / "partial.json").read_text())
    assert part["partial"] and set(part["results"]) == {"full", "grid", "full-servo"}
    assert not (cdir / "cell.json").exists()
    assert part["train"] == {"train_seconds": 5.0}
    calls.clear()
    stop_at["n"] = None
    rec = run_cell(cell, tmp_path, print)
    assert calls == ["train", "eval-grid-servo"]  # the training finds itself finished
    assert rec["results"]["full"] == part["results"]["full"] and set(rec["results"]) == set(cell.evals)
    assert json.loads((cdir / "cell.json").read_text()) == rec and not (cdir / "partial.json").exists()
    # On another machine a partial record without its checkpoint is not reused: the training is a new one.
    (cdir / "cell.json").unlink()
    (cdir / "partial.json").write_text(json.dumps(part))
    (cdir / "run" / "last.pt").unlink()
    calls.clear()
    run_cell(cell, tmp_path, print)
    assert calls == ["train", "eval-full", "eval-grid", "eval-full-servo", "eval-grid-servo"]
