"""Accuracy, consistency, convergence and cost metrics (design section 5).

Pure functions on arrays and contract objects: no I/O, no plotting.

Conventions
-----------
* Positions in the dataset's length unit, headings in radians, times in the
  unit stated in each function's name (``_us``, ``_s``).
* A landmark missing from an estimate counts as *not estimated* (reported as
  coverage), never as zero error.
* Convergence steps are step counts (the number of steps consumed, i.e. the
  step index + 1 of the checkpoint); -1 means "never converged".
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid.contract import CellDistribution, LandmarkEstimates
from hybrid.models import wrap_angle

__all__ = [
    "ErrorSummary", "summarize_errors", "landmark_errors", "match_ids", "prob_true_cell",
    "landmark_accuracy", "pose_errors", "align_se2", "apply_se2", "trajectory_error",
    "nees", "nees_bounds", "anees_test", "convergence_step", "time_summary", "fit_loglog",
    "cell_centre_mean", "cell_argmax_centre",
]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ErrorSummary:
    """Summary of a set of non-negative errors.

    Attributes
    ----------
    rmse, median, max, mean : float
        NaN when ``n == 0``.
    n : int
        Number of finite errors summarised.
    """

    rmse: float
    median: float
    max: float
    mean: float
    n: int

    def as_dict(self, prefix: str = "") -> dict[str, float]:
        """The fields as a flat dict with ``prefix`` prepended to every key."""
        return {f"{prefix}{k}": v for k, v in asdict(self).items()}


def summarize_errors(errors: ArrayLike) -> ErrorSummary:
    """RMSE, median, max and mean of the finite entries of ``errors``.

    Parameters
    ----------
    errors : array_like, shape (n,)

    Returns
    -------
    ErrorSummary
    """
    e = np.asarray(errors, dtype=float).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        nan = float("nan")
        return ErrorSummary(nan, nan, nan, nan, 0)
    return ErrorSummary(float(np.sqrt(np.mean(e * e))), float(np.median(e)), float(e.max()),
                        float(e.mean()), int(e.size))


def landmark_errors(estimate: ArrayLike, truth: ArrayLike) -> Array:
    """Euclidean distance between estimated and true landmark positions.

    Parameters
    ----------
    estimate, truth : array_like, shape (..., 2)

    Returns
    -------
    ndarray, shape (...,)
    """
    d = np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float)
    return np.hypot(d[..., 0], d[..., 1])


def match_ids(ids: ArrayLike, ref_ids: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Positions of the common ids in both (sorted, unique) id arrays.

    Returns
    -------
    i, j : ndarray of int64
        ``ids[i] == ref_ids[j]``, in increasing id order.
    """
    _, i, j = np.intersect1d(np.asarray(ids, dtype=np.int64), np.asarray(ref_ids, dtype=np.int64),
                             assume_unique=True, return_indices=True)
    return i.astype(np.int64), j.astype(np.int64)


def prob_true_cell(cells: CellDistribution, truth: ArrayLike) -> Array:
    """Probability each landmark's distribution puts on the cell holding its true position.

    Parameters
    ----------
    cells : CellDistribution
        ``n`` landmark distributions.
    truth : array_like, shape (n, 2)
        True positions; a position outside the grid gives probability 0.

    Returns
    -------
    ndarray, shape (n,)
    """
    return cells.prob_of_cell(cells.grid.cell_index(np.asarray(truth, dtype=float)))


def nees(error: ArrayLike, cov: ArrayLike) -> Array:
    """Normalised estimation error squared ``e^T C^{-1} e``.

    Parameters
    ----------
    error : array_like, shape (..., d)
    cov : array_like, shape (..., d, d)
        Symmetric positive definite; a singular matrix gives NaN.

    Returns
    -------
    ndarray, shape (...,)
    """
    e = np.asarray(error, dtype=float)
    c = np.asarray(cov, dtype=float)
    out = np.full(e.shape[:-1], np.nan)
    if e.size == 0:
        return out
    ok = np.isfinite(e).all(-1) & np.isfinite(c).all((-1, -2))
    ok &= np.linalg.det(np.where(ok[..., None, None], c, np.eye(e.shape[-1]))) > 0
    if ok.any():
        sol = np.linalg.solve(c[ok], e[ok][..., None])[..., 0]
        out[ok] = np.einsum("...i,...i->...", e[ok], sol)
    return out


