"""The Bayesian part of the hybrid method: an EKF over the pose and the K anchors (eq. 3).

Only anchor measurements update this filter; every other landmark is left to
the frequentist mapper, so the cost per update is O(K^2) whatever the map size
(design 2.1). Anchors are either known a priori (``info.anchor_positions``;
the state is then the pose alone) or estimated jointly from their first
sighting (the state grows by two per anchor, eq. 3's joint form).

Range-only anchors with unknown positions cannot be initialised from one
range; they use delayed initialisation: ranges are buffered with the pose
estimate they were taken from until ``range_only_min_sightings`` of them span
a baseline of at least ``range_only_min_baseline``, then the anchor is placed
by Gauss-Newton trilateration (accepted only if the directions to it span
the plane and the range residuals pass a chi-square test); its covariance is
the fit's (from the range noise) plus the buffered poses' mean position
covariance, which is mostly common drift and so moves the fix as a whole.
The buffered ranges are used for initialisation only (their poses are no
longer in the state), a documented approximation.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import chdtri

from hybrid import models
from hybrid.data import DatasetInfo, SensorKind, check_covariance, symmetric_part
from hybrid.errors import EstimationError

__all__ = ["LocalizationConfig", "AnchorEKF", "ObservabilityWarning"]


_MAX_PENDING = 50  # buffered ranges per range-only anchor awaiting initialisation
_MIN_DIRECTION_SPREAD = 0.05  # smallest eigenvalue of the mean u u^T of unit directions


class ObservabilityWarning(UserWarning):
    """The anchors seen do not make the pose observable (design 2.10)."""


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
    range_only_min_sightings : int
        Buffered ranges needed before a range-only anchor is initialised.
    range_only_min_baseline : float
        Minimum spread (world units) of the buffered poses for that.
    """

    joint_anchors: bool | None = None
    observability_window: int = 50
    range_only_min_sightings: int = 5
    range_only_min_baseline: float = 1.0

    def __post_init__(self) -> None:
        if self.observability_window < 1:
            raise ValueError(f"observability_window must be >= 1, got "
                             f"{self.observability_window}")
        if self.range_only_min_sightings < 3:
            raise ValueError("range-only trilateration needs at least 3 sightings, got "
                             f"{self.range_only_min_sightings}")
        if not self.range_only_min_baseline > 0:
            raise ValueError("range_only_min_baseline must be positive")


