"""GTSAM smoothing baselines: incremental iSAM2 and batch Levenberg-Marquardt (design section 3).

Both mappers build the same factor graph from the same :class:`~hybrid.data.Step` stream:

* variables ``X(t) = gtsam.symbol('x', t)`` (``Pose2``, ``t = 0..T``) and
  ``L(id) = gtsam.symbol('l', id)`` (``Point2``, the dataset's landmark id);
* ``PriorFactorPose2`` on ``X(0)`` from ``info.initial_pose`` / ``info.initial_cov``;
* one ``BetweenFactorPose2`` per step with the step's odometry covariance;
* per measurement a ``BearingRangeFactor2D`` (range-bearing data) or a ``RangeFactor2D``
  (range-only data);
* when the anchors' positions are known a priori (``info.anchor_positions``), a tight
  ``PriorFactorPoint2`` (isotropic, ``anchor_std``, default :data:`hybrid.ranging.ANCHOR_STD`,
  the prior every method shares) on each anchor at its first sighting;
* anchors, known or estimated, are reported by ``anchors()`` once they have a variable in
  the graph (estimate and marginal), never by ``landmarks()``.

Frames of the covariances (gtsam's error conventions, checked by the tests)
---------------------------------------------------------------------------
gtsam's ``Pose2`` errors live in a body frame: the prior's error is
``prior.localCoordinates(x)``, i.e. the position error rotated into the prior's heading, and
the odometry factor's error is ``measured.localCoordinates(between(x1, x2))``, i.e. rotated
into the frame at the *end* of the measured increment. Our covariances are world-frame
``(x, y, phi)`` (initial pose) and covariances of the increment vector ``(dx, dy, dphi)`` in
the body frame of the starting pose (odometry). Both are therefore rotated, to first order
exactly: ``J C J^T`` with ``J = blkdiag(R(a)^T, 1)``, ``a = phi0`` for the prior and
``a = dphi`` for the odometry. Marginal ``Pose2`` covariances come back in the body frame of
the estimate and are rotated to world-frame ``(x, y, phi)`` by ``blkdiag(R(phi_hat), 1)``.
``BearingRangeFactor2D`` takes ``(Rot2(bearing), range)`` with a noise model in the order
(bearing, range); our ``z = (range, bearing)`` covariance is permuted accordingly.

Near-singular covariances
-------------------------
The simulated paper scenario's odometry covariance is rank one (a single velocity noise)
plus a tiny floor, and an initial covariance may be exactly zero (known start). A Gaussian
noise model needs a positive-definite matrix, and a nearly singular one makes the normal
equations ill-conditioned, so every prior/odometry covariance's eigenvalues are raised to
at least ``max(cov_floor_abs, cov_floor_rel * largest eigenvalue)`` (defaults ``1e-10`` in
squared units and ``1e-6``: a standard deviation of 1e-3 of the largest one in the
directions the model says are exact). The raise only ever inflates the covariance.

Range-only landmarks (delayed initialisation)
---------------------------------------------
One range does not fix a point, so with ``range_only_init="delayed"`` (default) a landmark's
ranges are buffered and it is placed under the rule every method shares (:mod:`hybrid.ranging`,
``config.range_only``): the ranges taken at least ``min_spacing`` from the kept observing
positions (at most ``max_ranges``, the most redundant dropped beyond) are trilaterated by
:func:`~hybrid.ranging.fix_from_ranges` from the current pose estimates, with each pose's
position covariance at its sighting in the chi-square gate; once the fix is accepted, the
landmark gets it as initial value and *every* buffered range (kept or not) becomes a factor
in that step's update. Until then it has no estimate (:meth:`landmarks` omits it and
``stats()["pending_landmarks"]`` counts it). ``range_only_init="immediate"`` initialises at
the first range straight ahead of the vehicle and adds the factor at once; a landmark seen
only once is then under-determined and gtsam raises (an :class:`EstimationError`).

Failures
--------
Every step is validated (:meth:`DatasetInfo.check_step`) before any factor is built, and
factors are built into a local graph that is only committed after the solver succeeded,
so bad input (:class:`DataError`) leaves a mapper exactly as it was. A gtsam exception inside
``ISAM2.update`` (for example an indeterminate linear system) becomes an
:class:`EstimationError` naming the step and the key (``gtsam.DefaultKeyFormatter``, e.g.
``"l5"``); iSAM2 may then be left internally inconsistent (gtsam gives no rollback), so the
mapper refuses further use. The batch mapper's optimisation failures are reported likewise.
"""

from __future__ import annotations

import re
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal, SupportsFloat, SupportsIndex, SupportsInt

import gtsam
import numpy as np
from numpy.typing import NDArray

from hybrid.contract import LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import Dataset, DatasetInfo, SensorKind, Step
from hybrid.errors import DataError, EstimationError
from hybrid.isam_core import (
    MAX_INDEX,
    floored_cov,
    landmark_key,
    measurement_noise,
    pose_key,
    rot_block,
)
from hybrid.models import (
    compose_with_covariance,
    inverse_range_bearing,
    wrap_angle,
)
from hybrid.ranging import (
    ANCHOR_STD,
    RangingConfig,
    admit,
    fix_from_ranges,
    most_redundant,
    require_config,
)
from hybrid.validation import check_fields, param

__all__ = [
    "ConvergenceWarning",
    "GraphConfig",
    "ISAM2Config",
    "BatchConfig",
    "ISAM2Mapper",
    "BatchMapper",
    "batch_reference",
    "pose_key",
    "landmark_key",
    "format_key",
]

Array = NDArray[np.float64]

_MAX_INDEX = MAX_INDEX


def format_key(key: int) -> str:
    """A key as gtsam prints it (``"x12"``, ``"l5"``)."""
    return gtsam.DefaultKeyFormatter(int(key))


class ConvergenceWarning(UserWarning):
    """Levenberg-Marquardt stopped before meeting its tolerances (at its iteration limit):
    the result is not an optimum (``stats()["lm_converged"]`` is 0)."""


