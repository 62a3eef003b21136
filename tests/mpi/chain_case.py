"""Whole-chain subdomains of the solver.mech_pc = "asm" preconditioner (run under mpirun by test_solvers.py).

Gathers every rank's subdomain (global indices of the node Vec) and, on a loaded lattice, the
Newton and CG iteration counts of one mechanics solve.  Prints one JSON line (rank 0).
"""
import json
import sys

import numpy as np

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.solvers.mechanics import MechanicsSolver, chain_subdomain

n = int(sys.argv[1])
cfg = Config.load(None, [f"lattice.n={n}", "solver.mech_pc=asm"])
lat = Lattice(cfg)
comm = lat.mpi
own = chain_subdomain(lat).getIndices()
every = comm.gather(own.tolist(), root=0)

# Natural (i, j, dof) of each PETSc index of the node Vec, to name the chain of every unknown.
ni, nj = lat.NI[1:-1, 1:-1], lat.NJ[1:-1, 1:-1]
petsc = lat.owned(lat.node_petsc_index)
pairs = comm.gather(np.stack([petsc.ravel(), ni.ravel(), nj.ravel()], axis=1).tolist(), root=0)

mech = MechanicsSolver(lat, cfg)
rng = np.random.default_rng(1)
p = lat.pore_vec(rng.uniform(0.0, 2000.0, (lat.ny, lat.nx)))   # a rough pressure field
u = lat.da_node.createGlobalVec()
mech.solve(1, p, u)

if comm.rank == 0:
    table = {int(k): (int(i), int(j)) for part in pairs for k, i, j in part}
    owner = {}
    for rank, part in enumerate(every):
        for g in part:
            owner.setdefault(g, []).append(rank)
    chains = {}
    for g, ranks in owner.items():
        i, j = table[g // 2]
        chains.setdefault(("x", j) if g % 2 == 0 else ("y", i), set()).update(ranks)
    print(json.dumps({"n_unknowns": 2 * (n + 1) ** 2, "covered": len(owner),
                      "max_owners": max(len(r) for r in owner.values()),
                      "max_ranks_per_chain": max(len(r) for r in chains.values()),
                      "sizes": [len(part) for part in every],
                      "newton": mech.iterations, "ksp": mech.ksp_iterations}))
