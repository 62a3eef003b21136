"""The distributed lattice: PETSc DMDAs, ownership and index maps (the disorder draw itself is
in disorder.py, the reductions over ranks in reductions.py).

One code for the square (``dim = 2``, docs/model.md section 1) and the cubic lattice (``dim = 3``,
section 13).  Pores ``P(i,j[,k])`` sit in the cells, centred at ``((i+1/2), (j+1/2)[, (k+1/2)]) 2a``;
the (N+1)^dim grain centres (nodes) at ``2a (i, j[, k])``.  Lattice axes are numbered ``d = 0, 1, 2``
for x, y, z.  Every pore owns the data of the throat on its *upper* face along each axis (x: east,
y: north, z: top), which ride as the ``dim`` dof of a companion DMDA with the same decomposition.
The node DMDA has ownership ranges matched to the pores: a rank owning pore columns ``[xs, xe)``
owns node columns ``[xs, xe)``, plus column N on the last rank (likewise along y and z).

Owned blocks are numpy arrays indexed ``[k, j, i]`` (``[j, i]`` in 2D: the last axis is x, which is
the DMDA memory layout), so lattice axis d is numpy axis ``dim - 1 - d``.  Many per-step
computations need one layer of neighbours; :meth:`Lattice.padded` returns the owned block with a
one-cell halo on every side, filled from the ghost region where the neighbour is inside the lattice
and with ``fill`` outside it.  Halo cells outside the lattice therefore never need special cases:
their throats have zero aperture and zero conductance.

Arrays of the throats along axis d on the padded block have one entry less along that axis: entry
``m`` joins padded cells ``m`` and ``m + 1`` (its *lower* and *upper* cell).  The slice helpers
:meth:`Lattice.lower`, :meth:`~Lattice.upper`, :meth:`~Lattice.face_lo`, :meth:`~Lattice.face_hi`,
:meth:`~Lattice.nb_lo` and :meth:`~Lattice.nb_hi` name these index ranges once.
"""
from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from ..core.config import Config
from .disorder import draw_apertures, inlet_mask, throat_grid, throat_offset
from .reductions import Reductions

X, Y, Z = 0, 1, 2      #: lattice axes: the dof of the x-, y- and z-throat (and of u_x, u_y, u_z)
AXES = "xyz"

