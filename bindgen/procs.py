"""Process lifetimes: worker processes that die with their parent, and SIGTERM handled as Ctrl-C.

A worker (simulator, PNG encoder, IK solver) that outlives its parent blocks forever on a queue nobody reads
and holds its memory (hundreds of MB a simulator). On Linux a process can ask the kernel for a signal when
its parent dies (`PR_SET_PDEATHSIG`), also when the parent is killed outright (SIGKILL); that is what
`die_with_parent` arranges for the generator's workers, and `follow_parent` for a study's cells.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from contextlib import contextmanager

PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal this process gets when its parent thread exits."""
PDEATH_SIGNAL = signal.SIGUSR2
"""What a worker of `die_with_parent` is sent when its parent dies. Linux sends the parent-death signal when
the *thread* that started the worker exits, so a worker started from a helper thread of a live parent gets it
too: the worker's handler exits only when its parent process is really gone (its parent pid changed)."""


def parent_pids() -> dict[int, int]:
    """{pid: parent pid} of every process this one can see, from /proc (Linux; {} elsewhere)."""
    out: dict[int, int] = {}
    if not os.path.isdir("/proc"):
        return out
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    stat = f.read()
            except OSError:  # the process ended meanwhile
                continue
            out[int(d)] = int(stat.rsplit(")", 1)[1].split()[1])  # the field after the (command name)
    return out


def set_pdeathsig(signum: int) -> bool:
    """Asks Linux to send `signum` to this process when its parent dies; False where that is not possible
    (not Linux, no libc)."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signum)) == 0
    except (OSError, AttributeError):
        return False


def die_with_parent(parent_pid: int, *, at_once: bool = False) -> None:
    """In a worker process (a pool's initializer, the first call of a `Process` target): exit when the process
    `parent_pid` dies, however it dies (also SIGKILL). A worker has nothing to save: its parent's temporary
    output is removed by the next run (`bindgen.outdir`).

    Args:
        parent_pid: pid of the process that started this one (`os.getpid()` there, passed in the arguments).
        at_once: The kernel kills this process (SIGKILL) when the parent *thread* that started it exits, even
            in the middle of a long native call (a kernel compile). Only for a worker that its starting thread
            outlives, e.g. one started and joined by the same call. Otherwise (the default) the worker gets
            PDEATH_SIGNAL and exits from its handler, in the main thread's next Python instruction, only if its
            parent process is really gone (its parent pid changed).
    """
    parent_pid = int(parent_pid)
    if at_once:
        if set_pdeathsig(signal.SIGKILL) and os.getppid() != parent_pid:  # died before the request
            os._exit(128 + int(signal.SIGKILL))
        return

    def orphaned(signum, frame) -> None:
        if os.getppid() != parent_pid:  # reparented: the parent process is gone (not just one of its threads)
            os._exit(128 + int(signum))

    if threading.current_thread() is threading.main_thread():
        signal.signal(PDEATH_SIGNAL, orphaned)
    if set_pdeathsig(PDEATH_SIGNAL) and os.getppid() != parent_pid:  # died before the request: nobody tells
        os._exit(128 + int(PDEATH_SIGNAL))


class Terminated(KeyboardInterrupt):
    """SIGTERM turned into the exception Ctrl-C raises, so that the same clean-up runs (temporary output
    removed, workers stopped); the CLI exits 128 + `signum`."""

    def __init__(self, signum: int = signal.SIGTERM):
        self.signum = int(signum)
        super().__init__(f"{signal.Signals(self.signum).name}")


@contextmanager
def sigterm_as_interrupt():
    """Within: the first SIGTERM raises `Terminated` in the main thread (as SIGINT raises KeyboardInterrupt);
    a second one while cleaning up kills the process at once (the default action), as a second Ctrl-C
    would. Outside the main thread (no signal handlers there) a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handle(signum, frame) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise Terminated(signum)

    old = signal.signal(signal.SIGTERM, handle)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


PARENT_ENV = "BINDGEN_PARENT_PID"
"""Set by a study for its cells' processes (they run in their own sessions, out of reach of a signal to the
study's process group): such a process gets SIGTERM when the study dies, also by SIGKILL."""


def follow_parent() -> None:
    """With `PARENT_ENV` set (to the parent's pid), asks Linux for SIGTERM when the parent dies
    (`PR_SET_PDEATHSIG`), so no cell outlives its study; a training then saves its step as on any SIGTERM.
    Linux sends it each time the thread that is the parent exits, so a multi-threaded parent dying can
    deliver it more than once. Elsewhere (not Linux, no libc) a no-op. `python -m bindgen.cli` calls it."""
    pid = os.environ.get(PARENT_ENV)
    if not pid or not set_pdeathsig(signal.SIGTERM):
        return
    if os.getppid() != int(pid):  # the parent died before the request: too late for the kernel to tell
        os.kill(os.getpid(), signal.SIGTERM)
