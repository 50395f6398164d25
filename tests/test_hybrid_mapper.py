"""HybridMapper end to end on the paper scenario, and its Bayesian counterpart.

Issue 3's acceptance checks: with K = 3 spread-out anchors every mapped
landmark ends within half a cell of the truth (probability-weighted mean) and
in its true cell (argmax) when at least a quarter cell from a cell boundary;
with K = 1 (the paper's set-up) the observability diagnostic fires and the
gate rejects more updates as the belief spreads; gate on and off both converge.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from baselines.discrete_bayes import DiscreteBayesMapper
from compare.data.simulate import PaperScenarioConfig, paper_scenario
from hybrid.data import Step
from hybrid.errors import DataError
from hybrid.estimators import EstimatorConfig
from hybrid.frontend import DiscretisationConfig
from hybrid.localization import ObservabilityWarning
from hybrid.mapper import HybridConfig, HybridMapper

CELL = 0.5


def _run(ds, mapper, every=25):
    """Run and record (step, ids, mean, P(true cell), accepted, rejected) checkpoints."""
    trace = []
    for step in ds.steps():
        mapper.step(step)
        if (step.index + 1) % every == 0 or step.index == ds.n_steps - 1:
            est = mapper.landmarks()
            truth = ds.true_landmark(est.ids)
            p_true = est.cells.prob_of_cell(est.cells.grid.cell_index(truth))
            st = mapper.stats()
            trace.append((step.index, est.ids, est.mean, p_true,
                          st.get("updates_accepted", 0.0), st.get("updates_rejected_gate", 0.0)))
    return trace


def _convergence_step(trace, truth_of, threshold):
    """First checkpoint after which every landmark's error stays below ``threshold``."""
    ok = np.array([len(t[1]) > 0 and bool(np.all(
        np.linalg.norm(t[2] - truth_of(t[1]), axis=1) < threshold)) for t in trace])
    if not ok[-1]:
        return None
    last_bad = np.flatnonzero(~ok)
    return trace[0][0] if len(last_bad) == 0 else trace[last_bad[-1] + 1][0]


@pytest.fixture(scope="module")
def paper_k3():
    return paper_scenario(PaperScenarioConfig(n_anchors=3), rng=np.random.default_rng(0))


@pytest.fixture(scope="module")
def paper_k1():
    return paper_scenario(PaperScenarioConfig(n_anchors=1), rng=np.random.default_rng(0))


@pytest.fixture(scope="module")
def run_k3(paper_k3):
    m = HybridMapper(paper_k3.info)
    return m, _run(paper_k3, m)


@pytest.mark.slow
def test_paper_k3_maps_every_landmark(paper_k3, run_k3):
    mapper, trace = run_k3
    est = mapper.landmarks()
    mapped = np.setdiff1d(np.unique(paper_k3.meas_ids), paper_k3.anchor_ids)
    np.testing.assert_array_equal(est.ids, mapped)
    truth = paper_k3.true_landmark(est.ids)
    err = np.linalg.norm(est.mean - truth, axis=1)
    assert np.all(err < CELL / 2), err
    # distance of each true position from the nearest cell boundary
    frac = np.abs(truth / CELL - np.round(truth / CELL)) * CELL
    far = frac.min(axis=1) >= CELL / 4
    assert far.sum() >= 6  # the scenario keeps landmarks away from boundaries
    true_cell = est.cells.grid.cell_index(truth)
    assert np.all(est.cells.grid.cell_index(est.argmax[far]) == true_cell[far])
    # distributions stay on the simplex
    c = est.cells
    np.testing.assert_allclose(np.add.reduceat(c.probs, c.offsets[:-1]), 1.0, atol=1e-9)
    assert np.all(c.probs >= 0)


@pytest.mark.slow
def test_paper_k1_diagnostic_and_gate(paper_k1):
    with pytest.warns(ObservabilityWarning):
        m = HybridMapper(paper_k1.info)
        trace = _run(paper_k1, m, every=50)
    st = m.stats()
    assert st["observability_anchors_recent"] == 1
    assert st["observability_pose_cov_growth"] > 10
    # rejection rate of the gate grows as the belief spreads
    acc = np.array([t[4] for t in trace])
    rej = np.array([t[5] for t in trace])
    half = len(trace) // 2
    rate_first = rej[half] / max(acc[half] + rej[half], 1)
    d_acc, d_rej = acc[-1] - acc[half], rej[-1] - rej[half]
    rate_second = d_rej / max(d_acc + d_rej, 1)
    assert rate_second > rate_first + 0.1, (rate_first, rate_second)


