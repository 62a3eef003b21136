"""The batched step's totals from the gathered filling pores (run under mpirun by test_parallel.py).

Every rank draws the same global saturation and inflow fields (a random front: a quarter of the
pores filling).  For thresholds at several fill-time quantiles, :func:`batch_totals` on the pores
:func:`gather_fill_times` gathered is compared with the whole lattice filled serially by
:func:`fill_batch` on rank 0 (one rank holding every pore, independently of the gathering): the
volume placed (the saturation gained, times V), the pores filled, whether an outlet pore filled.
Prints one JSON line: per threshold, the relative volume difference, the counts, the outlet flags,
and whether every rank computed bit for bit the same volume; and whether the filling pores
gathered from :func:`filling_share` of the inflows before a rescaling (as the pressure solve's
last comparison gathers them) are bit for bit those gathered from the rescaled inflows.
"""
import json
import sys
from types import SimpleNamespace

import numpy as np

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.physics.invasion import (batch_totals, batched_threshold, fill_batch, filling_pores, filling_share,
                                          gather_fill_times)

n = int(sys.argv[1])
cfg = Config.load(None, [f"lattice.n={n}"])
lat = Lattice(cfg)
V = lat.pore_volume
rng = np.random.default_rng(5)
shape = (n, n)
s_all = rng.uniform(0.0, 0.999, size=shape)
inflow_all = np.where(rng.uniform(size=shape) < 0.25, rng.uniform(1e-9, 1e-7, size=shape), 0.0)
outlet = np.zeros(shape, dtype=bool)
outlet[0, :] = outlet[-1, :] = outlet[:, 0] = outlet[:, -1] = True
inflow_all[outlet] = 0.0
own = tuple(slice(s, e) for s, e in reversed(lat.da_pore.getRanges()))
serial = SimpleNamespace(pore_volume=V)             # the whole lattice as one block: all fill_batch reads


def totals(theta):
    """batch_totals at the theta-quantile threshold, and the serial reference (rank 0)."""
    s = s_all[own].copy()
    first, filling = gather_fill_times(lat, s, inflow_all[own])
    scale = 1.37        # the inflows before the rescaling, and the rescaling
    first_2, filling_2 = filling_pores(lat.mpi.allgather(filling_share(lat, s, inflow_all[own] / scale)), scale)
    rescaled = inflow_all[own] / scale * scale
    first_1, filling_1 = gather_fill_times(lat, s, rescaled)
    shares_equal = first_1 == first_2 and all(np.array_equal(getattr(filling_1, f), getattr(filling_2, f))
                                              for f in ("times", "deficit", "inflow", "outlet"))
    threshold = batched_threshold(lat, s, inflow_all[own], theta, 0, filling.times)
    placed, count, at_outlet = batch_totals(filling, threshold)
    same = lat.mpi.allgather(placed)
    shares_equal = all(lat.mpi.allgather(shares_equal))
    if lat.mpi.Get_rank() != 0:
        return None
    s_ref = s_all.copy()
    _, ref_count = fill_batch(serial, s_ref, inflow_all, threshold)
    ref_placed = float(((s_ref - s_all) * V).sum())
    filled = (s_ref >= 1.0) & (s_all < 1.0)
    return {"theta": theta, "rel": abs(placed - ref_placed) / ref_placed, "count": count,
            "ref_count": int(ref_count), "outlet": at_outlet, "ref_outlet": bool((filled & outlet).any()),
            "ranks_agree": all(v == placed for v in same), "first": list(first),
            "shares_equal": shares_equal}


out = [totals(theta) for theta in (0.0, 0.1, 0.5, 1.0)]
# An outlet pore that fills first: every step of these thresholds reaches the outlet.
inflow_all[0, n // 2], s_all[0, n // 2] = 1e-6, 0.99
out += [totals(theta) for theta in (0.0, 0.5)]
if lat.mpi.Get_rank() == 0:
    print(json.dumps(out), flush=True)
