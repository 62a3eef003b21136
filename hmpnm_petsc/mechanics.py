"""Mechanics: Hertzian block-spring model of the grains, SNES solve, aperture update (docs/model.md
section 10; the cubic lattice in section 13).

Grains sit on the (N+1)^dim node DMDA (dof dim: u_x, u_y[, u_z] [m]); the outer ring (shell) of nodes
is fixed.  Springs are the grain contacts: the spring along axis d at node G joins G and G + e_d
(2D: horizontal ``hx(i,j)`` joins ``G(i,j)-G(i+1,j)``, vertical ``hy(i,j)`` joins ``G(i,j)-G(i,j+1)``);
a contraction ``h`` [m] is the total overlap (h0 included, > 0 in compression).  With axial springs
the displacements along each axis decouple into independent chains, but they are solved together
as one SNES on the node DMDA so that any rank layout works unchanged.

Residual given to SNES: ``G(u) = -R(u)`` with ``R`` the net force on each interior node (springs plus
pore pressure), so that the Jacobian is the SPD tangent stiffness.  Fixed nodes have rows
``K(h0) u = 0`` with their columns eliminated.

Contact loss: a contact with ``h <= 0`` is open.  It carries the force ``k_floor h`` (a tension
spring of stiffness ``k_floor = mechanics.k_min * K(h0)``), so the problem stays well posed; closed
contacts follow pure Hertz (the floor acts on open contacts only).  A chain segment cut loose by two
open contacts, with a net load on it, moves by ``load / k_floor``: that is reported as an error.
"""
from __future__ import annotations

import math

import numpy as np
from petsc4py import PETSc

from .chain_solver import ChainSolver
from .config import Config
from .errors import SolverError, SolverSetupError, petsc_reason_name, solve_failed
from .lattice import EAST, NORTH, FixedPattern, Lattice
from .solver_options import SolverOptions

_EV_RES = PETSc.Log.Event("hmpnm.mech.residual")
_EV_JAC = PETSc.Log.Event("hmpnm.mech.jacobian")
_EV_SNES = PETSc.Log.Event("hmpnm.mech.snes")


# ---------------------------------------------------------------- contact law (pure functions)
def hertz_force(h, modulus: float, a: float):
    """Hertz force F(h) = (4/3) E* sqrt(a/2) h^(3/2) [N] between equal spheres of radius a; 0 for h <= 0."""
    hp = np.maximum(h, 0.0)
    return (4.0 / 3.0) * modulus * math.sqrt(a / 2.0) * hp * np.sqrt(hp)


def hertz_stiffness(h, modulus: float, a: float):
    """Tangent stiffness K(h) = dF/dh = 2 E* sqrt(a h / 2) [N/m]; 0 for h <= 0."""
    return 2.0 * modulus * np.sqrt(a * np.maximum(h, 0.0) / 2.0)


def initial_contraction(confining_stress: float, modulus: float, a: float, l: float, t: float) -> float:
    """h0 [m] from F(h0) = sigma0 l t (isotropic confinement on the lattice faces)."""
    force = confining_stress * l * t
    return (force / ((4.0 / 3.0) * modulus * math.sqrt(a / 2.0))) ** (2.0 / 3.0)


def contact_force(h, modulus: float, a: float, k_floor: float):
    """Regularised contact force [N]: pure Hertz for h > 0, ``k_floor h`` (tension) for open contacts."""
    return np.where(h > 0, hertz_force(h, modulus, a), k_floor * h)


def contact_stiffness(h, modulus: float, a: float, k_floor: float):
    """dF/dh of :func:`contact_force` [N/m]."""
    return np.where(h > 0, hertz_stiffness(h, modulus, a), k_floor)


def aperture(h, r_init, h0: float, l: float):
    """Throat radius [m] at contraction h of the spring it crosses (docs/model.md section 10, aperture update, Eq. 3 integrated):
    ``r = r_init + (sqrt(l^2 + (l - h)^2) - sqrt(l^2 + (l - h0)^2)) / 2``."""
    return r_init + 0.5 * (np.sqrt(l * l + (l - h) ** 2) - math.sqrt(l * l + (l - h0) ** 2))


