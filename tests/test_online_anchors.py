"""The extensions of design 2.12 on the anchor EKF and the front end: the pose covariance
conditioned on the nearby anchors, the measured-part update of a large state, online
anchors and the ``hybrid_online`` variant's map."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from compare.data.simulate import scaling_family, scaling_scenario
from hybrid import localization
from hybrid.data import Grid
from hybrid.frontend import DiscretisationConfig, make_core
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


def _online(ds, spacing, relative=True, subcell=True):
    cfg = HybridOnlineConfig(discretisation=DiscretisationConfig(
        relative_pose=relative, online_anchor_spacing=spacing), subcell=subcell)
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
    # every component keeps its own cell distribution through the merge
    comps = HybridMapper.landmarks(m)
    for k in range(0, len(comps), 7):
        j = int(np.searchsorted(est.ids, comps.ids[k]))
        sl_a = slice(comps.cells.offsets[k], comps.cells.offsets[k + 1])
        sl_b = slice(c.offsets[j], c.offsets[j + 1])
        np.testing.assert_array_equal(c.cells[sl_b], comps.cells.cells[sl_a])
        np.testing.assert_array_equal(c.probs[sl_b], comps.cells.probs[sl_a])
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


# ----------------------------------------------------------------------------- sub-cell
def _coverage(seed, known, n=100):
    cfg = scaling_family("coverage", n, anchors_known=known)
    return scaling_scenario(cfg, rng=np.random.default_rng(seed))


def _component_errors(m, ds, align=False):
    """Errors (n, 2) and covariances of the components; with ``align`` the map is first
    fitted onto the truth by one rigid SE(2) transform (the frame is free)."""
    from compare.core.metrics import align_se2, apply_se2
    est = m.landmarks()
    comp = np.isin(est.ids, m.front.component_ids)
    truth = ds.true_landmarks[np.searchsorted(ds.landmark_ids, est.ids)]
    mean = est.mean
    if align:
        mean = apply_se2(*align_se2(mean, truth), mean)
    return mean[comp] - truth[comp], est.cov[comp]


@pytest.mark.parametrize("known", [True, False])
def test_subcell_estimate_is_below_the_cell_floor_and_not_overconfident(known):
    """Two seeds of the coverage family (M = 100): the anchor-relative sub-cell mean beats
    the cell-centre mean (whose floor on 0.5 m cells is about 0.12 m) by more than 2x
    (after one SE(2) alignment of the map with jointly estimated anchors), and
    its NEES against the truth is not above its expectation (2) beyond the spread
    measured over seeds (known 0.7-0.9, joint 1.8-2.0)."""
    from compare.core.metrics import nees
    rmse_sub, rmse_cell, ne = [], [], []
    for seed in (0, 1):
        ds = _coverage(seed, known)
        spacing = None if known else 1.0
        sub = _online(ds, spacing) if spacing else _online_known(ds, subcell=True)
        cell = _online_known(ds, subcell=False) if known else _online(ds, spacing,
                                                                         subcell=False)
        e, c = _component_errors(sub, ds)
        rmse_sub.append(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
        ne.append(np.mean(nees(e, c)))
        e, _ = _component_errors(sub, ds, align=not known)
        rmse_sub[-1] = np.sqrt(np.mean(np.sum(e ** 2, axis=1)))
        e2, _ = _component_errors(cell, ds, align=not known)
        rmse_cell.append(np.sqrt(np.mean(np.sum(e2 ** 2, axis=1))))
    assert np.mean(rmse_sub) < 0.5 * np.mean(rmse_cell), (rmse_sub, rmse_cell)
    assert 0.3 < np.mean(ne) < 4.0, ne


def _online_known(ds, subcell=True, promote_after=None):
    cfg = HybridOnlineConfig(discretisation=DiscretisationConfig(relative_pose=True),
                             subcell=subcell, promote_after=promote_after)
    m = HybridOnlineMapper(ds.info, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for st in ds.steps():
            m.step(st)
    return m


# ----------------------------------------------------------------------------- promotion
def test_promotion_is_refused_with_jointly_estimated_anchors():
    ds = _coverage(0, known=False).truncated(5)
    with pytest.raises(ValueError, match="anchors known a priori"):
        HybridOnlineMapper(ds.info, HybridOnlineConfig(promote_after=10))
    known = _coverage(0, known=True).truncated(5)
    with pytest.raises(ValueError, match="online anchors"):  # known, but online anchors on
        HybridOnlineMapper(known.info, HybridOnlineConfig(promote_after=10))
    ekf = AnchorEKF(ds.info, LocalizationConfig(joint_anchors=True))
    with pytest.raises(ValueError, match="counted twice|known a priori"):
        ekf.add_known_anchors(np.array([500]), np.zeros((1, 2)), np.eye(2)[None])


def test_promotion_hands_converged_landmarks_to_the_bayesian_part():
    ds = _coverage(0, known=True)
    plain = _online_known(ds)
    prom = _online_known(ds, promote_after=10)
    st = prom.stats()
    assert st["promoted"] > 0.5 * st["components"]
    assert st["anchor_measurements"] > plain.stats()["anchor_measurements"]
    ekf = prom.front.ekf
    promoted = np.setdiff1d(ekf.anchor_ids, ds.anchor_ids)
    assert len(promoted) == st["promoted"]
    # the promoted ones stay in the map, at the position they were promoted at
    est = prom.landmarks()
    i = np.searchsorted(est.ids, promoted)
    np.testing.assert_array_equal(est.ids[i], promoted)
    pos = np.array([ekf.known_positions[int(a)] for a in promoted])
    err = np.linalg.norm(pos - ds.true_landmarks[np.searchsorted(ds.landmark_ids, promoted)],
                         axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.15


# ----------------------------------------------------------------------------- cores
def test_the_isam2_core_gives_the_ekf_cores_map(coverage_joint):
    """hybrid_online on its two Bayesian parts (LocalizationConfig.core): the same online
    anchors and components, maps within a few centimetres of each other."""
    from hybrid.localization import LocalizationConfig as LC
    maps = {}
    for core in ("ekf", "isam2"):
        cfg = HybridOnlineConfig(discretisation=DiscretisationConfig(
            relative_pose=True, online_anchor_spacing=1.0, localization=LC(core=core)))
        m = HybridOnlineMapper(coverage_joint.info, cfg)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for st in coverage_joint.steps():
                m.step(st)
        maps[core] = m
    a, b = maps["ekf"].landmarks(), maps["isam2"].landmarks()
    np.testing.assert_array_equal(a.ids, b.ids)
    assert maps["ekf"].front.ekf.online_ids == maps["isam2"].front.ekf.online_ids
    d = np.linalg.norm(a.mean - b.mean, axis=1)
    assert np.sqrt(np.mean(d ** 2)) < 0.03, np.sqrt(np.mean(d ** 2))
    # the smoother relinearises past poses, the filter does not: centimetres apart
    np.testing.assert_allclose(maps["ekf"].pose().mean, maps["isam2"].pose().mean, atol=0.05)


def test_promotion_needs_the_ekf_core():
    from hybrid.localization import LocalizationConfig as LC
    ds = _coverage(0, known=True).truncated(5)
    cfg = HybridOnlineConfig(discretisation=DiscretisationConfig(
        relative_pose=True, localization=LC(core="isam2")), promote_after=10)
    with pytest.raises(ValueError, match="EKF core"):
        HybridOnlineMapper(ds.info, cfg)


def test_a_nested_override_keeps_the_variants_other_defaults():
    """``--method-config hybrid_online:discretisation.online_anchor_spacing=2`` changes the
    spacing and keeps hybrid_online's relative pose covariance (its default_factory), not
    DiscretisationConfig's own defaults (the dial's variants ran without it once)."""
    from compare.core.methods import build_config
    c = build_config(HybridOnlineMapper, {"discretisation": {"online_anchor_spacing": 2.0,
                                                             "localization": {"core": "isam2"}}})
    assert c.discretisation.relative_pose and c.discretisation.online_anchor_spacing == 2.0
    assert c.discretisation.localization.core == "isam2"
    assert c.discretisation.localization.max_iterations == 20  # untouched default
    p = build_config(HybridMapper, {"discretisation": {"map_refine": 2}})
    assert p.discretisation.map_refine == 2 and not p.discretisation.relative_pose


@pytest.mark.parametrize("core", ["ekf", "isam2"])
def test_inconsistent_anchor_measurements_are_counted_and_warned_about_once(core):
    """Both Bayesian parts share the consistency test (AnchorBookkeeping): ranges 1 m off
    with a 1 cm noise fail it at every update; counted, one warning."""
    ds = circle_dataset(rng=np.random.default_rng(3), n_steps=40, n_anchors=3,
                        sigma_r=0.01, sigma_b=0.001)
    c = make_core(ds.info, LocalizationConfig(joint_anchors=False, core=core))
    anchors = np.asarray(ds.anchor_ids)
    with pytest.warns(localization.ConsistencyWarning, match="counted, not rejected") as rec:
        for st in ds.steps():
            c.predict(st.odometry, st.odometry_cov)
            a = np.isin(st.landmark_ids, anchors)
            if a.any():
                z = st.z[a].copy()
                z[:, 0] += 1.0
                c.update(st.index, st.landmark_ids[a], z, st.z_cov[a])
    assert sum(issubclass(w.category, localization.ConsistencyWarning) for w in rec) == 1
    assert c.n_inconsistent >= 5 and c.diagnostics(39)["inconsistent_updates"] == c.n_inconsistent
