"""Observation model ``A^(k)`` (eq. 8) and observed symbols (design 2.4-2.5).

The hard check is against Monte Carlo sampling of the generative process:
true pose from the full 3-D belief ``N(mu, P)`` (heading included), landmark
uniform in its cell, range-bearing noise, projection from the estimate ``mu``,
counted per cell / "other". Each version has its own stated bound on the
largest entry error (beyond 5 binomial standard errors of the MC estimate).
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from scipy import integrate

from hybrid.belief import gaussian_rect_prob, pose_belief
from hybrid.cells import candidate_blocks
from hybrid.data import Grid
from hybrid.errors import DataError
from hybrid.models import inverse_range_bearing, range_bearing
from hybrid.obsmodel import (
    ObsModelOptions,
    observation_models_faithful,
    observation_models_fast,
    observed_symbols,
)
from tests._hyp import examples

POSE_GRID = Grid(0.0, 0.0, 10.0, 10.0, 20, 20)       # the paper's grid, 0.5 cells
R_DEFAULT = np.diag([0.05 ** 2, np.deg2rad(1.0) ** 2])


# ----------------------------------------------------------------------------- Monte Carlo
def mc_observation_model(map_grid, mu, P, cand_row, R, n_per_col, rng):
    """Empirical ``A`` (D + 1, D) of the generative process, ``n_per_col`` draws per column."""
    D = cand_row.size
    valid = np.flatnonzero(cand_row >= 0)
    wx, wy = map_grid.cell_size
    w, U = np.linalg.eigh(P)
    Lp = U * np.sqrt(np.maximum(w, 0.0))
    Lr = np.linalg.cholesky(R)
    iy, ix = np.divmod(cand_row[valid], map_grid.nx)
    shape = (valid.size, n_per_col)
    l = np.stack([map_grid.x_min + (ix[:, None] + rng.random(shape)) * wx,
                  map_grid.y_min + (iy[:, None] + rng.random(shape)) * wy], -1)
    x = mu + rng.standard_normal(shape + (3,)) @ Lp.T
    z = range_bearing(x, l) + rng.standard_normal(shape + (2,)) @ Lr.T
    p = inverse_range_bearing(mu, z.reshape(-1, 2)).reshape(shape + (2,))
    cell = map_grid.cell_index(p)
    lut = np.full(map_grid.n_cells + 1, D)
    lut[cand_row[valid]] = valid
    sym = lut[np.where(cell >= 0, cell, map_grid.n_cells)]
    A = np.zeros((D + 1, D))
    for jj, j in enumerate(valid):        # counting per column (test code only)
        A[:, j] = np.bincount(sym[jj], minlength=D + 1) / n_per_col
    return A


def make_case(r_cells, sig_phi, pos_std=0.05, pos_corr=0.0, phi_corr=0.3, refine=1, w=2,
              bearing=0.7, mu=(3.1, 3.3, 0.4), R=R_DEFAULT):
    """A pose belief and one landmark's candidate block at ``r_cells`` map cells."""
    mg = POSE_GRID.refine(refine)
    cw = mg.cell_size[0]
    mu = np.array(mu, dtype=float)
    P = np.zeros((3, 3))
    P[:2, :2] = pos_std ** 2 * np.array([[1.0, pos_corr], [pos_corr, 1.0]])
    P[2, 2] = sig_phi ** 2
    P[0, 2] = P[2, 0] = phi_corr * pos_std * sig_phi
    P[1, 2] = P[2, 1] = -0.5 * phi_corr * pos_std * sig_phi
    lpos = mu[:2] + r_cells * cw * np.array([np.cos(bearing + mu[2]), np.sin(bearing + mu[2])])
    cand, _ = candidate_blocks(mg, lpos[None], w)
    return mg, mu, P, cand, np.asarray(R)[None]


def model(version, geometry, mg, mu, P, cand, R, **kw):
    if version == "fast":
        return observation_models_fast(mg, mu, P, cand, R,
                                       ObsModelOptions(geometry=geometry, **kw))
    b = pose_belief(mu[:2], P[:2, :2], POSE_GRID, min_mass=1e-7)
    return observation_models_faithful(mg, mu, P, b, cand, R,
                                       ObsModelOptions(geometry=geometry, **kw))


def excess_error(A_model, A_mc, n):
    """Largest ``|A_model - A_mc|`` beyond 5 binomial standard errors."""
    se = np.sqrt(np.clip(A_model * (1 - A_model), 1.0 / n, None) / n)
    return float(np.max(np.abs(A_model - A_mc) - 5.0 * se)), float(np.abs(A_model - A_mc).max())


