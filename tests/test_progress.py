"""The controller's progress line: an ETA only when the front has moved enough to extrapolate."""
import re

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.jobs.controller import Controller
from hmpnm_petsc.solvers.simulation import Simulation


def test_eta_only_from_a_front_that_moved():
    """Lines at step 1 and then every 40 steps to percolation (forced, so the test does not depend on
    the clock): no ETA before the front has moved by a pore spacing, none at the end, and never an
    absurd one (it read 7.8e14 s at step 3 of a run before)."""
    cfg = Config.load(None, ["lattice.n=24", "output.progress_seconds=1e6", "mechanics.enabled=false"])
    lat = Lattice(cfg)
    lines = []
    sim = Simulation(cfg, lat)
    try:
        controller = Controller(sim, say=lines.append)
        controller.run(steps=1)
        controller.progress(force=True)
        while not controller.run(steps=40):
            controller.progress(force=True)
    finally:
        sim.destroy()
        lat.destroy()
    etas = [re.search(r"ETA (.*?)(  percolated)?$", line).group(1).strip() for line in lines]
    assert etas[0] == "-"                            # step 1: the front has not moved a pore yet
    assert lines[-1].endswith("percolated") and etas[-1] == "-"
    numbers = [float(e.split()[0]) for e in etas if e != "-"]
    assert len(numbers) >= 3 and all(0 <= x < 1e3 for x in numbers), etas
