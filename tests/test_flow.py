"""Flow core: radial Darcy solution, symmetry, volume balance, active set, viscous trend."""
import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.physics.pore_scale import conductance, entry_pressure, effective_viscosity
from hmpnm_petsc.grid.disorder import inlet_indices
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.solvers.simulation import Simulation

from conftest import small_case

HOMOGENEOUS = ["lattice.disorder=0.0", "fluids.ift=0.0", "fluids.mu_in=1e-3", "fluids.mu_def=1e-3"]


def radial_reference(n, a, mu, q, dim=2):
    """P_in and pressure field of single-phase flow on the N^dim lattice, by a plain scipy solve of
    its graph Laplacian (inlet block at 1, outlet ring or shell at 0, then scaled to rate q)."""
    g = math.pi * (a / 2) ** 4 / (16 * a * mu)
    size = n ** dim
    idx = np.arange(size).reshape((n,) * dim)          # [(k,) j, i] -> natural number
    rows, cols = [], []
    for ax in range(dim):
        lo = tuple(slice(0, -1) if b == ax else slice(None) for b in range(dim))
        hi = tuple(slice(1, None) if b == ax else slice(None) for b in range(dim))
        rows.append(idx[lo].ravel())
        cols.append(idx[hi].ravel())
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    A = sp.coo_matrix((np.full(rows.size, g), (rows, cols)), shape=(size, size))
    A = A + A.T
    L = (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()
    coords = np.unravel_index(np.arange(size), (n,) * dim)
    c = inlet_indices(n)[0]
    inlet = np.logical_and.reduce([np.isin(x, c) for x in coords])
    outlet = np.logical_or.reduce([(x == 0) | (x == n - 1) for x in coords])
    free = ~inlet & ~outlet
    p = np.zeros(size)
    p[inlet] = 1.0
    p[free] = spla.spsolve(L[free][:, free].tocsc(), -L[free][:, inlet] @ p[inlet])
    q1 = (L @ p)[inlet].sum()                          # outflow of the inlet block at unit pressure
    return q / q1, (q / q1) * p.reshape((n,) * dim)


def test_pore_scale_models():
    a, mu = 1e-3, 1e-3
    assert conductance(a / 2, mu, a) == pytest.approx(math.pi * (a / 2) ** 4 / (16 * a * mu), rel=1e-15)
    assert entry_pressure(np.array([5e-4]), 0.045)[0] == pytest.approx(180.0)
    assert np.isinf(entry_pressure(np.array([0.0]), 0.045)[0])
    assert effective_viscosity(1.0, 0.0, 1e-2, 1e-3) == pytest.approx(5.5e-3)


@pytest.mark.parametrize("n,dim", [(12, 2), (15, 2), (8, 3), (9, 3)])
def test_first_step_is_radial_darcy(n, dim):
    """The first step's P_in and pressures against a scipy solve of the conductance graph, on the
    square and on the cubic lattice (docs/model.md 13: 8 inlet pores, outlet shell)."""
    cfg = Config.load(None, [f"lattice.n={n}", f"lattice.dim={dim}", *HOMOGENEOUS])
    lat = Lattice(cfg)
    sim = Simulation(cfg, lat)
    sim.step()
    p_ref_in, p_ref = radial_reference(n, cfg.a, 1e-3, cfg.injection.rate, dim)
    assert sim.state.p_in == pytest.approx(p_ref_in, rel=1e-6)
    p = lat.pores(sim.state.p)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-6 * p_ref_in)
    assert lat.n_inlet == 2 ** dim
    if n % 2 == 0 and dim == 2:     # the inlet block is centred: the field is symmetric under 90 degree rotation
        np.testing.assert_allclose(p, np.rot90(p), rtol=0, atol=1e-9 * p_ref_in)
        np.testing.assert_allclose(p, p.T, rtol=0, atol=1e-9 * p_ref_in)


