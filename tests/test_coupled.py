"""The hydro-mechanically coupled model: limits, the pore-opening effect, contact loss, ranks."""
import numpy as np
import pytest

from hmpnm_petsc.core.config import Config

from conftest import small_case

pytestmark = pytest.mark.mpi          # every test here runs the code under mpirun


def test_very_stiff_grains_reproduce_the_rigid_network(tmp_path):
    """docs/model.md section 11 trend 4: E* -> infinity is the rigid network."""
    rigid, _, _ = small_case(tmp_path, "rigid", ["lattice.n=20", "mechanics.enabled=false"])
    stiff, _, _ = small_case(tmp_path, "stiff", ["lattice.n=20", "mechanics.modulus=5e9"])
    assert len(stiff["p_in"]) == len(rigid["p_in"])
    np.testing.assert_allclose(stiff["p_in"], rigid["p_in"], rtol=1e-4)
    assert stiff["max_displacement"][-1] > 0 and rigid["max_displacement"][-1] == 0


@pytest.fixture(scope="module")
def reference_pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    soft = small_case(tmp, "soft", [], np_=2)                       # the paper's reference case
    stiff = small_case(tmp, "stiff", ["mechanics.modulus=5e6"], np_=2)
    return soft, stiff


def test_pore_opening_effect_reference_case(reference_pair):
    """docs/model.md section 11 trend 1: same P_in at the first step, lower in the soft medium later,
    and the throats next to the inlet widen."""
    (soft, fs, attrs), (stiff, _, _) = reference_pair
    # The reference case's numbers (docs/results.md), unchanged by the energy-minimising
    # solve and its kink cure at kappa = 0 (docs/model.md 14), here on 2 ranks.
    assert (len(soft["step"]), round(float(soft["p_in"][-1]), 3), round(float(soft["saturation"][-1]), 4)) == \
        (1236, 650.174, 0.5235)
    assert soft["p_in"][0] == pytest.approx(stiff["p_in"][0], rel=1e-6)

    def late_mean(s):
        return s["p_in"][s["time"] > 0.5 * s["time"][-1]].mean()
    assert late_mean(soft) < 0.98 * late_mean(stiff), (late_mean(soft), late_mean(stiff))
    n = Config.from_toml(attrs["config"]).lattice.n
    c = n // 2                                                       # inlet pores c-1, c
    dx = fs["final"]["aperture_x"] - fs["initial"]["aperture_x"]
    dy = fs["final"]["aperture_y"] - fs["initial"]["aperture_y"]
    inlet_throats = np.concatenate([dx[c - 1:c + 1, c - 2], dx[c - 1:c + 1, c], dy[c - 2, c - 1:c + 1],
                                    dy[c, c - 1:c + 1]])
    assert (inlet_throats > 0).all(), inlet_throats
    assert soft["max_displacement"][-1] > 10 * stiff["max_displacement"][-1]


@pytest.fixture(scope="module", params=[0.0, 1.0], ids=["kappa0", "kappa1"])
def open_contacts(tmp_path_factory, request):
    """Through the fracturing regime (sigma0 = 100 Pa, E* = 50 kPa: P_c / sigma0 = 1.8), with the
    floor k_min and with k_min / 10, for chains and for the shear-coupled plane."""
    tmp = tmp_path_factory.mktemp("open")
    base = ["lattice.n=24", "mechanics.confining_stress=100", "mechanics.modulus=50000",
            f"mechanics.shear_ratio={request.param}"]
    return (small_case(tmp, "k1", base), small_case(tmp, "k10", base + ["mechanics.k_min=1e-7"]))


def test_open_contacts_run_is_well_posed_and_converges_in_k_min(open_contacts):
    """k_min / 10 changes the saturation at percolation and the final P_in by less than 1 %."""
    (a, fa, _), (b, fb, _) = open_contacts
    assert a["n_open_contacts"].max() >= 20
    for series, fields in ((a, fa), (b, fb)):
        assert all(np.isfinite(v).all() for v in series.values())
        assert all(np.isfinite(v).all() for g in fields.values() for v in g.values())
    assert b["saturation"][-1] == pytest.approx(a["saturation"][-1], rel=1e-2)
    assert b["p_in"][-1] == pytest.approx(a["p_in"][-1], rel=1e-2)
    assert (fa["final"]["contraction_x"] <= 0).sum() + (fa["final"]["contraction_y"] <= 0).sum() \
        == a["n_open_contacts"][-1]
    r = np.concatenate([fa["final"]["aperture_x"].ravel(), fa["final"]["aperture_y"].ravel()])
    assert r.min() >= 0.01e-3 and r.max() <= 1e-3                   # [r_min, r_max] = [0.01 a, a]


@pytest.fixture(scope="module")
def coupled_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cpl")
    case = ["lattice.n=24", "lattice.seed=7", "output.every=20"]
    return {k: small_case(tmp, f"r{k}", case, np_=k) for k in (1, 2, 3)}