class AnchorEKF:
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
        self._pending: dict[int, list[tuple[NDArray, NDArray, float, float]]] = {}
        self._seen_at: dict[int, int] = {}  # anchor id -> last step it was measured
        self.n_updates = 0
        self._warned = False
        self._min_trace = float("inf")  # smallest position-covariance trace after an update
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
        if not self.joint:
            ids = np.array(sorted(self.known_positions), dtype=np.int64)
            pos = np.array([self.known_positions[int(i)] for i in ids]).reshape(-1, 2)
            return ids, pos, np.zeros((len(ids), 2, 2))
        ids = np.array(sorted(self.slot), dtype=np.int64)
        pos = np.array([self.x[self.slot[int(i)]:self.slot[int(i)] + 2] for i in ids])
        cov = np.array([self.P[self.slot[int(i)]:self.slot[int(i)] + 2,
                               self.slot[int(i)]:self.slot[int(i)] + 2] for i in ids])
        return ids, pos.reshape(-1, 2), cov.reshape(-1, 2, 2)

    def diagnostics(self, step: int) -> dict[str, float]:
        """Observability diagnostic (design 2.10).

        Returns
        -------
        dict
            ``anchors_recent``: distinct anchors measured in the last
            ``observability_window`` steps; ``pose_cov_trace``: trace of the
            position covariance; ``pose_cov_growth``: ratio of the current trace
            to the smallest trace seen so far (growth of the pose covariance).
        """
        w = self.config.observability_window
        recent = sum(1 for t in self._seen_at.values() if step - t < w)
        tr = float(np.trace(self.P[:2, :2]))
        lo = self._min_trace
        return {"anchors_recent": float(recent), "pose_cov_trace": tr,
                "pose_cov_growth": tr / lo if 0 < lo < float("inf") else 1.0}

    def snapshot(self) -> tuple:
        """The filter's mutable state, for :meth:`restore` (cheap: O(K^2))."""
        return (self.x.copy(), self.P.copy(), dict(self.slot),
                {k: list(v) for k, v in self._pending.items()}, dict(self._seen_at),
                self.n_updates, self._warned, self._min_trace)

    def restore(self, snap: tuple) -> None:
        """Return to a state taken by :meth:`snapshot`."""
        (x, P, slot, pending, seen, n, warned, lo) = snap
        self.x, self.P, self.slot, self._pending = x.copy(), P.copy(), dict(slot), dict(pending)
        self._seen_at, self.n_updates, self._warned, self._min_trace = dict(seen), n, warned, lo

    # ---------------------------------------------------------------- filter
    def predict(self, u: NDArray[np.float64], Q: NDArray[np.float64]) -> None:
        """Propagate the pose with a body-frame increment ``u`` (3,) of covariance ``Q`` (3,3)."""
        new, J_x, J_u = models.compose_jacobians(self.x[:3], u)
        P = self.P
        Pxx = J_x @ P[:3, :3] @ J_x.T + J_u @ Q @ J_u.T
        P[:3, 3:] = J_x @ P[:3, 3:]
        P[3:, :3] = P[:3, 3:].T
        P[:3, :3] = symmetric_part(Pxx)
        self.x[:3] = new

    def update(self, step: int, ids: NDArray[np.int64], z: NDArray[np.float64],
               R: NDArray[np.float64]) -> int:
        """Sequential Joseph-form updates with the anchor measurements of one step.

        Parameters
        ----------
        step : int
            Step index, for messages and the diagnostic.
        ids, z, R : ndarray, shapes (n,), (n, d), (n, d, d)
            Measurements of this step (non-anchors are ignored by the caller).

        Returns
        -------
        int
            Number of anchor measurements used.

        Raises
        ------
        EstimationError
            If an innovation covariance is singular; the filter state is then
            left as it was before the call.
        """
        x0, P0, slot0 = self.x.copy(), self.P.copy(), dict(self.slot)
        pending0 = {k: list(v) for k, v in self._pending.items()}
        used = 0
        try:
            for i in range(len(ids)):
                a = int(ids[i])
                if self._update_one(step, a, z[i], R[i]):
                    used += 1
                self._seen_at[a] = step
        except (np.linalg.LinAlgError, EstimationError) as exc:
            self.x, self.P, self.slot, self._pending = x0, P0, slot0, pending0
            raise EstimationError(f"anchor update failed: {exc}", step=step,
                                  key=f"anchor {ids[i]}") from exc
        self.n_updates += used
        tr = float(np.trace(self.P[:2, :2]))
        self._min_trace = min(self._min_trace, tr)
        diag = self.diagnostics(step)
        needed = 2 if self.sensor is SensorKind.RANGE_BEARING else 3
        if step >= self.config.observability_window and diag["anchors_recent"] < needed:
            self._warn(f"step {step}: only {int(diag['anchors_recent'])} anchor(s) measured in "
                       f"the last {self.config.observability_window} steps; the pose is not "
                       f"fully observable (position covariance trace {tr:.3g}, "
                       f"{diag['pose_cov_growth']:.3g}x its minimum)")
        return used

    def _warn(self, msg: str) -> None:
        if not self._warned:
            warnings.warn(msg, ObservabilityWarning, stacklevel=3)
            self._warned = True

    def _landmark(self, a: int) -> tuple[NDArray[np.float64] | None, int | None]:
        if not self.joint:
            return self.known_positions[a], None
        s = self.slot.get(a)
        return (None, None) if s is None else (self.x[s:s + 2], s)

    def _update_one(self, step: int, a: int, z: NDArray[np.float64],
                    R: NDArray[np.float64]) -> bool:
        lm, s = self._landmark(a)
        if lm is None:
            return self._initialise(step, a, z, R)
        n = self.x.shape[0]
        if self.sensor is SensorKind.RANGE_BEARING:
            zhat, H_x, H_l = models.range_bearing_jacobians(self.x[:3], lm)
            innov = np.array([z[0] - zhat[0], models.wrap_angle(z[1] - zhat[1])])
        else:
            zhat, H_x, H_l = models.range_only_jacobians(self.x[:3], lm)
            innov = z - zhat
        H = np.zeros((len(z), n))
        H[:, :3] = H_x
        if s is not None:
            H[:, s:s + 2] = H_l
        PHt = self.P @ H.T
        S = H @ PHt + R
        K = np.linalg.solve(S, PHt.T).T  # P H^T S^-1 (S symmetric)
        self.x = self.x + K @ innov
        self.x[2] = models.wrap_angle(self.x[2])
        IKH = np.eye(n) - K @ H
        P = IKH @ self.P @ IKH.T + K @ R @ K.T  # Joseph form
        self.P = symmetric_part(P)
        return True

    def _grow(self, lm: NDArray[np.float64], P_ll: NDArray[np.float64],
              P_lx: NDArray[np.float64], a: int) -> None:
        n = self.x.shape[0]
        x = np.empty(n + 2)
        x[:n] = self.x
        x[n:] = lm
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
        buf = self._pending.setdefault(a, [])
        buf.append((self.x[:2].copy(), self.P[:2, :2].copy(), float(z[0]), float(R[0, 0])))
        if len(buf) > _MAX_PENDING:  # keep the most recent sightings only
            del buf[0]
        pts = np.array([b[0] for b in buf])
        spread = float(np.max(np.linalg.norm(pts - pts.mean(axis=0), axis=1))) * 2
        if len(buf) < self.config.range_only_min_sightings or \
                spread < self.config.range_only_min_baseline:
            return False
        lm, cov = _trilaterate(buf)
        if lm is None:
            return False
        # independent of the current pose to first order (the buffered poses are gone)
        self._grow(lm, cov, np.zeros((2, self.x.shape[0])), a)
        del self._pending[a]
        return False