@pytest.mark.parametrize("np_", [2, 3])
def test_radial_darcy_under_mpi(tmp_path, np_):
    n = 16
    series, fields, attrs = small_case(tmp_path, "rad", [f"lattice.n={n}", "run.max_steps=1",
                                                         "output.every=1", *HOMOGENEOUS], np_=np_)
    p_ref_in, p_ref = radial_reference(n, 1e-3, 1e-3, 1e-6)
    assert attrs["n_ranks"] == np_
    assert series["p_in"][0] == pytest.approx(p_ref_in, rel=1e-6)
    p = fields["step_1"]["pressure"]
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-6 * p_ref_in)
    np.testing.assert_allclose(p, np.rot90(p), rtol=0, atol=1e-9 * p_ref_in)


def test_volume_balance_every_step(tmp_path):
    series, fields, attrs = small_case(tmp_path, "vb", ["lattice.n=20"])     # coupled (default)
    cfg = Config.from_toml(attrs["config"])
    V, q = cfg.pore_volume, cfg.injection.rate
    expected = 4 * V + q * series["time"]
    np.testing.assert_allclose(series["invaded_volume"], expected, rtol=1e-9, atol=0)
    assert fields["final"]["saturation"].sum() * V == pytest.approx(series["invaded_volume"][-1], rel=1e-12)
    np.testing.assert_allclose(series["flux_rescale"], 1.0, atol=1e-9)   # the solve conserves mass
    # one pore fills per event step, so n_full climbs by one each step
    np.testing.assert_array_equal(np.diff(series["n_full"]), 1)
    assert attrs["percolated"] and series["step"][-1] == len(series["step"])
    sat = fields["final"]["saturation"]
    ring = np.concatenate([sat[0], sat[-1], sat[:, 0], sat[:, -1]])
    assert (ring == 1.0).sum() == 1                   # stopped at the first full outlet pore
    assert ((sat >= 0) & (sat <= 1)).all()


def test_volume_balance_past_breakthrough(tmp_path):
    """After percolation, invading fluid leaves through the full outlet pore: the balance becomes
    invaded = 4 V + q t - produced, and the inflow rescaling stays at 1."""
    series, _, attrs = small_case(tmp_path, "pb", ["lattice.n=12", "run.stop_at_percolation=false",
                                                   "run.max_steps=90", "mechanics.enabled=false"])
    cfg = Config.from_toml(attrs["config"])
    V, q = cfg.pore_volume, cfg.injection.rate
    after = series["produced_volume"] > 0
    assert after.sum() > 5 and attrs["percolated"] and len(series["step"]) == 90
    np.testing.assert_allclose(series["invaded_volume"], 4 * V + q * series["time"] - series["produced_volume"],
                               rtol=1e-9, atol=0)
    np.testing.assert_allclose(series["flux_rescale"], 1.0, atol=1e-8)


def test_viscous_fingering_vs_stable_displacement(tmp_path):
    """docs/model.md section 11 trend 3: M = 0.01 fingers (low saturation at percolation), M = 10 does not."""
    sat = {}
    for mu in (1e-5, 1e-2):
        sat[mu] = np.mean([small_case(tmp_path, f"m{mu}_{seed}", ["lattice.n=24", f"lattice.seed={seed}",
                                                                  f"fluids.mu_in={mu}",
                                                                  "mechanics.enabled=false"])[0]["saturation"][-1]
                           for seed in (1, 2, 3)])
    assert sat[1e-5] < 0.6 * sat[1e-2], sat


