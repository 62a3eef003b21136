"""The process-wide stop request of a batch job: SIGTERM, SIGINT and SIGUSR1.

Signals only set a flag; the decision to stop is taken at a step boundary by all ranks together
(a logical OR over ranks, in the controller), so every rank finishes the same step, writes the same
checkpoint and exits with code 4.  A second SIGTERM or SIGINT ends the process at once: here when
the rank runs Python, and otherwise (a rank waiting inside MPI, HDF5 or a PETSc solve, where no
Python handler runs) by its guard process (guard.py), within a few seconds.  PETSc's own signal
handler, which would abort the job first, is disabled by the CLI (``-no_signal_handler``).
"""
from __future__ import annotations

import os
import signal


class Signals:
    """SIGTERM, SIGINT and SIGUSR1 only set :attr:`name`, which every job of the process (one run,
    or the cases of a sweep one after another) consults at its next step boundary.  A second
    SIGTERM or SIGINT ends the process at once."""
    name: str | None = None
    _installed = False

    @classmethod
    def install(cls) -> None:
        if not cls._installed:
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1):
                signal.signal(sig, cls._handler)
            cls._installed = True

    @classmethod
    def _handler(cls, signum, frame):
        if cls.name is not None and signum in (signal.SIGTERM, signal.SIGINT):
            os._exit(128 + signum)                       # the second: leave now
        cls.name = signal.Signals(signum).name
