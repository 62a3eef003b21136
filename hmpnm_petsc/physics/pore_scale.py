"""Pore-scale models of the flow as pure functions of arrays (docs/model.md section 2): the
effective viscosity of a throat, its hydraulic conductance and its capillary entry pressure."""
from __future__ import annotations

import math

import numpy as np


def effective_viscosity(s_i, s_j, mu_in: float, mu_def: float):
    """mu_eff = S_bar mu_in + (1 - S_bar) mu_def [Pa s], S_bar the mean saturation of the two pores."""
    s_bar = 0.5 * (s_i + s_j)
    return s_bar * mu_in + (1.0 - s_bar) * mu_def


def conductance(r, mu_eff, a: float):
    """Hydraulic conductance g = pi r^4 / (16 a mu_eff) [m^3/(s Pa)] of a tube of radius r, length 2a."""
    return math.pi * np.asarray(r) ** 4 / (16.0 * a * mu_eff)


def entry_pressure(r, sigma: float):
    """Capillary entry pressure Pc = 2 sigma / r [Pa] (Young-Laplace, wettability ignored); inf at r = 0."""
    r = np.asarray(r, dtype=float)
    with np.errstate(divide="ignore"):
        return np.where(r > 0, 2.0 * sigma / np.where(r > 0, r, 1.0), np.inf)
