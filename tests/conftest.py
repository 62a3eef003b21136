"""Shared helpers: run the CLI (optionally under mpirun) and read its output file."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

import h5py
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MPIRUN = [shutil.which("mpirun") or "mpirun", "--allow-run-as-root", "--oversubscribe"]
# Debian's h5py only uses its MPI build under mpirun; the env keeps Open MPI quiet in containers.
ENV = dict(os.environ, OMPI_MCA_rmaps_base_oversubscribe="1", PYTHONUNBUFFERED="1",
           PYTHONPATH=os.pathsep.join([ROOT] + [p for p in [os.environ.get("PYTHONPATH")] if p]))


def run_cli(args, np_=1, timeout=600, check=True):
    """Run ``hmpnm ARGS`` on ``np_`` ranks; returns the CompletedProcess (stdout+stderr text)."""
    cmd = [sys.executable, "-m", "hmpnm_petsc.cli", *args]
    if np_ > 1:
        cmd = MPIRUN + ["-n", str(np_)] + cmd
    proc = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def run_mpi_script(script, args, np_, timeout=600):
    """Run ``tests/mpi/SCRIPT ARGS`` under mpirun (serially for np_ = 1)."""
    cmd = [sys.executable, os.path.join(ROOT, "tests", "mpi", script), *map(str, args)]
    if np_ > 1:
        cmd = MPIRUN + ["-n", str(np_)] + cmd
    proc = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def read_run(directory):
    """Series (dict of arrays), final fields and attributes of DIR/run.h5."""
    with h5py.File(os.path.join(directory, "run.h5"), "r") as h5:
        series = {k: h5["series"][k][:] for k in h5["series"]}
        fields = {g: {k: h5["fields"][g][k][:] for k in h5["fields"][g]} for g in h5["fields"]}
        attrs = dict(h5.attrs)
    return series, fields, attrs


def assert_same_series(a, b, final_field: str | None = None):
    """Two run directories hold the same series bit for bit (the wall time aside), and the same
    final ``final_field`` when one is named."""
    import numpy as np
    sa, fa, _ = read_run(a)
    sb, fb, _ = read_run(b)
    for key in sa:
        if key != "wall_time":
            np.testing.assert_array_equal(sa[key], sb[key], err_msg=key)
    if final_field is not None:
        np.testing.assert_array_equal(fa["final"][final_field], fb["final"][final_field])


def small_case(tmp_path, name, sets, np_=1, extra=()):
    """Run a case given by --set overrides into tmp_path/name; returns read_run of it."""
    out = tmp_path / name
    args = ["run", os.path.join(ROOT, "runs", "reference.toml"), "--output", str(out),
            "--set", "output.progress_seconds=0"]
    for s in sets:
        args += ["--set", s]
    run_cli(args + list(extra), np_=np_)
    return read_run(out)


def pytest_collection_modifyitems(items):
    """Mark as ``mpi`` every test parametrized with more than one rank (``np_``), so that
    ``pytest -m "not mpi"`` is the fast serial subset; modules whose tests all run under mpirun
    set ``pytestmark = pytest.mark.mpi`` themselves."""
    for item in items:
        params = getattr(item, "callspec", None)
        if params is not None and (params.params.get("np_") or 1) > 1:
            item.add_marker(pytest.mark.mpi)


@pytest.fixture(scope="session")
def rootdir():
    return ROOT
