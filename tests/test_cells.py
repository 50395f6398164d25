"""Candidate cell blocks (design 2.3)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybrid.cells import block_offsets, candidate_blocks, cell_coords
from hybrid.data import Grid
from hybrid.errors import DataError
from tests._hyp import examples

GRID = Grid(0.0, 0.0, 10.0, 10.0, 20, 20)


def test_interior_block_layout_and_centres():
    xy = np.array([[5.1, 4.9], [2.26, 7.74]])
    cells, mask = candidate_blocks(GRID, xy, 2)
    assert cells.shape == (2, 25) and cells.dtype == np.int64 and mask.all()
    # The centre position holds the cell containing the point.
    np.testing.assert_array_equal(cells[:, 12], GRID.cell_index(xy))
    # Centres map back to a regular 5x5 lattice around the centre cell, row-major (dy, dx).
    c = GRID.centres(cells)                                    # (2, 25, 2)
    dx, dy = block_offsets(2)
    expect = c[:, 12, None, :] + 0.5 * np.stack([dx, dy], -1)[None]
    np.testing.assert_allclose(c, expect, atol=1e-12)
    assert dx.tolist()[:5] == [-2, -1, 0, 1, 2] and dy.tolist()[:5] == [-2] * 5


def test_corner_clipping_pads_with_minus_one():
    cells, mask = candidate_blocks(GRID, np.array([[0.1, 0.1], [9.9, 0.3]]), 2)
    assert mask[0].sum() == 9 and mask[1].sum() == 9        # 3x3 of the 5x5 block survive
    assert np.all(cells[~mask] == -1) and np.all(cells[mask] >= 0)
    ix, iy = cell_coords(GRID, cells[0])
    assert set(ix[mask[0]].tolist()) == {0, 1, 2} and set(iy[mask[0]].tolist()) == {0, 1, 2}
    assert np.all(ix[~mask[0]] == -1)
    ix, iy = cell_coords(GRID, cells[1])
    assert set(ix[mask[1]].tolist()) == {17, 18, 19}


def test_finer_map_grid():
    fine = GRID.refine(4)
    xy = np.array([[3.33, 6.66]])
    cells, mask = candidate_blocks(fine, xy, 3)
    assert cells.shape == (1, 49) and mask.all()
    c = fine.centres(cells[0])
    assert np.allclose(c[24], fine.centres(fine.cell_index(xy))[0])
    # Block spans 7 fine cells = 7 * 0.125 in each direction.
    assert np.ptp(c[:, 0]) == pytest.approx(6 * 0.125)
    assert np.ptp(c[:, 1]) == pytest.approx(6 * 0.125)
    # Every fine candidate lies in a pose cell near the point.
    assert np.all(np.abs(c - xy) <= 4 * 0.125 + 1e-12)


def test_outside_points_clip_or_raise():
    xy = np.array([[-3.0, 5.0], [12.0, 11.0]])
    cells, mask = candidate_blocks(GRID, xy, 1)
    np.testing.assert_array_equal(cells[:, 4], GRID.cell_index([[0.0, 5.0], [10.0, 10.0]]))
    assert mask[0].sum() == 6 and mask[1].sum() == 4
    with pytest.raises(DataError, match="step 4, landmark 17: .*outside the domain"):
        candidate_blocks(GRID, xy, 1, outside="raise", step=4, landmark_ids=[17, 18])
    with pytest.raises(DataError, match="not finite"):
        candidate_blocks(GRID, np.array([[np.nan, 1.0]]), 1)
    with pytest.raises(ValueError):
        candidate_blocks(GRID, xy, -1)


def test_w_zero_is_the_single_cell():
    xy = np.array([[1.2, 3.4]])
    cells, mask = candidate_blocks(GRID, xy, 0)
    assert cells.tolist() == [[int(GRID.cell_index(xy)[0])]] and mask.all()


@settings(max_examples=examples(50), deadline=None)
@given(x=st.floats(-2.0, 12.0), y=st.floats(-2.0, 12.0), w=st.integers(0, 4),
       factor=st.integers(1, 3))
def test_property_blocks_are_in_domain_and_unique(x, y, w, factor):
    g = GRID.refine(factor)
    cells, mask = candidate_blocks(g, np.array([[x, y]]), w)
    valid = cells[mask]
    assert valid.size == np.unique(valid).size >= 1
    assert np.all((valid >= 0) & (valid < g.n_cells))
    ix, iy = cell_coords(g, valid)
    assert np.ptp(ix) <= 2 * w and np.ptp(iy) <= 2 * w
