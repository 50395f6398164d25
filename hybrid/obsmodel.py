"""Observed symbols and the belief-averaged observation model ``A^(k)`` (design 2.4-2.5, eq. 8).

Symbols
-------
The observation of component ``k`` is the map cell ``qhat`` holding the
measurement projected from the pose *estimate* ``mu = (mu_x, mu_y, mu_phi)``::

    p = mu_xy + rho * (cos(beta + mu_phi), sin(beta + mu_phi)).

Its symbol is the position of that cell in the candidate row ``C_k`` (0..D-1),
or ``D`` ("other") when the cell is not a valid candidate (or ``p`` is off the
grid). The alphabet has ``D + 1`` symbols.

Model
-----
``A^(k)[i, j] = sum_s b_t(s) p(qhat = i | q_k = j, s)`` (eq. 8): the probability
that ``p`` falls in candidate cell ``i`` (row ``D``: anywhere else) when the
landmark is uniformly distributed in candidate cell ``j`` and the true pose is
distributed as the EKF belief. Generative process modelled (and checked
against Monte Carlo in ``tests/test_obsmodel.py``): true pose
``x ~ N(mu, P)`` (3-D, heading included), landmark ``l`` uniform in cell
``j``, ``z = h(x, l) + n`` with ``n ~ N(0, R)``, ``p`` projected from ``mu``.

Derivation. Write ``delta = x_xy - mu_xy``, ``eps = n_beta - (phi - mu_phi)``
(the error of the world bearing used for the projection), ``v = l - mu_xy``.
Exactly, ``p = mu_xy + R(eps) (v - delta + n_r u)`` with ``u`` the unit
vector from the true position to the landmark. Given ``eps`` this is *linear*
in the Gaussian ``(delta, n_r)``, so conditionally on ``eps`` the error
``e = p - l`` is Gaussian with closed-form moments (``eps`` is Gaussian and
correlated with ``delta`` through the EKF's ``P_xy,phi``; the regression of
``(delta, n_r)`` on ``eps`` is exact). The heading error's nonlinearity
(``R(eps)``: radial shrinkage ``r (1 - cos eps)``, tangential ``r sin eps``:
a banana at long range and large heading uncertainty) is handled by writing
``eps = a + b`` with ``b ~ N(0, tau^2)`` narrow and ``a`` on a uniform grid
of ``heading_kernels`` points (a Gaussian sum that reproduces ``N(0, sd^2)``
to 1.5e-4, :func:`_kernel_grid`); within each kernel the exact mean and
covariance of ``e`` are computed by Gauss-Hermite quadrature over ``eps``
(moment matching), so the error distribution is a mixture of Gaussians whose
pieces are short, nearly straight arcs. ``"auto"`` picks the fewest kernels
keeping each piece under ``max_spread`` cells and its bend under
``max_bend`` cells (one kernel in the reliable-sensor regime).
The landmark's position inside cell ``j`` is integrated *exactly*
(convolution of the uniform cell with each Gaussian): with ``Psi(X, Y) =
E[(X - e_x)^+ (Y - e_y)^+]`` (closed form below),

    P(p in cell i | l uniform in cell j) =
        sum_{a, b in {-1, 0, 1}} c_a c_b Psi(d_x + a w_x, d_y + b w_y) / (w_x w_y),
    c = (1, -2, 1),  d = lower corner of i - lower corner of j.

Standardised (``h = (X - m_x)/s_x`` etc., correlation ``r``, ``q = sqrt(1-r^2)``)::

    Psi / (s_x s_y) = (h k + r) Phi2(h, k; r) + h phi(k) Phi((h - r k)/q)
                      + k phi(h) Phi((k - r h)/q) + q phi(h) phi((k - r h)/q).

Approximations (each is small and the Monte Carlo tests bound the total):
the direction ``u`` of the range noise is taken from the (pose-cell) mean
position, with its second moment averaged over the landmark's cell; the
rotation ``(R(eps) - I) xi`` of the landmark's offset ``xi`` inside its cell
is moment-matched (its covariance is added), not integrated; the mixture
components are Gaussian.

Accuracy (``tests/test_obsmodel.py``, 10^5 Monte Carlo draws per column, 11
geometries: ranges 1-24 cells, heading sd 0.01-0.2 rad, correlated pose and
pose-heading covariances, a 2x finer map grid, a clipped corner block): with
``geometry="column"`` both versions stay within 0.008 of Monte Carlo beyond
5 binomial standard errors. With 10^6 draws per column (standard error
2e-4 to 5e-4) the largest entry error is 0.0012-0.0030 at ranges of 8-24
cells (heading sd up to 0.2 rad, finer map grid) and 0.005-0.0075 in the
near field, for the columns within about one cell of the vehicle (there the
range-noise direction sweeps across the landmark's cell and the error is
far from Gaussian). That near-field figure holds for the small range noise of those
tests (0.05 m on 0.5 m cells); it grows with the range noise in cells and shrinks
with the distance from the estimate to the block: measured 0.024 with the paper's
0.1 m and 0.10 with 0.3 m when the vehicle is inside the block (0.019 at 2.5 cells).
The stated bound as a function of both is :func:`model_error_bound`
(:func:`near_field_excess` on top of 0.008), tested against Monte Carlo, and the
reliable-sensor gate adds the excess to its threshold so that an accepted model's
true diagonal still exceeds 0.5. ``geometry="block"`` is within 0.03 only while
``sd(eps)`` times the block radius is small (heading sd ~0.01 rad); at heading sd 0.1-0.2 rad its
entries are off by up to 0.17.

Two versions
------------
* :func:`observation_models_fast` folds the whole pose belief into the error
  Gaussian (``delta ~ N(0, P_xy)`` jointly with the heading): exact for the
  linear part, and no sum over pose cells. With ``geometry="block"`` one
  geometry (the candidates' centroid) serves every column, so ``A[i, j]``
  depends only on the integer offset ``c_i - c_j`` and one lattice of
  ``(2E + 1)^2`` ``Psi`` values per component serves all ``(i, j)`` pairs
  (Toeplitz structure; ``E`` = block extent in cells). ``geometry="column"``
  (the default) uses each column's own cell centre (``(E + 2)^2`` values per
  column, about 10x the cost for 5 x 5 blocks); this is what makes the model
  accurate at short range and under heading uncertainty, because the whole
  candidate block rotates about the vehicle with the heading error.
* :func:`observation_models_faithful` is eq. 8 literally: a sum over the
  pruned pose cells ``s`` of the pose belief, the vehicle distributed inside
  cell ``s`` as the belief restricted to it (exact truncated moments,
  :func:`hybrid.belief.cell_moments`), the heading conditioned on the position
  (``phi | xy`` Gaussian, mean shifted by ``P_phi,xy P_xy^-1 (xbar_s - mu)``),
  the range-noise direction from ``xbar_s``; per-column geometry by default.
  The pose-cell weights are the belief masses renormalised over the retained
  cells (mass outside the domain / pruned is reported by the belief).

Padding
-------
``A`` has shape ``(n, D + 1, D)``; row ``D`` is "other". For a padded
candidate position ``p`` (``cells[k, p] == -1``), column ``p`` and row ``p``
are all zero, so valid columns still sum to one and a padded state can never
explain an observation; estimators must restrict their simplex to ``valid``
(a zero column leaves that state's probability undetermined otherwise). A
component without any valid candidate gets an all-zero ``A``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid import bivariate
from hybrid.belief import PoseBelief, cell_moments
from hybrid.bivariate import cell_probs
from hybrid.cells import cell_coords
from hybrid.data import Grid, check_covariance
from hybrid.errors import DataError
from hybrid.models import inverse_range_bearing
from hybrid.validation import Interval, Rule, check_fields, param

__all__ = [
    "ObsModelOptions",
    "ObservationModels",
    "observed_symbols",
    "observation_models_fast",
    "observation_models_faithful",
    "a1_cell_size",
    "model_error_bound",
    "near_field_excess",
]

Array = NDArray[np.float64]
Geometry = Literal["block", "column"]

_JITTER = 1e-7          # covariance regulariser: (1e-7 cell)^2 on the diagonal
_Z_MAX = 8.0            # heading quadrature range, standard units (tail mass 1e-15)
_CHUNK_NODES = 1 << 18  # lattice nodes evaluated per chunk (bounds memory to ~50 MB)
GEOMETRIES = ("column", "block")


@dataclass(frozen=True)
class ObsModelOptions:
    """How :func:`observation_models_fast` / :func:`observation_models_faithful` compute ``A``.

    Attributes
    ----------
    geometry : {"column", "block"}
        ``"column"`` (default): each candidate column uses its own cell centre
        (``D (E+2)^2`` ``Psi`` evaluations per component and heading kernel; the whole
        block rotates about the vehicle with the heading error). ``"block"``: one
        geometry per component (the candidates' centroid) and the Toeplitz lattice,
        ``(2E+1)^2`` evaluations; accurate only while the heading spread across the
        block (``sd(eps) * w`` cells) and the range variation across it are small
        (see the module docstring for the stated errors).
    heading_kernels : int or "auto"
        Number of Gaussian kernels the heading error is split into (one error Gaussian
        each, :func:`_n_kernels`); ``"auto"`` picks enough for the range and heading
        uncertainty. Counts 2-6 give the same model as 1 (the kernel grid needs at
        least 7 points, :func:`_kernel_grid`).
    max_spread, max_bend : float
        ``"auto"`` keeps each kernel's tangential spread below ``max_spread`` map cells
        and its arc's bend (``2 spread^2 / range``) below ``max_bend`` cells.
    max_kernels : int
        Cap for ``"auto"``.
    quad_nodes : int
        Gauss-Hermite nodes per kernel for the heading moments, ``>= 2``.
    """

    geometry: Geometry = param("column", one_of=GEOMETRIES)
    heading_kernels: int | Literal["auto"] = "auto"
    max_spread: float = param(1.0, interval="(0, inf)")
    max_bend: float = param(0.05, interval="(0, inf)")
    max_kernels: int = param(31, integer=True, interval="[1, inf)")
    quad_nodes: int = param(16, integer=True, interval="[2, inf)")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.heading_kernels != "auto" and not _POSITIVE_INT.holds(self.heading_kernels):
            raise ValueError(f"ObsModelOptions.heading_kernels must be a positive integer or "
                             f"'auto', got {self.heading_kernels!r}")


_POSITIVE_INT = Rule(integer=True, interval=Interval.parse("[1, inf)"))


@dataclass(frozen=True, eq=False)
class ObservationModels:
    """Belief-averaged observation models of ``n`` components (eq. 8).

    Attributes
    ----------
    A : ndarray, shape (n, D + 1, D)
        ``A[k, i, j] = P(qhat_k = i | q_k = j)``; row ``D`` is "other". Valid
        columns sum to one (to 1e-12); padded rows and columns are zero.
    valid : ndarray of bool, shape (n, D)
        Which candidate positions are real cells.
    """

    A: Array
    valid: NDArray[np.bool_]

    @property
    def n_states(self) -> int:
        """Padded state count ``D``; the "other" symbol is ``D``."""
        return int(self.valid.shape[1])

    def diagonal(self) -> Array:
        """``A[k, j, j]`` for every component and state, shape (n, D); 0 where padded."""
        d = self.n_states
        return self.A[:, np.arange(d), np.arange(d)]


# ----------------------------------------------------------------------------- symbols
def observed_symbols(map_grid: Grid, world_T_body: ArrayLike, z: ArrayLike,
                     candidates: ArrayLike) -> NDArray[np.int64]:
    """Observed symbol of each component: candidate position of the projected cell, or D.

    The measurement is projected from the pose estimate with
    :func:`hybrid.models.inverse_range_bearing` (design 2.4).

    Parameters
    ----------
    map_grid : Grid
    world_T_body : array_like, shape (3,)
        The pose estimate ``mu = (x, y, phi)``.
    z : array_like, shape (n, 2)
        ``(range, bearing)``, bearing in the body frame.
    candidates : array_like of int64, shape (n, D)
        Flat map cells, ``-1`` padding.

    Returns
    -------
    ndarray of int64, shape (n,)
        In ``0..D``; ``D`` is "other" (off the candidate set or off the grid).
    """
    cand = np.asarray(candidates, dtype=np.int64)
    cell = map_grid.cell_index(inverse_range_bearing(world_T_body, z))
    hit = (cand == cell[:, None]) & (cand >= 0)
    return np.where(hit.any(axis=1), np.argmax(hit, axis=1), cand.shape[1]).astype(np.int64)


# ----------------------------------------------------------------------------- validation
def _check_inputs(map_grid: Grid, world_T_body: ArrayLike, pose_cov: ArrayLike,
                  candidates: ArrayLike, z_cov: ArrayLike, step: int | None,
                  landmark_ids: ArrayLike | None):
    mu = np.asarray(world_T_body, dtype=float)
    if mu.shape != (3,) or not np.all(np.isfinite(mu)):
        raise DataError(f"pose mean must be finite with shape (3,), got {mu}", step=step)
    P = check_covariance(np.asarray(pose_cov, dtype=float), "pose covariance", step=step)
    if P.shape != (3, 3):
        raise DataError(f"pose covariance must have shape (3, 3), got {P.shape}", step=step)
    cand = np.asarray(candidates, dtype=np.int64)
    if cand.ndim != 2 or cand.shape[1] < 1:
        raise DataError(f"candidates must have shape (n, D), got {cand.shape}", step=step)
    n = cand.shape[0]
    ids = None if landmark_ids is None else np.asarray(landmark_ids)
    if np.any((cand < -1) | (cand >= map_grid.n_cells)):
        i = int(np.argmax(np.any((cand < -1) | (cand >= map_grid.n_cells), axis=1)))
        raise DataError("candidate cell index out of range", step=step,
                        landmark=None if ids is None else int(ids[i]))
    zc = np.asarray(z_cov, dtype=float)
    if zc.shape != (n, 2, 2):
        raise DataError(f"z_cov must have shape ({n}, 2, 2), got {zc.shape}", step=step)
    if n:
        a, b, c = zc[:, 0, 0], zc[:, 1, 1], 0.5 * (zc[:, 0, 1] + zc[:, 1, 0])
        bad = ~(np.isfinite(zc).all(axis=(1, 2)) & (a > 0) & (b > 0) & (a * b - c * c > 0)
                & np.isclose(zc[:, 0, 1], zc[:, 1, 0]))
        if bad.any():
            i = int(np.argmax(bad))
            raise DataError(f"measurement covariance is not symmetric positive definite: "
                            f"{zc[i].tolist()}", step=step,
                            landmark=None if ids is None else int(ids[i]))
    return mu, P, cand, zc


# ----------------------------------------------------------------------------- heading slabs
@functools.lru_cache(maxsize=64)
def _kernel_nodes(n_kernels: int, n_quad: int) -> tuple[Array, Array, Array]:
    """Heading-kernel layout and Gauss-Hermite quadrature (standard normal), cached.

    Returns
    -------
    idx : ndarray, shape (M,)
        Kernel indices centred on zero, ``m - (M - 1) / 2``.
    z, w : ndarray, shape (Q,)
        Probabilists' Gauss-Hermite nodes and weights (``sum w = 1``).
        All three arrays are read-only (shared between calls).
    """
    z, w = np.polynomial.hermite_e.hermegauss(n_quad)
    return _frozen(np.arange(n_kernels) - 0.5 * (n_kernels - 1)), _frozen(z), \
        _frozen(w / w.sum())


def _frozen(a: ArrayLike) -> Array:
    out = np.asarray(a, dtype=np.float64)  # no copy: the rules are float64 already
    out.flags.writeable = False
    return out


#: 3 x 3 Gauss-Legendre rule on the unit square [-1/2, 1/2]^2 of :func:`_direction_moments`:
#: node offsets (9, 2) in half-cells times ``(wx, wy)`` and weights (9,), read-only.
_LEG3_X, _LEG3_W = (_frozen(a) for a in np.polynomial.legendre.leggauss(3))
_LEG3_GX, _LEG3_GY = (_frozen(a.ravel()) for a in np.meshgrid(0.5 * _LEG3_X, 0.5 * _LEG3_X,
                                                               indexing="ij"))
_LEG3_WW = _frozen((np.outer(_LEG3_W, _LEG3_W) / 4.0).ravel())


def _kernel_grid(sd: Array, n_kernels: int) -> tuple[Array, Array]:
    """Kernel standard deviation ``tau`` and grid spacing for ``M`` kernels covering ``N(0, sd^2)``.

    ``eps = a + b`` with ``b ~ N(0, tau^2)`` kept inside each kernel and
    ``a ~ N(0, sd^2 - tau^2)`` discretised on a uniform grid of ``M`` points
    over ``+-4 sd_a`` (weights ``N(a_m; 0, sd_a^2)``, renormalised). The
    Riemann sum of the Gaussian integrand (width ``s_p = tau sd_a / sd``) with
    spacing ``1.5 s_p`` reproduces ``N(0, sd^2)`` to a relative ripple of
    ``exp(-2 pi^2 / 1.5^2) = 1.5e-4`` (Poisson summation), which fixes
    ``tau = 16 sd / (3 (M - 1))``; below 7 kernels ``tau = sd`` (one kernel).

    Returns
    -------
    tau, spacing : ndarray, shape of ``sd``
    """
    if n_kernels == 1:
        return sd, np.zeros(np.shape(sd))
    tau = np.minimum(sd, 16.0 * sd / (3.0 * (n_kernels - 1)))
    sd_a = np.sqrt(np.maximum(sd * sd - tau * tau, 0.0))
    return tau, 8.0 * sd_a / (n_kernels - 1)


def _direction_moments(r: Array, wx: float, wy: float) -> tuple[Array, Array]:
    """Mean and second moment of the unit vector ``(r + xi) / |r + xi|``, ``xi`` uniform
    in a ``wx x wy`` cell (3 x 3 Gauss-Legendre), shape (..., 2) and (..., 2, 2).

    The range noise acts along this direction; near the vehicle it varies
    across the landmark's cell and its second moment is no longer rank one.
    Compiled per unit when :data:`hybrid.bivariate.KERNEL` ``== "numba"``.
    """
    if bivariate.KERNEL == "numba":
        lead = r.shape[:-1]
        rf = np.ascontiguousarray(r, dtype=float).reshape(-1, 2)
        eu = np.empty(rf.shape)
        euu = np.empty(rf.shape + (2,))
        _direction_moments_nb(rf, wx * _LEG3_GX, wy * _LEG3_GY, _LEG3_WW, eu, euu)
        return eu.reshape(lead + (2,)), euu.reshape(lead + (2, 2))
    ww = _LEG3_WW
    pts = r[..., None, :] + np.stack([wx * _LEG3_GX, wy * _LEG3_GY], -1)  # (..., 9, 2)
    u = _unit(pts)
    eu = np.einsum("q,...qi->...i", ww, u)
    euu = np.einsum("q,...qi,...qj->...ij", ww, u, u)
    return eu, euu


def _direction_moments_loop(r, gx, gy, ww, eu, euu):  # pragma: no cover - compiled
    """Per-unit loop of :func:`_direction_moments` (``r`` flattened to (U, 2))."""
    for u in range(r.shape[0]):
        e0 = e1 = s00 = s01 = s11 = 0.0
        for j in range(ww.size):
            p0 = r[u, 0] + gx[j]
            p1 = r[u, 1] + gy[j]
            nrm = math.hypot(p0, p1)
            if nrm > 0:
                p0 /= nrm
                p1 /= nrm
            else:
                p0, p1 = 1.0, 0.0
            w = ww[j]
            e0 += w * p0
            e1 += w * p1
            s00 += w * p0 * p0
            s01 += w * p0 * p1
            s11 += w * p1 * p1
        eu[u, 0] = e0
        eu[u, 1] = e1
        euu[u, 0, 0] = s00
        euu[u, 0, 1] = euu[u, 1, 0] = s01
        euu[u, 1, 1] = s11


_INT64_MAX = np.iinfo(np.int64).max


def _broadcast(a: NDArray[Any], shape: tuple[int, ...]) -> NDArray[Any]:
    """``np.broadcast_to(a, shape)``, skipped for an array of that shape already."""
    if isinstance(a, np.ndarray) and a.shape == shape:
        return a
    return np.broadcast_to(a, shape)


def _error_moments(v: Array, nhat: Array, d: Array, V: Array, m_phi: Array, v_phi: Array,
                   c_dphi: Array, zc: Array, box: Array, kernels: tuple[Array, Array, Array],
                   nn: Array | None = None) -> tuple[Array, Array, Array]:
    """Mean and covariance of ``e = p - l`` per heading kernel (module docstring).

    Parameters (all broadcast over leading unit dims ``...``)
    ----------
    v : (..., 2)      landmark reference minus the estimate, ``c - mu_xy``.
    nhat : (..., 2)   mean direction of the range noise.
    d : (..., 2)      mean of ``delta = x_xy - mu_xy``.
    V : (..., 2, 2)   covariance of ``delta``.
    m_phi : (...)     mean of ``phi - mu_phi``.
    v_phi : (...)     variance of ``phi - mu_phi``.
    c_dphi : (..., 2) ``Cov(delta, phi)``.
    zc : (..., 2, 2)  sensor noise covariance of ``(n_r, n_beta)``.
    box : (2,)        ``(w_x^2, w_y^2) / 12`` (landmark offset inside its cell).
    kernels : (M,), (Q,), (Q,)  kernel layout and quadrature (:func:`_kernel_nodes`).
    nn : (..., 2, 2)  second moment of the range-noise direction (default
                      ``nhat nhat^T``).

    Returns
    -------
    mean : (..., M, 2), cov : (..., M, 2, 2), weight : (..., M)
        One Gaussian per heading kernel ``eps ~ N(mu_eps + c_m, tau^2)``
        (:func:`_kernel_grid`); ``(delta, n_r)`` given ``eps`` by exact regression.

    With :data:`hybrid.bivariate.KERNEL` ``== "numba"`` the same formulas run as a
    compiled loop per unit, the second moments accumulated about the mean (two
    passes) instead of as ``E[x^2] - E[x]^2``.
    """
    lead = np.broadcast_shapes(v.shape[:-1], nhat.shape[:-1], d.shape[:-1], V.shape[:-2],
                               np.shape(m_phi), np.shape(v_phi), c_dphi.shape[:-1],
                               zc.shape[:-2])
    if bivariate.KERNEL == "numba":  # broadcasts while flattening to the unit axis
        return _error_moments_compiled(lead, v, nhat, d, V, m_phi, v_phi, c_dphi, zc, box,
                                       kernels, nn)
    v = _broadcast(v, lead + (2,))
    nhat = _broadcast(nhat, lead + (2,))
    d = _broadcast(d, lead + (2,))
    V = _broadcast(V, lead + (2, 2))
    m_phi = _broadcast(m_phi, lead)
    v_phi = _broadcast(v_phi, lead)
    c_dphi = _broadcast(c_dphi, lead + (2,))
    zc = _broadcast(zc, lead + (2, 2))
    mu_e = -m_phi                                             # eps = n_beta - dphi
    var_e = zc[..., 1, 1] + v_phi
    sd_e = np.sqrt(var_e)
    # w = (delta_x, delta_y, n_r); its covariance with eps and its own covariance.
    s_we = np.concatenate([-c_dphi, zc[..., 0, 1, None]], axis=-1)          # (..., 3)
    S_ww = np.zeros(lead + (3, 3))
    S_ww[..., :2, :2] = V
    S_ww[..., 2, 2] = zc[..., 0, 0]
    S_cond = S_ww - s_we[..., :, None] * s_we[..., None, :] / var_e[..., None, None]
    gain = s_we / var_e[..., None]                                           # (..., 3)
    # y = v + L w with L = [-I, nhat]; y | eps = mu_y0 + b_y (eps - mu_e) + N(0, S_y).
    L = np.zeros(lead + (2, 3))
    L[..., 0, 0] = L[..., 1, 1] = -1.0
    L[..., :, 2] = nhat
    mu_y0 = v - d
    b_y = np.einsum("...ij,...j->...i", L, gain)
    S_y = np.einsum("...ij,...jk,...lk->...il", L, S_cond, L)
    if nn is not None:
        S_y = S_y + S_cond[..., 2, 2, None, None] * (
            nn - nhat[..., :, None] * nhat[..., None, :])
    # Kernels over eps, each integrated by Gauss-Hermite: nodes (..., M, Q).
    idx, zq, wq = kernels
    M = idx.size
    tau, spacing = _kernel_grid(sd_e, M)
    off = spacing[..., None] * idx                                           # (..., M)
    var_a = np.maximum(var_e - tau * tau, 0.0)[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        kw = np.where(var_a > 0, np.exp(-0.5 * off ** 2 / np.where(var_a > 0, var_a, 1.0)),
                      1.0)
    kw = kw / kw.sum(axis=-1, keepdims=True)
    t = off[..., None] + tau[..., None, None] * zq                           # eps - mu_e
    eps = mu_e[..., None, None] + t
    c, s = np.cos(eps), np.sin(eps)
    my = mu_y0[..., None, None, :] + b_y[..., None, None, :] * t[..., None]  # (..., G, Q, 2)
    rx = c * my[..., 0] - s * my[..., 1]
    ry = s * my[..., 0] + c * my[..., 1]
    Ex = (rx * wq).sum(-1)
    Ey = (ry * wq).sum(-1)
    # E[R S_y R^T] entries, with S_y broadcast over (G, Q).
    sxx = S_y[..., 0, 0][..., None, None]
    syy = S_y[..., 1, 1][..., None, None]
    sxy = S_y[..., 0, 1][..., None, None]
    cc, ss, cs = c * c, s * s, c * s
    r_xx = cc * sxx - 2 * cs * sxy + ss * syy
    r_yy = ss * sxx + 2 * cs * sxy + cc * syy
    r_xy = cs * (sxx - syy) + (cc - ss) * sxy
    # Rotation of the in-cell offset: (R - I) diag(box) (R - I)^T.
    cm = c - 1.0
    b_xx = cm * cm * box[0] + ss * box[1]
    b_yy = ss * box[0] + cm * cm * box[1]
    b_xy = cm * s * (box[0] - box[1])
    Mxx = ((r_xx + rx * rx + b_xx) * wq).sum(-1) - Ex * Ex
    Myy = ((r_yy + ry * ry + b_yy) * wq).sum(-1) - Ey * Ey
    Mxy = ((r_xy + rx * ry + b_xy) * wq).sum(-1) - Ex * Ey
    mean = np.stack([Ex - v[..., 0, None], Ey - v[..., 1, None]], axis=-1)
    cov = np.stack([np.stack([Mxx, Mxy], -1), np.stack([Mxy, Myy], -1)], -2)
    return mean, cov, kw


def _error_moments_compiled(lead: tuple[int, ...], v: Array, nhat: Array, d: Array, V: Array,
                            m_phi: Array, v_phi: Array, c_dphi: Array, zc: Array, box: Array,
                            kernels: tuple[Array, Array, Array], nn: Array | None
                            ) -> tuple[Array, Array, Array]:
    """:func:`_error_moments` through the compiled loop (same formulas, per unit)."""
    idx, zq, wq = kernels
    M = idx.size
    U = math.prod(lead)

    def flat(a: ArrayLike, tail: tuple[int, ...]) -> Array:
        """``a`` broadcast to ``lead + tail``, as a contiguous float (U, *tail) array."""
        if isinstance(a, np.ndarray) and a.shape == lead + tail:
            return np.ascontiguousarray(a, dtype=float).reshape((U,) + tail)
        out = np.empty((U,) + tail)
        out.reshape(lead + tail)[...] = a
        return out

    nn_f = flat(nn if nn is not None else 0.0, (2, 2))
    mean = np.empty((U, M, 2))
    cov = np.empty((U, M, 2, 2))
    kw = np.empty((U, M))
    _error_moments_nb(flat(v, (2,)), flat(nhat, (2,)), flat(d, (2,)), flat(V, (2, 2)),
                      flat(m_phi, ()), flat(v_phi, ()), flat(c_dphi, (2,)), flat(zc, (2, 2)),
                      np.asarray(box, dtype=float), np.asarray(idx, dtype=float),
                      np.asarray(zq, dtype=float), np.asarray(wq, dtype=float), nn_f,
                      nn is not None, mean, cov, kw)
    return (mean.reshape(lead + (M, 2)), cov.reshape(lead + (M, 2, 2)),
            kw.reshape(lead + (M,)))


def _error_moments_loop(v, nhat, d, V, m_phi, v_phi, c_dphi, zc, box, idx, zq, wq, nn,
                        use_nn, mean, cov, kw):  # pragma: no cover - compiled
    """Per-unit loop of :func:`_error_moments` (arrays flattened to a unit axis)."""
    U = v.shape[0]
    M = idx.size
    Q = zq.size
    rxs = np.empty(Q)
    rys = np.empty(Q)
    cts = np.empty(Q)
    sts = np.empty(Q)
    for u in range(U):
        mu_e = -m_phi[u]
        var_e = zc[u, 1, 1] + v_phi[u]
        sd_e = math.sqrt(var_e)
        s0, s1, s2 = -c_dphi[u, 0], -c_dphi[u, 1], zc[u, 0, 1]
        # S_cond = S_ww - s_we s_we^T / var_e (3 x 3, symmetric)
        c00 = V[u, 0, 0] - s0 * s0 / var_e
        c01 = V[u, 0, 1] - s0 * s1 / var_e
        c11 = V[u, 1, 1] - s1 * s1 / var_e
        c02 = 0.0 - s0 * s2 / var_e
        c12 = 0.0 - s1 * s2 / var_e
        c20 = 0.0 - s2 * s0 / var_e
        c21 = 0.0 - s2 * s1 / var_e
        c22 = zc[u, 0, 0] - s2 * s2 / var_e
        g0, g1, g2 = s0 / var_e, s1 / var_e, s2 / var_e
        n0, n1 = nhat[u, 0], nhat[u, 1]
        # L = [[-1, 0, n0], [0, -1, n1]]; S_y = L S_cond L^T, b_y = L gain
        m0 = v[u, 0] - d[u, 0]
        m1 = v[u, 1] - d[u, 1]
        b0 = -g0 + n0 * g2
        b1 = -g1 + n1 * g2
        t00 = -c00 + n0 * c20
        t01 = -c01 + n0 * c21
        t02 = -c02 + n0 * c22
        t11 = -c11 + n1 * c21
        t12 = -c12 + n1 * c22
        sxx = -t00 + t02 * n0
        sxy = -t01 + t02 * n1
        syy = -t11 + t12 * n1
        if use_nn:
            sxx += c22 * (nn[u, 0, 0] - n0 * n0)
            sxy += c22 * (nn[u, 0, 1] - n0 * n1)
            syy += c22 * (nn[u, 1, 1] - n1 * n1)
        # heading kernels (_kernel_grid)
        if M == 1:
            tau = sd_e
            spacing = 0.0
        else:
            tau = min(sd_e, 16.0 * sd_e / (3.0 * (M - 1)))
            spacing = 8.0 * math.sqrt(max(sd_e * sd_e - tau * tau, 0.0)) / (M - 1)
        var_a = max(var_e - tau * tau, 0.0)
        for j in range(Q):  # rotation by tau z_j, shared by the kernels (angle addition)
            cts[j] = math.cos(tau * zq[j])
            sts[j] = math.sin(tau * zq[j])
        ksum = 0.0
        for m in range(M):
            off = spacing * idx[m]
            ca = math.cos(mu_e + off)
            sa = math.sin(mu_e + off)
            wm = math.exp(-0.5 * off * off / var_a) if var_a > 0 else 1.0
            kw[u, m] = wm
            ksum += wm
            # Two passes: the rotated means, then central second moments (no E[x^2] - E[x]^2
            # cancellation when the error is tiny against the range).
            Ex = 0.0
            Ey = 0.0
            Sxx = 0.0
            Syy = 0.0
            Sxy = 0.0
            for j in range(Q):
                t = off + tau * zq[j]
                c = ca * cts[j] - sa * sts[j]        # cos(mu_e + t)
                s = sa * cts[j] + ca * sts[j]        # sin(mu_e + t)
                my0 = m0 + b0 * t
                my1 = m1 + b1 * t
                rx = c * my0 - s * my1
                ry = s * my0 + c * my1
                rxs[j] = rx
                rys[j] = ry
                cc, ss, cs = c * c, s * s, c * s
                cm = c - 1.0
                w = wq[j]
                Ex += rx * w
                Ey += ry * w
                Sxx += (cc * sxx - 2 * cs * sxy + ss * syy + cm * cm * box[0] + ss * box[1]) * w
                Syy += (ss * sxx + 2 * cs * sxy + cc * syy + ss * box[0] + cm * cm * box[1]) * w
                Sxy += (cs * (sxx - syy) + (cc - ss) * sxy + cm * s * (box[0] - box[1])) * w
            for j in range(Q):
                w = wq[j]
                ex = rxs[j] - Ex
                ey = rys[j] - Ey
                Sxx += ex * ex * w
                Syy += ey * ey * w
                Sxy += ex * ey * w
            mean[u, m, 0] = Ex - v[u, 0]
            mean[u, m, 1] = Ey - v[u, 1]
            cov[u, m, 0, 0] = Sxx
            cov[u, m, 1, 1] = Syy
            cov[u, m, 0, 1] = cov[u, m, 1, 0] = Sxy
        for m in range(M):
            kw[u, m] /= ksum


if bivariate.numba_available():
    _error_moments_nb = bivariate.jit(_error_moments_loop)
    _direction_moments_nb = bivariate.jit(_direction_moments_loop)


# ----------------------------------------------------------------------------- lattice
def _std_params(C: Array, jitter2: float) -> tuple[Array, Array, Array, Array]:
    cxx = C[..., 0, 0] + jitter2
    cyy = C[..., 1, 1] + jitter2
    cxy = C[..., 0, 1]
    sx, sy = np.sqrt(cxx), np.sqrt(cyy)
    r = np.clip(cxy / (sx * sy), -1.0 + 1e-15, 1.0 - 1e-15)
    q = np.sqrt((1.0 - r) * (1.0 + r))
    return sx, sy, r, q


def _probs_block(mean: Array, cov: Array, ex: int, ey: int, wx: float, wy: float,
                 jitter2: float) -> Array:
    """Offset probabilities of a shared-geometry unit, shape (..., 2ey-1, 2ex-1).

    Entry ``[oy + ey - 1, ox + ex - 1]`` is ``P(p in cell c + (ox, oy) | l in cell c)``.
    """
    lead = mean.shape[:-1]
    mean, cov = mean.reshape(-1, 2), cov.reshape(-1, 2, 2)
    sx, sy, r, q = _std_params(cov, jitter2)
    X = (np.arange(-ex, ex + 1) * wx)[None, :]
    Y = (np.arange(-ey, ey + 1) * wy)[None, :]
    P = cell_probs(X, Y, mean[:, 0], mean[:, 1], sx, sy, r, q, wx, wy)
    return P.reshape(lead + P.shape[1:])


def _probs_column(mean: Array, cov: Array, rx: NDArray[np.int64], ry: NDArray[np.int64],
                  ex: int, ey: int, wx: float, wy: float, jitter2: float) -> Array:
    """Row probabilities of per-column units, shape (..., ey, ex).

    ``mean``/``cov`` have shape (..., 2) / (..., 2, 2) with the column axis last
    among ``...``; ``rx, ry`` (broadcast to ``...``) are the column's cell
    coordinates inside the bounding box. Entry ``[by, bx]`` is the probability
    of landing in the box cell ``(bx, by)``.
    """
    lead = mean.shape[:-1]
    rx = _broadcast(rx, lead).reshape(-1)
    ry = _broadcast(ry, lead).reshape(-1)
    mean, cov = mean.reshape(-1, 2), cov.reshape(-1, 2, 2)
    sx, sy, r, q = _std_params(cov, jitter2)
    X = ((np.arange(ex + 2) - 1)[None, :] - rx[:, None]) * wx               # (U, ex+2)
    Y = ((np.arange(ey + 2) - 1)[None, :] - ry[:, None]) * wy               # (U, ey+2)
    P = cell_probs(X, Y, mean[:, 0], mean[:, 1], sx, sy, r, q, wx, wy)
    return P.reshape(lead + P.shape[1:])


# ----------------------------------------------------------------------------- assembly
@dataclass(frozen=True)
class _Layout:
    """Candidate geometry of a batch: bounding-box coordinates and extents."""

    valid: NDArray[np.bool_]
    rx: NDArray[np.int64]     # (n, D) column within the component's bounding box (0 if pad)
    ry: NDArray[np.int64]
    ex: int                   # batch-maximum box extent in cells
    ey: int
    centres: Array            # (n, D, 2) cell centres (0 where padded)
    centroid: Array           # (n, 2) centroid of the valid candidates


def _layout(map_grid: Grid, cand: NDArray[np.int64]) -> _Layout:
    valid = cand >= 0
    # column and row indices stacked, (2, n, D): one array operation for both axes
    ij = np.stack(cell_coords(map_grid, cand, check_input=False))
    has = valid.any(axis=1)
    lo = np.where(valid, ij, _INT64_MAX).min(axis=2)                  # (2, n)
    lo = np.where(has, lo, 0)
    rr = np.where(valid, ij - lo[..., None], 0)                          # (2, n, D)
    ex, ey = (int(e) + 1 for e in rr.max(axis=(1, 2), initial=0))
    wx, wy = map_grid.cell_size
    origin = np.array([map_grid.x_min, map_grid.y_min])[:, None, None]
    w = np.array([wx, wy])[:, None, None]
    centres = np.ascontiguousarray(np.moveaxis(origin + (ij + 0.5) * w, 0, -1))  # (n, D, 2)
    centres = np.where(valid[..., None], centres, 0.0)
    cnt = np.maximum(valid.sum(axis=1), 1)[:, None]
    centroid = centres.sum(axis=1) / cnt
    return _Layout(valid, rr[0], rr[1], ex, ey, centres, centroid)


def _unit(v: Array) -> Array:
    nrm = np.sqrt((v * v).sum(axis=-1, keepdims=True))     # = np.linalg.norm, same bits
    return np.where(nrm > 0, v / np.where(nrm > 0, nrm, 1.0), np.array([1.0, 0.0]))


def _finish(P_rows: Array, lay: _Layout) -> ObservationModels:
    """Build ``A`` from ``P_rows[k, i, j]`` (rows/cols = candidate positions), add "other"."""
    n, D = lay.valid.shape
    vv = lay.valid[:, :, None] & lay.valid[:, None, :]
    P = np.where(vv, P_rows, 0.0)
    col = P.sum(axis=1)                                        # (n, D)
    over = col > 1.0
    if over.any():                                             # round-off only (~1e-13)
        P = P / np.where(over, col, 1.0)[:, None, :]
        col = np.minimum(col, 1.0)
    A = np.zeros((n, D + 1, D))
    A[:, :D, :] = P
    A[:, D, :] = np.where(lay.valid, 1.0 - col, 0.0)
    return ObservationModels(A=A, valid=lay.valid.copy())


def _gather_block(Pb: Array, lay: _Layout) -> Array:
    """``P_rows[k, i, j] = Pb[k, ry_i - ry_j + ey - 1, rx_i - rx_j + ex - 1]``."""
    n = Pb.shape[0]
    oy = lay.ry[:, :, None] - lay.ry[:, None, :] + lay.ey - 1
    ox = lay.rx[:, :, None] - lay.rx[:, None, :] + lay.ex - 1
    return Pb[np.arange(n)[:, None, None], oy, ox]


def _gather_column(Pc: Array, lay: _Layout) -> Array:
    """``P_rows[k, i, j] = Pc[k, j, ry_i, rx_i]``."""
    n, D = lay.valid.shape
    k = np.arange(n)[:, None, None]
    j = np.arange(D)[None, None, :]
    return Pc[k, j, lay.ry[:, :, None], lay.rx[:, :, None]]


def _chunks(n: int, per_item: int) -> list[slice]:
    size = max(1, _CHUNK_NODES // max(per_item, 1))
    return [slice(a, min(a + size, n)) for a in range(0, n, size)]


def _n_kernels(heading_kernels: int | Literal["auto"], ratio: float, max_kernels: int) -> int:
    """Resolve ``heading_kernels``.

    ``"auto"``: the fewest (odd) kernels such that every kernel's tangential
    spread ``tau * reach`` is at most the allowed spread (``ratio`` is the
    batch's largest ``sd(eps) * reach / allowed``, see :func:`_kernel_ratio`);
    1 when ``ratio <= 1``; at most ``max_kernels``.
    """
    if heading_kernels != "auto":
        return int(heading_kernels)
    if ratio <= 1.0:
        return 1
    m = max(7, 1 + int(np.ceil(16.0 * ratio / 3.0)))      # tau = 16 sd / (3 (M - 1))
    m += 1 - m % 2
    return int(min(m, max_kernels))


def _kernel_ratio(reach: Array, var_eps: Array, max_spread: float, max_bend: float) -> float:
    """Largest ``sd(eps) * reach / allowed`` over a batch (all lengths in cells).

    A kernel of tangential spread ``s`` bends by ``~2 s^2 / reach`` over its
    +-2 sd (the arc's radial sagitta); the allowed spread is
    ``min(max_spread, sqrt(max_bend * reach / 2))``.
    """
    reach = np.maximum(reach, 1e-12)
    allowed = np.minimum(max_spread, np.sqrt(0.5 * max_bend * reach))
    return float(np.max(np.sqrt(var_eps) * reach / allowed, initial=0.0))


def _common(map_grid: Grid, world_T_body: ArrayLike, pose_cov: ArrayLike, candidates: ArrayLike,
            z_cov: ArrayLike, options: ObsModelOptions | None, check_input: bool,
            step: int | None, landmark_ids: ArrayLike | None):
    if options is None:
        options = ObsModelOptions()
    if check_input:
        if not isinstance(options, ObsModelOptions):
            raise TypeError(f"options must be an ObsModelOptions, got {type(options).__name__}")
        mu, P, cand, zc = _check_inputs(map_grid, world_T_body, pose_cov, candidates, z_cov, step,
                                        landmark_ids)
    else:
        mu, P, cand, zc = world_T_body, pose_cov, candidates, z_cov
    lay = _layout(map_grid, cand)
    wx, wy = map_grid.cell_size
    box = np.array([wx * wx, wy * wy]) / 12.0          # the uniform cell's covariance
    jit2 = (_JITTER * min(wx, wy)) ** 2
    return options, mu, P, cand, zc, lay, wx, wy, box, jit2


def _reach_cells(lay: _Layout, mu: Array, wx: float, wy: float) -> Array:
    """Distance from the estimate to each component's farthest candidate, in cells (n,)."""
    e = lay.centres - mu[:2]
    d = np.sqrt((e * e).sum(axis=-1))                        # = np.linalg.norm, same bits
    return np.where(lay.valid, d, 0.0).max(axis=1) / min(wx, wy)


def observation_models_fast(map_grid: Grid, world_T_body: ArrayLike, pose_cov: ArrayLike,
                            candidates: ArrayLike, z_cov: ArrayLike,
                            options: ObsModelOptions | None = None, *, check_input: bool = True,
                            step: int | None = None,
                            landmark_ids: ArrayLike | None = None) -> ObservationModels:
    """``A^(k)`` with the pose belief folded into one Gaussian (fast version).

    Parameters
    ----------
    map_grid : Grid
        The map grid the candidates index.
    world_T_body : array_like, shape (3,)
        EKF pose mean ``(x, y, phi)``.
    pose_cov : array_like, shape (3, 3)
        EKF pose covariance (symmetric PSD); its position block, heading
        variance and position-heading covariance all enter.
    candidates : array_like of int64, shape (n, D)
        Candidate cells per component, ``-1`` padding.
    z_cov : array_like, shape (n, 2, 2)
        Range-bearing noise covariance per component (positive definite).
    options : ObsModelOptions, optional
        Geometry and heading-kernel settings (default ``ObsModelOptions()``).
    check_input : bool
        Validate the inputs (default). ``False`` is the trusted path of a caller that
        has validated them already (:class:`hybrid.frontend.DiscreteFrontEnd`): float
        arrays of the shapes above, ``pose_cov`` symmetric PSD, ``candidates`` in
        ``-1..n_cells-1``, ``z_cov`` symmetric positive definite.
    step : int, optional
        Step index for error messages.
    landmark_ids : array_like, shape (n,), optional
        Ids for error messages.

    Returns
    -------
    ObservationModels
        ``A`` of shape (n, D + 1, D); see the module docstring for padding.
    """
    opt, mu, P, cand, zc, lay, wx, wy, box, jit2 = _common(
        map_grid, world_T_body, pose_cov, candidates, z_cov, options, check_input, step,
        landmark_ids)
    geometry, quad_nodes = opt.geometry, opt.quad_nodes
    n, D = cand.shape
    if n == 0:
        return ObservationModels(np.zeros((0, D + 1, D)), lay.valid)
    V, c_dphi, v_phi = P[:2, :2], P[:2, 2], P[2, 2]
    G = _n_kernels(opt.heading_kernels,
                   _kernel_ratio(_reach_cells(lay, mu, wx, wy), zc[:, 1, 1] + v_phi,
                                 opt.max_spread, opt.max_bend), opt.max_kernels)
    kern = _kernel_nodes(G, quad_nodes)
    if geometry == "block":
        v = lay.centroid - mu[:2]                                  # (n, 2)
        mean, cov, kw = _error_moments(v, _unit(v), np.zeros(2), V, np.zeros(()), v_phi,
                                       c_dphi, zc, box, kern)      # (n, G, ...)
        Pb = np.empty((n, 2 * lay.ey - 1, 2 * lay.ex - 1))
        per = G * (2 * lay.ex + 1) * (2 * lay.ey + 1)
        for sl in _chunks(n, per):
            pr = _probs_block(mean[sl], cov[sl], lay.ex, lay.ey, wx, wy, jit2)
            Pb[sl] = np.einsum("cg,cgyx->cyx", kw[sl], pr)
        return _finish(_gather_block(Pb, lay), lay)
    v = lay.centres - mu[:2]                                       # (n, D, 2)
    eu, euu = _direction_moments(v, wx, wy)
    Pc = np.empty((n, D, lay.ey, lay.ex))
    per = D * G * (lay.ex + 2) * (lay.ey + 2)
    for sl in _chunks(n, per):
        mean, cov, kw = _error_moments(v[sl], eu[sl], np.zeros(2), V, np.zeros(()), v_phi,
                                       c_dphi, zc[sl, None], box, kern, euu[sl])  # (c, D, G)
        pr = _probs_column(mean, cov, lay.rx[sl, :, None], lay.ry[sl, :, None],
                           lay.ex, lay.ey, wx, wy, jit2)               # (c, D, G, ey, ex)
        Pc[sl] = np.einsum("cdg,cdgyx->cdyx", kw, pr)
    return _finish(_gather_column(Pc, lay), lay)


def observation_models_faithful(map_grid: Grid, world_T_body: ArrayLike, pose_cov: ArrayLike,
                                belief: PoseBelief, candidates: ArrayLike, z_cov: ArrayLike,
                                options: ObsModelOptions | None = None, *,
                                check_input: bool = True, step: int | None = None,
                                landmark_ids: ArrayLike | None = None) -> ObservationModels:
    """``A^(k) = sum_s b_t(s) p(i | j, s)`` over the pruned pose cells (eq. 8, faithful).

    Parameters
    ----------
    map_grid, world_T_body, pose_cov, candidates, z_cov, options, check_input, step, landmark_ids
        As in :func:`observation_models_fast` (with ``check_input``, also that the
        belief has retained mass).
    belief : PoseBelief
        The pose belief of ``N(world_T_body[:2], pose_cov[:2, :2])`` on its pose
        grid (:func:`hybrid.belief.pose_belief`); its masses, renormalised
        over the retained cells, are the weights ``b_t(s)``. Cost is linear in
        the number of retained cells: prune with ``min_mass``.

    Returns
    -------
    ObservationModels
    """
    opt, mu, P, cand, zc, lay, wx, wy, box, jit2 = _common(
        map_grid, world_T_body, pose_cov, candidates, z_cov, options, check_input, step,
        landmark_ids)
    if check_input and (belief.mass.size == 0 or not belief.total > 0):
        raise DataError("pose belief has no retained mass", step=step)
    geometry, quad_nodes = opt.geometry, opt.quad_nodes
    n, D = cand.shape
    if n == 0:
        return ObservationModels(np.zeros((0, D + 1, D)), lay.valid)
    # Vehicle inside pose cell s: exact truncated moments of the belief (PD: tiny jitter).
    pg = belief.grid
    Pxy = P[:2, :2] + (_JITTER * min(pg.cell_size)) ** 2 * np.eye(2)
    _, xbar, Vs = cell_moments(mu[:2], Pxy, pg, belief.cells)        # (S, 2), (S, 2, 2)
    b = belief.mass / belief.mass.sum()                               # (S,)
    ds = xbar - mu[:2]
    # Heading given position: phi | xy ~ N(mu_phi + K delta, P_phi|xy).
    K = np.linalg.solve(Pxy, P[:2, 2])                                # (2,)
    v_cond = max(P[2, 2] - P[:2, 2] @ K, 0.0)
    m_phi = ds @ K                                                    # (S,)
    c_dphi = Vs @ K                                                   # (S, 2)
    v_phi = v_cond + np.einsum("i,sij,j->s", K, Vs, K)                # (S,)
    S = b.size
    var_eps = zc[:, 1, 1] + float(np.max(v_phi + m_phi ** 2))
    G = _n_kernels(opt.heading_kernels, _kernel_ratio(_reach_cells(lay, mu, wx, wy), var_eps,
                                                      opt.max_spread, opt.max_bend),
                   opt.max_kernels)
    kern = _kernel_nodes(G, quad_nodes)
    if geometry == "block":
        v = lay.centroid - mu[:2]                                     # (n, 2)
        Pb = np.zeros((n, 2 * lay.ey - 1, 2 * lay.ex - 1))
        per = S * G * (2 * lay.ex + 1) * (2 * lay.ey + 1)
        for sl in _chunks(n, per):
            vk = v[sl, None, :]                                       # (c, 1, 2)
            mean, cov, kw = _error_moments(vk, _unit(vk - ds), ds, Vs, m_phi, v_phi, c_dphi,
                                           zc[sl, None], box, kern)  # (c, S, G, ...)
            pr = _probs_block(mean, cov, lay.ex, lay.ey, wx, wy, jit2)
            Pb[sl] = np.einsum("s,csg,csgyx->cyx", b, kw, pr)
        return _finish(_gather_block(Pb, lay), lay)
    v = lay.centres - mu[:2]                                          # (n, D, 2)
    Pc = np.zeros((n, D, lay.ey, lay.ex))
    per = S * D * G * (lay.ex + 2) * (lay.ey + 2)
    dsx = ds[None, :, None, :]                                        # (1, S, 1, 2)
    for sl in _chunks(n, per):
        vk = v[sl, None, :, :]                                        # (c, 1, D, 2)
        eu, euu = _direction_moments(vk - dsx, wx, wy)                # (c, S, D, ...)
        mean, cov, kw = _error_moments(vk, eu, dsx, Vs[None, :, None], m_phi[None, :, None],
                                       v_phi[None, :, None], c_dphi[None, :, None],
                                       zc[sl, None, None], box, kern, euu)
        pr = _probs_column(mean, cov, lay.rx[sl, None, :, None], lay.ry[sl, None, :, None],
                           lay.ex, lay.ey, wx, wy, jit2)             # (c, S, D, G, ey, ex)
        Pc[sl] = np.einsum("s,csdg,csdgyx->cdyx", b, kw, pr)
    return _finish(_gather_column(Pc, lay), lay)


# ----------------------------------------------------------------------------- A1 and cell size
def a1_cell_size(range_: float, z_cov: ArrayLike, pose_cov: ArrayLike | None = None, *,
                 target: float = 0.6, rtol: float = 1e-6) -> float:
    """Smallest square map cell for which assumption A1 holds at a given range.

    A1 (the reliable-sensor gate, design 2.7) needs every diagonal entry
    ``A[j, j] = P(qhat = j | q = j)`` of eq. 8's model above 0.5. For a landmark
    uniform in a cell of side ``w`` at distance ``range_`` from the pose estimate,
    ``A[j, j]`` grows monotonically with ``w`` (the error ``e = p - l`` is fixed while
    the cell grows); this returns the ``w`` at which the smaller of the two values
    for the landmark along a cell axis (bearing 0) and along a diagonal (bearing
    pi/4) equals ``target``, computed with :func:`observation_models_fast` (the
    same model the gate inspects), by bisection in ``log w`` to relative ``rtol``.

    Parameters
    ----------
    range_ : float
        Typical range (world units), ``> 0``.
    z_cov : array_like, shape (2, 2)
        Range-bearing noise covariance (m^2, rad^2).
    pose_cov : array_like, shape (3, 3), optional
        Pose covariance of the estimate (default: exact pose).
    target : float
        Diagonal to reach, in ``(0.5, 1)`` (0.6: A1 with a 0.1 margin).
    rtol : float
        Relative tolerance of the returned size.

    Returns
    -------
    float
        Cell side ``w`` (world units).
    """
    if not range_ > 0 or not np.isfinite(range_):
        raise ValueError(f"range_ must be positive and finite, got {range_}")
    if not 0.5 < target < 1.0:
        raise ValueError(f"target must be in (0.5, 1), got {target}")
    zc = np.asarray(z_cov, dtype=float).reshape(2, 2)
    P = np.zeros((3, 3)) if pose_cov is None else np.asarray(pose_cov, dtype=float)
    ang = np.array([0.0, 0.25 * np.pi])

    def diag(w: float) -> float:
        out = 1.0
        for a in ang:  # two one-cell problems (a Python loop of length 2, not a hot path)
            c = range_ * np.array([np.cos(a), np.sin(a)])
            g = Grid(c[0] - 0.5 * w, c[1] - 0.5 * w, c[0] + 0.5 * w, c[1] + 0.5 * w, 1, 1)
            m = observation_models_fast(g, np.zeros(3), P, np.zeros((1, 1), dtype=np.int64),
                                        zc[None])
            out = min(out, float(m.A[0, 0, 0]))
        return out

    # scale of the projected-point error: bracket around it
    s = float(np.sqrt(zc[0, 0] + range_ ** 2 * (zc[1, 1] + P[2, 2]) + P[0, 0] + P[1, 1]))
    lo, hi = 0.05 * s, 4.0 * s
    while diag(hi) < target:
        lo, hi = hi, 2.0 * hi
    while diag(lo) >= target:
        lo, hi = 0.5 * lo, lo
    while hi / lo - 1.0 > rtol:
        mid = np.sqrt(lo * hi)
        if diag(mid) >= target:
            hi = mid
        else:
            lo = mid
    return float(hi)


def model_error_bound(dist_cells: ArrayLike, range_sd_cells: ArrayLike) -> NDArray[np.float64]:
    """Stated bound on ``|A - A_true|`` per entry, as a function of distance (both versions).

    ``0.008 + near_field_excess(dist_cells, range_sd_cells)``: the far-field accuracy
    of the module docstring (0.008, heading sd up to 0.2 rad) plus
    :func:`near_field_excess`, the error of the Gaussian approximation when the
    vehicle is inside or next to the candidate block.

    Parameters
    ----------
    dist_cells : array_like
        Distance from the pose estimate to the candidate block's rectangle, in map
        cells (0 when the estimate is inside the block).
    range_sd_cells : array_like
        Range-noise standard deviation in map cells.

    Returns
    -------
    ndarray
        The bound, broadcast shape.
    """
    return 0.008 + near_field_excess(dist_cells, range_sd_cells)


def near_field_excess(dist_cells: ArrayLike, range_sd_cells: ArrayLike) -> NDArray[np.float64]:
    """Extra model error near the vehicle: ``0.2 s^1.2 / (1 + d)^1.5``.

    ``d``: distance (cells) from the estimate to the candidate block, ``s``: range-noise
    sd in cells. Why: near the vehicle the range noise acts along a direction that
    sweeps across the landmark's cell (all directions when the vehicle is in it), so
    the projected point's error is a ring-like, far from Gaussian distribution, which
    both versions moment-match by one Gaussian per heading kernel.

    Measured (largest entry error against a 2e5-draw Monte Carlo of the generative
    process per column, standard error <= 0.0011; 3 x 3 and 5 x 5 blocks; heading sd
    0.02 rad; ``tests/test_obsmodel.py::test_near_field_bound``)::

        s \\ d      0 (inside)  0.4     1.4     2.4-2.5   3.5
        0.1        0.008       0.006   0.003   0.003     0.002
        0.2        0.024       0.015   0.008   0.005     0.003
        0.6        0.104       0.042   0.023   0.019     0.010

    (``s = 0.2`` is the paper's 0.1 m range noise on 0.5 m cells.) The bound holds
    every row with a margin; the gate adds this excess to its threshold
    (:class:`hybrid.frontend.DiscretisationConfig` ``near_field_margin``).
    """
    d = np.maximum(np.asarray(dist_cells, dtype=float), 0.0)
    s = np.maximum(np.asarray(range_sd_cells, dtype=float), 0.0)
    return 0.2 * s ** 1.2 / (1.0 + d) ** 1.5
