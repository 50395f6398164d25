"""Stationary random environments (``splam stochastic``, design 2.8, paper section 2).

The paper's section 2 is written for any stationary, spatially independent
environmental process; a landmark map is the degenerate case in which every ``p*_k``
is a point mass. This module builds the general case and compares the methods on it.

Generative model (:func:`stochastic_dataset`)
---------------------------------------------
* **Environment.** M cells of an occupancy grid (``side / cell_size`` per axis). At every
  step ``t`` cell ``k`` is occupied, ``o_{k,t} = 1``, independently of everything else
  with a fixed probability ``p*_k`` in ``[0, 1]`` (drawn uniformly on
  ``[p_star_low, p_star_high]`` per cell unless given).
* **Robot.** The robot path, odometry and anchor (range-bearing) measurements are
  :func:`compare.data.simulate.scaling_scenario`'s (lawnmower coverage or a circle; every
  landmark of that dataset is an anchor, known a priori); the pose is estimated by the
  hybrid's anchor EKF (:class:`hybrid.localization.AnchorEKF`).
* **Occupancy sensor** (:class:`OccupancySensor`). After each step, for every cell ``k``
  at true distance ``r`` (robot position to cell centre): if ``r <= radius`` the sensor
  reports the cell's current state correctly with probability
  ``c(r) = p_near - (p_near - p_far) r / radius`` (symbol 0 "free" or 1 "occupied"),
  otherwise the symbol 2 "not observed". Confusion matrix, rows symbols, columns states
  (free, occupied)::

      C(r) = [[c,   1-c],        r <= radius          C(r) = [[0, 0],
              [1-c, c  ],                                     [0, 0],
              [0,   0  ]]                                     [1, 1]]   r > radius

Observation model (eq. 8)
-------------------------
The mapper does not know the true position, so which cells are in range and how
reliable their readings are is uncertain. Its model of cell ``k``'s symbol is the
confusion matrix averaged over the pose belief ``b_t(s)`` (the EKF position marginal
integrated over a fine pose grid, :func:`hybrid.belief.pose_belief`; heading does not
enter, the sensor is omnidirectional)::

    A^(k) = sum_s b_t(s) C(|x_s - c_k|) / sum_s b_t(s)                        (eq. 8)

(:func:`observation_models`). Since ``C`` is linear in ``c(r) 1[r <= radius]`` and
``1[r > radius]``, the average is that of these two scalars. Cells farther than
``radius + n_sigma`` standard deviations of the position from the pose estimate are
not processed (their model is "not observed" whatever their state: no information).

Methods (:class:`OccupancyMapper`, one config field chooses)
------------------------------------------------------------
``"E1"``, ``"E2"``
    The hybrid's :class:`hybrid.estimators.DiscreteComponentEstimator`: each cell a
    component with 2 states and 3 symbols, ``A^(k)`` above, gate A1 on by default
    (cells whose belief-averaged diagonal is not above 0.5, e.g. near the rim of the
    sensing disc, are not updated). ``p_hat_k = P_k[occupied]``.
``"logodds"``
    :class:`baselines.occupancy_grid.LogOddsGrid`, the static-world occupancy grid with
    the inverse sensor model ``log(A^(k)[z, occ] / A^(k)[z, free])``.
``"bayes"``
    :class:`baselines.occupancy_grid.PStarGrid`, the Bayes posterior over a discretised
    ``p*_k`` (its model is the true generative one), posterior mean.

Analysis (:func:`analyse`, :func:`stochastic_section`)
------------------------------------------------------
Mean absolute error ``mean_k |p_hat_k - p*_k|`` against time per method (median and
10-90 % band over seeds), the final maps side by side, and the *saturation*: the
fraction of the cells with ``0.1 < p* < 0.9`` whose estimate is below 0.05 or above 0.95.
No argument parsing here (:mod:`compare.cli.stochastic`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from baselines.occupancy_grid import LogOddsGrid, PStarGrid
from compare.core.record import STATUS_OK
from compare.core.specs import DatasetSpec, RunSpec, distinct_choices
from compare.data.scenarios import build_dataset
from compare.data.simulate import ScalingConfig, scaling_scenario
from compare.report import plots
from compare.report.tables import fmt_value, md_table
from hybrid.belief import pose_belief
from hybrid.contract import LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import Dataset, DatasetInfo, Grid, Step
from hybrid.errors import DataError
from hybrid.estimators import DiscreteComponentEstimator, EstimatorConfig
from hybrid.localization import AnchorEKF
from hybrid.validation import check_fields, param

__all__ = ["FREE", "OCCUPIED", "NOT_OBSERVED", "N_STATES", "N_SYMBOLS", "METHODS",
           "METHOD_LABELS", "FACTORY", "MAPPER", "DEFAULT_STEPS", "DEFAULT_SEEDS",
           "HISTORY_POINTS", "HISTORY_DECIMALS", "RECOVERY_MAE", "SATURATION_CLAIM",
           "SATURATION_BAND", "SATURATION_EPS", "OccupancySensor", "check_p_star",
           "draw_occupancy", "sense", "OccupancyInfo", "OccupancyStep", "OccupancyDataset",
           "occupancy_grid", "stochastic_dataset", "check_params", "observation_models",
           "OccupancyMapperConfig", "OccupancyMapper", "stochastic_specs", "MethodCurves",
           "analyse", "summary_rows", "verdict", "stochastic_section"]

#: symbols (and, for the first two, states) of a cell
FREE, OCCUPIED, NOT_OBSERVED = 0, 1, 2
N_STATES, N_SYMBOLS = 2, 3
#: the methods compared, in report order
METHODS: tuple[str, ...] = ("E1", "E2", "logodds", "bayes")
#: their names in the report
METHOD_LABELS: dict[str, str] = {"E1": "E1", "E2": "E2", "logodds": "log-odds",
                                 "bayes": "Bayes p*"}
#: the dataset factory and the method class of the runs
FACTORY = "compare.experiments.stochastic:stochastic_dataset"
MAPPER = "compare.experiments.stochastic:OccupancyMapper"
#: steps per run and seeds of the default experiment
DEFAULT_STEPS = 1500
DEFAULT_SEEDS = 10
#: map estimates kept per run for the error curves (``history_every = steps // this``):
#: the history (rounded to :data:`HISTORY_DECIMALS`) goes into every run's stats, hence
#: into ``results.json``
HISTORY_DECIMALS = 2
HISTORY_POINTS = 30
#: saturation is measured on cells with p* in this open interval ...
SATURATION_BAND: tuple[float, float] = (0.1, 0.9)
#: ... as the fraction whose estimate is below eps or above 1 - eps
SATURATION_EPS = 0.05


# ============================================================================ model
@dataclass(frozen=True)
class OccupancySensor:
    """The occupancy sensor's range-dependent confusion matrix (module docstring).

    Parameters
    ----------
    radius : float
        Sensing radius (m), > 0.
    p_near, p_far : float
        Probability of a correct reading at range 0 and at ``radius``,
        ``0.5 <= p_far <= p_near <= 1``.
    """

    radius: float = param(3.0, interval="(0, inf)")
    p_near: float = param(0.95, interval="[0.5, 1]")
    p_far: float = param(0.65, interval="[0.5, 1]")

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.p_far <= self.p_near:
            raise ValueError(f"need 0.5 <= p_far <= p_near <= 1, got p_near={self.p_near}, "
                             f"p_far={self.p_far}")

    def p_correct(self, r: ArrayLike) -> NDArray[np.float64]:
        """``c(r) 1[r <= radius]``: probability of a correct reading at range ``r`` (m)."""
        r = np.asarray(r, dtype=float)
        c = self.p_near - (self.p_near - self.p_far) * r / self.radius
        return np.where(r <= self.radius, c, 0.0)

    def p_unseen(self, r: ArrayLike) -> NDArray[np.float64]:
        """``1[r > radius]``: probability of the symbol "not observed"."""
        return (np.asarray(r, dtype=float) > self.radius).astype(float)

    @staticmethod
    def matrix(correct: ArrayLike, unseen: ArrayLike) -> NDArray[np.float64]:
        """Confusion matrices from ``P(correct)`` and ``P(not observed)``, shape (..., 3, 2).

        ``[..., s, j] = p(symbol s | state j)``; with ``correct + unseen <= 1`` every
        column sums to one.
        """
        c = np.asarray(correct, dtype=float)
        u = np.broadcast_to(np.asarray(unseen, dtype=float), c.shape)
        w = 1.0 - c - u
        out = np.empty(c.shape + (N_SYMBOLS, N_STATES))
        out[..., FREE, FREE] = c
        out[..., OCCUPIED, OCCUPIED] = c
        out[..., OCCUPIED, FREE] = w
        out[..., FREE, OCCUPIED] = w
        out[..., NOT_OBSERVED, :] = u[..., None]
        return out

    def confusion(self, r: ArrayLike) -> NDArray[np.float64]:
        """``C(r)``, shape ``r.shape + (3, 2)``."""
        return self.matrix(self.p_correct(r), self.p_unseen(r))


def check_p_star(p_star: ArrayLike, n_cells: int | None = None) -> NDArray[np.float64]:
    """Validate occupancy probabilities: finite, in ``[0, 1]``, one per cell.

    Raises
    ------
    ValueError
        Naming the first offending cell, or the length mismatch.
    """
    p = np.asarray(p_star, dtype=float)
    if p.ndim != 1:
        raise ValueError(f"p_star must be 1-D (one probability per cell), got shape {p.shape}")
    if n_cells is not None and p.size != n_cells:
        raise ValueError(f"p_star has {p.size} values for {n_cells} cells")
    bad = np.flatnonzero(~(np.isfinite(p) & (p >= 0.0) & (p <= 1.0)))
    if bad.size:
        k = int(bad[0])
        raise ValueError(f"p_star of cell {k} is {p[k]}: must be a probability in [0, 1]")
    return p


def draw_occupancy(p_star: ArrayLike, n_steps: int, rng: np.random.Generator
                   ) -> NDArray[np.bool_]:
    """Occupancy ``o[t, k] ~ Bernoulli(p*_k)``, independent over steps and cells, (T, M)."""
    p = check_p_star(p_star)
    return rng.random((int(n_steps), p.size)) < p


def sense(positions: ArrayLike, centres: ArrayLike, occupied: ArrayLike,
          sensor: OccupancySensor, rng: np.random.Generator) -> NDArray[np.int8]:
    """The sensor's symbols for every cell at every step, shape (T, M), int8.

    Parameters
    ----------
    positions : array_like, shape (T, 2)
        True robot positions (m).
    centres : array_like, shape (M, 2)
        Cell centres (m).
    occupied : array_like of bool, shape (T, M)
    sensor : OccupancySensor
    rng : numpy.random.Generator
    """
    x = np.asarray(positions, dtype=float)
    c = np.asarray(centres, dtype=float)
    o = np.asarray(occupied, dtype=bool)
    r = np.hypot(x[:, None, 0] - c[None, :, 0], x[:, None, 1] - c[None, :, 1])  # (T, M)
    correct = rng.random(r.shape) < sensor.p_correct(r)
    sym = np.where(correct == o, OCCUPIED, FREE).astype(np.int8)  # correct: report o
    sym[r > sensor.radius] = NOT_OBSERVED
    return sym


# ============================================================================ data
@dataclass(frozen=True, eq=False)
class OccupancyInfo(DatasetInfo):
    """:class:`~hybrid.data.DatasetInfo` plus what a mapper knows of the environment:
    its grid and the sensor model (never ``p*``)."""

    occ_grid: Grid | None = None
    occ_sensor: OccupancySensor = field(default_factory=OccupancySensor)

    def check_step(self, step: Step) -> None:
        """:meth:`DatasetInfo.check_step`, plus the occupancy symbols: an
        :class:`OccupancyStep` with integer symbols in ``0..2``, one per cell."""
        super().check_step(step)
        t = step.index
        n = 0 if self.occ_grid is None else self.occ_grid.n_cells
        sym = np.asarray(step.symbols if isinstance(step, OccupancyStep) else None)
        if sym.shape != (n,) or not np.issubdtype(sym.dtype, np.integer):
            raise DataError(f"an occupancy step needs integer symbols of shape ({n},), "
                            f"got {sym.shape} {sym.dtype}", step=t)
        bad = np.flatnonzero((sym < 0) | (sym >= N_SYMBOLS))
        if bad.size:
            raise DataError(f"cell {int(bad[0])}: symbol {int(sym[bad[0]])} not in 0..2",
                            step=t)


@dataclass(frozen=True, eq=False)
class OccupancyStep(Step):
    """:class:`~hybrid.data.Step` plus ``symbols`` (M,) int8: the occupancy sensor's
    symbol for every cell at pose ``index + 1``."""

    symbols: NDArray[np.int8] = field(default_factory=lambda: np.zeros(0, dtype=np.int8))


@dataclass(frozen=True, eq=False)
class OccupancyDataset(Dataset):
    """A robot dataset plus the occupancy experiment.

    Attributes
    ----------
    occ_grid : Grid
        The occupancy grid (M cells, row-major).
    occ_sensor : OccupancySensor
    occ_symbols : ndarray of int8, shape (T, M)
        Symbol of every cell after every step.
    p_star : ndarray, shape (M,)
        The true occupancy probabilities (ground truth; not in :attr:`info`).
    """

    occ_grid: Grid | None = None
    occ_sensor: OccupancySensor = field(default_factory=OccupancySensor)
    occ_symbols: NDArray[np.int8] | None = None
    p_star: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.occ_grid is None or self.occ_symbols is None or self.p_star is None:
            raise DataError("an occupancy dataset needs occ_grid, occ_symbols and p_star")
        M = self.occ_grid.n_cells
        check_p_star(self.p_star, M)
        s = np.asarray(self.occ_symbols)
        if s.shape != (self.n_steps, M):
            raise DataError(f"occ_symbols must have shape {(self.n_steps, M)}, got {s.shape}")

    @property
    def info(self) -> OccupancyInfo:
        """The mapper's static information (no ground truth)."""
        base = super().info
        return OccupancyInfo(**{f.name: getattr(base, f.name)
                                for f in dataclasses.fields(DatasetInfo)},
                             occ_grid=self.occ_grid, occ_sensor=self.occ_sensor)

    def step(self, t: int) -> OccupancyStep:
        """Step ``t`` with the occupancy symbols at pose ``t + 1``."""
        s = super().step(t)
        assert self.occ_symbols is not None  # checked in __post_init__
        return OccupancyStep(**{f.name: getattr(s, f.name) for f in dataclasses.fields(Step)},
                             symbols=self.occ_symbols[t])

    def truncated(self, n_steps: int) -> OccupancyDataset:
        """The first ``n_steps`` steps, occupancy symbols included."""
        base = super().truncated(n_steps)
        # all three checked in __post_init__
        assert self.occ_grid is not None and self.occ_symbols is not None
        assert self.p_star is not None
        return _with_occupancy(base, self.occ_grid, self.occ_sensor,
                               self.occ_symbols[:base.n_steps], self.p_star)


