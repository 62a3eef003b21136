"""Invasion: saturation update, time step, trapping and percolation (docs/model.md sections 4-6).

Everything works on owned numpy blocks plus a few collectives: global reductions, the batched
step's gather of the filling pores (:func:`gather_fill_times`), and :func:`find_trapped`'s ghost
exchange of component numbers and its allgather.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc
from scipy.sparse import coo_matrix
from scipy import ndimage
from scipy.sparse.csgraph import connected_components

from ..grid.lattice import Lattice

_EV_TRAP = PETSc.Log.Event("hmpnm.trapping")


def fill_times(s, inflow, pore_volume: float):
    """Time [s] each pore needs to fill at its current inflow: (1 - S) V / I; inf where I <= 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(inflow > 0, (1.0 - s) * pore_volume / np.where(inflow > 0, inflow, 1.0), np.inf)


def _earliest(lat: Lattice, tf) -> tuple[float, int]:
    """This rank's first pore to fill: (its fill time [s], its natural index); (inf, -1) if none."""
    k = int(np.argmin(tf)) if tf.size else 0
    local_t = float(tf.ravel()[k]) if tf.size else np.inf
    local_i = int(lat.owned(lat.natural_index).ravel()[k]) if tf.size else -1
    return local_t, local_i


@dataclass
class FillingPores:
    """Every pore that is filling (finite fill time), on every rank, in the order of their fill
    times (:func:`gather_fill_times`)."""
    times: np.ndarray               #: fill times [s], sorted
    deficit: np.ndarray             #: (1 - S) V [m^3] of the same pores
    inflow: np.ndarray              #: their inflows I [m^3/s]
    outlet: np.ndarray              #: whether each is an outlet pore


def gather_fill_times(lat: Lattice, s, inflow) -> tuple[tuple[float, int], FillingPores]:
    """For the batched step, in one collective: the first pore to fill, ``(time [s], natural
    index)`` as :meth:`Lattice.minloc` finds it (ties to the lower index), and every filling pore
    of every rank (:func:`batched_threshold` takes the quantile of their times, :func:`batch_totals`
    what a threshold fills).  A caller with a reduction of its own at the same time gathers
    :func:`filling_share` with it instead, and gives every rank's to :func:`filling_pores`."""
    mine = filling_share(lat, s, inflow)
    return filling_pores([mine] if lat.serial else lat.mpi.allgather(mine))   # one rank: no MPI call


def filling_share(lat: Lattice, s, inflow) -> tuple:
    """This rank's part of :func:`gather_fill_times`: of each owned pore with inflow ``inflow``
    > 0, its deficit (1 - S) V [m^3], inflow [m^3/s], natural index and outlet flag, with the
    natural index of the first owned pore (where none is filling, the first to fill is that one,
    at an infinite time, as :func:`event_time_step` expects)."""
    at = np.flatnonzero(np.ravel(inflow) > 0)
    natural = lat.owned(lat.natural_index).ravel()
    return ((1.0 - np.ravel(s)[at]) * lat.pore_volume, np.ravel(inflow)[at], natural[at],
            lat.owned(lat.outlet).ravel()[at], int(natural[0]) if natural.size else -1)


def filling_pores(every: list, scale: float = 1.0) -> tuple[tuple[float, int], FillingPores]:
    """:func:`gather_fill_times`' answer from every rank's :func:`filling_share` (in rank order),
    their inflows taken times ``scale`` (a rescaling known only once the shares were summed; the
    same products as the rescaled inflows, so the same fill times to the bit)."""
    parts, firsts = [], []
    for deficit, inflow, natural, outlet, first in every:
        if scale != 1.0:
            inflow = inflow * scale
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            times = deficit / inflow                  # fill_times' (1 - S) V / I
        keep = np.isfinite(times)
        parts.append((times[keep], deficit[keep], inflow[keep], outlet[keep]))
        # The rank's first pore to fill (_earliest): its first smallest time in its own order.
        k = int(np.argmin(times[keep])) if keep.any() else -1
        firsts.append((float(times[keep][k]), int(natural[keep][k])) if k >= 0 else (np.inf, first))
    gathered = [np.concatenate([part[k] for part in parts]) for k in range(4)]
    order = np.argsort(gathered[0], kind="stable")
    return min(firsts), FillingPores(*(part[order] for part in gathered))


