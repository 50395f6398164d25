"""The iSAM2 core of the hybrid's Bayesian part (:mod:`hybrid.isam_core`) against the EKF.

Why the EKF and the smoother agree only to first order: the filter linearises each
measurement once, at the filtered estimate of its time, while the smoother relinearises
every past pose and anchor at the smoothed estimate. Their covariances therefore differ by
O(sigma_pose / range) relative (the Jacobians' change over the difference of the two
linearisation points), which vanishes linearly with the noise: the tests check the
agreement at a small noise level and that the gap shrinks in proportion to the noise.
The smoother's own relinearisation threshold and the covariance floors are switched off
(set to 0 / tiny) so that nothing else separates the two.
"""

from __future__ import annotations

import dataclasses
import warnings

import gtsam
import numpy as np
import pytest

from hybrid.errors import EstimationError
from hybrid.isam_core import ISAM2Core, landmark_key, pose_key
from hybrid.localization import AnchorEKF, LocalizationConfig, ObservabilityWarning
from hybrid.models import inverse_range_bearing
from tests._simdata import circle_dataset

EXACT = {"relinearize_threshold": 0.0, "relinearize_skip": 1, "cov_floor_abs": 1e-30,
         "anchor_std": 1e-9}


def _small(noise: float, *, n_steps: int = 60, seed: int = 1, joint: bool = True,
           n_landmarks: int = 8, n_anchors: int = 8):
    ds = circle_dataset(rng=np.random.default_rng(seed), n_steps=n_steps,
                        n_landmarks=n_landmarks, n_anchors=n_anchors,
                        odo_sigma=(noise, noise, noise), sigma_r=noise, sigma_b=noise,
                        initial_sigma=3 * noise)
    info = dataclasses.replace(ds.info, anchor_positions=None) if joint else ds.info
    return ds, info


def _feed(filters, ds, stop=None):
    anchors = np.asarray(filters[0].anchor_ids)
    for s in ds.steps(0, stop):
        for f in filters:
            f.predict(np.asarray(s.odometry), np.asarray(s.odometry_cov))
            a = np.isin(s.landmark_ids, anchors)
            if a.any():
                f.update(s.index, s.landmark_ids[a], s.z[a], s.z_cov[a])


def _gap(noise: float, joint: bool) -> tuple[float, float, float]:
    ds, info = _small(noise, joint=joint)
    cfg = LocalizationConfig(joint_anchors=joint)
    ekf, core = AnchorEKF(info, cfg), ISAM2Core(info, cfg, **EXACT)
    _feed([ekf, core], ds)
    scale = np.abs(ekf.pose_cov).max()
    assert core.n_updates == ekf.n_updates
    de, dc = ekf.diagnostics(60), core.diagnostics(60)
    assert de.keys() == dc.keys()
    assert de["anchors_recent"] == dc["anchors_recent"]
    ie, pe, ce = ekf.anchor_estimates()
    ic, pc, cc = core.anchor_estimates()
    np.testing.assert_array_equal(ie, ic)
    lm_cov = np.abs(ce - cc).max() / max(np.abs(ce).max(), 1e-300)
    return (float(np.abs(ekf.pose_mean - core.pose_mean).max() / noise),
            float(np.abs(ekf.pose_cov - core.pose_cov).max() / scale), float(lm_cov))


@pytest.mark.parametrize("joint", [True, False], ids=["joint", "known"])
def test_agrees_with_the_ekf_to_first_order(joint):
    """Joint anchors (first sightings) and known anchors: mean within 1e-3 noise sd,
    covariance within 2e-5 relative at noise 1e-6, and the gap shrinks with the noise
    (measured: joint 6.8e-5 at 1e-5 and 6.8e-6 at 1e-6; known 7.9e-6 and 2.7e-6)."""
    m5, c5, l5 = _gap(1e-5, joint)
    m6, c6, l6 = _gap(1e-6, joint)
    assert m6 < 1e-3
    assert c6 < 2e-5
    if joint:
        assert l6 < 2e-5
        assert c6 < 0.2 * c5  # first order in the noise: the linearisation gap
    else:
        assert l5 == l6 == 0.0  # known anchors are reported exactly


