"""The Bayesian part of the hybrid method: an EKF over the pose and the K anchors (eq. 3).

Only anchor measurements update this filter; every other landmark is left to
the frequentist mapper, so the cost per update is O(K^2) whatever the map size
(design 2.1). Anchors are either known a priori (``info.anchor_positions``;
the state is then the pose alone) or estimated jointly from their first
sighting (the state grows by two per anchor, eq. 3's joint form).

Range-only anchors with unknown positions cannot be initialised from one
range; they use delayed initialisation under the rule every method shares
(:mod:`hybrid.ranging`, ``config.range_only``): ranges are buffered with the
pose estimate they were taken from (a range joins only if taken
``min_spacing`` from the buffered positions; beyond ``max_ranges`` the most
redundant is dropped) until :func:`~hybrid.ranging.fix_from_ranges` accepts
the fix; its covariance is the fit's (from the range noise) plus the buffered
poses' mean position covariance, which is mostly common drift and so moves the
fix as a whole (the fix's Jacobians on the positions sum to the identity).
The buffered ranges are used for initialisation only (their poses are no
longer in the state), a documented approximation.

Anchors known a priori are exact here (eq. 3 with known anchors: the state is
the pose alone), the limit ``anchor_std -> 0`` of the prior the baselines put on
them (:data:`hybrid.ranging.ANCHOR_STD`, 1e-3 world units: below a thousandth of
the range variance of the datasets in this project).
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.special import chdtri

from hybrid import bivariate, ekf_kernel, models
from hybrid.data import DatasetInfo, SensorKind, check_covariance, symmetric_part
from hybrid.errors import EstimationError
from hybrid.ranging import RangingConfig, admit, fix_from_ranges, most_redundant, require_config
from hybrid.validation import check_fields, param

__all__ = ["LocalizationConfig", "AnchorEKF", "CORES", "ObservabilityWarning",
           "ConsistencyWarning"]


class ObservabilityWarning(UserWarning):
    """The anchors seen do not make the pose observable (design 2.10)."""


class ConsistencyWarning(UserWarning):
    """Anchor measurements disagree with the EKF's pose prior beyond chance."""


_TWO_PI = 2.0 * math.pi

#: Bayesian parts :func:`hybrid.frontend.make_core` builds.
CORES = ("ekf", "isam2")

#: Largest state (pose plus 2 per jointly estimated anchor) updated as a whole; larger
#: states are updated on their measured part and the rest follows exactly
#: (:meth:`AnchorEKF._iterated_update`). The paper's set-ups (K <= 3) stay below it.
DENSE_MAX = 32


def _wrap_scalar(a: float) -> float:
    """:func:`hybrid.models.wrap_angle` of one float, without array overhead.

    Python's float ``%`` and ``np.mod`` both take ``fmod`` and shift it to the divisor's
    sign, so the result is the same bits.
    """
    return math.pi - (math.pi - a) % _TWO_PI