# --------------------------------------------------------------------------- configs
@dataclass(frozen=True)
class GraphConfig:
    """How measurements become factors (shared by :class:`ISAM2Config` and :class:`BatchConfig`).

    Attributes
    ----------
    cov_floor_rel : float
        Eigenvalues of prior/odometry covariances are raised to at least this fraction of
        the largest eigenvalue (see the module notes), in ``[0, 1)``.
    cov_floor_abs : float
        ... and to at least this absolute variance (squared world units / rad^2), > 0.
    anchor_std : float
        Standard deviation (world units) of the prior put on a priori known anchors, > 0;
        default :data:`hybrid.ranging.ANCHOR_STD`, shared by every method.
    range_only_init : {"delayed", "immediate"}
        Range-only landmark initialisation strategy (module notes).
    range_only : RangingConfig
        Delayed init: the shared range-only initialisation rule (:mod:`hybrid.ranging`).
    pose_covariance : bool
        Whether :meth:`pose` computes the marginal covariance of the current pose.
    landmark_covariance : bool
        Whether :meth:`landmarks` computes every landmark's marginal covariance (one
        marginal per landmark: cost grows with the map; switch off for big maps).
    """

    cov_floor_rel: float = param(1e-6, interval="[0, 1)")
    cov_floor_abs: float = param(1e-10, interval="(0, inf)")
    anchor_std: float = param(ANCHOR_STD, interval="(0, inf)")
    range_only_init: Literal["delayed", "immediate"] = param("delayed",
                                                             one_of=("delayed", "immediate"))
    range_only: RangingConfig = field(default_factory=RangingConfig)
    pose_covariance: bool = True
    landmark_covariance: bool = True

    def __post_init__(self) -> None:
        # Checks every field declared with a rule, a subclass's too.
        check_fields(self)
        require_config(self.range_only)


@dataclass(frozen=True)
class ISAM2Config(GraphConfig):
    """Parameters of :class:`ISAM2Mapper` (plus the graph options of :class:`GraphConfig`).

    Attributes
    ----------
    relinearize_threshold : float
        ``ISAM2Params.setRelinearizeThreshold``: a variable is relinearised when its linear
        delta exceeds this (max-abs, tangent-space units), >= 0. Default: gtsam's 0.1.
    relinearize_skip : int
        ``ISAM2Params.relinearizeSkip``: check for relinearisation every this many updates.
        Default: gtsam's 10. (A smaller threshold and skip bring the per-step estimate
        closer to the batch optimum at a higher cost per step; :meth:`ISAM2Mapper.finish`
        closes the gap anyway.)
    factorization : {"CHOLESKY", "QR"}
        ``ISAM2Params.setFactorization``; QR is slower but more robust on ill-conditioned
        problems.
    extra_updates : int
        Extra empty ``update()`` calls per step (more Gauss-Newton iterations), >= 0.
    finish_relinearize_threshold : float
        Relinearisation threshold used by :meth:`ISAM2Mapper.finish`, >= 0.
    finish_max_updates : int
        :meth:`ISAM2Mapper.finish` calls ``update(force_relinearize=True)`` until no
        variable is relinearised or this many calls were made, >= 0.
    """

    relinearize_threshold: float = param(0.1, interval="[0, inf)")
    relinearize_skip: int = param(10, integer=True, interval="[1, inf)")
    factorization: Literal["CHOLESKY", "QR"] = param("CHOLESKY", one_of=("CHOLESKY", "QR"))
    extra_updates: int = param(0, integer=True, interval="[0, inf)")
    finish_relinearize_threshold: float = param(1e-6, interval="[0, inf)")
    finish_max_updates: int = param(20, integer=True, interval="[0, inf)")


@dataclass(frozen=True)
class BatchConfig(GraphConfig):
    """Parameters of :class:`BatchMapper` (plus the graph options of :class:`GraphConfig`).

    Attributes
    ----------
    init : {"isam2", "dead_reckoning"}
        Initial values for the optimiser: the estimate of an :class:`ISAM2Mapper` run
        alongside (default; its graph is then used too), or dead reckoning plus first
        sightings. On the shipped real data LM from iSAM2 converges in 3-4 iterations to
        the optimum (Victoria Park error 2,339). From dead reckoning it reaches the same
        optimum on Plaza1/Plaza2 (6 and 9 iterations, at a tenth of the cost) but not on
        Victoria Park: it stops at the 100-iteration limit at error 105,114, and given
        1,000 iterations it settles at 105,113, a local minimum (see
        ``tests/test_integrity.py``). Dead reckoning is cheap and fine on short or
        well-conditioned runs.
    isam2 : ISAM2Config or None
        iSAM2 parameters for ``init="isam2"`` (its graph options are replaced by this
        config's so that both build the same graph); None for the defaults.
    max_iterations : int
        ``LevenbergMarquardtParams.setMaxIterations``, >= 1.
    relative_error_tol, absolute_error_tol : float
        LM stops when the error decreases by less than these (relative / absolute), > 0;
        a run that stops otherwise (at ``max_iterations``) is not converged
        (:meth:`BatchMapper.finish`).
    """

    init: Literal["isam2", "dead_reckoning"] = param("isam2",
                                                     one_of=("isam2", "dead_reckoning"))
    isam2: ISAM2Config | None = None
    max_iterations: int = param(100, integer=True, interval="[1, inf)")
    relative_error_tol: float = param(1e-9, interval="(0, inf)")
    absolute_error_tol: float = param(1e-9, interval="(0, inf)")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.isam2 is not None and not isinstance(self.isam2, ISAM2Config):
            raise ValueError(f"BatchConfig.isam2 must be an ISAM2Config or None, got "
                             f"{type(self.isam2)}")


