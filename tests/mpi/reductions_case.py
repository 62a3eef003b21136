"""Reductions.combined against the same numbers gathered and reduced on every rank (run under
mpirun with any rank count); prints one JSON line on rank 0."""
import json
import os
import sys

import numpy as np
from mpi4py import MPI

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from hmpnm_petsc.grid.reductions import Reductions  # noqa: E402

comm = MPI.COMM_WORLD
red = Reductions()
red.mpi, red.serial = comm, comm.size == 1
rng = np.random.default_rng(100 + comm.rank)
checks = {}
for n_sums, n_max in ((3, 2), (0, 4), (5, 0), (1, 1), (40, 60)):
    sums, maxima = rng.normal(size=n_sums), rng.normal(size=n_max)
    got_s, got_m = red.combined(sums, maxima)
    every_s, every_m = comm.allgather(sums), comm.allgather(maxima)
    # One scalar allreduce per value: what the fused call replaced.
    one_by_one = [comm.allreduce(float(v)) for v in sums]
    checks[f"{n_sums},{n_max}"] = dict(
        sums_close=bool(np.allclose(got_s, np.sum(every_s, axis=0), rtol=1e-14, atol=1e-14)),
        sums_as_scalars=bool(np.array_equal(got_s, one_by_one)),
        maxima_exact=bool(np.array_equal(got_m, np.max(every_m, axis=0))),
        shapes=[got_s.shape == (n_sums,), got_m.shape == (n_max,)])
# Minima, counts and flags through it; a NaN reaches the maximum from any rank.
_, (neg_min, flag, nan_max) = red.combined(maxima=[-float(comm.rank + 7), comm.rank == comm.size - 1,
                                                   np.nan if comm.rank == comm.size - 1 else 1.0])
(count,), _ = red.combined(sums=[comm.rank + 1])
ok = dict(minimum=-neg_min == 7.0, flag=flag == 1.0, nan=bool(np.isnan(nan_max)),
          count=count == comm.size * (comm.size + 1) // 2)
if comm.rank == 0:
    print(json.dumps({"checks": checks, "ok": {k: bool(v) for k, v in ok.items()}}))
