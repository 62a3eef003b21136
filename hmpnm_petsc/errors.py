"""Exceptions that end a run with a defined exit code (see cli.py)."""


class SolverError(RuntimeError):
    """A solver did not converge.  ``solver`` names it, ``step`` is the step being taken, ``reason``
    is PETSc's converged reason (or a description for the active-set iteration).  Exit code 3."""

    def __init__(self, solver: str, step: int, reason: str, detail: str = ""):
        self.solver, self.step, self.reason = solver, step, reason
        msg = f"{solver} failed at step {step}: {reason}"
        super().__init__(msg + (f" ({detail})" if detail else ""))


def petsc_reason_name(enum, value: int) -> str:
    """Name of a PETSc ConvergedReason value, e.g. ``DIVERGED_ITS``."""
    for name in dir(enum):
        if not name.startswith("_") and getattr(enum, name) == value:
            return name
    return str(value)
