"""The pressure system: a fixed matrix pattern over all pores with the inlet super-node.

docs/model.md sections 2-3.  For a fixed set of open interface throats (the active set) the pressure
problem is a symmetric positive-definite system over all pores, with Dirichlet rows (outlet ring or
shell p = 0, trapped pores frozen) decoupled by eliminating their columns.  The inlet pores share one
pressure, so they are one *super-node*: the row of the inlet pore of lowest index carries the mass
balance of the whole inlet (all throats leaving the inlet block, source q), its unknown is ``P_in``,
and the other inlet rows are decoupled identities.  This is the constant-rate constraint in one
solve per active-set iteration instead of the two of the superposition ``Q0 + P_in Q1`` (same
solution: both solve the same linear problem exactly).

The pattern holds every lattice neighbour whatever its state, so values change but the pattern
never does: a multigrid preconditioner can reuse its set-up and no reallocation happens.  Rows are
in flux units [m^3/s]; Dirichlet rows are scaled by a reference conductance ``g_ref``.
"""
from __future__ import annotations

import math

import numpy as np
from petsc4py import PETSc

from .config import Config
from .lattice import FixedPattern, Lattice, inlet_indices


def reference_conductance(cfg: Config) -> float:
    """g [m^3/(s Pa)] of a throat of radius a/2 filled with defending fluid: the scale of the
    Dirichlet rows (docs/model.md 2.1, g = pi r^4 / (16 a mu))."""
    return float(math.pi * np.asarray(0.5 * cfg.a) ** 4 / (16.0 * cfg.a * cfg.fluids.mu_def))


