"""Direct writes into PETSc's value arrays (aij_values.py) against setValuesCSR (run under mpirun
by test_solvers.py).

Three pressure systems of one lattice: two filled directly (the owned-column block by a masked
copy, and by slice copies of its runs), one through setValuesCSR.  Each is solved
by kept CG solvers, with SOR and with Jacobi, whose matrix is refilled with new, diagonally changed
and off-diagonal values between solves: Jacobi copies the diagonal at its set-up, which PETSc
repeats only if the matrix's state says it changed, so a missed state change shows as other
iterates; a block left unwritten (the off-process columns) shows in the values and the iterates.
Prints one JSON line (rank 0): whether the direct path is in use, the largest difference of the local CSR values, and
the iteration counts and solution norms of both.
"""
import json
import sys

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from hmpnm_petsc.solvers import aij_values
from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.solvers.pressure_system import PressureSystem

n = int(sys.argv[1])
cfg = Config.load(None, [f"lattice.n={n}"])
lat = Lattice(cfg)
# Both copies of the owned-column block: the masked copy in many chunks cut anywhere in a row, and
# the slice copies of its runs (which a lattice this small would not choose by itself).
aij_values._CHUNK, aij_values._MIN_RUN = 97, 10**9
direct = PressureSystem(lat, cfg).pattern
aij_values._MIN_RUN = 1
runs = PressureSystem(lat, cfg).pattern
plain = PressureSystem(lat, cfg).pattern
plain._direct = None                                 # the setValuesCSR path
assert direct._direct._runs is None and runs._direct._runs is not None
rows = np.repeat(np.arange(len(direct.indptr) - 1), np.diff(direct.indptr)) + direct.mat.getOwnershipRange()[0]
on_diag = direct.indices == rows
rng = np.random.default_rng(7 + lat.comm.rank)
PCS = ("sor", "jacobi")
kept = {}
SYSTEMS = (("direct", direct), ("runs", runs), ("plain", plain))
for name, pat in SYSTEMS:
    for pc in PCS:
        ksp = PETSc.KSP().create(comm=lat.comm)
        ksp.setOperators(pat.mat)
        ksp.setType("cg")
        ksp.getPC().setType(pc)
        ksp.setTolerances(rtol=1e-10)
        b = pat.mat.createVecLeft()
        b.set(1.0)
        kept[name, pc] = (ksp, b, b.duplicate())
its = {name: [] for name, _ in SYSTEMS}
norms = {name: [] for name, _ in SYSTEMS}
diff = 0.0
for trial in range(3):
    # A symmetric matrix on the pattern: off-diagonal entries that change with the trial, a diagonal
    # that dominates them and changes per entry.
    values = np.where(on_diag, 0.0, -(1.0 + 0.5 * trial))      # every entry changes between fills
    values[on_diag] = 10.0 * (1.0 + rng.random(on_diag.sum()))
    for name, pat in SYSTEMS:
        pat.load(values)
        for pc in PCS:
            ksp, b, x = kept[name, pc]
            ksp.solve(b, x)
            its[name].append(ksp.getIterationNumber())
            norms[name].append(x.norm())
    ref = plain.mat.getValuesCSR()[2]
    diff = max(diff, *(float(np.abs(pat.mat.getValuesCSR()[2] - ref).max()) for pat in (direct, runs)))
diff = lat.mpi.allreduce(diff, op=MPI.MAX)
uses = lat.mpi.allreduce(int(direct._direct is not None and runs._direct is not None))
if lat.comm.rank == 0:
    print(json.dumps({"direct_ranks": uses, "diff": diff, "its": its, "norms": norms}))
