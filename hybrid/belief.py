"""Pose belief on a grid: exact cell masses of a correlated 2-D Gaussian (design 2.2).

The EKF's position marginal ``N(mu_xy, P_xy)`` is integrated exactly over every
pose cell (a bivariate normal rectangle probability), never sampled and never
assuming a diagonal covariance (paper section 3: "integrating the multivariate
normal distribution over the required domain").

Method
------
The standardised bivariate normal CDF ``Phi2(h, k; rho) = P(X < h, Y < k)`` is
evaluated through Owen's T function (:func:`hybrid.bivariate.bvn_cdf`,
deterministic), with the singular cases ``rho = +-1`` (a line distribution) and
a zero variance (a distribution on a vertical or horizontal line, or a point)
evaluated by their exact 1-D limits.
Cell masses are second differences of the CDF at the grid nodes (inclusion-
exclusion), so they sum exactly (telescoping) to the window's probability.

Conventions
-----------
* A cell is half-open, ``[x_i, x_{i+1}) x [y_j, y_{j+1})``, matching
  :meth:`hybrid.data.Grid.cell_index` (``floor``); this only matters for a
  degenerate (zero-variance) direction whose mean sits exactly on an edge.
* A covariance whose determinant is below ``1e-14 * Pxx * Pyy`` is treated as
  exactly rank-deficient (a line); the induced error is of the order of the
  neglected minor standard deviation relative to the major one, ``< 1e-7``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtr

from hybrid.bivariate import bvn_cdf, lattice_cdf
from hybrid.bivariate import npdf as _npdf
from hybrid.data import Grid, check_covariance
from hybrid.errors import DataError

__all__ = [
    "gaussian_rect_prob",
    "PoseBelief",
    "pose_belief",
    "cell_moments",
]

Array = NDArray[np.float64]

_SINGULAR_RTOL = 1e-14


@dataclass(frozen=True)
class _Std:
    """Standardisation of one 2-D Gaussian: ``X = (x - mx) / sx`` etc."""

    mx: float
    my: float
    sx: float
    sy: float
    rho: float

    def hk(self, x: Array, y: Array) -> tuple[Array, Array]:
        """Standardised limits; a zero standard deviation gives ``-inf`` for ``x <= mean``
        and ``+inf`` above (so ``P(X < x)`` is the left-continuous step)."""
        return self._std(x, self.mx, self.sx), self._std(y, self.my, self.sy)

    @staticmethod
    def _std(x: Array, m: float, s: float) -> Array:
        x = np.asarray(x, dtype=float)
        if s > 0.0:
            with np.errstate(over="ignore"):
                return (x - m) / s
        return np.where(x > m, np.inf, -np.inf)


def _standardise(mean: Array, cov: Array) -> _Std:
    pxx, pyy, pxy = float(cov[0, 0]), float(cov[1, 1]), 0.5 * float(cov[0, 1] + cov[1, 0])
    sx, sy = np.sqrt(max(pxx, 0.0)), np.sqrt(max(pyy, 0.0))
    if sx > 0.0 and sy > 0.0:
        det = pxx * pyy - pxy * pxy
        rho = float(np.sign(pxy)) if det <= _SINGULAR_RTOL * pxx * pyy else pxy / (sx * sy)
    else:
        rho = 0.0
    return _Std(float(mean[0]), float(mean[1]), float(sx), float(sy), float(np.clip(rho, -1, 1)))


def _check_gaussian(mean_xy: ArrayLike, cov_xy: ArrayLike, step: int | None
                    ) -> tuple[Array, Array]:
    mean = np.asarray(mean_xy, dtype=float)
    if mean.shape != (2,):
        raise DataError(f"pose belief mean must have shape (2,), got {mean.shape}", step=step)
    if not np.all(np.isfinite(mean)):
        raise DataError(f"pose belief mean is not finite: {mean}", step=step)
    cov = np.asarray(cov_xy, dtype=float)
    if cov.shape != (2, 2):
        raise DataError(f"pose belief covariance must have shape (2, 2), got {cov.shape}",
                        step=step)
    check_covariance(cov, "pose belief covariance", step=step)
    return mean, cov


def _lattice_cdf(std: _Std, xs: Array, ys: Array) -> Array:
    """CDF at the nodes ``(xs[a], ys[b])``, shape ``(len(ys), len(xs))``."""
    h, k = std.hk(xs, ys)
    return lattice_cdf(h, k, std.rho)


def gaussian_rect_prob(mean_xy: ArrayLike, cov_xy: ArrayLike, lo: ArrayLike, hi: ArrayLike
                       ) -> Array:
    """Exact probability of axis-aligned rectangles under one 2-D Gaussian.

    Parameters
    ----------
    mean_xy : array_like, shape (2,)
    cov_xy : array_like, shape (2, 2)
        Symmetric PSD (singular allowed).
    lo, hi : array_like, shape (..., 2)
        Lower and upper corners ``(x, y)``; may be ``+-inf``.

    Returns
    -------
    ndarray, shape (...,)
        ``P(lo <= X < hi)`` (half-open, see module docstring).
    """
    mean, cov = _check_gaussian(mean_xy, cov_xy, None)
    std = _standardise(mean, cov)
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    h0, k0 = std.hk(lo[..., 0], lo[..., 1])
    h1, k1 = std.hk(hi[..., 0], hi[..., 1])
    r = std.rho
    p = bvn_cdf(h1, k1, r) - bvn_cdf(h0, k1, r) - bvn_cdf(h1, k0, r) + bvn_cdf(h0, k0, r)
    return np.clip(p, 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class PoseBelief:
    """The EKF position marginal integrated over the cells of a pose grid.

    Attributes
    ----------
    grid : Grid
        The pose grid the cell indices refer to.
    cells : ndarray of int64, shape (S,)
        Flat pose-grid indices (``iy * nx + ix``) of the retained cells, ascending.
    mass : ndarray, shape (S,)
        Exact probability mass of each retained cell (all ``> min_mass``).
    outside : float
        Exact probability that the position lies outside the grid's rectangle.
    pruned : float
        Exact in-domain mass not in ``mass`` (cells outside the ``n_sigma``
        window plus cells dropped by ``min_mass``); ``mass.sum() + outside +
        pruned == 1`` up to round-off.
    pruned_bound : float
        A-priori bound on ``pruned``: ``4 Phi(-n_sigma)`` (mass outside the
        ``+-n_sigma`` box of the marginals) plus ``min_mass`` times the number
        of cells dropped by ``min_mass``.
    """

    grid: Grid
    cells: NDArray[np.int64]
    mass: Array
    outside: float
    pruned: float
    pruned_bound: float

    @property
    def total(self) -> float:
        """Retained mass ``mass.sum()``."""
        return float(self.mass.sum())

    def centres(self) -> Array:
        """Centres of the retained cells, shape (S, 2)."""
        return self.grid.centres(self.cells)

    def dense(self) -> Array:
        """Masses on the whole grid, shape (ny, nx) (zeros where not retained)."""
        out = np.zeros(self.grid.n_cells)
        out[self.cells] = self.mass
        return out.reshape(self.grid.ny, self.grid.nx)


def pose_belief(mean_xy: ArrayLike, cov_xy: ArrayLike, grid: Grid, *, n_sigma: float = 5.0,
                min_mass: float = 0.0, step: int | None = None) -> PoseBelief:
    """Exact cell masses of ``N(mean_xy, cov_xy)`` on ``grid`` (design 2.2).

    Only the window of cells meeting the box ``mean +- n_sigma * sqrt(diag(cov))``
    is evaluated, so the cost is independent of the grid size; the neglected
    mass is computed exactly (``pruned``) and bounded a priori
    (``pruned_bound = 4 Phi(-n_sigma)``, 2.3e-6 at the default 5).

    Parameters
    ----------
    mean_xy : array_like, shape (2,)
        Position mean, world units.
    cov_xy : array_like, shape (2, 2)
        Position covariance; symmetric PSD, singular allowed (a line or a point).
    grid : Grid
        The pose grid.
    n_sigma : float
        Half-width of the evaluated window in marginal standard deviations
        (``inf``: the whole grid).
    min_mass : float
        Cells with mass ``<= min_mass`` are dropped (their mass goes to
        ``pruned``); with the default 0 only exactly empty cells are dropped.
    step : int, optional
        Step index used in error messages.

    Returns
    -------
    PoseBelief

    A belief whose window misses the grid, or whose cells all hold at most
    ``min_mass``, is valid input (a pose estimate may leave the domain): the
    result then has no cells (``mass.size == 0``), ``outside`` holds its exact
    mass off the grid and ``pruned`` the rest. Callers that need cells extend
    the grid (:func:`hybrid.frontend.pose_lattice`).

    Raises
    ------
    DataError
        Non-finite mean, non-finite / non-symmetric / non-PSD covariance.
    """
    if not (n_sigma > 0):
        raise ValueError(f"n_sigma must be positive, got {n_sigma}")
    if not (0.0 <= min_mass < 1.0):
        raise ValueError(f"min_mass must be in [0, 1), got {min_mass}")
    mean, cov = _check_gaussian(mean_xy, cov_xy, step)
    std = _standardise(mean, cov)
    ex, ey = grid.edges_x, grid.edges_y
    # Domain probability from its four corners (exact), hence the outside mass.
    p_dom = float(_second_diff(_lattice_cdf(std, ex[[0, -1]], ey[[0, -1]]))[0, 0])
    outside = min(max(1.0 - p_dom, 0.0), 1.0)
    # Window of cells meeting the n-sigma box.
    wx, wy = grid.cell_size
    if np.isfinite(n_sigma):
        ix0, ix1 = _window(std.mx, n_sigma * std.sx, grid.x_min, wx, grid.nx)
        iy0, iy1 = _window(std.my, n_sigma * std.sy, grid.y_min, wy, grid.ny)
    else:
        ix0, ix1, iy0, iy1 = 0, grid.nx, 0, grid.ny
    if ix1 <= ix0 or iy1 <= iy0:  # the window misses the grid: no cells
        m = np.zeros((0, 0))
    else:
        F = _lattice_cdf(std, ex[ix0:ix1 + 1], ey[iy0:iy1 + 1])
        m = np.clip(_second_diff(F), 0.0, 1.0)                    # (wy, wx)
    iy, ix = np.nonzero(m > min_mass)
    mass = m[iy, ix]
    cells = ((iy + iy0) * grid.nx + (ix + ix0)).astype(np.int64)
    n_dropped = m.size - iy.size
    pruned = min(max(p_dom - float(mass.sum()), 0.0), 1.0)
    bound = min(1.0, 4.0 * float(ndtr(-n_sigma)) + n_dropped * min_mass)
    return PoseBelief(grid=grid, cells=cells, mass=mass, outside=outside, pruned=pruned,
                      pruned_bound=bound)


def _second_diff(F: Array) -> Array:
    """Rectangle masses from node CDF values (inclusion-exclusion), shape (-1, -1)."""
    return F[1:, 1:] - F[:-1, 1:] - F[1:, :-1] + F[:-1, :-1]


def _window(m: float, half: float, lo: float, w: float, n: int) -> tuple[int, int]:
    """Cell index range ``[i0, i1)`` meeting ``[m - half, m + half]``, clipped to ``[0, n]``.

    A relative margin of 1e-12 cell keeps a neighbouring cell when ``half`` is
    below the resolution of ``m`` (a mean on a cell edge with a tiny spread).
    """
    f = (m - lo) / w
    hf = half / w
    eps = 1e-12 * max(1.0, abs(f))
    a = np.floor(f - hf - eps)
    b = np.floor(f + hf + eps) + 1
    return int(np.clip(a, 0, n)), int(np.clip(b, 0, n))


def _corner_moments(h: Array, k: Array, rho: float, s: float
                    ) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Lower-orthant moments of the standard bivariate normal at corners ``(h, k)``.

    Returns ``F = P(A)``, ``E[X; A]``, ``E[Y; A]``, ``E[X^2; A]``, ``E[XY; A]``,
    ``E[Y^2; A]`` for ``A = {X < h, Y < k}`` (Rosenbaum 1961; derived by
    integration by parts; ``+-inf`` corners give their limits).
    """
    F = bvn_cdf(h, k, rho)
    hf = np.where(np.isfinite(h), h, 0.0)
    kf = np.where(np.isfinite(k), k, 0.0)
    ph, pk = _npdf(h), _npdf(k)
    with np.errstate(over="ignore", invalid="ignore"):
        ua = np.where(np.isfinite(h) & np.isfinite(k), (hf - rho * kf) / s,
                      np.where(h == -np.inf, -np.inf, np.where(np.isfinite(h), np.inf,
                                                               np.inf)))
        ub = np.where(np.isfinite(h) & np.isfinite(k), (kf - rho * hf) / s,
                      np.where(k == -np.inf, -np.inf, np.inf))
    Pa, Pb = ndtr(ua), ndtr(ub)          # Phi((h - rho k)/s), Phi((k - rho h)/s)
    da = _npdf(ua)                       # phi((h - rho k)/s)
    ex = -ph * Pb - rho * pk * Pa
    ey = -pk * Pa - rho * ph * Pb
    exx = F - hf * ph * Pb - rho * rho * kf * pk * Pa + rho * s * pk * da
    eyy = F - kf * pk * Pa - rho * rho * hf * ph * Pb + rho * s * ph * _npdf(ub)
    exy = rho * F - rho * hf * ph * Pb - rho * kf * pk * Pa + s * pk * da
    return F, ex, ey, exx, exy, eyy


