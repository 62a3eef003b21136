"""hmpnm_petsc: hydro-mechanical pore network model of two-phase flow in deformable porous media,
on PETSc and MPI.  Import ``hmpnm_petsc.cli`` (or call ``petsc4py.init`` first) before the modules
that use PETSc, so that PETSc options from the command line take effect."""

__version__ = "0.1.0"
