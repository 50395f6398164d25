"""The :class:`hybrid.contract.Mapper` contract as checks any mapper class can be run through.

In the manner of scikit-learn's ``check_estimator``: :func:`check_mapper` runs every check
on one dataset and raises :class:`ContractViolation` (an ``AssertionError``) naming the
mapper, the check and what was expected; :func:`parametrize_with_checks` turns the same
checks into one pytest test per (mapper, check):

>>> from hybrid.checks import check_mapper, parametrize_with_checks
>>> check_mapper(MyMapper, dataset)                        # doctest: +SKIP
>>> @parametrize_with_checks([MyMapper])                   # doctest: +SKIP
... def test_contract(mapper_class, check):
...     check(mapper_class, dataset)

What is checked (each a function ``check(cls, dataset, config=None)``):

* ``check_declaration``: ``step`` is the base class's template (subclasses implement
  ``_update``); ``config_class`` is None or a frozen dataclass;
* ``check_config``: ``config=None`` gives ``config_class()``; a config of another type is
  a ``TypeError`` naming the mapper and the expected class;
* ``check_run``: construct, step through the dataset, finish; then the pose (shape (3,),
  finite, heading in ``(-pi, pi]``, covariance (3, 3) symmetric PSD or None,
  ``pose_mean`` equal to ``pose().mean``), the map (sorted unique ids, each seen and none
  an anchor, means (n, 2) finite, covariances (n, 2, 2) symmetric PSD, cell distributions
  on the simplex, ``landmark_means`` on the same ids with the same means), the anchors
  (none before the first step; sorted ids, each measured; positions finite; covariances
  symmetric PSD), the trajectory (None or (T + 1, 3)) and ``stats`` (str -> float);
* ``check_deterministic``: the same seed gives the same pose, map, anchors and
  trajectory bit for bit, also run the harness's way (``warm_up()`` first, steps passed
  with ``checked=True``);
* ``check_bad_step``: a step with a NaN measurement, an unknown landmark id or a negative
  range raises :class:`hybrid.errors.DataError` naming the step and the landmark, leaves
  pose, map and anchors exactly as they were, and the mapper goes on with the good step.

Warnings the mapper emits (e.g. observability warnings on a short dataset) are ignored.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hybrid.contract import LandmarkEstimates, Mapper
from hybrid.data import Dataset, Step
from hybrid.errors import DataError

__all__ = ["ContractViolation", "check_mapper", "mapper_checks", "parametrize_with_checks",
           "check_declaration", "check_config", "check_run", "check_deterministic",
           "check_bad_step"]

Check = Callable[..., None]


class ContractViolation(AssertionError):
    """A mapper class breaks the :class:`hybrid.contract.Mapper` contract."""


def _fail(cls: type, check: str, message: str) -> ContractViolation:
    return ContractViolation(f"{cls.__name__} fails {check}: {message}")


def _require(ok: bool, cls: type, check: str, message: str) -> None:
    if not ok:
        raise _fail(cls, check, message)


def _psd(cov: NDArray[np.float64], cls: type, check: str, what: str) -> None:
    """Symmetric (to 1e-9 relative) with no eigenvalue below -1e-9 times the largest entry."""
    cov = np.asarray(cov, dtype=float)
    if cov.size == 0:
        return
    scale = np.maximum(np.abs(cov).max(axis=(-1, -2)), 1e-300)
    asym = np.abs(cov - np.swapaxes(cov, -1, -2)).max(axis=(-1, -2))
    bad = np.flatnonzero(np.atleast_1d(asym > 1e-9 * np.maximum(scale, 1.0)))
    _require(not len(bad), cls, check, f"{what} not symmetric (entry {bad[:1].tolist()})")
    eig = np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    low = eig.min(axis=-1) < -1e-9 * scale
    _require(not np.any(low), cls, check,
             f"{what} not positive semi-definite (smallest eigenvalue {eig.min():.3g})")


def _quiet_run(cls: type[Mapper], dataset: Dataset, config: Any, seed: int,
               stop: int | None = None, finish: bool = True, harness: bool = False) -> Mapper:
    """Run ``cls`` over the dataset; ``harness``: as the harness does (``warm_up()`` first,
    steps passed with ``checked=True``)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mapper = cls(dataset.info, config, rng=np.random.default_rng(seed))
        if harness:
            mapper.warm_up()
        for step in dataset.steps(0, stop):
            if harness:
                mapper.step(step, checked=True)
            else:
                mapper.step(step)
        if finish:
            mapper.finish()
    return mapper


