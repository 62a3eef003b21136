"""The distributed lattice: PETSc DMDAs, ownership, index maps and the disorder draw.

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

from .aij_values import AIJValues
from .config import Config

EAST, NORTH, TOP = 0, 1, 2      #: dof of the x-, y- and z-throat (and of u_x, u_y, u_z)
AXES = "xyz"

# MAT_SPD_ETERNAL (PETSc >= 3.18), which petsc4py 3.18 does not name: its value in petscmat.h.
_SPD_ETERNAL = getattr(PETSc.Mat.Option, "SPD_ETERNAL", 26)


def philox_uniform(seed: int, start: int, count: int) -> np.ndarray:
    """Uniform [0,1) numbers ``start .. start+count-1`` of the Philox stream keyed by ``seed``.

    Equal to ``numpy.random.Generator(numpy.random.Philox(key=seed)).random(start + count)[start:]``
    without generating the prefix: Philox-4x64 yields four 64-bit words per counter value and
    ``Generator.random`` consumes one word per double, so we advance the counter by ``start // 4``
    and drop ``start % 4`` values.
    """
    bitgen = np.random.Philox(key=seed)
    bitgen.advance(start // 4)
    skip = start % 4
    return np.random.Generator(bitgen).random(skip + count)[skip:]


def throat_grid(n: int, dim: int, axis: int) -> tuple[int, ...]:
    """Sizes (along x, y[, z]) of the grid of throats along ``axis``: N - 1 along it, N across."""
    return tuple(n - 1 if d == axis else n for d in range(dim))


def throat_offset(n: int, dim: int, axis: int) -> int:
    """Global number of the first throat along ``axis`` (docs/model.md sections 1 and 13): the
    throats along x come first, then y[, then z], each grid numbered x fastest."""
    return axis * (n - 1) * n ** (dim - 1)


def draw_apertures(n: int, a: float, disorder: float, seed: int, ranges, dim: int = 2):
    """Initial throat radii r [m] of the owned throats along each axis.

    Throat m (global numbering of :func:`throat_offset`) gets ``r_m = a/2 (1 + lambda (2 u_m - 1))``
    with ``u_m`` the m-th number of :func:`philox_uniform`, so the aperture of a throat depends on
    (seed, m) alone, whatever the rank layout.  ``ranges[axis]`` gives, per lattice axis, the owned
    global index ranges ``(start, end)`` of that axis's throat grid; the result for each axis is an
    array in numpy order ([k, j, i]).  The loop runs over owned grid *rows* (x-runs) once at
    start-up, never per step.
    """
    out = []
    for axis in range(dim):
        grid = throat_grid(n, dim, axis)
        rng = ranges[axis]
        (x0, x1) = rng[0]
        block = np.empty(tuple(e - s for s, e in reversed(rng)))
        if block.size:
            # Rows of the block (numpy order: k outer, j inner) and the global number of their first throat.
            lead = np.meshgrid(*[np.arange(s, e) for s, e in reversed(rng[1:])], indexing="ij")
            first = throat_offset(n, dim, axis) + x0
            stride = grid[0]
            for c, size in zip(reversed(lead), grid[1:]):
                first = first + stride * c.ravel()
                stride *= size
            rows = block.reshape(-1, x1 - x0)
            for r, m in enumerate(first):
                rows[r] = philox_uniform(seed, int(m), x1 - x0)
            block = 0.5 * a * (1.0 + disorder * (2.0 * block - 1.0))
        out.append(block)
    return out


def global_apertures(n: int, a: float, disorder: float, seed: int, dim: int = 2):
    """The whole lattice's initial radii [m], one array per axis in numpy order (2D: x-throats
    (N, N-1), y-throats (N-1, N)), as :func:`draw_apertures` gives them to any rank layout (for
    references and analysis on one process)."""
    ranges = [[(0, s) for s in throat_grid(n, dim, axis)] for axis in range(dim)]
    return draw_apertures(n, a, disorder, seed, ranges, dim)


class Lattice:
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
        self._pore_map = _OwnershipMap(ranges)
        self._node_map = _OwnershipMap(node_ranges)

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
        self.inlet = self.inside & _inlet_mask(n, self.coords)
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
        for da in (self.da_node, self.da_throat, self.da_pore):
            da.destroy()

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

    def _petsc_index(self, *ijk):
        """PETSc global index of pores (i, j[, k]) (arrays of global indices inside the lattice)."""
        return self._pore_map(*ijk)

    def np_axis(self, d: int) -> int:
        """The numpy axis of lattice axis d (x is the last)."""
        return self.dim - 1 - d

    def _along(self, d: int, along: slice, across: slice) -> tuple:
        return tuple(along if ax == self.dim - 1 - d else across for ax in range(self.dim))

    # The slices below are built once per axis (they are asked for many times per step).
    def _cached(self, key, make):
        cache = self.__dict__.setdefault("_slices", {})
        if key not in cache:
            cache[key] = make()
        return cache[key]

    def lower(self, d: int) -> tuple:
        """Padded cells -> the lower cell of every throat along d (all rows across)."""
        return self._cached(("lower", d), lambda: self._along(d, slice(0, -1), slice(None)))

    def upper(self, d: int) -> tuple:
        """Padded cells -> the upper cell of every throat along d."""
        return self._cached(("upper", d), lambda: self._along(d, slice(1, None), slice(None)))

    def face_lo(self, d: int) -> tuple:
        """Throats along d -> the throat on the lower face of every owned pore."""
        return self._cached(("face_lo", d), lambda: self._along(d, slice(0, self.sizes[d]), slice(1, -1)))

    def face_hi(self, d: int) -> tuple:
        """Throats along d -> the throat on the upper face of every owned pore (the one it owns)."""
        return self._cached(("face_hi", d), lambda: self._along(d, slice(1, self.sizes[d] + 1), slice(1, -1)))

    def nb_lo(self, d: int, nodes: bool = False) -> tuple:
        """Padded cells (or nodes) -> the lower neighbour along d of every owned pore (or node)."""
        size = (self.node_sizes if nodes else self.sizes)[d]
        return self._cached(("nb_lo", d, nodes), lambda: self._along(d, slice(0, size), slice(1, -1)))

    def nb_hi(self, d: int, nodes: bool = False) -> tuple:
        """Padded cells (or nodes) -> the upper neighbour along d of every owned pore (or node)."""
        return self._cached(("nb_hi", d), lambda: self._along(d, slice(2, None), slice(1, -1)))

    @property
    def stencil(self) -> tuple[tuple[int, int], ...]:
        return self._cached("stencil", self._stencil)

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
    def pore_vec(self, owned: np.ndarray | None = None) -> PETSc.Vec:
        vec = self.da_pore.createGlobalVec()
        if owned is not None:
            vec.getArray()[:] = np.asarray(owned, dtype=float).ravel()
            vec.assemble()
        return vec

    def throat_vec(self, *per_axis: np.ndarray) -> PETSc.Vec:
        """A throat Vec from one owned array per axis (x first)."""
        vec = self.da_throat.createGlobalVec()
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
        dof, local_shape, shape, where = self._cached(("padded", id(da)), lambda: self._padded_layout(da))
        out = np.full(shape, fill, dtype=float)
        out[where] = lvec.getArray(readonly=True).reshape(local_shape)
        return out[..., 0] if dof == 1 else out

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

    # ---------------------------------------------------------------- reductions
    # On one rank each is the local value itself (the same number an allreduce would return):
    # ~20 of them per step, a few microseconds each through mpi4py.
    def sum(self, value) -> float:
        return float(value) if self.serial else self.mpi.allreduce(float(value))

    def isum(self, value) -> int:
        return int(value) if self.serial else self.mpi.allreduce(int(value))

    def max(self, value) -> float:
        return float(value) if self.serial else self.mpi.allreduce(float(value), op=_MPI().MAX)

    def min(self, value) -> float:
        return float(value) if self.serial else self.mpi.allreduce(float(value), op=_MPI().MIN)

    def any(self, flag) -> bool:
        return bool(flag) if self.serial else bool(self.mpi.allreduce(bool(flag), op=_MPI().LOR))

    def all_of(self, flags: np.ndarray) -> np.ndarray:
        """Element-wise logical AND of a boolean array of the same length on every rank."""
        local = np.ascontiguousarray(flags, dtype=np.int32)
        if self.serial:
            return local.astype(bool)
        out = np.empty(len(flags), dtype=np.int32)
        self.mpi.Allreduce(local, out, op=_MPI().MIN)
        return out.astype(bool)

    def minloc(self, value: float, index: int) -> tuple[float, int]:
        """Global minimum of ``(value, index)`` pairs, ties broken by the lower index."""
        if self.serial:
            return float(value), int(index)
        pairs = self.mpi.allgather((float(value), int(index)))
        return min(pairs)


class FixedPattern:
    """A symmetric positive-definite MPIAIJ matrix with a fixed non-zero pattern, filled slot by slot.

    ``cols`` has one row per owned matrix row and one column per *slot* (e.g. the S, W, C, E, N
    neighbours of a pore), holding the global column index or -1 where the row has no such entry;
    the columns need not be sorted, but no column may appear twice in a row.  ``long_row`` =
    ``(row, columns)`` optionally gives one row whose entries are a list instead of slots (the
    pressure super-node, which couples to every pore around the inlet); its slots are ignored.
    ``nglob`` is the global number of rows.  The CSR pattern is preallocated exactly and never grows
    (NEW_NONZERO_ALLOCATION_ERR).  mpiaij even on one rank: hypre on seqaij corrupts the heap on
    re-setup (seen with Debian's PETSc 3.18).

    ``fill(slot_values, long_values)`` writes the values straight into the CSR value array: the
    position of every slot entry is computed once here, so an assembly costs one scatter per slot
    and no (rows x slots) temporary.  The set-up itself needs no sort either (the CSR order of a
    row's entries is the rank of their columns), which keeps its peak memory near that of ``cols``.
    ``load`` hands the values to PETSc by writing its MPIAIJ value arrays directly
    (aij_values.py) where that was verified at set-up, through ``setValuesCSR`` otherwise.
    """

    def __init__(self, comm, cols: np.ndarray, nglob: int, long_row=None):
        nloc, width = cols.shape
        valid = cols >= 0
        if long_row is not None:
            valid[long_row[0]] = False
        counts = valid.sum(axis=1)
        if long_row is not None:
            counts[long_row[0]] = len(long_row[1])
        self.indptr = np.zeros(nloc + 1, dtype=PETSc.IntType)
        np.cumsum(counts, out=self.indptr[1:])
        nnz = int(self.indptr[-1])
        start = self.indptr[:-1].astype(np.int64)
        key = np.where(valid, cols, np.iinfo(cols.dtype).max)
        self.indices = np.empty(nnz, dtype=PETSc.IntType)
        # Per slot, the position of each row's entry in the value array.  A slot that most rows
        # have keeps one position per row, those without it pointing at a spare element past the
        # end (so a fill scatters whole slot arrays, no gather first); a slot of only a few rows
        # keeps the positions of those rows only.
        self.nloc = nloc
        self.slots = []
        for k in range(width):
            rank = np.zeros(nloc, dtype=np.int8)          # entries of the row before this one
            for j in range(width):
                if j != k:
                    rank += key[:, j] < key[:, k]
            has = valid[:, k]
            pos = start + rank
            self.indices[pos[has]] = cols[has, k]
            if has.sum() > nloc // 2:
                self.slots.append((np.where(has, pos, nnz), None))
            else:
                self.slots.append((pos[has], np.flatnonzero(has)))
        self._long = np.empty(0, dtype=np.int64)
        if long_row is not None:
            row, lcols = long_row[0], np.asarray(long_row[1], dtype=np.int64)
            assert len(np.unique(lcols)) == len(lcols), "a column twice in the long row"
            self._long = int(self.indptr[row]) + np.argsort(np.argsort(lcols))
            self.indices[self._long] = lcols
        self._values = np.zeros(nnz + 1)
        self.values = self._values[:nnz]
        mat = PETSc.Mat().create(comm=comm)
        mat.setSizes(((nloc, nglob), (nloc, nglob)))
        mat.setType(PETSc.Mat.Type.MPIAIJ)
        mat.setPreallocationCSR((self.indptr, self.indices))
        mat.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        # PETSc forgets SYMMETRIC and SPD at the next assembly of new values unless they are also
        # declared eternal (measured: both unknown after the second fill).  The preconditioners and
        # factorizations a user may select by option ask MatIsSymmetricKnown / MatIsSPDKnown at
        # their set-up, which comes after many fills; every fill here keeps both properties.
        mat.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        mat.setOption(PETSc.Mat.Option.SYMMETRY_ETERNAL, True)
        mat.setOption(PETSc.Mat.Option.SPD, True)
        mat.setOption(_SPD_ETERNAL, True)
        mat.setOption(PETSc.Mat.Option.NO_OFF_PROC_ENTRIES, True)     # every rank sets its own rows only
        self.mat = mat
        # Direct writes into PETSc's value arrays where possible (aij_values.py), then zeros again.
        self._direct = AIJValues.make(mat, self.indptr, self.indices)
        if self._direct is not None:
            self._direct.load(self.values)

    def fill(self, slot_values, mat: PETSc.Mat | None = None, long_values=()) -> None:
        """Set and assemble the values.  ``slot_values[k]`` holds one value per owned row (any shape
        of that size; rows without the slot are ignored) or, for a slot of only a few rows, one value
        per such row in row order.  ``long_values``: the long row's values, in its column order."""
        vals = self._values
        for (dst, rows), v in zip(self.slots, slot_values):
            v = np.ravel(v)
            vals[dst] = v[rows] if rows is not None and v.size == self.nloc else v
        if len(self._long):
            vals[self._long] = long_values
        self.load(self.values, mat)

    def set_rows(self, rows: np.ndarray, slot_values) -> None:
        """Write the values of some rows into :attr:`values` (not yet into PETSc: :meth:`load`).
        ``rows``: sorted owned row indices; ``slot_values[k]``: one value per such row for slot k
        (rows without the slot, and the long row, are ignored)."""
        vals = self._values
        for (dst, have), v in zip(self.slots, slot_values):
            if have is None:
                vals[dst[rows]] = v
            else:
                i = np.minimum(np.searchsorted(have, rows), max(len(have) - 1, 0))
                hit = (have[i] == rows) if len(have) else np.zeros(len(rows), dtype=bool)
                vals[dst[i[hit]]] = np.asarray(v)[hit]

    def set_long(self, long_values) -> None:
        """Write the long row's values into :attr:`values` (in its column order)."""
        if len(self._long):
            self._values[self._long] = long_values

    def load(self, values: np.ndarray, mat: PETSc.Mat | None = None) -> None:
        """Set and assemble the CSR ``values`` (this rank's, in the pattern's order), e.g. a copy of
        :attr:`values` taken earlier."""
        if (mat is None or mat == self.mat) and self._direct is not None:
            self._direct.load(values)
            return
        mat = self.mat if mat is None else mat
        mat.setValuesCSR(self.indptr, self.indices, values)
        mat.assemble()

    def slot_form(self, values: np.ndarray):
        """The inverse of :meth:`fill`: (slot_values, long_values) of CSR ``values``, one array of
        one value per owned row for every slot (0 where a row lacks the slot), in a form that does
        not depend on the rank layout once mapped to global rows (checkpoints store it)."""
        ext = np.append(values, 0.0)
        out = []
        for dst, rows in self.slots:
            if rows is None:
                v = ext[dst]
            else:
                v = np.zeros(self.nloc)
                v[rows] = ext[dst]
            out.append(v)
        return out, values[self._long].copy()


class _OwnershipMap:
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


def inlet_indices(n: int):
    """The indices along each axis of the inlet block (docs/model.md sections 1 and 13): the two
    central ones for even N; for odd N the centre and the next one up."""
    if n % 2 == 0:
        c = [n // 2 - 1, n // 2]
    else:
        c = [n // 2, n // 2 + 1]
    return np.array(c), np.array(c)


def _inlet_mask(n, coords):
    c = inlet_indices(n)[0]
    return np.logical_and.reduce([np.isin(x, c) for x in coords])


def _MPI():
    from mpi4py import MPI
    return MPI
