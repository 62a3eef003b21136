"""The lattice's geometry without PETSc: the disorder draw of the throat radii, the throat
numbering and the inlet block (docs/model.md sections 1 and 13).

Pure numpy: analysis scripts and references on one process (``global_apertures``) use it without
PETSc or MPI, and :class:`~hmpnm_petsc.grid.lattice.Lattice` draws its owned blocks from it.
"""
from __future__ import annotations

import numpy as np


def philox_uniform(seed: int, start: int, count: int) -> np.ndarray:
    """Uniform [0,1) numbers ``start .. start+count-1`` of the Philox stream keyed by ``seed``.

    Equal to ``numpy.random.Generator(numpy.random.Philox(key=seed)).random(start + count)[start:]``
    without generating the prefix: Philox-4x64 yields four 64-bit words per counter value and
    ``Generator.random`` consumes one word per double, so we advance the counter by ``start // 4``
    and drop ``start % 4`` values.
    """
    bitgen = np.random.Philox(key=seed)
    bitgen.advance(start // 4)
    skip = start % 4
    return np.random.Generator(bitgen).random(skip + count)[skip:]


def throat_grid(n: int, dim: int, axis: int) -> tuple[int, ...]:
    """Sizes (along x, y[, z]) of the grid of throats along ``axis``: N - 1 along it, N across."""
    return tuple(n - 1 if d == axis else n for d in range(dim))


def throat_offset(n: int, dim: int, axis: int) -> int:
    """Global number of the first throat along ``axis`` (docs/model.md sections 1 and 13): the
    throats along x come first, then y[, then z], each grid numbered x fastest."""
    return axis * (n - 1) * n ** (dim - 1)


def draw_apertures(n: int, a: float, disorder: float, seed: int, ranges, dim: int = 2):
    """Initial throat radii r [m] of the owned throats along each axis.

    Throat m (global numbering of :func:`throat_offset`) gets ``r_m = a/2 (1 + lambda (2 u_m - 1))``
    with ``u_m`` the m-th number of :func:`philox_uniform`, so the aperture of a throat depends on
    (seed, m) alone, whatever the rank layout.  ``ranges[axis]`` gives, per lattice axis, the owned
    global index ranges ``(start, end)`` of that axis's throat grid; the result for each axis is an
    array in numpy order ([k, j, i]).  The loop runs over owned grid *rows* (x-runs) once at
    start-up, never per step.
    """
    out = []
    for axis in range(dim):
        grid = throat_grid(n, dim, axis)
        rng = ranges[axis]
        (x0, x1) = rng[0]
        block = np.empty(tuple(e - s for s, e in reversed(rng)))
        if block.size:
            # Rows of the block (numpy order: k outer, j inner) and the global number of their first throat.
            lead = np.meshgrid(*[np.arange(s, e) for s, e in reversed(rng[1:])], indexing="ij")
            first = throat_offset(n, dim, axis) + x0
            stride = grid[0]
            for c, size in zip(reversed(lead), grid[1:]):
                first = first + stride * c.ravel()
                stride *= size
            rows = block.reshape(-1, x1 - x0)
            for r, m in enumerate(first):
                rows[r] = philox_uniform(seed, int(m), x1 - x0)
            block = 0.5 * a * (1.0 + disorder * (2.0 * block - 1.0))
        out.append(block)
    return out


def global_apertures(n: int, a: float, disorder: float, seed: int, dim: int = 2):
    """The whole lattice's initial radii [m], one array per axis in numpy order (2D: x-throats
    (N, N-1), y-throats (N-1, N)), as :func:`draw_apertures` gives them to any rank layout (for
    references and analysis on one process)."""
    ranges = [[(0, s) for s in throat_grid(n, dim, axis)] for axis in range(dim)]
    return draw_apertures(n, a, disorder, seed, ranges, dim)


def inlet_indices(n: int):
    """The indices along each axis of the inlet block (docs/model.md sections 1 and 13): the two
    central ones for even N; for odd N the centre and the next one up."""
    if n % 2 == 0:
        c = [n // 2 - 1, n // 2]
    else:
        c = [n // 2, n // 2 + 1]
    return np.array(c), np.array(c)


def inlet_mask(n, coords):
    """True where the global coordinates ``coords`` (one array per axis) lie in the inlet block."""
    c = inlet_indices(n)[0]
    return np.logical_and.reduce([np.isin(x, c) for x in coords])