def landmark_accuracy(estimates: LandmarkEstimates, ref_ids: ArrayLike,
                      ref_xy: ArrayLike) -> dict[str, float]:
    """Landmark metrics of one estimate against truth (or a reference solution).

    Parameters
    ----------
    estimates : LandmarkEstimates
    ref_ids : array_like of int, shape (L,)
        Sorted ids of the reference landmarks.
    ref_xy : array_like, shape (L, 2)
        Reference positions (NaN rows are ignored).

    Returns
    -------
    dict
        ``lm_rmse, lm_median, lm_max, lm_mean, lm_n`` (point estimate), ``lm_coverage``
        (fraction of reference landmarks with an estimate), ``lm_nees_mean`` and
        ``lm_nees_n`` (landmarks with a finite NEES) when covariances exist; for
        discrete methods also ``lm_argmax_*`` (argmax cell centre) and
        ``p_true_cell_mean`` / ``p_true_cell_min``. Per-landmark arrays are
        under ``"per_landmark"`` (ids, error, argmax error, P(true cell), NEES).
    """
    rid = np.asarray(ref_ids, dtype=np.int64)
    rxy = np.asarray(ref_xy, dtype=float)
    keep = np.isfinite(rxy).all(1)
    rid, rxy = rid[keep], rxy[keep]
    i, j = match_ids(estimates.ids, rid)
    truth = rxy[j]
    err = landmark_errors(estimates.mean[i], truth)
    out: dict = summarize_errors(err).as_dict("lm_")
    out["lm_coverage"] = float(len(i) / len(rid)) if len(rid) else float("nan")
    per = {"ids": estimates.ids[i], "error": err}
    if estimates.cov is not None:
        ne = nees(estimates.mean[i] - truth, estimates.cov[i])
        out["lm_nees_mean"] = float(np.nanmean(ne)) if np.isfinite(ne).any() else float("nan")
        out["lm_nees_n"] = int(np.isfinite(ne).sum())
        per["nees"] = ne
    if estimates.argmax is not None:
        ea = landmark_errors(estimates.argmax[i], truth)
        out.update(summarize_errors(ea).as_dict("lm_argmax_"))
        per["argmax_error"] = ea
    if estimates.cells is not None:
        truth_all = np.full((len(estimates), 2), np.nan)  # NaN -> outside the grid -> 0
        truth_all[i] = truth
        p = prob_true_cell(estimates.cells, truth_all)[i]
        out["p_true_cell_mean"] = float(p.mean()) if len(p) else float("nan")
        out["p_true_cell_min"] = float(p.min()) if len(p) else float("nan")
        per["p_true_cell"] = p
    out["per_landmark"] = per
    return out


def pose_errors(estimate: ArrayLike, truth: ArrayLike) -> tuple[Array, Array]:
    """Position error (Euclidean) and absolute wrapped heading error per pose.

    Parameters
    ----------
    estimate, truth : array_like, shape (T, 3)

    Returns
    -------
    position : ndarray, shape (T,)
    heading : ndarray, shape (T,)
        ``|wrap(phi_est - phi_true)|`` in radians.
    """
    e = np.asarray(estimate, dtype=float)
    t = np.asarray(truth, dtype=float)
    return landmark_errors(e[..., :2], t[..., :2]), np.abs(wrap_angle(e[..., 2] - t[..., 2]))