@pytest.mark.slow
@pytest.mark.parametrize("gate", [True, False])
def test_gate_on_and_off_converge(paper_k3, gate):
    """Finer map grid (0.25 cells): the gate now rejects updates; both settings converge.

    Several landmarks lie within 0.05 of a 0.25-cell boundary, so P(true cell)
    legitimately splits between two cells: convergence is measured on the
    probability-weighted position (error below half a map cell).
    """
    cfg = HybridConfig(discretisation=DiscretisationConfig(map_refine=2, candidate_halfwidth=2),
                       estimator=EstimatorConfig(gate=gate))
    m = HybridMapper(paper_k3.info, cfg)
    trace = _run(paper_k3, m)
    half = m.landmarks().cells.grid.cell_size[0] / 2
    conv = _convergence_step(trace, paper_k3.true_landmark, threshold=half)
    st = m.stats()
    print(f"gate={gate}: convergence step {conv}, accepted {st['updates_accepted']:.0f}, "
          f"rejected {st['updates_rejected_gate']:.0f}")
    est = m.landmarks()
    err = np.linalg.norm(est.mean - paper_k3.true_landmark(est.ids), axis=1)
    assert np.all(err < half), err
    assert conv is not None
    if gate:
        assert st["updates_rejected_gate"] > 0
    else:
        assert st["updates_rejected_gate"] == 0


def test_observation_model_options_nested_config_key():
    from compare.core.methods import build_config
    from compare.data.configs import coerce_config, parse_method_configs
    from hybrid.obsmodel import ObsModelOptions
    raw = parse_method_configs(["hybrid:discretisation.obs_model.geometry=block",
                                "hybrid:discretisation.obs_model.heading_kernels=7"])
    cfg = build_config(HybridMapper, coerce_config(HybridMapper, raw["hybrid"]))
    assert cfg.discretisation.obs_model == ObsModelOptions(geometry="block", heading_kernels=7)
    with pytest.raises(ValueError, match="discretisation.obs_model.geometry"):
        coerce_config(HybridMapper, {"discretisation.geometry": "block"})


def _mapper_before_step_30(paper_k3):
    """A mapper after 30 steps, its state, step 30 and the row of a mapped landmark in it."""
    ds = paper_k3.truncated(40)
    m = HybridMapper(ds.info)
    for step in ds.steps(0, 30):
        m.step(step)
    before = (m.pose().mean.copy(), m.landmarks().mean.copy(), m.stats())
    good = ds.step(30)
    k = int(np.flatnonzero(~np.isin(good.landmark_ids, ds.anchor_ids))[0])  # a mapped one
    return m, before, good, k


def test_bad_steps_leave_state_unchanged(paper_k3):
    m, before, good, k = _mapper_before_step_30(paper_k3)
    dup_ids = np.concatenate([good.landmark_ids, good.landmark_ids[k:k + 1]])
    bad = Step(index=30, odometry=good.odometry, odometry_cov=good.odometry_cov,
               landmark_ids=dup_ids, z=np.vstack([good.z, good.z[k:k + 1]]),
               z_cov=np.concatenate([good.z_cov, good.z_cov[k:k + 1]]))
    with pytest.raises(DataError, match="step 30, landmark .*measured twice"):
        m.step(bad)
    np.testing.assert_array_equal(m.pose().mean, before[0])
    np.testing.assert_array_equal(m.landmarks().mean, before[1])
    assert m.stats() == before[2]


@pytest.mark.parametrize("what,match", [
    ("nan", "step 30, landmark {lid}: measurement is not finite"),
    ("negative", "step 30, landmark {lid}: negative range"),
    ("unknown", "step 30, landmark 999: unknown landmark id"),
    ("cov", "step 30, landmark {lid}: measurement covariance"),
])
def test_bad_measurement_rejected_once_at_the_entry(paper_k3, what, match):
    """The mapper's entry (DatasetInfo.check_step) is the only check; it names step and
    landmark and leaves the mapper unchanged."""
    m, before, good, k = _mapper_before_step_30(paper_k3)
    ids, z, zc = good.landmark_ids.copy(), good.z.copy(), good.z_cov.copy()
    if what == "nan":
        z[k, 1] = np.nan
    elif what == "negative":
        z[k, 0] = -0.5
    elif what == "unknown":
        ids[k] = 999
    else:
        zc[k] = [[1.0, 2.0], [2.0, 1.0]]
    bad = Step(index=30, odometry=good.odometry, odometry_cov=good.odometry_cov,
               landmark_ids=ids, z=z, z_cov=zc)
    with pytest.raises(DataError, match=match.format(lid=int(good.landmark_ids[k]))):
        m.step(bad)
    np.testing.assert_array_equal(m.pose().mean, before[0])
    np.testing.assert_array_equal(m.landmarks().mean, before[1])
    assert m.stats() == before[2]
    m.step(good)  # and the run goes on


