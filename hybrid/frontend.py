"""The discretisation shared by the hybrid mapper and its Bayesian counterpart.

Per step, :class:`DiscreteFrontEnd` runs the Bayesian part (the anchor EKF,
eq. 3), forms the pose belief on the grid (design 2.2), registers landmarks
seen for the first time with their candidate cells (design 2.3), and turns
the step's other measurements into observed symbols (design 2.4) with their
belief-averaged observation models ``A^(k)`` (eq. 8, design 2.5). What is
done with them is the back end's business: stochastic approximation E1/E2
(:class:`hybrid.mapper.HybridMapper`) or a discrete Bayes posterior
(:class:`baselines.discrete_bayes.DiscreteBayesMapper`).

Layout. Components are stored with their valid candidate cells first (padding
``-1`` last), so that component ``k`` has states ``0..D_k-1``. Its models are
:mod:`hybrid.obsmodel`'s ``(D + 1, D)`` matrices as they come: symbol ``j < D`` is
candidate position ``j``, symbol ``D`` is "other" for every component, and the rows
``D_k..D-1`` of a component with ``D_k < D`` valid candidates are zero (symbols that
never occur). In :class:`hybrid.estimators.DiscreteComponentEstimator`'s terms every
component has ``D_k`` states and ``D + 1`` symbols, ``D_k..D`` being the extra ones;
no copy or reordering happens between the two.

Indices. The front end owns the component index space: component ``k`` is the
``k``-th landmark registered (:attr:`DiscreteFrontEnd.component_ids`), and a back end
activates its components in the order of :attr:`StepObservations.new`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hybrid import ekf_kernel
from hybrid.belief import gaussian_rect_prob, pose_belief
from hybrid.bivariate import TAIL as BVN_TAIL
from hybrid.cells import candidate_blocks, cell_coords
from hybrid.data import DatasetInfo, Grid, SensorKind, Step
from hybrid.errors import DataError
from hybrid.isam_core import ISAM2Core
from hybrid.localization import AnchorEKF, LocalizationConfig
from hybrid.models import inverse_range_bearing
from hybrid.obsmodel import (
    ObservationModels,
    ObsModelOptions,
    a1_cell_size,
    near_field_excess,
    observation_models_faithful,
    observation_models_fast,
    observed_symbols,
)
from hybrid.validation import Interval, Rule, check_fields, param

__all__ = ["DiscretisationConfig", "StepObservations", "DiscreteFrontEnd", "DomainWarning",
           "ReliableSensorWarning", "pose_lattice", "grid_with_cell"]

MODELS = ("faithful", "fast")
_POSITIVE = Rule(interval=Interval.parse("(0, inf)"))


_INT64_MAX = np.iinfo(np.int64).max

class DomainWarning(UserWarning):
    """The pose estimate or a first sighting fell outside the domain (valid data; counted)."""


class ReliableSensorWarning(UserWarning):
    """Assumption A1 (diagonal of ``A^(k)`` above 0.5) fails for most of a landmark's updates."""


def grid_with_cell(domain: Grid, cell: float) -> Grid:
    """The domain split into ``max(1, floor(extent / cell))`` cells per axis (cells >= ``cell``)."""
    nx = max(1, int(math.floor((domain.x_max - domain.x_min) / cell + 1e-9)))
    ny = max(1, int(math.floor((domain.y_max - domain.y_min) / cell + 1e-9)))
    return Grid(domain.x_min, domain.y_min, domain.x_max, domain.y_max, nx, ny)


def pose_lattice(domain: Grid, mean_xy: NDArray[np.float64], cov_xy: NDArray[np.float64],
                 n_sigma: float) -> Grid:
    """The domain's pose grid, extended by whole cells to hold the belief's window.

    Eq. 8 sums over the pose cells ``s`` of the belief; a vehicle near or beyond
    the domain's edge (valid data: the estimate may leave the domain) has belief
    mass in cells of the same lattice outside it. The lattice is extended (same
    cell size and alignment) to cover ``mean +- n_sigma * sd`` plus one cell, so
    that the faithful model never renormalises away mass that lies off the domain.

    Parameters
    ----------
    domain : Grid
        The dataset's domain and pose grid.
    mean_xy : ndarray, shape (2,)
        Position mean (world units).
    cov_xy : ndarray, shape (2, 2)
        Position covariance.
    n_sigma : float
        Window half-width in marginal standard deviations.

    Returns
    -------
    Grid
        ``domain`` itself when the window lies inside it, else the extended grid
        (its cell indices differ from the domain's).
    """
    wx, wy = domain.cell_size
    sx = math.sqrt(max(float(cov_xy[0, 0]), 0.0))
    sy = math.sqrt(max(float(cov_xy[1, 1]), 0.0))
    lo_x, hi_x = mean_xy[0] - n_sigma * sx - wx, mean_xy[0] + n_sigma * sx + wx
    lo_y, hi_y = mean_xy[1] - n_sigma * sy - wy, mean_xy[1] + n_sigma * sy + wy
    ax = max(0, math.ceil((domain.x_min - lo_x) / wx))
    bx = max(0, math.ceil((hi_x - domain.x_max) / wx))
    ay = max(0, math.ceil((domain.y_min - lo_y) / wy))
    by = max(0, math.ceil((hi_y - domain.y_max) / wy))
    if ax == bx == ay == by == 0:
        return domain
    return Grid(domain.x_min - ax * wx, domain.y_min - ay * wy, domain.x_max + bx * wx,
                domain.y_max + by * wy, domain.nx + ax + bx, domain.ny + ay + by)


def make_core(info: DatasetInfo, config: LocalizationConfig | None = None
              ) -> AnchorEKF | ISAM2Core:
    """The Bayesian part ``config.core`` selects: :class:`AnchorEKF` (``"ekf"``, eq. 3 as
    the paper) or :class:`hybrid.isam_core.ISAM2Core` (``"isam2"``: the pose chain and the
    anchors in iSAM2, incremental and sparse, for many jointly estimated anchors)."""
    config = config or LocalizationConfig()
    if config.core == "isam2":
        return ISAM2Core(info, config)
    return AnchorEKF(info, config)


