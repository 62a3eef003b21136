"""A stiffness that is not positive definite on one rank only (run under mpirun by test_solvers.py).

Rank 0 gets a negative diagonal entry; every rank then sets the chain solver up.  Rank 0 prints one
JSON line: per rank, whether it raised the SolverError, its step and message.  A rank that raised
alone would leave the others waiting in the chain transposes: the test's timeout catches that hang.
"""
import json
import sys

import numpy as np

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.core.errors import SolverError
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.solvers.mechanics import MechanicsSolver

n = int(sys.argv[1])
cfg = Config.load(None, [f"lattice.n={n}"])
lat = Lattice(cfg)
mech = MechanicsSolver(lat, cfg)
chains = mech.chain_solver
shape = lat.node_shape + (lat.dim,)
diag = np.full(shape, 2.0)                  # a diagonally dominant chain stiffness [N/m] ...
off = np.full(shape, -0.5)
if lat.comm.getRank() == 0:
    diag[(0,) * (lat.dim + 1)] = -1.0     # ... except at one node of rank 0
chains.set_rows(diag, off, off)
chains.step = 7
try:
    chains.setUp(None)
    out = {"raised": False}
except SolverError as exc:
    out = {"raised": True, "message": str(exc), "step": exc.step}
every = lat.mpi.gather(dict(rank=lat.comm.getRank(), **out), root=0)
if lat.comm.getRank() == 0:
    print(json.dumps(every), flush=True)
mech.destroy()
