"""A distributed sparse matrix with a fixed pattern, filled by vectorized slot writes (the
pressure matrix of docs/model.md section 3 and the mechanics Jacobian of section 6)."""
from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from .aij_values import AIJValues

# MAT_SPD_ETERNAL (PETSc >= 3.18), which petsc4py 3.18 does not name: its value in petscmat.h.
_SPD_ETERNAL = getattr(PETSc.Mat.Option, "SPD_ETERNAL", 26)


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