def batch_totals(pores: FillingPores, threshold: float) -> tuple[float, int, bool]:
    """What the batched step of ``threshold`` [s] does over all ranks, from the gathered pores
    alone (no collective): the invading volume it places [m^3] (each pore it fills takes its
    deficit, each other filling pore I threshold), the pores it fills, and whether one of them is an
    outlet pore.  The volume is summed exactly (math.fsum), so every rank has the same number."""
    fills = pores.times <= threshold
    placed = math.fsum(np.concatenate([pores.deficit[fills], pores.inflow[~fills] * threshold]))
    return placed, int(fills.sum()), bool(pores.outlet[fills].any())


def event_time_step(lat: Lattice, s, inflow, ds_max: float = 1.0, dt_max: float = 0.0, earliest=None):
    """The event step: ``dt = min_j (1 - S_j) V / I_j`` over owned non-full pores, capped so that
    ``max dS <= ds_max`` and ``dt <= dt_max`` (0: no cap).  ``earliest``: the global first fill,
    where :func:`gather_fill_times` has found it already.

    Returns ``(dt, filled)``: the step [s] and the natural index of the pore that fills in it
    (ties broken by the lower index), or -1 when a cap made the step shorter than the next fill.
    """
    if earliest is None:
        earliest = lat.minloc(*_earliest(lat, fill_times(s, inflow, lat.pore_volume)))
    dt, filled = earliest
    if not np.isfinite(dt):
        return dt, -1
    cap = np.inf
    if ds_max < 1.0:
        rate = lat.max((inflow / lat.pore_volume).max() if inflow.size else 0.0)
        if rate > 0:
            cap = ds_max / rate
    if dt_max > 0:
        cap = min(cap, dt_max)
    if cap < dt:
        return cap, -1
    return dt, filled


def batched_threshold(lat: Lattice, s, inflow, theta: float, max_pores: int = 0, times=None) -> float:
    """The batched step's fill-time threshold [s]: the fill time of the pore at relative rank
    ``theta`` (0 = the first to fill, 1 = the last) among all pores that are filling, or that of
    the ``max_pores``-th to fill when that comes first (0: no cap).  The cap bounds the pores filled
    in one step, and with them the throats the next pressure solve must settle, whatever the
    length of the front (docs/model.md section 4).

    The fill times of the filling pores (the invasion front, not a global field) are gathered on
    every rank and sorted, so the choice is the same on any number of ranks; ``times``: those of
    :func:`gather_fill_times`, where it has gathered them already.
    """
    everything = times
    if everything is None:
        tf = fill_times(s, inflow, lat.pore_volume)
        everything = np.sort(np.concatenate(lat.mpi.allgather(np.sort(tf[np.isfinite(tf)]))))
    if everything.size == 0:
        return np.inf
    rank = int(np.floor(theta * (everything.size - 1)))
    if max_pores > 0:
        rank = min(rank, max_pores - 1)
    return float(everything[rank])


def fill_batch(lat: Lattice, s, inflow, threshold: float) -> tuple[float, int]:
    """Fill every pore whose fill time is <= ``threshold``; the others gain ``I_j threshold / V``.
    Returns this rank's (invading volume placed [m^3], number of pores filled); their totals over
    the ranks are :func:`batch_totals`' (or, for a step of one pore, the caller's reduction).  Mass
    is exact: the caller advances time by the placed volume over the inflow rate."""
    V = lat.pore_volume
    tf = fill_times(s, inflow, V)
    fills = tf <= threshold
    before = s.sum()
    s += np.where(fills, 0.0, inflow * threshold / V)
    s[fills] = 1.0
    np.minimum(s, 1.0, out=s)
    return float((s.sum() - before) * V), int(fills.sum())


def advance_saturation(lat: Lattice, s, inflow, dt: float, filled: int) -> None:
    """S_j += I_j dt / V in place; the filling pore is set to exactly 1 (its S + I dt / V is 1 up
    to round-off); no pore exceeds 1."""
    s += inflow * dt / lat.pore_volume
    if filled >= 0:
        s[lat.owned(lat.natural_index) == filled] = 1.0
    np.minimum(s, 1.0, out=s)


