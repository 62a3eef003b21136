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

from .checkpoint import write_checkpoint
from .config import parse_walltime


class JobControl:
    """``after_step(sim)`` hook of :meth:`Simulation.run`; returns True to stop the run."""

    def __init__(self, cfg, directory: str, walltime: str = ""):
        self.cfg = cfg.checkpoint
        self.directory = os.path.join(directory, "checkpoints")
        self.limit = parse_walltime(walltime or cfg.run.walltime)
        self.start = time.perf_counter()
        self.last_ckpt = self.start
        self.steps = 0
        self.signalled = None
        self.stop_reason = ""
        self.last_path = None

    def install(self):
        for sig in (signal.SIGTERM, signal.SIGUSR1):
            signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.signalled is not None and signum == signal.SIGTERM:
            os._exit(128 + signum)                       # second SIGTERM: leave now
        self.signalled = signal.Signals(signum).name

    def checkpoint(self, sim) -> str:
        self.last_path = write_checkpoint(sim, self.directory, self.cfg.keep)
        self.last_ckpt = time.perf_counter()
        return self.last_path

    def __call__(self, sim) -> bool:
        self.steps += 1
        lat = sim.lat
        now = time.perf_counter()
        elapsed = now - self.start
        signalled = lat.any(self.signalled is not None)
        # elapsed + 2 x mean step time would cross the limit: stop while there is time to write.
        late = self.limit > 0 and lat.any(elapsed + 2.0 * elapsed / self.steps > self.limit)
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
