"""Hard faults and bad input (issue 18): one line, a non-zero exit, nothing written or left running.

One test per case: a device that is not there, a malformed MJCF, a full file system, a batch that cannot fit
in memory, a seed out of range, a bad rerun= path, kill -9 and SIGTERM of `generate`, an overwrite killed
between its renames, a truncated parquet, a bad training source, a checkpoint that is text or empty.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_dataset import make_batch, make_task, write

import bindgen.dataset as dataset_mod
from bindgen.cli import main
from bindgen.errors import ConfigError
from bindgen.outdir import LockedDir, remove_stale, replace_dir

ROOT = Path(__file__).resolve().parents[1]


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir()) if parent.exists() else []


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    return err


def _no_cuda() -> bool:
    import warp as wp

    wp.init()
    return not wp.is_cuda_available()


# -- checks before any simulation ------------------------------------------------------------------------------


@pytest.mark.skipif(not _no_cuda(), reason="this machine has CUDA")
@pytest.mark.parametrize("device", ["cuda", "cuda:7"])
def test_generate_on_a_cuda_device_that_is_not_there(tmp_path, capsys, device):
    assert main(["generate", "n=2", f"device={device}", f"out={tmp_path / 'ds'}"]) == 2
    err = _one_error_line(capsys)
    assert f"device={device}: " in err and "CUDA" in err and "valid here: auto, cpu" in err
    assert _leftovers(tmp_path) == []


def test_cuda_index_past_the_devices(monkeypatch):
    import warp as wp

    from bindgen.preflight import check_device

    monkeypatch.setattr(wp, "is_cuda_available", lambda: True)
    monkeypatch.setattr(wp, "get_cuda_device_count", lambda: 2)
    with pytest.raises(ConfigError, match=r"device=cuda:7: this machine has 2 CUDA device\(s\); valid here: "
                                          r"auto, cpu, cuda, cuda:0, cuda:1"):
        check_device("cuda:7")
    assert check_device("cuda:1") == "cuda:1" and check_device("cpu") == "cpu"


@pytest.mark.skipif(not _no_cuda(), reason="this machine has CUDA")
def test_eval_on_a_cuda_device_that_is_not_there(tmp_path, capsys):
    ckpt = tmp_path / "last.pt"
    ckpt.write_bytes(b"")  # the device is checked before the checkpoint is read
    assert main(["eval", f"ckpt={ckpt}", "device=cuda"]) == 2
    err = _one_error_line(capsys)
    assert "device=cuda: " in err and "valid here: auto, cpu" in err
    assert _leftovers(tmp_path) == ["last.pt"]


def test_malformed_mjcf(tmp_path, capsys, monkeypatch):
    import scenes

    bad = tmp_path / "broken.xml"
    bad.write_text('<mujoco><worldbody><body name="a"></worldbody></mujoco>')
    registry = scenes._registry()
    monkeypatch.setitem(registry, "cube", dataclasses.replace(registry["cube"], mjcf=bad))
    out = tmp_path / "out" / "ds"
    assert main(["generate", "n=2", "device=cpu", f"out={out}"]) == 2
    err = _one_error_line(capsys)
    assert f"scene 'cube': its MJCF '{bad}' does not load: XML parse error" in err and "scene=" in err
    assert _leftovers(tmp_path) == ["broken.xml"]


@pytest.mark.parametrize("words, message", [
    (["res=2048", "n=50"], "res=2048x2048 does not fit in host memory: even one world needs about"),
    (["res=512", "nworld=64"], "nworld=64"),
])
@pytest.mark.parametrize("procs", [1, 2])
def test_a_batch_that_cannot_fit_in_memory(tmp_path, capsys, monkeypatch, words, message, procs):
    import bindgen.generate as gen_mod
    import bindgen.preflight as pre

    monkeypatch.setattr(gen_mod, "default_sim_procs", lambda device: procs)

    # The same answer on every machine (with 1 or 2 simulator processes): not even one world at 2048 x 2048.
    monkeypatch.setattr(pre, "host_available_bytes", lambda: 2 * 10**9)
    t0 = time.monotonic()
    assert main(["generate", "device=cpu", f"out={tmp_path / 'ds'}", *words]) == 2
    err = _one_error_line(capsys)
    assert message in err and "2.0 GB free" in err
    assert ("lower res=" in err) if "res=2048" in words else ("lower nworld= (at most" in err and "or res=" in err)
    assert time.monotonic() - t0 < 120  # refused up front (no simulation: that takes minutes at this size)
    assert _leftovers(tmp_path) == []


def test_memory_estimate_lowers_a_default_nworld_and_checks_the_gpu():
    from bindgen.generate import bytes_per_world
    from bindgen.preflight import check_memory, image_bytes_per_world
    from scenes import get_scene

    task = get_scene("cube")
    res = (256, 256)
    images = image_bytes_per_world(task, res)
    assert images == len(task.cameras.names) * task.n_frames * 256 * 256 * 3
    sim = bytes_per_world(task, res, True)
    host = 10 * (sim + images)  # on the CPU with one process a world holds its simulator and one host copy
    assert check_memory(task, res, "cpu", 64, 1, sim, given=False, host_bytes=host) == 9  # 90% of 10 worlds
    with pytest.raises(ConfigError, match="nworld=64 at res=256x256 needs about .* lower nworld= \\(at most 9 fit"):
        check_memory(task, res, "cpu", 64, 1, sim, given=True, host_bytes=host)
    assert check_memory(task, res, "cpu", 8, 1, sim, host_bytes=host) == 8
    with pytest.raises(ConfigError, match=r"of memory on cuda:0 \(.* MB a world with its frames\).*at most 4 fit"):
        check_memory(task, res, "cuda:0", 64, 1, sim, host_bytes=10**15, device_bytes=5 * sim)


def test_seed_out_of_range(tmp_path, capsys):
    from bindgen.generate import GenerateConfig

    assert main(["generate", "seed=99999999999999999999999", f"out={tmp_path / 'ds'}"]) == 2
    assert "seed must be an integer in [0, 9223372036854775807], got '99999999999999999999999'" in \
        _one_error_line(capsys)
    for command in ("train", "eval"):  # the same range wherever a seed is given
        assert main([command, "seed=99999999999999999999999"]) == 2
        assert "seed must be an integer in [0, 9223372036854775807]" in _one_error_line(capsys)
    with pytest.raises(ConfigError, match="seed must be an integer in"):
        GenerateConfig(seed=2**63)
    assert GenerateConfig(seed=2**63 - 1).seed == 2**63 - 1
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("where, message", [
    ("dir.rrd", "is a directory; give a file path ending in .rrd"),
    ("missing/ep.rrd", "its directory '{tmp}/missing' does not exist"),
])
def test_rerun_path_checked_before_the_simulation(tmp_path, capsys, where, message):
    (tmp_path / "dir.rrd").mkdir()
    assert main(["generate", "n=1", "device=cpu", f"out={tmp_path / 'ds'}", f"rerun={tmp_path / where}"]) == 2
    assert message.format(tmp=tmp_path) in _one_error_line(capsys)
    assert _leftovers(tmp_path) == ["dir.rrd"]


def test_eval_rerun_path_checked_before_the_evaluation(tmp_path, capsys):
    ckpt = tmp_path / "last.pt"
    ckpt.write_text("not read: the rerun path is refused first")
    (tmp_path / "dir.rrd").mkdir()
    assert main(["eval", f"ckpt={ckpt}", "device=cpu", f"rerun={tmp_path / 'dir.rrd'}"]) == 2
    assert "is a directory; give a file path ending in .rrd" in _one_error_line(capsys)
    assert main(["eval", f"ckpt={ckpt}", "device=cpu", f"rerun={tmp_path / 'no' / 'ep.rrd'}"]) == 2
    assert "does not exist; create it or give another rerun= path" in _one_error_line(capsys)
    assert _leftovers(tmp_path) == ["dir.rrd", "last.pt"]


# -- processes and signals -----------------------------------------------------------------------------------


def _children(pid: int) -> list[int]:
    from bindgen.procs import parent_pids

    return [c for c, p in parent_pids().items() if p == pid]


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie is dead
    except OSError:
        return False


def _wait(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.1)


def _start_generate(out: Path) -> tuple[subprocess.Popen, list[int]]:
    """`bindgen generate` in its own process, returned once its temp dir exists (the writer is open) and its
    simulator workers are running."""
    from bindgen.generate import default_sim_procs

    p = subprocess.Popen([sys.executable, "-m", "bindgen.cli", "generate", "n=200", "nworld=4", "res=16",
                          "device=cpu", f"out={out}"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    procs = default_sim_procs("cpu")
    _wait(lambda: any(n.startswith(".ds.tmp-") for n in _leftovers(out.parent)) or p.poll() is not None, 120,
          "the temp dir")
    assert p.poll() is None, p.communicate()
    kids = []

    def workers_up():  # the simulator workers (and multiprocessing's resource tracker)
        kids[:] = _children(p.pid)
        return len(kids) >= (procs + 1 if procs > 1 else 0)

    _wait(workers_up, 60, "the simulator workers")
    return p, kids


def test_kill_9_of_generate_takes_its_workers_and_a_rerun_removes_its_temp_dir(tmp_path):
    out = tmp_path / "ds"
    p, kids = _start_generate(out)
    os.kill(p.pid, signal.SIGKILL)
    p.communicate(timeout=30)
    _wait(lambda: not any(_alive(k) for k in kids), 30, f"the workers {kids} to die with their parent")
    stale = [n for n in _leftovers(tmp_path) if n.startswith(".ds.tmp-")]
    assert stale and any(n.endswith(".lock") for n in stale)  # what kill -9 leaves: the temp dir and its lock
    done = remove_stale(out)  # what the next run for out= does first (check_output)
    assert len(done) == 1 and "the temporary output of a run that did not finish" in done[0]
    assert _leftovers(tmp_path) == []


def test_sigterm_of_generate_is_a_clean_interrupt(tmp_path):
    out = tmp_path / "ds"
    p, kids = _start_generate(out)
    p.send_signal(signal.SIGTERM)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 128 + signal.SIGTERM, stderr
    assert stderr.strip().splitlines()[-1] == "interrupted (SIGTERM); nothing was written", stderr
    assert "Traceback" not in stderr and "leaked" not in stderr
    _wait(lambda: not any(_alive(k) for k in kids), 10, f"the workers {kids} to stop")
    assert _leftovers(tmp_path) == []


_HOLD = """
import sys, time
from pathlib import Path
from bindgen.outdir import LockedDir
d = LockedDir(Path(sys.argv[1]))
(d.path / "part").write_text("x")
print(d.path, flush=True)
time.sleep(60)
"""


def test_a_temp_dir_is_removed_only_once_its_writer_is_gone(tmp_path):
    out = tmp_path / "ds"
    p = subprocess.Popen([sys.executable, "-c", _HOLD, str(out)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        tmp = Path(p.stdout.readline().strip())
        assert tmp.is_dir() and tmp.name.startswith(".ds.tmp-")
        assert remove_stale(out) == [] and tmp.is_dir()  # a live writer's: kept
        (tmp_path / ".ds.tmp-legacy").mkdir()  # no lock file (an older version's leftover): nobody holds it
    finally:
        p.kill()
        p.wait()
    assert len(remove_stale(out)) == 2
    assert _leftovers(tmp_path) == []


_TORN = """
import os, sys
from pathlib import Path
import bindgen.outdir as od
root = Path(sys.argv[1])
new = od.LockedDir(root)
(new.path / "meta").mkdir()
(new.path / "meta" / "info.json").write_text("new")
calls = []
real = os.rename
def rename(a, b):
    calls.append(a)
    if len(calls) == 2:
        os._exit(9)  # killed between the two renames
    real(a, b)
