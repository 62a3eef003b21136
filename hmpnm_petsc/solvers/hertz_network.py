"""The grains as a network of Hertz contacts: the mechanics problem apart from its solver
(docs/model.md section 10; the cubic lattice in section 13), in the shape of petsc4py's demos: a
problem class whose :meth:`~HertzNetwork.formFunction` and :meth:`~HertzNetwork.formJacobian` a
SNES calls (mechanics.py builds that SNES and its preconditioner).

Grains sit on the (N+1)^dim node DMDA (dof dim: u_x, u_y[, u_z] [m]); the outer ring (shell) of nodes
is fixed.  Springs are the grain contacts: the spring along axis d at node G joins G and G + e_d
(2D: horizontal ``hx(i,j)`` joins ``G(i,j)-G(i+1,j)``, vertical ``hy(i,j)`` joins ``G(i,j)-G(i,j+1)``);
a contraction ``h`` [m] is the total overlap (h0 included, > 0 in compression).  With axial springs
the displacements along each axis decouple into independent chains, but they are solved together
as one SNES on the node DMDA so that any rank layout works unchanged.

Residual: ``G(u) = -R(u)`` with ``R`` the net force [N] on each interior node (springs plus pore
pressure), so that the Jacobian is the SPD tangent stiffness [N/m].  Fixed nodes have rows
``K(h0) u = 0`` with their columns eliminated.

Contact loss: a contact with ``h <= 0`` is open.  It carries the force ``k_floor h`` (a tension
spring of stiffness ``k_floor = mechanics.k_min * K(h0)``), so the problem stays well posed; closed
contacts follow pure Hertz (the floor acts on open contacts only).

Shear (``mechanics.shear_ratio`` kappa > 0, docs/model.md 14): every contact along d also carries,
for each other axis c, a linear tangential spring ``k_t = kappa K(h0)`` on ``delta_c = u_c(G + e_d) -
u_c(G)`` while it is bonded (``b = 1``), relative to its reference ``delta_ref``.  Bonds and
references are fixed within a step and updated between steps (:meth:`HertzNetwork.update_bonds`): a
contact is bonded exactly when it was closed at the end of the previous step, and one that closes
again starts from ``delta_ref = delta``.  Each component u_c is then one 2D (3D) problem instead of
a set of chains.  The potential energy W (:meth:`HertzNetwork.formObjective`) is what SNES
minimises; its gradient is the residual and its Hessian the Jacobian.
"""
from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from ..core.config import Config
from ..core.errors import SolverError
from ..grid.lattice import X, Y, Lattice
from ..physics.contact import (aperture, contact_energy_change, contact_force, contact_stiffness, hertz_force,
                               hertz_stiffness, initial_contraction, pore_force_coefficient, pore_forces,
                               window_aperture)
from .fixed_pattern import FixedPattern

_EV_RES = PETSc.Log.Event("hmpnm.mech.residual")
_EV_JAC = PETSc.Log.Event("hmpnm.mech.jacobian")
_EV_OBJ = PETSc.Log.Event("hmpnm.mech.energy")


def tangential_pairs(dim: int) -> list[tuple[int, int]]:
    """(contact axis d, displacement component c) of every tangential spring of a contact, c != d."""
    return [(d, c) for d in range(dim) for c in range(dim) if c != d]


