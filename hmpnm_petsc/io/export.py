"""``hmpnm export``: a run's snapshots as VTK XML unstructured grids (``.vtu``), one file per
snapshot, and a ParaView collection (``run.pvd``) that orders them in time (docs/file-format.md,
"Exported files").

For readers of unstructured meshes only (meshio, VisIt, scripts that convert to Exodus or Gmsh),
and for 3D runs, whose run.xdmf is a structured grid.  Read with h5py alone (no MPI, no PETSc),
written with numpy: the points are the grain centres (deformed by the displacement with
``deformed``), the cells the pores (2D quadrilaterals, 3D hexahedra), and every array is stored as
little-endian binary, base64 encoded inline (``header_type="UInt64"``), which ParaView and meshio
read.

Cell data: ``saturation``, ``pressure`` [Pa] and ``aperture_x``, ``aperture_y`` (, ``aperture_z``)
[m], the radius of the throat on the cell's +x (+y, +z) face, NaN on the last layer along that axis
(it has no such throat).  Point data: ``displacement`` [m], always three components (u_z = 0 in 2D).
"""
from __future__ import annotations

import base64
import os
import xml.sax.saxutils as sax

import numpy as np

from .runfile import RunFileError, _config, _open, run_file, snapshot_groups
from .text_file import replace_text

VTK_QUAD, VTK_HEXAHEDRON = 9, 12
FORMATS = ("vtu",)


def export_run(directory: str, out: str | None = None, step: str | None = None, deformed: bool = False,
               overwrite: bool = False, fmt: str = "vtu") -> list[str]:
    """Write the snapshots of the run in ``directory`` (all of them, as run.xdmf lists them, or
    ``step``: ``final``, ``initial`` or a step number) as .vtu files into ``out`` (default
    DIR/export), with run.pvd when there is more than one.  Refuses to replace files unless
    ``overwrite``.  Returns the paths.  A run file that cannot be read, or lacks what is asked,
    raises RunFileError; only a failed write raises OSError."""
    if fmt not in FORMATS:
        raise RunFileError(f"unknown export format {fmt!r} (known: {', '.join(FORMATS)})")
    path = run_file(directory)
    out = out or os.path.join(os.path.dirname(path), "export")
    with _open(path) as h5:                  # checks the format version (1 to 3 are read)
        try:
            plan, pvd, lattice = _plan(h5, path, out, step)
        except (KeyError, ValueError) as exc:          # a damaged or partial file
            raise RunFileError(f"{path}: cannot read the snapshots to export ({exc})") from None
        present = [t for t in [target for _, target, _ in plan] + ([pvd] if pvd else []) if os.path.exists(t)]
        if present and not overwrite:
            raise RunFileError(f"{out} already holds {', '.join(os.path.basename(p) for p in present)}; "
                               "replace them with --overwrite")
        mesh = _mesh(*lattice)                   # the same lattice at rest for every snapshot
        for group, target, _ in plan:            # one snapshot in memory at a time
            try:
                grid = _snapshot(h5[f"fields/{group}"], mesh, lattice[0], lattice[1], deformed)
            except (KeyError, ValueError, OSError) as exc:
                raise RunFileError(f"{path}: cannot read snapshot {group} ({exc})") from None
            os.makedirs(out, exist_ok=True)
            _write_vtu(target, grid)
    if pvd:
        _write_pvd(pvd, [(t, os.path.basename(target)) for _, target, t in plan])
    return [target for _, target, _ in plan] + ([pvd] if pvd else [])


def _plan(h5, path: str, out: str, step: str | None):
    """(group, target file, time) per snapshot to write, run.pvd's path (None for one snapshot),
    and the lattice (N, dimension, spacing l [m])."""
    groups = snapshot_groups(h5)
    times = dict(zip(h5["series/step"][:].tolist(), h5["series/time"][:].tolist()))
    last = max(times) if times else 0
    if step is None and len(groups) > 1 and groups[-1] == "final" and groups[-2] == f"step_{last}":
        groups = groups[:-1]          # the same state as the last snapshot, as run.xdmf has it
    if step is not None:
        group = step if step in ("final", "initial") else f"step_{_step_number(step)}"
        if group not in h5.get("fields", {}):
            raise RunFileError(f"{path} has no snapshot {step!r}: it has {', '.join(groups) or 'none'}")
        groups = [group]
    if not groups:
        raise RunFileError(f"{path} has no field snapshot to export")
    # The lattice from the configuration and a field's shape: version 1 files have no /mesh.
    l = 2.0 * float(_config(h5)["lattice"]["grain_radius"])
    shape = h5[f"fields/{groups[0]}/aperture_x"].shape            # (N, N - 1) or (N, N, N - 1)
    plan = [(g, os.path.join(out, f"{g}.vtu"),
             0.0 if g == "initial" else times.get(last if g == "final" else int(g[5:]), 0.0)) for g in groups]
    return plan, (os.path.join(out, "run.pvd") if len(groups) > 1 else None), (shape[0], len(shape), l)


