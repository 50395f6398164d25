"""Timings of the GTSAM baselines: iSAM2 steps, estimate queries, batch LM on Victoria Park.

Run the timing pass with ``pytest tests/benchmarks/test_bench_gtsam.py --benchmark-enable``.

The estimate-query benchmarks show why :class:`~baselines.gtsam_smoothers.ISAM2Mapper` only
queries the newest pose per step: right after an ``update`` (the setup of every round),
``calculateEstimatePose2(X(t))`` back-substitutes only the cliques whose delta changed and
retracts one variable, while ``calculateEstimate()`` retracts and copies every variable, so
its cost grows linearly with the graph.
"""

from __future__ import annotations

import dataclasses
import warnings

import gtsam
import numpy as np
import pytest

from baselines.gtsam_smoothers import (
    BatchConfig,
    BatchMapper,
    ConvergenceWarning,
    ISAM2Config,
    ISAM2Mapper,
    pose_key,
)
from compare.data.datasets import victoria_park
from compare.data.simulate import PaperScenarioConfig, paper_scenario

#: (scenario, steps): the paper scenario (13 landmarks seen over and over: a loopy graph)
#: and its odometry alone (a chain, where the update cost stays constant)
QUERY_CASES = (("paper", 300), ("paper", 1000), ("chain", 1000), ("chain", 5000))
_CACHE: dict = {}


def _paper(n_steps: int):
    key = ("paper", n_steps)
    if key not in _CACHE:
        _CACHE[key] = paper_scenario(PaperScenarioConfig(n_anchors=3, n_steps=n_steps),
                                     rng=np.random.default_rng(0))
    return _CACHE[key]


def _chain(n_steps: int):
    ds = _paper(n_steps)
    T, d = ds.n_steps, ds.sensor.dim
    return dataclasses.replace(ds, meas_offsets=np.zeros(T + 1, np.int64),
                               meas_ids=np.zeros(0, np.int64), meas_z=np.zeros((0, d)),
                               meas_cov=np.zeros((0, d, d)))


class _Grower:
    """An iSAM2 built by the mapper, then extended by one odometry factor per round (raw
    gtsam calls, so that no estimate query refreshes the deltas before the timed one)."""

    def __init__(self, kind: str, n_steps: int) -> None:
        ds = _paper(n_steps) if kind == "paper" else _chain(n_steps)
        m = ISAM2Mapper(ds.info, ISAM2Config(pose_covariance=False, landmark_covariance=False))
        for s in ds.steps():
            m.step(s)
        self.isam = m.isam
        self.t = m.n_steps
        self.last = self.isam.calculateEstimatePose2(pose_key(self.t))
        self.noise = gtsam.noiseModel.Diagonal.Sigmas([0.01, 0.01, 0.001])
        self.u = gtsam.Pose2(0.1, 0.0, 0.02)

    def setup(self):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        g.add(gtsam.BetweenFactorPose2(pose_key(self.t), pose_key(self.t + 1), self.u,
                                       self.noise))
        self.last = self.last.compose(self.u)
        v.insert(pose_key(self.t + 1), self.last)
        self.isam.update(g, v)
        self.t += 1
        return (), {}


def _grower(kind: str, n_steps: int) -> _Grower:
    key = ("grower", kind, n_steps)
    if key not in _CACHE:
        _CACHE[key] = _Grower(kind, n_steps)
    return _CACHE[key]


@pytest.mark.benchmark
def test_bench_isam2_paper_run(benchmark):
    """Whole paper scenario (K = 3, 300 steps): construction + every step."""
    ds = _paper(300)

    def go():
        m = ISAM2Mapper(ds.info, ISAM2Config(pose_covariance=False, landmark_covariance=False))
        for s in ds.steps():
            m.step(s)
        return m

    m = benchmark.pedantic(go, rounds=3, iterations=1)
    benchmark.extra_info["steps"] = ds.n_steps
    assert m.n_steps == ds.n_steps


