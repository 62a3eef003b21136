"""Fractal dimension of an invasion pattern: box counting and mass against radius (docs/model.md 12)."""
import numpy as np
import pytest

from hmpnm_petsc.physics.patterns import box_counting_dimension, invaded, jaccard_index, mass_radius_dimension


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


def test_opening_measures_of_cracks():
    """opening_measures on drawn states: a straight crack (x-contacts stacked in one column cross
    the pores between them), a second shorter one apart from it, an L-shaped crack that turns
    through a pore, and a uniform opening (localisation 5 %)."""
    from hmpnm_petsc.physics.patterns import opening_measures
    n, h0 = 20, 1.0
    closed = lambda: (np.full((n + 1, n), h0), np.full((n, n + 1), h0))
    hx, hy = closed()
    hx[5:15, 10] = -0.5                        # rows 5..14 of column 10: a crack along y
    hx[2:5, 2] = -0.1                          # another, 3 contacts, not touching it
    m = opening_measures(hx, hy, h0, 1.0)
    assert m["open"] == 13 and m["cluster"] == 10
    assert m["extent"] == pytest.approx(np.hypot(0.5, 5.0) / 10.0)
    assert m["localisation"] == 1.0            # 13 contacts, fewer than 5 % of 840
    hx, hy = closed()
    hx[5:10, 10] = -0.5                        # up column 10 to pore (10, 9), then along row 9:
    hy[9, 11:15] = -0.5                        # y-contacts (i, 9), i = 11..14: joined through pore (10, 9)
    assert opening_measures(hx, hy, h0, 1.0)["cluster"] == 9
    hy[9, 11] = h0                             # the turn closed again: two pieces
    assert opening_measures(hx, hy, h0, 1.0)["cluster"] == 5
    uniform = opening_measures(np.full((n + 1, n), 0.5), np.full((n, n + 1), 0.5), h0, 1.0)
    assert uniform["open"] == 0 and uniform["localisation"] == pytest.approx(0.05, abs=1e-3)


def test_jaccard_index():
    a = np.array([[True, True], [False, False]])
    b = np.array([[True, False], [True, False]])
    assert jaccard_index(a, a) == 1.0
    assert jaccard_index(a, b) == pytest.approx(1 / 3)
    assert jaccard_index(a, ~a) == 0.0