def _step_number(text: str) -> int:
    try:
        return int(text[5:] if text.startswith("step_") else text)
    except ValueError:
        raise RunFileError(f"--step wants a step number, final or initial, not {text!r}") from None


def _mesh(n: int, dim: int, l: float) -> dict:
    """The lattice at rest in VTK's order (x fastest): the grain centres [m] as points, three
    coordinates, and the pores as cells."""
    m = n + 1
    axes = np.meshgrid(*[np.arange(m)] * dim, indexing="ij")           # [k,] j, i
    points = np.zeros((m ** dim, 3))
    for d, a in enumerate(reversed(axes)):                              # x, y (, z)
        points[:, d] = a.ravel() * l
    cell_axes = np.meshgrid(*[np.arange(n)] * dim, indexing="ij")
    c = [a.ravel() for a in reversed(cell_axes)]                        # i, j (, k) per cell
    node = (lambda i, j, k=0: i + m * (j + m * k))
    if dim == 2:
        i, j = c
        cells = np.stack([node(i, j), node(i + 1, j), node(i + 1, j + 1), node(i, j + 1)], axis=1)
        cell_type = VTK_QUAD
    else:
        i, j, k = c
        cells = np.stack([node(i, j, k), node(i + 1, j, k), node(i + 1, j + 1, k), node(i, j + 1, k),
                          node(i, j, k + 1), node(i + 1, j, k + 1), node(i + 1, j + 1, k + 1),
                          node(i, j + 1, k + 1)], axis=1)
        cell_type = VTK_HEXAHEDRON
    return {"points": points, "cells": cells.astype(np.int64), "cell_type": cell_type}


def _snapshot(fields, mesh: dict, n: int, dim: int, deformed: bool) -> dict:
    """One snapshot on ``mesh``: its point and cell data, and the points moved by the displacement
    with ``deformed``."""
    m = n + 1
    points, point_data = mesh["points"], {}
    if "displacement" in fields:
        disp = np.zeros((m ** dim, 3))
        disp[:, :dim] = fields["displacement"][()].reshape(m ** dim, dim)
        point_data["displacement"] = disp
        if deformed:
            points = points + disp
    cell_data = {}
    for name in ("saturation", "pressure"):
        if name in fields:
            cell_data[name] = fields[name][()].astype(np.float64).ravel()
    for d in range(dim):
        name = "aperture_" + "xyz"[d]
        if name in fields:
            r = fields[name][()].astype(np.float64)          # one fewer along numpy axis dim-1-d
            full = np.full((n,) * dim, np.nan)
            full[tuple(slice(0, n - 1) if a == dim - 1 - d else slice(None) for a in range(dim))] = r
            cell_data[name] = full.ravel()
    return dict(mesh, points=points, point_data=point_data, cell_data=cell_data)


def _data_array(name: str, array: np.ndarray, components: int = 1) -> str:
    types = {np.dtype("float64"): "Float64", np.dtype("int64"): "Int64", np.dtype("uint8"): "UInt8"}
    raw = np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
    payload = base64.b64encode(np.uint64(len(raw)).tobytes() + raw).decode("ascii")
    comps = f' NumberOfComponents="{components}"' if components > 1 else ""
    return (f'<DataArray type="{types[array.dtype]}" Name={sax.quoteattr(name)}{comps} format="binary">'
            f'{payload}</DataArray>\n')


def _write_vtu(path: str, grid: dict) -> None:
    points, cells = grid["points"], grid["cells"]
    ncell, per = cells.shape
    parts = ['<?xml version="1.0"?>\n',
             '<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n',
             '<UnstructuredGrid>\n', f'<Piece NumberOfPoints="{len(points)}" NumberOfCells="{ncell}">\n',
             '<Points>\n', _data_array("Points", points, 3), '</Points>\n', '<Cells>\n',
             _data_array("connectivity", cells.ravel()),
             _data_array("offsets", np.arange(1, ncell + 1, dtype=np.int64) * per),
             _data_array("types", np.full(ncell, grid["cell_type"], dtype=np.uint8)), '</Cells>\n']
    parts.append('<PointData>\n')
    for name, a in grid["point_data"].items():
        parts.append(_data_array(name, a, a.shape[1] if a.ndim > 1 else 1))
    parts.append('</PointData>\n<CellData>\n')
    for name, a in grid["cell_data"].items():
        parts.append(_data_array(name, a))
    parts.append('</CellData>\n</Piece>\n</UnstructuredGrid>\n</VTKFile>\n')
    replace_text(path, "".join(parts))


def _write_pvd(path: str, entries) -> None:
    rows = "".join(f'  <DataSet timestep="{t!r}" part="0" file={sax.quoteattr(f)}/>\n' for t, f in entries)
    replace_text(path, f'<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n <Collection>\n'
                   f'{rows} </Collection>\n</VTKFile>\n')