# --------------------------------------------------------------------------- helpers
def pose_noise_cov(cov: Array, angle: float, cfg: GraphConfig) -> Array:
    """Covariance of a ``Pose2`` factor's error from ours (module notes), shape (3, 3).

    Parameters
    ----------
    cov : ndarray, shape (3, 3)
        World-frame covariance (prior, ``angle = phi0``) or covariance of the increment
        ``(dx, dy, dphi)`` (odometry, ``angle = dphi``).
    angle : float
        Rotation from our frame to gtsam's error frame, radians.
    """
    J = rot_block(-angle)
    return floored_cov(J @ np.asarray(cov, dtype=float) @ J.T, cfg.cov_floor_rel,
                    cfg.cov_floor_abs)


def pose_cov_to_world(cov_body: Array, phi: float) -> Array:
    """Rotate a ``Pose2`` marginal (body-frame tangent space) to world ``(x, y, phi)``."""
    G = rot_block(phi)
    out = G @ cov_body @ G.T
    return 0.5 * (out + out.T)


_KEY_RE = re.compile(r"variable\s+(\d+)")


def _gtsam_failure(err: Exception, step: int | None, what: str) -> EstimationError:
    """Translate a gtsam exception into an :class:`EstimationError` naming the key."""
    text = str(err).strip()
    m = _KEY_RE.search(text)
    key = format_key(int(m.group(1))) if m else None
    first = text.splitlines()[0] if text else type(err).__name__
    return EstimationError(f"gtsam failed in {what}: {first}", step=step, key=key)


@dataclass(frozen=True, eq=False)
class _Ranged:
    """A buffered range of a pending landmark."""

    pose: int            # pose index it was taken from
    r: float             # range
    sigma: float         # its standard deviation
    pos_cov: Array       # (2, 2) position covariance of the pose at the sighting
    kept: bool           # one of the ranges the fix uses (hybrid.ranging.admit)


@dataclass
class _StepBuild:
    """Factors and values of one step, and the bookkeeping to commit when they succeed."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    new_landmarks: list[int] = field(default_factory=list)
    new_values: dict[int, Array] = field(default_factory=dict)
    pending: dict[int, list[_Ranged]] = field(default_factory=dict)


class _GraphBuilder:
    """Turns steps into factors and initial values; shared by both mappers.

    ``build`` never mutates the builder; ``commit`` applies a build after the solver took
    it, so that a failed step leaves everything as it was.
    """

    def __init__(self, info: DatasetInfo, cfg: GraphConfig) -> None:
        self.info = info
        self.cfg = cfg
        self.range_only = SensorKind(info.sensor) is SensorKind.RANGE_ONLY
        ids = np.asarray(info.landmark_ids, dtype=np.int64)
        if ids.size and (ids.min() < 0 or ids.max() > _MAX_INDEX):
            raise DataError(f"landmark ids must be in [0, 2^56) to be gtsam symbols, got "
                            f"[{ids.min()}, {ids.max()}]")
        self.anchor_pos: dict[int, Array] = {}
        if info.anchor_positions is not None:
            for i, a in enumerate(np.asarray(info.anchor_ids, dtype=np.int64)):
                self.anchor_pos[int(a)] = np.asarray(info.anchor_positions[i], dtype=float)
        self.known: set[int] = set()  # landmarks with a variable in the graph
        # range-only, delayed: id -> buffered ranges
        self.pending: dict[int, list[_Ranged]] = {}
        self._noise_cache: dict[bytes, gtsam.noiseModel.Base] = {}

    # ------------------------------------------------------------------ noise models
    def _meas_noise(self, cov: Array) -> gtsam.noiseModel.Base:
        return measurement_noise(cov, self.range_only, self._noise_cache)

    def prior(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """Prior factor and initial value of ``X(0)``."""
        x0 = np.asarray(self.info.initial_pose, dtype=float)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        pose0 = gtsam.Pose2(x0[0], x0[1], x0[2])
        noise = gtsam.noiseModel.Gaussian.Covariance(
            pose_noise_cov(self.info.initial_cov, x0[2], self.cfg))
        graph.add(gtsam.PriorFactorPose2(pose_key(0), pose0, noise))
        values.insert(pose_key(0), pose0)
        return graph, values

    # ------------------------------------------------------------------ one step
    def build(self, step: Step, predicted: gtsam.Pose2,
              poses_of: Callable[[list[int]], Array],
              predicted_cov: Callable[[], Array]) -> _StepBuild:
        """Factors and new values of one (already validated) step.

        Parameters
        ----------
        step : Step
        predicted : gtsam.Pose2
            Initial value of the new pose ``X(step.index + 1)``.
        poses_of : callable
            Current estimates ``(n, 3)`` of the listed earlier pose indices (range-only
            trilateration only).
        predicted_cov : callable
            World-frame ``(3, 3)`` covariance of the new pose (range-only buffering only;
            called at most once).
        """
        t = int(step.index)
        b = _StepBuild(gtsam.NonlinearFactorGraph(), gtsam.Values())
        u = np.asarray(step.odometry, dtype=float)
        noise = gtsam.noiseModel.Gaussian.Covariance(
            pose_noise_cov(np.asarray(step.odometry_cov, dtype=float), u[2], self.cfg))
        b.graph.add(gtsam.BetweenFactorPose2(pose_key(t), pose_key(t + 1),
                                             gtsam.Pose2(u[0], u[1], u[2]), noise))
        b.values.insert(pose_key(t + 1), predicted)
        ids = np.asarray(step.landmark_ids, dtype=np.int64)
        if ids.size == 0:
            return b
        z = np.asarray(step.z, dtype=float)
        zc = np.asarray(step.z_cov, dtype=float)
        xk = pose_key(t + 1)
        pred = np.array([predicted.x(), predicted.y(), predicted.theta()])
        if self.range_only:
            self._build_range_only(b, t, ids, z, zc, xk, pred, poses_of, predicted_cov)
            return b
        for i in range(ids.size):
            lid = int(ids[i])
            lk = landmark_key(lid)
            if lid not in self.known and lid not in b.new_values:
                self._new_landmark(b, lid, inverse_range_bearing(pred, z[i]))
            b.graph.add(gtsam.BearingRangeFactor2D(xk, lk, gtsam.Rot2(float(z[i, 1])),
                                                   float(z[i, 0]), self._meas_noise(zc[i])))
        return b

    def _new_landmark(self, b: _StepBuild, lid: int, guess: Array) -> None:
        lk = landmark_key(lid)
        if lid in self.anchor_pos:
            guess = self.anchor_pos[lid]
            b.graph.add(gtsam.PriorFactorPoint2(
                lk, guess, gtsam.noiseModel.Isotropic.Sigma(2, self.cfg.anchor_std)))
        guess = np.array(guess, dtype=float)
        b.values.insert(lk, guess)
        b.new_values[lid] = guess
        b.new_landmarks.append(lid)

    def _build_range_only(self, b: _StepBuild, t: int, ids: NDArray[np.int64], z: Array,
                          zc: Array, xk: int, pred: Array,
                          poses_of: Callable[[list[int]], Array],
                          predicted_cov: Callable[[], Array]) -> None:
        cfg = self.cfg.range_only
        sig = np.sqrt(zc[:, 0, 0])
        pred_cov: Array | None = None
        for i in range(ids.size):
            lid = int(ids[i])
            r = float(z[i, 0])
            in_graph = lid in self.known or lid in b.new_values
            if in_graph or self.cfg.range_only_init == "immediate" or lid in self.anchor_pos:
                if not in_graph:
                    self._new_landmark(b, lid, pred[:2] + r * np.array(
                        [np.cos(pred[2]), np.sin(pred[2])]))
                b.graph.add(gtsam.RangeFactor2D(xk, landmark_key(lid), r,
                                                self._meas_noise(zc[i])))
                continue
            buf = b.pending.get(lid)
            if buf is None:
                buf = list(self.pending.get(lid, []))
                b.pending[lid] = buf
            kept = [e for e in buf if e.kept]
            earlier = sorted({e.pose for e in kept if e.pose != t + 1})
            est = dict(zip(earlier, poses_of(earlier), strict=True)) if earlier else {}
            est[t + 1] = pred
            pos = np.array([est[e.pose][:2] for e in kept]).reshape(-1, 2)
            admitted = admit(pos, pred[:2], cfg)
            if pred_cov is None:
                pred_cov = np.asarray(predicted_cov(), dtype=float)[:2, :2]
            entry = _Ranged(t + 1, r, float(sig[i]), pred_cov, admitted)
            buf.append(entry)
            if not admitted:
                continue
            kept.append(entry)
            pos = np.vstack([pos, pred[:2]])
            if len(kept) >= cfg.min_ranges:
                fix = fix_from_ranges(pos, np.array([e.r for e in kept]),
                                      np.array([e.sigma for e in kept]) ** 2, cfg,
                                      position_cov=np.array([e.pos_cov for e in kept]))
                if fix.accepted:
                    self._new_landmark(b, lid, fix.position)
                    for e in buf:
                        b.graph.add(gtsam.RangeFactor2D(pose_key(e.pose), landmark_key(lid), e.r,
                                                        gtsam.noiseModel.Isotropic.Sigma(1,
                                                                                         e.sigma)))
                    b.pending[lid] = []
                    continue
            if len(kept) > cfg.max_ranges:  # the most redundant kept range becomes factor-only
                drop = kept[most_redundant(pos)]
                buf[next(j for j, e in enumerate(buf) if e is drop)] = replace(drop, kept=False)

    def commit(self, b: _StepBuild) -> None:
        """Apply a build's bookkeeping (after the solver accepted its factors)."""
        self.known.update(b.new_landmarks)
        for lid, buf in b.pending.items():
            if buf:
                self.pending[lid] = buf
            else:
                self.pending.pop(lid, None)

    def n_estimated(self) -> int:
        """Landmark variables that are estimated: the map's and the jointly estimated
        anchors' (known anchors, held by their prior, are not counted)."""
        return len(self.known) - sum(1 for a in self.anchor_pos if a in self.known)

    def reported_ids(self, anchors: bool = False) -> NDArray[np.int64]:
        """Sorted ids of the landmarks with a variable in the graph: the anchors with
        ``anchors``, else every other landmark."""
        ids = np.array(sorted(self.known), dtype=np.int64)
        return ids[np.isin(ids, self.info.anchor_ids) == anchors]


