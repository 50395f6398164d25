"""The anchor EKF (eq. 3): consistency against its generative model, joint anchors, range-only."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from hybrid import models
from hybrid.data import DatasetInfo, Grid, SensorKind
from hybrid.errors import EstimationError
from hybrid.localization import AnchorEKF, LocalizationConfig, ObservabilityWarning
from tests._hyp import examples

ANCHORS = np.array([[2.0, 2.0], [8.0, 3.0], [5.0, 8.5]])
Q = np.diag([0.02, 0.01, 0.005]) ** 2
R_RB = np.diag([0.05, 0.01]) ** 2
R_RO = np.array([[0.05 ** 2]])


def _info(sensor=SensorKind.RANGE_BEARING, known=True, anchors=ANCHORS):
    return DatasetInfo(sensor=sensor, initial_pose=np.array([5.0, 1.0, 0.0]),
                       initial_cov=np.diag([1e-4, 1e-4, 1e-5]),
                       landmark_ids=np.arange(len(anchors), dtype=np.int64),
                       anchor_ids=np.arange(len(anchors), dtype=np.int64),
                       anchor_positions=anchors.copy() if known else None,
                       domain=Grid(0, 0, 10, 10, 20, 20))


def _run(seed, n_steps=150, sensor=SensorKind.RANGE_BEARING, known=True, anchors=ANCHORS):
    """Simulate the filter's own generative model; return per-step NEES and the filter."""
    rng = np.random.default_rng(seed)
    info = _info(sensor, known, anchors)
    ekf = AnchorEKF(info)
    truth = info.initial_pose + rng.multivariate_normal(np.zeros(3), info.initial_cov)
    u = np.array([0.1, 0.0, 0.04])
    R = R_RB if sensor is SensorKind.RANGE_BEARING else R_RO
    nees = []
    for t in range(n_steps):
        truth = models.compose(truth, u + rng.multivariate_normal(np.zeros(3), Q))
        ekf.predict(u, Q)
        if sensor is SensorKind.RANGE_BEARING:
            z = models.range_bearing(truth, anchors)
        else:
            z = models.range_only(truth, anchors)
        z = z + rng.multivariate_normal(np.zeros(R.shape[0]), R, size=len(anchors))
        ekf.update(t, np.arange(len(anchors)), z, np.tile(R, (len(anchors), 1, 1)))
        e = ekf.pose_mean - truth
        e[2] = models.wrap_angle(e[2])
        nees.append(e @ np.linalg.solve(ekf.pose_cov, e))
    return np.array(nees), ekf, truth


def test_pose_nees_consistent_known_anchors():
    """Seeds 0-29: the final pose NEES averaged over the runs inside the two-sided 1e-4
    chi-square(3 R) / R band [1.56, 5.06], and the NEES over runs and steps in (2.0, 4.2).

    Measured over seeds 0-199, bootstrap over 30-run sets: final ANEES 2.77 +/- 0.39,
    P(outside the band) 1.4e-4 (the former 95% band [2.19, 3.94]: 6%); over runs and steps
    2.97 +/- 0.05, P(outside) < 5e-6.
    """
    runs = 30
    nees = np.array([_run(s)[0] for s in range(runs)])
    avg = nees[:, -1].mean()
    lo, hi = stats.chi2.ppf([5e-5, 1 - 5e-5], 3 * runs) / runs
    assert lo < avg < hi, (avg, lo, hi)
    # time-averaged too (a looser check over the whole run)
    assert 2.0 < nees.mean() < 4.2


