"""Euclidean projection onto the probability simplex and simplex-constrained least squares.

Both are batched over leading dimensions and support ragged problems: a boolean
``mask`` marks the valid entries of each row (components with fewer than ``D``
states padded to ``D``); entries outside the mask are zero on output and are
ignored on input.

* :func:`project_simplex` is the operator ``Pi`` of the paper's estimator E2
  (eq. 13, design 2.6): the sort-based O(D log D) algorithm
  (Held, Wolfe & Crowder 1974; Duchi et al. 2008).
* :func:`simplex_lstsq` solves ``argmin_{p in simplex} ||A p - b||_2``, the
  estimator E1's problem (eq. 10), to a stated tolerance on a certified
  optimality measure (the Frank-Wolfe duality gap), with accelerated projected
  gradient (FISTA with adaptive restart, step ``1/L``, ``L >= ||A^T A||_2`` per
  problem, a cheap upper bound) and a primal active-set refinement that solves the
  KKT system exactly on a working set, vectorised over problems.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["LstsqInfo", "project_simplex", "project_simplex_trusted", "simplex_lstsq",
           "frank_wolfe_gap"]


def _check_mask(mask: ArrayLike | None, shape: tuple[int, ...]) -> NDArray[np.bool_]:
    if mask is None:
        return np.ones(shape, dtype=bool)
    m = np.asarray(mask)
    if m.dtype != np.bool_:
        raise ValueError(f"mask must be boolean, got dtype {m.dtype}")
    try:
        m = np.broadcast_to(m, shape)
    except ValueError:
        raise ValueError(f"mask of shape {m.shape} does not broadcast to {shape}") from None
    return m


def project_simplex_trusted(v: NDArray[np.float64], mask: NDArray[np.bool_],
                            counts: NDArray[np.intp]) -> NDArray[np.float64]:
    """:func:`project_simplex` without input checks, for callers that guarantee them.

    Parameters
    ----------
    v : ndarray, shape (..., d)
        Finite on ``mask``.
    mask : ndarray of bool, shape (..., d)
        Entries that belong to each row's simplex.
    counts : ndarray of intp, shape (...)
        ``mask.sum(-1)``, each ``>= 1``.

    Returns
    -------
    ndarray, shape (..., d)
        The Euclidean projection of each row onto ``{p >= 0, sum p = 1, p = 0 off mask}``.
    """
    d = v.shape[-1]
    key = np.where(mask, v, -np.inf)
    u = np.sort(key, axis=-1)[..., ::-1]  # descending; masked entries (-inf) last
    valid_sorted = np.arange(d) < counts[..., None]
    css = np.cumsum(np.where(valid_sorted, u, 0.0), axis=-1)
    j = np.arange(1, d + 1, dtype=float)
    # rho = max{j : u_j - (css_j - 1) / j > 0}; the set is a prefix and contains j = 1.
    cond = valid_sorted & (j * u > css - 1.0)
    rho = d - np.argmax(cond[..., ::-1], axis=-1)
    theta = (np.take_along_axis(css, (rho - 1)[..., None], axis=-1) - 1.0) / rho[..., None]
    return np.maximum(key - theta, 0.0)  # -inf on masked entries gives 0


def project_simplex(v: ArrayLike, mask: ArrayLike | None = None) -> NDArray[np.float64]:
    """Euclidean projection onto the probability simplex, row by row.

    Parameters
    ----------
    v : array_like, shape (..., D)
        Points to project; must be finite on the masked entries.
    mask : array_like of bool, shape broadcastable to (..., D), optional
        Valid entries of each row (default: all). Every row needs at least one.

    Returns
    -------
    p : ndarray, shape (..., D)
        ``argmin_{p >= 0, sum p = 1, p = 0 off mask} ||p - v||_2``; zeros off the mask.

    Raises
    ------
    ValueError
        Non-finite valid entries, a row with no valid entry, or a bad mask.
    """
    v = np.asarray(v, dtype=float)
    if v.ndim < 1 or v.shape[-1] == 0:
        raise ValueError(f"expected an array of shape (..., D) with D >= 1, got {v.shape}")
    m = _check_mask(mask, v.shape)
    counts = m.sum(axis=-1)
    if np.any(counts == 0):
        raise ValueError("every row needs at least one valid (masked-in) entry")
    if not np.all(np.isfinite(v) | ~m):
        raise ValueError("v must be finite on the valid entries")
    return project_simplex_trusted(v, m, counts)


def frank_wolfe_gap(grad: NDArray[np.float64], p: NDArray[np.float64],
                    mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Frank-Wolfe duality gap ``sum_i p_i (g_i - min_j g_j)`` of a feasible ``p``.

    For a convex ``f`` with gradient ``g`` at a point ``p`` of the simplex, the gap
    bounds ``f(p) - min_simplex f`` from above and is zero exactly at the minimisers
    (it is the KKT complementarity residual: ``g_i = lambda`` where ``p_i > 0``,
    ``g_i >= lambda`` elsewhere, ``lambda = min g``).

    Parameters
    ----------
    grad, p : ndarray, shape (..., D)
    mask : ndarray of bool, shape (..., D)

    Returns
    -------
    gap : ndarray, shape (...)
    """
    gmin = np.min(np.where(mask, grad, np.inf), axis=-1, keepdims=True)
    return np.sum(np.where(mask, p * (grad - gmin), 0.0), axis=-1)


