"""hmpnm sweep: many cases in one mpirun, each exactly the lone run, continued after a stop."""
import csv
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hmpnm_petsc.jobs import sweep_file, sweep_store

from conftest import ENV, MPIRUN, ROOT, read_run, run_cli

pytestmark = pytest.mark.mpi          # every sweep here runs under mpirun

BASE = os.path.join(ROOT, "runs", "reference.toml")


def _sweep_file(tmp_path, body, name="sweep.toml"):
    path = tmp_path / name
    path.write_text(f'base = "{BASE}"\n' + body)
    return path


def _sweep(path, out, np_, extra=(), check=True, timeout=600):
    cmd = MPIRUN + ["-n", str(np_), sys.executable, "-m", "hmpnm_petsc.cli", "sweep", str(path),
                    "--output", str(out), *extra]
    proc = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"sweep exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def _summary(out):
    with open(out / "summary.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _same_run(a, b):
    sa, fa, _ = read_run(a)
    sb, fb, _ = read_run(b)
    assert sorted(sa) == sorted(sb)
    for key in sa:
        if key != "wall_time":
            np.testing.assert_array_equal(sa[key], sb[key], err_msg=key)
    for group in fa:
        for name in fa[group]:
            np.testing.assert_array_equal(fa[group][name], fb[group][name], err_msg=f"{group}/{name}")


FOUR = '''seeds = [1, 2]
[set]
"lattice.n" = 16
"output.progress_seconds" = 0
[vary]
"fluids.mu_in" = [1e-3, 1e-2]
'''


@pytest.fixture(scope="module")
def four(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep4")
    path = _sweep_file(tmp, FOUR)
    proc = _sweep(path, tmp / "out", 2)
    return tmp, path, proc


def test_sweep_cases_equal_lone_runs(four):
    tmp, _, proc = four
    rows = _summary(tmp / "out")
    assert [r["status"] for r in rows] == ["finished"] * 4
    assert {(r["fluids.mu_in"], r["lattice.seed"]) for r in rows} == {(m, s) for m in ("0.001", "0.01") for s in "12"}
    for row in rows:
        lone = tmp / f"lone_{row['case']}"
        run_cli(["run", BASE, "--output", str(lone), "--set", "lattice.n=16", "--set", "output.progress_seconds=0",
                 "--set", f"fluids.mu_in={row['fluids.mu_in']}", "--set", f"lattice.seed={row['lattice.seed']}"])
        _same_run(lone, tmp / "out" / row["directory"])
        assert float(row["saturation_at_percolation"]) == read_run(lone)[0]["saturation"][-1]
    assert "sweep: 4/4 cases done (0 failed)" in proc.stdout


def test_second_call_reruns_nothing(four):
    tmp, path, _ = four
    files = sorted((tmp / "out" / "cases").glob("*/run.h5"))
    before = [f.stat().st_mtime_ns for f in files]
    summary = _summary(tmp / "out")
    proc = _sweep(path, tmp / "out", 2)
    assert [f.stat().st_mtime_ns for f in files] == before
    assert _summary(tmp / "out") == summary
    assert "sweep: 4/4 cases done" in proc.stdout


def test_info_groups_over_seeds(four):
    tmp, _, _ = four
    text = run_cli(["info", str(tmp / "out")]).stdout
    rows = _summary(tmp / "out")
    assert "4 cases, 4 finished" in text
    for mu in ("0.001", "0.01"):
        sats = [float(r["saturation_at_percolation"]) for r in rows if r["fluids.mu_in"] == mu]
        line = next(ln for ln in text.splitlines() if ln.startswith(mu + " "))
        assert f"{np.mean(sats):.4g} +- {np.std(sats, ddof=1):.2g}" in line


STOPPED = '''seeds = [1, 2]
[set]
"lattice.n" = 36
"output.progress_seconds" = 0
"checkpoint.every_steps" = 25
[vary]
"fluids.mu_in" = [1e-2]
"lattice.disorder" = [0.2, 0.3]
'''


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The four-case sweep that the stopped ones must end as, run once for both signals."""
    tmp = tmp_path_factory.mktemp("whole")
    path = _sweep_file(tmp, STOPPED)
    _sweep(path, tmp / "whole", 2)
    return tmp / "whole"


@pytest.mark.parametrize("signum", [signal.SIGUSR1, signal.SIGTERM], ids=["SIGUSR1", "SIGTERM"])
def test_stopped_sweep_continues_to_the_uninterrupted_summary(tmp_path, signum, uninterrupted):
    path = _sweep_file(tmp_path, STOPPED)
    cmd = MPIRUN + ["-n", "2", sys.executable, "-m", "hmpnm_petsc.cli", "sweep", str(path), "--output",
                    str(tmp_path / "cut")]
    # Its output to a file: a pipe nobody reads while the test waits could fill and stall the sweep.
    log = open(tmp_path / "cut.log", "w")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=log, stderr=subprocess.STDOUT, text=True)
    # Signal once a case has finished: the sweep is well under way.  Its status file, not its
    # progress line, which comes every 10 s only: the whole sweep can end within that.
    cases, deadline = sweep_file.load(str(path)).cases, time.monotonic() + 300
    while not any(sweep_store.read_status(str(tmp_path / "cut"), c).get("status") == "finished" for c in cases):
        assert proc.poll() is None and time.monotonic() < deadline, "the sweep ended before a case finished"
        time.sleep(0.05)
    proc.send_signal(signum)                      # what a batch system sends before the limit
    proc.wait(timeout=300)
    log.close()
    text = (tmp_path / "cut.log").read_text()
    # mpirun forwards both; it returns the ranks' 4 after SIGUSR1, its own 1 after SIGTERM (docs/running.md).
    assert proc.returncode == (4 if signum == signal.SIGUSR1 else 1), text
    assert "sweep stopped before its end" in text or signum == signal.SIGTERM, text
    states = [r["status"] for r in _summary(tmp_path / "cut")]
    assert "finished" in states and ("stopped" in states or "pending" in states), states
    _sweep(path, tmp_path / "cut", 2)
    whole, cut = _summary(uninterrupted), _summary(tmp_path / "cut")
    assert len(whole) == len(cut) == 4
    for a, b in zip(whole, cut):
        assert {k: v for k, v in a.items() if k != "wall_time"} == {k: v for k, v in b.items() if k != "wall_time"}
    for row in whole:
        _same_run(uninterrupted / row["directory"], tmp_path / "cut" / row["directory"])


def test_failing_case_does_not_stop_the_others(tmp_path):
    body = '''[set]
"lattice.n" = 12
"output.progress_seconds" = 0
[vary]
"solver.max_active_set_iterations" = [1, 100]
"lattice.seed" = [3, 4]
'''
    proc = _sweep(_sweep_file(tmp_path, body), tmp_path / "out", 2, check=False)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    rows = _summary(tmp_path / "out")
    states = {r["solver.max_active_set_iterations"] + "/" + r["lattice.seed"]: r["status"] for r in rows}
    assert states["100/3"] == states["100/4"] == "finished"
    failed = [r for r in rows if r["status"] == "failed"]
    assert failed and all(r["solver.max_active_set_iterations"] == "1" for r in failed)
    import json
    status = json.loads((tmp_path / "out" / failed[0]["directory"] / "status.json").read_text())
    assert status["exit"] == 3 and "flow active set failed" in status["message"]


@pytest.mark.parametrize("body,message", [
    ('bogus = 1\n', "unknown key 'bogus'"),
    ('[vary]\n"fluids.mu_in" = 1e-3\n', "must be a non-empty list"),
    ('zip = true\n[vary]\n"fluids.mu_in" = [1e-3, 1e-2]\n"lattice.seed" = [1]\n', "lists of one length"),
    ('[vary]\n"fluids.mu_in" = [1e-3, -1.0]\n', "fluids.mu_in must be > 0"),
    ('[vary]\nmu_in = [1e-3]\n', 'must be a quoted "section.key"'),
    ('[set]\n"lattice.nn" = 3\n', "unknown key lattice.nn"),
    ('ranks_per_case = 2\n', "cannot be split into groups"),
    ('seeds = [1]\n[set]\n"lattice.seed" = 2\n', "either as 'seeds' or as lattice.seed"),
])
def test_bad_sweep_files_exit_2_with_one_line(tmp_path, body, message):
    proc = _sweep(_sweep_file(tmp_path, body), tmp_path / "out", 3, check=False, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("hmpnm")]
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out" / "cases").exists()


def test_missing_base_is_refused(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('base = "nowhere.toml"\n')
    proc = _sweep(path, tmp_path / "out", 2, check=False, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("base run file not found") == 1


def test_two_rank_cases_on_four_ranks(tmp_path):
    body = '''ranks_per_case = 2
[set]
"lattice.n" = 20
"output.progress_seconds" = 0
[vary]
"lattice.seed" = [5, 6]
'''
    _sweep(_sweep_file(tmp_path, body), tmp_path / "out", 4)
    for row in _summary(tmp_path / "out"):
        assert row["status"] == "finished"
        lone = tmp_path / f"lone{row['lattice.seed']}"
        run_cli(["run", BASE, "--output", str(lone), "--set", "lattice.n=20", "--set", "output.progress_seconds=0",
                 "--set", f"lattice.seed={row['lattice.seed']}"], np_=2)
        _same_run(lone, tmp_path / "out" / row["directory"])
        assert read_run(lone)[2]["n_ranks"] == read_run(tmp_path / "out" / row["directory"])[2]["n_ranks"] == 2


def test_3d_sweep_cases_equal_lone_runs(tmp_path):
    """A sweep of cubic-lattice cases (docs/model.md 13), two 1-rank groups under 2 ranks: every
    case is its lone run bit for bit, and `hmpnm info` groups it."""
    path = _sweep_file(tmp_path, '''[set]
"lattice.n" = 8
"lattice.dim" = 3
"output.progress_seconds" = 0
[vary]
"mechanics.modulus" = [5e4, 5e6]
''')
    _sweep(path, tmp_path / "out", 2)
    rows = _summary(tmp_path / "out")
    assert [r["status"] for r in rows] == ["finished"] * 2
    for row in rows:
        lone = tmp_path / f"lone_{row['case']}"
        run_cli(["run", BASE, "--output", str(lone), "--set", "lattice.n=8", "--set", "lattice.dim=3",
                 "--set", "output.progress_seconds=0", "--set", f"mechanics.modulus={row['mechanics.modulus']}"])
        _same_run(lone, tmp_path / "out" / row["directory"])
        assert read_run(lone)[1]["final"]["saturation"].shape == (8, 8, 8)
    info = run_cli(["info", str(tmp_path / "out")])
    assert info.returncode == 0 and "mechanics.modulus" in info.stdout


def test_case_names_are_short_and_old_sweeps_go_on(tmp_path):
    """Floats in case names: the fewest digits that tell a key's values apart, not repr; a sweep
    whose case directories have the former (repr) names keeps using them."""
    path = tmp_path / "names.toml"
    path.write_text(f'base = "{os.path.join(ROOT, "runs", "reference.toml")}"\n[vary]\n'
                    '"injection.rate" = [2.9491199999999997e-08, 2.9491199999999997e-07, 1e-06]\n'
                    '"mechanics.confining_stress" = [50.0, 55.5]\n')
    sweep = sweep_file.load(str(path))
    names = [c.name for c in sweep.cases]
    assert names[0] == "000_rate=2.95e-08_confining_stress=50"
    assert names[1] == "001_rate=2.95e-08_confining_stress=55.5"
    assert names[4] == "004_rate=1e-06_confining_stress=50" and len(set(names)) == 6
    former = sweep.cases[0].former
    assert former == "000_rate=2.9491199999999997e-08_confining_stress=50.0"
    out = str(tmp_path / "out")
    assert sweep_store.case_dir(out, sweep.cases[0]).endswith(names[0])
    os.makedirs(os.path.join(out, "cases", former))
    assert sweep_store.case_dir(out, sweep.cases[0]) == os.path.join(out, "cases", former)