def test_joint_anchor_estimation_converges():
    """Seed 3, 300 steps, anchors estimated jointly: every anchor within 0.2 m.

    Measured over seeds 0-59: largest anchor error 0.053 +/- 0.028 m (max 0.117; the former
    bound 0.1 m failed for 7 of the 60 seeds); 0.2 m is 5.3 sd away.
    """
    nees, ekf, _ = _run(3, n_steps=300, known=False)
    ids, pos, cov = ekf.anchor_estimates()
    assert ids.tolist() == [0, 1, 2]
    err = np.linalg.norm(pos - ANCHORS, axis=1)
    # the map frame is anchored only by the initial pose prior: errors stay small
    assert np.all(err < 0.2), err
    assert np.all(np.linalg.eigvalsh(ekf.P) > -1e-12)
    np.testing.assert_array_equal(ekf.P, ekf.P.T)


def test_range_only_known_anchors_consistent():
    """Seeds 0-19, range-only: the final pose NEES averaged over the runs inside the
    two-sided 1e-4 chi-square(3 R) / R band [1.32, 5.62].

    Measured over seeds 0-199, bootstrap over 20-run sets: 2.97 +/- 0.54, P(outside)
    1.4e-4 (the former 99% band [1.78, 4.60]: 1%).
    """
    runs = 20
    nees = np.array([_run(s, sensor=SensorKind.RANGE_ONLY)[0][-1] for s in range(runs)])
    lo, hi = stats.chi2.ppf([5e-5, 1 - 5e-5], 3 * runs) / runs
    assert lo < nees.mean() < hi


def test_range_only_delayed_initialisation():
    nees, ekf, _ = _run(5, n_steps=200, sensor=SensorKind.RANGE_ONLY, known=False)
    ids, pos, cov = ekf.anchor_estimates()
    assert ids.tolist() == [0, 1, 2]
    err = pos - ANCHORS
    assert np.all(np.linalg.norm(err, axis=1) < 0.5)
    # the errors are explained by the reported covariances (99.9% chi-square(2) bound)
    m2 = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)
    assert np.all(m2 < stats.chi2.ppf(0.999, 2)), m2