def _check_sequence(step: Step, expected: int) -> None:
    if int(step.index) != expected:
        raise DataError(f"steps out of order: expected step {expected}, got {step.index}",
                        step=int(step.index))


def _points_of(values: gtsam.Values, ids: NDArray[np.int64],
               all_ids: NDArray[np.int64]) -> Array:
    """Positions of ``ids`` (a sorted subset of ``all_ids``, the Point2 keys in ``values``)."""
    pts = gtsam.utilities.extractPoint2(values).reshape(-1, 2)
    if len(pts) != len(all_ids):
        raise EstimationError(f"expected {len(all_ids)} landmark values, found {len(pts)}")
    return pts[np.searchsorted(all_ids, ids)]


#: Keys per ``jointMarginalCovariance`` call in :func:`_joint_marginal_blocks` (bounds the
#: dense joint block at (2 * 256)^2 doubles).
MARGINAL_CHUNK = 256


def _joint_marginal_blocks(source: gtsam.ISAM2 | gtsam.Marginals, keys: list[int]) -> Array:
    """The 2 x 2 marginal covariance of each point key, shape (n, 2, 2), symmetrised.

    One ``jointMarginalCovariance`` per chunk of :data:`MARGINAL_CHUNK` keys: the shared
    factorisation is used once per chunk instead of once per key, and the dense joint
    block stays small.
    """
    out = np.empty((len(keys), 2, 2))
    for a in range(0, len(keys), MARGINAL_CHUNK):
        chunk = keys[a:a + MARGINAL_CHUNK]
        if len(chunk) == 1:
            out[a] = np.asarray(source.marginalCovariance(chunk[0]))
            continue
        joint = source.jointMarginalCovariance(gtsam.KeyVector(chunk)).fullMatrix()
        n = len(chunk)
        blocks = np.asarray(joint).reshape(n, 2, n, 2)
        idx = np.arange(n)
        out[a:a + n] = blocks[idx, :, idx, :]
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def _poses_of(values: gtsam.Values) -> Array:
    out = np.array(gtsam.utilities.extractPose2(values), dtype=float).reshape(-1, 3)
    out[:, 2] = wrap_angle(out[:, 2])
    return out