@dataclass(frozen=True)
class LstsqInfo:
    """Per-problem convergence report of :func:`simplex_lstsq`.

    Attributes
    ----------
    iterations : ndarray of int, shape (n,)
        Accelerated-gradient iterations run on the problem before it met the tolerance
        (or ``max_iter``).
    gap : ndarray, shape (n,)
        Frank-Wolfe duality gap at the returned point: a certified upper bound on
        ``f(P) - f*`` with ``f(p) = 0.5 ||A p - b||^2``.
    kkt_residual : ndarray, shape (n,)
        Projected-gradient residual ``L ||P - Pi(P - grad / L)||_2`` (zero exactly at the
        optimum), reported for information.
    objective : ndarray, shape (n,)
        ``0.5 ||A P - b||^2`` at the returned point.
    converged : ndarray of bool, shape (n,)
        ``gap <= tol``.
    tol : float
        The tolerance the gap was held to.
    """

    iterations: NDArray[np.int64]
    gap: NDArray[np.float64]
    kkt_residual: NDArray[np.float64]
    objective: NDArray[np.float64]
    converged: NDArray[np.bool_]
    tol: float

    @property
    def all_converged(self) -> bool:
        """True when every problem met the tolerance."""
        return bool(np.all(self.converged))


def _matvec(Q: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.matmul(Q, x[..., None])[..., 0]


def _kkt_solve(Q: NDArray[np.float64], c: NDArray[np.float64], free: NDArray[np.bool_],
               A: NDArray[np.float64], b: NDArray[np.float64], robust: bool
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Minimiser of ``0.5 ||A x - b||^2`` on ``{sum x = 1, x = 0 off free}`` and its multiplier.

    Fast path: the KKT system ``Q_FF x - lambda 1 = c_F, 1'x = 1`` (``Q = A'A``, squared
    condition number) by batched LU. Robust path (or when some system is exactly
    singular): eliminate the constraint, ``x = e_r + sum_{j in F, j != r} y_j (e_j - e_r)``
    with ``r`` the first free index, and take the minimum-norm least-squares ``y`` from
    the pseudo-inverse of ``A (e_j - e_r)`` (the condition number of ``A``, not of ``Q``).
    The problem is always consistent because the objective is bounded below.
    """
    n, d = free.shape
    if not robust:
        K = np.zeros((n, d + 1, d + 1))
        K[:, :d, :d] = np.where(free[:, :, None] & free[:, None, :], Q, 0.0)
        idx = np.arange(d)
        K[:, idx, idx] += ~free
        K[:, :d, d] = -free.astype(float)
        K[:, d, :d] = free
        rhs = np.zeros((n, d + 1, 1))
        rhs[:, :d, 0] = np.where(free, c, 0.0)
        rhs[:, d, 0] = 1.0
        try:
            sol = np.linalg.solve(K, rhs)[..., 0]
            return np.where(free, sol[:, :d], 0.0), sol[:, d]
        except np.linalg.LinAlgError:
            pass
    rows = np.arange(n)
    r = np.argmax(free, axis=-1)
    a_r = A[rows, :, r]  # (n, m)
    others = free.copy()
    others[rows, r] = False
    M = np.where(others[:, None, :], A - a_r[:, :, None], 0.0)
    y = np.matmul(np.linalg.pinv(M), (b - a_r)[..., None])[..., 0]
    x = np.where(others, y, 0.0)
    x[rows, r] = 1.0 - x.sum(axis=-1)
    g = np.matmul(Q, x[..., None])[..., 0] - c
    lam = np.sum(np.where(free, g, 0.0), axis=-1) / free.sum(axis=-1)
    return x, lam


def _active_set(Q: NDArray[np.float64], c: NDArray[np.float64], A: NDArray[np.float64],
                b: NDArray[np.float64], p: NDArray[np.float64], mask: NDArray[np.bool_],
                max_steps: int, robust: bool) -> NDArray[np.float64]:
    """Primal active-set refinement (Nocedal & Wright, Alg. 16.3) started at a feasible ``p``.

    Each step solves the equality-constrained problem on the working set (the support of
    ``p``); an infeasible solution is approached until the first coordinate hits zero,
    which leaves the working set; a feasible one whose multipliers show a descent
    direction adds the most violating coordinate. Every iterate stays feasible. The
    caller accepts the result only if its certified gap is smaller. ``robust`` selects
    the KKT solver (see :func:`_kkt_solve`).
    """
    p = p.copy()
    free = mask & (p > 0.0)
    act = np.arange(p.shape[0])
    for _ in range(max_steps):
        if act.size == 0:
            break
        Qa, ca, pa, fa, ma = Q[act], c[act], p[act], free[act], mask[act]
        x, lam = _kkt_solve(Qa, ca, fa, A[act], b[act], robust)
        ok = np.all(np.isfinite(x), axis=-1) & np.isfinite(lam)
        x = np.where(ok[:, None], x, pa)
        neg = fa & (x < 0.0)
        infeas = np.any(neg, axis=-1)
        # infeasible: step towards x until the first free coordinate reaches zero
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(neg, pa / (pa - x), np.inf)
        alpha = np.minimum(ratio.min(axis=-1), 1.0)
        step = pa + alpha[:, None] * (x - pa)
        block = neg & (ratio <= alpha[:, None])
        step = np.where(block | ~fa, 0.0, np.maximum(step, 0.0))
        # feasible: take x, then look for a coordinate whose multiplier shows descent
        g = np.matmul(Qa, x[..., None])[..., 0] - ca
        scale = 1e-13 * (1.0 + np.max(np.abs(np.where(ma, g, 0.0)), axis=-1))
        viol = np.where(ma & ~fa, g - lam[:, None], np.inf)
        j = np.argmin(viol, axis=-1)
        add = viol[np.arange(act.size), j] < -scale
        new_p = np.where(infeas[:, None], step, np.maximum(x, 0.0))
        new_p /= new_p.sum(axis=-1, keepdims=True)
        new_f = np.where(infeas[:, None], new_p > 0.0, fa)
        new_f[np.arange(act.size), j] |= add & ~infeas
        p[act], free[act] = new_p, new_f
        cont = ok & (infeas | add)
        act = act[cont]
    return p


def simplex_lstsq(A: ArrayLike, b: ArrayLike, mask: ArrayLike | None = None, *,
                  tol: float = 1e-10, max_iter: int = 5000, polish_every: int = 25,
                  active_set: bool = True) -> tuple[NDArray[np.float64], LstsqInfo]:
    """Simplex-constrained least squares ``argmin_{p in simplex} ||A p - b||_2``, batched.

    This is estimator E1's problem (paper eq. 10). Each problem is solved until the
    Frank-Wolfe duality gap of ``f(p) = 0.5 ||A p - b||^2`` (a certified bound on
    ``f(P) - f*``) is at most ``tol``: FISTA with gradient-based adaptive restart and
    step ``1 / L``, ``L >= lambda_max(A^T A)`` (Gershgorin / trace bound), started from
    the uniform distribution on the valid entries, and every ``polish_every``
    iterations a primal active-set refinement that solves the KKT system exactly on a
    working set (accepted only if its gap is smaller). Problems are independent: a
    problem's result does not depend on the others in the batch (except that an
    exactly singular KKT system anywhere in the batch sends the whole batch's
    refinement to the robust solver, which changes results only within the tolerance).
    Problems that miss the tolerance within ``max_iter`` iterations are returned with
    their best iterate and flagged in ``info.converged``.

    Parameters
    ----------
    A : array_like, shape (n, m, D)
        Design matrices; columns off the mask are ignored.
    b : array_like, shape (n, m)
        Targets.
    mask : array_like of bool, shape (n, D), optional
        Valid unknowns per problem (ragged problems padded to ``D``); default all.
    tol : float
        Tolerance on the duality gap, in units of ``0.5 ||A p - b||^2``.
    max_iter : int
        Iteration budget per problem.
    polish_every : int
        Accelerated-gradient iterations between active-set refinements (and gap checks).
    active_set : bool
        Run the active-set refinement (default); off, the solver is plain FISTA.

    Returns
    -------
    P : ndarray, shape (n, D)
        Solutions, on the simplex over the valid entries, zero elsewhere.
    info : LstsqInfo
        Per-problem iterations, gap, KKT residual, objective and converged flag.

    Raises
    ------
    ValueError
        Shapes that do not match, non-finite input, a problem with no valid unknown,
        or a non-positive tolerance.
    """
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    if A.ndim != 3:
        raise ValueError(f"A must have shape (n, m, D), got {A.shape}")
    n, m_rows, d = A.shape
    if b.shape != (n, m_rows):
        raise ValueError(f"b must have shape {(n, m_rows)} to match A {A.shape}, got {b.shape}")
    if d == 0:
        raise ValueError("A needs D >= 1 columns")
    if not (tol > 0.0) or int(max_iter) < 0 or int(polish_every) < 1:
        raise ValueError(f"need tol > 0, max_iter >= 0, polish_every >= 1; got {tol}, "
                         f"{max_iter}, {polish_every}")
    mask = _check_mask(mask, (n, d))
    counts = mask.sum(axis=-1)
    if np.any(counts == 0):
        raise ValueError("every problem needs at least one valid unknown")
    A = np.where(mask[:, None, :], A, 0.0)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        raise ValueError("A and b must be finite")

    At = np.swapaxes(A, 1, 2)
    Q = np.matmul(At, A)  # (n, D, D), the Hessian of f
    c = _matvec(At, b)  # (n, D)
    # Lipschitz constant of the gradient: an upper bound of ||A^T A||_2 = lambda_max(Q), the
    # smaller of Gershgorin's row-sum bound and the trace (within a factor 1.4 of
    # lambda_max for column-stochastic models, and cheaper than an eigensolve).
    L = np.minimum(np.abs(Q).sum(axis=-1).max(axis=-1, initial=0.0),
                   np.trace(Q, axis1=1, axis2=2))
    L = np.maximum(L, 1e-300)

    p = np.where(mask, 1.0 / np.maximum(counts, 1)[:, None], 0.0)
    y = p.copy()
    t = np.ones(n)
    iters = np.zeros(n, dtype=np.int64)
    gap = frank_wolfe_gap(_matvec(Q, p) - c, p, mask)
    active = np.flatnonzero(gap > tol)
    done_iter = 0
    while active.size and done_iter < max_iter:
        chunk = min(polish_every, max_iter - done_iter)
        Qa, ca, La, ma, ka = Q[active], c[active], L[active][:, None], mask[active], counts[active]
        pa, ya, ta = p[active], y[active], t[active]
        for _ in range(chunk):
            pn = project_simplex_trusted(ya - (_matvec(Qa, ya) - ca) / La, ma, ka)
            restart = np.sum((ya - pn) * (pn - pa), axis=-1) > 0.0
            tn = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * ta * ta))
            beta = np.where(restart, 0.0, (ta - 1.0) / tn)
            ya = pn + beta[:, None] * (pn - pa)
            ta = np.where(restart, 1.0, tn)
            pa = pn
        done_iter += chunk
        iters[active] += chunk
        ga = frank_wolfe_gap(_matvec(Qa, pa) - ca, pa, ma)
        Aa, ba = A[active], b[active]
        for robust in (False, True) if active_set else ():  # robust only where fast failed
            todo = np.flatnonzero(ga > tol)
            if todo.size == 0:
                break
            pp = _active_set(Qa[todo], ca[todo], Aa[todo], ba[todo], pa[todo], ma[todo],
                             max_steps=2 * d + 2, robust=robust)
            okp = np.all(np.isfinite(pp), axis=-1)
            pp = np.where(okp[:, None], pp, pa[todo])
            gp = frank_wolfe_gap(_matvec(Qa[todo], pp) - ca[todo], pp, ma[todo])
            better = okp & (gp < ga[todo])
            upd = todo[better]
            pa[upd], ya[upd], ta[upd], ga[upd] = pp[better], pp[better], 1.0, gp[better]
        p[active], y[active], t[active], gap[active] = pa, ya, ta, ga
        active = active[ga > tol]

    grad = _matvec(Q, p) - c
    kkt = L * np.linalg.norm(p - project_simplex_trusted(p - grad / L[:, None], mask, counts),
                             axis=-1)
    r = _matvec(A, p) - b
    obj = 0.5 * np.sum(r * r, axis=-1)
    info = LstsqInfo(iterations=iters, gap=gap, kkt_residual=kkt, objective=obj,
                     converged=gap <= tol, tol=float(tol))
    return p, info
