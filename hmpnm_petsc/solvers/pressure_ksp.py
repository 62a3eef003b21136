"""The pressure KSP and its preconditioner-reuse policy (options prefix ``flow_``).

CG on the pressure system's matrix (pressure_system.py), residual in flux units [m^3/s], converged
to ``solver.flow_rtol`` relative and ``solver.flow_atol * q`` absolute.  The preconditioner is kept
from one solve to the next while the matrix changes only locally (a few throats open or close, a
pore fills), and rebuilt when the iteration count says it no longer fits (:meth:`schedule_rebuild`).
What the next solve depends on besides the matrix (the values the kept preconditioner was built
from, the policy's counters) is the KSP's *memory*: a checkpoint stores it, so a restart sets up the
same preconditioner and continues bit for bit.
"""
from __future__ import annotations

from petsc4py import PETSc

from ..core.config import Config, ConfigError
from ..core.errors import SolverError, SolverSetupError, petsc_reason_name, solve_failed
from .fixed_pattern import FixedPattern
from .solver_options import SolverOptions

_EV_KSP = PETSc.Log.Event("hmpnm.flow.ksp")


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


class PressureKSP:
    """One KSP on ``pattern.mat``, reused every solve of a run."""

    def __init__(self, comm, cfg: Config, pattern: FixedPattern, n_pores: int):
        self.comm, self.cfg, self.pattern = comm, cfg, pattern
        self.n_pores = n_pores
        self.dim = cfg.lattice.dim
        # The defaults below follow the PC that will run: -flow_pc_type, when given, wins over the config.
        self.pc_type = PETSc.Options().getString("flow_pc_type", resolve_pc(cfg.solver.flow_pc))
        self.pc_setups = 0                        #: solves allowed to set up the preconditioner
        self.step = 0                             #: the step being solved (for error messages)
        self.ksp = self._make()

    def default_options(self) -> dict:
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
            # One SOR sweep per level and the coarse size below were the fastest measured; Anorm
            # (not ML's randomly started eigenvalue estimate) lets a restart repeat the original
            # run.  Measurements: docs/performance-notes.md, "Solver defaults".
            coarse = min(20000, max(100, self.n_pores // 8)) if self.dim == 2 else 50
            if self.dim == 2 and self.comm.getSize() > 2:
                coarse = max(100, 2 * coarse // self.comm.getSize())
            return {"mg_levels_ksp_type": "richardson", "mg_levels_pc_type": "sor",
                    "mg_levels_ksp_max_it": "1",
                    "pc_ml_maxCoarseSize": str(coarse),
                    "pc_ml_SpectralNormScheme_Anorm": "1"}
        return {}

    def _make(self) -> PETSc.KSP:
        cfg = self.cfg
        ksp = PETSc.KSP().create(comm=self.comm)
        try:
            ksp.setOptionsPrefix("flow_")
            ksp.setType(PETSc.KSP.Type.CG)
            ksp.getPC().setType(self.pc_type)
            ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
            ksp.setTolerances(rtol=cfg.solver.flow_rtol, atol=cfg.solver.flow_atol * cfg.injection.rate,
                              max_it=10000)
            ksp.setInitialGuessNonzero(True)
            ksp.setOperators(self.pattern.mat)
            self.options = SolverOptions("flow_", self.default_options())
            with self.options.inserted():
                ksp.setFromOptions()
        except PETSc.Error as exc:              # -flow_pc_type nosuchpc: the same on every rank
            ksp.destroy()
            raise SolverSetupError("pressure solver", "flow_", exc) from None
        self.pc_type = ksp.getPC().getType()     # -flow_pc_type may have overridden it
        self.rtol = ksp.getTolerances()[0]      # solver.flow_rtol unless -flow_ksp_rtol overrides it
        self._rebuild = True                    # set up the preconditioner at the next solve
        self._rebuild_tight = False             # ... or at the next full-tolerance solve (the policy's)
        self.last_its = 0                       # CG iterations of the last solve's last attempt
        self._ref_its = 0
        self._pc_matrix = None                  # CSR values the preconditioner was built from
        self._pc_stale = False                  # the live preconditioner is not built from them
        self._x0 = None
        return ksp

    def destroy(self) -> None:
        self.ksp.destroy()
        if self._x0 is not None:
            self._x0.destroy()

    def reset(self) -> None:
        """Start over with a new KSP and no memory of earlier solves (scripts/bench.py times a
        first set-up with it)."""
        self.destroy()
        self.ksp = self._make()

    # ------------------------------------------------------------ memory
    def memory(self) -> dict:
        """The matrix the preconditioner was built from and the rebuild policy's state."""
        return {"pc_matrix": self._pc_matrix, "rebuild": self._rebuild, "rebuild_tight": self._rebuild_tight,
                "ref_its": self._ref_its, "pc_setups": self.pc_setups}

    def restore_memory(self, memory: dict) -> None:
        """Continue as a KSP with ``memory`` would: if the preconditioner is to be kept, the next
        solve first rebuilds it from the stored matrix."""
        self._pc_matrix = memory["pc_matrix"]
        self._rebuild = bool(memory["rebuild"]) or self._pc_matrix is None
        self._rebuild_tight = bool(memory.get("rebuild_tight", False))
        self._ref_its = int(memory["ref_its"])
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

    # ------------------------------------------------------------ solving
    def solve(self, b: PETSc.Vec, x: PETSc.Vec, tight: bool, loose: float) -> int:
        """Solve to the full tolerance (``tight``) or to ``max(loose, rtol)``; ``x`` is the warm
        start.  Returns the CG iterations (of both attempts, if the solve was retried; those of the
        last attempt are :attr:`last_its`).  Keeps the preconditioner of an earlier matrix unless a
        rebuild is due: the matrix changes only locally from one active-set iteration or step to
        the next, so the old one stays a good SPD preconditioner for CG."""
        self.ksp.setTolerances(rtol=self.rtol if tight else max(loose, self.rtol))
        if tight and self._rebuild_tight:
            self._rebuild, self._rebuild_tight = True, False
        reused = not self._rebuild
        if reused:
            if self._x0 is None:
                self._x0 = x.duplicate()
            x.copy(self._x0)                      # the warm start, for a retry
        its = self.last_its = self._solve_once(b, x)
        reason = self.ksp.getConvergedReason()
        if reason < 0 and reused:
            # A preconditioner built from an older matrix may no longer fit: rebuild it and try once
            # more from the same warm start before calling the solve failed (that rebuild is also
            # the one a pending policy rebuild asked for).
            self._x0.copy(x)
            self._rebuild, self._rebuild_tight = True, False
            self.last_its = self._solve_once(b, x)
            its += self.last_its
            reason = self.ksp.getConvergedReason()
        if reason < 0:
            raise SolverError("flow KSP", self.step, petsc_reason_name(PETSc.KSP.ConvergedReason, reason),
                              f"{self.ksp.getIterationNumber()} iterations, "
                              f"residual {self.ksp.getResidualNorm():.3e}")
        return its

    def _solve_once(self, b, x) -> int:
        if self._rebuild:
            self.pc_setups += 1
            self._pc_matrix = self.pattern.values.copy()
            self._pc_stale = False
        elif self._pc_stale:
            self._setup_from_memory()
        self.ksp.getPC().setReusePreconditioner(not self._rebuild)
        with self.options.inserted(), _EV_KSP:
            try:
                self.ksp.solve(b, x)
            except PETSc.Error as exc:           # e.g. -flow_mg_levels_pc_type typo, read at set-up
                raise solve_failed("flow KSP", self.step, exc, self.comm.tompi4py()) from None
        self._rebuild = self.cfg.solver.flow_pc_rebuild == 0
        return self.ksp.getIterationNumber()

    def schedule_rebuild(self, rebuilt: bool, its: int) -> None:
        """Rebuild policy (``solver.flow_pc_rebuild`` = g): ``its`` are the CG iterations of the
        step's first full-tolerance solve, which always starts from a loose-tolerance solution (or
        from the previous step's, with ``flow_inexact_rtol = 0``), so it is comparable from step to
        step (later full-tolerance solves of a step may start almost converged); ``rebuilt`` says
        whether that solve had a fresh preconditioner.  If ``its > max(g ref, ref + 3)``, ``ref``
        being the fewest such iterations since the last rebuild (the step right after a rebuild can
        be unusually hard, e.g. the first one), the next step rebuilds it at its first
        full-tolerance solve.  Not earlier: the loose solves before it open and close most of the
        step's interface throats (a late batched step at N = 512: ~100 of ~300), each a change of
        the matrix that a kept preconditioner answers with extra CG iterations, so one built at
        the step's start fits its full-tolerance solve little better than the kept one.
        It depends only on iteration counts, so a run and its restart (which rebuilds at the
        checkpoint, as the run did) take the same decisions."""
        g = self.cfg.solver.flow_pc_rebuild
        self._ref_its = its if rebuilt else min(self._ref_its, its)
        self._rebuild = g == 0
        self._rebuild_tight = g != 0 and its > max(g * self._ref_its, self._ref_its + 3)
