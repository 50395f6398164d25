"""Dead reckoning: the "no SLAM" lower bound and the harness's fast fixture.

The pose is odometry integrated from the initial pose, with its covariance
propagated through the motion Jacobians (``P <- J_x P J_x^T + J_u Q J_u^T``).
Measurements never correct the pose. Landmarks are placed from the
dead-reckoned poses:

* range-bearing: each landmark is the average of the inverse-observation
  projections of its sightings, ``g(x_i, z_i)``. Its covariance is the exact
  linearised covariance of that average, including the correlation between
  sightings that the shared dead-reckoning drift induces (see below).
* range-only: a landmark is trilaterated (weighted Gauss-Newton least squares
  on the ranges from the dead-reckoned positions) once it has
  ``min_sightings`` sightings taken from positions that span an area
  (``min_spread_ratio``); before that it is not reported, because a range
  from a point fixes only a circle. The covariance is again the exact
  linearised covariance of the estimator including the pose correlations.
  ``range_only="none"`` switches landmark estimation off for range-only data.

Known anchors (``info.anchor_positions`` given) are not estimated: once measured
they are reported by ``anchors()`` at their a-priori positions; without a priori
positions anchors are placed like any landmark and reported by ``anchors()``.
``landmarks()`` never holds an anchor.

Correlated pose errors
----------------------
Without measurement updates the pose error evolves as
``dx_{t+1} = J_x(t) dx_t + J_u(t) du_t``. Every ``J_x`` has the form
``[[I, a], [0, 1]]`` (``a`` a 2-vector), so the transition from pose 0 to pose
``t`` is ``Phi_t = [[I, c_t], [0, 1]]`` with ``c_t = sum a``, exactly
invertible, and ``Cov(dx_i, dx_j) = P_i Phi_i^{-T} Phi_j^T`` for ``i <= j``.
For a linear estimator ``l = sum_i K_i g_i`` the pose part of its covariance is
``sum_i a_i P_i a_i^T + sum_{i<j} (B_i Phi_j^T a_j^T + transpose)`` with
``a_i = K_i G_x,i`` and ``B_i = a_i P_i Phi_i^{-T}``; the inner sums are
accumulated once per sighting (range-bearing: running sums per landmark, O(1)
per sighting; range-only: a segmented cumulative sum when estimates are asked
for). Measurement noise is independent of the dead-reckoned poses and adds
``sum_i K_i G_z,i R_i G_z,i^T K_i^T``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from hybrid.contract import LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import DatasetInfo, SensorKind, Step, check_covariance, symmetric_part
from hybrid.models import compose_jacobians, inverse_range_bearing_jacobians, wrap_angle

__all__ = ["DeadReckoningConfig", "DeadReckoning"]


@dataclass(frozen=True)
class DeadReckoningConfig:
    """Parameters of :class:`DeadReckoning`.

    Attributes
    ----------
    range_only : {"trilaterate", "none"}
        What to do with range-only measurements: trilaterate landmarks from the
        dead-reckoned positions, or report no landmarks.
    min_sightings : int
        Range-only: fewest sightings (>= 3) before a landmark is trilaterated.
    min_spread_ratio : float
        Range-only: the sighting positions' scatter must have
        ``sqrt(lambda_min / lambda_max) >= min_spread_ratio`` (in ``(0, 1]``),
        i.e. not lie on (nearly) a line, where the two mirror solutions of the
        trilateration cannot be told apart.
    gn_iterations : int
        Range-only: Gauss-Newton iterations at most.
    gn_tol : float
        Range-only: stop when every step is below ``gn_tol * (1 + |l|)``.
    """

    range_only: str = "trilaterate"
    min_sightings: int = 3
    min_spread_ratio: float = 0.05
    gn_iterations: int = 25
    gn_tol: float = 1e-10

    def __post_init__(self) -> None:
        if self.range_only not in ("trilaterate", "none"):
            raise ValueError(f"range_only must be 'trilaterate' or 'none', got "
                             f"{self.range_only!r}")
        if int(self.min_sightings) != self.min_sightings or self.min_sightings < 3:
            raise ValueError(f"min_sightings must be an integer >= 3 (a range fixes a "
                             f"circle), got {self.min_sightings}")
        if not (0.0 < self.min_spread_ratio <= 1.0):
            raise ValueError(f"min_spread_ratio must be in (0, 1], got {self.min_spread_ratio}")
        if int(self.gn_iterations) != self.gn_iterations or self.gn_iterations < 1:
            raise ValueError(f"gn_iterations must be a positive integer, got "
                             f"{self.gn_iterations}")
        if not (self.gn_tol > 0):
            raise ValueError(f"gn_tol must be positive, got {self.gn_tol}")


def _phi_t(c: NDArray[np.float64]) -> NDArray[np.float64]:
    """``Phi^T`` for transition parameters ``c`` (shape (..., 2)) -> (..., 3, 3)."""
    out = np.zeros(c.shape[:-1] + (3, 3))
    out[..., 0, 0] = out[..., 1, 1] = out[..., 2, 2] = 1.0
    out[..., 2, 0] = c[..., 0]
    out[..., 2, 1] = c[..., 1]
    return out



class DeadReckoning(Mapper):
    """Odometry integration with covariance propagation; landmarks placed from it.

    Parameters
    ----------
    info : DatasetInfo
    config : DeadReckoningConfig, optional
    rng : numpy.random.Generator, optional
        Unused (the method is deterministic); accepted by the contract.
    """

    name: ClassVar[str] = "dead_reckoning"
    config_class: ClassVar[type] = DeadReckoningConfig

    def __init__(self, info: DatasetInfo, config: DeadReckoningConfig | None = None, *,
                 rng: np.random.Generator | None = None) -> None:
        super().__init__(info, config, rng=rng)
        self._mean = np.array(info.initial_pose, dtype=float)
        self._mean[2] = wrap_angle(self._mean[2])
        self._cov = check_covariance(info.initial_cov, "initial pose covariance").copy()
        self._c = np.zeros(2)  # Phi_t = [[I, c], [0, 1]]
        self._t = 0
        self._ids = np.asarray(info.landmark_ids, dtype=np.int64)
        self._anchor = np.zeros(len(self._ids), dtype=bool)
        self._anchor[np.searchsorted(self._ids, info.anchor_ids)] = True
        self._known_anchor = self._anchor & (info.anchor_positions is not None)
        L = len(self._ids)
        self._count = np.zeros(L, dtype=np.int64)
        if info.sensor is SensorKind.RANGE_BEARING:
            self._sum = np.zeros((L, 2))      # sum of projections
            self._N = np.zeros((L, 2, 3))     # sum_i G_x,i P_i Phi_i^{-T}
            self._D = np.zeros((L, 2, 2))     # sum_ij G_x,i Cov(x_i, x_j) G_x,j^T
            self._Rz = np.zeros((L, 2, 2))    # sum_i G_z,i R_i G_z,i^T
        else:
            self._ro: list[tuple[NDArray, ...]] = []  # per step: (idx, xy, P, c, r, var)
            self._ro_cache: tuple[int, LandmarkEstimates] | None = None

    # ---------------------------------------------------------------- contract
    def _update(self, step: Step) -> None:
        """Integrate the odometry, then add the step's sightings."""
        new, J_x, J_u = compose_jacobians(self._mean, step.odometry)
        Q = np.asarray(step.odometry_cov, dtype=float)
        P = symmetric_part(J_x @ self._cov @ J_x.T + J_u @ Q @ J_u.T)
        c = self._c + J_x[:2, 2]
        ids = np.asarray(step.landmark_ids, dtype=np.int64)
        idx = np.searchsorted(self._ids, ids)
        z = np.asarray(step.z, dtype=float)
        R = np.asarray(step.z_cov, dtype=float)
        if self.info.sensor is SensorKind.RANGE_BEARING:
            update = self._rb_update(new, P, c, idx, z, R) if len(ids) else None
        else:
            update = None
        # commit (nothing above mutated the state)
        self._mean, self._cov, self._c = new, P, c
        self._t = step.index + 1
        if update is not None:
            u, n, s, dD, dN, dR = update
            self._count[u] += n
            self._sum[u] += s
            self._D[u] += dD
            self._N[u] += dN
            self._Rz[u] += dR
        elif len(ids) and self.info.sensor is SensorKind.RANGE_ONLY:
            self._count[idx] += 1
            self._ro.append((idx, np.broadcast_to(new[:2], (len(ids), 2)).copy(),
                             np.broadcast_to(P, (len(ids), 3, 3)).copy(),
                             np.broadcast_to(c, (len(ids), 2)).copy(),
                             z[:, 0].copy(), R[:, 0, 0].copy()))

    def _rb_update(self, pose, P, c, idx, z, R):
        """Per-landmark increments of the running sums for one step's sightings."""
        proj, G_x, G_z = inverse_range_bearing_jacobians(pose, z)
        u, inv = np.unique(idx, return_inverse=True)
        m = len(u)
        n = np.bincount(inv, minlength=m)
        GRG = G_z @ R @ np.swapaxes(G_z, 1, 2)
        if m == len(idx):  # the usual case: each landmark seen once in this step
            s, G, dR = (np.empty_like(a) for a in (proj, G_x, GRG))
            s[inv], G[inv], dR[inv] = proj, G_x, GRG
        else:  # repeated sightings of one landmark at one pose share its pose error
            s, G, dR = np.zeros((m, 2)), np.zeros((m, 2, 3)), np.zeros((m, 2, 2))
            np.add.at(s, inv, proj)
            np.add.at(G, inv, G_x)
            np.add.at(dR, inv, GRG)
        GT = np.swapaxes(G, 1, 2)
        cross = self._N[u] @ _phi_t(c) @ GT            # sum_{i earlier} Cov(proj_i, proj_now)
        dD = G @ P @ GT + cross + np.swapaxes(cross, 1, 2)
        phi_inv_t = _phi_t(-c)
        dN = G @ P @ phi_inv_t
        return u, n, s, dD, dN, dR

    def pose(self) -> PoseEstimate:
        """Dead-reckoned pose and its propagated covariance."""
        return PoseEstimate(self._mean.copy(), self._cov.copy())

    def landmarks(self) -> LandmarkEstimates:
        """Every placeable seen landmark but the anchors (see the module docstring)."""
        return self._placed(anchors=False)

    def anchors(self) -> LandmarkEstimates:
        """The anchors placed so far: measured anchors at their a-priori positions (zero
        covariance) when known, else those placed from dead reckoning like any landmark."""
        if self.info.anchor_positions is not None:
            ids = np.asarray(self.info.anchor_ids, dtype=np.int64)
            known = LandmarkEstimates(ids, np.asarray(self.info.anchor_positions, dtype=float),
                                      np.zeros((len(ids), 2, 2)))
            return LandmarkEstimates.empty().merged(known.subset(self.anchors_measured()))
        return self._placed(anchors=True)

    def _placed(self, anchors: bool) -> LandmarkEstimates:
        """The placed landmarks that are (``anchors``) or are not anchors."""
        if self.info.sensor is SensorKind.RANGE_BEARING:
            sel = np.flatnonzero((self._count > 0) & (self._anchor == anchors))
            n = self._count[sel].astype(float)
            mean = self._sum[sel] / n[:, None]
            cov = symmetric_part((self._D[sel] + self._Rz[sel]) / (n * n)[:, None, None])
            return LandmarkEstimates(ids=self._ids[sel].copy(), mean=mean, cov=cov)
        est = self._range_only_landmarks()
        return est.subset(est.ids[self.is_anchor(est.ids) == anchors])

    def stats(self) -> dict[str, float]:
        """Counters: steps integrated, sightings, landmarks seen and placed."""
        seen = int(np.count_nonzero((self._count > 0) & ~self._anchor))
        return {"steps": float(self._t), "sightings": float(self._count.sum()),
                "landmarks_seen": float(seen),
                "landmarks_placed": float(len(self.landmarks()))}

    # -------------------------------------------------------------- range only
    def _range_only_landmarks(self) -> LandmarkEstimates:
        empty = LandmarkEstimates.empty()
        if self.config.range_only == "none" or not self._ro:
            return empty
        if self._ro_cache is not None and self._ro_cache[0] == len(self._ro):
            return self._ro_cache[1]
        est = _trilaterate(*(np.concatenate(col) for col in zip(*self._ro, strict=True)),
                           n_landmarks=len(self._ids), config=self.config)
        ok, mean, cov = est
        ok &= ~self._known_anchor
        out = LandmarkEstimates(ids=self._ids[ok].copy(), mean=mean[ok], cov=cov[ok])
        self._ro_cache = (len(self._ro), out)
        return out


