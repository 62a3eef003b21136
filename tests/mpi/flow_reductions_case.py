"""The project's own reductions in a pressure solve (run under mpirun by test_parallel.py).

The reference physics on a small lattice, stepped until the front has left the inlet block, then
every mpi4py collective the pressure solve makes is counted for each of the next steps.  Once no
interface throat touches an inlet pore, a solve's comparison of sets is its one reduction
(docs/performance-notes.md, "One reduction per pressure solve"): P_in and the super-node's external
throats need none of their own.  Prints one JSON line (rank 0): per measured step the collectives
of its pressure solve, its pressure solves, whether a cycle ended it, and P_in.
"""
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "scripts"))

from hmpnm_petsc.core.config import Config  # noqa: E402
from hmpnm_petsc.grid.lattice import Lattice  # noqa: E402
from hmpnm_petsc.jobs.controller import Controller  # noqa: E402
from hmpnm_petsc.solvers.simulation import Simulation  # noqa: E402
from scaling import CountingComm  # noqa: E402  (the counter scripts/scaling.py reports with)


n, warm, steps = (int(a) for a in sys.argv[1:4])
cfg = Config.load(os.path.join(ROOT, "runs", "reference.toml"), [f"lattice.n={n}", "output.progress_seconds=0"])
lat = Lattice(cfg)
sim = Simulation(cfg, lat)
controller = Controller(sim)
controller.run(steps=warm)
counting = CountingComm(lat.mpi)
lat.mpi = counting
solve = sim.flow.solve
rows = []


def counted_solve(*args, **kw):
    before = sum(counting.counts.values())
    result = solve(*args, **kw)
    rows.append({"collectives": sum(counting.counts.values()) - before, "solves": result.active_set_iterations,
                 "cycled": bool(result.cycled), "p_in": result.p_in})
    return result


sim.flow.solve = counted_solve
controller.run(steps=steps)
if lat.comm.getRank() == 0:
    print(json.dumps({"rows": rows, "percolated": bool(sim.state.percolated)}))
