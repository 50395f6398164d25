"""Assumption A1 in practice (design 2.11, issue 6/9 section 5).

The diagonal of ``A^(k)`` exceeds 0.5 only if the projected point's error is small
against the map cell. The front end diagnoses violations (warning naming the
landmark, the typical diagonal reached and the dominant error source; per-run
fractions in ``stats()``), and ``map_cell="auto"`` chooses the cell from the
sensor model so that A1 holds at a typical range.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from baselines.discrete_bayes import DiscreteBayesMapper
from compare.data.simulate import PaperScenarioConfig, paper_scenario
from hybrid.data import Grid
from hybrid.frontend import DiscretisationConfig, ReliableSensorWarning, grid_with_cell
from hybrid.mapper import HybridConfig, HybridMapper
from hybrid.models import range_bearing
from hybrid.obsmodel import a1_cell_size


def _mc_diagonal(w, r, angle, zc, n, rng):
    """Monte Carlo of the generative process: P(projected point in the landmark's cell).

    Exact pose at the origin (heading 0), landmark uniform in the cell of side ``w``
    centred at range ``r`` and bearing ``angle``, ``z = h(x, l) + N(0, zc)``, projected
    from the (exact) pose.
    """
    c = r * np.array([math.cos(angle), math.sin(angle)])
    lm = c + rng.uniform(-0.5 * w, 0.5 * w, size=(n, 2))
    z = range_bearing(np.zeros(3), lm) + rng.multivariate_normal(np.zeros(2), zc, size=n)
    p = z[:, :1] * np.stack([np.cos(z[:, 1]), np.sin(z[:, 1])], axis=1)
    return float(np.mean(np.all(np.abs(p - c) < 0.5 * w, axis=1)))


@pytest.mark.parametrize("sr, sb_deg, r", [(0.1, 1.0, 3.0), (0.3, 3.0, 4.5), (0.632, 11.5, 10.0)])
def test_a1_cell_size_reaches_its_target_against_monte_carlo(sr, sb_deg, r):
    """At the returned cell the diagonal is the target (0.6) for the generative process.

    2e5 draws per geometry (binomial standard error 0.0011); bound 0.01 = the model's
    own far-field accuracy (module docstring of hybrid.obsmodel, 0.008) plus 1.5 SE.
    """
    zc = np.diag([sr ** 2, math.radians(sb_deg) ** 2])
    w = a1_cell_size(r, zc, target=0.6)
    rng = np.random.default_rng(11)
    mc = min(_mc_diagonal(w, r, a, zc, 200_000, rng) for a in (0.0, 0.25 * math.pi))
    assert mc == pytest.approx(0.6, abs=0.01), (w, mc)
    # monotone: a smaller cell violates the target, a larger one exceeds it
    assert _mc_diagonal(0.8 * w, r, 0.0, zc, 200_000, rng) < 0.6
    assert a1_cell_size(r, zc, target=0.7) > w


def test_a1_cell_size_grows_with_noise_range_and_pose_uncertainty():
    zc = np.diag([0.1 ** 2, math.radians(1.0) ** 2])
    base = a1_cell_size(3.0, zc)
    assert a1_cell_size(6.0, zc) > base
    assert a1_cell_size(3.0, 9.0 * zc) > base
    assert a1_cell_size(3.0, zc, np.diag([0.04, 0.04, 1e-4])) > base
    with pytest.raises(ValueError):
        a1_cell_size(0.0, zc)
    with pytest.raises(ValueError):
        a1_cell_size(3.0, zc, target=0.5)


def test_grid_with_cell_and_config_validation():
    g = grid_with_cell(Grid(0.0, 0.0, 10.0, 10.0, 20, 20), 1.2)
    assert (g.nx, g.ny) == (8, 8) and g.cell_size[0] >= 1.2
    with pytest.raises(ValueError, match="map_cell"):
        DiscretisationConfig(map_cell="big")
    with pytest.raises(ValueError, match="map_cell"):
        DiscretisationConfig(map_cell=-1.0)
    with pytest.raises(ValueError, match="not both"):
        DiscretisationConfig(map_cell=1.0, map_refine=2)
    with pytest.raises(ValueError, match="auto_diagonal"):
        DiscretisationConfig(map_cell="auto", auto_diagonal=0.5)


@pytest.fixture(scope="module")
def noisy():
    """The paper scenario (K = 3) with three times its sensor noise: 0.3 m, 3 degrees."""
    cfg = PaperScenarioConfig(n_anchors=3, sigma_range=0.3, sigma_bearing=math.radians(3.0))
    return paper_scenario(cfg, rng=np.random.default_rng(0))


def _run(ds, mapper):
    for step in ds.steps():
        mapper.step(step)
    est = mapper.landmarks()
    truth = ds.true_landmark(est.ids)
    return est.cells.prob_of_cell(est.cells.grid.cell_index(truth)), mapper.stats()


@pytest.mark.slow
def test_noisy_sensor_default_cell_fails_a1_and_says_why(noisy):
    """Measured: every update rejected, P(true cell) 0.11-0.17 (uniform over 9 cells)."""
    m = HybridMapper(noisy.info)
    with pytest.warns(ReliableSensorWarning,
                      match=r"landmark \d+: assumption A1 fails .*typical smallest diagonal"
                            r".* largest: range noise.*map_cell='auto'"):
        p, st = _run(noisy, m)
    assert st["gate_rejected_frac"] > 0.99
    assert st["a1_violated_frac"] > 0.99 and st["a1_min_diagonal_mean"] < 0.45
    assert st["a1_failing_landmarks"] == len(p)
    assert np.max(p) < 0.25


@pytest.mark.slow
def test_noisy_sensor_auto_cell_converges(noisy):
    """``map_cell="auto"`` (typical range 4.5 m: 1.0 m cells) converges where 0.5 m does not.

    Measured (seed 0): no update rejected, P(true cell) 0.90-1.00 for all 10 landmarks
    (seed 1: 0.84-1.00).
    """
    cfg = HybridConfig(discretisation=DiscretisationConfig(map_cell="auto"))
    m = HybridMapper(noisy.info, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ReliableSensorWarning)
        p, st = _run(noisy, m)
    zc = np.diag([0.3 ** 2, math.radians(3.0) ** 2])
    assert m.front.auto_cell == pytest.approx(a1_cell_size(4.5, zc, _first_cov(noisy)),
                                              rel=1e-3)
    assert st["map_cell"] >= m.front.auto_cell
    assert st["gate_rejected_frac"] < 0.05
    assert np.median(p) >= 0.95
    assert np.mean(p >= 0.9) >= 0.8, p

@pytest.mark.slow
def test_discrete_bayes_reports_the_same_a1_fractions(noisy):
    """Same front end, same models: the counterpart's A1 counters equal the hybrid's."""
    ds = noisy.truncated(300)
    a, b = HybridMapper(ds.info), DiscreteBayesMapper(ds.info)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ReliableSensorWarning)
        for step in ds.steps():
            a.step(step)
            b.step(step)
    sa, sb = a.stats(), b.stats()
    for k in ("a1_violated_frac", "a1_min_diagonal_mean", "a1_failing_landmarks", "map_cell"):
        assert sa[k] == sb[k], k
    assert sa["a1_violated_frac"] == pytest.approx(sa["gate_rejected_frac"])


def _first_cov(ds):
    """The EKF pose covariance at the first step measuring a mapped landmark."""
    from hybrid.localization import AnchorEKF
    ekf = AnchorEKF(ds.info)
    for s in ds.steps():
        ekf.predict(s.odometry, s.odometry_cov)
        a = np.isin(s.landmark_ids, ds.anchor_ids)
        if a.any():
            ekf.update(s.index, s.landmark_ids[a], s.z[a], s.z_cov[a])
        if (~a).any():
            return ekf.pose_cov
    raise AssertionError("no mapped landmark measured")