def test_one_anchor_warns_about_observability():
    with pytest.warns(ObservabilityWarning, match="unobservable"):
        AnchorEKF(_info(anchors=ANCHORS[:1]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", ObservabilityWarning)
        AnchorEKF(_info())  # three anchors: silent


def test_one_anchor_covariance_grows():
    with pytest.warns(ObservabilityWarning):
        _, ekf, _ = _run(1, n_steps=400, anchors=ANCHORS[:1])
    d = ekf.diagnostics(400)
    assert d["anchors_recent"] == 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ObservabilityWarning)
        _, ekf3, _ = _run(1, n_steps=400)
    # one anchor leaves a direction unconstrained: far larger position uncertainty than three
    assert d["pose_cov_trace"] > 5 * ekf3.diagnostics(400)["pose_cov_trace"]


def test_failed_update_leaves_state_unchanged():
    ekf = AnchorEKF(_info())
    ekf.P[:] = 0.0  # a degenerate filter: S = H P H^T + R is singular when R = 0
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    z = models.range_bearing(ekf.x, ANCHORS)
    with pytest.raises(EstimationError, match="step 7"):
        ekf.update(7, np.arange(3), z, np.zeros((3, 2, 2)))
    np.testing.assert_array_equal(ekf.x, x0)
    np.testing.assert_array_equal(ekf.P, P0)


def test_config_validation():
    with pytest.raises(ValueError, match="range_only"):
        LocalizationConfig(range_only=3)
    with pytest.raises(ValueError, match="a priori"):
        AnchorEKF(_info(known=False), LocalizationConfig(joint_anchors=False))


@pytest.fixture(scope="module")
def sparse_anchor_run():
    """A constant-density lawnmower run with 9 lattice anchors: long stretches without any.

    1,000 landmarks in 100 m x 100 m (0.1 per m^2), one lawnmower pass (1,588 steps);
    anchors are in view at ~3% of the steps, so the position sd reaches ~10 m (well
    beyond the 6 m range) before an anchor is re-sighted.
    """
    from compare.data.simulate import ScalingConfig, scaling_scenario
    return scaling_scenario(ScalingConfig(n_landmarks=1000, side=100.0, n_anchors=9),
                            rng=np.random.default_rng(2))


def _anchor_only_nees(ds, config):
    ekf = AnchorEKF(ds.info, config)
    anchors = ds.anchor_ids
    nees = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for s in ds.steps():
            ekf.predict(s.odometry, s.odometry_cov)
            a = np.isin(s.landmark_ids, anchors)
            if a.any():
                ekf.update(s.index, s.landmark_ids[a], s.z[a], s.z_cov[a])
            truth = ds.true_poses[s.index + 1]
            e = ekf.pose_mean - truth
            e[2] = models.wrap_angle(e[2])
            nees.append(e @ np.linalg.solve(ekf.pose_cov, e))
    return np.array(nees), ekf


def test_iterated_update_stays_consistent_after_long_gaps(sparse_anchor_run):
    """The cause of the pose leaving the domain (issue 6/9, section 3) and its fix.

    The plain EKF update (``max_iterations=1``), linearised at a prior whose position sd
    exceeds the range to the anchor, is grossly overconfident after the first
    re-sighting (measured: median NEES 600, 64% of the steps above the 99.9%
    chi-square(3) quantile, 95 of 177 anchor updates failing the posterior test); the
    iterated update stays consistent (measured: mean NEES 3.6, no step above the
    quantile, no failed update). Per-step NEES are correlated, so the bounds are on
    fractions with a wide margin rather than on a chi-square of the average.
    """
    q = stats.chi2.ppf(0.999, 3)
    nees_plain, ekf_plain = _anchor_only_nees(sparse_anchor_run,
                                              LocalizationConfig(max_iterations=1))
    nees, ekf = _anchor_only_nees(sparse_anchor_run, LocalizationConfig())
    assert np.mean(nees_plain > q) > 0.3
    assert ekf_plain.n_inconsistent > 0.2 * ekf_plain.n_checked
    assert np.mean(nees > q) < 0.01
    assert 1.5 < nees.mean() < 6.0
    assert ekf.n_inconsistent <= 0.02 * ekf.n_checked
    d = ekf.diagnostics(sparse_anchor_run.n_steps - 1)
    assert d["anchor_updates"] == ekf.n_checked and d["inconsistent_updates"] == ekf.n_inconsistent


def _map_cost(ekf_prior_x, ekf_prior_P, x, z, R, lm):
    e = x - ekf_prior_x
    e[2] = models.wrap_angle(e[2])
    r = z - models.range_bearing(x, lm)
    r[..., 1] = models.wrap_angle(r[..., 1])
    r = r.reshape(-1)
    Rb = np.kron(np.eye(len(lm)), R)
    return float(e @ np.linalg.solve(ekf_prior_P, e) + r @ np.linalg.solve(Rb, r))


@settings(max_examples=examples(40), deadline=None)
@given(sx=st.floats(0.01, 8.0), sphi=st.floats(0.001, 0.3), seed=st.integers(0, 2**31 - 1),
       n_anchor=st.integers(1, 3))
def test_property_iterated_update_is_the_map_optimum(sx, sphi, seed, n_anchor):
    """The iterated update minimises the MAP cost of its docstring (zero gradient) and is
    never worse than the plain EKF update, for priors from tiny to far larger than the range."""
    rng = np.random.default_rng(seed)
    info = _info()
    P0 = np.diag([sx ** 2, sx ** 2, sphi ** 2])
    x0 = np.array([5.0, 4.0, 0.3])
    truth = x0 + rng.multivariate_normal(np.zeros(3), P0)
    lm = ANCHORS[:n_anchor]
    if np.min(np.linalg.norm(lm - truth[:2], axis=1)) < 0.3:
        return
    z = models.range_bearing(truth, lm) + rng.multivariate_normal(np.zeros(2), R_RB, n_anchor)
    out = {}
    for it in (1, 50):
        ekf = AnchorEKF(info, LocalizationConfig(max_iterations=it))
        ekf.x[:], ekf.P[:] = x0, P0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ekf.update(0, np.arange(n_anchor), z, np.tile(R_RB, (n_anchor, 1, 1)))
        out[it] = ekf.pose_mean
        assert np.all(np.linalg.eigvalsh(ekf.pose_cov) > 0)
    J = {k: _map_cost(x0, P0, v, z, R_RB, lm) for k, v in out.items()}
    assert J[50] <= J[1] * (1 + 1e-9) + 1e-9
    # zero gradient at the optimum (central differences, relative to the cost's scale)
    x = out[50]
    h = 1e-6 * np.array([max(sx, 1e-3), max(sx, 1e-3), max(sphi, 1e-4)])
    grad = np.array([(_map_cost(x0, P0, x + h[i] * np.eye(3)[i], z, R_RB, lm)
                      - _map_cost(x0, P0, x - h[i] * np.eye(3)[i], z, R_RB, lm)) / (2 * h[i])
                     for i in range(3)])
    assert np.all(np.abs(grad * np.sqrt(np.diag(P0))) < 1e-3 * (1 + J[50])), grad


def test_odometry_cov_scale_equals_scaled_data():
    info = _info()
    a = AnchorEKF(info, LocalizationConfig(odometry_cov_scale=4.0))
    b = AnchorEKF(info)
    u = np.array([0.1, 0.0, 0.04])
    a.predict(u, Q)
    b.predict(u, 4.0 * Q)
    np.testing.assert_array_equal(a.P, b.P)
    with pytest.raises(ValueError, match="odometry_cov_scale"):
        LocalizationConfig(odometry_cov_scale=0.0)
    with pytest.raises(ValueError, match="max_iterations"):
        LocalizationConfig(max_iterations=0)


@settings(max_examples=examples(300), deadline=None)
@given(st.one_of(st.floats(-1e6, 1e6, allow_nan=False),
                 st.integers(-200, 200).map(lambda k: k * np.pi),
                 st.integers(-200, 200).map(lambda k: np.nextafter(k * np.pi, 0.0))))
def test_scalar_wrap_is_wrap_angle_bit_for_bit(a):
    # the Gauss-Newton loop wraps headings with the float helper; it must give the same
    # bits (sign of zero included) as the array function it replaces
    from hybrid.localization import _wrap_scalar

    ref = models.wrap_angle(np.array([a]))[0]
    got = _wrap_scalar(float(a))
    assert np.array_equal(np.array([got]), np.array([ref]))
    assert np.signbit(got) == np.signbit(ref)


def test_snapshot_restore_undoes_last_seen_and_refuses_a_stale_snapshot():
    # the undo log restores exactly what was written since the live snapshot
    info = _info(anchors=np.vstack([ANCHORS, [[9.0, 9.0], [1.0, 9.0]]]))
    ekf = AnchorEKF(info)
    R = np.tile(R_RB, (5, 1, 1))
    for t, ids in enumerate([[0, 1], [2], [3, 4], [1]]):
        ids = np.array(ids)
        ekf.update(t, ids, models.range_bearing(ekf.x, info.anchor_positions[ids]), R[:len(ids)])
    seen, recent, diag = dict(ekf._seen_at), dict(ekf._recent), ekf.diagnostics(3)
    assert list(recent) == [3, 4, 1] and recent[1] == 3  # newest last, at most three
    old = ekf.snapshot()
    snap = ekf.snapshot()
    ekf.predict(np.array([0.1, 0.0, 0.0]), Q)
    ekf.update(4, np.array([0, 2]), models.range_bearing(ekf.x, ANCHORS[[0, 2]]), R[:2])
    assert ekf._seen_at[0] == 4 and list(ekf._recent) == [4, 1, 0, 2][-3:]
    with pytest.raises(ValueError, match="most recent"):
        ekf.restore(old)
    ekf.restore(snap)
    assert ekf._seen_at == seen and ekf._recent == recent
    assert ekf.diagnostics(3) == diag
