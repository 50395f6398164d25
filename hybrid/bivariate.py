"""Bivariate normal CDF, Owen's T and the ``Psi`` cell-probability lattice (design 2.2, 2.5).

Two implementations of the hot lattice are kept and tested against each other:

* ``"numpy"``: array code over scipy's ``owens_t`` / ``ndtr`` (the reference);
* ``"numba"``: one compiled loop per lattice (``numba.njit(cache=True)``) that
  evaluates ``Phi2``, ``Psi`` and the cell stencil node by node. Inside it
  ``Phi2`` is Plackett's integral (below) on 6 / 12 / 20 Gauss-Legendre nodes for
  ``|r| < 0.3 / 0.75 / 0.925`` (Genz 2004) and Owen's formula beyond, with Owen's
  T by Gauss-Legendre quadrature (:func:`owens_t`); nodes more than
  :data:`TAIL` standard deviations out take the closed-form limits of ``Psi``.
  The per-column normal CDF and density values are computed once per lattice
  row / column.

The module flag :data:`KERNEL` selects the default; it is read from the
environment variable ``SPLAM_KERNEL`` (``numba`` or ``numpy``) at import, and
falls back to ``"numpy"`` when numba cannot be imported. Both give the same
values to rounding (below 1e-13 absolute on the observation models); the tests
bound the difference by 1e-12.

Formulas
--------
The standardised bivariate normal CDF ``Phi2(h, k; rho) = P(X < h, Y < k)``
through Owen's T function::

    Phi2 = (Phi(h) + Phi(k)) / 2 - T(h, a_h) - T(k, a_k) - beta,
    a_h = (k / h - rho) / sqrt(1 - rho^2),  a_k = (h / k - rho) / sqrt(1 - rho^2),
    beta = 1/2 if h k < 0 or (h k = 0 and h + k < 0), else 0,

with the limits ``h = 0`` / ``k = 0`` exact and the singular correlations
``rho = +-1`` by their 1-D limits. Owen's T,
``T(h, a) = 1/(2 pi) int_0^a exp(-h^2 (1 + x^2) / 2) / (1 + x^2) dx``, is even in
``h`` and odd in ``a``; for ``0 <= a <= 1`` it is a 12-node Gauss-Legendre sum
(absolute error below 1e-16: the integrand's poles at ``x = +-i`` lie outside
the Bernstein ellipse of radius 4.47 and the Gaussian factor is bounded by
``exp(-h^2/2)`` there), and for ``a > 1`` the reflection
``T(h, a) = (u + v) / 2 - u v - T(a h, 1/a)``, ``u = Phi(-|h|)``,
``v = Phi(-a |h|)``, which has no cancellation.

Plackett's identity (``d Phi2 / d rho`` is the bivariate density), with
``rho = sin t``::

    Phi2(h, k; rho) = Phi(h) Phi(k)
                      + 1/(2 pi) int_0^asin(rho) exp(-(h^2 + k^2 - 2 h k sin t) / (2 cos^2 t)) dt.

``Psi(X, Y) = E[(X - e_x)^+ (Y - e_y)^+]`` for ``e ~ N(m, C)`` (standardised
``h = (X - m_x) / s_x``, ``k = (Y - m_y) / s_y``, correlation ``r``,
``q = sqrt(1 - r^2)``)::

    Psi / (s_x s_y) = (h k + r) Phi2(h, k; r) + h phi(k) Phi((h - r k)/q)
                      + k phi(h) Phi((k - r h)/q) + q phi(h) phi((k - r h)/q),

and the probability that ``e`` plus a point uniform in a ``w_x x w_y`` cell
lands in a cell is the second difference of ``Psi`` over the lattice divided by
``w_x w_y`` (:func:`cell_probs`). Past ``|h|`` or ``|k| > TAIL``: ``Psi = 0`` when
``h`` or ``k < -TAIL``; ``(d_x d_y + r s_x s_y) Phi(k) + d_x s_y phi(k)`` when only
``h > TAIL`` (symmetrically for ``k``); ``d_x d_y + r s_x s_y`` when both are
(``d = X - m``; the dropped terms carry a factor ``phi(TAIL)`` or ``Phi(-TAIL)``,
below 1e-18 relative to ``s_x s_y``).
"""

from __future__ import annotations

import math
import os

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtr
from scipy.special import owens_t as _owens_t_scipy

