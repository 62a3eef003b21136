"""The solver machinery behind the speed: fixed-pattern fills, chain subdomains, preconditioner reuse."""
import json
import re
import subprocess
import sys

import numpy as np
import pytest
from petsc4py import PETSc

from hmpnm_petsc.solvers import flow
from hmpnm_petsc.core.config import Config, ConfigError
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.solvers.fixed_pattern import FixedPattern
from hmpnm_petsc.jobs.controller import Controller
from hmpnm_petsc.solvers.simulation import Simulation

from conftest import ENV, ROOT, run_cli, run_mpi_script


def test_fixed_pattern_fill_matches_dense():
    """Unsorted slots, rows lacking slots and a slot of a single row land where they belong."""
    rng = np.random.default_rng(3)
    nrow, width = 9, 4
    cols = np.full((nrow, width), -1, dtype=np.int64)
    for r in range(nrow):
        k = rng.integers(1, width)                          # slots 0..k-1 used, in random order
        cols[r, :k] = rng.permutation(nrow)[:k]
    cols[4, :3] = [7, 2, 5]
    cols[4, 3] = 0                                           # slot 3 on this one row only
    cols[4, 3] = next(c for c in range(nrow) if c not in cols[4, :3])
    pat = FixedPattern(PETSc.COMM_SELF, cols, nrow)
    for trial in range(2):                                   # refills overwrite every entry
        values = [rng.standard_normal(nrow) for _ in range(width)]
        few = [k for k in range(width) if (cols[:, k] >= 0).sum() <= nrow // 2]
        given = [v[cols[:, k] >= 0] if k in few else v for k, v in enumerate(values)]
        pat.fill(given)
        want = np.zeros((nrow, nrow))
        for r in range(nrow):
            for k in range(width):
                if cols[r, k] >= 0:
                    want[r, cols[r, k]] = values[k][r]
        got = np.array([[pat.mat.getValue(r, c) for c in range(nrow)] for r in range(nrow)])
        np.testing.assert_array_equal(got, want)


def _spd_known(mat):
    """MatIsSPDKnown (which petsc4py 3.18 does not wrap): (set, flag)."""
    import ctypes
    from hmpnm_petsc.solvers.libpetsc import libpetsc
    lib = libpetsc()
    known, flag = ctypes.c_int(0), ctypes.c_int(0)       # PetscBool is an int-sized enum
    assert lib.MatIsSPDKnown(ctypes.c_void_p(mat.handle), ctypes.byref(known), ctypes.byref(flag)) == 0
    return bool(known.value), bool(flag.value)


def test_symmetry_and_spd_survive_every_assembly():
    """The flow matrix and the mechanics Jacobian stay known symmetric and SPD after many refills
    along a coupled run: PETSc drops both flags at an assembly unless they are eternal."""
    sim = _run([], 30)[0].sim
    for mat in (sim.flow.mat, sim.mechanics.J):
        assert mat.isAssembled()
        assert mat.isSymmetricKnown() == (True, True)
        assert _spd_known(mat) == (True, True)


@pytest.mark.mpi
@pytest.mark.parametrize("np_", [1, 2, 3])
def test_direct_fill_is_setvaluescsr(np_):
    """Writing PETSc's value arrays directly (aij_values.py) gives the matrix setValuesCSR gives,
    on every rank, and kept SOR and Jacobi preconditioners see each refill (the matrix's state
    advances): the same CG iterations and solutions as the setValuesCSR path."""
    out = json.loads(run_mpi_script("direct_fill_case.py", [13], np_).stdout.strip().splitlines()[-1])
    assert out["direct_ranks"] == np_
    assert out["diff"] == 0.0
    for copy in ("direct", "runs"):                          # masked copy, slice copies of runs
        assert out["its"][copy] == out["its"]["plain"] and min(out["its"]["plain"]) > 3
        assert out["norms"][copy] == out["norms"]["plain"]
    assert len(set(out["norms"]["plain"])) == 6              # the refills did change the matrix


@pytest.mark.mpi
@pytest.mark.parametrize("np_", [2, 3, 4])
def test_chain_subdomains_hold_whole_chains_and_solve_exactly(np_):
    """Every unknown in exactly one subdomain, every chain on one rank, and so one CG iteration
    per Newton step even where the decomposition cuts the chains (block Jacobi needed ~10)."""
    out = json.loads(run_mpi_script("chain_case.py", [13], np_).stdout.strip().splitlines()[-1])
    assert out["covered"] == out["n_unknowns"] and out["max_owners"] == 1
    assert out["max_ranks_per_chain"] == 1
    assert max(out["sizes"]) <= 1.5 * min(out["sizes"])      # chains shared out evenly
    assert out["newton"] >= 2 and out["ksp"] == out["newton"]


@pytest.mark.mpi
@pytest.mark.parametrize("np_, dim, n", [(2, 2, 13), (3, 2, 13), (4, 2, 13), (2, 3, 9), (4, 3, 9)])
def test_chain_solver_is_exact_across_ranks(np_, dim, n):
    """The partitioned chain elimination (the default on > 1 rank) gives the displacement of the
    whole-chain Schwarz solve, with one CG iteration per Newton step on any process grid."""
    out = json.loads(run_mpi_script("chain_solver_case.py", [n, dim], np_).stdout.strip().splitlines()[-1])
    assert out["scale"] > 1e-5                                  # the load moved the grains
    assert out["diff"] <= 1e-12 * out["scale"]
    assert out["newton"] == out["newton_asm"] >= 2
    assert out["ksp"] == out["newton"] and out["ksp_asm"] == out["newton_asm"]
    assert max(out["procs"]) > 1


@pytest.mark.mpi
@pytest.mark.parametrize("np_", [2, 3])
def test_chain_solver_failure_on_one_rank_stops_every_rank(np_):
    """A stiffness that is not positive definite on one rank only: no rank stops alone in the
    set-up (the others would hang in the transposes); the result is NaN in CG's global dot product
    on every rank; and every rank raises the same SolverError, naming the step being solved, both
    when asked after the set-up and at the end of a whole mechanics solve."""
    proc = run_mpi_script("chain_failure_case.py", [9], np_, timeout=120)
    lines = json.loads(proc.stdout.strip().splitlines()[-1])
    assert sorted(r["rank"] for r in lines) == list(range(np_))
    assert all(r["alone"]["nan"] for r in lines)
    for way, step in (("alone", 7), ("solve", 3)):
        assert all(r[way]["raised"] and r[way]["step"] == step for r in lines), lines
        assert len({r[way]["message"] for r in lines}) == 1
        assert f"step {step}: stiffness not positive definite" in lines[0][way]["message"], lines[0][way]

@pytest.mark.mpi
@pytest.mark.parametrize("np_, dim, n", [(1, 2, 24), (2, 2, 24), (3, 2, 24), (1, 3, 10), (2, 3, 10)])
def test_assembly_of_changed_rows_is_the_whole_assembly(np_, dim, n):
    """Within a step only the rows at the throats that opened or closed are assembled again: the
    CSR values, PETSc's matrix and the right-hand side equal a whole assembly bit for bit, for open
    sets that add and drop throats (the super-node's own throats among them, on the initial state),
    with one whole assembly per classification."""
    out = json.loads(run_mpi_script("incremental_assembly_case.py", [n, dim], np_).stdout.strip().splitlines()[-1])
    assert out["whole_assemblies"] == 2
    assert all(s["values"] and s["matrix"] and s["rhs"] for s in out["sets"])
    changed = [s["changed_entries"] for s in out["sets"]]
    assert changed[2] == changed[8] == 0 and min(changed[1:2] + changed[3:8] + changed[9:]) > 0

def _run(overrides, steps):
    cfg = Config.load(None, ["lattice.n=24", "lattice.seed=5", "output.progress_seconds=0"] + overrides)
    controller = Controller(Simulation(cfg, Lattice(cfg)))
    solves = 0
    for _ in range(steps):
        controller.run(steps=1)
        solves += controller.sim.last_flow.active_set_iterations
    return controller, solves


@pytest.mark.parametrize("pc", ["gamg", "ml"])
def test_reused_preconditioner_gives_the_same_run(pc):
    """Keeping the preconditioner of an older matrix changes the CG path, not the answer."""
    if not PETSc.Sys.hasExternalPackage(pc) and pc != "gamg":
        pytest.skip(f"PETSc without {pc}")
    fresh, solves = _run([f"solver.flow_pc={pc}", "solver.flow_pc_rebuild=0"], 150)
    kept, _ = _run([f"solver.flow_pc={pc}"], 150)
    assert fresh.sim.flow.pc_setups == solves                 # rebuild=0: a set-up at every solve
    assert kept.sim.flow.pc_setups <= 0.05 * solves
    for key in ("n_full", "n_trapped"):
        np.testing.assert_array_equal(kept.series[key], fresh.series[key])
    for key in ("p_in", "time", "max_displacement"):
        np.testing.assert_allclose(kept.series[key], fresh.series[key], rtol=1e-8, err_msg=key)


@pytest.mark.parametrize("rule", ["event", "batched"])
def test_loose_tolerance_schedule_changes_the_path_not_the_answer(rule):
    """The loose solves only find the open set; the accepted one is solved and checked at the full
    tolerance (docs/model.md section 3, Inexact active set).  So the batched step's schedule (a first
    loose rtol that tightens with each loose solve), the default fixed loose rtol and no loose solves
    at all give the same run, along different paths."""
    runs = {name: _run([f"run.step_rule={rule}"] + sets, 120) for name, sets in (
        ("schedule", ["solver.flow_inexact_rtol=5e-4", "solver.flow_inexact_factor=0.4"]),
        ("tightening", ["solver.flow_inexact_factor=0.4"]),
        ("fixed", []),
        ("exact", ["solver.flow_inexact_rtol=0"]))}
    ref = runs["exact"][0].series
    for name in ("schedule", "tightening", "fixed"):
        series = runs[name][0].series
        for key in ("n_full", "n_trapped"):
            np.testing.assert_array_equal(series[key], ref[key], err_msg=f"{name} {key}")
        for key in ("p_in", "time", "max_displacement"):
            np.testing.assert_allclose(series[key], ref[key], rtol=1e-8, err_msg=f"{name} {key}")
        assert max(abs(np.asarray(series["flux_rescale"]) - 1)) < 1e-9
    # The three took different paths: the options reach the search.
    cg = {name: sum(c.series["flow_iterations"]) for name, (c, _) in runs.items()}
    assert len(set(cg.values())) == 4, cg


@pytest.mark.parametrize("full", [1e-6, 1e-4])       # the second loose solve's 1e-5 above and below the floor
def test_loose_tolerance_tightens_with_each_loose_solve(tmp_path, full):
    """-flow_active_set_monitor names the tolerance each solve ran at: the n-th loose solve of a step
    at flow_inexact_rtol x factor^n, from the first again at the next step, never below flow_rtol."""
    proc = run_cli(["run", f"{ROOT}/runs/reference.toml", "--output", str(tmp_path / "o"), "--set", "lattice.n=16",
                    "--set", "run.max_steps=4", "--set", "solver.flow_inexact_rtol=1e-3",
                    "--set", "solver.flow_inexact_factor=0.01", "--set", f"solver.flow_rtol={full:g}",
                    "-flow_active_set_monitor"])
    loose = re.findall(r"step (\d+) solve (\d+) \(loose tolerance ([0-9.e+-]+)\)", proc.stdout)
    assert loose, proc.stdout
    by_step = {}
    for step, solve, rtol in loose:
        by_step.setdefault(int(step), []).append(rtol)
    for rtols in by_step.values():
        assert rtols == [f"{max(1e-3 * 0.01 ** k, full):.1e}" for k in range(len(rtols))], by_step
    assert any(len(r) >= 2 for r in by_step.values()), by_step


def test_flow_pc_choice(monkeypatch):
    from hmpnm_petsc.solvers import pressure_ksp
    assert flow.resolve_pc("gamg") == "gamg"
    with pytest.raises(ConfigError, match="solver.flow_pc"):
        Config.load(None, ["solver.flow_pc=amg"])
    with pytest.raises(ConfigError, match="solver.flow_pc_rebuild"):
        Config.load(None, ["solver.flow_pc_rebuild=0.5"])
    monkeypatch.setattr(pressure_ksp, "_petsc_has", lambda package: False)
    assert flow.resolve_pc("auto") == "gamg"                  # no ML: fall back to GAMG
    with pytest.raises(ConfigError, match="built without ml"):
        flow.resolve_pc("ml")


def test_stale_preconditioner_is_rebuilt_when_a_solve_fails():
    """A solve with the kept preconditioner that fails is retried once with a fresh one."""
    sim = _run(["mechanics.enabled=false"], 20)[0].sim
    r = sim.lat.throats(sim.state.r)
    r[:, : sim.lat.nx // 2] *= 3.0            # conductances x 81 on half the lattice: the old PC fits badly
    sim.state.r.assemble()
    sim.flow.ksp.setTolerances(max_it=12)     # a fresh ML preconditioner needs ~10-15 iterations here
    before = sim.flow.pc_setups
    sim.step()                                 # raised SolverError (DIVERGED_ITS) without the retry
    assert sim.flow.pc_setups > before
    assert abs(sim.last_flow.flux_rescale - 1) < 1e-9


def test_missing_pc_package_is_an_input_error(tmp_path):
    """solver.flow_pc names a package this PETSc lacks: exit 2, one message, nothing written."""
    out = tmp_path / "o"
    code = ("import hmpnm_petsc.solvers.pressure_ksp as f; f._petsc_has = lambda package: False\n"
            "from hmpnm_petsc.cli import main\n"
            f"raise SystemExit(main(['run', 'runs/reference.toml', '--set', 'lattice.n=8', "
            f"'--set', 'solver.flow_pc=ml', '--output', {str(out)!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ENV, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stderr.count("solver.flow_pc = 'ml': this PETSc was built without ml") == 1
    assert "Traceback" not in proc.stderr
    assert not out.exists()