def _exact_conditional(core: ISAM2Core, anchors: list[int], at_estimate: bool = False
                       ) -> np.ndarray:
    """Sigma_pp - Sigma_pa Sigma_aa^-1 Sigma_ap from a batch joint marginal on the full
    graph (``gtsam.Marginals``), at iSAM2's linearisation point (or at the estimate),
    rotated to world coordinates at the pose estimate's heading like the core's."""
    isam = core._isam
    lin = isam.calculateEstimate() if at_estimate else isam.getLinearizationPoint()
    keys = [pose_key(core._t)] + [landmark_key(a) for a in anchors]
    S = np.asarray(gtsam.Marginals(isam.getFactorsUnsafe(), lin)
                   .jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix())
    phi = core.pose_mean[2]
    G = np.eye(len(keys) * 2 + 1)
    G[:2, :2] = [[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]]
    S = G @ S @ G.T
    return S[:3, :3] - S[:3, 3:] @ np.linalg.solve(S[3:, 3:], S[3:, :3])


def test_relative_pose_cov_is_the_exact_conditional():
    ds, info = _small(0.02, n_steps=80, seed=3, n_landmarks=10, n_anchors=10)
    core = ISAM2Core(info, LocalizationConfig(joint_anchors=True))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ObservabilityWarning)
        _feed([core], ds)
    assert core._queue == []  # every step of this run commits: X(t) is in the graph
    ids, pos = core.anchor_positions()
    radius = 3.0
    d = np.hypot(*(pos - core.pose_mean[:2]).T)
    near = ids[np.argsort(d)][:3][np.sort(d)[:3] <= radius]
    assert len(near) >= 2
    got = core.relative_pose_cov(radius, max_anchors=3)
    want = _exact_conditional(core, [int(a) for a in near])
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9 * np.abs(want).max())
    # at the estimate instead of the linearisation point (relinearize_threshold 0.01)
    at_est = _exact_conditional(core, [int(a) for a in near], at_estimate=True)
    # measured 3.0e-2: iSAM2 linearises at points up to 0.01 from the estimate (pose sd 0.014)
    np.testing.assert_allclose(got, at_est, atol=0.05 * np.abs(at_est).max())
    assert np.trace(got[:2, :2]) < np.trace(core.pose_cov[:2, :2])
    # no anchor within the radius: the absolute marginal
    np.testing.assert_array_equal(core.relative_pose_cov(1e-9), core.pose_cov)


def test_relative_pose_cov_through_queued_odometry():
    """A prediction not yet committed: the cross-covariance goes through its Jacobian.

    The queue is composed at the estimate of X(c), the brute force linearises at iSAM2's
    linearisation point: relinearising everything and iterating to convergence first
    makes the two points the same."""
    ds, info = _small(0.02, n_steps=40, seed=3, n_landmarks=10, n_anchors=10)
    core = ISAM2Core(info, LocalizationConfig(joint_anchors=True), relinearize_threshold=0.0,
                     relinearize_skip=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ObservabilityWarning)
        _feed([core], ds)
    for _ in range(5):  # converge, then take the core's pose from iSAM2 again
        core._isam.update()
    est = core._isam.calculateEstimatePose2(pose_key(core._c))
    core.x = np.array([est.x(), est.y(), est.theta()])
    core.P = core._world_pose_cov(pose_key(core._c), est.theta())
    core._committed_phi = est.theta()
    u, Q = np.array([0.3, 0.05, 0.1]), np.diag([1e-3, 2e-3, 1e-3])
    before = core.relative_pose_cov(50.0, max_anchors=2)
    core.predict(u, Q)
    core.predict(u, Q)
    got = core.relative_pose_cov(50.0, max_anchors=2)
    # brute force: commit the same odometry into a scratch copy of the graph
    isam = core._isam
    g = gtsam.NonlinearFactorGraph(isam.getFactorsUnsafe())
    lin = gtsam.Values(isam.getLinearizationPoint())
    for j, o in enumerate(core._queue):
        g.add(gtsam.BetweenFactorPose2(pose_key(core._c + j), pose_key(core._c + j + 1),
                                       gtsam.Pose2(*o.u), o.noise))
        lin.insert(pose_key(core._c + j + 1), gtsam.Pose2(*o.pose))
    ids, pos = core.anchor_positions()
    near = ids[np.argsort(np.hypot(*(pos - core.pose_mean[:2]).T))][:2]
    keys = [pose_key(core._t)] + [landmark_key(int(a)) for a in near]
    S = np.asarray(gtsam.Marginals(g, lin).jointMarginalCovariance(gtsam.KeyVector(keys))
                   .fullMatrix())
    phi = lin.atPose2(keys[0]).theta()
    G = np.eye(7)
    G[:2, :2] = [[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]]
    S = G @ S @ G.T
    want = S[:3, :3] - S[:3, 3:] @ np.linalg.solve(S[3:, 3:], S[3:, :3])
    # first order: the EKF-style composition of the marginal against the smoother's
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9 * np.abs(want).max())
    assert np.trace(got) > np.trace(before)