def _range_information(l: NDArray[np.float64], k: NDArray[np.int64], q: NDArray[np.float64],
                       var: NDArray[np.float64], Pxy: NDArray[np.float64]
                       ) -> tuple[NDArray[np.float64], ...]:
    """Predicted ranges, unit directions, weights and per-landmark information (GN normal
    matrix) of the range sightings ``k`` from positions ``q`` to landmark estimates ``l``."""
    d = l[k] - q
    rho = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    u = d / rho[:, None]
    w = 1.0 / (var + np.einsum("ni,nij,nj->n", u, Pxy, u))
    info = np.zeros((len(l), 2, 2))
    np.add.at(info, k, w[:, None, None] * u[:, :, None] * u[:, None, :])
    return rho, u, w, info


def _trilaterate(k, p, P, c, r, var, *, n_landmarks: int, config: DeadReckoningConfig):
    """Weighted Gauss-Newton trilateration of every landmark at once.

    Parameters
    ----------
    k : ndarray of int, shape (n,)
        Landmark index of each sighting (time order within a landmark).
    p : ndarray, shape (n, 2)
        Dead-reckoned sensor positions.
    P : ndarray, shape (n, 3, 3)
        Their pose covariances.
    c : ndarray, shape (n, 2)
        Transition parameters ``Phi = [[I, c], [0, 1]]`` at each sighting.
    r, var : ndarray, shape (n,)
        Measured ranges and their noise variances.

    Returns
    -------
    ok : ndarray of bool, shape (L,)
        Which landmarks were placed.
    mean : ndarray, shape (L, 2)
    cov : ndarray, shape (L, 2, 2)
    """
    L = n_landmarks
    cnt = np.bincount(k, minlength=L).astype(float)
    safe = np.maximum(cnt, 1.0)
    centre = np.stack([np.bincount(k, p[:, 0], L), np.bincount(k, p[:, 1], L)], 1) / safe[:, None]
    q = p - centre[k]
    sxx = np.bincount(k, q[:, 0] ** 2, L) / safe
    syy = np.bincount(k, q[:, 1] ** 2, L) / safe
    sxy = np.bincount(k, q[:, 0] * q[:, 1], L) / safe
    tr, det = sxx + syy, sxx * syy - sxy ** 2
    disc = np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
    lam_hi, lam_lo = 0.5 * tr + disc, 0.5 * tr - disc
    ok = (cnt >= config.min_sightings) & (lam_hi > 0)
    ok &= lam_lo >= (config.min_spread_ratio ** 2) * np.where(lam_hi > 0, lam_hi, np.inf)
    mean = np.full((L, 2), np.nan)
    cov = np.full((L, 2, 2), np.nan)
    if not ok.any():
        return ok, mean, cov
    keep = ok[k]
    k, q, P, c, r, var = k[keep], q[keep], P[keep], c[keep], r[keep], var[keep]
    # Linear initialisation in centred coordinates: |l|^2 - 2 q.l + |q|^2 = r^2, unknowns
    # (l_x, l_y, |l|^2) with rows a = (-2 q_x, -2 q_y, 1), b = r^2 - |q|^2.
    a = np.stack([-2 * q[:, 0], -2 * q[:, 1], np.ones(len(k))], axis=1)
    b = r * r - (q * q).sum(1)
    AtA = np.zeros((L, 3, 3))
    np.add.at(AtA, k, a[:, :, None] * a[:, None, :])
    Atb = np.zeros((L, 3))
    np.add.at(Atb, k, a * b[:, None])
    sel = np.flatnonzero(ok)
    l = np.zeros((L, 2))
    l[sel] = np.linalg.solve(AtA[sel], Atb[sel][..., None])[..., 0][:, :2]
    Pxy = P[:, :2, :2]
    for _ in range(config.gn_iterations):
        rho, u, w, info = _range_information(l, k, q, var, Pxy)
        g = np.zeros((L, 2))
        np.add.at(g, k, (w * (r - rho))[:, None] * u)
        delta = np.zeros((L, 2))
        delta[sel] = np.linalg.solve(info[sel], g[sel][..., None])[..., 0]
        l += delta
        if np.all(np.abs(delta[sel]) <= config.gn_tol * (1.0 + np.abs(l[sel]))):
            break
    # linearised covariance at the solution
    rho, u, w, info = _range_information(l, k, q, var, Pxy)
    inv_info = np.full((L, 2, 2), np.nan)
    good = np.linalg.det(info[sel]) > 0
    inv_info[sel[good]] = np.linalg.inv(info[sel[good]])
    K = inv_info[k] @ (w[:, None] * u)[:, :, None]            # (n, 2, 1)
    Hx = np.concatenate([u, np.zeros((len(k), 1))], axis=1)[:, None, :]  # d range / d pose
    A = K @ Hx                                                   # (n, 2, 3)
    order = np.argsort(k, kind="stable")
    k, A, P, c, K, var = k[order], A[order], P[order], c[order], K[order], var[order]
    start = np.searchsorted(k, np.arange(L))
    c = c - c[np.minimum(start, len(k) - 1)][k]   # Phi_i^{-T} Phi_j^T depends on c_j - c_i only
    AT = np.swapaxes(A, 1, 2)
    B = A @ P @ _phi_t(-c)
    csum = np.cumsum(B, axis=0)
    before = np.where((start > 0)[:, None, None], csum[np.maximum(start - 1, 0)], 0.0)
    excl = csum - B - before[k]                                  # sum_{i<j, same landmark} B_i
    cross = excl @ _phi_t(c) @ AT
    noise = var[:, None, None] * (K @ np.swapaxes(K, 1, 2))
    per = A @ P @ AT + cross + np.swapaxes(cross, 1, 2) + noise
    C = np.zeros((L, 2, 2))
    np.add.at(C, k, per)
    ok = ok & np.isfinite(l).all(1) & np.isfinite(C).all((1, 2))
    ok[sel[~good]] = False
    mean[ok] = l[ok] + centre[ok]
    cov[ok] = symmetric_part(C[ok])
    return ok, mean, cov
