"""Exact parallel solve of the spring chains: the mechanics preconditioner (docs/model.md section 10).

The tangent stiffness of axial springs is a set of independent tridiagonal chains: the u_d of the
nodes of one line along axis d.  The node DMDA cuts every chain into segments, one per rank of the
process line along d.  This module solves all chains exactly with a partitioned elimination (the
"SPIKE" scheme of parallel tridiagonal solvers), so that a rank's work is its own nodes and its
traffic is two values per chain it cuts, the size of its subdomain boundary:

1. Each rank factorises its segments once per Jacobian (LAPACK ``dpttrf``, all chains of an axis as
   one tridiagonal matrix with zero couplings between chains) and solves
   ``A y = b``, ``A v = a e_first``, ``A w = c e_last``, where ``a`` and ``c`` are the segment's
   couplings to the neighbouring ranks' end nodes.  The segment's solution is then
   ``x = y - v x_left - w x_right`` with ``x_left`` the last value of the lower rank and ``x_right``
   the first value of the upper rank.
2. The first and last entries of y, v, w of every segment give the reduced system of a chain:
   2 P_d unknowns (first and last value of each of the P_d segments),
   ``f_r + v1_r l_(r-1) + w1_r f_(r+1) = y1_r`` and ``l_r + vm_r l_(r-1) + wm_r f_(r+1) = ym_r``.
   The chains of a process line are shared out among its ranks (rank q of the line solves a
   contiguous 1/P_d of them), so the end values travel in a transpose: every rank sends two values
   per chain it cuts and receives as many, whatever P_d.  The transpose is a PETSc star forest
   (PetscSF), so PETSc's log counts its messages under the caller's event.
3. The solved interface values go back the same way, and each rank finishes its segments.

The reduced matrices are inverted once per Jacobian (size 2 P_d, for the chains a rank solves);
a preconditioner application is one LAPACK ``dpttrs`` per axis, two transposes per axis that
P_d > 1, and a batched 2 P_d x 2 P_d product.  Being the exact inverse of an SPD matrix (up to
rounding), it is symmetric and CG converges in one iteration on any number of ranks.
"""
from __future__ import annotations

import atexit
import weakref

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc
from scipy.linalg import lapack

from ..core.errors import SolverError
from ..grid.lattice import Lattice

# SF units: per chain, the two end values of a segment (or the four of the set-up)
_UNITS = {k: MPI.DOUBLE.Create_contiguous(k).Commit() for k in (2, 4)}


