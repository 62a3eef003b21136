"""Two simulations on two lattices in one process (a sweep's situation), run by tests/test_cli.py.

``options_case.py [PETSc options]``: after each simulation's first steps, report which flow_/mech_
keys are in PETSc's global options database, the size of the pressure preconditioner's coarsest
level, the smoother of its first level and the mechanics sub-solver's PC type.  One JSON line.
"""
import json
import os
import re
import sys

import petsc4py

petsc4py.init(sys.argv[1:] + ["-no_signal_handler"])
from petsc4py import PETSc  # noqa: E402

from hmpnm_petsc.core.config import Config  # noqa: E402
from hmpnm_petsc.grid.lattice import Lattice  # noqa: E402
from hmpnm_petsc.solvers.simulation import Simulation  # noqa: E402


def solver_keys():
    return sorted(k for k in PETSc.Options().getAll() if k.startswith(("flow_", "mech_")))


out = {"before": solver_keys(), "cases": []}
for n in (48, 96):
    cfg = Config.load(None, [f"lattice.n={n}", "output.progress_seconds=0", "solver.flow_pc=ml"])
    sim = Simulation(cfg, Lattice(cfg))
    for _ in range(3):
        sim.step()
    pc = sim.flow.ksp.getPC()
    # petsc4py 3.18 cannot reach block Jacobi's sub-solvers: read the PC type from the solver's view.
    path = f"/tmp/hmpnm_options_case_{PETSc.COMM_WORLD.tompi4py().bcast(os.getpid())}.txt"
    viewer = PETSc.Viewer().createASCII(path, comm=PETSc.COMM_WORLD)
    sim.mechanics.snes.getKSP().view(viewer)
    viewer.destroy()
    with open(path) as fh:
        sub_pc = re.search(r"PC Object: \(mech_sub_\).*?\n\s*type: (\w+)", fh.read()).group(1)
    PETSc.COMM_WORLD.tompi4py().Barrier()
    if PETSc.COMM_WORLD.getRank() == 0:
        os.remove(path)
    out["cases"].append({"n": n, "keys": solver_keys(),
                         "coarse": pc.getMGCoarseSolve().getOperators()[0].getSize()[0],
                         "levels": pc.getMGLevels(),
                         "smoother": pc.getMGSmoother(pc.getMGLevels() - 1).getType(),
                         "mech_sub_pc": sub_pc})
print("RESULT " + json.dumps(out), flush=True)
