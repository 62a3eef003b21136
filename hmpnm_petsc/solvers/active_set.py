"""The active-set search of one step's pressure solve: which interface throats are open
(docs/model.md section 3).

Each iteration solves the pressure system (pressure_system.py, pressure_ksp.py) with the current
set and opens exactly the interface throats whose driving force ``orient (p_lo - p_hi) - Pc`` is
positive, until the set reproduces itself.  Inexact active set: while the set is being found only
the signs of the driving forces matter, so those solves stop at a loose tolerance
(``solver.flow_inexact_rtol``), which tightens by ``solver.flow_inexact_factor`` with each loose
solve of the step: the first solve after the step's fills only has to find the coarse shape of the
change, and the later ones settle the throats whose driving forces are the smallest, which the
first one's error would flip (docs/model.md section 3).  Once a set reproduces itself it is
re-solved (same matrix, warm start) at the full tolerance and checked again.  A set that the
full-tolerance solve changes goes back to loose solves, at the tolerance the step's loose solves
had reached (the changes are then a few throats, cheap to settle), and a loose set that
recurs is a cycle: its union is solved at the full tolerance at once (a throat at the kink of
max(0, .) toggles for ever).  A cycle among full-tolerance sets is ended the same way.

Synchronisations: once the front has left the inlet block (no interface throat touches an inlet
pore on any rank, flow.py), a solve's comparison of sets is its one reduction.  The driving forces
then do not depend on P_in, so its shares are summed in that comparison; and the super-node's
external throats conduct alike in every set of the step, so one reduction of them, shared with
the check that the guess opens a throat, serves every assembly of the step.  Before breakthrough
a full-tolerance comparison also sums the inflows of the set it compares, so that the set it
accepts needs no reduction of its inflows afterwards, and for the batched step it is an allgather
that also carries each rank's filling pores (invasion.filling_share), so that the step's gather of
fill times is spared.  P_in and the external throats are sums
of one rank's number and zeros.  The inflows are summed by the same packed operation as on their
own (grid/reductions.py); whole runs gave the same numbers as with separate reductions, on 2 and
3 ranks (docs/performance-notes.md).  Where the comparison is an allgather, every rank sums them
exactly rounded instead (Reductions.gathered): on 1 and 2 ranks the same number, on more it may
differ from the packed operation's in the last digit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from ..core.errors import SolverError
from .pressure_system import EV_ASSEMBLY

#: Loose solves of one step before the search goes on at the full tolerance only.
MAX_LOOSE_SOLVES = 10


@dataclass
class ConvergedSet:
    """The outcome of a search: the open set ``open_`` (one padded mask per axis), the padded
    pressure ``p`` [Pa] and ``p_in`` of its last, full-tolerance solve, the driving forces
    ``drive`` [Pa] there, and what it cost."""
    open_: tuple
    p: np.ndarray
    p_in: float
    drive: tuple
    iterations: int                 #: pressure solves
    ksp_iterations: int
    cycled: bool                    #: ended by the union of a cycle of sets
    rebuilt: bool                   #: the first full-tolerance solve rebuilt the preconditioner
    policy_its: int                 #: its CG iterations (the rebuild policy compares these)
    #: (owned inflows [m^3/s], their global sum) of the set found, where the last comparison summed
    #: them (``inflow_of``); else None
    inflow: tuple | None = None
    #: every rank's ``filling_of`` of those inflows, gathered by the same comparison; else None
    filling: list | None = None


class ActiveSetSearch:
    """One search on the pressure problem of ``flow`` (a PressureSolver) for this step's throat
    classes ``th``, boundary (``dirichlet``, ``value0``) and warm start ``p_guess``;
    ``driving(p)`` gives the driving force of every interface throat at the padded pressure p.
    ``inflow_of(open_, drive)``, where given, gives this rank's inflows of a set at its driving
    forces: each full-tolerance comparison then sums them too, so that the set it accepts comes
    with their total and the caller needs no reduction of its own for it.  ``filling_of(inflow)``,
    where given with it, gives what every rank needs of this rank's inflows (the batched step's
    filling pores): such a comparison is then an allgather that carries it, and the set accepted
    comes with every rank's."""

    def __init__(self, flow, step: int, th, dirichlet, value0, p_guess, driving, inlet_free=False, inflow_of=None,
                 filling_of=None):
        self.flow, self.lat, self.step = flow, flow.lat, step
        self.inflow_of = inflow_of
        self.filling_of = filling_of if inflow_of is not None else None
        self._payload = self._every = None
        self.th, self.dirichlet, self.value0, self.p_guess, self.driving = th, dirichlet, value0, p_guess, driving
        # No interface throat touches an inlet pore on any rank (see the module's docstring): P_in
        # can wait for the comparison's reduction (but the monitor prints it before that), and the
        # external throats, once reduced, serve every assembly of the step.
        self.inlet_free = bool(inlet_free)
        self.defer_p_in = self.inlet_free and not flow.monitor
        self.system = flow.system
        self._ext = None                 # the reduced external throats (inlet_free)
        self.loose = flow.cfg.solver.flow_inexact_rtol         # the step's first loose solve's rtol
        self.factor = flow.cfg.solver.flow_inexact_factor      # ... and each later one's, relative to the one before
        self.tight = not self.loose > 0             # solve to the full tolerance
        self.assemble = True                        # the set changed since the last assembly
        self.n_loose = 0
        self.history, self.loose_history = [], []   # owned bits of the sets seen, per tolerance
        self.cycled = False
        self.ksp_its = 0
        self.setups = flow.solver.pc_setups
        self.first_tight, self.rebuilt = None, False

    def run(self, open_: tuple, breakthrough: bool) -> ConvergedSet:
        """Search from the guess ``open_``; ``breakthrough``: a full pore touches the outlet."""
        lat = self.lat
        some_open = None        # whether open_ opens a throat on some rank, where already known
        for it in range(1, self.flow.cfg.solver.max_active_set_iterations + 1):
            if not breakthrough:
                if some_open is None:
                    local = owned_bits(lat, open_).any()
                    if self.inlet_free:          # with the external throats, in one reduction
                        self._ext, flag = lat.combined(sums=self._ext_share(open_), maxima=[local])
                        some_open = bool(flag[0])
                    else:
                        some_open = lat.any(local)
                if not some_open:
                    # Before breakthrough the inlet reaches the outlet only through interface throats.
                    open_ = open_weakest(lat, self.th, self.step)
                    self.assemble = True
            deferred = self.defer_p_in and not self.cycled     # a comparison follows this solve
            p, p_in, its = self._solve(open_, deferred)
            drive = self.driving(p)
            new = tuple(f > 0 for f in drive)
            done = self.cycled
            inflow = None
            if not done:
                cur, same = owned_bits(lat, new), owned_bits(lat, open_)
                self._monitor(it, its, p_in, cur, same)
                self._sums = [p_in] if deferred else []        # summed with the comparison
                if self.tight and self.inflow_of is not None:
                    # The inflows of this set, in case the comparison accepts it.
                    inflow = self.inflow_of(open_, drive)
                    self._sums.append(inflow.sum())
                    if self.filling_of is not None:
                        self._payload = self.filling_of(inflow)
                nxt = self._after_loose(cur, same, new, open_) if not self.tight else self._after_tight(cur, same, new)
                done = nxt is None
                if inflow is not None:
                    inflow = (inflow, float(self._summed[len(self._sums) - 1]))
                if deferred:
                    p_in = float(self._summed[0])
                    self.system.set_p_in(p_in)
                    p[lat.inlet] = p_in          # the padded block's inlet pores, halo included
            if done:
                policy = self.first_tight if self.first_tight is not None else its
                return ConvergedSet(open_, p, p_in, drive, it, self.ksp_its, self.cycled, self.rebuilt, policy,
                                    inflow, self._every if inflow is not None else None)
            open_, some_open = nxt, self.next_open
        raise SolverError("flow active set", self.step, "DIVERGED_ITS",
                          f"no stable set of open interface throats after {it} iterations")

    def _solve(self, open_, deferred: bool):
        """One pressure solve with the set ``open_``: (padded p [Pa], P_in [Pa], CG iterations);
        ``deferred``: P_in is this rank's share instead, and the inlet pores of p hold the KSP's
        values (the caller sets them once the shares are summed)."""
        flow, lat = self.flow, self.lat
        if self.assemble:
            if self.inlet_free and self._ext is None:
                self._ext, _ = lat.combined(sums=self._ext_share(open_))
            with EV_ASSEMBLY:
                flow.system.assemble(self.th, open_, self.dirichlet, self.value0, self.p_guess, self._ext)
        its = flow.solver.solve(flow.system.b, flow.system.x, self.tight, self._loose_rtol())
        self.ksp_its += its
        if self.tight and self.first_tight is None:
            # The policy compares like with like: a retried solve counts its last attempt only.
            self.first_tight, self.rebuilt = flow.solver.last_its, flow.solver.pc_setups > self.setups
        if deferred:
            p_in = flow.system.p_in_share(self.dirichlet, self.value0)
        else:
            p_in = flow.system.p_in(self.dirichlet, self.value0)
        return lat.padded(lat.da_pore, flow.system.x), p_in, its

    def _loose_rtol(self) -> float:
        """The relative tolerance of the next loose solve: the first one's, tightened by the factor
        once for every loose solve of the step before it, but never tighter than the full one."""
        return max(self.loose * self.factor ** self.n_loose, self.flow.solver.rtol)

    def _ext_share(self, open_):
        return self.system.ext_share(self.th, open_, self.dirichlet)

    def _after_loose(self, cur, same, new, open_):
        """The next set after a loose solve that gave the set ``new`` (owned bits ``cur``) from
        ``open_`` (``same``)."""
        lat = self.lat
        self.n_loose += 1
        eq = self._compare(cur, same, self.loose_history)
        self.tight = bool(eq[0]) or self.n_loose >= MAX_LOOSE_SOLVES
        if eq[0]:
            self.assemble = False          # the same matrix, now solved to the full tolerance
            self.next_open = True
            return open_
        if eq[1:].any():
            # A loose cycle: solve the union of its sets at the full tolerance.
            first = int(np.argmax(eq[1:]))
            self.tight, self.assemble = True, True
            self.next_open = True
            return union(lat, new, self.loose_history[first:], self.th)
        self.loose_history.append(same)
        self.assemble = True
        return new

    def _after_tight(self, cur, same, new):
        """The next set after a full-tolerance solve, or None: the set reproduced itself."""
        lat = self.lat
        eq = self._compare(cur, same, self.history)
        if eq[0]:
            return None
        self.history.append(same)
        self.assemble = True
        if eq[1:].any():
            # Cycle: solve once more with the union of the sets in the cycle (docs/model.md section 3).
            first = int(np.argmax(eq[1:]))
            self.cycled = True
            self.next_open = True
            return union(lat, new, self.history[first:], self.th)
        if self.loose > 0 and self.n_loose < MAX_LOOSE_SOLVES:
            self.tight, self.loose_history = False, []     # settle the few remaining changes loosely
        return new

    def _compare(self, cur, same, history) -> np.ndarray:
        """Whether the set just found (owned bits ``cur``) equals the one solved (``same``) and each
        set of ``history``, on every rank; one reduction, which also tells whether the set found
        opens a throat on some rank (``self.next_open``, the check before the next solve when the
        set found is the next one).  A set that is ``same`` or a union with sets of ``history``
        opens one before breakthrough: every set solved then did."""
        equal = [np.array_equal(cur, same)] + [np.array_equal(cur, h) for h in history]
        # All ranks equal: the largest of the negated flags is -1.  The sums are the caller's (run()).
        maxima = [-float(e) for e in equal] + [cur.any()]
        if self._payload is not None:
            self._summed, out, self._every = self.lat.gathered(self._payload, sums=self._sums, maxima=maxima)
            self._payload = None
        else:
            self._summed, out = self.lat.combined(sums=self._sums, maxima=maxima)
            self._every = None
        self.next_open = bool(out[-1])
        return out[:-1] < 0

    def _monitor(self, it, its, p_in, cur, same) -> None:
        """-flow_active_set_monitor: one line per solve whose set changes, PETSc-style."""
        if not self.flow.monitor:
            return
        lat = self.lat
        opened, closed = lat.isum((cur & ~same).sum()), lat.isum((~cur & same).sum())
        tolerance = "full tolerance" if self.tight else f"loose tolerance {self._loose_rtol():.1e}"
        PETSc.Sys.Print(f"  flow active set step {self.step} solve {it} ({tolerance}): {its} CG its, P_in {p_in:.10g} "
                        f"Pa, {lat.isum(same.sum())} open, {opened} to open, {closed} to close", comm=lat.comm)


