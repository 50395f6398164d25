"""compare.core.metrics against hand-computed values, closed forms and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compare.core import metrics as M
from hybrid.contract import CellDistribution, LandmarkEstimates
from hybrid.data import Grid
from tests._hyp import examples


def test_summarize_errors_hand_values():
    s = M.summarize_errors([3.0, 4.0, 0.0, np.nan])
    assert s.n == 3
    assert s.rmse == pytest.approx(np.sqrt(25 / 3))
    assert s.median == 3.0 and s.max == 4.0 and s.mean == pytest.approx(7 / 3)
    empty = M.summarize_errors([])
    assert empty.n == 0 and np.isnan(empty.rmse)
    assert M.summarize_errors([1.0]).as_dict("lm_")["lm_rmse"] == 1.0


def test_landmark_errors_and_matching():
    np.testing.assert_allclose(M.landmark_errors([[0, 0], [1, 1]], [[3, 4], [1, 2]]), [5, 1])
    i, j = M.match_ids([1, 2, 5], [1, 2, 3, 4])
    np.testing.assert_array_equal(i, [0, 1])
    np.testing.assert_array_equal(j, [0, 1])


def test_nees_hand_values():
    assert M.nees([1.0, 2.0], np.diag([1.0, 4.0])) == pytest.approx(2.0)
    assert M.nees([1.0, 0.0], [[2.0, 1.0], [1.0, 2.0]]) == pytest.approx(2 / 3)
    out = M.nees([[1.0, 0.0], [1.0, 0.0]], [np.eye(2), np.zeros((2, 2))])
    assert out[0] == 1.0 and np.isnan(out[1])  # singular covariance -> NaN, not a crash


def test_nees_bounds_closed_form():
    # chi-square with 2 dof: ppf(p) = -2 ln(1 - p)
    lo, hi = M.nees_bounds(2, 1, 0.05)
    assert lo == pytest.approx(-2 * np.log(0.975))
    assert hi == pytest.approx(-2 * np.log(0.025))
    # 2 runs x 1 dof == 2 dof chi-square, averaged over 2 runs
    lo2, hi2 = M.nees_bounds(1, 2, 0.05)
    assert lo2 == pytest.approx(-np.log(0.975)) and hi2 == pytest.approx(-np.log(0.025))
    with pytest.raises(ValueError, match="dof"):
        M.nees_bounds(0, 3)
    from scipy.stats import chi2

    for dof, runs in ((3, 1), (2, 50), (3, 20)):
        np.testing.assert_allclose(M.nees_bounds(dof, runs, 0.01),
                                   chi2.ppf([0.005, 0.995], dof * runs) / runs, rtol=1e-12)


def test_anees_detects_consistent_and_overconfident():
    """Exact Gaussian errors (R = 50 runs x S = 40 steps, seed 0) with their true covariance
    and with it understated 4 times. Bounds from the exact distributions, so that any draw
    fails with probability below 1e-4: the ANEES is chi-square(3 R S) / (R S) = 3 +/- 0.055,
    abs 0.25 is 4.6 sd (the former 0.15: 2.7 sd, P = 0.006); the number of the 40 steps
    inside the 95% band is binomial(40, 0.95), P(fewer than 31) = 2e-5 (the former 34:
    P = 3.4e-3); understated 4 times the ANEES is 12 +/- 0.22, rel 0.1 is 5.5 sd (the former
    0.06: 3.3 sd), and a step's average is inside the band with probability 1e-17."""
    rng = np.random.default_rng(0)
    R, S, d = 50, 40, 3
    C = np.array([[2.0, 0.5, 0.1], [0.5, 1.0, 0.2], [0.1, 0.2, 0.5]])
    e = rng.multivariate_normal(np.zeros(d), C, size=(R, S))
    good = M.anees_test(M.nees(e, np.broadcast_to(C, (R, S, d, d))), d)
    assert good["anees"] == pytest.approx(3.0, abs=0.25)
    assert good["frac_inside"] >= 31 / 40
    assert good["lo"] < 3.0 < good["hi"] and good["n_runs"] == R
    bad = M.anees_test(M.nees(e, np.broadcast_to(C / 4, (R, S, d, d))), d)
    assert bad["anees"] == pytest.approx(12.0, rel=0.1) and bad["frac_inside"] == 0.0


def test_convergence_step_hand_cases():
    steps = np.array([10, 20, 30, 40, 50])
    v = np.array([[5, 1, 1, 1, np.nan],
                  [1, 5, 1, 1, 1],
                  [1, 1, 1, 1, 1],
                  [1, 1, 1, 1, 1],
                  [1, 1, 1, 5, 1]], dtype=float)
    # columns are landmarks: drop at 20; spike at 20; always fine; fails at the end; NaN first
    np.testing.assert_array_equal(M.convergence_step(steps, v, 2.0), [20, 30, 10, -1, 20])
    p = np.array([[0.2], [0.6], [0.4], [0.7], [0.9]])
    np.testing.assert_array_equal(M.convergence_step(steps, p, 0.5, mode="above"), [40])
    np.testing.assert_array_equal(M.convergence_step(steps[:0], np.zeros((0, 2)), 1.0), [-1, -1])
    with pytest.raises(ValueError, match="mode"):
        M.convergence_step(steps, p, 0.5, mode="sideways")


def test_time_summary_hand_values():
    t = M.time_summary([1000, 2000, 3000, 4000])
    assert t["step_median_us"] == 2.5
    assert t["step_p95_us"] == pytest.approx(3.85)  # linear interpolation at rank 2.85
    assert t["step_total_s"] == pytest.approx(1e-5) and t["n_steps"] == 4
    assert t["step_max_us"] == 4.0


