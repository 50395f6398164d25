"""Range-only initialisation: a landmark's position from ranges taken at known positions.

The inverse of the range model ``r_i = |l - p_i| + n_i``, ``n_i ~ N(0, var_i)``: one
range fixes a circle, three or more from positions that surround the landmark fix a
point. Every mapper that initialises range-only landmarks (the hybrid's anchors,
EKF-SLAM, FastSLAM, the gtsam smoothers, dead reckoning) calls this module, so that all
of them place a landmark from the same ranges under the same rule.

Estimator
---------
The weighted least-squares fix ``l* = argmin_l sum_i w_i (|l - p_i| - r_i)^2``,
``w_i = 1 / var_i``, by Gauss-Newton (:func:`gauss_newton`), batched over any leading
axes. Starts: the closed-form solution of the differenced squared ranges
(:func:`linear_start`, ``2 (p_i - p_0)^T l = |p_i|^2 - |p_0|^2 - r_i^2 + r_0^2``) and
the local minima of the cost on the circle of the shortest range (every local minimum
of the cost lies near it), so that a mirror solution is found whenever it exists.

Acceptance rule (one rule for every method, :class:`RangingConfig`)
-------------------------------------------------------------------
With ``u_i`` the unit direction from ``p_i`` to the fix, ``e_i = |l - p_i| - r_i`` and
``s_i^2 = var_i + u_i^T C_i u_i`` (range noise plus the position's uncertainty along
the line of sight), ``chi = sum e_i^2 / s_i^2``. The best start is accepted when

1. at least ``min_ranges`` ranges are given (``TOO_FEW``);
2. Gauss-Newton gives a finite point with non-singular information (``DEGENERATE``);
3. every distinct other solution has ``chi`` larger by at least ``mirror_margin``
   (``AMBIGUOUS``: the mirror image of nearly collinear positions, or the two sides of a
   path passing close to the landmark);
4. ``chi`` passes the chi-square gate with ``m - 2`` degrees of freedom at
   ``gate_probability`` (``INCONSISTENT``);
5. ``lambda_min(mean_i u_i u_i^T) >= min_conditioning`` (``ILL_CONDITIONED``: the
   directions do not span the plane, e.g. a baseline short against the range).

Which ranges a caller keeps for a pending landmark is part of the rule as well
(:func:`admit`, :func:`most_redundant`): a range is kept only if taken at least
``min_spacing`` from every kept position, and beyond ``max_ranges`` the kept position
closest to another one is dropped.

Linearisation (the result's Jacobians)
--------------------------------------
At the fix, by the implicit-function theorem on the Gauss-Newton normal equations
``J^T W e = 0`` (residual curvature neglected, exact for noise-free ranges):
``dl = M sum_i w_i u_i (u_i^T dp_i + dr_i)``, ``M = (J^T W J)^-1``, so
``dl/dr_i = M w_i u_i`` and ``dl/dp_i = M w_i u_i u_i^T`` (and ``sum_i dl/dp_i = I``:
moving every position moves the fix). The covariance from the range noise is
``M = information^-1``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import scipy.stats
from numpy.typing import ArrayLike, NDArray

from hybrid.validation import check_fields, param

__all__ = ["ANCHOR_STD", "RangingConfig", "require_config", "Rejection", "RangeFix",
           "linear_start",
           "gauss_newton", "fix_from_ranges", "fix_jacobians", "admit", "most_redundant"]

Array = NDArray[np.float64]

#: Standard deviation (length unit) of a-priori anchor positions, the one definition every
#: method reads (``anchor_std`` of EKF-SLAM, FastSLAM, the gtsam smoothers and the hybrid's
#: anchor EKF), so that all methods in a comparison share the same anchor prior.
ANCHOR_STD: float = 1e-3


class Rejection(enum.IntEnum):
    """Outcome of the acceptance rule (0 accepted; else the first condition that failed)."""

    ACCEPTED = 0
    TOO_FEW = 1
    DEGENERATE = 2
    AMBIGUOUS = 3
    INCONSISTENT = 4
    ILL_CONDITIONED = 5


@dataclass(frozen=True)
class RangingConfig:
    """The range-only initialisation rule shared by every method.

    Attributes
    ----------
    min_ranges : int
        Ranges (from distinct positions) needed before a fix is tried; >= 3.
    max_ranges : int
        Most ranges a caller keeps per pending landmark (>= ``min_ranges``); beyond it
        the most redundant kept position is dropped (:func:`most_redundant`).
    min_spacing : float
        A range is kept only if taken at least this far (length unit, >= 0) from every
        position already kept for that landmark (:func:`admit`).
    mirror_margin : float
        Required excess (>= 0) of the runner-up solution's ``chi`` over the best one's;
        9 is a likelihood ratio of about 90.
    min_conditioning : float
        Smallest eigenvalue of ``mean(u u^T)`` of the unit directions to the fix, in
        (0, 0.5]; for two directions it is ``(1 - cos a) / 2``, so 0.05 asks for an
        angular spread of about 26 degrees.
    gate_probability : float
        Chi-square gate on ``chi`` with ``m - 2`` degrees of freedom, in (0, 1).
    iterations : int
        Gauss-Newton iterations at most (>= 1).
    n_scan : int
        Points on the shortest range's circle scanned for local minima (>= 8).
    """

    min_ranges: int = param(3, integer=True, interval="[3, inf)")
    max_ranges: int = param(12, integer=True, interval="[3, inf)")
    min_spacing: float = param(0.5, interval="[0, inf)")
    mirror_margin: float = param(9.0, interval="[0, inf)")
    min_conditioning: float = param(0.05, interval="(0, 0.5]")
    gate_probability: float = param(0.999, interval="(0, 1)")
    iterations: int = param(30, integer=True, interval="[1, inf)")
    n_scan: int = param(180, integer=True, interval="[8, inf)")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.max_ranges < self.min_ranges:
            raise ValueError(f"RangingConfig.max_ranges must be >= min_ranges = "
                             f"{self.min_ranges}, got {self.max_ranges!r}")

    def gate(self, dof: ArrayLike) -> Array:
        """Chi-square quantile at ``gate_probability`` for ``dof`` (inf where ``dof <= 0``)."""
        dof = np.asarray(dof, dtype=float)
        with np.errstate(invalid="ignore"):
            q = scipy.stats.chi2.ppf(self.gate_probability, np.maximum(dof, 1.0))
        return np.where(dof > 0, q, np.inf)


def require_config(value: object, name: str = "range_only") -> None:
    """Raise ``ValueError`` naming the field ``name`` unless ``value`` is a RangingConfig."""
    if not isinstance(value, RangingConfig):
        raise ValueError(f"{name} must be a RangingConfig, got {type(value).__name__}")


@dataclass(frozen=True)
class RangeFix:
    """Result of :func:`fix_from_ranges` (leading batch shape ``B``, m ranges).

    Attributes
    ----------
    status : ndarray of int, shape B
        :class:`Rejection` code; 0 where accepted.
    position : ndarray, shape B + (2,)
        The best least-squares fix (NaN where Gauss-Newton failed).
    information : ndarray, shape B + (2, 2)
        ``J^T W J = sum_i w_i u_i u_i^T`` at the fix (symmetric PSD).
    directions : ndarray, shape B + (m, 2)
        Unit vectors ``u_i`` from the positions to the fix.
    residuals : ndarray, shape B + (m,)
        ``|l - p_i| - r_i`` (0 for masked ranges).
    chi2 : ndarray, shape B
        ``sum e_i^2 / s_i^2`` of the fix.
    d_ranges : ndarray, shape B + (2, m)
        ``dl/dr_i = M w_i u_i``.
    d_positions : ndarray, shape B + (m, 2, 2)
        ``dl/dp_i = M w_i u_i u_i^T``.
    """

    status: NDArray[np.int64]
    position: Array
    information: Array
    directions: Array
    residuals: Array
    chi2: Array
    d_ranges: Array
    d_positions: Array

    @property
    def accepted(self) -> NDArray[np.bool_]:
        """Where the acceptance rule passed, shape B."""
        return self.status == Rejection.ACCEPTED

    @property
    def covariance(self) -> Array:
        """``information^-1``, the fix's covariance from the range noise, shape B + (2, 2)."""
        inv, _ = _inv2(self.information)
        return inv

    def d_poses(self) -> Array:
        """``dl/d(x, y, phi)_i`` of the observing poses, shape B + (2, 3 m) (heading: 0)."""
        G = self.d_positions
        out = np.zeros(G.shape[:-3] + (2, G.shape[-3], 3))
        out[..., :2] = np.moveaxis(G, -2, -3)
        return out.reshape(G.shape[:-3] + (2, 3 * G.shape[-3]))


