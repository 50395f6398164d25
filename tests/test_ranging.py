"""hybrid.ranging: reference fixes, Monte Carlo of the generative model, Jacobians by
central differences, the acceptance rule's rejections, bad input, property tests."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybrid.ranging import (
    ANCHOR_STD,
    RangeFix,
    RangingConfig,
    Rejection,
    admit,
    fix_from_ranges,
    fix_jacobians,
    gauss_newton,
    linear_start,
    most_redundant,
)
from tests._hyp import examples

LM = np.array([3.0, 4.0])


def _ring(n: int = 6, radius: float = 6.0, a0: float = 0.2, a1: float = 2.0,
          centre=LM) -> np.ndarray:
    ang = np.linspace(a0, a1, n)
    return np.column_stack([centre[0] + radius * np.cos(ang), centre[1] + radius * np.sin(ang)])


def _ranges(pos: np.ndarray, lm=LM) -> np.ndarray:
    return np.linalg.norm(pos - lm, axis=-1)


# --------------------------------------------------------------------- reference values
def test_exact_fix_from_noise_free_ranges():
    rng = np.random.default_rng(2)
    lm = np.array([1.5, -2.0])
    pos = rng.uniform(-5, 5, (6, 2))
    r = _ranges(pos, lm)
    np.testing.assert_allclose(linear_start(pos, r), lm, atol=1e-9)
    l, u, e, info = gauss_newton(pos, r, np.ones(6), lm + 0.5)
    np.testing.assert_allclose(l, lm, atol=1e-10)
    np.testing.assert_allclose(e, 0, atol=1e-10)
    np.testing.assert_allclose(info, u.T @ u)
    fix = fix_from_ranges(pos, r, np.full(6, 0.01))
    assert fix.accepted
    np.testing.assert_allclose(fix.position, lm, atol=1e-9)
    np.testing.assert_allclose(fix.chi2, 0.0, atol=1e-12)
    # the information of unit directions weighted 1 / var, by hand
    d = lm - pos
    u_ref = d / np.linalg.norm(d, axis=1)[:, None]
    np.testing.assert_allclose(fix.information, u_ref.T @ u_ref / 0.01, rtol=1e-9)
    np.testing.assert_allclose(fix.covariance, np.linalg.inv(u_ref.T @ u_ref / 0.01),
                               rtol=1e-8)


def test_batched_equals_one_by_one_and_masking():
    rng = np.random.default_rng(7)
    lms = rng.uniform(-5, 5, (4, 2))
    pos = rng.uniform(-8, 8, (4, 7, 2))
    r = _ranges(pos, lms[:, None]) + rng.normal(0, 0.05, (4, 7))
    var = np.full((4, 7), 0.05 ** 2)
    valid = np.ones((4, 7), dtype=bool)
    valid[1, 5:] = False
    valid[3, 4:] = False
    batch = fix_from_ranges(pos, r, var, valid=valid)
    for i in range(4):
        n = int(valid[i].sum())
        one = fix_from_ranges(pos[i, :n], r[i, :n], var[i, :n])
        assert batch.status[i] == one.status
        np.testing.assert_allclose(batch.position[i], one.position, atol=1e-9)
        np.testing.assert_allclose(batch.information[i], one.information, rtol=1e-9)
        np.testing.assert_allclose(batch.d_ranges[i, :, :n], one.d_ranges, rtol=1e-7,
                                   atol=1e-12)
        np.testing.assert_array_equal(batch.d_ranges[i, :, n:], 0.0)
    # padded entries may hold anything, even NaN
    pos_nan = pos.copy()
    pos_nan[~valid] = np.nan
    again = fix_from_ranges(pos_nan, np.where(valid, r, np.nan), var, valid=valid)
    np.testing.assert_array_equal(again.status, batch.status)
    np.testing.assert_allclose(again.position, batch.position)


def test_linear_start_collinear_is_nan():
    pos = np.column_stack([np.arange(4.0), np.zeros(4)])
    assert np.all(np.isnan(linear_start(pos, _ranges(pos))))


def test_noisy_fix_matches_monte_carlo_of_the_generative_model():
    """Mean and covariance of the fix under r_i = |l - p_i| + N(0, var_i), and with
    uncertain positions, against the linearisation G_p C G_p^T + G_r R G_r^T."""
    rng = np.random.default_rng(5)
    m = 5
    pos = _ring(m)
    sd = 0.05
    var = np.full(m, sd ** 2)
    C = np.stack([np.diag([0.01, 0.02]) ** 2 for _ in range(m)])
    ref = fix_from_ranges(pos, _ranges(pos), var)
    G_r, G_p = ref.d_ranges, ref.d_positions
    P = G_r @ np.diag(var) @ G_r.T + np.einsum("mij,mjk,mlk->il", G_p, C, G_p)
    N = 20_000
    P_s = pos + rng.standard_normal((N, m, 2)) * np.sqrt(np.diagonal(C, axis1=1, axis2=2))
    R_s = _ranges(pos) + rng.standard_normal((N, m)) * sd      # ranges from the true positions
    fix = fix_from_ranges(P_s, R_s, var, RangingConfig(n_scan=16), position_cov=C)
    assert fix.accepted.mean() > 0.99
    L = fix.position[fix.accepted]
    err = L - LM
    np.testing.assert_allclose(err.mean(0), 0.0, atol=4 * np.sqrt(np.diag(P).max() / N) + 2e-3)
    np.testing.assert_allclose(err.T @ err / len(L), P, rtol=0.06, atol=0.03 * np.abs(P).max())
    # the range-noise part alone is the inverse information
    np.testing.assert_allclose(G_r @ np.diag(var) @ G_r.T, ref.covariance, rtol=1e-8)
    # the chi-square statistic of accepted fixes has m - 2 degrees of freedom
    s2 = var + np.einsum("nmi,mij,nmj->nm", fix.directions, C, fix.directions)
    chi = np.sum(fix.residuals ** 2 / s2, axis=1)
    np.testing.assert_allclose(chi, fix.chi2, rtol=1e-10)
    assert abs(chi.mean() - (m - 2)) < 0.1 * (m - 2)


# --------------------------------------------------------------------- Jacobians
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobians_against_central_differences(seed):
    """d_ranges, d_positions and d_poses of a noise-free fix against central differences
    of the whole estimator (starts, Gauss-Newton, selection)."""
    rng = np.random.default_rng(seed)
    m = 6
    lm = rng.uniform(-3, 3, 2)
    pos = lm + rng.uniform(3, 8, m)[:, None] * np.column_stack(
        [np.cos(a := np.sort(rng.uniform(0, 2 * np.pi, m))), np.sin(a)])
    r = _ranges(pos, lm)
    var = rng.uniform(0.01, 0.04, m)
    fix = fix_from_ranges(pos, r, var)
    assert fix.accepted
    h = 1e-6

    def solve(p, rr):
        return fix_from_ranges(p, rr, var).position

    Jr = np.column_stack([(solve(pos, r + h * e) - solve(pos, r - h * e)) / (2 * h)
                          for e in np.eye(m)])
    np.testing.assert_allclose(fix.d_ranges, Jr, rtol=1e-5, atol=1e-8)
    Jp = np.empty((m, 2, 2))
    for i in range(m):
        for j in range(2):
            dp = np.zeros_like(pos)
            dp[i, j] = h
            Jp[i, :, j] = (solve(pos + dp, r) - solve(pos - dp, r)) / (2 * h)
    np.testing.assert_allclose(fix.d_positions, Jp, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(fix.d_positions.sum(0), np.eye(2), atol=1e-10)
    Gc = fix.d_poses()
    assert Gc.shape == (2, 3 * m)
    np.testing.assert_array_equal(Gc[:, 2::3], 0.0)
    np.testing.assert_allclose(Gc.reshape(2, m, 3)[:, :, :2], np.moveaxis(Jp, 0, 1),
                               rtol=1e-5, atol=1e-8)


def test_fix_jacobians_batched_and_consistent():
    rng = np.random.default_rng(3)
    u = rng.normal(size=(3, 5, 2))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    w = rng.uniform(1, 5, (3, 5))
    info = np.einsum("bmi,bm,bmj->bij", u, w, u)
    d_r, d_p = fix_jacobians(u, w, info)
    for b in range(3):
        M = np.linalg.inv(info[b])
        np.testing.assert_allclose(d_r[b], M @ (u[b] * w[b][:, None]).T, rtol=1e-10)
        np.testing.assert_allclose(d_p[b].sum(0), np.eye(2), atol=1e-10)


# --------------------------------------------------------------------- rejections
def test_too_few_ranges():
    pos = _ring(2, a1=1.5)
    fix = fix_from_ranges(pos, _ranges(pos), np.full(2, 0.01))
    assert fix.status == Rejection.TOO_FEW and not fix.accepted
    pos = _ring(3)
    assert fix_from_ranges(pos, _ranges(pos), np.full(3, 0.01), RangingConfig(min_ranges=4)
                           ).status == Rejection.TOO_FEW


def test_collinear_positions_are_ambiguous():
    """Positions on a line: the landmark and its mirror image fit equally well."""
    pos = np.column_stack([np.linspace(-4, 4, 6), np.zeros(6)])
    fix = fix_from_ranges(pos, _ranges(pos), np.full(6, 0.01))
    assert fix.status == Rejection.AMBIGUOUS
    pos2 = pos.copy()
    pos2[::2, 1] = 3.0                                           # two-dimensional spread
    fix2 = fix_from_ranges(pos2, _ranges(pos2), np.full(6, 0.01))
    assert fix2.accepted
    np.testing.assert_allclose(fix2.position, LM, atol=1e-8)


def test_mirror_margin_decides_a_nearly_collinear_path():
    """A path bending by 0.1 m: the mirror solution is worse by a chi of about 4 - rejected
    at the default margin 9, accepted at margin 1."""
    x = np.linspace(-4, 4, 6)
    pos = np.column_stack([x, 0.1 * (x / 4) ** 2])
    r = _ranges(pos)
    var = np.full(6, 0.05 ** 2)
    fix = fix_from_ranges(pos, r, var)
    mirror = fix_from_ranges(pos, r, var, RangingConfig(mirror_margin=0.0, min_conditioning=0.01))
    assert fix.status == Rejection.AMBIGUOUS
    assert mirror.accepted and np.allclose(mirror.position, LM, atol=1e-6)


def test_inconsistent_ranges_fail_the_gate():
    pos = _ring(6, a0=0.0, a1=2 * np.pi * 5 / 6)
    r = _ranges(pos) + np.array([0, 1, 0, -1, 0, 1])
    fix = fix_from_ranges(pos, r, np.full(6, 0.01))
    assert fix.status == Rejection.INCONSISTENT
    # the same residuals pass when the positions are that uncertain
    C = np.broadcast_to(np.eye(2), (6, 2, 2))
    assert fix_from_ranges(pos, r, np.full(6, 0.01), position_cov=C).accepted


def test_short_baseline_is_ill_conditioned():
    """Three positions 0.5 m apart seeing a landmark 20 m away: the directions span a
    couple of degrees; accepted once the baseline spans the plane."""
    pos = np.array([[0.0, 0.0], [0.5, 0.0], [0.25, 0.45]])
    lm = np.array([20.0, 3.0])
    fix = fix_from_ranges(pos, _ranges(pos, lm), np.full(3, 1e-6))
    assert fix.status == Rejection.ILL_CONDITIONED
    wide = _ring(4, radius=20.0, a0=0.0, a1=np.pi, centre=lm)
    assert fix_from_ranges(wide, _ranges(wide, lm), np.full(4, 1e-6)).accepted


def test_landmark_on_a_position_is_degenerate():
    pos = np.zeros((4, 2))
    fix = fix_from_ranges(pos, np.zeros(4), np.full(4, 0.01))
    assert fix.status == Rejection.DEGENERATE


# --------------------------------------------------------------------- bad input
@pytest.mark.parametrize("what,bad,match", [
    ("r", np.nan, "range 2"), ("r", -1.0, "range 2"), ("p", np.nan, "position 2"),
    ("v", 0.0, "range variance 2"), ("v", np.inf, "range variance 2")])
def test_bad_input_names_the_entry(what, bad, match):
    pos = _ring(5)
    r = _ranges(pos)
    var = np.full(5, 0.01)
    arrs = {"p": pos.copy(), "r": r.copy(), "v": var.copy()}
    arrs[what][2] = bad
    with pytest.raises(ValueError, match=match):
        fix_from_ranges(arrs["p"], arrs["r"], arrs["v"])


def test_bad_shapes_and_config():
    with pytest.raises(ValueError, match="shape"):
        fix_from_ranges(np.zeros((4, 3)), np.ones(4), np.ones(4))
    with pytest.raises(TypeError, match="RangingConfig"):
        fix_from_ranges(_ring(4), np.ones(4), np.ones(4), config={"min_ranges": 3})
    for kw in (dict(min_ranges=2), dict(max_ranges=2), dict(min_ranges=True),
               dict(min_spacing=-1.0), dict(mirror_margin=np.inf), dict(min_conditioning=0.0),
               dict(min_conditioning=0.6), dict(gate_probability=1.0), dict(iterations=0),
               dict(n_scan=4)):
        with pytest.raises(ValueError, match=next(iter(kw))):
            RangingConfig(**kw)


# --------------------------------------------------------------------- buffering
def test_admit_and_most_redundant():
    cfg = RangingConfig(min_spacing=1.0)
    assert admit(np.zeros((0, 2)), [0.0, 0.0], cfg)
    kept = np.array([[0.0, 0.0], [3.0, 0.0]])
    assert not admit(kept, [0.5, 0.5], cfg)
    assert admit(kept, [1.0, 0.0], cfg)
    assert most_redundant(np.array([[0.0, 0.0], [5.0, 0.0], [5.2, 0.0], [9.0, 0.0]])) == 1


def test_anchor_prior_is_one_definition():
    """Every method's anchor-prior default is the shared constant."""
    from baselines.ekf_slam import EKFSLAMConfig
    from baselines.fastslam import FastSLAMConfig
    from baselines.gtsam_smoothers import BatchConfig, ISAM2Config
    for cfg in (EKFSLAMConfig(), FastSLAMConfig(), ISAM2Config(), BatchConfig()):
        assert cfg.anchor_std == ANCHOR_STD