def _with_occupancy(base: Dataset, grid: Grid, sensor: OccupancySensor,
                    symbols: NDArray[np.int8], p_star: NDArray[np.float64]
                    ) -> OccupancyDataset:
    kw = {f.name: getattr(base, f.name) for f in dataclasses.fields(Dataset)}
    return OccupancyDataset(**kw, occ_grid=grid, occ_sensor=sensor, occ_symbols=symbols,
                            p_star=p_star)


def occupancy_grid(side: float, cell_size: float) -> Grid:
    """The occupancy grid over ``[0, side]^2`` with square cells of ``cell_size`` (m).

    Raises
    ------
    ValueError
        ``side`` is not a positive multiple of ``cell_size``.
    """
    ok = side > 0 and cell_size > 0 and math.isfinite(side) and math.isfinite(cell_size)
    n = round(side / cell_size) if ok else 0
    if not (n >= 1 and math.isclose(n * cell_size, side, rel_tol=1e-9)):
        raise ValueError(f"side {side} must be a positive multiple of cell_size {cell_size}")
    return Grid(0.0, 0.0, float(side), float(side), n, n)


def stochastic_dataset(rng: np.random.Generator, *, n_steps: int = DEFAULT_STEPS,
                       side: float = 20.0, cell_size: float = 1.0,
                       trajectory: str = "lawnmower", lane_spacing: float = 4.0,
                       speed: float = 1.0, n_anchors: int = 9, max_range: float = 6.0,
                       sigma_range: float = 0.3, sigma_bearing: float = math.radians(3.0),
                       odometry_sigma: tuple[float, float, float] = (0.05, 0.02, 0.01),
                       sense_radius: float = 3.0, p_near: float = 0.95, p_far: float = 0.65,
                       p_star: tuple[float, ...] | None = None, p_star_low: float = 0.0,
                       p_star_high: float = 1.0) -> OccupancyDataset:
    """Dataset factory of the stochastic environment (``DatasetSpec.make(FACTORY, ...)``).

    Parameters
    ----------
    rng : numpy.random.Generator
        Split into independent streams for the robot, ``p*``, the occupancy and the
        sensor.
    n_steps : int
        Steps T.
    side, cell_size : float
        The square domain ``[0, side]^2`` and the occupancy cell size (m); ``side`` a
        multiple of ``cell_size``.
    trajectory : {"lawnmower", "circle"}
    lane_spacing, speed : float
        Lawnmower lane spacing (m; also the inset of the path from the edge, halved)
        and speed (m per step).
    n_anchors, max_range, sigma_range, sigma_bearing, odometry_sigma
        The robot's localization set-up (:class:`compare.data.simulate.ScalingConfig`): K
        anchors on a lattice, known a priori.
    sense_radius, p_near, p_far : float
        :class:`OccupancySensor`.
    p_star : tuple of float, optional
        ``p*`` per cell (row-major, M values); default uniform on
        ``[p_star_low, p_star_high]``.

    Returns
    -------
    OccupancyDataset
    """
    if trajectory not in ("lawnmower", "circle"):
        raise ValueError(f"trajectory must be 'lawnmower' or 'circle', got {trajectory!r}")
    if not (0.0 <= p_star_low <= p_star_high <= 1.0):
        raise ValueError(f"need 0 <= p_star_low <= p_star_high <= 1, got {p_star_low}, "
                         f"{p_star_high}")
    sensor = OccupancySensor(radius=sense_radius, p_near=p_near, p_far=p_far)
    grid = occupancy_grid(side, cell_size)
    if p_star is not None:
        p_true = check_p_star(p_star, grid.n_cells).copy()
    r_robot, r_p, r_occ, r_sense = rng.spawn(4)
    if p_star is None:
        p_true = r_p.uniform(p_star_low, p_star_high, grid.n_cells)
    cfg = ScalingConfig(n_landmarks=int(n_anchors), n_anchors=int(n_anchors), side=float(side),
                        cell_size=float(cell_size), trajectory=trajectory,
                        n_steps=int(n_steps), lane_spacing=float(lane_spacing),
                        speed=float(speed), max_range=float(max_range),
                        sigma_range=float(sigma_range), sigma_bearing=float(sigma_bearing),
                        # three floats: ScalingConfig checks the length
                        odometry_sigma=cast(tuple[float, float, float],
                                            tuple(float(v) for v in odometry_sigma)),
                        anchors_known=True, anchor_layout="lattice", min_range=0.0)
    base = scaling_scenario(cfg, rng=r_robot)
    assert base.true_poses is not None  # a simulated dataset carries its truth
    occupied = draw_occupancy(p_true, base.n_steps, r_occ)
    symbols = sense(base.true_poses[1:, :2], grid.centres(np.arange(grid.n_cells)), occupied,
                    sensor, r_sense)
    base = dataclasses.replace(base, name=f"stochastic(M={grid.n_cells}, {trajectory})",
                               meta={**base.meta, "scenario": "stochastic",
                                     "occ_cells": grid.n_cells})
    return _with_occupancy(base, grid, sensor, symbols, p_true)


