"""The anchor EKF's Gauss-Newton iterations, compiled (numba).

:func:`gauss_newton` is the loop of :meth:`hybrid.localization.AnchorEKF._solve_update`
(the iterated measurement update: Gauss-Newton steps on the MAP cost with step halving)
in one compiled call, so that a state of a few entries does not pay numpy's per-call
overhead on every iteration (issue 14/14: about 40 % of the hybrid's step on the paper
scenario). It does the same arithmetic in the same order as the numpy loop; results
agree to round-off (``tests/test_ekf_kernel.py``: within 1e-9 relative). The numpy loop
stays the reference, selected with ``AnchorEKF.kernel = "numpy"`` or the environment
variable ``SPLAM_KERNEL=numpy`` (as :mod:`hybrid.bivariate`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from hybrid.bivariate import jit, numba_available

__all__ = ["gauss_newton", "STATUS_OK", "STATUS_RANGE_ZERO", "available", "warm_up"]

#: Return status of :func:`gauss_newton`.
STATUS_OK = 0
#: The start point puts the sensor on a landmark: no linearisation (numpy: ValueError).
STATUS_RANGE_ZERO = 1

_PI = math.pi
_TWO_PI = 2.0 * math.pi


def available() -> bool:
    """Whether the compiled loop can run (numba imported)."""
    return numba_available()


def _wrap(a: float) -> float:
    return _PI - (_PI - a) % _TWO_PI


def _linearise(x: NDArray[np.float64], lm_known: NDArray[np.float64],
               slots: NDArray[np.int64], z: NDArray[np.float64], rb: bool,
               res: NDArray[np.float64], H: NDArray[np.float64]) -> bool:
    """Residuals ``z - h(x)`` into ``res`` (m d,) and ``dh/dx`` into ``H`` (m d, n), as
    :meth:`hybrid.localization.AnchorEKF._linearise`; False when a range is zero."""
    m, d = z.shape
    H[:, :] = 0.0
    for i in range(m):
        s = slots[i]
        if s >= 0:
            lx, ly = x[s], x[s + 1]
        else:
            lx, ly = lm_known[i, 0], lm_known[i, 1]
        dx = lx - x[0]
        dy = ly - x[1]
        q = dx * dx + dy * dy
        if q <= 0.0:
            return False
        r = math.sqrt(q)
        if rb:
            res[2 * i] = z[i, 0] - r
            res[2 * i + 1] = _wrap(z[i, 1] - _wrap(math.atan2(dy, dx) - x[2]))
            h00, h01, h10, h11 = dx / r, dy / r, -dy / q, dx / q
            H[2 * i, 0] = -h00
            H[2 * i, 1] = -h01
            H[2 * i + 1, 0] = -h10
            H[2 * i + 1, 1] = -h11
            H[2 * i + 1, 2] = -1.0
            if s >= 0:
                H[2 * i, s] = h00
                H[2 * i, s + 1] = h01
                H[2 * i + 1, s] = h10
                H[2 * i + 1, s + 1] = h11
        else:
            res[i] = z[i, 0] - r
            h00, h01 = dx / r, dy / r
            H[i, 0] = -h00
            H[i, 1] = -h01
            if s >= 0:
                H[i, s] = h00
                H[i, s + 1] = h01
    return True


def _dev(x: NDArray[np.float64], x0: NDArray[np.float64]) -> NDArray[np.float64]:
    e = x - x0
    e[2] = _wrap(x[2] - x0[2])
    return e


def _cost(e: NDArray[np.float64], res: NDArray[np.float64], Pinv: NDArray[np.float64],
          Rinv: NDArray[np.float64]) -> float:
    return float((e @ Pinv) @ e + (res @ Rinv) @ res)


def _gauss_newton(x: NDArray[np.float64], x0: NDArray[np.float64],
                  P0: NDArray[np.float64], Pinv: NDArray[np.float64],
                  Rb: NDArray[np.float64], Rinv: NDArray[np.float64],
                  z: NDArray[np.float64], lm_known: NDArray[np.float64],
                  slots: NDArray[np.int64], rb: bool, max_iterations: int,
                  step_tol: float):
    n = x.shape[0]
    md = Rb.shape[0]
    res = np.empty(md)
    H = np.empty((md, n))
    K: np.ndarray = np.zeros((n, md))
    if not _linearise(x, lm_known, slots, z, rb, res, H):
        return x, res, H, math.nan, K, False, STATUS_RANGE_ZERO
    x = x.copy()
    e = _dev(x, x0)
    J = _cost(e, res, Pinv, Rinv)
    has_K = False
    res_c = np.empty(md)
    H_c = np.empty((md, n))
    for _ in range(max_iterations - 1):
        PHt = P0 @ H.T
        K = np.linalg.solve(H @ PHt + Rb, PHt.T).T.copy()
        has_K = True
        x_new = x0 + K @ (res + H @ e)
        x_new[2] = _wrap(x_new[2])
        step = _dev(x_new, x0) - e
        tol = step_tol * (1.0 + np.abs(x).max())
        if np.abs(step).max() <= tol:
            break
        accepted = False
        cand = x.copy()
        e_c = e
        J_c = J
        for _h in range(30):
            cand = x + step
            cand[2] = _wrap(cand[2])
            if not _linearise(cand, lm_known, slots, z, rb, res_c, H_c):
                step = 0.5 * step
                continue
            e_c = _dev(cand, x0)
            J_c = _cost(e_c, res_c, Pinv, Rinv)
            if J_c <= J + 1e-10 * J:
                accepted = True
                break
            step = 0.5 * step
        if not accepted:
            break
        small = np.abs(step).max() <= tol
        x, J, e = cand, J_c, e_c
        res, res_c = res_c.copy(), res
        H, H_c = H_c.copy(), H
        has_K = False
        if small:
            break
    return x, res, H, J, K, has_K, STATUS_OK


if numba_available():
    _wrap = jit(_wrap)
    _linearise = jit(_linearise)
    _dev = jit(_dev)
    _cost = jit(_cost)
    _gauss_newton = jit(_gauss_newton)


def gauss_newton(x: NDArray[np.float64], x0: NDArray[np.float64], P0: NDArray[np.float64],
                 Pinv: NDArray[np.float64], Rb: NDArray[np.float64],
                 Rinv: NDArray[np.float64], z: NDArray[np.float64],
                 lm_known: NDArray[np.float64], slots: NDArray[np.int64], rb: bool,
                 max_iterations: int, step_tol: float):
    """The Gauss-Newton loop of the iterated anchor update, compiled.

    Parameters
    ----------
    x : ndarray, shape (n,)
        Start point. ``x0`` (n,), ``P0`` (n, n), ``Pinv`` (n, n): prior mean, covariance
        and its inverse.
    Rb, Rinv : ndarray, shape (m d, m d)
        Block-diagonal measurement noise and its inverse.
    z : ndarray, shape (m, d)
    lm_known : ndarray, shape (m, 2)
        Positions of the measured anchors not in the state.
    slots : ndarray of int64, shape (m,)
        State offset of each measured anchor (-1: at ``lm_known``).
    rb : bool
        Range-bearing (else range-only) measurements.
    max_iterations : int
    step_tol : float
        As :class:`hybrid.localization.LocalizationConfig`.

    Returns
    -------
    x, res, H, J, K, has_K, status
        The last iterate (n,), its residuals (m d,) and Jacobian (m d, n), its MAP cost,
        the gain (n, m d) computed at that ``H`` when ``has_K``, and :data:`STATUS_OK` or
        :data:`STATUS_RANGE_ZERO` (the start point is on a landmark).
    """
    return _gauss_newton(np.ascontiguousarray(x, dtype=np.float64),
                         np.ascontiguousarray(x0, dtype=np.float64),
                         np.ascontiguousarray(P0, dtype=np.float64),
                         np.ascontiguousarray(Pinv, dtype=np.float64),
                         np.ascontiguousarray(Rb, dtype=np.float64),
                         np.ascontiguousarray(Rinv, dtype=np.float64),
                         np.ascontiguousarray(z, dtype=np.float64),
                         np.ascontiguousarray(lm_known, dtype=np.float64),
                         np.ascontiguousarray(slots, dtype=np.int64), bool(rb),
                         int(max_iterations), float(step_tol))


def warm_up() -> None:
    """Compile (or load from numba's cache) the loop on a one-anchor problem, so that the
    first step does not pay for it."""
    x = np.array([0.0, 0.0, 0.0])
    gauss_newton(x, x, np.eye(3), np.eye(3), np.eye(2), np.eye(2), np.array([[1.0, 0.0]]),
                 np.array([[1.0, 0.0]]), np.array([-1], dtype=np.int64), True, 3, 1e-12)
