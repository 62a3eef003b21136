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

from ..core.config import Config
from ..grid.disorder import inlet_indices
from ..grid.lattice import Lattice
from .fixed_pattern import FixedPattern


#: The log event of the flow's assembly (throat classes and the system), -log_view's "hmpnm.flow.assembly".
EV_ASSEMBLY = PETSc.Log.Event("hmpnm.flow.assembly")

def reference_conductance(cfg: Config) -> float:
    """g [m^3/(s Pa)] of a throat of radius a/2 filled with defending fluid: the scale of the
    Dirichlet rows (docs/model.md 2.1, g = pi r^4 / (16 a mu))."""
    return float(math.pi * np.asarray(0.5 * cfg.a) ** 4 / (16.0 * cfg.a * cfg.fluids.mu_def))


def _conductance(th, open_, d: int, idx=Ellipsis):
    """Conductance [m^3/(s Pa)] of the throats along d (at ``idx`` of the padded throat arrays):
    those that conduct whatever the active set, and open interface throats."""
    return th.g_on[d][idx] + np.where(open_[d][idx], th.g[d][idx], 0.0)


def _capillary_source(th, open_, d: int, idx=Ellipsis):
    """g Pc [m^3/s] of the open interface throats along d, signed by their orientation (0 elsewhere)."""
    pc = th.pc[d][idx]
    return np.where(open_[d][idx], th.g[d][idx] * np.where(np.isfinite(pc), pc, 0.0) * th.orient[d][idx], 0.0)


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
        self.b = lat.local_writes(self.mat.createVecLeft())
        self.x = lat.pore_vec()
        self._kept = None                       # (inputs, open set) of the last assembly in this step

    def destroy(self) -> None:
        for obj in (self.mat, self.b, self.x):
            obj.destroy()

    # ------------------------------------------------------------ the super-node
    def _setup_inlet(self):
        """Representative inlet pore and the throats leaving the inlet block."""
        lat = self.lat
        c = [int(v) for v in inlet_indices(lat.n)[0]]
        first = (min(c),) * lat.dim
        self.rep_petsc = int(lat.pore_index(*[np.array([v]) for v in first])[0])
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
            [lat.pore_index(*[np.array([v + (side if d == e else 0)]) for e, v in enumerate(ijk)])[0]
             for ijk, slot in ext for d, side in [lat.stencil[slot]]], dtype=np.int64)
        # Where each external throat sits in this rank's padded arrays (owned inlet cells only).
        own = np.array([all(s <= v < e for v, s, e in zip(ijk, lat.starts, lat.ends)) for ijk, _ in ext], dtype=bool)
        pos = np.array([[v - s + 1 for v, s in zip(reversed(ijk), reversed(lat.starts))] for ijk, _ in ext],
                       dtype=np.int64).reshape(len(ext), lat.dim)
        slots = np.array([slot for _, slot in ext], dtype=np.int64)
        self._ext_own = own
        self._ext_pos = pos[own]              # padded (k,) j, i of the inlet pore
        self._ext_slot = slots[own]
        # Per stencil slot: which external throats, their axis and side, and where they sit in the
        # padded throat arrays (the throat on a lower face is stored one cell down); and the
        # padded cell of each one's outer neighbour.
        pos, slots = self._ext_pos, self._ext_slot
        nb = pos.copy()
        self._ext_faces = []
        for slot, (d, side) in enumerate(lat.stencil):
            sel = slots == slot
            if not sel.any():
                continue
            ax = lat.np_axis(d)
            face = pos[sel].copy()
            if side < 0:
                face[:, ax] -= 1
            nb[sel, ax] += side
            self._ext_faces.append((sel, d, side, tuple(face.T)))
        self._ext_nb = tuple(nb.T)

    def ext_share(self, th, open_, dirichlet) -> np.ndarray:
        """This rank's entries of the super-node's external throats for the open set ``open_``:
        conductance, capillary source (at the inlet side) and the Dirichlet flag of the outer
        neighbour, packed, zero where another rank holds the throat.  Each entry comes from exactly
        one rank, so their sum over the ranks is exact: a caller may sum them together with other
        values in one reduction and give the sum to :meth:`assemble` (``ext``)."""
        m = len(self.ext)
        gv = np.zeros(len(self._ext_slot))
        cv = np.zeros(len(self._ext_slot))
        for sel, d, side, idx in self._ext_faces:
            gv[sel] = _conductance(th, open_, d, idx)
            cv[sel] = side * _capillary_source(th, open_, d, idx)
        out_g, out_c, out_d = np.zeros(m), np.zeros(m), np.zeros(m)
        out_g[self._ext_own] = gv
        out_c[self._ext_own] = cv
        out_d[self._ext_own] = dirichlet[self._ext_nb] if len(self._ext_slot) else []
        return np.concatenate([out_g, out_c, out_d])

    def _ext_values(self, th, open_, dirichlet, ext=None):
        """Conductance, capillary source and Dirichlet flag of each external throat on every rank:
        ``ext`` (the sum over ranks of :meth:`ext_share`) or one reduction of it here."""
        if ext is None:
            packed = self.ext_share(th, open_, dirichlet)
            ext = np.empty_like(packed)
            self.lat.mpi.Allreduce(packed, ext)
        m = len(self.ext)
        return ext[:m], ext[m:2 * m], ext[2 * m:] > 0.5

    # ------------------------------------------------------------ assembly
    def assemble(self, th, open_, dirichlet, value0, p_guess, ext=None) -> None:
        """Matrix and right-hand side for the throat data ``th`` (flow.Throats) and the open interface
        throats ``open_`` (one padded mask per axis); ``dirichlet`` and ``value0`` padded pore arrays
        (p fixed to value0 where dirichlet), ``p_guess`` the warm start of the inlet rows.

        Within one step only the open set changes from one active-set iteration to the next (the
        same ``th``, ``dirichlet``, ``value0`` and ``p_guess``): then only the rows of the pores at
        the throats that opened or closed are computed again, with the same operations in the
        same order as a whole assembly, so the matrix and right-hand side are bit for bit those of
        one (tests/test_solvers.py).  At N = 1024 the whole one is ~0.15 s per active-set
        iteration on one rank, of 6-10 iterations per late batched step.  :meth:`forget` ends the
        step (it drops the references to the step's arrays).  ``ext``: the super-node's external
        throats for ``open_`` summed over ranks (:meth:`ext_share`), where the caller has reduced
        them already; otherwise the assembly reduces them.  Collective."""
        key = (th, dirichlet, value0, p_guess)
        kept = self._kept
        if kept is not None and all(a is b for a, b in zip(kept[0], key)):
            self._assemble_changed(th, open_, dirichlet, value0, p_guess, kept[1], ext)
        else:
            self._assemble_all(th, open_, dirichlet, value0, p_guess, ext)
        self._kept = (key, open_)

    def forget(self) -> None:
        """The next assembly is a whole one (the end of a step's pressure solve)."""
        self._kept = None

    def _assemble_all(self, th, open_, dirichlet, value0, p_guess, ext) -> None:
        vals, b = self._row_values(th, open_, dirichlet, value0, p_guess)
        row, b_rep = self._super_node(th, open_, dirichlet, ext)
        if b_rep is not None:
            b[self.rep_local] = b_rep
        self.pattern.fill(vals, long_values=row)
        self.b.getArray()[:] = b.ravel()
        self.b.assemble()

    def _assemble_changed(self, th, open_, dirichlet, value0, p_guess, before, ext) -> None:
        """Rows of the pores at the throats whose open state differs from ``before``."""
        lat = self.lat
        rows = []
        for d in range(lat.dim):
            ax = lat.np_axis(d)
            changed = np.nonzero(open_[d] != before[d])         # padded coordinates of the throats
            for side in (0, 1):                                  # the throat's lower, upper cell
                cell = [c + (side if a == ax else 0) for a, c in enumerate(changed)]
                inside = np.logical_and.reduce([(c >= 1) & (c <= n) for c, n in zip(cell, lat.shape)])
                rows.append(np.ravel_multi_index([c[inside] - 1 for c in cell], lat.shape))
        flat = np.unique(np.concatenate(rows))
        if flat.size:
            vals, b = self._row_values(th, open_, dirichlet, value0, p_guess,
                                       np.unravel_index(flat, lat.shape))
            self.pattern.set_rows(flat, vals)
        row, b_rep = self._super_node(th, open_, dirichlet, ext)
        self.pattern.set_long(row)
        self.pattern.load(self.pattern.values)
        barr = self.b.getArray()
        if flat.size:
            barr[flat] = b
        if b_rep is not None:
            barr[np.ravel_multi_index(self.rep_local, lat.shape)] = b_rep
        self.b.assemble()

    def _row_values(self, th, open_, dirichlet, value0, p_guess, rows=None):
        """Slot values and right-hand side of every owned row (``rows`` None: views of the padded
        arrays through the lattice's index ranges) or of the owned rows ``rows`` (numpy-order
        coordinate arrays: the same index ranges shifted to those rows).  One formula for both, so
        that an assembly of the changed rows is a whole one's bit for bit.  The super-node row is
        :meth:`_super_node`'s."""
        lat = self.lat
        dim = lat.dim
        if rows is None:
            def pick(where):
                return where
            g = [_conductance(th, open_, d) for d in range(dim)]
            cs = [_capillary_source(th, open_, d) for d in range(dim)]

            def g_at(d, where):
                return g[d][where]

            def cs_at(d, where):
                return cs[d][where]
        else:
            def pick(where):                  # a range's start, shifted to each of the rows
                return tuple(r + s.start for r, s in zip(rows, where))

            def g_at(d, where):
                return _conductance(th, open_, d, pick(where))

            def cs_at(d, where):
                return _capillary_source(th, open_, d, pick(where))
        stencil = lat.stencil
        g_nb = [g_at(d, lat.face_lo(d) if side < 0 else lat.face_hi(d)) for d, side in stencil]
        d_nb = [dirichlet[pick(lat.nb_lo(d) if side < 0 else lat.nb_hi(d))] for d, side in stencil]
        own = pick((slice(1, -1),) * dim)                      # lat.owned
        d_own = dirichlet[own]
        inlet_own = lat.inlet[own]
        decoupled = d_own | inlet_own
        vals = [np.where(decoupled | dn, 0.0, -gk) for gk, dn in zip(g_nb, d_nb)]
        diag = g_nb[0]
        for gk in g_nb[1:]:                   # one fixed order of addition (the stencil's)
            diag = diag + gk
        vals.insert(self.centre, np.where(decoupled, self.g_ref, diag))

        # Capillary sources of open interface throats: b_full += g Pc, b_nonfull -= g Pc.
        cap = cs_at(0, lat.face_hi(0)) - cs_at(0, lat.face_lo(0))
        for d in range(1, dim):
            cap = cap + cs_at(d, lat.face_hi(d)) - cs_at(d, lat.face_lo(d))
        # Decoupled inlet rows take the warm-start value, so they start with zero residual.
        b = np.where(d_own, self.g_ref * value0[own],
                     np.where(inlet_own, self.g_ref * p_guess[own], cap))
        return vals, b

    def _super_node(self, th, open_, dirichlet, ext=None):
        """The super-node row's values, in the column order of its long row ([P_in, external
        neighbours]), and its right-hand side; () and None on ranks without it.  Collective
        unless ``ext`` is given (see :meth:`assemble`)."""
        g_x, cap_x, dir_x = self._ext_values(th, open_, dirichlet, ext)
        if self.rep_local is None:
            return (), None
        return (np.concatenate([[g_x.sum()], np.where(dir_x, 0.0, -g_x)]),
                self.cfg.injection.rate + cap_x.sum())

    def p_in(self, dirichlet, value0) -> float:
        """P_in from the super-node; set inlet and Dirichlet pores to their exact values (the KSP
        solves the decoupled rows only to tolerance).  Returns P_in on every rank.  Collective."""
        p_in = self.lat.sum(self.p_in_share(dirichlet, value0))
        self.set_p_in(p_in)
        return p_in

    def p_in_share(self, dirichlet, value0) -> float:
        """:meth:`p_in` without its reduction: this rank's share of P_in (the super-node's value on
        its rank, 0 elsewhere, so that the sum over ranks is exact), with the Dirichlet pores set.
        The caller sums the shares in a reduction of its own and gives the sum to
        :meth:`set_p_in`; until then the inlet pores hold the KSP's values."""
        lat = self.lat
        x = self.x.getArray()
        share = x[np.ravel_multi_index(self.rep_local, lat.shape)] if self.rep_local is not None else 0.0
        d = lat.owned(dirichlet).ravel()
        x[d] = lat.owned(value0).ravel()[d]
        self.x.assemble()
        return float(share)

    def set_p_in(self, p_in: float) -> None:
        """Every inlet pore to P_in [Pa] in the solution Vec."""
        self.x.getArray()[self.lat.owned(self.lat.inlet).ravel()] = p_in
        self.x.assemble()