@pytest.mark.parametrize("k", [2, 3])
def test_coupled_series_agree_across_ranks(coupled_runs, k):
    s1, f1, _ = coupled_runs[1]
    sk, fk, _ = coupled_runs[k]
    np.testing.assert_array_equal(sk["step"], s1["step"])
    for key in ("p_in", "time", "saturation", "max_displacement", "mean_aperture_change",
                "max_aperture_change"):
        np.testing.assert_allclose(sk[key], s1[key], rtol=1e-7, atol=0, err_msg=key)
    np.testing.assert_array_equal(sk["n_open_contacts"], s1["n_open_contacts"])
    for name in ("displacement", "contraction_x", "contraction_y", "aperture_x", "aperture_y"):
        scale = np.abs(f1["final"][name]).max()
        np.testing.assert_allclose(fk["final"][name], f1["final"][name], rtol=0, atol=1e-7 * scale,
                                   err_msg=name)
    n = 24
    assert f1["final"]["displacement"].shape == (n + 1, n + 1, 2)
    assert f1["final"]["contraction_x"].shape == (n + 1, n)
    assert f1["final"]["contraction_y"].shape == (n, n + 1)
    # the fixed ring does not move
    u = f1["final"]["displacement"]
    assert np.abs(u[0]).max() == np.abs(u[-1]).max() == np.abs(u[:, 0]).max() == np.abs(u[:, -1]).max() == 0


def test_rigid_run_has_zero_mechanics_fields(tmp_path):
    s, f, _ = small_case(tmp_path, "rig", ["lattice.n=12", "mechanics.enabled=false"])
    for key in ("max_displacement", "mean_aperture_change", "max_aperture_change", "n_open_contacts",
                "mech_iterations"):
        assert (s[key] == 0).all()
    assert (f["final"]["displacement"] == 0).all() and (f["final"]["contraction_x"] == 0).all()


def test_batched_step_keeps_mass_and_saturation_at_percolation(reference_pair, tmp_path):
    """docs/model.md section 4: the batched step places many pores per step; the volume balance stays exact and
    the saturation at percolation of the reference case moves by less than 2 % against the event step."""
    (event, _, attrs), _ = reference_pair
    batched, _, battrs = small_case(tmp_path, "batched", ["run.step_rule=batched"], np_=2)
    cfg = Config.from_toml(battrs["config"])
    V, q = cfg.pore_volume, cfg.injection.rate
    np.testing.assert_allclose(batched["invaded_volume"], 4 * V + q * batched["time"], rtol=1e-9, atol=0)
    assert len(batched["step"]) < 0.3 * len(event["step"])
    assert batched["saturation"][-1] == pytest.approx(event["saturation"][-1], rel=0.02)
    assert np.diff(batched["n_full"]).max() > 1


BATCHED = ["lattice.n=24", "lattice.seed=2", "run.step_rule=batched", "run.batch_fraction=0.3"]


@pytest.fixture(scope="module")
def batched_one_rank(tmp_path_factory):
    """The batched case of the two tests below on one rank."""
    return small_case(tmp_path_factory.mktemp("batched"), "b1", BATCHED, np_=1)


def test_batched_step_rank_invariant(batched_one_rank, tmp_path):
    a, _, _ = batched_one_rank
    b, _, _ = small_case(tmp_path, "b3", BATCHED, np_=3)
    np.testing.assert_array_equal(a["n_full"], b["n_full"])
    np.testing.assert_allclose(b["p_in"], a["p_in"], rtol=1e-7)
    np.testing.assert_allclose(b["time"], a["time"], rtol=1e-7)


@pytest.mark.mpi
def test_capped_batched_step_fills_at_most_k_pores(batched_one_rank, tmp_path):
    """docs/model.md section 4, the capped batched step: no step fills more than run.batch_max_pores
    pores (theta alone fills more here), the volume balance stays exact, 1 and 2 ranks fill the same
    pores in the same steps, and a cap that never acts leaves the run bit for bit as it was."""
    free, _, _ = batched_one_rank
    idle, _, _ = small_case(tmp_path, "idle", BATCHED + ["run.batch_max_pores=100000"], np_=1)
    one, _, attrs = small_case(tmp_path, "k1", BATCHED + ["run.batch_max_pores=3"], np_=1)
    two, _, _ = small_case(tmp_path, "k2", BATCHED + ["run.batch_max_pores=3"], np_=2)
    assert np.diff(free["n_full"]).max() > 3
    assert np.diff(one["n_full"]).max() <= 3
    assert len(one["step"]) > len(free["step"])
    cfg = Config.from_toml(attrs["config"])
    np.testing.assert_allclose(one["invaded_volume"], 4 * cfg.pore_volume + cfg.injection.rate * one["time"],
                               rtol=1e-9, atol=0)
    np.testing.assert_array_equal(two["n_full"], one["n_full"])
    np.testing.assert_allclose(two["p_in"], one["p_in"], rtol=1e-7)
    for key in ("n_full", "p_in", "time", "max_displacement"):
        np.testing.assert_array_equal(idle[key], free[key])