def _snapshot(mapper: Mapper) -> list[NDArray]:
    """Copies of everything the contract reports (pose, map, anchors, trajectory)."""
    pose = mapper.pose()
    out: list[Any] = [pose.mean, pose.cov]
    for est in (mapper.landmarks(), mapper.anchors()):
        out += [est.ids, est.mean, est.cov, est.argmax]
        if est.cells is not None:
            out += [est.cells.offsets, est.cells.cells, est.cells.probs]
    out.append(mapper.trajectory())
    return [np.array(a, copy=True) for a in out if a is not None]


def _same(a: list[NDArray], b: list[NDArray]) -> bool:
    return len(a) == len(b) and all(x.shape == y.shape and np.array_equal(x, y, equal_nan=True)
                                    for x, y in zip(a, b, strict=True))


# ------------------------------------------------------------------------------ checks
def check_declaration(cls: type[Mapper], dataset: Dataset | None = None,
                      config: Any = None) -> None:
    """``step`` is not overridden (the base validates, then calls ``_update``);
    ``config_class`` is None or a frozen dataclass."""
    name = "check_declaration"
    _require(isinstance(cls, type) and issubclass(cls, Mapper), cls, name,
             "not a hybrid.contract.Mapper subclass")
    _require(cls.step is Mapper.step, cls, name,
             "overrides step(); implement _update(step) instead (Mapper.step validates the "
             "step once, then calls _update)")
    cc = cls.config_class
    if cc is not None:
        _require(isinstance(cc, type) and dataclasses.is_dataclass(cc), cls, name,
                 f"config_class {cc!r} is not a dataclass")
        _require(bool(cc.__dataclass_params__.frozen), cls, name,  # type: ignore[attr-defined]
                 f"config_class {cc.__name__} is not frozen")


class _NotAConfig:
    """A config of the wrong type."""


def check_config(cls: type[Mapper], dataset: Dataset, config: Any = None) -> None:
    """``config=None`` gives ``config_class()``; a wrong config type is a TypeError naming
    the mapper and the expected class."""
    name = "check_config"
    info = dataset.info
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = cls(info, None, rng=np.random.default_rng(0))
        cc = cls.config_class
        if cc is None:
            _require(m.config is None, cls, name, f"config_class is None but config is "
                                                  f"{type(m.config).__name__}")
        else:
            _require(type(m.config) is cc and m.config == cc(), cls, name,
                     f"config=None gave {m.config!r}, expected {cc.__name__}()")
        if config is not None:
            m = cls(info, config, rng=np.random.default_rng(0))
            _require(m.config is config, cls, name, "the given config is not self.config")
        try:
            cls(info, _NotAConfig(), rng=np.random.default_rng(0))
        except TypeError as err:
            msg = str(err)
            want = cc.__name__ if cc is not None else "None"
            _require(cls.__name__ in msg and want in msg, cls, name,
                     f"the TypeError for a wrong config must name {cls.__name__} and {want}, "
                     f"got {msg!r}")
        else:
            raise _fail(cls, name, "a config of the wrong type was accepted")


