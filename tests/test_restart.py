"""Restartable jobs: checkpoints, restart on any rank count, signals, wall time, XDMF."""
import os
import signal
import subprocess
import sys
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from conftest import ENV, MPIRUN, ROOT, read_run, run_cli

pytestmark = pytest.mark.mpi          # every test here runs the code under mpirun

BASE = ["--set", "lattice.n=20", "--set", "lattice.seed=4", "--set", "output.progress_seconds=0",
        "--set", "checkpoint.every_steps=25", "--set", "output.every=40"]
REF = os.path.join(ROOT, "runs", "reference.toml")
EXACT = ("step", "time", "p_in", "invaded_volume", "saturation", "n_full", "n_trapped", "max_displacement",
         "mean_aperture_change", "max_aperture_change", "flow_iterations", "mech_iterations")


def _same(a, b, rtol=0.0):
    for key in EXACT:
        assert len(a[key]) == len(b[key]), key
        if rtol == 0.0:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        elif key not in ("flow_iterations", "mech_iterations"):
            np.testing.assert_allclose(a[key], b[key], rtol=rtol, atol=0, err_msg=key)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rst")
    run_cli(["run", REF, "--output", str(tmp / "full"), *BASE], np_=2)
    run_cli(["run", REF, "--output", str(tmp / "part"), *BASE, "--set", "run.max_steps=50"], np_=2)
    return tmp


def test_restart_same_ranks_is_exact(runs, tmp_path):
    import shutil
    part = tmp_path / "part"
    shutil.copytree(runs / "part", part)
    proc = run_cli(["run", "--restart", str(part), "--set", "run.max_steps=0"], np_=2)
    assert "restarted from" in proc.stdout and "ckpt_000000050.h5" in proc.stdout
    full, ff, fa = read_run(runs / "full")
    cont, fc, ca = read_run(part)
    _same(full, cont)
    assert bool(ca["percolated"]) and ca["n_ranks"] == 2
    np.testing.assert_array_equal(fc["final"]["saturation"], ff["final"]["saturation"])
    np.testing.assert_array_equal(fc["final"]["displacement"], ff["final"]["displacement"])
    assert sorted(fc) == sorted(ff)                          # the same snapshots, none duplicated
    # The first part's "final" fields, deleted by the restart, leave no dead space behind: the
    # continued run.h5 is no larger than the uninterrupted one by anything like one snapshot.
    with h5py.File(part / "run.h5", "r") as h5:
        final = sum(ds.id.get_storage_size() for ds in h5["fields/final"].values())
    grown = os.path.getsize(part / "run.h5") - os.path.getsize(runs / "full" / "run.h5")
    assert grown < final / 2, (grown, final)


def test_version_2_checkpoint_restarts_exactly(runs, tmp_path):
    """A checkpoint in the layout of version 2 (radii named by face: radius_east, radius0_north)
    is still read, and its restart continues bit for bit."""
    import hashlib
    import shutil
    part = tmp_path / "part"
    shutil.copytree(runs / "part", part)
    ck = part / "checkpoints" / "ckpt_000000050.h5"
    with h5py.File(ck, "a") as h5:
        assert h5.attrs["checkpoint_version"] == 3
        for axis, face in zip("xy", ("east", "north")):
            h5.move(f"state/aperture_{axis}", f"state/radius_{face}")
            h5.move(f"state/aperture0_{axis}", f"state/radius0_{face}")
        h5.attrs["checkpoint_version"] = 2
    (part / "checkpoints" / "ckpt_000000050.h5.sha256").write_text(hashlib.sha256(ck.read_bytes()).hexdigest() + "\n")
    run_cli(["run", "--restart", str(part), "--set", "run.max_steps=0"], np_=2)
    _same(read_run(runs / "full")[0], read_run(part)[0])


def test_restart_other_rank_count(runs, tmp_path):
    out = tmp_path / "three"
    run_cli(["run", "--restart", str(runs / "part" / "checkpoints" / "ckpt_000000050.h5"),
             "--output", str(out), "--set", "run.max_steps=0"], np_=3)
    full, _, _ = read_run(runs / "full")
    cont, _, attrs = read_run(out)
    assert attrs["n_ranks"] == 3
    _same(full, cont, rtol=1e-7)


def test_finished_run_restarted_says_so(runs):
    proc = run_cli(["run", "--restart", str(runs / "full")], np_=1)
    assert proc.returncode == 0 and "finished run" in proc.stdout