# ============================================================================ eq. 8
def observation_models(mean_xy: ArrayLike, cov_xy: ArrayLike, centres: ArrayLike,
                       sensor: OccupancySensor, pose_grid: Grid, *, n_sigma: float = 5.0,
                       min_mass: float = 1e-6, step: int | None = None
                       ) -> NDArray[np.float64] | None:
    """Belief-averaged confusion matrices ``A^(k)`` (eq. 8) of the given cells.

    Parameters
    ----------
    mean_xy, cov_xy : array_like, shapes (2,), (2, 2)
        The EKF position marginal (m, m^2).
    centres : array_like, shape (n, 2)
        Centres of the cells (m).
    sensor : OccupancySensor
    pose_grid : Grid
        The grid over which the belief is integrated (:func:`hybrid.belief.pose_belief`).
    n_sigma, min_mass : float
        The belief's window and pruning (its retained mass is renormalised to one).
    step : int, optional
        For error messages.

    Returns
    -------
    A : ndarray, shape (n, 3, 2), or None
        ``A[i, s, j] = p(symbol s | cell i in state j)``; None when the belief has no
        mass on ``pose_grid``.
    """
    b = pose_belief(mean_xy, cov_xy, pose_grid, n_sigma=n_sigma, min_mass=min_mass, step=step)
    if b.mass.size == 0:
        return None
    w = b.mass / b.mass.sum()
    xs = b.centres()
    c = np.asarray(centres, dtype=float)
    r = np.hypot(c[:, None, 0] - xs[None, :, 0], c[:, None, 1] - xs[None, :, 1])  # (n, S)
    return sensor.matrix(sensor.p_correct(r) @ w, sensor.p_unseen(r) @ w)


