"""Mechanics: contact law, Jacobian, 1D chain, uniform pressure, coupling limits."""
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.physics.contact import aperture, hertz_force, hertz_stiffness, initial_contraction
from hmpnm_petsc.solvers.mechanics import MechanicsSolver


def make(n=10, sets=()):
    cfg = Config.load(None, [f"lattice.n={n}", "mechanics.enabled=true", *sets])
    lat = Lattice(cfg)
    return cfg, lat, MechanicsSolver(lat, cfg)


def test_contact_law_and_h0():
    E, a = 5e4, 1e-3
    h0 = initial_contraction(1e3, E, a, 2e-3, 2e-3)
    assert h0 == pytest.approx(1.9e-4, rel=0.02)                    # docs/model.md section 10: 0.19 mm
    assert initial_contraction(1e3, 5e6, a, 2e-3, 2e-3) == pytest.approx(9e-6, rel=0.03)
    assert hertz_force(h0, E, a) == pytest.approx(1e3 * 2e-3 * 2e-3, rel=1e-12)
    h = np.linspace(1e-6, 1e-4, 7)
    fd = (hertz_force(h + 1e-10, E, a) - hertz_force(h - 1e-10, E, a)) / 2e-10
    np.testing.assert_allclose(hertz_stiffness(h, E, a), fd, rtol=1e-6)
    assert hertz_force(-1e-5, E, a) == 0 and hertz_stiffness(-1e-5, E, a) == 0


def test_aperture_integrates_eq3():
    l, h0, r0 = 2e-3, 1.9e-4, 5e-4
    h = np.linspace(0.0, 4e-4, 9)
    eps = 1e-9
    dr_dh = (aperture(h + eps, r0, h0, l) - aperture(h - eps, r0, h0, l)) / (2 * eps)
    e = h / l
    np.testing.assert_allclose(dr_dh, -(1 - e) / (2 * np.sqrt(1 + (1 - e) ** 2)), rtol=1e-6)
    assert aperture(h0, r0, h0, l) == r0


def _eval(mech, lat, u):
    F = lat.da_node.createGlobalVec()
    mech.network.formFunction(None, u, F)
    return F.getArray().copy()


def test_jacobian_matches_finite_differences():
    cfg, lat, mech = make(8)
    rng = np.random.default_rng(0)
    p = lat.pore_vec(rng.uniform(0, 500, (lat.ny, lat.nx)))
    mech.network.set_pressure(p)
    u = lat.da_node.createGlobalVec()
    arr = u.getArray().reshape(lat.nny, lat.nnx, 2)
    arr[:] = rng.uniform(-0.2, 0.2, arr.shape) * mech.h0
    arr[lat.owned(lat.node_fixed)] = 0.0
    u.assemble()
    mech.network.formJacobian(None, u, mech.J, mech.J)
    v = u.duplicate()
    varr = v.getArray().reshape(lat.nny, lat.nnx, 2)
    varr[:] = rng.standard_normal(varr.shape)
    varr[lat.owned(lat.node_fixed)] = 0.0
    v.assemble()
    Jv = mech.J.createVecLeft()
    mech.J.mult(v, Jv)
    eps = 1e-6 * mech.h0
    up, um = u.duplicate(), u.duplicate()
    u.copy(up); up.axpy(eps, v)
    u.copy(um); um.axpy(-eps, v)
    fd = (_eval(mech, lat, up) - _eval(mech, lat, um)) / (2 * eps)
    err = np.abs(Jv.getArray() - fd).max() / np.abs(fd).max()
    assert err < 1e-6, err
    # symmetric positive definite (the reason SNES gets -R)
    A = mech.J.convert("dense").getDenseArray()
    np.testing.assert_array_equal(A, A.T)
    assert np.linalg.eigvalsh(A).min() > 0


def _solve_with(mech, lat, p_glob):
    own = p_glob[lat.ys:lat.ye, lat.xs:lat.xe]
    u = lat.da_node.createGlobalVec()
    u.set(0.0)
    mech.solve(1, lat.pore_vec(own), u)
    return u.getArray().reshape(lat.nny, lat.nnx, 2).copy()


