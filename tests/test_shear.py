"""Shear-coupled grains (docs/model.md 14): tangential springs and bonds, the energy that SNES
minimises, the continuum limit (a pressurised disk in an isotropic plane), wide openings as a
warning, and bonds across ranks and restarts."""
import os
import re

import h5py
import numpy as np
import pytest

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.physics.contact import contact_energy, contact_energy_change, contact_force
from hmpnm_petsc.solvers.mechanics import MechanicsSolver
from hmpnm_petsc.solvers.simulation import State

from conftest import ROOT, read_run, run_cli, small_case

REF = os.path.join(ROOT, "runs", "reference.toml")
QUIET = ["--set", "output.progress_seconds=0"]
# Low confinement: the pore pressure opens contacts, bonds break and re-form.
OPENING = ["--set", "lattice.n=24", "--set", "mechanics.confining_stress=150.0",
           "--set", "mechanics.max_aperture_step=0.05", "--set", "mechanics.shear_ratio=1.0", *QUIET]


def _setup(n, dim=2, extra=()):
    cfg = Config.load(None, [f"lattice.n={n}", f"lattice.dim={dim}", "mechanics.shear_ratio=1.0", *extra])
    lat = Lattice(cfg)
    return cfg, lat, State.initial(lat), MechanicsSolver(lat, cfg)


def _random_state(lat, st, mech, rng):
    """Displacements of a fraction of h0 (some contacts open), bonds partly broken, references set."""
    u = lat.nodes(st.u)
    u[:] = rng.uniform(-0.7, 0.7, u.shape) * mech.h0
    u[lat.owned(lat.node_fixed)] = 0.0
    st.u.assemble()
    b = st.bond.getArray()
    b[:] = rng.uniform(size=b.shape) > 0.3
    st.bond.assemble()
    st.shear_ref.getArray()[:] = rng.uniform(-0.2, 0.2, st.shear_ref.getLocalSize()) * mech.h0
    st.shear_ref.assemble()
    p = lat.pore_vec(rng.uniform(0, 500, lat.shape))
    mech.network.set_pressure(p)
    mech.network.set_bonds(st.bond, st.shear_ref)