# ============================================================================ methods
@dataclass(frozen=True)
class OccupancyMapperConfig:
    """Configuration of :class:`OccupancyMapper`.

    Parameters
    ----------
    method : {"E1", "E2", "logodds", "bayes"}
    gate : bool
        E1/E2: the reliable-sensor gate A1 (default on).
    gate_epsilon : float
        E1/E2: the gate's margin.
    n_bins : int
        ``"bayes"``: number of ``p`` values.
    l_max : float
        ``"logodds"``: clamp of the log-odds (default inf: none).
    pose_cell : float
        Cell size (m) of the pose grid the belief is integrated over.
    n_sigma : float
        Cells beyond ``radius + n_sigma`` position standard deviations of the estimate
        are not processed; also the belief's window.
    history_every : int
        Steps between the map estimates kept for the error curves.
    """

    method: str = param("E1", one_of=METHODS)
    gate: bool = True
    gate_epsilon: float = 0.0
    n_bins: int = 101
    l_max: float = float("inf")
    pose_cell: float = param(0.05, interval="(0, inf)")
    n_sigma: float = param(5.0, interval="(0, inf)")
    history_every: int = param(10, integer=True, interval="[1, inf)")

    def __post_init__(self) -> None:
        check_fields(self)


class OccupancyMapper(Mapper):
    """The anchor EKF plus one per-cell occupancy estimator (module docstring).

    Needs an :class:`OccupancyInfo` (an :class:`OccupancyDataset`'s ``info``) and
    :class:`OccupancyStep` steps. :meth:`stats` carries the estimated map ``p_hat``
    (M,) and its history (C, M, rounded to :data:`HISTORY_DECIMALS` decimals) at
    ``history_steps`` (C,).
    """

    name: ClassVar[str] = "occupancy"
    config_class: ClassVar[type] = OccupancyMapperConfig

    def __init__(self, info: DatasetInfo, config: OccupancyMapperConfig | None = None, *,
                 rng: np.random.Generator | None = None) -> None:
        cfg = OccupancyMapperConfig() if config is None else config
        super().__init__(info, cfg, rng=rng)
        if not isinstance(info, OccupancyInfo) or info.occ_grid is None:
            raise ValueError("OccupancyMapper needs a stochastic-environment dataset "
                             f"({FACTORY}); got {type(info).__name__} without an occupancy "
                             f"grid")
        self.grid = info.occ_grid
        self.sensor = info.occ_sensor
        self.M = self.grid.n_cells
        self.centres = self.grid.centres(np.arange(self.M))
        d = info.domain
        pad = 2.0
        nx = max(1, math.ceil((d.x_max - d.x_min + 2 * pad) / cfg.pose_cell))
        ny = max(1, math.ceil((d.y_max - d.y_min + 2 * pad) / cfg.pose_cell))
        self.pose_grid = Grid(d.x_min - pad, d.y_min - pad, d.x_min - pad + nx * cfg.pose_cell,
                              d.y_min - pad + ny * cfg.pose_cell, nx, ny)
        self.ekf = AnchorEKF(info)
        self._est: Any = None
        if cfg.method in ("E1", "E2"):
            self._est = DiscreteComponentEstimator(
                N_STATES, N_SYMBOLS, EstimatorConfig(estimator=cfg.method, gate=cfg.gate,
                                                     gate_epsilon=cfg.gate_epsilon))
            self._est.add_components(np.full(self.M, N_STATES), np.full(self.M, N_SYMBOLS))
        elif cfg.method == "logodds":
            self._est = LogOddsGrid(self.M, l_max=cfg.l_max)
        else:
            self._est = PStarGrid(self.M, n_bins=cfg.n_bins)
        self._t = 0
        self._n_obs = 0
        self._n_accepted = 0
        self._n_rejected = 0
        self._no_belief = 0
        self._hist: list[NDArray[np.float32]] = []
        self._hist_steps: list[int] = []
        self._record()

    # ------------------------------------------------------------------ estimates
    def occupancy(self) -> NDArray[np.float64]:
        """The estimated ``p*`` map, shape (M,)."""
        m = self.config.method
        if m in ("E1", "E2"):
            return self._est.estimate()[:, OCCUPIED]
        if m == "logodds":
            return self._est.probabilities()
        return self._est.mean()

    def _record(self) -> None:
        self._hist.append(self.occupancy().astype(np.float32))
        self._hist_steps.append(self._t)

    # ------------------------------------------------------------------ contract
    def _update(self, step: Step) -> None:
        """Anchor EKF prediction and update, then the occupancy update of the cells near
        the estimated pose (eq. 8 models, eqs. 10-13 or the baselines' rules); the step
        was validated by :meth:`OccupancyInfo.check_step`."""
        t = step.index
        sym = np.asarray(step.symbols)  # type: ignore[attr-defined]
        self.ekf.predict(np.asarray(step.odometry, float), np.asarray(step.odometry_cov, float))
        self.ekf.update(t, np.asarray(step.landmark_ids), np.asarray(step.z, float),
                        np.asarray(step.z_cov, float))
        mean, cov = self.ekf.pose_mean[:2], self.ekf.pose_cov[:2, :2]
        reach = self.sensor.radius + self.config.n_sigma * math.sqrt(
            max(float(np.linalg.eigvalsh(cov)[-1]), 0.0)) + self.config.pose_cell
        d = np.hypot(self.centres[:, 0] - mean[0], self.centres[:, 1] - mean[1])
        cells = np.flatnonzero(d <= reach)
        A = None
        if cells.size:
            A = observation_models(mean, cov, self.centres[cells], self.sensor,
                                   self.pose_grid, n_sigma=self.config.n_sigma, step=t)
            if A is None:
                self._no_belief += 1
        if A is not None:
            s = sym[cells].astype(np.int64)
            self._n_obs += cells.size
            if self.config.method in ("E1", "E2"):
                status = self._est.update(cells, A, s, step=t)
                self._n_accepted += int(np.count_nonzero(status == 0))
                self._n_rejected += int(np.count_nonzero(status == 1))
            else:
                lik = A[np.arange(cells.size), s, :]  # (p(z | free), p(z | occ))
                self._est.update(cells, lik, step=t)
                self._n_accepted += cells.size
        self._t = t + 1
        if self._t % self.config.history_every == 0:
            self._record()

    def finish(self) -> None:
        """Record the final map if the last step was not a history step."""
        if self._hist_steps[-1] != self._t:
            self._record()

    def pose(self) -> PoseEstimate:
        """The anchor EKF's pose."""
        return PoseEstimate(self.ekf.pose_mean, self.ekf.pose_cov)

    def landmarks(self) -> LandmarkEstimates:
        """No landmarks are mapped (the anchors are known): an empty set."""
        return LandmarkEstimates(np.zeros(0, dtype=np.int64), np.zeros((0, 2)))

    def anchors(self) -> LandmarkEstimates:
        """The a priori anchors."""
        ids = np.asarray(self.info.anchor_ids, dtype=np.int64)
        pos = self.info.anchor_positions
        return LandmarkEstimates(ids, np.asarray(pos, float) if pos is not None
                                 else np.full((ids.size, 2), np.nan))

    def stats(self) -> dict[str, Any]:
        """Counters and the estimated map with its history (arrays, see the class)."""
        n = max(self._n_obs, 1)
        return {"p_hat": self.occupancy(),
                "history": np.round(np.stack(self._hist).astype(float), HISTORY_DECIMALS),
                "history_steps": np.asarray(self._hist_steps, dtype=np.int64),
                "occ_observations": float(self._n_obs),
                "occ_accepted_frac": self._n_accepted / n,
                "gate_rejected_frac": (self._n_rejected / n
                                       if self.config.method in ("E1", "E2") else math.nan),
                "steps_without_belief": float(self._no_belief)}


