"""The mechanics solver: one SNES (options prefix ``mech_``) and its preconditioner for the
equilibrium of the Hertz network (hertz_network.py) under each step's pore pressure
(docs/model.md section 10; the cubic lattice in section 13; shear, section 14).

SNES minimises the network's potential energy: it is the objective of the line search, so every
Newton step lowers it.  An open contact that gapes wide is the opening itself, not a failure: it is
recorded (``max_gap``, ``n_wide_open``) and warned about once (``mechanics.warn_gap``).

With tangential springs the preconditioner (ML) costs more to build than its CG iterations, and
the stiffness changes little from one Newton iteration or step to the next: it is kept while CG
converges about as fast as after its build, and rebuilt at a step's first Newton iteration when
the CG iterations grow (``solver.mech_pc_rebuild``, as the pressure solver's
``solver.flow_pc_rebuild``).  The matrix it was built from is part of the run's state
(checkpoints keep it), so a restart repeats the run.
"""
from __future__ import annotations

import math

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ..core.config import Config
from ..core.errors import SolverError, SolverSetupError, petsc_reason_name, solve_failed
from ..grid.lattice import Lattice
from .chain_solver import ChainSolver
from .forcing import ForcingTerm
from .hertz_network import HertzNetwork
from .libpetsc import line_search_probe, snes_lag_setter
from .segment_search import SegmentSearch
from .solver_options import SolverOptions

_EV_SNES = PETSc.Log.Event("hmpnm.mech.snes")


def chain_subdomain(lat: Lattice) -> PETSc.IS:
    """This rank's share of whole spring chains, as global indices of the node Vec (sorted).

    The u_d of the nodes of a line along axis d form one chain.  Every rank of the process grid
    that shares this rank's position across d owns part of the line; the chain goes to the one whose
    process coordinate along d is the sum of the line's coordinates across d, modulo the process
    count along d (2D: row j of u_x to process column ``j mod px``, column i of u_y to process row
    ``i mod py``): every unknown lies in exactly one subdomain, and the chains are shared out
    evenly.  Sorted global indices keep each chain in its own order, so its matrix stays
    tridiagonal (no fill in ILU(0)).
    """
    n, dim = lat.n, lat.dim
    pcoord = lat.proc_coords
    parts = []
    for d in range(dim):
        across = [np.arange(s, e) if e2 != d else np.arange(n + 1)
                  for e2, (s, e) in enumerate(zip(lat.node_starts, lat.node_ends))]
        mesh = np.meshgrid(*reversed(across), indexing="ij")
        coords = [m.ravel() for m in reversed(mesh)]
        key = sum(c for e2, c in enumerate(coords) if e2 != d)
        keep = key % lat.procs[d] == pcoord[d]
        parts.append(dim * lat.node_index(*[c[keep] for c in coords]) + d)
    idx = np.sort(np.concatenate(parts)).astype(PETSc.IntType)
    return PETSc.IS().createGeneral(idx, comm=PETSc.COMM_SELF)


#: Largest coarsest grid of the mechanics' geometric multigrid [unknowns]: it is solved by a
#: factorisation on every rank (PCMG's redundant coarse solve).
MG_MAX_COARSE = 5000
#: Smallest lattice that ``solver.mech_shear_pc = "auto"`` gives the geometric multigrid.  With
#: contacts closed it takes half ML's CG iterations at every N, but its V-cycle has more levels of
#: fixed overhead; where many contacts are open (the fracturing corner) the iterations are the same
#: and ML is faster at N = 64 (1.4x) and 128 (1.1x); from 256 up the multigrid is faster with
#: contacts closed by 1.4-1.5x (docs/performance-notes.md, "Geometric multigrid for the mechanics").
MG_FROM_N = 256


