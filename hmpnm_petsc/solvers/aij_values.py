"""In-place writes of an assembled MPIAIJ matrix's values, through PETSc's C API (ctypes).

petsc4py 3.18 sets values only through ``Mat.setValuesCSR``, which inserts row by row (a
MatSetValues call per row, each searching the row for its columns): at N = 512 on 2 ranks that took
12 ms of the ~28 ms of a pressure assembly, and a late batched step assembles ~10 times.  The
matrices here have a fixed pattern (lattice.FixedPattern), so once it is assembled the position of
every entry in PETSc's own storage is fixed: the owned-column ("diagonal") block and the
off-process ("off-diagonal") block are SeqAIJ matrices whose value arrays hold, row after row, the
row's entries in increasing global column (the off-diagonal block's compressed columns keep that
order).  :class:`AIJValues` maps a pattern's CSR values onto those two arrays once and then writes
them with a masked copy and a gather.

When the map is made, each block's entry count is checked (MatGetInfo) before anything is written,
and values written directly are read back through ``Mat.getValuesCSR``; anything unexpected (no
libpetsc in the process, a matrix that is not MPIAIJ, counts or values that differ, on any rank)
leaves every rank on ``setValuesCSR``: this is a speed-up, never a second meaning of the values.
"""
from __future__ import annotations

import ctypes

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from .libpetsc import libpetsc as _libpetsc

_MIN = MPI.MIN
_CHUNK = 1 << 16                  # entries per np.compress call
_MIN_RUN = 256                    # mean run length from which runs are copied as slices