__all__ = [
    "KERNEL",
    "KERNELS",
    "numba_available",
    "jit",
    "TAIL",
    "npdf",
    "owens_t",
    "bvn_cdf",
    "bvn_cdf_regular",
    "bvn_cdf_tail_cut",
    "lattice_cdf",
    "psi",
    "stencil",
    "cell_probs",
]

Array = NDArray[np.float64]

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
#: |standardised limit| beyond which Phi2 is a marginal or 0 (absolute error < Phi(-9) = 1e-19)
TAIL = 9.0
#: Gauss-Legendre nodes of Owen's T on [0, a], a <= 1 (module docstring)
OWENS_T_NODES = 12

try:  # numba is a dependency; the numpy path stays usable without it
    import numba as _nb
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _nb = None  # type: ignore[assignment]

#: Implementations of the lattice kernel.
KERNELS: tuple[str, ...] = ("numba", "numpy")


def _default_kernel() -> str:
    name = os.environ.get("SPLAM_KERNEL", "numba").strip().lower()
    if name not in KERNELS:
        raise ValueError(f"SPLAM_KERNEL must be one of {KERNELS}, got {name!r}")
    return name if _nb is not None else "numpy"


#: Default lattice kernel, ``"numba"`` or ``"numpy"`` (env ``SPLAM_KERNEL``; may be reassigned).
KERNEL: str = _default_kernel()


def numba_available() -> bool:
    """Whether numba imported (the ``"numba"`` kernel can run)."""
    return _nb is not None


def jit(fn):
    """``numba.njit(cache=True, nogil=True, error_model="numpy")`` of ``fn`` (numba required)."""
    return _nb.njit(cache=True, nogil=True, error_model="numpy")(fn)


def _resolve(kernel: str | None) -> str:
    k = KERNEL if kernel is None else kernel
    if k not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {k!r}")
    if k == "numba" and _nb is None:
        raise ImportError("kernel 'numba' requested but numba is not installed")
    return k


# ----------------------------------------------------------------------------- numpy reference
def npdf(x: ArrayLike) -> Array:
    """Standard normal density (0 at +-inf, no warnings), shape of ``x``."""
    x = np.asarray(x, dtype=float)
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        return np.where(np.isfinite(x), _INV_SQRT_2PI * np.exp(-0.5 * np.square(x)), 0.0)


def bvn_cdf_regular(h: Array, k: Array, rho: Array, s: Array) -> Array:
    """``Phi2(h, k; rho)`` for finite ``h, k`` and ``|rho| < 1``, ``s = sqrt(1 - rho^2) > 0``.

    All arguments broadcast to a common shape. Owen's T formula (module
    docstring) with scipy's ``owens_t``.
    """
    h, k, rho, s = np.broadcast_arrays(h, k, rho, s)
    hz = h == 0.0
    kz = k == 0.0
    # a_h = (k - rho h) / (h s) as (k / h - rho) / s: the product form underflows for
    # subnormal h, k (h = 0, k = 5e-324 gave a_k = 0 instead of -rho / s); k / h may
    # overflow to +-inf, where T(h, +-inf) = +-Phi(-|h|) / 2 is exact.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a_h = np.where(hz, 0.0, (k / np.where(hz, 1.0, h) - rho) / s)
        a_k = np.where(kz, 0.0, (h / np.where(kz, 1.0, k) - rho) / s)
    # T(0, +-inf) = +-1/4 with the sign of the other argument (limit h -> 0+, which is the
    # side the beta rule below assumes).
    t_h = np.where(hz, 0.25 * np.sign(k), _owens_t_scipy(h, a_h))
    t_k = np.where(kz, 0.25 * np.sign(h), _owens_t_scipy(k, a_k))
    # Signs, not the product h * k (which underflows to 0 for tiny h, k).
    sgn = np.sign(h) * np.sign(k)
    beta = np.where((sgn < 0.0) | ((sgn == 0.0) & (h + k < 0.0)), 0.5, 0.0)
    ph, pk = ndtr(h), ndtr(k)
    out = 0.5 * (ph + pk) - t_h - t_k - beta
    both0 = hz & kz
    if np.any(both0):
        out = np.where(both0, 0.25 + np.arcsin(np.clip(rho, -1.0, 1.0)) / (2.0 * np.pi), out)
    # Frechet bounds remove the last ulps of round-off (and nothing else).
    return np.clip(out, np.maximum(ph + pk - 1.0, 0.0), np.minimum(ph, pk))


