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


def test_sigterm_then_restart_equals_uninterrupted(tmp_path):
    case = BASE + ["--set", "lattice.n=36"]                  # long enough (~600 steps) to be hit mid-run
    run_cli(["run", REF, "--output", str(tmp_path / "ref"), *case], np_=2)
    out = tmp_path / "sig"
    cmd = MPIRUN + ["-n", "2", sys.executable, "-m", "hmpnm_petsc.cli", "run", REF, "--output", str(out),
                    *case, "--set", "output.progress_seconds=0.05"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    step = 0
    for line in proc.stdout:                                  # wait until the run is well under way
        if line.startswith("step"):
            step = int(line.split()[1])
            if step >= 30:
                break
    proc.send_signal(signal.SIGTERM)
    rest = proc.communicate(timeout=120)[0]
    assert "stopped by signal" in rest, rest
    s_stop, _, a_stop = read_run(out)
    full = read_run(tmp_path / "ref")[0]
    assert not a_stop["percolated"] and 30 <= len(s_stop["step"]) < len(full["step"])
    run_cli(["run", "--restart", str(out)], np_=2)
    _same(full, read_run(out)[0], rtol=1e-8)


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
    directory = runs / "full"
    root = ET.parse(directory / "run.xdmf").getroot()
    grids = root.findall(".//Grid[@GridType='Uniform']")
    with h5py.File(directory / "run.h5", "r") as h5:
        steps = sorted(int(g[5:]) for g in h5["fields"] if g.startswith("step_"))
        assert [g.get("Name") for g in grids][:len(steps)] == [f"step_{k}" for k in steps]
        n = 20
        for grid in grids:
            assert grid.find("Topology").get("Dimensions") == f"{n + 1} {n + 1}"
            for item in grid.findall(".//DataItem[@Format='HDF']"):
                fname, path = item.text.strip().split(":")
                assert fname == "run.h5"
                dims = tuple(int(d) for d in item.get("Dimensions").split())
                assert h5[path].shape == dims, (path, h5[path].shape, dims)
            times = float(grid.find("Time").get("Value"))
            assert times > 0
