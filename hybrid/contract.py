"""The one contract every mapper implements (design section 4).

The harness only ever calls this contract:

>>> mapper = SomeMapper(dataset.info, config, rng=np.random.default_rng(0))
>>> for step in dataset.steps():
...     mapper.step(step)            # the only timed call
>>> mapper.finish()                  # optional final smoothing / optimisation
>>> mean, cov = mapper.pose()
>>> est = mapper.landmarks()

Constructors store parameters and build the initial state; they do no I/O.
Learned state lives on the instance, never in globals. The same seed gives
the same results bit for bit.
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
        return np.bincount(owner[hit], weights=self.probs[hit], minlength=len(counts))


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

    def subset(self, ids: NDArray[np.int64]) -> LandmarkEstimates:
        """The estimates of the landmarks whose id is in ``ids`` (point estimates and
        covariances; cell distributions are not carried over)."""
        sel = np.isin(self.ids, np.asarray(ids, dtype=np.int64))
        return LandmarkEstimates(self.ids[sel], self.mean[sel],
                                 None if self.cov is None else self.cov[sel])


class Mapper(abc.ABC):
    """Base class of every mapper, hybrid and baseline alike.

    Parameters
    ----------
    info : DatasetInfo
        Static information of the run (no ground truth).
    config : object, optional
        A frozen dataclass of the method's parameters; ``None`` for defaults.
    rng : numpy.random.Generator, optional
        The only source of randomness the mapper may use.
    """

    name: ClassVar[str] = "mapper"
    #: False for offline smoothers: before :meth:`finish` their pose and landmark estimates
    #: are only the optimiser's initial values, not estimates.
    online: ClassVar[bool] = True
    #: whether :meth:`pose` returns a covariance
    has_pose_covariance: ClassVar[bool] = True

    def __init__(self, info: DatasetInfo, config: Any = None, *,
                 rng: np.random.Generator | None = None) -> None:
        self.info = info
        self.config = config
        self.rng = rng if rng is not None else np.random.default_rng(0)

    @abc.abstractmethod
    def step(self, step: Step) -> None:
        """Consume one step (odometry, then the measurements at the new pose).

        Raises
        ------
        hybrid.errors.DataError
            On bad input, naming the step and landmark; the state is left as it
            was before the call.
        """

    @abc.abstractmethod
    def pose(self) -> PoseEstimate:
        """The current pose estimate."""

    @abc.abstractmethod
    def landmarks(self) -> LandmarkEstimates:
        """Estimates for every landmark seen so far (anchors included when estimated)."""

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
        """The anchors placed so far (sorted ids): a priori positions where known, the
        method's estimates (with covariances where it has them) where estimated.

        The default takes the anchors out of :meth:`landmarks` (methods that map anchors
        like any landmark); methods that keep them apart override it.
        """
        return self.landmarks().subset(self.info.anchor_ids)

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

    @property
    def map_grid(self) -> Grid | None:
        """The grid of discrete methods' cell distributions (None for continuous ones)."""
        return None
