"""hmpnm_petsc: hydro-mechanical pore network model of two-phase flow in deformable porous media,
on PETSc and MPI (docs/model.md; the code's layout: docs/architecture.md).

Subpackages, in layers; a module imports only from its own layer and the layers before it:

1. ``core``     configuration and errors (pure Python);
2. ``grid``     the lattice: disorder draw (numpy only), DMDAs and index maps, reductions over ranks;
3. ``physics``  pore-scale laws, invasion and trapping, the contact law, pattern measures;
4. ``solvers``  the pressure system, its KSP and active set, the Hertz network and its SNES, the
                coupled step (``Simulation``);
5. ``io``       run.h5, XDMF, checkpoints, reading a run file, figures;
6. ``jobs``     the controller of a run, batch jobs (signals, wall time, run directory, lock), sweeps;
7. ``cli``      the ``hmpnm`` command; ``api`` the Python API (``run``, ``open_run``, ``open_sweep``).

tests/test_architecture.py checks the rule.  Import ``hmpnm_petsc.cli`` (or call ``petsc4py.init``
first) before the modules that use PETSc, so that PETSc options from the command line take effect;
``core``, ``grid.disorder``, ``physics.pore_scale``, ``physics.contact``, ``physics.patterns``,
``io.runfile`` and ``io.plots`` never import PETSc or MPI.
"""

__version__ = "0.1.0"

__all__ = ["run", "open_run", "open_sweep"]


def __getattr__(name):
    """The Python API (docs/api.md), imported on first use: ``import hmpnm_petsc`` stays free of
    PETSc and MPI, and ``open_run``/``open_sweep`` never need them."""
    if name in __all__:
        from . import api
        return getattr(api, name)
    raise AttributeError(f"module 'hmpnm_petsc' has no attribute {name!r}")
