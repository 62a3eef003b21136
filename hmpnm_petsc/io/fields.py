"""The fields of a run as owned blocks in natural order, ready for :func:`~hmpnm_petsc.io.h5.write_blocks`:
state fields, throat apertures and the lattice as a mesh (docs/file-format.md, "Fields")."""
from __future__ import annotations

import numpy as np


def field_blocks(sim) -> dict:
    """Owned blocks of the output fields: name -> (global shape, index ranges, array), the ranges
    one (start, end) per leading axis of the global shape, in numpy order ([k,] j, i)."""
    lat, st = sim.lat, sim.state
    n, dim = lat.n, lat.dim
    pores, nodes = (n,) * dim, (n + 1,) * dim
    out = {"saturation": (pores, lat.pore_ranges, lat.pores(st.s).copy()),
           "pressure": (pores, lat.pore_ranges, lat.pores(st.p).copy())}
    out["displacement"] = (nodes, lat.node_ranges, lat.nodes(st.u).copy())
    if dim == 2:
        # (u_x, u_y, 0): ParaView's "Warp By Vector" wants three components (run.xdmf points here).
        u3 = np.zeros(lat.node_shape + (3,))
        u3[..., :2] = out["displacement"][2]
        out["displacement_xyz"] = (nodes, lat.node_ranges, u3)
    springs = sim.mechanics.spring_fields(st.u) if sim.mechanics is not None else None
    for d in range(dim):
        # The springs along d from the owned nodes with index < N along d.
        rng = tuple((s, min(e, n)) if ax == dim - 1 - d else (s, e) for ax, (s, e) in enumerate(lat.node_ranges))
        shape = tuple(n if ax == dim - 1 - d else n + 1 for ax in range(dim))
        h = springs[d] if springs is not None else np.zeros(tuple(e - s for s, e in rng))
        out["contraction_" + "xyz"[d]] = (shape, rng, h)
    for name, vec in (("bond", st.bond), ("shear_ref", st.shear_ref)):
        if vec is not None:           # with shear (docs/model.md 14): per node, the contacts leaving it
            dof = vec.getLocalSize() // max(int(np.prod(lat.node_shape)), 1)
            out[name] = (nodes, lat.node_ranges, vec.getArray().reshape(lat.node_shape + (dof,)).copy())
    return out


def aperture_blocks(lat, rvec, suffix="") -> dict:
    """The aperture grid of the throats along each axis of a throat vector (2D: aperture_x (N, N-1),
    aperture_y (N-1, N); 3D: aperture_x (N, N, N-1), ... aperture_z (N-1, N, N))."""
    n, dim = lat.n, lat.dim
    r = lat.throats(rvec)
    out = {}
    for d in range(dim):
        ax = dim - 1 - d
        rng = tuple((s, min(e, n - 1)) if a == ax else (s, e) for a, (s, e) in enumerate(lat.pore_ranges))
        shape = tuple(n - 1 if a == ax else n for a in range(dim))
        keep = tuple(slice(0, e - s) for s, e in rng)
        out["aperture_" + "xyz"[d] + suffix] = (shape, rng, r[keep + (d,)].copy())
    return out


def mesh_blocks(lat) -> dict:
    """The lattice as a mesh for ParaView, written once per file.  2D: ``nodes_xy`` ((N+1), (N+1), 2)
    the grain centres [m] and ``quadrilaterals`` (N, N, 4) the four node numbers (``i + (N+1) j``,
    counter-clockwise from the lower left) of each pore cell.  3D: ``nodes_xyz`` ((N+1)^3, 3), the
    points of a structured grid whose cells are the pores (no connectivity needed)."""
    n, l = lat.n, lat.l
    coords = [lat.owned(c) * l for c in lat.node_coords]
    if lat.dim == 3:
        return {"nodes_xyz": ((n + 1,) * 3, lat.node_ranges, np.stack(coords, axis=-1).astype(np.float64))}
    xy = np.stack(coords, axis=-1).astype(np.float64)
    I, J = lat.owned(lat.I), lat.owned(lat.J)
    node = lambda i, j: i + (n + 1) * j
    quads = np.stack([node(I, J), node(I + 1, J), node(I + 1, J + 1), node(I, J + 1)], axis=-1).astype(np.int64)
    return {"nodes_xy": ((n + 1, n + 1), lat.node_ranges, xy),
            "quadrilaterals": ((n, n), lat.pore_ranges, quads)}
