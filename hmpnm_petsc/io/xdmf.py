"""``run.xdmf``: the XDMF description of run.h5's snapshots that ParaView and meshio open
(docs/file-format.md, "run.xdmf"), and the flat views of run.h5 that it names in 2D.

Every DataItem's Dimensions is the shape of the dataset it names, which meshio requires (it reads
a dataset as it is and does not reshape it).  In 2D the unstructured quadrilateral mesh wants flat
arrays, N^2 cells and (N+1)^2 points, while run.h5 keeps every field in natural order, (N, N) and
(N+1, N+1, 3), for h5py users.  So run.h5 holds, under ``/xdmf``, HDF5 virtual datasets: flat views
of those arrays that store no data (one mapping each, in the same file), and run.xdmf names them.
In 3D run.xdmf is a structured grid whose Dimensions are the datasets' own shapes.
"""
from __future__ import annotations

import math

import h5py

VIEWS = "xdmf"                  #: the group of run.h5 that holds the flat views
#: the 2D datasets of a snapshot group that run.xdmf names
SNAPSHOT_FIELDS = ("saturation", "pressure", "displacement_xyz")
MESH_FIELDS = ("quadrilaterals", "nodes_xy")
_COMPONENTS = {"displacement_xyz", "quadrilaterals", "nodes_xy"}   #: a trailing axis of components


def write_views(h5, group: str, names) -> None:
    """Flat views ``/xdmf/<group>/<name>`` of ``/<group>/<name>`` (the leading axes of the lattice
    merged into one, a trailing component axis kept), where missing.  Collective in mpio mode (every
    rank sees the same file and makes the same metadata calls); ``h5`` None on ranks that do not
    write (gathered output)."""
    if h5 is None:
        return
    for name in names:
        src, view = f"{group}/{name}", f"{VIEWS}/{group}/{name}"
        if view in h5 or src not in h5:
            continue
        ds = h5[src]
        lattice = ds.shape[:-1] if name in _COMPONENTS else ds.shape
        shape = (math.prod(lattice),) + tuple(ds.shape[len(lattice):])
        layout = h5py.VirtualLayout(shape=shape, dtype=ds.dtype)
        layout[...] = h5py.VirtualSource(".", src, shape=ds.shape)     # "." = this file, wherever it moves
        h5.create_virtual_dataset(view, layout)


def drop_views(h5, group: str) -> None:
    """Remove the views of ``group`` (before the group itself is removed)."""
    if h5 is not None and f"{VIEWS}/{group}" in h5:
        del h5[f"{VIEWS}/{group}"]


def xdmf_text(n: int, h5name: str, snapshots, dim: int = 2) -> str:
    """``run.xdmf``: a temporal collection with one grid per snapshot ``(group, time, bytes)``,
    ``bytes`` the size of its floats (8 or 4, ``output.precision``).

    2D: every grid is the quadrilateral mesh of /mesh (XY geometry, so ParaView puts the lattice in
    the x-y plane), with the pores as cells (saturation, pressure) and the grains as points
    (displacement as a 3-vector (u_x, u_y, 0), so that Warp By Vector keeps the nodes in the plane).
    3D: a structured grid (3DSMesh) on /mesh/nodes_xyz, the pores its cells, the grains its points.
    2D names the flat views of :func:`write_views`.  Checked with Debian's ParaView 5.11, both its
    XDMF Reader and Xdmf3ReaderS (tests/test_paraview.py), and with meshio (tests/test_meshio.py)."""
    cells, points = n ** dim, (n + 1) ** dim
    if dim == 3:
        # ParaView's XDMF (2) reader wants the datasets' full shapes on a structured grid.
        cells, points = f"{n} {n} {n}", f"{n + 1} {n + 1} {n + 1}"

    def item(path, dims, number="Float", precision=8):
        return (f'<DataItem Dimensions="{dims}" NumberType="{number}" Precision="{precision}" Format="HDF">'
                f'{h5name}:{path}</DataItem>')
    if dim == 3:
        topology = f'<Topology TopologyType="3DSMesh" Dimensions="{points}"/>'
        geometry = f'<Geometry GeometryType="XYZ">{item("/mesh/nodes_xyz", f"{points} 3")}</Geometry>'
        vector = "displacement"
    else:
        topology = (f'<Topology TopologyType="Quadrilateral" NumberOfElements="{cells}">'
                    f'{item(f"/{VIEWS}/mesh/quadrilaterals", f"{cells} 4", "Int")}</Topology>')
        geometry = f'<Geometry GeometryType="XY">{item(f"/{VIEWS}/mesh/nodes_xy", f"{points} 2")}</Geometry>'
        vector = "displacement_xyz"
    grids = []
    for group, t, b in snapshots:
        f = f"/fields/{group}" if dim == 3 else f"/{VIEWS}/fields/{group}"
        grids.append(f'''   <Grid Name="{group}" GridType="Uniform">
    <Time Value="{t!r}"/>
    {topology}
    {geometry}
    <Attribute Name="saturation" AttributeType="Scalar" Center="Cell">{item(f + "/saturation", cells, precision=b)}</Attribute>
    <Attribute Name="pressure" AttributeType="Scalar" Center="Cell">{item(f + "/pressure", cells, precision=b)}</Attribute>
    <Attribute Name="displacement" AttributeType="Vector" Center="Node">{item(f + "/" + vector, f"{points} 3", precision=b)}</Attribute>
   </Grid>''')
    return ('<?xml version="1.0" ?>\n<Xdmf Version="3.0">\n <Domain>\n'
            '  <Grid Name="hmpnm" GridType="Collection" CollectionType="Temporal">\n'
            + "\n".join(grids) + "\n  </Grid>\n </Domain>\n</Xdmf>\n")