def test_loaded_row_matches_1d_chain():
    n = 10
    cfg, lat, mech = make(n)
    j0 = 4
    p = np.zeros((n, n))
    p[j0] = 300.0 * (1 + 0.5 * np.sin(np.arange(n)))              # one loaded pore row [j, i]
    u = _solve_with(mech, lat, p)
    a, t, E, h0 = cfg.a, cfg.t, cfg.mechanics.modulus, mech.h0
    # Independent chain: nodes 0..N of row j0, loads f_i = a t (p(i-1) - p(i)), ends fixed.
    pp = np.concatenate([[0.0], p[j0], [0.0]])
    f = a * t * (pp[:-1] - pp[1:])[1:n]                             # nodes 1..N-1
    c = np.concatenate([[0.0], np.cumsum(f)])                       # F(h_i) = T + c_i, i = 0..N-1
    coef = (4 / 3) * E * math.sqrt(a / 2)
    h_of = lambda T: ((T + c) / coef) ** (2 / 3)
    T = brentq(lambda T: h_of(T).sum() - n * h0, -c.min() + 1e-18, 10 * hertz_force(h0, E, a) + abs(c).sum())
    ux_ref = np.concatenate([[0.0], np.cumsum(h0 - h_of(T))])       # u_x of nodes 0..N
    for row in (j0, j0 + 1):                                        # both node rows of the pore row
        np.testing.assert_allclose(u[row, :, 0], ux_ref, rtol=0, atol=1e-9 * h0)
    assert np.abs(ux_ref).max() > 1e-3 * h0                         # the load does something
    # rows of nodes away from the loaded pores do not move in x
    assert np.abs(u[j0 + 3, :, 0]).max() == 0.0


def test_uniform_pressure_moves_no_interior_node():
    n = 10
    cfg, lat, mech = make(n)
    u = _solve_with(mech, lat, np.full((n, n), 700.0))
    interior = ~lat.owned(lat.node_fixed)
    assert np.abs(u[interior]).max() < 1e-12 * mech.h0


def test_solver_failure_leaves_the_last_good_state():
    """A mechanics failure comes after S and p have moved: the step start is restored."""
    from hmpnm_petsc.core.errors import SolverError
    from hmpnm_petsc.solvers.simulation import Simulation
    cfg = Config.load(None, ["lattice.n=12", "output.progress_seconds=0"])
    lat = Lattice(cfg)
    sim = Simulation(cfg, lat)
    for _ in range(10):
        sim.step()
    before = {n: getattr(sim.state, n).getArray().copy() for n in ("s", "p", "u", "r", "trapped")}
    t0 = sim.state.time
    sim.mechanics.snes.setTolerances(max_it=1)
    with pytest.raises(SolverError, match="mechanics SNES failed at step 11"):
        sim.step()
    assert not np.array_equal(before["s"], sim.state.s.getArray())      # the failed step had moved S
    sim.restore_step_start()
    for name, arr in before.items():
        np.testing.assert_array_equal(getattr(sim.state, name).getArray(), arr, err_msg=name)
    assert sim.state.time == t0 and sim.state.step == 10


def test_long_chains_may_move_more_than_half_a_spacing():
    """Closed contacts only, yet |u| > l/2: on long chains the compressions add up (this once
    stopped a 256 x 256 batched reference run as a 'floating segment')."""
    n = 100
    _, lat, mech = make(n)
    I, J = np.meshgrid(np.arange(n), np.arange(n))
    p = 1000.0 * np.exp(-((I - n / 2 + 0.5) ** 2 + (J - n / 2 + 0.5) ** 2) / (2 * (n / 6) ** 2))
    u = _solve_with(mech, lat, p)
    assert mech.n_open() == 0
    assert np.abs(u).max() > 0.5 * lat.l