class _AxisChains:
    """The chains along one axis d: this rank's segments, their share-out and the transpose SF."""

    def __init__(self, lat: Lattice, d: int):
        self.d = d
        self.axis = lat.dim - 1 - d                          # numpy axis of d in node_shape
        self.m = lat.node_sizes[d]                           # nodes of a segment
        self.C = int(np.prod(lat.node_sizes)) // self.m      # chains cut by this rank's line
        self.P, self.r = lat.procs[d], lat.proc_coords[d]
        self.has_lo, self.has_hi = self.r > 0, self.r < self.P - 1
        # Chains of the line shared out: rank q of the line solves chains bounds[q]:bounds[q+1].
        self.bounds = np.array([self.C * q // self.P for q in range(self.P + 1)])
        self.G = int(self.bounds[self.r + 1] - self.bounds[self.r])
        self.sf = None
        if self.P > 1:
            stride = int(np.prod(lat.procs[:d]))
            line = lat.comm.getRank() - self.r * stride + stride * np.arange(self.P)   # global ranks
            k = np.arange(self.C)
            q = np.searchsorted(self.bounds, k, side="right") - 1                    # solver of chain k
            remote = np.stack([line[q], (k - self.bounds[q]) * self.P + self.r], axis=1)
            self.sf = PETSc.SF().create(comm=lat.comm)
            self.sf.setGraph(self.G * self.P, None, remote.astype(PETSc.IntType).ravel())
            self.sf.setUp()
        self.df = self.ef = self.v = self.w = self.R_inv = None

    def chains(self, field: np.ndarray) -> np.ndarray:
        """(C, m) copy of an owned node field's component d, each row one segment in chain order."""
        return np.ascontiguousarray(np.moveaxis(field[..., self.d], self.axis, -1)).reshape(self.C, self.m)

    def put(self, out: np.ndarray, x: np.ndarray) -> None:
        """Write (C, m) segment values into component d of an owned node field."""
        shape = np.moveaxis(out[..., self.d], self.axis, -1).shape
        np.moveaxis(out[..., self.d], self.axis, -1)[...] = x.reshape(shape)

    def _to_solvers(self, ends: np.ndarray) -> np.ndarray:
        """(C, k) end values of this rank's segments -> (G, P, k) for the chains this rank solves."""
        k = ends.shape[1]
        roots = np.zeros((self.G * self.P, k))
        ends = np.ascontiguousarray(ends)
        self.sf.reduceBegin(_UNITS[k], ends, roots, MPI.REPLACE)
        self.sf.reduceEnd(_UNITS[k], ends, roots, MPI.REPLACE)
        return roots.reshape(self.G, self.P, k)

    def _from_solvers(self, roots: np.ndarray) -> np.ndarray:
        """(G, P, 2) values for each segment of the chains this rank solves -> (C, 2) for its own."""
        leaves = np.zeros((self.C, 2))
        roots = np.ascontiguousarray(roots).reshape(-1, 2)
        self.sf.bcastBegin(_UNITS[2], roots, leaves, MPI.REPLACE)
        self.sf.bcastEnd(_UNITS[2], roots, leaves, MPI.REPLACE)
        return leaves

    def _local_solve(self, b: np.ndarray) -> np.ndarray:
        b = b.reshape(self.C * self.m, -1)
        x, info = lapack.dpttrs(self.df, self.ef, b)
        PETSc.Log.logFlops(5.0 * b.size)                      # L D L^T solve: 5 flops per entry
        return x.reshape(self.C, self.m, -1)

    def factorise(self, diag, upper) -> int:
        """Factorise this rank's segments from the stiffness rows (owned node fields: diagonal and
        coupling to the upper neighbour along d).  Returns LAPACK's info (0: positive definite)."""
        D, Up = self.chains(diag), self.chains(upper)
        e = Up.copy()
        e[:, -1] = 0.0                                       # no coupling between chains, or across ranks
        self.df, self.ef, info = lapack.dpttrf(D.ravel(), e.ravel()[:-1])
        PETSc.Log.logFlops(3.0 * D.size)
        if info != 0:
            # Not positive definite: every solve of these segments gives NaN (see ChainSolver.setUp).
            self.df = np.full_like(self.df, np.nan)
        return int(info)

    def segment_ends(self, field: np.ndarray, last: bool) -> np.ndarray:
        """(C,) component d of an owned node field at the first (or last) node of every segment,
        in the order of :meth:`chains` (without copying the whole field)."""
        return np.moveaxis(field[..., self.d], self.axis, -1)[..., -1 if last else 0].reshape(self.C)

    def couple(self, lower, upper) -> None:
        """The reduced systems of the chains this rank solves (after :meth:`factorise` on every
        rank of the line): couplings to the neighbouring ranks' end nodes."""
        if self.P == 1:
            return
        # Couplings to the neighbouring ranks' end nodes; none at the ends of the line.
        rhs = np.zeros((self.C, self.m, 2))
        if self.has_lo:
            rhs[:, 0, 0] = self.segment_ends(lower, last=False)
        if self.has_hi:
            rhs[:, -1, 1] = self.segment_ends(upper, last=True)
        vw = self._local_solve(rhs)
        self.v, self.w = vw[..., 0], vw[..., 1]
        ends = self._to_solvers(np.stack([self.v[:, 0], self.v[:, -1], self.w[:, 0], self.w[:, -1]], axis=1))
        V, W = ends[..., :2], ends[..., 2:]                  # (G, P, 2): v1, vm and w1, wm
        # Reduced matrix per chain: unknowns f_r = 2r, l_r = 2r + 1.
        P, G = self.P, self.G
        R = np.zeros((G, 2 * P, 2 * P))
        r = np.arange(P)
        R[:, 2 * r, 2 * r] = 1.0
        R[:, 2 * r + 1, 2 * r + 1] = 1.0
        lo, hi = r[1:], r[:-1]                               # segments with a lower / upper neighbour
        R[:, 2 * lo, 2 * lo - 1] = V[:, lo, 0]               # f_r: v1_r l_(r-1)
        R[:, 2 * lo + 1, 2 * lo - 1] = V[:, lo, 1]           # l_r: vm_r l_(r-1)
        R[:, 2 * hi, 2 * hi + 2] = W[:, hi, 0]               # f_r: w1_r f_(r+1)
        R[:, 2 * hi + 1, 2 * hi + 2] = W[:, hi, 1]           # l_r: wm_r f_(r+1)
        try:
            self.R_inv = np.linalg.inv(R) if G else R
        except np.linalg.LinAlgError:       # NaN from a failed factorisation on a rank of the line
            self.R_inv = np.full_like(R, np.nan)
        PETSc.Log.logFlops(2.0 * G * (2 * P) ** 3)

    def apply(self, b_field: np.ndarray, out: np.ndarray) -> None:
        """Exact solve of the chains along d for the owned node field ``b_field``, into ``out``."""
        y = self._local_solve(self.chains(b_field))[..., 0]
        if self.P > 1:
            Y = self._to_solvers(np.stack([y[:, 0], y[:, -1]], axis=1)).reshape(self.G, 2 * self.P)
            z = np.einsum("gij,gj->gi", self.R_inv, Y)       # f_0, l_0, f_1, l_1, ...
            # Segment r needs x_left = l_(r-1) and x_right = f_(r+1) (0 beyond the line's ends).
            zpad = np.concatenate([np.zeros((self.G, 1)), z, np.zeros((self.G, 1))], axis=1)
            r = np.arange(self.P)
            sides = np.stack([zpad[:, 2 * r], zpad[:, 2 * r + 3]], axis=2)          # (G, P, 2)
            xs = self._from_solvers(sides)
            y = y - self.v * xs[:, :1] - self.w * xs[:, 1:]
            PETSc.Log.logFlops(2.0 * self.G * (2 * self.P) ** 2 + 4.0 * y.size)
        self.put(out, y)

    def destroy(self) -> None:
        if self.sf is not None:
            self.sf.destroy()


class ChainSolver:
    """PETSc ``PC.Type.PYTHON`` context: the exact inverse of the chains' tangent stiffness.

    The mechanics solver hands it the three stiffness rows it assembled into the Jacobian
    (:meth:`set_rows`) before PETSc sets the preconditioner up."""

    def __init__(self, lat: Lattice):
        self.lat = lat
        self.axes = [_AxisChains(lat, d) for d in range(lat.dim)]
        self.rows = None
        self.infos = np.zeros(lat.dim, dtype=np.int64)   # LAPACK's info per axis at the last set-up
        self.step = 0                    #: the step being solved (MechanicsSolver sets it; for errors)
        self.pc = None
        _LIVE.add(self)

    def attach(self, pc: PETSc.PC) -> None:
        """Make this the preconditioner ``pc`` (type python)."""
        pc.setType(PETSc.PC.Type.PYTHON)
        pc.setPythonContext(self)
        self.pc = pc

    def set_rows(self, diag: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        """Owned node fields (node_shape + (dim,)) of the Jacobian's rows: diagonal, coupling to the
        lower and to the upper chain neighbour [N/m]."""
        self.rows = (diag, lower, upper)

    # PETSc's python-PC interface
    def setUp(self, pc) -> None:
        """Factorise and couple the segments.  A segment whose stiffness is not positive definite
        is not an error here: its factor is NaN, so every application gives NaN there, and CG's
        next global dot product is NaN on every rank (KSP_DIVERGED_NANORINF, then the SNES fails
        on every rank alike).  The mechanics solver then asks :meth:`check` why.  So no rank
        stops alone (which would leave the others waiting in the transposes of couple()), and a
        set-up costs no reduction."""
        if self.rows is None:
            raise SolverError("mechanics chain solver", self.step, "no stiffness", "set_rows() before the solve")
        diag, lower, upper = self.rows
        self.infos = np.array([ax.factorise(diag, upper) for ax in self.axes], dtype=np.int64)
        for ax in self.axes:
            ax.couple(lower, upper)

    def check(self) -> None:
        """After a failed solve, on every rank: raise the set-up's failure if a rank had one
        (collective)."""
        worst = np.empty_like(self.infos)
        self.lat.mpi.Allreduce(np.abs(self.infos), worst, op=MPI.MAX)
        if worst.any():
            axes = ", ".join("xyz"[d] for d in np.flatnonzero(worst))
            raise SolverError("mechanics chain solver", self.step, "stiffness not positive definite",
                              f"LAPACK dpttrf on the chains along {axes}, largest |info| {int(worst.max())}")

    def apply(self, pc, x: PETSc.Vec, y: PETSc.Vec) -> None:
        lat = self.lat
        b = x.getArray(readonly=True).reshape(lat.node_shape + (lat.dim,))
        out = lat.nodes(y)
        for ax in self.axes:
            ax.apply(b, out)

    applyTranspose = apply                                   # symmetric

    # Not named destroy(): PETSc would call that from PCDestroy.  MechanicsSolver.destroy() calls
    # it (after destroying the SNES), and so does the exit handler below for a solver left alive.
    def free(self) -> None:
        if self.pc is not None and self.pc.handle and self.pc.getType() == PETSc.PC.Type.PYTHON:
            self.pc.setType(PETSc.PC.Type.NONE)               # drops the PC's reference to self
        self.pc = None
        for ax in self.axes:
            ax.destroy()
        _LIVE.discard(self)


# Solvers a script left alive.  A python PC whose SNES is collected during interpreter teardown
# releases its context when Python is half gone, and crashes (SIGSEGV after the last line of the
# script, measured with petsc4py 3.18).  atexit runs this while Python is whole and before
# petsc4py's finaliser, which was registered earlier, at the import of petsc4py.
_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _free_live() -> None:
    for solver in list(_LIVE):
        solver.free()
