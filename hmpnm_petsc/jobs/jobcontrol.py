"""Batch-job control: periodic checkpoints, SIGTERM/SIGUSR1 and the wall-time limit.

Signals only set a flag; the decision to stop is taken at a step boundary by all ranks together
(a logical OR over ranks), so every rank finishes the same step, writes the same checkpoint and
exits with code 4.  A second SIGTERM ends the process at once.  PETSc's own signal handler, which
would abort the job first, is disabled by the CLI (``-no_signal_handler``).
"""
from __future__ import annotations

import os
import signal
import time

from ..io.checkpoint import write_checkpoint
from ..core.config import parse_walltime


class Signals:
    """The process-wide stop request: SIGTERM and SIGUSR1 only set :attr:`name`, which every job
    of the process (one run, or the cases of a sweep one after another) consults at its next step
    boundary.  A second SIGTERM ends the process at once."""
    name: str | None = None
    _installed = False

    @classmethod
    def install(cls) -> None:
        if not cls._installed:
            for sig in (signal.SIGTERM, signal.SIGUSR1):
                signal.signal(sig, cls._handler)
            cls._installed = True

    @classmethod
    def _handler(cls, signum, frame):
        if cls.name is not None and signum == signal.SIGTERM:
            os._exit(128 + signum)                       # second SIGTERM: leave now
        cls.name = signal.Signals(signum).name


class JobControl:
    """``after_step(sim)`` hook of :meth:`Simulation.run`; returns True to stop the run.

    ``start`` (``time.perf_counter``) is when the wall-time limit started counting (default now;
    a sweep passes its own start, so that its last cases stop in time)."""

    def __init__(self, cfg, directory: str, walltime: str = "", start: float | None = None, tick=None):
        self.cfg = cfg.checkpoint
        self.directory = os.path.join(directory, "checkpoints")
        self.limit = parse_walltime(walltime or cfg.run.walltime)
        now = time.perf_counter()
        self.start = now if start is None else start
        self.case_start = now
        self.last_ckpt = now
        self.steps = 0
        self.stop_reason = ""
        self.last_path = None
        self.tick = tick
        Signals.install()

    def checkpoint(self, sim) -> str:
        self.last_path = write_checkpoint(sim, self.directory, self.cfg.keep)
        self.last_ckpt = time.perf_counter()
        return self.last_path

    def __call__(self, sim) -> bool:
        self.steps += 1
        if self.tick is not None:
            self.tick()
        lat = sim.lat
        now = time.perf_counter()
        elapsed = now - self.start
        signalled = lat.any(Signals.name is not None)
        # elapsed + 2 x mean step time would cross the limit: stop while there is time to write.
        mean_step = (now - self.case_start) / self.steps
        late = self.limit > 0 and lat.any(elapsed + 2.0 * mean_step > self.limit)
        if signalled or late:
            self.stop_reason = "signal" if signalled else "wall-time limit"
            self.checkpoint(sim)
            return True
        c = self.cfg
        due = (c.every_steps and sim.state.step % c.every_steps == 0) or \
            lat.any(c.every_seconds > 0 and now - self.last_ckpt >= c.every_seconds)
        if due and not sim.finished():
            self.checkpoint(sim)
        return False
