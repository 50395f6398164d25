"""Timing of EKF-SLAM updates against the state size, and of FastSLAM / EKF-SLAM steps on
the paper scenario. Run with ``pytest tests/benchmarks/test_bench_ekf_fastslam.py
--benchmark-enable``; CI runs them once with benchmarking disabled."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.ekf_slam import EKFSLAM
from baselines.fastslam import FastSLAM, FastSLAMConfig
from hybrid.data import DatasetInfo, Grid, SensorKind, Step
from hybrid.models import range_bearing

pytestmark = pytest.mark.benchmark


def _filled_ekf(n_landmarks: int, per_step: int = 200) -> tuple[EKFSLAM, np.ndarray]:
    """An EKF-SLAM whose state holds ``n_landmarks`` landmarks (all correlated)."""
    rng = np.random.default_rng(0)
    side = 50.0
    lms = rng.uniform(-side, side, (n_landmarks, 2))
    info = DatasetInfo(sensor=SensorKind.RANGE_BEARING, initial_pose=np.zeros(3),
                       initial_cov=np.diag([1e-4, 1e-4, 1e-6]),
                       landmark_ids=np.arange(n_landmarks, dtype=np.int64),
                       anchor_ids=np.zeros(0, dtype=np.int64), anchor_positions=None,
                       domain=Grid(-side, -side, side, side, 10, 10))
    f = EKFSLAM(info)
    Q = np.diag([1e-4, 1e-4, 1e-5])
    R = np.diag([0.01, 1e-4])
    for t, a in enumerate(range(0, n_landmarks, per_step)):
        ids = np.arange(a, min(a + per_step, n_landmarks))
        z = range_bearing(f.pose().mean, lms[ids])
        f.step(Step(t, np.zeros(3), Q, ids, z, np.broadcast_to(R, (ids.size, 2, 2)).copy()))
    assert f.stats()["landmarks"] == n_landmarks
    return f, lms


@pytest.mark.parametrize("n_landmarks", [100, 1000, 2000])
def test_bench_ekf_update(benchmark, n_landmarks):
    """One step = prediction + one range-bearing update of a landmark already in the state."""
    f, lms = _filled_ekf(n_landmarks)
    Q = np.diag([1e-4, 1e-4, 1e-5])
    R = np.diag([0.01, 1e-4])[None]
    lid = n_landmarks // 2
    z = range_bearing(f.pose().mean, lms[lid])[None]
    step = Step(10_000, np.zeros(3), Q, np.array([lid]), z, R)
    rounds = {100: 200, 1000: 40, 2000: 20}[n_landmarks]
    benchmark.extra_info["state_dim"] = f.state_dim
    benchmark.pedantic(f.step, args=(step,), rounds=rounds, iterations=1, warmup_rounds=1)
    P = f.full_covariance()
    assert np.all(np.isfinite(P))


@pytest.fixture(scope="module")
def paper():
    from compare.data.simulate import PaperScenarioConfig, paper_scenario

    return paper_scenario(PaperScenarioConfig(n_anchors=3), rng=np.random.default_rng(0))


def _bench_stream(benchmark, mapper, ds, start=100, rounds=300):
    for step in ds.steps(0, start):
        mapper.step(step)
    it = ds.steps(start, start + rounds + 1)
    benchmark.pedantic(lambda: mapper.step(next(it)), rounds=rounds, iterations=1)
    assert np.all(np.isfinite(mapper.pose().mean))


def test_bench_fastslam_step_paper(benchmark, paper):
    """FastSLAM 1.0, 100 particles, paper scenario (K = 3, 13 landmarks)."""
    f = FastSLAM(paper.info, FastSLAMConfig(n_particles=100), rng=np.random.default_rng(0))
    _bench_stream(benchmark, f, paper)


def test_bench_ekf_step_paper(benchmark, paper):
    """EKF-SLAM on the same data, for comparison."""
    _bench_stream(benchmark, EKFSLAM(paper.info), paper)
