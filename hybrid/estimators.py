"""The frequentist part of the hybrid mapper: estimators E1 and E2 (paper eqs. 8-13, A1).

:class:`DiscreteComponentEstimator` estimates the stationary distributions
``p*_k`` of M independent discrete components from noisy symbols, given, for
every observation, the caller's belief-averaged observation model ``A^(k)``
(eq. 8). It knows nothing about landmarks or poses: a mapped landmark (its
candidate cells, with an extra "other" symbol) and a stochastic-environment
cell (occupied / free) are two clients.

Conventions
-----------
* Component ``k`` has ``D_k`` states and ``S_k >= D_k`` symbols, padded to the
  estimator's ``max_states`` / ``max_symbols``. Symbol ``j < D_k`` is the
  report "the component is in state ``j``" (so ``A[j, j]`` is the probability of
  a correct report, the diagonal that the reliable-sensor gate A1 inspects);
  symbols ``D_k .. S_k - 1`` are extra symbols such as "other".
* ``A[s, j] = p(symbol s | state j)``: rows are symbols, columns states; every
  valid column sums to one over the valid symbols. Padding entries are ignored.
* The observation vector is the one-hot ``e_s`` of the observed symbol (eq. 9).
* Initial estimate: uniform over the component's valid states.
* Step sizes ``g_n`` are per component and indexed by ``n``, the number of
  *accepted* updates including the current one: ``g = 1 / n`` (harmonic) or
  ``g = c / (n + n0)^alpha`` (power).

Estimators (design 2.6)
-----------------------
``"E1"`` (eqs. 10-12)
    Running averages ``A_k <- (1-g) A_k + g A^(k)``, ``b_k <- (1-g) b_k + g e_s``;
    the estimate ``argmin_{p in simplex} ||A_k p - b_k||`` is solved (to the
    configured tolerance on the duality gap, see :func:`hybrid.simplex.simplex_lstsq`)
    only when asked for, and cached until the component's next accepted update.
    Memory ``S_max * D_max`` floats per component.
``"E2"``
    Stochastic approximation ``P <- Pi(P + g (b_C - A_CC P))`` on the square block of
    the state symbols (the first ``D_k`` rows): its mean ODE ``dP/dt = A_CC (p* - P)``
    has ``p*`` as equilibrium (Lemma 1, eq. 16), stable when the gate holds.
``"E2_lsq"``
    ``P <- Pi(P + g A^T (b - A P))``, the least-squares gradient form using every
    symbol (for rectangular alphabets; mean ODE ``A^T A (p* - P)``).
``"E2_printed"``
    Eq. 13 exactly as printed, ``P <- Pi((1-g) P + g (b_C - A_CC P))``. Its fixed
    point solves ``(I + A) P = A p*`` (a projected version of it), not ``p*``:
    kept only to show that bias.

Reliable-sensor gate (assumption A1, design 2.7)
------------------------------------------------
When on, component ``k`` is updated only if ``A[j, j] > 0.5 + eps`` for every valid
state ``j``; otherwise the observation is rejected and counted. A model that is
degenerate (non-finite or negative entries, a valid column not summing to one within
``model_tol``, a symbol outside ``0..S_k-1``) is skipped and counted, never applied.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid.errors import DataError
from hybrid.simplex import LstsqInfo, project_simplex_trusted, simplex_lstsq
from hybrid.validation import Interval, Rule, check_fields, check_value, param

__all__ = [
    "ESTIMATORS", "STEP_SIZES", "EstimatorConfig", "UpdateStatus", "ComponentCounters",
    "SolveReport", "SimplexSolverWarning", "DiscreteComponentEstimator", "one_hot",
    "innovation",
]

ESTIMATORS = ("E1", "E2", "E2_printed", "E2_lsq")
STEP_SIZES = ("harmonic", "power")

#: Rules of the power schedule's parameters (checked only for ``step_size="power"``):
#: ``alpha`` in (0.5, 1] so that ``sum g = inf`` and ``sum g^2 < inf``.
_POWER_RULES = {"step_alpha": Rule(interval=Interval.parse("(0.5, 1]")),
                "step_c": Rule(interval=Interval.parse("(0, inf)")),
                "step_n0": Rule(interval=Interval.parse("[0, inf)"))}


class SimplexSolverWarning(UserWarning):
    """E1's simplex least-squares solve missed its tolerance for some components."""


