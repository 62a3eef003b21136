"""Reductions over the ranks of a lattice's communicator, deterministic on every rank count.

On one rank each is the local value itself (the same number an allreduce would return): about
20 of them are asked for per step, a few microseconds each through mpi4py.
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI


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

    def all_of(self, flags: np.ndarray) -> np.ndarray:
        """Element-wise logical AND of a boolean array of the same length on every rank."""
        local = np.ascontiguousarray(flags, dtype=np.int32)
        if self.serial:
            return local.astype(bool)
        out = np.empty(len(flags), dtype=np.int32)
        self.mpi.Allreduce(local, out, op=MPI.MIN)
        return out.astype(bool)

    def minloc(self, value: float, index: int) -> tuple[float, int]:
        """Global minimum of ``(value, index)`` pairs, ties broken by the lower index."""
        if self.serial:
            return float(value), int(index)
        pairs = self.mpi.allgather((float(value), int(index)))
        return min(pairs)
