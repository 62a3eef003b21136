"""The cubic lattice (docs/model.md 13): the coupled model with `[lattice] dim = 3`.

Independent references (the first step against a scipy solve of the 3D conductance graph is in
test_flow.py, beside the 2D one): the volume balance, invasion
percolation with trapping on the run's own apertures, Hertz force balance recomputed from the
output, the rigid limit of very stiff grains, and agreement across rank counts (4 ranks on a
1 x 2 x 2 process grid) and across a restart on another rank count.
"""
import heapq
import math
import os

import numpy as np
import pytest
from scipy import ndimage

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.disorder import global_apertures, inlet_indices
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.physics.contact import hertz_force, initial_contraction
from hmpnm_petsc.physics.patterns import invaded, jaccard_index

from conftest import ROOT, read_run, run_cli, small_case

DIM3 = ["lattice.dim=3"]


def _inlet_outlet(n):
    K, J, I = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
    c = inlet_indices(n)[0]
    inlet = np.isin(I, c) & np.isin(J, c) & np.isin(K, c)
    outlet = np.zeros_like(inlet)
    for X in (I, J, K):
        outlet |= (X == 0) | (X == n - 1)
    return inlet, outlet


def test_volume_balance_every_step(tmp_path):
    series, fields, attrs = small_case(tmp_path, "vb3", ["lattice.n=10", *DIM3])      # coupled
    cfg = Config.from_toml(attrs["config"])
    V, q = cfg.pore_volume, cfg.injection.rate
    assert V == pytest.approx((8 - 4 * math.pi / 3) * cfg.a ** 3, rel=1e-15)
    np.testing.assert_allclose(series["invaded_volume"], 8 * V + q * series["time"], rtol=1e-9, atol=0)
    sat = fields["final"]["saturation"]
    assert sat.shape == (10, 10, 10)
    assert sat.sum() * V == pytest.approx(series["invaded_volume"][-1], rel=1e-12)
    np.testing.assert_allclose(series["flux_rescale"], 1.0, atol=1e-9)
    np.testing.assert_array_equal(np.diff(series["n_full"]), 1)           # event steps: one pore each
    _, outlet = _inlet_outlet(10)
    assert attrs["percolated"] and (sat[outlet] == 1.0).sum() == 1          # the first full shell pore
    assert ((sat >= 0) & (sat <= 1)).all()
    np.testing.assert_allclose(series["saturation"], series["invaded_volume"] / (1000 * V), rtol=1e-14)


# ------------------------------------------------------------------ rank invariance
COUPLED = ["lattice.n=10", "lattice.seed=3", *DIM3, "checkpoint.every_steps=40", "output.every=50"]


@pytest.fixture(scope="module")
def coupled_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rank3d")
    out = {}
    for np_ in (1, 2, 3, 4):
        out[np_] = small_case(tmp, f"np{np_}", COUPLED, np_=np_)
    return tmp, out


@pytest.mark.mpi
@pytest.mark.parametrize("k", [2, 3, 4])
def test_coupled_3d_agrees_across_ranks(coupled_runs, k):
    _, runs = coupled_runs
    (s1, f1, _), (sk, fk, ak) = runs[1], runs[k]
    assert ak["n_ranks"] == k
    for key in ("time", "p_in", "invaded_volume", "saturation", "max_displacement", "mean_aperture_change",
                "max_contraction"):
        assert len(s1[key]) == len(sk[key]), key
        np.testing.assert_allclose(sk[key], s1[key], rtol=1e-8, atol=0, err_msg=key)
    np.testing.assert_array_equal(sk["n_full"], s1["n_full"])
    np.testing.assert_array_equal(sk["n_trapped"], s1["n_trapped"])
    for name in ("saturation", "aperture_x", "aperture_y", "aperture_z"):
        np.testing.assert_allclose(fk["final"][name], f1["final"][name], rtol=1e-8, atol=0, err_msg=name)
    np.testing.assert_allclose(fk["final"]["displacement"], f1["final"]["displacement"], rtol=0,
                               atol=1e-8 * np.abs(f1["final"]["displacement"]).max())
    assert s1["max_displacement"][-1] > 0 and s1["n_trapped"].max() >= 0