# Geometries: (name, make_case kwargs). Cell size 0.5 (map cells for refine=2: 0.25).
GEOMETRIES = {
    "short_r1_small_heading": dict(r_cells=1, sig_phi=0.01),
    "short_r2_corr_pose": dict(r_cells=2, sig_phi=0.05, pos_std=0.2, pos_corr=0.75),
    "mid_r4_heading0.1_strong_corr": dict(r_cells=4, sig_phi=0.1, pos_std=0.15, phi_corr=0.8),
    "long_r8_small_heading_corr": dict(r_cells=8, sig_phi=0.01, pos_std=0.2, pos_corr=-0.6),
    "long_r8_heading0.1": dict(r_cells=8, sig_phi=0.1),
    "long_r8_heading0.2": dict(r_cells=8, sig_phi=0.2),
    "long_r16_heading0.2": dict(r_cells=16, sig_phi=0.2),
    "long_r24_heading0.05": dict(r_cells=24, sig_phi=0.05, bearing=0.3),
    "finer_map_r8_heading0.05": dict(r_cells=8, sig_phi=0.05, pos_std=0.1, pos_corr=0.5,
                                     refine=2),
    "wide_pose_r4": dict(r_cells=4, sig_phi=0.05, pos_std=0.5, pos_corr=0.3),
    "clipped_corner": dict(r_cells=3, sig_phi=0.05, mu=(0.6, 0.4, 3.6), bearing=0.5),
}

# Stated bounds on the excess error (beyond 5 MC standard errors), per version.
BOUNDS = {("fast", "column"): 0.008, ("faithful", "column"): 0.008}


def _mc_check(version, geometry, name, n):
    mg, mu, P, cand, R = make_case(**GEOMETRIES[name])
    A = model(version, geometry, mg, mu, P, cand, R).A[0]
    A_mc = mc_observation_model(mg, mu, P, cand[0], R[0], n,
                                np.random.default_rng(zlib.crc32(name.encode())))
    return excess_error(A, A_mc, n)


FAST_SET = ["short_r1_small_heading", "long_r8_heading0.2", "finer_map_r8_heading0.05"]


@pytest.mark.parametrize("name", FAST_SET)
@pytest.mark.parametrize("version", ["fast", "faithful"])
def test_model_matches_monte_carlo_quick(version, name):
    excess, raw = _mc_check(version, "column", name, 40_000)
    assert excess <= BOUNDS[(version, "column")], (excess, raw)


@pytest.mark.slow
@pytest.mark.parametrize("name", [g for g in GEOMETRIES if g not in FAST_SET])
@pytest.mark.parametrize("version", ["fast", "faithful"])
def test_model_matches_monte_carlo(version, name):
    excess, raw = _mc_check(version, "column", name, 100_000)
    assert excess <= BOUNDS[(version, "column")], (excess, raw)


@pytest.mark.slow
@pytest.mark.parametrize("version", ["fast", "faithful"])
def test_block_geometry_bound_at_small_heading_uncertainty(version):
    # The Toeplitz ("block") geometry: one geometry per component; its stated
    # bound holds while sd(heading error) * block radius stays small.
    for name in ("short_r2_corr_pose", "long_r8_small_heading_corr"):
        excess, raw = _mc_check(version, "block", name, 100_000)
        assert excess <= 0.03, (name, excess, raw)


# ----------------------------------------------------------------------------- structure
@pytest.mark.parametrize("version", ["fast", "faithful"])
@pytest.mark.parametrize("geometry", ["block", "column"])
def test_columns_sum_to_one_and_padding_is_inert(version, geometry):
    mg = POSE_GRID
    mu = np.array([0.7, 0.6, 0.3])
    P = np.diag([0.03, 0.02, 0.02 ** 2])
    xy = np.array([[0.1, 0.2], [5.0, 5.0], [9.9, 3.0], [2.2, 1.1]])
    cand, mask = candidate_blocks(mg, xy, 2)
    R = np.broadcast_to(R_DEFAULT, (4, 2, 2))
    om = model(version, geometry, mg, mu, P, cand, R)
    A = om.A
    D = cand.shape[1]
    assert A.shape == (4, D + 1, D)
    assert np.all(A >= 0) and np.all(A <= 1)
    np.testing.assert_allclose(A.sum(axis=1)[mask], 1.0, rtol=0, atol=1e-12)
    assert np.all(A[:, :, :][np.broadcast_to(~mask[:, None, :], A.shape)] == 0)   # columns
    rows = np.concatenate([~mask, np.zeros((4, 1), bool)], axis=1)
    assert np.all(A[np.broadcast_to(rows[:, :, None], A.shape)] == 0)              # rows
    np.testing.assert_array_equal(om.valid, mask)
    d = om.diagonal()
    assert d.shape == (4, D) and np.all(d[~mask] == 0)


