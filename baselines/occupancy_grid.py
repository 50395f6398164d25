"""Bayesian occupancy grids for a binary per-cell environment (design 2.8 baselines).

Two full-Bayesian counterparts of the hybrid's frequentist estimator on a grid of M
cells whose occupancy is observed through a noisy sensor. Both consume, per observed
cell, the *likelihood row* of the symbol that was read,

    ``lik[i] = (p(z_i | free), p(z_i | occupied))``,

i.e. the row ``A^(k)[z, :]`` of the same belief-averaged observation model (eq. 8) that
E1/E2 use, so every method sees the same data and the same sensor model.

:class:`LogOddsGrid`
    The standard static-world occupancy grid: each cell is *one* binary state, fixed over
    time, with posterior log-odds ``l_k = l_0 + sum_t log(p(z_t | occ) / p(z_t | free))``
    (the inverse sensor model of the confusion matrix). It is the exact Bayes posterior
    of a static binary state; when the cell is in fact occupied at random with
    probability ``p*`` in (0, 1) the increments have a non-zero mean drift (unless the two
    symbol frequencies balance exactly), so ``l_k -> +-inf`` and the estimate
    ``P(occupied) = sigmoid(l_k)`` saturates toward 0 or 1 instead of approaching ``p*``.
    Optional clamping ``|l_k| <= l_max`` (as in OctoMap) bounds that, but still does not
    estimate ``p*``.
:class:`PStarGrid`
    The Bayes posterior over a *discretised* ``p*_k``: the model of a stationary random
    environment (each step the cell is occupied independently with probability ``p*_k``),
    so ``p(z | p) = p(z | free) (1 - p) + p(z | occ) p``. ``p`` takes ``G`` values (bin
    centres of ``[0, 1]``, uniform prior); the posterior mean is the estimate. This is
    the full-Bayesian method that *can* recover ``p*``; it costs ``O(G)`` memory and time
    per cell and observation, against ``O(1)`` for E2 (the static binary-state Bayes
    posterior is exactly :class:`LogOddsGrid`, so it is not repeated).

Nothing here does I/O; every update is vectorised over the observed cells.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import expit, logsumexp

from hybrid.errors import DataError

__all__ = ["LogOddsGrid", "PStarGrid", "check_likelihoods"]

_TINY = 1e-300  # likelihoods are floored here before the logarithm (a zero would give inf)
_ROUND = 1e-9  # likelihoods up to 1 + _ROUND (round-off of an averaged model) are clipped to 1


def check_likelihoods(n_cells: int, cells: ArrayLike, lik: ArrayLike, *,
                      step: int | None = None) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Validate one step's observed cells and likelihood rows.

    Parameters
    ----------
    n_cells : int
        M, the number of cells.
    cells : array_like of int, shape (n,)
        Distinct cell indices in ``0 .. M-1``.
    lik : array_like, shape (n, 2)
        ``(p(z | free), p(z | occupied))`` per observed cell; finite, in ``[0, 1]``.

    Returns
    -------
    cells : ndarray of intp, shape (n,)
    lik : ndarray of float64, shape (n, 2)

    Raises
    ------
    DataError
        Naming the step and the first offending cell.
    """
    c = np.asarray(cells)
    if c.ndim != 1 or (c.size and not np.issubdtype(c.dtype, np.integer)):
        raise DataError(f"cells must be a 1-D integer array, got shape {c.shape}, dtype "
                        f"{c.dtype}", step=step)
    L = np.asarray(lik, dtype=float)
    if L.shape != (c.size, 2):
        raise DataError(f"likelihoods must have shape {(c.size, 2)}, got {L.shape}", step=step)
    bad = np.flatnonzero((c < 0) | (c >= n_cells))
    if bad.size:
        raise DataError(f"cell {int(c[bad[0]])} outside 0..{n_cells - 1}", step=step)
    if c.size > 1:
        srt = np.sort(c)
        dup = srt[1:][srt[1:] == srt[:-1]]
        if dup.size:
            raise DataError(f"cell {int(dup[0])} observed more than once in one update",
                            step=step)
    badl = np.flatnonzero(~np.all(np.isfinite(L) & (L >= 0.0) & (L <= 1.0 + _ROUND), axis=1))
    if badl.size:
        i = int(badl[0])
        raise DataError(f"cell {int(c[i])}: likelihoods must be finite and in [0, 1] (up to "
                        f"round-off), got {L[i].tolist()}", step=step)
    return c.astype(np.intp), np.minimum(L, 1.0)


