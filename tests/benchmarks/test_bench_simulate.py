"""Generation time of simulated datasets (trajectory, visibility, noise, validation).

Run the timing pass with
``pytest tests/benchmarks/test_bench_simulate.py --benchmark-enable -m benchmark``
(add ``-m "benchmark"`` without ``not slow`` to include the coverage-family run).

* ``scaling_100k_density``: 100,000 landmarks in the reference 100 m x 100 m domain,
  one lawnmower pass (about 1,590 steps, 1.7 million measurements).
* ``scaling_100k_coverage``: 100,000 landmarks at 0.1 per m^2 (a 1 km x 1 km domain),
  the coverage family's lawnmower driven 1.25 times, anchors on the lane lattice.
* ``paper``: the paper's section 3 scenario (1,006 steps, 13 landmarks).
"""

from __future__ import annotations

import numpy as np
import pytest

from compare.data.simulate import paper_scenario, scaling_family, scaling_scenario


def _fresh_rng():
    return (), {"rng": np.random.default_rng(2026)}


@pytest.mark.benchmark
def test_bench_scaling_100k_density(benchmark):
    cfg = scaling_family("density", 100_000)
    ds = benchmark.pedantic(scaling_scenario, args=(cfg,),
                            kwargs={"rng": np.random.default_rng(2026)}, rounds=1,
                            iterations=1)
    assert ds.meta["n_mapped"] == 100_000  # the anchors come on top
    assert ds.n_measurements > 1_000_000


@pytest.mark.benchmark
@pytest.mark.slow
def test_bench_scaling_100k_coverage(benchmark):
    cfg = scaling_family("coverage", 100_000)
    ds = benchmark.pedantic(scaling_scenario, args=(cfg,),
                            kwargs={"rng": np.random.default_rng(2026)}, rounds=1,
                            iterations=1)
    assert ds.meta["n_mapped"] == 100_000
    assert cfg.side == 1000.0 and ds.n_steps > 100_000


@pytest.mark.benchmark
def test_bench_paper_scenario(benchmark):
    ds = benchmark.pedantic(lambda rng: paper_scenario(rng=rng), setup=_fresh_rng, rounds=5,
                            iterations=1)
    assert ds.n_steps == 1006
