"""The rank's guard process (guard_process.py) and what the rank tells it: its signals, through
Python's wakeup pipe, and its progress, one line per phase, for the watchdog.

Started once per process, before MPI (the guard is a child process, and a fork after MPI_Init is
unsafe on some networks); a process without it (an API user, a test) simply has no guard, and
:func:`beat` does nothing.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys

_progress_fd: int | None = None
_process: subprocess.Popen | None = None


def _rank_from_environment() -> int:
    """The world rank the launcher gives this process, known before MPI starts (0 without one)."""
    for key in ("OMPI_COMM_WORLD_RANK", "PMIX_RANK", "PMI_RANK", "SLURM_PROCID"):
        if os.environ.get(key, "").isdigit():
            return int(os.environ[key])
    return 0


def start() -> None:
    """Start this process's guard and hand it the wakeup pipe of Python's signal handling (main
    thread; the handlers themselves are signals.py's)."""
    global _progress_fd, _process
    if _process is not None:
        return
    signal_r, signal_w = os.pipe()
    progress_r, progress_w = os.pipe()
    os.set_blocking(signal_w, False)           # the C signal handler must never block
    os.set_blocking(progress_w, False)         # nor the rank, should the guard be gone
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "guard_process.py")
    _process = subprocess.Popen(
        [sys.executable, "-S", "-E", script, str(signal_r), str(progress_r),
         str(_rank_from_environment()), str(os.getpid())],
        pass_fds=(signal_r, progress_r), stdin=subprocess.DEVNULL, close_fds=True)
    os.close(signal_r)
    os.close(progress_r)
    signal.set_wakeup_fd(signal_w, warn_on_full_buffer=False)
    _progress_fd = progress_w


def limits(seconds: float, factor: float) -> None:
    """The watchdog's limits (``run.watchdog_seconds``, ``run.watchdog_factor``; 0 s: off)."""
    _send(f"limits {float(seconds)!r} {float(factor)!r}\n")


def beat(phase: str, step: int) -> None:
    """The rank enters ``phase`` ("step", "output", "checkpoint", ...) of ``step``."""
    _send(f"{phase} {int(step)}\n")


def _send(line: str) -> None:
    if _progress_fd is None:
        return
    try:
        os.write(_progress_fd, line.encode())
    except (BlockingIOError, BrokenPipeError):
        pass                                   # the guard is gone or behind: the run goes on
