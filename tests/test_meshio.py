"""What a user gets from meshio, the Python library people convert meshes with: run.xdmf of a
2-rank 2D run read step by step and written to VTU, and the files of ``hmpnm export`` (2D and 3D,
whose run.xdmf is a structured grid meshio cannot read), all equal to run.h5.  meshio is a
test-only dependency (`make test` installs it from PyPI, docs/file-format.md)."""
import os
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from conftest import ROOT, run_cli, small_case

meshio = pytest.importorskip("meshio", reason="make test installs meshio (a test-only client)")

pytestmark = pytest.mark.mpi          # the runs are made under mpirun

N = 16


@pytest.fixture(scope="module")
def run2d(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("meshio")
    small_case(tmp, "run", [f"lattice.n={N}", "output.every=25"], np_=2)
    return tmp / "run"


def _h5(directory):
    return h5py.File(os.path.join(directory, "run.h5"), "r")


def test_meshio_reads_every_step_of_run_xdmf(run2d, tmp_path):
    reader = meshio.xdmf.TimeSeriesReader(str(run2d / "run.xdmf"))
    points, cells = reader.read_points_cells()
    with _h5(run2d) as h5:
        groups = [g for g in h5["fields"] if g != "initial"]
        assert points.shape == ((N + 1) ** 2, 2) and len(cells) == 1 and cells[0].type == "quad"
        np.testing.assert_array_equal(points, h5["mesh/nodes_xy"][()].reshape(-1, 2))
        np.testing.assert_array_equal(cells[0].data, h5["mesh/quadrilaterals"][()].reshape(-1, 4))
        assert reader.num_steps == len(groups) >= 3
        times = dict(zip(h5["series/step"][:], h5["series/time"][:]))
        seen = []
        for k in range(reader.num_steps):
            t, point_data, cell_data = reader.read_data(k)
            group = min(groups, key=lambda g: abs((times[int(g[5:])] if g.startswith("step_") else h5["series/time"][-1]) - t))
            seen.append(group)
            f = h5[f"fields/{group}"]
            np.testing.assert_array_equal(cell_data["saturation"][0], f["saturation"][()].ravel())
            np.testing.assert_array_equal(cell_data["pressure"][0], f["pressure"][()].ravel())
            np.testing.assert_array_equal(point_data["displacement"], f["displacement_xyz"][()].reshape(-1, 3))
            # ... and what meshio writes from it holds the same numbers.
            vtu = tmp_path / f"{k}.vtu"
            meshio.Mesh(points, cells, point_data=point_data, cell_data=cell_data).write(str(vtu))
            back = meshio.read(str(vtu))
            np.testing.assert_array_equal(back.points[:, :2], points)
            np.testing.assert_array_equal(back.cells[0].data, cells[0].data)
            np.testing.assert_array_equal(back.cell_data["saturation"][0], f["saturation"][()].ravel())
            np.testing.assert_array_equal(back.point_data["displacement"], f["displacement_xyz"][()].reshape(-1, 3))
        assert sorted(seen) == sorted(groups)
        # Every DataItem's Dimensions is the shape of the dataset it names.
        for item in ET.parse(run2d / "run.xdmf").getroot().iter("DataItem"):
            name = item.text.split(":")[1]
            assert tuple(int(d) for d in item.get("Dimensions").split()) == h5[name].shape, name


def _check_export(directory, group, mesh, dim, deformed=False):
    """One exported snapshot against run.h5: points (at rest or deformed), cells (each cell's centre
    is its pore's), cell data and point data."""
    n = N if dim == 2 else 6
    with _h5(directory) as h5:
        f = h5[f"fields/{group}"]
        rest = h5["mesh/nodes_xy" if dim == 2 else "mesh/nodes_xyz"][()].reshape(-1, dim)
        u = f["displacement"][()].reshape(-1, dim)
        l = float(rest[1, 0] - rest[0, 0])
        expected = rest + u if deformed else rest
        np.testing.assert_allclose(mesh.points[:, :dim], expected, rtol=0, atol=1e-15)
        assert np.all(mesh.points[:, dim:] == 0.0)
        kind = "quad" if dim == 2 else "hexahedron"
        assert [c.type for c in mesh.cells] == [kind]
        cells = mesh.cells[0].data
        assert cells.shape == (n ** dim, 2 ** dim)
        centre = rest[cells].mean(axis=1)                       # at rest: the pore centres, x fastest
        idx = np.stack(np.meshgrid(*[np.arange(n)] * dim, indexing="ij")[::-1], axis=-1).reshape(-1, dim)
        np.testing.assert_allclose(centre, (idx + 0.5) * l, rtol=0, atol=1e-12 * l)
        for name in ("saturation", "pressure"):
            np.testing.assert_array_equal(mesh.cell_data[name][0], f[name][()].ravel())
        ax = dim - 1                                            # aperture_x: one fewer along i
        ap = mesh.cell_data["aperture_x"][0].reshape((n,) * dim)
        np.testing.assert_array_equal(np.take(ap, range(n - 1), axis=ax), f["aperture_x"][()])
        assert np.isnan(np.take(ap, n - 1, axis=ax)).all()
        disp = mesh.point_data["displacement"]
        np.testing.assert_array_equal(disp[:, :dim], u)
        assert np.all(disp[:, dim:] == 0.0)


def test_export_2d_every_snapshot_and_one(run2d, tmp_path):
    proc = run_cli(["export", str(run2d), "--out", str(tmp_path / "all")])
    with _h5(run2d) as h5:
        steps = sorted((g for g in h5["fields"] if g.startswith("step_")), key=lambda g: int(g[5:]))
        times, last = h5["series/time"][:], int(h5["series/step"][-1])
    # The snapshots as run.xdmf lists them: "final" unless it is the last step_<k>.
    groups = steps + ([] if f"step_{last}" in steps else ["final"])
    assert "exported" in proc.stdout
    assert sorted(os.listdir(tmp_path / "all")) == sorted([f"{g}.vtu" for g in groups] + ["run.pvd"])
    for g in groups:
        _check_export(run2d, g, meshio.read(str(tmp_path / "all" / f"{g}.vtu")), 2)
    # run.pvd orders them in time, for ParaView.
    rows = ET.parse(tmp_path / "all" / "run.pvd").getroot().iter("DataSet")
    stamps = [(float(r.get("timestep")), r.get("file")) for r in rows]
    assert [t for t, _ in stamps] == sorted(t for t, _ in stamps) and stamps[-1] == (times[-1], f"{groups[-1]}.vtu")
    # Files are not replaced unless asked; one snapshot, deformed.
    again = run_cli(["export", str(run2d), "--out", str(tmp_path / "all")], check=False)
    assert again.returncode == 2 and "--overwrite" in again.stderr and again.stderr.count("error") == 1
    run_cli(["export", str(run2d), "--step", "final", "--deformed", "--out", str(tmp_path / "one")])
    assert os.listdir(tmp_path / "one") == ["final.vtu"]
    _check_export(run2d, "final", meshio.read(str(tmp_path / "one" / "final.vtu")), 2, deformed=True)
    missing = run_cli(["export", str(run2d), "--step", "7"], check=False)
    assert missing.returncode == 2 and "has no snapshot '7'" in missing.stderr
    # What is not a run: one message, exit 2, and no folder left behind.
    bad = tmp_path / "bad.h5"
    bad.write_text("not HDF5")
    proc = run_cli(["export", str(bad), "--out", str(tmp_path / "none")], check=False)
    assert proc.returncode == 2 and proc.stderr.count("error") == 1 and "Traceback" not in proc.stderr
    assert not (tmp_path / "none").exists()
    # A version 1 file (no /mesh, no views) exports the same grid, from its configuration.
    import shutil
    old = tmp_path / "v1.h5"
    shutil.copy(run2d / "run.h5", old)
    with h5py.File(old, "a") as h5:
        del h5["mesh"], h5["xdmf"]
        h5.attrs["format_version"] = np.int64(1)
    run_cli(["export", str(old), "--step", "final", "--out", str(tmp_path / "v1")])
    a, b = (meshio.read(str(tmp_path / d / "final.vtu")) for d in ("v1", "one"))
    np.testing.assert_array_equal(a.cells[0].data, b.cells[0].data)
    np.testing.assert_allclose(a.points + a.point_data["displacement"], b.points, rtol=0, atol=1e-15)


def test_export_3d_on_two_ranks(tmp_path):
    out = tmp_path / "r3d"
    run_cli(["run", os.path.join(ROOT, "runs", "reference_3d.toml"), "--output", str(out),
             "--set", "lattice.n=6", "--set", "run.max_steps=8", "--set", "output.every=4",
             "--set", "output.progress_seconds=0"], np_=2)
    with pytest.raises(meshio.ReadError):           # why the export exists: meshio reads no 3DSMesh
        meshio.xdmf.TimeSeriesReader(str(out / "run.xdmf")).read_points_cells()
    run_cli(["export", str(out), "--deformed"])
    for g in ("step_4", "step_8"):
        _check_export(out, g, meshio.read(str(out / "export" / f"{g}.vtu")), 3, deformed=True)


def test_a_version_2_run_gains_the_views_when_restarted(run2d, tmp_path):
    """A run written before the views (format version 2) is continued in place: the restart adds
    the views of its mesh and kept snapshots, and meshio reads its run.xdmf."""
    import shutil
    part = tmp_path / "v2"
    shutil.copytree(run2d, part)
    with h5py.File(part / "run.h5", "a") as h5:
        del h5["xdmf"]
        h5.attrs["format_version"] = np.int64(2)
        last = int(h5["series/step"][-1])
    ckpts = sorted(os.listdir(part / "checkpoints"))
    newest = [c for c in ckpts if c.endswith(".h5")][-2]           # before the end: the run goes on
    proc = run_cli(["run", "--restart", str(part / "checkpoints" / newest)], np_=2)
    assert "moved aside" not in proc.stdout
    with _h5(part) as h5:
        assert int(h5.attrs["format_version"]) == 3 and int(h5["series/step"][-1]) == last
        kept = [g for g in h5["fields"] if g != "initial"]
    reader = meshio.xdmf.TimeSeriesReader(str(part / "run.xdmf"))
    reader.read_points_cells()
    assert reader.num_steps == len(kept)
    for k in range(reader.num_steps):
        reader.read_data(k)
