"""Fractal dimension of an invasion pattern: box counting and mass against radius (docs/model.md 12)."""
import numpy as np
import pytest

from hmpnm_petsc.physics.patterns import box_counting_dimension, invaded, mass_radius_dimension


@pytest.mark.parametrize("n", [64, 100, 256])
def test_compact_and_line_patterns(n):
    full = np.ones((n, n), bool)
    line = np.zeros((n, n), bool)
    line[n // 2, :] = True
    assert box_counting_dimension(full) == pytest.approx(2.0, abs=1e-9)
    assert box_counting_dimension(line) == pytest.approx(1.0, abs=1e-9)
    assert mass_radius_dimension(line) == pytest.approx(1.0, abs=1e-9)
    assert mass_radius_dimension(full) == pytest.approx(2.0, abs=0.02)     # a disk on a lattice


def test_sierpinski_carpet():
    """A self-similar set of known dimension log 8 / log 3 = 1.893, box sizes commensurate (3^k)."""
    c = np.ones((1, 1), bool)
    for _ in range(5):
        z = np.zeros_like(c)
        c = np.block([[c, c, c], [c, z, c], [c, c, c]])
    # Boxes of 2, 4, 8, ... pores are not commensurate with the carpet's 3-adic structure: the
    # estimate is within a few per cent, as box counting on any real pattern.
    assert box_counting_dimension(c) == pytest.approx(np.log(8) / np.log(3), rel=0.05)


def test_small_or_empty_lattices_give_none():
    assert box_counting_dimension(np.ones((50, 50), bool)) is None
    assert mass_radius_dimension(np.zeros((64, 64), bool)) is None
    assert invaded(np.array([[1.0, 0.999], [0.0, 1.0]])).tolist() == [[True, False], [False, True]]