def test_block_geometry_is_toeplitz():
    mg, mu, P, cand, R = make_case(r_cells=6, sig_phi=0.03)
    A = observation_models_fast(mg, mu, P, cand, R, ObsModelOptions(geometry="block")).A[0]
    ix, iy = np.divmod(cand[0], mg.nx)[1], np.divmod(cand[0], mg.nx)[0]
    off = {}
    for i in range(25):
        for j in range(25):
            off.setdefault((ix[i] - ix[j], iy[i] - iy[j]), []).append(A[i, j])
    assert max(np.ptp(v) for v in off.values()) < 1e-14


def test_noise_free_model_is_identity():
    # No pose, heading or sensor uncertainty: p = l exactly, A = I ("other" = 0).
    mg, mu, _, cand, _ = make_case(r_cells=5, sig_phi=0.0)
    P = np.zeros((3, 3))
    R = np.diag([1e-20, 1e-20])[None]
    for geometry in ("block", "column"):
        A = observation_models_fast(mg, mu, P, cand, R, ObsModelOptions(geometry=geometry)).A[0]
        np.testing.assert_allclose(A[:25], np.eye(25), atol=1e-5)


def test_box_convolution_matches_numerical_integration():
    # Pose-only uncertainty (no heading, negligible sensor noise): e = -delta exactly,
    # so A[i, j] = mean over l in cell j of P(l - delta in cell i): a 2-D integral of
    # exact rectangle probabilities.
    mg = POSE_GRID
    mu = np.array([4.0, 4.0, 0.0])
    Pxy = np.array([[0.04, 0.025], [0.025, 0.03]])
    P = np.zeros((3, 3))
    P[:2, :2] = Pxy
    R = np.diag([1e-16, 1e-16])[None]
    cand, _ = candidate_blocks(mg, np.array([[6.1, 5.2]]), 1)
    A = observation_models_fast(mg, mu, P, cand, R, ObsModelOptions(geometry="column")).A[0]
    c = mg.centres(cand[0])
    for i, j in [(4, 4), (5, 4), (1, 3), (8, 0)]:
        lo_i, hi_i = c[i] - 0.25, c[i] + 0.25

        def f(y, x, lo_i=lo_i, hi_i=hi_i):
            # p = l - delta in cell i  <=>  delta in (l - hi_i, l - lo_i]
            return float(gaussian_rect_prob([0, 0], Pxy, [[x, y] - hi_i], [[x, y] - lo_i])[0])
        ref = integrate.dblquad(f, c[j][0] - 0.25, c[j][0] + 0.25, c[j][1] - 0.25,
                                c[j][1] + 0.25, epsabs=1e-10)[0] / 0.25
        assert A[i, j] == pytest.approx(ref, abs=2e-6)


def test_fast_and_faithful_agree_on_typical_geometry():
    mg, mu, P, cand, R = make_case(r_cells=6, sig_phi=0.03, pos_std=0.2, pos_corr=0.4)
    Af = model("fast", "column", mg, mu, P, cand, R).A
    Ab = model("faithful", "column", mg, mu, P, cand, R).A
    assert np.max(np.abs(Af - Ab)) < 0.01


def test_heading_kernels_converge():
    # More kernels than "auto" chooses changes little; a single Gaussian is worse.
    mg, mu, P, cand, R = make_case(r_cells=16, sig_phi=0.2)
    A_auto = observation_models_fast(mg, mu, P, cand, R).A
    A_many = observation_models_fast(mg, mu, P, cand, R,
                                     ObsModelOptions(heading_kernels=61, max_kernels=61)).A
    A_one = observation_models_fast(mg, mu, P, cand, R, ObsModelOptions(heading_kernels=1)).A
    assert np.max(np.abs(A_auto - A_many)) < 0.004
    assert np.max(np.abs(A_one - A_many)) > 0.03