def test_known_anchors_relative_is_absolute():
    ds, info = _small(0.01, n_steps=30, joint=False)
    core = ISAM2Core(info, LocalizationConfig(joint_anchors=False))
    _feed([core], ds)
    np.testing.assert_array_equal(core.relative_pose_cov(100.0), core.pose_cov)


@pytest.mark.parametrize("joint", [True, False], ids=["joint", "known"])
def test_online_anchor_is_initialised_and_improves(joint):
    ds, info = _small(0.01, n_steps=120, seed=2, joint=joint, n_landmarks=8, n_anchors=4)
    new_id = int(ds.landmark_ids[5])
    truth = ds.true_landmarks[5]
    cfg = LocalizationConfig(joint_anchors=joint)
    core = ISAM2Core(info, cfg)
    core.add_anchors(np.array([new_id, int(ds.landmark_ids[0])]))  # an anchor already
    assert new_id in core.anchor_ids and len(core.anchor_ids) == 5
    first = None
    err, tr = [], []
    for s in ds.steps():
        core.predict(np.asarray(s.odometry), np.asarray(s.odometry_cov))
        a = np.isin(s.landmark_ids, core.anchor_ids)
        if a.any():
            pose_before = core.pose_mean
            core.update(s.index, s.landmark_ids[a], s.z[a], s.z_cov[a])
        ids, pos = core.anchor_positions()
        if new_id in ids:
            if first is None:  # placed from its first sighting (predicted pose)
                first = s.index
                k = int(np.flatnonzero(s.landmark_ids == new_id)[0])
                np.testing.assert_allclose(pos[ids == new_id][0],
                                           inverse_range_bearing(pose_before, s.z[k]),
                                           atol=0.05)
            ie, pe, ce = core.anchor_estimates()
            j = int(np.flatnonzero(ie == new_id)[0])
            err.append(float(np.hypot(*(pe[j] - truth))))
            tr.append(float(np.trace(ce[j])))
    assert first is not None and len(err) > 20
    # with joint anchors the absolute covariance is mostly the map's common drift
    assert tr[-1] < (0.95 if joint else 0.5) * tr[0]
    assert err[-1] < err[0]
    # jointly estimated even with known anchors: relative_pose_cov can condition on it
    ids, pos = core.anchor_positions()
    if np.hypot(*(pos[ids == new_id][0] - core.pose_mean[:2])) < 4.0:
        assert np.trace(core.relative_pose_cov(4.0)) < np.trace(core.pose_cov)


def _state(core: ISAM2Core):
    ids, pos = core.anchor_positions()
    return (core.pose_mean, core.pose_cov, ids, pos, core.n_updates, core.diagnostics(99),
            core.relative_pose_cov(5.0))


def _assert_same(a, b, rtol=0.0):
    for x, y in zip(a, b, strict=True):
        if isinstance(x, dict):
            assert x == y
        else:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=0)


def test_failed_update_leaves_state_unchanged():
    ds, info = _small(0.01, n_steps=50, seed=4)
    cfg = LocalizationConfig(joint_anchors=True)
    a, b = ISAM2Core(info, cfg), ISAM2Core(info, cfg)
    _feed([a, b], ds, stop=30)
    s = ds.step(30)
    before = _state(a)
    snap = a.snapshot()
    a.predict(np.asarray(s.odometry), np.asarray(s.odometry_cov))
    bad = np.array(s.z_cov, dtype=float)
    bad[-1] = -np.eye(2)  # not positive definite: fails before anything is committed
    with pytest.raises(EstimationError):
        a.update(30, s.landmark_ids, s.z, bad)
    a.restore(snap)
    _assert_same(_state(a), before)
    assert a.n_rebuilds == 0 and a.n_commits == b.n_commits
    for t in range(30, 50):
        st = ds.step(t)
        for f in (a, b):
            f.predict(np.asarray(st.odometry), np.asarray(st.odometry_cov))
            if len(st.landmark_ids):
                f.update(t, st.landmark_ids, st.z, st.z_cov)
    _assert_same(_state(a), _state(b))  # bit for bit: iSAM2 never saw the failed step


