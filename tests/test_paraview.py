"""What a user sees in ParaView: a 2-rank coupled run opened with Debian's pvpython (ParaView 5.11)
under xvfb-run, with both XDMF readers, every snapshot and the final state.  Never skipped: `make
test` installs paraview and xvfb."""
import json
import os
import shutil
import subprocess

import h5py
import numpy as np
import pytest

from conftest import ROOT, run_cli, small_case

from hmpnm_petsc.io.plots import default_magnification

pytestmark = pytest.mark.mpi          # every test here runs the code under mpirun

N = 16
SCRIPT = os.path.join(ROOT, "tests", "paraview", "check_xdmf.py")
XVFB_ARGS = "-screen 0 1280x1024x24 -noreset"      # xvfb-run's default screen, plus -noreset (below)


@pytest.fixture(scope="module", params=["double", "single"])
def paraview_view(tmp_path_factory, request):
    """A run in each output precision (single: float32 snapshot fields, XDMF Precision 4)."""
    tmp = tmp_path_factory.mktemp("pv")
    small_case(tmp, "run", [f"lattice.n={N}", "output.every=25", f"output.precision={request.param}"], np_=2)
    directory = tmp / "run"
    run_cli(["export", str(directory)])
    shot = tmp / "saturation_warped.png"
    result, groups, data, scale, a = open_in_paraview(directory, 25, "displacement_xyz", shot)
    with h5py.File(directory / "checkpoints" / sorted(os.listdir(directory / "checkpoints"))[-2], "r") as ck:
        assert ck["state/pressure"].dtype == np.float64               # checkpoints always in double
    assert data[groups[0]]["saturation"].dtype == (np.float32 if request.param == "single" else np.float64)
    return result, groups, data, scale, shot, a


def open_in_paraview(directory, every, vector, shot):
    """Open DIR/run.xdmf in pvpython (tests/paraview/check_xdmf.py) as a user would; returns what
    ParaView saw, the snapshot groups, their HDF5 data, the warp scale and the grain radius."""
    with h5py.File(directory / "run.h5", "r") as h5:
        groups = sorted((g for g in h5["fields"] if g.startswith("step_")), key=lambda g: int(g[5:]))
        if h5["series/step"][-1] % every:
            groups.append("final")
        data = {g: {k: h5[f"fields/{g}/{k}"][:] for k in ("saturation", "pressure", vector)} for g in groups}
        a = tomllib_a(h5.attrs["config"])
    scale = default_magnification(data[groups[-1]][vector][..., :2], a)
    for tool in ("xvfb-run", "pvpython"):
        assert shutil.which(tool), f"{tool} not found: `make test` installs paraview and xvfb"
    # An absolute path, as ParaView's file dialog gives (Xdmf3ReaderS mis-joins a bare file name).
    # -noreset: an X server resets when its last client disconnects, and pvpython's render-capability
    # probe closes its display connection just before the render view opens the next one.  A
    # connection made during the reset fails ("bad X server connection", SIGABRT in
    # vtkXOpenGLRenderWindow): measured 16 of 40 calls with all cores busy, 0 of 25 with -noreset.
    pvd = []
    if (directory / "export" / "run.pvd").exists():       # hmpnm export's files, at rest
        pvd = [str(directory / "export" / "run.pvd")]
    proc = subprocess.run(["xvfb-run", "-a", "-s", XVFB_ARGS, "pvpython", SCRIPT, str(directory / "run.xdmf"),
                           str(shot), repr(scale)] + pvd,
                          capture_output=True, text=True, timeout=300, cwd=str(directory.parent))
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    # ParaView's own error lines first: the stack trace that follows an abort fills the tail.
    errors = "\n".join(ln for ln in proc.stderr.splitlines() if " ERR| " in ln or "Error" in ln)
    assert proc.returncode == 0 and lines, errors[-3000:] + "\n" + proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(lines[-1][7:]), groups, data, scale, a


