"""The hybrid mapper and its Bayesian counterpart end to end on the real data in the gtsam wheel.

Victoria Park has no ground truth: landmarks are compared with batch LM on the
same prefix. Measured (1000 steps): dead reckoning 38.6 m landmark RMSE against
batch, hybrid 20.3 m with the loader's 4 anchors and 6.5 m with 10 anchors
(``victoria_park(n_anchors=10, anchor_separation=30)``): the hybrid localises on
anchors only, so its accuracy depends on how often anchors are in view.
Plaza is range-only: every beacon is an anchor and the hybrid reduces to its
EKF (localisation with delayed anchor initialisation).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from baselines.dead_reckoning import DeadReckoning
from baselines.discrete_bayes import DiscreteBayesMapper
from hybrid.mapper import HybridMapper

pytestmark = pytest.mark.slow


def _run(mapper, ds):
    poses = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for step in ds.steps():
            mapper.step(step)
            poses.append(mapper.pose().mean)
    return np.asarray(poses), mapper.landmarks()


def _vs_reference(est, ids, pos):
    common, ia, ib = np.intersect1d(est.ids, ids, return_indices=True)
    d = np.linalg.norm(est.mean[ia] - pos[ib], axis=1)
    return float(np.sqrt(np.mean(d ** 2))), len(common)


@pytest.fixture(scope="module")
def victoria():
    from tests._simdata import victoria_prefix_reference
    return victoria_prefix_reference(1000)


@pytest.mark.parametrize("cls", [HybridMapper, DiscreteBayesMapper])
def test_victoria_prefix_beats_dead_reckoning(victoria, cls):
    ds, traj, ids, pos = victoria
    _, est_dr = _run(DeadReckoning(ds.info), ds)
    poses, est = _run(cls(ds.info), ds)
    rmse_dr, _ = _vs_reference(est_dr, ids, pos)
    rmse, n = _vs_reference(est, ids, pos)
    seen = np.setdiff1d(np.unique(ds.meas_ids), ds.anchor_ids)
    assert n >= 0.9 * len(seen)
    assert np.all(np.isfinite(est.mean)) and np.all(np.isfinite(poses))
    assert rmse < 0.7 * rmse_dr, (rmse, rmse_dr)


def test_victoria_more_anchors_help(victoria):
    from compare.data.datasets import victoria_park
    ds, traj, ids, pos = victoria
    ds10 = victoria_park(n_anchors=10, anchor_separation=30.0).truncated(1000)
    r4, _ = _vs_reference(_run(HybridMapper(ds.info), ds)[1], ids, pos)
    r10, _ = _vs_reference(_run(HybridMapper(ds10.info), ds10)[1], ids, pos)
    assert r10 < 0.5 * r4, (r4, r10)


@pytest.mark.parametrize("cls", [HybridMapper, DiscreteBayesMapper])
def test_plaza1_localisation_beats_dead_reckoning(cls):
    """Measured: pose RMSE 1.56 m (dead reckoning 1.93 m); beacons 1.6-4.3 m off (raw ranges
    are 7% long); 0.89 m and 0.2-1.4 m with ``calibrate_ranges=True``."""
    from compare.data.datasets import plaza
    ds = plaza(1)
    mapper = cls(ds.info)
    poses, est = _run(mapper, ds)
    dr, _ = _run(DeadReckoning(ds.info), ds)
    err = np.sqrt(np.mean(np.sum((poses[:, :2] - ds.true_poses[1:, :2]) ** 2, axis=1)))
    err_dr = np.sqrt(np.mean(np.sum((dr[:, :2] - ds.true_poses[1:, :2]) ** 2, axis=1)))
    assert len(est) == 0  # every landmark is an anchor: nothing to map
    assert err < err_dr, (err, err_dr)
    ids, p, _ = mapper.front.ekf.anchor_estimates()
    assert len(ids) == 4
    assert np.all(np.linalg.norm(p - ds.true_landmark(ids), axis=1) < 6.0)
