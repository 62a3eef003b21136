"""Flow: conductances, interface throats, and the pressure solve with the rate constraint.

docs/model.md sections 2-3.  All per-throat arrays here live on the *padded* owned block (see lattice.py):
east throats in an array of shape (ny+2, nx+1), entry ``[jj, k]`` joining padded cells ``k`` and
``k+1`` of row ``jj``; north throats in (ny+1, nx+2), entry ``[k, ii]`` joining rows ``k`` and ``k+1``.
The "lower" cell of a throat is the west (south) one.  Throats in the halo are computed redundantly
from ghost values by both ranks that see them, with the same floating-point operations, so every
rank holds the same value for a shared throat and no reverse scatter is needed.

Pressure problem for a fixed set of open interface throats (the active set): a symmetric
positive-definite system over all pores, with Dirichlet rows (outlet ring p = 0, trapped pores
frozen) decoupled by eliminating their columns.  The inlet pores share one pressure, so they are one
*super-node*: the row of the inlet pore of lowest index carries the mass balance of the whole inlet
(all throats leaving the inlet block, source q), its unknown is ``P_in``, and the other inlet rows are
decoupled identities.  This is the constant-rate constraint of docs/model.md section 3 in one solve per
active-set iteration instead of the two of the superposition ``Q0 + P_in Q1`` (same solution: both
solve the same linear problem exactly).  The active set is then updated from the sign of the
interface driving force until it is stable.

Tolerances: the KSP residual is the unpreconditioned mass-balance residual in m^3/s (rows in flux
units; Dirichlet rows scaled by a reference conductance), converged to ``flow_rtol`` relative and
``flow_atol * q`` absolute.  The interface inflows are then rescaled to sum exactly to q (minus the
invading fluid produced through full outlet pores, after breakthrough), and the factor is reported as
the series ``flux_rescale`` (it stays within ~1e-11 of 1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from .config import Config, ConfigError
from .errors import SolverError, petsc_reason_name
from .lattice import FixedPattern, Lattice
from .solver_options import SolverOptions

_EV_ASSEMBLY = PETSc.Log.Event("hmpnm.flow.assembly")
_EV_KSP = PETSc.Log.Event("hmpnm.flow.ksp")
_DIRS = ((-1, 0), (0, -1), (0, 1), (1, 0))   # (dj, di) of the S, W, E, N neighbours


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
    """Per-step throat data on the padded block; ``e`` arrays (ny+2, nx+1), ``n`` arrays (ny+1, nx+2).

    ``orient`` is +1 for an interface throat whose lower cell is full, -1 if the upper cell is full,
    0 otherwise; ``g_on`` is the conductance of throats that conduct whatever the active set (not
    touching a trapped pore, not an interface); interface throats conduct ``g`` when open.
    """
    g_e: np.ndarray
    g_n: np.ndarray
    pc_e: np.ndarray
    pc_n: np.ndarray
    orient_e: np.ndarray
    orient_n: np.ndarray
    g_on_e: np.ndarray
    g_on_n: np.ndarray


def classify_throats(cfg: Config, s: np.ndarray, trapped: np.ndarray, r_e: np.ndarray,
                     r_n: np.ndarray) -> Throats:
    """Conductances and classes of the throats of the padded block.

    ``s``, ``trapped`` are padded pore arrays; ``r_e``, ``r_n`` padded arrays of the east and north
    throat radius of each cell (0 where the throat does not exist).
    """
    fl = cfg.fluids
    full = s >= 1.0

    def one(lo, hi, r):
        exists = r > 0
        g = np.where(exists, conductance(r, effective_viscosity(s[lo], s[hi], fl.mu_in, fl.mu_def), cfg.a), 0.0)
        pc = entry_pressure(r, fl.ift)
        blocked = trapped[lo] | trapped[hi]
        orient = np.zeros(r.shape, dtype=np.int8)
        orient[exists & full[lo] & ~full[hi] & ~blocked] = 1
        orient[exists & full[hi] & ~full[lo] & ~blocked] = -1
        g_on = np.where(~blocked & (orient == 0), g, 0.0)
        return g, pc, orient, g_on

    lo_e, hi_e = (slice(None), slice(0, -1)), (slice(None), slice(1, None))
    lo_n, hi_n = (slice(0, -1), slice(None)), (slice(1, None), slice(None))
    g_e, pc_e, or_e, on_e = one(lo_e, hi_e, r_e[:, :-1])
    g_n, pc_n, or_n, on_n = one(lo_n, hi_n, r_n[:-1, :])
    return Throats(g_e, g_n, pc_e, pc_n, or_e, or_n, on_e, on_n)


@dataclass
class FlowResult:
    """Outcome of one pressure solve.  ``p`` is padded [Pa]; ``inflow`` the owned invading inflow
    I_j [m^3/s] into each non-full pore (zero elsewhere), rescaled to sum to q."""
    p: np.ndarray
    p_in: float
    inflow: np.ndarray
    open_e: np.ndarray
    open_n: np.ndarray
    ksp_iterations: int
    active_set_iterations: int
    flux_rescale: float
    cycled: bool
    production: float = 0.0       #: invading outflow through full outlet pores [m^3/s]
    pc_setups: int = 0            #: preconditioner set-ups in this solve


class PressureSolver:
    """One KSP (options prefix ``flow_``) on a fixed matrix pattern, reused every step.

    The pattern holds every lattice neighbour whatever its state, so values change but the pattern
    never does: GAMG can reuse its interpolation and no reallocation happens.
    """

    def __init__(self, lat: Lattice, cfg: Config):
        self.lat, self.cfg = lat, cfg
        n, ny, nx = lat.n, lat.ny, lat.nx
        self._setup_inlet()
        idx = np.where(lat.inlet, self.rep_petsc, lat.petsc_index)   # inlet neighbours -> super-node
        # Slots S, W, C, E, N; inlet rows are decoupled identities (centre only); the super-node row
        # is the pattern's long row: [itself, every external neighbour].
        cols = np.stack([idx[0:ny, 1:-1], idx[1:-1, 0:nx], lat.petsc_index[1:-1, 1:-1],
                         idx[1:-1, 2:], idx[2:, 1:-1]], axis=-1).astype(PETSc.IntType)
        inlet_own = lat.owned(lat.inlet)
        centre = cols[inlet_own, 2]
        cols[inlet_own, :] = -1
        cols[inlet_own, 2] = centre
        long_row = None
        if self.rep_local is not None:
            long_row = (int(np.ravel_multi_index(self.rep_local, (ny, nx))),
                        np.concatenate([[self.rep_petsc], self.ext_nb_petsc]))
        self.pattern = FixedPattern(lat.comm, cols.reshape(ny * nx, 5), n * n, long_row)
        self.mat = self.pattern.mat

        # Dirichlet rows get a reference conductance on the diagonal so that every row is in flux units.
        self.g_ref = float(conductance(0.5 * cfg.a, cfg.fluids.mu_def, cfg.a))
        # The defaults below follow the PC that will run: -flow_pc_type, when given, wins over the config.
        self.pc_type = PETSc.Options().getString("flow_pc_type", resolve_pc(cfg.solver.flow_pc))
        self.pc_setups = 0                        #: solves allowed to set up the preconditioner
        self._last_full = None                    # padded full mask of the previous solve
        self.ksp = self._make_ksp()
        self.b = self.mat.createVecLeft()
        self.x = lat.pore_vec()
        self._x0 = lat.pore_vec()
        self.step = 0

    def _default_options(self) -> dict:
        """PETSc options this solver sets unless the user gives them (solver_options.py).

        The preconditioner is kept while the matrix changes (see solve()); a multigrid smoother
        that depends on eigenvalue estimates of an older matrix (GAMG's default Chebyshev) went
        DIVERGED_INDEFINITE_PC at step 1062 of a 2-rank reference run.  SOR smoothing is symmetric
        positive definite for any SPD matrix and always sees the current fine-level matrix, so it is
        the default for both multigrid preconditioners."""
        if self.pc_type == "gamg":
            # Without the interpolation of its first set-up (which PETSc 3.18 reuses by default): every
            # set-up then depends on its own matrix only, so a restart rebuilds the same one.
            return {"mg_levels_ksp_type": "richardson", "mg_levels_pc_type": "sor",
                    "pc_gamg_reuse_interpolation": "false"}
        if self.pc_type == "ml":
            # One SOR sweep per level, and coarsening stopped at <= 20000 unknowns (3 levels at
            # N = 1024, solved exactly on the coarsest), were the fastest per step at N = 512 and
            # 1024 (1 and 2 ranks, docs/performance.md); at most N^2/8 so that a small lattice still
            # gets a coarse level (with none, ML is plain SOR).  Anorm: damp the prolongator with a
            # matrix norm instead of ML's eigenvalue estimate, which starts from a random vector whose
            # seed advances from one set-up to the next in a process, so a restarted run could not
            # repeat the original.
            return {"mg_levels_ksp_type": "richardson", "mg_levels_pc_type": "sor",
                    "mg_levels_ksp_max_it": "1",
                    "pc_ml_maxCoarseSize": str(min(20000, max(100, self.lat.n ** 2 // 8))),
                    "pc_ml_SpectralNormScheme_Anorm": "1"}
        return {}

    def _make_ksp(self) -> PETSc.KSP:
        cfg = self.cfg
        ksp = PETSc.KSP().create(comm=self.lat.comm)
        ksp.setOptionsPrefix("flow_")
        ksp.setType(PETSc.KSP.Type.CG)
        ksp.getPC().setType(self.pc_type)
        ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        ksp.setTolerances(rtol=cfg.solver.flow_rtol, atol=cfg.solver.flow_atol * cfg.injection.rate,
                          max_it=10000)
        ksp.setInitialGuessNonzero(True)
        ksp.setOperators(self.mat)
        self.options = SolverOptions("flow_", self._default_options())
        #: -flow_active_set_monitor: one line per active-set iteration (its set changes), PETSc-style
        self.monitor = PETSc.Options().getBool("flow_active_set_monitor", False)
        with self.options.inserted():
            ksp.setFromOptions()
        self.pc_type = ksp.getPC().getType()     # -flow_pc_type may have overridden it
        self.rtol = ksp.getTolerances()[0]      # solver.flow_rtol unless -flow_ksp_rtol overrides it
        self._rebuild = True                    # set up the preconditioner at the next solve
        self._ref_its = 0
        self._pc_matrix = None                  # CSR values the preconditioner was built from
        self._pc_stale = False                  # the live preconditioner is not built from them
        return ksp

    def destroy(self) -> None:
        for obj in (self.ksp, self.mat, self.b, self.x, self._x0):
            obj.destroy()

    def reset_preconditioner(self) -> None:
        """Start over with a new KSP and no memory of earlier steps (scripts/bench.py times a
        first set-up with it)."""
        self.ksp.destroy()
        self.ksp = self._make_ksp()
        self._last_full = None

    # ------------------------------------------------------------ what the next solve remembers
    def memory(self) -> dict:
        """Everything besides the state that the next step's solve depends on: the matrix the
        preconditioner was built from, the rebuild policy's state and the full pores of the previous
        solve (the open-set guess).  A checkpoint stores it, so that a restart builds the same
        preconditioner and continues bit for bit; nothing here changes when a checkpoint is written."""
        return {"pc_matrix": self._pc_matrix, "rebuild": self._rebuild, "ref_its": self._ref_its,
                "last_full": self._last_full, "pc_setups": self.pc_setups}

    def restore_memory(self, memory: dict) -> None:
        """Continue as a solver with ``memory`` would (after a restart, or after a failed step):
        if the preconditioner is to be kept, the next solve first rebuilds it from the stored
        matrix."""
        self._pc_matrix = memory["pc_matrix"]
        self._rebuild = bool(memory["rebuild"]) or self._pc_matrix is None
        self._ref_its = int(memory["ref_its"])
        self._last_full = memory["last_full"]
        self.pc_setups = int(memory.get("pc_setups", self.pc_setups))
        self._pc_stale = self._pc_matrix is not None

    def _setup_from_memory(self) -> None:
        current = self.pattern.values.copy()
        self.pattern.load(self._pc_matrix)
        self.ksp.getPC().setReusePreconditioner(False)
        with self.options.inserted():
            self.ksp.setUp()
        self.pattern.load(current)
        self._pc_stale = False

    def _setup_inlet(self):
        """The super-node: representative inlet pore and the throats leaving the inlet block."""
        lat = self.lat
        ci, cj = _inlet_block(lat.n)
        i0, j0 = min(ci), min(cj)
        self.rep_petsc = int(lat._petsc_index(np.array([i0]), np.array([j0]))[0])
        self.rep_local = None
        if lat.xs <= i0 < lat.xe and lat.ys <= j0 < lat.ye:
            self.rep_local = (j0 - lat.ys, i0 - lat.xs)
        # Every throat from an inlet pore to a non-inlet pore, in a global order (inlet pore, S W E N).
        ext = []
        for j in sorted(cj):
            for i in sorted(ci):
                for d, (dj, di) in enumerate(_DIRS):
                    if (i + di) not in ci or (j + dj) not in cj:
                        ext.append((i, j, d))
        self.ext = ext
        self.ext_nb_petsc = np.array([lat._petsc_index(np.array([i + _DIRS[d][1]]), np.array([j + _DIRS[d][0]]))[0]
                                      for i, j, d in ext], dtype=np.int64)
        # Where each external throat sits in this rank's padded throat arrays (owned inlet cells only).
        own = np.array([lat.xs <= i < lat.xe and lat.ys <= j < lat.ye for i, j, d in ext], dtype=bool)
        jj = np.array([j - lat.ys + 1 for i, j, d in ext])
        ii = np.array([i - lat.xs + 1 for i, j, d in ext])
        dd = np.array([d for i, j, d in ext])
        self._ext_own = own
        self._ext = (jj[own], ii[own], dd[own])

    def _ext_values(self, ge, gn, cs_e, cs_n, dirichlet):
        """Conductance, capillary source (at the inlet side) and Dirichlet flag of each external
        throat, summed over ranks (each entry comes from exactly one rank, so the sum is exact)."""
        jj, ii, dd = self._ext
        m = len(self.ext)
        g = np.zeros(m)
        cap = np.zeros(m)
        dnb = np.zeros(m)
        gv = np.zeros(len(jj))
        cv = np.zeros(len(jj))
        for d, (row, col, arr, carr, sign) in enumerate((
                (jj - 1, ii, gn, cs_n, -1.0), (jj, ii - 1, ge, cs_e, -1.0),
                (jj, ii, ge, cs_e, 1.0), (jj, ii, gn, cs_n, 1.0))):
            sel = dd == d
            gv[sel] = arr[row[sel], col[sel]]
            cv[sel] = sign * carr[row[sel], col[sel]] if np.ndim(carr) else 0.0
        nb_j = jj + np.array([dj for dj, di in _DIRS])[dd] if len(jj) else jj
        nb_i = ii + np.array([di for dj, di in _DIRS])[dd] if len(ii) else ii
        g[self._ext_own] = gv
        cap[self._ext_own] = cv
        dnb[self._ext_own] = dirichlet[nb_j, nb_i] if len(jj) else []
        packed = np.concatenate([g, cap, dnb])
        out = np.empty_like(packed)
        self.lat.mpi.Allreduce(packed, out)
        return out[:m], out[m:2 * m], out[2 * m:] > 0.5

    # ------------------------------------------------------------ one linear solve
    def _assemble(self, th: Throats, open_e, open_n, dirichlet, value0, p_guess):
        lat = self.lat
        ny, nx = lat.ny, lat.nx
        ge = th.g_on_e + np.where(open_e, th.g_e, 0.0)
        gn = th.g_on_n + np.where(open_n, th.g_n, 0.0)
        gw_, ge_ = ge[1:-1, 0:nx], ge[1:-1, 1:nx + 1]
        gs_, gn_ = gn[0:ny, 1:-1], gn[1:ny + 1, 1:-1]
        d_own = lat.owned(dirichlet)
        d_nb = [dirichlet[0:ny, 1:-1], dirichlet[1:-1, 0:nx], dirichlet[1:-1, 2:], dirichlet[2:, 1:-1]]
        g_nb = [gs_, gw_, ge_, gn_]
        inlet_own = lat.owned(lat.inlet)
        decoupled = d_own | inlet_own
        # Slots S, W, C, E, N (the column order of the pattern, see __init__).
        vals = [np.where(decoupled | dn, 0.0, -g) for g, dn in zip(g_nb, d_nb)]
        vals.insert(2, np.where(decoupled, self.g_ref, gs_ + gw_ + ge_ + gn_))

        # Capillary sources of open interface throats: b_full += g Pc, b_nonfull -= g Pc.
        cs_e = np.where(open_e, th.g_e * np.where(np.isfinite(th.pc_e), th.pc_e, 0.0) * th.orient_e, 0.0)
        cs_n = np.where(open_n, th.g_n * np.where(np.isfinite(th.pc_n), th.pc_n, 0.0) * th.orient_n, 0.0)
        cap = cs_e[1:-1, 1:nx + 1] - cs_e[1:-1, 0:nx] + cs_n[1:ny + 1, 1:-1] - cs_n[0:ny, 1:-1]
        # Decoupled inlet rows take the warm-start value, so they start with zero residual.
        b = np.where(d_own, self.g_ref * lat.owned(value0),
                     np.where(inlet_own, self.g_ref * lat.owned(p_guess), cap))

        g_x, cap_x, dir_x = self._ext_values(ge, gn, cs_e, cs_n, dirichlet)
        row = ()
        if self.rep_local is not None:
            # The super-node row, in the column order of its long row: [P_in, external neighbours].
            row = np.concatenate([[g_x.sum()], np.where(dir_x, 0.0, -g_x)])
            b[self.rep_local] = self.cfg.injection.rate + cap_x.sum()
        self.pattern.fill(vals, long_values=row)
        self.b.getArray()[:] = b.ravel()
        self.b.assemble()
        return cs_e, cs_n

    def _ksp_solve(self):
        # Keep the preconditioner of an earlier matrix unless a rebuild is due: the matrix changes
        # only locally from one active-set iteration or step to the next (a few throats open or
        # close, one pore fills), so the old one stays a good SPD preconditioner for CG.
        reused = not self._rebuild
        if reused:
            self.x.copy(self._x0)                 # the warm start, for a retry
        its = self._solve_once()
        reason = self.ksp.getConvergedReason()
        if reason < 0 and reused:
            # A preconditioner built from an older matrix may no longer fit: rebuild it and try once
            # more from the same warm start before calling the solve failed.
            self._x0.copy(self.x)
            self._rebuild = True
            its += self._solve_once()
            reason = self.ksp.getConvergedReason()
        if reason < 0:
            raise SolverError("flow KSP", self.step, petsc_reason_name(PETSc.KSP.ConvergedReason, reason),
                              f"{self.ksp.getIterationNumber()} iterations, "
                              f"residual {self.ksp.getResidualNorm():.3e}")
        return its

    def _solve_once(self) -> int:
        if self._rebuild:
            self.pc_setups += 1
            self._pc_matrix = self.pattern.values.copy()
            self._pc_stale = False
        elif self._pc_stale:
            self._setup_from_memory()
        self.ksp.getPC().setReusePreconditioner(not self._rebuild)
        with self.options.inserted(), _EV_KSP:
            self.ksp.solve(self.b, self.x)
        self._rebuild = self.cfg.solver.flow_pc_rebuild == 0
        return self.ksp.getIterationNumber()

    def _schedule_rebuild(self, rebuilt: bool, its: int) -> None:
        """Rebuild policy (``solver.flow_pc_rebuild`` = g): ``its`` are the CG iterations of the
        step's first full-tolerance solve, which always starts from a loose-tolerance solution (or
        from the previous step's, with ``flow_inexact_rtol = 0``), so it is comparable from step to
        step (later full-tolerance solves of a step may start almost converged).  Rebuild at the
        next step if ``its > max(g ref, ref + 3)``, ``ref`` being the fewest such iterations since
        the last rebuild (the step right after a rebuild can be unusually hard, e.g. the first one).
        It depends only on iteration counts, so a run and its restart (which rebuilds at the
        checkpoint, as the run did) take the same decisions."""
        g = self.cfg.solver.flow_pc_rebuild
        self._ref_its = its if rebuilt else min(self._ref_its, its)
        self._rebuild = g == 0 or its > max(g * self._ref_its, self._ref_its + 3)

    # ------------------------------------------------------------ the step's pressure problem
    def solve(self, step: int, s, trapped, frozen_p, r_e, r_n, p_guess) -> FlowResult:
        """Pressure, P_in and interface inflows for the padded state arrays of this step.

        ``frozen_p`` (padded) holds the pressure of trapped pores; ``p_guess`` (padded) the previous
        pressure, used to guess the open interface throats.
        """
        self.step = step
        lat, cfg = self.lat, self.cfg
        q = cfg.injection.rate
        setups = self.pc_setups
        with _EV_ASSEMBLY:
            th = classify_throats(cfg, s, trapped, r_e, r_n)
        dirichlet = lat.outlet | trapped
        value0 = np.where(trapped, frozen_p, 0.0)

        def driving(p):
            de = th.orient_e * (p[:, :-1] - p[:, 1:]) - th.pc_e
            dn = th.orient_n * (p[:-1, :] - p[1:, :]) - th.pc_n
            return np.where(th.orient_e != 0, de, -np.inf), np.where(th.orient_n != 0, dn, -np.inf)

        full = s >= 1.0
        de, dn = driving(self._predict(p_guess, full))
        open_e, open_n = de > 0, dn > 0
        self._last_full = full
        rebuilt = self._rebuild
        first_tight = None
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
            if not breakthrough and not lat.any(self._owned_any(open_e, open_n)):
                # Before breakthrough the inlet reaches the outlet only through interface throats.
                open_e, open_n = self._open_weakest(th)
                assemble = True
            if assemble:
                with _EV_ASSEMBLY:
                    self._assemble(th, open_e, open_n, dirichlet, value0, p_guess)
            self.ksp.setTolerances(rtol=self.rtol if tight else max(loose, self.rtol))
            its = self._ksp_solve()
            ksp_its += its
            if tight and first_tight is None:
                first_tight = its
            p_in = self._pin(dirichlet, value0)
            p = lat.padded(lat.da_pore, self.x)
            de, dn = driving(p)
            new_e, new_n = de > 0, dn > 0
            if cycled:
                break
            cur = self._owned_bits(new_e, new_n)
            same = self._owned_bits(open_e, open_n)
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
                    open_e, open_n = self._union(new_e, new_n, loose_history[first:], th)
                    tight, assemble = True, True
                else:
                    loose_history.append(same)
                    open_e, open_n, assemble = new_e, new_n, True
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
                open_e, open_n = self._union(new_e, new_n, history[first:], th)
                continue
            open_e, open_n = new_e, new_n
            if loose > 0 and n_loose < 10:
                tight, loose_history = False, []     # settle the few remaining changes loosely
        else:
            raise SolverError("flow active set", step, "DIVERGED_ITS",
                              f"no stable set of open interface throats after {it} iterations")

        self._schedule_rebuild(rebuilt, first_tight if first_tight is not None else its)
        # Interface inflows into non-full pores at the converged set (one-sided: max(0, .)).
        fe = np.where(open_e, th.g_e * np.maximum(de, 0.0), 0.0)
        fn = np.where(open_n, th.g_n * np.maximum(dn, 0.0), 0.0)
        ny, nx = lat.ny, lat.nx
        inflow = (np.where(th.orient_e[1:-1, 0:nx] == 1, fe[1:-1, 0:nx], 0.0)
                  + np.where(th.orient_e[1:-1, 1:nx + 1] == -1, fe[1:-1, 1:nx + 1], 0.0)
                  + np.where(th.orient_n[0:ny, 1:-1] == 1, fn[0:ny, 1:-1], 0.0)
                  + np.where(th.orient_n[1:ny + 1, 1:-1] == -1, fn[1:ny + 1, 1:-1], 0.0))
        produced = self._production(th, p, full)
        total = lat.sum(inflow.sum())
        if total > 0:
            rescale = (q - produced) / total
        elif produced > 0:
            rescale = 1.0          # after breakthrough all injected fluid may leave through the outlet
        else:
            raise SolverError("flow active set", step, "no invading inflow", f"total {total:.3e}")
        return FlowResult(p=p, p_in=float(p_in), inflow=inflow * rescale, open_e=open_e, open_n=open_n,
                          ksp_iterations=ksp_its, active_set_iterations=it, flux_rescale=rescale,
                          cycled=cycled, production=produced, pc_setups=self.pc_setups - setups)

    def _production(self, th, p, full):
        """Invading fluid leaving through full outlet pores [m^3/s] (only after breakthrough, when a
        run goes on past percolation): flux of full-full throats into a full outlet pore."""
        lat, ny, nx = self.lat, self.lat.ny, self.lat.nx
        out = lat.outlet & full
        if not lat.any(out.any()):
            return 0.0
        qe = th.g_on_e * (p[:, :-1] - p[:, 1:])          # lower -> upper cell
        qn = th.g_on_n * (p[:-1, :] - p[1:, :])
        fe = full[:, :-1] & full[:, 1:]
        fn = full[:-1, :] & full[1:, :]
        sink_e = np.where(out[:, 1:] & ~out[:, :-1], qe, 0.0) - np.where(out[:, :-1] & ~out[:, 1:], qe, 0.0)
        sink_n = np.where(out[1:, :] & ~out[:-1, :], qn, 0.0) - np.where(out[:-1, :] & ~out[1:, :], qn, 0.0)
        local = (np.where(fe, sink_e, 0.0)[1:-1, 1:nx + 1].sum()
                 + np.where(fn, sink_n, 0.0)[1:ny + 1, 1:-1].sum())
        return lat.sum(local)

    # ------------------------------------------------------------ helpers
    def _predict(self, p_guess, full):
        """Pressure for guessing the open set: the previous solution, except that a pore filled
        since the previous solve takes the highest pressure of its full neighbours.  Once full it
        is joined to them by a throat without capillary barrier, so its pressure rises to theirs;
        guessed with its old, lower pressure its new interface throats looked closed, which cost
        one more active-set solve in most event steps (N = 128: 3.78 -> 2.79 solves per step)."""
        last = self._last_full
        if last is None:
            return p_guess
        new = full & ~last
        if not self.lat.any(self.lat.owned(new).any()):
            return p_guess
        up = np.where(last, p_guess, -np.inf)
        nb = np.full(p_guess.shape, -np.inf)
        np.maximum(nb[1:, :], up[:-1, :], out=nb[1:, :])
        np.maximum(nb[:-1, :], up[1:, :], out=nb[:-1, :])
        np.maximum(nb[:, 1:], up[:, :-1], out=nb[:, 1:])
        np.maximum(nb[:, :-1], up[:, 1:], out=nb[:, :-1])
        pred = np.where(new & np.isfinite(nb), nb, p_guess)
        # The halo cells lack some neighbours here: take their values from their owners, so that
        # every rank guesses a shared throat alike.
        vec = self.lat.pore_vec(self.lat.owned(pred))
        pred = self.lat.padded(self.lat.da_pore, vec)
        vec.destroy()
        return pred

    def _owned_bits(self, oe, on):
        ny, nx = self.lat.ny, self.lat.nx
        return np.concatenate([oe[1:-1, 1:nx + 1].ravel(), on[1:ny + 1, 1:-1].ravel()])

    def _owned_any(self, oe, on):
        return self._owned_bits(oe, on).any()

    def _union(self, oe, on, sets, th):
        ny, nx = self.lat.ny, self.lat.nx
        bits = self._owned_bits(oe, on)
        for h in sets:
            bits = bits | h
        # The halo copies must agree with their owners: rebuild them by a ghost exchange of the bits.
        ne = nx * ny
        return self._exchange_open(bits[:ne].reshape(ny, nx), bits[ne:].reshape(ny, nx), th)

    def _exchange_open(self, own_e, own_n, th):
        lat = self.lat
        vec = lat.throat_vec(own_e.astype(float), own_n.astype(float))
        pad = lat.padded(lat.da_throat, vec) > 0.5
        oe = pad[:, :-1, 0] & (th.orient_e != 0)
        on = pad[:-1, :, 1] & (th.orient_n != 0)
        vec.destroy()
        return oe, on

    def _open_weakest(self, th):
        """Open the untrapped interface throat of lowest entry pressure (no open throat: every full
        pore sits at P_in, every non-full one at 0, so the first to open is the one of lowest Pc)."""
        lat, ny, nx = self.lat, self.lat.ny, self.lat.nx
        pc = np.concatenate([np.where(th.orient_e != 0, th.pc_e, np.inf)[1:-1, 1:nx + 1].ravel(),
                             np.where(th.orient_n != 0, th.pc_n, np.inf)[1:ny + 1, 1:-1].ravel()])
        ids = np.concatenate([lat.throat_id_e[1:-1, 1:-1].ravel(), lat.throat_id_n[1:-1, 1:-1].ravel()])
        k = int(np.argmin(pc)) if pc.size else 0
        best, tid = lat.minloc(pc[k] if pc.size else np.inf, ids[k] if pc.size else -1)
        if not np.isfinite(best):
            raise SolverError("flow active set", self.step, "no untrapped interface throat",
                              "the invading cluster is sealed off from the outlet")
        oe = (lat.throat_id_e[:, :-1] == tid) & (th.orient_e != 0)
        on = (lat.throat_id_n[:-1, :] == tid) & (th.orient_n != 0)
        return oe, on

    def _pin(self, dirichlet, value0) -> float:
        """P_in from the super-node; set inlet and Dirichlet pores to their exact values (the KSP
        solves the decoupled rows only to tolerance).  Returns P_in on every rank."""
        lat = self.lat
        x = self.x.getArray()
        p_in = x[np.ravel_multi_index(self.rep_local, (lat.ny, lat.nx))] if self.rep_local is not None else 0.0
        p_in = lat.sum(p_in)
        d = lat.owned(dirichlet).ravel()
        x[d] = lat.owned(value0).ravel()[d]
        x[lat.owned(lat.inlet).ravel()] = p_in
        self.x.assemble()
        return p_in


def _petsc_has(package: str) -> bool:
    return bool(PETSc.Sys.hasExternalPackage(package))


def resolve_pc(name: str) -> str:
    """PETSc PC type of ``solver.flow_pc``: "auto" is ML where PETSc was built with it (Debian's
    PETSc is; 1.4x faster per step than GAMG at N = 1024, docs/performance.md), GAMG otherwise."""
    if name == "auto":
        return "ml" if _petsc_has("ml") else "gamg"
    if name in ("ml", "hypre") and not _petsc_has(name):
        raise ConfigError(f"solver.flow_pc = {name!r}: this PETSc was built without {name}; "
                          f"use 'gamg' (always available) or 'auto'")
    return name


def _inlet_block(n):
    from .lattice import inlet_indices
    ci, cj = inlet_indices(n)
    return [int(v) for v in ci], [int(v) for v in cj]