@dataclass(frozen=True)
class DiscretisationConfig:
    """How the hybrid method discretises the problem.

    Attributes
    ----------
    map_refine : int
        The map grid is the domain's pose grid with each cell split
        ``map_refine x map_refine`` times (1: the same 20 x 20 grid as the paper).
    candidate_halfwidth : int
        ``w``: a landmark's candidate set is the ``(2w+1) x (2w+1)`` block of map
        cells around the cell its first observation points to (design 2.3).
    model : {"fast", "faithful"}
        ``"faithful"``: eq. 8 summed over the pose cells of the belief
        (:func:`hybrid.obsmodel.observation_models_faithful`). ``"fast"`` (default):
        the pose belief folded into one Gaussian, no sum over cells
        (:func:`hybrid.obsmodel.observation_models_fast`). Both are held to the same
        stated error, :func:`hybrid.obsmodel.model_error_bound`; their cost is
        measured by ``tests/benchmarks/test_bench_hybrid.py``.
    obs_model : ObsModelOptions
        Geometry (``"column"`` / ``"block"``) and heading kernels of the observation
        model (:class:`hybrid.obsmodel.ObsModelOptions`; nested key ``obs_model``).
    belief_n_sigma : float
        Window of the pose belief, in standard deviations (neglected mass is
        bounded by ``4 Phi(-n_sigma)``).
    belief_min_mass : float
        Pose cells with at most this mass are dropped from the faithful sum.
    localization : LocalizationConfig
        The anchor EKF's parameters.
    map_cell : float, "auto" or None
        Map cell side (world units). None (default): ``map_refine`` decides. A number:
        the domain is split into ``floor(extent / map_cell)`` cells per axis (cells at
        least that large; ``map_refine`` must then be 1). ``"auto"``: chosen from the
        sensor model so that assumption A1 holds at the typical range ``auto_range``:
        the smallest cell whose eq.-8 diagonal reaches ``auto_diagonal`` there
        (:func:`hybrid.obsmodel.a1_cell_size`), with the median measurement noise and
        the EKF pose covariance of the first step that measures a mapped landmark (the
        grid is fixed at that step, before any landmark is registered).
    auto_range : float or None
        Typical range for ``map_cell="auto"``; None: three quarters of the dataset's
        ``max_range`` (56% of the landmarks in a uniform disc are nearer) or, if that is
        infinite, the median range measured at that first step.
    auto_diagonal : float
        Diagonal ``map_cell="auto"`` aims for, in (0.5, 1); 0.6 leaves a 0.1 margin
        over A1's 0.5 for the pose uncertainty the run adds.
    near_field_margin : bool
        Add the stated near-field model error (:func:`hybrid.obsmodel.near_field_excess`
        of the distance from the estimate to the block and the range noise in cells)
        to the gate's threshold, so that a model accepted as satisfying A1 does so
        for the true process too (default on).
    a1_warn_after : int
        A landmark whose models violate A1 (some diagonal entry <= 0.5) in more than
        half of at least this many observations is reported
        (:class:`ReliableSensorWarning`, once per run); ``a1_failing_landmarks`` counts
        those in that state at the time of asking.
    relative_pose : bool
        Extension beyond the paper (design 2.12). The observation models and the gate use
        the pose covariance conditioned on the jointly estimated anchors near the vehicle
        (:meth:`hybrid.localization.AnchorEKF.relative_pose_cov`: at most
        ``relative_max_anchors`` within ``relative_radius`` sensor ranges) instead of the
        absolute marginal, which also holds the common drift of the whole anchor map: the
        map is built in the frame of the anchors around it. Off (the paper): the marginal.
    relative_radius : float
        Radius of the anchors conditioned on, in sensor ranges (``sensor_range``).
    relative_max_anchors : int
        At most this many (nearest) anchors are conditioned on.
    online_anchor_spacing : float or None
        Extension beyond the paper ("online anchors", design 2.12): a landmark seen for the
        first time whose first sighting projects farther than this many sensor ranges from
        every anchor (known or placed) joins the Bayesian part as a jointly estimated
        anchor instead of becoming a map component; within one step the sightings are
        taken in id order, each new anchor counting for the next. The number of anchors
        then grows with the explored area at a density set by the spacing: the dial
        between Bayesian and frequentist mapping. None (the paper): the dataset's anchors
        only.
    active_radius : float or None
        Extension beyond the paper (design 2.12): with many jointly estimated anchors the
        EKF core updates only the anchors within this many sensor ranges of the vehicle
        and keeps the others frozen, consistently (the Schmidt-Kalman update,
        :meth:`hybrid.localization.AnchorEKF.set_active_radius`): per-step cost linear,
        not quadratic, in the anchors. At least ``relative_radius``. The EKF core's
        option: the iSAM2 core, whose updates are sparse already, has no window and
        ignores it. None (the paper): every anchor is updated.
    sensor_range : float or None
        The range ``R`` the options above are measured in (world units); None: the
        dataset's ``max_range`` (an error if that is infinite and an option needs it).
    block_moves : bool
        Let candidate sets move (a deviation from the paper, whose ``C_k`` is fixed at
        the first sighting; off by default, and off the run is bit-identical to the
        paper's method). Every ``block_move_after`` sightings of a component (a window;
        the sighting that registered it is not one) its block is re-centred when (b)
        at least ``block_other_frac`` of the window's symbols were "other": on the cell
        of the mean of the window's projected sightings; else when (a) the back end's
        estimate (:attr:`DiscreteFrontEnd.block_mass`) has its most probable cell on
        the block's border (a side not at the grid's edge) with mass above
        ``block_border_mass``: on that cell (asked only when the window's mean
        projection is not in the block's interior, which spares most E1 solves). The
        window's counters restart whenever it closes, moved or not. The new block is
        clipped to the grid as at registration; a "move" to the same block is none. The
        sighting that moves a block is not an observation of it (as at registration),
        and the back end restarts the component (:attr:`StepObservations.moved`;
        :meth:`hybrid.estimators.DiscreteComponentEstimator.reset_components`).
        Default ``block_move_after=10``, ``block_other_frac=0.5``,
        ``block_border_mass=1.0`` (criterion (a) off, see below).
    block_move_after : int
        Sightings per move window (see ``block_moves``).
    block_other_frac : float
        Fraction of "other" symbols in a window that moves the block, in (0, 1].
    block_border_mass : float
        Estimated mass on a border cell that moves the block (criterion (a)), in
        (0, 1]; keep it above ``1 / D`` so that a uniform (restarted) estimate never
        moves. 1.0 (default) switches (a) off: the true cell is then in the block
        already, and the restart costs the history (measured on ``coverage`` M = 300,
        known anchors: 145 moves, mean P(true cell) 0.766 -> 0.720 with 0.5; 56 moves,
        0.723 with 0.9; criterion (b) alone moved nothing there, 0.766).
    """

    map_refine: int = param(1, integer=True, interval="[1, inf)")
    candidate_halfwidth: int = param(1, integer=True, interval="[0, inf)")
    model: str = param("fast", one_of=MODELS)
    obs_model: ObsModelOptions = field(default_factory=ObsModelOptions)
    belief_n_sigma: float = param(4.0, interval="(0, inf)")
    belief_min_mass: float = param(1e-9, interval="[0, 0.001)")
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)
    map_cell: float | str | None = None
    auto_range: float | None = param(None, interval="(0, inf)", optional=True)
    auto_diagonal: float = param(0.6, interval="(0.5, 1)")
    near_field_margin: bool = True
    a1_warn_after: int = param(10, integer=True, interval="[1, inf)")
    relative_pose: bool = False
    relative_radius: float = param(2.0, interval="(0, inf)")
    relative_max_anchors: int = param(6, integer=True, interval="[1, inf)")
    online_anchor_spacing: float | None = param(None, interval="(0, inf)", optional=True)
    active_radius: float | None = param(None, interval="(0, inf)", optional=True)
    sensor_range: float | None = param(None, interval="(0, inf)", optional=True)
    block_moves: bool = param(False, boolean=True)
    block_move_after: int = param(10, integer=True, interval="[1, inf)")
    block_other_frac: float = param(0.5, interval="(0, 1]")
    block_border_mass: float = param(1.0, interval="(0, 1]")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.map_cell is not None:
            if not (self.map_cell == "auto" or _POSITIVE.holds(self.map_cell)):
                raise ValueError(f"DiscretisationConfig.map_cell must be in (0, inf), 'auto' "
                                 f"or None, got {self.map_cell!r}")
            if self.map_refine != 1:
                raise ValueError("give either map_cell or map_refine, not both")
        if not isinstance(self.obs_model, ObsModelOptions):
            raise ValueError(f"DiscretisationConfig.obs_model must be an ObsModelOptions, got "
                             f"{type(self.obs_model).__name__}")


