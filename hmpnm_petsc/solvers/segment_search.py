"""A step length per chain segment for the mechanics' Newton steps without shear (docs/model.md
section 14.4, "the kink").

Without tangential springs the grains are independent chains (the u_d of one line of nodes along
axis d), which one SNES solves together.  A chain falls apart at its open contacts into segments:
runs of nodes joined by closed contacts.  A segment held only by open contacts has the stiffness
``k_floor`` of their floor, so its Newton step is its load over k_floor, hundreds of h0 where it
should move by a fraction of h0 until a contact closes.  With one step length for the whole lattice
the energy line search cuts every chain to 1e-2 to 1e-4 of its Newton step because of that one
segment, and the solve crawls: 100 Newton iterations without converging at N = 64, sigma0 = 100 Pa,
E* = 50 kPa, where a step length per segment converges in 5 (mean over 100 steps; max 8).

:class:`SegmentSearch` is the line search's pre-check.  Where the full Newton step already lowers
the energy enough (Armijo, the test the bt line search makes) it leaves the direction as it is, so
that a run which never needs it is unchanged bit for bit.  Otherwise every
segment finds its own step length s in [0, 1] along the direction: the minimum of the energy in s,
by safeguarded Newton in a bracket, started from the full step, where the force of a Hertz contact
that the step closes too far is convex and Newton descends without overshoot.  All segments search
at once, each seeing its neighbours where they are in the same iteration; that takes few
evaluations, and it is enough unless neighbouring segments close the open contact between them
together: moved at once from their separate minima they crush it by the width of the gap (tens of
h0 in the fracturing regime, +80 J where W is 1e-8 J).  So the result is tested with Armijo's
condition, and where it fails the step lengths come from a block coordinate descent in two colours,
the segments of a chain numbered along it alternately: the segments of one colour have only
neighbours of the other, held where they are, so each finds the exact minimum of a convex function
of its own s, and every half-sweep lowers the energy.  The sweeps end when every segment's slope is
small (1/10 of its slope at s = 0) with its neighbours where they are now, or, sooner, once the
step passes Armijo and a sweep of both colours lowers the energy by under 1 % of the descent's
decrease (Gauss-Seidel carries a change along a run of floating segments one segment per
half-sweep; Newton's next iteration corrects the rest).  The direction is scaled
segment by segment, and the line search then tries it (and backtracks it as a whole if it must).

A segment may cross ranks.  Each rank labels its own nodes, cutting segments at its edges too; the
pieces that meet across a rank edge through a closed contact are summed along the process line (in
rank order, the same on every rank), so that they share one step length exactly.
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ..grid.lattice import Lattice
from .hertz_network import HertzNetwork

ARMIJO = 1e-4                  #: sufficient decrease of the energy per step, as PETSc's bt line search
WOLFE = 0.1                    #: a segment's step is found when its energy slope is 1/10 of the start's
SIMULTANEOUS_ITERATIONS = 60   #: iterations of the simultaneous search before its result is tested
DESCENT_ITERATIONS = 400       #: iterations of the descent (most evaluate the slopes) before the line search takes over
SWEEP_GAIN = 0.01              #: the descent stops once a sweep lowers W by less than this part of its decrease


def _shifted_down(a: np.ndarray, ax: int, fill) -> np.ndarray:
    """``a`` moved one place up along ``ax`` (entry m holds a[m - 1]), ``fill`` at the start."""
    first = np.full_like(np.take(a, [0], axis=ax), fill)
    return np.concatenate([first, np.take(a, range(a.shape[ax] - 1), axis=ax)], axis=ax)


def _newton_in_bracket(busy, D, D2, s, lo, hi, to_edge: bool = False):
    """One safeguarded Newton step on dW/ds for the ``busy`` segments: the bracket [lo, hi] shrunk
    to the side of the minimum that the slope ``D`` at ``s`` shows, then Newton (``D2`` the
    curvature) where it stays inside, else bisection.  With ``to_edge``, a Newton step beyond an
    edge of [0, 1] that the bracket still holds goes to that edge once (the minimum is there when the
    slope keeps its sign).  Returns (s, lo, hi)."""
    hi = np.where(busy & (D > 0.0), s, hi)
    lo = np.where(busy & (D <= 0.0), s, lo)
    with np.errstate(divide="ignore", invalid="ignore"):
        newton = s - D / D2
    inside = (newton > lo) & (newton < hi)
    fallback = 0.5 * (lo + hi)
    if to_edge:
        edge = np.where(newton <= 0.0, 0.0, 1.0)
        at_edge = ~inside & (((newton <= 0.0) & (lo == 0.0)) | ((newton >= 1.0) & (hi == 1.0))) & (s != edge)
        fallback = np.where(at_edge, edge, fallback)
    return np.where(busy, np.where(inside, newton, fallback), s), lo, hi


class _Segments:
    """The segments of the chains of u_d at one displacement: labels per owned node, and how the
    pieces at this rank's edges continue on the neighbouring ranks of the process line along d."""

    def __init__(self, lat: Lattice, d: int, h: np.ndarray, line):
        ax = lat.np_axis(d)
        length = lat.node_shape[ax]
        m = np.arange(length).reshape([-1 if q == ax else 1 for q in range(lat.dim)])
        closed_above = h[lat.upper(d)] > 0.0
        has_lo, has_hi = lat.proc_coords[d] > 0, lat.proc_coords[d] < lat.procs[d] - 1
        joined = closed_above & (m < length - 1)        # in one segment with the next node along d
        run = np.cumsum(~_shifted_down(joined, ax, False), axis=ax) - 1
        # The contacts that a segment holds whole, both ends moving (the energy's curvature): those
        # inside it, and those that continue it across a rank edge (counted at the lower node).
        self.whole_above = closed_above & ((m < length - 1) | has_hi)
        self.whole_below = _shifted_down(self.whole_above, ax, False)
        across = tuple(k for q, k in enumerate(lat.node_shape) if q != ax)
        chains = int(np.prod(across))
        chain = np.expand_dims(np.arange(chains).reshape(across), ax)
        self.label = chain * length + run
        self.count = chains * length
        self.flat = self.label.ravel()
        self.line = line
        below = np.take(h[lat.lower(d)], [0], axis=ax) > 0.0     # the contact below the first node closed
        if has_lo:
            np.put_along_axis(self.whole_below, np.zeros_like(np.take(run, [0], axis=ax)), below, axis=ax)
        runs = np.take(run, length - 1, axis=ax).ravel() + 1        # segments (pieces) per chain here
        if line is None:
            self.colour = self._colours(np.zeros(chains, dtype=np.int64), length)
            return
        # The pieces at the edges: the first and last segment of every chain on this rank.
        self.first = np.take(self.label, 0, axis=ax).ravel()
        self.last = np.take(self.label, length - 1, axis=ax).ravel()
        flags = np.stack([below.ravel() & has_lo, self.first == self.last, runs]).astype(np.int64)
        gathered = np.empty((line.Get_size(),) + flags.shape, dtype=np.int64)
        line.Allgather(flags, gathered)
        self.below, self.single = gathered[:, 0].astype(bool), gathered[:, 1].astype(bool)
        self.rank = line.Get_rank()
        # The number along the whole chain of this rank's first segment: the pieces below, less
        # those that continue a segment from the rank below them.
        before = gathered[:self.rank, 2].sum(axis=0) - gathered[1:self.rank + 1, 0].sum(axis=0)
        self.colour = self._colours(before, length)

    @staticmethod
    def _colours(before: np.ndarray, length: int) -> np.ndarray:
        """Per label: the parity of the segment's number along its chain (the same on every piece)."""
        return ((before[:, None] + np.arange(length)[None, :]) % 2).ravel().astype(bool)

    def sums(self, weights: np.ndarray) -> np.ndarray:
        return np.bincount(self.flat, weights=weights.ravel(), minlength=self.count)

    def merge(self, arrays: list[np.ndarray]) -> list[np.ndarray]:
        """Per-segment sums of this rank -> the sums over whole segments, pieces on other ranks of
        the process line included; every rank adds a segment's pieces in the same (rank) order."""
        if self.line is None:
            return arrays
        k = len(arrays)
        local = np.stack([a[self.first] for a in arrays] + [a[self.last] for a in arrays])
        gathered = np.empty((self.line.Get_size(),) + local.shape)
        self.line.Allgather(local, gathered)
        first, last = gathered[:, :k], gathered[:, k:]
        P = gathered.shape[0]
        # run_*[q]: the segment through q's first (last) piece summed from its lowest piece up to it.
        run_first, run_last = np.empty_like(first), np.empty_like(last)
        for q in range(P):
            run_first[q] = np.where(self.below[q], run_last[q - 1] + first[q], first[q]) if q else first[q]
            run_last[q] = np.where(self.single[q], run_first[q], last[q])
        # tot_*[q]: the whole segment, carried down from the piece where it ends.
        tot_first, tot_last = np.empty_like(first), np.empty_like(last)
        for q in reversed(range(P)):
            tot_last[q] = np.where(self.below[q + 1], tot_first[q + 1], run_last[q]) if q + 1 < P else run_last[q]
            tot_first[q] = np.where(self.single[q], tot_last[q], run_first[q])
        out = []
        for i, a in enumerate(arrays):
            b = a.copy()
            b[self.first] = tot_first[self.rank, i]
            b[self.last] = tot_last[self.rank, i]
            out.append(b)
        return out


