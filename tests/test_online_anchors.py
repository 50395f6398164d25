"""The extensions of design 2.12 on the anchor EKF and the front end: the pose covariance
conditioned on the nearby anchors, the measured-part update of a large state, online
anchors and the ``hybrid_online`` variant's map."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from compare.simulate import scaling_family, scaling_scenario
from hybrid import localization
from hybrid.data import Grid
from hybrid.frontend import DiscretisationConfig
from hybrid.localization import AnchorEKF, LocalizationConfig
from hybrid.mapper import (
    HybridMapper,
    HybridOnlineConfig,
    HybridOnlineMapper,
    gaussian_cell_estimates,
)
from tests._simdata import circle_dataset


@pytest.fixture(scope="module")
def coverage_joint():
    """Coverage family, M = 100, anchors estimated jointly, the first 200 steps."""
    cfg = scaling_family("coverage", 100, anchors_known=False)
    return scaling_scenario(cfg, rng=np.random.default_rng(0)).truncated(200)


def _run_ekf(ds, n_steps=None):
    ekf = AnchorEKF(ds.info, LocalizationConfig(joint_anchors=True))
    anchors = np.asarray(ds.anchor_ids)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for st in list(ds.steps())[:n_steps]:
            ekf.predict(st.odometry, st.odometry_cov)
            a = np.isin(st.landmark_ids, anchors)
            if a.any():
                ekf.update(st.index, st.landmark_ids[a], st.z[a], st.z_cov[a])
    return ekf


def _brute_conditional(ekf, radius, k):
    """Conditional covariance by the information form of the joint marginal of the pose and
    the (at most k nearest) anchors within radius, chosen by a loop over every anchor."""
    x, P = ekf.x, ekf.P
    near = []
    for s in ekf.slot.values():
        d = float(np.hypot(*(x[s:s + 2] - x[:2])))
        if d <= radius:
            near.append((d, s))
    near = [s for _, s in sorted(near)[:k]]
    if not near:
        return P[:3, :3]
    idx = [0, 1, 2] + [c for s in near for c in (s, s + 1)]
    joint = P[np.ix_(idx, idx)]
    return np.linalg.inv(np.linalg.inv(joint)[:3, :3])


@pytest.mark.parametrize("radius, k", [(12.0, 6), (12.0, 2), (6.0, 6), (1e-3, 6)])
def test_relative_pose_cov_is_the_gaussian_conditional(coverage_joint, radius, k):
    ekf = _run_ekf(coverage_joint)
    assert len(ekf.slot) >= 4
    got = ekf.relative_pose_cov(radius, k)
    want = _brute_conditional(ekf, radius, k)
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-12)
    np.testing.assert_array_equal(got, got.T)
    assert np.linalg.eigvalsh(got)[0] > 0
    # conditioning can only shrink the covariance
    assert np.linalg.eigvalsh(ekf.pose_cov - got)[0] > -1e-12


def test_relative_pose_cov_removes_the_common_drift():
    """Pose and anchors that share one large common offset: the conditional sees only the
    small relative uncertainty."""
    ds = circle_dataset(rng=np.random.default_rng(1), n_steps=1, n_anchors=3)
    ekf = AnchorEKF(ds.info, LocalizationConfig(joint_anchors=True))
    n = 3 + 2 * 3
    common = np.zeros((n, 2))
    common[[0, 3, 5, 7], 0] = 1.0
    common[[1, 4, 6, 8], 1] = 1.0
    ekf.x = np.concatenate([[ds.initial_pose[0], ds.initial_pose[1], 0.0],
                            ds.initial_pose[:2] + [1.0, 0.0], ds.initial_pose[:2] + [0, 1.0],
                            ds.initial_pose[:2] + [-1.0, 0.0]])
    ekf.P = 4.0 * common @ common.T + 1e-4 * np.eye(n)
    ekf.slot = {10: 3, 20: 5, 30: 7}
    rel = ekf.relative_pose_cov(5.0)
    assert ekf.pose_cov[0, 0] > 4.0
    assert rel[0, 0] < 2e-4 and rel[1, 1] < 2e-4


def test_measured_part_update_equals_the_whole_state_update(coverage_joint, monkeypatch):
    """The O(n^2 |s|) update of a large state against the dense update of the whole state:
    within 1e-9 relative on every entry after 200 steps."""
    monkeypatch.setattr(localization, "DENSE_MAX", 10 ** 9)
    dense = _run_ekf(coverage_joint)
    monkeypatch.setattr(localization, "DENSE_MAX", 3)
    part = _run_ekf(coverage_joint)
    assert dense.slot == part.slot and len(dense.x) > 20
    scale = np.abs(dense.P).max()
    np.testing.assert_allclose(part.x, dense.x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(part.P, dense.P, rtol=1e-9, atol=1e-9 * scale)


def test_snapshot_restore_after_anchor_growth(coverage_joint):
    ekf = _run_ekf(coverage_joint, 50)
    x, P, slot = ekf.x.copy(), ekf.P.copy(), dict(ekf.slot)
    snap = ekf.snapshot()
    for st in list(coverage_joint.steps())[50:80]:
        ekf.predict(st.odometry, st.odometry_cov)
        a = np.isin(st.landmark_ids, coverage_joint.anchor_ids)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ekf.add_anchors(st.landmark_ids[~a][:1])
            ekf.update(st.index, st.landmark_ids[:3], st.z[:3], st.z_cov[:3])
        break
    ekf.restore(snap)
    np.testing.assert_array_equal(ekf.x, x)
    np.testing.assert_array_equal(ekf.P, P)
    assert ekf.slot == slot and not ekf.online_ids


def _online(ds, spacing, relative=True):
    cfg = HybridOnlineConfig(discretisation=DiscretisationConfig(
        relative_pose=relative, online_anchor_spacing=spacing))
    m = HybridOnlineMapper(ds.info, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for st in ds.steps():
            m.step(st)
    return m


def test_online_anchors_respect_the_spacing(coverage_joint):
    ds = coverage_joint
    m = _online(ds, 1.0)
    ekf = m.front.ekf
    online = np.array(sorted(ekf.online_ids))
    assert len(online) == m.stats()["online_anchors"] > 0
    assert not np.isin(online, ds.anchor_ids).any()
    assert not np.isin(online, m.front.component_ids).any()
    # each online anchor started farther than the spacing from every anchor before it:
    # their true positions are more than spacing - 4 sd of the projection error apart
    tl = ds.true_landmarks[np.searchsorted(ds.landmark_ids, online)]
    d = np.linalg.norm(tl[:, None] - tl[None], axis=2) + 1e9 * np.eye(len(tl))
    assert d.min() > 6.0 - 1.0
    # a spacing larger than the domain adds none; a tiny one makes every landmark an anchor
    assert _online(ds, 1e3).stats()["online_anchors"] == 0
    tiny = _online(ds, 1e-6)
    assert tiny.stats()["components"] == 0
    seen = np.setdiff1d(np.unique(ds.meas_ids), ds.anchor_ids)
    np.testing.assert_array_equal(np.sort(np.fromiter(tiny.front.ekf.online_ids, int)), seen)


def test_online_map_holds_components_and_online_anchors(coverage_joint):
    m = _online(coverage_joint, 1.0)
    est = m.landmarks()
    ekf = m.front.ekf
    online = np.array(sorted(ekf.online_ids))
    assert np.all(np.diff(est.ids) > 0)
    np.testing.assert_array_equal(est.ids, np.union1d(m.front.component_ids, online))
    ids, pos, cov = ekf.anchor_estimates()
    sel = np.isin(ids, online)
    i = np.searchsorted(est.ids, ids[sel])
    np.testing.assert_array_equal(est.mean[i], pos[sel])
    np.testing.assert_array_equal(est.cov[i], cov[sel])
    c = est.cells
    np.testing.assert_allclose(np.add.reduceat(c.probs, c.offsets[:-1]), 1.0, atol=1e-12)
    assert len(c.offsets) == len(est) + 1
    np.testing.assert_array_equal(m.anchors().ids,
                                  np.intersect1d(m.anchors().ids, coverage_joint.anchor_ids))


def test_gaussian_cell_estimates_against_monte_carlo():
    grid = Grid(0.0, 0.0, 4.0, 4.0, 8, 8)
    mean = np.array([[1.3, 2.2], [3.9, 0.1]])
    cov = np.array([[[0.04, 0.015], [0.015, 0.03]], [[0.01, -0.004], [-0.004, 0.02]]])
    est = gaussian_cell_estimates(np.array([7, 3]), mean, cov, grid)
    np.testing.assert_array_equal(est.ids, [3, 7])
    rng = np.random.default_rng(0)
    for row, (mu, c) in enumerate(zip(mean[::-1], cov[::-1], strict=True)):
        cells = est.cells.cells[est.cells.offsets[row]:est.cells.offsets[row + 1]]
        probs = est.cells.probs[est.cells.offsets[row]:est.cells.offsets[row + 1]]
        x = rng.multivariate_normal(mu, c, size=200_000)
        ij = np.floor(x / 0.5).astype(int)
        flat = np.where((ij >= 0).all(1) & (ij < 8).all(1), ij[:, 1] * 8 + ij[:, 0], -1)
        hit = np.isin(flat, cells)
        mc = np.array([(flat[hit] == cc).mean() for cc in cells])
        np.testing.assert_allclose(probs, mc, atol=4e-3)


def test_options_need_a_finite_sensor_range():
    ds = circle_dataset(rng=np.random.default_rng(0), n_steps=2, max_range=np.inf, n_anchors=2)
    with pytest.raises(ValueError, match="sensor_range"):
        HybridOnlineMapper(ds.info)
    HybridOnlineMapper(ds.info, HybridOnlineConfig(
        discretisation=DiscretisationConfig(relative_pose=True, online_anchor_spacing=1.0,
                                            sensor_range=4.0)))


def test_paper_hybrid_is_unchanged_by_the_new_options_being_off(coverage_joint):
    """The default ``hybrid`` has both options off: no online anchors, absolute pose."""
    m = HybridMapper(coverage_joint.info)
    assert m.front._online_spacing is None and m.front._relative_radius is None
