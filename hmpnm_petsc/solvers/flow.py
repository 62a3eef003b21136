"""Flow: conductances, interface throats, and the active-set iteration of the pressure solve.

docs/model.md sections 2-3.  All per-throat arrays here live on the *padded* owned block (see
lattice.py): for each lattice axis d, an array with one entry less than the padded block along d,
entry ``m`` joining padded cells ``m`` and ``m + 1`` (its lower and upper cell).  Throats in the halo
are computed redundantly from ghost values by both ranks that see them, with the same
floating-point operations, so every rank holds the same value for a shared throat and no reverse
scatter is needed.

The pressure problem for a fixed set of open interface throats (the active set) is assembled by
pressure_system.PressureSystem (fixed pattern, inlet super-node) and solved by
pressure_ksp.PressureKSP (CG with a kept preconditioner).  :class:`PressureSolver` here updates the
active set from the sign of the interface driving force until it is stable.

Tolerances: the KSP residual is the unpreconditioned mass-balance residual in m^3/s, converged to
``flow_rtol`` relative and ``flow_atol * q`` absolute.  The interface inflows are then rescaled to
sum exactly to q (minus the invading fluid produced through full outlet pores, after breakthrough),
and the factor is reported as the series ``flux_rescale`` (it stays within ~1e-11 of 1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from ..core.config import Config
from ..core.errors import SolverError
from ..grid.lattice import Lattice
from .pressure_ksp import PressureKSP, resolve_pc  # noqa: F401  (resolve_pc: part of this module's API)
from .pressure_system import PressureSystem

_EV_ASSEMBLY = PETSc.Log.Event("hmpnm.flow.assembly")


# ---------------------------------------------------------------- pore-scale models (pure functions)
def effective_viscosity(s_i, s_j, mu_in: float, mu_def: float):
    """mu_eff = S_bar mu_in + (1 - S_bar) mu_def [Pa s], S_bar the mean saturation of the two pores."""
    s_bar = 0.5 * (s_i + s_j)
    return s_bar * mu_in + (1.0 - s_bar) * mu_def


def conductance(r, mu_eff, a: float):
    """Hydraulic conductance g = pi r^4 / (16 a mu_eff) [m^3/(s Pa)] of a tube of radius r, length 2a."""
    return math.pi * np.asarray(r) ** 4 / (16.0 * a * mu_eff)


def entry_pressure(r, sigma: float):
    """Capillary entry pressure Pc = 2 sigma / r [Pa] (Young-Laplace, wettability ignored); inf at r = 0."""
    r = np.asarray(r, dtype=float)
    with np.errstate(divide="ignore"):
        return np.where(r > 0, 2.0 * sigma / np.where(r > 0, r, 1.0), np.inf)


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


class PressureSolver:
    """The pressure of a step: active-set iteration over the interface throats, each iteration a
    linear solve of the pressure system with the kept KSP."""

    def __init__(self, lat: Lattice, cfg: Config):
        self.lat, self.cfg = lat, cfg
        self.system = PressureSystem(lat, cfg)
        self.solver = PressureKSP(lat.comm, cfg, self.system.pattern, lat.n_pores)
        #: -flow_active_set_monitor: one line per active-set iteration (its set changes), PETSc-style
        self.monitor = PETSc.Options().getBool("flow_active_set_monitor", False)
        self._last_full = None                    # padded full mask of the previous solve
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
    def solve(self, step: int, s, trapped, frozen_p, radii, p_guess) -> FlowResult:
        """Pressure, P_in and interface inflows for the padded state arrays of this step.

        ``radii`` holds the padded throat radii per axis; ``frozen_p`` (padded) the pressure of
        trapped pores; ``p_guess`` (padded) the previous pressure, used to guess the open
        interface throats.
        """
        self.step = self.solver.step = step
        lat, cfg = self.lat, self.cfg
        dim = lat.dim
        q = cfg.injection.rate
        setups = self.solver.pc_setups
        with _EV_ASSEMBLY:
            th = classify_throats(cfg, lat, s, trapped, radii)
        dirichlet = lat.outlet | trapped
        value0 = np.where(trapped, frozen_p, 0.0)

        def driving(p):
            return tuple(np.where(th.orient[d] != 0,
                                  th.orient[d] * (p[lat.lower(d)] - p[lat.upper(d)]) - th.pc[d], -np.inf)
                         for d in range(dim))

        full = s >= 1.0
        drive = driving(self._predict(p_guess, full))
        open_ = tuple(f > 0 for f in drive)
        self._last_full = full
        first_tight, rebuilt = None, False
        history, loose_history = [], []
        ksp_its, cycled = 0, False
        # Inexact active set: while the set is being found only the signs of the driving forces
        # matter, so those solves stop at a loose tolerance; once a set reproduces itself it is
        # re-solved (same matrix, warm start) at the full tolerance and checked again.  A set that
        # the full-tolerance solve changes goes back to loose solves (the changes are then a few
        # throats, cheap to settle), and a loose set that recurs is a cycle: its union is solved
        # at the full tolerance at once (a throat at the kink of max(0, .) toggles for ever).
        loose = cfg.solver.flow_inexact_rtol
        tight, assemble, n_loose = not loose > 0, True, 0
        breakthrough = lat.any((lat.outlet & full).any())
        for it in range(1, cfg.solver.max_active_set_iterations + 1):
            if not breakthrough and not lat.any(self._owned_bits(open_).any()):
                # Before breakthrough the inlet reaches the outlet only through interface throats.
                open_ = self._open_weakest(th)
                assemble = True
            if assemble:
                with _EV_ASSEMBLY:
                    self.system.assemble(th, open_, dirichlet, value0, p_guess)
            its = self.solver.solve(self.system.b, self.system.x, tight, loose)
            ksp_its += its
            if tight and first_tight is None:
                # The policy compares like with like: a retried solve counts its last attempt only.
                first_tight, rebuilt = self.solver.last_its, self.solver.pc_setups > setups
            p_in = self.system.p_in(dirichlet, value0)
            p = lat.padded(lat.da_pore, self.system.x)
            drive = driving(p)
            new = tuple(f > 0 for f in drive)
            if cycled:
                break
            cur = self._owned_bits(new)
            same = self._owned_bits(open_)
            if self.monitor:
                opened, closed = lat.isum((cur & ~same).sum()), lat.isum((~cur & same).sum())
                PETSc.Sys.Print(f"  flow active set step {step} solve {it} ({'full' if tight else 'loose'} "
                                f"tolerance): {its} CG its, P_in {p_in:.10g} Pa, {lat.isum(same.sum())} open, "
                                f"{opened} to open, {closed} to close", comm=lat.comm)
            if not tight:
                n_loose += 1
                eq = lat.all_of(np.array([np.array_equal(cur, same)]
                                         + [np.array_equal(cur, h) for h in loose_history]))
                tight = bool(eq[0]) or n_loose >= 10
                if eq[0]:
                    assemble = False          # the same matrix, now solved to the full tolerance
                elif eq[1:].any():
                    # A loose cycle: solve the union of its sets at the full tolerance.
                    first = int(np.argmax(eq[1:]))
                    open_ = self._union(new, loose_history[first:], th)
                    tight, assemble = True, True
                else:
                    loose_history.append(same)
                    open_, assemble = new, True
                continue
            eq = lat.all_of(np.array([np.array_equal(cur, same)] + [np.array_equal(cur, h) for h in history]))
            if eq[0]:
                break
            history.append(same)
            assemble = True
            if eq[1:].any():
                # Cycle: solve once more with the union of the sets in the cycle (docs/model.md section 3).
                first = int(np.argmax(eq[1:]))
                cycled = True
                open_ = self._union(new, history[first:], th)
                continue
            open_ = new
            if loose > 0 and n_loose < 10:
                tight, loose_history = False, []     # settle the few remaining changes loosely
        else:
            raise SolverError("flow active set", step, "DIVERGED_ITS",
                              f"no stable set of open interface throats after {it} iterations")

        self.system.forget()
        self.solver.schedule_rebuild(rebuilt, first_tight if first_tight is not None else its)
        # Interface inflows into non-full pores at the converged set (one-sided: max(0, .)), summed
        # per axis over the lower then the upper face.
        inflow = None
        for d in range(dim):
            f = np.where(open_[d], th.g[d] * np.maximum(drive[d], 0.0), 0.0)
            lo, hi = lat.face_lo(d), lat.face_hi(d)
            for term in (np.where(th.orient[d][lo] == 1, f[lo], 0.0), np.where(th.orient[d][hi] == -1, f[hi], 0.0)):
                inflow = term if inflow is None else inflow + term
        produced = self._production(th, p, full)
        total = lat.sum(inflow.sum())
        if total > 0:
            rescale = (q - produced) / total
        elif produced > 0:
            rescale = 1.0          # after breakthrough all injected fluid may leave through the outlet
        else:
            raise SolverError("flow active set", step, "no invading inflow", f"total {total:.3e}")
        return FlowResult(p=p, p_in=float(p_in), inflow=inflow * rescale, open_=open_,
                          ksp_iterations=ksp_its, active_set_iterations=it, flux_rescale=rescale,
                          cycled=cycled, production=produced, pc_setups=self.solver.pc_setups - setups)

    def _production(self, th, p, full):
        """Invading fluid leaving through full outlet pores [m^3/s] (only after breakthrough, when a
        run goes on past percolation): flux of full-full throats into a full outlet pore."""
        lat = self.lat
        out = lat.outlet & full
        if not lat.any(out.any()):
            return 0.0
        local = None
        for d in range(lat.dim):
            lo, hi = lat.lower(d), lat.upper(d)
            qd = th.g_on[d] * (p[lo] - p[hi])          # lower -> upper cell
            ff = full[lo] & full[hi]
            sink = np.where(out[hi] & ~out[lo], qd, 0.0) - np.where(out[lo] & ~out[hi], qd, 0.0)
            part = np.where(ff, sink, 0.0)[lat.face_hi(d)].sum()    # each throat by its lower cell's owner
            local = part if local is None else local + part
        return lat.sum(local)

    # ------------------------------------------------------------ helpers
    def _predict(self, p_guess, full):
        """Pressure for guessing the open set: the previous solution, except that a pore filled
        since the previous solve takes the highest pressure of its full neighbours.  Once full it
        is joined to them by a throat without capillary barrier, so its pressure rises to theirs;
        guessed with its old, lower pressure its new interface throats looked closed, which cost
        one more active-set solve in most event steps (N = 128: 3.78 -> 2.79 solves per step)."""
        lat = self.lat
        last = self._last_full
        if last is None:
            return p_guess
        new = full & ~last
        if not lat.any(lat.owned(new).any()):
            return p_guess
        up = np.where(last, p_guess, -np.inf)
        nb = np.full(p_guess.shape, -np.inf)
        for d in range(lat.dim):
            lo, hi = lat.lower(d), lat.upper(d)
            np.maximum(nb[hi], up[lo], out=nb[hi])
            np.maximum(nb[lo], up[hi], out=nb[lo])
        pred = np.where(new & np.isfinite(nb), nb, p_guess)
        # The halo cells lack some neighbours here: take their values from their owners, so that
        # every rank guesses a shared throat alike.
        vec = lat.pore_vec(lat.owned(pred))
        pred = lat.padded(lat.da_pore, vec)
        vec.destroy()
        return pred

    def _owned_bits(self, open_):
        """The owned throats' flags (the throat on each owned pore's upper faces), axis after axis."""
        lat = self.lat
        return np.concatenate([open_[d][lat.face_hi(d)].ravel() for d in range(lat.dim)])

    def _union(self, new, sets, th):
        lat = self.lat
        bits = self._owned_bits(new)
        for h in sets:
            bits = bits | h
        # The halo copies must agree with their owners: rebuild them by a ghost exchange of the bits.
        size = int(np.prod(lat.shape))
        return self._exchange_open([bits[d * size:(d + 1) * size].reshape(lat.shape) for d in range(lat.dim)], th)

    def _exchange_open(self, owned, th):
        lat = self.lat
        vec = lat.throat_vec(*[o.astype(float) for o in owned])
        pad = lat.padded(lat.da_throat, vec) > 0.5
        vec.destroy()
        return tuple(pad[lat.lower(d) + (d,)] & (th.orient[d] != 0) for d in range(lat.dim))

    def _open_weakest(self, th):
        """Open the untrapped interface throat of lowest entry pressure (no open throat: every full
        pore sits at P_in, every non-full one at 0, so the first to open is the one of lowest Pc)."""
        lat = self.lat
        pc = np.concatenate([np.where(th.orient[d] != 0, th.pc[d], np.inf)[lat.face_hi(d)].ravel()
                             for d in range(lat.dim)])
        ids = np.concatenate([lat.owned(lat.throat_id[d]).ravel() for d in range(lat.dim)])
        k = int(np.argmin(pc)) if pc.size else 0
        best, tid = lat.minloc(pc[k] if pc.size else np.inf, ids[k] if pc.size else -1)
        if not np.isfinite(best):
            raise SolverError("flow active set", self.step, "no untrapped interface throat",
                              "the invading cluster is sealed off from the outlet")
        return tuple((lat.throat_id[d][lat.lower(d)] == tid) & (th.orient[d] != 0) for d in range(lat.dim))
