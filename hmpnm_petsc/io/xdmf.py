"""``run.xdmf``: the XDMF description of run.h5's snapshots that ParaView opens (docs/file-format.md, "run.xdmf")."""
from __future__ import annotations

def xdmf_text(n: int, h5name: str, snapshots, dim: int = 2) -> str:
    """``run.xdmf``: a temporal collection with one grid per snapshot ``(group, time, bytes)``,
    ``bytes`` the size of its floats (8 or 4, ``output.precision``).

    2D: every grid is the quadrilateral mesh of /mesh (XY geometry, so ParaView puts the lattice in
    the x-y plane), with the pores as cells (saturation, pressure) and the grains as points
    (displacement as a 3-vector (u_x, u_y, 0), so that Warp By Vector keeps the nodes in the plane).
    3D: a structured grid (3DSMesh) on /mesh/nodes_xyz, the pores its cells, the grains its points.
    Checked with Debian's ParaView 5.11, both its XDMF Reader and Xdmf3ReaderS (tests/test_paraview.py)."""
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
                    f'{item("/mesh/quadrilaterals", f"{cells} 4", "Int")}</Topology>')
        geometry = f'<Geometry GeometryType="XY">{item("/mesh/nodes_xy", f"{points} 2")}</Geometry>'
        vector = "displacement_xyz"
    grids = []
    for group, t, b in snapshots:
        f = f"/fields/{group}"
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