def bvn_cdf(h: ArrayLike, k: ArrayLike, rho: ArrayLike) -> Array:
    """Standard bivariate normal CDF ``P(X < h, Y < k)`` with correlation ``rho``.

    Deterministic and exact to double precision (Owen's T formula); handles
    infinite limits and the singular correlations ``rho = +-1`` exactly.

    Parameters
    ----------
    h, k : array_like
        Upper limits in standard units (may be ``+-inf``); broadcast together.
    rho : array_like
        Correlation in ``[-1, 1]`` (values outside are clipped).

    Returns
    -------
    ndarray
        Probabilities in ``[0, 1]``, the broadcast shape.

    Raises
    ------
    ValueError
        A NaN argument.
    """
    h, k, rho = np.broadcast_arrays(np.asarray(h, dtype=float), np.asarray(k, dtype=float),
                                    np.clip(np.asarray(rho, dtype=float), -1.0, 1.0))
    if np.any(np.isnan(h) | np.isnan(k) | np.isnan(rho)):
        raise ValueError("bvn_cdf: NaN argument")
    out = np.zeros(h.shape)
    fin = np.isfinite(h) & np.isfinite(k)
    # Infinite limits: -inf anywhere -> 0; +inf in one -> marginal of the other.
    hi_h = (h == np.inf) & (k > -np.inf)
    hi_k = (k == np.inf) & (h > -np.inf) & ~hi_h
    out[hi_h] = ndtr(k[hi_h])
    out[hi_k] = ndtr(h[hi_k])
    plus = fin & (rho >= 1.0)
    minus = fin & (rho <= -1.0)
    out[plus] = ndtr(np.minimum(h[plus], k[plus]))
    out[minus] = np.maximum(ndtr(h[minus]) - ndtr(-k[minus]), 0.0)
    reg = fin & ~plus & ~minus
    if np.any(reg):
        r = rho[reg]
        s = np.sqrt((1.0 - r) * (1.0 + r))
        out[reg] = bvn_cdf_regular(h[reg], k[reg], r, s)
    return out


def lattice_cdf(h: ArrayLike, k: ArrayLike, rho: float) -> Array:
    """``Phi2(h[a], k[b]; rho)`` at the nodes of a lattice, shape ``(len(k), len(h))``.

    Parameters
    ----------
    h, k : array_like, shape (NX,), (NY,)
        Standardised node coordinates (may be ``+-inf``).
    rho : float
        Correlation in ``[-1, 1]``.
    """
    h = np.asarray(h, dtype=float)
    k = np.asarray(k, dtype=float)
    return bvn_cdf(h[None, :], k[:, None], rho)


def bvn_cdf_tail_cut(h: ArrayLike, k: ArrayLike, r: ArrayLike, q: ArrayLike, *,
                     kernel: str = "numpy") -> Array:
    """``Phi2(h, k; r)`` with the far tails short-cut (absolute error ``< Phi(-9) = 1e-19``).

    ``h < -9`` or ``k < -9`` gives 0; ``h > 9`` gives ``Phi(k)``, ``k > 9`` gives
    ``Phi(h)``; only the remaining nodes go through Owen's T. On lattices
    around narrow Gaussians most nodes are in these tails. Arguments finite,
    ``|r| < 1``, ``q = sqrt(1 - r^2)``; all broadcast together.

    ``kernel="numba"`` evaluates the compiled lattice kernel's rule: Plackett's
    integral on 6 / 12 / 20 Gauss-Legendre nodes for ``|r| < 0.3 / 0.75 / 0.925``
    (Genz 2004), Owen's T beyond (absolute difference from ``"numpy"`` below 1e-15).
    """
    h, k, r, q = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (h, k, r, q)))
    if _resolve(kernel) == "numba":
        out = np.empty(h.size)
        _phi2_tail_nb(*(np.ascontiguousarray(a).ravel() for a in (h, k, r, q)), _GX, _GW,
                      _PX, _PW, out)
        return out.reshape(h.shape)
    out = np.zeros(h.shape)
    zero = (h < -TAIL) | (k < -TAIL)
    hh = ~zero & (h > TAIL)
    kk = ~zero & ~hh & (k > TAIL)
    out[hh] = ndtr(k[hh])
    out[kk] = ndtr(h[kk])
    rest = ~(zero | hh | kk)
    out[rest] = bvn_cdf_regular(h[rest], k[rest], r[rest], q[rest])
    return out


