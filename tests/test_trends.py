"""The paper's trends (docs/model.md section 11) on a CI-sized lattice: N = 24, seeds 1-3, run files of runs/.

Each case is run in-process (serially) from its run file with only the lattice size and seed changed.
"""
import os

import numpy as np
import pytest

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.jobs.controller import Controller
from hmpnm_petsc.solvers.simulation import Simulation

from conftest import ROOT

N, SEEDS = 24, (1, 2, 3)
CASES = ["reference", "stiff", "low_ift", "single_phase", "viscosity_0.01mPas", "viscosity_0.1mPas",
         "viscosity_1mPas", "viscosity_10mPas"]


def _run(case, seed):
    cfg = Config.load(os.path.join(ROOT, "runs", f"{case}.toml"),
                      [f"lattice.n={N}", f"lattice.seed={seed}", "output.progress_seconds=0"])
    lat = Lattice(cfg)
    sim = Simulation(cfg, lat)
    controller = Controller(sim)
    controller.run()
    assert sim.state.percolated
    series = {k: np.asarray(v) for k, v in controller.series.items()}
    u = sim.state.u.getArray().reshape(lat.nny, lat.nnx, 2).copy()
    return series, u


@pytest.fixture(scope="module")
def results():
    return {(case, seed): _run(case, seed) for case in CASES for seed in SEEDS}


def late_mean_p_in(s):
    """Mean P_in over the second half of the injection time."""
    return s["p_in"][s["time"] > 0.5 * s["time"][-1]].mean()


def ring_nonuniformity(u):
    """Largest over mean displacement magnitude on the ring of nodes 2 to 4 grain spacings from the
    lattice centre: 1 for a perfectly radial (axisymmetric) response, larger for fingered loading."""
    J, I = np.mgrid[0:N + 1, 0:N + 1]
    r = np.hypot(I - N / 2, J - N / 2)
    m = np.hypot(u[..., 0], u[..., 1])[(r >= 2) & (r <= 4)]
    return m.max() / m.mean()


@pytest.mark.parametrize("seed", SEEDS)
def test_soft_vs_stiff(results, seed):
    """Trend 1: the same P_in at first (the issue asks within 2 %; the mechanics acts after the first
    solve, so it is exact: tested to 1e-6 in test_coupled.py),
    lower in the soft medium later (pore-opening effect), larger deformation."""
    soft, _ = results[("reference", seed)]
    stiff, _ = results[("stiff", seed)]
    assert soft["p_in"][0] == pytest.approx(stiff["p_in"][0], rel=0.02)
    assert late_mean_p_in(soft) < 0.99 * late_mean_p_in(stiff)
    assert soft["max_displacement"][-1] > 5 * stiff["max_displacement"][-1]


@pytest.mark.parametrize("seed", SEEDS)
def test_low_ift_lower_from_the_first_step(results, seed):
    """Trend 2: sigma 45 -> 10 mN/m lowers P_in from the very start (about half)."""
    ref, _ = results[("reference", seed)]
    low, _ = results[("low_ift", seed)]
    assert 0.35 < low["p_in"][0] / ref["p_in"][0] < 0.6
    assert late_mean_p_in(low) < 0.85 * late_mean_p_in(ref)


def test_saturation_at_percolation_increases_with_mu_in(results):
    """Trend 3: from viscous fingering (M = 0.01) to stable displacement (M = 10)."""
    sweep = ["viscosity_0.01mPas", "viscosity_0.1mPas", "viscosity_1mPas", "viscosity_10mPas"]
    mean_sat = [np.mean([results[(c, s)][0]["saturation"][-1] for s in SEEDS]) for c in sweep]
    assert all(b > a for a, b in zip(mean_sat, mean_sat[1:])), mean_sat
    assert mean_sat[-1] > 2 * mean_sat[0], mean_sat
    mean_p = [np.mean([late_mean_p_in(results[(c, s)][0]) for s in SEEDS]) for c in sweep]
    assert mean_p[-1] > mean_p[0], mean_p


def test_single_phase_deforms_less_and_more_uniformly(results):
    """Single-phase injection (same fluid, no interface) against the two-phase reference: smaller
    largest displacement, and a more radially uniform one near the inlet (ring_nonuniformity)."""
    two = [results[("reference", s)] for s in SEEDS]
    one = [results[("single_phase", s)] for s in SEEDS]
    assert np.mean([s["max_displacement"][-1] for s, _ in one]) < \
        0.9 * np.mean([s["max_displacement"][-1] for s, _ in two])
    assert np.mean([ring_nonuniformity(u) for _, u in one]) < np.mean([ring_nonuniformity(u) for _, u in two])