def test_truncated_checkpoint_refused_previous_used(runs, tmp_path):
    import shutil
    part = tmp_path / "part"
    shutil.copytree(runs / "part", part)
    newest = part / "checkpoints" / "ckpt_000000050.h5"
    with open(newest, "r+b") as fh:
        fh.truncate(os.path.getsize(newest) // 2)
    proc = run_cli(["run", "--restart", str(newest), "--set", "run.max_steps=0"], np_=2, check=False)
    assert proc.returncode == 2 and proc.stderr.count("corrupt or truncated") == 1, proc.stderr
    proc = run_cli(["run", "--restart", str(part), "--set", "run.max_steps=0"], np_=2)
    assert "skipped" in proc.stdout and "ckpt_000000025.h5" in proc.stdout
    _same(read_run(runs / "full")[0], read_run(part)[0])     # exact: the full run reset at 25 too


def test_checkpoint_of_another_configuration_or_version_refused(runs, tmp_path):
    proc = run_cli(["run", REF, "--restart", str(runs / "part"), *BASE, "--set", "lattice.seed=5"],
                   np_=2, check=False)
    assert proc.returncode == 2 and "from another configuration" in proc.stderr
    assert "lattice.seed" in proc.stderr and "Traceback" not in proc.stderr
    import hashlib, shutil
    ck = tmp_path / "ck.h5"
    shutil.copy(runs / "part" / "checkpoints" / "ckpt_000000050.h5", ck)
    with h5py.File(ck, "a") as h5:
        h5.attrs["checkpoint_version"] = 99
    (tmp_path / "ck.h5.sha256").write_text(hashlib.sha256(ck.read_bytes()).hexdigest() + "\n")
    proc = run_cli(["run", "--restart", str(ck)], np_=1, check=False)
    assert proc.returncode == 2 and "format version 99" in proc.stderr


def _all_series_equal(a, b):
    """Every series but the wall time, bit for bit."""
    assert sorted(a) == sorted(b)
    for key in a:
        if key != "wall_time":
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def _fields_equal(fa, fb, group="final"):
    assert sorted(fa[group]) == sorted(fb[group])
    for name in fa[group]:
        np.testing.assert_array_equal(fa[group][name], fb[group][name], err_msg=f"{group}/{name}")


SIGNAL_CASE = BASE + ["--set", "lattice.n=30"]          # 356 steps: long enough to be hit mid-run


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """The uninterrupted 2-rank run of SIGNAL_CASE that the interrupted ones must reproduce."""
    out = tmp_path_factory.mktemp("ref30") / "ref"
    run_cli(["run", REF, "--output", str(out), *SIGNAL_CASE], np_=2)
    return read_run(out)


def _start(out, case, extra=()):
    cmd = MPIRUN + ["-n", "2", sys.executable, "-m", "hmpnm_petsc.cli", "run", REF, "--output", str(out),
                    *case, "--set", "output.progress_seconds=0.05", *extra]
    return subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for_step(proc, step, context=""):
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if line.startswith("step") and int(line.split()[1]) >= step:
            return int(line.split()[1])
    proc.wait()
    raise AssertionError(f"the run ended (exit {proc.returncode}) before step {step}{context}:\n"
                         + "".join(seen[-40:]))


def _sigterm_ranks(proc):
    """SIGTERM to every rank, as a batch system's cancel (scancel) sends it to every task.  Not to
    mpirun: Open MPI's mpirun takes SIGTERM as the end of the job, stops relaying the ranks' output
    and kills them odls_base_sigkill_timeout (1 s) later, so on a loaded machine they died before
    their checkpoint (docs/running.md, "mpirun and SIGTERM")."""
    ranks = _ranks_of(proc)
    assert len(ranks) == 2, ranks
    for pid in ranks:
        os.kill(pid, signal.SIGTERM)


def test_sigterm_at_a_random_step_then_restart_is_exact(reference_run, tmp_path):
    rng = np.random.default_rng()
    target = int(rng.integers(5, 300))          # the run has 356 steps
    out = tmp_path / "sig"
    proc = _start(out, SIGNAL_CASE)
    _wait_for_step(proc, target)
    _sigterm_ranks(proc)
    rest = proc.communicate(timeout=120)[0]
    assert "stopped by signal" in rest, rest
    s_stop, _, a_stop = read_run(out)
    full, f_full, _ = reference_run
    assert not a_stop["percolated"] and target <= len(s_stop["step"]) < len(full["step"]), target
    run_cli(["run", "--restart", str(out)], np_=2)
    cont, f_cont, _ = read_run(out)
    _all_series_equal(full, cont)
    _fields_equal(f_full, f_cont)


def test_checkpoint_times_do_not_change_the_results(tmp_path):
    """Checkpoints every 7, every 50 steps or never (but the first and last): the same run."""
    runs = []
    for every in (7, 50, 0):
        out = tmp_path / f"every{every}"
        run_cli(["run", REF, "--output", str(out), "--set", "lattice.n=30", "--set", "lattice.seed=4",
                 "--set", "output.progress_seconds=0", "--set", "checkpoint.every_seconds=0",
                 "--set", f"checkpoint.every_steps={every}", "--set", "checkpoint.keep=1000"], np_=2)
        runs.append(read_run(out))
        written = [f for f in os.listdir(out / "checkpoints") if f.endswith(".h5")]
        steps = len(runs[-1][0]["step"])
        assert len(written) == 2 + ((steps - 1) // every if every else 0), written   # + step 0 and the end
    assert sum(runs[0][0]["flow_pc_setups"]) > 3        # the kept preconditioner was rebuilt on the way
    for series, fields, _ in runs[1:]:
        _all_series_equal(runs[0][0], series)
        _fields_equal(runs[0][1], fields)


def test_restart_with_a_pending_preconditioner_rebuild_is_exact(tmp_path):
    """A checkpoint taken while a preconditioner rebuild is pending (due at the next step's first
    full-tolerance solve, docs/model.md section 3) restarts into the run that wrote it."""
    out = tmp_path / "every1"
    run_cli(["run", REF, "--output", str(out), "--set", "lattice.n=24", "--set", "lattice.seed=5",
             "--set", "output.progress_seconds=0", "--set", "checkpoint.every_seconds=0",
             "--set", "checkpoint.every_steps=1", "--set", "checkpoint.keep=1000", "--set", "run.max_steps=150"],
            np_=2)
    full, f_full, _ = read_run(out)
    pending = []
    for ck in sorted((out / "checkpoints").glob("ckpt_*.h5")):
        with h5py.File(ck, "r") as h5:
            if h5.attrs["flow_rebuild_tight"]:
                pending.append(ck)
    assert pending, "no checkpoint with a pending rebuild: the case no longer tests it"
    cont = tmp_path / "from_pending"
    run_cli(["run", "--restart", str(pending[len(pending) // 2]), "--output", str(cont)], np_=2)
    series, fields, _ = read_run(cont)
    _all_series_equal(full, series)
    _fields_equal(f_full, fields)


def test_restart_after_a_solver_failure_is_exact(reference_run, tmp_path):
    """The checkpoint written after a failed step holds the state and the solver memory at the
    start of that step (a failed step may have rebuilt the preconditioner): restarted, the run is
    the uninterrupted one."""
    full, f_full, _ = reference_run
    setups = np.asarray(full["flow_pc_setups"])
    fail = int(np.flatnonzero((setups > 0) & (np.asarray(full["step"]) > 20))[0])   # a step with a rebuild
    out = tmp_path / "fail"
    cmd = MPIRUN + ["-n", "2", sys.executable, os.path.join(ROOT, "tests", "mpi", "fail_at_step.py"), str(fail),
                    "run", REF, "--output", str(out), *SIGNAL_CASE]
    proc = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert f"mechanics SNES failed at step {fail}" in proc.stderr
    assert f"last good state (step {fail - 1})" in proc.stderr
    assert len(read_run(out)[0]["step"]) == fail - 1
    run_cli(["run", "--restart", str(out)], np_=2)
    cont, f_cont, _ = read_run(out)
    _all_series_equal(full, cont)
    _fields_equal(f_full, f_cont)


def _ranks_of(proc):
    """The rank processes mpirun started (its children)."""
    out = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    return [int(pid) for pid in out]


@pytest.mark.parametrize("truncate", [False, True], ids=["file-kept", "file-truncated"])
def test_sigkill_at_random_moments_then_restart(reference_run, tmp_path, truncate):
    """Ranks killed with SIGKILL (a node failure) twice at random moments; the restart a user types
    finishes with the uninterrupted run's series, whether or not run.h5 survived."""
    rng = np.random.default_rng()
    out = tmp_path / "kill"
    full, f_full, _ = reference_run
    delays = []
    proc = _start(out, SIGNAL_CASE, ["--set", "checkpoint.every_steps=10"])
    for attempt in range(2):
        # Under way: the step-0 checkpoint exists.  The random delays are in the message, to replay.
        _wait_for_step(proc, 1, f" (attempt {attempt}, kill delays so far {delays})")
        delays.append(float(rng.uniform(0.0, 1.5)))
        try:
            proc.wait(timeout=delays[-1])        # ended already: nothing to kill
        except subprocess.TimeoutExpired:
            for pid in _ranks_of(proc):
                os.kill(pid, signal.SIGKILL)
        proc.communicate(timeout=60)
        if truncate and (out / "run.h5").exists():
            with open(out / "run.h5", "r+b") as fh:
                fh.truncate(os.path.getsize(out / "run.h5") // 2)
        cmd = MPIRUN + ["-n", "2", sys.executable, "-m", "hmpnm_petsc.cli", "run", "--restart", str(out),
                        "--set", "output.progress_seconds=0.05"]
        proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    text = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, (delays, text)
    cont, f_cont, attrs = read_run(out)
    _all_series_equal(full, cont)
    _fields_equal(f_full, f_cont)
    assert attrs["percolated"]
    if truncate:                                  # the last restart always follows a truncation
        assert "moved aside" in text and len(list(out.glob("run.h5.damaged*"))) >= 1, text
        assert "series complete" in text or "rebuilt" in text, text


def test_damaged_run_file_is_moved_aside_and_rebuilt(reference_run, tmp_path):
    """A truncated run.h5 (deterministic version of the above): one line names where it went and
    which snapshots were lost; the rebuilt file has the whole series and the later snapshots."""
    import shutil
    out = tmp_path / "dmg"
    proc = _start(out, SIGNAL_CASE)
    _wait_for_step(proc, 130)
    _sigterm_ranks(proc)
    text = proc.communicate(timeout=120)[0]
    assert "stopped by signal at step " in text, text
    stopped = int(text.split("stopped by signal at step ")[1].split(";")[0])
    with open(out / "run.h5", "r+b") as fh:
        fh.truncate(os.path.getsize(out / "run.h5") // 2)
    proc = run_cli(["run", "--restart", str(out)], np_=2)
    notes = [ln for ln in proc.stdout.splitlines() if "moved aside" in ln]
    assert len(notes) == 1, proc.stdout
    assert f"moved aside to {out / 'run.h5.damaged'}" in notes[0]
    assert "snapshots lost: step_40, step_80, step_120" in notes[0]
    assert (out / "run.h5.damaged").stat().st_size > 0
    cont, f_cont, _ = read_run(out)
    full, f_full, _ = reference_run
    _all_series_equal(full, cont)
    later = [g for g in f_full if g.startswith("step_") and int(g[5:]) > stopped]
    assert later and sorted(f_cont) == sorted(["initial", "final"] + later)
    for group in later + ["final", "initial"]:
        _fields_equal(f_full, f_cont, group)
    shutil.rmtree(out)


def test_run_file_with_damaged_free_space_records_is_rebuilt(reference_run, tmp_path):
    """run.h5's free-space records (written at close, read only by a writer) damaged, as a kill and
    a truncation once left them: the file opens and every dataset reads, but the restart's first
    write would fail.  The restart
    must find it, move it aside and rebuild it, not end with a traceback on every rank."""
    from hmpnm_petsc.io.run_check import check_run_file
    out = tmp_path / "fsm"
    proc = _start(out, SIGNAL_CASE)
    _wait_for_step(proc, 130)
    _sigterm_ranks(proc)
    proc.communicate(timeout=120)
    run_h5 = out / "run.h5"
    assert check_run_file(str(run_h5)) is None
    data = bytearray(run_h5.read_bytes())
    header = data.find(b"FSHD")                    # the free-space manager's header block
    assert header > 0, "no free-space records in run.h5"
    data[header + 12] ^= 0xFF                      # its checksum no longer matches
    run_h5.write_bytes(data)
    assert "free-space records cannot be read" in check_run_file(str(run_h5))
    proc = run_cli(["run", "--restart", str(out)], np_=2)
    notes = [ln for ln in proc.stdout.splitlines() if "moved aside" in ln]
    assert len(notes) == 1 and "free-space records" in notes[0], proc.stdout
    cont, f_cont, attrs = read_run(out)
    _all_series_equal(reference_run[0], cont)
    assert attrs["percolated"]


def test_walltime_stop_exit_4_and_continue(tmp_path):
    out = tmp_path / "wt"
    proc = run_cli(["run", REF, "--output", str(out), "--set", "lattice.n=40",
                    "--set", "output.progress_seconds=0", "--walltime", "00:00:02"], np_=1, check=False)
    assert proc.returncode == 4, proc.stdout + proc.stderr
    assert "stopped by wall-time limit" in proc.stdout
    s, _, attrs = read_run(out)
    assert not attrs["percolated"] and len(s["step"]) > 0
    assert os.listdir(out / "checkpoints")
    run_cli(["run", "--restart", str(out)], np_=1)
    assert read_run(out)[2]["percolated"]


def test_xdmf_references_existing_datasets(runs):
    """run.xdmf points at datasets that exist with the sizes it declares (what ParaView makes of it
    is tests/test_paraview.py)."""
    directory = runs / "full"
    root = ET.parse(directory / "run.xdmf").getroot()
    grids = root.findall(".//Grid[@GridType='Uniform']")
    with h5py.File(directory / "run.h5", "r") as h5:
        steps = sorted(int(g[5:]) for g in h5["fields"] if g.startswith("step_"))
        assert [g.get("Name") for g in grids][:len(steps)] == [f"step_{k}" for k in steps]
        n = 20
        for grid in grids:
            topo = grid.find("Topology")
            assert topo.get("TopologyType") == "Quadrilateral" and topo.get("NumberOfElements") == str(n * n)
            assert grid.find("Geometry").get("GeometryType") == "XY"
            for item in grid.findall(".//DataItem[@Format='HDF']"):
                fname, path = item.text.strip().split(":")
                assert fname == "run.h5"
                dims = tuple(int(d) for d in item.get("Dimensions").split())
                assert h5[path].size == int(np.prod(dims)), (path, h5[path].shape, dims)
            times = float(grid.find("Time").get("Value"))
            assert times > 0
        quads = h5["mesh/quadrilaterals"][:].reshape(-1, 4)
        xy = h5["mesh/nodes_xy"][:].reshape(-1, 2)
        l = 2e-3
        # Cell i + N j is the pore P(i, j): its corners are the nodes around its centre.
        centre = xy[quads].mean(axis=1)
        j, i = np.divmod(np.arange(n * n), n)
        np.testing.assert_allclose(centre, np.stack([(i + 0.5) * l, (j + 0.5) * l], axis=1), atol=1e-15)


def test_finished_run_with_damaged_file_is_rebuilt(runs, tmp_path):
    import shutil
    done = tmp_path / "done"
    shutil.copytree(runs / "full", done)
    with open(done / "run.h5", "r+b") as fh:
        fh.truncate(os.path.getsize(done / "run.h5") // 3)
    proc = run_cli(["run", "--restart", str(done)], np_=2)
    assert "nothing to do" in proc.stdout and "moved aside" in proc.stdout and "rebuilt" in proc.stdout
    full, f_full, a_full = read_run(runs / "full")
    again, f_again, a_again = read_run(done)
    _all_series_equal(full, again)
    _fields_equal(f_full, f_again, "final")
    _fields_equal(f_full, f_again, "initial")
    assert bool(a_again["percolated"])


def test_gamg_restart_is_exact(tmp_path):
    """GAMG reuses its first interpolation unless told not to (PETSc 3.18): the default turns that
    off, so that a restart's first set-up equals the uninterrupted run's."""
    case = ["--set", "lattice.n=24", "--set", "output.progress_seconds=0", "--set", "solver.flow_pc=gamg",
            "--set", "solver.flow_pc_rebuild=0", "--set", "checkpoint.every_steps=20"]
    run_cli(["run", REF, "--output", str(tmp_path / "full"), *case], np_=1)
    run_cli(["run", REF, "--output", str(tmp_path / "part"), *case, "--set", "run.max_steps=45"], np_=1)
    run_cli(["run", "--restart", str(tmp_path / "part" / "checkpoints" / "ckpt_000000040.h5"),
             "--set", "run.max_steps=0"], np_=1)
    _all_series_equal(read_run(tmp_path / "full")[0], read_run(tmp_path / "part")[0])


def test_finished_run_cut_short_before_its_end_is_completed(runs, tmp_path):
    """A kill between the final checkpoint and the last write of run.h5: no final fields, series rows
    missing.  The restart completes the file from the checkpoint."""
    import shutil
    done = tmp_path / "done"
    shutil.copytree(runs / "full", done)
    with h5py.File(done / "run.h5", "a") as h5:
        del h5["fields/final"]
        for name in h5["series"]:
            h5["series"][name].resize((len(h5["series"][name]) - 7,))
        h5.attrs["percolated"] = False
    proc = run_cli(["run", "--restart", str(done)], np_=2)
    assert "nothing to do" in proc.stdout and "completed" in proc.stdout, proc.stdout
    full, f_full, _ = read_run(runs / "full")
    again, f_again, a_again = read_run(done)
    _all_series_equal(full, again)
    _fields_equal(f_full, f_again, "final")
    assert bool(a_again["percolated"])