@pytest.mark.mpi
def test_four_ranks_use_a_3d_process_grid(tmp_path):
    proc = run_cli(["run", os.path.join(ROOT, "runs", "reference.toml"), "--output", str(tmp_path / "g"),
                    "--set", "lattice.n=8", "--set", "lattice.dim=3", "--set", "run.max_steps=3",
                    "--set", "output.progress_seconds=0"], np_=4)
    assert "8 x 8 x 8 pores on 4 rank(s) (process grid 1 x 2 x 2)" in proc.stdout


def test_output_layout(coupled_runs):
    _, runs = coupled_runs
    _, fields, attrs = runs[1]
    n = 10
    fin, ini = fields["final"], fields["initial"]
    assert fin["saturation"].shape == fin["pressure"].shape == (n, n, n)
    assert ini["aperture_x"].shape == (n, n, n - 1) and fin["aperture_x"].shape == (n, n, n - 1)
    assert ini["aperture_y"].shape == (n, n - 1, n) and ini["aperture_z"].shape == (n - 1, n, n)
    assert fin["displacement"].shape == (n + 1, n + 1, n + 1, 3)
    assert fin["contraction_x"].shape == (n + 1, n + 1, n)
    assert fin["contraction_y"].shape == (n + 1, n, n + 1) and fin["contraction_z"].shape == (n, n + 1, n + 1)
    # the drawn apertures are the Philox stream of docs/model.md 13, whatever the rank count
    cfg = Config.from_toml(attrs["config"])
    ref = global_apertures(n, cfg.a, cfg.lattice.disorder, cfg.lattice.seed, dim=3)
    for d, c in enumerate("xyz"):
        np.testing.assert_array_equal(ini[f"aperture_{c}"], ref[d])


@pytest.mark.mpi
def test_restart_3d_on_another_rank_count(coupled_runs, tmp_path):
    tmp, runs = coupled_runs
    s2, f2, _ = runs[2]
    ckpts = sorted(c for c in os.listdir(tmp / "np2" / "checkpoints") if c.endswith(".h5"))
    mid = ckpts[0]                                   # the older of the two kept: before the end
    assert int(mid[5:14]) < s2["step"][-1], ckpts
    out = tmp_path / "cont"
    run_cli(["run", "--restart", str(tmp / "np2" / "checkpoints" / mid), "--output", str(out)], np_=3)
    sc, fc, ac = read_run(out)
    assert ac["n_ranks"] == 3 and ac["percolated"]
    for key in ("time", "p_in", "saturation", "max_displacement"):
        np.testing.assert_allclose(sc[key], s2[key], rtol=1e-7, atol=0, err_msg=key)
    np.testing.assert_array_equal(fc["final"]["saturation"] >= 1, f2["final"]["saturation"] >= 1)


