"""Candidate cell sets of mapped landmarks (design 2.3).

When landmark ``k`` is first seen, its candidate set ``C_k`` is the
``(2w + 1) x (2w + 1)`` block of map cells around the cell that the first
observation points to, clipped to the domain. The map grid may be finer than
the pose grid (``Grid.refine``).

Layout and padding
------------------
A block is stored as a fixed-width row of ``D = (2w + 1)^2`` flat map-grid
indices, row-major over the offsets ``(dy, dx)`` in ``-w..w``:
position ``p = (dy + w) * (2w + 1) + (dx + w)``; the centre cell is at
``p = D // 2``. Offsets that fall outside the grid are padding: index ``-1``
and ``mask = False``. Keeping clipped blocks at full width keeps every batch a
rectangular array (no ragged bookkeeping); downstream code must honour the
mask (:mod:`hybrid.obsmodel` gives padded states zero rows and columns).

A point outside the domain: ``outside="clip"`` (default) centres the block
on the nearest in-domain cell (the caller decides beforehand whether an
off-domain landmark is mapped at all); ``outside="raise"`` raises
:class:`~hybrid.errors.DataError`.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid.data import Grid
from hybrid.errors import DataError

__all__ = ["block_offsets", "candidate_blocks", "cell_coords"]


def block_offsets(w: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Offsets ``(dx, dy)`` of the block positions, each shape ``((2w+1)^2,)``.

    Position ``p`` has offset ``(dx[p], dy[p])`` from the centre cell.
    """
    if int(w) != w or w < 0:
        raise ValueError(f"block half-width w must be a non-negative integer, got {w}")
    r = np.arange(-int(w), int(w) + 1, dtype=np.int64)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    return dx.ravel(), dy.ravel()


def candidate_blocks(map_grid: Grid, xy: ArrayLike, w: int, *,
                     outside: Literal["clip", "raise"] = "clip",
                     step: int | None = None, landmark_ids: ArrayLike | None = None,
                     ) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Candidate blocks around the cells holding the points ``xy``.

    Parameters
    ----------
    map_grid : Grid
        The map grid.
    xy : array_like, shape (n, 2)
        Points the first observations point to (world units).
    w : int
        Block half-width in map cells (``D = (2w + 1)^2``).
    outside : {"clip", "raise"}
        What to do with a point outside the grid's rectangle (module docstring).
    step : int, optional
        Step index for error messages.
    landmark_ids : array_like of int, shape (n,), optional
        Ids for error messages.

    Returns
    -------
    cells : ndarray of int64, shape (n, D)
        Flat map-grid indices, ``-1`` for clipped positions.
    mask : ndarray of bool, shape (n, D)
        ``cells >= 0``.

    Raises
    ------
    DataError
        Non-finite points, or a point outside the domain with ``outside="raise"``.
    """
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise DataError(f"points must have shape (n, 2), got {xy.shape}", step=step)
    if outside not in ("clip", "raise"):
        raise ValueError(f"outside must be 'clip' or 'raise', got {outside!r}")
    ids = None if landmark_ids is None else np.asarray(landmark_ids)
    bad = ~np.isfinite(xy).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise DataError(f"candidate centre is not finite: {xy[i]}", step=step,
                        landmark=None if ids is None else int(ids[i]))
    if outside == "raise":
        off = ~map_grid.contains(xy)
        if off.any():
            i = int(np.argmax(off))
            raise DataError(f"candidate centre {xy[i].tolist()} is outside the domain",
                            step=step, landmark=None if ids is None else int(ids[i]))
    wx, wy = map_grid.cell_size
    ix = np.clip(np.floor((xy[:, 0] - map_grid.x_min) / wx), 0, map_grid.nx - 1)
    iy = np.clip(np.floor((xy[:, 1] - map_grid.y_min) / wy), 0, map_grid.ny - 1)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    dx, dy = block_offsets(w)
    bx = ix[:, None] + dx[None, :]
    by = iy[:, None] + dy[None, :]
    mask = (bx >= 0) & (bx < map_grid.nx) & (by >= 0) & (by < map_grid.ny)
    cells = np.where(mask, by * map_grid.nx + bx, -1).astype(np.int64)
    return cells, mask


def cell_coords(map_grid: Grid, cells: ArrayLike, *, check_input: bool = True
                ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Column and row indices of flat cells; ``-1`` stays ``-1`` (padding).

    Parameters
    ----------
    map_grid : Grid
    cells : array_like of int, any shape
    check_input : bool
        Check the range (default); ``False`` for a caller whose cells are an int64
        array already in ``-1..n_cells-1``.

    Returns
    -------
    ix, iy : ndarray of int64, same shape as ``cells``
    """
    c = np.asarray(cells, dtype=np.int64)
    if check_input and ((c < -1) | (c >= map_grid.n_cells)).any():
        raise DataError(f"cell index out of range [-1, {map_grid.n_cells})")
    iy, ix = np.divmod(np.maximum(c, 0), map_grid.nx)
    pad = c < 0
    return np.where(pad, -1, ix), np.where(pad, -1, iy)