# --------------------------------------------------------------------------- iSAM2
class ISAM2Mapper(Mapper):
    """Incremental smoothing and mapping with gtsam's iSAM2 (design section 3).

    Each step's new factors and values are handed to ``ISAM2.update`` exactly once (then
    ``extra_updates`` empty updates), and the local graph is discarded.

    Estimate queries. After each update the mapper queries only the newest pose,
    ``isam.calculateEstimatePose2(X(t))`` (back-substitution of the changed cliques and one
    retraction), which it needs for the next prediction. ``calculateEstimate()`` (every
    variable) costs time linear in the graph and can exceed the update itself; it is only
    called by :meth:`landmarks` and :meth:`trajectory` (see the benchmarks).
    :meth:`pose`'s covariance is ``isam.marginalCovariance(X(t))``, rotated to world
    ``(x, y, phi)``; :meth:`landmarks` computes one marginal per landmark.

    Parameters
    ----------
    info : DatasetInfo
    config : ISAM2Config, optional
    rng : numpy.random.Generator, optional
        Unused (the method is deterministic).
    """

    name = "isam2"
    config_class = ISAM2Config

    def __init__(self, info: DatasetInfo, config: ISAM2Config | None = None, *,
                 rng: np.random.Generator | None = None) -> None:
        super().__init__(info, config, rng=rng)
        cfg = self.config
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(float(cfg.relinearize_threshold))
        params.relinearizeSkip = int(cfg.relinearize_skip)
        params.setFactorization(cfg.factorization)
        self._isam = gtsam.ISAM2(params)
        self._builder = _GraphBuilder(info, cfg)
        self._t = 0
        x0 = np.asarray(info.initial_pose, dtype=float)
        self._current = gtsam.Pose2(x0[0], x0[1], x0[2])
        self._cov_cache: Array | None = None
        self._lm_cache: LandmarkEstimates | None = None  # valid until the next update
        self._broken: str | None = None
        self._counts = {"updates": 0, "extra_updates": 0, "relinearized": 0,
                        "finish_updates": 0}
        self._finish_seconds = 0.0

    # ------------------------------------------------------------------ helpers
    def _check_usable(self) -> None:
        if self._broken is not None:
            raise EstimationError(f"mapper unusable after an earlier gtsam failure "
                                  f"({self._broken}); iSAM2 may be inconsistent")

    def _estimates_of(self, idx: list[int]) -> Array:
        out = np.empty((len(idx), 3))
        for j, k in enumerate(idx):
            p = self._isam.calculateEstimatePose2(pose_key(k))
            out[j] = (p.x(), p.y(), p.theta())
        return out

    def _predicted_cov(self, u: Array, Q: Array) -> Array:
        """World-frame covariance (3, 3) of ``X(t + 1)``: ``X(t)``'s marginal composed with u."""
        if self._t == 0:
            P = np.asarray(self.info.initial_cov, dtype=float)
        else:
            try:
                body = self._isam.marginalCovariance(pose_key(self._t))
            except RuntimeError as err:
                raise _gtsam_failure(err, self._t, "marginalCovariance") from err
            P = pose_cov_to_world(np.asarray(body), self._current.theta())
        x = np.array([self._current.x(), self._current.y(), self._current.theta()])
        return compose_with_covariance(x, P, u, np.asarray(Q, dtype=float))[1]

    def _solve(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                step: int | None, what: str,
                params: gtsam.ISAM2UpdateParams | None = None) -> gtsam.ISAM2Result:
        try:
            if params is None:
                res = self._isam.update(graph, values)
            else:
                res = self._isam.update(graph, values, params)
        except RuntimeError as err:
            e = _gtsam_failure(err, step, what)
            self._broken = str(e)
            raise e from err
        except Exception as err:  # not a solver failure, but iSAM2 may still be half-updated
            self._broken = f"step {step}: {type(err).__name__}: {err}"
            raise
        self._counts["relinearized"] += int(res.getVariablesRelinearized())
        return res

    # ------------------------------------------------------------------ contract
    def _update(self, step: Step) -> None:
        """Add one step's factors and update iSAM2 (see the class notes)."""
        self._check_usable()
        _check_sequence(step, self._t)
        t = self._t
        u = np.asarray(step.odometry, dtype=float)
        predicted = self._current.compose(gtsam.Pose2(u[0], u[1], u[2]))
        b = self._builder.build(step, predicted, self._estimates_of,
                                lambda: self._predicted_cov(u, step.odometry_cov))
        if t == 0:
            g0, v0 = self._builder.prior()
            g0.push_back(b.graph)
            v0.insert(b.values)
            b.graph, b.values = g0, v0
        self._solve(b.graph, b.values, t, "ISAM2.update")
        self._counts["updates"] += 1
        empty_g, empty_v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for _ in range(self.config.extra_updates):
            self._solve(empty_g, empty_v, t, "ISAM2.update (extra)")
            self._counts["extra_updates"] += 1
        self._builder.commit(b)
        self._t = t + 1
        try:
            self._current = self._isam.calculateEstimatePose2(pose_key(self._t))
        except RuntimeError as err:
            e = _gtsam_failure(err, t, "calculateEstimatePose2")
            self._broken = str(e)
            raise e from err
        self._cov_cache = None
        self._lm_cache = None

    def pose(self) -> PoseEstimate:
        """Newest pose; covariance from ``isam.marginalCovariance`` when configured."""
        mean = self.pose_mean()
        p = self._current
        if not self.config.pose_covariance:
            return PoseEstimate(mean, None)
        if self._t == 0:
            return PoseEstimate(mean, np.array(self.info.initial_cov, dtype=float))
        if self._cov_cache is None:
            try:
                body = self._isam.marginalCovariance(pose_key(self._t))
            except RuntimeError as err:
                raise _gtsam_failure(err, self._t - 1, "marginalCovariance") from err
            self._cov_cache = pose_cov_to_world(np.asarray(body), p.theta())
        return PoseEstimate(mean, self._cov_cache.copy())

    def landmarks(self) -> LandmarkEstimates:
        """Every estimated landmark (``calculateEstimate()``, plus one marginal each).

        The result is cached until the next update, so repeated calls are free.
        """
        self._check_usable()
        if self._lm_cache is None:
            self._lm_cache = self._compute_landmarks()
        c = self._lm_cache
        return LandmarkEstimates(c.ids.copy(), c.mean.copy(),
                                 None if c.cov is None else c.cov.copy())

    def pose_mean(self) -> Array:
        """Newest pose mean (no marginal)."""
        self._check_usable()
        p = self._current
        return np.array([p.x(), p.y(), float(wrap_angle(p.theta()))])

    def landmark_means(self) -> LandmarkEstimates:
        """Every estimated landmark's mean (``calculateEstimate()``, no marginals)."""
        self._check_usable()
        if self._lm_cache is not None:
            c = self._lm_cache
            return LandmarkEstimates(c.ids.copy(), c.mean.copy(), None)
        ids = self._builder.reported_ids()
        if ids.size == 0:
            return LandmarkEstimates(ids, np.zeros((0, 2)), None)
        try:
            values = self._isam.calculateEstimate()
        except RuntimeError as err:
            raise _gtsam_failure(err, self._t - 1, "calculateEstimate") from err
        all_ids = np.array(sorted(self._builder.known), dtype=np.int64)
        return LandmarkEstimates(ids, _points_of(values, ids, all_ids), None)

    def anchors(self) -> LandmarkEstimates:
        """The anchors with a variable in the graph (known ones get theirs at their first
        sighting): estimates and, when configured, marginals (as :meth:`landmarks`)."""
        self._check_usable()
        return self._compute_landmarks(self._builder.reported_ids(anchors=True))

    def _compute_landmarks(self, ids: NDArray[np.int64] | None = None) -> LandmarkEstimates:
        ids = self._builder.reported_ids() if ids is None else ids
        if ids.size == 0:
            return LandmarkEstimates(ids, np.zeros((0, 2)),
                                     np.zeros((0, 2, 2)) if self.config.landmark_covariance
                                     else None)
        step = self._t - 1
        try:
            values = self._isam.calculateEstimate()
            all_ids = np.array(sorted(self._builder.known), dtype=np.int64)
            mean = _points_of(values, ids, all_ids)
            cov = None
            if self.config.landmark_covariance:
                cov = _joint_marginal_blocks(self._isam, [landmark_key(int(i)) for i in ids])
        except RuntimeError as err:
            raise _gtsam_failure(err, step, "landmark estimates") from err
        return LandmarkEstimates(ids, mean, cov)

    def finish(self) -> None:
        """Final relinearisation: forced relinearising updates with a fine threshold.

        The relinearisation threshold is lowered to ``finish_relinearize_threshold`` (the
        python binding's ``ISAM2.params()`` returns a reference, so this changes the
        running solver) and ``update(force_relinearize=True)`` is called until no variable
        is relinearised (then the estimate cannot move any more) or ``finish_max_updates``
        calls were made; the original threshold is restored afterwards.
        """
        self._check_usable()
        if self._t == 0:
            return
        start = time.perf_counter()
        params = self._isam.params()
        params.setRelinearizeThreshold(float(self.config.finish_relinearize_threshold))
        up = gtsam.ISAM2UpdateParams()
        up.force_relinearize = True
        empty_g, empty_v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        try:
            for _ in range(self.config.finish_max_updates):
                res = self._solve(empty_g, empty_v, self._t - 1, "final relinearisation", up)
                self._counts["finish_updates"] += 1
                if res.getVariablesRelinearized() == 0:
                    break
        finally:
            if self._broken is None:
                params.setRelinearizeThreshold(float(self.config.relinearize_threshold))
        self._current = self._isam.calculateEstimatePose2(pose_key(self._t))
        self._cov_cache = None
        self._lm_cache = None
        self._finish_seconds = time.perf_counter() - start

    def trajectory(self) -> Array:
        """Smoothed trajectory ``X(0..T)``, shape (T + 1, 3) (``calculateEstimate()``)."""
        self._check_usable()
        if self._t == 0:
            return np.asarray(self.info.initial_pose, dtype=float)[None, :].copy()
        return _poses_of(self._isam.calculateEstimate())

    def stats(self) -> dict[str, float]:
        """Update counts, relinearised variables, pending range-only landmarks."""
        out = {k: float(v) for k, v in self._counts.items()}
        out["landmarks"] = float(self._builder.n_estimated())
        out["pending_landmarks"] = float(len(self._builder.pending))
        out["finish_seconds"] = float(self._finish_seconds)
        return out

    # ------------------------------------------------------------------ extras
    @property
    def isam(self) -> gtsam.ISAM2:
        """The underlying ``gtsam.ISAM2`` (read-only use: benchmarks, batch init)."""
        return self._isam

    @property
    def n_steps(self) -> int:
        """Number of steps consumed."""
        return self._t

    def estimate_values(self) -> gtsam.Values:
        """``isam.calculateEstimate()``: every variable (linear cost in the graph size)."""
        self._check_usable()
        return self._isam.calculateEstimate()