def _face_structure(dim: int) -> np.ndarray:
    """Connectivity of face neighbours on a 3^dim block (for scipy.ndimage.label)."""
    return ndimage.generate_binary_structure(dim, 1)


def trapping_change(lat: Lattice, full_before_pad: np.ndarray, full: np.ndarray) -> tuple[int, int]:
    """This rank's part of the test whether a step provably left the trapped set as it was, so
    that the global labelling of :func:`find_trapped` can be skipped (exact, not a heuristic):
    ``(pores filled, 1 if the one filled here cut the defending network)``.  The caller sums them
    over ranks, with its other flags in the same reduction, and asks :func:`keeps_trapped_set`.

    The set is unchanged when exactly one pore j filled and its defending (non-full) face neighbours
    stay connected to one another around it: within the 3^dim block of cells around j (j itself left
    out), they lie in one face-connected set of non-full cells (2D: one run of consecutive non-full
    cells of the ring of 8).  Removing j from the defending network then disconnects nothing, and no
    other pore changed.  ``full_before_pad`` is the padded full mask at the start of the step,
    ``full`` the owned one after.  The owner of j decides."""
    new = full & ~lat.owned(full_before_pad)
    count = int(new.sum())
    broken = 0
    if count == 1:
        centre = tuple(int(v[0]) + 1 for v in np.nonzero(new))      # padded position of j
        block = tuple(slice(c - 1, c + 2) for c in centre)
        wet = lat.inside[block] & ~full_before_pad[block]
        wet[(1,) * lat.dim] = False
        labels, _ = ndimage.label(wet, structure=_face_structure(lat.dim))
        faces = [labels[tuple(1 + (side if ax == a else 0) for a in range(lat.dim))]
                 for ax in range(lat.dim) for side in (-1, 1)]
        touching = {v for v in faces if v > 0}
        broken = int(len(touching) > 1)
    return count, broken


def keeps_trapped_set(change) -> bool:
    """From :func:`trapping_change` summed over ranks: one pore filled and it cut nothing."""
    return bool(change[0] == 1 and change[1] == 0)


def find_trapped(lat: Lattice, full: np.ndarray) -> np.ndarray:
    """Owned mask of non-full pores with no path of non-full pores (face neighbours) to the outlet.

    Connected components of the owned non-full pores are labelled locally (scipy); a component is
    reached if it holds an outlet pore.  Components continue across rank edges: one ghost exchange
    of the components' global numbers gives every rank the pairs of components that touch across
    its edges, and one allgather of those pairs (with the reached components among them) lets
    every rank join them into global clusters, reached when one of their components is.  The
    result is the same on any number of ranks, and one collective whatever the path's number of
    rank crossings.  ``full`` is the owned full mask.  A caller with other values to reduce at the
    same time gathers :attr:`TrappingShare.payload` with them instead (:func:`trapping_share`).
    """
    share = trapping_share(lat, full)
    every = [share.payload] if lat.serial else lat.mpi.allgather(share.payload)
    return share.finish(every)[0]


@dataclass
class TrappingShare:
    """One rank's part of :func:`find_trapped` up to its collective: the owned components of the
    defending pores, and ``payload``, what every rank must receive from this one.  :meth:`finish`
    takes the list of every rank's payload (in rank order).

    The payload is ``(pairs, reached, mine, sizes, alone)``: the pairs of global component numbers
    that touch across this rank's edges, those of its components there that are reached here, its
    components on such pairs (``mine``) with their pore counts, and the trapped pores of its other
    components (decided here alone).  With the sizes every rank also knows the global number of
    trapped pores, so that the series row needs no reduction of it."""
    wet: np.ndarray                 #: owned non-full mask
    labels: np.ndarray              #: owned component labels
    reached_comp: np.ndarray        #: per local component: holds an outlet pore (here)
    offset: int                     #: this rank's first global component number
    payload: tuple

    def finish(self, every: list) -> tuple[np.ndarray, int]:
        """The owned trapped mask and the global number of trapped pores, from every rank's payload."""
        reached = _join_across_ranks(every, self.offset, self.reached_comp)
        alone = sum(int(e[4]) for e in every)
        across = 0
        if reached is not None:
            nodes, hit = reached
            across = int(sum(int(e[3][~hit[np.searchsorted(nodes, e[2])]].sum()) for e in every))
        return self.wet & ~self.reached_comp[self.labels], alone + across