class AIJValues:
    """Direct writes of CSR ``values`` (pattern order: rows in order, columns increasing) into the
    assembled MPIAIJ ``mat`` whose owned rows have column ``indices`` and owned column range
    ``[cstart, cend)``.  Use :meth:`make`, which returns None where direct writes are not possible."""

    def __init__(self, mat, in_block, off):
        # The owned-column block is written straight into PETSc's array, in one of two ways; the
        # off-process block, entries of the subdomain's boundary rows only, through their (few)
        # positions.
        self.mat, self._off = mat, off
        self._n_in = int(in_block.sum())
        # 1. Its entries come in runs between the few off-process ones (the boundary rows'): where
        #    the runs are long, plain slice copies (memcpy, no mask to read) are ~10x faster than
        #    the masked copy, and no mask is kept.  (a, o, k): pattern entries a:a+k fill o:o+k.
        zero = np.zeros(1, dtype=np.int8)                   # int8 throughout: 1 byte per entry
        edges = np.diff(np.concatenate([zero, in_block.view(np.int8), zero]))
        run_a = np.flatnonzero(edges == 1)
        run_k = np.flatnonzero(edges == -1) - run_a
        del edges
        self._runs, self._in_block, self._chunks = None, None, ()
        if len(run_a) * _MIN_RUN <= self._n_in:
            self._runs = list(zip(run_a.tolist(), (np.cumsum(run_k) - run_k).tolist(), run_k.tolist()))
            return
        # 2. Otherwise through a mask of the pattern's entries (1 byte per entry, not an 8-byte
        #    index: the 2 KB/pore budget at N = 1024).  np.compress builds an 8-byte index of the
        #    mask's entries internally: in chunks, that temporary stays at 512 KB instead of 8 bytes
        #    per entry (+90 B/pore of peak memory at N = 1024, measured).  (a, b, o, p): entries a:b
        #    of the pattern fill o:p of the block.
        self._in_block = in_block
        starts = np.arange(0, len(in_block), _CHUNK)
        counts = np.add.reduceat(in_block, starts) if len(in_block) else np.zeros(0, dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)])
        self._chunks = [(int(a), int(min(a + _CHUNK, len(in_block))), int(o), int(p))
                        for a, o, p in zip(starts, offsets[:-1], offsets[1:])]

    @staticmethod
    def _seqaij_blocks(mat):
        """The SeqAIJ handles of the owned- and off-process-column blocks, or None."""
        ad, ao = ctypes.c_void_p(), ctypes.c_void_p()
        if _libpetsc().MatMPIAIJGetSeqAIJ(ctypes.c_void_p(mat.handle), ctypes.byref(ad), ctypes.byref(ao),
                                          None) != 0:
            return None
        return ad, ao

    @staticmethod
    def _entries(handle) -> int:
        """Entries stored in a SeqAIJ block (MatGetInfo, MAT_LOCAL), or -1."""
        info = (ctypes.c_double * 10)()           # struct MatInfo: ten PetscLogDouble, nz_used third
        if _libpetsc().MatGetInfo(handle, ctypes.c_int(1), info) != 0:
            return -1
        return int(info[2])

    @classmethod
    def make(cls, mat: PETSc.Mat, indptr: np.ndarray, indices: np.ndarray):
        """Collective: every rank writes directly, or none does (and the values are then zero)."""
        comm = mat.getComm().tompi4py()
        ok = (_libpetsc() is not None and mat.getType() == PETSc.Mat.Type.MPIAIJ
              and PETSc.ScalarType == np.float64)
        blocks = cls._seqaij_blocks(mat) if ok else None
        if blocks is not None:
            cstart, cend = mat.getOwnershipRangeColumn()
            in_block = (indices >= cstart) & (indices < cend)
            aij = cls(mat, in_block, np.flatnonzero(~in_block).astype(PETSc.IntType))
            # Each block holds exactly the entries written to it (never past its value array) ...
            ok = (cls._entries(blocks[0]) == aij._n_in and cls._entries(blocks[1]) == len(aij._off))
        if not comm.allreduce(bool(ok and blocks is not None), op=_MIN):
            return None
        # ... and distinct values written directly read back through PETSc in pattern order.
        probe = np.arange(1, len(indices) + 1, dtype=np.float64)
        ok = aij._write(probe)
        mat.assemble()
        if ok:
            rows, cols, vals = mat.getValuesCSR()
            ok = np.array_equal(rows, indptr) and np.array_equal(cols, indices) and np.array_equal(vals, probe)
            del rows, cols, vals
        if comm.allreduce(bool(ok), op=_MIN):
            return aij
        mat.setValuesCSR(indptr, indices, np.zeros(len(indices)))      # no probe values left behind
        mat.assemble()
        return None

    def _write(self, values: np.ndarray) -> bool:
        lib = _libpetsc()
        # The block handles are asked for at every write (a few microseconds), not kept: PETSc
        # would replace the off-process block if the matrix were ever disassembled.
        blocks = self._seqaij_blocks(self.mat)
        if blocks is None:
            return False
        ad, ao = blocks
        for handle, count, copy in ((ad, self._n_in, self._copy_in_block), (ao, len(self._off), self._copy_off)):
            if not count:
                continue
            ptr = ctypes.POINTER(ctypes.c_double)()
            if lib.MatSeqAIJGetArray(handle, ctypes.byref(ptr)) != 0:
                return False
            try:
                copy(values, np.ctypeslib.as_array(ptr, shape=(count,)))
            finally:
                lib.MatSeqAIJRestoreArray(handle, ctypes.byref(ptr))
        return True

    def _copy_in_block(self, values: np.ndarray, out: np.ndarray) -> None:
        if self._runs is not None:
            for a, o, k in self._runs:
                out[o:o + k] = values[a:a + k]
            return
        for a, b, o, p in self._chunks:
            np.compress(self._in_block[a:b], values[a:b], out=out[o:p])

    def _copy_off(self, values: np.ndarray, out: np.ndarray) -> None:
        np.take(values, self._off, out=out)

    def load(self, values: np.ndarray) -> None:
        """Write ``values`` and assemble (the assembly advances the matrix's state, so a
        preconditioner set up from it sees the change)."""
        if not self._write(values):
            raise PETSc.Error(1)
        self.mat.assemble()
