"""`just generate ...` / `bindgen generate ...`: the main job end to end, and every bad input."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bindgen.cli import GENERATE_OPTIONS, main
from bindgen.dataset import load_dataset

ROOT = Path(__file__).resolve().parents[1]


def _run(*words, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "bindgen.cli", *words], capture_output=True, text=True, cwd=cwd,
                          timeout=900)


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir()) if parent.exists() else []


@pytest.mark.parametrize(
    "words, message",
    [
        (["scene=pyramid"], "unknown scene 'pyramid'; valid choices: cube"),
        (["colour=red"], "unknown key 'colour'; valid keys: scene, n, seed"),
        (["n=0"], "n must be a positive integer, got '0'"),
        (["n=five"], "n must be a positive integer, got 'five'"),
        (["n=-3"], "n must be a positive integer, got '-3'"),
        (["split=middle"], "unknown split 'middle'; valid choices: full, left, right"),
        (["cameras=orbit"], "unknown cameras 'orbit'; valid choices: fixed, heldout, viewgrid, wide"),
        (["res=4"], "res must be N or WxH with each in [8, 2048]"),
        (["device=tpu"], "device must be one of auto, cpu, cuda, cuda:N; got 'tpu'"),
        (["overwrite=maybe"], "overwrite must be true or false, got 'maybe'"),
        (["n"], "expected key=value, got 'n'"),
        (["n=2", "n=3"], "key 'n' given twice"),
        (["rerun=episodes.txt"], "rerun must be a path ending in .rrd"),
        (["image_format=webp"], "unknown image_format 'webp'; valid choices: jpeg, png"),
        (["jpeg_quality=100"], "jpeg_quality must be an integer in [1, 95], got '100'"),
    ],
)
def test_bad_input_one_line_nonzero_nothing_written(tmp_path, capsys, words, message):
    out = tmp_path / "ds"
    code = main(["generate", f"out={out}", *words] if not any(w.startswith("out=") for w in words) else
                ["generate", *words])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.count("\n") == 0 and err.startswith("error: ")
    assert message in err
    assert _leftovers(tmp_path) == []


def test_existing_output_without_overwrite(tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["generate", f"out={out}", "n=1"]) == 2
    err = capsys.readouterr().err
    assert f"output {out} already exists; pass overwrite=true to replace it" in err
    assert _leftovers(tmp_path) == ["ds"] and _leftovers(out) == ["keep.txt"]
    # overwrite=true on something that is not a dataset is refused too, untouched.
    assert main(["generate", f"out={out}", "n=1", "overwrite=true"]) == 2
    assert "not a dataset" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"


def test_unwritable_output(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert main(["generate", f"out={blocker}/ds", "n=1"]) == 2
    assert "is not a directory" in capsys.readouterr().err
    if os.geteuid() != 0:  # root writes anywhere; /proc refuses everyone
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        assert main(["generate", f"out={ro}/ds", "n=1"]) == 2
        assert "not writable" in capsys.readouterr().err
    assert main(["generate", "out=/proc/bindgen-test/ds", "n=1"]) == 2
    assert "cannot write output" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"] + (["ro"] if os.geteuid() != 0 else [])


def test_every_documented_key_is_accepted():
    assert {"scene", "n", "seed", "nworld", "out", "split", "cameras", "res", "device", "rerun",
            "overwrite"} <= set(GENERATE_OPTIONS)


@pytest.mark.skipif(shutil.which("just") is None, reason="just is not installed")
def test_just_forwards_words_to_the_parser(tmp_path):
    p = subprocess.run(["just", "generate", "scene=pyramid", f"out={tmp_path}/ds"], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert p.returncode != 0
    assert "unknown scene 'pyramid'; valid choices: cube" in p.stderr
    assert _leftovers(tmp_path) == []


@pytest.mark.slow
def test_generate_end_to_end(tmp_path):
    out, rrd = tmp_path / "cube", tmp_path / "episodes.rrd"
    p = _run("generate", "scene=cube", "n=3", "nworld=4", "seed=5", "res=32", "device=cpu", f"out={out}",
             f"rerun={rrd}")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "starting: loading the scene, compiling Warp kernels" in p.stderr  # the bar says what start-up does
    assert "Warp CUDA warning" not in p.stderr  # a CPU run on a machine without CUDA is no cause for one
    summary = json.loads(p.stdout.strip().splitlines()[-1])["summary"]
    assert summary["written"] == 3 and summary["simulated"] >= 3
    assert set(summary["rejected"]) == {"ik_unreachable", "diverged", "contact_overflow", "task_failed"}
    tm = summary["timing"]  # where the wall time went: the caller's parts cannot exceed the run
    assert set(tm) == {"first_batch", "wait_batches", "write_add", "write_close", "simulation", "ik"}
    assert tm["first_batch"] > 0 and tm["simulation"] > 0 and tm["write_close"] > 0
    assert tm["first_batch"] + tm["wait_batches"] + tm["write_add"] + tm["write_close"] <= summary["seconds"]
    assert _leftovers(tmp_path) == ["cube", "episodes.rrd"]
    for f in ["meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
              "data/chunk-000/file-000.parquet"]:
        assert (out / f).is_file(), f
    ds = load_dataset(out)
    assert ds.info["total_episodes"] == 3 and ds.info["fps"] == 10
    assert list(ds.episodes["bindgen/episode_seed_index"]) == sorted(ds.episodes["bindgen/episode_seed_index"])
    ep = ds.episode(0)
    img = ds.images("scene", 0, np.arange(2))
    assert img.shape == (2, 32, 32, 3) and img.dtype == np.uint8 and img.std() > 1
    assert ep is not None
    assert all(ds.episodes["bindgen/success"])
    v = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert v.returncode == 0, v.stderr
    # Same seed, another nworld: the same episodes, bit for bit.
    out2 = tmp_path / "cube2"
    p2 = _run("generate", "scene=cube", "n=3", "nworld=2", "seed=5", "res=32", "device=cpu", f"out={out2}")
    assert p2.returncode == 0, p2.stderr[-3000:]
    ds2 = load_dataset(out2)
    np.testing.assert_array_equal(ds2.episodes["bindgen/episode_seed_index"], ds.episodes["bindgen/episode_seed_index"])
    for key in ("observation.state", "action", "cameras.wrist.extrinsics"):
        np.testing.assert_array_equal(ds2.data[key], ds.data[key], err_msg=key)
    np.testing.assert_array_equal(ds2.images("wrist", 2, np.arange(5)), ds.images("wrist", 2, np.arange(5)))
    # An existing dataset is replaced only with overwrite=true.
    p3 = _run("generate", "n=1", "nworld=2", "res=32", "device=cpu", f"out={out2}", "overwrite=true", "seed=9")
    assert p3.returncode == 0, p3.stderr[-3000:]
    assert load_dataset(out2).info["total_episodes"] == 1


def _options_listed(out: str) -> list[str]:
    return [line.split("=", 1)[0].strip() for line in out.splitlines()[1:] if line.startswith("  ") and "=" in line]


def test_every_command_lists_its_keys_on_help(capsys):
    from bindgen.cli import VIEW_OPTIONS
    from policy.evaluate import eval_options
    from policy.study import DATA_SCALING_OPTIONS, STUDIES, VIEWPOINT_OPTIONS
    from policy.train import train_options

    expected = {("generate",): GENERATE_OPTIONS, ("view",): VIEW_OPTIONS, ("train",): train_options(),
                ("eval",): eval_options(), ("study", "data-scaling"): DATA_SCALING_OPTIONS,
                ("study", "viewpoint"): VIEWPOINT_OPTIONS}
    for words, options in expected.items():
        for flag in ("--help", "-h", "help"):
            assert main([*words, flag]) == 0
            out = capsys.readouterr().out
            assert out.startswith(f"usage: bindgen {' '.join(words)} ")
            assert _options_listed(out) == list(options), (words, flag)
    assert main(["study", "--help"]) == 0
    out = capsys.readouterr().out
    assert all(s in out for s in STUDIES)


def test_top_level_usage_and_unknown_command(capsys):
    assert main([]) == 2
    assert capsys.readouterr().out.startswith("usage: bindgen COMMAND")
    assert main(["--help"]) == 0
    assert "commands: generate, view, train, eval, study" in capsys.readouterr().out
    assert main(["generat", "n=1"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "error: unknown command 'generat'; valid commands: generate, view, train, eval, study"


def _small_dataset(root: Path) -> Path:
    sys.path.insert(0, str(Path(__file__).parent))
    from test_dataset import make_batch, make_task, write

    task = make_task()
    return write(root, task, [make_batch(task, [2, 5], t=4), make_batch(task, [6], t=4)])


def test_view_logs_a_dataset_then_opens_the_viewer(tmp_path, capsys, monkeypatch):
    from bindgen.viz import rrd_entity_paths

    root = _small_dataset(tmp_path / "ds")
    spawned, run = [], subprocess.run
    monkeypatch.setattr(subprocess, "run", lambda argv, **kw: spawned.append(argv) if argv[1:3] == ["-m", "rerun"]
                        else run(argv, **kw))  # the viewer is not started; the rerun CLI that reads logs is
    assert main(["view", f"path={root}", "episodes=2"]) == 0
    rrd = root / "episodes.rrd"
    assert capsys.readouterr().out.strip() == f"logged 2 episodes to {rrd}, one after another on the step timeline"
    assert spawned == [[sys.executable, "-m", "rerun", str(rrd)]]
    ents = set(rrd_entity_paths(rrd))
    assert "world/episode_000005/object/box" in ents and not any("episode_000006" in e for e in ents)

    other = tmp_path / "all.rrd"
    assert main(["view", f"path={root}", f"rrd={other}", "episodes=10", "spawn=false"]) == 0
    assert capsys.readouterr().out.strip() == (f"logged 3 episodes to {other}, one after another on the step "
                                               "timeline")  # the dataset holds 3
    assert any("episode_000006" in e for e in rrd_entity_paths(other))
    one = tmp_path / "one.rrd"
    assert main(["view", f"path={root}", f"rrd={one}", "episode=1", "spawn=false"]) == 0
    assert capsys.readouterr().out.strip() == f"logged episode 1 of 3 to {one}"
    assert {e.split("/")[1] for e in rrd_entity_paths(one) if e.startswith("world/episode_")} == {"episode_000005"}
    assert main(["view", f"path={root}", f"rrd={tmp_path / 'bad.rrd'}", "episode=3", "spawn=false"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: episode 3 out of range [0, 3) of {root.absolute()}" and not (tmp_path / "bad.rrd").exists()
    assert main(["view", f"path={other}"]) == 0  # a .rrd opens as it is
    assert spawned[-1] == [sys.executable, "-m", "rerun", str(other)] and len(spawned) == 2


@pytest.mark.parametrize("words, message", [
    ([], "view: path=... is required"),
    (["path={tmp}/missing"], "does not exist"),
    (["path={tmp}/notes.txt"], "path must be a dataset directory or a .rrd file, got '{tmp}/notes.txt'"),
    (["path={tmp}/old.rrd", "rrd={tmp}/new.rrd"], "rrd= names where a dataset's log goes"),
    (["path={tmp}", "rrd={tmp}/x.txt", "spawn=false"], "view: rrd must be a path ending in .rrd, got '{tmp}/x.txt'"),
    (["path={tmp}", "episodes=0"], "episodes must be a positive integer"),
    (["path={tmp}", "open=yes"], "view: unknown key 'open'; valid keys: path, rrd, episodes, episode, spawn"),
    (["path={tmp}", "episode=-1"], "episode must be a non-negative integer, got '-1'"),
])
def test_view_bad_input_one_line_nonzero_nothing_written(tmp_path, capsys, monkeypatch, words, message):
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "old.rrd").write_bytes(b"")
    spawned = []
    monkeypatch.setattr(subprocess, "run", lambda argv, **kw: spawned.append(argv))
    before = _leftovers(tmp_path)
    assert main(["view", *(w.format(tmp=tmp_path) for w in words)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("error: ") and message.format(tmp=tmp_path) in err
    assert _leftovers(tmp_path) == before and not spawned