def trapping_share(lat: Lattice, full: np.ndarray) -> TrappingShare:
    """The local part of :func:`find_trapped` (labelling and the ghost exchange of the components'
    global numbers, no collective), for the owned full mask ``full``."""
    _EV_TRAP.begin()
    shape = lat.shape
    size = int(np.prod(shape))
    wet = ~full                                     # non-full pores carry defending fluid
    idx = np.arange(size).reshape(shape)
    rows, cols = [], []
    for d in range(lat.dim):
        lo, hi = lat.lower(d), lat.upper(d)
        link = wet[lo] & wet[hi]
        rows.append(idx[lo][link])
        cols.append(idx[hi][link])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(size, size))
    ncomp, labels = connected_components(graph, directed=False)
    labels = labels.reshape(shape)
    reached_comp = np.zeros(ncomp, dtype=bool)
    reached_comp[labels[wet & lat.owned(lat.outlet)]] = True
    # Global number of a component: its rank's offset (rank x pores of the lattice) + its label;
    # exact in float64.  -1 for full pores and outside the lattice.
    offset = lat.comm.getRank() * lat.n_pores
    none = np.zeros(0, dtype=np.int64)
    pairs, mine = np.zeros((0, 2), dtype=np.int64), none
    if not lat.serial:
        number = np.where(wet, labels.astype(np.int64) + offset, -1)
        pad = lat.padded_array(lat.da_pore, number.astype(float), fill=-1.0)
        pairs = []
        for d in range(lat.dim):
            for nb in (lat.nb_lo(d), lat.nb_hi(d)):
                other = pad[nb]
                across = wet & (other >= 0) & (other != number)       # a neighbour of another rank
                pairs.append(np.stack([number[across], other[across].astype(np.int64)], axis=1))
        pairs = np.unique(np.concatenate(pairs), axis=0)
        mine = np.unique(pairs[:, 0]) if pairs.size else none
    reached_here = mine[reached_comp[mine - offset]]
    on_edge = np.zeros(ncomp, dtype=bool)
    on_edge[mine - offset] = True
    sizes = np.bincount(labels[wet], minlength=ncomp)[mine - offset] if mine.size else none
    alone = int((wet & ~reached_comp[labels] & ~on_edge[labels]).sum())
    _EV_TRAP.end()
    return TrappingShare(wet, labels, reached_comp, offset, (pairs, reached_here, mine, sizes, alone))


def _join_across_ranks(every: list, offset: int, reached_comp) -> tuple | None:
    """Mark in ``reached_comp`` (this rank's components, numbered from ``offset``) those joined to
    a reached component of any rank through components that touch across rank edges, from every
    rank's :class:`TrappingShare` payload.  Returns the components on the edges (sorted global
    numbers) and whether each is reached, or None where no component touches another rank's."""
    edges = np.concatenate([e[0] for e in every])
    if edges.size == 0:
        return None
    nodes, inverse = np.unique(edges, return_inverse=True)
    inverse = inverse.reshape(edges.shape)
    k = nodes.size
    graph = coo_matrix((np.ones(len(edges), dtype=np.int8), (inverse[:, 0], inverse[:, 1])), shape=(k, k))
    _, cluster = connected_components(graph, directed=False)
    seeds = np.concatenate([e[1] for e in every])
    hit = np.zeros(cluster.max() + 1, dtype=bool)
    hit[cluster[np.searchsorted(nodes, seeds)]] = True
    n_local = len(reached_comp)
    ours = (nodes >= offset) & (nodes < offset + n_local)
    reached_comp[nodes[ours & hit[cluster]] - offset] = True
    return nodes, hit[cluster]


def percolated(lat: Lattice, full: np.ndarray) -> bool:
    """Breakthrough on this rank: one of its outlet pores (the ring, or the shell in 3D) is full
    (docs/model.md section 6); the run has percolated when that holds on some rank."""
    return bool((full & lat.owned(lat.outlet)).any())
