"""Load time of the real datasets (parse, validate, build the Dataset)."""

from __future__ import annotations

import pytest

from compare.data.datasets import plaza, victoria_park


@pytest.mark.benchmark
def test_bench_victoria_park(benchmark):
    ds = benchmark.pedantic(victoria_park, rounds=3, iterations=1)
    assert ds.n_measurements == 3640


@pytest.mark.benchmark
@pytest.mark.parametrize("which", [1, 2])
def test_bench_plaza(benchmark, which):
    ds = benchmark.pedantic(plaza, args=(which,), rounds=3, iterations=1)
    assert len(ds.landmark_ids) == 4