class HertzNetwork:
    """Residual, tangent stiffness, contractions and throat apertures of the grain lattice of ``lat``.

    Constants: ``E`` [Pa], ``a``, ``l``, ``t`` [m], ``h0`` [m] the initial contraction, ``k0`` =
    K(h0) [N/m], ``f0`` = F(h0) [N], ``k_floor`` [N/m].  ``J`` is the Jacobian matrix (fixed
    pattern, :attr:`pattern`); after every :meth:`formJacobian` :attr:`slots` holds its lower,
    centre and upper entries per (node, dof) row, for a preconditioner that wants them.
    """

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
        self.kappa = m.shear_ratio
        self.k_t = self.kappa * self.k0           #: tangential stiffness [N/m]
        self.shear = self.kappa > 0
        self.pairs = tangential_pairs(lat.dim)
        self.warn_gap = m.warn_gap * lat.l        #: an open contact gaping more is "wide" [m]

        dim = lat.dim
        idx = lat.node_petsc_index
        fixed = lat.owned(lat.node_fixed)
        # CSR pattern, rows (node, dof) interleaved as in the node DMDA; fixed rows: diagonal only.
        # Axial springs: u_c couples along axis c (lower neighbour, centre, upper neighbour).  With
        # shear, along every axis d (centre, then the lower and upper neighbour along each d).
        axes_of = (lambda c: [c]) if not self.shear else (lambda c: list(range(dim)))
        per_dof = []
        for c in range(dim):
            parts = [] if not self.shear else [lat.owned(idx) * dim + c]
            for d in axes_of(c):
                lo, hi = idx[lat.nb_lo(d, nodes=True)], idx[lat.nb_hi(d, nodes=True)]
                lo_c = np.where((lo < 0) | fixed, -1, lo * dim + c)
                hi_c = np.where((hi < 0) | fixed, -1, hi * dim + c)
                parts += [lo_c, lat.owned(idx) * dim + c, hi_c] if not self.shear else [lo_c, hi_c]
            per_dof.append(np.stack(parts, axis=-1))
        width = 3 if not self.shear else 1 + 2 * dim
        cols = np.stack(per_dof, axis=dim).reshape(-1, width).astype(PETSc.IntType)
        self.n_unknowns = dim * (lat.n + 1) ** dim
        self.pattern = FixedPattern(lat.comm, cols, self.n_unknowns)
        self.J = self.pattern.mat
        self.slots = None
        self._p_pad = None
        self._forces_of = self._forces = None
        self._bond = self._ref = None             # padded, per contact axis / per tangential pair
        self._bonds_of = None                     # the padded bond and reference fields they came from
        self._tangential = None                   # the Jacobian's tangential part for these bonds
        self._u_start = None                      # padded displacement at the start of the solve
        self._h_start = None                      # springs() there
        self._twice_before = {}                   # with shear: 2 (delta - delta_ref) there, per pair
        self._energy_memo = []                    # [(padded displacement, this rank's share of W)]
        self._energy_known = []                   # [(Vec, its PETSc state, W)]: global values (formObjective)
        self._expected = None                     # the line search's first trial, announced (expect_trial)
        self.step = 0                             #: the step being solved (for messages)
        #: () -> (type, lambda) of the SNES's line search (libpetsc.line_search_probe), where every
        #: rank can ask it; set by the mechanics solver
        self.line_search = None

    def destroy(self) -> None:
        self.J.destroy()

    # ------------------------------------------------------------ the load
    def set_pressure(self, p: PETSc.Vec) -> None:
        """The pore pressure [Pa] (pore Vec) of the coming solve."""
        self._p_pad = self.lat.padded(self.lat.da_pore, p)
        self.forget_energies()

    def set_bonds(self, bond: PETSc.Vec | None, ref: PETSc.Vec | None) -> None:
        """The bonds (node Vec, dof d: the contact leaving the node along +d) and tangential
        references [m] (dof: :func:`tangential_pairs`) of the coming solve; None without shear."""
        if not self.shear:
            return
        lat = self.lat
        B = lat.padded(lat.node_da(self.dim), bond)
        R = lat.padded(lat.node_da(len(self.pairs)), ref)
        self.forget_energies()
        kept = self._bonds_of
        if kept is not None and np.array_equal(kept[0], B) and np.array_equal(kept[1], R):
            return                  # the bonds of the last solve: what is derived from them stays
        self._bonds_of = (B, R)
        self._bond = [B[..., d][self._spring_lo(d)] for d in range(self.dim)]
        # k_t b and (1/2) k_t b per contact axis: the factors of the tangential force and energy,
        # in the order of operations of their formulas, so that the products are theirs bit for bit.
        self._kb = [self.k_t * b for b in self._bond]
        self._half_kb = [0.5 * self.k_t * b for b in self._bond]
        self._tangential = None
        self._ref = {pair: R[..., k][self._spring_lo(pair[0])] for k, pair in enumerate(self.pairs)}

    def set_start(self, u: PETSc.Vec) -> None:
        """The displacement the solve starts from: the energy is measured from it."""
        self._u_start = U0 = self.padded(u)
        self._h_start = self.springs(U0)        # the contractions there, per axis
        if self.shear:
            # 2 (delta_c - delta_ref) at the start, per tangential pair: fixed within the solve.
            self._twice_before = {(d, c): 2.0 * (U0[..., c][self._spring_hi(d)] - U0[..., c][self._spring_lo(d)]
                                                 - self._ref[(d, c)]) for d, c in self.pairs}
        # W is measured from here: at the start itself it is 0 (every change term is a product with
        # a zero displacement change), which the first line search asks for.
        self.forget_energies()
        self._energy_memo = [(self._u_start, 0.0)]

    def _pore_forces(self):
        """Pore-pressure forces of this solve's pressure, computed once per pressure field."""
        if self._forces_of is not self._p_pad:
            self._forces = pore_forces(self._p_pad, self.lat.node_shape, self.force_coefficient)
            self._forces_of = self._p_pad
        return self._forces

    # ------------------------------------------------------------ contractions from displacements
    def padded(self, X: PETSc.Vec) -> np.ndarray:
        """The displacement [m] of the owned nodes with a one-node halo."""
        return self.lat.padded(self.lat.da_node, X)

    def _spring_lo(self, d: int) -> tuple:
        """Padded nodes -> the lower node of every contact along d touching the owned nodes."""
        lat = self.lat
        return lat.cached(("spring_lo", d), lambda: lat.along(d, slice(0, -1), slice(1, -1)))

    def _spring_hi(self, d: int) -> tuple:
        """Padded nodes -> the upper node of those contacts."""
        lat = self.lat
        return lat.cached(("spring_hi", d), lambda: lat.along(d, slice(1, None), slice(1, -1)))

    def springs(self, U):
        """Contractions [m] of the springs touching the owned nodes, each spring once, from the padded
        displacement: per axis d, an array with one entry more than the owned nodes along d (entry m
        joins padded nodes m and m + 1 along d) and the owned nodes across (2D: x springs
        (nny, nnx + 1), y springs (nny + 1, nnx))."""
        out = []
        for d in range(self.dim):
            ud = U[..., d]
            out.append(self.h0 - (ud[self._spring_hi(d)] - ud[self._spring_lo(d)]))
        return tuple(out)

    def _shear_tension(self, U, d: int, c: int):
        """Tangential force k_t b (delta_c - delta_ref) [N] of the contacts along d (shaped as springs())."""
        uc = U[..., c]
        delta = uc[self._spring_hi(d)] - uc[self._spring_lo(d)]
        return self._kb[d] * (delta - self._ref[(d, c)])

    # ------------------------------------------------------------ what SNES calls
    def formFunction(self, snes, X, F):
        """F = -(net force) [N] on every owned node at displacement X; K(h0) u on fixed nodes."""
        _EV_RES.begin()
        lat, E, a, kf = self.lat, self.E, self.a, self.k_floor
        U = self.padded(X)
        h = self.springs(U)
        f = self._pore_forces()
        fixed = lat.owned(lat.node_fixed)
        own_u = lat.owned(U)
        out = lat.nodes(F)
        for d in range(self.dim):
            Fd = contact_force(h[d], E, a, kf)                         # each spring once
            r = Fd[lat.lower(d)] - Fd[lat.upper(d)] + f[d]
            if self.shear:
                for e in range(self.dim):
                    if e != d:                  # the tangential springs of the contacts along e, on u_d
                        T = self._shear_tension(U, e, d)
                        r = r + (T[lat.upper(e)] - T[lat.lower(e)])
            out[..., d] = np.where(fixed, self.k0 * own_u[..., d], -r)
        F.assemble()
        _EV_RES.end()

    def formObjective(self, snes, X) -> float:
        """W(X) - W(start) [J]: the potential energy (docs/model.md 14) measured from the solve's
        start, contact by contact from the displacement change, so that it keeps its digits near
        convergence where W itself is a sum of large terms.  Its gradient is :meth:`formFunction`.

        W is asked for four times per Newton iteration at two displacements: the line search's
        pre-check (segment_search.py, :meth:`objectives`) at the trial step and at the iterate,
        then the line search at the iterate again and at its trial (the same as the pre-check's
        where it kept the direction).  Three memories spare work:

        - the global value per PETSc Vec and state (PETSc counts every change of a Vec's values
          alike on every rank, so every rank finds the same entries): the line search's second
          question at the iterate costs neither an evaluation nor a reduction;
        - the pre-check's trial, announced where it kept the direction (:meth:`expect_trial`):
          the line search's first trial is then the same on every rank, and costs neither;
        - this rank's share for the last two padded displacements it was computed at, matched by
          content (the iterate is a copy of the last accepted trial, in another Vec): a hit costs a
          comparison instead of an evaluation, but still the reduction, since a hit on one rank and
          a miss on another must not make them part ways."""
        known = self._known_energy(X)
        if known is None:
            known = self._expected_energy(X)
        if known is not None:
            return known
        total = self.lat.sum(self._energy_share(X))
        self._remember_energy(X, total)
        return total

    def expect_trial(self, X: PETSc.Vec, Y: PETSc.Vec, trial: PETSc.Vec, total: float) -> None:
        """The pre-check left the direction ``Y`` as it was at the iterate ``X``, having reduced W
        (``total``) at ``trial`` = X - Y (``VecWAXPY(trial, -1, Y, X)``).  PETSc's bt line search
        computes its first trial with the same call where its first step length is 1 and it did
        not scale ``Y`` down to its maxstep (which changes Y's state): then the two agree bit for
        bit on every rank, and the line search's first question about a new displacement is
        answered with ``total``, without a reduction (:meth:`_expected_energy`).  Every condition
        is the same on every rank, so all ranks take the reduction or none."""
        self._expected = (X, X.stateGet(), Y, Y.stateGet(), trial, total)

    def _expected_energy(self, W: PETSc.Vec):
        expected, self._expected = self._expected, None
        if expected is None or self.line_search is None:
            return None
        X, x_state, Y, y_state, trial, total = expected
        if X.stateGet() != x_state or Y.stateGet() != y_state or self.line_search() != ("bt", 1.0):
            return None
        # The same values by construction; a difference here is a broken assumption about PETSc's
        # line search, not a state of the run, and must not pass unnoticed.  It may hold on one
        # rank only, so it is no SolverError (whose handling is collective): a bug, which ends the
        # whole job (cli._abort_on_uncaught).
        if not np.array_equal(W.getArray(readonly=True), trial.getArray(readonly=True)):
            raise RuntimeError(f"mechanics SNES at step {self.step}: the line search's first trial "
                               "is not the pre-check's X - Y (hertz_network.expect_trial)")
        self._remember_energy(W, total)
        return total

    def objectives(self, *vecs) -> list[float]:
        """W at several displacements (Vecs), as :meth:`formObjective` gives each, with one reduction
        for all those not known yet."""
        out = [self._known_energy(X) for X in vecs]
        todo = [i for i, w in enumerate(out) if w is None]
        if len(todo) == 1:
            out[todo[0]] = self.formObjective(None, vecs[todo[0]])
        elif todo:
            sums, _ = self.lat.combined(sums=[self._energy_share(vecs[i]) for i in todo])
            for i, w in zip(todo, sums):
                out[i] = float(w)
                self._remember_energy(vecs[i], out[i])
        return out

    def forget_energies(self) -> None:
        """Drop every kept value of W (the pressure, the bonds or the start changed)."""
        self._energy_memo = []
        self._energy_known = []
        self._expected = None

    def _known_energy(self, X: PETSc.Vec):
        state = X.stateGet()
        for vec, kept_state, total in self._energy_known:
            if vec.handle == X.handle and kept_state == state:
                return total
        return None

    def _remember_energy(self, X: PETSc.Vec, total: float) -> None:
        # The Vec itself is kept, so that its address cannot pass to another Vec meanwhile.
        self._energy_known = self._energy_known[-2:] + [(X, X.stateGet(), total)]

    def _energy_share(self, X: PETSc.Vec) -> float:
        """This rank's share of W(X) - W(start) [J]."""
        U = self.padded(X)
        for kept, share in self._energy_memo:
            if np.array_equal(kept, U):
                return share
        _EV_OBJ.begin()
        lat, E, a, kf = self.lat, self.E, self.a, self.k_floor
        U0 = self._u_start
        V = U - U0
        total = 0.0
        for d in range(self.dim):
            hi, lo = self._spring_hi(d), self._spring_lo(d)
            dh = -(V[..., d][hi] - V[..., d][lo])
            h0 = self._h_start[d]
            # Each contact once: the one leaving each owned node along +d.
            total += contact_energy_change(h0 + dh, h0, dh, E, a, kf)[lat.upper(d)].sum()
            if self.shear:
                for c in range(self.dim):
                    if c != d:
                        step = V[..., c][hi] - V[..., c][lo]
                        # (1/2) k_t b step (2 before + step), before = delta_c - delta_ref at the start
                        de = self._half_kb[d] * step
                        de *= self._twice_before[(d, c)] + step
                        total += de[lat.upper(d)].sum()
        fixed = lat.owned(lat.node_fixed)
        f = self._pore_forces()
        v, u, u0 = lat.owned(V), lat.owned(U), lat.owned(U0)
        for d in range(self.dim):
            total -= np.where(fixed, 0.0, f[d] * v[..., d]).sum()
            total += np.where(fixed, 0.5 * self.k0 * v[..., d] * (u[..., d] + u0[..., d]), 0.0).sum()
        _EV_OBJ.end()
        self._energy_memo = self._energy_memo[-1:] + [(U, total)]
        return total

    # ------------------------------------------------------------ step lengths per segment
    def segment_derivatives(self, U: np.ndarray, V: np.ndarray, segments, S: np.ndarray):
        """Without shear, per node and component d: its share of the first and second derivative of
        the energy W(u - S Y) [J] with respect to the step length of the chain segment it belongs to,
        the other segments held (segment_search.py sums them per segment): ``-G . y`` and ``y . H y``
        at the trial displacement.  ``U``, ``V`` are the padded displacement and direction, ``S`` the
        padded step length per node and component (its halo from the neighbouring ranks);
        ``segments[d].whole_above`` (``whole_below``) says whether the contact above (below) a node is
        held whole by its segment, both ends moving."""
        lat, E, a, kf, dim = self.lat, self.E, self.a, self.k_floor, self.dim
        T = U - S * V
        h = self.springs(T)
        fixed = lat.owned(lat.node_fixed)
        f = self._pore_forces()
        y, t = lat.owned(V), lat.owned(T)
        first, second = [], []
        for d in range(dim):
            F = contact_force(h[d], E, a, kf)
            K = contact_stiffness(h[d], E, a, kf)
            grad = np.where(fixed, self.k0 * t[..., d], -(F[lat.lower(d)] - F[lat.upper(d)] + f[d]))
            yd = y[..., d]
            hi, lo = self._spring_hi(d), self._spring_lo(d)
            step = (V[..., d][hi] - V[..., d][lo])[lat.upper(d)]     # y(next) - y across the contact above
            seg = segments[d]
            # A contact inside the segment counts once (at its lower node) with both ends moving; one
            # at its end, with the segment's end moving alone.
            curvature = (np.where(seg.whole_above, K[lat.upper(d)] * step * step, K[lat.upper(d)] * yd * yd)
                         + np.where(seg.whole_below, 0.0, K[lat.lower(d)] * yd * yd)
                         + np.where(fixed, self.k0 * yd * yd, 0.0))
            first.append(-grad * yd)
            second.append(curvature)
        return first, second

    def formJacobian(self, snes, X, J, P):
        """The tangent stiffness [N/m] at X into P (and J)."""
        _EV_JAC.begin()
        lat, E, a, kf = self.lat, self.E, self.a, self.k_floor
        U = self.padded(X)
        h = self.springs(U)
        fixed = lat.owned(lat.node_fixed)
        if self.shear:
            slots = self._shear_slots(h, fixed)
        else:
            # Slots lower, centre, upper of the pattern (see __init__), rows (node, dof) interleaved.
            slots = [np.empty(lat.node_shape + (self.dim,)) for _ in range(3)]
            for d in range(self.dim):
                K = contact_stiffness(h[d], E, a, kf)                      # each spring once
                k_lo, k_hi = K[lat.lower(d)], K[lat.upper(d)]
                no_lo, no_hi = self._no_coupling(d)
                slots[0][..., d] = np.where(no_lo, 0.0, -k_lo)
                slots[1][..., d] = np.where(fixed, self.k0, k_lo + k_hi)
                slots[2][..., d] = np.where(no_hi, 0.0, -k_hi)
        self.pattern.fill(slots, P)
        self.slots = slots
        if J != P:
            J.assemble()
        _EV_JAC.end()
        return True

    def _no_coupling(self, d: int) -> tuple:
        """Owned nodes whose row has no entry for the lower (upper) neighbour along d: fixed nodes,
        and nodes whose neighbour is fixed (its column is eliminated)."""
        lat = self.lat

        def make():
            fixed, nfix = lat.owned(lat.node_fixed), lat.node_fixed
            return fixed | nfix[lat.nb_lo(d, nodes=True)], fixed | nfix[lat.nb_hi(d, nodes=True)]
        return lat.cached(("no_coupling", d), make)

    def _tangential_slots(self):
        """The tangential springs' part of the Jacobian, per (contact axis d, component c != d):
        the lower and upper neighbour slots and the two stiffnesses on the diagonal.  They depend on
        the bonds only, which are fixed within a solve: computed once per set of bonds."""
        if self._tangential is None:
            lat = self.lat
            self._tangential = {}
            for d, c in self.pairs:
                S = self.k_t * self._bond[d]
                s_lo, s_hi = S[lat.lower(d)], S[lat.upper(d)]
                no_lo, no_hi = self._no_coupling(d)
                self._tangential[(d, c)] = (np.where(no_lo, 0.0, -s_lo), np.where(no_hi, 0.0, -s_hi), s_lo, s_hi)
        return self._tangential

    def _shear_slots(self, h, fixed):
        """Jacobian slots with shear: centre, then lower and upper neighbour along each axis d; in
        the row of u_c the stiffness along c is Hertz's, along d != c the bonded k_t."""
        lat, dim = self.lat, self.dim
        slots = [np.empty(lat.node_shape + (dim,)) for _ in range(1 + 2 * dim)]
        tangential = self._tangential_slots()
        for c in range(dim):
            diag = 0.0
            for d in range(dim):
                if d == c:
                    K = contact_stiffness(h[d], self.E, self.a, self.k_floor)      # each spring once
                    s_lo, s_hi = K[lat.lower(d)], K[lat.upper(d)]
                    no_lo, no_hi = self._no_coupling(d)
                    slots[1 + 2 * d][..., c] = np.where(no_lo, 0.0, -s_lo)
                    slots[2 + 2 * d][..., c] = np.where(no_hi, 0.0, -s_hi)
                else:
                    slots[1 + 2 * d][..., c], slots[2 + 2 * d][..., c], s_lo, s_hi = tangential[(d, c)]
                diag = diag + s_lo + s_hi
            slots[0][..., c] = np.where(fixed, self.k0, diag)
        return slots

    # ------------------------------------------------------------ between steps
    def update_bonds(self, u: PETSc.Vec, bond: PETSc.Vec, ref: PETSc.Vec) -> int:
        """Between steps: a contact is bonded exactly when it is closed at ``u`` (a bonded one that
        opened loses its bond; an unbonded one that closed is bonded again, its reference set to its
        present tangential displacement).  Writes ``bond`` and ``ref``; returns the unbonded contacts."""
        lat, dim = self.lat, self.dim
        U = self.padded(u)
        h = [self._owned_contacts(hd, d) for d, hd in enumerate(self.springs(U))]   # one ghost exchange
        B = bond.getArray().reshape(lat.node_shape + (dim,))
        R = ref.getArray().reshape(lat.node_shape + (len(self.pairs),))
        unbonded = 0
        for d in range(dim):
            region = self._owned_region(d)
            closed = h[d] > 0
            was = B[..., d][region] > 0.5
            B[..., d][region] = closed
            for k, (e, c) in enumerate(self.pairs):
                if e == d:
                    delta = self._owned_contacts(U[..., c][self._spring_hi(d)] - U[..., c][self._spring_lo(d)], d)
                    R[..., k][region] = np.where(closed & ~was, delta, R[..., k][region])
            unbonded += int((~closed).sum())
        bond.assemble()
        ref.assemble()
        return lat.isum(unbonded)

    # ------------------------------------------------------------ derived fields
    def _owned_region(self, d: int) -> tuple:
        """Owned nodes -> those with a contact leaving them along +d (node index < N along d)."""
        lat = self.lat
        keep = min(lat.node_ends[d], lat.n) - lat.node_starts[d]
        return lat.along(d, slice(0, keep), slice(None))

    def _owned_contacts(self, per_spring, d: int):
        """An array shaped as springs()[d] -> the contacts leaving the owned nodes along +d."""
        return per_spring[self.lat.upper(d)][self._owned_region(d)]

    def contact_shares(self, u: PETSc.Vec) -> tuple[list, list]:
        """This rank's shares of the contact state at ``u``, to be reduced (``Lattice.combined``)
        alone or with other values: sums (open contacts, open contacts gaping wider than
        ``mechanics.warn_gap`` l) and maxima (widest gap [m], negative: the least contracted when
        none is open, inf where a contraction is not finite; largest contraction [m])."""
        fields = self.spring_fields(u)
        mins = [h.min() for h in fields if h.size]
        maxs = [h.max() for h in fields if h.size]
        local = -np.min(mins) if mins else 0.0          # np.min keeps a NaN, Python's max would not
        return ([sum(int((h <= 0).sum()) for h in fields), sum(int((-h > self.warn_gap).sum()) for h in fields)],
                [local if np.isfinite(local) else np.inf, max(maxs) if maxs else 0.0])

    def spring_fields(self, u: PETSc.Vec):
        """Owned blocks of the contractions per axis: the spring along d from each owned node, where
        one exists (node index < N along d); 2D: contraction_x (springs G(i,j)-G(i+1,j), i < N) and
        contraction_y (j < N)."""
        h = self.springs(self.padded(u))
        return tuple(self._owned_contacts(h[d], d) for d in range(self.dim))

    def throat_apertures(self, u: PETSc.Vec, r0: np.ndarray):
        """New radii [m] of the owned throats (one array per axis) at displacement ``u``, clipped to
        [r_min, r_max]; 0 where no throat exists.

        2D: the x-throat P(i,j)-P(i+1,j) crosses the vertical spring hy(i+1, j), the y-throat
        P(i,j)-P(i,j+1) the horizontal spring hx(i, j+1) (docs/model.md 10).  3D: the throat along d
        crosses the face of the cell at its upper side along d, a window bounded by two springs along
        each of the two other axes; their mean contractions give the window's sides (docs/model.md 13).
        """
        lat = self.lat
        U = self.padded(u)
        if self.dim == 2:
            ny, nx = lat.ny, lat.nx
            ux, uy = U[..., 0], U[..., 1]
            # padded node index of node (i, j) is (j - ys + 1, i - xs + 1)
            hy_e = self.h0 - (uy[2:ny + 2, 2:nx + 2] - uy[1:ny + 1, 2:nx + 2])      # spring (i+1, j)-(i+1, j+1)
            hx_n = self.h0 - (ux[2:ny + 2, 2:nx + 2] - ux[2:ny + 2, 1:nx + 1])      # spring (i, j+1)-(i+1, j+1)
            targets = (aperture(hy_e, r0[..., X], self.h0, self.l),
                       aperture(hx_n, r0[..., Y], self.h0, self.l))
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