def psi(X: Array, Y: Array, mx: Array, my: Array, sx: Array, sy: Array, r: Array,
        q: Array) -> Array:
    """Plackett's identity (``d Phi2 / d rho`` is the bivariate density), with
``rho = sin t``::

    Phi2(h, k; rho) = Phi(h) Phi(k)
                      + 1/(2 pi) int_0^asin(rho) exp(-(h^2 + k^2 - 2 h k sin t) / (2 cos^2 t)) dt.

``Psi(X, Y) = E[(X - e_x)^+ (Y - e_y)^+]`` for ``e ~ N((mx, my), [[sx^2, r sx sy], ...])``.

    ``X, Y`` broadcast to (U, NY, NX); ``mx, my, sx, sy, r, q`` have shape
    (U, 1, 1), ``sx, sy > 0``, ``|r| < 1``, ``q = sqrt(1 - r^2)``. Units: those
    of ``X`` times those of ``Y``.
    """
    dx, dy = X - mx, Y - my
    h, k = dx / sx, dy / sy
    h, k = np.broadcast_arrays(h, k)
    F = bvn_cdf_tail_cut(h, k, r, q)
    ph, pk = npdf(h), npdf(k)
    ub = (k - r * h) / q
    return ((dx * dy + r * sx * sy) * F + dx * sy * pk * ndtr((h - r * k) / q)
            + dy * sx * ph * ndtr(ub) + sx * sy * q * ph * npdf(ub))


def stencil(Psi: Array, wx: float, wy: float) -> Array:
    """Second differences along the last two axes (y, x), divided by ``wx wy``, clipped to [0, 1].

    Shape ``(..., NY - 2, NX - 2)``.
    """
    a = Psi[..., :, :-2] - 2.0 * Psi[..., :, 1:-1] + Psi[..., :, 2:]
    b = a[..., :-2, :] - 2.0 * a[..., 1:-1, :] + a[..., 2:, :]
    return np.clip(b / (wx * wy), 0.0, 1.0)


# ----------------------------------------------------------------------------- compiled kernel
def _ndtr_s(x: float) -> float:
    """Standard normal CDF (scalar), erf/erfc split as in cephes ``ndtr``."""
    z = x * 0.7071067811865476
    if abs(z) < 0.7071067811865476:
        return 0.5 + 0.5 * math.erf(z)
    if z > 0.0:
        return 1.0 - 0.5 * math.erfc(z)
    return 0.5 * math.erfc(-z)


def _owens_t_s(h: float, a: float, gx: Array, gw: Array) -> float:
    """Owen's T (scalar) by Gauss-Legendre on ``[0, min(|a|, 1)]`` and the reflection."""
    sign = 1.0
    if a < 0.0:
        sign = -1.0
        a = -a
    h = abs(h)
    if a == 0.0:
        return 0.0
    if a <= 1.0:
        return sign * _owens_t_gl(h, a, gx, gw)
    u = 0.5 * math.erfc(h * 0.7071067811865476)
    ah = a * h
    if math.isinf(a) or math.isinf(ah):
        return sign * 0.5 * u
    v = 0.5 * math.erfc(ah * 0.7071067811865476)
    return sign * (0.5 * (u + v) - u * v - _owens_t_gl(ah, 1.0 / a, gx, gw))


def _owens_t_gl(h: float, a: float, gx: Array, gw: Array) -> float:
    """``T(h, a)`` for ``h >= 0``, ``0 < a <= 1``: nodes ``gx`` / weights ``gw`` on [0, 1]."""
    hh = 0.5 * h * h
    acc = 0.0
    for i in range(gx.size):
        x = a * gx[i]
        x2 = x * x
        acc += gw[i] * math.exp(-hh * (1.0 + x2)) / (1.0 + x2)
    return acc * a * (0.5 / math.pi)