class Lattice(Reductions):
    """Pores, throats and nodes of an N^dim lattice distributed over ``comm``.

    Attributes (owned block of pores): ``starts``, ``ends`` (global index ranges per lattice axis,
    x first), ``shape`` (the owned block in numpy order), and in 2D and 3D alike ``xs, xe, ys, ye,
    nx, ny`` (``zs, ze, nz`` in 3D); ``da_pore`` (dof 1), ``da_throat`` (dof dim: the throat on the
    upper face along each axis), ``da_node`` (dof dim: u_x, u_y[, u_z]).  Static masks and indices
    are kept as padded arrays (halo 1, see module doc).
    """

    def __init__(self, cfg: Config, comm=None):
        comm = comm or PETSc.COMM_WORLD
        self.cfg = cfg
        self.comm = comm
        self.mpi = comm.tompi4py()
        self.serial = comm.getSize() == 1        #: one rank: the reductions below are the local values
        n = self.n = cfg.lattice.n
        dim = self.dim = cfg.lattice.dim
        self.a = cfg.a
        self.t = cfg.t
        self.l = 2.0 * cfg.a
        self.pore_volume = cfg.pore_volume
        self.n_pores = n ** dim
        self.n_throats = dim * (n - 1) * n ** (dim - 1)

        self.da_pore = PETSc.DMDA().create(dim=dim, sizes=(n,) * dim, dof=1, stencil_width=1,
                                           stencil_type=PETSc.DMDA.StencilType.BOX, comm=comm)
        self.da_throat = self.da_pore.duplicate(dof=dim)
        ranges = [np.asarray(r, dtype=int) for r in self.da_pore.getOwnershipRanges()]
        self.procs = tuple(len(r) for r in ranges)            #: process grid, x first
        self.proc_x, self.proc_y = self.procs[0], self.procs[1]
        coords, r = [], comm.getRank()
        for npr in self.procs:                                # DMDA ranks: x fastest
            coords.append(r % npr)
            r //= npr
        self.proc_coords = tuple(coords)                      #: this rank's place in the grid, x first
        node_ranges = [r.copy() for r in ranges]
        for r in node_ranges:
            r[-1] += 1
        self.da_node = PETSc.DMDA().create(dim=dim, sizes=(n + 1,) * dim, dof=dim, stencil_width=1,
                                           stencil_type=PETSc.DMDA.StencilType.BOX,
                                           ownership_ranges=tuple(tuple(r) for r in node_ranges), comm=comm)
        rng = self.da_pore.getRanges()
        self.starts = tuple(int(s) for s, e in rng)
        self.ends = tuple(int(e) for s, e in rng)
        self.sizes = tuple(e - s for s, e in zip(self.starts, self.ends))     #: owned pores per axis, x first
        self.shape = tuple(reversed(self.sizes))                              #: owned block, numpy order
        nrng = self.da_node.getRanges()
        self.node_starts = tuple(int(s) for s, e in nrng)
        self.node_ends = tuple(int(e) for s, e in nrng)
        self.node_sizes = tuple(e - s for s, e in zip(self.node_starts, self.node_ends))
        self.node_shape = tuple(reversed(self.node_sizes))
        assert self.node_starts == self.starts, "node and pore ownership must match"
        #: the owned block's global index ranges in numpy order ((k,) j, i), for hyperslab I/O
        self.pore_ranges = tuple(reversed(list(zip(self.starts, self.ends))))
        self.node_ranges = tuple(reversed(list(zip(self.node_starts, self.node_ends))))
        (self.xs, self.xe), (self.ys, self.ye) = rng[0], rng[1]
        self.nx, self.ny = self.sizes[0], self.sizes[1]
        (self.nxs, self.nxe), (self.nys, self.nye) = nrng[0], nrng[1]
        self.nnx, self.nny = self.node_sizes[0], self.node_sizes[1]
        if dim == 3:
            self.zs, self.ze = rng[2]
            self.nz = self.sizes[2]
            self.nzs, self.nze = nrng[2]
            self.nnz = self.node_sizes[2]

        # PETSc global index of every pore and node, from the ownership tables (ranks x fastest).
        self._pore_map = OwnershipMap(ranges)
        self._node_map = OwnershipMap(node_ranges)

        # Padded global coordinates of the owned block plus halo: coords[d] is the global index along
        # lattice axis d of every padded cell (I, J[, K] as attributes too).
        axes = [np.arange(s - 1, e + 1) for s, e in zip(self.starts, self.ends)]
        self.coords = tuple(reversed(np.meshgrid(*reversed(axes), indexing="ij")))
        self.I, self.J = self.coords[0], self.coords[1]
        if dim == 3:
            self.K = self.coords[2]
        self.inside = np.logical_and.reduce([(c >= 0) & (c < n) for c in self.coords])
        clipped = [np.clip(c, 0, n - 1) for c in self.coords]
        self.petsc_index = np.where(self.inside, self._pore_map(*clipped), -1)
        self.natural_index = np.where(self.inside, self._ravel(self.coords, n), -1)
        self.outlet = self.inside & np.logical_or.reduce([(c == 0) | (c == n - 1) for c in self.coords])
        self.inlet = self.inside & inlet_mask(n, self.coords)
        # Global id of the throat on the upper face along each axis of every padded cell; -1 = none.
        self.throat_id = tuple(
            np.where(self.inside & (self.coords[d] < n - 1),
                     throat_offset(n, dim, d) + self._ravel(self.coords, throat_grid(n, dim, d)), -1)
            for d in range(dim))
        # Nodes: padded block of the owned nodes, with their PETSc index (per node, times dim + dof).
        naxes = [np.arange(s - 1, e + 1) for s, e in zip(self.node_starts, self.node_ends)]
        self.node_coords = tuple(reversed(np.meshgrid(*reversed(naxes), indexing="ij")))
        self.NI, self.NJ = self.node_coords[0], self.node_coords[1]
        self.node_inside = np.logical_and.reduce([(c >= 0) & (c <= n) for c in self.node_coords])
        self.node_petsc_index = np.where(self.node_inside,
                                         self._node_map(*[np.clip(c, 0, n) for c in self.node_coords]), -1)
        self.node_fixed = self.node_inside & np.logical_or.reduce([(c == 0) | (c == n) for c in self.node_coords])
        self.n_inlet = int(self.mpi.allreduce(int(self.owned(self.inlet).sum())))

        # Local vectors reused for ghost exchanges, one per DM.
        self._lvec = {id(self.da_pore): self.da_pore.createLocalVec(),
                      id(self.da_throat): self.da_throat.createLocalVec(),
                      id(self.da_node): self.da_node.createLocalVec()}

    def destroy(self) -> None:
        """Free the PETSc objects (a process that runs many cases, e.g. a sweep, must)."""
        for vec in self._lvec.values():
            vec.destroy()
        for vec in self.__dict__.get("_scratch", {}).values():
            vec.destroy()
        for da in self.__dict__.get("_node_das", {}).values():
            da.destroy()
        for da in (self.da_node, self.da_throat, self.da_pore):
            da.destroy()

    def node_da(self, dof: int) -> PETSc.DMDA:
        """A DMDA of the node layout with ``dof`` values per node (contact data kept by the node
        each contact leaves along +d), made once; :meth:`padded` works on it."""
        das = self.__dict__.setdefault("_node_das", {})
        if dof not in das:
            das[dof] = self.da_node.duplicate(dof=dof)
            self._lvec[id(das[dof])] = das[dof].createLocalVec()
        return das[dof]

    # ---------------------------------------------------------------- index helpers
    @staticmethod
    def _ravel(coords, sizes):
        """Natural (x fastest) index of global coordinates on a grid of ``sizes`` (an int: cubic)."""
        if np.isscalar(sizes):
            sizes = (sizes,) * len(coords)
        out, stride = 0, 1
        for c, s in zip(coords, sizes):
            out = out + stride * c
            stride *= s
        return out

    def pore_index(self, *ijk):
        """PETSc global index of pores (i, j[, k]) (arrays of global indices inside the lattice)."""
        return self._pore_map(*ijk)

    def node_index(self, *ijk):
        """PETSc global number of nodes (i, j[, k]) (times ``dim``, plus the dof, is the Vec index)."""
        return self._node_map(*ijk)

    def np_axis(self, d: int) -> int:
        """The numpy axis of lattice axis d (x is the last)."""
        return self.dim - 1 - d

    def along(self, d: int, along: slice, across: slice) -> tuple:
        """An index of an array in numpy order: ``along`` on lattice axis d, ``across`` on the others."""
        return tuple(along if ax == self.dim - 1 - d else across for ax in range(self.dim))

    def cached(self, key, make):
        """``make()``, built once per ``key`` and kept (the slices below are asked for many times per step)."""
        cache = self.__dict__.setdefault("_slices", {})
        if key not in cache:
            cache[key] = make()
        return cache[key]

    def lower(self, d: int) -> tuple:
        """Padded cells -> the lower cell of every throat along d (all rows across)."""
        return self.cached(("lower", d), lambda: self.along(d, slice(0, -1), slice(None)))

    def upper(self, d: int) -> tuple:
        """Padded cells -> the upper cell of every throat along d."""
        return self.cached(("upper", d), lambda: self.along(d, slice(1, None), slice(None)))

    def face_lo(self, d: int) -> tuple:
        """Throats along d -> the throat on the lower face of every owned pore."""
        return self.cached(("face_lo", d), lambda: self.along(d, slice(0, self.sizes[d]), slice(1, -1)))

    def face_hi(self, d: int) -> tuple:
        """Throats along d -> the throat on the upper face of every owned pore (the one it owns)."""
        return self.cached(("face_hi", d), lambda: self.along(d, slice(1, self.sizes[d] + 1), slice(1, -1)))

    def nb_lo(self, d: int, nodes: bool = False) -> tuple:
        """Padded cells (or nodes) -> the lower neighbour along d of every owned pore (or node)."""
        size = (self.node_sizes if nodes else self.sizes)[d]
        return self.cached(("nb_lo", d, nodes), lambda: self.along(d, slice(0, size), slice(1, -1)))

    def nb_hi(self, d: int, nodes: bool = False) -> tuple:
        """Padded cells (or nodes) -> the upper neighbour along d of every owned pore (or node)."""
        return self.cached(("nb_hi", d), lambda: self.along(d, slice(2, None), slice(1, -1)))

    @property
    def stencil(self) -> tuple[tuple[int, int], ...]:
        return self.cached("stencil", self._stencil)

    def _stencil(self):
        """The face neighbours of a pore as (axis, side) in PETSc column order: lower neighbours from
        the last axis down, then upper ones from x up (2D: S, W, E, N; 3D: B, S, W, E, N, T).  Sums
        over neighbours run in this order, so that every rank adds in the same order."""
        return tuple((d, -1) for d in reversed(range(self.dim))) + tuple((d, 1) for d in range(self.dim))

    def owned(self, padded: np.ndarray) -> np.ndarray:
        """The owned block (a view) of a padded array."""
        return padded[(slice(1, -1),) * self.dim]

    def center(self) -> tuple[float, ...]:
        """Lattice centre [m] (the inlet is the block of pores around it)."""
        return (self.n * self.a,) * self.dim

    # ---------------------------------------------------------------- vectors
    @staticmethod
    def global_vec(da: PETSc.DMDA) -> PETSc.Vec:
        """A global Vec of ``da`` that every rank writes through its own local array only (the
        project never sets another rank's entries): its assembly then only advances the Vec's state,
        so that PETSc's cached norms see the change, without the reduction over the ranks that an
        assembly makes otherwise (VEC_IGNORE_OFF_PROC_ENTRIES; measured, one per assembly, ~10
        per step).  A duplicate drops other ranks' entries too, but its assembly reduces again
        (both measured on PETSc 3.18): give it :meth:`local_writes` where it is assembled."""
        return Lattice.local_writes(da.createGlobalVec())

    @staticmethod
    def local_writes(vec: PETSc.Vec) -> PETSc.Vec:
        """``vec``, told that its entries are only written by their own rank (see :meth:`global_vec`)."""
        vec.setOption(PETSc.Vec.Option.IGNORE_OFF_PROC_ENTRIES, True)
        return vec

    def pore_vec(self, owned: np.ndarray | None = None) -> PETSc.Vec:
        vec = self.global_vec(self.da_pore)
        if owned is not None:
            vec.getArray()[:] = np.asarray(owned, dtype=float).ravel()
            vec.assemble()
        return vec

    def throat_vec(self, *per_axis: np.ndarray) -> PETSc.Vec:
        """A throat Vec from one owned array per axis (x first)."""
        vec = self.global_vec(self.da_throat)
        arr = vec.getArray().reshape(self.shape + (self.dim,))
        for d, values in enumerate(per_axis):
            arr[..., d] = values
        vec.assemble()
        return vec

    @staticmethod
    def view(vec: PETSc.Vec, shape: tuple, dof: int = 1) -> np.ndarray:
        """Writable numpy view of the owned block of a global DMDA vector, indexed [(k,) j, i(, dof)]."""
        arr = vec.getArray()
        return arr.reshape(shape) if dof == 1 else arr.reshape(tuple(shape) + (dof,))

    def pores(self, vec: PETSc.Vec) -> np.ndarray:
        return self.view(vec, self.shape)

    def throats(self, vec: PETSc.Vec) -> np.ndarray:
        return self.view(vec, self.shape, self.dim)

    def nodes(self, vec: PETSc.Vec) -> np.ndarray:
        return self.view(vec, self.node_shape, self.dim)

    def padded(self, da: PETSc.DMDA, gvec: PETSc.Vec, fill: float = 0.0) -> np.ndarray:
        """Owned block plus a one-cell halo (ghost values inside the lattice, ``fill`` outside)."""
        lvec = self._lvec[id(da)]
        da.globalToLocal(gvec, lvec)
        dof, local_shape, shape, where = self.cached(("padded", id(da)), lambda: self._padded_layout(da))
        out = np.full(shape, fill, dtype=float)
        out[where] = lvec.getArray(readonly=True).reshape(local_shape)
        return out[..., 0] if dof == 1 else out

    def padded_array(self, da: PETSc.DMDA, owned: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """:meth:`padded` of an owned array (the halo from the owners), through a global Vec of
        ``da`` kept for it: making a Vec costs two reductions over the ranks (measured), and halos
        of owned arrays are asked for in most steps (the guessed pressure, the trapped components)."""
        scratch = self.__dict__.setdefault("_scratch", {})
        vec = scratch.get(id(da))
        if vec is None:
            vec = scratch[id(da)] = self.global_vec(da)
        vec.getArray()[:] = np.asarray(owned, dtype=float).ravel()
        vec.assemble()
        return self.padded(da, vec, fill)

    @staticmethod
    def _padded_layout(da: PETSc.DMDA):
        """Shapes of the ghosted local array and of the padded block, and where the first sits in
        the second (a ghost exchange is asked for ~17 times per step: built once per DM)."""
        dof = da.getDof()
        gcorner, gsize = da.getGhostCorners()
        rng = da.getRanges()
        where = tuple(slice(g - (s - 1), g - (s - 1) + w)
                      for g, w, (s, e) in zip(reversed(gcorner), reversed(gsize), reversed(rng)))
        return (dof, tuple(reversed(gsize)) + (dof,), tuple(e - s + 2 for s, e in reversed(rng)) + (dof,),
                where + (slice(None),))

    # ---------------------------------------------------------------- disorder
    def initial_apertures(self) -> tuple[np.ndarray, ...]:
        """Owned arrays of the radii [m] of the throat on the upper face along each axis; 0 where no
        throat exists (the last layer along that axis)."""
        n, cfg, dim = self.n, self.cfg.lattice, self.dim
        ranges = [[(s, min(e, n - 1)) if d == axis else (s, e)
                   for d, (s, e) in enumerate(zip(self.starts, self.ends))] for axis in range(dim)]
        drawn = draw_apertures(n, self.a, cfg.disorder, cfg.seed, ranges, dim)
        out = []
        for axis, r in enumerate(drawn):
            full = np.zeros(self.shape)
            full[tuple(slice(0, k) for k in r.shape)] = r
            out.append(full)
        return tuple(out)


class OwnershipMap:
    """Global (i, j[, k]) -> PETSc global index for a DMDA with ownership sizes per axis (x first)."""

    def __init__(self, ranges):
        self.sizes = [np.asarray(r) for r in ranges]
        self.procs = [len(r) for r in ranges]
        self.starts = [np.concatenate([[0], np.cumsum(r)]) for r in ranges]
        # Rank r = px + Px (py + Py pz) owns the block of sizes lx[px] x ly[py] (x lz[pz]).
        block = self.sizes[0]
        for r in self.sizes[1:]:
            block = np.multiply.outer(r, block)
        self.offset = np.concatenate([[0], np.cumsum(block.ravel())])

    def __call__(self, *ijk):
        rank, local, stride, pstride = 0, 0, 1, 1
        for c, st, sz, npr in zip(ijk, self.starts, self.sizes, self.procs):
            pc = np.searchsorted(st, c, side="right") - 1
            rank = rank + pstride * pc
            local = local + stride * (c - st[pc])
            stride = stride * sz[pc]
            pstride *= npr
        return self.offset[rank] + local
