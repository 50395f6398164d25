"""The anchor EKF's active window (design 2.12,
:meth:`hybrid.localization.AnchorEKF.set_active_radius`): against the full EKF update with
the frozen block kept, covariance symmetric PSD, snapshot/restore, and the configuration
rules."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from compare.data.simulate import scaling_family, scaling_scenario
from hybrid import localization
from hybrid.frontend import DiscreteFrontEnd, DiscretisationConfig
from hybrid.localization import AnchorEKF, LocalizationConfig


@pytest.fixture(scope="module")
def coverage_joint():
    """Coverage family, M = 100, anchors estimated jointly, the first 260 steps."""
    cfg = scaling_family("coverage", 100, anchors_known=False)
    return scaling_scenario(cfg, rng=np.random.default_rng(0)).truncated(260)


def _steps(ds):
    anchors = np.asarray(ds.anchor_ids)
    for st in ds.steps():
        a = np.isin(st.landmark_ids, anchors)
        yield st, a


def _filter(ds, radius):
    ekf = AnchorEKF(ds.info, LocalizationConfig(joint_anchors=True))
    ekf.set_active_radius(radius)
    return ekf


def _windowed(ds, radius=4.0):
    """A windowed filter run over ``ds``: yields (step, filter) after each step."""
    win = _filter(ds, radius)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for st, a in _steps(ds):
            win.predict(st.odometry, st.odometry_cov)
            if a.any():
                win.update(st.index, st.landmark_ids[a], st.z[a], st.z_cov[a])
            yield st, win


def test_window_update_is_the_full_update_with_the_frozen_block_kept(coverage_joint,
                                                                   monkeypatch):
    """Step by step, the windowed filter equals the plain EKF whose frozen-frozen
    covariance is put back after each update (the means and the active rows of the
    optimal update need the measured rows only), and what it keeps is an upper bound."""
    monkeypatch.setattr(localization, "DENSE_MAX", 3)
    win = _filter(coverage_joint, 4.0)
    ref = AnchorEKF(coverage_joint.info, LocalizationConfig(joint_anchors=True))
    n_frozen_max = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for st, a in _steps(coverage_joint):
            for f in (win, ref):
                f.predict(st.odometry, st.odometry_cov)
            if not a.any():
                continue
            x0, P0 = ref.x.copy(), ref.P.copy()
            win.update(st.index, st.landmark_ids[a], st.z[a], st.z_cov[a])
            ref.update(st.index, st.landmark_ids[a], st.z[a], st.z_cov[a])
            fr = np.flatnonzero(~win._act[:len(x0)])
            n_frozen_max = max(n_frozen_max, len(fr) // 2)
            P = ref.P.copy()
            full = P[np.ix_(fr, fr)]
            P[np.ix_(fr, fr)] = P0[np.ix_(fr, fr)]
            ref.P = P
            if len(fr):  # kept, not reduced: the left-out term is PSD
                assert np.linalg.eigvalsh(P0[np.ix_(fr, fr)] - full)[0] > -1e-12
            scale = np.abs(P).max()
            np.testing.assert_allclose(win.x, ref.x, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(win.covariance(), ref.P, rtol=1e-9, atol=1e-9 * scale)
    assert win.slot == ref.slot and len(win.slot) >= 10
    assert n_frozen_max >= 5 and win.n_activations >= 1  # the window did freeze and thaw


def test_window_covariance_stays_symmetric_psd(coverage_joint, monkeypatch):
    monkeypatch.setattr(localization, "DENSE_MAX", 3)
    for st, win in _windowed(coverage_joint):
        if st.index % 20 == 0 and len(win.slot) > 2:
            P = win.covariance()
            np.testing.assert_array_equal(P, P.T)
            ev = np.linalg.eigvalsh(P)
            assert ev[0] > -1e-10 * ev[-1]
    assert win.n_active_anchors < len(win.slot)


def test_window_with_a_large_radius_is_the_plain_filter(coverage_joint, monkeypatch):
    monkeypatch.setattr(localization, "DENSE_MAX", 3)
    win = _filter(coverage_joint, 1e6)
    ref = AnchorEKF(coverage_joint.info, LocalizationConfig(joint_anchors=True))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for st, a in _steps(coverage_joint):
            for f in (win, ref):
                f.predict(st.odometry, st.odometry_cov)
                if a.any():
                    f.update(st.index, st.landmark_ids[a], st.z[a], st.z_cov[a])
    assert win.n_active_anchors == len(win.slot) > 10
    scale = np.abs(ref.P).max()
    np.testing.assert_allclose(win.x, ref.x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(win.covariance(), ref.P, rtol=1e-9, atol=1e-9 * scale)


def test_window_restore_undoes_in_place_writes(coverage_joint, monkeypatch):
    """A step that freezes, thaws and adds anchors, then restore(): bit for bit back."""
    monkeypatch.setattr(localization, "DENSE_MAX", 3)
    win = _filter(coverage_joint, 4.0)
    steps = list(_steps(coverage_joint))
    changed = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for st, a in steps:
            snap = win.snapshot()
            x, P, act, slot = win.x.copy(), win.covariance(), win._act.copy(), dict(win.slot)
            act_n = win.n_activations
            win.predict(st.odometry, st.odometry_cov)
            if a.any():
                win.update(st.index, st.landmark_ids[a], st.z[a], st.z_cov[a])
            if st.index % 7 == 3:  # every 7th step: undo, check, and do it again
                if len(win.x) != len(x) or win.n_activations != act_n \
                        or not np.array_equal(win._act[:len(act)], act):
                    changed += 1
                win.restore(snap)
                np.testing.assert_array_equal(win.x, x)
                np.testing.assert_array_equal(win.covariance(), P)
                np.testing.assert_array_equal(win._act, act)
                assert win.slot == slot
                win.n_activations = act_n
                win.predict(st.odometry, st.odometry_cov)
                if a.any():
                    win.update(st.index, st.landmark_ids[a], st.z[a], st.z_cov[a])
    assert changed >= 3


def test_active_radius_rules(coverage_joint):
    with pytest.raises(ValueError, match="at least relative_radius"):
        DiscreteFrontEnd(coverage_joint.info, DiscretisationConfig(
            relative_pose=True, relative_radius=2.0, active_radius=1.5))
    # the iSAM2 core has no window (sparse already): the option is the EKF core's
    fe = DiscreteFrontEnd(coverage_joint.info, DiscretisationConfig(
        active_radius=3.0, localization=LocalizationConfig(core="isam2")))
    assert not hasattr(fe.ekf, "set_active_radius")
    fe = DiscreteFrontEnd(coverage_joint.info, DiscretisationConfig(active_radius=3.0))
    assert fe.ekf._active_r == pytest.approx(3.0 * coverage_joint.info.max_range)
    ekf = _filter(coverage_joint, 4.0)
    with pytest.raises(ValueError, match="positive and finite"):
        ekf.set_active_radius(0.0)


def test_step_tol_stops_earlier_and_moves_the_result_little(coverage_joint, monkeypatch):
    """A looser Gauss-Newton stop (``step_tol`` 1e-8, hybrid_online's default) takes
    fewer linearisations (708 against 1,090 here); each update, started from the same
    prior, lands within about ``1e-8 (1 + max |x|)`` of the default one."""
    counts = {"n": 0}
    lin = AnchorEKF._linearise

    def counting(self, *a, **k):
        counts["n"] += 1
        return lin(self, *a, **k)

    monkeypatch.setattr(AnchorEKF, "_linearise", counting)
    tight = AnchorEKF(coverage_joint.info, LocalizationConfig(joint_anchors=True))
    loose = AnchorEKF(coverage_joint.info, LocalizationConfig(joint_anchors=True,
                                                              step_tol=1e-8))
    tight.kernel = loose.kernel = "numpy"  # the loop whose linearisations are counted
    n_tight = n_loose = 0
    dev = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for st, a in list(_steps(coverage_joint))[:150]:
            tight.predict(st.odometry, st.odometry_cov)
            if not a.any():
                continue
            loose.x, loose.P, loose.slot = tight.x.copy(), tight.P.copy(), dict(tight.slot)
            counts["n"] = 0
            tight.update(st.index, st.landmark_ids[a], st.z[a], st.z_cov[a])
            n_tight += counts["n"]
            counts["n"] = 0
            loose.update(st.index, st.landmark_ids[a], st.z[a], st.z_cov[a])
            n_loose += counts["n"]
            tol = 1e-8 * (1 + np.abs(tight.x).max())
            dev = max(dev, float(np.abs(loose.x - tight.x).max()) / tol)
    assert dev <= 2.0  # measured 1.14: the step not taken, on its largest entry
    assert n_loose < 0.8 * n_tight


def test_relative_pose_cov_is_the_same_with_the_window(coverage_joint, monkeypatch):
    """The conditional over the nearby anchors, searched among the active ones only,
    against the same search over every anchor, at every step."""
    monkeypatch.setattr(localization, "DENSE_MAX", 3)
    n = 0
    for _, win in _windowed(coverage_joint):
        if len(win.slot) < 3:
            continue
        got = win.relative_pose_cov(3.6, 6)
        r, win._active_r = win._active_r, None  # the search over every anchor
        want = win.relative_pose_cov(3.6, 6)
        win._active_r = r
        np.testing.assert_array_equal(got, want)
        n += not np.array_equal(got, win.pose_cov)
    assert n > 50