# ---------------------------------------------------------------------- numerics
def _inv2(A: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Batched inverse of 2 x 2 matrices; NaN and False where (numerically) singular."""
    a, b, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    det = a * d - b * c
    scale = np.maximum(np.abs(a) + np.abs(d), 1e-300) ** 2
    ok = np.isfinite(det) & (det > 1e-12 * scale)
    safe = np.where(ok, det, 1.0)
    inv = np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2) / safe[..., None, None]
    inv[~ok] = np.nan
    return inv, ok


def _check(positions: ArrayLike, ranges: ArrayLike, var: ArrayLike | None,
           valid: ArrayLike | None) -> tuple[Array, Array, Array, NDArray[np.bool_]]:
    p = np.asarray(positions, dtype=float)
    if p.ndim < 2 or p.shape[-1] != 2:
        raise ValueError(f"positions must have shape (..., m, 2), got {p.shape}")
    r = np.broadcast_to(np.asarray(ranges, dtype=float), p.shape[:-1])
    v = np.ones(p.shape[:-1]) if var is None else \
        np.broadcast_to(np.asarray(var, dtype=float), p.shape[:-1])
    mask = np.ones(p.shape[:-1], dtype=bool) if valid is None else \
        np.broadcast_to(np.asarray(valid, dtype=bool), p.shape[:-1])
    for name, arr, bad in (("position", p, ~np.isfinite(p).all(-1) & mask),
                           ("range", r, ~(np.isfinite(r) & (r >= 0)) & mask),
                           ("range variance", v, ~(np.isfinite(v) & (v > 0)) & mask)):
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            val = arr[where]
            cond = {"position": "finite", "range": "finite and >= 0",
                    "range variance": "finite and > 0"}[name]
            raise ValueError(f"{name} {where[-1]} (index {where}) must be {cond}, got {val}")
    # entries outside the mask may hold anything: neutral values keep them out of the sums
    p = np.where(mask[..., None], p, 0.0)
    return p, np.where(mask, r, 0.0), np.where(mask, v, 1.0), mask


def linear_start(positions: ArrayLike, ranges: ArrayLike,
                 valid: ArrayLike | None = None) -> Array:
    """Closed-form least-squares position from ranges (differences of squared ranges).

    Parameters
    ----------
    positions : array_like, shape (..., m, 2)
        Sensor positions.
    ranges : array_like, shape (..., m) or (m,)
    valid : array_like of bool, shape (..., m), optional
        Ranges to use (default all); the first valid one is the reference equation.

    Returns
    -------
    ndarray, shape (..., 2)
        Solution of ``2 (p_i - p_0)^T l = |p_i|^2 - |p_0|^2 - r_i^2 + r_0^2`` (NaN where
        the valid positions are collinear or fewer than three).
    """
    p, r, _, mask = _check(positions, ranges, None, valid)
    ref = np.argmax(mask, axis=-1)[..., None]                         # first valid range
    p0 = np.take_along_axis(p, ref[..., None], axis=-2)
    r0 = np.take_along_axis(r, ref, axis=-1)
    A = 2.0 * (p - p0) * mask[..., None]
    sq = np.einsum("...i,...i->...", p, p)
    b = (sq - np.take_along_axis(sq, ref, axis=-1) - r ** 2 + r0 ** 2) * mask
    AtA = np.einsum("...mi,...mj->...ij", A, A)
    Atb = np.einsum("...mi,...m->...i", A, b)
    inv, _ = _inv2(AtA)
    return np.einsum("...ij,...j->...i", inv, Atb)


def _linearise(l: Array, p: Array, r: Array, w: Array) -> tuple[Array, Array, Array]:
    d = l[..., None, :] - p
    rho = np.sqrt(np.einsum("...i,...i->...", d, d))
    u = d / np.maximum(rho, 1e-300)[..., None]
    e = np.where(w > 0, rho - r, 0.0)
    info = np.einsum("...mi,...m,...mj->...ij", u, w, u)
    return u, e, info


def gauss_newton(positions: ArrayLike, ranges: ArrayLike, var: ArrayLike, start: ArrayLike,
                 iterations: int = 30, tol: float = 1e-12, valid: ArrayLike | None = None
                 ) -> tuple[Array, Array, Array, Array]:
    """Weighted least-squares position from ranges by Gauss-Newton, batched.

    Minimises ``sum_i (|l - p_i| - r_i)^2 / var_i``.

    Parameters
    ----------
    positions : array_like, shape (..., m, 2)
    ranges, var : array_like, shape (..., m) or (m,)
        Ranges and their variances (> 0).
    start : array_like, shape (..., 2)
        Starting point (broadcast against the batch shape of ``positions``).
    iterations : int
        Iterations at most.
    tol : float
        Stop when every step is below ``tol * (1 + |l|)``.
    valid : array_like of bool, shape (..., m), optional
        Ranges to use (weight 0 for the others).

    Returns
    -------
    l : ndarray, shape (..., 2)
        The fix (NaN where the information became singular).
    u : ndarray, shape (..., m, 2)
        Unit vectors from the positions to ``l``.
    e : ndarray, shape (..., m)
        Residuals ``|l - p_i| - r_i`` (0 for invalid ranges).
    info : ndarray, shape (..., 2, 2)
        ``J^T W J`` at ``l``.
    """
    p, r, v, mask = _check(positions, ranges, var, valid)
    w = np.where(mask, 1.0 / np.where(mask, v, 1.0), 0.0)
    l0 = np.asarray(start, dtype=float)
    shape = np.broadcast_shapes(l0.shape[:-1], p.shape[:-2])
    p = np.broadcast_to(p, shape + p.shape[-2:])
    r, w = (np.broadcast_to(a, shape + a.shape[-1:]) for a in (r, w))
    l = np.array(np.broadcast_to(l0, shape + (2,)), dtype=float)
    for _ in range(int(iterations)):
        u, e, info = _linearise(l, p, r, w)
        g = np.einsum("...mi,...m->...i", u, w * e)
        inv, ok = _inv2(info)
        dl = np.where(ok[..., None], np.einsum("...ij,...j->...i", np.nan_to_num(inv), g), 0.0)
        l = np.where(ok[..., None], l - dl, np.nan)
        if np.all(np.abs(dl) <= tol * (1.0 + np.abs(np.nan_to_num(l)))):
            break
    u, e, info = _linearise(l, p, r, w)
    return l, u, e, info


# ---------------------------------------------------------------------- the rule
def fix_from_ranges(positions: ArrayLike, ranges: ArrayLike, var: ArrayLike,
                    config: RangingConfig | None = None, *,
                    position_cov: ArrayLike | None = None,
                    valid: ArrayLike | None = None) -> RangeFix:
    """Locate landmarks from ranges and apply the acceptance rule (module notes), batched.

    Parameters
    ----------
    positions : array_like, shape B + (m, 2)
        Sensor positions (length unit); ``B`` any batch shape (one landmark each).
    ranges, var : array_like, shape B + (m,) or (m,)
        Ranges (>= 0) and their noise variances (> 0).
    config : RangingConfig, optional
    position_cov : array_like, shape B + (m, 2, 2), optional
        Covariance of each position (enters ``chi`` only); default 0.
    valid : array_like of bool, shape B + (m,), optional
        Which ranges exist (pads batches of unequal counts); default all.

    Returns
    -------
    RangeFix

    Raises
    ------
    ValueError
        A non-finite position, a negative or non-finite range or a non-positive
        variance among the valid entries, naming its index.
    """
    cfg = RangingConfig() if config is None else config
    if not isinstance(cfg, RangingConfig):
        raise TypeError(f"config must be a RangingConfig, got {type(cfg).__name__}")
    p, r, v, mask = _check(positions, ranges, var, valid)
    # degenerate batch members (NaN fixes, no runner-up) are flagged by the rule, not warned
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        return _fix(p, r, v, mask, cfg, position_cov)


def _fix(p: Array, r: Array, v: Array, mask: NDArray[np.bool_], cfg: RangingConfig,
         position_cov: ArrayLike | None) -> RangeFix:
    B, m = p.shape[:-2], p.shape[-2]
    C = np.zeros(B + (m, 2, 2)) if position_cov is None else \
        np.broadcast_to(np.asarray(position_cov, dtype=float), B + (m, 2, 2))
    n = mask.sum(axis=-1)
    # starts: the local minima of the cost on the shortest range's circle, plus the
    # closed-form solution
    k = np.argmin(np.where(mask, r, np.inf), axis=-1)[..., None]
    centre = np.take_along_axis(p, k[..., None], axis=-2)              # B + (1, 2)
    radius = np.take_along_axis(r, k, axis=-1)[..., None]              # B + (1, 1)
    th = np.arange(cfg.n_scan) * (2.0 * np.pi / cfg.n_scan)
    ring = centre + radius * np.stack([np.cos(th), np.sin(th)], -1)    # B + (n_scan, 2)
    w = np.where(mask, 1.0 / np.where(mask, v, 1.0), 0.0)
    dist = np.linalg.norm(ring[..., :, None, :] - p[..., None, :, :], axis=-1)
    chi_ring = np.sum(w[..., None, :] * (dist - r[..., None, :]) ** 2 * mask[..., None, :], -1)
    local = (chi_ring <= np.roll(chi_ring, 1, -1)) & (chi_ring <= np.roll(chi_ring, -1, -1))
    n_min = min(cfg.n_scan, 6)
    pick = np.argsort(np.where(local, chi_ring, np.inf), axis=-1, kind="stable")[..., :n_min]
    starts = np.take_along_axis(ring, pick[..., None], axis=-2)        # B + (n_min, 2)
    lin = linear_start(p, r, mask)
    lin = np.where(np.isfinite(lin), lin, starts[..., 0, :])
    starts = np.concatenate([lin[..., None, :], starts], axis=-2)      # B + (S, 2)
    S = starts.shape[-2]
    pe = p[..., None, :, :]
    L, U, E, INFO = gauss_newton(pe, r[..., None, :], np.where(mask, v, 1.0)[..., None, :],
                                 starts, cfg.iterations, valid=mask[..., None, :])
    s2 = np.where(mask, v, 1.0)[..., None, :] + np.einsum("...kmi,...mij,...kmj->...km",
                                                          U, C, U)
    chi = np.sum(np.where(mask[..., None, :], E ** 2 / s2, 0.0), axis=-1)  # B + (S,)
    _, ok_info = _inv2(INFO)
    good = np.isfinite(L).all(-1) & ok_info & np.isfinite(chi)
    chi = np.where(good, chi, np.inf)
    best = np.argmin(chi, axis=-1)
    take = best[..., None]
    l = np.take_along_axis(L, take[..., None], -2)[..., 0, :]
    chi_b = np.take_along_axis(chi, take, -1)[..., 0]
    # runner-up: the best start whose solution is distinct from the fix
    sep = np.linalg.norm(L - l[..., None, :], axis=-1)
    tol = 1e-6 * (1.0 + np.linalg.norm(np.nan_to_num(l), axis=-1)) \
        + 1e-3 * np.sqrt(np.min(np.where(mask, v, np.inf), axis=-1))
    distinct = good & (sep > tol[..., None]) & (np.arange(S) != take)
    chi_2 = np.min(np.where(distinct, chi, np.inf), axis=-1)
    u = np.take_along_axis(U, take[..., None, None], -3)[..., 0, :, :]
    e = np.take_along_axis(E, take[..., None], -2)[..., 0, :]
    info = np.take_along_axis(INFO, take[..., None, None], -3)[..., 0, :, :]
    uu = np.einsum("...mi,...m,...mj->...ij", u, mask.astype(float), u) \
        / np.maximum(n, 1)[..., None, None]
    lam_min = np.linalg.eigvalsh(np.nan_to_num(uu))[..., 0]
    status = np.full(B, Rejection.ILL_CONDITIONED, dtype=np.int64)
    status[lam_min >= cfg.min_conditioning] = Rejection.ACCEPTED
    status[chi_b > cfg.gate(n - 2)] = Rejection.INCONSISTENT
    status[chi_2 - chi_b < cfg.mirror_margin] = Rejection.AMBIGUOUS
    status[~np.isfinite(chi_b)] = Rejection.DEGENERATE
    status[n < cfg.min_ranges] = Rejection.TOO_FEW
    d_r, d_p = fix_jacobians(u, w, info)
    return RangeFix(status=status, position=l, information=0.5 * (info + np.swapaxes(info, -1, -2)),
                    directions=u, residuals=e, chi2=chi_b, d_ranges=d_r, d_positions=d_p)


def fix_jacobians(directions: ArrayLike, weights: ArrayLike, information: ArrayLike
                  ) -> tuple[Array, Array]:
    """Jacobians of a least-squares fix on its ranges and positions (module notes).

    Parameters
    ----------
    directions : array_like, shape (..., m, 2)
        Unit vectors ``u_i`` from the positions to the fix.
    weights : array_like, shape (..., m)
        ``w_i`` of the fit (1 / variance; 0 for unused ranges).
    information : array_like, shape (..., 2, 2)
        ``sum_i w_i u_i u_i^T``.

    Returns
    -------
    d_ranges : ndarray, shape (..., 2, m)
        ``dl/dr_i = M w_i u_i``, ``M = information^-1``.
    d_positions : ndarray, shape (..., m, 2, 2)
        ``dl/dp_i = M w_i u_i u_i^T``.
    """
    u = np.asarray(directions, dtype=float)
    w = np.asarray(weights, dtype=float)
    M, _ = _inv2(np.asarray(information, dtype=float))
    d_r = np.einsum("...ij,...mj->...im", M, u * w[..., None])
    d_p = np.einsum("...im,...mj->...mij", d_r, u)
    return d_r, d_p


# ---------------------------------------------------------------------- buffering
def admit(kept: ArrayLike, here: ArrayLike, config: RangingConfig) -> bool:
    """Whether a range taken at ``here`` (2,) joins the kept positions ``kept`` (k, 2).

    True when ``here`` is at least ``config.min_spacing`` from every kept position.
    """
    kept = np.asarray(kept, dtype=float).reshape(-1, 2)
    if not kept.shape[0]:
        return True
    return bool(np.min(np.linalg.norm(kept - np.asarray(here, dtype=float), axis=1))
                >= config.min_spacing)


def most_redundant(positions: ArrayLike) -> int:
    """Index of the kept position closest to another one (the older of the closest pair).

    Parameters
    ----------
    positions : array_like, shape (k, 2), k >= 2
    """
    p = np.asarray(positions, dtype=float)
    D = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    np.fill_diagonal(D, np.inf)
    return int(np.argmin(D.min(axis=1)))
