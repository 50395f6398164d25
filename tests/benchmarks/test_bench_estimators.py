"""Timings of the frequentist estimators: one step's update and E1's batched solve.

Run the timing pass with
``pytest tests/benchmarks/test_bench_estimators.py --benchmark-enable``.

* ``update``: one step's observations of ``n`` components (D states plus an "other"
  symbol), gate on, for E1 (running averages, eqs. 11-12) and E2 (one projected
  stochastic-approximation step).
* ``update_vs_M``: 100 observed components out of M = 1,000 or 100,000 activated: the cost
  does not depend on M.
* ``estimate_e1``: the simplex-constrained least-squares solve (eq. 10) for 1,000 components
  whose running averages changed (solved to a duality gap of 1e-10).
"""

from __future__ import annotations

import numpy as np
import pytest

from hybrid.estimators import DiscreteComponentEstimator, EstimatorConfig, UpdateStatus
from tests.test_estimators import random_models, sample_symbols, targets


def _setup(name: str, D: int, n_obs: int, M: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    e = DiscreteComponentEstimator(D, D + 1, EstimatorConfig(estimator=name))
    e.add_components(np.full(M, D), np.full(M, D + 1))
    idx = np.sort(rng.choice(M, size=n_obs, replace=False))
    A = random_models(rng, n_obs, D + 1, D)
    s = sample_symbols(rng, A, targets(rng, n_obs // 2, D))
    return e, idx, A, s


@pytest.mark.benchmark(group="estimator-update")
@pytest.mark.parametrize("name", ["E1", "E2"])
@pytest.mark.parametrize("D", [9, 25])
@pytest.mark.parametrize("n_obs", [100, 1_000, 10_000])
def test_bench_update(benchmark, name, D, n_obs):
    e, idx, A, s = _setup(name, D, n_obs, M=n_obs)
    status = benchmark(e.update, idx, A, s)
    assert np.all(status == UpdateStatus.ACCEPTED)


@pytest.mark.benchmark(group="estimator-update-vs-M")
@pytest.mark.parametrize("name", ["E1", "E2"])
@pytest.mark.parametrize("M", [1_000, 100_000])
def test_bench_update_vs_M(benchmark, name, M):
    e, idx, A, s = _setup(name, 9, 100, M=M)
    status = benchmark(e.update, idx, A, s)
    assert np.all(status == UpdateStatus.ACCEPTED)


@pytest.mark.benchmark(group="estimator-e1-solve")
@pytest.mark.parametrize("D", [9, 25])
def test_bench_estimate_e1(benchmark, D):
    n = 1_000
    e, idx, A, s = _setup("E1", D, n, M=n)
    rng = np.random.default_rng(1)
    pstar = targets(rng, n // 2, D)
    for _ in range(20):  # realistic running averages: 20 accepted observations each
        A = random_models(rng, n, D + 1, D)
        e.update(idx, A, sample_symbols(rng, A, pstar))

    def dirty():  # a fresh observation per round so that estimate() has to solve
        A = random_models(rng, n, D + 1, D)
        e.update(idx, A, sample_symbols(rng, A, pstar))
        return (), {}

    P = benchmark.pedantic(e.estimate, setup=dirty, rounds=5, iterations=1)
    assert P.shape == (n, D)
    assert e.last_solve.indices.size == n and e.last_solve.info.all_converged
