"""Non-anticipative planning policies for the closed-loop separation experiment.

The paper's separation principle (Chakravorty & Saha, section 2.2; design 2.9): the
frequentist map estimates converge whatever the planning policy, as long as the policy
is *non-anticipative*, i.e. chooses the control at step ``t`` from what has been
estimated up to ``t`` and never from the truth or the future. This module gives the
policy interface that makes that structural:

* :class:`MapperView` is a read-only snapshot of a mapper's *contract outputs* after
  ``t`` steps: the pose estimate (mean, covariance), the landmark estimates (means,
  covariances, cell distributions), the method's ``stats()``, how often each
  landmark has been measured so far (from the data already handed to the mapper) and
  the dataset's static :class:`~hybrid.data.DatasetInfo` (no ground truth). Its arrays
  are copies marked read-only; it has ``__slots__`` (no ``__dict__``, no extra
  attributes) and holds no reference to the mapper, the simulator or any truth object.
* :class:`Policy` gets a :class:`VehicleLimits`, the :class:`~hybrid.data.DatasetInfo`
  and its own random generator at construction, and one :class:`MapperView` per step
  (:meth:`Policy.control`); it returns the commanded ``(v, omega)``.

Nothing in this interface leads to the true world: the closed-loop driver
(:mod:`compare.run.closedloop`) keeps the truth in local variables and hands policies
only objects nobody else holds (:func:`detached` copies, a generator of the policy's
own seed sequence), so neither following references (``gc.get_referents``) nor asking
who refers to an object (``gc.get_referrers``) leads from them to the world
(``tests/test_separation.py`` walks forward from a view and a policy,
``tests/test_integrity.py`` both ways, and tries to rebuild the world from the
policy's generator). Python cannot stop code from inspecting interpreter frames
(``sys._getframe``) or scanning the heap (``gc.get_objects``); a policy that does so
is outside the interface, not in it.

Four policies (:data:`POLICIES`):

=============  ===============================================================
``circle``     the paper's path: a circle about the domain centre, tracked from
               the pose estimate (vector-field guidance)
``random``     random waypoints drawn uniformly from the domain interior by the
               policy's own generator, one after another
``lawnmower``  coverage lanes (:meth:`compare.data.simulate.ScalingConfig.waypoints`),
               driven back and forth
``info``       information-driven: goals that see the least certain components
               (lowest maximum cell probability, fewest sightings) and unexplored
               area, among goals with anchors within sensor range
=============  ===============================================================

Every policy steers with the same saturated heading controller as the scaling
generator (``omega = clip(gain * wrap(bearing - phi), +-v / min_turn_radius)``), acting
on the *estimated* pose.
"""

from __future__ import annotations

import abc
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, is_dataclass
from types import MappingProxyType
from typing import Any, ClassVar, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from compare.data.simulate import ScalingConfig, coverage_lane_spacing
from hybrid.contract import CellDistribution, Mapper
from hybrid.data import DatasetInfo
from hybrid.models import wrap_angle
from hybrid.validation import check_fields, param

__all__ = ["VehicleLimits", "MapperView", "Policy", "CirclePolicy", "RandomWaypointPolicy",
           "LawnmowerPolicy", "InformationPolicy", "POLICIES", "make_policy",
           "component_uncertainty", "steer", "detached", "read_only_info"]


