import numpy as np
import pytest

from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ConfigError


def test_cell_index_exact_small_grid():
    g = Grid(lo=[0.0, 0.0], hi=[2.0, 1.0], shape=[2, 4])
    assert g.n_cells == 8
    np.testing.assert_allclose(g.spacing, [1.0, 0.25])
    pts = np.array([[0.1, 0.1], [1.5, 0.9], [2.0, 1.0], [0.0, 0.0], [2.1, 0.5], [np.nan, 0.5]])
    np.testing.assert_array_equal(g.cell_index(pts), [0, 7, 7, 0, -1, -1])


def test_centers_roundtrip_to_their_own_cell():
    g = Grid(lo=[-1, -2, -3, -4], hi=[1, 2, 3, 4], shape=[3, 4, 5, 6])
    flat = np.arange(g.n_cells)
    np.testing.assert_array_equal(g.cell_index(g.centers(flat)), flat)
    assert sum(len(c) for c in g.chunks(17)) == g.n_cells


def test_bad_grid_is_refused_with_field():
    with pytest.raises(ConfigError, match="hi > lo"):
        Grid(lo=[0, 0], hi=[0, 1], shape=[1, 1])
    with pytest.raises(ConfigError, match="grid.shape"):
        Grid(lo=[0, 0], hi=[1, 1], shape=[0, 1])