def _check_estimates(est: LandmarkEstimates, cls: type, name: str, what: str) -> None:
    ids = np.asarray(est.ids)
    n = len(ids)
    _require(ids.dtype == np.int64 and ids.ndim == 1, cls, name,
             f"{what}: ids must be int64 of shape (n,), got {ids.dtype} {ids.shape}")
    _require(bool(np.all(np.diff(ids) > 0)), cls, name, f"{what}: ids not sorted and unique")
    _require(np.shape(est.mean) == (n, 2) and bool(np.all(np.isfinite(est.mean))), cls, name,
             f"{what}: mean must be finite with shape ({n}, 2), got {np.shape(est.mean)}")
    if est.cov is not None:
        _require(np.shape(est.cov) == (n, 2, 2) and bool(np.all(np.isfinite(est.cov))), cls,
                 name, f"{what}: cov must be finite with shape ({n}, 2, 2), "
                       f"got {np.shape(est.cov)}")
        _psd(est.cov, cls, name, f"{what} covariance")
    if est.argmax is not None:
        _require(np.shape(est.argmax) == (n, 2), cls, name,
                 f"{what}: argmax must have shape ({n}, 2), got {np.shape(est.argmax)}")
    if est.cells is not None:
        c = est.cells
        _require(np.shape(c.offsets) == (n + 1,) and c.offsets[0] == 0
                 and bool(np.all(np.diff(c.offsets) >= 0)) and c.offsets[-1] == len(c.probs)
                 and len(c.cells) == len(c.probs), cls, name,
                 f"{what}: cell distribution offsets must be a CSR index of shape ({n + 1},)")
        _require(bool(np.all(c.probs >= 0)), cls, name, f"{what}: negative cell probability")
        _require(bool(np.all((c.cells >= 0) & (c.cells < c.grid.n_cells))), cls, name,
                 f"{what}: cell index outside the grid")
        if n and len(c.probs):
            nonempty = np.diff(c.offsets) > 0
            sums = np.add.reduceat(c.probs, c.offsets[:-1][nonempty])
            _require(bool(np.allclose(sums, 1.0, atol=1e-9)) and bool(nonempty.all()), cls,
                     name, f"{what}: a cell distribution does not sum to one")


def check_run(cls: type[Mapper], dataset: Dataset, config: Any = None) -> None:
    """Step through the dataset and check every query of the contract (module docs)."""
    name = "check_run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mapper = cls(dataset.info, config, rng=np.random.default_rng(0))
        _require(len(mapper.anchors()) == 0, cls, name,
                 f"anchors() reports {mapper.anchors().ids.tolist()} before any step: an "
                 f"anchor is placed once measured")
        mapper = _quiet_run(cls, dataset, config, 0)
    pose = mapper.pose()
    _require(np.shape(pose.mean) == (3,) and bool(np.all(np.isfinite(pose.mean))), cls, name,
             f"pose mean must be finite with shape (3,), got {pose.mean!r}")
    _require(bool(-np.pi < pose.mean[2] <= np.pi), cls, name,
             f"heading {pose.mean[2]} not in (-pi, pi]")
    if pose.cov is not None:
        _require(np.shape(pose.cov) == (3, 3), cls, name,
                 f"pose covariance must have shape (3, 3), got {np.shape(pose.cov)}")
        _psd(pose.cov, cls, name, "pose covariance")
    _require(np.array_equal(mapper.pose_mean(), pose.mean), cls, name,
             "pose_mean() differs from pose().mean")
    est = mapper.landmarks()
    _check_estimates(est, cls, name, "landmarks()")
    seen = np.unique(dataset.meas_ids)
    _require(bool(np.all(np.isin(est.ids, seen))), cls, name,
             f"landmarks() has an estimate of a landmark never measured "
             f"({np.setdiff1d(est.ids, seen)[:5].tolist()})")
    anchors_in_map = np.intersect1d(est.ids, dataset.anchor_ids)
    _require(not len(anchors_in_map), cls, name,
             f"landmarks() holds anchors {anchors_in_map[:5].tolist()}: the map never does "
             f"(anchors() reports them)")
    means = mapper.landmark_means()
    _require(np.array_equal(means.ids, est.ids), cls, name,
             "landmark_means() reports other ids than landmarks()")
    _require(bool(np.allclose(means.mean, est.mean, rtol=1e-9, atol=1e-9)), cls, name,
             "landmark_means() differs from landmarks().mean")
    anc = mapper.anchors()
    _check_estimates(anc, cls, name, "anchors()")
    measured = np.intersect1d(dataset.anchor_ids, dataset.meas_ids)
    extra = np.setdiff1d(anc.ids, measured)
    _require(not len(extra), cls, name,
             f"anchors() reports {extra[:5].tolist()}, which are not anchors measured so far")
    traj = mapper.trajectory()
    if traj is not None:
        _require(np.shape(traj) == (dataset.n_steps + 1, 3)
                 and bool(np.all(np.isfinite(traj))), cls, name,
                 f"trajectory() must be finite with shape ({dataset.n_steps + 1}, 3), "
                 f"got {np.shape(traj)}")
    stats = mapper.stats()
    _require(isinstance(stats, dict) and all(isinstance(k, str) and isinstance(v, float)
                                             for k, v in stats.items()), cls, name,
             "stats() must map str to float")


