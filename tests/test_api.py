"""The Python API (docs/api.md): the same run as the CLI, runs that share no state, the CLI's
messages as exceptions, and readers that need neither MPI nor PETSc."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from conftest import ENV, MPIRUN, ROOT, assert_same_series, run_cli

REF = os.path.join(ROOT, "runs", "reference.toml")


@pytest.mark.mpi
@pytest.mark.parametrize("np_", [1, 2])
def test_api_runs_are_the_cli_runs_and_share_no_state(tmp_path, np_):
    """Two API runs in one process (1 and 2 ranks) give the CLI's run.h5 series bit for bit, the
    second exactly as the first."""
    cmd = [sys.executable, os.path.join(ROOT, "tests", "mpi", "api_case.py"), str(tmp_path / "a"),
           str(tmp_path / "b"), "24", REF]
    proc = subprocess.run((MPIRUN + ["-n", str(np_)] if np_ > 1 else []) + cmd, cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    run_cli(["run", REF, "--output", str(tmp_path / "cli"), "--set", "lattice.n=24",
             "--set", "output.progress_seconds=0"], np_=np_)
    assert_same_series(tmp_path / "a", tmp_path / "cli", "saturation")
    assert_same_series(tmp_path / "b", tmp_path / "cli", "saturation")


def test_bad_configuration_raises_the_cli_message(tmp_path):
    import hmpnm_petsc as hp
    from hmpnm_petsc.core.errors import InputError
    cli = run_cli(["run", REF, "--output", str(tmp_path / "cli"), "--set", "fluids.mu_def=-1.0"], check=False)
    assert cli.returncode == 2
    printed = next(line for line in cli.stderr.splitlines() if line.startswith("hmpnm: error: "))
    with pytest.raises(InputError) as caught:
        hp.run(REF, output=str(tmp_path / "api"), fluids_mu_def=-1.0)
    assert printed == f"hmpnm: error: {caught.value}"
    with pytest.raises(InputError, match="section_key=value"):
        hp.run(REF, output=str(tmp_path / "api2"), shear=1.0)
    assert not os.path.exists(tmp_path / "api")


def test_readers_need_neither_mpi_nor_petsc(tmp_path):
    """open_run and open_sweep in a process that never imports petsc4py or mpi4py: the series, the
    snapshots and a field in natural order, and a sweep's rows and cases."""
    run_cli(["run", REF, "--output", str(tmp_path / "r"), "--set", "lattice.n=16", "--set", "output.every=40",
             "--set", "output.progress_seconds=0"])
    sweep = tmp_path / "s.toml"
    sweep.write_text(f'base = "{REF}"\nseeds = [1, 2]\n[set]\n"lattice.n" = 12\n"output.progress_seconds" = 0\n')
    run_cli(["sweep", str(sweep), "--output", str(tmp_path / "sw")])
    code = f"""
import sys, numpy as np, h5py
import hmpnm_petsc as hp
r = hp.open_run({str(tmp_path / 'r')!r})
with h5py.File({str(tmp_path / 'r' / 'run.h5')!r}, 'r', locking=False) as f:
    assert np.array_equal(r.series["p_in"], f["series/p_in"][:])
    assert np.array_equal(r.field("saturation", 40), f["fields/step_40/saturation"][:])
    assert np.array_equal(r.field("pressure"), f["fields/final/pressure"][:])
assert r.snapshots[0] == "initial" and r.snapshots[-1] == "final" and r.steps[1] == 40
assert r.config.lattice.n == 16 and r.field("saturation").shape == (16, 16)
s = hp.open_sweep({str(tmp_path / 'sw')!r})
assert [row["lattice.seed"] for row in s.rows] == [1, 2] and all(row["status"] == "finished" for row in s.rows)
assert [c.config.lattice.seed for c in s.cases] == [1, 2]
bad = [m for m in sys.modules if m.startswith(("petsc4py", "mpi4py"))]
assert not bad, bad
print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ENV, capture_output=True, text=True)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stdout + proc.stderr


def test_failing_setups_and_solves_free_their_objects(tmp_path):
    """50 runs whose preconditioner cannot be set up, then 50 whose first solve fails, in one
    process through the API: PETSc's own log counts as many destroyed objects as created, class by
    class (-log_view), and the resident memory does not grow from the 10th run to the 50th of each."""
    view = tmp_path / "view.txt"
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "tests", "mpi", "leak_case.py"), "50", str(tmp_path),
                           "-log_view", f":{view}"], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rss = {(kind, int(a)): int(b) for _, kind, a, b in (line.split() for line in proc.stdout.splitlines()
                                                         if line.startswith("rss"))}
    for kind in ("setup", "solve"):                       # kB: flat, up to the allocator's slack
        assert rss[(kind, 50)] - rss[(kind, 10)] < 2048, rss
    text = view.read_text()
    table = text.split("Object Type", 1)[1].split("===", 1)[0]
    counts = {}
    for line in table.splitlines():
        parts = line.rsplit(None, 2)
        if len(parts) == 3 and parts[1].isdigit() and parts[2].isdigit():
            counts[parts[0].strip()] = (int(parts[1]), int(parts[2]))
    assert counts.get("Krylov Solver", (0, 0))[0] >= 50 and counts.get("SNES", (0, 0))[0] >= 50, counts
    leaked = {name: c for name, c in counts.items() if c[0] != c[1] and name != "Viewer"}   # the log's own viewer
    assert not leaked, leaked
