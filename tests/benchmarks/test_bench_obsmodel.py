"""Cost of the observation models ``A^(k)`` for n components at once (eq. 8).

Typical reliable-sensor geometry: 20 x 20 pose/map grid over [0, 10]^2, 5 x 5
candidate blocks, position sd 0.2, heading sd 0.02 rad, range sd 0.05, bearing
sd 1 degree. ``extra_info["us_per_component"]`` is the mean time per component.
"""

from __future__ import annotations

import numpy as np
import pytest

from hybrid.belief import pose_belief
from hybrid.cells import candidate_blocks
from hybrid.data import Grid
from hybrid.obsmodel import ObsModelOptions, observation_models_faithful, observation_models_fast

GRID = Grid(0.0, 0.0, 10.0, 10.0, 20, 20)
MU = np.array([5.0, 5.0, 0.3])
P = np.array([[0.04, 0.01, 0.0012], [0.01, 0.04, -0.0006], [0.0012, -0.0006, 0.02 ** 2]])
R = np.diag([0.05 ** 2, np.deg2rad(1.0) ** 2])


def _problem(n):
    xy = np.random.default_rng(n).uniform(0.5, 9.5, (n, 2))
    cand, _ = candidate_blocks(GRID, xy, 2)
    return cand, np.broadcast_to(R, (n, 2, 2))


def _record(benchmark, n):
    if benchmark.stats is not None:
        benchmark.extra_info["us_per_component"] = benchmark.stats.stats.mean / n * 1e6


@pytest.mark.benchmark
@pytest.mark.parametrize("geometry,n", [("block", 100), ("block", 1000), ("block", 10000),
                                        ("column", 100), ("column", 1000)])
def test_bench_fast(benchmark, geometry, n):
    cand, Rn = _problem(n)
    om = benchmark.pedantic(observation_models_fast,
                            args=(GRID, MU, P, cand, Rn, ObsModelOptions(geometry=geometry)),
                            rounds=3, iterations=1)
    assert om.A.shape == (n, 26, 25)
    _record(benchmark, n)


@pytest.mark.benchmark
@pytest.mark.parametrize("geometry,n", [("block", 100), ("block", 1000), ("column", 100),
                                        ("column", 1000)])
def test_bench_faithful(benchmark, geometry, n):
    cand, Rn = _problem(n)
    b = pose_belief(MU[:2], P[:2, :2], GRID, min_mass=1e-4)
    om = benchmark.pedantic(observation_models_faithful,
                            args=(GRID, MU, P, b, cand, Rn, ObsModelOptions(geometry=geometry)),
                            rounds=3, iterations=1)
    assert om.A.shape == (n, 26, 25)
    benchmark.extra_info["pose_cells"] = int(b.cells.size)
    _record(benchmark, n)
