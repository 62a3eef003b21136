"""Parallel correctness: the same answer on 1, 2 and 3 ranks (3 gives an uneven decomposition)."""
import json

import numpy as np
import pytest

from conftest import run_cli, run_mpi_script, small_case

pytestmark = pytest.mark.mpi          # every test here runs the code under mpirun

CASE = ["lattice.n=24", "lattice.seed=5", "mechanics.enabled=false"]   # rigid lattice


@pytest.mark.parametrize("np_", [1, 2, 3])
def test_combined_reduction(np_):
    """One Allreduce of packed sums and maxima gives the sums and maxima of the values gathered from
    every rank; on 1 and 2 ranks each sum is bit for bit the scalar allreduce it replaced (a + b is
    b + a), so fusing reductions left runs unchanged; minima, flags, counts and NaN go through it."""
    out = json.loads(run_mpi_script("reductions_case.py", [], np_).stdout.strip().splitlines()[-1])
    for name, c in out["checks"].items():
        assert c["sums_close"] and c["maxima_exact"] and all(c["shapes"]), (name, c)
        if np_ <= 2:
            assert c["sums_as_scalars"], (name, c)
    assert all(out["ok"].values()), out["ok"]


def test_one_reduction_per_pressure_solve():
    """Once the front has left the inlet block, a pressure solve makes one project reduction per
    active-set iteration (its comparison of sets, which also sums P_in, and the last one the inflows)
    plus one per step (the super-node's external throats with the check that the guess opens a
    throat), on 2 and 3 ranks alike: the step's flags come from the step before, which filled a
    pore (every event step does).  The code before made three per iteration.  A step ended by a
    cycle's union (no comparison after its last solve) sums the inflows on their own.  The P_in of
    every measured step agrees with the serial run's."""
    out = {k: json.loads(run_mpi_script("flow_reductions_case.py", [24, 60, 20], k).stdout.strip().splitlines()[-1])
           for k in (1, 2, 3)}
    serial = out[1]["rows"]
    assert len(serial) == 20 and all(r["collectives"] == 0 for r in serial)     # one rank: no MPI calls
    for k in (2, 3):
        rows = out[k]["rows"]
        assert [r["solves"] for r in rows] == [r["solves"] for r in serial]
        assert sum(r["solves"] for r in rows) > 40          # several iterations per step: the count is tested
        for r, s in zip(rows, serial):
            assert r["collectives"] == r["solves"] + 1 + r["cycled"], (k, r)
            assert abs(r["p_in"] - s["p_in"]) <= 1e-8 * s["p_in"], (k, r, s)


@pytest.mark.parametrize("np_", [2, 3])
def test_line_search_reuses_the_pre_checks_energy(np_):
    """Where the segment search (the line search's pre-check) keeps the Newton direction, PETSc's
    bt line search tries the same X - Y first: its energy there is the pre-check's, so each kept
    direction spares one reduction, and the run is the same bit for bit as with the reduction."""
    out = json.loads(run_mpi_script("energy_reductions_case.py", [24, 60], np_).stdout.strip().splitlines()[-1])
    reuse, reduce = out["reuse"], out["reduce"]
    assert out["same"]
    assert reuse["newton"] == reduce["newton"] and reuse["max_open"] > 0
    assert 0 < reuse["kept"] < reuse["newton"]      # both paths of the pre-check were taken
    assert reduce["collectives"] - reuse["collectives"] == reuse["kept"]


@pytest.mark.parametrize("np_", [2, 3])
def test_batched_step_synchronises_only_with_its_solvers(np_):
    """A batched step with mechanics makes no gather of fill times of its own (the pressure solve's
    last comparison carries them; only a search ended by a cycle's union gathers them apart), labels
    the trapped set with the series row's reduction, and its invasion, trapping and pressure
    assembly make no PETSc reduction (about 10 per step before)."""
    out = json.loads(run_mpi_script("step_collectives_case.py", [32, 40, 30], np_).stdout.strip().splitlines()[-1])
    assert not out["percolated"] and out["multi_pore_steps"] >= 20, out
    assert out["calls"]["gather_fill_times"] == out["cycled"], out
    assert out["calls"]["find_trapped"] == 0, out
    assert all(v == 0 for v in out["reductions"].values()), out