def tomllib_a(text):
    import tomllib
    return float(tomllib.loads(text)["lattice"]["grain_radius"])


def check_snapshots(steps, groups, data, scale, a, n, dim, vector):
    """What ParaView saw in every snapshot against that snapshot's HDF5 data: the grid (N^dim cells,
    (N+1)^dim points, bounds [0, N l] per axis, z = 0 in 2D), the arrays and their sums, and Warp By
    Vector moving every point by scale x displacement."""
    assert len(steps) == len(groups) >= 2, (len(steps), groups)
    side = n * 2 * a
    cells, points = n ** dim, (n + 1) ** dim
    for step, group in zip(steps, groups):
        assert step["points"] == points and step["cells"] == cells, step
        assert step["cell_arrays"]["saturation"] == [cells, 1]
        assert step["cell_arrays"]["pressure"] == [cells, 1]
        assert step["point_arrays"]["displacement"] == [points, 3]
        np.testing.assert_allclose(step["bounds"], [0, side] * dim + [0, 0] * (3 - dim), atol=1e-12)
        # This snapshot's own data, not another's.
        d = data[group]
        eps = np.finfo(d["saturation"].dtype).eps
        np.testing.assert_allclose(step["saturation_sum"], d["saturation"].sum(dtype=float), rtol=1e3 * eps)
        np.testing.assert_allclose(step["pressure_sum"], d["pressure"].sum(dtype=float), rtol=1e3 * eps)
        np.testing.assert_allclose(step["displacement_sum"], np.abs(d[vector]).sum(dtype=float), rtol=1e3 * eps)
        assert step["warp_error"] < 10 * eps * side
        umax = float(np.abs(d[vector]).max())
        assert umax > 0 and step["warp_moved"] == pytest.approx(scale * umax, rel=100 * eps)
        # 2D: the nodes move within the lattice plane; 3D: z moves too.
        assert (step["warp_out_of_plane"] == 0.0) if dim == 2 else (step["warp_out_of_plane"] > 0)


@pytest.mark.mpi
@pytest.mark.parametrize("reader", ["XDMFReader", "Xdmf3ReaderS", "PVDReader"])
def test_paraview_reads_every_snapshot(paraview_view, reader):
    """run.xdmf with both XDMF readers, and the files of ``hmpnm export`` (run.pvd)."""
    result, groups, data, scale, _, a = paraview_view
    assert len(groups) >= 3
    check_snapshots(result[reader], groups, data, scale, a, N, 2, "displacement_xyz")


@pytest.mark.mpi
def test_paraview_screenshot_is_not_blank(paraview_view):
    import matplotlib.image as mpimg
    shot = paraview_view[4]
    img = mpimg.imread(shot)[..., :3]
    background = img[2, 2]
    lattice = np.any(np.abs(img - background) > 0.02, axis=-1)
    colours = np.unique((img[lattice] * 255).astype(np.uint8), axis=0)
    assert lattice.mean() > 0.25, lattice.mean()          # the lattice fills much of the view
    assert len(colours) >= 8, len(colours)                # coloured by saturation, not one flat colour


@pytest.fixture(scope="module")
def paraview_view_3d(tmp_path_factory):
    """A 2-rank coupled run on the cubic lattice (docs/model.md 13): a 3DSMesh grid in run.xdmf."""
    tmp = tmp_path_factory.mktemp("pv3")
    n = 8
    small_case(tmp, "run", [f"lattice.n={n}", "lattice.dim=3", "output.every=20"], np_=2)
    result, groups, data, scale, a = open_in_paraview(tmp / "run", 20, "displacement", tmp / "shot.png")
    return result, groups, data, scale, a, n


@pytest.mark.mpi
@pytest.mark.parametrize("reader", ["XDMFReader", "Xdmf3ReaderS"])
def test_paraview_reads_a_3d_run(paraview_view_3d, reader):
    result, groups, data, scale, a, n = paraview_view_3d
    check_snapshots(result[reader], groups, data, scale, a, n, 3, "displacement")