# --------------------------------------------------------------------- properties
@settings(max_examples=examples(60), deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), m=st.integers(3, 9),
       spread=st.floats(0.01, 10.0), noise=st.floats(0.0, 0.5))
def test_property_information_symmetric_psd(seed, m, spread, noise):
    """Whatever the geometry and noise: the information is symmetric PSD, the status a
    Rejection, accepted fixes finite with covariance = information^-1 and Jacobians that
    satisfy sum_i dl/dp_i = I."""
    rng = np.random.default_rng(seed)
    pos = rng.normal(0, spread, (m, 2))
    lm = rng.uniform(-10, 10, 2)
    var = rng.uniform(1e-4, 0.1, m)
    r = np.abs(_ranges(pos, lm) + noise * rng.standard_normal(m))
    fix = fix_from_ranges(pos, r, var, RangingConfig(n_scan=36))
    assert isinstance(fix, RangeFix)
    assert int(fix.status) in {int(x) for x in Rejection}
    info = fix.information
    if np.all(np.isfinite(info)):
        np.testing.assert_array_equal(info, info.T)
        assert np.linalg.eigvalsh(info)[0] >= -1e-9 * max(1.0, np.abs(info).max())
    if fix.accepted:
        assert np.all(np.isfinite(fix.position))
        np.testing.assert_allclose(fix.covariance @ info, np.eye(2), atol=1e-6)
        np.testing.assert_allclose(fix.d_positions.sum(0), np.eye(2), atol=1e-6)


@settings(max_examples=examples(30), deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_property_same_input_same_bits(seed):
    rng = np.random.default_rng(seed)
    pos = rng.normal(0, 5, (6, 2))
    r = np.abs(rng.normal(5, 2, 6))
    a = fix_from_ranges(pos, r, np.full(6, 0.01))
    b = fix_from_ranges(pos.copy(), r.copy(), np.full(6, 0.01))
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.status, b.status)
