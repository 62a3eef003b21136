"""The command line as a user meets it: PETSc's own options reach PETSc, solver defaults never leak,
and a second run never destroys or corrupts the first (issue: real clients and hard faults)."""
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from conftest import ENV, MPIRUN, ROOT, read_run, run_cli

REF = os.path.join(ROOT, "runs", "reference.toml")
SMALL = ["--set", "lattice.n=12", "--set", "output.progress_seconds=0"]


def _one_error_line(proc):
    """The one line hmpnm printed (mpirun adds its own banner when a rank exits non-zero)."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("hmpnm")]
    assert len(lines) == 1 and lines[0].startswith("hmpnm: error: "), proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    return lines[0]


# ------------------------------------------------------------------ PETSc's own options
@pytest.mark.parametrize("np_", [1, pytest.param(2, marks=pytest.mark.mpi)])
def test_options_left_reaches_petsc(tmp_path, np_):
    out = tmp_path / "run"
    proc = run_cli(["run", REF, "--output", str(out), *SMALL, "-options_left",
                    "-flow_ksp_rtol", "1e-12", "-mech_snes_max_it", "50", "-bogus_option", "3"],
                   np_=np_, timeout=120)
    text = proc.stdout + proc.stderr
    assert "There is one unused database option" in text, text
    assert "Option left: name:-bogus_option value: 3" in text
    assert "name:-flow_" not in text and "name:-mech_" not in text     # ours are all used, none leaked in
    assert (out / "run.h5").is_file()
    assert not any(p.name.startswith("ptions") for p in tmp_path.iterdir())
    assert not os.path.exists(os.path.join(ROOT, "ptions_left"))


def test_options_file_reaches_petsc(tmp_path):
    opts = tmp_path / "solver.opts"
    opts.write_text("-flow_pc_type gamg\n-mech_snes_max_it 60\n")
    out = tmp_path / "run"
    proc = run_cli(["run", REF, "--output", str(out), *SMALL, "-options_file", str(opts), "-options_left"],
                   timeout=120)
    assert "pressure PC gamg" in proc.stdout, proc.stdout
    assert "There are no unused options." in proc.stdout + proc.stderr
    assert read_run(out)[2]["percolated"]


@pytest.mark.parametrize("np_", [1, pytest.param(2, marks=pytest.mark.mpi)])
def test_help_lists_the_solver_options_and_runs_nothing(tmp_path, np_):
    out = tmp_path / "never"
    proc = run_cli(["run", REF, "--output", str(out), "-help"], np_=np_, timeout=120)
    for option in ("-flow_ksp_type", "-flow_pc_type", "-flow_ksp_rtol", "-mech_snes_type", "-mech_ksp_type",
                   "-mech_snes_atol"):
        assert option in proc.stdout, option
    assert proc.stdout.count("nothing was run") == 1
    assert not out.exists()


def test_abbreviations_and_short_aliases_are_not_hmpnm_options(tmp_path):
    proc = run_cli(["run", REF, "--out", str(tmp_path / "x"), *SMALL], check=False, timeout=60)
    assert proc.returncode == 2 and "unrecognized arguments: --out" in proc.stderr
    assert not (tmp_path / "x").exists()
    for words, message in ((["-output", str(tmp_path / "y")], "hmpnm's own options have two dashes: --output"),
                           (["-flow_ksp_monitor", REF], "put the CONFIG file before the PETSc options")):
        proc = run_cli(["run", *words, *SMALL], check=False, timeout=60)
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
    assert not (tmp_path / "y").exists()
    from hmpnm_petsc.cli import split_arguments
    own, petsc = split_arguments("run", ["c.toml", "--set", "lattice.n=8", "-o", "x", "-options_left",
                                         "-log_view", ":log.txt", "-flow_ksp_rtol", "-1", "--output=d",
                                         "-help", "--overwrite"])
    assert own == ["c.toml", "--set=lattice.n=8", "--output=d", "--overwrite"]
    assert petsc == ["-o", "x", "-options_left", "-log_view", ":log.txt", "-flow_ksp_rtol", "-1", "-help"]


def _options_case(args):
    cmd = [sys.executable, os.path.join(ROOT, "tests", "mpi", "options_case.py"), *args]
    proc = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][0][7:])


def test_solver_defaults_never_leak_and_the_users_options_win():
    plain = _options_case([])
    for case in plain["cases"]:          # after each solver, the database holds none of our defaults
        assert case["keys"] == [], case
        assert case["smoother"] == "richardson" and case["mech_sub_pc"] == "ilu"
    user = ["-flow_pc_ml_maxCoarseSize", "10", "-flow_mg_levels_ksp_type", "chebyshev", "-mech_sub_pc_type", "lu"]
    mine = _options_case(user)
    expected = ["flow_mg_levels_ksp_type", "flow_pc_ml_maxCoarseSize", "mech_sub_pc_type"]
    assert mine["before"] == expected
    for case, default in zip(mine["cases"], plain["cases"]):
        assert case["keys"] == expected                 # the user's options stay, for every solver
        assert case["smoother"] == "chebyshev" and case["mech_sub_pc"] == "lu"
        assert case["coarse"] <= 10 < default["coarse"]


# ------------------------------------------------------------------ PETSc's own errors
@pytest.mark.parametrize("np_", [1, pytest.param(2, marks=pytest.mark.mpi)])
@pytest.mark.parametrize("option, value, kind", [("-flow_pc_type", "nosuchpc", "PC"),
                                                 ("-mech_ksp_type", "nosuchksp", "KSP")])
def test_misspelt_petsc_type_is_an_input_error(tmp_path, np_, option, value, kind):
    """A type PETSc does not know, read when the solvers are built: exit 2, PETSc's reason on one
    line, no run.h5 made, so that the corrected command runs as it is."""
    out = tmp_path / "run"
    proc = run_cli(["run", REF, "--output", str(out), *SMALL, option, value], np_=np_, check=False, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    line = _one_error_line(proc)
    assert f"Unable to find requested {kind} type {value}" in line and f"-{option[1:5]}_" in line, line
    assert not (out / "run.h5").exists()
    run_cli(["run", REF, "--output", str(out), *SMALL], np_=np_, timeout=120)
    assert read_run(out)[2]["percolated"]


@pytest.mark.parametrize("np_", [1, pytest.param(2, marks=pytest.mark.mpi)])
def test_petsc_error_inside_a_solve_says_which_and_where_and_keeps_the_run(tmp_path, np_):
    """A sub-solver type is read only when PETSc sets the preconditioner up, inside the first
    solve: the run ends as a solver failure (exit 3) naming the solver, the step and PETSc's
    reason, and the restart a user then types without the bad option finishes the run."""
    out = tmp_path / "run"
    proc = run_cli(["run", REF, "--output", str(out), *SMALL, "--set", "solver.flow_pc=gamg",
                    "-flow_mg_levels_pc_type", "nosuchpc"], np_=np_, check=False, timeout=120)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    line = _one_error_line(proc)
    assert "flow KSP failed at step 1: PETSc error 86" in line and "PC type nosuchpc" in line, line
    assert (out / "checkpoints" / "ckpt_000000000.h5").is_file()
    run_cli(["run", "--restart", str(out)], np_=np_, timeout=120)
    assert read_run(out)[2]["percolated"]


@pytest.mark.mpi
@pytest.mark.parametrize("mode, code", [("all", 0), ("one", 3)])
def test_petsc_error_on_some_ranks_never_hangs(mode, code):
    """Raised on every rank, a PETSc error in a solve becomes the SolverError of a normal solver
    failure on every rank; raised on one rank while the others wait in a collective, that rank
    says what failed and aborts the job instead of waiting for ranks that will never come."""
    cmd = MPIRUN + ["-n", "3", sys.executable, os.path.join(ROOT, "tests", "mpi", "petsc_error_case.py"), mode]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    if mode == "all":
        # Each rank's message, wherever mpirun's forwarding of the three streams put it.
        said = re.findall(r"rank (\d): test solve failed at step 7: PETSc error 86 \(Unable to find requested "
                          r"PC type nosuchpc", proc.stdout)
        assert sorted(said) == ["0", "1", "2"], proc.stdout
    else:
        assert "hmpnm: error: test solve failed at step 7 on rank 1: PETSc error 86" in proc.stderr, proc.stderr
        assert "the barrier completed" not in proc.stdout
        assert time.perf_counter() - t < 60


# ------------------------------------------------------------------ a second run never destroys the first
@pytest.mark.parametrize("np_", [1, pytest.param(2, marks=pytest.mark.mpi)])
def test_existing_run_is_refused_unless_overwrite(tmp_path, np_):
    out = tmp_path / "run"
    run_cli(["run", REF, "--output", str(out), *SMALL], np_=np_, timeout=120)
    before = (out / "run.h5").read_bytes()
    ckpts = sorted(os.listdir(out / "checkpoints"))
    proc = run_cli(["run", REF, "--output", str(out), *SMALL, "--set", "lattice.seed=9"], np_=np_,
                   check=False, timeout=120)
    assert proc.returncode == 2
    line = _one_error_line(proc)
    assert str(out) in line and f"--restart {out}" in line and "--overwrite" in line
    assert (out / "run.h5").read_bytes() == before and sorted(os.listdir(out / "checkpoints")) == ckpts
    proc = run_cli(["run", REF, "--output", str(out), *SMALL, "--set", "lattice.seed=9", "--overwrite"],
                   np_=np_, timeout=120)
    assert "--overwrite: removed the run" in proc.stdout
    series, _, attrs = read_run(out)
    assert "seed = 9" in attrs["config"] and attrs["percolated"]


def _wait_for_progress(proc):
    for line in proc.stdout:
        if line.startswith("step"):
            return
    raise AssertionError("the first job ended before it made progress")


def _signal_session(proc, sig):
    """Send ``sig`` to every process of ``proc``'s session (mpirun, its ranks, their guards), as a
    batch system's suspend (SIGSTOP) and resume (SIGCONT) do."""
    ps = subprocess.run(["ps", "-o", "pid=", "--sid", str(proc.pid)], capture_output=True, text=True)
    pids = [proc.pid] + [int(v) for v in ps.stdout.split() if int(v) != proc.pid]
    for pid in pids[::-1] if sig == signal.SIGCONT else pids:   # mpirun first to stop, last to resume
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


