"""Flow: throat classes and conductances, and the pressure solve of a step with its interface inflows.

docs/model.md sections 2-3.  All per-throat arrays here live on the *padded* owned block (see
lattice.py): for each lattice axis d, an array with one entry less than the padded block along d,
entry ``m`` joining padded cells ``m`` and ``m + 1`` (its lower and upper cell).  Throats in the halo
are computed redundantly from ghost values by both ranks that see them, with the same
floating-point operations, so every rank holds the same value for a shared throat and no reverse
scatter is needed.

The pressure problem for a fixed set of open interface throats (the active set) is assembled by
pressure_system.PressureSystem (fixed pattern, inlet super-node) and solved by
pressure_ksp.PressureKSP (CG with a kept preconditioner); active_set.ActiveSetSearch updates the
active set from the sign of the interface driving force until it is stable.  The pore-scale laws
are in physics/pore_scale.py.

Tolerances: the KSP residual is the unpreconditioned mass-balance residual in m^3/s, converged to
``flow_rtol`` relative and ``flow_atol * q`` absolute.  The interface inflows are then rescaled to
sum exactly to q (minus the invading fluid produced through full outlet pores, after breakthrough),
and the factor is reported as the series ``flux_rescale`` (it stays within ~1e-11 of 1).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from ..core.config import Config
from ..core.errors import SolverError
from ..grid.lattice import Lattice
from ..physics.invasion import filling_share
from ..physics.pore_scale import conductance, effective_viscosity, entry_pressure
from .active_set import ActiveSetSearch
from .pressure_ksp import PressureKSP, resolve_pc  # noqa: F401  (resolve_pc: part of this module's API)
from .pressure_system import EV_ASSEMBLY, PressureSystem


# ---------------------------------------------------------------- throat classification
@dataclass
class Throats:
    """Per-step throat data on the padded block, one array per lattice axis in each tuple.

    ``orient`` is +1 for an interface throat whose lower cell is full, -1 if the upper cell is full,
    0 otherwise; ``g_on`` is the conductance of throats that conduct whatever the active set (not
    touching a trapped pore, not an interface); interface throats conduct ``g`` when open.
    """
    g: tuple
    pc: tuple
    orient: tuple
    g_on: tuple


def classify_throats(cfg: Config, lat: Lattice, s: np.ndarray, trapped: np.ndarray, radii) -> Throats:
    """Conductances and classes of the throats of the padded block.

    ``s``, ``trapped`` are padded pore arrays; ``radii[d]`` the padded array of the radius of the
    throat on the upper face along axis d of each cell (0 where the throat does not exist).
    """
    fl = cfg.fluids
    full = s >= 1.0
    out = {"g": [], "pc": [], "orient": [], "g_on": []}
    for d in range(lat.dim):
        lo, hi = lat.lower(d), lat.upper(d)
        r = radii[d][lo]
        exists = r > 0
        g = np.where(exists, conductance(r, effective_viscosity(s[lo], s[hi], fl.mu_in, fl.mu_def), cfg.a), 0.0)
        pc = entry_pressure(r, fl.ift)
        blocked = trapped[lo] | trapped[hi]
        orient = np.zeros(r.shape, dtype=np.int8)
        orient[exists & full[lo] & ~full[hi] & ~blocked] = 1
        orient[exists & full[hi] & ~full[lo] & ~blocked] = -1
        g_on = np.where(~blocked & (orient == 0), g, 0.0)
        for key, value in (("g", g), ("pc", pc), ("orient", orient), ("g_on", g_on)):
            out[key].append(value)
    return Throats(**{k: tuple(v) for k, v in out.items()})


@dataclass
class FlowResult:
    """Outcome of one pressure solve.  ``p`` is padded [Pa]; ``inflow`` the owned invading inflow
    I_j [m^3/s] into each non-full pore (zero elsewhere), rescaled to sum to q; ``open_`` the open
    interface throats (one padded mask per axis)."""
    p: np.ndarray
    p_in: float
    inflow: np.ndarray
    open_: tuple
    ksp_iterations: int
    active_set_iterations: int
    flux_rescale: float
    cycled: bool
    production: float = 0.0       #: invading outflow through full outlet pores [m^3/s]
    pc_setups: int = 0            #: preconditioner set-ups in this solve
    #: every rank's invasion.filling_share of the inflows before their rescaling, gathered with the
    #: search's last comparison (solve's ``gather_filling``), or None where it was not
    filling: list | None = None


class PressureSolver:
    """The pressure of a step: active-set iteration over the interface throats, each iteration a
    linear solve of the pressure system with the kept KSP."""

    def __init__(self, lat: Lattice, cfg: Config):
        self.lat, self.cfg = lat, cfg
        self.system = PressureSystem(lat, cfg)
        try:
            self.solver = PressureKSP(lat.comm, cfg, self.system.pattern, lat.n_pores)
        except BaseException:        # a bad -flow_ option: nothing of this solver outlives it
            self.system.destroy()
            raise
        #: -flow_active_set_monitor: one line per active-set iteration (its set changes), PETSc-style
        self.monitor = PETSc.Options().getBool("flow_active_set_monitor", False)
        self._last_full = None                    # padded full mask of the previous solve
        # No interface throat has touched an inlet pore since the last solve that reduced the
        # step's flags: true from then on (see solve()), so that the flag needs no reduction.
        self._inlet_left = False
        self.step = 0

    # The parts other modules and scripts reach through the solver.
    pattern = property(lambda self: self.system.pattern)
    mat = property(lambda self: self.system.mat)
    x = property(lambda self: self.system.x)
    b = property(lambda self: self.system.b)
    ksp = property(lambda self: self.solver.ksp)
    pc_type = property(lambda self: self.solver.pc_type)
    pc_setups = property(lambda self: self.solver.pc_setups)
    options = property(lambda self: self.solver.options)

    def destroy(self) -> None:
        self.solver.destroy()
        self.system.destroy()

    def reset_preconditioner(self) -> None:
        """Start over with a new KSP and no memory of earlier steps."""
        self.solver.reset()
        self._last_full = None
        self._inlet_left = False

    # ------------------------------------------------------------ what the next solve remembers
    def memory(self) -> dict:
        """Everything besides the state that the next step's solve depends on: the KSP's memory
        (pressure_ksp.py) and the full pores of the previous solve (the open-set guess).  A
        checkpoint stores it, so that a restart continues bit for bit; nothing here changes when a
        checkpoint is written."""
        return dict(self.solver.memory(), last_full=self._last_full)

    def restore_memory(self, memory: dict) -> None:
        """Continue as a solver with ``memory`` would (after a restart, or after a failed step)."""
        self.solver.restore_memory(memory)
        self._last_full = memory["last_full"]

    # ------------------------------------------------------------ the step's pressure problem
    def solve(self, step: int, s, trapped, frozen_p, radii, p_guess, known=None, gather_filling=False) -> FlowResult:
        """Pressure, P_in and interface inflows for the padded state arrays of this step.

        ``radii`` holds the padded throat radii per axis; ``frozen_p`` (padded) the pressure of
        trapped pores; ``p_guess`` (padded) the previous pressure, used to guess the open
        interface throats.  ``known``: ``(filled, breakthrough)`` where the caller knows them on
        every rank alike (the last step filled a pore; whether a full pore is at the outlet),
        else None.  ``gather_filling``: the caller needs every rank's filling pores (the batched
        step); before breakthrough the search's last comparison gathers them (FlowResult.filling),
        unless a cycle's union ended the search.
        """
        self.step = self.solver.step = step
        lat, cfg = self.lat, self.cfg
        dim = lat.dim
        q = cfg.injection.rate
        setups = self.solver.pc_setups
        with EV_ASSEMBLY:
            th = classify_throats(cfg, lat, s, trapped, radii)
        dirichlet = lat.outlet | trapped
        value0 = np.where(trapped, frozen_p, 0.0)

        def driving(p):
            return tuple(np.where(th.orient[d] != 0,
                                  th.orient[d] * (p[lat.lower(d)] - p[lat.upper(d)]) - th.pc[d], -np.inf)
                         for d in range(dim))

        full = s >= 1.0
        last = self._last_full
        new = full & ~last if last is not None else np.zeros_like(full)
        # Three flags in one reduction: did a pore fill since the last solve, has the invader
        # reached the outlet, and does an interface throat touch an inlet pore (if none does, the
        # driving forces do not depend on P_in: active_set.py).
        # Once no interface throat touches an inlet pore, none does again: the inlet pores stay
        # full, a pore next to them only fills or is trapped, and a throat that exists keeps a
        # radius >= r_min.  With the other two flags known, the reduction is then spared.
        if known is not None and self._inlet_left:
            (filled, breakthrough), inlet_touched = known, False
        else:
            at_inlet = any((lat.inlet[lat.lower(d)] | lat.inlet[lat.upper(d)])[th.orient[d] != 0].any()
                           for d in range(dim))
            _, (filled, breakthrough, inlet_touched) = lat.combined(
                maxima=[lat.owned(new).any(), (lat.outlet & full).any(), at_inlet])
            self._inlet_left = not inlet_touched
        open_ = tuple(f > 0 for f in driving(self._predict(p_guess, new) if filled else p_guess))
        self._last_full = full
        owned_s = lat.owned(s)
        search = ActiveSetSearch(self, step, th, dirichlet, value0, p_guess, driving, inlet_free=not inlet_touched,
                                 inflow_of=None if breakthrough else (lambda o, f: self._inflow(th, o, f)),
                                 filling_of=(lambda inflow: filling_share(lat, owned_s, inflow)) if gather_filling
                                 else None)
        found = search.run(open_, breakthrough=bool(breakthrough))
        open_, p, p_in, drive = found.open_, found.p, found.p_in, found.drive

        self.system.forget()
        self.solver.schedule_rebuild(found.rebuilt, found.policy_its)
        if found.inflow is not None:
            # Before breakthrough the search's last comparison has summed the converged set's
            # inflows already, and nothing leaves through the outlet.
            inflow, total = found.inflow
            produced = 0.0
        else:
            inflow = self._inflow(th, open_, drive)
            # The total inflow and the production in one reduction.
            (total, produced), _ = lat.combined(
                sums=[inflow.sum(), self._production(th, p, full) if breakthrough else 0.0])
        if total > 0:
            rescale = (q - produced) / total
        elif produced > 0:
            rescale = 1.0          # after breakthrough all injected fluid may leave through the outlet
        else:
            raise SolverError("flow active set", step, "no invading inflow", f"total {total:.3e}")
        return FlowResult(p=p, p_in=float(p_in), inflow=inflow * rescale, open_=open_,
                          ksp_iterations=found.ksp_iterations, active_set_iterations=found.iterations,
                          flux_rescale=rescale, cycled=found.cycled, production=produced,
                          pc_setups=self.solver.pc_setups - setups, filling=found.filling)

    def _inflow(self, th, open_, drive) -> np.ndarray:
        """Owned interface inflows [m^3/s] into non-full pores through the open throats ``open_`` at
        the driving forces ``drive`` (one-sided: max(0, .)), summed per axis over the lower then the
        upper face; not yet rescaled."""
        lat = self.lat
        inflow = None
        for d in range(lat.dim):
            f = np.where(open_[d], th.g[d] * np.maximum(drive[d], 0.0), 0.0)
            lo, hi = lat.face_lo(d), lat.face_hi(d)
            for term in (np.where(th.orient[d][lo] == 1, f[lo], 0.0), np.where(th.orient[d][hi] == -1, f[hi], 0.0)):
                inflow = term if inflow is None else inflow + term
        return inflow

    def _production(self, th, p, full):
        """This rank's share of the invading fluid leaving through full outlet pores [m^3/s] (after
        breakthrough, when a run goes on past percolation): flux of full-full throats into a full
        outlet pore."""
        lat = self.lat
        out = lat.outlet & full
        local = None
        for d in range(lat.dim):
            lo, hi = lat.lower(d), lat.upper(d)
            qd = th.g_on[d] * (p[lo] - p[hi])          # lower -> upper cell
            ff = full[lo] & full[hi]
            sink = np.where(out[hi] & ~out[lo], qd, 0.0) - np.where(out[lo] & ~out[hi], qd, 0.0)
            part = np.where(ff, sink, 0.0)[lat.face_hi(d)].sum()    # each throat by its lower cell's owner
            local = part if local is None else local + part
        return local

    # ------------------------------------------------------------ helpers
    def _predict(self, p_guess, new):
        """Pressure for guessing the open set: the previous solution, except that a pore filled
        since the previous solve takes the highest pressure of its full neighbours.  Once full it
        is joined to them by a throat without capillary barrier, so its pressure rises to theirs;
        guessed with its old, lower pressure its new interface throats looked closed, which cost
        one more active-set solve in most event steps (N = 128: 3.78 -> 2.79 solves per step).
        ``new``: the padded mask of the pores filled since then (some on some rank); collective."""
        lat = self.lat
        up = np.where(self._last_full, p_guess, -np.inf)
        nb = np.full(p_guess.shape, -np.inf)
        for d in range(lat.dim):
            lo, hi = lat.lower(d), lat.upper(d)
            np.maximum(nb[hi], up[lo], out=nb[hi])
            np.maximum(nb[lo], up[hi], out=nb[lo])
        pred = np.where(new & np.isfinite(nb), nb, p_guess)
        # The halo cells lack some neighbours here: take their values from their owners, so that
        # every rank guesses a shared throat alike.
        return lat.padded_array(lat.da_pore, lat.owned(pred))
