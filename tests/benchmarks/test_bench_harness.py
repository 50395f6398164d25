"""Cost of the dead-reckoning baseline and of the harness's own bookkeeping.

Run the timing pass with
``pytest tests/benchmarks/test_bench_harness.py --benchmark-enable -m benchmark``.

* ``dead_reckoning_paper``: the whole paper scenario (1,006 steps) through
  ``DeadReckoning`` (the per-step floor every other method is compared with).
* ``landmark_accuracy_100k``: :func:`compare.core.metrics.landmark_accuracy` of 100,000
  Gaussian estimates against the truth (what the harness does at the end of a run).
* ``harness_overhead_paper``: :func:`compare.run.runner.run_method` with dead reckoning
  on the paper scenario, checkpoints every 10 steps: the recording, metrics and arrays
  around the timed ``step`` calls.
"""

from __future__ import annotations

import numpy as np
import pytest

from baselines.dead_reckoning import DeadReckoning
from compare.core.metrics import landmark_accuracy
from compare.data.simulate import paper_scenario
from compare.run.runner import run_method
from hybrid.contract import LandmarkEstimates


@pytest.fixture(scope="module")
def paper():
    return paper_scenario(rng=np.random.default_rng(0))


def _dr_run(ds):
    m = DeadReckoning(ds.info)
    for s in ds.steps():
        m.step(s)
    return m.landmarks()


@pytest.mark.benchmark
def test_bench_dead_reckoning_paper(benchmark, paper):
    est = benchmark.pedantic(_dr_run, args=(paper,), rounds=3, iterations=1)
    assert len(est) == len(paper.landmark_ids) - 1  # the known anchor is not estimated
    benchmark.extra_info["steps"] = paper.n_steps


@pytest.mark.benchmark
def test_bench_landmark_accuracy_100k(benchmark):
    rng = np.random.default_rng(1)
    n = 100_000
    truth = rng.uniform(0, 100, (n, 2))
    A = rng.normal(size=(n, 2, 2)) * 0.1
    est = LandmarkEstimates(ids=np.arange(n, dtype=np.int64),
                            mean=truth + rng.normal(size=(n, 2)) * 0.1,
                            cov=A @ np.swapaxes(A, 1, 2) + 1e-4 * np.eye(2))
    out = benchmark.pedantic(landmark_accuracy, args=(est, np.arange(n), truth),
                             rounds=3, iterations=1)
    assert out["lm_n"] == n and np.isfinite(out["lm_nees_mean"])


@pytest.mark.benchmark
def test_bench_harness_overhead_paper(benchmark, paper):
    res = benchmark.pedantic(run_method, args=("dead_reckoning", paper),
                             kwargs={"record_every": 10}, rounds=2, iterations=1)
    step_s = res.metrics["step_total_s"]
    benchmark.extra_info["step_total_s"] = step_s
    benchmark.extra_info["wall_s"] = res.metrics["wall_s"]
    assert res.metrics["n_steps"] == paper.n_steps