@pytest.mark.parametrize("np_", [2, 3])
def test_loose_tolerance_schedule_agrees_across_ranks(tmp_path, np_):
    """The batched step with the tightening loose solves (docs/model.md section 3): every rank
    solves at the same tolerance at the same point of the search, so a run on 2 and 3 ranks takes
    the steps of the 1-rank run and ends in the same state (the coupled physics, with mechanics)."""
    sets = ["lattice.n=32", "lattice.seed=3", "run.step_rule=batched", "solver.flow_inexact_rtol=5e-4",
            "solver.flow_inexact_factor=0.4"]
    s1, f1, a1 = small_case(tmp_path, "r1", sets, np_=1)
    sk, fk, ak = small_case(tmp_path, "rk", sets, np_=np_)
    assert bool(a1["percolated"]) and bool(ak["percolated"]) and ak["n_ranks"] == np_
    for key in ("step", "n_full", "n_trapped"):
        np.testing.assert_array_equal(sk[key], s1[key], err_msg=key)
    for key in ("p_in", "time", "saturation", "max_displacement"):
        np.testing.assert_allclose(sk[key], s1[key], rtol=1e-8, atol=0, err_msg=key)
    np.testing.assert_array_equal(fk["final"]["saturation"] == 1.0, f1["final"]["saturation"] == 1.0)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("par")
    return {k: small_case(tmp, f"r{k}", CASE, np_=k) for k in (1, 2, 3)}


@pytest.mark.parametrize("k", [2, 3])
def test_series_agree_across_ranks(runs, k):
    s1, f1, a1 = runs[1]
    sk, fk, ak = runs[k]
    assert ak["n_ranks"] == k and a1["n_ranks"] == 1
    assert len(sk["step"]) == len(s1["step"]) and bool(ak["percolated"]) and bool(a1["percolated"])
    np.testing.assert_array_equal(sk["step"], s1["step"])
    for key in ("p_in", "time", "invaded_volume", "saturation"):
        np.testing.assert_allclose(sk[key], s1[key], rtol=1e-8, atol=0, err_msg=key)
    for key in ("n_full", "n_trapped"):
        np.testing.assert_array_equal(sk[key], s1[key], err_msg=key)
    np.testing.assert_array_equal(fk["final"]["saturation"] == 1.0, f1["final"]["saturation"] == 1.0)
    np.testing.assert_allclose(fk["final"]["pressure"], f1["final"]["pressure"], rtol=0,
                               atol=1e-8 * s1["p_in"].max())


@pytest.mark.parametrize("k", [2, 3])
def test_apertures_independent_of_ranks_and_reproducible(runs, k):
    s1, f1, _ = runs[1]
    sk, fk, _ = runs[k]
    for name in ("aperture_x", "aperture_y"):
        np.testing.assert_array_equal(fk["initial"][name], f1["initial"][name])
    # Anyone can regenerate the network with one line of numpy (docs/model.md).
    n, a, lam, seed = 24, 1e-3, 0.3, 5
    u = np.random.Generator(np.random.Philox(key=seed)).random(2 * n * (n - 1))
    r = 0.5 * a * (1 + lam * (2 * u - 1))
    np.testing.assert_array_equal(f1["initial"]["aperture_x"], r[:n * (n - 1)].reshape(n, n - 1))
    np.testing.assert_array_equal(f1["initial"]["aperture_y"], r[n * (n - 1):].reshape(n - 1, n))


