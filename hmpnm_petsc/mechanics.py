"""Mechanics: Hertzian block-spring model of the grains, SNES solve, aperture update (docs/model.md section 10).

Grains sit on the (N+1) x (N+1) node DMDA (dof 2: u_x, u_y [m]); the outer ring of nodes is fixed.
Springs are the grain contacts: horizontal ``hx(i,j)`` joins ``G(i,j)-G(i+1,j)``, vertical ``hy(i,j)``
joins ``G(i,j)-G(i,j+1)``; a contraction ``h`` [m] is the total overlap (h0 included, > 0 in
compression).  With axial springs the x and y displacements decouple into independent chains, but
they are solved together as one SNES on the node DMDA so that any rank layout works unchanged.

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

from .config import Config
from .errors import SolverError, petsc_reason_name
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


def pore_forces(p_pad: np.ndarray, nny: int, nnx: int, a: float, t: float):
    """Pore-pressure force (f_x, f_y) [N] on each owned node, docs/model.md section 10, pore forces.

    ``p_pad`` is the padded pore pressure block (halo 1, zero outside the lattice); node (i, j) of the
    owned node block touches pores (i-1, j-1), (i, j-1), (i-1, j), (i, j).
    """
    P = p_pad[:nny + 1, :nnx + 1]
    ll, lr, ul, ur = P[:-1, :-1], P[:-1, 1:], P[1:, :-1], P[1:, 1:]
    return a * t * ((ll + ul) - (lr + ur)), a * t * ((ll + lr) - (ul + ur))


def chain_subdomain(lat: Lattice) -> PETSc.IS:
    """This rank's share of whole spring chains, as global indices of the node Vec (sorted).

    The u_x of the nodes of row j form one chain, the u_y of column i another.  Row j goes to the
    rank of process column ``j mod px`` among the ranks that own row j, column i to process row
    ``i mod py`` among those that own column i: every unknown lies in exactly one subdomain, and the
    chains are shared out evenly.  Sorted global indices keep each chain in its own order, so its
    matrix stays tridiagonal (no fill in ILU(0)).
    """
    n = lat.n
    rank = lat.comm.getRank()
    pxr, pyr = rank % lat.proc_x, rank // lat.proc_x
    rows = np.arange(lat.nys, lat.nye)
    rows = rows[rows % lat.proc_x == pxr]
    cols = np.arange(lat.nxs, lat.nxe)
    cols = cols[cols % lat.proc_y == pyr]
    every = np.arange(n + 1)
    ii, jj = np.meshgrid(every, rows)
    ux = 2 * lat._node_map(ii.ravel(), jj.ravel())
    ii, jj = np.meshgrid(cols, every)
    uy = 2 * lat._node_map(ii.ravel(), jj.ravel()) + 1
    idx = np.sort(np.concatenate([ux, uy])).astype(PETSc.IntType)
    return PETSc.IS().createGeneral(idx, comm=PETSc.COMM_SELF)


class MechanicsSolver:
    """One SNES (options prefix ``mech_``) for the node displacements, warm-started every step."""

    def __init__(self, lat: Lattice, cfg: Config):
        self.lat, self.cfg = lat, cfg
        m = cfg.mechanics
        self.E, self.a, self.l, self.t = m.modulus, cfg.a, lat.l, cfg.t
        self.h0 = m.h0 if m.h0 > 0 else initial_contraction(m.confining_stress, m.modulus, cfg.a, lat.l, cfg.t)
        if not self.h0 > 0:
            raise SolverError("mechanics setup", 0, "h0 = 0", "set mechanics.confining_stress > 0 or mechanics.h0")
        self.k0 = float(hertz_stiffness(self.h0, self.E, self.a))
        self.k_floor = m.k_min * self.k0
        self.r_lo, self.r_hi = m.r_min * cfg.a, m.r_max * cfg.a
        self.f0 = float(hertz_force(self.h0, self.E, self.a))

        nny, nnx = lat.nny, lat.nnx
        idx = lat.node_petsc_index
        own = (slice(1, nny + 1), slice(1, nnx + 1))
        fixed = lat.owned(lat.node_fixed)
        # CSR pattern: u_x couples along x (W, C, E), u_y along y (S, C, N); fixed rows: diagonal only.
        cx = np.stack([idx[1:-1, 0:nnx], idx[own], idx[1:-1, 2:]], axis=-1) * 2
        cy = np.stack([idx[0:nny, 1:-1], idx[own], idx[2:, 1:-1]], axis=-1) * 2 + 1
        cx[idx[1:-1, 0:nnx] < 0, 0] = -1
        cx[idx[1:-1, 2:] < 0, 2] = -1
        cy[idx[0:nny, 1:-1] < 0, 0] = -1
        cy[idx[2:, 1:-1] < 0, 2] = -1
        for c in (cx, cy):
            c[fixed, 0] = -1
            c[fixed, 2] = -1
        cols = np.stack([cx, cy], axis=2).reshape(-1, 3).astype(PETSc.IntType)   # rows: node, dof
        self.pattern = FixedPattern(lat.comm, cols, 2 * (lat.n + 1) ** 2)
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
        nunk = 2 * (lat.n + 1) ** 2
        self.snes.setTolerances(rtol=1e-12, atol=cfg.solver.mech_atol * self.f0 * math.sqrt(nunk),
                                stol=1e-14, max_it=100)
        ksp = self.snes.getKSP()
        ksp.setType(PETSc.KSP.Type.CG)
        ksp.setTolerances(rtol=1e-10, atol=1e-14 * self.f0)
        # The tangent stiffness of axial springs is a set of independent tridiagonal chains: u_x along
        # each row of nodes, u_y along each column.  Additive Schwarz with one subdomain per rank made
        # of *whole chains* (chain_subdomain) is then the exact inverse even where the decomposition
        # cuts the chains, and ILU(0) is an exact LU of a tridiagonal chain: one CG iteration per
        # Newton step on any number of ranks.  (Block Jacobi + LU, the former default, cuts the
        # chains at rank boundaries: ~10 CG iterations per Newton step on 2 ranks; GAMG needed ~12
        # and cost 6x more at N = 400.)  Command-line options still take precedence.
        pc = ksp.getPC()
        self._chains = None
        if lat.comm.getSize() == 1:
            pc.setType(PETSc.PC.Type.BJACOBI)       # one block, the whole matrix: no copy
        else:
            pc.setType(PETSc.PC.Type.ASM)
            pc.setASMType(PETSc.PC.ASMType.BASIC)   # symmetric, as CG needs; no overlap anyway
            self._chains = chain_subdomain(lat)
            pc.setASMLocalSubdomains(1, [self._chains])
        # The sub-solvers are configured when the preconditioner is first set up, inside a solve:
        # the default stays in PETSc's database only while this solver configures or solves.
        self.options = SolverOptions("mech_", {"sub_pc_type": "ilu"})
        with self.options.inserted():
            self.snes.setFromOptions()
        self.step = 0
        self.iterations = 0
        self.ksp_iterations = 0

    def destroy(self) -> None:
        for obj in (self.snes, self.J, self.F) + ((self._chains,) if self._chains is not None else ()):
            obj.destroy()

    # ------------------------------------------------------------ contractions from displacements
    def _u_pad(self, X):
        return self.lat.padded(self.lat.da_node, X)

    def springs(self, U):
        """Contractions [m] of the springs touching the owned nodes, each spring once, from the padded
        displacement: x springs (nny, nnx + 1), entry k joining padded node columns k and k + 1; y
        springs (nny + 1, nnx), entry k joining padded node rows k and k + 1."""
        ux, uy = U[..., 0], U[..., 1]
        hx = self.h0 - (ux[1:-1, 1:] - ux[1:-1, :-1])
        hy = self.h0 - (uy[1:, 1:-1] - uy[:-1, 1:-1])
        return hx, hy

    def _pore_forces(self):
        """Pore-pressure forces of this solve's pressure, computed once per pressure field."""
        if self._forces_of is not self._p_pad:
            self._forces = pore_forces(self._p_pad, self.lat.nny, self.lat.nnx, self.a, self.t)
            self._forces_of = self._p_pad
        return self._forces

    def _form_function(self, snes, X, F):
        _EV_RES.begin()
        lat, E, a, kf = self.lat, self.E, self.a, self.k_floor
        U = self._u_pad(X)
        hx, hy = self.springs(U)
        fx, fy = self._pore_forces()
        Fx, Fy = contact_force(hx, E, a, kf), contact_force(hy, E, a, kf)   # each spring once
        rx = Fx[:, :-1] - Fx[:, 1:] + fx
        ry = Fy[:-1, :] - Fy[1:, :] + fy
        fixed = lat.owned(lat.node_fixed)
        own_u = U[1:-1, 1:-1]
        out = F.getArray().reshape(lat.nny, lat.nnx, 2)
        out[..., 0] = np.where(fixed, self.k0 * own_u[..., 0], -rx)
        out[..., 1] = np.where(fixed, self.k0 * own_u[..., 1], -ry)
        F.assemble()
        _EV_RES.end()

    def _form_jacobian(self, snes, X, J, P):
        _EV_JAC.begin()
        lat, E, a, kf = self.lat, self.E, self.a, self.k_floor
        U = self._u_pad(X)
        hx, hy = self.springs(U)
        Kx, Ky = contact_stiffness(hx, E, a, kf), contact_stiffness(hy, E, a, kf)   # each spring once
        kr, kl, ku, kd = Kx[:, 1:], Kx[:, :-1], Ky[1:, :], Ky[:-1, :]
        fixed = lat.owned(lat.node_fixed)
        nfix = lat.node_fixed
        nny, nnx = lat.nny, lat.nnx
        west_fixed, east_fixed = nfix[1:-1, 0:nnx], nfix[1:-1, 2:]
        south_fixed, north_fixed = nfix[0:nny, 1:-1], nfix[2:, 1:-1]
        # Slots W/S, centre, E/N of the pattern (see __init__), rows (node, dof) interleaved.
        slots = [np.empty((nny, nnx, 2)) for _ in range(3)]
        slots[0][..., 0] = np.where(fixed | west_fixed, 0.0, -kl)
        slots[0][..., 1] = np.where(fixed | south_fixed, 0.0, -kd)
        slots[1][..., 0] = np.where(fixed, self.k0, kl + kr)
        slots[1][..., 1] = np.where(fixed, self.k0, kd + ku)
        slots[2][..., 0] = np.where(fixed | east_fixed, 0.0, -kr)
        slots[2][..., 1] = np.where(fixed | north_fixed, 0.0, -ku)
        self.pattern.fill(slots, P)
        if J != P:
            J.assemble()
        _EV_JAC.end()
        return True

    # ------------------------------------------------------------ one step
    def solve(self, step: int, p: PETSc.Vec, u: PETSc.Vec) -> None:
        """Equilibrium under the pore pressure ``p`` (pore Vec) [Pa]; ``u`` (node Vec) [m] is the
        warm start and receives the solution."""
        self.step = step
        self.u = u
        lat = self.lat
        self._p_pad = lat.padded(lat.da_pore, p)
        with self.options.inserted(), _EV_SNES:
            self.snes.solve(None, self.u)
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
        hx, hy = self.spring_fields()
        mins = [h.min() for h in (hx, hy) if h.size]
        maxs = [h.max() for h in (hx, hy) if h.size]
        local = -np.min(mins) if mins else 0.0          # np.min keeps a NaN, Python's max would not
        # One reduction for the open contacts, the widest gap and the largest contraction.
        packed = np.array([(hx <= 0).sum() + (hy <= 0).sum(), local if np.isfinite(local) else np.inf,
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
        """Owned blocks of contraction_x (springs G(i,j)-G(i+1,j), i < N) and contraction_y (j < N)."""
        lat = self.lat
        hx, hy = self.springs(self._u_pad(self.u if u is None else u))
        hr, hu = hx[:, 1:], hy[1:, :]        # the springs east and north of each owned node
        nx_s = min(lat.nxe, lat.n) - lat.nxs
        ny_s = min(lat.nye, lat.n) - lat.nys
        return hr[:, :nx_s], hu[:ny_s, :]

    def n_open(self) -> int:
        """Open contacts (h <= 0) of the last solve, counted there from the springs it checked."""
        return self._n_open

    def throat_apertures(self, r0: np.ndarray):
        """New (east, north) radii [m] of the owned throats from the current displacement.

        The x-throat P(i,j)-P(i+1,j) crosses the vertical spring hy(i+1, j); the y-throat
        P(i,j)-P(i,j+1) the horizontal spring hx(i, j+1).  Clipped to [r_min, r_max].
        """
        lat = self.lat
        ny, nx = lat.ny, lat.nx
        U = self._u_pad(self.u)
        ux, uy = U[..., 0], U[..., 1]
        # padded node index of node (i, j) is (j - ys + 1, i - xs + 1)
        hy_e = self.h0 - (uy[2:ny + 2, 2:nx + 2] - uy[1:ny + 1, 2:nx + 2])      # spring (i+1, j)-(i+1, j+1)
        hx_n = self.h0 - (ux[2:ny + 2, 2:nx + 2] - ux[2:ny + 2, 1:nx + 1])      # spring (i, j+1)-(i+1, j+1)
        r_e = np.clip(aperture(hy_e, r0[..., EAST], self.h0, self.l), self.r_lo, self.r_hi)
        r_n = np.clip(aperture(hx_n, r0[..., NORTH], self.h0, self.l), self.r_lo, self.r_hi)
        exists_e = r0[..., EAST] > 0
        exists_n = r0[..., NORTH] > 0
        return np.where(exists_e, r_e, 0.0), np.where(exists_n, r_n, 0.0)


def _MAX():
    from mpi4py import MPI
    return MPI.MAX
