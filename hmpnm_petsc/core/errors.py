"""Exceptions that end a run with a defined exit code (see cli.py), and the translation of PETSc's
own errors into them.

Every error of the user's input (configuration, files, directories, checkpoints, PETSc options)
derives from :class:`InputError` and ends a job with one message and exit code 2; a solver that
fails raises :class:`SolverError`, exit code 3."""
from __future__ import annotations

import re
import sys
import time

# The exit codes of a run (cli.py, job.py): finished, bad input, a solver failed, checkpointed and
# stopped before the end (signal or wall-time limit), the output could not be written (disk full,
# quota, read-only or failing file system) with the newest checkpoint kept.
EXIT_OK, EXIT_INPUT, EXIT_SOLVER, EXIT_STOPPED, EXIT_WRITE = 0, 2, 3, 4, 5


class InputError(Exception):
    """Bad input of any kind, caught before or while a job starts: one message, exit code 2."""


class ConfigError(InputError, ValueError):
    """Bad configuration: unknown key, wrong type, out-of-range value, unreadable file."""


class OutputError(InputError, OSError):
    """The output directory or file cannot be made or written."""


class WriteError(RuntimeError):
    """Writing run.h5, run.xdmf or a checkpoint failed (no space, quota, a read-only or failing file
    system), agreed by every rank before any of them leaves the write.  ``path`` is the file,
    ``errno`` the system's error number (0 when the free-space check refused the write before it
    began), ``free`` the bytes left on its file system.  Exit code 5."""

    def __init__(self, path: str, errno: int, free: int, detail: str = ""):
        import errno as errnos
        import os
        self.path, self.errno, self.free = path, errno, free
        name = errnos.errorcode.get(errno, str(errno)) if errno else "no room"
        what = os.strerror(errno) if errno else "not enough free space for the write"
        super().__init__(f"cannot write {path}: {name} ({what}{'; ' + detail if detail else ''}); "
                         f"{free / 2**20:.1f} MiB free on its file system")


class SolverError(RuntimeError):
    """A solver did not converge.  ``solver`` names it, ``step`` is the step being taken, ``reason``
    is PETSc's converged reason (or a description for the active-set iteration).  Exit code 3."""

    def __init__(self, solver: str, step: int, reason: str, detail: str = ""):
        self.solver, self.step, self.reason = solver, step, reason
        msg = f"{solver} failed at step {step}: {reason}"
        super().__init__(msg + (f" ({detail})" if detail else ""))


class SolverSetupError(InputError):
    """A solver could not be built from its PETSc options (a misspelt type, a package this PETSc
    lacks): bad input, exit code 2, raised alike on every rank (the options are the same there)."""

    def __init__(self, solver: str, prefix: str, exc):
        super().__init__(f"the {solver} could not be set up from its PETSc options (-{prefix}...): "
                         f"{petsc_error_text(exc)}; `hmpnm run CONFIG -help` lists its options")


def petsc_reason_name(enum, value: int) -> str:
    """Name of a PETSc ConvergedReason value, e.g. ``DIVERGED_ITS``."""
    for name in dir(enum):
        if not name.startswith("_") and getattr(enum, name) == value:
            return name
    return str(value)


def petsc_error_text(exc) -> str:
    """PETSc's own words for a ``petsc4py.PETSc.Error``, innermost first.

    ``str(exc)`` is "error code N" followed by PETSc's error stack: "[rank] Function() at file:line"
    for each frame, then the messages ("Unable to find requested PC type nosuchpc", "Unknown type.
    Check for miss-spelling or missing package: ...").  The frames say nothing to a user."""
    lines = [re.sub(r"^\[\d+\]\s*", "", line).strip() for line in str(exc).splitlines()[1:]]
    messages = [line for line in lines if line and not re.search(r"\(\) at \S+:\d+$", line)]
    return "; ".join(reversed(messages)) or f"PETSc error code {getattr(exc, 'ierr', '?')}"


def solve_failed(solver: str, step: int, exc, comm, wait: float = 30.0) -> SolverError:
    """A PETSc error raised inside the collective solve of ``solver`` (mpi4py ``comm``).

    When every rank raised it (an option's sub-solver type, a missing factorization package:
    the usual case), they all return the SolverError to raise, and the run ends as for any solver
    failure: the last good state is checkpointed.  A rank that raised it alone cannot do that: the
    other ranks wait inside PETSc's collectives for it and would hang in the checkpoint.  So the
    failing ranks first meet in a non-blocking barrier (on ``comm``, not PETSc's inner duplicate of
    it, so no message of the solve can match it); if the rest have not arrived within ``wait``
    seconds, the rank says what failed, on one line, and aborts the job (exit code 3; the newest
    checkpoint on disk stays)."""
    text, code = petsc_error_text(exc), getattr(exc, "ierr", "?")
    wait_or_abort(comm.Ibarrier(), comm, wait, EXIT_SOLVER,
                  f"{solver} failed at step {step} on rank {comm.Get_rank()}: PETSc error {code}: {text}; the other "
                  f"ranks did not fail with it, so the job is aborted; the newest checkpoint is kept")
    return SolverError(solver, step, f"PETSc error {code}", text)


def wait_or_abort(request, comm, wait: float, code: int, message: str) -> None:
    """Wait for the non-blocking collective ``request`` on ``comm``; if the other ranks have not
    joined it within ``wait`` seconds (they are stuck in another collective), print ``message`` as
    this rank's one error line and abort the job with exit code ``code``."""
    deadline = time.monotonic() + wait
    while not request.Test():
        if time.monotonic() > deadline:
            sys.stderr.write(f"hmpnm: error: {message}\n")
            sys.stderr.flush()
            comm.Abort(code)
        time.sleep(0.005)
