"""find_trapped on random full masks against a serial reference (run under mpirun by test_parallel.py).

Every rank draws the same global masks (invaded fraction 0.35-0.6, where the defending clusters
are long and wind across the rank edges many times, and a serpentine wall whose defending channel
crosses every rank edge on its way to the outlet).  Rank 0 labels the whole lattice with
scipy.ndimage (face connectivity), independently of the code under test, and marks as trapped the
non-full clusters that hold no outlet pore.  Prints one JSON line: per mask, the pores where the
gathered result differs from that reference, the reference's trapped count, and the global count
that each rank took from the shares gathered with a reduction (invasion.TrappingShare, as the
series row has it).
"""
import json
import sys

import numpy as np
from scipy import ndimage

from hmpnm_petsc.core.config import Config
from hmpnm_petsc.grid.lattice import Lattice
from hmpnm_petsc.physics.invasion import find_trapped, trapping_share

n, dim = int(sys.argv[1]), int(sys.argv[2])
cfg = Config.load(None, [f"lattice.n={n}", f"lattice.dim={dim}"])
lat = Lattice(cfg)
rng = np.random.default_rng(11)
shape = (n,) * dim
masks = [rng.uniform(size=shape) < f for f in (0.35, 0.45, 0.5, 0.55, 0.6)]
if dim == 2:
    # A full ring inside the outlet ring with one gap, and inside it full rows open at alternate
    # ends: the defending channel reaches the outlet only along the whole serpentine.
    wall = np.zeros(shape, dtype=bool)
    wall[1, 1:-1] = wall[-2, 1:-1] = wall[1:-1, 1] = wall[1:-1, -2] = True
    wall[1, 2] = False
    for k, j in enumerate(range(3, n - 3, 2)):
        wall[j, 2:-3] = True if k % 2 == 0 else False
        if k % 2:
            wall[j, 3:-2] = True
    masks.append(wall)
    sealed = wall.copy()
    sealed[1, 2] = True                                # the gap closed: the whole inside is trapped
    masks.append(sealed)
own = tuple(slice(s, e) for s, e in reversed(lat.da_pore.getRanges()))
out = []
for full in masks:
    trapped = find_trapped(lat, full[own])
    share = trapping_share(lat, full[own])
    _, _, every = lat.gathered(share.payload, sums=[1.0])
    mask, count = share.finish(every)
    pieces = lat.mpi.gather((own, trapped, bool((mask == trapped).all()), count), root=0)
    if lat.mpi.Get_rank() == 0:
        got = np.zeros(shape, dtype=bool)
        for where, part, _, _ in pieces:
            got[where] = part
        wet = ~full
        labels, _ = ndimage.label(wet, structure=ndimage.generate_binary_structure(dim, 1))
        ring = np.ones(shape, dtype=bool)
        ring[(slice(1, -1),) * dim] = False
        reached = np.unique(labels[wet & ring])
        expected = wet & ~np.isin(labels, reached)
        out.append({"differ": int((got != expected).sum()), "trapped": int(expected.sum()),
                    "shares_agree": all(p[2] for p in pieces), "counts": [p[3] for p in pieces]})
if lat.mpi.Get_rank() == 0:
    print(json.dumps(out), flush=True)
