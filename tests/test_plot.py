"""hmpnm plot / hmpnm info and hmpnm_petsc.io.plots / runfile: figures and summary of one run (serial, no PETSc)."""
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import ENV, ROOT, run_cli, small_case

from hmpnm_petsc.io.plots import PNG_NAMES, default_magnification, deformed_nodes, relative_aperture_change
from hmpnm_petsc.io.runfile import RunFileError, summary

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run12(tmp_path_factory):
    """A 12 x 12 reference run to percolation, with snapshots every 20 steps."""
    tmp = tmp_path_factory.mktemp("plot")
    series, fields, attrs = small_case(tmp, "n12", ["lattice.n=12", "output.every=20"])
    return tmp / "n12", series, fields, attrs


def _is_png(path):
    with open(path, "rb") as fh:
        head = fh.read(8)
    return os.path.getsize(path) > 1000 and head == PNG_MAGIC


def test_plot_writes_three_pngs(run12):
    out, _, _, _ = run12
    proc = run_cli(["plot", str(out)])
    for name in PNG_NAMES:
        path = out / "figures" / name
        assert path.is_file(), proc.stdout + proc.stderr
        assert _is_png(path), name
    assert "displacement x" in proc.stdout


def test_plot_group_magnify_and_out(run12, tmp_path):
    out, _, fields, _ = run12
    assert "step_20" in fields and "step_40" in fields
    proc = run_cli(["plot", str(out / "run.h5"), "--group", "step_20", "--magnify", "100",
                    "--out", str(tmp_path / "figs")])
    assert "figures of step_20 (displacement x 100)" in proc.stdout
    assert all(_is_png(tmp_path / "figs" / name) for name in PNG_NAMES)


def test_plot_unknown_group_exits_2(run12, tmp_path):
    out, _, _, _ = run12
    proc = run_cli(["plot", str(out), "--group", "step_7", "--out", str(tmp_path / "x")], check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no field group 'step_7'" in lines[0] and "final" in lines[0]
    assert not (tmp_path / "x").exists()


def test_summary_agrees_with_series(run12):
    out, s, _, attrs = run12
    sm = summary(out)
    assert sm == summary(out / "run.h5")
    assert sm["steps"] == len(s["step"]) > 0
    assert sm["percolated"] is True and sm["percolated"] == bool(attrs["percolated"])
    assert sm["time"] == s["time"][-1] == sm["percolation_time"]
    assert sm["saturation"] == s["saturation"][-1]
    assert sm["p_in_final"] == s["p_in"][-1]
    assert sm["p_in_max"] == s["p_in"].max()
    assert sm["max_displacement"] == s["max_displacement"].max() > 0
    assert sm["max_aperture_change"] == s["max_aperture_change"].max() > 0
    assert sm["max_open_contacts"] == s["n_open_contacts"].max()
    assert sm["wall_time"] == s["wall_time"][-1]
    assert sm["n_ranks"] == attrs["n_ranks"] == 1
    assert sm["n"] == 12 and sm["config"]["lattice"]["n"] == 12
    assert sm["injected_volume"] == pytest.approx(sm["config"]["injection"]["rate"] * s["time"][-1])
    for key in ("modulus", "enabled"):
        assert key in sm["config"]["mechanics"]


def test_info_prints_the_summary(run12):
    out, s, _, _ = run12
    proc = run_cli(["info", str(out)])
    table = dict(line.split("  ", 1) for line in proc.stdout.strip().splitlines())
    table = {k.strip(): v.strip() for k, v in table.items()}
    assert table["steps"] == str(len(s["step"]))
    assert table["percolated"] == "yes"
    assert float(table["percolation time [s]"]) == pytest.approx(s["time"][-1], rel=1e-5)
    assert float(table["saturation at percolation"]) == pytest.approx(s["saturation"][-1], abs=1e-4)
    assert float(table["max P_in [Pa]"]) == pytest.approx(s["p_in"].max(), rel=1e-5)
    assert float(table["max displacement [m]"]) == pytest.approx(s["max_displacement"].max(), rel=1e-3)
    assert table["ranks"] == "1" and table["mechanics"] == "on"
    for key in ("E* [Pa]", "mu_in [Pa s]", "mu_def [Pa s]", "ift [N/m]", "q [m^3/s]", "wall time [s]",
                "final P_in [Pa]", "max aperture change [m]", "max open contacts"):
        assert key in table


def test_info_and_plot_do_not_initialise_petsc(run12, tmp_path):
    out, _, _, _ = run12
    code = ("import sys; from hmpnm_petsc import cli; "
            f"rc = cli.main(['info', {str(out)!r}]) + cli.main(['plot', {str(out)!r}, '--out', {str(tmp_path)!r}]); "
            "assert rc == 0, rc; "
            "assert not [m for m in sys.modules if m.startswith(('petsc4py', 'mpi4py'))], 'PETSc/MPI imported'")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ENV, check=True, capture_output=True, text=True)


