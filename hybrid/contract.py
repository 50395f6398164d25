"""The one contract every mapper implements (design section 4).

The harness only ever calls this contract:

>>> mapper = SomeMapper(dataset.info, config, rng=np.random.default_rng(0))
>>> mapper.warm_up()                 # compiled kernels, before the first step (timed apart)
>>> for step in dataset.steps():
...     mapper.step(step, checked=True)  # the only timed call (the Dataset validated it)
>>> mapper.finish()                  # optional final smoothing / optimisation
>>> mean, cov = mapper.pose()
>>> est = mapper.landmarks()         # the map: every landmark but the anchors
>>> anc = mapper.anchors()           # the anchors placed so far

Constructors store parameters and build the initial state; they do no I/O.
Learned state lives on the instance, never in globals. The same seed gives
the same results bit for bit.

A subclass declares its config dataclass in ``config_class`` (the base class
applies the default and the type check) and implements ``_update``; the base
class's :meth:`Mapper.step` validates each step once
(:meth:`hybrid.data.DatasetInfo.check_step`) before handing it on.
:func:`hybrid.checks.check_mapper` runs the whole contract against a class.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from hybrid.data import DatasetInfo, Grid, Step

__all__ = ["PoseEstimate", "CellDistribution", "LandmarkEstimates", "Mapper"]


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """Current pose estimate.

    Attributes
    ----------
    mean : ndarray, shape (3,)
        ``(x, y, phi)``, heading in ``(-pi, pi]``.
    cov : ndarray, shape (3, 3) or None
        Covariance, where the method has one.
    """

    mean: NDArray[np.float64]
    cov: NDArray[np.float64] | None

    def __iter__(self):  # allows ``mean, cov = mapper.pose()``
        yield self.mean
        yield self.cov


@dataclass(frozen=True, eq=False)
class CellDistribution:
    """Ragged per-landmark distributions over map cells (CSR layout).

    Landmark ``i`` has probabilities ``probs[offsets[i]:offsets[i+1]]`` on the
    flat cells ``cells[offsets[i]:offsets[i+1]]`` of ``grid``; each slice sums
    to one (the "other" symbol is an observation symbol, never a state).

    Attributes
    ----------
    grid : Grid
        The map grid the cell indices refer to.
    offsets : ndarray of int64, shape (n + 1,)
    cells : ndarray of int64, shape (nnz,)
    probs : ndarray, shape (nnz,)
    """

    grid: Grid
    offsets: NDArray[np.int64]
    cells: NDArray[np.int64]
    probs: NDArray[np.float64]

    def prob_of_cell(self, cell: NDArray[np.int64]) -> NDArray[np.float64]:
        """Probability each landmark gives to the given flat cell, shape (n,).

        Parameters
        ----------
        cell : ndarray of int64, shape (n,)
            One cell per landmark (for example the true cell); -1 gives 0.
        """
        cell = np.asarray(cell, dtype=np.int64)
        counts = np.diff(self.offsets)
        owner = np.repeat(np.arange(len(counts)), counts)
        hit = self.cells == cell[owner]
        return np.bincount(owner[hit], weights=self.probs[hit],
                           minlength=len(counts)).astype(np.float64, copy=False)


@dataclass(frozen=True, eq=False)
class LandmarkEstimates:
    """Estimates for every landmark the mapper has seen (and only those).

    Attributes
    ----------
    ids : ndarray of int64, shape (n,)
        Sorted landmark ids.
    mean : ndarray, shape (n, 2)
        Point estimate: the posterior mean for Gaussian methods, the
        probability-weighted mean of cell centres for discrete methods.
    cov : ndarray, shape (n, 2, 2) or None
        Marginal covariances, where the method has them.
    argmax : ndarray, shape (n, 2) or None
        Discrete methods: centre of the most probable cell.
    cells : CellDistribution or None
        Discrete methods: the distribution over candidate cells.
    """

    ids: NDArray[np.int64]
    mean: NDArray[np.float64]
    cov: NDArray[np.float64] | None = None
    argmax: NDArray[np.float64] | None = None
    cells: CellDistribution | None = None

    def __len__(self) -> int:
        return int(len(self.ids))

    @staticmethod
    def empty(cov: bool = True) -> LandmarkEstimates:
        """No landmarks: ids (0,), mean (0, 2) and, with ``cov``, covariances (0, 2, 2)."""
        return LandmarkEstimates(np.zeros(0, dtype=np.int64), np.zeros((0, 2)),
                                 np.zeros((0, 2, 2)) if cov else None)

    def subset(self, ids: NDArray[np.int64]) -> LandmarkEstimates:
        """The estimates of the landmarks whose id is in ``ids`` (point estimates and
        covariances; cell distributions are not carried over)."""
        sel = np.isin(self.ids, np.asarray(ids, dtype=np.int64))
        return LandmarkEstimates(self.ids[sel], self.mean[sel],
                                 None if self.cov is None else self.cov[sel])

    def merged(self, other: LandmarkEstimates) -> LandmarkEstimates:
        """The union with ``other`` (disjoint ids), sorted by id: point estimates, and
        covariances where both have them (cell distributions are not carried over).

        Raises
        ------
        ValueError
            When an id is in both.
        """
        ids = np.concatenate([self.ids, other.ids]).astype(np.int64)
        order = np.argsort(ids, kind="stable")
        ids = ids[order]
        if len(ids) > 1 and np.any(np.diff(ids) == 0):
            dup = int(ids[np.flatnonzero(np.diff(ids) == 0)[0]])
            raise ValueError(f"landmark {dup} is in both estimate sets")
        mean = np.concatenate([self.mean.reshape(-1, 2), other.mean.reshape(-1, 2)])[order]
        cov = None
        if self.cov is not None and other.cov is not None:
            cov = np.concatenate([self.cov.reshape(-1, 2, 2),
                                  other.cov.reshape(-1, 2, 2)])[order]
        return LandmarkEstimates(ids, mean, cov)


class Mapper(abc.ABC):
    """Base class of every mapper, hybrid and baseline alike.

    Parameters
    ----------
    info : DatasetInfo
        Static information of the run (no ground truth).
    config : config_class, optional
        A frozen dataclass of the method's parameters, an instance of
        :attr:`config_class`; ``None`` gives ``config_class()``.
    rng : numpy.random.Generator, optional
        The only source of randomness the mapper may use.

    Raises
    ------
    TypeError
        ``config`` is not an instance of :attr:`config_class` (or not None for a mapper
        without one), naming the mapper and the expected class.

    Notes
    -----
    Subclasses implement :meth:`_update`, :meth:`pose`, :meth:`landmarks` and, when they
    use anchors, :meth:`anchors`; they call ``super().__init__`` first and read the
    resolved config from ``self.config``.
    """

    name: ClassVar[str] = "mapper"
    #: The config dataclass (None: the mapper takes no parameters).
    config_class: ClassVar[type | None] = None
    #: False for offline smoothers: before :meth:`finish` their pose and landmark estimates
    #: are only the optimiser's initial values, not estimates.
    online: ClassVar[bool] = True

    def __init__(self, info: DatasetInfo, config: Any = None, *,
                 rng: np.random.Generator | None = None) -> None:
        cls = type(self)
        expected = cls.config_class
        if config is None:
            config = expected() if expected is not None else None
        elif expected is None or not isinstance(config, expected):
            want = "no config (None)" if expected is None else f"a {expected.__name__}"
            raise TypeError(f"{cls.__name__}: config must be {want}, got "
                            f"{type(config).__name__}")
        self.info = info
        self.config = config
        self.rng = rng if rng is not None else np.random.default_rng(0)
        lids = np.asarray(info.landmark_ids, dtype=np.int64)  # sorted (DatasetInfo)
        self._is_anchor_lm = np.isin(lids, info.anchor_ids)  # per landmark index
        self._anchor_measured = np.zeros(len(lids), dtype=bool)  # per landmark index

    def step(self, step: Step, *, checked: bool = False) -> None:
        """Consume one step (odometry, then the measurements at the new pose).

        Validates the step once (:meth:`hybrid.data.DatasetInfo.check_step`), then hands
        it to :meth:`_update`.

        Parameters
        ----------
        step : Step
        checked : bool
            True when the step has passed those checks already: a step of a
            :class:`hybrid.data.Dataset`, whose construction applies every check of
            ``check_step`` to all its steps at once. The harness passes True so that its
            timing of this call is the method's work only.

        Raises
        ------
        hybrid.errors.DataError
            On bad input, naming the step and landmark; the state is left as it
            was before the call.
        """
        if not checked:
            self.info.check_step(step)
        self._update(step)
        if len(step.landmark_ids):  # ids are known landmarks: check_step passed
            idx = np.searchsorted(self.info.landmark_ids, step.landmark_ids)
            self._anchor_measured[idx[self._is_anchor_lm[idx]]] = True

    @abc.abstractmethod
    def _update(self, step: Step) -> None:
        """The method's own update with a step :meth:`step` has validated.

        Raises
        ------
        hybrid.errors.DataError
            Bad input only the method can detect (e.g. steps out of order); the state is
            left as it was.
        hybrid.errors.EstimationError
            A numerical failure; the state is left as it was where the method can.
        """

    @abc.abstractmethod
    def pose(self) -> PoseEstimate:
        """The current pose estimate."""

    @abc.abstractmethod
    def landmarks(self) -> LandmarkEstimates:
        """The map: estimates for every landmark seen so far that the method has placed,
        sorted by id; never an anchor (see :meth:`anchors`)."""

    def pose_mean(self) -> NDArray[np.float64]:
        """The current pose mean ``(x, y, phi)``, shape (3,), without its covariance.

        Override where the covariance costs more than the mean (smoothers).
        """
        return self.pose().mean

    def landmark_means(self) -> LandmarkEstimates:
        """:meth:`landmarks` without covariances: what a per-checkpoint metric needs.

        Discrete methods keep their cell distributions (they are their estimate).
        Override where covariances cost more than the means (smoothers).
        """
        est = self.landmarks()
        return LandmarkEstimates(est.ids, est.mean, None, est.argmax, est.cells)

    def anchors(self) -> LandmarkEstimates:
        """The anchors placed so far, sorted by id, with covariances (n, 2, 2).

        An anchor is placed once the mapper has used a measurement of it (an anchor
        estimated from range-only measurements: once it has been initialised). Where the
        method holds the anchor as a state variable (estimated jointly, or known a priori
        and held by a tight prior) this is its current estimate and marginal covariance;
        where it uses the a-priori position as a constant, that position with zero
        covariance. The default reports none: a mapper that does not use anchors.
        """
        return LandmarkEstimates.empty()

    def anchors_measured(self) -> NDArray[np.int64]:
        """Sorted ids of the anchors measured in the steps consumed so far, shape (k,)."""
        return np.asarray(self.info.landmark_ids, dtype=np.int64)[self._anchor_measured]

    def is_anchor(self, ids: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Which of the landmark ``ids`` (shape (n,)) are anchors, shape (n,)."""
        return np.isin(np.asarray(ids, dtype=np.int64), self.info.anchor_ids)

    def warm_up(self) -> None:  # noqa: B027 - optional hook, default does nothing
        """Compile or load the method's compiled kernels before the first step.

        Called once by the harness after construction, outside the timed steps (its time
        is reported apart as ``warmup_s``). It must not change the estimates: a mapper
        warmed up gives the same results, bit for bit, as one that is not. The default
        does nothing (no compiled code).
        """

    def finish(self) -> None:  # noqa: B027 - optional hook, default does nothing
        """Called once after the last step (smoothers run their final optimisation)."""

    def trajectory(self) -> NDArray[np.float64] | None:
        """The whole estimated trajectory, shape (T + 1, 3), where the method smooths it.

        Filters return None; the harness then uses the per-step filtered poses.
        """
        return None

    def stats(self) -> dict[str, float]:
        """Method-specific counters (e.g. gate acceptances), for the report."""
        return {}