# ---------------------------------------------------------------- sets of open throats
def owned_bits(lat, open_) -> np.ndarray:
    """The owned throats' flags (the throat on each owned pore's upper faces), axis after axis."""
    return np.concatenate([open_[d][lat.face_hi(d)].ravel() for d in range(lat.dim)])


def union(lat, new, sets, th) -> tuple:
    """The set ``new`` joined with the owned bits of ``sets``, as padded masks."""
    bits = owned_bits(lat, new)
    for h in sets:
        bits = bits | h
    # The halo copies must agree with their owners: rebuild them by a ghost exchange of the bits.
    size = int(np.prod(lat.shape))
    return exchange_open(lat, [bits[d * size:(d + 1) * size].reshape(lat.shape) for d in range(lat.dim)], th)


def exchange_open(lat, owned, th) -> tuple:
    """Padded open masks from the owned ones (halo from the owners), interface throats only."""
    pad = lat.padded_array(lat.da_throat, np.stack(owned, axis=-1).astype(float)) > 0.5
    return tuple(pad[lat.lower(d) + (d,)] & (th.orient[d] != 0) for d in range(lat.dim))


def open_weakest(lat, th, step: int) -> tuple:
    """Open the untrapped interface throat of lowest entry pressure (no open throat: every full
    pore sits at P_in, every non-full one at 0, so the first to open is the one of lowest Pc)."""
    pc = np.concatenate([np.where(th.orient[d] != 0, th.pc[d], np.inf)[lat.face_hi(d)].ravel()
                         for d in range(lat.dim)])
    ids = np.concatenate([lat.owned(lat.throat_id[d]).ravel() for d in range(lat.dim)])
    k = int(np.argmin(pc)) if pc.size else 0
    best, tid = lat.minloc(pc[k] if pc.size else np.inf, ids[k] if pc.size else -1)
    if not np.isfinite(best):
        raise SolverError("flow active set", step, "no untrapped interface throat",
                          "the invading cluster is sealed off from the outlet")
    return tuple((lat.throat_id[d][lat.lower(d)] == tid) & (th.orient[d] != 0) for d in range(lat.dim))