class LogOddsGrid:
    """Static-world log-odds occupancy grid (see the module docstring).

    Parameters
    ----------
    n_cells : int
        M.
    prior : float
        Prior P(occupied) in (0, 1), the same for every cell (default 0.5, ``l_0 = 0``).
    l_max : float
        Clamp ``|l_k| <= l_max`` after each update (default ``inf``: no clamp, the exact
        static-world posterior).
    """

    def __init__(self, n_cells: int, *, prior: float = 0.5, l_max: float = float("inf")
                 ) -> None:
        if int(n_cells) != n_cells or n_cells < 0:
            raise ValueError(f"n_cells must be a non-negative integer, got {n_cells}")
        if not (0.0 < prior < 1.0):
            raise ValueError(f"prior must be in (0, 1), got {prior}")
        if not (l_max > 0.0):
            raise ValueError(f"l_max must be > 0, got {l_max}")
        self.n_cells = int(n_cells)
        self.l0 = float(np.log(prior) - np.log1p(-prior))
        self.l_max = float(l_max)
        self.log_odds = np.full(self.n_cells, self.l0)
        self.n_updates = np.zeros(self.n_cells, dtype=np.int64)

    def update(self, cells: ArrayLike, lik: ArrayLike, *, step: int | None = None) -> None:
        """``l_k += log p(z | occ) - log p(z | free)`` for each observed cell.

        Parameters
        ----------
        cells : array_like of int, shape (n,)
        lik : array_like, shape (n, 2)
            ``(p(z | free), p(z | occupied))`` of the symbol read.
        step : int, optional
            For error messages.
        """
        c, L = check_likelihoods(self.n_cells, cells, lik, step=step)
        if c.size == 0:
            return
        Lf = np.maximum(L, _TINY)
        inc = np.log(Lf[:, 1]) - np.log(Lf[:, 0])
        self.log_odds[c] = np.clip(self.log_odds[c] + inc, -self.l_max, self.l_max)
        self.n_updates[c] += 1

    def probabilities(self) -> NDArray[np.float64]:
        """``P(occupied) = sigmoid(l_k)``, shape (M,)."""
        return expit(self.log_odds)


class PStarGrid:
    """Bayes posterior over a discretised stationary occupancy probability ``p*_k``.

    Parameters
    ----------
    n_cells : int
        M.
    n_bins : int
        ``G >= 2``: ``p`` takes the bin centres ``(i + 1/2) / G``, uniform prior.
    """

    def __init__(self, n_cells: int, *, n_bins: int = 101) -> None:
        if int(n_cells) != n_cells or n_cells < 0:
            raise ValueError(f"n_cells must be a non-negative integer, got {n_cells}")
        if int(n_bins) != n_bins or n_bins < 2:
            raise ValueError(f"n_bins must be an integer >= 2, got {n_bins}")
        self.n_cells = int(n_cells)
        self.p = (np.arange(int(n_bins)) + 0.5) / int(n_bins)
        self.log_post = np.full((self.n_cells, int(n_bins)), -np.log(n_bins))
        self.n_updates = np.zeros(self.n_cells, dtype=np.int64)

    def update(self, cells: ArrayLike, lik: ArrayLike, *, step: int | None = None) -> None:
        """Multiply each observed cell's posterior by ``p(z | p) = lik_free (1 - p) +
        lik_occ p`` and renormalise.

        Parameters
        ----------
        cells : array_like of int, shape (n,)
        lik : array_like, shape (n, 2)
        step : int, optional
        """
        c, L = check_likelihoods(self.n_cells, cells, lik, step=step)
        if c.size == 0:
            return
        pz = L[:, :1] * (1.0 - self.p) + L[:, 1:] * self.p  # (n, G)
        lp = self.log_post[c] + np.log(np.maximum(pz, _TINY))
        self.log_post[c] = lp - logsumexp(lp, axis=1, keepdims=True)
        self.n_updates[c] += 1

    def posterior(self) -> NDArray[np.float64]:
        """Posterior mass on each ``p`` bin, shape (M, G)."""
        return np.exp(self.log_post)

    def mean(self) -> NDArray[np.float64]:
        """Posterior mean of ``p*_k``, shape (M,)."""
        return self.posterior() @ self.p
