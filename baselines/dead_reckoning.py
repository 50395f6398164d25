"""Dead reckoning: the "no SLAM" lower bound and the harness's fast fixture.

The pose is odometry integrated from the initial pose, with its covariance
propagated through the motion Jacobians (``P <- J_x P J_x^T + J_u Q J_u^T``).
Measurements never correct the pose. Landmarks are placed from the
dead-reckoned poses:

* range-bearing: each landmark is the average of the inverse-observation
  projections of its sightings, ``g(x_i, z_i)``. Its covariance is the exact
  linearised covariance of that average, including the correlation between
  sightings that the shared dead-reckoning drift induces (see below).
* range-only: a landmark is placed under the rule every method shares
  (:mod:`hybrid.ranging`, ``config.range_only``): its ranges taken at least
  ``min_spacing`` from the kept dead-reckoned positions (at most ``max_ranges``)
  are tested by :func:`~hybrid.ranging.fix_from_ranges` at each new kept range,
  with the positions' covariances in the chi-square gate; before acceptance it
  is not reported, because a range from a point fixes only a circle. Once
  placed, its estimate is the weighted least-squares fit to *all* its ranges
  (:func:`~hybrid.ranging.gauss_newton` from the accepted fix, weights
  ``1 / (var_i + u_i^T P_i u_i)`` with the directions at the fix), and the
  covariance is again the exact linearised covariance of that estimator
  including the pose correlations (``dl/dr_i`` from
  :func:`~hybrid.ranging.fix_jacobians`). ``range_only_init="none"`` switches
  landmark estimation off for range-only data.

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

from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from hybrid.contract import LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import DatasetInfo, SensorKind, Step, check_covariance, symmetric_part
from hybrid.models import compose_jacobians, inverse_range_bearing_jacobians, wrap_angle
from hybrid.ranging import (
    RangingConfig,
    admit,
    fix_from_ranges,
    fix_jacobians,
    gauss_newton,
    most_redundant,
    require_config,
)
from hybrid.validation import check_fields, param

__all__ = ["DeadReckoningConfig", "DeadReckoning"]


@dataclass(frozen=True)
class DeadReckoningConfig:
    """Parameters of :class:`DeadReckoning`.

    Attributes
    ----------
    range_only_init : {"trilaterate", "none"}
        What to do with range-only measurements: trilaterate landmarks from the
        dead-reckoned positions, or report no landmarks.
    range_only : RangingConfig
        The shared range-only initialisation rule (:mod:`hybrid.ranging`); its
        ``iterations`` also bound the fit to all ranges.
    """

    range_only_init: Literal["trilaterate", "none"] = param("trilaterate",
                                                            one_of=("trilaterate", "none"))
    range_only: RangingConfig = field(default_factory=RangingConfig)

    def __post_init__(self) -> None:
        check_fields(self)
        require_config(self.range_only)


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
            self._kept: dict[int, list[tuple[NDArray, NDArray, float, float]]] = {}
            self._fix = np.full((L, 2), np.nan)  # accepted fix (placed where finite)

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
            if self.config.range_only_init == "trilaterate":
                self._place(idx, new[:2], P[:2, :2], z[:, 0], R[:, 0, 0])

    def _place(self, idx, xy, Pxy, r, var) -> None:
        """Keep the step's ranges of unplaced landmarks; place those the rule accepts."""
        cfg = self.config.range_only
        for j, i in enumerate(idx):
            if self._known_anchor[i] or np.isfinite(self._fix[i, 0]):
                continue
            kept = self._kept.setdefault(int(i), [])
            if not admit(np.array([k[0] for k in kept]), xy, cfg):
                continue
            kept.append((xy.copy(), Pxy.copy(), float(r[j]), float(var[j])))
            if len(kept) >= cfg.min_ranges:
                p, C, rr, vv = (np.array(col) for col in zip(*kept, strict=True))
                fix = fix_from_ranges(p, rr, vv, cfg, position_cov=C)
                if fix.accepted:
                    self._fix[i] = fix.position
                    del self._kept[int(i)]
                    continue
            if len(kept) > cfg.max_ranges:
                del kept[most_redundant(np.array([k[0] for k in kept]))]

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
        if self.config.range_only_init == "none" or not self._ro:
            return empty
        if self._ro_cache is not None and self._ro_cache[0] == len(self._ro):
            return self._ro_cache[1]
        ok, mean, cov = _refine(*(np.concatenate(col) for col in zip(*self._ro, strict=True)),
                                fix=self._fix, iterations=self.config.range_only.iterations)
        out = LandmarkEstimates(ids=self._ids[ok].copy(), mean=mean[ok], cov=cov[ok])
        self._ro_cache = (len(self._ro), out)
        return out


