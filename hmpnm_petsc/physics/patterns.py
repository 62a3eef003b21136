"""Measures of the invasion pattern (docs/model.md section 12): pure numpy on a saturation field.

The pattern is the set of full pores (S = 1) of the field, indexed ``[j, i]`` (``[k, j, i]`` on the
cubic lattice), at percolation when the run percolated.  Two estimates of its fractal dimension D
(any number of dimensions; a compact pattern has D = dim):

* box counting: the number N(s) of boxes of s^dim pores that hold a full pore, for the box sizes
  s = 2, 4, 8, ... up to N/8; the boxes tile the largest square, from the lattice corner, whose
  side is a multiple of the largest size (a few edge pores left out, rather than part-filled boxes
  counted as full); D is
  minus the least-squares slope of log N(s) against log s;
* mass against radius: the number M(r) of full pores whose centre lies within r of the lattice
  centre (the inlet), for r from 2 to N/4 pore spacings; D is the slope of log M against log r.

Both need at least three box sizes (radii), so N >= 64; smaller lattices give None.
"""
from __future__ import annotations

import numpy as np


def invaded(saturation) -> np.ndarray:
    """The full pores of a saturation field (boolean, same shape)."""
    return np.asarray(saturation) >= 1.0


def _sizes(lo: float, hi: float, count: int = 8) -> np.ndarray:
    if hi < lo:
        return np.empty(0, dtype=int)
    return np.unique(np.round(np.geomspace(lo, hi, count)).astype(int))


def box_counting_dimension(mask) -> float | None:
    """D from box counting over box sizes 2, 4, ... N/8 (None if fewer than three sizes)."""
    mask = np.asarray(mask, dtype=bool)
    n = mask.shape[0]
    sizes = 2 ** np.arange(1, int(np.floor(np.log2(max(n / 8, 1)))) + 1)
    if len(sizes) < 3 or not mask.any():
        return None
    m = (n // sizes[-1]) * sizes[-1]              # one region that every box size tiles exactly
    counts = []
    for s in sizes:
        dim = mask.ndim
        boxes = mask[(slice(0, m),) * dim].reshape((m // s, s) * dim).any(axis=tuple(range(1, 2 * dim, 2)))
        counts.append(boxes.sum())
    slope = np.polyfit(np.log(sizes), np.log(counts), 1)[0]
    return float(-slope)


def mass_radius_dimension(mask) -> float | None:
    """D from the mass of full pores within r of the lattice centre, r = 2 .. N/4 pore spacings."""
    mask = np.asarray(mask, dtype=bool)
    n = mask.shape[0]
    radii = _sizes(2, n / 4)
    if len(radii) < 3 or not mask.any():
        return None
    where = np.nonzero(mask)
    if mask.ndim == 2:
        j, i = where
        d = np.hypot(i + 0.5 - n / 2, j + 0.5 - n / 2)          # in pore spacings, from the centre
    else:
        d = np.sqrt(sum((c + 0.5 - n / 2) ** 2 for c in where))
    mass = np.array([(d <= r).sum() for r in radii])
    if (mass == 0).any():
        return None
    slope = np.polyfit(np.log(radii), np.log(mass), 1)[0]
    return float(slope)
