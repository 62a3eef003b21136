"""The mechanics chain solver against the whole-chain additive Schwarz (run under mpirun by
test_solvers.py).

One mechanics solve under a rough pressure field with each preconditioner (solver.mech_pc); prints
one JSON line (rank 0): the largest difference of the gathered displacements, their scale, and the
Newton and CG iteration counts of each.
"""
import json
import sys

import numpy as np

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.solvers.mechanics import MechanicsSolver

n, dim = int(sys.argv[1]), int(sys.argv[2])
result = {}
for pc in ("chains", "asm"):
    cfg = Config.load(None, [f"lattice.n={n}", f"lattice.dim={dim}", f"solver.mech_pc={pc}"])
    lat = Lattice(cfg)
    mech = MechanicsSolver(lat, cfg)
    rough = np.random.default_rng(1).uniform(0.0, 2000.0, (n,) * dim)     # pressure [Pa]
    p = lat.da_pore.createGlobalVec()
    lat.pores(p)[...] = rough[tuple(slice(s, e) for s, e in lat.pore_ranges)]
    u = lat.da_node.createGlobalVec()
    mech.solve(1, p, u)
    full = np.zeros((n + 1,) * dim + (dim,))
    for ranges, block in lat.mpi.allgather((lat.node_ranges, lat.nodes(u).copy())):
        full[tuple(slice(s, e) for s, e in ranges)] = block
    result[pc] = (full, mech.iterations, mech.ksp_iterations)
    mech.destroy()
if lat.mpi.rank == 0:
    (a, newton, ksp), (b, newton_asm, ksp_asm) = result["chains"], result["asm"]
    print(json.dumps({"diff": float(np.abs(a - b).max()), "scale": float(np.abs(b).max()),
                      "newton": newton, "ksp": ksp, "newton_asm": newton_asm, "ksp_asm": ksp_asm,
                      "procs": list(lat.procs)}))