def _phi2_owen(h: float, k: float, r: float, q: float, ph: float, pk: float,
               gx: Array, gw: Array) -> float:
    """``Phi2(h, k; r)`` by Owen's T (scalar :func:`bvn_cdf_regular`), ``ph, pk = Phi(h, k)``."""
    if h == 0.0 and k == 0.0:
        out = 0.25 + math.asin(r) / (2.0 * math.pi)
    else:
        if h == 0.0:
            t_h = 0.25 * (1.0 if k > 0.0 else -1.0)
        else:
            t_h = _owens_t_s(h, (k / h - r) / q, gx, gw)  # ratio form: no underflow
        if k == 0.0:
            t_k = 0.25 * (1.0 if h > 0.0 else -1.0)
        else:
            t_k = _owens_t_s(k, (h / k - r) / q, gx, gw)
        sh = 1.0 if h > 0.0 else (-1.0 if h < 0.0 else 0.0)
        sk = 1.0 if k > 0.0 else (-1.0 if k < 0.0 else 0.0)
        sgn = sh * sk
        beta = 0.5 if (sgn < 0.0 or (sgn == 0.0 and h + k < 0.0)) else 0.0
        out = 0.5 * (ph + pk) - t_h - t_k - beta
    return min(max(out, max(ph + pk - 1.0, 0.0)), min(ph, pk))


def _phi2_plackett(h: float, k: float, ph: float, pk: float, sn: Array, ic: Array,
                   wt: Array, ng: int) -> float:
    """``Phi2(h, k; r) = Phi(h) Phi(k) + 1/(2 pi) int_0^asin(r) exp(-(h^2 + k^2 - 2 h k sin t)
    / (2 cos^2 t)) dt`` (Plackett's identity) on Gauss-Legendre nodes ``sin t_j = sn[j]``,
    ``ic[j] = 1 / (2 cos^2 t_j)``, ``wt[j]`` = weight times ``asin(r) / (4 pi)``, j < ng."""
    s2 = h * h + k * k
    hk2 = 2.0 * h * k
    # Each term is at most wt[j] exp(-(h^2 + k^2 - 2 |h k| |sin t_j|) / 2) (ic >= 1/2) and
    # sum(wt) = asin(r) / (2 pi) <= 1/4: past an exponent of 40 the sum is below 1.1e-18.
    smax = max(abs(sn[0]), abs(sn[ng - 1]))
    if s2 - abs(hk2) * smax > 80.0:
        out = ph * pk
        return min(max(out, max(ph + pk - 1.0, 0.0)), min(ph, pk))
    acc = 0.0
    for j in range(ng):
        acc += wt[j] * math.exp(-(s2 - hk2 * sn[j]) * ic[j])
    out = ph * pk + acc
    return min(max(out, max(ph + pk - 1.0, 0.0)), min(ph, pk))