def test_restore_after_a_commit_rebuilds():
    """The front end restores when a later part of the step fails: iSAM2 is rebuilt."""
    ds, info = _small(0.01, n_steps=50, seed=4)
    cfg = LocalizationConfig(joint_anchors=True)
    a, b = ISAM2Core(info, cfg), ISAM2Core(info, cfg)
    _feed([a, b], ds, stop=30)
    before = _state(a)
    snap = a.snapshot()
    s = ds.step(30)
    a.predict(np.asarray(s.odometry), np.asarray(s.odometry_cov))
    a.update(30, s.landmark_ids, s.z, s.z_cov)
    a.restore(snap)
    assert a.n_rebuilds == 1
    _assert_same(_state(a)[:6], before[:6])  # the public state is the snapshot's exactly
    # recomputed on the rebuilt tree, linearised where the discarded commit left iSAM2
    # (it relinearised some variables): measured 1.0e-2
    _assert_same(_state(a)[6:], before[6:], rtol=0.03)
    with pytest.raises(ValueError, match="most recent"):
        a.restore((0,) + snap[1:])
    for t in range(30, 50):
        st = ds.step(t)
        for f in (a, b):
            f.predict(np.asarray(st.odometry), np.asarray(st.odometry_cov))
            if len(st.landmark_ids):
                f.update(t, st.landmark_ids, st.z, st.z_cov)
    # the rebuilt iSAM2 is linearised where the discarded commit left the old one, and
    # relinearises (every 10th update) on its own schedule: first-order differences only
    # (measured 5.8e-4)
    _assert_same(_state(a)[:4], _state(b)[:4], rtol=3e-3)


def test_range_only_joint_anchors_are_placed():
    from hybrid.data import SensorKind
    ds = circle_dataset(rng=np.random.default_rng(5), n_steps=120, n_landmarks=6,
                        n_anchors=6, sensor=SensorKind.RANGE_ONLY, sigma_r=0.02)
    info = dataclasses.replace(ds.info, anchor_positions=None)
    cfg = LocalizationConfig(joint_anchors=True)
    ekf, core = AnchorEKF(info, cfg), ISAM2Core(info, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ObservabilityWarning)
        _feed([ekf, core], ds)
    ie, pe, _ = ekf.anchor_estimates()
    ic, pc, cc = core.anchor_estimates()
    np.testing.assert_array_equal(ie, ic)
    assert len(ic) >= 3
    assert np.all(np.linalg.eigvalsh(cc) > 0)
    assert np.abs(core.pose_mean[:2] - ds.true_poses[-1][:2]).max() < 0.5


def test_drop_in_for_the_front_end():
    """The front end runs on the iSAM2 core as on the EKF (same calls, close results)."""
    from hybrid.frontend import DiscreteFrontEnd

    ds = circle_dataset(rng=np.random.default_rng(6), n_steps=80, n_landmarks=10,
                        n_anchors=4)
    info = dataclasses.replace(ds.info, anchor_positions=None)
    runs = []
    for core in ("ekf", "isam2"):
        front = DiscreteFrontEnd(info)
        if core == "isam2":
            front.ekf = ISAM2Core(info, front.config.localization)  # type: ignore[assignment]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ObservabilityWarning)
            obs = [front.process(s) for s in ds.steps()]
        runs.append((front.ekf.pose_mean, front.ekf.pose_cov, front.n_components, len(obs)))
    (m0, c0, n0, k0), (m1, c1, n1, k1) = runs
    assert (n0, k0) == (n1, k1)
    # measured: 4.3e-3 apart (each 0.06-0.07 from the truth), covariances 2.6% of the
    # largest entry apart (noise 0.01-0.05: first-order filter/smoother differences)
    np.testing.assert_allclose(m1, m0, atol=0.02)
    np.testing.assert_allclose(c1, c0, rtol=0, atol=0.1 * np.abs(c0).max())