@overload
def _frozen(a: None, dtype: Any = ...) -> None: ...
@overload
def _frozen(a: ArrayLike, dtype: Any = ...) -> NDArray: ...
def _frozen(a: ArrayLike | None, dtype: Any = float) -> NDArray | None:
    """A read-only copy of ``a`` (None stays None)."""
    if a is None:
        return None
    out = np.array(a, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


def detached(x: Any) -> Any:
    """An equal copy of ``x`` that shares no object with it (what a policy may be handed).

    A policy must not get objects the simulation also holds: ``gc.get_referrers`` on a
    shared object leads to its other holders (a :class:`~hybrid.data.Grid` shared with
    the world's :class:`~hybrid.data.Dataset` leads to the dataset and its truth; so does
    a shared ``float``). Copies, recursively: ``float``, ``int`` and ``str`` values into
    new objects (the interpreter's own cached small ints and one-character strings stay
    what they are: every object of the program shares them), tuples, lists and dicts,
    frozen dataclasses (field by field, through the constructor), arrays into read-only
    copies. ``None``, booleans and enum members are singletons and returned as they are.

    Parameters
    ----------
    x : object
        One of the types above (or a nesting of them).

    Returns
    -------
    object
        Equal to ``x`` (arrays: same dtype and values, read-only).

    Raises
    ------
    TypeError
        Any other type (nothing is handed over uncopied by accident).
    """
    if x is None or isinstance(x, bool | enum.Enum):
        return x
    if isinstance(x, np.ndarray):
        return _frozen(x, x.dtype)
    if isinstance(x, float | np.floating):
        return np.float64(x).item()  # a new Python float, bit for bit
    if isinstance(x, int | np.integer):
        v = int(x)
        return np.int64(v).item() if -2**63 <= v < 2**63 else int(str(v))
    if isinstance(x, str):
        return "".join(list(x))
    if isinstance(x, tuple | list):
        return type(x)(detached(e) for e in x)
    if isinstance(x, dict):
        return {detached(k): detached(v) for k, v in x.items()}
    if is_dataclass(x) and not isinstance(x, type):
        return type(x)(**{f.name: detached(getattr(x, f.name)) for f in fields(x) if f.init})
    raise TypeError(f"cannot detach a {type(x).__name__}")


# ============================================================================ limits
@dataclass(frozen=True)
class VehicleLimits:
    """What the vehicle can do; every policy commands within these limits.

    Attributes
    ----------
    speed : float
        Forward speed the policies command (m/s); also the largest allowed.
    dt : float
        Step length (s); a control is held over one step.
    min_turn_radius : float
        Smallest turning radius (m): ``|omega| <= speed / min_turn_radius``.
    heading_gain : float
        Gain of the heading controller (1/s); ``heading_gain * dt`` in (0, 2).
    """

    speed: float = param(0.5, interval="(0, inf)")
    dt: float = param(1.0, interval="(0, inf)")
    min_turn_radius: float = param(1.0, interval="(0, inf)")
    heading_gain: float = param(1.0, interval="(0, inf)")

    def __post_init__(self) -> None:
        check_fields(self)
        if not 0 < self.heading_gain * self.dt < 2:
            raise ValueError(f"heading_gain * dt must lie in (0, 2), got "
                             f"{self.heading_gain * self.dt}")

    @property
    def omega_max(self) -> float:
        """Largest turn rate (rad/s), ``speed / min_turn_radius``."""
        return self.speed / self.min_turn_radius

    def clip(self, v: float, omega: float) -> tuple[float, float]:
        """``(v, omega)`` clipped to ``[0, speed] x [-omega_max, omega_max]``.

        Raises
        ------
        ValueError
            A non-finite control.
        """
        v, omega = float(v), float(omega)
        if not (math.isfinite(v) and math.isfinite(omega)):
            raise ValueError(f"policy returned a non-finite control ({v}, {omega})")
        w = self.omega_max
        return min(max(v, 0.0), self.speed), min(max(omega, -w), w)


# ============================================================================ the view
@dataclass(frozen=True, slots=True, eq=False)
class MapperView:
    """Read-only snapshot of a mapper's contract outputs after ``t`` steps.

    Attributes
    ----------
    t : int
        Steps the mapper has consumed (the control chosen from this view is step ``t``).
    pose_mean : ndarray, shape (3,)
        Estimated ``(x, y, phi)`` (m, m, rad).
    pose_cov : ndarray, shape (3, 3) or None
        Its covariance, where the method has one.
    ids : ndarray of int64, shape (n,)
        Landmarks the mapper has estimates for (sorted).
    mean : ndarray, shape (n, 2)
        Their point estimates (m).
    cov : ndarray, shape (n, 2, 2) or None
        Their covariances (m^2), where the method has them.
    cells : CellDistribution or None
        Discrete methods: the distributions over candidate cells (read-only copies).
    max_prob : ndarray, shape (n,) or None
        Discrete methods: each landmark's largest cell probability.
    sightings : ndarray of int64, shape (L,)
        How many steps each landmark of ``info.landmark_ids`` was measured in so far
        (counted from the data already handed to the mapper).
    stats : mapping of str to float
        ``Mapper.stats()`` (read-only).
    info : DatasetInfo
        The run's static information (no ground truth), arrays read-only.
    """

    t: int
    pose_mean: NDArray[np.float64]
    pose_cov: NDArray[np.float64] | None
    ids: NDArray[np.int64]
    mean: NDArray[np.float64]
    cov: NDArray[np.float64] | None
    cells: CellDistribution | None
    max_prob: NDArray[np.float64] | None
    sightings: NDArray[np.int64]
    stats: Mapping[str, float]
    info: DatasetInfo

    @classmethod
    def snapshot(cls, mapper: Mapper, t: int, sightings: NDArray[np.int64],
                 info: DatasetInfo | None = None) -> MapperView:
        """The view of ``mapper`` after ``t`` steps, from its contract outputs only.

        Parameters
        ----------
        mapper : Mapper
            Queried through ``pose()``, ``landmarks()`` and ``stats()``.
        t : int
        sightings : ndarray of int64, shape (L,)
            Per landmark of ``mapper.info.landmark_ids``, the steps it was measured in.
        info : DatasetInfo, optional
            A read-only copy of ``mapper.info`` (made here when omitted).
        """
        pe = mapper.pose()
        est = mapper.landmarks()
        cells = max_prob = None
        if est.cells is not None:
            c = est.cells
            cells = CellDistribution(grid=detached(c.grid), offsets=_frozen(c.offsets, np.int64),
                                     cells=_frozen(c.cells, np.int64),
                                     probs=_frozen(c.probs))
            counts = np.diff(c.offsets)
            mp = np.zeros(len(counts))
            nz = counts > 0
            if nz.any():
                mp[nz] = np.maximum.reduceat(np.asarray(c.probs, dtype=float),
                                             np.asarray(c.offsets[:-1][nz], dtype=np.int64))
            max_prob = _frozen(mp)
        stats = {detached(str(k)): detached(float(v)) for k, v in (mapper.stats() or {}).items()
                 if isinstance(v, int | float | np.number)}
        return cls(t=detached(int(t)), pose_mean=_frozen(pe.mean), pose_cov=_frozen(pe.cov),
                   ids=_frozen(est.ids, np.int64), mean=_frozen(est.mean).reshape(-1, 2),
                   cov=_frozen(est.cov), cells=cells, max_prob=max_prob,
                   sightings=_frozen(sightings, np.int64),
                   stats=MappingProxyType(stats),
                   info=read_only_info(mapper.info) if info is None else info)


def read_only_info(info: DatasetInfo) -> DatasetInfo:
    """A copy of ``info`` that shares no object with it (:func:`detached`; arrays
    read-only): one per run, shared by the policy and every view of the run."""
    return DatasetInfo(sensor=info.sensor, initial_pose=_frozen(info.initial_pose),
                       initial_cov=_frozen(info.initial_cov),
                       landmark_ids=_frozen(info.landmark_ids, np.int64),
                       anchor_ids=_frozen(info.anchor_ids, np.int64),
                       anchor_positions=_frozen(info.anchor_positions),
                       domain=detached(info.domain), max_range=detached(float(info.max_range)))


def component_uncertainty(view: MapperView, *, n_sure: float = 5.0) -> NDArray[np.float64]:
    """How uncertain each estimated landmark of ``view`` still is, in [0, 1], shape (n,).

    ``max(1 - max cell probability, n_sure / (n_sure + sightings))``: a component counts
    as certain only when its distribution is concentrated *and* it has been measured
    often. For methods without cell distributions the first term is
    ``min(1, sqrt(trace cov) / cell side)`` (1 without covariances).

    Parameters
    ----------
    view : MapperView
    n_sure : float
        Sightings at which the count term reaches one half.
    """
    n = len(view.ids)
    if view.max_prob is not None:
        u = 1.0 - np.asarray(view.max_prob, dtype=float)
    elif view.cov is not None:
        side = min(view.info.domain.cell_size)
        u = np.minimum(1.0, np.sqrt(np.trace(view.cov, axis1=1, axis2=2)) / side)
    else:
        u = np.ones(n)
    pos = np.searchsorted(view.info.landmark_ids, view.ids)
    seen = np.asarray(view.sightings)[np.minimum(pos, max(len(view.sightings) - 1, 0))] \
        if n else np.zeros(0)
    return np.maximum(u, n_sure / (n_sure + seen))


# ============================================================================ steering
def steer(pose: NDArray[np.float64], target: NDArray[np.float64], limits: VehicleLimits
          ) -> tuple[float, float]:
    """Saturated heading controller towards ``target`` from the estimated ``pose``.

    Returns
    -------
    (v, omega) : (float, float)
        ``v = speed``, ``omega = clip(gain * wrap(bearing - phi), +-omega_max)`` (m/s, rad/s).
    """
    d = np.asarray(target, dtype=float) - pose[:2]
    e = float(wrap_angle(math.atan2(d[1], d[0]) - pose[2]))
    w = limits.omega_max
    return limits.speed, min(max(limits.heading_gain * e, -w), w)


def interior_margin(info: DatasetInfo, limits: VehicleLimits) -> float:
    """Inset (m) of every policy's targets from the domain edge.

    ``min(max(max_range / 2, 2 min_turn_radius), side / 4)`` (the scaling generator's
    inset, at least two turning radii so that a turn at a target stays in the domain).
    """
    g = info.domain
    side = min(g.x_max - g.x_min, g.y_max - g.y_min)
    r = info.max_range if math.isfinite(info.max_range) else 0.25 * side
    return float(min(max(0.5 * r, 2.0 * limits.min_turn_radius), 0.25 * side))


# ============================================================================ policies
class Policy(abc.ABC):
    """A non-anticipative planning policy.

    Parameters
    ----------
    limits : VehicleLimits
    info : DatasetInfo
        The run's static information (domain, anchors, sensor range; no truth).
    rng : numpy.random.Generator, optional
        The policy's own generator (independent of the simulation's noise).
    """

    name: ClassVar[str] = "policy"

    def __init__(self, limits: VehicleLimits, info: DatasetInfo, *,
                 rng: np.random.Generator | None = None) -> None:
        self.limits = limits
        self.domain = info.domain
        self.max_range = float(info.max_range)
        self.anchor_positions = _frozen(info.anchor_positions)
        self.margin = interior_margin(info, limits)
        self.rng = rng if rng is not None else np.random.default_rng(0)

    @abc.abstractmethod
    def control(self, view: MapperView, t: int) -> tuple[float, float]:
        """The control ``(v, omega)`` (m/s, rad/s) of step ``t`` from the view after ``t``
        steps; held over the step."""

    def _reached(self, view: MapperView, target: NDArray[np.float64]) -> bool:
        tol = max(self.limits.min_turn_radius, 2.0 * self.limits.speed * self.limits.dt)
        return bool(np.hypot(*(target - view.pose_mean[:2])) <= tol)


class CirclePolicy(Policy):
    """The paper's path: counter-clockwise circle about the domain centre.

    Vector-field guidance from the estimated pose: desired heading
    ``tangent + atan((r - R) / lookahead)`` (towards the circle when off it), plus the
    feed-forward turn rate ``v / R``.

    Parameters
    ----------
    radius : float, optional
        Circle radius (m); default ``0.35 * side`` (the scaling generator's), at most
        ``side / 2 - margin``.
    """

    name = "circle"

    def __init__(self, limits: VehicleLimits, info: DatasetInfo, *,
                 rng: np.random.Generator | None = None, radius: float | None = None) -> None:
        super().__init__(limits, info, rng=rng)
        g = self.domain
        side = min(g.x_max - g.x_min, g.y_max - g.y_min)
        self.centre = np.array([0.5 * (g.x_min + g.x_max), 0.5 * (g.y_min + g.y_max)])
        self.radius = float(0.35 * side if radius is None else radius)
        self.lookahead = max(limits.min_turn_radius, 1.0)

    def control(self, view: MapperView, t: int) -> tuple[float, float]:
        d = view.pose_mean[:2] - self.centre
        r = float(np.hypot(*d))
        tangent = math.atan2(d[1], d[0]) + 0.5 * math.pi
        desired = tangent + math.atan((r - self.radius) / self.lookahead)
        e = float(wrap_angle(desired - view.pose_mean[2]))
        om = self.limits.speed / self.radius + self.limits.heading_gain * e
        return self.limits.clip(self.limits.speed, om)


class RandomWaypointPolicy(Policy):
    """Random waypoints, uniform over the domain inset by :func:`interior_margin`, drawn
    by the policy's own generator one at a time (a new one when the estimate reaches the
    current one)."""

    name = "random"

    def __init__(self, limits: VehicleLimits, info: DatasetInfo, *,
                 rng: np.random.Generator | None = None) -> None:
        super().__init__(limits, info, rng=rng)
        self.target: NDArray[np.float64] | None = None

    def _draw(self) -> NDArray[np.float64]:
        g, m = self.domain, self.margin
        return self.rng.uniform([g.x_min + m, g.y_min + m], [g.x_max - m, g.y_max - m])

    def control(self, view: MapperView, t: int) -> tuple[float, float]:
        if self.target is None:
            self.target = self._draw()
        while self._reached(view, self.target):
            self.target = self._draw()
        return steer(view.pose_mean, self.target, self.limits)


class LawnmowerPolicy(Policy):
    """Coverage lanes driven back and forth (lanes ``0..n-1``, then ``n-2..0``, ...).

    The lane waypoints are :meth:`compare.data.simulate.ScalingConfig.waypoints` of a
    ``lawnmower`` configuration on this domain (lanes ``lane_spacing`` apart, default
    :func:`compare.data.simulate.coverage_lane_spacing`), each lane always driven in its
    own direction.
    """

    name = "lawnmower"

    def __init__(self, limits: VehicleLimits, info: DatasetInfo, *,
                 rng: np.random.Generator | None = None,
                 lane_spacing: float | None = None) -> None:
        super().__init__(limits, info, rng=rng)
        g = self.domain
        side = float(min(g.x_max - g.x_min, g.y_max - g.y_min))
        r = self.max_range if math.isfinite(self.max_range) else 0.25 * side
        s = coverage_lane_spacing(side, r) if lane_spacing is None else float(lane_spacing)
        cfg = ScalingConfig(n_landmarks=1, n_anchors=1, side=side, cell_size=side,
                            boundary_margin=0.0, trajectory="lawnmower", lane_spacing=s,
                            max_range=r, min_range=0.0,
                            min_turn_radius=limits.min_turn_radius,
                            waypoint_tolerance=max(limits.min_turn_radius, 1e-9))
        self.waypoints = cfg.waypoints() + np.array([g.x_min, g.y_min])
        self.n_lanes = self.waypoints.shape[0] // 2
        self.ordinal = 1

    def _target(self, j: int) -> NDArray[np.float64]:
        period = max(1, 2 * (self.n_lanes - 1))
        m = (j // 2) % period
        lane = m if m < self.n_lanes else period - m
        return self.waypoints[2 * lane + (j % 2)]

    def control(self, view: MapperView, t: int) -> tuple[float, float]:
        for _ in range(4 * len(self.waypoints)):
            if not self._reached(view, self._target(self.ordinal)):
                break
            self.ordinal += 1
        return steer(view.pose_mean, self._target(self.ordinal), self.limits)


class InformationPolicy(Policy):
    """Information-driven: go where the least certain components and unexplored area are,
    keeping anchors within sensor range.

    Goals are a lattice (pitch ``max_range / 2``) over the domain inset by
    :func:`interior_margin`; only goals with an a-priori anchor within ``0.9 max_range``
    are eligible (all goals if none is), and a goal's score is weighted by
    ``(1 + a) / (1 + min(2, K))`` with ``a`` the anchors within that distance (at most
    2), so the vehicle keeps anchors in view and prefers places where two are. Every
    ``replan_every`` steps, or when the goal is reached, the policy picks the goal
    maximising

        anchor weight * gain(goal) / (1 + distance(pose estimate, goal) / side)

    where ``gain`` sums, with weight ``w(r)`` (1 within half the sensor range, falling
    linearly to 0 at ``0.9 max_range``), the uncertainty of every estimated component
    (:func:`component_uncertainty`) and the expected number of unseen components in
    unexplored map cells (cells never within ``0.8 max_range`` of an estimated pose;
    density: components seen per explored area). Goals within twice the reach tolerance of
    the current pose are skipped, so the vehicle moves on.

    Parameters
    ----------
    replan_every : int
        Steps between replans (>= 1).
    n_sure : float
        See :func:`component_uncertainty`.
    """

    name = "info"

    def __init__(self, limits: VehicleLimits, info: DatasetInfo, *,
                 rng: np.random.Generator | None = None, replan_every: int = 10,
                 n_sure: float = 5.0) -> None:
        super().__init__(limits, info, rng=rng)
        if int(replan_every) != replan_every or replan_every < 1:
            raise ValueError(f"replan_every must be a positive integer, got {replan_every!r}")
        self.replan_every = int(replan_every)
        self.n_sure = float(n_sure)
        g, m = self.domain, self.margin
        side = float(min(g.x_max - g.x_min, g.y_max - g.y_min))
        self.side = side
        r = self.max_range if math.isfinite(self.max_range) else 0.25 * side
        self.sense = float(r)
        pitch = 0.5 * r
        xs = np.arange(g.x_min + m, g.x_max - m + 1e-9, pitch)
        ys = np.arange(g.y_min + m, g.y_max - m + 1e-9, pitch)
        goals = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
        self.anchor_factor = np.ones(len(goals))
        if self.anchor_positions is not None and len(self.anchor_positions):
            need = min(2, len(self.anchor_positions))
            da = np.hypot(*(goals[:, None, :] - self.anchor_positions[None]).transpose(2, 0, 1))
            n_in = np.minimum((da <= 0.9 * r).sum(axis=1), need)
            ok = n_in >= 1
            if ok.any():
                goals, n_in = goals[ok], n_in[ok]
            self.anchor_factor = (1.0 + n_in) / (1.0 + need)
        self.goals = goals
        self.cells_xy = g.centres()
        self.cell_area = float(np.prod(g.cell_size))
        self.explored = np.zeros(len(self.cells_xy), dtype=bool)
        self.target: NDArray[np.float64] | None = None
        self.last_plan = -10**9

    def _weight(self, d: NDArray[np.float64]) -> NDArray[np.float64]:
        lo, hi = 0.5 * self.sense, 0.9 * self.sense
        return np.clip((hi - d) / (hi - lo), 0.0, 1.0)

    def _plan(self, view: MapperView) -> NDArray[np.float64]:
        p = view.pose_mean[:2]
        gain = np.zeros(len(self.goals))
        if len(view.ids):
            u = component_uncertainty(view, n_sure=self.n_sure)
            d = np.hypot(*(self.goals[:, None, :] - view.mean[None]).transpose(2, 0, 1))
            gain += self._weight(d) @ u
        unexplored = ~self.explored
        if unexplored.any():
            area = max(float(self.explored.sum()) * self.cell_area, self.cell_area)
            rho = (len(view.ids) + 1.0) / area  # components per m^2 seen so far
            c = self.cells_xy[unexplored]
            d = np.hypot(*(self.goals[:, None, :] - c[None]).transpose(2, 0, 1))
            gain += rho * self.cell_area * self._weight(d).sum(axis=1)
        dist = np.hypot(*(self.goals - p).T)
        score = self.anchor_factor * gain / (1.0 + dist / self.side)
        tol = max(self.limits.min_turn_radius, 2.0 * self.limits.speed * self.limits.dt)
        score[dist <= 2.0 * tol] = -np.inf
        if not np.isfinite(score).any():
            return self.goals[int(np.argmax(dist))]
        return self.goals[int(np.argmax(score))]

    def control(self, view: MapperView, t: int) -> tuple[float, float]:
        p = view.pose_mean[:2]
        d2 = np.sum((self.cells_xy - p) ** 2, axis=1)
        self.explored |= d2 <= (0.8 * self.sense) ** 2
        if (self.target is None or self._reached(view, self.target)
                or t - self.last_plan >= self.replan_every):
            self.target = self._plan(view)
            self.last_plan = t
        return steer(view.pose_mean, self.target, self.limits)


#: policy name -> class
POLICIES: dict[str, type[Policy]] = {
    "circle": CirclePolicy,
    "random": RandomWaypointPolicy,
    "lawnmower": LawnmowerPolicy,
    "info": InformationPolicy,
}


def make_policy(name: str, limits: VehicleLimits, info: DatasetInfo, *,
                rng: np.random.Generator | None = None, **params: Any) -> Policy:
    """The policy registered as ``name`` (:data:`POLICIES`).

    Raises
    ------
    ValueError
        An unknown name (listing the known ones).
    """
    try:
        cls = POLICIES[name]
    except KeyError:
        raise ValueError(f"unknown policy {name!r}; known: {', '.join(POLICIES)}") from None
    return cls(limits, info, rng=rng, **params)