def test_deterministic_and_batch_independent():
    mg = POSE_GRID
    mu = np.array([5.0, 5.0, 0.3])
    P = np.diag([0.04, 0.04, 0.03 ** 2])
    xy = np.random.default_rng(0).uniform(1, 9, (30, 2))
    cand, _ = candidate_blocks(mg, xy, 2)
    R = np.broadcast_to(R_DEFAULT, (30, 2, 2))
    a = observation_models_fast(mg, mu, P, cand, R).A
    b = observation_models_fast(mg, mu, P, cand, R).A
    assert np.array_equal(a, b)
    c = observation_models_fast(mg, mu, P, cand[7:9], R[7:9]).A
    np.testing.assert_allclose(c, a[7:9], rtol=0, atol=1e-15)


# ----------------------------------------------------------------------------- symbols
def test_observed_symbols():
    mg = POSE_GRID
    mu = np.array([2.0, 3.0, 0.5])
    cand, _ = candidate_blocks(mg, np.array([[4.1, 4.2], [4.1, 4.2], [4.1, 4.2], [0.2, 0.2]]),
                               1)
    targets = np.array([[4.1, 4.2], [3.7, 4.6], [7.0, 7.0], [-0.3, 0.2]])
    d = targets - mu[:2]
    z = np.stack([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0]) - mu[2]], -1)
    np.testing.assert_allclose(inverse_range_bearing(mu, z), targets, atol=1e-12)
    sym = observed_symbols(mg, mu, z, cand)
    assert sym.tolist() == [4, 6, 9, 9]     # centre; dx=-1, dy=+1; other; off-grid -> other


# ----------------------------------------------------------------------------- bad input
def test_bad_input_raises_naming_step_and_landmark():
    mg, mu, P, cand, R = make_case(r_cells=4, sig_phi=0.05)
    cand2 = np.vstack([cand, cand])
    R2 = np.concatenate([R, R])
    R2[1] = [[1.0, 2.0], [2.0, 1.0]]
    with pytest.raises(DataError, match="step 5, landmark 42: measurement covariance"):
        observation_models_fast(mg, mu, P, cand2, R2, step=5, landmark_ids=[41, 42])
    with pytest.raises(DataError, match="step 5: pose covariance"):
        observation_models_fast(mg, mu, -np.eye(3), cand, R, step=5)
    with pytest.raises(DataError, match="pose mean"):
        observation_models_fast(mg, [np.nan, 0, 0], P, cand, R, step=5)
    bad = cand.copy()
    bad[0, 0] = mg.n_cells
    with pytest.raises(DataError, match="landmark 7: candidate cell index"):
        observation_models_fast(mg, mu, P, bad, R, step=1, landmark_ids=[7])
    with pytest.raises(ValueError):
        observation_models_fast(mg, mu, P, cand, R, ObsModelOptions(geometry="diagonal"))


@pytest.mark.parametrize("field,value", [
    ("geometry", "diagonal"), ("heading_kernels", 0), ("heading_kernels", 2.5),
    ("heading_kernels", "many"), ("max_spread", 0.0), ("max_bend", float("nan")),
    ("max_kernels", 0), ("quad_nodes", 1), ("quad_nodes", True),
])
def test_options_validated_once_at_construction(field, value):
    with pytest.raises(ValueError, match=field):
        ObsModelOptions(**{field: value})


def test_trusted_path_gives_the_same_bits():
    mg, mu, P, cand, R = make_case(r_cells=4, sig_phi=0.05)
    opt = ObsModelOptions(geometry="column")
    a = observation_models_fast(mg, mu, P, cand, R, opt).A
    b = observation_models_fast(mg, mu, P, cand, R, opt, check_input=False).A
    assert np.array_equal(a, b)
    with pytest.raises(TypeError, match="ObsModelOptions"):
        observation_models_fast(mg, mu, P, cand, R, {"geometry": "block"})


# ----------------------------------------------------------------------------- properties
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=examples(25), deadline=None)
@given(x=st.floats(0.2, 9.8), y=st.floats(0.2, 9.8), phi=st.floats(-np.pi, np.pi),
       lx=st.floats(-1.0, 11.0), ly=st.floats(-1.0, 11.0), pos=st.floats(1e-4, 1.0),
       corr=st.floats(-0.95, 0.95), sphi=st.floats(0.0, 0.3), pcorr=st.floats(-0.9, 0.9),
       sr=st.floats(1e-3, 0.5), sb=st.floats(1e-3, 0.1), w=st.integers(0, 2),
       faithful=st.booleans(), geometry=st.sampled_from(["block", "column"]))
