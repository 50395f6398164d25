"""Pose belief on a grid (design 2.2): exact rectangle masses of a correlated 2-D Gaussian.

References: scipy's ``multivariate_normal.cdf`` (an independent implementation,
used with a tight tolerance and a fixed generator), a 10^6-sample Monte Carlo
with a binomial bound, the exact 1-D computation of a line distribution, and
numerical integration for the truncated moments.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate
from scipy.special import ndtr
from scipy.stats import multivariate_normal as mvn

from hybrid.belief import cell_moments, gaussian_rect_prob, pose_belief
from hybrid.bivariate import bvn_cdf
from hybrid.data import Grid
from hybrid.errors import DataError
from tests._hyp import examples

GRID = Grid(0.0, 0.0, 10.0, 10.0, 20, 20)   # the paper's pose grid


def rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def cov_from(sig1: float, sig2: float, theta: float) -> np.ndarray:
    R = rot(theta)
    return R @ np.diag([sig1 ** 2, sig2 ** 2]) @ R.T


def scipy_cell_masses(mean, cov, grid, cells):
    iy, ix = np.divmod(cells, grid.nx)
    lo = np.stack([grid.edges_x[ix], grid.edges_y[iy]], -1)
    hi = np.stack([grid.edges_x[ix + 1], grid.edges_y[iy + 1]], -1)
    return np.atleast_1d(mvn.cdf(hi, mean=mean, cov=cov, lower_limit=lo, abseps=1e-13,
                                 allow_singular=True, releps=1e-12,
                                 rng=np.random.default_rng(0)))


def line_cell_masses(mean, direction, sigma, grid):
    """Exact masses of the line distribution ``mean + t * direction``, ``t ~ N(0, sigma^2)``.

    For each cell, the set of ``t`` whose point lies in the half-open cell is an
    interval (intersection of the two slabs); its Gaussian probability is exact.
    """
    out = np.zeros(grid.n_cells)
    ex, ey = grid.edges_x, grid.edges_y
    for iy in range(grid.ny):
        for ix in range(grid.nx):
            lo, hi = -np.inf, np.inf
            for m, d, a, b in ((mean[0], direction[0], ex[ix], ex[ix + 1]),
                               (mean[1], direction[1], ey[iy], ey[iy + 1])):
                if d == 0.0:
                    if not (a <= m < b):
                        lo, hi = 0.0, -1.0
                    continue
                ta, tb = (a - m) / d, (b - m) / d
                lo, hi = max(lo, min(ta, tb)), min(hi, max(ta, tb))
            if hi > lo:
                out[iy * grid.nx + ix] = ndtr(hi / sigma) - ndtr(lo / sigma)
    return out


# ----------------------------------------------------------------------------- bvn_cdf
def test_bvn_cdf_matches_scipy_including_extreme_correlations():
    rng = np.random.default_rng(1)
    h = rng.normal(size=200) * 2.0
    k = rng.normal(size=200) * 2.0
    r = rng.uniform(-1, 1, size=200)
    r[:60] = np.sign(r[:60]) * (1.0 - 10.0 ** rng.uniform(-12, -2, size=60))
    r[60:70] = [0.999999, -0.999999] * 5
    ours = bvn_cdf(h, k, r)
    ref = np.array([mvn.cdf([a, b], mean=[0, 0], cov=[[1, c], [c, 1]], allow_singular=True,
                            abseps=1e-14,
                            releps=1e-14, rng=np.random.default_rng(0))
                    for a, b, c in zip(h, k, r, strict=True)])
    assert np.max(np.abs(ours - ref)) < 1e-12


def test_bvn_cdf_special_values():
    # rho = 0 factorises; h = k = 0 has the arcsine formula; rho = +-1 are line limits.
    h = np.array([-1.3, 0.0, 0.7, 2.0])
    k = np.array([0.4, -0.9, 0.0, 1.1])
    np.testing.assert_allclose(bvn_cdf(h, k, 0.0), ndtr(h) * ndtr(k), rtol=0, atol=1e-15)
    for r in (-0.8, -0.1, 0.3, 0.95):
        assert bvn_cdf(0.0, 0.0, r) == pytest.approx(0.25 + np.arcsin(r) / (2 * np.pi),
                                                     abs=1e-15)
    np.testing.assert_allclose(bvn_cdf(h, k, 1.0), ndtr(np.minimum(h, k)), atol=1e-15)
    np.testing.assert_allclose(bvn_cdf(h, k, -1.0), np.maximum(ndtr(h) + ndtr(k) - 1, 0),
                               atol=1e-15)
    # Continuity at the h = 0 / k = 0 branch points of Owen's formula.
    for r in (-0.7, 0.2, 0.9):
        for kk in (-1.5, 0.8):
            a = bvn_cdf(np.array([-1e-12, 0.0, 1e-12]), kk, r)
            assert np.ptp(a) < 1e-11
            b = bvn_cdf(kk, np.array([-1e-12, 0.0, 1e-12]), r)
            assert np.ptp(b) < 1e-11
    # Infinite limits.
    assert bvn_cdf(np.inf, 0.3, 0.5) == pytest.approx(ndtr(0.3), abs=1e-16)
    assert bvn_cdf(-np.inf, 0.3, 0.5) == 0.0
    assert bvn_cdf(np.inf, np.inf, -0.2) == pytest.approx(1.0)


# ----------------------------------------------------------------------------- pose_belief
CASES = {
    "diagonal": (np.array([5.1, 4.9]), np.diag([0.3 ** 2, 0.6 ** 2])),
    "correlated": (np.array([4.3, 6.2]), cov_from(1.0, 0.2, 0.6)),
    "rho_0.999999": (np.array([5.0, 5.0]),
                     np.array([[0.5, 0.999999 * 0.5], [0.999999 * 0.5, 0.5]])),
    "near_singular_1e-12": (np.array([3.7, 5.2]), cov_from(0.8, 0.8e-6, 0.4)),
    "off_domain_edge": (np.array([0.2, 9.7]), cov_from(0.7, 0.4, -0.5)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_pose_belief_matches_scipy_rectangles(name):
    mean, cov = CASES[name]
    b = pose_belief(mean, cov, GRID, n_sigma=np.inf)
    ref = scipy_cell_masses(mean, cov, GRID, np.arange(GRID.n_cells))
    dense = b.dense().ravel()
    assert np.max(np.abs(dense - ref)) < 1e-10
    # Outside mass against scipy's domain probability; masses + outside = 1.
    p_dom = mvn.cdf([10.0, 10.0], mean=mean, cov=cov, lower_limit=[0.0, 0.0], abseps=1e-13,
                    allow_singular=True,
                    releps=1e-12, rng=np.random.default_rng(0))
    assert b.outside == pytest.approx(1.0 - p_dom, abs=1e-10)
    assert b.mass.sum() + b.outside + b.pruned == pytest.approx(1.0, abs=1e-13)


@pytest.mark.parametrize("name", list(CASES))
def test_pose_belief_matches_monte_carlo(name):
    mean, cov = CASES[name]
    b = pose_belief(mean, cov, GRID, n_sigma=np.inf)
    n = 1_000_000
    rng = np.random.default_rng(7)
    w, V = np.linalg.eigh(cov)
    x = mean + (rng.standard_normal((n, 2)) * np.sqrt(np.maximum(w, 0))) @ V.T
    cell = GRID.cell_index(x)
    freq = np.bincount(cell[cell >= 0], minlength=GRID.n_cells) / n
    p = b.dense().ravel()
    # Binomial standard error per cell; 6 sigma keeps the family-wise false-alarm
    # rate below 400 * 2e-9 (and the bound still catches any 1e-3 error).
    se = np.sqrt(np.maximum(p * (1 - p), 1.0 / n) / n)
    assert np.all(np.abs(freq - p) <= 6 * se)
    assert np.mean(cell < 0) == pytest.approx(b.outside, abs=6 * np.sqrt(0.25 / n))


def test_near_singular_approaches_line_limit():
    theta, s1 = 0.4, 0.8
    mean = np.array([3.7, 5.2])
    d = rot(theta)[:, 0]
    line = line_cell_masses(mean, d, s1, GRID)
    for s2, tol in ((0.8e-6, 5e-6), (0.8e-9, 5e-9)):
        b = pose_belief(mean, cov_from(s1, s2, theta), GRID, n_sigma=np.inf)
        assert np.max(np.abs(b.dense().ravel() - line)) < tol


@pytest.mark.parametrize("theta", [0.4, -1.1, 0.0, np.pi / 2, np.pi / 4])
def test_rank_one_covariance_is_exact_line_distribution(theta):
    mean = np.array([4.9, 5.3])
    s1 = 0.9
    d = rot(theta)[:, 0]
    d = np.where(np.abs(d) < 1e-15, 0.0, d)
    cov = s1 ** 2 * np.outer(d, d)
    b = pose_belief(mean, cov, GRID, n_sigma=np.inf)
    line = line_cell_masses(mean, d, s1, GRID)
    assert np.max(np.abs(b.dense().ravel() - line)) < 1e-12
    assert b.mass.sum() + b.outside + b.pruned == pytest.approx(1.0, abs=1e-13)


def test_point_mass_lies_in_the_containing_cell():
    b = pose_belief([3.26, 7.81], np.zeros((2, 2)), GRID)
    assert b.cells.tolist() == [int(GRID.cell_index([3.26, 7.81]))]
    assert b.mass.tolist() == [1.0]
    assert b.outside == 0.0


def test_pruning_window_is_exact_and_bounded():
    mean, cov = np.array([4.3, 6.2]), cov_from(0.3, 0.1, 0.6)
    full = pose_belief(mean, cov, GRID, n_sigma=np.inf)
    for n_sigma in (2.0, 3.0, 5.0):
        b = pose_belief(mean, cov, GRID, n_sigma=n_sigma)
        # Retained cells carry exactly the full computation's masses.
        np.testing.assert_allclose(b.dense().ravel()[b.cells], full.dense().ravel()[b.cells],
                                   rtol=0, atol=1e-15)
        dropped = full.mass.sum() - b.mass.sum()
        assert b.pruned == pytest.approx(dropped, abs=1e-13)
        assert b.pruned <= b.pruned_bound
        assert b.pruned_bound == pytest.approx(4 * ndtr(-n_sigma))
    # Cost independent of grid size: a 4-million-cell grid with the same cell size
    # evaluates the same window (same masses, shifted indices).
    big = Grid(0.0, 0.0, 1000.0, 1000.0, 2000, 2000)
    small = pose_belief(mean, cov, GRID, n_sigma=3.0)
    b = pose_belief(mean, cov, big, n_sigma=3.0)
    assert b.cells.size == small.cells.size
    np.testing.assert_allclose(b.mass, small.mass, rtol=0, atol=1e-15)
    # min_mass drops cells and accounts for them.
    b = pose_belief(mean, cov, GRID, min_mass=1e-3)
    assert np.all(b.mass > 1e-3)
    assert b.mass.sum() + b.outside + b.pruned == pytest.approx(1.0, abs=1e-13)
    assert b.pruned <= b.pruned_bound


def test_belief_entirely_outside_is_empty_not_an_error():
    """A pose estimate off the domain is valid data (issue 6/9, section 1)."""
    b = pose_belief([-5.0, 3.0], np.diag([0.1, 0.1]), GRID, step=12)
    assert b.cells.size == 0 and b.mass.size == 0
    assert b.outside == pytest.approx(1.0, abs=1e-12)
    assert b.mass.sum() + b.outside + b.pruned == pytest.approx(1.0, abs=1e-13)
    b = pose_belief([10.0, 3.0], np.zeros((2, 2)), GRID)   # upper edge: outside (half-open)
    assert b.cells.size == 0 and b.total == 0.0


@pytest.mark.parametrize("cov", [
    np.array([[1.0, 2.0], [2.0, 1.0]]),            # indefinite
    np.array([[1.0, np.nan], [np.nan, 1.0]]),      # non-finite
    np.array([[1.0, 0.1], [0.3, 1.0]]),            # asymmetric
    np.array([[-1e-3, 0.0], [0.0, 1.0]]),          # negative variance
])
def test_bad_covariance_raises(cov):
    with pytest.raises(DataError, match="step 3"):
        pose_belief([5.0, 5.0], cov, GRID, step=3)


def test_bad_mean_raises():
    with pytest.raises(DataError, match="not finite"):
        pose_belief([np.inf, 5.0], np.eye(2), GRID, step=0)


def test_deterministic_bit_identical():
    mean, cov = CASES["correlated"]
    a = pose_belief(mean, cov, GRID)
    b = pose_belief(mean, cov, GRID)
    assert np.array_equal(a.mass, b.mass) and np.array_equal(a.cells, b.cells)


def test_gaussian_rect_prob_matches_scipy():
    mean, cov = CASES["correlated"]
    lo = np.array([[3.0, 5.0], [-np.inf, 6.0], [4.0, -np.inf]])
    hi = np.array([[4.5, 6.5], [4.3, np.inf], [np.inf, 6.0]])
    ours = gaussian_rect_prob(mean, cov, lo, hi)
    ref = [mvn.cdf(np.minimum(h, 1e3), mean=mean, cov=cov, lower_limit=np.maximum(l_, -1e3),
                   abseps=1e-13, releps=1e-12, rng=np.random.default_rng(0))
           for l_, h in zip(lo, hi, strict=True)]
    np.testing.assert_allclose(ours, ref, atol=1e-11)


@settings(max_examples=examples(60), deadline=None)
@given(mx=st.floats(-3.0, 13.0), my=st.floats(-3.0, 13.0), s1=st.floats(1e-4, 5.0),
       ratio=st.floats(0.0, 1.0), theta=st.floats(-np.pi, np.pi),
       n_sigma=st.sampled_from([3.0, 5.0, np.inf]))
def test_property_masses_nonnegative_and_sum_at_most_one(mx, my, s1, ratio, theta, n_sigma):
    cov = cov_from(s1, s1 * ratio, theta)
    b = pose_belief([mx, my], cov, GRID, n_sigma=n_sigma)  # never raises on valid input
    assert np.all(b.mass >= 0) and np.all(b.mass <= 1)
    assert b.mass.sum() <= 1.0 + 1e-12
    assert 0.0 <= b.outside <= 1.0 and 0.0 <= b.pruned <= b.pruned_bound + 1e-12
    assert b.mass.sum() + b.outside + b.pruned == pytest.approx(1.0, abs=1e-12)
    assert np.all(np.diff(b.cells) > 0)


# ----------------------------------------------------------------------------- cell_moments
def test_cell_moments_match_numerical_integration():
    mean, cov = np.array([5.1, 4.9]), np.array([[0.3, 0.2], [0.2, 0.25]])
    cells = GRID.cell_index(np.array([[5.1, 4.9], [5.6, 4.4], [3.6, 3.4], [6.9, 6.1]]))
    mass, m, V = cell_moments(mean, cov, GRID, cells)
    d = mvn(mean, cov)
    for c, mm, me, cv in zip(cells, mass, m, V, strict=True):
        iy, ix = divmod(int(c), GRID.nx)
        x0, y0 = GRID.edges_x[ix], GRID.edges_y[iy]

        def q(f, x0=x0, y0=y0):
            return integrate.dblquad(lambda y, x: f(x, y) * d.pdf([x, y]), x0, x0 + 0.5,
                                     y0, y0 + 0.5, epsabs=1e-14, epsrel=1e-12)[0]
        M = q(lambda x, y: 1.0)
        ex, ey = q(lambda x, y: x) / M, q(lambda x, y: y) / M
        vxx = q(lambda x, y, ex=ex: (x - ex) ** 2) / M
        vyy = q(lambda x, y, ey=ey: (y - ey) ** 2) / M
        vxy = q(lambda x, y, ex=ex, ey=ey: (x - ex) * (y - ey)) / M
        assert mm == pytest.approx(M, abs=1e-12)
        np.testing.assert_allclose(me, [ex, ey], atol=1e-9)
        np.testing.assert_allclose(cv, [[vxx, vxy], [vxy, vyy]], atol=1e-9)


def test_cell_moments_fallback_for_cells_small_against_the_gaussian():
    # sigma = 40 cells: the tilted-uniform expansion (exact to O((w/sigma)^2)).
    g = Grid(0.0, 0.0, 10.0, 10.0, 200, 200)
    mean, cov = np.array([5.0, 5.0]), cov_from(2.0, 1.5, 0.3)
    cells = g.cell_index(np.array([[5.01, 5.02], [7.0, 3.0]]))
    mass, m, V = cell_moments(mean, cov, g, cells)
    c = g.centres(cells)
    w2 = (10.0 / 200) ** 2 / 12
    np.testing.assert_allclose(V, np.broadcast_to(np.eye(2) * w2, V.shape), rtol=0,
                               atol=w2 * 1e-12)
    assert np.all(np.abs(m - c) < 0.05 * 0.01)
    ref = scipy_cell_masses(mean, cov, g, cells)
    np.testing.assert_allclose(mass, ref, atol=1e-12)


def test_window_keeps_both_sides_of_an_edge_for_tiny_spread():
    # Mean exactly on a cell edge with a spread far below its floating-point resolution:
    # half the mass lies on each side and the window must keep both rows.
    for cov in (np.diag([1.0, 1e-288]), np.diag([1e-30, 1e-30])):
        b = pose_belief([1.0, 1.0], cov, GRID, n_sigma=3.0)
        assert b.pruned <= b.pruned_bound
        assert b.mass.sum() + b.outside + b.pruned == pytest.approx(1.0, abs=1e-13)


def test_bvn_cdf_tiny_arguments_do_not_underflow():
    # h * k underflows to 0 here; the branch of Owen's formula must use the signs.
    t = 2.6e-275
    for r in (0.0, 0.5, -0.5):
        ref = 0.25 + np.arcsin(r) / (2 * np.pi)
        assert bvn_cdf(-t, -t, r) == pytest.approx(ref, abs=1e-15)
        assert bvn_cdf(t, t, r) == pytest.approx(ref, abs=1e-15)
        assert bvn_cdf(-t, t, r) == pytest.approx(ref, abs=1e-15)
    b = pose_belief([t, t], np.eye(2), GRID, n_sigma=3.0)
    assert b.mass.sum() + b.outside + b.pruned == pytest.approx(1.0, abs=1e-13)
    assert b.outside == pytest.approx(0.75, abs=1e-12)