class UpdateStatus(IntEnum):
    """Outcome of one component's observation in :meth:`DiscreteComponentEstimator.update`."""

    ACCEPTED = 0
    REJECTED_GATE = 1  # valid model, but some diagonal entry <= 0.5 + eps (A1)
    SKIPPED_DEGENERATE = 2  # invalid model or symbol; nothing changed


_ACCEPTED, _REJECTED, _DEGENERATE = (int(UpdateStatus.ACCEPTED), int(UpdateStatus.REJECTED_GATE),
                                     int(UpdateStatus.SKIPPED_DEGENERATE))


@dataclass(frozen=True)
class EstimatorConfig:
    """Configuration of :class:`DiscreteComponentEstimator`.

    Parameters
    ----------
    estimator : {"E1", "E2", "E2_printed", "E2_lsq"}
        Which update rule (see the module docstring). Default ``"E1"`` (the paper's
        section 3 uses E1).
    step_size : {"harmonic", "power"}
        ``"harmonic"``: ``g = 1 / n``. ``"power"``: ``g = step_c / (n + step_n0) ** step_alpha``;
        ``n`` counts accepted updates, including the current one.
    step_c : float
        Power schedule gain, ``> 0``; with ``step_n0`` it must keep ``g <= 1`` (checked at n = 1).
    step_n0 : float
        Power schedule offset, ``>= 0``.
    step_alpha : float
        Power schedule exponent in ``(0.5, 1]`` (so that ``sum g = inf``, ``sum g^2 < inf``).
    gate : bool
        Apply the reliable-sensor gate A1 (default on).
    gate_epsilon : float
        The gate's margin ``eps`` in ``[0, 0.5)``: accept only if every valid diagonal
        entry exceeds ``0.5 + eps`` (strictly). Default 0.0, the paper's section 3 test
        ("greater than 50%"); Proposition 1's uniform bound wants ``eps > 0``.
    model_tol : float
        Tolerance for an observation model to count as valid: column sums within
        ``model_tol`` of one, entries ``>= -model_tol`` (tiny negatives are clipped to 0).
    solver_tol : float
        E1 solve tolerance on the Frank-Wolfe duality gap of ``0.5 ||A p - b||^2``.
    solver_max_iter : int
        E1 solve iteration budget per component.
    """

    estimator: str = param("E1", one_of=ESTIMATORS)
    step_size: str = param("harmonic", one_of=STEP_SIZES)
    step_c: float = 1.0
    step_n0: float = 0.0
    step_alpha: float = 1.0
    gate: bool = param(True, boolean=True)
    gate_epsilon: float = param(0.0, interval="[0, 0.5)")
    model_tol: float = param(1e-8, interval="(0, 0.1)")
    solver_tol: float = param(1e-10, interval="(0, inf)")
    solver_max_iter: int = param(5000, integer=True, interval="[1, inf)")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.step_size == "power":
            # The power schedule's parameters matter (and are checked) only when it is used.
            for name, rule in _POWER_RULES.items():
                check_value(type(self).__name__, name, getattr(self, name), rule)
            g1 = self.step_c / (1.0 + self.step_n0) ** self.step_alpha
            if g1 > 1.0:
                raise ValueError(f"the first step size c / (1 + n0)^alpha must be <= 1, got {g1}"
                                 f" (step_c={self.step_c}, step_n0={self.step_n0})")

    def step_sizes(self, n: ArrayLike) -> NDArray[np.float64]:
        """Step sizes for accepted-update counts ``n >= 1``.

        Parameters
        ----------
        n : array_like of int, shape (k,)

        Returns
        -------
        g : ndarray, shape (k,), values in (0, 1]
        """
        n = np.asarray(n, dtype=float)
        if self.step_size == "harmonic":
            return 1.0 / n
        return self.step_c / (n + self.step_n0) ** self.step_alpha


@dataclass(frozen=True)
class ComponentCounters:
    """Per-component update counts (arrays of shape (n,), int64).

    ``accepted`` is also the step-size index: the next accepted update uses ``g_{accepted+1}``;
    it counts since the component's last :meth:`DiscreteComponentEstimator.reset_components`
    (the updates a reset discarded: :meth:`DiscreteComponentEstimator.reset_counts`).
    """

    accepted: NDArray[np.int64]
    rejected: NDArray[np.int64]
    degenerate: NDArray[np.int64]


