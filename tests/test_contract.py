"""One contract suite run against every registered mapper (design section 7, sklearn style).

Checks: determinism per seed (bit for bit), symmetric PSD covariances, an
estimate for every landmark seen and none for a landmark never seen, and
clear errors on bad input that leave the mapper's state unchanged.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import warnings

import numpy as np
import pytest

from compare.methods import METHODS, get_method
from hybrid.data import Dataset, Step
from hybrid.errors import DataError

N_STEPS = 60


def _mapper_class(name):
    module = METHODS[name].split(":")[0]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not written yet")
    return get_method(name)


@pytest.fixture(scope="module")
def dataset() -> Dataset:
    from compare.simulate import PaperScenarioConfig, paper_scenario

    ds = paper_scenario(PaperScenarioConfig(n_anchors=3), rng=np.random.default_rng(7))
    ds = ds.truncated(N_STEPS)
    # add a landmark that is never measured
    ids = np.append(ds.landmark_ids, ds.landmark_ids.max() + 100)
    truth = np.vstack([ds.true_landmarks, [[9.3, 9.3]]])
    return dataclasses.replace(ds, landmark_ids=ids, true_landmarks=truth)


def _run(cls, ds, seed):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mapper = cls(ds.info, rng=np.random.default_rng(seed))
        for step in ds.steps():
            mapper.step(step)
        mapper.finish()
    return mapper


def _snapshot(mapper):
    pose = mapper.pose()
    est = mapper.landmarks()
    out = [pose.mean, est.ids, est.mean]
    for arr in (pose.cov, est.cov, est.argmax):
        if arr is not None:
            out.append(arr)
    if est.cells is not None:
        out += [est.cells.offsets, est.cells.cells, est.cells.probs]
    return [np.array(a, copy=True) for a in out]


def _assert_psd(cov, what):
    cov = np.asarray(cov)
    np.testing.assert_allclose(cov, np.swapaxes(cov, -1, -2), atol=1e-9, err_msg=what)
    eig = np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    scale = np.maximum(np.abs(cov).max(axis=(-1, -2)), 1e-300)
    assert np.all(eig >= -1e-9 * scale[..., None]), f"{what} not PSD: {eig.min()}"


@pytest.mark.parametrize("name", sorted(METHODS))
class TestContract:
    def test_deterministic_per_seed(self, name, dataset):
        cls = _mapper_class(name)
        a = _snapshot(_run(cls, dataset, 3))
        b = _snapshot(_run(cls, dataset, 3))
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)

    def test_estimates_and_covariances(self, name, dataset):
        cls = _mapper_class(name)
        mapper = _run(cls, dataset, 0)
        pose = mapper.pose()
        assert pose.mean.shape == (3,) and np.all(np.isfinite(pose.mean))
        assert -np.pi < pose.mean[2] <= np.pi
        if pose.cov is not None:
            assert pose.cov.shape == (3, 3)
            _assert_psd(pose.cov, "pose covariance")
        est = mapper.landmarks()
        seen = np.unique(dataset.meas_ids)
        non_anchor_seen = np.setdiff1d(seen, dataset.anchor_ids)
        assert np.all(np.isin(non_anchor_seen, est.ids)), "a seen landmark has no estimate"
        assert np.all(np.isin(est.ids, seen)), "an estimate for a landmark never seen"
        assert np.all(np.diff(est.ids) > 0)
        assert est.mean.shape == (len(est.ids), 2) and np.all(np.isfinite(est.mean))
        if est.cov is not None:
            assert est.cov.shape == (len(est.ids), 2, 2)
            _assert_psd(est.cov, "landmark covariance")
        if est.cells is not None:
            c = est.cells
            assert c.offsets.shape == (len(est.ids) + 1,)
            sums = np.add.reduceat(c.probs, c.offsets[:-1]) if len(c.probs) else np.zeros(0)
            np.testing.assert_allclose(sums, 1.0, atol=1e-9)
            assert np.all(c.probs >= 0)

    @pytest.mark.parametrize("bad", ["nan", "unknown_id", "negative_range"])
    def test_bad_input_raises_and_leaves_state(self, name, dataset, bad):
        cls = _mapper_class(name)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mapper = cls(dataset.info, rng=np.random.default_rng(0))
            for step in dataset.steps(0, 20):
                mapper.step(step)
        before = _snapshot(mapper)
        good = dataset.step(20)
        assert len(good.landmark_ids) >= 1
        z = good.z.copy()
        ids = good.landmark_ids.copy()
        if bad == "nan":
            z[0, 0] = np.nan
        elif bad == "unknown_id":
            ids[0] = 10_000_000
        else:
            z[0, 0] = -1.0
        step = Step(index=20, odometry=good.odometry, odometry_cov=good.odometry_cov,
                    landmark_ids=ids, z=z, z_cov=good.z_cov, time=good.time)
        with pytest.raises(DataError, match="step 20, landmark"):
            mapper.step(step)
        after = _snapshot(mapper)
        for x, y in zip(before, after, strict=True):
            np.testing.assert_array_equal(x, y)
        # and it still works on good data afterwards
        mapper.step(good)


# --------------------------------------------------------------------------- long runs
# Issue 6/9, section 1: a mapper must never stop on a valid dataset. Two long runs for
# every mapper: the full Victoria Park file and a full constant-density lawnmower pass
# with sparse anchors. Before the fix the hybrid and its discrete Bayes counterpart
# stopped on both (``DataError: pose belief entirely outside the domain`` at step 3901
# of Victoria Park and step 977 of the scaling run).
#
# One prefix, where a baseline's full run would dominate CI time without testing anything
# the prefix does not: EKF-SLAM on the scaling run (O((K + M)^2) per update with M = 1,000
# landmarks, over a minute for the full pass on a 2-core machine; its 400 first steps
# hold some 300 landmarks and exercise every code path of the full run). Everything else
# runs in full (about 100 s for the 14 runs).
LONG_PREFIX = {
    ("scaling", "ekf_slam"): 400,
}


@pytest.fixture(scope="module")
def long_datasets():
    from compare.datasets import victoria_park
    from compare.simulate import ScalingConfig, scaling_scenario
    return {
        "victoria": victoria_park(),
        # 0.1 landmarks per m^2, 9 lattice anchors, one lawnmower pass truncated after
        # the step where the old code stopped (977)
        "scaling": scaling_scenario(ScalingConfig(n_landmarks=1000, side=100.0, n_anchors=9),
                                    rng=np.random.default_rng(2)).truncated(1100),
    }


@pytest.mark.slow
@pytest.mark.parametrize("which", ["victoria", "scaling"])
@pytest.mark.parametrize("name", sorted(METHODS))
def test_long_run_completes(name, which, long_datasets):
    cls = _mapper_class(name)
    ds = long_datasets[which]
    n = LONG_PREFIX.get((which, name))
    if n is not None:
        ds = ds.truncated(n)
    mapper = _run(cls, ds, 0)  # any exception fails the test
    pose = mapper.pose()
    assert np.all(np.isfinite(pose.mean)) and -np.pi < pose.mean[2] <= np.pi
    if pose.cov is not None:
        _assert_psd(pose.cov, "pose covariance")
    est = mapper.landmarks()
    assert np.all(np.isfinite(est.mean))
    if est.cov is not None:
        _assert_psd(est.cov, "landmark covariance")
    seen = np.setdiff1d(np.unique(ds.meas_ids), ds.anchor_ids)
    assert np.all(np.isin(est.ids, np.unique(ds.meas_ids)))
    missing = np.setdiff1d(seen, est.ids)
    if est.cells is not None:
        # a discrete method cannot map a landmark whose every first-sighting projection
        # fell off the map grid; each such landmark was counted at least once
        assert len(missing) <= mapper.stats()["first_sightings_outside_domain"]
        c = est.cells
        np.testing.assert_allclose(np.add.reduceat(c.probs, c.offsets[:-1]), 1.0, atol=1e-9)
    else:
        assert len(missing) == 0, missing[:10]