@pytest.mark.benchmark
def test_bench_isam2_step(benchmark):
    """20 steps (300..319) of the paper scenario after 300 steps; divide by 20 per step."""
    ds = _paper(320)
    state = {}

    def setup():
        m = ISAM2Mapper(ds.info, ISAM2Config(pose_covariance=False, landmark_covariance=False))
        for s in ds.steps(0, 300):
            m.step(s)
        state["m"] = m
        return (), {}

    def go():
        m = state["m"]
        for s in ds.steps(300, 320):
            m.step(s)

    benchmark.pedantic(go, setup=setup, rounds=3, iterations=1)
    benchmark.extra_info["steps_per_round"] = 20
    assert state["m"].n_steps == 320


@pytest.mark.benchmark
@pytest.mark.parametrize(("kind", "n_steps"), QUERY_CASES)
def test_bench_query_newest_pose(benchmark, kind, n_steps):
    """``calculateEstimatePose2(X(t))`` right after an update that added pose t."""
    g = _grower(kind, n_steps)
    p = benchmark.pedantic(lambda: g.isam.calculateEstimatePose2(pose_key(g.t)),
                           setup=g.setup, rounds=20, iterations=1)
    assert np.isfinite(p.x())


@pytest.mark.benchmark
@pytest.mark.parametrize(("kind", "n_steps"), QUERY_CASES)
def test_bench_query_all_variables(benchmark, kind, n_steps):
    """``calculateEstimate()`` (every variable) right after an update that added pose t."""
    g = _grower(kind, n_steps)
    v = benchmark.pedantic(g.isam.calculateEstimate, setup=g.setup, rounds=20, iterations=1)
    benchmark.extra_info["variables"] = int(v.size())
    assert v.exists(pose_key(g.t))


@pytest.mark.benchmark
@pytest.mark.parametrize(("kind", "n_steps"), QUERY_CASES)
def test_bench_update_one_odometry_factor(benchmark, kind, n_steps):
    """For scale: the update that adds one pose (then its newest-pose query, untimed)."""
    g = _grower(kind, n_steps)

    def setup():
        g.isam.calculateEstimatePose2(pose_key(g.t))  # deltas fresh before the timed update
        return (), {}

    t0 = g.t
    benchmark.pedantic(lambda: g.setup(), setup=setup, rounds=20, iterations=1)
    # each timed update added one pose, tied to the one before by the odometry ``u`` only:
    # the estimates of the new poses are finite and compose to ``u`` (to well within the
    # noise, 0.01 m / 0.001 rad)
    assert g.t > t0
    prev = g.isam.calculateEstimatePose2(pose_key(t0))
    for t in range(t0 + 1, g.t + 1):
        p = g.isam.calculateEstimatePose2(pose_key(t))
        assert np.all(np.isfinite([p.x(), p.y(), p.theta()]))
        d = prev.between(p)
        np.testing.assert_allclose([d.x(), d.y(), d.theta()], [g.u.x(), g.u.y(), g.u.theta()],
                                   atol=1e-3)
        prev = p


@pytest.fixture(scope="module")
def victoria():
    return victoria_park()


@pytest.mark.benchmark
def test_bench_batch_victoria_full_10_iterations(benchmark, victoria):
    """Ten LM iterations on the whole of Victoria Park (6968 steps) from dead reckoning:
    the cost of one full-graph iteration is a tenth. (LM from dead reckoning needs all 100
    default iterations here and still stalls; the default start, iSAM2's estimate, converges
    in 3 iterations.)"""
    ds = victoria
    cfg = BatchConfig(init="dead_reckoning", max_iterations=10, pose_covariance=False,
                      landmark_covariance=False)
    m = BatchMapper(ds.info, cfg)
    for s in ds.steps():
        m.step(s)

    def go():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            m.finish()

    benchmark.pedantic(go, rounds=1, iterations=1)
    benchmark.extra_info.update(m.stats())
    assert m.stats()["lm_final_error"] < m.stats()["lm_initial_error"]


@pytest.mark.benchmark
def test_bench_batch_victoria_prefix(benchmark, victoria):
    """LM to convergence on the first 1000 steps of Victoria Park from dead reckoning."""
    ds = victoria.truncated(1000)
    m = BatchMapper(ds.info, BatchConfig(init="dead_reckoning", pose_covariance=False,
                                         landmark_covariance=False))
    for s in ds.steps():
        m.step(s)
    benchmark.pedantic(m.finish, rounds=1, iterations=1)
    benchmark.extra_info.update(m.stats())
    assert m.stats()["lm_converged"] == 1.0