od.os.rename = rename
od.replace_dir(new, root, two_step=True)
"""


@pytest.mark.parametrize("new_survives", [True, False])
def test_an_overwrite_killed_between_its_renames_is_recovered(tmp_path, new_survives):
    out = tmp_path / "ds"
    (out / "meta").mkdir(parents=True)
    (out / "meta" / "info.json").write_text("old")
    p = subprocess.run([sys.executable, "-c", _TORN, str(out)], cwd=ROOT, timeout=60)
    assert p.returncode == 9
    assert not out.exists()  # the state the issue describes: nothing at out=
    assert any(n.startswith(".ds.old-") for n in _leftovers(tmp_path))
    if not new_survives:
        for n in _leftovers(tmp_path):
            if n.startswith(".ds.tmp-") and not n.endswith(".lock"):
                shutil.rmtree(tmp_path / n)
    done = dataset_mod.check_output(out, overwrite=True) and remove_stale(out)
    assert done == []  # check_output already recovered
    assert (out / "meta" / "info.json").read_text() == ("new" if new_survives else "old")
    assert _leftovers(tmp_path) == ["ds"]


def test_recovery_says_what_it_did(tmp_path, caplog):
    out = tmp_path / "ds"
    (out / "meta").mkdir(parents=True)
    (out / "meta" / "info.json").write_text("old")
    assert subprocess.run([sys.executable, "-c", _TORN, str(out)], cwd=ROOT, timeout=60).returncode == 9
    done = remove_stale(out)
    assert done == [f"finished an interrupted overwrite of {out}: it now holds the new dataset"]
    assert done[0] in caplog.text


def test_overwrite_is_one_exchange(tmp_path, monkeypatch):
    import bindgen.outdir as od

    out = tmp_path / "ds"
    out.mkdir()
    (out / "old").write_text("old")
    new = LockedDir(out)
    (new.path / "new").write_text("new")
    renames = []
    monkeypatch.setattr(od.os, "rename", lambda a, b: renames.append((a, b)))  # must not be needed
    replace_dir(new, out)
    assert renames == [] and _leftovers(out) == ["new"] and _leftovers(tmp_path) == ["ds"]


# -- the file system -----------------------------------------------------------------------------------------


def _mount_tiny_tmpfs(path: Path, size: str) -> bool:
    """Mounts a tmpfs of `size` at `path` (root only; False where that is not allowed)."""
    path.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.mark.slow
def test_a_full_file_system(tmp_path, capsys, monkeypatch):
    """ENOSPC while writing: one line, nothing left at out= or next to it. On a 16 kB tmpfs where this may
    mount one (root), else with the writer patched to hit ENOSPC after its first episode."""
    disk = tmp_path / "disk"
    mounted = _mount_tiny_tmpfs(disk, "16k")
    try:
        if not mounted:
            real = dataset_mod.DatasetWriter._write_episode

            def full(self, *a, **kw):
                real(self, *a, **kw)
                raise OSError(errno.ENOSPC, "No space left on device", str(self._tmp / "data"))

            monkeypatch.setattr(dataset_mod.DatasetWriter, "_write_episode", full)
        out = disk / "sub" / "ds"
        assert main(["generate", "n=1", "nworld=2", "res=16", "device=cpu", f"out={out}"]) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
        assert err.startswith(f"error: no space left on the file system of out='{out}' (No space left on device)")
        assert "nothing was written" in err
        assert _leftovers(disk) == []
    finally:
        if mounted:
            subprocess.run(["umount", str(disk)], check=True)


def _tiny_dataset(tmp_path: Path) -> Path:
    task = make_task()
    return write(tmp_path / "ds", task, [make_batch(task, [0, 1, 2]), make_batch(task, [3, 4])])


def test_a_truncated_parquet(tmp_path, capsys):
    root = _tiny_dataset(tmp_path)
    data = root / "data/chunk-000/file-000.parquet"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    assert main(["view", f"path={root}", "spawn=false"]) == 2
    err = _one_error_line(capsys)
    assert f"{data} is unreadable, truncated or damaged" in err and "overwrite=true" in err
    run = tmp_path / "run"
    assert main(["train", "policy=act", f"source={root}", "steps=1", f"out={run}"]) == 2
    assert f"{data} is unreadable" in _one_error_line(capsys)
    assert not run.exists()


def test_a_truncated_episodes_file(tmp_path, capsys):
    root = _tiny_dataset(tmp_path)
    ep = next((root / "meta/episodes").glob("*/*.parquet"))
    ep.write_bytes(b"")
    assert main(["view", f"path={root}", "spawn=false"]) == 2
    assert f"{ep} is unreadable" in _one_error_line(capsys)


def test_a_bad_training_source_leaves_no_run_directory(tmp_path, capsys):
    not_a_dataset = tmp_path / "notes"
    not_a_dataset.mkdir()
    run = tmp_path / "runs" / "act"
    assert main(["train", "policy=act", f"source={not_a_dataset}", "steps=1", f"out={run}"]) == 2
    assert "info.json is missing" in _one_error_line(capsys)
    assert _leftovers(tmp_path) == ["notes"]


# -- checkpoints ---------------------------------------------------------------------------------------------


def test_eval_of_a_text_file(tmp_path, capsys):
    ckpt = tmp_path / "model.pt"
    ckpt.write_text("hello\n")
    assert main(["eval", f"ckpt={ckpt}", "device=cpu"]) == 2
    err = _one_error_line(capsys)
    assert f"'{ckpt}' is not a readable checkpoint: it is not a torch.save file (6 bytes of text" in err
    assert "written by `just train`" in err


def test_resume_from_an_empty_checkpoint(tmp_path, capsys):
    root = _tiny_dataset(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "last.pt").write_bytes(b"")
    assert main(["train", "policy=act", f"source={root}", "steps=1", f"out={run}", "resume=true"]) == 2
    assert "is not a readable checkpoint: the file is empty (0 bytes" in _one_error_line(capsys)
    assert _leftovers(run) == ["last.pt"]


def test_a_truncated_checkpoint_says_so(tmp_path):
    import torch

    from policy.checkpoint import load_checkpoint

    full = tmp_path / "full.pt"
    torch.save({"format": "x", "w": torch.zeros(1000)}, full)
    cut = tmp_path / "last.pt"
    cut.write_bytes(full.read_bytes()[:3000])
    with pytest.raises(ConfigError, match=r"the file \(3000 bytes\) is truncated or damaged \(RuntimeError"):
        load_checkpoint(cut)


def test_shared_memory_frames_of_a_killed_writer_are_removed(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # reaped: its pid names no process (until reused, when the file is kept: the safe side)
    mine = tmp_path / f"bindgen-frames-{os.getpid()}-abc"
    theirs = tmp_path / f"bindgen-frames-{dead.pid}-xyz"
    other = tmp_path / "bindgen-frames-old"  # an older version's name (no pid): left alone
    for f in (mine, theirs, other):
        f.write_bytes(b"frames")
    assert dataset_mod.remove_stale_frames(str(tmp_path)) == [theirs.name]
    assert _leftovers(tmp_path) == sorted([mine.name, other.name])


@pytest.mark.parametrize("exc", ["OutOfMemoryError", "AcceleratorError", "other"])
def test_out_of_gpu_memory_is_one_line(exc, monkeypatch, capsys):
    """A device allocation failure (torch's OutOfMemoryError, or the CUDA runtime's out-of-memory error as
    AcceleratorError, as a study's evaluation met it beside 16 other processes on one card) is one line naming
    what to lower; any other RuntimeError still raises."""
    import torch

    import bindgen.cli as cli

    def boom(words):
        if exc == "OutOfMemoryError":
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB\nmore details")
        if exc == "AcceleratorError" and hasattr(torch, "AcceleratorError"):
            raise torch.AcceleratorError("CUDA error: out of memory\nSearch for `cudaErrorMemoryAllocation'")
        if exc == "AcceleratorError":
            raise RuntimeError("CUDA error: out of memory")
        raise RuntimeError("a bug")

    monkeypatch.setitem(cli.COMMANDS, "boom", boom)
    if exc == "other":
        with pytest.raises(RuntimeError, match="a bug"):
            main(["boom"])
        return
    assert main(["boom"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: out of GPU memory (CUDA")
    assert "batch=" in err[0] and "jobs=" in err[0]
