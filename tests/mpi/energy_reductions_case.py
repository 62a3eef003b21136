"""The mechanics' reductions of the energy W, with and without the pre-check's trial reused by the
line search (run under mpirun by test_parallel.py).

One configuration (sigma0 = 100 Pa: contacts open, so that the pre-check also scales directions)
is stepped twice from the start: as it runs, and with ``HertzNetwork.line_search`` unset, which
makes the line search reduce its first trial again.  Every mpi4py collective of the mechanics
solves is counted.  Prints one JSON line (rank 0): per run the collectives, Newton iterations,
directions the pre-check kept and open contacts, and whether the two runs' displacements, pressures and radii are the same
bit for bit.
"""
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "scripts"))

from hmpnm_petsc.core.config import Config  # noqa: E402
from hmpnm_petsc.grid.lattice import Lattice  # noqa: E402
from hmpnm_petsc.jobs.controller import Controller  # noqa: E402
from hmpnm_petsc.solvers.simulation import Simulation  # noqa: E402
from scaling import CountingComm  # noqa: E402  (the counter scripts/scaling.py reports with)

n, steps = (int(a) for a in sys.argv[1:3])
cfg = Config.load(os.path.join(ROOT, "runs", "reference.toml"),
                  [f"lattice.n={n}", "mechanics.confining_stress=100", "output.progress_seconds=0"])
out, fields = {}, {}
for reuse in (True, False):
    lat = Lattice(cfg)
    sim = Simulation(cfg, lat)
    if not reuse:
        sim.mechanics.network.line_search = None
    counting = CountingComm(lat.mpi)
    mech, solve = sim.mechanics, sim.mechanics.solve
    totals = {"collectives": 0, "newton": 0, "max_open": 0, "kept": 0}
    expect = mech.network.expect_trial

    def counted_expect(*args):
        totals["kept"] += 1                    # the pre-check kept a Newton direction
        expect(*args)

    mech.network.expect_trial = counted_expect

    def counted(*args, **kw):
        lat.mpi = counting                     # only the mechanics' own collectives are counted
        before = sum(counting.counts.values())
        try:
            solve(*args, **kw)
        finally:
            lat.mpi = counting._comm
        totals["collectives"] += sum(counting.counts.values()) - before
        totals["newton"] += mech.iterations

    mech.solve = counted
    controller = Controller(sim)
    for _ in range(steps):
        controller.run(steps=1)
        totals["max_open"] = max(totals["max_open"], mech.n_open())
    out["reuse" if reuse else "reduce"] = totals
    fields[reuse] = [v.getArray().copy() for v in (sim.state.u, sim.state.p, sim.state.r)]
same = all(np.array_equal(a, b) for a, b in zip(fields[True], fields[False]))
same = bool(lat.mpi.allreduce(int(same), op=__import__("mpi4py").MPI.MIN))
if lat.comm.getRank() == 0:
    print(json.dumps({**out, "same": same}))
