"""The distributed lattice: PETSc DMDAs, ownership, index maps and the disorder draw.

Geometry (docs/model.md section 1): N x N pores ``P(i,j)`` centred at ``((i+1/2) 2a, (j+1/2) 2a)``,
(N+1) x (N+1) grain centres (nodes) ``G(i,j)`` at ``(2a i, 2a j)``.  Every pore owns the data of its
*east* throat ``P(i,j)-P(i+1,j)`` (the x-throat) and its *north* throat ``P(i,j)-P(i,j+1)`` (the
y-throat); these ride as the two dof of a companion DMDA with the same decomposition.  The node DMDA
has ownership ranges matched to the pores: a rank owning pore columns ``[xs, xe)`` owns node columns
``[xs, xe)``, plus column N on the last rank.

Owned blocks are handled as numpy arrays indexed ``[j, i]`` (y first, x fastest), which is the DMDA
memory layout.  Many per-step computations need one layer of neighbours; :meth:`Lattice.padded`
returns the owned block with a one-cell halo on every side, filled from the ghost region where the
neighbour is inside the lattice and with ``fill`` outside it.  Halo cells outside the lattice therefore
never need special cases: their throats have zero aperture and zero conductance.
"""
from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from .config import Config

EAST, NORTH = 0, 1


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


def draw_apertures(n: int, a: float, disorder: float, seed: int, rows_x, rows_y, cols_x, cols_y):
    """Initial throat radii r [m] for the owned part of the x- and y-throat grids.

    Throat k (global numbering of docs/model.md section 1) gets ``r_k = a/2 (1 + lambda (2 u_k - 1))``
    with ``u_k`` the k-th number of :func:`philox_uniform`.  x-throats occupy k in [0, N(N-1)),
    y-throats k in [N(N-1), 2N(N-1)).  The owned x-throat block is rows ``rows_x`` by columns
    ``cols_x`` of the (N, N-1) grid; the y block likewise of the (N-1, N) grid.  The loop runs over
    owned *rows* once at start-up, never per step.
    """
    def block(rows, cols, offset, width):
        out = np.empty((len(rows), len(cols)))
        if len(cols) == 0:
            return out
        for r, j in enumerate(rows):
            out[r] = philox_uniform(seed, offset + cols[0] + width * j, len(cols))
        return 0.5 * a * (1.0 + disorder * (2.0 * out - 1.0))

    rx = block(rows_x, cols_x, 0, n - 1)
    ry = block(rows_y, cols_y, n * (n - 1), n)
    return rx, ry


