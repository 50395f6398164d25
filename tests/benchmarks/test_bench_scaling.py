"""Per-step cost on the fair scaling family, once the map is full.

Run the timing pass with
``pytest tests/benchmarks/test_bench_scaling.py --benchmark-enable -m benchmark``
(CI runs ``-m "benchmark and not slow"``: only M = 100; drop ``not slow`` for M = 300
and 1,000).

Each benchmark builds one member of the ``coverage`` family (M mapped landmarks at 0.1
per m^2, anchors known a priori on the lane lattice, a lawnmower driven 1.25 times),
feeds a mapper the steps up to the first step of the "map full" window (the steps after
the last landmark entered the map, :func:`compare.core.evaluate.full_map_window`, the same
window as the harness's ``step_median_full_us``) without timing them, and then times
one ``step`` per round over that window: the per-step cost with all M components in
the map. The mapper is built as the harness builds it (comparison defaults, the
harness's mapper seed), so the benchmark and ``splam scale`` time the same thing.
"""

from __future__ import annotations

import numpy as np
import pytest

from compare.core.evaluate import full_map_window
from compare.core.methods import COMPARISON_DEFAULTS, build_config, mapper_rng, resolve_method
from compare.data.simulate import map_growth, scaling_family, scaling_scenario

pytestmark = pytest.mark.benchmark(group="scaling-coverage-map-full")

SEED = 0
#: Rounds (steps) timed at most per benchmark.
MAX_ROUNDS = 60


def _full_map_bench(benchmark, method: str, size: int) -> None:
    ds = scaling_scenario(scaling_family("coverage", size), rng=np.random.default_rng(SEED))
    n_in_map, n_seen = map_growth(ds)
    start = full_map_window(n_in_map, ds.n_steps)
    rounds = min(MAX_ROUNDS, ds.n_steps - start)
    assert rounds >= 10, f"map-full window of {rounds} steps at M = {size}"
    cls = resolve_method(method)
    mapper = cls(ds.info, build_config(cls, COMPARISON_DEFAULTS.get(method, {})),
                 rng=mapper_rng(SEED))
    for step in ds.steps(0, start):
        mapper.step(step)
    it = ds.steps(start, start + rounds)
    benchmark.pedantic(lambda: mapper.step(next(it)), rounds=rounds, iterations=1)
    benchmark.extra_info.update(
        M=size, n_steps=ds.n_steps, full_from_step=start,
        seen_per_step=float(n_seen[start:start + rounds].mean()))
    assert n_in_map[start - 1] == size  # every mapped landmark is in the map
    est = mapper.landmark_means()
    assert len(est) >= size and np.all(np.isfinite(est.mean))


@pytest.mark.parametrize("method", ["hybrid", "ekf_slam", "isam2"])
def test_bench_coverage_step_map_full_100(benchmark, method):
    _full_map_bench(benchmark, method, 100)


@pytest.mark.slow
@pytest.mark.parametrize("size", [300, 1000])
@pytest.mark.parametrize("method", ["hybrid", "ekf_slam", "isam2"])
def test_bench_coverage_step_map_full(benchmark, method, size):
    _full_map_bench(benchmark, method, size)