@dataclass(frozen=True)
class SolveReport:
    """The E1 solve run by the last :meth:`DiscreteComponentEstimator.estimate` that solved.

    ``indices`` (shape (n,)) are the components solved, ``info`` their solver report.
    """

    indices: NDArray[np.intp]
    info: LstsqInfo


def one_hot(symbols: ArrayLike, n_symbols: int) -> NDArray[np.float64]:
    """Observation vectors ``b = e_s`` (paper eq. 9).

    Parameters
    ----------
    symbols : array_like of int, shape (n,)
        Observed symbols in ``0 .. n_symbols - 1``; an out-of-range symbol gives a zero row.
    n_symbols : int

    Returns
    -------
    b : ndarray, shape (n, n_symbols)
    """
    s = np.asarray(symbols)
    return (s[:, None] == np.arange(n_symbols)).astype(float)


def innovation(A: ArrayLike, symbols: ArrayLike, P: ArrayLike) -> NDArray[np.float64]:
    """``b - A P`` for each observation: E2's increment direction (sign-flipped eq. 16).

    By Lemma 1 (eq. 16) its conditional mean is zero at ``P = p*`` when the symbol is
    drawn from the generative process that ``A`` averages.

    Parameters
    ----------
    A : array_like, shape (n, S, D)
        Observation models, ``A[i, s, j] = p(symbol s | state j)``.
    symbols : array_like of int, shape (n,)
    P : array_like, shape (n, D) or (D,)

    Returns
    -------
    r : ndarray, shape (n, S)
    """
    A = np.asarray(A, dtype=float)
    P = np.broadcast_to(np.asarray(P, dtype=float), A.shape[:1] + A.shape[2:])
    return one_hot(symbols, A.shape[1]) - np.matmul(A, P[..., None])[..., 0]


