"""The anchor EKF (eq. 3): consistency against its generative model, joint anchors, range-only."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy import stats

from hybrid import models
from hybrid.data import DatasetInfo, Grid, SensorKind
from hybrid.errors import EstimationError
from hybrid.localization import AnchorEKF, LocalizationConfig, ObservabilityWarning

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
    runs = 30
    nees = np.array([_run(s)[0] for s in range(runs)])
    avg = nees[:, -1].mean()
    lo, hi = stats.chi2.ppf([0.025, 0.975], 3 * runs) / runs
    assert lo < avg < hi, (avg, lo, hi)
    # time-averaged too (a looser check over the whole run)
    assert 2.0 < nees.mean() < 4.2


def test_joint_anchor_estimation_converges():
    nees, ekf, _ = _run(3, n_steps=300, known=False)
    ids, pos, cov = ekf.anchor_estimates()
    assert ids.tolist() == [0, 1, 2]
    err = np.linalg.norm(pos - ANCHORS, axis=1)
    # the map frame is anchored only by the initial pose prior: errors stay small
    assert np.all(err < 0.1), err
    assert np.all(np.linalg.eigvalsh(ekf.P) > -1e-12)
    np.testing.assert_array_equal(ekf.P, ekf.P.T)


def test_range_only_known_anchors_consistent():
    runs = 20
    nees = np.array([_run(s, sensor=SensorKind.RANGE_ONLY)[0][-1] for s in range(runs)])
    lo, hi = stats.chi2.ppf([0.005, 0.995], 3 * runs) / runs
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
    with pytest.raises(ValueError):
        LocalizationConfig(range_only_min_sightings=2)
    with pytest.raises(ValueError, match="a priori"):
        AnchorEKF(_info(known=False), LocalizationConfig(joint_anchors=False))