# ------------------------------------------------------------------ mechanics
def _hertz_residual(u, p, cfg):
    """Net force on every interior node of the saved state (docs/model.md 13, recomputed here):
    springs along each axis with h = h0 - (u_d(upper) - u_d(lower)), pore forces pi a^2/4 per
    component from the 8 cells around a node."""
    a, E, l = cfg.a, cfg.mechanics.modulus, 2 * cfg.a
    h0 = initial_contraction(cfg.mechanics.confining_stress, E, a, l, l)
    n = p.shape[0]
    P = np.zeros((n + 2,) * 3)
    P[1:-1, 1:-1, 1:-1] = p
    res = np.zeros(u.shape)
    for d in range(3):
        ax = 2 - d
        ud = u[..., d]
        h = h0 - np.diff(ud, axis=ax)
        F = hertz_force(h, E, a)
        pad = [(0, 0)] * 3
        pad[ax] = (1, 1)
        Fp = np.pad(F, pad)                       # springs beyond the lattice carry nothing here
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax], hi[ax] = slice(0, -1), slice(1, None)
        spring = Fp[tuple(lo)] - Fp[tuple(hi)]
        # pores below the node along d (cell index i_d - 1) push it up, those above push it down
        f = np.zeros(u.shape[:3])
        for ok in (0, 1):
            for oj in (0, 1):
                for oi in (0, 1):
                    o = (ok, oj, oi)
                    block = P[ok:ok + n + 1, oj:oj + n + 1, oi:oi + n + 1]
                    f += block if o[ax] == 0 else -block
        res[..., d] = spring + math.pi * a * a / 4 * f
    return res, hertz_force(h0, E, a)


def test_saved_3d_state_is_in_force_balance(coupled_runs):
    _, runs = coupled_runs
    _, fields, attrs = runs[1]
    cfg = Config.from_toml(attrs["config"])
    fin = fields["final"]
    res, f0 = _hertz_residual(fin["displacement"], fin["pressure"], cfg)
    interior = (slice(1, -1),) * 3
    assert np.abs(res[interior]).max() < 1e-6 * f0
    assert np.abs(fin["displacement"]).max() > 1e-3 * cfg.a          # the fluid did move the grains
    # the boundary shell is fixed
    u = fin["displacement"]
    for face in (u[0], u[-1], u[:, 0], u[:, -1], u[:, :, 0], u[:, :, -1]):
        assert np.abs(face).max() == 0.0


def test_very_stiff_grains_reproduce_the_rigid_lattice(tmp_path):
    base = ["lattice.n=9", *DIM3]
    stiff, _, _ = small_case(tmp_path, "stiff", base + ["mechanics.modulus=5e9"])
    rigid, _, _ = small_case(tmp_path, "rigid", base + ["mechanics.enabled=false"])
    assert len(stiff["step"]) == len(rigid["step"])
    np.testing.assert_allclose(stiff["p_in"], rigid["p_in"], rtol=1e-5)
    np.testing.assert_array_equal(stiff["n_full"], rigid["n_full"])
    assert stiff["max_displacement"][-1] > 0


def test_3d_jacobian_matches_finite_differences():
    from hmpnm_petsc.solvers.mechanics import MechanicsSolver
    cfg = Config.load(None, ["lattice.n=5", *DIM3])
    lat = Lattice(cfg)
    mech = MechanicsSolver(lat, cfg)
    rng = np.random.default_rng(1)
    p = lat.pore_vec(rng.uniform(0, 500, lat.shape))
    mech.network.set_pressure(p)
    u = lat.da_node.createGlobalVec()
    arr = lat.nodes(u)
    arr[:] = rng.uniform(-0.2, 0.2, arr.shape) * mech.h0
    arr[lat.owned(lat.node_fixed)] = 0.0
    u.assemble()
    mech.network.formJacobian(None, u, mech.J, mech.J)
    v = u.duplicate()
    varr = lat.nodes(v)
    varr[:] = rng.standard_normal(varr.shape)
    varr[lat.owned(lat.node_fixed)] = 0.0
    v.assemble()
    Jv = mech.J.createVecLeft()
    mech.J.mult(v, Jv)

    def residual(x):
        F = u.duplicate()
        mech.network.formFunction(None, x, F)
        return F.getArray().copy()
    eps = 1e-6 * mech.h0
    up, um = u.duplicate(), u.duplicate()
    u.copy(up)
    up.axpy(eps, v)
    u.copy(um)
    um.axpy(-eps, v)
    fd = (residual(up) - residual(um)) / (2 * eps)
    assert np.abs(Jv.getArray() - fd).max() / np.abs(fd).max() < 1e-6
    A = mech.J.convert("dense").getDenseArray()
    np.testing.assert_array_equal(A, A.T)
    assert np.linalg.eigvalsh(A).min() > 0