def check_deterministic(cls: type[Mapper], dataset: Dataset, config: Any = None) -> None:
    """Two runs with the same seed give the same pose, map, anchors and trajectory, and so
    does a third run the harness's way (``warm_up()``, then ``step(step, checked=True)``)."""
    a = _snapshot(_quiet_run(cls, dataset, config, 3))
    b = _snapshot(_quiet_run(cls, dataset, config, 3))
    _require(_same(a, b), cls, "check_deterministic",
             "two runs with the same seed differ")
    c = _snapshot(_quiet_run(cls, dataset, config, 3, harness=True))
    _require(_same(a, c), cls, "check_deterministic",
             "a run after warm_up() with steps passed checked=True differs from a plain run")


def _bad_steps(good: Step, info_ids: NDArray[np.int64]) -> Iterator[tuple[str, Step]]:
    for what in ("a NaN measurement", "an unknown landmark id", "a negative range"):
        z, ids = np.array(good.z, dtype=float), np.array(good.landmark_ids, dtype=np.int64)
        if what == "a NaN measurement":
            z[0, 0] = np.nan
        elif what == "an unknown landmark id":
            ids[0] = int(info_ids.max()) + 1_000_003 if len(info_ids) else 1
        else:
            z[0, 0] = -1.0
        yield what, Step(index=good.index, odometry=good.odometry,
                         odometry_cov=good.odometry_cov, landmark_ids=ids, z=z,
                         z_cov=good.z_cov, time=good.time)


def check_bad_step(cls: type[Mapper], dataset: Dataset, config: Any = None) -> None:
    """A corrupted step raises DataError naming step and landmark and changes nothing."""
    name = "check_bad_step"
    k = next((t for t in range(1, dataset.n_steps) if len(dataset.step(t).landmark_ids)), None)
    if k is None:
        raise _fail(cls, name, "the dataset has no measured step after step 0")
    mapper = _quiet_run(cls, dataset, config, 0, stop=k, finish=False)
    before = _snapshot(mapper)
    good = dataset.step(k)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for what, bad in _bad_steps(good, np.asarray(dataset.info.landmark_ids)):
            try:
                mapper.step(bad)
            except DataError as err:
                msg = str(err)
                _require(f"step {k}" in msg and "landmark" in msg, cls, name,
                         f"the DataError for {what} must name step {k} and the landmark, "
                         f"got {msg!r}")
            except Exception as err:  # noqa: BLE001 - any other type breaks the contract
                raise _fail(cls, name, f"{what} raised {type(err).__name__}: {err}, expected "
                                       f"DataError") from err
            else:
                raise _fail(cls, name, f"a step with {what} was accepted")
            _require(_same(before, _snapshot(mapper)), cls, name,
                     f"the rejected step with {what} changed the state")
        mapper.step(good)  # and it goes on with good data


#: Every check, in the order :func:`check_mapper` runs them.
CHECKS: tuple[Check, ...] = (check_declaration, check_config, check_run, check_deterministic,
                             check_bad_step)


def mapper_checks(cls: type[Mapper]) -> Iterator[tuple[type[Mapper], Check]]:
    """``(cls, check)`` for every check of the contract."""
    for check in CHECKS:
        yield cls, check


def check_mapper(cls: type[Mapper], dataset: Dataset, config: Any = None) -> None:
    """Run every contract check of ``cls`` on ``dataset`` (module docs).

    Parameters
    ----------
    cls : type
        A :class:`hybrid.contract.Mapper` subclass.
    dataset : Dataset
        Steps to run (a short one: each check runs it up to three times); at least one
        step after the first must have measurements.
    config : object, optional
        An instance of ``cls.config_class`` (None: the defaults).

    Raises
    ------
    ContractViolation
        The first check that fails, naming the mapper, the check and what was expected.
    """
    for _, check in mapper_checks(cls):
        check(cls, dataset, config)


def parametrize_with_checks(classes: Sequence[type[Mapper]]) -> Any:
    """A ``pytest.mark.parametrize("mapper_class, check", ...)`` over every class and check,
    with ids ``"<Class>-<check>"``; the test calls ``check(mapper_class, dataset[, config])``.
    """
    import pytest  # only where tests run

    params = [pytest.param(c, chk, id=f"{c.__name__}-{chk.__name__}")
              for cls in classes for c, chk in mapper_checks(cls)]
    return pytest.mark.parametrize("mapper_class, check", params)
