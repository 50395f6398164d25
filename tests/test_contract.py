"""The contract checks (:mod:`hybrid.checks`) run against every registered mapper, with its
own defaults and with the comparison defaults (design section 7, scikit-learn style), and
the checks themselves shown to catch broken mappers.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from compare.core.methods import COMPARISON_DEFAULTS, METHODS, build_config, get_method
from hybrid import checks
from hybrid.checks import ContractViolation, check_mapper, parametrize_with_checks
from hybrid.contract import LandmarkEstimates
from hybrid.data import Dataset
from tests.failing_mapper import FailingMapper, WarningMapper

N_STEPS = 60


def _mapper_class(name):
    """The registered class; a registered method whose module or class does not import
    fails the test (it is never skipped: a broken registration must not pass quietly)."""
    try:
        return get_method(name)
    except (ImportError, AttributeError) as exc:
        pytest.fail(f"registered method {name!r} ({METHODS[name]}) does not import: {exc!r}")


def _run(cls, ds, seed):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mapper = cls(ds.info, rng=np.random.default_rng(seed))
        for step in ds.steps():
            mapper.step(step)
        mapper.finish()
    return mapper


def _assert_psd(cov, what):
    cov = np.asarray(cov)
    np.testing.assert_allclose(cov, np.swapaxes(cov, -1, -2), atol=1e-9, err_msg=what)
    eig = np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    scale = np.maximum(np.abs(cov).max(axis=(-1, -2)), 1e-300)
    assert np.all(eig >= -1e-9 * scale[..., None]), f"{what} not PSD: {eig.min()}"


def _registered():
    """Class -> name for every registered method that imports; the ones that do not are
    left out of the parametrized checks here but fail
    :func:`test_every_registered_method_imports`."""
    out = {}
    for name in METHODS:
        try:
            out[get_method(name)] = name
        except (ImportError, AttributeError):
            continue
    return out


REGISTERED = _registered()


@pytest.mark.parametrize("name", sorted(METHODS))
def test_every_registered_method_imports(name):
    """A registered method whose module is missing or broken fails the contract suite."""
    cls = _mapper_class(name)
    assert cls in REGISTERED and REGISTERED[cls] == name


@pytest.fixture(scope="module", params=["known_anchors", "estimated_anchors"])
def dataset(request) -> Dataset:
    """A tiny paper scenario (3 anchors, known a priori or estimated jointly) plus a
    landmark never measured."""
    from compare.data.simulate import PaperScenarioConfig, paper_scenario

    known = request.param == "known_anchors"
    ds = paper_scenario(PaperScenarioConfig(n_anchors=3, anchors_known=known),
                        rng=np.random.default_rng(7))
    ds = ds.truncated(N_STEPS)
    ids = np.append(ds.landmark_ids, ds.landmark_ids.max() + 100)
    truth = np.vstack([ds.true_landmarks, [[9.3, 9.3]]])
    return dataclasses.replace(ds, landmark_ids=ids, true_landmarks=truth)


@parametrize_with_checks(sorted(REGISTERED, key=lambda c: REGISTERED[c]))
def test_registered_mappers_meet_the_contract(mapper_class, check, dataset):
    """Every registered mapper with its own defaults."""
    check(mapper_class, dataset)


@parametrize_with_checks(sorted((c for c, n in REGISTERED.items() if n in COMPARISON_DEFAULTS),
                                key=lambda c: REGISTERED[c]))
def test_registered_mappers_meet_the_contract_with_comparison_defaults(mapper_class, check,
                                                                        dataset):
    """The mappers the harness configures differently in a comparison
    (:data:`compare.core.methods.COMPARISON_DEFAULTS`), with that configuration."""
    name = REGISTERED[mapper_class]
    check(mapper_class, dataset, build_config(mapper_class, COMPARISON_DEFAULTS[name]))


def test_the_dataset_exercises_the_anchor_checks(dataset):
    """Some anchors measured: anchors() may report only those (known or estimated)."""
    assert len(np.intersect1d(dataset.anchor_ids, dataset.meas_ids)) >= 1
    assert len(np.unique(dataset.meas_ids)) < len(dataset.landmark_ids)  # one never measured


@pytest.mark.parametrize("name", sorted(METHODS))
def test_every_seen_landmark_is_mapped(name, dataset):
    """Beyond the contract (a method may keep a landmark pending): on this easy dataset
    every mapper maps every measured landmark but the anchors."""
    mapper = _run(_mapper_class(name), dataset, 0)
    seen = np.setdiff1d(np.unique(dataset.meas_ids), dataset.anchor_ids)
    np.testing.assert_array_equal(mapper.landmarks().ids, seen)


@pytest.mark.parametrize("name", sorted(METHODS))
def test_mappers_agree_on_anchors(name, dataset):
    """On range-bearing data every mapper places an anchor at its first measurement: all
    report the same anchors, the measured ones; an anchor reported with zero covariance is
    at its a-priori position."""
    mapper = _run(_mapper_class(name), dataset, 0)
    anc = mapper.anchors()
    np.testing.assert_array_equal(anc.ids, np.intersect1d(dataset.anchor_ids,
                                                          dataset.meas_ids))
    assert anc.cov is not None
    exact = np.all(anc.cov == 0, axis=(1, 2))
    if exact.any():
        assert dataset.anchor_positions is not None
        np.testing.assert_array_equal(anc.mean[exact], dataset.true_landmark(anc.ids[exact]))


# --------------------------------------------------------------------------- the checks fail
class OverridesStep(FailingMapper):
    def step(self, step):
        self._update(step)


class AnchorsInMap(FailingMapper):
    """Reports every measured landmark, anchors included, in landmarks()."""

    def _update(self, step):
        self._pose = self._pose.copy()
        self._seen = np.union1d(getattr(self, "_seen", np.zeros(0, np.int64)), step.landmark_ids)

    def landmarks(self):
        ids = getattr(self, "_seen", np.zeros(0, np.int64)).astype(np.int64)
        return LandmarkEstimates(ids, np.zeros((len(ids), 2)))


class AnchorsUnseen(FailingMapper):
    """Reports the known anchors before they are measured (the old EKF-SLAM behaviour)."""

    def _update(self, step):
        pass

    def anchors(self):
        ids = np.sort(np.asarray(self.info.anchor_ids, dtype=np.int64))
        return LandmarkEstimates(ids, np.zeros((len(ids), 2)), np.zeros((len(ids), 2, 2)))


class NotDeterministic(FailingMapper):
    """Draws from a generator it seeds itself (not from ``rng``)."""

    def _update(self, step):
        self._pose = self._pose + np.array([np.random.default_rng().random(), 0.0, 0.0])


class ValidatesLate(FailingMapper):
    """Moves, then validates: a rejected step has changed the state."""

    def step(self, step):  # bypasses the base class's validation
        self._update(step)

    def _update(self, step):
        self._pose = self._pose + np.array([1.0, 0.0, 0.0])
        self.info.check_step(step)


@dataclasses.dataclass(frozen=True)
class _Cfg:
    a: int = 1


class AcceptsAnyConfig(FailingMapper):
    config_class = _Cfg

    def __init__(self, info, config=None, *, rng=None):
        super().__init__(info, None, rng=rng)
        self.config = config if config is not None else _Cfg()

    def _update(self, step):
        pass


class NonPSDPose(FailingMapper):
    def _update(self, step):
        pass

    def pose(self):
        from hybrid.contract import PoseEstimate
        return PoseEstimate(self._pose.copy(), -np.eye(3))


@pytest.mark.parametrize("cls, check, message", [
    (OverridesStep, checks.check_declaration, "overrides step"),
    (AnchorsInMap, checks.check_run, "holds anchors"),
    (AnchorsUnseen, checks.check_run, "before any step"),
    (NotDeterministic, checks.check_deterministic, "differ"),
    (AcceptsAnyConfig, checks.check_config, "wrong type was accepted"),
    (NonPSDPose, checks.check_run, "pose covariance not positive semi-definite"),
])
def test_checks_catch_broken_mappers(cls, check, message, dataset):
    with pytest.raises(ContractViolation, match=message) as err:
        check(cls, dataset)
    assert cls.__name__ in str(err.value)
    with pytest.raises(ContractViolation):
        check_mapper(cls, dataset)


def test_check_bad_step_catches_a_state_change(dataset):
    with pytest.raises(ContractViolation, match="changed the state"):
        checks.check_bad_step(ValidatesLate, dataset)


def test_check_mapper_passes_a_plugin_mapper(dataset):
    """A mapper outside the registry (the harness's test plug-in) meets the contract."""
    check_mapper(WarningMapper, dataset)


# --------------------------------------------------------------------------- long runs
# Issue 6/9, section 1: a mapper must never stop on a valid dataset. Two long runs for
# every mapper: the full Victoria Park file and a full constant-density lawnmower pass
# with sparse anchors. Before the fix the hybrid and its discrete Bayes counterpart
# stopped on both (``DataError: pose belief entirely outside the domain`` at step 3901
# of Victoria Park and step 977 of the scaling run).
#
# One prefix, where a baseline's full run would dominate CI time without testing anything
# the prefix does not: EKF-SLAM on the scaling run (O((K + M)^2) per update with M = 1,000
# landmarks, over a minute for the full pass on a 2-core machine; its 400 first steps
# hold some 300 landmarks and exercise every code path of the full run). Everything else
# runs in full (about 100 s for the 14 runs).
LONG_PREFIX = {
    ("scaling", "ekf_slam"): 400,
}


@pytest.fixture(scope="module")
def long_datasets():
    from compare.data.datasets import victoria_park
    from compare.data.simulate import ScalingConfig, scaling_scenario
    return {
        "victoria": victoria_park(),
        # 0.1 landmarks per m^2, 9 lattice anchors, one lawnmower pass truncated after
        # the step where the old code stopped (977)
        "scaling": scaling_scenario(ScalingConfig(n_landmarks=1000, side=100.0, n_anchors=9),
                                    rng=np.random.default_rng(2)).truncated(1100),
    }


@pytest.mark.slow
@pytest.mark.parametrize("which", ["victoria", "scaling"])
@pytest.mark.parametrize("name", sorted(METHODS))
def test_long_run_completes(name, which, long_datasets):
    cls = _mapper_class(name)
    ds = long_datasets[which]
    n = LONG_PREFIX.get((which, name))
    if n is not None:
        ds = ds.truncated(n)
    mapper = _run(cls, ds, 0)  # any exception fails the test
    pose = mapper.pose()
    assert np.all(np.isfinite(pose.mean)) and -np.pi < pose.mean[2] <= np.pi
    if pose.cov is not None:
        _assert_psd(pose.cov, "pose covariance")
    est = mapper.landmarks()
    assert np.all(np.isfinite(est.mean))
    if est.cov is not None:
        _assert_psd(est.cov, "landmark covariance")
    seen = np.setdiff1d(np.unique(ds.meas_ids), ds.anchor_ids)
    assert np.all(np.isin(est.ids, np.unique(ds.meas_ids)))
    missing = np.setdiff1d(seen, est.ids)
    if est.cells is not None:
        # a discrete method cannot map a landmark whose every first-sighting projection
        # fell off the map grid; each such landmark was counted at least once
        assert len(missing) <= mapper.stats()["first_sightings_outside_domain"]
        c = est.cells
        np.testing.assert_allclose(np.add.reduceat(c.probs, c.offsets[:-1]), 1.0, atol=1e-9)
    else:
        assert len(missing) == 0, missing[:10]


def test_readme_plugin_example_runs():
    """The README's plug-in example (both code blocks) runs as written."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text.split("### Writing a mapper: the contract and its checks", 1)[1]
    blocks = [b.split("```", 1)[0] for b in section.split("```python\n")[1:3]]
    assert len(blocks) == 2
    ns: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        exec(compile(blocks[0], "README.md", "exec"), ns)  # noqa: S102 - the README's claim
        exec(compile(blocks[1], "README.md", "exec"), ns)  # noqa: S102
    mark = ns["test_contract"].pytestmark[0]
    assert mark.name == "parametrize" and len(mark.args[1]) == len(checks.CHECKS)
    for param in mark.args[1]:
        ns["test_contract"](*param.values)
