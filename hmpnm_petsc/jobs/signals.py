"""The process-wide stop request of a batch job: SIGTERM and SIGUSR1.

Signals only set a flag; the decision to stop is taken at a step boundary by all ranks together
(a logical OR over ranks, in the controller), so every rank finishes the same step, writes the same
checkpoint and exits with code 4.  A second SIGTERM ends the process at once.  PETSc's own signal
handler, which would abort the job first, is disabled by the CLI (``-no_signal_handler``).
"""
from __future__ import annotations

import os
import signal


class Signals:
    """SIGTERM and SIGUSR1 only set :attr:`name`, which every job of the process (one run, or the
    cases of a sweep one after another) consults at its next step boundary.  A second SIGTERM ends
    the process at once."""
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