@dataclass(frozen=True, eq=False)
class StepObservations:
    """What one step gives the back end.

    Attributes
    ----------
    components : ndarray of intp, shape (n,)
        Front-end component indices observed at this step (distinct).
    new : ndarray of intp, shape (m,)
        Components registered at this step (their first sighting defines the
        candidate set and is not among ``components``).
    A : ndarray, shape (n, D + 1, D)
        ``A^(k)`` (eq. 8): states ``0..D_k-1`` (valid candidates first), symbol ``D``
        is "other"; rows ``D_k..D-1`` and columns ``D_k..D-1`` are zero.
    symbols : ndarray of int64, shape (n,)
        Observed symbols in ``0..D_k-1`` or ``D`` ("other").
    model_error : ndarray, shape (n,)
        Stated bound on ``A``'s near-field excess error per observation
        (:func:`hybrid.obsmodel.near_field_excess`; zeros when ``near_field_margin``
        is off): the reliable-sensor gate's extra margin.
    z, z_cov : ndarray, shapes (n, 2), (n, 2, 2)
        The measurements of ``components`` and their noise.
    pose_mean, pose_cov : ndarray, shapes (3,), (3, 3)
        The pose the symbols were projected from and the covariance the models used
        (:meth:`DiscreteFrontEnd.pose_for_models`).
    new_xy : ndarray, shape (m, 2)
        Where the first sightings of ``new`` project.
    moved : ndarray of intp, shape (r,)
        Components whose candidate block moved at this step
        (``DiscretisationConfig.block_moves``; empty when off). Their sighting is not
        among ``components`` (it moved the block, as a first sighting registers one);
        the back end restarts them on their new block.
    moved_n_states : ndarray of int64, shape (r,)
        ``D_k`` of the moved components' new blocks.
    """

    components: NDArray[np.intp]
    new: NDArray[np.intp]
    A: NDArray[np.float64]
    symbols: NDArray[np.int64]
    model_error: NDArray[np.float64] | None = None
    z: NDArray[np.float64] | None = None
    z_cov: NDArray[np.float64] | None = None
    pose_mean: NDArray[np.float64] | None = None
    pose_cov: NDArray[np.float64] | None = None
    new_xy: NDArray[np.float64] | None = None
    moved: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    moved_n_states: NDArray[np.int64] = field(
        default_factory=lambda: np.zeros(0, dtype=np.int64))