def _cell_probs_loop(X: Array, Y: Array, mx: Array, my: Array, sx: Array, sy: Array,
                     r: Array, q: Array, wx: float, wy: float, gx: Array, gw: Array,
                     px: Array, pw: Array, out: Array) -> None:
    """Fused Psi lattice + stencil for each unit (see :func:`cell_probs`), into ``out``.

    ``gx, gw``: Owen's T rule on [0, 1]; ``px[m], pw[m]`` (m = 0, 1, 2): Gauss-Legendre
    rules on [-1, 1] of 6, 12 and 20 nodes (zero-padded to 20) for Plackett's integral
    at ``|r| < 0.3, 0.75, 0.925``; beyond, Owen's T.
    """
    U = mx.shape[0]
    nx = X.shape[1]
    ny = Y.shape[1]
    area = wx * wy
    P = np.empty((ny, nx))
    A = np.empty((ny, nx - 2))
    hx = np.empty(nx)
    dxa = np.empty(nx)
    Fh = np.empty(nx)
    fh = np.empty(nx)
    sn = np.empty(20)
    ic = np.empty(20)
    wt = np.empty(20)
    for u in range(U):
        mxu, myu, sxu, syu, ru, qu = mx[u], my[u], sx[u], sy[u], r[u], q[u]
        ar = abs(ru)
        m = 0 if ar < 0.3 else (1 if ar < 0.75 else (2 if ar < 0.925 else -1))
        ng = 0
        if m >= 0:
            ng = 6 if m == 0 else (12 if m == 1 else 20)
            asr = math.asin(ru)
            for j in range(ng):
                sj = math.sin(0.5 * asr * (px[m, j] + 1.0))
                sn[j] = sj
                ic[j] = 0.5 / ((1.0 - sj) * (1.0 + sj))
                wt[j] = pw[m, j] * asr / (4.0 * math.pi)
        rsxy = ru * sxu * syu
        for i in range(nx):
            dx = X[u, i] - mxu
            h = dx / sxu
            dxa[i] = dx
            hx[i] = h
            Fh[i] = _ndtr_s(h)
            fh[i] = _INV_SQRT_2PI * math.exp(-0.5 * h * h)
        for j in range(ny):
            dy = Y[u, j] - myu
            k = dy / syu
            Fk = _ndtr_s(k)
            fk = _INV_SQRT_2PI * math.exp(-0.5 * k * k)
            for i in range(nx):
                h = hx[i]
                dx = dxa[i]
                # Tails (|error| < Phi(-TAIL) relative to sx sy): module docstring of TAIL.
                if h < -TAIL or k < -TAIL:
                    P[j, i] = 0.0
                elif h > TAIL:
                    if k > TAIL:
                        P[j, i] = dx * dy + rsxy
                    else:
                        P[j, i] = (dx * dy + rsxy) * Fk + dx * syu * fk
                elif k > TAIL:
                    P[j, i] = (dx * dy + rsxy) * Fh[i] + dy * sxu * fh[i]
                else:
                    if m >= 0:
                        F = _phi2_plackett(h, k, Fh[i], Fk, sn, ic, wt, ng)
                    else:
                        F = _phi2_owen(h, k, ru, qu, Fh[i], Fk, gx, gw)
                    ub = (k - ru * h) / qu
                    P[j, i] = ((dx * dy + rsxy) * F
                               + dx * syu * fk * _ndtr_s((h - ru * k) / qu)
                               + dy * sxu * fh[i] * _ndtr_s(ub)
                               + sxu * syu * qu * fh[i]
                               * (_INV_SQRT_2PI * math.exp(-0.5 * ub * ub)))
        for j in range(ny):
            for i in range(nx - 2):
                A[j, i] = P[j, i] - 2.0 * P[j, i + 1] + P[j, i + 2]
        for j in range(ny - 2):
            for i in range(nx - 2):
                b = (A[j, i] - 2.0 * A[j + 1, i] + A[j + 2, i]) / area
                out[u, j, i] = min(max(b, 0.0), 1.0)


def _phi2_tail_vec(h: Array, k: Array, r: Array, q: Array, gx: Array, gw: Array,
                   px: Array, pw: Array, out: Array) -> None:
    """Elementwise tail-cut ``Phi2`` with the kernel's rule choice (:func:`_cell_probs_loop`)."""
    sn = np.empty(20)
    ic = np.empty(20)
    wt = np.empty(20)
    for e in range(h.size):
        he, ke, re = h[e], k[e], r[e]
        if he < -TAIL or ke < -TAIL:
            out[e] = 0.0
            continue
        ph = _ndtr_s(he)
        pk = _ndtr_s(ke)
        if he > TAIL:
            out[e] = pk
            continue
        if ke > TAIL:
            out[e] = ph
            continue
        ar = abs(re)
        if ar < 0.925:
            m = 0 if ar < 0.3 else (1 if ar < 0.75 else 2)
            ng = 6 if m == 0 else (12 if m == 1 else 20)
            asr = math.asin(re)
            for j in range(ng):
                sj = math.sin(0.5 * asr * (px[m, j] + 1.0))
                sn[j] = sj
                ic[j] = 0.5 / ((1.0 - sj) * (1.0 + sj))
                wt[j] = pw[m, j] * asr / (4.0 * math.pi)
            out[e] = _phi2_plackett(he, ke, ph, pk, sn, ic, wt, ng)
        else:
            out[e] = _phi2_owen(he, ke, re, q[e], ph, pk, gx, gw)


def _owens_t_vec(h: Array, a: Array, gx: Array, gw: Array, out: Array) -> None:
    for i in range(h.size):
        out[i] = _owens_t_s(h[i], a[i], gx, gw)


_GL = np.polynomial.legendre.leggauss(OWENS_T_NODES)
_GX = 0.5 * (_GL[0] + 1.0)          # nodes on [0, 1]
_GW = 0.5 * _GL[1]
_GX.flags.writeable = False
_GW.flags.writeable = False
#: Plackett-integral rules (Genz 2004): 6, 12, 20 Gauss-Legendre nodes on [-1, 1], zero-padded
_PX = np.zeros((3, 20))
_PW = np.zeros((3, 20))
for _m, _n in enumerate((6, 12, 20)):
    _PX[_m, :_n], _PW[_m, :_n] = np.polynomial.legendre.leggauss(_n)