def test_a_segment_cut_loose_is_the_opening_not_an_error():
    """Two open contacts around a loaded segment: it moves by load / k_floor, far beyond l/2.  That
    was a "floating chain segment" error; it is the opening itself (docs/model.md 14): the solve
    converges, on the energy, and the gap is recorded as wide."""
    n = 10
    _, lat, mech = make(n, ["mechanics.confining_stress=100"])
    p = np.zeros((n, n))
    p[4, 3:7] = 1e3 * np.array([1.0, 2.0, 3.0, 1.0])
    _solve_with(mech, lat, p)
    assert mech.snes.getConvergedReason() > 0
    assert mech.max_gap > 0.5 * lat.l and mech.n_wide_open >= 2 and mech.n_open() >= 2


def test_large_deformation_warns_once(tmp_path):
    """The run says, once and at the right step, when grains move by more than the stated part of a
    spacing or contacts overlap by more than the stated part of a radius."""
    import os
    from conftest import ROOT, read_run, run_cli
    out = tmp_path / "warn"
    text = run_cli(["run", os.path.join(ROOT, "runs", "reference.toml"), "--output", str(out),
                    "--set", "lattice.n=16", "--set", "output.progress_seconds=0",
                    "--set", "mechanics.warn_displacement=0.02", "--set", "mechanics.warn_contraction=0.2"]).stdout
    series = read_run(out)[0]
    l, a = 2e-3, 1e-3
    u, h = np.asarray(series["max_displacement"]), np.asarray(series["max_contraction"])
    k_u = int(np.argmax(u > 0.02 * l))
    k_h = int(np.argmax(h > 0.2 * a))
    assert u[k_u] > 0.02 * l and h[k_h] > 0.2 * a and h[0] > 0.19 * a    # h0 = 0.19 mm at the reference
    assert k_h > 0 and k_u > 0
    lines = [ln for ln in text.splitlines() if "warning" in ln]
    assert len(lines) == 2, text
    assert f"at step {series['step'][k_u]} a grain has moved by" in text
    assert f"at step {series['step'][k_h]} a contact overlaps by" in text


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_segments_that_close_a_gap_together_still_lower_the_energy(seed):
    """Without shear, a Newton direction that moves neighbouring chain segments into each other by
    ten times the gaps between them (as at N = 64, sigma0 = 50 Pa, E* = 500 kPa, seed 3, step 1420,
    where it ended in DIVERGED_LINE_SEARCH): each segment's step length alone would crush the
    contact between them, so the pre-check must find them together (docs/model.md 14.4).  The
    scaled direction lowers the energy by Armijo's fraction of its slope."""
    from hmpnm_petsc.solvers.segment_search import ARMIJO
    n = 16
    _, lat, mech = make(n, ["mechanics.confining_stress=100"])
    net, search = mech.network, mech.segment_search
    rng = np.random.default_rng(seed)
    X = lat.da_node.createGlobalVec()
    Y, T = X.duplicate(), X.duplicate()
    x = lat.nodes(X)
    fixed = lat.owned(lat.node_fixed)
    for d in range(2):          # gaps of 1-40 h0 at a third of the contacts, the chain ends at rest
        jumps = np.where(rng.random(x[..., d].shape) < 0.35, rng.uniform(1.0, 40.0, x[..., d].shape) * net.h0, 0.0)
        ud = np.cumsum(jumps, axis=lat.np_axis(d))
        x[..., d] = np.where(fixed, 0.0, ud - ud.mean())
    lat.nodes(Y)[...] = 10.0 * x                # X - Y: every gap reversed, overlapping by 9 gaps
    net.set_pressure(lat.pore_vec(np.zeros((lat.ye - lat.ys, lat.xe - lat.xs))))
    net.set_bonds(None, None)
    net.set_start(X)
    net.formFunction(None, X, mech.F)
    T.waxpy(-1.0, Y, X)
    assert net.formObjective(None, T) > 0.0               # the full step crushes the gaps
    assert search(X, Y)
    slope = Y.dot(mech.F)
    T.waxpy(-1.0, Y, X)
    assert slope > 0.0
    assert net.formObjective(None, T) <= -ARMIJO * slope
    for vec in (X, Y, T):
        vec.destroy()
    mech.destroy()