class DiscreteFrontEnd:
    """Anchor EKF, pose belief, candidate sets and ``A^(k)`` for a stream of steps.

    Parameters
    ----------
    info : DatasetInfo
    config : DiscretisationConfig, optional
    """

    def __init__(self, info: DatasetInfo, config: DiscretisationConfig | None = None) -> None:
        self.info = info
        self.config = config or DiscretisationConfig()
        self.ekf = make_core(info, self.config.localization)
        mc = self.config.map_cell
        self.map_grid: Grid = (info.domain.refine(self.config.map_refine) if mc in (None, "auto")
                               else grid_with_cell(info.domain, float(mc)))
        self._grid_pending = mc == "auto"  # fixed at the first step measuring a mapped landmark
        self.auto_cell: float | None = None  # the cell "auto" asked for (world units)
        w = self.config.candidate_halfwidth
        self.D = (2 * w + 1) ** 2
        self._lids = np.asarray(info.landmark_ids, dtype=np.int64)
        self._is_anchor = np.isin(self._lids, info.anchor_ids)
        if info.sensor is not SensorKind.RANGE_BEARING and not self._is_anchor.all():
            raise ValueError("the hybrid mapper's observation symbols need range-bearing "
                             "measurements; with range-only data every landmark must be an "
                             "anchor (localization only)")
        self._comp_of = np.full(len(self._lids), -1, dtype=np.intp)  # by landmark position
        self._cand = np.zeros((0, self.D), dtype=np.int64)
        self._ncand = np.zeros(0, dtype=np.int64)
        self._comp_lid = np.zeros(0, dtype=np.int64)
        self.n_components = 0
        self.n_outside = 0  # non-anchor sightings whose first projection fell off the domain
        self.n_anchor_measurements = 0
        self.last_outside_mass = 0.0  # pose-belief mass outside the domain, last step mapped
        self.max_outside_mass = 0.0
        self.n_steps_pose_outside = 0  # steps with landmarks and belief mass outside > 0.5
        self._warned_first_outside = False
        self._warned_pose_outside = False
        # assumption A1 per component: observations, violations, sum of the min diagonal
        self._a1_n = np.zeros(0, dtype=np.int64)
        self._a1_fail = np.zeros(0, dtype=np.int64)
        self._a1_dsum = np.zeros(0)
        self._a1_flag = np.zeros(0, dtype=bool)
        self._warned_a1 = False
        # extensions beyond the paper (design 2.12), in world units
        c = self.config
        self.n_online_anchors = 0
        # with every landmark an anchor (range-only data) there is no map: nothing to do
        mapping = not self._is_anchor.all()
        need_range = mapping and (c.relative_pose or c.online_anchor_spacing is not None
                                  or c.active_radius is not None)
        rng_ = c.sensor_range if c.sensor_range is not None else info.max_range
        if need_range and not math.isfinite(rng_):
            raise ValueError("relative_pose and online_anchor_spacing are in units of the "
                             "sensor range, and the dataset's max_range is infinite: give "
                             "DiscretisationConfig.sensor_range")
        self._relative_radius = (c.relative_radius * rng_ if c.relative_pose and mapping
                                 else None)
        self._online_spacing = (c.online_anchor_spacing * rng_
                                if c.online_anchor_spacing is not None and mapping else None)
        if c.active_radius is not None and mapping and isinstance(self.ekf, AnchorEKF):
            if c.relative_pose and c.active_radius < c.relative_radius:
                raise ValueError(f"active_radius ({c.active_radius}) must be at least "
                                 f"relative_radius ({c.relative_radius}): the anchors the "
                                 "pose is conditioned on must be active")
            self.ekf.set_active_radius(c.active_radius * rng_)
        self._init_block_moves()

    # ------------------------------------------------------------------ access
    @property
    def component_ids(self) -> NDArray[np.int64]:
        """Landmark id of each component, shape (M,)."""
        return self._comp_lid[:self.n_components].copy()

    @property
    def candidates(self) -> NDArray[np.int64]:
        """Candidate map cells per component, valid first, shape (M, D), ``-1`` padding."""
        return self._cand[:self.n_components].copy()

    @property
    def n_states(self) -> NDArray[np.int64]:
        """``D_k`` per component, shape (M,)."""
        return self._ncand[:self.n_components].copy()

    # ------------------------------------------------------------------ step
    def process(self, step: Step) -> StepObservations:
        """Consume one step; return the observations for the back end.

        The step must have passed :meth:`hybrid.data.DatasetInfo.check_step` for this
        front end's ``info`` (the mapper's entry point does that); nothing here
        re-validates it. The front end's state is changed only if the whole step
        succeeds.

        Never raises on valid data: a pose estimate outside the domain, a first
        sighting projecting outside it and a long stretch without anchors are
        counted and warned about once (:class:`DomainWarning`,
        :class:`hybrid.localization.ObservabilityWarning`) and the run goes on.

        Raises
        ------
        DataError
            A mapped landmark measured twice in one step (naming step and landmark).
        hybrid.errors.EstimationError
            A singular anchor update (impossible with positive definite noise).
        """
        t = step.index
        ids = np.asarray(step.landmark_ids, dtype=np.int64)
        pos = np.searchsorted(self._lids, ids)
        anchor = self._is_anchor[pos]
        mapped = np.sort(ids[~anchor])
        if len(mapped) > 1 and np.any(np.diff(mapped) == 0):
            # anchors may repeat (sequential EKF updates); a mapped landmark is one
            # observation symbol per step (eq. 9)
            dup = mapped[np.flatnonzero(np.diff(mapped) == 0)[0]]
            raise DataError("landmark measured twice in one step", step=t, landmark=int(dup))
        ekf_backup = self.ekf.snapshot()
        online = np.zeros(len(ids), dtype=bool)
        try:
            # Bayesian part (eq. 3): predict, then anchor measurements only
            self.ekf.predict(np.asarray(step.odometry, float), np.asarray(step.odometry_cov))
            if anchor.any():
                self.ekf.update(t, ids[anchor], step.z[anchor], step.z_cov[anchor])
            if self._online_spacing is not None and not anchor.all():
                online = self._online_anchors(ids, pos, anchor, step.z)
                if online.any():  # joint anchors from this first sighting (design 2.12)
                    self.ekf.add_anchors(ids[online])
                    self.ekf.update(t, ids[online], step.z[online], step.z_cov[online])
                    anchor = anchor | online
            obs = self._observations(t, ids[~anchor], pos[~anchor], step.z[~anchor],
                                     step.z_cov[~anchor])
        except Exception:
            self.ekf.restore(ekf_backup)
            raise
        if online.any():
            self._is_anchor[pos[online]] = True
            self.n_online_anchors += int(online.sum())
        self.n_anchor_measurements += int(anchor.sum())
        return obs

    def _online_anchors(self, ids: NDArray[np.int64], pos: NDArray[np.intp],
                        anchor: NDArray[np.bool_], z: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Which of this step's measurements start an online anchor (shape (n,)): landmarks
        never seen before whose sighting projects farther than the spacing from every
        anchor and from the online anchors chosen before them in this step."""
        cand = np.flatnonzero(~anchor & (self._comp_of[pos] < 0))
        out = np.zeros(len(ids), dtype=bool)
        if not len(cand):
            return out
        xy = inverse_range_bearing(self.ekf.pose_mean, z[cand])
        assert self._online_spacing is not None
        r = self._online_spacing
        far = ~self.ekf.anchors_within(xy, r)
        cand, xy = cand[far], xy[far]
        if len(cand) > 1:  # greedy among this step's (a handful of) new sightings
            keep = np.ones(len(cand), dtype=bool)
            for i in range(len(cand)):
                if keep[i]:
                    near = ((xy[i + 1:] - xy[i]) ** 2).sum(axis=1) <= r * r
                    keep[i + 1:] &= ~near
            cand = cand[keep]
        out[cand] = True
        return out

    def promote(self, ids: NDArray[np.int64], xy: NDArray[np.float64],
                cov: NDArray[np.float64]) -> None:
        """Make mapped landmarks ``ids`` (n,) fixed pseudo-anchors at ``xy`` (n, 2) with
        position covariance ``cov`` (n, 2, 2): their later measurements go to the anchor
        EKF (:meth:`hybrid.localization.AnchorEKF.add_known_anchors`), not to the back end.
        """
        pos = np.searchsorted(self._lids, ids)
        if not isinstance(self.ekf, AnchorEKF):
            raise ValueError("promotion needs the EKF core (localization.core='ekf')")
        self.ekf.add_known_anchors(ids, xy, cov)
        self._is_anchor[pos] = True

    def pose_for_models(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The pose mean (3,) and covariance (3, 3) the observation models and the gate
        use: the EKF's, the covariance conditioned on the nearby anchors when
        ``relative_pose`` is on (:class:`DiscretisationConfig`)."""
        if self._relative_radius is None:
            return self.ekf.pose_mean, self.ekf.pose_cov
        return self.ekf.pose_mean, self.ekf.relative_pose_cov(
            self._relative_radius, self.config.relative_max_anchors)

    def _observations(self, t: int, ids: NDArray[np.int64], pos: NDArray[np.intp],
                      z: NDArray[np.float64], R: NDArray[np.float64]) -> StepObservations:
        mu, P = self.pose_for_models()
        D = self.D
        if self._grid_pending and len(ids):
            self._resolve_auto_grid(z, R, P)
        comp = self._comp_of[pos]
        fresh = comp < 0
        # design 2.3: candidate block around the cell the first observation points to
        new_cand = np.zeros((0, D), dtype=np.int64)
        new_n = np.zeros(0, dtype=np.int64)
        new_xy = np.zeros((0, 2))
        n_out = 0
        if fresh.any():
            xy = inverse_range_bearing(mu, z[fresh])  # world_t_landmark, design 2.4
            inside = self.map_grid.contains(xy)
            n_out = int((~inside).sum())
            keep = np.flatnonzero(fresh)[inside]
            fresh = np.zeros_like(fresh)
            fresh[keep] = True
            new_cand, new_n = self._candidate_rows(xy[inside], step=t,
                                                   landmark_ids=ids[keep])
            new_xy = xy[inside]
        m0 = self.n_components
        comp = comp.copy()
        comp[fresh] = m0 + np.arange(int(fresh.sum()))
        # The sighting that defines C_k is not also counted as an observation of it (it
        # always falls in the centre cell: counting it would bias the estimate towards
        # that cell); updates start from the second sighting.
        sel = np.flatnonzero(comp >= 0)
        sel = sel[~fresh[sel]]
        comps = comp[sel]
        cand = self._cand[comps]
        zs, Rs = z[sel], R[sel]
        moves = self._plan_moves(mu, comps, zs, cand) if self.config.block_moves else None
        if moves is not None and len(moves.moved):  # a moved block's sighting is no update
            st = moves.stay
            sel, comps, cand, zs, Rs = sel[st], comps[st], cand[st], zs[st], Rs[st]
        if len(ids):
            # design 2.2: the belief's mass outside the domain is reported, never dropped.
            # A pose estimate outside the domain is valid data: the models below do not
            # need the vehicle inside it (the faithful one extends the pose lattice).
            # Computed only when the +-TAIL sd box meets the boundary: inside it the mass
            # outside is below 4 Phi(-TAIL) = 4.5e-19, under the resolution of 1 - p_dom.
            d = self.info.domain
            sd = np.sqrt(np.maximum(np.diag(P)[:2], 0.0)) * BVN_TAIL
            if (mu[0] - sd[0] > d.x_min and mu[0] + sd[0] < d.x_max
                    and mu[1] - sd[1] > d.y_min and mu[1] + sd[1] < d.y_max):
                outside_mass = 0.0
            else:
                p_dom = float(gaussian_rect_prob(mu[:2], P[:2, :2],
                                                 np.array([d.x_min, d.y_min]),
                                                 np.array([d.x_max, d.y_max])))
                outside_mass = min(max(1.0 - p_dom, 0.0), 1.0)
        if len(sel):
            models = self._models(t, mu, P, cand, Rs)
            A = models.A
            sym = observed_symbols(self.map_grid, mu, zs, cand)
            dmin = np.where(models.valid, models.diagonal(), np.inf).min(axis=1)   # (n,)
            if self.config.near_field_margin:
                err = near_field_excess(self._block_distance(mu, cand),
                                        np.sqrt(Rs[:, 0, 0]) / min(self.map_grid.cell_size))
            else:
                err = np.zeros(len(sel))
        else:
            A = np.zeros((0, D + 1, D))
            sym = np.zeros(0, dtype=np.int64)
            dmin = np.zeros(0)
            err = np.zeros(0)
        # commit (nothing above changed the front end's arrays)
        n_new = len(new_n)
        if n_new:
            self._grow(m0 + n_new)
            self._cand[m0:m0 + n_new] = new_cand
            self._ncand[m0:m0 + n_new] = new_n
            self._comp_lid[m0:m0 + n_new] = ids[fresh]
            self._comp_of[pos[fresh]] = comp[fresh]
            self.n_components += n_new
        self.n_outside += n_out
        if moves is not None:
            self._commit_moves(moves)
        if len(sel):
            self._a1_record(t, comps, dmin, zs, Rs, P)
        if n_out and not self._warned_first_outside:
            lid = int(ids[np.flatnonzero(comp < 0)[0]]) if (comp < 0).any() else -1
            warnings.warn(f"step {t}, landmark {lid}: first sighting projects outside the "
                          f"domain {self.info.domain}; the landmark is mapped from its first "
                          f"sighting inside (counted in first_sightings_outside_domain)",
                          DomainWarning, stacklevel=4)
            self._warned_first_outside = True
        if len(ids):
            self.last_outside_mass = outside_mass
            self.max_outside_mass = max(self.max_outside_mass, outside_mass)
            if outside_mass > 0.5:
                self.n_steps_pose_outside += 1
                if not self._warned_pose_outside:
                    warnings.warn(f"step {t}: the pose estimate {mu[:2].tolist()} is outside "
                                  f"the domain {self.info.domain} (belief mass outside "
                                  f"{outside_mass:.3g}); mapping continues (counted in "
                                  f"steps_pose_outside_domain)", DomainWarning, stacklevel=4)
                    self._warned_pose_outside = True
        return StepObservations(components=comps.astype(np.intp),
                                new=np.arange(m0, m0 + n_new, dtype=np.intp), A=A, symbols=sym,
                                model_error=err, z=zs, z_cov=Rs, pose_mean=mu, pose_cov=P,
                                new_xy=new_xy, **self._moved_fields(moves))

    def _candidate_rows(self, xy: NDArray[np.float64], step: int | None = None,
                        landmark_ids: NDArray[np.int64] | None = None
                        ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Candidate blocks around map points ``xy`` (n, 2) as rows, valid cells first
        (``-1`` padding), shape (n, D), and the valid count per row, shape (n,)
        (design 2.3); ``step`` and ``landmark_ids`` name them in errors."""
        cells, mask = candidate_blocks(self.map_grid, xy, self.config.candidate_halfwidth,
                                       step=step, landmark_ids=landmark_ids)
        order = np.argsort(~mask, axis=1, kind="stable")  # valid cells first
        return np.take_along_axis(cells, order, axis=1), mask.sum(axis=1)

    def _models(self, t: int, mu: NDArray[np.float64], P: NDArray[np.float64],
                cand: NDArray[np.int64], R: NDArray[np.float64]) -> ObservationModels:
        """``A^(k)`` (eq. 8) of the components with candidates ``cand`` (n, D) and noise
        ``R`` (n, 2, 2) at the pose belief ``N(mu, P)``, with the configured model."""
        if self.config.model == "faithful":
            lattice = pose_lattice(self.info.domain, mu[:2], P[:2, :2],
                                   self.config.belief_n_sigma)
            belief = pose_belief(mu[:2], P[:2, :2], lattice,
                                 n_sigma=self.config.belief_n_sigma,
                                 min_mass=self.config.belief_min_mass, step=t)
            return observation_models_faithful(self.map_grid, mu, P, belief, cand, R,
                                               self.config.obs_model, check_input=False)
        return observation_models_fast(self.map_grid, mu, P, cand, R, self.config.obs_model,
                                       check_input=False)

    def warm_up(self) -> None:
        """Compile or load the observation model's compiled kernels (numba) on a synthetic
        component, so that the first step does not pay for it. Changes no state.

        The component is a candidate block at the middle of the map grid, seen from a pose
        one cell away with the initial pose covariance and a range-bearing noise of
        0.1 m / 1 deg: the same array types and code path as :meth:`process`.
        """
        g = self.map_grid
        centre = np.array([[0.5 * (g.x_min + g.x_max), 0.5 * (g.y_min + g.y_max)]])
        cand, _ = self._candidate_rows(centre)
        mu = np.array([centre[0, 0] - g.cell_size[0], centre[0, 1], 0.0])
        P = np.array(self.info.initial_cov, dtype=float) + 1e-6 * np.eye(3)
        R = np.diag([0.1 ** 2, math.radians(1.0) ** 2])[None]
        models = self._models(0, mu, P, cand, R)
        models.diagonal()
        if isinstance(self.ekf, AnchorEKF) and self.ekf.kernel == "numba":
            ekf_kernel.warm_up()  # the anchor update's compiled loop
        if self.config.near_field_margin:
            near_field_excess(self._block_distance(mu, cand),
                              np.sqrt(R[:, 0, 0]) / min(g.cell_size))

    def _block_distance(self, mu: NDArray[np.float64], cand: NDArray[np.int64]
                        ) -> NDArray[np.float64]:
        """Distance (map cells) from the estimate to each candidate block's rectangle, (n,)."""
        g = self.map_grid
        ij = np.stack(cell_coords(g, cand, check_input=False))        # (2, n, D)
        valid = cand >= 0
        wx, wy = g.cell_size
        origin = np.array([[g.x_min], [g.y_min]])
        w = np.array([[wx], [wy]])
        lo = origin + w * np.where(valid, ij, _INT64_MAX).min(axis=2)     # (2, n) x0, y0
        hi = origin + w * (np.where(valid, ij, -1).max(axis=2) + 1)       # (2, n) x1, y1
        m = mu[:2, None]
        dxy = np.maximum(np.maximum(lo - m, m - hi), 0.0)
        return np.hypot(dxy[0], dxy[1]) / min(wx, wy)

    # ------------------------------------------------------------------ A1 (design 2.7, 2.11)
    def _resolve_auto_grid(self, z: NDArray[np.float64], R: NDArray[np.float64],
                           P: NDArray[np.float64]) -> None:
        """Fix the ``map_cell="auto"`` grid from this step's sensor noise and pose covariance."""
        typical_range = self.config.auto_range
        if typical_range is None:
            typical_range = (0.75 * self.info.max_range if np.isfinite(self.info.max_range)
                             else float(np.median(z[:, 0])))
        zc = np.median(R, axis=0)
        zc = 0.5 * (zc + zc.T)
        w = a1_cell_size(max(float(typical_range), 1e-9), zc, P,
                         target=self.config.auto_diagonal)
        self.auto_cell = w
        self.map_grid = grid_with_cell(self.info.domain, w)
        self._grid_pending = False

    def _a1_record(self, t: int, comps: NDArray[np.intp], dmin: NDArray[np.float64],
                   z: NDArray[np.float64], R: NDArray[np.float64],
                   P: NDArray[np.float64]) -> None:
        """Count A1 per component; report landmarks whose models mostly violate it."""
        fail = dmin <= 0.5
        self._a1_n[comps] += 1
        self._a1_fail[comps] += fail
        self._a1_dsum[comps] += np.where(np.isfinite(dmin), dmin, 0.0)
        n = self._a1_n[comps]
        bad = (n >= self.config.a1_warn_after) & (2 * self._a1_fail[comps] > n) & \
            ~self._a1_flag[comps]
        if not bad.any():
            return
        self._a1_flag[comps[bad]] = True
        if self._warned_a1:
            return
        self._warned_a1 = True
        i = int(np.flatnonzero(bad)[0])
        k = int(comps[i])
        warnings.warn(f"step {t}: {self.a1_explain(k, z[i], R[i], P)}", ReliableSensorWarning,
                      stacklevel=5)

    def a1_explain(self, k: int, z: NDArray[np.float64], R: NDArray[np.float64],
                   P: NDArray[np.float64]) -> str:
        """Why A1 fails for component ``k`` observed with ``z`` (2,), ``R`` (2, 2), pose cov ``P``.

        The sizes compared are standard deviations of the projected point (world
        units): range noise, bearing noise times range, heading uncertainty times
        range, and the position uncertainty (largest axis), against the map cell.
        """
        lid = int(self._comp_lid[k])
        n, nf = int(self._a1_n[k]), int(self._a1_fail[k])
        typ = float(self._a1_dsum[k]) / max(n, 1)
        rho = float(z[0])
        parts = {"range noise": float(np.sqrt(R[0, 0])),
                 "bearing noise x range": rho * float(np.sqrt(R[1, 1])),
                 "heading uncertainty x range": rho * float(np.sqrt(max(P[2, 2], 0.0))),
                 "position uncertainty": float(np.sqrt(max(np.linalg.eigvalsh(P[:2, :2])[-1],
                                                           0.0)))}
        main = max(parts, key=lambda k: parts[k])
        w = min(self.map_grid.cell_size)
        need = a1_cell_size(max(rho, 1e-9), R, P, target=self.config.auto_diagonal)
        detail = ", ".join(f"{k_} {v:.3g}" for k_, v in parts.items())
        return (f"landmark {lid}: assumption A1 fails in {nf} of its {n} observations so far "
                f"(typical smallest diagonal of A {typ:.3g}, needs > 0.5); at range {rho:.3g} "
                f"the projected point's error sd ({detail}; largest: {main}) is too large for "
                f"map cells of {w:.3g}: the diagonal reaches {self.config.auto_diagonal} at "
                f"this range with cells of {need:.3g} (map_cell='auto' chooses the cell from "
                f"the sensor model)")

    def a1_summary(self) -> dict[str, float]:
        """A1 counters over every observation so far (keys as in the mappers' ``stats()``)."""
        m = self.n_components
        n = int(self._a1_n[:m].sum())
        return {"a1_violated_frac": float(self._a1_fail[:m].sum()) / n if n else 0.0,
                "a1_min_diagonal_mean": float(self._a1_dsum[:m].sum()) / n if n else 0.0,
                "a1_failing_landmarks": float(np.count_nonzero(
                    (self._a1_n[:m] >= self.config.a1_warn_after)
                    & (2 * self._a1_fail[:m] > self._a1_n[:m]))),
                "map_cell": float(min(self.map_grid.cell_size))}

    def _grow(self, need: int) -> None:
        cap = len(self._ncand)
        if need <= cap:
            return
        new = max(need, 2 * cap, 16)
        for name, fill in (("_cand", -1), ("_ncand", 0), ("_comp_lid", -1), ("_a1_n", 0),
                           ("_a1_fail", 0), ("_a1_dsum", 0.0), ("_a1_flag", False)):
            old = getattr(self, name)
            arr = np.full((new,) + old.shape[1:], fill, dtype=old.dtype)
            arr[:cap] = old
            setattr(self, name, arr)


    # ------------------------------------------------------------------ moving blocks
    def _init_block_moves(self) -> None:
        """State of ``DiscretisationConfig.block_moves`` (a deviation from the paper).

        Per component, over the current move window (sightings since the last window
        closed, the registering sighting excluded): the number of sightings, how many
        were "other", and the sum of their projected points (world units). The arrays
        grow with the component arrays (:meth:`_commit_moves`); new slots are zero.
        """
        self.block_mass: Callable[[NDArray[np.intp]], NDArray[np.float64]] | None = None
        """The back end's current estimate ``P_k`` (n, D) of components ``indices``
        (criterion (a) of ``block_moves``); None: criterion (a) is off."""
        self.n_block_moves = 0
        self._mv_n = np.zeros(0, dtype=np.int64)
        self._mv_other = np.zeros(0, dtype=np.int64)
        self._mv_sum = np.zeros((0, 2))
        self._mv_count = np.zeros(0, dtype=np.int64)  # moves per component

    @property
    def block_move_counts(self) -> NDArray[np.int64]:
        """Number of times each component's block moved, shape (M,)."""
        self._grow_moves()
        return self._mv_count[:self.n_components].copy()

    def _grow_moves(self) -> None:
        cap, old = len(self._ncand), len(self._mv_n)
        if cap <= old:
            return
        for name in ("_mv_n", "_mv_other", "_mv_sum", "_mv_count"):
            arr = getattr(self, name)
            grown = np.zeros((cap,) + arr.shape[1:], dtype=arr.dtype)
            grown[:old] = arr
            setattr(self, name, grown)

    def _plan_moves(self, mu: NDArray[np.float64], comps: NDArray[np.intp],
                    z: NDArray[np.float64], cand: NDArray[np.int64]) -> _BlockMovePlan:
        """Which of the observed components ``comps`` (their measurements ``z`` (n, 2),
        blocks ``cand`` (n, D)) move their block at this step, and where to.

        Changes no state (:meth:`_commit_moves` does); vectorised over ``comps``.
        """
        cfg, g = self.config, self.map_grid
        self._grow_moves()
        n_obs = len(comps)
        xy = inverse_range_bearing(mu, z)                                  # (n, 2)
        cell = g.cell_index(xy)
        other = ~((cand == cell[:, None]) & (cand >= 0)).any(axis=1)
        n = self._mv_n[comps] + 1
        n_other = self._mv_other[comps] + other
        xy_sum = self._mv_sum[comps] + xy
        due = n >= cfg.block_move_after
        # (b) the window's sightings mostly project outside the block: its mean cell
        by_other = due & (n_other >= cfg.block_other_frac * n)
        centre = xy_sum / n[:, None]
        go = by_other.copy()
        check = np.flatnonzero(due & ~by_other)
        if (len(check) and self.block_mass is not None and self.D > 1
                and cfg.block_border_mass < 1.0):
            # (a) the estimate piles on a border cell: that cell. The back end's estimate
            # (an E1 solve) is asked for only where the window's mean projection is not
            # inside the block's interior (a free pre-filter).
            cc = cand[check]
            valid = cc >= 0
            ix, iy = cell_coords(g, cc, check_input=False)
            lo = (np.where(valid, ix, _INT64_MAX).min(axis=1),
                  np.where(valid, iy, _INT64_MAX).min(axis=1))
            hi = np.where(valid, ix, -1).max(axis=1), np.where(valid, iy, -1).max(axis=1)
            mx, my = g.cell_ij(centre[check])
            inner = ((mx >= 0) & ((mx > lo[0]) | (lo[0] == 0))
                     & ((mx < hi[0]) | (hi[0] == g.nx - 1))
                     & ((my > lo[1]) | (lo[1] == 0)) & ((my < hi[1]) | (hi[1] == g.ny - 1)))
            sub = np.flatnonzero(~inner)
            if len(sub):
                P = np.asarray(self.block_mass(comps[check[sub]]), dtype=float)[:, :self.D]
                r = np.arange(len(sub))
                best = np.argmax(np.where(valid[sub], P, -np.inf), axis=1)
                bcell = cc[sub, best]
                bx, by = ix[sub, best], iy[sub, best]
                lx, ly, hx, hy = lo[0][sub], lo[1][sub], hi[0][sub], hi[1][sub]
                border = (((bx == lx) & (lx > 0)) | ((bx == hx) & (hx < g.nx - 1))
                          | ((by == ly) & (ly > 0)) | ((by == hy) & (hy < g.ny - 1)))
                hit = border & (P[r, best] > cfg.block_border_mass)
                go[check[sub[hit]]] = True
                centre[check[sub[hit]]] = g.centres(bcell[hit])
        gi = np.flatnonzero(go)
        if len(gi):
            new_cand, new_n = self._candidate_rows(centre[gi])
            same = (new_cand == cand[gi]).all(axis=1)
            gi, new_cand, new_n = gi[~same], new_cand[~same], new_n[~same]
        else:
            new_cand, new_n = np.zeros((0, self.D), dtype=np.int64), np.zeros(0, dtype=np.int64)
        stay = np.ones(n_obs, dtype=bool)
        stay[gi] = False
        return _BlockMovePlan(comps=comps, n=np.where(due, 0, n),
                              n_other=np.where(due, 0, n_other),
                              xy_sum=np.where(due[:, None], 0.0, xy_sum), stay=stay,
                              moved=comps[gi], cand=new_cand, n_states=new_n)

    def _commit_moves(self, plan: _BlockMovePlan) -> None:
        """Apply :meth:`_plan_moves`'s result (the step succeeded)."""
        self._grow_moves()
        k = plan.comps
        self._mv_n[k] = plan.n
        self._mv_other[k] = plan.n_other
        self._mv_sum[k] = plan.xy_sum
        if len(plan.moved):
            self._cand[plan.moved] = plan.cand
            self._ncand[plan.moved] = plan.n_states
            self._mv_count[plan.moved] += 1
            self.n_block_moves += len(plan.moved)

    @staticmethod
    def _moved_fields(plan: _BlockMovePlan | None) -> dict[str, NDArray[Any]]:
        """:class:`StepObservations`' ``moved`` fields of a step (empty without a plan)."""
        if plan is None:
            return {}
        return {"moved": plan.moved.astype(np.intp), "moved_n_states": plan.n_states}


@dataclass(frozen=True, eq=False)
class _BlockMovePlan:
    """One step's block moves (:meth:`DiscreteFrontEnd._plan_moves`): the observed
    components' new window counters, which sightings stay observations, and the moved
    components with their new blocks (valid first, ``-1`` padding) and sizes."""

    comps: NDArray[np.intp]
    n: NDArray[np.int64]
    n_other: NDArray[np.int64]
    xy_sum: NDArray[np.float64]
    stay: NDArray[np.bool_]
    moved: NDArray[np.intp]
    cand: NDArray[np.int64]
    n_states: NDArray[np.int64]