def _trilaterate(buf: list[tuple[NDArray, NDArray, float, float]]
                 ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64]]:
    """Gauss-Newton range intersection from buffered (pose_xy, pose_cov, range, var).

    Returns the position and its covariance, or (None, nan) when the geometry
    is degenerate (collinear poses leave a mirror ambiguity: a warning-free
    refusal, the caller keeps buffering).
    """
    pts = np.array([b[0] for b in buf])
    ranges = np.array([b[2] for b in buf])
    var = np.array([b[3] for b in buf])
    # linear initial guess: subtract the first circle equation from the others
    A = 2 * (pts[1:] - pts[0])
    rhs = (ranges[0] ** 2 - ranges[1:] ** 2 + np.sum(pts[1:] ** 2, axis=1)
           - np.sum(pts[0] ** 2))
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[-1] < 1e-6 * max(sv[0], 1e-300):
        return None, np.full((2, 2), np.nan)
    p = np.linalg.lstsq(A, rhs, rcond=None)[0]
    W = 1.0 / var
    for it in range(21):
        d = p - pts
        r = np.linalg.norm(d, axis=1)
        if np.any(r < 1e-9):
            return None, np.full((2, 2), np.nan)
        J = d / r[:, None]
        H = J.T @ (W[:, None] * J)
        if np.linalg.cond(H) > 1e10:  # poses (nearly) collinear with the anchor: ambiguous
            return None, np.full((2, 2), np.nan)
        if it == 20:
            break
        dp = np.linalg.solve(H, J.T @ (W * (ranges - r)))
        p = p + dp
        if np.linalg.norm(dp) < 1e-10:
            break
    # geometry: the directions to the anchor must span the plane (smallest eigenvalue of
    # their scatter), otherwise the fix is ill-conditioned along one axis
    if np.linalg.eigvalsh(J.T @ J / len(J))[0] < _MIN_DIRECTION_SPREAD:
        return None, np.full((2, 2), np.nan)
    # consistency: the fit's residuals must pass a chi-square test (rejects the mirror
    # solution and wrong local minima)
    chi2 = float(np.sum(W * (ranges - r) ** 2))
    if chi2 > float(chdtri(len(ranges) - 2, 1e-3)):
        return None, np.full((2, 2), np.nan)
    # range noise through the fit, plus the buffered poses' position error, which is
    # mostly common to all of them (drift) and so moves the fix as a whole
    common = np.mean([b[1] for b in buf], axis=0)
    return p, np.linalg.inv(H) + common