@pytest.mark.parametrize("model", ["fast", "faithful"])
def test_pose_outside_domain_is_counted_not_raised(paper_k3, model):
    """Issue 6/9 section 1: a pose estimate leaving the domain is valid data.

    The domain is cut to the lower half of the paper's square, so the vehicle
    leaves it for half of every lap: the run warns once, counts the steps and
    keeps mapping the landmarks inside the half (today's code raised
    ``DataError: pose belief entirely outside the domain``).
    """
    import dataclasses

    from hybrid.data import Grid
    from hybrid.frontend import DomainWarning
    ds = paper_k3.truncated(200)
    half = dataclasses.replace(ds, domain=Grid(0.0, 0.0, 10.0, 5.0, 20, 10))
    m = HybridMapper(half.info, HybridConfig(discretisation=DiscretisationConfig(model=model)))
    with pytest.warns(DomainWarning, match=r"step \d+: the pose estimate .* outside the domain"):
        for step in half.steps():
            m.step(step)
    st = m.stats()
    assert st["steps_pose_outside_domain"] > 20
    assert st["belief_outside_mass_max"] == pytest.approx(1.0, abs=1e-9)
    assert st["first_sightings_outside_domain"] > 0
    est = m.landmarks()
    assert len(est) > 0 and np.all(np.isfinite(est.mean))
    assert np.all(est.mean[:, 1] <= 5.0)
    assert st["updates_accepted"] > 0


def test_pose_lattice_extends_the_domain_by_whole_cells():
    from hybrid.data import Grid
    from hybrid.frontend import pose_lattice
    dom = Grid(0.0, 0.0, 10.0, 10.0, 20, 20)
    assert pose_lattice(dom, np.array([5.0, 5.0]), np.eye(2) * 0.01, 4.0) is dom
    g = pose_lattice(dom, np.array([12.0, -3.0]), np.diag([0.04, 0.09]), 4.0)
    assert g.cell_size == pytest.approx(dom.cell_size)
    # aligned with the domain's lattice and covering the 4-sigma window plus a cell
    assert (g.x_min - dom.x_min) / 0.5 == pytest.approx(round((g.x_min - dom.x_min) / 0.5))
    assert g.x_min == dom.x_min and g.y_max == dom.y_max
    assert g.x_max >= 12.0 + 4 * 0.2 + 0.5 and g.y_min <= -3.0 - 4 * 0.3 - 0.5


def test_range_only_needs_all_anchors():
    from hybrid.data import DatasetInfo, Grid, SensorKind
    info = DatasetInfo(sensor=SensorKind.RANGE_ONLY, initial_pose=np.zeros(3),
                       initial_cov=np.eye(3) * 1e-4, landmark_ids=np.arange(4),
                       anchor_ids=np.arange(3), anchor_positions=np.eye(3, 2),
                       domain=Grid(0, 0, 10, 10, 20, 20))
    with pytest.raises(ValueError, match="range-bearing"):
        HybridMapper(info)


def test_cost_independent_of_map_size(paper_k3):
    """Adding 100,000 never-seen landmarks to the map changes nothing in the results."""
    import dataclasses
    ds = paper_k3.truncated(60)
    extra = np.arange(1000, 101000)
    big = dataclasses.replace(
        ds, landmark_ids=np.concatenate([ds.landmark_ids, extra]),
        true_landmarks=np.vstack([ds.true_landmarks, np.full((len(extra), 2), 5.0)]))
    a, b = HybridMapper(ds.info), HybridMapper(big.info)
    for s1, s2 in zip(ds.steps(), big.steps(), strict=True):
        a.step(s1)
        b.step(s2)
    np.testing.assert_array_equal(a.landmarks().mean, b.landmarks().mean)
    np.testing.assert_array_equal(a.pose().mean, b.pose().mean)


@pytest.mark.slow
def test_discrete_bayes_counterpart_maps_k3(paper_k3):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = DiscreteBayesMapper(paper_k3.info)
        for step in paper_k3.steps():
            m.step(step)
    est = m.landmarks()
    err = np.linalg.norm(est.mean - paper_k3.true_landmark(est.ids), axis=1)
    assert np.all(err < CELL / 2)
    assert m.stats()["impossible_observations"] == 0