@pytest.mark.parametrize("dim,n", [(2, 8), (3, 5)])
def test_jacobian_and_residual_are_derivatives(dim, n):
    """J v against central differences of the residual, and the residual against central
    differences of the energy, with shear, broken bonds and open contacts."""
    cfg, lat, st, mech = _setup(n, dim)
    net = mech.network
    rng = np.random.default_rng(7)
    _random_state(lat, st, mech, rng)
    u = st.u
    net.set_start(u)
    v = u.duplicate()
    varr = lat.nodes(v)
    varr[:] = rng.standard_normal(varr.shape)
    varr[lat.owned(lat.node_fixed)] = 0.0
    v.assemble()

    def residual(x):
        F = u.duplicate()
        net.formFunction(None, x, F)
        return F

    def shifted(t):
        x = u.duplicate()
        u.copy(x)
        x.axpy(t, v)
        return x
    eps = 1e-7 * mech.h0
    net.formJacobian(None, u, mech.J, mech.J)
    Jv = mech.J.createVecLeft()
    mech.J.mult(v, Jv)
    fd = (residual(shifted(eps)).getArray() - residual(shifted(-eps)).getArray()) / (2 * eps)
    np.testing.assert_allclose(Jv.getArray(), fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    # dW/dt along v is F . v (W measured from the start: a shifted start changes nothing but a constant)
    dW = (net.formObjective(None, shifted(eps)) - net.formObjective(None, shifted(-eps))) / (2 * eps)
    Fv = residual(u).dot(v)
    assert dW == pytest.approx(Fv, rel=1e-6)
    assert net.formObjective(None, u) == 0.0
    # The values kept per displacement (formObjective) are those computed afresh, in any order,
    # and 0 at the start is what the evaluation gives, not only what set_start keeps.
    points = [shifted(t) for t in (eps, -eps, 0.0, 2 * eps)]
    kept = [net.formObjective(None, x) for x in points + points[::-1]]
    fresh = []
    for x in points + points[::-1]:
        net.forget_energies()
        fresh.append(net.formObjective(None, x))
    assert kept == fresh and fresh[2] == 0.0 and len(set(fresh)) == 4, fresh


def test_energy_change_keeps_its_digits():
    """Phi(h) - Phi(h') from dh agrees with the plain difference where that is accurate, and stays
    accurate (and of the right sign) for changes far below the plain difference's rounding."""
    E, a, kf = 5e4, 1e-3, 1e-3
    h = np.array([2e-4, 1e-4, -3e-5, 2e-5, -1e-6])
    hs = np.array([1e-4, 1e-4, -1e-5, -2e-5, 1e-6])
    plain = contact_energy(h, E, a, kf) - contact_energy(hs, E, a, kf)
    np.testing.assert_allclose(contact_energy_change(h, hs, h - hs, E, a, kf), plain, rtol=1e-12, atol=1e-30)
    dh = 1e-19
    tiny = contact_energy_change(np.array([1e-4 + dh]), np.array([1e-4]), np.array([dh]), E, a, kf)
    assert tiny[0] == pytest.approx(contact_force(np.array([1e-4]), E, a, kf)[0] * dh, rel=1e-9)


def test_energy_falls_at_every_newton_iteration():
    """Every Newton iterate of a solve that opens contacts lowers W (the line search uses it)."""
    cfg, lat, st, mech = _setup(24, extra=["mechanics.confining_stress=100.0"])
    seen = []
    mech.snes.setMonitor(lambda snes, its, norm: seen.append(mech.network.formObjective(snes, snes.getSolution())))
    p = lat.pore_vec(np.where(np.hypot(*[lat.owned(c) - 11.5 for c in lat.coords]) < 5, 400.0, 0.0))
    mech.solve(1, p, st.u, st.bond, st.shear_ref)
    assert mech.n_open() > 0 and len(seen) >= 3
    assert seen[0] == 0.0 and all(b <= a for a, b in zip(seen, seen[1:])), seen


@pytest.mark.parametrize("kappa", [1.0, 0.0])
def test_pressurised_disk_continuum_limit(kappa):
    """docs/model.md 14: a disk of pores at pressure p in a plane of fixed outer ring. At kappa = 1
    the displacement follows u_r = (p R^2 t / (2 K(h0))) (1/r - r/L^2) within 5 % for 2R <= r <= L/4,
    along the axes and the diagonals, and is isotropic within 3 %; at kappa = 0 the load goes along
    the lattice axes only (the "+": nothing moves on the diagonals outside the disk's rows)."""
    n = 256
    cfg, lat, st, mech = _setup(n, extra=[f"mechanics.shear_ratio={kappa}"])
    net = mech.network
    l, a, t = lat.l, cfg.a, cfg.t
    p0 = 1e-3 * net.f0 / (a * t)
    centre = n * a
    x = [(lat.owned(c) + 0.5) * l - centre for c in lat.coords]
    disk = np.hypot(*x) < n * a / 16
    p = lat.pore_vec(np.where(disk, p0, 0.0))
    mech.solve(1, p, st.u, st.bond, st.shear_ref)
    R = np.sqrt(lat.isum(disk.sum()) * l * l / np.pi)        # the pixelated disk's own radius
    L = n * a
    ux, uy = lat.nodes(st.u)[..., 0], lat.nodes(st.u)[..., 1]
    c = n // 2
    k = np.arange(1, n // 2)
    axis = ux[c, c + k]                                       # along +x: node (c + k, c)
    diag = np.hypot(ux[c + k, c + k], uy[c + k, c + k])       # along the diagonal
    r_axis, r_diag = k * l, k * l * np.sqrt(2)

    def formula(r):
        return p0 * R * R * t / (2 * net.k0) * (1 / r - r / L ** 2)
    win_axis = (r_axis >= 2 * R) & (r_axis <= L / 4)
    win_diag = (r_diag >= 2 * R) & (r_diag <= L / 4)
    e_axis = axis[win_axis] / formula(r_axis[win_axis])
    e_diag = diag[win_diag] / formula(r_diag[win_diag])
    iso = e_diag / np.interp(r_diag[win_diag], r_axis, axis / formula(r_axis))
    if kappa == 1.0:
        assert np.abs(e_axis - 1).max() < 0.05, e_axis
        assert np.abs(e_diag - 1).max() < 0.05, e_diag
        assert np.abs(iso - 1).max() < 0.03, iso
    else:
        assert np.abs(iso).max() < 1e-6 and e_axis.min() > 0, (iso, e_axis)


def test_wide_opening_is_a_warning_not_an_error(tmp_path):
    """A contact gaping by more than mechanics.warn_gap l (the case stopped with 'floating chain
    segment' before, kappa = 0): the run goes on, warns once, and records the gap."""
    out = tmp_path / "wide"
    proc = run_cli(["run", REF, "--output", str(out), "--set", "lattice.n=40", "--set", "run.max_steps=60",
                    "--set", "mechanics.confining_stress=150.0", "--set", "mechanics.max_aperture_step=0.05",
                    *QUIET], np_=1)
    assert proc.stdout.count("an open contact gapes by") == 1
    series, _, _ = read_run(out)
    assert series["max_gap"].max() > 0.5 * 2e-3 and series["n_wide_open"].max() > 0
    assert len(series["step"]) == 60


@pytest.mark.mpi
def test_segment_steps_through_the_fracturing_regime(tmp_path):
    """kappa = 0 where open contacts leave chain segments held by the floor (N = 24, sigma0 = 100 Pa,
    E* = 50 kPa): with a step length per segment Newton takes at most 5 iterations per step on
    average (7.5 with one step length for the lattice), as many on 1, 2 and 3 ranks within 3 % (the
    pieces of a segment cut by a rank edge share one step length; where segments closing a gap
    together need the two-colour descent, it ends at its iteration cap in states that differ by
    rounding, and the next Newton iterations may differ), and the runs agree."""
    case = ["lattice.n=24", "mechanics.confining_stress=100.0", "mechanics.modulus=50000.0", "output.every=0"]
    runs = {np_: small_case(tmp_path, f"np{np_}", case, np_=np_)[0] for np_ in (1, 2, 3)}
    one = runs[1]
    assert one["n_open_contacts"].max() >= 20 and len(one["step"]) == 247      # to percolation
    assert one["mech_iterations"].mean() <= 5.0, one["mech_iterations"].mean()
    for np_, s in runs.items():
        assert len(s["step"]) == len(one["step"])
        assert abs(int(s["mech_iterations"].sum()) - int(one["mech_iterations"].sum())) <= 0.03 * one["mech_iterations"].sum(), np_
        np.testing.assert_allclose(s["p_in"], one["p_in"], rtol=1e-7, err_msg=str(np_))
        np.testing.assert_allclose(s["saturation"], one["saturation"], rtol=1e-9, err_msg=str(np_))


def _residual_from_output(run_dir):
    """Independent numpy check of the final state (2D): the net force on every interior node from
    the Hertz contacts with their floor, the bonded tangential springs (bonds and references as
    saved) and the pore pressure [N]; with F(h0) and the saved bonds."""
    from hmpnm_petsc.physics.contact import hertz_stiffness, initial_contraction
    with h5py.File(os.path.join(run_dir, "run.h5"), "r") as h5:
        f = h5["fields/final"]
        u, p = f["displacement"][:], f["pressure"][:]
        bond, ref = f["bond"][:], f["shear_ref"][:]
        cfg = Config.load_text(h5.attrs["config"])
    m, a, t, l = cfg.mechanics, cfg.a, cfg.t, 2 * cfg.a
    E = m.modulus
    h0 = initial_contraction(m.confining_stress, E, a, l, t)
    k0 = float(hertz_stiffness(h0, E, a))
    kf, kt = m.k_min * k0, m.shear_ratio * k0
    n1 = u.shape[0]
    R = np.zeros_like(u)
    # Hertz: x-contacts G(i,j)-G(i+1,j) act on u_x; y-contacts on u_y.  Arrays [j, i].
    hx = h0 - (u[:, 1:, 0] - u[:, :-1, 0])
    hy = h0 - (u[1:, :, 1] - u[:-1, :, 1])
    Fx, Fy = contact_force(hx, E, a, kf), contact_force(hy, E, a, kf)
    R[:, :-1, 0] -= Fx
    R[:, 1:, 0] += Fx
    R[:-1, :, 1] -= Fy
    R[1:, :, 1] += Fy
    # Tangential: the x-contact's spring on u_y (pair (0, 1): ref dof 0), the y-contact's on u_x (dof 1).
    Tx = kt * bond[:, :-1, 0] * ((u[:, 1:, 1] - u[:, :-1, 1]) - ref[:, :-1, 0])
    Ty = kt * bond[:-1, :, 1] * ((u[1:, :, 0] - u[:-1, :, 0]) - ref[:-1, :, 1])
    R[:, :-1, 1] += Tx
    R[:, 1:, 1] -= Tx
    R[:-1, :, 0] += Ty
    R[1:, :, 0] -= Ty
    P = np.zeros((n1 + 1, n1 + 1))
    P[1:-1, 1:-1] = p
    R[..., 0] += a * t * ((P[:-1, :-1] + P[1:, :-1]) - (P[:-1, 1:] + P[1:, 1:]))
    R[..., 1] += a * t * ((P[:-1, :-1] + P[:-1, 1:]) - (P[1:, :-1] + P[1:, 1:]))
    interior = R[1:-1, 1:-1]
    return np.abs(interior).max(), float(contact_force(np.array([h0]), E, a, kf)[0]), bond


def test_kept_preconditioner_gives_the_rebuilt_run(tmp_path):
    """kappa = 1 with contacts that open and bonds that break (N = 24, 80 steps): the mechanics
    preconditioner kept across Newton iterations and steps (solver.mech_pc_rebuild = 1.2) gives
    the run of one rebuilt at every Newton iteration (0) to solver tolerance, with a few set-ups
    instead of one per Newton iteration (both inexact Newton, the default with shear); and the
    geometric multigrid (4 levels here; the default from N = 256 up) gives the run of ML (the
    default below)."""
    steps = ["--set", "run.max_steps=80"]
    kept = run_cli(["run", REF, "--output", str(tmp_path / "kept"), *OPENING, *steps]).stdout
    run_cli(["run", REF, "--output", str(tmp_path / "every"), *OPENING, *steps,
             "--set", "solver.mech_pc_rebuild=0"])
    mg = run_cli(["run", REF, "--output", str(tmp_path / "mg"), *OPENING, *steps,
                  "--set", "solver.mech_shear_pc=mg", "-mech_ksp_view"]).stdout
    assert "levels=4" in mg and "type: mg" in mg              # the geometric multigrid was used
    a, fa, _ = read_run(tmp_path / "kept")
    for other in ("every", "mg"):
        b, fb, _ = read_run(tmp_path / other)
        assert b["n_unbonded"].max() > 0 and b["n_open_contacts"].max() > 0
        for key in ("p_in", "saturation"):
            np.testing.assert_allclose(a[key], b[key], rtol=1e-7, atol=0, err_msg=f"{other} {key}")
        # Displacements to the Newton tolerance (rms force 1e-8 F(h0)): 1e-8 grain spacings.
        l = 2 * Config.load(None).a
        for key in ("max_displacement", "max_gap"):
            np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-8 * l, err_msg=f"{other} {key}")
        np.testing.assert_allclose(fa["final"]["displacement"], fb["final"]["displacement"], rtol=0, atol=1e-8 * l)
        np.testing.assert_array_equal(a["n_unbonded"], b["n_unbonded"])
    setups = int(re.search(r"\((\d+) preconditioner set-ups\)", kept).group(1))
    newton = int(a["mech_iterations"].sum())
    assert 1 <= setups <= 0.1 * newton, (setups, newton)


@pytest.mark.mpi
def test_bonds_across_ranks_and_restarts(tmp_path):
    """kappa = 1 with contacts that open: the saved state is in force balance with the saved bonds;
    1 and 3 ranks agree to solver tolerance; a restart continues bit for bit on the same ranks and
    to tolerance on others."""
    steps = ["--set", "run.max_steps=80", "--set", "checkpoint.every_steps=40"]
    run_cli(["run", REF, "--output", str(tmp_path / "one"), *OPENING, *steps], np_=1)
    run_cli(["run", REF, "--output", str(tmp_path / "three"), *OPENING, *steps], np_=3)
    run_cli(["run", REF, "--output", str(tmp_path / "part"), *OPENING, *steps, "--set", "run.max_steps=40"], np_=1)
    run_cli(["run", "--restart", str(tmp_path / "part"), "--set", "run.max_steps=80"], np_=1)
    run_cli(["run", "--restart", str(tmp_path / "part" / "checkpoints" / "ckpt_000000040.h5"),
             "--output", str(tmp_path / "part2"), "--set", "run.max_steps=80"], np_=2)
    one, f1, _ = read_run(tmp_path / "one")
    assert one["n_unbonded"].max() > 0 and one["n_open_contacts"].max() > 0     # bonds did break
    residual, f0, bond = _residual_from_output(tmp_path / "one")
    assert residual < 1e-6 * f0, (residual, f0)
    assert (bond[:-1, :-1] == 0).any()
    for other, exact in (("part", True), ("three", False), ("part2", False)):
        s, f, _ = read_run(tmp_path / other)
        for key in ("p_in", "time", "saturation", "max_displacement", "max_gap", "n_unbonded", "n_open_contacts"):
            if exact:
                np.testing.assert_array_equal(s[key], one[key], err_msg=f"{other} {key}")
            elif key in ("max_displacement", "max_gap"):
                # To the Newton tolerance (rms force 1e-8 F(h0)): 1e-8 grain spacings.
                np.testing.assert_allclose(s[key], one[key], rtol=0, atol=1e-8 * 2 * Config.load(None).a,
                                           err_msg=f"{other} {key}")
            else:
                np.testing.assert_allclose(s[key], one[key], rtol=1e-6, atol=1e-12, err_msg=f"{other} {key}")
        if exact:
            np.testing.assert_array_equal(f["final"]["shear_ref"], f1["final"]["shear_ref"])
        np.testing.assert_array_equal(f["final"]["bond"], f1["final"]["bond"])


@pytest.mark.mpi
def test_3d_shear_force_balance_and_ranks(tmp_path):
    """The cubic lattice with kappa = 1: 1 and 3 ranks agree, and the last solve converged."""
    case = ["--set", "lattice.n=10", "--set", "lattice.dim=3", "--set", "run.max_steps=40",
            "--set", "mechanics.shear_ratio=1.0", *QUIET]
    run_cli(["run", REF, "--output", str(tmp_path / "a"), *case], np_=1)
    run_cli(["run", REF, "--output", str(tmp_path / "b"), *case], np_=3)
    a, fa, _ = read_run(tmp_path / "a")
    b, fb, _ = read_run(tmp_path / "b")
    for key in ("p_in", "time", "saturation", "max_displacement", "n_unbonded"):
        np.testing.assert_allclose(b[key], a[key], rtol=1e-6, atol=1e-12, err_msg=key)
    assert fa["final"]["bond"].shape == (11, 11, 11, 3) and fa["final"]["shear_ref"].shape == (11, 11, 11, 6)
    assert a["mech_iterations"].min() >= 1


def test_forcing_term_is_petsc_eisenstat_walker_with_a_floor():
    """With shear the Newton steps are inexact (hmpnm_petsc/solvers/forcing.py). Without its floor
    the forcing term is PETSc's own Eisenstat-Walker (version 2): the same Newton and CG
    iterations and the same displacement, bit for bit, as SNES with -snes_ksp_ew.  With the floor
    (the default) the last Newton iterations stop CG at a fraction of the Newton tolerance
    instead: fewer CG iterations, no more Newton iterations, the same equilibrium to that
    tolerance."""
    n = 32
    runs = {}
    for label, floor in (("petsc", None), ("ours", 0.0), ("floored", 0.5)):
        extra = [f"solver.mech_forcing_floor={floor or 0.0}"]
        cfg, lat, st, mech = _setup(n, extra=extra)
        if floor is None:                         # PETSc computes the tolerances itself
            mech.snes.setUseEW(True)
            mech.snes.setParamsEW(rtol_0=0.01)
            mech.forcing = None
        net = mech.network
        x = [(lat.owned(c) + 0.5) * lat.l - n * cfg.a for c in lat.coords]
        p = lat.pore_vec(np.where(np.hypot(*x) < n * cfg.a / 4, 0.3 * net.f0 / (cfg.a * cfg.t), 0.0))
        newton = cg = 0
        for step in (1, 2):                       # from rest, then a second load from the first
            mech.solve(step, p, st.u, st.bond, st.shear_ref)
            newton += mech.iterations
            cg += mech.ksp_iterations
            p.scale(1.5)
        runs[label] = (newton, cg, lat.nodes(st.u).copy(), mech.snes.getTolerances()[1])
    assert runs["petsc"][:2] == runs["ours"][:2], (runs["petsc"][:2], runs["ours"][:2])
    np.testing.assert_array_equal(runs["petsc"][2], runs["ours"][2])
    newton, cg = runs["ours"][:2]
    assert newton >= 4 and runs["floored"][0] <= newton and runs["floored"][1] < cg, (runs["ours"][:2], runs["floored"][:2])
    # Both stop at the Newton tolerance (rms force 1e-8 F(h0)): displacements within 1e-8 l.
    np.testing.assert_allclose(runs["floored"][2], runs["ours"][2], rtol=0, atol=1e-8 * 2 * Config.load(None).a)