class DiscreteComponentEstimator:
    """E1 / E2 estimators for M independent discrete components (design 2.6-2.8).

    Components are activated lazily with :meth:`add_components`; storage grows
    geometrically, and an :meth:`update` costs O(number observed), independent of the
    number of components. Nothing loops over components in Python.

    Parameters
    ----------
    max_states : int
        ``D_max``, the padded number of states.
    max_symbols : int
        ``S_max >= D_max``, the padded alphabet size.
    config : EstimatorConfig, optional
    """

    def __init__(self, max_states: int, max_symbols: int,
                 config: EstimatorConfig | None = None) -> None:
        if int(max_states) != max_states or max_states < 1:
            raise ValueError(f"max_states must be a positive integer, got {max_states}")
        if int(max_symbols) != max_symbols or max_symbols < max_states:
            raise ValueError(f"max_symbols must be an integer >= max_states={max_states}, got "
                             f"{max_symbols}")
        self.max_states = int(max_states)
        self.max_symbols = int(max_symbols)
        self._arange_states = np.arange(self.max_states)
        self.config = EstimatorConfig() if config is None else config
        if not isinstance(self.config, EstimatorConfig):
            raise ValueError(f"config must be an EstimatorConfig, got {type(config).__name__}")
        self._m = 0
        self._alloc(0)
        self.last_solve: SolveReport | None = None

    # ------------------------------------------------------------------ storage
    @property
    def _is_e1(self) -> bool:
        return self.config.estimator == "E1"

    def _alloc(self, cap: int) -> None:
        d, s = self.max_states, self.max_symbols
        self._cap = cap
        self._n_states = np.zeros(cap, dtype=np.int64)
        self._n_symbols = np.zeros(cap, dtype=np.int64)
        self._P = np.zeros((cap, d))
        self._accepted = np.zeros(cap, dtype=np.int64)
        self._rejected = np.zeros(cap, dtype=np.int64)
        self._degenerate = np.zeros(cap, dtype=np.int64)
        self._resets = np.zeros(cap, dtype=np.int64)  # reset_components calls per component
        self._discarded = np.zeros(cap, dtype=np.int64)  # accepted updates they discarded
        if self._is_e1:
            self._A = np.zeros((cap, s, d))
            self._b = np.zeros((cap, s))
            self._dirty = np.zeros(cap, dtype=bool)
            self._solved_ok = np.ones(cap, dtype=bool)

    def _grow(self, need: int) -> None:
        if need <= self._cap:
            return
        old = {k: v for k, v in vars(self).items()
               if isinstance(v, np.ndarray) and k.startswith("_")}
        m = self._m
        self._alloc(max(need, 2 * self._cap, 16))
        for k, v in old.items():
            getattr(self, k)[:m] = v[:m]

    @property
    def n_components(self) -> int:
        """Number of activated components M."""
        return self._m

    def add_components(self, n_states: ArrayLike, n_symbols: ArrayLike | None = None
                       ) -> NDArray[np.intp]:
        """Activate new components with a uniform initial estimate.

        Parameters
        ----------
        n_states : array_like of int, shape (n,)
            ``D_k`` in ``1 .. max_states``.
        n_symbols : array_like of int, shape (n,), optional
            ``S_k`` in ``D_k .. max_symbols``; default ``D_k`` (square alphabet).

        Returns
        -------
        indices : ndarray of intp, shape (n,)
            The new components' indices (consecutive, starting at the old M).
        """
        d = np.atleast_1d(np.asarray(n_states))
        s = d if n_symbols is None else np.atleast_1d(np.asarray(n_symbols))
        if d.ndim != 1 or s.shape != d.shape:
            raise DataError(f"n_states and n_symbols must be 1-D of equal length, got shapes "
                            f"{d.shape} and {s.shape}")
        if d.size and not (np.issubdtype(d.dtype, np.integer)
                           and np.issubdtype(s.dtype, np.integer)):
            raise DataError(f"n_states / n_symbols must be integers, got {d.dtype} / {s.dtype}")
        bad = np.flatnonzero((d < 1) | (d > self.max_states) | (s < d) | (s > self.max_symbols))
        if bad.size:
            i = int(bad[0])
            raise DataError(f"new component {self._m + i}: need 1 <= n_states <= "
                            f"{self.max_states} and n_states <= n_symbols <= {self.max_symbols}, "
                            f"got n_states={int(d[i])}, n_symbols={int(s[i])}")
        n = d.size
        self._grow(self._m + n)
        sl = slice(self._m, self._m + n)
        self._n_states[sl] = d
        self._n_symbols[sl] = s
        self._P[sl] = np.where(np.arange(self.max_states) < d[:, None], 1.0 / d[:, None], 0.0)
        idx = np.arange(self._m, self._m + n, dtype=np.intp)
        self._m += n
        return idx

    def reset_components(self, indices: ArrayLike, n_states: ArrayLike,
                         n_symbols: ArrayLike | None = None) -> None:
        """Restart components on a new state space (a candidate block that moved).

        Used by ``DiscretisationConfig.block_moves`` (a deviation from the paper): a
        component whose candidate block moves is restarted as if newly activated,
        because its history was accumulated against the old block. Its states now mean
        other cells, and its "other" symbol counts reports that may fall in the new
        block, so neither E1's running averages nor E2's estimate can be carried over
        exactly. Concretely: the accepted count (the step-size index) restarts at 0, so
        the next accepted update has ``g_1`` (1 for the harmonic schedule); E1's
        ``A_k`` and ``b_k`` are zeroed and its cached solve dropped; the estimate is
        uniform over the new ``D_k`` states. The gate-rejected and degenerate counts are
        kept (whole-run counts); the discarded accepted updates are counted
        (:meth:`reset_counts`).

        Parameters
        ----------
        indices : array_like of int, shape (n,)
            Distinct active components.
        n_states : array_like of int, shape (n,)
            New ``D_k`` in ``1 .. max_states``.
        n_symbols : array_like of int, shape (n,), optional
            New ``S_k`` in ``D_k .. max_symbols``; default: unchanged (it must be
            ``>= D_k``).

        Raises
        ------
        DataError
            Inactive or repeated indices, or sizes out of range; nothing changes.
        """
        idx = self._indices(indices, None, unique=True)
        d = np.asarray(n_states)
        if d.shape != idx.shape or (d.size and not np.issubdtype(d.dtype, np.integer)):
            raise DataError(f"n_states must be integers of shape {idx.shape}, got {d.dtype} "
                            f"{d.shape}")
        s = self._n_symbols[idx] if n_symbols is None else np.asarray(n_symbols)
        if s.shape != idx.shape or (s.size and not np.issubdtype(s.dtype, np.integer)):
            raise DataError(f"n_symbols must be integers of shape {idx.shape}, got {s.dtype} "
                            f"{s.shape}")
        bad = np.flatnonzero((d < 1) | (d > self.max_states) | (s < d) | (s > self.max_symbols))
        if bad.size:
            i = int(bad[0])
            raise DataError(f"component {int(idx[i])}: need 1 <= n_states <= {self.max_states} "
                            f"and n_states <= n_symbols <= {self.max_symbols}, got "
                            f"n_states={int(d[i])}, n_symbols={int(s[i])}")
        if idx.size == 0:
            return
        self._n_states[idx] = d
        self._n_symbols[idx] = s
        self._P[idx] = np.where(self._arange_states < d[:, None], 1.0 / d[:, None], 0.0)
        self._discarded[idx] += self._accepted[idx]
        self._resets[idx] += 1
        self._accepted[idx] = 0
        if self._is_e1:
            self._A[idx] = 0.0
            self._b[idx] = 0.0
            self._dirty[idx] = False
            self._solved_ok[idx] = True

    def reset_counts(self, indices: ArrayLike | None = None
                     ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Per component: how many times :meth:`reset_components` restarted it, and the
        accepted updates those restarts discarded (not in :meth:`counters`' ``accepted``).
        """
        idx = self._indices(indices, None, unique=False)
        return self._resets[idx].copy(), self._discarded[idx].copy()

    # ------------------------------------------------------------------ checks
    def _indices(self, indices: ArrayLike | None, step: int | None, *, unique: bool
                 ) -> NDArray[np.intp]:
        if indices is None:
            return np.arange(self._m, dtype=np.intp)
        idx = np.asarray(indices)
        if idx.ndim != 1:
            raise DataError(f"component indices must be 1-D, got shape {idx.shape}", step=step)
        if idx.size == 0:
            return idx.astype(np.intp)
        if not np.issubdtype(idx.dtype, np.integer):
            raise DataError(f"component indices must be integers, got dtype {idx.dtype}",
                            step=step)
        bad = np.flatnonzero((idx < 0) | (idx >= self._m))
        if bad.size:
            raise DataError(f"component {int(idx[bad[0]])} is not active (M = {self._m})",
                            step=step)
        idx = idx.astype(np.intp)
        if unique and idx.size > 1:
            srt = np.sort(idx)
            dup = srt[1:][srt[1:] == srt[:-1]]
            if dup.size:
                raise DataError(f"component {int(dup[0])} observed more than once in one update",
                                step=step)
        return idx

    def _state_mask(self, idx: NDArray[np.intp]) -> NDArray[np.bool_]:
        return np.arange(self.max_states) < self._n_states[idx][:, None]

    def _check_update(self, indices: ArrayLike, models: ArrayLike, symbols: ArrayLike,
                      step: int | None, gate_margin: ArrayLike | None
                      ) -> tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.integer]]:
        """:meth:`update`'s input checks; returns the indices, models and symbols as arrays."""
        idx = self._indices(indices, step, unique=True)
        n, d, s = idx.size, self.max_states, self.max_symbols
        try:
            A = np.asarray(models, dtype=float)
        except (TypeError, ValueError) as exc:
            raise DataError(f"observation models are not numeric: {exc}", step=step) from None
        if A.shape != (n, s, d):
            raise DataError(f"observation models must have shape {(n, s, d)} for {n} components, "
                            f"got {A.shape}", step=step)
        sym = np.asarray(symbols)
        if sym.shape != (n,):
            raise DataError(f"symbols must have shape {(n,)}, got {sym.shape}", step=step)
        if n and not np.issubdtype(sym.dtype, np.integer):
            raise DataError(f"symbols must be integers, got dtype {sym.dtype}", step=step)
        if gate_margin is not None:
            gm = np.asarray(gate_margin, dtype=float)
            if gm.shape != (n,) or not np.all(np.isfinite(gm)) or np.any(gm < 0):
                raise DataError(f"gate_margin must be finite, non-negative, shape {(n,)}",
                                step=step)
        return idx, A, sym

    # ------------------------------------------------------------------ update
    def update(self, indices: ArrayLike, models: ArrayLike, symbols: ArrayLike, *,
               step: int | None = None, gate_margin: ArrayLike | None = None,
               check_input: bool = True) -> NDArray[np.int8]:
        """Apply one step's observations (eqs. 11-12 for E1, eq. 13 / its SA form for E2).

        Parameters
        ----------
        indices : array_like of int, shape (n,)
            Distinct active components observed at this step.
        models : array_like, shape (n, max_symbols, max_states)
            Belief-averaged observation models ``A^(k)`` (eq. 8), ``[i, s, j] = p(s | j)``.
        symbols : array_like of int, shape (n,)
            Observed symbols ``qhat`` (eq. 9).
        step : int, optional
            Step number, used in error messages only.
        gate_margin : array_like, shape (n,), optional
            Extra per-observation margin of the gate (a stated bound on the model's own
            error, :func:`hybrid.obsmodel.near_field_excess`): accept only if every
            valid diagonal entry exceeds ``0.5 + gate_epsilon + gate_margin``.
        check_input : bool
            Validate indices, shapes, dtypes and ``gate_margin`` (default). ``False`` is
            the trusted path of a caller that guarantees them
            (:class:`hybrid.mapper.HybridMapper`). Degenerate models are detected and
            skipped either way: that is part of the update, not input validation.

        Returns
        -------
        status : ndarray of int8, shape (n,)
            :class:`UpdateStatus` per observation.

        Raises
        ------
        DataError
            Inactive or repeated indices, or arrays of the wrong shape or dtype; the
            estimator is left unchanged. Degenerate models do not raise (they are skipped).
        """
        if check_input:
            idx, A, sym = self._check_update(indices, models, symbols, step, gate_margin)
        else:
            idx = np.asarray(indices, dtype=np.intp)
            A, sym = np.asarray(models, dtype=float), np.asarray(symbols)
        n, d, s = idx.size, self.max_states, self.max_symbols
        if n == 0:
            return np.zeros(0, dtype=np.int8)
        cfg = self.config
        dk, sk = self._n_states[idx], self._n_symbols[idx]
        ar_d = self._arange_states
        smask = ar_d < dk[:, None]  # (n, D)
        if dk.min() < d or sk.min() < s:  # ragged: padding is ignored
            ymask = np.arange(s) < sk[:, None]  # (n, S)
            A = np.where(ymask[:, :, None] & smask[:, None, :], A, 0.0)
        amin = np.minimum.reduce(A, axis=(1, 2))  # NaN / inf propagate
        amax = np.maximum.reduce(A, axis=(1, 2))
        finite = np.isfinite(amin) & np.isfinite(amax)
        if not finite.all():
            A = np.where(finite[:, None, None], A, 0.0)
            amin = np.where(finite, amin, 0.0)
        nonneg = amin >= -cfg.model_tol
        if amin.min() < 0.0:
            A = np.maximum(A, 0.0)  # tiny negatives (rounding) clipped; larger ones flagged
        cols = ((np.abs(A.sum(axis=1) - 1.0) <= cfg.model_tol) | ~smask).all(axis=1)
        sym_ok = (sym >= 0) & (sym < sk)
        valid = finite & nonneg & cols & sym_ok
        diag = A[:, ar_d, ar_d]  # (n, D); S_max >= D_max
        if cfg.gate:
            thr: float | NDArray[np.float64] = 0.5 + cfg.gate_epsilon
            if gate_margin is not None:
                thr = thr + np.asarray(gate_margin, dtype=float)[:, None]
            gate_ok = ((diag > thr) | ~smask).all(axis=1)
        else:
            gate_ok = np.ones(n, dtype=bool)
        all_valid, all_gated = bool(valid.all()), bool(gate_ok.all())
        status = np.full(n, _ACCEPTED, dtype=np.int8)

        # --- mutation starts here; nothing below raises on data
        if all_valid and all_gated:  # the usual case: every observation accepted
            accept, ia = None, idx
        else:
            accept = valid & gate_ok
            status[~gate_ok] = _REJECTED
            status[~valid] = _DEGENERATE
            self._degenerate[idx[~valid]] += 1
            self._rejected[idx[valid & ~gate_ok]] += 1
            ia = idx[accept]
            if ia.size == 0:
                return status
        cnt = self._accepted[ia] + 1
        self._accepted[ia] = cnt
        g = cfg.step_sizes(cnt)
        if accept is None or accept.all():
            Aa, sa, ma = A, sym, smask
        else:
            Aa, sa, ma = A[accept], sym[accept], smask[accept]
        rows = np.arange(ia.size)
        if self._is_e1:  # eqs. 11-12: X <- (1 - g) X + g X_new, written X += g (X_new - X)
            Ar = self._A[ia]
            step_ = Aa - Ar
            step_ *= g[:, None, None]
            Ar += step_
            self._A[ia] = Ar
            br = self._b[ia]
            br *= 1.0 - g[:, None]
            br[rows, sa] += g  # b^(k) = e_s, eq. 9
            self._b[ia] = br
            self._dirty[ia] = True
            return status
        e = one_hot(sa, s)  # eq. 9
        P = self._P[ia]
        gg = g[:, None]
        if cfg.estimator == "E2_lsq":
            r = e - np.matmul(Aa, P[..., None])[..., 0]
            Pn = P + gg * np.matmul(np.swapaxes(Aa, 1, 2), r[..., None])[..., 0]
        else:
            r = e[:, :d] - np.matmul(Aa[:, :d, :], P[..., None])[..., 0]  # b_C - A_CC P
            if cfg.estimator == "E2":
                Pn = P + gg * r
            else:  # "E2_printed", eq. 13 as printed
                Pn = (1.0 - gg) * P + gg * r
        self._P[ia] = project_simplex_trusted(Pn, ma, ma.sum(axis=1))
        return status

    # ------------------------------------------------------------------ queries
    def estimate(self, indices: ArrayLike | None = None) -> NDArray[np.float64]:
        """Current estimates ``P_k(t)``.

        For E1 this solves eq. 10 for the requested components whose running averages
        changed since their last solve (batched; the result is a function of the running
        averages only, cold-started from uniform, so it does not depend on when or with
        which others it was asked). Components that missed the solver tolerance raise a
        :class:`SimplexSolverWarning`; see :attr:`last_solve` and :meth:`solver_converged`.

        Parameters
        ----------
        indices : array_like of int, shape (n,), optional
            Active components (repeats allowed); default all.

        Returns
        -------
        P : ndarray, shape (n, max_states)
            Distributions over the valid states, zero on padding.
        """
        idx = self._indices(indices, None, unique=False)
        if self._is_e1 and idx.size:
            need = np.unique(idx[self._dirty[idx]])
            if need.size:
                P, info = simplex_lstsq(self._A[need], self._b[need], self._state_mask(need),
                                        tol=self.config.solver_tol,
                                        max_iter=int(self.config.solver_max_iter))
                self._P[need] = P
                self._dirty[need] = False
                self._solved_ok[need] = info.converged
                self.last_solve = SolveReport(indices=need, info=info)
                if not info.all_converged:
                    bad = need[~info.converged]
                    warnings.warn(f"E1 solve missed tolerance {info.tol:g} for {bad.size} "
                                  f"component(s), e.g. component {int(bad[0])} (gap "
                                  f"{float(info.gap[~info.converged][0]):.3g})",
                                  SimplexSolverWarning, stacklevel=2)
        return self._P[idx].copy()

    def solver_converged(self, indices: ArrayLike | None = None) -> NDArray[np.bool_]:
        """Whether each component's cached E1 estimate met the solver tolerance.

        Always true for E2 variants and for components not yet solved.
        """
        idx = self._indices(indices, None, unique=False)
        if not self._is_e1:
            return np.ones(idx.size, dtype=bool)
        return self._solved_ok[idx].copy()

    def counters(self, indices: ArrayLike | None = None) -> ComponentCounters:
        """Accepted, gate-rejected and degenerate-skipped counts per component."""
        idx = self._indices(indices, None, unique=False)
        return ComponentCounters(accepted=self._accepted[idx].copy(),
                                 rejected=self._rejected[idx].copy(),
                                 degenerate=self._degenerate[idx].copy())

    def n_states(self, indices: ArrayLike | None = None) -> NDArray[np.int64]:
        """``D_k`` per component."""
        return self._n_states[self._indices(indices, None, unique=False)].copy()

    def n_symbols(self, indices: ArrayLike | None = None) -> NDArray[np.int64]:
        """``S_k`` per component."""
        return self._n_symbols[self._indices(indices, None, unique=False)].copy()

    def running_average(self, indices: ArrayLike | None = None
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """E1's running averages ``(A_k(t), b_k(t))`` (eqs. 11-12), zero before any update.

        Returns
        -------
        A : ndarray, shape (n, max_symbols, max_states)
        b : ndarray, shape (n, max_symbols)
        """
        if not self._is_e1:
            raise ValueError(f"running averages exist only for E1, not {self.config.estimator}")
        idx = self._indices(indices, None, unique=False)
        return self._A[idx].copy(), self._b[idx].copy()
