"""Dead reckoning: exact values, the exact linearised covariances, Monte Carlo consistency."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import stats
from scipy.linalg import block_diag

from baselines.dead_reckoning import DeadReckoning, DeadReckoningConfig
from hybrid.data import Dataset, DatasetInfo, Grid, SensorKind, Step
from hybrid.errors import DataError
from tests.harness_fixtures import tiny_dataset


def _run(ds: Dataset, config=None) -> DeadReckoning:
    m = DeadReckoning(ds.info, config)
    for s in ds.steps():
        m.step(s)
    return m


def _info(sensor=SensorKind.RANGE_BEARING, P0=None, ids=(1,)) -> DatasetInfo:
    return DatasetInfo(sensor=sensor, initial_pose=np.zeros(3),
                       initial_cov=np.diag([0.01, 0.02, 0.03]) if P0 is None else P0,
                       landmark_ids=np.asarray(ids, dtype=np.int64),
                       anchor_ids=np.zeros(0, np.int64), anchor_positions=None,
                       domain=Grid(-10, -10, 10, 10, 4, 4))


def test_one_step_hand_computed():
    """P1 = Jx P0 Jx^T + Q and the landmark covariance Gx P1 Gx^T + Gz R Gz^T, by hand."""
    m = DeadReckoning(_info())
    m.step(Step(0, np.array([1.0, 0, 0]), np.diag([0.1, 0.2, 0.3]), np.array([1]),
                np.array([[2.0, 0.0]]), np.diag([0.04, 0.01])[None]))
    mean, cov = m.pose()
    np.testing.assert_allclose(mean, [1, 0, 0])
    np.testing.assert_allclose(cov, [[0.11, 0, 0], [0, 0.25, 0.03], [0, 0.03, 0.33]], atol=1e-15)
    est = m.landmarks()
    np.testing.assert_array_equal(est.ids, [1])
    np.testing.assert_allclose(est.mean, [[3.0, 0.0]], atol=1e-15)
    np.testing.assert_allclose(est.cov[0], [[0.15, 0], [0, 1.73]], atol=1e-14)


@pytest.mark.parametrize("sensor", ["range_bearing", "range_only"])
def test_noise_free_data_recovers_truth(sensor):
    ds = tiny_dataset(np.random.default_rng(3), sensor=sensor, n_steps=40, noise_free=True)
    m = _run(ds)
    np.testing.assert_allclose(m.pose().mean, ds.true_poses[-1], atol=1e-12)
    assert not np.isin(m.landmarks().ids, ds.anchor_ids).any()
    est = m.landmarks().merged(m.anchors())
    assert len(est) == len(ds.landmark_ids)  # anchors have no a priori position here
    np.testing.assert_allclose(est.mean, ds.true_landmark(est.ids), atol=1e-8)
    assert est.cov.shape == (len(est), 2, 2)
    np.testing.assert_allclose(est.cov, np.swapaxes(est.cov, 1, 2))
    assert np.all(np.linalg.eigvalsh(est.cov) > 0)


def _perturbed_landmarks(ds: Dataset, theta: np.ndarray, config=None) -> np.ndarray:
    """DR landmark means when (x0, odometry, z) are replaced by ``theta`` (flattened)."""
    T, N, d = ds.n_steps, ds.n_measurements, ds.sensor.dim
    x0, u, z = theta[:3], theta[3:3 + 3 * T].reshape(T, 3), theta[3 + 3 * T:].reshape(N, d)
    m = DeadReckoning(dataclasses.replace(ds.info, initial_pose=x0), config)
    for t in range(T):
        a, b = ds.meas_offsets[t], ds.meas_offsets[t + 1]
        m.step(Step(t, u[t], ds.odometry_cov[t], ds.meas_ids[a:b], z[a:b], ds.meas_cov[a:b]))
    return m.landmarks().mean.ravel()


@pytest.mark.parametrize("sensor,dup", [("range_bearing", False), ("range_bearing", True),
                                        ("range_only", False)])
def test_covariance_is_exact_linearisation(sensor, dup):
    """Reported landmark covariance == J Sigma J^T with J the numerical Jacobian of the
    whole dead-reckoning pipeline w.r.t. initial pose, every odometry and every
    measurement: an independent check of the correlated-drift bookkeeping."""
    ds = tiny_dataset(np.random.default_rng(5), sensor=sensor, n_steps=14, n_landmarks=3,
                      noise_free=sensor == "range_only", duplicate_first=dup,
                      odo_sigma=(0.05, 0.02, 0.03), init_sigma=(0.1, 0.05, 0.04))
    est = _run(ds).landmarks()
    theta = np.concatenate([ds.initial_pose, ds.odometry.ravel(), ds.meas_z.ravel()])
    h = 1e-6
    J = np.empty((est.mean.size, theta.size))
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = h
        J[:, i] = (_perturbed_landmarks(ds, theta + e)
                   - _perturbed_landmarks(ds, theta - e)) / (2 * h)
    blocks = [ds.initial_cov, *ds.odometry_cov, *ds.meas_cov]
    full = J @ block_diag(*blocks) @ J.T
    for k in range(len(est)):
        ref = full[2 * k:2 * k + 2, 2 * k:2 * k + 2]
        np.testing.assert_allclose(est.cov[k], ref, rtol=2e-5, atol=1e-9)
    # (checked by mutation: dropping the cross-sighting terms fails this test and the
    # Monte Carlo test below)


def test_monte_carlo_nees_within_chi2_bounds():
    """Over the 200 simulated runs 1000-1199 of the generative model: the average NEES of
    the final pose (3 dof) inside the two-sided 1e-4 chi-square(3 R) / R band [2.37, 3.72];
    the average NEES of the landmarks (2 dof, 3 per run) within 2 +/- 0.55.

    Measured over runs 0-1999, bootstrap over 200-run sets: pose 2.93 +/- 0.17, P(outside)
    1.8e-4 (the former 99% band [2.57, 3.47]: 1.5%; e.g. runs 400-599 give 3.38). The
    landmark NEES of one run share its pose drift, so their average is wider than the
    chi-square(2 n) band (1.98 +/- 0.124 against +/- 0.082; the former 99% band failed for
    10% of the sets): 0.55 is 4.4 sd, bootstrap P(outside) 2.5e-5.
    """
    runs = 200
    pose_nees, lm_nees = [], []
    for r in range(runs):
        ds = tiny_dataset(np.random.default_rng(1000 + r), n_steps=20, n_landmarks=4,
                          odo_sigma=(0.02, 0.01, 0.01), z_sigma=(0.03, 0.01))
        m = _run(ds)
        mean, cov = m.pose()
        e = mean - ds.true_poses[-1]
        e[2] = (e[2] + np.pi) % (2 * np.pi) - np.pi
        pose_nees.append(e @ np.linalg.solve(cov, e))
        est = m.landmarks()
        el = est.mean - ds.true_landmark(est.ids)
        lm_nees.extend(np.einsum("ni,ni->n", el, np.linalg.solve(est.cov, el[..., None])[..., 0]))
    lo, hi = stats.chi2.ppf([5e-5, 1 - 5e-5], 3 * runs) / runs
    assert lo <= np.mean(pose_nees) <= hi, (np.mean(pose_nees), lo, hi)
    assert abs(np.mean(lm_nees) - 2.0) <= 0.55, np.mean(lm_nees)


def test_range_only_needs_three_spread_sightings():
    info = _info(SensorKind.RANGE_ONLY, ids=(1, 2))
    m = DeadReckoning(info)
    R = np.full((1, 1, 1), 0.01)
    lm = np.array([3.0, 4.0])
    pos = np.zeros(2)
    # drive straight along x: sightings are collinear -> never placed (mirror ambiguity)
    for t in range(5):
        m.step(Step(t, np.array([1.0, 0, 0]), np.eye(3) * 1e-4, np.array([1]),
                    np.array([[np.hypot(*(lm - pos - [1.0, 0]))]]), R))
        pos = pos + [1.0, 0]
    assert len(m.landmarks()) == 0
    # turn left and move: the positions now span an area -> placed at the truth
    m.step(Step(5, np.array([0.0, 0, np.pi / 2]), np.eye(3) * 1e-4, np.zeros(0, np.int64),
                np.zeros((0, 1)), np.zeros((0, 1, 1))))
    m.step(Step(6, np.array([2.0, 0, 0]), np.eye(3) * 1e-4, np.array([1]),
                np.array([[np.hypot(*(lm - pos - [0, 2.0]))]]), R))
    est = m.landmarks()
    np.testing.assert_array_equal(est.ids, [1])
    np.testing.assert_allclose(est.mean, [lm], atol=1e-9)
    off = DeadReckoning(info, DeadReckoningConfig(range_only_init="none"))
    assert len(off.landmarks()) == 0


def test_known_anchors_not_reported():
    ds = tiny_dataset(np.random.default_rng(2), n_anchors=2)
    ds = dataclasses.replace(ds, anchor_positions=ds.true_landmark(ds.anchor_ids))
    m = _run(ds)
    est = m.landmarks()
    assert not np.isin(ds.anchor_ids, est.ids).any()
    assert len(est) == len(ds.landmark_ids) - 2
    anc = m.anchors()  # the measured anchors, at their a-priori positions
    measured = np.intersect1d(ds.anchor_ids, ds.meas_ids)
    np.testing.assert_array_equal(anc.ids, measured)
    np.testing.assert_array_equal(anc.mean, ds.true_landmark(measured))
    np.testing.assert_array_equal(anc.cov, np.zeros((len(measured), 2, 2)))


def test_bad_input_leaves_state_unchanged():
    ds = tiny_dataset(np.random.default_rng(4), n_steps=6)
    m = _run(ds.truncated(5))
    before_pose, before_lm = m.pose(), m.landmarks()
    s = ds.step(5)
    z = s.z.copy()
    z[0, 1] = np.nan
    bad = dataclasses.replace(s, z=z)
    with pytest.raises(DataError, match=f"step 5, landmark {int(s.landmark_ids[0])}"):
        m.step(bad)
    np.testing.assert_array_equal(m.pose().mean, before_pose.mean)
    np.testing.assert_array_equal(m.pose().cov, before_pose.cov)
    np.testing.assert_array_equal(m.landmarks().mean, before_lm.mean)
    np.testing.assert_array_equal(m.landmarks().cov, before_lm.cov)
    with pytest.raises(ValueError, match="range_only"):
        DeadReckoningConfig(range_only_init="guess")
    with pytest.raises(ValueError, match="range_only must be a RangingConfig"):
        DeadReckoningConfig(range_only=3)


def test_deterministic_and_only_seen_landmarks():
    ds = tiny_dataset(np.random.default_rng(8), max_range=2.5, n_steps=5)
    a, b = _run(ds).landmarks(), _run(ds).landmarks()
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)
    np.testing.assert_array_equal(a.ids, np.unique(ds.meas_ids))