# --------------------------------------------------------------------------- batch
class BatchMapper(Mapper):
    """Whole-graph Levenberg-Marquardt (the offline reference; design section 3).

    :meth:`step` only accumulates factors and initial values (by default an
    :class:`ISAM2Mapper` run alongside, ``init="isam2"``; or dead reckoning plus first
    sightings, ``init="dead_reckoning"``); the optimisation runs in :meth:`finish`. Before
    :meth:`finish` (and after a step that follows it) :meth:`pose` and :meth:`landmarks`
    return the current initial values: iSAM2's estimates, or the dead-reckoned pose with
    its linearly propagated covariance and first-sighting landmark positions without
    covariance. After :meth:`finish` they return LM's result with ``gtsam.Marginals``
    covariances. A step after :meth:`finish` keeps the result as the initial values of the
    old variables (dead reckoning).

    Convergence. LM's result is an optimum only if LM met its tolerances: the last
    iteration decreased the error by at most ``relative_error_tol`` (relative) or
    ``absolute_error_tol`` (gtsam's ``checkConvergence``, on the errors before and after
    that iteration). Otherwise (it stopped at ``max_iterations``) :meth:`finish` warns
    (:class:`ConvergenceWarning`, with the errors and the last decrease) and
    ``stats()["lm_converged"]`` is 0, which the harness reads before using a run as the
    reference (:func:`compare.evaluate.choose_references`).

    Parameters
    ----------
    info : DatasetInfo
    config : BatchConfig, optional
    rng : numpy.random.Generator, optional
        Unused (the method is deterministic).
    """

    name = "batch"
    config_class = BatchConfig
    online = False

    def __init__(self, info: DatasetInfo, config: BatchConfig | None = None, *,
                 rng: np.random.Generator | None = None) -> None:
        super().__init__(info, config, rng=rng)
        cfg = self.config
        self._t = 0
        self._isam: ISAM2Mapper | None = None
        if cfg.init == "isam2":
            base = cfg.isam2 if cfg.isam2 is not None else ISAM2Config()
            graph_fields = {f: getattr(cfg, f) for f in GraphConfig.__dataclass_fields__}
            self._isam = ISAM2Mapper(info, replace(base, **graph_fields), rng=rng)
            self._builder = self._isam._builder
        else:
            self._builder = _GraphBuilder(info, cfg)
            self._graph, self._initial = self._builder.prior()
        x0 = np.asarray(info.initial_pose, dtype=float)
        self._dr = [x0.copy()]  # initial values of the poses (dead reckoning)
        self._lm_init: dict[int, Array] = {}  # initial values of the landmarks
        self._dr_cov = np.array(info.initial_cov, dtype=float)
        self._result: gtsam.Values | None = None
        self._warm: gtsam.Values | None = None
        self._marginals: gtsam.Marginals | None = None
        self._lm_cov: Array | None = None  # landmark marginals of the current optimum
        self._lm: dict[str, float] = {}

    # ------------------------------------------------------------------ contract
    def _update(self, step: Step) -> None:
        """Accumulate one step's factors and initial values (no optimisation)."""
        _check_sequence(step, self._t)
        if self._isam is not None:
            self._isam._update(step)  # validated once, by this mapper's step
        else:
            u = np.asarray(step.odometry, dtype=float)
            last = self._dr[-1]
            new, cov = compose_with_covariance(last, self._dr_cov, u, step.odometry_cov)
            predicted = gtsam.Pose2(new[0], new[1], new[2])
            dr = self._dr
            b = self._builder.build(step, predicted, lambda idx: np.array([dr[k] for k in idx]),
                                    lambda: cov)
            self._graph.push_back(b.graph)
            self._initial.insert(b.values)
            self._builder.commit(b)
            self._lm_init.update(b.new_values)
            self._dr.append(new)
            self._dr_cov = cov
        if self._result is not None:  # warm start: keep the optimum for the old variables
            self._warm = self._result
            self._result = None
            self._marginals = None
            self._lm_cov = None
        self._t += 1

    def _graph_and_initial(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        if self._isam is not None:
            return self._isam.isam.getFactorsUnsafe(), self._isam.estimate_values()
        initial = gtsam.Values(self._initial)
        if self._warm is not None:
            initial.update(self._warm)
        return self._graph, initial

    def finish(self) -> None:
        """Run Levenberg-Marquardt on the whole graph; compute marginals if configured."""
        if self._t == 0:
            return
        cfg = self.config
        graph, initial = self._graph_and_initial()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(cfg.max_iterations))
        params.setRelativeErrorTol(float(cfg.relative_error_tol))
        params.setAbsoluteErrorTol(float(cfg.absolute_error_tol))
        params.setVerbosity("SILENT")
        params.setVerbosityLM("SILENT")
        last: list[tuple[float, float]] = []  # (error before, error after) of the last iteration

        def hook(_iteration: SupportsInt | SupportsIndex, before: SupportsFloat | SupportsIndex,
                 after: SupportsFloat | SupportsIndex) -> None:
            last[:] = [(float(before), float(after))]

        params.iterationHook = hook
        start = time.perf_counter()
        try:
            err0 = graph.error(initial)
            opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
            result = opt.optimize()
            err1 = graph.error(result)
        except RuntimeError as err:
            raise _gtsam_failure(err, self._t - 1, "Levenberg-Marquardt") from err
        seconds = time.perf_counter() - start
        if not (np.isfinite(err0) and np.isfinite(err1)):
            raise EstimationError(f"Levenberg-Marquardt gave a non-finite error "
                                  f"({err0} -> {err1})", step=self._t - 1)
        marginals = None
        if cfg.pose_covariance or cfg.landmark_covariance:
            try:
                marginals = gtsam.Marginals(graph, result)
            except RuntimeError as err:
                raise _gtsam_failure(err, self._t - 1, "Marginals") from err
        self._result = result
        self._marginals = marginals
        self._lm_cov = None
        self._warm = None
        iterations = int(opt.iterations())
        if last:
            before, after = last[0]
            converged = bool(gtsam.checkConvergence(
                float(cfg.relative_error_tol), float(cfg.absolute_error_tol),
                float(params.getErrorTol()), before, after))
            rel = (before - after) / before if before > 0 else 0.0
        else:  # no iteration: the initial error was already below LM's error tolerance
            converged, rel = bool(err0 <= params.getErrorTol()), 0.0
        self._lm = {"lm_iterations": float(iterations), "lm_initial_error": float(err0),
                    "lm_final_error": float(err1), "lm_seconds": seconds,
                    "lm_last_relative_decrease": float(rel),
                    "lm_converged": float(converged)}
        if not converged:
            warnings.warn(f"Levenberg-Marquardt did not converge: it stopped after "
                          f"{iterations} iterations (max_iterations={cfg.max_iterations}) at "
                          f"error {err1:.6g} (from {err0:.6g}), the last iteration decreasing "
                          f"it by {rel:.3g} (relative_error_tol={cfg.relative_error_tol:g}); "
                          f"init={cfg.init!r}. The result is not an optimum "
                          f"(stats()['lm_converged'] = 0)", ConvergenceWarning, stacklevel=2)

    def pose(self) -> PoseEstimate:
        """Last pose: optimum after :meth:`finish`, else the initial value (class notes)."""
        if self._result is None:
            if self._isam is not None:
                return self._isam.pose()
            mean = np.array(self._dr[-1], dtype=float)
            return PoseEstimate(mean, self._dr_cov.copy() if self.config.pose_covariance
                                else None)
        p = self._result.atPose2(pose_key(self._t))
        mean = np.array([p.x(), p.y(), float(wrap_angle(p.theta()))])
        cov = None
        if self._marginals is not None and self.config.pose_covariance:
            body = self._marginals.marginalCovariance(pose_key(self._t))
            cov = pose_cov_to_world(np.asarray(body), p.theta())
        return PoseEstimate(mean, cov)

    def landmarks(self) -> LandmarkEstimates:
        """Every estimated landmark but the anchors: optimum and marginals after
        :meth:`finish`."""
        if self._result is None and self._isam is not None:
            return self._isam.landmarks()
        est = self.landmark_means()
        marginals = self._usable_marginals()
        if marginals is None:
            return est
        if self._lm_cov is None:  # the optimum's marginals: computed once per finish()
            self._lm_cov = _joint_marginal_blocks(
                marginals, [landmark_key(int(i)) for i in est.ids])
        return LandmarkEstimates(est.ids, est.mean, self._lm_cov.copy())

    def anchors(self) -> LandmarkEstimates:
        """The anchors with a variable in the graph, as :meth:`landmarks` gives the others."""
        if self._result is None and self._isam is not None:
            return self._isam.anchors()
        est = self._means(self._builder.reported_ids(anchors=True))
        marginals = self._usable_marginals()
        if marginals is None:
            return est
        return LandmarkEstimates(est.ids, est.mean, _joint_marginal_blocks(
            marginals, [landmark_key(int(i)) for i in est.ids]))

    def _usable_marginals(self) -> gtsam.Marginals | None:
        """The optimum's marginals if landmark covariances are wanted, else None."""
        if self._result is not None and self.config.landmark_covariance:
            return self._marginals
        return None

    def landmark_means(self) -> LandmarkEstimates:
        """Every estimated landmark's mean but the anchors' (no marginals): as
        :meth:`landmarks`."""
        if self._result is None and self._isam is not None:
            return self._isam.landmark_means()
        return self._means(self._builder.reported_ids())

    def _means(self, ids: NDArray[np.int64]) -> LandmarkEstimates:
        if ids.size == 0:
            return LandmarkEstimates(ids, np.zeros((0, 2)), None)
        if self._result is None and self._warm is None:
            mean = np.array([self._lm_init[int(i)] for i in ids], dtype=float)
        else:
            values = self._result if self._result is not None else self._graph_and_initial()[1]
            mean = _points_of(values, ids, np.array(sorted(self._builder.known), dtype=np.int64))
        return LandmarkEstimates(ids, mean, None)

    def trajectory(self) -> Array:
        """Whole trajectory, shape (T + 1, 3): the optimum after :meth:`finish`."""
        if self._result is not None:
            return _poses_of(self._result)
        if self._isam is not None:
            return self._isam.trajectory()
        if self._warm is None:
            out = np.array(self._dr, dtype=float)
            out[:, 2] = wrap_angle(out[:, 2])
            return out
        return _poses_of(self._graph_and_initial()[1])

    def stats(self) -> dict[str, float]:
        """LM iterations, errors (initial, final), last relative decrease, time and
        ``lm_converged`` (1 or 0, see the class notes) after :meth:`finish`; pending
        range-only landmarks."""
        out = dict(self._lm)
        out["landmarks"] = float(self._builder.n_estimated())
        out["pending_landmarks"] = float(len(self._builder.pending))
        return out

    @property
    def graph(self) -> gtsam.NonlinearFactorGraph:
        """The accumulated factor graph (read-only use)."""
        return self._graph_and_initial()[0]


