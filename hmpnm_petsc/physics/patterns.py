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


def jaccard_index(a, b) -> float:
    """|a & b| / |a | b| of two invaded sets (boolean masks of one shape): 1 when they are equal."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    return float((a & b).sum() / (a | b).sum())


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


# ---------------------------------------------------------------- the opened contacts (docs/model.md 14)
def _union_find_labels(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected components of n items joined pairwise by (a[k], b[k]): a label per item (numpy
    only; pointer jumping until every item points at its component's smallest member)."""
    parent = np.arange(n)
    if len(a) == 0:
        return parent
    while True:
        pa, pb = parent[a], parent[b]
        low = np.minimum(pa, pb)
        changed = False
        for src in (pa, pb):
            better = low < parent[src]
            if better.any():
                np.minimum.at(parent, src, low)
                changed = True
        jumped = parent[parent]
        if not changed and np.array_equal(jumped, parent):
            return parent
        parent = jumped


def opening_measures(hx: np.ndarray, hy: np.ndarray, h0: float, spacing: float) -> dict:
    """Order parameters of the grain contacts of a 2D state (docs/model.md 14, "The map").

    ``hx[j, i]`` is the contraction [m] of the contact G(i,j)-G(i+1,j) (shape (N+1, N)), ``hy[j, i]``
    that of G(i,j)-G(i,j+1) (shape (N, N+1)), ``h0`` the initial contraction, ``spacing`` the node
    spacing l [m].  Returns:

    - ``open``: contacts with h <= 0;
    - ``cluster``: the open contacts of the largest connected set, two being connected when they are
      sides of one pore (a crack crosses pores: the contacts it opens are the sides of the pores on its
      path), and ``extent``, the largest distance of one of them from the lattice centre, as a
      fraction of the half-width N l / 2;
    - ``localisation``: the share of the total opening ``sum max(0, h0 - h)`` carried by the 5 % most
      opened contacts (0.05 for a uniform opening, 1 when a few contacts take all of it; 0 when
      nothing opened).
    """
    n = hx.shape[1]
    nx = hx.size
    opened_by = np.concatenate([np.maximum(0.0, h0 - hx).ravel(), np.maximum(0.0, h0 - hy).ravel()])
    total = opened_by.sum()
    top = max(1, int(round(0.05 * opened_by.size)))
    localisation = float(np.sort(opened_by)[-top:].sum() / total) if total > 0 else 0.0
    is_open = np.concatenate([(hx <= 0).ravel(), (hy <= 0).ravel()])
    result = {"open": int(is_open.sum()), "cluster": 0, "extent": 0.0, "localisation": localisation}
    if not is_open.any():
        return result
    # The four sides of pore (i, j): x-contacts (i, j) below and (i, j+1) above, y-contacts (i, j)
    # left and (i+1, j) right; contact ids: x first (j (N) + i), then y (nx + j (N+1) + i).
    jj, ii = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    sides = np.stack([jj * n + ii, (jj + 1) * n + ii, nx + jj * (n + 1) + ii, nx + jj * (n + 1) + ii + 1],
                     axis=-1).reshape(-1, 4)
    a, b = [], []
    for s in range(1, 4):                      # every open side to every other open side of its pore
        for r in range(s):
            both = is_open[sides[:, r]] & is_open[sides[:, s]]
            a.append(sides[both, r])
            b.append(sides[both, s])
    labels = _union_find_labels(is_open.size, np.concatenate(a), np.concatenate(b))
    open_ids = np.flatnonzero(is_open)
    sizes = np.bincount(labels[open_ids])
    biggest = np.argmax(sizes)
    members = open_ids[labels[open_ids] == biggest]
    # Contact midpoints in units of l, from the lattice centre N l / 2.
    xj, xi = np.divmod(np.minimum(members, nx - 1), n)
    yj, yi = np.divmod(np.maximum(members - nx, 0), n + 1)
    is_x = members < nx
    mx = np.where(is_x, xi + 0.5, yi) - n / 2.0
    my = np.where(is_x, xj, yj + 0.5) - n / 2.0
    result.update(cluster=int(sizes[biggest]), extent=float(np.hypot(mx, my).max() / (n / 2.0)))
    return result