@pytest.mark.parametrize("case", [["lattice.n=24"], ["lattice.n=10", "lattice.dim=3"]], ids=["2d", "3d"])
def test_trapping_shortcut_equals_global_labelling(case):
    """The local test that skips the global labelling after a single fill gives the same run as
    labelling after every fill (reference physics, N = 24 in 2D and 10 in 3D, to percolation)."""
    from hmpnm_petsc.solvers import simulation
    from hmpnm_petsc.core.config import Config
    from hmpnm_petsc.jobs.controller import Controller
    from hmpnm_petsc.grid.lattice import Lattice
    cfg = Config.load(None, case + ["lattice.seed=3", "output.progress_seconds=0"])
    runs, skipped = [], []
    for shortcut in (True, False):
        sim = simulation.Simulation(cfg, Lattice(cfg))
        original = simulation.keeps_trapped_set
        if not shortcut:
            simulation.keeps_trapped_set = lambda change: False
        else:
            def counting(change):
                out = original(change)
                skipped.append(out)
                return out
            simulation.keeps_trapped_set = counting
        controller = Controller(sim)
        try:
            controller.run()
        finally:
            simulation.keeps_trapped_set = original
        runs.append({k: np.asarray(v) for k, v in controller.series.items()})
    for key in ("n_trapped", "n_full", "p_in", "time", "saturation"):
        np.testing.assert_array_equal(runs[0][key], runs[1][key], err_msg=key)
    assert runs[0]["n_trapped"][-1] > 0 and sum(skipped) > 0.8 * len(skipped)   # trapping happens, most fills skip


@pytest.mark.parametrize("wet,expected", [
    ("11111111", True),      # all around defending: nothing is cut
    ("10001000", False),     # N and S only: j was their only link
    ("11100000", True),      # N, NE, E in one run
    ("10100000", False),     # N and E without NE between them
    ("10101010", False),     # the four edges, no corners: four runs
    ("01000000", True),      # a lone corner is no neighbour of j
    ("00000000", True),      # no defending neighbour
])
def test_trapping_ring_rule(wet, expected):
    """The ring test on one filled pore of a 7 x 7 lattice (1 rank): edge neighbours joined only
    through j make the shortcut refuse."""
    from hmpnm_petsc.core.config import Config
    from hmpnm_petsc.physics.invasion import keeps_trapped_set, trapping_change
    from hmpnm_petsc.grid.lattice import Lattice
    ring = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))   # N, NE, E, ... NW
    lat = Lattice(Config.load(None, ["lattice.n=7"]))
    before = np.zeros(lat.inside.shape, dtype=bool)
    j = i = 3 + 1                                             # padded position of pore (3, 3)
    for (dj, di), w in zip(ring, wet):
        before[j + dj, i + di] = w == "0"
    full = lat.owned(before).copy()
    full[j - 1, i - 1] = True
    assert keeps_trapped_set(trapping_change(lat, before, full)) is expected


@pytest.mark.parametrize("wet_faces,expected", [
    ("all", True),                 # everything around j defending: nothing is cut
    ("xz", False),                 # the -x and +z face cells, no cell joining them but j
    ("xz+edge", True),             # ... joined through the edge cell between them
    ("x-x+", False),               # opposite faces: only j joined them
    ("none", True),
])
def test_trapping_shortcut_rule_3d(wet_faces, expected):
    """The 3^3 block test on one filled pore of a 7^3 lattice (1 rank)."""
    from hmpnm_petsc.core.config import Config
    from hmpnm_petsc.physics.invasion import keeps_trapped_set, trapping_change
    from hmpnm_petsc.grid.lattice import Lattice
    lat = Lattice(Config.load(None, ["lattice.n=7", "lattice.dim=3"]))
    before = np.ones(lat.inside.shape, dtype=bool)           # full unless made defending
    c = 3 + 1                                                # padded position of pore (3, 3, 3)
    wet = {"all": [(dk, dj, di) for dk in (-1, 0, 1) for dj in (-1, 0, 1) for di in (-1, 0, 1)],
           "xz": [(0, 0, -1), (1, 0, 0)], "xz+edge": [(0, 0, -1), (1, 0, 0), (1, 0, -1)],
           "x-x+": [(0, 0, -1), (0, 0, 1)], "none": []}[wet_faces]
    for dk, dj, di in wet:
        before[c + dk, c + dj, c + di] = False
    before[c, c, c] = False                                  # j itself was defending before the step
    full = lat.owned(before).copy()
    full[c - 1, c - 1, c - 1] = True
    assert keeps_trapped_set(trapping_change(lat, before, full)) is expected