@pytest.mark.parametrize("np_", [1, pytest.param(2, marks=pytest.mark.mpi)])
def test_directory_in_use_is_refused_and_the_running_job_unharmed(tmp_path, np_):
    """While a job runs, a second run into its directory (plain, --overwrite, --restart) is refused
    with one line naming the host and process that hold it.  The first job is suspended while the
    others are tried (SIGSTOP to all its processes, then SIGCONT, as a batch system does), so that
    it is still running whatever the machine's load, and ends with the numbers of the same run
    made alone."""
    out = tmp_path / "busy"
    ref = tmp_path / "alone"
    case = ["--set", "lattice.n=30", "--set", "lattice.seed=2"]
    run_cli(["run", REF, "--output", str(ref), *case, "--set", "output.progress_seconds=0"], np_=np_, timeout=300)
    cmd = [sys.executable, "-m", "hmpnm_petsc.cli", "run", REF, "--output", str(out), *case,
           "--set", "output.progress_seconds=0.05"]
    if np_ > 1:
        cmd = MPIRUN + ["-n", str(np_)] + cmd
    first = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    _wait_for_progress(first)
    _signal_session(first, signal.SIGSTOP)
    try:
        for args in (["run", REF, "--output", str(out), *case], ["run", REF, "--output", str(out), *case, "--overwrite"],
                     ["run", "--restart", str(out)]):
            second = run_cli(args, np_=np_, check=False, timeout=120)
            assert second.returncode == 2, second.stdout + second.stderr
            line = _one_error_line(second)
            assert "is in use by a running hmpnm job" in line and "host " in line and "process " in line, line
    finally:
        _signal_session(first, signal.SIGCONT)
    stdout, stderr = first.communicate(timeout=300)
    assert first.returncode == 0, stdout + stderr
    alone, busy = read_run(ref), read_run(out)
    assert busy[2]["percolated"]
    for key in alone[0]:
        if key != "wall_time":
            assert (alone[0][key] == busy[0][key]).all(), key
    assert not (out / "hmpnm.lock").exists()                # released at the end
