"""Solver defaults that never leak into PETSc's global options database and never beat the user's.

PETSc objects read their options from one process-wide database, at ``setFromOptions`` and again
when a preconditioner builds its parts (multigrid levels and Schwarz sub-solvers are configured
during ``PCSetUp``, inside a solve).  A default written into that database for one solver would
stay there for every later solver of the process (a sweep of many cases, or a second lattice),
and a default written after the user's option would replace it.  After Firedrake's
``OptionsManager.inserted_options``: each solver keeps its defaults here, drops at construction
those the user set (command line, ``-options_file``, ``PETSC_OPTIONS``), and inserts the rest
only while it configures or solves, deleting them again right after.  So ``-options_left`` never
reports them, and every ``-flow_...``/``-mech_...`` the user gives wins.
"""
from __future__ import annotations

from contextlib import contextmanager

from petsc4py import PETSc


class SolverOptions:
    """Default options of one solver, keyed without the prefix (``"pc_ml_maxCoarseSize"``)."""

    def __init__(self, prefix: str, defaults: dict[str, str] | tuple = ()):
        self.prefix = prefix
        opts = PETSc.Options()
        self.defaults = {key: str(value) for key, value in dict(defaults).items()
                         if not opts.hasName(prefix + key)}

    @contextmanager
    def inserted(self):
        """The defaults in the database for the duration of the block (nesting-safe: a key that
        is already there, e.g. from an enclosing block, is left alone)."""
        opts = PETSc.Options()
        added = [key for key in self.defaults if not opts.hasName(self.prefix + key)]
        for key in added:
            opts.setValue(self.prefix + key, self.defaults[key])
        try:
            yield
        finally:
            for key in added:
                opts.delValue(self.prefix + key)