def window_aperture(h1, h2, r_init, h0: float, l: float):
    """Throat radius [m] of a 3D face window whose sides are ``l - h1`` and ``l - h2`` (h1, h2 the
    mean contractions of its edge springs along the two in-plane axes; docs/model.md 13): the
    inscribed radius ``sqrt(L1^2 + L2^2) / 2 - a`` changed from its value at h0,
    ``r = r_init + (sqrt((l - h1)^2 + (l - h2)^2) - sqrt(2) (l - h0)) / 2``."""
    return r_init + 0.5 * (np.sqrt((l - h1) ** 2 + (l - h2) ** 2) - math.sqrt(2.0) * (l - h0))


def pore_forces(p_pad: np.ndarray, node_shape: tuple, coefficient: float):
    """Pore-pressure force (f_x, f_y[, f_z]) [N] on each owned node (docs/model.md 10 and 13, pore forces).

    ``p_pad`` is the padded pore pressure block (halo 1, zero outside the lattice); the owned node
    with padded index ``m`` touches the 2^dim pores at padded ``m - 1 + o``, ``o`` in {0, 1}^dim.  Along
    axis d a node is pushed by the pores below it (``o_d = 0``) minus those above: ``f_d = c (sum_lo -
    sum_hi)`` with ``c`` = a t in 2D (a quarter disk) and pi a^2 / 4 in 3D (an octant of a sphere).
    """
    dim = len(node_shape)
    P = p_pad[tuple(slice(0, k + 1) for k in node_shape)]
    corners = {}
    for o in np.ndindex(*(2,) * dim):            # o in numpy order; C order fixes the summation order
        corners[o] = P[tuple(slice(q, q + k) for q, k in zip(o, node_shape))]
    out = []
    for d in range(dim):
        ax = dim - 1 - d

        def group(side):
            total = None
            for o, block in corners.items():
                if o[ax] == side:
                    total = block if total is None else total + block
            return total
        out.append(coefficient * (group(0) - group(1)))
    return tuple(out)


def pore_force_coefficient(dim: int, a: float, t: float) -> float:
    """The c of :func:`pore_forces` [m^2]: a t (2D), pi a^2 / 4 (3D)."""
    return a * t if dim == 2 else math.pi * a * a / 4.0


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
        parts.append(dim * lat._node_map(*[c[keep] for c in coords]) + d)
    idx = np.sort(np.concatenate(parts)).astype(PETSc.IntType)
    return PETSc.IS().createGeneral(idx, comm=PETSc.COMM_SELF)


