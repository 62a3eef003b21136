"""Reductions over the ranks of a lattice's communicator, deterministic on every rank count.

On one rank each is the local value itself (the same number an allreduce would return).  Each
reduction is a synchronisation of all ranks, whose latency grows with the rank count, so values
that are ready together are reduced together: :meth:`Reductions.combined` takes sums and maxima
(and minima and flags through them) in a single Allreduce.
"""
from __future__ import annotations

import math

import numpy as np
from mpi4py import MPI


def _sums_then_maxima(inbuf, inoutbuf, datatype) -> None:
    """The MPI operation of :meth:`Reductions.combined`: one element is the whole packed vector
    ``[n_sums, sums..., maxima...]`` (a contiguous datatype, so that MPI never splits it), whose
    first ``n_sums`` values add and the rest take the larger."""
    a = np.frombuffer(inbuf, dtype=np.float64)
    b = np.frombuffer(inoutbuf, dtype=np.float64)
    n = 1 + int(b[0])
    b[1:n] += a[1:n]
    np.maximum(b[n:], a[n:], out=b[n:])


_SUMS_THEN_MAXIMA = None            # the MPI.Op, created on first use (after MPI_Init)
_PACKED_TYPES: dict = {}            # packed length -> committed contiguous datatype


class Reductions:
    """Global sums, extrema and logical reductions over ``self.mpi`` (an mpi4py communicator);
    ``self.serial`` is True on one rank."""

    def sum(self, value) -> float:
        return float(value) if self.serial else self.mpi.allreduce(float(value))

    def isum(self, value) -> int:
        return int(value) if self.serial else self.mpi.allreduce(int(value))

    def max(self, value) -> float:
        return float(value) if self.serial else self.mpi.allreduce(float(value), op=MPI.MAX)

    def min(self, value) -> float:
        return float(value) if self.serial else self.mpi.allreduce(float(value), op=MPI.MIN)

    def any(self, flag) -> bool:
        return bool(flag) if self.serial else bool(self.mpi.allreduce(bool(flag), op=MPI.LOR))

    def combined(self, sums=(), maxima=()) -> tuple[np.ndarray, np.ndarray]:
        """Global sums of ``sums`` and maxima of ``maxima`` (float64 sequences of the same length on
        every rank) in one Allreduce; returns them as two arrays.  A minimum is the negated maximum
        of the negated values, a count a sum and a logical OR a maximum of 0/1, all exact.  On two
        ranks each sum is the same number as a separate allreduce's (a + b = b + a)."""
        sums = np.asarray(sums, dtype=np.float64).ravel()
        maxima = np.asarray(maxima, dtype=np.float64).ravel()
        if self.serial:
            return sums.copy(), maxima.copy()
        global _SUMS_THEN_MAXIMA
        if _SUMS_THEN_MAXIMA is None:
            _SUMS_THEN_MAXIMA = MPI.Op.Create(_sums_then_maxima, commute=True)
        packed = np.concatenate([[float(len(sums))], sums, maxima])
        kind = _PACKED_TYPES.get(len(packed))
        if kind is None:
            kind = _PACKED_TYPES[len(packed)] = MPI.DOUBLE.Create_contiguous(len(packed)).Commit()
        out = np.empty_like(packed)
        self.mpi.Allreduce([packed, 1, kind], [out, 1, kind], op=_SUMS_THEN_MAXIMA)
        return out[1:1 + len(sums)], out[1 + len(sums):]

    def gathered(self, payload, sums=(), maxima=()) -> tuple[np.ndarray, np.ndarray, list]:
        """:meth:`combined` and an allgather of ``payload`` (any picklable object) in one
        collective, for values that are ready together with data every rank needs whole: the
        global sums and maxima, and every rank's payload in rank order.  Each sum is exactly
        rounded (math.fsum over the ranks), so it does not depend on the order of the ranks; on one
        and two ranks it is the number :meth:`combined` gives."""
        sums = np.asarray(sums, dtype=np.float64).ravel()
        maxima = np.asarray(maxima, dtype=np.float64).ravel()
        if self.serial:
            return sums.copy(), maxima.copy(), [payload]
        every = self.mpi.allgather((sums, maxima, payload))
        total = np.array([math.fsum(column) for column in zip(*(e[0] for e in every))], dtype=np.float64)
        largest = np.max(np.stack([e[1] for e in every]), axis=0) if maxima.size else maxima.copy()
        return total.reshape(sums.shape), largest, [e[2] for e in every]

    def minloc(self, value: float, index: int) -> tuple[float, int]:
        """Global minimum of ``(value, index)`` pairs, ties broken by the lower index."""
        if self.serial:
            return float(value), int(index)
        pairs = self.mpi.allgather((float(value), int(index)))
        return min(pairs)