class SegmentSearch:
    """The pre-check of the mechanics' line search (``SNESLineSearchSetPreCheck``) without shear."""

    def __init__(self, lat: Lattice, network: HertzNetwork, gradient: PETSc.Vec):
        self.lat, self.net, self.gradient = lat, network, gradient
        self.scale = lat.global_vec(lat.da_node)      # step length per node, for its halo
        self.trial = lat.global_vec(lat.da_node)
        self.lines = []
        for d in range(lat.dim):
            if lat.procs[d] == 1:
                self.lines.append(None)
                continue
            others = [c for e, c in enumerate(lat.proc_coords) if e != d]
            sizes = [p for e, p in enumerate(lat.procs) if e != d]
            color = int(np.ravel_multi_index(others, sizes)) if others else 0
            self.lines.append(lat.mpi.Split(color, lat.proc_coords[d]))

    def destroy(self) -> None:
        for vec in (self.scale, self.trial):
            vec.destroy()
        for line in self.lines:
            if line is not None:
                line.Free()
        self.lines = []

    def __call__(self, X: PETSc.Vec, Y: PETSc.Vec, *args) -> bool:
        """Scale the Newton direction ``Y`` (the step is X - lambda Y) segment by segment; returns
        whether it changed.  Collective."""
        net, lat, dim = self.net, self.lat, self.lat.dim
        slope = Y.dot(self.gradient)                   # -dW/dlambda at lambda = 0 [J]
        self.trial.waxpy(-1.0, Y, X)
        full, start = net.objectives(self.trial, X)      # one reduction for both
        if full - start <= -ARMIJO * slope:
            net.expect_trial(X, Y, self.trial, full)     # the line search's first trial is this one
            return False
        U, V = net.padded(X), net.padded(Y)
        h = net.springs(U)
        segs = [_Segments(lat, d, h[d], self.lines[d]) for d in range(dim)]
        g, y = lat.nodes(self.gradient), lat.nodes(Y)
        initial = [segs[d].merge([segs[d].sums(g[..., d] * y[..., d])])[0] for d in range(dim)]
        s = self._simultaneous(U, V, segs, initial)
        if not self._sufficient(X, Y, s, segs, start):
            s = self._coordinate_descent(X, Y, U, V, segs, initial, s, start)
        for d in range(dim):
            y[..., d] *= s[d][segs[d].label]
        return True

    def _simultaneous(self, U, V, segs, initial):
        """Every segment's step length at once, each with its neighbours where they are in the same
        iteration: few evaluations, and the minimum where segments do not close a gap together."""
        dim = self.lat.dim
        D, D2 = self._derivatives(U, V, segs, np.ones(U.shape))
        # The full step where it does not overshoot; no step where the direction does not descend.
        s = [np.where((D[d] > 0.0) & (initial[d] <= 0.0), 0.0, 1.0) for d in range(dim)]
        lo = [np.zeros_like(x) for x in s]
        hi = [np.ones_like(x) for x in s]
        done = [(D[d] <= WOLFE * initial[d]) | (initial[d] <= 0.0) for d in range(dim)]
        for _ in range(SIMULTANEOUS_ITERATIONS):
            if self.lat.mpi.allreduce(int(all(k.all() for k in done)), op=MPI.MIN):
                break
            for d in range(dim):
                s[d], lo[d], hi[d] = _newton_in_bracket(~done[d], D[d], D2[d], s[d], lo[d], hi[d])
            D, D2 = self._derivatives(U, V, segs, self._padded_scale(s, segs))
            done = [done[d] | (np.abs(D[d]) <= WOLFE * initial[d]) | (hi[d] - lo[d] <= 1e-9 * hi[d])
                    for d in range(dim)]
        return s

    def _change(self, X, Y, s, segs, start) -> tuple[float, float]:
        """The energy change [J] of the step along the direction scaled by ``s``, and its slope."""
        self._padded_scale(s, segs)
        self.trial.pointwiseMult(self.scale, Y)
        slope = self.trial.dot(self.gradient)
        self.trial.aypx(-1.0, X)
        return self.net.formObjective(None, self.trial) - start, slope

    def _sufficient(self, X, Y, s, segs, start) -> bool:
        """Whether the direction scaled by ``s`` lowers the energy by Armijo's fraction of its slope."""
        change, slope = self._change(X, Y, s, segs, start)
        return change <= -ARMIJO * slope

    def _coordinate_descent(self, X, Y, U, V, segs, initial, s, start):
        """The step lengths by descent in two colours from ``s`` (module docstring): where
        neighbouring segments closed a gap together and crushed it."""
        dim = self.lat.dim
        D, D2 = self._derivatives(U, V, segs, self._padded_scale(s, segs))
        colour, settled, before = False, 0, None
        busy, lo, hi = self._half_sweep(segs, colour, D, s, initial)
        fresh = True                   # this half-sweep has moved nothing yet
        for _ in range(DESCENT_ITERATIONS):
            if not self.lat.mpi.allreduce(int(any(b.any() for b in busy)), op=MPI.MAX):
                # This colour is settled; the slopes just computed start the other one.  Two
                # colours settled in a row, and every segment is at its minimum.
                settled = settled + 1 if fresh else 1
                if settled == 2:
                    break
                if colour:
                    # A sweep of both colours done: enough once the step passes Armijo and the
                    # sweep lowered W by under 1 % of what the descent has (the rest is slow
                    # Gauss-Seidel along runs of floating segments, and Newton corrects it).
                    change, slope = self._change(X, Y, s, segs, start)
                    if change <= -ARMIJO * slope and before is not None and before - change <= SWEEP_GAIN * abs(change):
                        break
                    before = change
                colour = not colour
                busy, lo, hi = self._half_sweep(segs, colour, D, s, initial)
                fresh = True
                continue
            fresh = False
            for d in range(dim):
                s[d], lo[d], hi[d] = _newton_in_bracket(busy[d], D[d], D2[d], s[d], lo[d], hi[d], to_edge=True)
            D, D2 = self._derivatives(U, V, segs, self._padded_scale(s, segs))
            for d in range(dim):
                busy[d] = busy[d] & ~self._found(D[d], s[d], initial[d]) & (hi[d] - lo[d] > 1e-9 * hi[d])
        return s

    @staticmethod
    def _found(D, s, initial):
        """Per segment: its step length is the minimum along the direction, neighbours held (within
        the Wolfe tolerance, or at an edge of [0, 1] that the slope points out of)."""
        return (np.abs(D) <= WOLFE * np.abs(initial)) | ((s == 1.0) & (D <= 0.0)) | ((s == 0.0) & (D >= 0.0))

    def _half_sweep(self, segs, colour, D, s, initial):
        """The start of a half-sweep: per axis, the segments of ``colour`` whose step length is not
        yet the minimum, and their brackets, the whole of [0, 1]."""
        busy = [(segs[d].colour == colour) & ~self._found(D[d], s[d], initial[d]) for d in range(self.lat.dim)]
        return busy, [np.zeros_like(x) for x in s], [np.ones_like(x) for x in s]

    def _padded_scale(self, s, segs):
        """The step length per node and component, padded with the neighbouring ranks' halo."""
        nodal = self.lat.nodes(self.scale)
        for d in range(self.lat.dim):
            nodal[..., d] = s[d][segs[d].label]
        return self.lat.padded(self.lat.da_node, self.scale, fill=1.0)

    def _derivatives(self, U, V, segs, S):
        first, second = self.net.segment_derivatives(U, V, segs, S)
        out1, out2 = [], []
        for d, seg in enumerate(segs):
            a, b = seg.merge([seg.sums(first[d]), seg.sums(second[d])])
            out1.append(a)
            out2.append(b)
        return out1, out2