# ============================================================================ runs
def check_params(params: Mapping[str, Any]) -> None:
    """Validate :func:`stochastic_dataset` parameters without building the data (the
    sensor, the grid and ``p*``), so that a bad value stops a sweep before it starts.

    Raises
    ------
    ValueError
        Naming the parameter (and for ``p_star`` the cell).
    """
    import inspect

    sig = inspect.signature(stochastic_dataset)
    unknown = sorted(set(params) - set(sig.parameters) - {"rng"})
    if unknown:
        raise ValueError(f"unknown parameter(s) of stochastic_dataset: {', '.join(unknown)}")
    p = {k: v.default for k, v in sig.parameters.items()
         if v.default is not inspect.Parameter.empty}
    p.update(params)
    OccupancySensor(radius=float(p["sense_radius"]), p_near=float(p["p_near"]),
                    p_far=float(p["p_far"]))
    grid = occupancy_grid(float(p["side"]), float(p["cell_size"]))
    if p["p_star"] is not None:
        check_p_star(p["p_star"], grid.n_cells)


def stochastic_specs(seeds: Sequence[int], *, methods: Sequence[str] = METHODS,
                     steps: int = DEFAULT_STEPS, params: Mapping[str, Any] | None = None,
                     method_config: Mapping[str, Any] | None = None) -> list[Any]:
    """Run specs: every method x seed on the dataset of that seed.

    Parameters
    ----------
    seeds : sequence of int
    methods : sequence of {"E1", "E2", "logodds", "bayes"}
    steps : int
    params : mapping, optional
        Other parameters of :func:`stochastic_dataset`.
    method_config : mapping, optional
        Overrides of :class:`OccupancyMapperConfig` shared by every method (not
        ``method``); ``history_every`` defaults to ``steps // HISTORY_POINTS``.

    Raises
    ------
    ValueError
        An unknown or repeated method, or a parameter set by the arguments above.
    """
    methods = distinct_choices(methods, METHODS, "method")
    params = dict(params or {})
    if "n_steps" in params:
        raise ValueError("dataset parameter n_steps is set by --steps")
    check_params(params)
    mc = dict(method_config or {})
    if "method" in mc:
        raise ValueError("the method is set by --methods, not by a config override")
    mc.setdefault("history_every", max(1, int(steps) // HISTORY_POINTS))
    return [RunSpec(method=MAPPER, config=tuple({**mc, "method": m}.items()),
                    label=METHOD_LABELS[m],
                    dataset=DatasetSpec.make(FACTORY, seed=int(s), n_steps=int(steps),
                                             **params),
                    seed=int(s))
            for m in methods for s in seeds]


# ============================================================================ analysis
def _method_of(rec: Any) -> str:
    return str(dict(rec.spec.config).get("method", "?"))


def _saturated(p_hat: NDArray, p_star: NDArray) -> NDArray[np.float64]:
    """Saturated fraction of each map ``p_hat[..., M]`` (NaN: no mid-range cell)."""
    lo, hi = SATURATION_BAND
    mid = (p_star > lo) & (p_star < hi)
    q = np.asarray(p_hat)[..., mid]
    if not mid.any():
        return np.full(q.shape[:-1], np.nan)
    return np.mean((q < SATURATION_EPS) | (q > 1.0 - SATURATION_EPS), axis=-1)


@dataclass
class MethodCurves:
    """One method's results over its runs (rows: ok runs).

    Attributes
    ----------
    method : str
    seeds : list of int
    steps : ndarray of int64, shape (C,)
    mae : ndarray, shape (n_runs, C)
        ``mean_k |p_hat_k(t) - p*_k|`` at ``steps``.
    sat : ndarray, shape (n_runs, C)
        The saturated fraction (below) at ``steps``.
    final_mae, final_rmse, saturated : ndarray, shape (n_runs,)
        At the end; ``saturated``: fraction of the cells with ``p*`` in
        :data:`SATURATION_BAND` estimated below / above :data:`SATURATION_EPS` /
        ``1 - SATURATION_EPS``.
    gate_rejected : ndarray, shape (n_runs,)
    step_us : ndarray, shape (n_runs,)
        Median step CPU time (us).
    p_hat : ndarray, shape (M,)
        The first run's final map (for the figure).
    """

    method: str
    seeds: list[int]
    steps: NDArray[np.int64]
    mae: NDArray[np.float64]
    sat: NDArray[np.float64]
    final_mae: NDArray[np.float64]
    final_rmse: NDArray[np.float64]
    saturated: NDArray[np.float64]
    gate_rejected: NDArray[np.float64]
    step_us: NDArray[np.float64]
    p_hat: NDArray[np.float64]


def _truth(rec: Any, cache: dict) -> tuple[NDArray[np.float64], Grid]:
    key = rec.spec.dataset.key()
    if key not in cache:
        d = rec.spec.dataset
        ds = build_dataset(d.source, d.seed, d.param_dict, d.steps)
        if not isinstance(ds, OccupancyDataset):
            raise TypeError(f"{d.source!r} did not build an occupancy dataset")
        assert ds.p_star is not None and ds.occ_grid is not None  # __post_init__
        cache[key] = (np.asarray(ds.p_star, dtype=np.float64), ds.occ_grid)
    return cache[key]


def analyse(results: Sequence[Any]) -> tuple[dict[str, MethodCurves],
                                              tuple[NDArray, Grid] | None]:
    """Per method (in :data:`METHODS` order) its curves; and the first seed's truth
    ``(p*, grid)`` for the map figure (None without usable runs).

    The truth is rebuilt from each run's dataset recipe (deterministic in its seed).
    """
    cache: dict = {}
    by: dict[str, list[Any]] = {}
    for r in results:
        if (r.spec.method == MAPPER and r.status == STATUS_OK
                and "history" in r.stats):
            by.setdefault(_method_of(r), []).append(r)
    if not by:
        return {}, None
    first_seed = min(r.spec.seed for rs in by.values() for r in rs)
    out: dict[str, MethodCurves] = {}
    first_truth = None
    for m in [m for m in METHODS if m in by]:
        recs = sorted(by[m], key=lambda r: r.spec.seed)
        steps = np.asarray(recs[0].stats["history_steps"], dtype=np.int64)
        C = min(len(np.asarray(r.stats["history_steps"])) for r in recs)
        steps = steps[:C]
        mae = np.full((len(recs), C), np.nan)
        satc = np.full((len(recs), C), np.nan)
        fm, fr, sat, gr, su = (np.full(len(recs), np.nan) for _ in range(5))
        p_first = None
        for i, r in enumerate(recs):
            p_star, grid = _truth(r, cache)
            h = np.asarray(r.stats["history"], dtype=float)[:C]
            mae[i] = np.mean(np.abs(h - p_star[None, :]), axis=1)
            satc[i] = _saturated(h, p_star)
            ph = np.asarray(r.stats["p_hat"], dtype=float)
            fm[i] = float(np.mean(np.abs(ph - p_star)))
            fr[i] = float(np.sqrt(np.mean((ph - p_star) ** 2)))
            sat[i] = float(_saturated(ph, p_star))
            gr[i] = float(r.stats.get("gate_rejected_frac", math.nan))
            su[i] = float(r.metrics.get("cpu_step_median_us", math.nan))
            if r.spec.seed == first_seed and p_first is None:
                p_first = ph
                if first_truth is None:
                    first_truth = (p_star, grid)
        out[m] = MethodCurves(method=m, seeds=[r.spec.seed for r in recs], steps=steps,
                              mae=mae, sat=satc, final_mae=fm, final_rmse=fr, saturated=sat,
                              gate_rejected=gr, step_us=su,
                              p_hat=p_first if p_first is not None else
                              np.asarray(recs[0].stats["p_hat"], dtype=float))
    if first_truth is None:
        r0 = next(iter(by.values()))[0]
        first_truth = _truth(r0, cache)
    return out, first_truth


def _mean(a: ArrayLike) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.nanmean(a)) if np.isfinite(a).any() else math.nan


def _sd(a: ArrayLike) -> float:
    v = np.asarray(a, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.std(ddof=1)) if v.size > 1 else math.nan


def summary_rows(curves: Mapping[str, MethodCurves]) -> list[dict[str, Any]]:
    """One row per method: means over runs (and the spread of the final MAE)."""
    rows = []
    for m, c in curves.items():
        half = c.mae[:, : max(1, c.mae.shape[1] // 2)]
        rows.append({"method": METHOD_LABELS[m], "key": m, "runs": len(c.seeds),
                     "mae_end": _mean(c.final_mae), "mae_end_sd": _sd(c.final_mae),
                     "mae_half": _mean(half[:, -1]), "rmse_end": _mean(c.final_rmse),
                     "saturated": _mean(c.saturated), "gate_rejected": _mean(c.gate_rejected),
                     "step_us": _mean(c.step_us), "half_step": int(c.steps[half.shape[1] - 1])})
    return rows


#: "E1/E2 recover p*": their mean final MAE is below this
RECOVERY_MAE = 0.1
#: "the static-world grid saturates": this fraction of mid-range cells or more is pinned
SATURATION_CLAIM = 0.5


def verdict(curves: Mapping[str, MethodCurves]) -> tuple[bool, str]:
    """Whether the claim held, and a sentence with the numbers.

    Held: E1 and E2 (those run) end with a mean MAE below :data:`RECOVERY_MAE`, and the
    log-odds grid (if run) pins at least :data:`SATURATION_CLAIM` of the cells with
    ``p*`` in :data:`SATURATION_BAND` to within :data:`SATURATION_EPS` of 0 or 1.
    """
    rows = {r["key"]: r for r in summary_rows(curves)}
    if not rows:
        return False, "Stationary random environment: not tested (no successful run)."
    ours = [k for k in ("E1", "E2") if k in rows]
    ok_ours = bool(ours) and all(rows[k]["mae_end"] < RECOVERY_MAE for k in ours)
    ok_sat = "logodds" not in rows or rows["logodds"]["saturated"] >= SATURATION_CLAIM
    held = ok_ours and ok_sat
    lo, hi = SATURATION_BAND
    parts = [f"{rows[k]['method']} mean absolute error of p* {rows[k]['mae_end']:.3f} "
             f"(RMSE {rows[k]['rmse_end']:.3f})" for k in rows]
    sat = [f"{rows[k]['method']} {rows[k]['saturated']:.2f}" for k in rows]
    n = sorted({r["runs"] for r in rows.values()})
    sentence = (f"Stationary random environment {'held' if held else 'did not hold'} "
                f"({'/'.join(map(str, n))} run(s) per method): at the end, "
                f"{'; '.join(parts)}; fraction of the cells with {lo:g} < p* < {hi:g} "
                f"estimated below {SATURATION_EPS:g} or above {1 - SATURATION_EPS:g}: "
                f"{', '.join(sat)} (claim: E1/E2 error < {RECOVERY_MAE:g}, log-odds "
                f"saturated fraction >= {SATURATION_CLAIM:g}).")
    return held, sentence


# ============================================================================ report
def stochastic_section(out_dir: str | Path, results: Sequence[Any], *,
                       figures: bool = True) -> list[str]:
    """The report section of ``splam stochastic`` (Markdown lines; figures written to
    ``<out_dir>/figures``)."""
    out = Path(out_dir)
    curves, truth = analyse(results)
    held, sentence = verdict(curves)
    lines = ["## Stationary random environment: estimating p* per cell", "",
             f"**Verdict.** {sentence}", "",
             "Each cell is occupied independently at every step with its own fixed p* "
             "(uniform in [0, 1] by default); the occupancy sensor reads every cell within "
             "its radius, correctly with a probability falling linearly with range, and "
             "the mapper attributes readings through the confusion matrix averaged over "
             "the anchor EKF's pose belief (eq. 8). E1/E2: the hybrid's component "
             "estimator (2 states, 3 symbols incl. 'not observed', gate A1); log-odds: "
             "the static-world occupancy grid (one fixed binary state per cell); Bayes "
             "p*: the Bayes posterior over a discretised p* (the correct model, at O(G) "
             "per cell and observation). Error: mean over all cells of |estimate - p*|.",
             ""]
    if not curves:
        return lines
    rows = summary_rows(curves)
    lo, hi = SATURATION_BAND
    body = [[r["method"], str(r["runs"]), fmt_value(r["mae_half"], ".3f"),
             fmt_value(r["mae_end"], ".3f"), fmt_value(r["mae_end_sd"], ".3f"),
             fmt_value(r["rmse_end"], ".3f"), fmt_value(r["saturated"], ".2f"),
             fmt_value(r["gate_rejected"], ".3f"), fmt_value(r["step_us"], ".0f")]
            for r in rows]
    lines.append(md_table(
        ["method", "runs", f"MAE at step {rows[0]['half_step']}", "MAE at the end",
         "MAE sd over runs", "RMSE at the end",
         f"saturated ({lo:g} < p* < {hi:g}, est. < {SATURATION_EPS:g} or > "
         f"{1 - SATURATION_EPS:g})", "gate rejected (fraction)", "step median, CPU (us)"], body))
    lines += ["", "Means over runs. Step times were measured on a machine possibly shared "
              "with other work: compare them only within one report.", ""]
    if figures and truth is not None:
        names = [METHOD_LABELS[m] for m in curves]
        styles = plots.method_styles(names)
        fig, axes = plots.new_figure(1, 2, width=5.6, height=4.2)
        for m, c in curves.items():
            n = METHOD_LABELS[m]
            plots.plot_band(axes[0, 0], c.steps, c.mae, n, style=styles[n], xlabel="step",
                            ylabel="mean |estimate - p*|")
            plots.plot_band(axes[0, 1], c.steps, c.sat, n, style=styles[n], xlabel="step",
                            ylabel=f"fraction of {lo:g} < p* < {hi:g} cells saturated")
        axes[0, 0].set_ylim(bottom=0.0)
        axes[0, 1].set_ylim(-0.02, 1.02)
        plots.set_title(axes[0, 0], "Error of the p* map against time")
        plots.set_title(axes[0, 1], f"Estimates below {SATURATION_EPS:g} or above "
                                    f"{1 - SATURATION_EPS:g}")
        plots.save_figure(fig, out / "figures" / "stochastic_error")
        p_star, grid = truth
        panels = [("truth p*", p_star)] + [(METHOD_LABELS[m], c.p_hat)
                                           for m, c in curves.items()]
        fig, axes = plots.new_figure(1, len(panels), width=3.0, height=3.0)
        im = None
        for ax, (title, p) in zip(axes[0], panels, strict=True):
            im = ax.imshow(np.asarray(p).reshape(grid.ny, grid.nx), origin="lower",
                           extent=(grid.x_min, grid.x_max, grid.y_min, grid.y_max),
                           vmin=0.0, vmax=1.0, cmap="viridis")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            plots.set_title(ax, title)
        assert im is not None  # panels holds the truth map at least
        fig.colorbar(im, ax=list(axes[0]), shrink=0.8, label="P(occupied)")
        plots.save_figure(fig, out / "figures" / "stochastic_maps")
        seed = min(curves[next(iter(curves))].seeds)
        lines += ["**Error of the estimated p* map, and the saturated fraction, against "
                  "time** (median over runs, 10-90 % band). A saturated E1/E2 estimate is "
                  "noise clipped by the simplex constraint and its fraction falls as data "
                  "accumulate; the log-odds grid's fraction grows: it is its limit.", "",
                  "![error against time](figures/stochastic_error.png)",
                  "", f"**The maps at the end** (seed {seed})", "",
                  "![maps](figures/stochastic_maps.png)", ""]
    return lines