def test_fit_loglog_recovers_power_law():
    x = np.array([10, 100, 1000, 10000.0])
    slope, b, r2 = M.fit_loglog(x, 3 * x ** 2)
    assert slope == pytest.approx(2.0) and b == pytest.approx(np.log(3)) and r2 == pytest.approx(1)
    assert np.isnan(M.fit_loglog([5, 5], [1, 2])[0])
    assert M.fit_loglog([1, 2, 4, -1], [1, 2, 4, 7])[0] == pytest.approx(1.0)


def test_pose_errors_wrap_heading():
    pe, he = M.pose_errors([[0, 0, np.pi - 0.1]], [[3, 4, -np.pi + 0.1]])
    assert pe[0] == pytest.approx(5.0) and he[0] == pytest.approx(0.2)


@settings(max_examples=examples(40), deadline=None)
@given(theta=st.floats(-3.1, 3.1), tx=st.floats(-50, 50), ty=st.floats(-50, 50),
       seed=st.integers(0, 2 ** 31))
def test_align_se2_recovers_rigid_motion(theta, tx, ty, seed):
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(-20, 20, (12, 2)), rng.uniform(-3, 3, 12)])
    moved = M.apply_se2(theta, np.array([tx, ty]), poses)
    th, t = M.align_se2(poses[:, :2], moved[:, :2])
    assert abs(np.angle(np.exp(1j * (th - theta)))) < 1e-9
    np.testing.assert_allclose(t, [tx, ty], atol=1e-8)
    err = M.trajectory_error(poses, moved, align="se2")
    assert err["ate_rmse"] < 1e-8 and err["heading_rmse"] < 1e-9


def test_align_se2_least_squares_optimality():
    """With noise, the closed form beats nearby rotations and translations."""
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 2)) * 5
    dst = M.apply_se2(0.7, np.array([1.0, -2.0]), src) + rng.normal(size=(30, 2)) * 0.3
    th, t = M.align_se2(src, dst)

    def cost(a, b):
        return np.sum((M.apply_se2(a, b, src) - dst) ** 2)

    c0 = cost(th, t)
    for da in (-1e-3, 1e-3):
        assert cost(th + da, t) > c0
    for db in np.eye(2) * 1e-3:
        assert cost(th, t + db) > c0 and cost(th, t - db) > c0
    no = M.trajectory_error(np.column_stack([src, np.zeros(30)]),
                            np.column_stack([dst, np.zeros(30)]), align="none")
    assert no["ate_rmse"] > 1.0 and no["align"] == "none"
    with pytest.raises(ValueError, match="align"):
        M.trajectory_error(np.zeros((2, 3)), np.zeros((2, 3)), align="sim3")


def _cells() -> CellDistribution:
    g = Grid(0.0, 0.0, 2.0, 2.0, 2, 2)  # centres (0.5,0.5) (1.5,0.5) (0.5,1.5) (1.5,1.5)
    return CellDistribution(g, offsets=np.array([0, 2, 3, 3]), cells=np.array([0, 3, 1]),
                            probs=np.array([0.25, 0.75, 1.0]))


def test_prob_true_cell_and_cell_summaries():
    cd = _cells()
    p = M.prob_true_cell(cd, [[1.9, 1.9], [0.1, 0.1], [np.nan, np.nan]])
    np.testing.assert_allclose(p, [0.75, 0.0, 0.0])
    np.testing.assert_allclose(M.cell_centre_mean(cd)[:2],
                               [[0.25 * 0.5 + 0.75 * 1.5] * 2, [1.5, 0.5]])
    assert np.isnan(M.cell_centre_mean(cd)[2]).all()
    np.testing.assert_allclose(M.cell_argmax_centre(cd)[:2], [[1.5, 1.5], [1.5, 0.5]])


def test_landmark_accuracy_discrete_and_gaussian():
    cd = _cells()
    est = LandmarkEstimates(ids=np.array([1, 2, 7]), mean=M.cell_centre_mean(cd)[[0, 1, 1]],
                            cov=np.broadcast_to(np.eye(2) * 0.25, (3, 2, 2)).copy(),
                            argmax=M.cell_argmax_centre(cd)[[0, 1, 1]],
                            cells=CellDistribution(cd.grid, np.array([0, 2, 3, 4]),
                                                   np.array([0, 3, 1, 1]),
                                                   np.array([0.25, 0.75, 1.0, 1.0])))
    ref_ids = np.array([1, 2, 3])
    ref_xy = np.array([[1.5, 1.5], [1.5, 0.5], [0.2, 0.2]])
    out = M.landmark_accuracy(est, ref_ids, ref_xy)
    # landmark 1: mean (1.25, 1.25) -> error sqrt(2)/4, argmax exact; landmark 2 exact
    assert out["lm_n"] == 2 and out["lm_coverage"] == pytest.approx(2 / 3)
    assert out["lm_rmse"] == pytest.approx(np.sqrt((2 / 16) / 2))
    assert out["lm_max"] == pytest.approx(np.sqrt(2) / 4)
    assert out["lm_argmax_rmse"] == 0.0
    assert out["p_true_cell_mean"] == pytest.approx((0.75 + 1.0) / 2)
    assert out["p_true_cell_min"] == pytest.approx(0.75)
    assert out["lm_nees_mean"] == pytest.approx((2 / 16 / 0.25) / 2)
    np.testing.assert_array_equal(out["per_landmark"]["ids"], [1, 2])