def mg_levels(lat: Lattice) -> int:
    """Levels of a geometric multigrid on the node lattice of ``lat`` (1: none fits).

    A level halves the N springs a side (N + 1 nodes -> N/2 + 1), as the DMDA coarsens, while N
    stays even, and while every rank keeps at least two nodes a side there (DMDA's
    partition of the coarse grid follows the fine one's process grid).  It is used where the
    coarsest grid has at most MG_MAX_COARSE unknowns: N = 64, 128, ..., 1024, or 3 x 2^k.
    """
    n, levels = lat.n, 1
    while n % 2 == 0 and all(n // 2 + 1 >= 2 * p for p in lat.procs):
        n //= 2
        levels += 1
    return levels if lat.dim * (n + 1) ** lat.dim <= MG_MAX_COARSE else 1


def mg_hierarchy(lat: Lattice, levels: int):
    """The coarse node DMDAs of a ``levels``-level multigrid (finest first, the lattice's own not
    included) and the interpolations between them (finest pair first), as MPIAIJ matrices: the
    Jacobian is MPIAIJ on every rank count, and PETSc forms the Galerkin product only of like
    types (the DMDA gives (seq)MAIJ)."""
    das, interps = [lat.da_node], []
    for _ in range(levels - 1):
        das.append(das[-1].coarsen())
        maij, _scale = das[-1].createInterpolation(das[-2])
        _scale.destroy()
        aij = maij.convert("aij")                          # in place
        if aij.getType() != PETSc.Mat.Type.MPIAIJ:        # one rank: seqaij
            mpi = PETSc.Mat().create(comm=lat.comm)
            mpi.setSizes(aij.getSizes())
            mpi.setType(PETSc.Mat.Type.MPIAIJ)
            mpi.setPreallocationCSR(aij.getValuesCSR())
            mpi.assemble()
            aij.destroy()
            aij = mpi
        interps.append(aij)
    return das[1:], interps


class MechanicsSolver:
    """One SNES (options prefix ``mech_``) for the node displacements, warm-started every step."""

    def __init__(self, lat: Lattice, cfg: Config):
        self.lat, self.cfg = lat, cfg
        self.network = HertzNetwork(lat, cfg)
        net = self.network
        self.h0, self.k0, self.f0, self.k_floor, self.l = net.h0, net.k0, net.f0, net.k_floor, net.l
        self.n_unknowns = net.n_unknowns
        self.J = net.J
        self.u = None                     # the state's displacement Vec, set by solve()
        self.F = lat.global_vec(lat.da_node)
        self._n_open = 0
        self.max_contraction = self.h0      #: largest contraction h [m] of the last solve
        #: this rank's shares of the last solution's contact state (HertzNetwork.contact_shares)
        self.contact_shares = None
        self.snes = PETSc.SNES().create(comm=lat.comm)
        self.snes.setOptionsPrefix("mech_")
        self.snes.setType(PETSc.SNES.Type.NEWTONLS)
        self.snes.setFunction(self.network.formFunction, self.F)
        self.snes.setJacobian(self._jacobian, self.J)
        # With tangential springs the preconditioner is kept across Newton iterations and steps,
        # through SNES's preconditioner lag (set per iteration; petsc4py 3.18 lacks the call).  The
        # chain solves of kappa = 0 are exact for their own matrix and stay rebuilt every iteration.
        self._set_lag = snes_lag_setter("mechanics SNES") if net.shear and cfg.solver.mech_pc_rebuild != 0 else None
        # Every rank decides alike (the retry, the set-up from memory and the checkpoint's blocks are
        # collective), even if one could not reach libpetsc.
        self.keeps_pc = bool(lat.mpi.allreduce(self._set_lag is not None, op=MPI.LAND))
        if not self.keeps_pc:
            self._set_lag = None
        self.pc_setups = 0                 #: preconditioner set-ups so far (kept preconditioner only)
        self._pc_values = None             # CSR values of the matrix it was built from
        self._pc_stale = False             # restored: build it from _pc_values before the next solve
        self._rebuild = True
        self._ref_its = 0.0
        self._u_try = None                 # the warm start of a solve, for its retry
        self.snes.setObjective(self.network.formObjective)
        # Without shear, a step length per chain segment (segment_search.py): the kink cure.
        self.segment_search = None if net.shear else SegmentSearch(lat, net, self.F)
        if self.segment_search is not None:
            self.snes.setLineSearchPreCheck(self.segment_search)
            # The line search's first trial then reuses the pre-check's energy (HertzNetwork.expect_trial),
            # on every rank or none.
            probe = line_search_probe(self.snes)
            if lat.mpi.allreduce(probe is not None, op=MPI.LAND):
                net.line_search = probe
        # Residuals are forces [N]: converged when their rms is below solver.mech_atol of F(h0), a
        # tolerance that does not tighten with the lattice size (docs/performance-notes.md).
        self.snes.setTolerances(rtol=1e-12, atol=cfg.solver.mech_atol * self.f0 * math.sqrt(self.n_unknowns),
                                stol=1e-14, max_it=100)
        ksp = self.snes.getKSP()
        ksp.setType(PETSc.KSP.Type.CG)
        ksp.setTolerances(rtol=1e-10, atol=1e-14 * self.f0)
        # The tangent stiffness of axial springs is a set of independent tridiagonal chains, so each
        # default below is an exact solve of them: one CG iteration per Newton step (the choice and
        # its measurements: docs/performance-notes.md, "Solver defaults").  Options still win.
        pc = ksp.getPC()
        self._chains = self.chain_solver = None
        self._mg = []                      # the geometric multigrid's coarse DMDAs and interpolations
        defaults = {}
        if net.shear:
            # With tangential springs each component is a 2D (3D) problem, not chains.  From
            # N = MG_FROM_N up the default is geometric multigrid on the node lattice: the DMDA's
            # own coarsening and bilinear interpolation, Galerkin coarse operators, one SOR sweep a
            # level.  With contacts closed it needs half ML's CG iterations for a dearer V-cycle
            # (docs/performance-notes.md, "Geometric multigrid for the mechanics").  It needs a
            # lattice that halves to a small coarse grid.  Elsewhere ML, its prolongator damped by
            # a matrix norm so that a restart repeats the run (as for the pressure).  GAMG hung in
            # its coarsening (MatCoarsenApply) on this matrix with PETSc 3.18; without ML (and
            # without the halving lattice), block Jacobi + ILU(0).
            choice = cfg.solver.mech_shear_pc
            if choice == "auto":
                choice = "mg" if lat.n >= MG_FROM_N else "ml"
            levels = mg_levels(lat) if choice == "mg" or not PETSc.Sys.hasExternalPackage("ml") else 0
            if levels > 1:
                pc.setType(PETSc.PC.Type.MG)
                pc.setMGLevels(levels)
                coarse, interps = mg_hierarchy(lat, levels)
                self._mg = coarse + interps
                for level, interp in enumerate(reversed(interps), start=1):     # level 0: the coarsest
                    pc.setMGInterpolation(level, interp)
                defaults = {"pc_mg_galerkin": "pmat",
                            "mg_levels_ksp_type": "richardson", "mg_levels_pc_type": "sor",
                            "mg_levels_ksp_max_it": "1"}
            elif PETSc.Sys.hasExternalPackage("ml"):
                pc.setType("ml")
                defaults = {"mg_levels_ksp_type": "richardson", "mg_levels_pc_type": "sor",
                            "mg_levels_ksp_max_it": "1", "pc_ml_SpectralNormScheme_Anorm": "1",
                            # A small coarse grid: ML solves it redundantly on every rank, so its
                            # size is bytes per rank per V-cycle.  Capped at 500 unknowns, the bytes
                            # per rank grow like the subdomain boundary from N = 256 to 512 (x2.0;
                            # x2.6 with the former cap of 20000), for 12 % more mechanics time at
                            # N = 1024 on 2 ranks (docs/performance-notes.md, "The kept mechanics
                            # preconditioner").
                            "pc_ml_maxCoarseSize": str(max(50, min(500, self.n_unknowns // 8)))}
            else:
                pc.setType(PETSc.PC.Type.BJACOBI)
                defaults = {"sub_pc_type": "ilu"}
            # Inexact Newton (Eisenstat-Walker): each linear solve only as accurate as the Newton
            # step needs, not to 1e-10; the step still ends at solver.mech_atol.  At N = 1024 on
            # 2 ranks 9 CG iterations per step instead of 31, for one Newton iteration more
            # (docs/performance-notes.md, "The kept mechanics preconditioner").  The first solve
            # to 1e-2 instead of PETSc's 0.3: with multigrid that is one CG iteration more, and
            # saves a Newton iteration (N = 1024: 2 Newton / 5 CG per step instead of 3 / 4, 0.79
            # against 1.12 s; docs/performance-notes.md, "Geometric multigrid for the mechanics").
            defaults["snes_ksp_ew"] = "true"
            defaults["snes_ksp_ew_rtol0"] = "0.01"
            # CG tests the plain residual |J s + F|, the norm Eisenstat-Walker's forcing term and
            # its floor are stated in.  PETSc's CG in its default (preconditioned) norm applies the
            # preconditioner once more per solve, for the test only: with multigrid at N = 1024
            # that was a third of the V-cycles (docs/performance-notes.md, "The mechanics' CG in
            # the plain norm").
            defaults["ksp_norm_type"] = "unpreconditioned"
        elif lat.comm.getSize() == 1:
            pc.setType(PETSc.PC.Type.BJACOBI)       # one block, the whole matrix: no copy
            defaults = {"sub_pc_type": "ilu"}
        elif cfg.solver.mech_pc == "chains":
            self.chain_solver = ChainSolver(lat)
            self.chain_solver.attach(pc)
        else:
            pc.setType(PETSc.PC.Type.ASM)
            pc.setASMType(PETSc.PC.ASMType.BASIC)   # symmetric, as CG needs; no overlap anyway
            self._chains = chain_subdomain(lat)
            pc.setASMLocalSubdomains(1, [self._chains])
            defaults = {"sub_pc_type": "ilu"}
        # The sub-solvers are configured when the preconditioner is first set up, inside a solve:
        # the default stays in PETSc's database only while this solver configures or solves.
        self.options = SolverOptions("mech_", defaults)
        try:
            with self.options.inserted():
                self.snes.setFromOptions()
        except PETSc.Error as exc:              # -mech_ksp_type nosuchksp: the same on every rank
            self.destroy()
            raise SolverSetupError("mechanics solver", "mech_", exc) from None
        # Inexact Newton with shear: Eisenstat-Walker's tolerances with PETSc's parameters, floored
        # near convergence (forcing.py), set by this solver at each Jacobian in place of PETSc's.
        # -mech_snes_ksp_ew false: every CG solve to 1e-10.
        self.forcing = None
        if net.shear and self.snes.getUseEW():
            self.forcing = ForcingTerm(self.snes.getParamsEW(), cfg.solver.mech_forcing_floor,
                                       self.snes.getTolerances()[1])
            self.snes.setUseEW(False)
        self.step = 0
        self.iterations = 0
        self.ksp_iterations = 0
        self.max_gap = 0.0                 #: widest gap of an open contact of the last solve [m]
        self.n_wide_open = 0               #: open contacts gaping by more than mechanics.warn_gap l
        self.n_unbonded = 0                #: contacts without their tangential bond (after update_bonds)

    def destroy(self) -> None:
        if self.chain_solver is not None:
            self.chain_solver.free()
        self.network.destroy()
        if self.segment_search is not None:
            self.segment_search.destroy()
        for obj in [self.snes, self.F, *self._mg, self._chains, self._u_try]:
            if obj is not None:
                obj.destroy()

    def _jacobian(self, snes, X, J, P):
        self.network.formJacobian(snes, X, J, P)
        if self.forcing is not None:
            snes.getKSP().setTolerances(rtol=self.forcing.rtol(snes.getIterationNumber(), snes.getFunctionNorm()))
        if self.chain_solver is not None:
            lower, centre, upper = self.network.slots
            self.chain_solver.set_rows(centre, lower, upper)
        if self.keeps_pc:
            if self._rebuild:
                # SNES builds the preconditioner from this matrix once (lag -2), then keeps it (-1).
                self._pc_values = self.network.pattern.values.copy()
                self._rebuild = self._pc_stale = False
                self.pc_setups += 1
                self._set_lag(snes, -2, self.step)
            else:
                if self._pc_stale:
                    self._setup_from_memory(snes.getKSP(), P)
                self._set_lag(snes, -1, self.step)
        return True

    def _setup_from_memory(self, ksp: PETSc.KSP, P: PETSc.Mat) -> None:
        """The kept preconditioner of a restored state: built from the matrix it was built from in
        the original run, then the current matrix put back."""
        pattern = self.network.pattern
        current = pattern.values.copy()
        pattern.load(self._pc_values)
        ksp.setOperators(P, P)
        ksp.getPC().setReusePreconditioner(False)
        ksp.setUp()
        pattern.load(current)
        self._pc_stale = False

    def memory(self) -> dict:
        """What, besides the state, decides how the mechanics goes on: the matrix the kept
        preconditioner was built from (CSR values, None if none) and the rebuild policy's state."""
        return {"pc_values": self._pc_values, "rebuild": self._rebuild, "ref_its": self._ref_its,
                "pc_setups": self.pc_setups}

    def restore_memory(self, memory: dict) -> None:
        """Continue as a solver with ``memory`` would: the kept preconditioner is built again from
        its matrix before the next solve."""
        if not self.keeps_pc:
            return
        self._pc_values = memory["pc_values"]
        self._rebuild = bool(memory["rebuild"]) or self._pc_values is None
        self._ref_its = float(memory["ref_its"])
        self.pc_setups = int(memory["pc_setups"])
        self._pc_stale = self._pc_values is not None

    def _schedule_rebuild(self, rebuilt: bool) -> None:
        """Rebuild policy (``solver.mech_pc_rebuild`` = g), on the CG iterations per Newton
        iteration of the step just solved: if they exceed ``max(g ref, ref + 3)``, ``ref`` being
        the fewest since the last rebuild, the next step rebuilds the preconditioner at its first
        Newton iteration.  Iteration counts only, so a run and its restart decide alike.  A solve
        that converged at its start (no Newton iteration, no Jacobian) tells nothing and changes
        nothing: a pending rebuild stays pending."""
        if self.iterations == 0:
            return
        per = self.ksp_iterations / self.iterations
        self._ref_its = per if rebuilt else min(self._ref_its, per)
        g = self.cfg.solver.mech_pc_rebuild
        self._rebuild = per > max(g * self._ref_its, self._ref_its + 3)

    # ------------------------------------------------------------ one step
    def solve(self, step: int, p: PETSc.Vec, u: PETSc.Vec, bond=None, ref=None, state_later: bool = False) -> None:
        """Equilibrium under the pore pressure ``p`` (pore Vec) [Pa]; ``u`` (node Vec) [m] is the
        warm start and receives the solution; ``bond`` and ``ref`` the state's bonds and tangential
        references (with shear).

        The contacts' state at the solution (:meth:`n_open`, ``n_wide_open``, ``max_gap``,
        ``max_contraction``) is reduced here, or with ``state_later`` left to the caller, who
        reduces :attr:`contact_shares` with its own values and hands the result to
        :meth:`take_contact_state` (the simulation's step does so with its series row)."""
        self.step = self.network.step = step
        if self.chain_solver is not None:
            self.chain_solver.step = step
        self.u = u
        self.network.set_pressure(p)
        self.network.set_bonds(bond, ref)
        setups = self.pc_setups
        if self.keeps_pc:
            if self._u_try is None:
                self._u_try = u.duplicate()
            u.copy(self._u_try)                    # the warm start, for a retry
        self._solve_from(u)
        reason = self.snes.getConvergedReason()
        if reason < 0 and self.keeps_pc and self.pc_setups == setups:
            # A preconditioner built from an older matrix may no longer fit: rebuild it and start
            # again from the same warm start before calling the step failed.
            self._u_try.copy(u)
            self._rebuild = True
            self._solve_from(u)
            reason = self.snes.getConvergedReason()
        its = self.snes.getIterationNumber()
        self.iterations = its
        self.ksp_iterations = self.snes.getLinearSolveIterations()
        if self.keeps_pc:
            self._schedule_rebuild(self.pc_setups > setups)
        if reason < 0:
            if self.chain_solver is not None:
                self.chain_solver.check()         # a stiffness that was not positive definite
            raise SolverError("mechanics SNES", step, petsc_reason_name(PETSc.SNES.ConvergedReason, reason),
                              f"{its} Newton iterations, residual {self.snes.getFunctionNorm():.3e} N")
        self.contact_shares = self.network.contact_shares(self.u)
        if not state_later:
            self.take_contact_state(*self.lat.combined(*self.contact_shares))

    def take_contact_state(self, counts, widest) -> None:
        """The contact state of the last solve from the reduced :attr:`contact_shares`: ``counts``
        (open, wide open), ``widest`` (widest gap [m], largest contraction [m]).  A contraction that
        is not finite fails the step here, on every rank alike."""
        gap = float(widest[0])
        if not np.isfinite(gap):
            raise SolverError("mechanics SNES", self.step, "contraction not finite",
                              f"{self.iterations} Newton iterations, residual {self.snes.getFunctionNorm():.3e} N")
        self._n_open, self.n_wide_open = int(counts[0]), int(counts[1])
        self.max_contraction, self.max_gap = float(widest[1]), max(gap, 0.0)

    def _solve_from(self, u: PETSc.Vec) -> None:
        """One SNES solve from the warm start ``u`` (its energy measured from there)."""
        self.network.set_start(u)
        with self.options.inserted(), _EV_SNES:
            try:
                self.snes.solve(None, u)
            except PETSc.Error as exc:           # e.g. -mech_sub_pc_type typo, read at set-up
                raise solve_failed("mechanics SNES", self.step, exc, self.lat.mpi) from None

    def update_bonds(self, u: PETSc.Vec, bond: PETSc.Vec, ref: PETSc.Vec) -> None:
        """Before a solve: the bonds and references from the contacts at ``u``, the last step's
        solution (HertzNetwork.update_bonds)."""
        self.n_unbonded = self.network.update_bonds(u, bond, ref)

    # ------------------------------------------------------------ derived fields
    def spring_fields(self, u: PETSc.Vec | None = None):
        """Owned contractions [m] per axis at ``u`` (default: the last solution); see
        :meth:`HertzNetwork.spring_fields`."""
        return self.network.spring_fields(self.u if u is None else u)

    def n_open(self) -> int:
        """Open contacts (h <= 0) of the last solve, counted there from the springs it checked."""
        return self._n_open

    def throat_apertures(self, r0: np.ndarray):
        """New radii [m] of the owned throats at the last solution (:meth:`HertzNetwork.throat_apertures`)."""
        return self.network.throat_apertures(self.u, r0)