class Lattice:
    """Pores, throats and nodes of an N x N lattice distributed over ``comm``.

    Attributes (owned block of pores): ``xs, xe, ys, ye`` (global index ranges), ``nx, ny``;
    ``da_pore`` (dof 1), ``da_throat`` (dof 2: east, north), ``da_node`` (dof 2: u_x, u_y).
    Static masks and indices are kept as padded arrays (halo 1, see module doc).
    """

    def __init__(self, cfg: Config, comm=None):
        comm = comm or PETSc.COMM_WORLD
        self.cfg = cfg
        self.comm = comm
        self.mpi = comm.tompi4py()
        n = self.n = cfg.lattice.n
        self.a = cfg.a
        self.t = cfg.t
        self.l = 2.0 * cfg.a
        self.pore_volume = cfg.pore_volume

        self.da_pore = PETSc.DMDA().create(dim=2, sizes=(n, n), dof=1, stencil_width=1,
                                           stencil_type=PETSc.DMDA.StencilType.BOX, comm=comm)
        self.da_throat = self.da_pore.duplicate(dof=2)
        lx, ly = (np.asarray(r, dtype=int) for r in self.da_pore.getOwnershipRanges())
        self.proc_x, self.proc_y = len(lx), len(ly)
        nlx, nly = lx.copy(), ly.copy()
        nlx[-1] += 1
        nly[-1] += 1
        self.da_node = PETSc.DMDA().create(dim=2, sizes=(n + 1, n + 1), dof=2, stencil_width=1,
                                           stencil_type=PETSc.DMDA.StencilType.BOX,
                                           ownership_ranges=(tuple(nlx), tuple(nly)), comm=comm)
        (self.xs, self.xe), (self.ys, self.ye) = self.da_pore.getRanges()
        self.nx, self.ny = self.xe - self.xs, self.ye - self.ys
        (self.nxs, self.nxe), (self.nys, self.nye) = self.da_node.getRanges()
        assert self.nxs == self.xs and self.nys == self.ys, "node and pore ownership must match"

        # PETSc global index of every pore and node, from the ownership tables (ranks x fastest).
        self._pore_map = _OwnershipMap(lx, ly)
        self._node_map = _OwnershipMap(nlx, nly)

        # Padded global coordinates of the owned block plus halo.
        self.pi = np.arange(self.xs - 1, self.xe + 1)          # global i of padded columns
        self.pj = np.arange(self.ys - 1, self.ye + 1)          # global j of padded rows
        I, J = np.meshgrid(self.pi, self.pj)
        self.inside = (I >= 0) & (I < n) & (J >= 0) & (J < n)
        self.I, self.J = I, J
        self.petsc_index = np.where(self.inside, self._petsc_index(np.clip(I, 0, n - 1),
                                                                   np.clip(J, 0, n - 1)), -1)
        self.natural_index = np.where(self.inside, I + n * J, -1)
        self.outlet = self.inside & ((I == 0) | (J == 0) | (I == n - 1) | (J == n - 1))
        self.inlet = self.inside & _inlet_mask(n, I, J)
        # Global throat ids of the east (x) and north (y) throat of every padded cell; -1 = none.
        self.throat_id_e = np.where(self.inside & (I < n - 1), I + (n - 1) * J, -1)
        self.throat_id_n = np.where(self.inside & (J < n - 1), n * (n - 1) + I + n * J, -1)
        # Nodes: padded block of the owned nodes, with their PETSc index (per node, times 2 + dof).
        self.nnx, self.nny = self.nxe - self.nxs, self.nye - self.nys
        NI, NJ = np.meshgrid(np.arange(self.nxs - 1, self.nxe + 1), np.arange(self.nys - 1, self.nye + 1))
        self.node_inside = (NI >= 0) & (NI <= n) & (NJ >= 0) & (NJ <= n)
        self.NI, self.NJ = NI, NJ
        self.node_petsc_index = np.where(self.node_inside,
                                         self._node_map(np.clip(NI, 0, n), np.clip(NJ, 0, n)), -1)
        self.node_fixed = self.node_inside & ((NI == 0) | (NJ == 0) | (NI == n) | (NJ == n))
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
    def _petsc_index(self, i, j):
        """PETSc global index of pores (i, j) (arrays of global indices inside the lattice)."""
        return self._pore_map(i, j)

    def owned(self, padded: np.ndarray) -> np.ndarray:
        """The owned block (a view) of a padded array."""
        return padded[1:-1, 1:-1]

    def center(self) -> tuple[float, float]:
        """Lattice centre [m] (the inlet is the block of pores around it)."""
        return self.n * self.a, self.n * self.a

    # ---------------------------------------------------------------- vectors
    def pore_vec(self, owned: np.ndarray | None = None) -> PETSc.Vec:
        vec = self.da_pore.createGlobalVec()
        if owned is not None:
            vec.getArray()[:] = np.asarray(owned, dtype=float).ravel()
            vec.assemble()
        return vec

    def throat_vec(self, east: np.ndarray, north: np.ndarray) -> PETSc.Vec:
        vec = self.da_throat.createGlobalVec()
        arr = vec.getArray().reshape(self.ny, self.nx, 2)
        arr[..., EAST] = east
        arr[..., NORTH] = north
        vec.assemble()
        return vec

    @staticmethod
    def view(vec: PETSc.Vec, ny: int, nx: int, dof: int = 1) -> np.ndarray:
        """Writable numpy view of the owned block of a global DMDA vector, indexed [j, i(, dof)]."""
        arr = vec.getArray()
        return arr.reshape(ny, nx) if dof == 1 else arr.reshape(ny, nx, dof)

    def pores(self, vec: PETSc.Vec) -> np.ndarray:
        return self.view(vec, self.ny, self.nx)

    def throats(self, vec: PETSc.Vec) -> np.ndarray:
        return self.view(vec, self.ny, self.nx, 2)

    def padded(self, da: PETSc.DMDA, gvec: PETSc.Vec, fill: float = 0.0) -> np.ndarray:
        """Owned block plus a one-cell halo (ghost values inside the lattice, ``fill`` outside)."""
        lvec = self._lvec[id(da)]
        da.globalToLocal(gvec, lvec)
        dof = da.getDof()
        (gxs, gys), (gnx, gny) = da.getGhostCorners()
        (xs, xe), (ys, ye) = da.getRanges()
        local = lvec.getArray(readonly=True).reshape(gny, gnx, dof)
        out = np.full((ye - ys + 2, xe - xs + 2, dof), fill, dtype=float)
        oy, ox = gys - (ys - 1), gxs - (xs - 1)
        out[oy:oy + gny, ox:ox + gnx] = local
        return out[..., 0] if dof == 1 else out

    # ---------------------------------------------------------------- disorder
    def initial_apertures(self) -> tuple[np.ndarray, np.ndarray]:
        """Owned (ny, nx) arrays of the east and north throat radii [m]; 0 where no throat exists."""
        n, cfg = self.n, self.cfg.lattice
        rows = np.arange(self.ys, self.ye)
        cols_x = np.arange(self.xs, min(self.xe, n - 1))
        rows_y = np.arange(self.ys, min(self.ye, n - 1))
        cols = np.arange(self.xs, self.xe)
        rx, ry = draw_apertures(n, self.a, cfg.disorder, cfg.seed, rows, rows_y, cols_x, cols)
        east = np.zeros((self.ny, self.nx))
        north = np.zeros((self.ny, self.nx))
        east[:, :len(cols_x)] = rx
        north[:len(rows_y), :] = ry
        return east, north

    # ---------------------------------------------------------------- reductions
    def sum(self, value) -> float:
        return self.mpi.allreduce(float(value))

    def isum(self, value) -> int:
        return self.mpi.allreduce(int(value))

    def max(self, value) -> float:
        return self.mpi.allreduce(float(value), op=_MPI().MAX)

    def min(self, value) -> float:
        return self.mpi.allreduce(float(value), op=_MPI().MIN)

    def any(self, flag) -> bool:
        return bool(self.mpi.allreduce(bool(flag), op=_MPI().LOR))

    def all_of(self, flags: np.ndarray) -> np.ndarray:
        """Element-wise logical AND of a boolean array of the same length on every rank."""
        out = np.empty(len(flags), dtype=np.int32)
        self.mpi.Allreduce(np.ascontiguousarray(flags, dtype=np.int32), out, op=_MPI().MIN)
        return out.astype(bool)

    def minloc(self, value: float, index: int) -> tuple[float, int]:
        """Global minimum of ``(value, index)`` pairs, ties broken by the lower index."""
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
        mat.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        mat.setOption(PETSc.Mat.Option.SPD, True)
        self.mat = mat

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

    def load(self, values: np.ndarray, mat: PETSc.Mat | None = None) -> None:
        """Set and assemble the CSR ``values`` (this rank's, in the pattern's order), e.g. a copy of
        :attr:`values` taken earlier."""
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
    """Global (i, j) -> PETSc global index for a DMDA with ownership sizes lx, ly."""

    def __init__(self, lx, ly):
        self.lx, self.px = np.asarray(lx), len(lx)
        self.x_starts = np.concatenate([[0], np.cumsum(lx)])
        self.y_starts = np.concatenate([[0], np.cumsum(ly)])
        self.offset = np.concatenate([[0], np.cumsum(np.outer(ly, lx).ravel())])

    def __call__(self, i, j):
        px = np.searchsorted(self.x_starts, i, side="right") - 1
        py = np.searchsorted(self.y_starts, j, side="right") - 1
        rank = px + self.px * py
        return self.offset[rank] + (i - self.x_starts[px]) + self.lx[px] * (j - self.y_starts[py])


def inlet_indices(n: int):
    """The i (and j) values of the inlet block (docs/model.md section 1)."""
    if n % 2 == 0:
        c = [n // 2 - 1, n // 2]
    else:
        c = [n // 2, n // 2 + 1]
    return np.array(c), np.array(c)


def _inlet_mask(n, I, J):
    ci, cj = inlet_indices(n)
    return np.isin(I, ci) & np.isin(J, cj)


def _MPI():
    from mpi4py import MPI
    return MPI