def _refine(k: NDArray[np.int64], p: NDArray[np.float64], P: NDArray[np.float64],
            c: NDArray[np.float64], r: NDArray[np.float64], var: NDArray[np.float64], *,
            fix: NDArray[np.float64], iterations: int
            ) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
    """Least-squares fit of every placed landmark to all its ranges, with its covariance.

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
    fix : ndarray, shape (L, 2)
        Accepted fixes (NaN: not placed), the starting points.
    iterations : int
        Gauss-Newton iterations at most.

    Returns
    -------
    ok : ndarray of bool, shape (L,)
        Which landmarks are placed.
    mean : ndarray, shape (L, 2)
    cov : ndarray, shape (L, 2, 2)
    """
    L = fix.shape[0]
    ok = np.asarray(np.isfinite(fix).all(axis=1))
    mean = np.full((L, 2), np.nan)
    cov = np.full((L, 2, 2), np.nan)
    keep = ok[k]
    if not keep.any():
        return ok, mean, cov
    order = np.argsort(k[keep], kind="stable")
    k, p, P, c, r = k[keep][order], p[keep][order], P[keep][order], c[keep][order], r[keep][order]
    var = var[keep][order]
    sel = np.flatnonzero(ok)
    row = np.searchsorted(sel, k)                                # sightings -> placed row
    start = np.searchsorted(k, sel)
    col = np.arange(len(k)) - start[row]                         # position within its row
    m = int(col.max()) + 1
    pos = np.zeros((len(sel), m, 2))
    pad = np.zeros((len(sel), m))
    valid = np.zeros((len(sel), m), dtype=bool)
    pos[row, col], valid[row, col] = p, True
    # weights: range noise plus each position's variance along the line of sight at the fix
    d = fix[k] - p
    u0 = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    veff = var + np.einsum("ni,nij,nj->n", u0, P[:, :2, :2], u0)
    rr, vv = pad.copy(), np.ones_like(pad)
    rr[row, col], vv[row, col] = r, veff
    l, u, _, info = gauss_newton(pos, rr, vv, fix[sel], iterations, valid=valid)
    d_r, _ = fix_jacobians(u, np.where(valid, 1.0 / vv, 0.0), info)   # (S, 2, m)
    K = d_r[row, :, col][:, :, None]                             # (n, 2, 1): dl/dr_i
    Hx = np.concatenate([u[row, col], np.zeros((len(k), 1))], axis=1)[:, None, :]
    A = K @ Hx                                                   # (n, 2, 3): dl/dpose_i
    # pose part: sum_i A_i P_i A_i^T + sum_{i<j} (B_i Phi_j^T A_j^T + transpose) with
    # B_i = A_i P_i Phi_i^-T (module notes), by a segmented cumulative sum
    c = c - c[start[row]]                 # Phi_i^{-T} Phi_j^T depends on c_j - c_i only
    AT = np.swapaxes(A, 1, 2)
    B = A @ P @ _phi_t(-c)
    csum = np.cumsum(B, axis=0)
    before = np.where((start > 0)[:, None, None], csum[np.maximum(start - 1, 0)], 0.0)
    excl = csum - B - before[row]                                # sum_{i<j, same landmark} B_i
    cross = excl @ _phi_t(c) @ AT
    noise = var[:, None, None] * (K @ np.swapaxes(K, 1, 2))
    per = A @ P @ AT + cross + np.swapaxes(cross, 1, 2) + noise
    C = np.zeros((len(sel), 2, 2))
    np.add.at(C, row, per)
    good = np.isfinite(l).all(1) & np.isfinite(C).all((1, 2))
    ok[sel[~good]] = False
    mean[sel[good]] = l[good]
    cov[sel[good]] = symmetric_part(C[good])
    return ok, mean, cov