def batch_reference(dataset: Dataset, config: BatchConfig | None = None
                    ) -> tuple[Array, NDArray[np.int64], Array]:
    """Batch LM solution of a whole dataset: the reference where ground truth is missing.

    The default initialises LM from an iSAM2 run (``init="isam2"``, the class default),
    not from dead reckoning: on long runs with poor odometry (Victoria Park) LM started from
    dead reckoning can reach its iteration limit far from the optimum or stall in a worse
    local minimum, while iSAM2's estimate is already near the optimum, so LM converges in a
    few iterations. A solution LM did not converge to comes with a
    :class:`ConvergenceWarning` (turn it into an error with ``warnings.simplefilter``).

    Parameters
    ----------
    dataset : Dataset
    config : BatchConfig, optional
        Default ``BatchConfig(init="isam2")`` without marginals.

    Returns
    -------
    trajectory : ndarray, shape (T + 1, 3)
    ids : ndarray of int64, shape (n,)
        Sorted ids of every landmark in the solution, anchors included.
    positions : ndarray, shape (n, 2)
    """
    cfg = config if config is not None else BatchConfig(init="isam2", pose_covariance=False,
                                                        landmark_covariance=False)
    mapper = BatchMapper(dataset.info, cfg)
    for s in dataset.steps():
        mapper.step(s)
    mapper.finish()
    est = mapper.landmarks().merged(mapper.anchors())
    return mapper.trajectory(), est.ids, est.mean