class PressureSystem:
    """Matrix, right-hand side and solution Vecs of the pressure problem on ``lat``.

    Slots of a pore row are its face neighbours in :attr:`Lattice.stencil` order with the centre in
    the middle (2D: S, W, C, E, N).  ``x`` holds the pressure [Pa] (``P_in`` in the super-node row).
    """

    def __init__(self, lat: Lattice, cfg: Config):
        self.lat, self.cfg = lat, cfg
        self._setup_inlet()
        idx = np.where(lat.inlet, self.rep_petsc, lat.petsc_index)   # inlet neighbours -> super-node
        # Inlet rows are decoupled identities (centre only); the super-node row is the pattern's long
        # row: [itself, every external neighbour].
        stencil = lat.stencil
        nbs = [idx[lat.nb_lo(d) if side < 0 else lat.nb_hi(d)] for d, side in stencil]
        self.centre = lat.dim
        cols = np.stack(nbs[:lat.dim] + [lat.owned(lat.petsc_index)] + nbs[lat.dim:], axis=-1).astype(PETSc.IntType)
        inlet_own = lat.owned(lat.inlet)
        centre = cols[inlet_own, self.centre]
        cols[inlet_own, :] = -1
        cols[inlet_own, self.centre] = centre
        long_row = None
        if self.rep_local is not None:
            long_row = (int(np.ravel_multi_index(self.rep_local, lat.shape)),
                        np.concatenate([[self.rep_petsc], self.ext_nb_petsc]))
        nloc = int(np.prod(lat.shape))
        self.pattern = FixedPattern(lat.comm, cols.reshape(nloc, len(stencil) + 1), lat.n_pores, long_row)
        self.mat = self.pattern.mat
        self.g_ref = reference_conductance(cfg)
        self.b = self.mat.createVecLeft()
        self.x = lat.pore_vec()

    def destroy(self) -> None:
        for obj in (self.mat, self.b, self.x):
            obj.destroy()

    # ------------------------------------------------------------ the super-node
    def _setup_inlet(self):
        """Representative inlet pore and the throats leaving the inlet block."""
        lat = self.lat
        c = [int(v) for v in inlet_indices(lat.n)[0]]
        first = (min(c),) * lat.dim
        self.rep_petsc = int(lat._petsc_index(*[np.array([v]) for v in first])[0])
        self.rep_local = None
        if all(s <= v < e for v, s, e in zip(first, lat.starts, lat.ends)):
            self.rep_local = tuple(v - s for v, s in zip(reversed(first), reversed(lat.starts)))
        # Every throat from an inlet pore to a non-inlet pore, in a global order: inlet pores in
        # natural order (x fastest), then the directions of the stencil.
        ext = []
        for pore in np.ndindex(*(len(c),) * lat.dim):
            ijk = tuple(c[q] for q in reversed(pore))             # pore = (k,) j, i indices
            for slot, (d, side) in enumerate(lat.stencil):
                nb = list(ijk)
                nb[d] += side
                if nb[d] not in c:
                    ext.append((ijk, slot))
        self.ext = ext
        self.ext_nb_petsc = np.array(
            [lat._petsc_index(*[np.array([v + (side if d == e else 0)]) for e, v in enumerate(ijk)])[0]
             for ijk, slot in ext for d, side in [lat.stencil[slot]]], dtype=np.int64)
        # Where each external throat sits in this rank's padded arrays (owned inlet cells only).
        own = np.array([all(s <= v < e for v, s, e in zip(ijk, lat.starts, lat.ends)) for ijk, _ in ext], dtype=bool)
        pos = np.array([[v - s + 1 for v, s in zip(reversed(ijk), reversed(lat.starts))] for ijk, _ in ext],
                       dtype=np.int64).reshape(len(ext), lat.dim)
        slots = np.array([slot for _, slot in ext], dtype=np.int64)
        self._ext_own = own
        self._ext_pos = pos[own]              # padded (k,) j, i of the inlet pore
        self._ext_slot = slots[own]

    def _ext_values(self, g, cs, dirichlet):
        """Conductance, capillary source (at the inlet side) and Dirichlet flag of each external
        throat, summed over ranks (each entry comes from exactly one rank, so the sum is exact)."""
        lat = self.lat
        m = len(self.ext)
        pos, slots = self._ext_pos, self._ext_slot
        gv = np.zeros(len(slots))
        cv = np.zeros(len(slots))
        nb = pos.copy()
        for slot, (d, side) in enumerate(lat.stencil):
            sel = slots == slot
            if not sel.any():
                continue
            ax = lat.np_axis(d)
            face = pos[sel].copy()
            if side < 0:
                face[:, ax] -= 1              # the throat on the lower face is stored one cell down
            nb[sel, ax] += side
            gv[sel] = g[d][tuple(face.T)]
            cv[sel] = side * cs[d][tuple(face.T)] if np.ndim(cs[d]) else 0.0
        out_g, out_c, out_d = np.zeros(m), np.zeros(m), np.zeros(m)
        out_g[self._ext_own] = gv
        out_c[self._ext_own] = cv
        out_d[self._ext_own] = dirichlet[tuple(nb.T)] if len(slots) else []
        packed = np.concatenate([out_g, out_c, out_d])
        out = np.empty_like(packed)
        lat.mpi.Allreduce(packed, out)
        return out[:m], out[m:2 * m], out[2 * m:] > 0.5

    # ------------------------------------------------------------ assembly
    def assemble(self, th, open_, dirichlet, value0, p_guess):
        """Matrix and right-hand side for the throat data ``th`` (flow.Throats) and the open interface
        throats ``open_`` (one padded mask per axis); ``dirichlet`` and ``value0`` padded pore arrays
        (p fixed to value0 where dirichlet), ``p_guess`` the warm start of the inlet rows."""
        lat = self.lat
        dim = lat.dim
        g = [th.g_on[d] + np.where(open_[d], th.g[d], 0.0) for d in range(dim)]
        stencil = lat.stencil
        g_nb = [g[d][lat.face_lo(d) if side < 0 else lat.face_hi(d)] for d, side in stencil]
        d_nb = [dirichlet[lat.nb_lo(d) if side < 0 else lat.nb_hi(d)] for d, side in stencil]
        d_own = lat.owned(dirichlet)
        inlet_own = lat.owned(lat.inlet)
        decoupled = d_own | inlet_own
        vals = [np.where(decoupled | dn, 0.0, -gk) for gk, dn in zip(g_nb, d_nb)]
        diag = g_nb[0]
        for gk in g_nb[1:]:                   # one fixed order of addition (the stencil's)
            diag = diag + gk
        vals.insert(self.centre, np.where(decoupled, self.g_ref, diag))

        # Capillary sources of open interface throats: b_full += g Pc, b_nonfull -= g Pc.
        cs = [np.where(open_[d], th.g[d] * np.where(np.isfinite(th.pc[d]), th.pc[d], 0.0) * th.orient[d], 0.0)
              for d in range(dim)]
        cap = cs[0][lat.face_hi(0)] - cs[0][lat.face_lo(0)]
        for d in range(1, dim):
            cap = cap + cs[d][lat.face_hi(d)] - cs[d][lat.face_lo(d)]
        # Decoupled inlet rows take the warm-start value, so they start with zero residual.
        b = np.where(d_own, self.g_ref * lat.owned(value0),
                     np.where(inlet_own, self.g_ref * lat.owned(p_guess), cap))

        g_x, cap_x, dir_x = self._ext_values(g, cs, dirichlet)
        row = ()
        if self.rep_local is not None:
            # The super-node row, in the column order of its long row: [P_in, external neighbours].
            row = np.concatenate([[g_x.sum()], np.where(dir_x, 0.0, -g_x)])
            b[self.rep_local] = self.cfg.injection.rate + cap_x.sum()
        self.pattern.fill(vals, long_values=row)
        self.b.getArray()[:] = b.ravel()
        self.b.assemble()
        return cs

    def p_in(self, dirichlet, value0) -> float:
        """P_in from the super-node; set inlet and Dirichlet pores to their exact values (the KSP
        solves the decoupled rows only to tolerance).  Returns P_in on every rank."""
        lat = self.lat
        x = self.x.getArray()
        p_in = x[np.ravel_multi_index(self.rep_local, lat.shape)] if self.rep_local is not None else 0.0
        p_in = lat.sum(p_in)
        d = lat.owned(dirichlet).ravel()
        x[d] = lat.owned(value0).ravel()[d]
        x[lat.owned(lat.inlet).ravel()] = p_in
        self.x.assemble()
        return p_in