class MechanicsSolver:
    """One SNES (options prefix ``mech_``) for the node displacements, warm-started every step."""

    def __init__(self, lat: Lattice, cfg: Config):
        self.lat, self.cfg = lat, cfg
        m = cfg.mechanics
        self.dim = lat.dim
        # t: the out-of-plane thickness in 2D; in 3D a contact's tributary area is l^2, so the
        # confining force sigma0 l t takes t = l (docs/model.md 13).
        self.E, self.a, self.l = m.modulus, cfg.a, lat.l
        self.t = cfg.t if lat.dim == 2 else lat.l
        self.force_coefficient = pore_force_coefficient(lat.dim, cfg.a, self.t)
        self.h0 = m.h0 if m.h0 > 0 else initial_contraction(m.confining_stress, m.modulus, cfg.a, lat.l, self.t)
        if not self.h0 > 0:
            raise SolverError("mechanics setup", 0, "h0 = 0", "set mechanics.confining_stress > 0 or mechanics.h0")
        self.k0 = float(hertz_stiffness(self.h0, self.E, self.a))
        self.k_floor = m.k_min * self.k0
        self.r_lo, self.r_hi = m.r_min * cfg.a, m.r_max * cfg.a
        self.f0 = float(hertz_force(self.h0, self.E, self.a))

        dim = lat.dim
        idx = lat.node_petsc_index
        fixed = lat.owned(lat.node_fixed)
        # CSR pattern: u_d couples along axis d (lower neighbour, centre, upper neighbour); fixed rows:
        # diagonal only.  Rows are (node, dof) interleaved, as in the node DMDA.
        per_dof = []
        for d in range(dim):
            lo, hi = idx[lat.nb_lo(d, nodes=True)], idx[lat.nb_hi(d, nodes=True)]
            c = np.stack([lo, lat.owned(idx), hi], axis=-1) * dim + d
            c[lo < 0, 0] = -1
            c[hi < 0, 2] = -1
            c[fixed, 0] = -1
            c[fixed, 2] = -1
            per_dof.append(c)
        cols = np.stack(per_dof, axis=dim).reshape(-1, 3).astype(PETSc.IntType)
        self.n_unknowns = dim * (lat.n + 1) ** dim
        self.pattern = FixedPattern(lat.comm, cols, self.n_unknowns)
        self.J = self.pattern.mat

        self.u = None                     # the state's displacement Vec, set by solve()
        self.F = lat.da_node.createGlobalVec()
        self._p_pad = None
        self._forces_of = self._forces = None
        self._n_open = 0
        self.max_contraction = self.h0      #: largest contraction h [m] of the last solve
        self.snes = PETSc.SNES().create(comm=lat.comm)
        self.snes.setOptionsPrefix("mech_")
        self.snes.setType(PETSc.SNES.Type.NEWTONLS)
        self.snes.setFunction(self._form_function, self.F)
        self.snes.setJacobian(self._form_jacobian, self.J)
        # Residuals are forces [N].  Converged when their rms over the unknowns is below
        # solver.mech_atol (1e-8) of the confining contact force F(h0): the rms displacement error is
        # then ~1e-8 F(h0) / K(h0) = 7e-9 h0, a relative aperture error below 1e-7.  Newton needs 2
        # iterations per step at N >= 256 instead of the 3 that a fixed 1e-10 F(h0) on the 2-norm
        # took (it tightens with the lattice size).
        self.snes.setTolerances(rtol=1e-12, atol=cfg.solver.mech_atol * self.f0 * math.sqrt(self.n_unknowns),
                                stol=1e-14, max_it=100)
        ksp = self.snes.getKSP()
        ksp.setType(PETSc.KSP.Type.CG)
        ksp.setTolerances(rtol=1e-10, atol=1e-14 * self.f0)
        # The tangent stiffness of axial springs is a set of independent tridiagonal chains: u_x along
        # each row of nodes, u_y along each column.  On one rank, block Jacobi with ILU(0) is their
        # exact LU (a chain kept in its own order has no fill), with no copy of the matrix.  On more
        # ranks the default (solver.mech_pc = "chains") is the partitioned elimination of
        # chain_solver.ChainSolver: exact, one CG iteration per Newton step, and traffic of two
        # values per chain a rank boundary cuts.  "asm", the former default, is additive Schwarz
        # with one subdomain per rank made of whole chains (chain_subdomain): also exact, but every
        # Jacobian copies whole chains across the process line, traffic that grows like the area
        # (docs/scaling.md).  (Block Jacobi + LU cuts the chains at rank boundaries: ~10 CG
        # iterations per Newton step on 2 ranks; GAMG needed ~12 and cost 6x more at N = 400.)
        # Command-line options still take precedence.
        pc = ksp.getPC()
        self._chains = self.chain_solver = None
        defaults = {}
        if lat.comm.getSize() == 1:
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
        self.step = 0
        self.iterations = 0
        self.ksp_iterations = 0

    def destroy(self) -> None:
        if self.chain_solver is not None:
            self.chain_solver.free()
        for obj in (self.snes, self.J, self.F) + ((self._chains,) if self._chains is not None else ()):
            obj.destroy()

    # ------------------------------------------------------------ contractions from displacements
    def _u_pad(self, X):
        return self.lat.padded(self.lat.da_node, X)

    def springs(self, U):
        """Contractions [m] of the springs touching the owned nodes, each spring once, from the padded
        displacement: per axis d, an array with one entry more than the owned nodes along d (entry m
        joins padded nodes m and m + 1 along d) and the owned nodes across (2D: x springs
        (nny, nnx + 1), y springs (nny + 1, nnx))."""
        lat = self.lat
        out = []
        for d in range(self.dim):
            ud = U[..., d]
            hi = lat._cached(("spring_hi", d), lambda: lat._along(d, slice(1, None), slice(1, -1)))
            lo = lat._cached(("spring_lo", d), lambda: lat._along(d, slice(0, -1), slice(1, -1)))
            out.append(self.h0 - (ud[hi] - ud[lo]))
        return tuple(out)

    def _pore_forces(self):
        """Pore-pressure forces of this solve's pressure, computed once per pressure field."""
        if self._forces_of is not self._p_pad:
            self._forces = pore_forces(self._p_pad, self.lat.node_shape, self.force_coefficient)
            self._forces_of = self._p_pad
        return self._forces

    def _form_function(self, snes, X, F):
        _EV_RES.begin()
        lat, E, a, kf = self.lat, self.E, self.a, self.k_floor
        U = self._u_pad(X)
        h = self.springs(U)
        f = self._pore_forces()
        fixed = lat.owned(lat.node_fixed)
        own_u = lat.owned(U)
        out = lat.nodes(F)
        for d in range(self.dim):
            Fd = contact_force(h[d], E, a, kf)                         # each spring once
            r = Fd[lat.lower(d)] - Fd[lat.upper(d)] + f[d]
            out[..., d] = np.where(fixed, self.k0 * own_u[..., d], -r)
        F.assemble()
        _EV_RES.end()

    def _form_jacobian(self, snes, X, J, P):
        _EV_JAC.begin()
        lat, E, a, kf = self.lat, self.E, self.a, self.k_floor
        U = self._u_pad(X)
        h = self.springs(U)
        fixed = lat.owned(lat.node_fixed)
        nfix = lat.node_fixed
        # Slots lower, centre, upper of the pattern (see __init__), rows (node, dof) interleaved.
        slots = [np.empty(lat.node_shape + (self.dim,)) for _ in range(3)]
        for d in range(self.dim):
            K = contact_stiffness(h[d], E, a, kf)                      # each spring once
            k_lo, k_hi = K[lat.lower(d)], K[lat.upper(d)]
            slots[0][..., d] = np.where(fixed | nfix[lat.nb_lo(d, nodes=True)], 0.0, -k_lo)
            slots[1][..., d] = np.where(fixed, self.k0, k_lo + k_hi)
            slots[2][..., d] = np.where(fixed | nfix[lat.nb_hi(d, nodes=True)], 0.0, -k_hi)
        self.pattern.fill(slots, P)
        if self.chain_solver is not None:
            self.chain_solver.set_rows(slots[1], slots[0], slots[2])
        if J != P:
            J.assemble()
        _EV_JAC.end()
        return True

    # ------------------------------------------------------------ one step
    def solve(self, step: int, p: PETSc.Vec, u: PETSc.Vec) -> None:
        """Equilibrium under the pore pressure ``p`` (pore Vec) [Pa]; ``u`` (node Vec) [m] is the
        warm start and receives the solution."""
        self.step = step
        if self.chain_solver is not None:
            self.chain_solver.step = step
        self.u = u
        lat = self.lat
        self._p_pad = lat.padded(lat.da_pore, p)
        with self.options.inserted(), _EV_SNES:
            try:
                self.snes.solve(None, self.u)
            except PETSc.Error as exc:           # e.g. -mech_sub_pc_type typo, read at set-up
                raise solve_failed("mechanics SNES", step, exc, lat.mpi) from None
        reason = self.snes.getConvergedReason()
        its = self.snes.getIterationNumber()
        self.iterations = its
        self.ksp_iterations = self.snes.getLinearSolveIterations()
        if reason < 0:
            raise SolverError("mechanics SNES", step, petsc_reason_name(PETSc.SNES.ConvergedReason, reason),
                              f"{its} Newton iterations, residual {self.snes.getFunctionNorm():.3e} N")
        # A segment cut loose by two open contacts and carrying a net load moves by load / k_floor:
        # its contacts then gape far wider than any real opening.  Judged on the gap of the contacts,
        # not on |u|: on a long chain the displacements of closed contacts add up, so |u| > l/2 is
        # legitimate at N = 256 (batched reference run, 0 open contacts, |u| = 1.0 mm at step 321).
        fields = self.spring_fields()
        mins = [h.min() for h in fields if h.size]
        maxs = [h.max() for h in fields if h.size]
        local = -np.min(mins) if mins else 0.0          # np.min keeps a NaN, Python's max would not
        # One reduction for the open contacts, the widest gap and the largest contraction.
        packed = np.array([sum(int((h <= 0).sum()) for h in fields), local if np.isfinite(local) else np.inf,
                           max(maxs) if maxs else 0.0])
        total = np.empty(3)
        lat.mpi.Allreduce(packed[:1].copy(), total[:1])
        lat.mpi.Allreduce(packed[1:].copy(), total[1:], op=_MAX())
        self._n_open = int(total[0])
        gap = total[1]
        self.max_contraction = float(total[2])
        if not np.isfinite(gap) or gap > 0.5 * self.l:
            raise SolverError("mechanics SNES", step, "floating chain segment",
                              f"an open contact gapes by {gap:.3e} m > l/2: a segment between two open "
                              f"contacts carries a net load (k_floor = {self.k_floor:.3e} N/m)")

    # ------------------------------------------------------------ derived fields
    def spring_fields(self, u: PETSc.Vec | None = None):
        """Owned blocks of the contractions per axis: the spring along d from each owned node, where
        one exists (node index < N along d); 2D: contraction_x (springs G(i,j)-G(i+1,j), i < N) and
        contraction_y (j < N)."""
        lat = self.lat
        h = self.springs(self._u_pad(self.u if u is None else u))
        out = []
        for d in range(self.dim):
            up = h[d][lat.upper(d)]                      # the spring above each owned node along d
            keep = min(lat.node_ends[d], lat.n) - lat.node_starts[d]
            out.append(up[lat._along(d, slice(0, keep), slice(None))])
        return tuple(out)

    def n_open(self) -> int:
        """Open contacts (h <= 0) of the last solve, counted there from the springs it checked."""
        return self._n_open

    def throat_apertures(self, r0: np.ndarray):
        """New radii [m] of the owned throats (one array per axis) from the current displacement,
        clipped to [r_min, r_max]; 0 where no throat exists.

        2D: the x-throat P(i,j)-P(i+1,j) crosses the vertical spring hy(i+1, j), the y-throat
        P(i,j)-P(i,j+1) the horizontal spring hx(i, j+1) (docs/model.md 10).  3D: the throat along d
        crosses the face of the cell at its upper side along d, a window bounded by two springs along
        each of the two other axes; their mean contractions give the window's sides (docs/model.md 13).
        """
        lat = self.lat
        U = self._u_pad(self.u)
        if self.dim == 2:
            ny, nx = lat.ny, lat.nx
            ux, uy = U[..., 0], U[..., 1]
            # padded node index of node (i, j) is (j - ys + 1, i - xs + 1)
            hy_e = self.h0 - (uy[2:ny + 2, 2:nx + 2] - uy[1:ny + 1, 2:nx + 2])      # spring (i+1, j)-(i+1, j+1)
            hx_n = self.h0 - (ux[2:ny + 2, 2:nx + 2] - ux[2:ny + 2, 1:nx + 1])      # spring (i, j+1)-(i+1, j+1)
            targets = (aperture(hy_e, r0[..., EAST], self.h0, self.l),
                       aperture(hx_n, r0[..., NORTH], self.h0, self.l))
        else:
            targets = []
            for d in range(3):
                inplane = [e for e in range(3) if e != d]
                hbar = []
                for e in inplane:
                    f = inplane[1] if e == inplane[0] else inplane[0]
                    pair = []
                    for of in (0, 1):
                        base = [0, 0, 0]                  # node offset from the pore's lower corner
                        base[d], base[f] = 1, of
                        top = list(base)
                        top[e] += 1
                        pair.append(self.h0 - (U[self._node_block(top) + (e,)] - U[self._node_block(base) + (e,)]))
                    hbar.append(0.5 * (pair[0] + pair[1]))
                targets.append(window_aperture(hbar[0], hbar[1], r0[..., d], self.h0, self.l))
        out = []
        for d, target in enumerate(targets):
            r = np.clip(target, self.r_lo, self.r_hi)
            out.append(np.where(r0[..., d] > 0, r, 0.0))
        return tuple(out)

    def _node_block(self, offset) -> tuple:
        """Padded node array -> the node at ``offset`` (x, y, z) from each owned pore's lower corner."""
        return tuple(slice(1 + o, 1 + o + k) for o, k in zip(reversed(offset), self.lat.shape))


def _MAX():
    from mpi4py import MPI
    return MPI.MAX
