"""The grain contact law and the pore-pressure load, as pure functions of arrays (docs/model.md
section 10; the cubic lattice in section 13): Hertz force and stiffness, the regularised force of
open contacts, the initial contraction under confinement, the throat aperture of a contraction,
and the forces the pore pressure puts on the grains."""
from __future__ import annotations

import math

import numpy as np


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


def contact_energy(h, modulus: float, a: float, k_floor: float):
    """Phi(h) [J], the energy of a contact whose derivative is :func:`contact_force`:
    (8/15) E* sqrt(a/2) h^(5/2) for h > 0, (1/2) k_floor h^2 for open contacts (docs/model.md 14)."""
    hp = np.maximum(h, 0.0)
    return np.where(h > 0, (8.0 / 15.0) * modulus * math.sqrt(a / 2.0) * hp * hp * np.sqrt(hp),
                    0.5 * k_floor * h * h)


def contact_energy_change(h, h_start, dh, modulus: float, a: float, k_floor: float):
    """Phi(h) - Phi(h_start) [J] without the cancellation of two large terms: ``dh`` = h - h_start,
    computed by the caller from the displacement change.  Closed at both ends,
    h^(5/2) - h'^(5/2) = dh (s^4 + s^3 t + s^2 t^2 + s t^3 + t^4) / (s + t) with s = sqrt(h),
    t = sqrt(h'); open at both, (1/2) k_floor dh (h + h'); across the kink, the plain difference."""
    s, t = np.sqrt(np.maximum(h, 0.0)), np.sqrt(np.maximum(h_start, 0.0))
    closed, opened = (h > 0) & (h_start > 0), (h <= 0) & (h_start <= 0)
    # s^4 + s^3 t + s^2 t^2 + s t^3 + t^4 = ss (ss + st) + st (st + tt) + tt tt, by products only
    # (a power per term cost most of the objective, and np.errstate a fixed 30 us); the denominator
    # is s + t + 1 where a contact is not closed at both ends, whose ratio is not used, so never 0.
    ss, st, tt = s * s, s * t, t * t
    ratio = ss + st                   # in place from here: large lattices are memory bound
    ratio *= ss
    cross = st + tt
    cross *= st
    ratio += cross
    tt *= tt
    ratio += tt
    ratio /= s + t + ~closed
    c5 = (8.0 / 15.0) * modulus * math.sqrt(a / 2.0)
    out = c5 * dh * np.where(closed, ratio, 0.0)
    if closed.all():                  # the common case, all contacts closed: no other branch to mix in
        return out
    # (The other branches only where they apply: the objective is evaluated several times per
    # Newton iteration, and the plain differences cost two energies each.)
    across = ~(closed | opened)
    plain = (contact_energy(h, modulus, a, k_floor) - contact_energy(h_start, modulus, a, k_floor)
             if across.any() else 0.0)
    return np.where(closed, out, np.where(opened, 0.5 * k_floor * dh * (h + h_start), plain))
