"""A stiffness that is not positive definite on one rank only (run under mpirun by test_solvers.py).

Rank 0 gets a negative diagonal entry.  Two ways in:

1. The chain solver alone: every rank sets it up (none may stop alone: the others would wait in the
   chain transposes), applies it to a vector of ones and asks why (``check``).
2. A whole mechanics solve whose Jacobian has that entry (the network's Jacobian wrapped): the SNES
   fails on every rank alike, and the solver reports the chain solver's failure.

Rank 0 prints one JSON line: per rank, for each way, whether it raised the SolverError, its step and
message, and (way 1) whether the global dot product of the result is NaN, which is what stops CG on
every rank.  A hang is caught by the test's timeout.
"""
import json
import sys

import numpy as np

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.core.errors import SolverError
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.solvers.mechanics import MechanicsSolver
from hmpnm_petsc.solvers.simulation import State

n = int(sys.argv[1])
cfg = Config.load(None, [f"lattice.n={n}"])
lat = Lattice(cfg)
mech = MechanicsSolver(lat, cfg)
chains = mech.chain_solver
corner = (0,) * (lat.dim + 1)


def caught(call):
    try:
        call()
        return {"raised": False}
    except SolverError as exc:
        return {"raised": True, "message": str(exc), "step": exc.step}


# 1. The chain solver alone.
shape = lat.node_shape + (lat.dim,)
diag = np.full(shape, 2.0)                  # a diagonally dominant chain stiffness [N/m] ...
off = np.full(shape, -0.5)
if lat.comm.getRank() == 0:
    diag[corner] = -1.0                     # ... except at one node of rank 0
chains.set_rows(diag, off, off)
chains.step = 7
chains.setUp(None)
b = lat.da_node.createGlobalVec()
b.set(1.0)
x = b.duplicate()
chains.apply(None, b, x)
alone = dict(caught(chains.check), nan=bool(np.isnan(x.dot(b))))

# 2. A whole solve.  The corner node of rank 0 is a fixed one: its diagonal is the Jacobian's k0.
form = mech.network.formJacobian


def broken(snes, X, J, P):
    form(snes, X, J, P)
    if lat.comm.getRank() == 0:
        mech.network.slots[1][corner] = -mech.k0


mech.network.formJacobian = broken
st = State.initial(lat)
p = lat.pore_vec(np.where(np.hypot(*[lat.owned(c) - n / 2 + 0.5 for c in lat.coords]) < n / 4, 100.0, 0.0))
solve = caught(lambda: mech.solve(3, p, st.u))

every = lat.mpi.gather(dict(rank=lat.comm.getRank(), alone=alone, solve=solve), root=0)
if lat.comm.getRank() == 0:
    print(json.dumps(every), flush=True)
mech.destroy()
