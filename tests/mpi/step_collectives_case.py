"""The collectives of a batched step outside its solvers (run under mpirun by test_parallel.py).

The coupled reference physics with the batched step on a small lattice, stepped for a while, then
counted over the next steps:
- the calls of the step's own gather of fill times (simulation.gather_fill_times): the pressure
  solve's last comparison gathers the filling pores instead, so only a step whose search ended by
  a cycle's union (no comparison after its last solve) gathers them on its own;
- the calls of find_trapped: with mechanics the trapped set is labelled from shares gathered with
  the series row's reduction (invasion.TrappingShare);
- PETSc's reductions in the invasion, trapping and pressure-assembly phases: every Vec the project
  writes is told that its entries are written by their own rank (Lattice.global_vec), so that its
  assembly needs no reduction, and no Vec is made per step.
Prints one JSON line (rank 0).
"""
import json
import os
import sys

from petsc4py import PETSc

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

from hmpnm_petsc.core.config import Config  # noqa: E402
from hmpnm_petsc.grid.lattice import Lattice  # noqa: E402
from hmpnm_petsc.jobs.controller import Controller  # noqa: E402
from hmpnm_petsc.solvers import simulation  # noqa: E402

PHASES = ("hmpnm.invasion", "hmpnm.trapping", "hmpnm.flow.assembly")

n, warm, steps = (int(a) for a in sys.argv[1:4])
cfg = Config.load(os.path.join(ROOT, "runs", "reference.toml"),
                  [f"lattice.n={n}", "run.step_rule=batched", "output.progress_seconds=0"])
PETSc.Log.begin()
lat = Lattice(cfg)
sim = simulation.Simulation(cfg, lat)
controller = Controller(sim)
controller.run(steps=warm)
calls = {"gather_fill_times": 0, "find_trapped": 0}


def counted(name):
    real = getattr(simulation, name)

    def call(*args, **kw):
        calls[name] += 1
        return real(*args, **kw)
    return call


for name in calls:
    setattr(simulation, name, counted(name))
events = {name: PETSc.Log.Event(name) for name in PHASES}
before = {name: ev.getPerfInfo()["numReductions"] for name, ev in events.items()}
cycled = filled = 0
for _ in range(steps):
    full_before = int(lat.isum((lat.pores(sim.state.s) >= 1.0).sum()))
    controller.run(steps=1)
    cycled += bool(sim.last_flow.cycled)
    filled += int(lat.isum((lat.pores(sim.state.s) >= 1.0).sum())) - full_before > 1
reductions = {name: ev.getPerfInfo()["numReductions"] - before[name] for name, ev in events.items()}
if lat.comm.getRank() == 0:
    print(json.dumps({"calls": calls, "cycled": cycled, "multi_pore_steps": filled, "reductions": reductions,
                      "percolated": bool(sim.state.percolated)}))
