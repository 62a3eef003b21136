"""``hmpnm run ARGS`` with the mechanics made to fail at step S (run by tests/test_restart.py).

``fail_at_step.py S ARGS...``: the mechanics solve of step S raises the SolverError a diverged SNES
raises, after it has run, so that the run takes the real failure path of the CLI (last good state
restored and checkpointed, exit code 3).
"""
import sys

from hmpnm_petsc import cli
from hmpnm_petsc.core.errors import SolverError

fail_step = int(sys.argv[1])


def failing(solve):
    def wrapped(self, step, *args, **kwargs):
        solve(self, step, *args, **kwargs)
        if step == fail_step:
            raise SolverError("mechanics SNES", step, "DIVERGED_INJECTED_BY_TEST")
    return wrapped


import hmpnm_petsc.solvers.mechanics as mechanics  # noqa: E402

mechanics.MechanicsSolver.solve = failing(mechanics.MechanicsSolver.solve)
sys.exit(cli.main(sys.argv[2:]))