@functools.lru_cache(maxsize=64)
def _block_index(m: int, d: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Row and column indices (m, d, d) of the ``m`` diagonal ``d x d`` blocks of an
    ``(m d, m d)`` matrix (read-only, cached)."""
    blk = np.arange(m)[:, None, None] * d
    bi = blk + np.arange(d)[None, :, None]
    bj = blk + np.arange(d)[None, None, :]
    bi.flags.writeable = bj.flags.writeable = False
    return bi, bj


@functools.lru_cache(maxsize=64)
def _chi2_quantile(dof: int, prob: float) -> float:
    """Upper ``prob`` quantile of chi-square(``dof``) (constant per dof: cached)."""
    return float(chdtri(dof, prob))


@dataclass(frozen=True)
class LocalizationConfig:
    """Parameters of the anchor EKF.

    Attributes
    ----------
    joint_anchors : bool or None
        True: estimate anchor positions jointly from their first sighting.
        False: use ``info.anchor_positions`` (must be given). None (default):
        use the a priori positions when the dataset gives them.
    observability_window : int
        Steps over which the distinct anchors seen are counted for the
        observability diagnostic.
    range_only : RangingConfig
        The shared range-only initialisation rule (:mod:`hybrid.ranging`).
    max_iterations : int
        Gauss-Newton iterations of the iterated measurement update (1: the plain
        EKF update, linearised once at the prior mean). See :meth:`AnchorEKF.update`.
    odometry_cov_scale : float
        Factor applied to every odometry covariance before the prediction (1: the
        data's own). For real data whose stated odometry noise is too optimistic
        (Victoria Park, see ``tests/test_hybrid_real.py``).
    core : {"ekf", "isam2"}
        The Bayesian part (:func:`hybrid.frontend.make_core`): the EKF of eq. 3
        (default, the paper), or the pose chain and the anchors in gtsam iSAM2
        (:class:`hybrid.isam_core.ISAM2Core`; per-step cost near constant in the number of
        anchors while exploring).
    step_tol : float
        The iterated update stops when a Gauss-Newton step is below ``step_tol (1 +
        max |x|)`` on every entry (default 1e-12: to round-off). Near convergence each
        step is about the square of the one before, so 1e-8 stops one or two
        linearisations earlier and moves the result by about ``1e-8 (1 + max |x|)``
        at most (``hybrid_online``'s comparison default).
    consistency_prob : float
        Tail probability of the chi-square test on each anchor update's
        posterior cost (:meth:`AnchorEKF.update`): a failure is counted
        (``inconsistent_updates``) and warned about once, never rejected.
    """

    joint_anchors: bool | None = None
    observability_window: int = param(50, integer=True, interval="[1, inf)")
    range_only: RangingConfig = field(default_factory=RangingConfig)
    max_iterations: int = param(20, integer=True, interval="[1, inf)")
    odometry_cov_scale: float = param(1.0, interval="(0, inf)")
    consistency_prob: float = param(1e-3, interval="(0, 1)")
    step_tol: float = param(1e-12, interval="(0, 1e-3]")
    core: str = param("ekf", one_of=CORES)

    def __post_init__(self) -> None:
        check_fields(self)
        require_config(self.range_only)


class AnchorBookkeeping:
    """What both Bayesian parts (:class:`AnchorEKF`, :class:`hybrid.isam_core.ISAM2Core`)
    record after an anchor update: the steps each anchor was last measured at, the three
    most recent, the update count, the smallest position-covariance trace and the
    observability warning (design 2.10). Expects the attributes ``_seen_at``,
    ``_seen_undo``, ``_recent``, ``n_updates``, ``P``, ``_min_trace``, ``_warned``,
    ``sensor``, ``config``, ``n_inconsistent`` and ``n_checked``."""

    _seen_at: dict[int, int]
    _seen_undo: list[tuple[int, int | None]] | None
    _recent: dict[int, int]
    n_updates: int
    P: NDArray[np.float64]
    _min_trace: float
    _warned: bool
    sensor: SensorKind
    config: LocalizationConfig
    n_inconsistent: int
    n_checked: int
    _warned_consistency: bool

    def diagnostics(self, step: int) -> dict[str, float]:
        """Observability diagnostic (design 2.10).

        Returns
        -------
        dict
            ``anchors_recent``: distinct anchors measured in the last
            ``observability_window`` steps; ``pose_cov_trace``: trace of the
            position covariance; ``pose_cov_growth``: ratio of the current trace
            to the smallest trace seen so far (growth of the pose covariance);
            ``steps_since_anchor``: steps since the last anchor measurement (the step
            count itself before the first); ``inconsistent_updates``: anchor updates
            whose posterior cost failed the chi-square test (:meth:`update`);
            ``anchor_updates``: anchor updates tested.
        """
        w = self.config.observability_window
        recent = sum(1 for t in self._seen_at.values() if step - t < w)
        tr = float(np.trace(self.P[:2, :2]))
        lo = self._min_trace
        last = max(self._seen_at.values(), default=-1)
        return {"anchors_recent": float(recent), "pose_cov_trace": tr,
                "pose_cov_growth": tr / lo if 0 < lo < float("inf") else 1.0,
                "steps_since_anchor": float(step - last),
                "inconsistent_updates": float(self.n_inconsistent),
                "anchor_updates": float(self.n_checked)}

    def _record_seen(self, step: int, ids: NDArray[np.int64], used: int) -> None:
        for a in ids.tolist():
            if self._seen_undo is not None:
                self._seen_undo.append((a, self._seen_at.get(a)))
            self._seen_at[a] = step
            self._recent.pop(a, None)
            self._recent[a] = step  # newest last
        while len(self._recent) > 3:
            del self._recent[next(iter(self._recent))]
        self.n_updates += used
        tr = float(np.trace(self.P[:2, :2]))
        self._min_trace = min(self._min_trace, tr)
        needed = 2 if self.sensor is SensorKind.RANGE_BEARING else 3
        w = self.config.observability_window
        if (step >= w and not self._warned
                and sum(1 for t in self._recent.values() if step - t < w) < needed):
            diag = self.diagnostics(step)
            self._warn(f"step {step}: only {int(diag['anchors_recent'])} anchor(s) measured in "
                       f"the last {self.config.observability_window} steps; the pose is not "
                       f"fully observable (position covariance trace {tr:.3g}, "
                       f"{diag['pose_cov_growth']:.3g}x its minimum)")

    def _book_snapshot(self) -> tuple:
        """The bookkeeping part of a snapshot (starts the undo log of last-seen steps)."""
        self._seen_undo = []
        return (self._seen_undo, dict(self._recent), self.n_updates, self._warned,
                self._min_trace, self.n_inconsistent, self._warned_consistency, self.n_checked)

    def _book_restore(self, book: tuple) -> None:
        """Undo the bookkeeping since :meth:`_book_snapshot` returned ``book``."""
        undo, recent, n, warned, lo, n_inc, warned_c, n_chk = book
        for a, old in reversed(undo):
            if old is None:
                del self._seen_at[a]
            else:
                self._seen_at[a] = old
        undo.clear()
        self._recent, self.n_updates, self._warned, self._min_trace = dict(recent), n, warned, lo
        self.n_inconsistent, self._warned_consistency, self.n_checked = n_inc, warned_c, n_chk

    def _record_consistency(self, step: int, ids: NDArray[np.int64], J: float, dof: int,
                            statistic: str, who: str) -> None:
        """Count one anchor update's chi-square test (``J`` against the ``consistency_prob``
        quantile of chi-square(``dof``)); warn once when the failures are clearly more
        frequent than chance (5 or more, and 10x the nominal rate). Counted, never
        rejected."""
        q = _chi2_quantile(dof, self.config.consistency_prob)
        self.n_checked += 1
        if J > q:
            self.n_inconsistent += 1
        if (J > q and not self._warned_consistency and self.n_inconsistent >= 5
                and self.n_inconsistent > 10 * self.config.consistency_prob * self.n_checked):
            warnings.warn(
                f"step {step}: anchor measurement(s) of {ids.tolist()} disagree with the pose "
                f"prior beyond chance ({statistic} {J:.3g} > chi-square({dof}) quantile "
                f"{q:.3g}; {self.n_inconsistent} of {self.n_checked} anchor updates so far, "
                f"{self.config.consistency_prob:g} expected): the {who} is overconfident "
                f"(odometry noise understated, see odometry_cov_scale) or the measurements "
                f"are outliers; counted, not rejected", ConsistencyWarning, stacklevel=6)
            self._warned_consistency = True

    def _warn(self, msg: str) -> None:
        if not self._warned:
            warnings.warn(msg, ObservabilityWarning, stacklevel=3)
            self._warned = True


class AnchorEKF(AnchorBookkeeping):
    """EKF over ``(x, y, phi)`` and the anchors (eq. 3), Joseph-form updates.

    Parameters
    ----------
    info : DatasetInfo
        Provides the initial pose and covariance, the sensor kind, the anchor
        ids and (optionally) their a priori positions.
    config : LocalizationConfig, optional
    """

    def __init__(self, info: DatasetInfo, config: LocalizationConfig | None = None) -> None:
        self.config = config or LocalizationConfig()
        #: "numba": the compiled Gauss-Newton loop (:mod:`hybrid.ekf_kernel`), else the
        #: numpy one (the reference); the default follows :data:`hybrid.bivariate.KERNEL`
        self.kernel = bivariate.KERNEL  # "numpy" when numba is missing
        self.sensor = SensorKind(info.sensor)
        self.anchor_ids = np.asarray(info.anchor_ids, dtype=np.int64)
        joint = self.config.joint_anchors
        if joint is None:
            joint = info.anchor_positions is None
        if not joint and info.anchor_positions is None:
            raise ValueError("joint_anchors=False needs a priori anchor positions "
                             "(info.anchor_positions is None)")
        self.joint = bool(joint)
        self.known_positions: dict[int, NDArray[np.float64]] = {}
        if not self.joint:
            for a, p in zip(self.anchor_ids, np.asarray(info.anchor_positions), strict=True):
                self.known_positions[int(a)] = np.array(p, dtype=float)
        self.x = np.array(info.initial_pose, dtype=float)
        self.P = check_covariance(info.initial_cov, "initial pose covariance").copy()
        self.slot: dict[int, int] = {}  # anchor id -> state offset (joint mode)
        self._slots_np: tuple | None = None  # cache of _slot_arrays
        self._pos_cache: tuple | None = None  # known anchors as arrays
        self.online_ids: set[int] = set()  # anchors declared by add_anchors
        self.known_cov: dict[int, NDArray[np.float64]] = {}  # pseudo-anchors' covariance
        self._pending: dict[int, list[tuple[NDArray, NDArray, float, float]]] = {}
        self._seen_at: dict[int, int] = {}  # anchor id -> last step it was measured
        # the (at most 3) most recently measured distinct anchors -> step, oldest first: all
        # the observability warning needs, without a pass over every anchor each step
        self._recent: dict[int, int] = {}
        # (anchor, previous last-seen step) written since the live snapshot, for restore()
        self._seen_undo: list[tuple[int, int | None]] | None = None
        self._n_snapshots = 0
        self.n_updates = 0
        self._warned = False
        self.n_inconsistent = 0  # anchor updates failing the posterior chi-square test
        self.n_checked = 0  # anchor updates tested
        self._warned_consistency = False
        self._min_trace = float("inf")  # smallest position-covariance trace after an update
        # the active window (set_active_radius; None: every anchor active, the plain EKF)
        self._active_r: float | None = None
        self._act: NDArray[np.bool_] | None = None  # per state entry: its row is current
        self._buf: NDArray[np.float64] | None = None  # capacity buffer P is a view of
        self._undo: list[tuple] = []  # in-place writes since the live snapshot
        self._snap_live = False
        self.n_activations = 0  # frozen anchors made active again
        self._refreshed_at: NDArray[np.float64] | None = None  # pose at the last refresh
        min_needed = 2 if self.sensor is SensorKind.RANGE_BEARING else 3
        if len(self.anchor_ids) < min_needed:
            self._warn(f"only {len(self.anchor_ids)} anchor(s) for {self.sensor.value} sensing: "
                       f"at least {min_needed} spread-out anchors are needed for the pose to be "
                       "observable (with one range-bearing anchor, rotation of the trajectory "
                       "about it is unobservable; the pose belief spreads and the reliable-sensor "
                       "gate will reject more updates over time)")

    # ---------------------------------------------------------------- access
    @property
    def pose_mean(self) -> NDArray[np.float64]:
        """Pose estimate ``(x, y, phi)``, shape (3,)."""
        return self.x[:3].copy()

    @property
    def pose_cov(self) -> NDArray[np.float64]:
        """Pose covariance, shape (3, 3)."""
        return self.P[:3, :3].copy()

    def anchor_estimates(self) -> tuple[NDArray[np.int64], NDArray[np.float64],
                                        NDArray[np.float64]]:
        """Ids (n,), positions (n, 2) and covariances (n, 2, 2) of the anchors placed so far."""
        k_ids = np.array(sorted(self.known_positions), dtype=np.int64)
        k_pos = np.array([self.known_positions[int(i)] for i in k_ids]).reshape(-1, 2)
        j_ids = np.array(sorted(self.slot), dtype=np.int64)
        j_pos = np.array([self.x[self.slot[int(i)]:self.slot[int(i)] + 2] for i in j_ids])
        j_cov = np.array([self.P[self.slot[int(i)]:self.slot[int(i)] + 2,
                                 self.slot[int(i)]:self.slot[int(i)] + 2] for i in j_ids])
        if not len(j_ids):
            return k_ids, k_pos, np.zeros((len(k_ids), 2, 2))
        ids = np.concatenate([k_ids, j_ids])
        order = np.argsort(ids, kind="stable")
        pos = np.concatenate([k_pos, j_pos.reshape(-1, 2)])[order]
        cov = np.concatenate([np.zeros((len(k_ids), 2, 2)), j_cov.reshape(-1, 2, 2)])[order]
        return ids[order], pos, cov

    def anchor_positions(self) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Ids (n,) and current positions (n, 2) of every anchor known or placed so far
        (unsorted: known first, then in the order they were placed). O(n), vectorised."""
        if self._pos_cache is None:
            k_ids = np.fromiter(self.known_positions, dtype=np.int64,
                                count=len(self.known_positions))
            k_pos = (np.array(list(self.known_positions.values())).reshape(-1, 2))
            self._pos_cache = (k_ids, k_pos)
        k_ids, k_pos = self._pos_cache
        if not self.slot:
            return k_ids, k_pos
        j_ids, slots = self._slot_arrays()
        return (np.concatenate([k_ids, j_ids]),
                np.concatenate([k_pos, self.x[slots[:, None] + np.arange(2)]]))

    def _slot_arrays(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Ids and state offsets of the anchors in the state, in the order placed (cached;
        rebuilt when the slot table changed)."""
        if self._slots_np is None or self._slots_np[2] is not self.slot \
                or len(self._slots_np[0]) != len(self.slot):
            ids = np.fromiter(self.slot.keys(), dtype=np.int64, count=len(self.slot))
            off = np.fromiter(self.slot.values(), dtype=np.int64, count=len(self.slot))
            self._slots_np = (ids, off, self.slot)
        return self._slots_np[0], self._slots_np[1]

    def add_anchors(self, ids: NDArray[np.int64]) -> None:
        """Declare landmark ``ids`` (n,) anchors from now on ("online anchors", an extension
        beyond the paper): jointly estimated, initialised from their next measurement given
        to :meth:`update` (in known-anchor mode too: only the dataset's anchors are known)."""
        new = np.setdiff1d(np.asarray(ids, dtype=np.int64), self.anchor_ids)
        if len(new):
            self.anchor_ids = np.concatenate([self.anchor_ids, new])
            self.online_ids.update(int(a) for a in new)

    def add_known_anchors(self, ids: NDArray[np.int64], xy: NDArray[np.float64],
                          cov: NDArray[np.float64]) -> None:
        """Fixed pseudo-anchors (promotion, known-anchor mode only): landmarks ``ids`` (n,)
        at ``xy`` (n, 2), not in the state; the position covariance ``cov`` (n, 2, 2) is
        added to the noise of their measurements (``R + H_l cov H_l^T``, ``H_l`` at the
        prior mean).

        Raises
        ------
        ValueError
            In joint mode (the position would be counted twice), or for an id that is
            already an anchor.
        """
        if self.joint:
            raise ValueError("fixed pseudo-anchors need anchors known a priori (joint mode "
                             "would count their positions twice)")
        ids = np.asarray(ids, dtype=np.int64)
        clash = np.isin(ids, self.anchor_ids)
        if clash.any():
            raise ValueError(f"landmark {int(ids[clash][0])} is already an anchor")
        for a, p, c in zip(ids.tolist(), np.asarray(xy, float), np.asarray(cov, float),
                           strict=True):
            self.known_positions[a] = p.copy()
            self.known_cov[a] = c.copy()
        self.anchor_ids = np.concatenate([self.anchor_ids, ids])
        self._pos_cache = None

    def relative_pose_cov(self, radius: float, max_anchors: int = 6) -> NDArray[np.float64]:
        """Pose covariance (3, 3) conditioned on the nearby jointly estimated anchors.

        ``Sigma_pp - Sigma_pa Sigma_aa^-1 Sigma_ap`` over the (at most ``max_anchors``
        nearest) placed anchors in the state whose estimate lies within ``radius`` (world
        units) of the pose estimate: how well the pose is known *relative to* the map
        around it, without the common drift of the whole anchor map that the absolute
        marginal carries (design 2.12). The absolute marginal when there is no such anchor
        (known anchors are exact and already condition it). O(k^3 + K) for k anchors near
        and K in the state.
        """
        if not self.slot:
            return self.pose_cov
        _, slots = self._slot_arrays()
        if self._act is not None and self._active_r is not None \
                and radius <= 0.9 * self._active_r and self._windowed():
            # every anchor within 0.9 r is active: thawed within r at the last refresh,
            # when the pose was less than 0.1 r from here (_refresh_active)
            slots = slots[self._act[slots]]
        pos = self.x[slots[:, None] + np.arange(2)]
        d2 = ((pos - self.x[:2]) ** 2).sum(axis=1)
        near = np.flatnonzero(d2 <= radius * radius)
        if not len(near):
            return self.pose_cov
        if len(near) > max_anchors:
            near = near[np.argsort(d2[near], kind="stable")[:max_anchors]]
        cols = (slots[near][:, None] + np.arange(2)).ravel()
        P = self.P
        S_pa = P[:3][:, cols]
        S_aa = self._block(cols)
        try:
            cond = P[:3, :3] - S_pa @ np.linalg.solve(S_aa, S_pa.T)
        except np.linalg.LinAlgError:
            return self.pose_cov
        cond = symmetric_part(cond)
        ev = np.linalg.eigvalsh(cond)
        if not ev[0] > 0:  # round-off on a nearly singular conditional: keep it PSD
            cond = cond + (max(-ev[0], 0.0) + 1e-12 * max(ev[-1], 1e-300)) * np.eye(3)
        return cond

    def positions_of(self, ids: NDArray[np.int64]) -> NDArray[np.float64]:
        """Current positions (n, 2) of the known or placed anchors ``ids`` (n,)."""
        out = np.empty((len(ids), 2))
        for i, a in enumerate(np.asarray(ids, dtype=np.int64).tolist()):
            out[i] = self._landmark(a)[0]
        return out

    @property
    def n_joint_anchors(self) -> int:
        """Jointly estimated anchors in the state."""
        return len(self.slot)

    def anchors_within(self, xy: NDArray[np.float64], radius: float) -> NDArray[np.bool_]:
        """Whether some anchor (known or placed) lies within ``radius`` of each point
        ``xy`` (n, 2), shape (n,)."""
        _, pos = self.anchor_positions()
        if not len(pos) or not len(xy):
            return np.zeros(len(xy), dtype=bool)
        d2 = ((np.asarray(xy)[:, None, :] - pos[None]) ** 2).sum(axis=2)
        return (d2 <= radius * radius).any(axis=1)

    # ---------------------------------------------------------------- active window
    def set_active_radius(self, radius: float | None) -> None:
        """Update only the anchors within ``radius`` (world units) of the pose estimate.

        An extension beyond the paper (design 2.12, docs/method.md deviation 17), akin to
        the Schmidt-Kalman ("consider") filter. Beyond :data:`DENSE_MAX` state entries,
        an update moves every mean as the full EKF does (the gain ``P_:s S^-1`` needs the
        measured rows only) but changes the covariance rows of the *active* part ``a``
        only (the pose, the anchors within ``radius``, every anchor measured): ``P_aa``
        and ``P_ab`` are those of the full update, and the frozen block ``P_bb`` is not
        reduced. The stored covariance is then the full update's plus the PSD term
        ``K_b S K_b^T`` it leaves out: an upper bound on the estimate's error covariance
        (the filter stays conservative), giving up only the certainty the frozen anchors
        would have gained while away. Cost per update O(n_a |s| n) for n_a active and n
        state entries, instead of O(n^2 |s|).

        Storage keeps every active row current; a frozen row is current in its frozen
        columns only (its entries against the active part are read from the active
        rows): :meth:`covariance` assembles the symmetric matrix. An anchor is frozen
        beyond ``1.25 radius`` (hysteresis) and made active again within ``radius``.
        ``None`` (default): every anchor active, the plain EKF.

        Raises
        ------
        ValueError
            For a radius that is not positive, or a call once anchors are frozen.
        """
        if radius is not None and not (radius > 0 and math.isfinite(radius)):
            raise ValueError(f"active radius must be positive and finite, got {radius!r}")
        if self._act is not None and not self._act.all():
            raise ValueError("set_active_radius before any anchor is frozen")
        self._active_r = None if radius is None else float(radius)
        self._act = None if radius is None else np.ones(self.x.shape[0], dtype=bool)

    @property
    def n_active_anchors(self) -> int:
        """Jointly estimated anchors whose rows are updated (all without a window)."""
        if self._act is None:
            return len(self.slot)
        return int(self._act[3:].sum()) // 2

    def covariance(self) -> NDArray[np.float64]:
        """The whole state covariance (n, n), symmetric (assembled from the current rows
        when an active window freezes some anchors; see :meth:`set_active_radius`)."""
        P = np.array(self.P)
        if self._act is not None and not self._act.all():
            act, fr = np.flatnonzero(self._act), np.flatnonzero(~self._act)
            P[np.ix_(fr, act)] = P[np.ix_(act, fr)].T
        return P

    def _block(self, idx: NDArray[np.intp]) -> NDArray[np.float64]:
        """The covariance block ``P[idx, idx]`` (k, k), taken from current rows."""
        B = self.P[np.ix_(idx, idx)]
        if self._act is not None:
            fr = ~self._act[idx]
            if fr.any() and not fr.all():
                B[np.ix_(fr, ~fr)] = B[np.ix_(~fr, fr)].T
        return B

    def _windowed(self) -> bool:
        return self._act is not None and self.x.shape[0] > DENSE_MAX

    def _log(self, rows: NDArray[np.intp], cols: NDArray[np.intp] | None) -> None:
        """Keep the entries about to be written in place (``cols`` None: whole rows)."""
        if cols is None:
            self._undo.append((rows, None, self.P[rows]))  # a copy (fancy index)
        else:
            self._undo.append((rows, cols, self.P[np.ix_(rows, cols)]))

    def _roll_back(self, mark: int) -> None:
        """Undo the in-place writes logged after ``mark``."""
        P = self.P if self._buf is None else self._buf
        while len(self._undo) > mark:
            rows, cols, old = self._undo.pop()
            if cols is None:
                P[rows, :old.shape[1]] = old
            else:
                P[np.ix_(rows, cols)] = old

    def _rolled_back(self, P0: NDArray[np.float64], n0: int) -> NDArray[np.float64]:
        """The matrix to return to after :meth:`_roll_back`: a view of the current buffer
        when ``P0`` was one of a buffer (it may have been reallocated since, and the log
        is undone on the current one), else ``P0`` itself (never written in place)."""
        if self._buf is not None and P0.base is not None:
            return self._buf[:n0, :n0]
        return P0

    def _refresh_active(self, measured: NDArray[np.int64]) -> None:
        """Freeze the anchors beyond 1.25 radius, activate those within it and the
        ``measured`` ones (see :meth:`set_active_radius`)."""
        assert self._act is not None and self._active_r is not None
        act = self._act
        r = self._active_r
        ms = np.fromiter((self.slot.get(int(a), -1) for a in measured), dtype=np.int64,
                         count=len(measured))
        ms = ms[ms >= 0]  # state offsets of the measured anchors in the state
        moved = self._refreshed_at is None or float(np.hypot(
            *(self.x[:2] - self._refreshed_at))) > 0.1 * r
        if not moved:  # the window as it was: only the measured anchors, if frozen
            if not len(ms) or act[ms].all():
                return
            slots = np.unique(ms)
            cur = act[slots]
            want = np.ones(len(slots), dtype=bool)
        else:
            _, slots = self._slot_arrays()
            pos = self.x[slots[:, None] + np.arange(2)]
            d2 = ((pos - self.x[:2]) ** 2).sum(axis=1)
            cur = act[slots]
            # frozen beyond 1.25 r, thawed within r; the pose moves < 0.1 r between
            # refreshes, so every anchor within 1.15 r of it stays active meanwhile
            want = np.where(cur, d2 <= 1.5625 * r * r, d2 <= r * r)
            want[np.isin(slots, ms)] = True
            self._refreshed_at = self.x[:2].copy()
        off = slots[cur & ~want]
        if len(off):  # frozen from now on: their columns in the frozen rows become current
            idx = (off[:, None] + np.arange(2)).ravel()
            act[idx] = False
            fr = np.flatnonzero(~act)
            self._log(fr, idx)
            self.P[np.ix_(fr, idx)] = self.P[np.ix_(idx, fr)].T
        on = slots[~cur & want]
        if len(on):  # active again: their rows against the active part from those rows
            idx = (on[:, None] + np.arange(2)).ravel()
            a_idx = np.flatnonzero(act)
            self._log(idx, a_idx)
            self.P[np.ix_(idx, a_idx)] = self.P[np.ix_(a_idx, idx)].T
            act[idx] = True
            self.n_activations += len(on)

    def snapshot(self) -> tuple:
        """The filter's mutable state, for :meth:`restore`: O(n) for the state of size n
        (the pose, plus the anchors in joint mode), independent of the anchors measured
        so far (their last-seen steps are restored from an undo log).

        Without an active window only :meth:`predict` writes into the covariance matrix in
        place, and only its pose rows and columns; every update and every new anchor makes
        a new matrix. So the snapshot holds the matrix itself with a copy of its pose rows.
        With a window the updates write in place too, into logged entries that
        :meth:`restore` puts back (:meth:`_roll_back`)."""
        self._n_snapshots += 1
        self._undo, self._snap_live = [], self._act is not None
        act = None if self._act is None else self._act.copy()
        return (self._n_snapshots, self.x.copy(), (self.P, self.P[:3].copy(), act),
                dict(self.slot),
                {k: list(v) for k, v in self._pending.items()}, self._book_snapshot(),
                self.anchor_ids, set(self.online_ids), dict(self.known_positions),
                dict(self.known_cov))

    def restore(self, snap: tuple) -> None:
        """Return to the state taken by the most recent :meth:`snapshot`.

        Raises
        ------
        ValueError
            ``snap`` is not the most recent snapshot.
        """
        (k, x, (P, P_rows, act), slot, pending, book, anchor_ids, online, known,
         known_cov) = snap
        if k != self._n_snapshots:
            raise ValueError("restore() takes the most recent snapshot()")
        if act is not None:  # active window: writes in place, undone from the log
            self._roll_back(0)
            P, self._act = self._rolled_back(P, len(x)), act
        self._snap_live = False
        P[:3] = P_rows
        P[:, :3] = P_rows.T
        self.x, self.P, self.slot, self._pending = x.copy(), P, dict(slot), dict(pending)
        self.anchor_ids, self.online_ids = anchor_ids, set(online)
        if len(known) != len(self.known_positions):
            self.known_positions, self.known_cov = dict(known), dict(known_cov)
            self._pos_cache = None
        self._book_restore(book)

    # ---------------------------------------------------------------- filter
    def predict(self, u: NDArray[np.float64], Q: NDArray[np.float64]) -> None:
        """Propagate the pose with a body-frame increment ``u`` (3,) of covariance ``Q`` (3,3)."""
        new, J_x, J_u = models.compose_jacobians(self.x[:3], u)
        P = self.P
        Q = Q * self.config.odometry_cov_scale
        Pxx = J_x @ P[:3, :3] @ J_x.T + J_u @ Q @ J_u.T
        P[:3, 3:] = J_x @ P[:3, 3:]
        P[3:, :3] = P[:3, 3:].T
        P[:3, :3] = symmetric_part(Pxx)
        self.x[:3] = new

    def update(self, step: int, ids: NDArray[np.int64], z: NDArray[np.float64],
               R: NDArray[np.float64]) -> int:
        """Iterated (Gauss-Newton) Joseph-form update with the anchor measurements of one step.

        The measurements of anchors already placed are applied together as one
        maximum-a-posteriori problem (eq. 3's measurement update)::

            x* = argmin_x (x - x0)^T P0^+ (x - x0) + sum_i r_i(x)^T R_i^-1 r_i(x),
            r_i(x) = z_i - h_i(x)   (bearing wrapped),

        solved by the iterated EKF recursion ``x_{n+1} = x0 + K_n (r(x_n) + H_n (x_n -
        x0))``, ``K_n = P0 H_n^T (H_n P0 H_n^T + R)^-1`` (Gauss-Newton on the cost above),
        with step halving whenever the cost does not decrease, for at most
        ``max_iterations`` linearisations (1 reproduces the plain EKF). The covariance is
        the Joseph form at the last linearisation point. The iterations stop when the
        step falls below ``1e-12 (1 + |x|_inf)``; a step is accepted when the cost does not
        rise beyond round-off (``1e-10`` relative). For range-bearing sensing, when the
        iterations from ``x0`` end inconsistent (cost above the ``consistency_prob``
        chi-square quantile), they are repeated from the pose that the first measured anchor
        implies at the prior heading (``xy = l - r (cos(b + phi0), sin(b + phi0))``) and the
        lower cost is kept.

        Why iterate. A single linearisation at the prior mean fails when the prior
        position uncertainty is comparable to the range to the anchor (a re-sighting
        after a long stretch without anchors): the measurement function is then far from
        linear over the prior, so one Gauss-Newton step from the prior mean can turn a
        consistent prior into an overconfident posterior far from the optimum. The
        iterated update lands on the optimum of the same cost.

        Anchors seen for the first time are initialised afterwards from the updated
        pose (joint mode; range-only: buffered, see the module docstring).

        Parameters
        ----------
        step : int
            Step index, for messages and the diagnostic.
        ids, z, R : ndarray, shapes (n,), (n, d), (n, d, d)
            Measurements of this step (non-anchors are ignored by the caller).

        Returns
        -------
        int
            Number of anchor measurements used in the update.

        Raises
        ------
        EstimationError
            If an innovation covariance is singular; the filter state is then
            left as it was before the call.
        """
        # no copy of P: nothing below writes into it (updates and new anchors make new
        # ones) except with an active window, whose in-place writes are logged
        x0, P0, slot0 = self.x.copy(), self.P, dict(self.slot)
        mark, act0 = len(self._undo), None if self._act is None else self._act.copy()
        pending0 = {k: list(v) for k, v in self._pending.items()}
        ids = np.asarray(ids, dtype=np.int64)
        placed = np.array([self._landmark(int(a))[0] is not None for a in ids], dtype=bool)
        used = int(placed.sum())
        where = None  # the anchor(s) named if the update fails
        try:
            if self._windowed():
                self._refresh_active(ids[placed])
            if used == len(ids):  # the usual case: every anchor already placed
                self._iterated_update(step, ids, np.asarray(z, float), np.asarray(R, float))
            elif used:
                self._iterated_update(step, ids[placed], np.asarray(z, float)[placed],
                                      np.asarray(R, float)[placed])
            for i in np.flatnonzero(~placed):
                a = int(ids[i])
                where = f"anchor {a}"
                if self._landmark(a)[0] is not None:  # placed by an earlier row of this step
                    self._iterated_update(step, ids[i:i + 1], np.asarray(z, float)[i:i + 1],
                                          np.asarray(R, float)[i:i + 1])
                    used += 1
                else:
                    self._initialise(step, a, z[i], R[i])
        except (np.linalg.LinAlgError, EstimationError, ValueError) as exc:
            if act0 is not None:
                self._roll_back(mark)
                P0, self._act = self._rolled_back(P0, len(x0)), act0
            self.x, self.P, self.slot, self._pending = x0, P0, slot0, pending0
            if where is None:
                where = "anchor " + ", ".join(str(int(a)) for a in ids[placed][:3])
            raise EstimationError(f"anchor update failed: {exc}", step=step,
                                  key=where) from exc
        if not self._snap_live:
            del self._undo[mark:]
        self._record_seen(step, ids, used)
        return used

    def _landmark(self, a: int) -> tuple[NDArray[np.float64] | None, int | None]:
        known = self.known_positions.get(a)
        if known is not None:
            return known, None
        s = self.slot.get(a)
        return (None, None) if s is None else (self.x[s:s + 2], s)

    def _linearise(self, x: NDArray[np.float64], lm_known: NDArray[np.float64],
                   joint_at: tuple | None, z: NDArray[np.float64]
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Stacked residuals ``z - h(x)`` (m d,) and Jacobian ``dh/dx`` (m d, n) at ``x``.

        ``joint_at`` is None when no measured anchor is in the state, else
        ``(rows, state_idx, h_idx)`` from :meth:`_joint_index`: the measurement rows of the
        anchors in the state, their state indices (j, 2) and the entries of ``H``
        (as a (m, d, n) array) that receive ``dh/d landmark`` of those rows.
        """
        m, d = z.shape
        n = x.shape[0]
        if joint_at is None:
            lm = lm_known
        else:
            lm = lm_known.copy()
            lm[joint_at[0]] = x[joint_at[1]]
        if self.sensor is SensorKind.RANGE_BEARING:
            zhat, H_x, H_l = models.range_bearing_jacobians(x[:3], lm)
            res = z - zhat
            res[:, 1] = models.wrap_angle(res[:, 1])
        else:
            zhat, H_x, H_l = models.range_only_jacobians(x[:3], lm)
            res = z - zhat
        H = np.zeros((m, d, n))
        H[:, :, :3] = H_x
        if joint_at is not None:
            H[joint_at[2]] = H_l[joint_at[0]]
        return res.reshape(-1), H.reshape(m * d, n)

    @staticmethod
    def _joint_index(slots: NDArray[np.int64], d: int) -> tuple | None:
        """Index arrays of :meth:`_linearise` for state offsets ``slots`` (m,), -1 = known."""
        rows = np.flatnonzero(slots >= 0)
        if not rows.size:
            return None
        cols = slots[rows, None] + np.arange(2)                          # (j, 2)
        h_idx = (rows[:, None, None], np.arange(d)[None, :, None], cols[:, None, :])
        return rows, cols, h_idx

    def _iterated_update(self, step: int, ids: NDArray[np.int64], z: NDArray[np.float64],
                         R: NDArray[np.float64]) -> None:
        """Gauss-Newton MAP update of :meth:`update` for placed anchors (sets x, P).

        Up to :data:`DENSE_MAX` state entries the update runs on the whole state. Beyond,
        it runs on the measured part ``s`` (the pose and the measured anchors, its
        marginal prior ``P0_ss``) and is carried to the rest exactly as the linear update
        does: ``x_r = x0_r + P0_rs P0_ss^-1 (x_s - x0_s)``, ``P = P0 - G (P0_ss - P_ss)
        G^T`` with ``G = P0_:s P0_ss^-1`` (the measurements depend on ``s`` only, so the
        MAP problem over the whole state is the one over ``s`` plus this conditional
        shift): O(n^2 |s|) instead of the dense O(n^3).
        """
        m, _ = z.shape
        n = self.x.shape[0]
        lm_known = np.zeros((m, 2))
        slots = np.full(m, -1, dtype=np.int64)
        for i, a in enumerate(ids):
            lm, s = self._landmark(int(a))
            if s is None:
                lm_known[i] = lm
            else:
                slots[i] = s
        if self.known_cov:
            R = self._pseudo_anchor_noise(ids, lm_known, slots, z, R)
        if n <= DENSE_MAX:
            self.x, self.P = self._solve_update(step, ids, z, R, lm_known, slots, self.x,
                                                self.P)
            return
        uniq = np.unique(slots[slots >= 0])
        sub = np.concatenate([np.arange(3), (uniq[:, None] + np.arange(2)).ravel()])
        slots_s = np.where(slots >= 0, 3 + 2 * np.searchsorted(uniq, slots), -1)
        x0, P0 = self.x, self.P
        x0s, P0ss = x0[sub], P0[np.ix_(sub, sub)]
        xs, Pss = self._solve_update(step, ids, z, R, lm_known, slots_s, x0s, P0ss)
        dxs = xs - x0s
        dxs[2] = _wrap_scalar(float(xs[2]) - float(x0s[2]))
        if self._act is not None:
            self._schmidt_shift(sub, P0ss, xs, Pss, dxs)
            return
        G = np.linalg.solve(P0ss, P0[sub]).T                       # (n, |s|)
        x = x0 + G @ dxs
        x[sub] = xs
        # P0 - G D G^T with D = P0_ss - P_ss (PSD: the update only removes uncertainty)
        # written (G C)(G C)^T, D = C C^T: a product numpy evaluates as a symmetric rank-|s|
        # update, so the result is symmetric to the bit without a symmetrising pass
        lam, V = np.linalg.eigh(symmetric_part(P0ss - Pss))
        GC = G @ (V * np.sqrt(np.maximum(lam, 0.0)))
        P = P0 - GC @ GC.T
        P[np.ix_(sub, sub)] = Pss
        self.x, self.P = x, P

    def _schmidt_shift(self, sub: NDArray[np.intp], P0ss: NDArray[np.float64],
                       xs: NDArray[np.float64], Pss: NDArray[np.float64],
                       dxs: NDArray[np.float64]) -> None:
        """Carry the update of the measured part ``sub`` to the rest, in place
        (:meth:`set_active_radius`): ``x += Y^T dxs`` (every mean, as the full update),
        ``P_a: -= G_a D Y`` (the active rows) with ``Y = P0_ss^-1 P0_s:``, ``G_a = Y_:a^T``,
        ``D = P0_ss - P_ss``; ``P_bb`` is not reduced."""
        assert self._act is not None
        P = self.P
        act = np.flatnonzero(self._act)
        Y = np.linalg.solve(P0ss, P[sub])                          # (|s|, n), current rows
        Ga = Y[:, act].T                                           # (n_a, |s|)
        x = self.x + Y.T @ dxs  # every mean as the full update moves it: O(n |s|)
        x[sub] = xs
        old = P[act]  # a copy (fancy index): kept for restore
        self._undo.append((act, None, old))
        rows = old - (Ga @ (P0ss - Pss)) @ Y
        rows[:, act] = symmetric_part(rows[:, act])
        P[act] = rows
        P[np.ix_(sub, sub)] = Pss
        self.x = x

    def _pseudo_anchor_noise(self, ids: NDArray[np.int64], lm_known: NDArray[np.float64],
                             slots: NDArray[np.int64], z: NDArray[np.float64],
                             R: NDArray[np.float64]) -> NDArray[np.float64]:
        """``R + H_l cov H_l^T`` for the rows of fixed pseudo-anchors (m, d, d)."""
        rows = [i for i, a in enumerate(ids.tolist()) if a in self.known_cov]
        if not rows:
            return R
        R = np.array(R, dtype=float)
        lm = lm_known[rows]
        if self.sensor is SensorKind.RANGE_BEARING:
            _, _, H_l = models.range_bearing_jacobians(self.x[:3], lm)
        else:
            _, _, H_l = models.range_only_jacobians(self.x[:3], lm)
        C = np.array([self.known_cov[int(ids[i])] for i in rows])
        R[rows] += H_l @ C @ np.swapaxes(H_l, 1, 2)
        return R

    def _solve_update(self, step: int, ids: NDArray[np.int64], z: NDArray[np.float64],
                      R: NDArray[np.float64], lm_known: NDArray[np.float64],
                      slots: NDArray[np.int64], x0: NDArray[np.float64],
                      P0: NDArray[np.float64]
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The iterated update of :meth:`update` on the state ``x0`` (n,), ``P0`` (n, n)
        whose anchor offsets are ``slots`` (m,) (-1: known at ``lm_known``); returns the
        posterior mean and covariance (counts the consistency test)."""
        m, d = z.shape
        n = x0.shape[0]
        joint_at = self._joint_index(slots, d)
        # block diagonal R and its inverse, inverted per block (the off-block entries
        # of the LU inverse of Rb are exact zeros, so this is the same matrix)
        bi, bj = _block_index(m, d)
        Rb = np.zeros((m * d, m * d))
        Rb[bi, bj] = R
        Rinv = np.zeros((m * d, m * d))
        Rinv[bi, bj] = np.linalg.inv(R)
        try:  # positive definite (the usual case): an LU inverse; else the pseudo-inverse
            np.linalg.cholesky(P0)
            Pinv = np.linalg.inv(P0)
        except np.linalg.LinAlgError:
            Pinv = np.linalg.pinv(P0, hermitian=True)

        x0_2 = float(x0[2])
        step_tol = self.config.step_tol

        def dev(x):
            e = x - x0
            e[2] = _wrap_scalar(float(x[2]) - x0_2)
            return e

        def cost(e, res):  # the MAP cost at x, given e = dev(x) and res = r(x)
            return float(e @ Pinv @ e + res @ Rinv @ res)

        def gauss_newton(x):
            # returns x, res, H, J and the gain K at that H when already computed (else None)
            res, H = self._linearise(x, lm_known, joint_at, z)
            e = dev(x)
            J = cost(e, res)
            K_at = None
            for _ in range(self.config.max_iterations - 1):
                PHt = P0 @ H.T
                K = K_at = np.linalg.solve(H @ PHt + Rb, PHt.T).T
                x_new = x0 + K @ (res + H @ e)
                x_new[2] = _wrap_scalar(float(x_new[2]))
                step_ = dev(x_new) - e
                tol = step_tol * (1.0 + float(np.abs(x).max()))
                if float(np.abs(step_).max()) <= tol:
                    # converged: a step this small changes the cost by round-off only, so
                    # the decrease test below would halve it for nothing
                    break
                accepted = False
                for _ in range(30):  # halve the step until the cost decreases
                    cand = x + step_
                    cand[2] = _wrap_scalar(float(cand[2]))
                    try:
                        res_c, H_c = self._linearise(cand, lm_known, joint_at, z)
                    except ValueError:  # the iterate hit an anchor: range zero
                        step_ = 0.5 * step_
                        continue
                    e_c = dev(cand)
                    J_c = cost(e_c, res_c)
                    if J_c <= J + 1e-10 * J:  # no increase beyond round-off
                        accepted = True
                        break
                    step_ = 0.5 * step_
                if not accepted:
                    break
                small = float(np.abs(step_).max()) <= tol
                x, res, H, J, e, K_at = cand, res_c, H_c, J_c, e_c, None
                if small:
                    break
            return x, res, H, J, K_at

        def fallback_start() -> NDArray[np.float64] | None:
            # the pose the first measured anchor implies at the prior heading
            if self.sensor is not SensorKind.RANGE_BEARING or self.config.max_iterations == 1:
                return None
            ev = np.linalg.eigvalsh(P0)
            if not ev[0] > 1e-12 * max(ev[-1], 1e-300):
                return None
            lm = lm_known[0] if slots[0] < 0 else x0[slots[0]:slots[0] + 2]
            a = z[0, 1] + x0[2]
            x1 = x0.copy()
            x1[:2] = lm - z[0, 0] * np.array([np.cos(a), np.sin(a)])
            return x1

        if self.kernel == "numba":  # the same loop, compiled (hybrid.ekf_kernel)
            rb = self.sensor is SensorKind.RANGE_BEARING

            def gauss_newton(x):  # noqa: F811 - the compiled loop replaces the one above
                x, res, H, J, K, has_K, status = ekf_kernel.gauss_newton(
                    x, x0, P0, Pinv, Rb, Rinv, z, lm_known, slots, rb,
                    self.config.max_iterations, step_tol)
                if status != ekf_kernel.STATUS_OK:
                    raise ValueError("landmark coincides with the sensor position")
                return x, res, H, J, (K if has_K else None)

        q = _chi2_quantile(m * d, self.config.consistency_prob)
        best = None
        try:
            best = gauss_newton(x0.copy())
        except ValueError:  # the prior mean on top of an anchor
            pass
        if best is None or best[3] > q:  # inconsistent: try the fallback start as well
            x1 = fallback_start()
            if x1 is not None:
                try:
                    out = gauss_newton(x1)
                    if best is None or out[3] < best[3]:
                        best = out
                except ValueError:  # a start on top of an anchor
                    pass
        if best is None:
            raise EstimationError("no valid linearisation point (pose on an anchor)",
                                  step=step)
        x, res, H, J, K = best
        if K is None:  # else the same gain, computed at this H by the last iteration
            PHt = P0 @ H.T
            K = np.linalg.solve(H @ PHt + Rb, PHt.T).T
        if self.config.max_iterations == 1:  # plain EKF: the update at the prior mean
            x = x0 + K @ res
        x = x.copy()
        x[2] = _wrap_scalar(float(x[2]))
        IKH = np.eye(n) - K @ H
        P_post = symmetric_part(IKH @ P0 @ IKH.T + K @ Rb @ K.T)  # Joseph form
        # consistency: the posterior cost is ~ chi-square(m d) when the prior and the
        # sensor model are right (a linear-Gaussian identity)
        self._record_consistency(step, ids, J, m * d, "posterior cost", "filter")
        return x, P_post

    def _grow(self, lm: NDArray[np.float64], P_ll: NDArray[np.float64],
              P_lx: NDArray[np.float64], a: int) -> None:
        n = self.x.shape[0]
        x = np.empty(n + 2)
        x[:n] = self.x
        x[n:] = lm
        if self._act is not None:  # active window: a buffer with room, O(n) per anchor
            old = self._buf
            viewed = self.P.base is self._buf  # P a view of the buffer (not made anew)
            if old is not None and viewed and old.shape[0] >= n + 2:
                buf = old
            else:  # a new buffer: the first, a full one, or P made anew (dense update)
                cap = old.shape[0] if old is not None and old.shape[0] >= n + 2 \
                    else max(64, 2 * (n + 2))
                buf = np.empty((cap, cap))
                buf[:n, :n] = self.P
                self._buf = buf
            buf[n:n + 2, :n] = P_lx
            buf[:n, n:n + 2] = P_lx.T
            buf[n:n + 2, n:n + 2] = symmetric_part(P_ll)
            self.x, self.P = x, buf[:n + 2, :n + 2]
            self._act = np.concatenate([self._act, [True, True]])
            self.slot[a] = n
            return
        P = np.zeros((n + 2, n + 2))
        P[:n, :n] = self.P
        P[n:, :n] = P_lx
        P[:n, n:] = P_lx.T
        P[n:, n:] = P_ll
        self.x, self.P = x, symmetric_part(P)
        self.slot[a] = n

    def _initialise(self, step: int, a: int, z: NDArray[np.float64],
                    R: NDArray[np.float64]) -> bool:
        if self.sensor is SensorKind.RANGE_BEARING:
            # joint estimation from the first sighting: l = g(x, z) with cross-covariances
            lm, G_x, G_z = models.inverse_range_bearing_jacobians(self.x[:3], z)
            Pxall = self.P[:3, :]
            P_lx = G_x @ Pxall
            P_ll = G_x @ self.P[:3, :3] @ G_x.T + G_z @ R @ G_z.T
            self._grow(lm, P_ll, P_lx, a)
            return False
        cfg = self.config.range_only
        buf = self._pending.setdefault(a, [])
        if not admit(np.array([b[0] for b in buf]), self.x[:2], cfg):
            return False
        buf.append((self.x[:2].copy(), self.P[:2, :2].copy(), float(z[0]), float(R[0, 0])))
        fix = None
        if len(buf) >= cfg.min_ranges:
            pts, pos_cov, ranges, var = (np.array(col) for col in zip(*buf, strict=True))
            fix = fix_from_ranges(pts, ranges, var, cfg, position_cov=pos_cov)
        if fix is None or not fix.accepted:
            if len(buf) > cfg.max_ranges:
                del buf[most_redundant(np.array([b[0] for b in buf]))]
            return False
        # range noise through the fit, plus the buffered poses' position error, which is
        # mostly common to all of them (drift) and so moves the fix as a whole
        cov = fix.covariance + pos_cov.mean(axis=0)
        # independent of the current pose to first order (the buffered poses are gone)
        self._grow(fix.position, cov, np.zeros((2, self.x.shape[0])), a)
        del self._pending[a]
        return False