@pytest.mark.parametrize("np_, n, dim", [(1, 40, 2), (2, 40, 2), (3, 40, 2), (4, 40, 2), (3, 12, 3)])
def test_trapped_clusters_match_a_serial_labelling(np_, n, dim):
    """find_trapped joins components across rank edges in one collective: on random masks near the
    percolation threshold and along a serpentine channel that crosses every rank edge (open to the
    outlet through one gap, then sealed), the gathered trapped set is that of scipy.ndimage's
    labelling of the whole lattice, pore for pore.  Labelled from shares gathered with a reduction
    (the series row's), the same set, and every rank has the global count of trapped pores."""
    out = json.loads(run_mpi_script("trapped_clusters_case.py", [n, dim], np_).stdout.strip().splitlines()[-1])
    assert all(case["differ"] == 0 for case in out), out
    assert all(case["shares_agree"] and case["counts"] == [case["trapped"]] * np_ for case in out), out
    assert min(case["trapped"] for case in out[:5]) > 0
    if dim == 2:
        assert out[5]["trapped"] == 0 and out[6]["trapped"] > 0.4 * n * n, out[5:]


@pytest.mark.parametrize("np_", [1, 2, 3])
def test_batch_totals_from_the_gathered_pores(np_):
    """A batched step that fills more than one pore needs no reduction of its own: the volume it
    places, the pores it fills and whether it reaches the outlet follow from the pores gathered for
    the fill-time threshold.  Against the whole lattice filled serially: the same counts and outlet
    flags, the volume to round-off, bit for bit the same on every rank.  The pores gathered from the
    inflows before their rescaling (by the pressure solve's last comparison) are bit for bit those
    gathered after it, the first to fill included."""
    out = json.loads(run_mpi_script("batch_totals_case.py", [40], np_).stdout.strip().splitlines()[-1])
    for case in out:
        assert case["count"] == case["ref_count"] and case["outlet"] == case["ref_outlet"], case
        assert case["rel"] < 1e-14 and case["ranks_agree"], case
        assert case["shares_equal"] and case["first"][1] >= 0, case
    assert [case["outlet"] for case in out] == [False] * 4 + [True] * 2
    assert out[3]["count"] > 100


@pytest.mark.parametrize("np_", [1, 3])
def test_enclosed_cluster_is_trapped(np_):
    out = json.loads(run_mpi_script("trapping_case.py", [], np_).stdout.strip().splitlines()[-1])
    assert out["n_trapped"] == 4 and out["wrong"] == 0 and out["trapped_series"] == 4
    assert out["frozen_ok"] and out["finite"] and out["p_in"] > 0
    assert out["inflow_total"] == pytest.approx(out["q"], rel=1e-12)
    assert abs(out["flux_rescale"] - 1) < 1e-9          # the solve itself conserves mass


def test_trapped_p_in_same_on_1_and_3_ranks():
    a = json.loads(run_mpi_script("trapping_case.py", [], 1).stdout.strip().splitlines()[-1])
    b = json.loads(run_mpi_script("trapping_case.py", [], 3).stdout.strip().splitlines()[-1])
    assert b["p_in"] == pytest.approx(a["p_in"], rel=1e-9)


@pytest.mark.parametrize("np_", [1, 2])
@pytest.mark.parametrize("option,message", [
    ("-flow_ksp_max_it", "flow KSP failed at step 1: DIVERGED_MAX_IT"),
    ("-mech_snes_max_it", "mechanics SNES failed at step 1: DIVERGED_MAX_IT")])
def test_solver_failure_exits_3_and_keeps_output(tmp_path, np_, option, message):
    out = tmp_path / "fail"
    proc = run_cli(["run", "runs/reference.toml", "--output", str(out), "--set", "lattice.n=12",
                    "--set", "output.progress_seconds=0", option, "1"], np_=np_, check=False)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert proc.stderr.count(message) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    import h5py
    with h5py.File(out / "run.h5", "r") as h5:          # closed properly: readable, nothing percolated
        assert not h5.attrs["percolated"] and len(h5["series/step"]) == 0
        assert "fields/initial/aperture_x" in h5 and "fields/final" not in h5