def test_property_models_are_column_stochastic(x, y, phi, lx, ly, pos, corr, sphi, pcorr, sr,
                                               sb, w, faithful, geometry):
    mu = np.array([x, y, phi])
    L = np.array([[pos, 0.0, 0.0], [pos * corr, pos * np.sqrt(1 - corr ** 2), 0.0],
                  [sphi * pcorr, 0.0, sphi * np.sqrt(1 - pcorr ** 2)]])
    P = L @ L.T
    R = np.diag([sr ** 2, sb ** 2])[None]
    cand, mask = candidate_blocks(POSE_GRID, np.array([[lx, ly]]), w)
    if faithful:
        b = pose_belief(mu[:2], P[:2, :2], POSE_GRID, min_mass=1e-6)
        om = observation_models_faithful(POSE_GRID, mu, P, b, cand, R,
                                         ObsModelOptions(geometry=geometry, max_kernels=9))
    else:
        om = observation_models_fast(POSE_GRID, mu, P, cand, R,
                                     ObsModelOptions(geometry=geometry, max_kernels=9))
    A = om.A[0]
    assert np.all(np.isfinite(A)) and np.all(A >= 0) and np.all(A <= 1)
    np.testing.assert_allclose(A.sum(axis=0)[mask[0]], 1.0, rtol=0, atol=1e-12)
    assert np.all(A[:, ~mask[0]] == 0)


# ----------------------------------------------------------------------------- near field
def _block_distance_cells(mg, mu, cand_row):
    from hybrid.cells import cell_coords
    ix, iy = cell_coords(mg, cand_row[cand_row >= 0])
    w = mg.cell_size[0]
    x0, x1 = mg.x_min + ix.min() * w, mg.x_min + (ix.max() + 1) * w
    y0, y1 = mg.y_min + iy.min() * w, mg.y_min + (iy.max() + 1) * w
    dx = max(x0 - mu[0], 0.0, mu[0] - x1)
    dy = max(y0 - mu[1], 0.0, mu[1] - y1)
    return float(np.hypot(dx, dy) / w)


R_PAPER = np.diag([0.1 ** 2, np.deg2rad(1.0) ** 2])
R_3X = np.diag([0.3 ** 2, np.deg2rad(3.0) ** 2])
NEAR_CASES = {
    "paper_inside_block": dict(r_cells=0.0, R=R_PAPER, w=1),
    "paper_next_to_block": dict(r_cells=2.0, R=R_PAPER, w=1),
    "3x_inside_block": dict(r_cells=0.7, R=R_3X, w=1),
    "3x_next_to_block": dict(r_cells=2.5, R=R_3X, w=1),
    "3x_1.4_cells_5x5": dict(r_cells=4.0, R=R_3X, w=2),
    "3x_3.5_cells": dict(r_cells=6.0, R=R_3X, w=1),
}


@pytest.mark.parametrize("version", ["fast", "faithful"])
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n.startswith("3x")
                                  and n != "3x_inside_block" else n for n in NEAR_CASES])
def test_near_field_bound(name, version):
    """Issue 6/9 section 6: the stated bound as a function of distance, against Monte Carlo.

    The largest entry error beyond 5 binomial standard errors (2e5 draws per column)
    stays below ``model_error_bound(d, s)`` (d: cells from the estimate to the block,
    s: range sd in cells). Inside the block with 3x the paper's noise the raw error
    exceeds 0.05: the far-field figure 0.008 does not hold there.
    """
    from hybrid.obsmodel import model_error_bound
    kw = NEAR_CASES[name]
    mg, mu, P, cand, R = make_case(sig_phi=0.02, pos_std=0.05, **kw)
    n = 200_000
    A = model(version, "column", mg, mu, P, cand, R).A[0]
    A_mc = mc_observation_model(mg, mu, P, cand[0], R[0], n,
                                np.random.default_rng(zlib.crc32(name.encode())))
    excess, raw = excess_error(A, A_mc, n)
    d = _block_distance_cells(mg, mu, cand[0])
    s = float(np.sqrt(R[0, 0, 0])) / mg.cell_size[0]
    bound = float(model_error_bound(d, s))
    assert excess <= bound, (excess, raw, d, s, bound)
    if name == "3x_inside_block":
        assert raw > 0.05


def test_near_field_excess_shape():
    from hybrid.obsmodel import model_error_bound, near_field_excess
    d = np.array([0.0, 1.0, 4.0, 100.0])
    e = near_field_excess(d, 0.2)
    assert np.all(np.diff(e) < 0) and e[-1] < 1e-4
    assert np.all(near_field_excess(1.0, np.array([0.1, 0.2, 0.6])) > 0)
    np.testing.assert_allclose(model_error_bound(d, 0.2) - e, 0.008)
