"""The hybrid's Bayesian part in gtsam iSAM2: a sparse, incremental drop-in for AnchorEKF.

:class:`ISAM2Core` keeps what :class:`hybrid.localization.AnchorEKF` keeps (the pose and
the anchors, updated with anchor measurements only, design 2.1), but as a factor graph in
``gtsam.ISAM2`` instead of a dense joint covariance: the EKF's update costs O(K^2) in the K
jointly estimated anchors, iSAM2's incremental update re-eliminates only the cliques the new
factors touch, so while exploring (design 2.12: online anchors make K grow with the explored
area) the cost per step stays near constant.

Graph (the iSAM2 baseline's, :mod:`baselines.gtsam_smoothers`)
-------------------------------------------------------------
* keys ``X(t) = gtsam.symbol('x', t)`` (``Pose2``; ``t`` counts :meth:`ISAM2Core.predict`
  calls, ``X(0)`` the initial pose) and ``L(id) = gtsam.symbol('l', id)`` (``Point2``);
* ``PriorFactorPose2`` on ``X(0)`` from ``info.initial_pose`` / ``info.initial_cov``;
* one ``BetweenFactorPose2`` per prediction, its covariance ``odometry_cov_scale * Q``;
* per anchor measurement a ``BearingRangeFactor2D`` (range-bearing) or ``RangeFactor2D``
  (range-only);
* a priori known anchors get a variable with a tight isotropic ``PriorFactorPoint2``
  (``anchor_std``, default :data:`hybrid.ranging.ANCHOR_STD`, the prior every method shares)
  at their first sighting; the EKF treats them as exact (the limit ``anchor_std -> 0``).
Covariances are rotated into gtsam's error frames and floored exactly as the baseline does
(``cov_floor_rel`` 1e-6 of the largest eigenvalue, ``cov_floor_abs`` 1e-10).

When iSAM2 is updated
---------------------
:meth:`~ISAM2Core.predict` does not touch iSAM2: it composes the pose mean and its world-frame
covariance like the EKF (``J_x P J_x^T + J_u Q J_u^T``, exact for the pose marginal) and
queues the odometry. :meth:`~ISAM2Core.update` builds every factor and value of the step
first (the queued odometry chain, the measurement factors, new anchors) and hands them to
``ISAM2.update`` once ("the commit"); steps whose anchors are all still being buffered
(range-only delayed initialisation) do not commit. After a commit it queries the newest pose
only (``calculateEstimatePose2``, ``marginalCovariance``) and the estimates of the anchors
measured (``calculateEstimatePoint2``), never ``calculateEstimate()``.

Relinearisation policy
----------------------
``ISAM2Params.relinearizeThreshold = 0.01`` (tangent units: m and rad) and
``relinearizeSkip = 10``: every tenth commit checks the deltas and relinearises the
variables whose delta exceeds 0.01; between checks iSAM2 keeps the linearisation and
solves for the delta (the estimate is the linearisation point plus the delta, so the
estimate itself is always current). Measured on the coverage family with joint anchors
(K = 200, see ``tests/benchmarks/test_bench_isam_core.py``): with ``relinearizeSkip = 1`` a
step relinearised 85 variables on average (lawnmower loop closures move a lane of poses by
more than a centimetre) and ``update`` cost 4.0 ms; with 10, 10 variables and 1.6 ms; the
threshold 0.1 instead of 0.01 changed little. The price is in the covariances: they are
iSAM2's at its linearisation point (see ``relative_pose_cov`` below). After a commit, while
the newest pose's estimate is more than ``iterate_threshold`` (default 0.1: one
Gauss-Newton step from a linearisation point off by delta errs by O(delta^2 / range),
negligible below that) away from its linearisation point (a re-sighting after a long
stretch without anchors: the EKF iterates there too, see ``AnchorEKF.update``), empty
``ISAM2.update`` calls with ``force_relinearize`` (one Gauss-Newton iteration each,
relinearising every variable past the threshold whatever ``relinearizeSkip`` says) are
made, at most ``max_extra_updates`` (default 4). The EKF's fallback start (the pose implied
by the first anchor when the iterations end inconsistent) is not mirrored.

Differences from the EKF
------------------------
The smoother relinearises past poses and anchors, the filter does not, so the two agree
only to first order (the tests: ~1e-6 relative with small noise). A jointly estimated
anchor is added at its first sighting with the initial value from the *predicted* pose (the
EKF uses the updated pose); its one factor carries no information on the rest, as in the
EKF. Range-only anchors are buffered under the shared rule exactly as in the EKF
(:mod:`hybrid.ranging`); once the fix is accepted, every kept buffered range becomes a
``RangeFactor2D`` on the pose it was taken from (the poses are in the graph, unlike the
EKF's, so nothing is approximated).

Consistency (``ConsistencyWarning``): before each commit the normalised innovation of the
measurements of placed anchors, ``nu^T (H Sigma H^T + R)^-1 nu`` with ``Sigma`` the joint
marginal of (predicted pose, measured anchors), is compared with the ``consistency_prob``
chi-square quantile (the EKF's posterior cost; equal for a linear-Gaussian model).

``relative_pose_cov``
---------------------
The conditional pose covariance given nearby anchors is computed exactly (to the iSAM2
linearisation) from one ``ISAM2.jointMarginalCovariance([X(c), L(a1), ...])`` (gtsam >= 4.3:
the joint marginal on the Bayes tree from the cliques of those keys and their shortcuts to
the root, not a batch factorisation of the graph), rotated to world coordinates at the
pose estimate's heading, propagated through the queued odometry (``Sigma_pa -> J
Sigma_pa``, ``Sigma_pp -> J Sigma_pp J^T + Q_queued``) and conditioned:
``Sigma_pp - Sigma_pa Sigma_aa^-1 Sigma_ap``. Every block comes from the same joint
marginal: the conditional is a small difference of large terms (the absolute covariance
holds the map's common drift; measured: conditional trace 0.2% of the absolute), so mixing
blocks from different factorisations (e.g. the cached absolute marginal after a rebuild)
amplifies their disagreement several hundred fold.

Measured (``tests/test_isam_core.py`` problem: 80 poses, 10 joint anchors, 3 conditioned
on): against ``gtsam.Marginals(...).jointMarginalCovariance`` on the whole graph at
iSAM2's linearisation point, relative error 2e-12, 0.17 ms against 3.0 ms for the batch;
against the batch at the current estimate (the linearisation point plus one Gauss-Newton
step), 3% (2.2-3.2% for relinearisation thresholds 0.1 to 0), and 4e-11 once iSAM2 is
iterated to convergence: the gap is the one Gauss-Newton step, amplified by the
cancellation above. On the coverage family the call costs 1-2.4 ms (K = 50 to 800), with
no visible trend in K: it depends on how deep the anchors' cliques sit.

Cost of the queries
-------------------
:meth:`~ISAM2Core.anchor_positions` returns a cache refreshed at each commit for the
anchors that commit measured or added (``calculateEstimatePoint2`` each): an anchor's
cached position is the estimate after its last measurement (later commits move unmeasured
anchors slightly; the cache is for selecting nearby anchors). It costs an O(K) copy.
:meth:`~ISAM2Core.anchor_estimates` calls ``calculateEstimate()`` and one
``jointMarginalCovariance`` per chunk of anchors: O(K) and more, once per run.

Measured per-step cost
----------------------
``tests/benchmarks/test_bench_isam_core.py`` on the coverage family with joint anchors
(``predict``, ``update``, ``pose_cov``, ``relative_pose_cov(2 R)``, ``anchor_positions``
per step, one thread, load average 2-5), CPU time per step over 200 steps once K anchors
are placed: 3.3 ms at K = 50, 2.8 ms at K = 200, 4.8 ms at K = 800 (median wall 2.6 ms; of
the 4.8: update 2.6, relative_pose_cov 2.0); the dense EKF with K anchors in its state
(2 measured per step): 0.9, 16 and 820 ms. Over a whole K = 920 run (11,448 steps,
1,000-step blocks) the exploration blocks average 2-10 ms with the lane pattern and no
trend in K; the final fifth of the run (the lawnmower's second pass over the start:
loop closures) costs 14-56 ms per step, relinearising 50-470 variables per step
(threshold 0.1: 14-34 ms). The estimate's accuracy is iSAM2's (one Gauss-Newton step per
update).

Failures and snapshots
----------------------
iSAM2 cannot undo an update. Every check that can fail (covariances, noise models, the
models' Jacobians) runs before the commit, so a failure there leaves the core exactly as it
was. :meth:`~ISAM2Core.snapshot` records the counters and queued state; :meth:`restore`
after a commit (the front end restores when a later part of the step fails) or after a
gtsam failure inside ``ISAM2.update`` rebuilds iSAM2 from the logged factors of the commits
before the snapshot (batch Levenberg-Marquardt, then one ``ISAM2.update``): O(graph), the
error path only. The public state (pose mean and covariance, anchor cache, counters) is then
the snapshot's exactly; the rebuilt iSAM2's linearisation point is the batch optimum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from hybrid import models
from hybrid.data import DatasetInfo, SensorKind, check_covariance, symmetric_part
from hybrid.errors import EstimationError
from hybrid.localization import (
    AnchorBookkeeping,
    LocalizationConfig,
)
from hybrid.ranging import ANCHOR_STD, admit, fix_from_ranges, most_redundant

__all__ = ["ISAM2Core", "pose_key", "landmark_key", "rot_block", "floored_cov",
           "measurement_noise", "MAX_INDEX"]

Array = NDArray[np.float64]

#: ``symbol`` indices must fit in the low 56 bits of a key
MAX_INDEX = (1 << 56) - 1
#: Keys per ``jointMarginalCovariance`` call in :meth:`ISAM2Core.anchor_estimates`
_CHUNK = 256


def pose_key(t: int) -> int:
    """gtsam key of pose ``t``: ``gtsam.symbol('x', t)`` (the baseline's)."""
    return gtsam.symbol("x", int(t))


def landmark_key(landmark_id: int) -> int:
    """gtsam key of a landmark: ``gtsam.symbol('l', id)`` (the baseline's)."""
    return gtsam.symbol("l", int(landmark_id))


def rot_block(angle: float) -> Array:
    """``blkdiag(R(angle), 1)``, shape (3, 3): a pose covariance between the body and the
    world frame (gtsam's ``Pose2`` covariances are in the body frame)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def measurement_noise(cov: Array, range_only: bool,
                      cache: dict[bytes, gtsam.noiseModel.Base]) -> gtsam.noiseModel.Base:
    """The gtsam noise model of one measurement covariance (1, 1) or (2, 2), from and into
    ``cache`` (keyed by its bytes, at most 4,096 entries): range-only an isotropic sigma,
    range-bearing a Gaussian in gtsam's (bearing, range) order (ours is (range, bearing))."""
    key = cov.tobytes()
    model = cache.get(key)
    if model is None:
        if range_only:
            model = gtsam.noiseModel.Isotropic.Sigma(1, float(np.sqrt(cov[0, 0])))
        else:
            model = gtsam.noiseModel.Gaussian.Covariance(cov[::-1, ::-1].copy())
        if len(cache) < 4096:
            cache[key] = model
    return model


def floored_cov(cov: Array, rel: float, absolute: float) -> Array:
    """Symmetrise and raise the eigenvalues to ``max(absolute, rel * largest)``, so that a
    rank-deficient covariance can be a gtsam noise model."""
    c = 0.5 * (cov + cov.T)
    w, V = np.linalg.eigh(c)
    floor = max(absolute, rel * float(w[-1]))
    if w[0] >= floor:
        return c
    return (V * np.maximum(w, floor)) @ V.T


@dataclass(frozen=True, eq=False)
class _Odo:
    """A queued odometry increment."""

    u: Array        # (3,) body-frame increment
    noise: gtsam.noiseModel.Base
    pose: Array     # (3,) predicted pose it leads to (initial value of its key)


@dataclass(frozen=True, eq=False)
class _Range:
    """A buffered range of a range-only anchor not yet placed."""

    pose: int       # pose index it was taken from
    xy: Array       # (2,) position estimate then
    pos_cov: Array  # (2, 2) its covariance then
    r: float
    var: float


class ISAM2Core(AnchorBookkeeping):
    """The anchor filter of :class:`hybrid.localization.AnchorEKF` as an iSAM2 smoother.

    Same interface and semantics (see the module docstring for the differences), plus
    :meth:`add_anchors`, :meth:`relative_pose_cov` and :meth:`anchor_positions`.

    Parameters
    ----------
    info : DatasetInfo
    config : LocalizationConfig, optional
        ``joint_anchors``, ``observability_window``, ``range_only``, ``odometry_cov_scale``
        and ``consistency_prob`` as for the EKF; ``max_iterations`` is not used (iSAM2's
        relinearisation replaces the iterated update, see ``max_extra_updates``).
    relinearize_threshold : float
        ``ISAM2Params.setRelinearizeThreshold`` (default 0.01).
    relinearize_skip : int
        ``ISAM2Params.relinearizeSkip`` (default 10).
    max_extra_updates : int
        Empty ``ISAM2.update()`` calls allowed after a commit (module docstring).
    iterate_threshold : float
        ... made while the newest pose's estimate is farther than this (max-abs tangent
        units) from its linearisation point (default 0.1).
    anchor_std : float
        Prior standard deviation on a priori known anchors.
    cov_floor_rel, cov_floor_abs : float
        Eigenvalue floor of the prior and odometry covariances (the baseline's).
    consistency_check : bool
        Compute the innovation chi-square test (one small joint marginal per commit).
    """

    def __init__(self, info: DatasetInfo, config: LocalizationConfig | None = None, *,
                 relinearize_threshold: float = 0.01, relinearize_skip: int = 10,
                 max_extra_updates: int = 4, iterate_threshold: float = 0.1,
                 anchor_std: float = ANCHOR_STD,
                 cov_floor_rel: float = 1e-6, cov_floor_abs: float = 1e-10,
                 consistency_check: bool = True) -> None:
        self.config = config or LocalizationConfig()
        self.sensor = SensorKind(info.sensor)
        self.anchor_ids = np.asarray(info.anchor_ids, dtype=np.int64)
        self._check_ids(self.anchor_ids)
        joint = self.config.joint_anchors
        if joint is None:
            joint = info.anchor_positions is None
        if not joint and info.anchor_positions is None:
            raise ValueError("joint_anchors=False needs a priori anchor positions "
                             "(info.anchor_positions is None)")
        self.joint = bool(joint)
        self.known_positions: dict[int, Array] = {}
        if not self.joint:
            for a, p in zip(self.anchor_ids, np.asarray(info.anchor_positions), strict=True):
                self.known_positions[int(a)] = np.array(p, dtype=float)
        self._online: set[int] = set()  # run-time anchors (always jointly estimated)
        self._thr = float(relinearize_threshold)
        self._params = gtsam.ISAM2Params()
        self._params.setRelinearizeThreshold(self._thr)
        self._params.relinearizeSkip = int(relinearize_skip)
        self._max_extra = int(max_extra_updates)
        self._iterate = float(iterate_threshold)
        self._anchor_std = float(anchor_std)
        self._floor = (float(cov_floor_rel), float(cov_floor_abs))
        self._consistency = bool(consistency_check)
        self._noise_cache: dict[bytes, gtsam.noiseModel.Base] = {}
        # iSAM2 and the log of every commit (for a rebuild on the error path)
        x0 = np.array(info.initial_pose, dtype=float)
        P0 = check_covariance(info.initial_cov, "initial pose covariance").copy()
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        noise = gtsam.noiseModel.Gaussian.Covariance(self._pose_noise(P0, float(x0[2])))
        g.add(gtsam.PriorFactorPose2(pose_key(0), gtsam.Pose2(*x0), noise))
        v.insert(pose_key(0), gtsam.Pose2(*x0))
        self._log: list[tuple[gtsam.NonlinearFactorGraph, gtsam.Values]] = []
        self.n_relinearized = 0  # variables relinearised by iSAM2, summed over updates
        self._isam = gtsam.ISAM2(self._params)
        self._commit_raw(g, v, None)
        self._broken = False
        # filter-facing state
        self._t = 0        # newest pose index
        self._c = 0        # newest committed pose index
        self._queue: list[_Odo] = []
        self._J = np.eye(3)  # d(newest pose) / d(X(c)), world frame
        self._Qacc = np.zeros((3, 3))  # the queued odometry's covariance at the newest pose
        self.x = x0
        self.P = P0
        self._committed_phi = float(x0[2])  # heading of X(c)'s estimate
        # anchors with a variable: id -> index into the cache arrays
        self._index: dict[int, int] = {}
        self._ids = np.zeros(0, dtype=np.int64)
        self._pos = np.zeros((0, 2))
        self._isjoint = np.zeros(0, dtype=bool)  # jointly estimated (not known a priori)
        self._order: NDArray[np.intp] | None = None
        self._pending: dict[int, list[_Range]] = {}
        self._seen_at: dict[int, int] = {}
        self._recent: dict[int, int] = {}
        self._seen_undo: list[tuple[int, int | None]] | None = None
        self._n_snapshots = 0
        self.n_updates = 0
        self.n_commits = 0
        self.n_extra_updates = 0
        self.n_rebuilds = 0
        self._warned = False
        self.n_inconsistent = 0
        self.n_checked = 0
        self._warned_consistency = False
        self._min_trace = float("inf")
        self._rel_cache: tuple | None = None
        min_needed = 2 if self.sensor is SensorKind.RANGE_BEARING else 3
        if len(self.anchor_ids) < min_needed:
            self._warn(f"only {len(self.anchor_ids)} anchor(s) for {self.sensor.value} sensing: "
                       f"at least {min_needed} spread-out anchors are needed for the pose to be "
                       "observable (with one range-bearing anchor, rotation of the trajectory "
                       "about it is unobservable; the pose belief spreads and the reliable-sensor "
                       "gate will reject more updates over time)")

    # ---------------------------------------------------------------- helpers
    @staticmethod
    def _check_ids(ids: NDArray[np.int64]) -> None:
        if ids.size and (ids.min() < 0 or ids.max() > MAX_INDEX):
            raise ValueError(f"anchor ids must be in [0, 2^56) to be gtsam symbols, got "
                             f"[{ids.min()}, {ids.max()}]")

    def _pose_noise(self, cov: Array, angle: float) -> Array:
        J = rot_block(-angle)
        return floored_cov(J @ np.asarray(cov, dtype=float) @ J.T, *self._floor)

    def _meas_noise(self, cov: Array) -> gtsam.noiseModel.Base:
        if cov.tobytes() not in self._noise_cache:
            np.linalg.cholesky(cov)  # LinAlgError unless positive definite
        return measurement_noise(cov, self.sensor is SensorKind.RANGE_ONLY, self._noise_cache)

    def _is_known(self, a: int) -> bool:
        return a in self.known_positions  # online anchors are never known a priori

    def _commit_raw(self, g: gtsam.NonlinearFactorGraph, v: gtsam.Values,
                    step: int | None) -> None:
        """One ``ISAM2.update``; logged; a gtsam failure rebuilds and raises."""
        try:
            res = self._isam.update(g, v)
        except RuntimeError as err:
            self._rebuild(len(self._log))
            raise EstimationError(f"gtsam failed in ISAM2.update: "
                                  f"{str(err).strip().splitlines()[0] if str(err) else err}",
                                  step=step) from err
        self._log.append((g, v))
        self.n_relinearized += int(res.getVariablesRelinearized())

    def _rebuild(self, n_commits: int) -> None:
        """A fresh iSAM2 from the first ``n_commits`` logged commits (error path).

        Linearised where the old iSAM2 was (its linearisation point restricted to the kept
        variables: the covariances are then the old ones up to round-off, unless the
        discarded commit relinearised some), or, if the old iSAM2 cannot say, at the logged
        initial values after batch Levenberg-Marquardt.
        """
        g = gtsam.NonlinearFactorGraph()
        logged = gtsam.Values()
        for gi, vi in self._log[:n_commits]:
            g.push_back(gi)
            logged.insert(vi)
        del self._log[n_commits:]
        try:
            lin = self._isam.getLinearizationPoint()
            v = gtsam.Values()
            for k in logged.keys():
                if gtsam.Symbol(k).chr() == ord("x"):
                    v.insert(k, lin.atPose2(k))
                else:
                    v.insert(k, lin.atPoint2(k))
        except RuntimeError:
            params = gtsam.LevenbergMarquardtParams()
            params.setRelativeErrorTol(1e-12)
            params.setAbsoluteErrorTol(1e-12)
            v = gtsam.LevenbergMarquardtOptimizer(g, logged, params).optimize()
        self._isam = gtsam.ISAM2(self._params)
        self._isam.update(g, v)
        self.n_rebuilds += 1

    def _world_pose_cov(self, key: int, phi: float) -> Array:
        G = rot_block(phi)
        return symmetric_part(G @ np.asarray(self._isam.marginalCovariance(key)) @ G.T)

    def _joint_world(self, anchor_keys: list[int]) -> tuple[Array, Array, Array]:
        """Joint marginal of (newest pose, anchors), world frame, through the queue.

        Returns the pose block (3, 3), the cross block (3, 2n) and the anchor block (2n, 2n).
        """
        keys = [pose_key(self._c), *anchor_keys]
        jm = self._isam.jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
        S = np.asarray(jm)
        JG = self._J @ rot_block(float(self._committed_phi))
        S_pa = JG @ S[:3, 3:]
        # the pose block from the same joint marginal (not self.P): the conditional is a
        # small difference of large terms, so its blocks must come from one factorisation
        S_pp = symmetric_part(JG @ S[:3, :3] @ JG.T + self._Qacc)
        return S_pp, S_pa, symmetric_part(S[3:, 3:])

    # ---------------------------------------------------------------- access
    @property
    def pose_mean(self) -> Array:
        """Pose estimate ``(x, y, phi)``, shape (3,)."""
        return self.x.copy()

    @property
    def pose_cov(self) -> Array:
        """Absolute (marginal) pose covariance, world ``(x, y, phi)``, shape (3, 3)."""
        return self.P.copy()

    def anchor_positions(self) -> tuple[NDArray[np.int64], Array]:
        """Ids (n,) and cached positions (n, 2) of the anchors placed, sorted by id (known
        anchors not yet seen included); cheap (module docstring: the cache)."""
        if self._order is None:
            self._order = np.argsort(self._ids, kind="stable")
        ids, pos = self._ids[self._order], self._pos[self._order]
        if self.joint:
            return ids, pos
        unseen = [a for a in self.known_positions if a not in self._index]
        if not unseen:
            return ids, pos
        ids = np.concatenate([ids, np.array(unseen, dtype=np.int64)])
        pos = np.vstack([pos, np.array([self.known_positions[a] for a in unseen])])
        o = np.argsort(ids, kind="stable")
        return ids[o], pos[o]

    def anchor_estimates(self) -> tuple[NDArray[np.int64], Array, Array]:
        """Ids (n,), positions (n, 2) and covariances (n, 2, 2) of the anchors placed so far.

        Known anchors (known-anchor mode): every a priori position, zero covariance, as the
        EKF reports them; online anchors from the smoother. ``calculateEstimate()`` plus
        joint marginals in chunks: O(K) or more, meant for once per run.
        """
        est = self._isam.calculateEstimate()
        out_ids, out_pos, out_cov = [], [], []
        if not self.joint:
            for a in sorted(self.known_positions):
                if a not in self._online:
                    out_ids.append(a)
                    out_pos.append(self.known_positions[a])
                    out_cov.append(np.zeros((2, 2)))
        est_ids = [int(a) for a in self._ids if not self._is_known(int(a))]
        keys = [landmark_key(a) for a in est_ids]
        covs = np.zeros((len(keys), 2, 2))
        for s in range(0, len(keys), _CHUNK):
            chunk = keys[s:s + _CHUNK]
            if len(chunk) == 1:
                covs[s] = np.asarray(self._isam.marginalCovariance(chunk[0]))
                continue
            S = np.asarray(self._isam.jointMarginalCovariance(gtsam.KeyVector(chunk))
                           .fullMatrix()).reshape(len(chunk), 2, len(chunk), 2)
            i = np.arange(len(chunk))
            covs[s:s + len(chunk)] = S[i, :, i, :]
        for a, k, c in zip(est_ids, keys, covs, strict=True):
            out_ids.append(a)
            out_pos.append(np.asarray(est.atPoint2(k), dtype=float))
            out_cov.append(symmetric_part(c))
        ids = np.array(out_ids, dtype=np.int64)
        o = np.argsort(ids, kind="stable")
        return (ids[o], np.array(out_pos, dtype=float).reshape(-1, 2)[o],
                np.array(out_cov, dtype=float).reshape(-1, 2, 2)[o])

    def relative_pose_cov(self, radius: float, max_anchors: int = 6) -> Array:
        """Pose covariance (3, 3) conditioned on the nearby jointly estimated anchors.

        The (at most ``max_anchors`` nearest) placed, jointly estimated anchors whose cached
        position lies within ``radius`` of the pose estimate: ``Sigma_pp - Sigma_pa
        Sigma_aa^-1 Sigma_ap`` from their joint marginal with the current pose (module
        docstring). Without such an anchor, the absolute marginal (:attr:`pose_cov`).
        Cached until the state changes.
        """
        key = (float(radius), int(max_anchors), self._t, self.n_commits, self.n_rebuilds)
        if self._rel_cache is not None and self._rel_cache[0] == key:
            return self._rel_cache[1].copy()
        out = self.P.copy()
        if len(self._ids) and max_anchors > 0:
            d2 = ((self._pos - self.x[:2]) ** 2).sum(axis=1)
            ok = (d2 <= float(radius) ** 2) & self._isjoint
            sel = np.flatnonzero(ok)
            if sel.size:
                if sel.size > max_anchors:
                    sel = sel[np.argsort(d2[sel], kind="stable")[:max_anchors]]
                P, S_pa, S_aa = self._joint_world([landmark_key(int(a))
                                                   for a in self._ids[sel]])
                K = np.linalg.solve(S_aa, S_pa.T).T
                out = symmetric_part(P - K @ S_pa.T)
        self._rel_cache = (key, out)
        return out.copy()

    def positions_of(self, ids: NDArray[np.int64]) -> Array:
        """Current positions (n, 2) of the placed or known anchors ``ids`` (n,): the
        smoother's estimate now (``calculateEstimatePoint2`` per key, a back-substitution
        of the few cliques that hold it), not the cache of :meth:`anchor_positions`, which
        is an anchor's estimate after its last measurement and goes stale when smoothing
        moves it."""
        out = np.empty((len(ids), 2))
        for i, a in enumerate(np.asarray(ids, dtype=np.int64).tolist()):
            if self._is_known(a) or a not in self._index:
                out[i] = self.known_positions[a]
            else:
                out[i] = np.asarray(self._isam.calculateEstimatePoint2(landmark_key(a)),
                                    dtype=float)
        return out

    def anchors_within(self, xy: Array, radius: float) -> NDArray[np.bool_]:
        """Whether some anchor (known or placed) lies within ``radius`` of each point
        ``xy`` (n, 2), shape (n,)."""
        _, pos = self.anchor_positions()
        if not len(pos) or not len(xy):
            return np.zeros(len(xy), dtype=bool)
        d2 = ((np.asarray(xy)[:, None, :] - pos[None]) ** 2).sum(axis=2)
        return (d2 <= radius * radius).any(axis=1)

    @property
    def n_joint_anchors(self) -> int:
        """Jointly estimated anchors in the smoother."""
        return int(self._isjoint.sum())

    @property
    def online_ids(self) -> set[int]:
        """Anchors declared by :meth:`add_anchors`."""
        return set(self._online)

    # ---------------------------------------------------------------- online anchors
    def add_anchors(self, ids: NDArray[np.int64]) -> None:
        """Declare landmark ids as jointly estimated anchors from now on ("online anchors").

        Their next measurements passed to :meth:`update` initialise them (first sighting,
        or the range-only rule). Ids that already are anchors are ignored.
        """
        ids = np.unique(np.asarray(ids, dtype=np.int64))
        self._check_ids(ids)
        new = ids[~np.isin(ids, self.anchor_ids)]
        if not new.size:
            return
        self._online.update(int(a) for a in new)
        self.anchor_ids = np.sort(np.concatenate([self.anchor_ids, new]))

    # ---------------------------------------------------------------- snapshots
    def snapshot(self) -> tuple:
        """The core's mutable state, for :meth:`restore` (O(K) copies of the cache)."""
        self._n_snapshots += 1
        return (self._n_snapshots, self.n_commits, self._t, self._c, list(self._queue),
                (self._J.copy(), self._Qacc.copy()), self.x.copy(), self.P.copy(),
                dict(self._index), self._ids.copy(), self._pos.copy(),
                {k: list(v) for k, v in self._pending.items()},
                self._book_snapshot(), set(self._online), self.anchor_ids.copy(),
                self._committed_phi, self._isjoint.copy())

    def restore(self, snap: tuple) -> None:
        """Return to the state of the most recent :meth:`snapshot` (rebuilds iSAM2 when a
        commit was made since: module docstring).

        Raises
        ------
        ValueError
            ``snap`` is not the most recent snapshot.
        """
        (k, n_commits, t, c, queue, J, x, P, index, ids, pos, pending, book, online,
         anchor_ids, phi, isjoint) = snap
        if k != self._n_snapshots:
            raise ValueError("restore() takes the most recent snapshot()")
        if n_commits != self.n_commits or len(self._log) != n_commits + 1:
            self._rebuild(n_commits + 1)  # the log also holds the prior's commit
            self.n_commits = n_commits
        self._t, self._c, self._queue = t, c, list(queue)
        self._J, self._Qacc = J[0].copy(), J[1].copy()
        self.x, self.P = x.copy(), P.copy()
        self._index, self._ids, self._pos, self._order = dict(index), ids.copy(), pos.copy(), None
        self._isjoint = isjoint.copy()
        self._pending = {a: list(v) for a, v in pending.items()}
        self._book_restore(book)
        self._online, self.anchor_ids, self._committed_phi = set(online), anchor_ids.copy(), phi
        self._rel_cache = None

    # ---------------------------------------------------------------- filter
    def predict(self, u: Array, Q: Array) -> None:
        """Propagate the pose with a body-frame increment ``u`` (3,) of covariance ``Q`` (3,3)
        (queued for the next commit; the marginal is composed as in the EKF)."""
        u = np.asarray(u, dtype=float)
        Q = np.asarray(Q, dtype=float) * self.config.odometry_cov_scale
        new, J_x, J_u = models.compose_jacobians(self.x, u)
        noise = gtsam.noiseModel.Gaussian.Covariance(self._pose_noise(Q, float(u[2])))
        JQJ = J_u @ Q @ J_u.T
        self.P = symmetric_part(J_x @ self.P @ J_x.T + JQJ)
        self._Qacc = J_x @ self._Qacc @ J_x.T + JQJ
        self._J = J_x @ self._J
        self.x = np.array(new, dtype=float)
        self._t += 1
        self._queue.append(_Odo(u.copy(), noise, self.x.copy()))

    def update(self, step: int, ids: NDArray[np.int64], z: Array, R: Array) -> int:
        """Add one step's anchor measurements and commit them to iSAM2 (module docstring).

        Parameters
        ----------
        step : int
            Step index, for messages and the diagnostic.
        ids, z, R : ndarray, shapes (n,), (n, d), (n, d, d)
            Anchor measurements of this step.

        Returns
        -------
        int
            Number of anchor measurements used (of anchors placed before the row).

        Raises
        ------
        EstimationError
            A measurement covariance not positive definite, a pose on an anchor, or gtsam
            failing; the core's state is then as before the call.
        """
        ids = np.asarray(ids, dtype=np.int64)
        z = np.asarray(z, dtype=float)
        R = np.asarray(R, dtype=float)
        if not self.joint:
            bad = [int(a) for a in ids if int(a) not in self.known_positions
                   and int(a) not in self._online]
            if bad:
                raise ValueError(f"step {step}: landmark(s) {bad[:3]} are not anchors")
        try:
            build = self._build(step, ids, z, R)
        except (np.linalg.LinAlgError, EstimationError, ValueError, RuntimeError) as exc:
            raise EstimationError(f"anchor update failed: {exc}", step=step,
                                  key="anchor " + ", ".join(str(int(a)) for a in ids[:3])
                                  ) from exc
        g, v, used, new_anchors, touched, pending, chi2 = build
        if g is not None:
            self._commit(step, g, v, new_anchors, touched)
        self._pending = pending
        if chi2 is not None:
            self._consistency_record(step, ids, *chi2)
        self._record_seen(step, ids, used)
        return used

    def _build(self, step: int, ids: NDArray[np.int64], z: Array, R: Array) -> tuple:
        """Every factor and value of one update, without touching the core."""
        t = self._t
        xk = pose_key(t)
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        new_anchors: dict[int, Array] = {}
        pending = {a: list(b) for a, b in self._pending.items()}
        touched: list[int] = []
        used = 0
        rb = self.sensor is SensorKind.RANGE_BEARING
        # rows of anchors placed before this step, for the consistency test
        pre_rows: list[int] = []
        for i, a in enumerate(ids.tolist()):
            noise = self._meas_noise(R[i])
            lk = landmark_key(a)
            placed_before = a in self._index
            if placed_before or a in new_anchors:
                used += 1
                if placed_before:
                    pre_rows.append(i)
            elif self._is_known(a):
                lm = self.known_positions[a]
                g.add(gtsam.PriorFactorPoint2(
                    lk, lm, gtsam.noiseModel.Isotropic.Sigma(2, self._anchor_std)))
                v.insert(lk, lm)
                new_anchors[a] = lm
                used += 1  # the EKF uses a known anchor's measurement at once
                pre_rows.append(i)
            elif rb:
                lm = models.inverse_range_bearing(self.x, z[i])
                v.insert(lk, lm)
                new_anchors[a] = np.asarray(lm, dtype=float)
            else:
                if self._buffer_range(a, t, float(z[i, 0]), float(R[i, 0, 0]), pending,
                                      g, v, new_anchors):
                    touched.append(a)
                continue
            if rb:
                g.add(gtsam.BearingRangeFactor2D(xk, lk, gtsam.Rot2(float(z[i, 1])),
                                                 float(z[i, 0]), noise))
            else:
                g.add(gtsam.RangeFactor2D(xk, lk, float(z[i, 0]), noise))
            touched.append(a)
        chi2 = None
        if self._consistency and pre_rows:
            chi2 = self._innovation(ids[pre_rows], z[pre_rows], R[pre_rows], new_anchors)
        if g.size() == 0:
            return None, None, used, new_anchors, touched, pending, chi2
        # the queued odometry chain, in front of the measurements
        head = gtsam.NonlinearFactorGraph()
        for j, o in enumerate(self._queue):
            k0, k1 = pose_key(self._c + j), pose_key(self._c + j + 1)
            head.add(gtsam.BetweenFactorPose2(k0, k1, gtsam.Pose2(*o.u), o.noise))
            v.insert(k1, gtsam.Pose2(*o.pose))
        head.push_back(g)
        return head, v, used, new_anchors, list(dict.fromkeys(touched)), pending, chi2

    def _buffer_range(self, a: int, t: int, r: float, var: float,
                      pending: dict[int, list[_Range]], g: gtsam.NonlinearFactorGraph,
                      v: gtsam.Values, new_anchors: dict[int, Array]) -> bool:
        """The EKF's delayed initialisation of a range-only anchor; True once placed (its
        kept ranges then become factors in ``g``)."""
        cfg = self.config.range_only
        buf = pending.setdefault(a, [])
        if not admit(np.array([b.xy for b in buf]).reshape(-1, 2), self.x[:2], cfg):
            return False
        buf.append(_Range(t, self.x[:2].copy(), self.P[:2, :2].copy(), r, var))
        fix = None
        if len(buf) >= cfg.min_ranges:
            fix = fix_from_ranges(np.array([b.xy for b in buf]), np.array([b.r for b in buf]),
                                  np.array([b.var for b in buf]), cfg,
                                  position_cov=np.array([b.pos_cov for b in buf]))
        if fix is None or not fix.accepted:
            if len(buf) > cfg.max_ranges:
                del buf[most_redundant(np.array([b.xy for b in buf]))]
            return False
        lk = landmark_key(a)
        v.insert(lk, np.asarray(fix.position, dtype=float))
        new_anchors[a] = np.asarray(fix.position, dtype=float)
        for b in buf:
            g.add(gtsam.RangeFactor2D(pose_key(b.pose), lk, b.r,
                                      gtsam.noiseModel.Isotropic.Sigma(1, math.sqrt(b.var))))
        del pending[a]
        return True

    def _innovation(self, ids: NDArray[np.int64], z: Array, R: Array,
                    new_anchors: dict[int, Array]) -> tuple[float, int] | None:
        """Normalised innovation squared of the rows of anchors with a variable (or known)."""
        m, d = z.shape
        lm = np.array([new_anchors[a] if a in new_anchors else self._pos[self._index[a]]
                       for a in ids.tolist()]).reshape(m, 2)
        if self.sensor is SensorKind.RANGE_BEARING:
            zhat, H_x, H_l = models.range_bearing_jacobians(self.x, lm)
            nu = z - zhat
            nu[:, 1] = models.wrap_angle(nu[:, 1])
        else:
            zhat, H_x, H_l = models.range_only_jacobians(self.x, lm)
            nu = z - zhat
        in_graph = [a for a in dict.fromkeys(ids.tolist()) if a in self._index]
        n = len(in_graph)
        col = {a: 3 + 2 * j for j, a in enumerate(in_graph)}
        if n:
            P, S_pa, S_aa = self._joint_world([landmark_key(a) for a in in_graph])
            S = np.zeros((3 + 2 * n, 3 + 2 * n))
            S[:3, :3], S[:3, 3:], S[3:, :3], S[3:, 3:] = P, S_pa, S_pa.T, S_aa
        else:
            S = self.P
        H3 = np.zeros((m, d, S.shape[0]))
        H3[:, :, :3] = H_x
        for i, a in enumerate(ids.tolist()):
            if a in col:
                H3[i, :, col[a]:col[a] + 2] = H_l[i]
        H = H3.reshape(m * d, -1)
        Rb = np.zeros((m * d, m * d))
        for i in range(m):
            Rb[i * d:(i + 1) * d, i * d:(i + 1) * d] = R[i]
        nu = nu.reshape(-1)
        return float(nu @ np.linalg.solve(H @ S @ H.T + Rb, nu)), m * d

    def _consistency_record(self, step: int, ids: NDArray[np.int64], J: float,
                            dof: int) -> None:
        self._record_consistency(step, ids, J, dof, "normalised innovation", "smoother")

    def _commit(self, step: int, g: gtsam.NonlinearFactorGraph, v: gtsam.Values,
                new_anchors: dict[int, Array], touched: list[int]) -> None:
        """Hand a build to iSAM2 and refresh the newest pose and the touched anchors."""
        self._commit_raw(g, v, step)
        t = self._t
        xk = pose_key(t)
        try:
            lin = self._queue[-1].pose if self._queue else self.x  # X(t)'s linearisation
            est = self._isam.calculateEstimatePose2(xk)
            for _ in range(self._max_extra):
                d = gtsam.Pose2(*lin).localCoordinates(est)
                if float(np.abs(d).max()) <= self._iterate:
                    break
                up = gtsam.ISAM2UpdateParams()
                up.force_relinearize = True  # whatever relinearizeSkip says
                self.n_relinearized += int(self._isam.update(
                    gtsam.NonlinearFactorGraph(), gtsam.Values(), up).getVariablesRelinearized())
                self.n_extra_updates += 1
                lin = np.array([est.x(), est.y(), est.theta()])
                est = self._isam.calculateEstimatePose2(xk)
            x = np.array([est.x(), est.y(), models.wrap_angle(est.theta())], dtype=float)
            P = self._world_pose_cov(xk, float(x[2]))
            pts = [np.asarray(self._isam.calculateEstimatePoint2(landmark_key(a)), dtype=float)
                   for a in touched]
        except RuntimeError as err:  # iSAM2 accepted the factors but cannot answer
            self._rebuild(len(self._log) - 1)
            raise EstimationError(f"gtsam failed after ISAM2.update: {err}", step=step) from err
        self.n_commits += 1
        self._c = t
        self._queue = []
        self._J = np.eye(3)
        self._Qacc = np.zeros((3, 3))
        self.x, self.P, self._committed_phi = x, P, float(x[2])
        fresh = [a for a in touched if a not in self._index]
        if fresh:
            n0 = len(self._ids)
            self._ids = np.concatenate([self._ids, np.array(fresh, dtype=np.int64)])
            self._pos = np.vstack([self._pos, np.zeros((len(fresh), 2))])
            self._isjoint = np.concatenate([self._isjoint, np.array(
                [not self._is_known(a) for a in fresh], dtype=bool)])
            for j, a in enumerate(fresh):
                self._index[a] = n0 + j
            self._order = None
        for a, p in zip(touched, pts, strict=True):
            self._pos[self._index[a]] = p
        self._rel_cache = None
