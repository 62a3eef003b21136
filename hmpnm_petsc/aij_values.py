"""In-place writes of an assembled MPIAIJ matrix's values, through PETSc's C API (ctypes).

petsc4py 3.18 sets values only through ``Mat.setValuesCSR``, which inserts row by row (a
MatSetValues call per row, each searching the row for its columns): at N = 512 on 2 ranks that took
12 ms of the ~28 ms of a pressure assembly, and a late batched step assembles ~10 times.  The
matrices here have a fixed pattern (lattice.FixedPattern), so once it is assembled the position of
every entry in PETSc's own storage is fixed: the owned-column ("diagonal") block and the
off-process ("off-diagonal") block are SeqAIJ matrices whose value arrays hold, row after row, the
row's entries in increasing global column (the off-diagonal block's compressed columns keep that
order).  :class:`AIJValues` maps a pattern's CSR values onto those two arrays once and then writes
them with two numpy gathers.

The map is checked against ``Mat.getValuesCSR`` when it is made, and anything unexpected (no
libpetsc in the process, a matrix that is not MPIAIJ, entry counts that differ) leaves the caller on
``setValuesCSR``: this is a speed-up, never a second meaning of the values.
"""
from __future__ import annotations

import ctypes

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

_MIN = MPI.MIN

_LIB = None


def _libpetsc():
    """The libpetsc this process has loaded (the one petsc4py links), or None."""
    global _LIB
    if _LIB is None:
        _LIB = False
        try:
            with open("/proc/self/maps") as maps:
                paths = [line.split()[-1] for line in maps if "/libpetsc" in line and ".so" in line]
            if paths:
                lib = ctypes.CDLL(paths[0])
                for name in ("MatMPIAIJGetSeqAIJ", "MatSeqAIJGetArray", "MatSeqAIJRestoreArray"):
                    getattr(lib, name).restype = ctypes.c_int
                _LIB = lib
        except (OSError, AttributeError):
            _LIB = False
    return _LIB or None


class AIJValues:
    """Direct writes of CSR ``values`` (pattern order: rows in order, columns increasing) into the
    assembled MPIAIJ ``mat`` whose owned rows have column ``indices`` and owned column range
    ``[cstart, cend)``.  Use :meth:`make`, which returns None where direct writes are not possible."""

    def __init__(self, mat, diag, off, blocks):
        self.mat, self._diag, self._off, self._blocks = mat, diag, off, blocks

    @classmethod
    def make(cls, mat: PETSc.Mat, indptr: np.ndarray, indices: np.ndarray):
        """Collective: every rank writes directly, or none does (and the values are then zero)."""
        lib = _libpetsc()
        comm = mat.getComm().tompi4py()
        ok = lib is not None and mat.getType() == PETSc.Mat.Type.MPIAIJ and PETSc.ScalarType == np.float64
        if ok:
            # The structure first (so that the blocks hold exactly the entries written below) ...
            rows, cols, _ = mat.getValuesCSR()
            ok = np.array_equal(rows, indptr) and np.array_equal(cols, indices)
        ad, ao = ctypes.c_void_p(), ctypes.c_void_p()
        if ok:
            ok = lib.MatMPIAIJGetSeqAIJ(ctypes.c_void_p(mat.handle), ctypes.byref(ad), ctypes.byref(ao), None) == 0
        if not comm.allreduce(bool(ok), op=_MIN):
            return None
        cstart, cend = mat.getOwnershipRangeColumn()
        in_block = (indices >= cstart) & (indices < cend)
        diag, off = np.flatnonzero(in_block), np.flatnonzero(~in_block)
        self = cls(mat, diag, off, [(ad, diag), (ao, off)])
        # ... then the order: distinct values written directly must read back in pattern order.
        probe = np.arange(1, len(indices) + 1, dtype=np.float64)
        ok = self._write(probe)
        mat.assemble()
        if ok:
            rows, cols, vals = mat.getValuesCSR()
            ok = np.array_equal(rows, indptr) and np.array_equal(cols, indices) and np.array_equal(vals, probe)
        if comm.allreduce(bool(ok), op=_MIN):
            return self
        mat.setValuesCSR(indptr, indices, np.zeros(len(indices)))      # no probe values left behind
        mat.assemble()
        return None

    def _write(self, values: np.ndarray) -> bool:
        lib = _libpetsc()
        for handle, where in self._blocks:
            if not len(where):
                continue
            ptr = ctypes.POINTER(ctypes.c_double)()
            if lib.MatSeqAIJGetArray(handle, ctypes.byref(ptr)) != 0:
                return False
            try:
                np.ctypeslib.as_array(ptr, shape=(len(where),))[:] = values[where]
            finally:
                lib.MatSeqAIJRestoreArray(handle, ctypes.byref(ptr))
        return True

    def load(self, values: np.ndarray) -> None:
        """Write ``values`` and assemble (which also drops the blocks' cached inverse diagonals, used
        by SOR, and marks the matrix changed for the preconditioner)."""
        if not self._write(values):
            raise PETSc.Error(1)
        self.mat.assemble()