def cell_moments(mean_xy: ArrayLike, cov_xy: ArrayLike, grid: Grid, cells: ArrayLike,
                 *, tiny: float = 1e-12) -> tuple[Array, Array, Array]:
    """Mass, mean and covariance of ``N(mean_xy, cov_xy)`` restricted to grid cells.

    Closed-form truncated moments of the bivariate normal on each rectangle
    (inclusion-exclusion of lower-orthant moments). Used by the faithful
    observation model to place the vehicle inside a pose cell.

    Where the closed form is ill-conditioned -- a cell with mass below
    ``tiny``, or a cell much smaller than the Gaussian (side below a quarter
    of the conditional standard deviation, where the truncated covariance is a
    small difference of large numbers) -- the second-order expansion about the
    cell centre is used instead: mean ``c + diag(w^2/12) grad log p(c)``,
    covariance ``diag(w^2/12)`` (the uniform cell, tilted).

    Parameters
    ----------
    mean_xy : array_like, shape (2,)
    cov_xy : array_like, shape (2, 2)
        Positive definite.
    grid : Grid
    cells : array_like of int, shape (S,)
        Flat cell indices.
    tiny : float
        Mass below which the fallback is used.

    Returns
    -------
    mass : ndarray, shape (S,)
    mean : ndarray, shape (S, 2)
        Conditional means, world units.
    cov : ndarray, shape (S, 2, 2)
        Conditional covariances.
    """
    mean, cov = _check_gaussian(mean_xy, cov_xy, None)
    std = _standardise(mean, cov)
    if not (std.sx > 0 and std.sy > 0 and abs(std.rho) < 1):
        raise DataError("cell_moments needs a positive definite covariance")
    cells = np.asarray(cells, dtype=np.int64)
    iy, ix = np.divmod(cells, grid.nx)
    ex, ey = grid.edges_x, grid.edges_y
    rho = std.rho
    s = float(np.sqrt((1.0 - rho) * (1.0 + rho)))
    h = np.stack([(ex[ix] - std.mx) / std.sx, (ex[ix + 1] - std.mx) / std.sx])   # (2, S)
    k = np.stack([(ey[iy] - std.my) / std.sy, (ey[iy + 1] - std.my) / std.sy])
    sign = np.array([[1.0, -1.0], [-1.0, 1.0]])          # [a, b]: h index a, k index b
    acc = np.zeros((6, cells.size))
    for a in range(2):
        for b in range(2):
            mom = _corner_moments(h[1 - a], k[1 - b], rho, s)
            acc += sign[a, b] * np.stack(mom)
    F, mx1, my1, mxx, mxy, myy = acc
    wx, wy = grid.cell_size
    small_cell = (wx / std.sx < 0.25 * s) or (wy / std.sy < 0.25 * s)
    ok = (F > tiny) & (not small_cell)
    Fs = np.where(ok, F, 1.0)
    m_x, m_y = mx1 / Fs, my1 / Fs
    vxx = mxx / Fs - m_x * m_x
    vyy = myy / Fs - m_y * m_y
    vxy = mxy / Fs - m_x * m_y
    out_mean = np.stack([std.mx + std.sx * m_x, std.my + std.sy * m_y], axis=-1)
    out_cov = np.empty((cells.size, 2, 2))
    out_cov[:, 0, 0] = std.sx ** 2 * vxx
    out_cov[:, 1, 1] = std.sy ** 2 * vyy
    out_cov[:, 0, 1] = out_cov[:, 1, 0] = std.sx * std.sy * vxy
    # Fallback (documented above) where the closed form is unreliable or inconsistent.
    c = grid.centres(cells)
    lo = np.stack([ex[ix], ey[iy]], axis=-1)
    hi = np.stack([ex[ix + 1], ey[iy + 1]], axis=-1)
    inside = np.all((out_mean >= lo) & (out_mean <= hi), axis=-1)
    det = out_cov[:, 0, 0] * out_cov[:, 1, 1] - out_cov[:, 0, 1] ** 2
    good = ok & inside & (out_cov[:, 0, 0] > 0) & (out_cov[:, 1, 1] > 0) & (det > 0) \
        & (out_cov[:, 0, 0] <= wx * wx / 4) & (out_cov[:, 1, 1] <= wy * wy / 4)
    if not np.all(good):
        u = np.diag([wx * wx / 12.0, wy * wy / 12.0])
        grad = -np.linalg.solve(cov, (c - mean).T).T                    # grad log p(c)
        fb_mean = np.clip(c + grad * np.array([wx * wx, wy * wy]) / 12.0, lo, hi)
        out_mean = np.where(good[:, None], out_mean, fb_mean)
        out_cov = np.where(good[:, None, None], out_cov, u)
    mass = np.clip(F, 0.0, 1.0)
    return mass, out_mean, out_cov

