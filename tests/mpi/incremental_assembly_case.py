"""The pressure system assembled for the changed rows only against a whole assembly (run under
mpirun by test_solvers.py).

One throat classification of a lattice (square or cubic) with a disc (a cylinder) of full pores
around the inlet, and a sequence
of open sets of its interface throats, each a different selection by global throat number (so
that every rank's halo copies agree).  One PressureSystem assembles the sequence (the first
whole, the rest for the changed rows only); for each open set a fresh PressureSystem assembles it
whole.  Prints one JSON line (rank 0): per open set, whether the CSR values, the PETSc matrix and
the right-hand side equal the whole assembly's bit for bit, and how many rows changed.
"""
import json
import sys

import numpy as np
from mpi4py import MPI

from hmpnm_petsc.solvers import flow
from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.solvers.pressure_system import PressureSystem

n, dim = int(sys.argv[1]), int(sys.argv[2])
cfg = Config.load(None, [f"lattice.n={n}", f"lattice.dim={dim}"])
lat = Lattice(cfg)
x, y = (c - (n - 1) / 2.0 for c in lat.coords[:2])
trapped = np.zeros(x.shape, dtype=bool)
r = lat.padded(lat.da_throat, lat.throat_vec(*lat.initial_apertures()))
radii = tuple(r[..., d] for d in range(lat.dim))
dirichlet = lat.outlet | trapped
value0 = np.zeros(x.shape)
p_guess = 100.0 + 0.5 * x                                     # inlet rows take it
ids = [lat.throat_id[d][lat.lower(d)] for d in range(lat.dim)]
report = []
whole_calls = []
# A disc of full pores, and the initial state (the inlet pores only: the super-node's throats are
# the interface, so its long row changes with the open set).
for s in (np.where(np.hypot(x, y) < n / 4.0, 1.0, 0.3) * lat.inside, lat.inlet.astype(float)):
    th = flow.classify_throats(cfg, lat, s, trapped, radii)

    def open_set(m, k):
        return tuple((th.orient[d] != 0) & (ids[d] % m == k) for d in range(lat.dim))

    sets = [open_set(2, 0), open_set(3, 1), open_set(3, 1), open_set(5, 2), open_set(1, 0), open_set(2, 0)]
    kept = PressureSystem(lat, cfg)
    inner = kept._assemble_all
    kept._assemble_all = lambda *a, inner=inner: (whole_calls.append(1), inner(*a))
    for k, open_ in enumerate(sets):
        before = kept.pattern.values.copy()
        kept.assemble(th, open_, dirichlet, value0, p_guess)
        fresh = PressureSystem(lat, cfg)
        fresh.assemble(th, open_, dirichlet, value0, p_guess)
        same = np.array([np.array_equal(kept.pattern.values, fresh.pattern.values),
                         all(np.array_equal(a, b) for a, b in zip(kept.mat.getValuesCSR(), fresh.mat.getValuesCSR())),
                         np.array_equal(kept.b.getArray(), fresh.b.getArray())], dtype=np.int32)
        flags = np.empty_like(same)
        lat.mpi.Allreduce(same, flags, op=MPI.MIN)
        changed = lat.mpi.allreduce(int((kept.pattern.values != before).sum()))
        report.append({"values": bool(flags[0]), "matrix": bool(flags[1]), "rhs": bool(flags[2]),
                       "changed_entries": changed})
        fresh.destroy()
    kept.destroy()
if lat.comm.getRank() == 0:
    print(json.dumps({"sets": report, "whole_assemblies": len(whole_calls)}), flush=True)
