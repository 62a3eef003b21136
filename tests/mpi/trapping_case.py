"""Hand-built state with an enclosed defending cluster (run under mpirun by test_trapping.py).

N = 12; the inlet block (5..6, 5..6) plus a full ring around the pores (2..3, 5..6) leaves that 2 x 2
pocket of defending fluid enclosed by invading fluid: it must be detected as trapped, and the
pressure solve must stay well posed with it frozen.  Prints one JSON line (rank 0).
"""
import json
import sys

import numpy as np
from petsc4py import PETSc

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.physics.invasion import find_trapped
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.solvers.simulation import Simulation

n = 12
cfg = Config.load(None, [f"lattice.n={n}", "lattice.seed=3"])
lat = Lattice(cfg)
full = np.zeros((n, n), dtype=bool)           # [j, i]
full[5:7, 5:7] = True                         # inlet
full[4:8, 1] = True                           # ring around the pocket i in 2..3, j in 5..6
full[4, 1:5] = True
full[7, 1:5] = True
full[4:8, 4] = True
pocket = np.zeros_like(full)
pocket[5:7, 2:4] = True
own = (slice(lat.ys, lat.ye), slice(lat.xs, lat.xe))
sim = Simulation(cfg, lat)
s = lat.pores(sim.state.s)
s[:] = full[own]
sim.state.s.assemble()
trapped = find_trapped(lat, s >= 1.0)
lat.pores(sim.state.trapped)[:] = trapped
sim.state.trapped.assemble()
frozen = 123.0
lat.pores(sim.state.p)[:] = np.where(trapped, frozen, 0.0)
sim.state.p.assemble()
sim.step()
n_trapped = lat.isum(trapped.sum())
wrong = lat.isum((trapped != pocket[own]).sum())
p = lat.pores(sim.state.p)
frozen_ok = lat.isum((p[trapped] != frozen).sum()) == 0
inflow_total = lat.sum(sim.last_flow.inflow.sum())
finite = lat.isum((~np.isfinite(p)).sum()) == 0
trapped_series = int(sim.measures()["n_trapped"])      # collective: on every rank
if PETSc.COMM_WORLD.getRank() == 0:
    print(json.dumps(dict(n_trapped=n_trapped, wrong=wrong, frozen_ok=bool(frozen_ok), finite=bool(finite),
                          p_in=sim.state.p_in, inflow_total=inflow_total, q=cfg.injection.rate,
                          flux_rescale=sim.last_flow.flux_rescale,
                          trapped_series=trapped_series)))
sys.stdout.flush()