@pytest.mark.parametrize("command", ["info", "plot"])
def test_missing_directory_exits_2(tmp_path, command):
    proc = run_cli([command, str(tmp_path / "nowhere")], check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hmpnm: error:") and "nowhere" in lines[0]
    assert proc.stdout == ""


def test_directory_without_run_file_exits_2(tmp_path):
    proc = run_cli(["info", str(tmp_path)], check=False)
    assert proc.returncode == 2 and proc.stderr.strip() == f"hmpnm: error: no run file at {tmp_path / 'run.h5'}"
    with pytest.raises(RunFileError):
        summary(tmp_path)


def test_not_a_run_file_exits_2(tmp_path):
    (tmp_path / "run.h5").write_bytes(b"not hdf5")
    proc = run_cli(["info", str(tmp_path)], check=False)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    with h5py.File(tmp_path / "other.h5", "w") as h5:
        h5.attrs["format_version"] = 99
    proc = run_cli(["plot", str(tmp_path / "other.h5")], check=False)
    assert proc.returncode == 2 and "format version" in proc.stderr


def test_deformed_nodes_zero_magnify_is_the_lattice():
    n1, a = 7, 1.0e-3
    disp = np.random.default_rng(0).normal(scale=1e-4, size=(n1, n1, 2))
    X, Y = deformed_nodes(disp, a, 0.0)
    i = np.arange(n1)
    np.testing.assert_array_equal(X, np.tile(2 * a * i, (n1, 1)))
    np.testing.assert_array_equal(Y, np.tile((2 * a * i)[:, None], (1, n1)))
    X, Y = deformed_nodes(disp, a, 10.0)                    # [j, i] indexing, last axis (x, y)
    assert X[2, 3] == pytest.approx(2 * a * 3 + 10 * disp[2, 3, 0])
    assert Y[2, 3] == pytest.approx(2 * a * 2 + 10 * disp[2, 3, 1])
    with pytest.raises(ValueError):
        deformed_nodes(np.zeros((3, 3)), a, 1.0)


def test_default_magnification(run12):
    a = 1.0e-3
    assert default_magnification(np.zeros((5, 5, 2)), a) == 1.0
    disp = np.zeros((5, 5, 2))
    disp[2, 2] = (3e-5, 4e-5)                               # |u| = 5e-5 m
    m = default_magnification(disp, a)
    assert m == 10.0 or m == 20.0 or m == 25.0 or m == 5.0
    assert 0.15 <= m * 5e-5 / (2 * a) <= 0.6                # about 0.3 grain spacings
    _, _, fields, _ = run12
    d = fields["final"]["displacement"]
    m = default_magnification(d, a)
    assert 0.15 <= m * np.hypot(d[..., 0], d[..., 1]).max() / (2 * a) <= 0.6


def test_relative_aperture_change(run12):
    _, _, fields, _ = run12
    rel = relative_aperture_change(fields["final"]["aperture_x"], fields["initial"]["aperture_x"])
    assert rel.shape == (12, 11) and np.abs(rel).max() > 0
    np.testing.assert_array_equal(relative_aperture_change([2.0, 1.0], [1.0, 1.0]), [1.0, 0.0])
