"""The compiled Gauss-Newton loop of the anchor EKF (hybrid.ekf_kernel) against the numpy
loop it replaces: every state and covariance entry within 1e-9 relative, step after step,
with joint and with known anchors, range-bearing and range-only."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from compare.data.simulate import scaling_family, scaling_scenario
from hybrid import ekf_kernel
from hybrid.data import SensorKind
from hybrid.localization import AnchorEKF, LocalizationConfig
from tests._simdata import circle_dataset

pytestmark = pytest.mark.skipif(not ekf_kernel.available(), reason="numba not installed")


def _pair(ds, **cfg):
    out = []
    for kernel in ("numpy", "numba"):
        f = AnchorEKF(ds.info, LocalizationConfig(**cfg))
        f.kernel = kernel
        out.append(f)
    return out


def _run_both(ds, n_steps=None, **cfg):
    ref, fast = _pair(ds, **cfg)
    anchors = np.asarray(ds.anchor_ids)
    n = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for st in list(ds.steps())[:n_steps]:
            a = np.isin(st.landmark_ids, anchors)
            for f in (ref, fast):
                f.predict(st.odometry, st.odometry_cov)
                if a.any():
                    f.update(st.index, st.landmark_ids[a], st.z[a], st.z_cov[a])
            if a.any():
                n += 1
                scale = np.abs(ref.P).max()
                np.testing.assert_allclose(fast.x, ref.x, rtol=1e-9, atol=1e-9)
                np.testing.assert_allclose(fast.P, ref.P, rtol=1e-9, atol=1e-9 * scale)
    assert n > 20
    assert fast.n_checked == ref.n_checked and fast.n_inconsistent == ref.n_inconsistent
    return ref, fast


@pytest.mark.parametrize("joint", [True, False])
def test_compiled_loop_equals_numpy_on_coverage(joint):
    cfg = scaling_family("coverage", 100, anchors_known=not joint)
    ds = scaling_scenario(cfg, rng=np.random.default_rng(3)).truncated(300)
    ref, _ = _run_both(ds, joint_anchors=joint)
    assert (len(ref.slot) > 5) == joint


@pytest.mark.parametrize("sensor", ["range_bearing", "range_only"])
def test_compiled_loop_equals_numpy_on_the_circle(sensor):
    ds = circle_dataset(rng=np.random.default_rng(1), n_steps=120, n_anchors=4,
                        sensor=SensorKind(sensor))
    _run_both(ds, joint_anchors=False)


@pytest.mark.parametrize("max_iterations, step_tol", [(1, 1e-12), (3, 1e-12), (20, 1e-8)])
def test_compiled_loop_equals_numpy_across_settings(max_iterations, step_tol):
    cfg = scaling_family("coverage", 100, anchors_known=False)
    ds = scaling_scenario(cfg, rng=np.random.default_rng(0)).truncated(200)
    _run_both(ds, joint_anchors=True, max_iterations=max_iterations, step_tol=step_tol)


def test_compiled_loop_reports_a_start_on_a_landmark():
    x = np.array([1.0, 2.0, 0.0])
    out = ekf_kernel.gauss_newton(x, x, np.eye(3), np.eye(3), np.eye(2), np.eye(2),
                                  np.array([[1.0, 0.0]]), np.array([[1.0, 2.0]]),
                                  np.array([-1]), True, 20, 1e-12)
    assert out[-1] == ekf_kernel.STATUS_RANGE_ZERO
