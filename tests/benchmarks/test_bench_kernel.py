"""The hot path of the hybrid step: the Psi lattice kernel (numba vs numpy) and per sighting.

``test_bench_cell_probs``: :func:`hybrid.bivariate.cell_probs` on the lattices of one
sighting (D = 9 candidates, 5 x 5 nodes per column) times the heading kernels, both
implementations; ``extra_info["ns_per_node"]``. ``test_bench_per_sighting``: one
:class:`~hybrid.mapper.HybridMapper` step in which ~100 landmarks are all updated, with
one and with seven heading kernels; ``extra_info["us_per_sighting"]``. The numba kernel
is called once before timing (its first call loads or compiles the cached machine code).
"""

from __future__ import annotations

import numpy as np
import pytest

from hybrid import bivariate as bv
from hybrid.frontend import DiscretisationConfig
from hybrid.mapper import HybridConfig
from hybrid.obsmodel import ObsModelOptions
from tests.benchmarks._hybrid_setup import dense_dataset, second_step

pytestmark = pytest.mark.benchmark

KERNELS = ["numpy"] + (["numba"] if bv.numba_available() else [])


def _sighting_lattices(n_units: int):
    """Column lattices like the fast model's: error sd 0.1-0.3 cells, 0.5 m cells."""
    rng = np.random.default_rng(0)
    w = 0.5
    rx, ry = rng.integers(0, 3, (2, n_units))
    X = ((np.arange(5) - 1)[None, :] - rx[:, None]) * w
    Y = ((np.arange(5) - 1)[None, :] - ry[:, None]) * w
    mx, my = rng.normal(0.0, 0.1, (2, n_units))
    sx, sy = rng.uniform(0.05, 0.15, (2, n_units))
    r = rng.uniform(-0.6, 0.6, n_units)
    return X, Y, mx, my, sx, sy, r, np.sqrt((1 - r) * (1 + r)), w, w


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("heading_kernels", [1, 7])
def test_bench_cell_probs(benchmark, kernel, heading_kernels):
    args = _sighting_lattices(9 * heading_kernels)
    ref = bv.cell_probs(*args, kernel="numpy")
    got = bv.cell_probs(*args, kernel=kernel)              # warm-up (JIT / cache load)
    assert np.abs(got - ref).max() <= 1e-12
    benchmark.pedantic(bv.cell_probs, args=args, kwargs=dict(kernel=kernel), rounds=20,
                       iterations=5, warmup_rounds=1)
    if benchmark.stats is not None:
        benchmark.extra_info["ns_per_node"] = benchmark.stats.stats.median / (
            args[0].shape[0] * 25) * 1e9


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("heading_kernels", [1, 7])
def test_bench_per_sighting(benchmark, monkeypatch, kernel, heading_kernels):
    monkeypatch.setattr(bv, "KERNEL", kernel)
    setup, target = second_step(dense_dataset(100), HybridConfig(
        discretisation=DiscretisationConfig(
            obs_model=ObsModelOptions(heading_kernels=heading_kernels))))
    m, st = setup()[0]
    target(m, st)                                          # warm-up (JIT / cache load)
    m = benchmark.pedantic(target, setup=setup, rounds=7, iterations=1)
    s = m.stats()
    n = int(s["updates_accepted"] + s["updates_rejected_gate"])
    assert n >= 80
    if benchmark.stats is not None:
        benchmark.extra_info["sightings"] = n
        benchmark.extra_info["us_per_sighting"] = benchmark.stats.stats.median / n * 1e6