def align_se2(source: ArrayLike, target: ArrayLike,
              weights: ArrayLike | None = None) -> tuple[float, Array]:
    """Rigid planar alignment (Umeyama/Horn without scale) of ``source`` onto ``target``.

    Finds ``theta, t`` minimising ``sum_i w_i |R(theta) s_i + t - t_i|^2`` in
    closed form: with centred points, ``theta = atan2(sum w (s x t), sum w (s . t))``.

    Parameters
    ----------
    source, target : array_like, shape (n, 2)
        Corresponding points; rows with a non-finite entry are ignored.
    weights : array_like, shape (n,), optional

    Returns
    -------
    theta : float
        Rotation angle, radians.
    t : ndarray, shape (2,)
        Translation.
    """
    s = np.asarray(source, dtype=float)
    d = np.asarray(target, dtype=float)
    w = np.ones(len(s)) if weights is None else np.asarray(weights, dtype=float)
    ok = np.isfinite(s).all(1) & np.isfinite(d).all(1) & np.isfinite(w)
    s, d, w = s[ok], d[ok], w[ok]
    if len(s) == 0 or w.sum() <= 0:
        raise ValueError("align_se2 needs at least one pair of finite points with positive "
                         "weight")
    w = w / w.sum()
    ms, md = w @ s, w @ d
    a, b = s - ms, d - md
    cross = np.sum(w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    dot = np.sum(w * (a * b).sum(1))
    theta = float(np.arctan2(cross, dot))
    c, sn = np.cos(theta), np.sin(theta)
    t = md - np.array([c * ms[0] - sn * ms[1], sn * ms[0] + c * ms[1]])
    return theta, t


def apply_se2(theta: float, t: ArrayLike, points: ArrayLike) -> Array:
    """Apply ``x -> R(theta) x + t`` to points (shape (..., 2)) or poses (shape (..., 3)).

    For poses the heading is rotated too (``phi + theta``, wrapped).
    """
    p = np.array(points, dtype=float, copy=True)
    c, s = np.cos(theta), np.sin(theta)
    x, y = p[..., 0].copy(), p[..., 1].copy()
    tv = np.asarray(t)
    p[..., 0] = c * x - s * y + tv[0]
    p[..., 1] = s * x + c * y + tv[1]
    if p.shape[-1] == 3:
        p[..., 2] = wrap_angle(p[..., 2] + theta)
    return p


def trajectory_error(estimate: ArrayLike, reference: ArrayLike, *,
                     align: str = "none") -> dict[str, float]:
    """Absolute trajectory error (ATE) of position and heading RMSE.

    Parameters
    ----------
    estimate, reference : array_like, shape (T, 3)
        Pose-by-pose correspondence.
    align : {"none", "se2"}
        ``"none"`` (simulation: same frame by construction) or ``"se2"``: the
        estimate is first rigidly aligned onto the reference by
        :func:`align_se2` on the positions (real data, reference from another
        estimator).

    Returns
    -------
    dict
        ``ate_rmse``, ``ate_max``, ``heading_rmse`` (radians), ``align`` and, for
        ``"se2"``, ``align_theta``, ``align_tx``, ``align_ty``.
    """
    e = np.asarray(estimate, dtype=float)
    r = np.asarray(reference, dtype=float)
    if e.shape != r.shape or e.ndim != 2 or e.shape[1] != 3:
        raise ValueError(f"estimate and reference must both have shape (T, 3), got {e.shape} "
                         f"and {r.shape}")
    out: dict = {"align": align}
    if align == "se2":
        theta, t = align_se2(e[:, :2], r[:, :2])
        e = apply_se2(theta, t, e)
        out.update(align_theta=theta, align_tx=float(t[0]), align_ty=float(t[1]))
    elif align != "none":
        raise ValueError(f"align must be 'none' or 'se2', got {align!r}")
    pe, he = pose_errors(e, r)
    s = summarize_errors(pe)
    out.update(ate_rmse=s.rmse, ate_max=s.max, heading_rmse=summarize_errors(he).rmse)
    return out


def nees_bounds(dof: int, n_runs: int, alpha: float = 0.05) -> tuple[float, float]:
    """Two-sided ``1 - alpha`` bounds of the average NEES over ``n_runs`` runs.

    If each run's NEES is chi-square with ``dof`` degrees of freedom, their
    sum is chi-square with ``n_runs * dof``; the bounds of the average are
    ``chi2.ppf([alpha/2, 1 - alpha/2], n_runs * dof) / n_runs``.

    Returns
    -------
    lo, hi : float
    """
    if dof < 1 or n_runs < 1 or not (0 < alpha < 1):
        raise ValueError(f"need dof >= 1, n_runs >= 1 and 0 < alpha < 1, got {dof}, {n_runs}, "
                         f"{alpha}")
    # chdtri(k, q) is the inverse survival function of chi-square with k dof, i.e.
    # scipy.stats.chi2.ppf(p, k) == chdtri(k, 1 - p) (the same routine; scipy.stats itself
    # takes seconds to import)
    from scipy.special import chdtri

    k = n_runs * dof
    lo, hi = chdtri(k, 1 - alpha / 2), chdtri(k, alpha / 2)
    return float(lo) / n_runs, float(hi) / n_runs


def anees_test(nees_runs: ArrayLike, dof: int, alpha: float = 0.05) -> dict[str, float]:
    """Average NEES over Monte Carlo runs, per time step, against chi-square bounds.

    Parameters
    ----------
    nees_runs : array_like, shape (R, S) or (R,)
        NEES of ``R`` runs at ``S`` common steps (NaN where missing).
    dof : int
        Dimension of the error (3 for a pose, 2 for a landmark).

    Returns
    -------
    dict
        ``anees`` (mean over runs and steps), ``lo``, ``hi`` (bounds for the
        per-step average over ``R`` runs), ``frac_inside`` (fraction of steps
        whose run-average lies inside the bounds), ``n_runs``.
    """
    a = np.asarray(nees_runs, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    runs = np.isfinite(a).sum(0)
    valid = runs > 0
    if not valid.any():
        nan = float("nan")
        return {"anees": nan, "lo": nan, "hi": nan, "frac_inside": nan, "n_runs": 0}
    R = int(a.shape[0])
    per_step = np.nanmean(a[:, valid], axis=0)
    lo, hi = nees_bounds(dof, R, alpha)
    full = runs[valid] == R  # bounds are for R runs; steps with fewer runs are not tested
    inside = (per_step >= lo) & (per_step <= hi)
    frac = float(inside[full].mean()) if full.any() else float("nan")
    return {"anees": float(np.nanmean(a)), "lo": lo, "hi": hi, "frac_inside": frac,
            "n_runs": R}


def convergence_step(steps: ArrayLike, values: ArrayLike, threshold: float, *,
                     mode: str = "below") -> NDArray[np.int64]:
    """First checkpoint from which each series stays below (or above) ``threshold``.

    Parameters
    ----------
    steps : array_like of int, shape (S,)
        Increasing checkpoint steps.
    values : array_like, shape (S, n)
        One series per column (e.g. each landmark's error); NaN (not yet
        estimated) never satisfies the condition.
    threshold : float
    mode : {"below", "above"}
        ``"below"``: ``value < threshold`` (errors); ``"above"``:
        ``value > threshold`` (P(true cell)).

    Returns
    -------
    ndarray of int64, shape (n,)
        ``steps[j]`` for the smallest ``j`` with the condition true at every
        checkpoint ``>= j``; -1 when the condition fails at the last checkpoint.
    """
    steps = np.asarray(steps, dtype=np.int64)
    v = np.asarray(values, dtype=float)
    if v.ndim == 1:
        v = v[:, None]
    if v.shape[0] != len(steps):
        raise ValueError(f"values must have one row per step: {v.shape[0]} rows for "
                         f"{len(steps)} steps")
    if mode == "below":
        ok = v < threshold
    elif mode == "above":
        ok = v > threshold
    else:
        raise ValueError(f"mode must be 'below' or 'above', got {mode!r}")
    S, n = ok.shape
    if S == 0:
        return np.full(n, -1, dtype=np.int64)
    bad_rev = ~ok[::-1]
    any_bad = bad_rev.any(0)
    last_bad = S - 1 - np.argmax(bad_rev, axis=0)          # last checkpoint failing
    first_good = np.where(any_bad, last_bad + 1, 0)
    return np.where(first_good < S, steps[np.minimum(first_good, S - 1)], -1).astype(np.int64)


def time_summary(step_ns: ArrayLike) -> dict[str, float]:
    """Per-step wall time statistics.

    Parameters
    ----------
    step_ns : array_like of int, shape (T,)
        Duration of each ``step`` call in nanoseconds.

    Returns
    -------
    dict
        ``step_median_us``, ``step_p95_us``, ``step_mean_us``, ``step_max_us``,
        ``step_total_s``, ``n_steps``.
    """
    t = np.asarray(step_ns, dtype=float)
    if t.size == 0:
        nan = float("nan")
        return {"step_median_us": nan, "step_p95_us": nan, "step_mean_us": nan,
                "step_max_us": nan, "step_total_s": 0.0, "n_steps": 0}
    us = t / 1e3
    return {"step_median_us": float(np.median(us)), "step_p95_us": float(np.percentile(us, 95)),
            "step_mean_us": float(us.mean()), "step_max_us": float(us.max()),
            "step_total_s": float(t.sum() / 1e9), "n_steps": int(t.size)}


def fit_loglog(x: ArrayLike, y: ArrayLike) -> tuple[float, float, float]:
    """Least-squares line through ``(log x, log y)``: ``y ~ exp(b) x^slope``.

    Parameters
    ----------
    x, y : array_like, shape (n,)
        Positive values; non-positive or non-finite pairs are ignored.

    Returns
    -------
    slope, intercept, r2 : float
        NaN when fewer than two distinct ``x`` remain.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    lx, ly = np.log(x[ok]), np.log(y[ok])
    nan = float("nan")
    if len(np.unique(lx)) < 2:
        return nan, nan, nan
    A = np.stack([lx, np.ones_like(lx)], 1)
    (slope, b), *_ = np.linalg.lstsq(A, ly, rcond=None)
    resid = ly - A @ np.array([slope, b])
    ss = np.sum((ly - ly.mean()) ** 2)
    r2 = float(1 - resid @ resid / ss) if ss > 0 else 1.0
    return float(slope), float(b), r2


def cell_centre_mean(cells: CellDistribution) -> Array:
    """Probability-weighted mean of cell centres per landmark, shape (n, 2)."""
    counts = np.diff(cells.offsets)
    owner = np.repeat(np.arange(len(counts)), counts)
    c = cells.grid.centres(cells.cells)
    w = cells.probs
    n = len(counts)
    tot = np.bincount(owner, w, n)
    return np.stack([np.bincount(owner, w * c[:, 0], n), np.bincount(owner, w * c[:, 1], n)],
                    1) / np.where(tot > 0, tot, np.nan)[:, None]


def cell_argmax_centre(cells: CellDistribution) -> Array:
    """Centre of each landmark's most probable cell, shape (n, 2) (first on ties)."""
    counts = np.diff(cells.offsets)
    n = len(counts)
    out = np.full((n, 2), np.nan)
    if cells.probs.size == 0:
        return out
    owner = np.repeat(np.arange(n), counts)
    order = np.lexsort((np.arange(len(owner)), -cells.probs, owner))
    first = np.searchsorted(owner[order], np.arange(n))
    has = counts > 0
    out[has] = cells.grid.centres(cells.cells[order[first[has]]])
    return out

