"""HybridMapper step cost: the paper scenario, and 100 / 1,000 / 10,000 landmarks seen per step.

Per-step work must grow with the number of landmarks *seen in the step*, not
with the map. Each round builds a mapper, registers every landmark with one
step (untimed) and times the next step, in which every landmark is observed
and updated. Report: median time per step and component updates per second
(``n / median``).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from compare.data.simulate import PaperScenarioConfig, paper_scenario
from hybrid.frontend import DiscretisationConfig
from hybrid.mapper import HybridConfig, HybridMapper
from hybrid.obsmodel import ObsModelOptions
from tests.benchmarks._hybrid_setup import dense_dataset, second_step

pytestmark = pytest.mark.benchmark


VARIANTS = [("fast", "column"), ("fast", "block"), ("faithful", "column")]


@pytest.mark.parametrize("variant", VARIANTS, ids=["-".join(v) for v in VARIANTS])
@pytest.mark.parametrize("n_seen", [100, 1000, pytest.param(10000, marks=pytest.mark.slow)])
def test_bench_step_n_seen(benchmark, n_seen, variant):
    model, geometry = variant
    if model == "faithful" and n_seen > 1000:
        pytest.skip("faithful model benchmarked up to 1,000 per step (cost x pose cells)")
    ds = dense_dataset(n_seen)
    setup, target = second_step(ds, HybridConfig(discretisation=DiscretisationConfig(
        model=model, obs_model=ObsModelOptions(geometry=geometry))))
    m = benchmark.pedantic(target, setup=setup, rounds=3, iterations=1)
    n = int(m.stats()["updates_accepted"] + m.stats()["updates_rejected_gate"])
    benchmark.extra_info["components_updated"] = n
    assert n >= 0.8 * n_seen


@pytest.mark.parametrize("model", ["fast", "faithful"])
@pytest.mark.parametrize("anchors", [1, 3])
def test_bench_paper_step(benchmark, anchors, model):
    ds = paper_scenario(PaperScenarioConfig(n_anchors=anchors), rng=np.random.default_rng(0))
    cfg = HybridConfig(discretisation=DiscretisationConfig(model=model))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = HybridMapper(ds.info, cfg)
    steps = iter(list(ds.steps()))
    done = [0]

    def target():
        m.step(next(steps))
        done[0] += 1

    benchmark.pedantic(target, rounds=min(300, ds.n_steps), iterations=1)
    # the steps timed gave a right estimate: pose within 1 m of the truth (measured: at
    # most 0.17 m over the 300 steps), every placed landmark within 2 m (at most 0.5 m)
    k = done[0]
    assert k >= 1
    pose = m.pose()
    assert np.all(np.isfinite(pose.mean)) and np.all(np.isfinite(pose.cov))
    assert np.hypot(*(pose.mean[:2] - ds.true_poses[k, :2])) < 1.0
    lm = m.landmarks()
    assert len(lm.ids) >= 3 and np.all(np.isfinite(lm.mean))
    assert np.hypot(*(lm.mean - ds.true_landmark(lm.ids)).T).max() < 2.0


@pytest.mark.parametrize("anchors", [1, 3])
def test_bench_anchor_ekf_step(benchmark, anchors):
    """The anchor EKF alone per paper step: predict, then the iterated anchor update."""
    ds = paper_scenario(PaperScenarioConfig(n_anchors=anchors), rng=np.random.default_rng(0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ekf = HybridMapper(ds.info).front.ekf
    anchor_ids = np.asarray(ds.info.anchor_ids)
    steps = iter(list(ds.steps()))

    def target():
        s = next(steps)
        a = np.isin(s.landmark_ids, anchor_ids)
        ekf.predict(np.asarray(s.odometry, float), np.asarray(s.odometry_cov))
        if a.any():
            ekf.update(s.index, np.asarray(s.landmark_ids)[a], s.z[a], s.z_cov[a])

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        benchmark.pedantic(target, rounds=min(300, ds.n_steps), iterations=1)
    assert ekf.n_updates > 0 and np.all(np.isfinite(ekf.pose_mean))