def test_face_window_aperture_closed_form():
    """A face window whose four edge springs contract by h: r - r0 = (sqrt(2) (l - h) - sqrt(2) (l - h0)) / 2,
    i.e. the inscribed radius sqrt(L1^2 + L2^2)/2 - a of the square of side l - h."""
    from hmpnm_petsc.physics.contact import window_aperture
    a, l, h0 = 1e-3, 2e-3, 1e-5
    for h1, h2 in ((h0, h0), (2e-5, 2e-5), (3e-5, 0.0), (-1e-6, 4e-5)):
        side = math.hypot(l - h1, l - h2) / 2 - a
        side0 = math.hypot(l - h0, l - h0) / 2 - a
        assert window_aperture(h1, h2, 4e-4, h0, l) == pytest.approx(4e-4 + side - side0, rel=1e-12)


# ------------------------------------------------------------------ capillary limit
def invasion_percolation_3d(r, n, sigma):
    """Full pores at breakthrough of invasion percolation with trapping from the 8-pore inlet
    block, entry pressure 2 sigma / r on the apertures r[d] (numpy order [k, j, i]); a defending
    cluster without a path to the outlet shell is never invaded (6-connected)."""
    inlet, outlet = _inlet_outlet(n)
    full = inlet.copy()
    trapped = np.zeros_like(full)
    heap, counter = [], 0
    steps = [(d, s) for d in range(3) for s in (-1, 1)]

    def push(kji):
        nonlocal counter
        for d, s in steps:
            ax = 2 - d
            nb = list(kji)
            nb[ax] += s
            if not 0 <= nb[ax] < n or full[tuple(nb)]:
                continue
            lo = list(kji)
            lo[ax] = min(kji[ax], nb[ax])
            heapq.heappush(heap, (2 * sigma / r[d][tuple(lo)], counter, tuple(nb)))
            counter += 1

    for kji in zip(*np.nonzero(inlet)):
        push(kji)
    while heap:
        _, _, kji = heapq.heappop(heap)
        if full[kji] or trapped[kji]:
            continue
        full[kji] = True
        if outlet[kji]:
            break
        push(kji)
        lab, _ = ndimage.label(~full & ~trapped)
        reached = np.unique(lab[outlet & (lab > 0)])
        trapped |= (lab > 0) & ~np.isin(lab, reached)
    return full


def test_capillary_limit_is_invasion_percolation_with_trapping(tmp_path):
    n = 18
    series, fields, attrs = small_case(tmp_path, "ip3", [f"lattice.n={n}", *DIM3, "mechanics.enabled=false",
                                                        "injection.rate=2.5e-13", "lattice.seed=1"])
    cfg = Config.from_toml(attrs["config"])
    assert cfg.capillary_number < 1e-9
    r = global_apertures(n, cfg.a, cfg.lattice.disorder, cfg.lattice.seed, dim=3)
    ip = invasion_percolation_3d(r, n, cfg.fluids.ift)
    run = invaded(fields["final"]["saturation"])
    jaccard = jaccard_index(ip, run)
    assert jaccard >= 0.98, jaccard
    assert run.sum() > 150                                      # a real pattern, not the first few pores


# ------------------------------------------------------------------ tools on a 3D run
def test_info_and_plot_of_a_3d_run(coupled_runs, tmp_path):
    tmp, _ = coupled_runs
    info = run_cli(["info", str(tmp / "np1")])
    assert "10 x 10 x 10 pores" in info.stdout
    proc = run_cli(["plot", str(tmp / "np1"), "--out", str(tmp_path / "figs")])
    for name in ("midplanes.png", "p_in.png"):
        with open(tmp_path / "figs" / name, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    assert "mid-planes" in proc.stdout