_PX.flags.writeable = False
_PW.flags.writeable = False

if _nb is not None:
    _jit = jit
    _ndtr_s = _jit(_ndtr_s)
    _owens_t_gl = _jit(_owens_t_gl)
    _owens_t_s = _jit(_owens_t_s)
    _phi2_owen = _jit(_phi2_owen)
    _phi2_plackett = _jit(_phi2_plackett)
    _cell_probs_nb = _jit(_cell_probs_loop)
    _owens_t_nb = _jit(_owens_t_vec)
    _phi2_tail_nb = _jit(_phi2_tail_vec)


def owens_t(h: ArrayLike, a: ArrayLike, *, kernel: str | None = None) -> Array:
    """Owen's T function ``T(h, a)``, broadcast shape of ``h`` and ``a``.

    ``kernel="numba"``: the in-kernel Gauss-Legendre evaluation (module
    docstring; absolute error below 1e-15); ``"numpy"``: ``scipy.special.owens_t``.
    Default :data:`KERNEL`.
    """
    h, a = np.broadcast_arrays(np.asarray(h, dtype=float), np.asarray(a, dtype=float))
    if np.any(np.isnan(h) | np.isnan(a)):
        raise ValueError("owens_t: NaN argument")
    if _resolve(kernel) == "numpy":
        return np.asarray(_owens_t_scipy(h, a), dtype=float)
    out = np.empty(h.size)
    _owens_t_nb(np.ascontiguousarray(h).ravel(), np.ascontiguousarray(a).ravel(), _GX, _GW,
                out)
    return out.reshape(h.shape)


def cell_probs(X: ArrayLike, Y: ArrayLike, mx: ArrayLike, my: ArrayLike, sx: ArrayLike,
               sy: ArrayLike, r: ArrayLike, q: ArrayLike, wx: float, wy: float, *,
               kernel: str | None = None) -> Array:
    """Cell probabilities of Gaussians convolved with a uniform cell, from the ``Psi`` lattice.

    For unit ``u`` with error ``e ~ N((mx, my), [[sx^2, r sx sy], [., sy^2]])``
    and a point uniform in a ``wx x wy`` cell, ``out[u, j, i]`` is the second
    difference of :func:`psi` at the lattice nodes ``(X[u, i..i+2], Y[u, j..j+2])``
    divided by ``wx wy``, clipped to ``[0, 1]`` (:func:`stencil`).

    Parameters
    ----------
    X, Y : array_like, shape (U, NX), (U, NY)
        Lattice node coordinates (world units); a leading 1 broadcasts.
    mx, my, sx, sy, r, q : array_like, shape (U,)
        Gaussian means, standard deviations (``> 0``), correlation (``|r| < 1``)
        and ``q = sqrt(1 - r^2)``.
    wx, wy : float
        Cell sides.
    kernel : {"numba", "numpy"}, optional
        Implementation (default :data:`KERNEL`).

    Returns
    -------
    ndarray, shape (U, NY - 2, NX - 2)
    """
    mx = np.asarray(mx, dtype=float)
    U = mx.shape[0]
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    if X.shape != (U, X.shape[-1]):
        X = np.broadcast_to(X, (U, X.shape[-1]))
    if Y.shape != (U, Y.shape[-1]):
        Y = np.broadcast_to(Y, (U, Y.shape[-1]))
    if _resolve(kernel) == "numpy":
        mx, my, sx, sy, r, q = (np.asarray(a, dtype=float)[:, None, None]
                                for a in (mx, my, sx, sy, r, q))
        Psi = psi(X[:, None, :], Y[:, :, None], mx, my, sx, sy, r, q)
        return stencil(Psi, wx, wy)
    out = np.empty((U, Y.shape[1] - 2, X.shape[1] - 2))
    X, Y, mx, my, sx, sy, r, q = (np.ascontiguousarray(a, dtype=float)
                                  for a in (X, Y, mx, my, sx, sy, r, q))
    _cell_probs_nb(X, Y, mx, my, sx, sy, r, q, float(wx), float(wy), _GX, _GW, _PX, _PW,
                   out)
    return out
