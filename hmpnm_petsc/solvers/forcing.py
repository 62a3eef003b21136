"""The forcing term of the mechanics' inexact Newton iteration with shear: how accurately each
Newton iteration's linear system is solved (docs/solvers.md, "Mechanics").

Eisenstat and Walker's choice 2, as PETSc's ``SNESKSPSetUseEW`` computes it (version 2), with
PETSc's parameters (``-mech_snes_ksp_ew_rtol0``, ``_gamma``, ``_alpha``, ``_threshold``,
``_rtolmax``): ``eta_0 = rtol_0``; ``eta_k = gamma (|F_k| / |F_{k-1}|)^alpha``, at least
``gamma eta_{k-1}^alpha`` where that exceeds ``threshold``; at most ``rtol_max``.

Then a floor, ``eta_k >= floor * atol / |F_k|`` (``solver.mech_forcing_floor``, ``atol`` the
Newton tolerance in force units [N]).  The residual after a Newton step is the linear solve's
residual plus a term of second order in the step.  Near convergence that term is small, and
Eisenstat-Walker's exponent then asks for a linear residual far below what the convergence test
needs: at N = 1024 a step's last Newton iteration solved to 4e-4 and ended 75x below the
tolerance.  A linear residual of ``floor`` (< 1) times the tolerance leaves the rest of it to the
second-order term.  CG measures its residual in the plain norm too (``-mech_ksp_norm_type
unpreconditioned``, the default with shear); ``floor = 0.5`` held in the measurements
(docs/performance-notes.md, "A floor under the mechanics' forcing term"), and a miss costs one more
Newton iteration, not a wrong answer.

Nothing here outlives a solve: iteration 0 starts it afresh, so a restart repeats the run.
"""
from __future__ import annotations


class ForcingTerm:
    """The CG relative tolerance of each Newton iteration of one SNES solve."""

    def __init__(self, params: dict, floor: float, atol: float):
        self.rtol_0, self.rtol_max = params["rtol_0"], params["rtol_max"]
        self.gamma, self.alpha, self.threshold = params["gamma"], params["alpha"], params["threshold"]
        self.floor, self.atol = floor, atol
        self._norm_last = self._eta_last = None

    def rtol(self, iteration: int, norm: float) -> float:
        """The relative tolerance of the linear solve of Newton iteration ``iteration``, whose
        residual norm is ``norm`` [N]."""
        if iteration == 0:
            eta = self.rtol_0
        else:
            eta = self.gamma * (norm / self._norm_last) ** self.alpha
            safe = self.gamma * self._eta_last ** self.alpha
            if safe > self.threshold:
                eta = max(eta, safe)
        eta = min(eta, self.rtol_max)
        # The next iteration's safeguard follows Eisenstat-Walker's own sequence, as PETSc's does,
        # not the floored one: the floor acts near convergence only.
        self._eta_last, self._norm_last = eta, norm
        if self.floor > 0 and norm > 0:
            eta = min(max(eta, self.floor * self.atol / norm), self.rtol_max)
        return eta
