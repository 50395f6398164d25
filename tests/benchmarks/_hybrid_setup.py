"""Shared set-up of the hybrid step benchmarks."""

from __future__ import annotations

import warnings

import numpy as np

from compare.data.simulate import ScalingConfig, scaling_scenario
from hybrid.mapper import HybridConfig, HybridMapper


def dense_dataset(n_seen: int):
    """A small square with a long-range sensor, so that ~n_seen landmarks are seen per step."""
    side = 12.0  # ranges up to 17 m = 34 map cells, as in a long-range sensor
    return scaling_scenario(ScalingConfig(n_landmarks=int(n_seen * 1.05) + 9, side=side,
                                          boundary_margin=0.0, max_range=side * 1.42,
                                          min_range=0.0, trajectory="circle",
                                          n_steps=3, n_anchors=9),
                            rng=np.random.default_rng(1))


def second_step(ds, cfg: HybridConfig):
    """``(setup, target)`` for ``benchmark.pedantic``: a fresh mapper after step 0, timed on
    step 1 (the first step with mapped landmarks to update)."""
    def setup():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = HybridMapper(ds.info, cfg)
            m.step(ds.step(0))
        return (m, ds.step(1)), {}

    def target(m, step):
        m.step(step)
        return m

    return setup, target
