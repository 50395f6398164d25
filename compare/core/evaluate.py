"""Every metric of a run, computed in one place from its typed record.

:mod:`compare.core.metrics` holds the primitive functions (errors, NEES, alignment,
fits); this module applies them to :class:`~compare.core.record.RunRecord` objects:

* :class:`CheckpointTracker` builds a run's :class:`~compare.core.record.CheckpointSeries`
  while it runs (means only, see :meth:`hybrid.contract.Mapper.landmark_means`);
* :func:`evaluate` gives a run's scalar metrics (time, memory, accuracy against
  the ground truth, consistency, convergence);
* :func:`choose_references` and :func:`add_reference_metrics` compare runs on
  data without ground truth with a *converged* reference solution;
* :func:`consistency`, :func:`summary_table` and :func:`scaling_fits` aggregate
  over seeds and sizes.

The report (:mod:`compare.report.report`) only renders what these return.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from compare.core import metrics as M
from compare.core.record import (
    CLOCKS,
    STATUS_FAILED,
    STATUS_SKIPPED,
    STATUS_TIMEOUT,
    CheckpointSeries,
    DatasetSummary,
    RunRecord,
    Timings,
)
from hybrid.contract import LandmarkEstimates
from hybrid.data import Grid

__all__ = [
    "CURVE_CAP", "TAIL_FRACTION", "CheckpointTracker", "checkpoint_interval",
    "evaluate", "time_metrics", "time_split", "time_key", "is_timing_key", "Reference",
    "choose_references", "add_reference_metrics", "consistency", "batch_init",
    "summary_table", "scaling_fits", "per_size_table", "by_dataset_method", "dataset_group",
    "pose_errors", "pose_nees", "REFERENCE_METHOD", "full_map_window", "solution_map",
    "aligned_map_metrics", "joint_anchors", "truth_and_frame", "accuracy_key",
    "within_radius", "MIN_ALIGN_POINTS",
]

#: Per-landmark curves are kept for at most this many landmarks.
CURVE_CAP = 400
#: Per-step time "once the map is full" when the map never stops growing: the median over
#: this last fraction of the steps (see :func:`full_map_window`).
TAIL_FRACTION = 0.25
#: The method whose converged solution is the reference on data without ground truth.
REFERENCE_METHOD = "batch"
#: Checkpoint at every step when steps x tracked landmarks stays below this.
_EVERY_STEP_BUDGET = 100_000
#: Otherwise about this many checkpoints.
_CHECKPOINTS = 100


def checkpoint_interval(n_steps: int, n_tracked: int) -> int:
    """Steps between checkpoints: 1 (convergence at step resolution) for small runs, else
    about 100 checkpoints (the report then states the resolution)."""
    if n_steps * max(n_tracked, 1) <= _EVERY_STEP_BUDGET:
        return 1
    return max(1, math.ceil(n_steps / _CHECKPOINTS))


class CheckpointTracker:
    """Each tracked landmark's error (and P(true cell)) at checkpoints, O(L) state.

    Parameters
    ----------
    ids : ndarray of int64, shape (L,)
        Sorted ids of the tracked (non-anchor) landmarks.
    xy : ndarray, shape (L, 2)
        Their true positions (m).
    error_threshold, p_threshold : float
        Convergence thresholds (m; probability).
    resolution : int
        The checkpoint spacing (steps), recorded in the series.
    keep_curves : bool
        Keep the (C, L) per-landmark curves.
    """

    def __init__(self, ids: NDArray[np.int64], xy: NDArray[np.float64], error_threshold: float,
                 p_threshold: float, resolution: int, keep_curves: bool) -> None:
        self.ids, self.xy = ids, xy
        self.thr, self.p_thr = float(error_threshold), float(p_threshold)
        self.resolution = int(resolution)
        self.keep = keep_curves
        L = len(ids)
        self.steps: list[int] = []
        self.rmse: list[float] = []
        self.coverage: list[float] = []
        self.p_mean: list[float] = []
        self.curves: list[NDArray] = []
        self.p_curves: list[NDArray] = []
        self.last_bad = np.full(L, -1, dtype=np.int64)      # last checkpoint failing
        self.last_bad_p = np.full(L, -1, dtype=np.int64)
        self.discrete = False
        self._prev: tuple | None = None

    def record(self, step_count: int, est: LandmarkEstimates, *,
               replace_last: bool = False) -> None:
        """Record the estimates after ``step_count`` steps (``replace_last``: overwrite the
        last checkpoint, used for the state after ``finish()``)."""
        if replace_last and self.steps and self._prev is not None:
            for lst in (self.steps, self.rmse, self.coverage):
                lst.pop()
            if self.discrete:
                self.p_mean.pop()
                if self.keep:
                    self.p_curves.pop()
            if self.keep:
                self.curves.pop()
            self.last_bad, self.last_bad_p = self._prev
        L = len(self.ids)
        j = len(self.steps)
        self._prev = (self.last_bad.copy(), self.last_bad_p.copy())
        err = np.full(L, np.nan)
        pos = np.searchsorted(self.ids, est.ids)
        posc = np.minimum(pos, max(L - 1, 0))
        hit = (pos < L) & (self.ids[posc] == est.ids) if L else np.zeros(len(est.ids), bool)
        rows = pos[hit]
        e = M.landmark_errors(est.mean[hit], self.xy[rows])
        err[rows] = e
        e = e[np.isfinite(e)]
        self.steps.append(int(step_count))
        # the RMSE of summarize_errors(err), without its other statistics
        self.rmse.append(float(np.sqrt(np.dot(e, e) / e.size)) if e.size else math.nan)
        self.coverage.append(float(e.size / L) if L else np.nan)
        self.last_bad[~(err < self.thr)] = j
        if est.cells is not None:
            self.discrete = True
            truth = np.full((len(est.ids), 2), np.nan)
            truth[hit] = self.xy[rows]
            p = np.full(L, np.nan)
            p[rows] = M.prob_true_cell(est.cells, truth)[hit]
            self.p_mean.append(float(np.nanmean(p)) if np.isfinite(p).any() else np.nan)
            self.last_bad_p[~(p > self.p_thr)] = j
            if self.keep:
                self.p_curves.append(p)
        if self.keep:
            self.curves.append(err)

    def _convergence(self, last: NDArray[np.int64]) -> NDArray[np.int64]:
        S = len(self.steps)
        if not S:
            return np.full(len(last), -1, dtype=np.int64)
        steps = np.asarray(self.steps, dtype=np.int64)
        first = last + 1
        return np.where(first < S, steps[np.minimum(first, S - 1)], -1).astype(np.int64)

    def series(self) -> CheckpointSeries:
        """The recorded :class:`CheckpointSeries`."""
        L = len(self.ids)
        return CheckpointSeries(
            steps=np.asarray(self.steps, dtype=np.int64), resolution=self.resolution,
            rmse=np.asarray(self.rmse, dtype=float), coverage=np.asarray(self.coverage, float),
            ids=np.asarray(self.ids, dtype=np.int64),
            conv_step=self._convergence(self.last_bad), error_threshold=self.thr,
            p_threshold=self.p_thr,
            p_mean=np.asarray(self.p_mean, dtype=float) if self.discrete else None,
            conv_p_step=self._convergence(self.last_bad_p) if self.discrete else None,
            error=(np.stack(self.curves) if self.curves else np.zeros((0, L)))
            if self.keep else None,
            p_true=np.stack(self.p_curves) if self.keep and self.discrete and self.p_curves
            else None)


# ============================================================================ one run
def full_map_window(n_in_map: NDArray[np.int64] | None, n_steps: int) -> int:
    """First step of the "map full" window: the steps after the last landmark entered the
    map, if they are at least 5 % of the run (and 10 steps); else the last
    :data:`TAIL_FRACTION` of the steps.

    Parameters
    ----------
    n_in_map : ndarray of int64, shape (n_steps,), or None
        Landmarks in the map after each step.
    n_steps : int
    """
    fallback = n_steps - max(1, int(round(TAIL_FRACTION * n_steps))) if n_steps else 0
    if n_in_map is None or not len(n_in_map):
        return fallback
    first_full = int(np.argmax(n_in_map == n_in_map[-1])) + 1  # steps after it see no new one
    if n_steps - first_full >= max(10, 0.05 * n_steps):
        return first_full
    return fallback



def _conv_metrics(out: dict[str, Any], prefix: str, conv: NDArray[np.int64],
                  resolution: int) -> None:
    done = conv[conv >= 0]
    out[f"{prefix}_frac"] = float(len(done) / len(conv)) if len(conv) else math.nan
    out[f"{prefix}_step_median"] = float(np.median(done)) if len(done) else math.nan
    out[f"{prefix}_step_max"] = float(done.max()) if len(done) else math.nan
    out[f"{prefix}_resolution"] = float(resolution)


#: Mapper counters that are also metrics (the hybrid's reliable-sensor diagnosis).
STAT_METRICS = ("gate_rejected_frac", "a1_violated_frac", "observability_inconsistent_updates")


def _stat_metrics(stats: Mapping[str, Any]) -> dict[str, float]:
    out = {k: float(stats[k]) for k in STAT_METRICS if isinstance(stats.get(k), int | float)}
    if "gate_rejected_frac" not in out and "updates_rejected_gate" in stats \
            and "updates_accepted" in stats:
        n = stats["updates_rejected_gate"] + stats["updates_accepted"]
        out["gate_rejected_frac"] = stats["updates_rejected_gate"] / n if n else math.nan
    return out


#: Metrics that describe the machine and the clocks rather than the estimates.
_MACHINE_KEYS = frozenset({"cpu_threaded", "cpu_count", "load_start", "load_end"})
_TIMING_SUFFIXES = ("_s", "_us", "_mb", "_frac")
#: Results whose names end like a timing key.
_RESULT_KEYS = frozenset({"lm_within_aligned_frac"})


def is_timing_key(key: str) -> bool:
    """Whether a metric is a timing, memory or machine figure (differs between repeated
    runs of the same spec) rather than a result (bit for bit the same)."""
    return (key.endswith(_TIMING_SUFFIXES) or key in _MACHINE_KEYS) and key not in _RESULT_KEYS


def time_key(name: str, clock: str = "cpu") -> str:
    """The metric key of a per-step time on ``clock``: ``step_median_full_us`` is wall
    time, ``cpu_step_median_full_us`` CPU time (:class:`compare.core.record.Timings`)."""
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
    return f"cpu_{name}" if clock == "cpu" else name


def time_metrics(t: Timings, full_from: int) -> dict[str, float]:
    """Time metrics of a run's :class:`~compare.core.record.Timings`.

    Per-step times on both clocks: wall (``step_median_us``, ``step_p95_us``,
    ``step_mean_us``, ``step_max_us``, ``step_total_s``, ``step_median_full_us`` over the
    steps from ``full_from`` on, once the map is full) and CPU (the same keys with a
    ``cpu_`` prefix; wall time where the record has no CPU times), ``cpu_threaded`` (1 when
    the process clock was used: the method ran threads), ``cpu_wall_frac`` (CPU over wall
    time of the steps: well below 1 when the machine was oversubscribed). Where the time
    went (s): ``startup_s``, ``dataset_s``, ``construct_s``, ``warmup_s``, ``finish_s``,
    ``method_s``, ``method_cpu_s``, ``budgeted_s`` (what the budget counts), ``query_s``,
    ``final_query_s``, ``eval_s``,
    ``harness_s``, ``wall_s``; ``harness_frac`` and ``query_frac`` are those two over
    ``method_s``. ``load_start``, ``load_end`` (1-minute load averages), ``cpu_count``.
    """
    out: dict[str, float] = {}
    out.update(M.time_summary(t.step_ns))
    cpu = t.step_times_ns("cpu")
    out.update({f"cpu_{k}": v for k, v in M.time_summary(cpu).items() if k != "n_steps"})
    for prefix, arr in (("", t.step_ns), ("cpu_", cpu)):
        tail = np.asarray(arr[full_from:], float)
        out[f"{prefix}step_median_full_us"] = (float(np.median(tail) / 1e3) if len(tail)
                                               else math.nan)
    out["full_from_step"] = float(full_from)
    out["cpu_threaded"] = float(t.cpu_clock == "process")
    wall_total = float(np.sum(t.step_ns))
    out["cpu_wall_frac"] = (float(np.sum(cpu)) / wall_total if wall_total > 0
                             and t.cpu_clock != "none" else math.nan)
    out.update(time_split(t))
    return out


def time_split(t: Timings) -> dict[str, float]:
    """Where a run's time went (the second part of :func:`time_metrics`): the keys that
    change when ``wall_s`` and ``eval_s`` are completed after the evaluation."""
    method = t.method_s
    return dict(startup_s=t.startup_s, dataset_s=t.dataset_s, construct_s=t.construct_s,
                warmup_s=t.warmup_s, finish_s=t.finish_s, method_s=method,
                method_cpu_s=t.method_cpu_s, budgeted_s=t.budgeted_s, query_s=t.query_s,
                final_query_s=t.final_query_s, eval_s=t.eval_s, harness_s=t.harness_s,
                wall_s=t.wall_s,
                harness_frac=t.harness_s / method if method > 0 else math.nan,
                query_frac=t.query_s / method if method > 0 else math.nan,
                load_start=float(t.load_start[0]), load_end=float(t.load_end[0]),
                cpu_count=float(t.cpu_count))


def evaluate(rec: RunRecord) -> dict[str, float]:
    """Scalar metrics of one run (NaN where not applicable).

    Keys: time (:func:`time_metrics`: per-step times on the wall and CPU clocks, over
    the run and once the map is full (:func:`full_map_window`, first step
    ``full_from_step``), and where the run's time went); memory (``*_rss_mb``); sizes
    (``n_landmarks``, ``n_mapped_truth``, ``n_estimated``, ``n_measurements``,
    ``n_in_map_final``, ``n_seen_mean``, ``steps_done``); with ground truth the landmark
    metrics of :func:`compare.core.metrics.landmark_accuracy` (``lm_*``, ``p_true_cell_*``;
    anchors excluded), ``anchor_rmse`` (estimated anchors), ``ate_rmse`` (final
    trajectory: smoothed for smoothers), ``ate_max``, ``ate_rmse_se2``, ``heading_rmse``,
    ``online_ate_rmse`` (pose after each step; not for offline smoothers), the map after one
    SE(2) alignment onto the truth (:func:`aligned_map_metrics`: ``lm_rmse_aligned``,
    ``lm_within_aligned_frac``, ``anchor_rmse_aligned`` ...),
    ``pose_nees_mean`` (at the checkpoints), convergence ``conv_*`` / ``conv_p_*``; the
    counters of :data:`STAT_METRICS` where the mapper reports them.
    """
    out: dict[str, float] = {}
    t = rec.timings
    if t is not None:
        n = len(t.step_ns)
        ds0 = rec.dataset
        if ds0 is not None and ds0.n_steps >= n:
            # the window of the whole dataset: a run stopped before it (a timeout) has no
            # map-full median (NaN), never one over another window
            nim = ds0.n_in_map
            start = full_map_window(nim if nim is not None and len(nim) == ds0.n_steps
                                    else None, ds0.n_steps)
        else:
            start = full_map_window(None, n)
        out.update(time_metrics(t, start))
    m = rec.memory
    out.update(peak_rss_mb=m.peak_rss_mb, baseline_rss_mb=m.baseline_rss_mb,
               mapper_rss_mb=m.mapper_rss_mb)
    out.update(_stat_metrics(rec.diagnostics.stats))
    ds = rec.dataset
    out["steps_done"] = float(rec.diagnostics.steps_done)
    if ds is None:
        return out
    out.update(n_landmarks=ds.n_landmarks, n_mapped_truth=ds.n_mapped_truth,
               n_measurements=ds.n_measurements, has_truth=float(ds.has_truth))
    steps_done = rec.diagnostics.steps_done
    if ds.n_in_map is not None and steps_done:
        out["n_in_map_final"] = float(ds.n_in_map[steps_done - 1])
        if ds.n_seen is not None:  # recorded with n_in_map (map_growth)
            out["n_seen_mean"] = float(np.mean(ds.n_seen[:steps_done]))
    final = rec.final
    if final is not None:
        out["n_estimated"] = float(len(final))
    if ds.truth_ids is not None and ds.truth_xy is not None and final is not None:
        mapped = ~np.isin(ds.truth_ids, ds.anchor_ids)  # the map: every landmark but anchors
        acc = M.landmark_accuracy(final, ds.truth_ids[mapped], ds.truth_xy[mapped])
        acc.pop("per_landmark")
        out.update(acc)
        out.update(aligned_map_metrics(ds, final, rec.anchors))
        anc = rec.anchors
        if anc is not None and len(ds.anchor_ids) and not ds.anchors_known and \
                bool(np.isin(ds.anchor_ids, anc.ids).any()):
            i, j = M.match_ids(anc.ids, ds.anchor_ids)
            k = np.searchsorted(ds.truth_ids, ds.anchor_ids[j])
            out["anchor_rmse"] = M.summarize_errors(
                M.landmark_errors(anc.mean[i], ds.truth_xy[k])).rmse
            out["anchor_n"] = float(len(i))
    cp = rec.checkpoints
    if cp is not None and final is not None:
        seen = np.isin(cp.ids, final.ids)
        _conv_metrics(out, "conv", cp.conv_step[seen], cp.resolution)
        if cp.conv_p_step is not None:
            _conv_metrics(out, "conv_p", cp.conv_p_step[seen], cp.resolution)
    tr = rec.trajectory
    if tr is not None and ds.true_poses is not None:
        tp = ds.true_poses[: len(tr.final)]
        te = M.trajectory_error(tr.final, tp, align="none")
        out.update(ate_rmse=te["ate_rmse"], heading_rmse=te["heading_rmse"],
                   ate_max=te["ate_max"],
                   ate_rmse_se2=M.trajectory_error(tr.final, tp, align="se2")["ate_rmse"])
        if tr.online_valid:
            to = M.trajectory_error(tr.online, ds.true_poses[: len(tr.online)], align="none")
            out.update(online_ate_rmse=to["ate_rmse"], online_heading_rmse=to["heading_rmse"])
        pn = pose_nees(rec)
        if pn is not None and np.isfinite(pn).any():
            out["pose_nees_mean"] = float(np.nanmean(pn[1:] if len(pn) > 1 else pn))
    return out


#: Fewest mapped points (landmarks and estimated anchors with a true position) that one
#: SE(2) alignment of a map is estimated from.
MIN_ALIGN_POINTS = 2


def joint_anchors(ds: DatasetSummary | None) -> bool:
    """Whether the dataset's anchors are estimated jointly: it has anchors and none is known
    a priori, so no anchor fixes the frame (every method's map may drift rigidly)."""
    return ds is not None and not ds.anchors_known and len(ds.anchor_ids) > 0


def truth_and_frame(runs: Sequence[RunRecord]) -> tuple[bool, bool]:
    """``(has_truth, joint)`` of the runs' dataset: some run has ground truth, and (with
    truth) its anchors are estimated jointly (:func:`joint_anchors`)."""
    has_truth = any(r.dataset is not None and r.dataset.has_truth for r in runs)
    return has_truth, has_truth and any(joint_anchors(r.dataset) for r in runs)


def accuracy_key(has_truth: bool, joint: bool) -> str:
    """The landmark-error metric a dataset is judged on: the aligned map's where the
    anchors are joint, against the truth, else against the reference."""
    return "lm_rmse_aligned" if joint else "lm_rmse" if has_truth else "ref_lm_rmse"


def within_radius(grid: Grid) -> float:
    """Radius (m) of ``lm_within_aligned_frac``: half the smaller side of a domain-grid cell
    (0.25 m on the 0.5 m cells of the scaling families)."""
    return 0.5 * float(min(grid.cell_size))


def aligned_map_metrics(ds: DatasetSummary, final: LandmarkEstimates,
                        anchors: LandmarkEstimates | None) -> dict[str, float]:
    """The map's errors after one least-squares SE(2) alignment onto the truth.

    The run's whole estimated map (its final non-anchor landmarks and, where the dataset's
    anchors are not known a priori, its estimated anchors) is aligned onto the true
    positions by one rigid transform (:func:`compare.core.metrics.align_se2`, equal weights,
    every mapped point with a true position); the landmark error is then taken on the
    non-anchor landmarks (the set ``lm_rmse`` uses). Design section 5, "Aligned map error".

    Parameters
    ----------
    ds : DatasetSummary
        With ``truth_ids`` (L,) and ``truth_xy`` (L, 2) (m).
    final : LandmarkEstimates
        The final map, ``n`` landmarks (anchor ids in it are ignored).
    anchors : LandmarkEstimates or None
        The estimated anchors (ignored when the anchors are known).

    Returns
    -------
    dict
        ``lm_within_radius`` (m, :func:`within_radius`) always; with at least
        :data:`MIN_ALIGN_POINTS` finite mapped points ``lm_rmse_aligned``,
        ``lm_median_aligned``, ``lm_max_aligned`` (m), ``lm_n_aligned``,
        ``lm_within_aligned_frac`` (true non-anchor landmarks whose aligned estimate lies
        within the radius, over all of them: a missing estimate is not within),
        ``map_align_theta`` (rad), ``map_align_tx``, ``map_align_ty`` (m), ``map_align_n``
        (points aligned) and, with estimated anchors, ``anchor_rmse_aligned`` (m).
    """
    out: dict[str, float] = {"lm_within_radius": within_radius(ds.grid)}
    if ds.truth_ids is None or ds.truth_xy is None:
        return out
    tid = np.asarray(ds.truth_ids, dtype=np.int64)
    txy = np.asarray(ds.truth_xy, dtype=float)
    is_anchor = np.isin(tid, ds.anchor_ids)
    finite = np.isfinite(txy).all(1)
    lm_ids, lm_xy = tid[~is_anchor & finite], txy[~is_anchor & finite]
    i, j = M.match_ids(final.ids, lm_ids)
    src, dst = [final.mean[i]], [lm_xy[j]]
    an_est, an_true = np.zeros((0, 2)), np.zeros((0, 2))  # estimated anchors, matched
    if anchors is not None and len(anchors) and not ds.anchors_known:
        an = is_anchor & finite
        ia, ja = M.match_ids(anchors.ids, tid[an])
        an_est, an_true = anchors.mean[ia], txy[an][ja]
        src.append(an_est)
        dst.append(an_true)
    s, d = np.concatenate(src), np.concatenate(dst)
    n_pts = int(np.count_nonzero(np.isfinite(s).all(1)))
    if n_pts < MIN_ALIGN_POINTS:
        return out
    theta, t = M.align_se2(s, d)
    err = M.landmark_errors(M.apply_se2(theta, t, final.mean[i]), lm_xy[j])
    e = M.summarize_errors(err)
    out.update(lm_rmse_aligned=e.rmse, lm_median_aligned=e.median, lm_max_aligned=e.max,
               lm_n_aligned=float(e.n),
               lm_within_aligned_frac=float(np.count_nonzero(err <= out["lm_within_radius"])
                                            / len(lm_ids)) if len(lm_ids) else math.nan,
               map_align_theta=theta, map_align_tx=float(t[0]), map_align_ty=float(t[1]),
               map_align_n=float(n_pts))
    if len(an_est):
        out["anchor_rmse_aligned"] = M.summarize_errors(M.landmark_errors(
            M.apply_se2(theta, t, an_est), an_true)).rmse
    return out


def pose_errors(rec: RunRecord) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Per-step position and heading error of the run's evaluated trajectory (smoothed for
    smoothers), shape (steps + 1,) each; None without ground truth."""
    ds, tr = rec.dataset, rec.trajectory
    if ds is None or tr is None or ds.true_poses is None:
        return None
    est = tr.final
    return M.pose_errors(est, ds.true_poses[: len(est)])


def pose_nees(rec: RunRecord) -> NDArray[np.float64] | None:
    """Pose NEES (3 dof) at the checkpoints, shape (C,); None when not applicable (no
    truth, no covariance, or an offline smoother whose per-step covariance is not an
    estimate)."""
    ds, tr = rec.dataset, rec.trajectory
    if ds is None or tr is None or ds.true_poses is None or tr.cov is None \
            or not tr.online_valid or not len(tr.cov_steps):
        return None
    e = tr.online[tr.cov_steps] - ds.true_poses[tr.cov_steps]
    e[:, 2] = np.angle(np.exp(1j * e[:, 2]))
    return M.nees(e, tr.cov)


# ============================================================================ reference
def solution_map(record: RunRecord) -> LandmarkEstimates | None:
    """Every landmark a run placed, anchors included: its final map merged with its anchors
    (point estimates, sorted by id), e.g. a reference solution; None without a final map."""
    if record.final is None:
        return None
    if record.anchors is None or not len(record.anchors):
        return LandmarkEstimates(record.final.ids, record.final.mean)
    return LandmarkEstimates(record.final.ids, record.final.mean).merged(
        LandmarkEstimates(record.anchors.ids, record.anchors.mean))


def dataset_group(rec: RunRecord) -> str:
    """Runs on the same dataset recipe (any seed) share this key."""
    return rec.spec.dataset.key(with_seed=False)


@dataclass(frozen=True)
class Reference:
    """The reference solution of one dataset (recipe and seed), or why there is none.

    Attributes
    ----------
    record : RunRecord or None
        The converged reference run.
    reason : str
        Which run it is and how it converged, or why no reference is used.
    with_truth : bool
        The dataset has ground truth (simulation): the reference is then a second yardstick
        (pose error against the converged batch solution), not the only one.
    """

    record: RunRecord | None
    reason: str
    with_truth: bool = False

    @property
    def usable(self) -> bool:
        """A converged reference exists."""
        return self.record is not None


def batch_init(rec: RunRecord) -> str:
    """What a batch run was initialised from (its ``init``, e.g. ``"isam2"``)."""
    init = rec.config.get("init", dict(rec.spec.config).get("init"))
    return str(init) if init is not None else "unknown initial values"


_batch_init = batch_init


def choose_references(records: Sequence[RunRecord]) -> dict[tuple[str, int], Reference]:
    """The reference of every dataset without ground truth, and of every dataset with it
    that has a converged reference run, by (group, dataset seed).

    The reference is an ``ok`` run of :data:`REFERENCE_METHOD` whose optimiser reported
    convergence (``lm_converged`` = 1 in its stats); runs initialised from iSAM2 are
    preferred. A batch run that did not converge is never used: on data without ground
    truth the entry then has no record and says why; data with ground truth (simulation)
    get an entry (``with_truth``) only when a converged reference exists.
    """
    cands: dict[tuple[str, int], list[RunRecord]] = defaultdict(list)
    need: set[tuple[str, int]] = set()
    truth: set[tuple[str, int]] = set()
    for r in records:
        key = (dataset_group(r), r.spec.dataset.seed)
        if r.dataset is not None:
            (truth if r.dataset.has_truth else need).add(key)
        if r.spec.method == REFERENCE_METHOD:
            cands[key].append(r)
    out: dict[tuple[str, int], Reference] = {}
    for key in need | truth:
        rs = cands.get(key, [])
        good = [r for r in rs if r.ok and r.stats.get("lm_converged") == 1.0]
        good.sort(key=lambda r: (_batch_init(r) != "isam2", r.spec.display))
        if good:
            r = good[0]
            st = r.stats
            out[key] = Reference(r, (
                f"`{r.spec.display}` (batch Levenberg-Marquardt from {_batch_init(r)}, converged "
                f"in {st.get('lm_iterations', math.nan):.0f} iterations, error "
                f"{st.get('lm_initial_error', math.nan):.6g} -> "
                f"{st.get('lm_final_error', math.nan):.6g})"), with_truth=key not in need)
        elif key not in need:
            continue  # simulation: the truth is the yardstick, no entry without a reference
        elif rs:
            bad = [r for r in rs if r.ok]
            if bad:
                st = bad[0].stats
                out[key] = Reference(None, (
                    f"no reference: `{bad[0].spec.display}` did not converge (Levenberg-Marquardt "
                    f"stopped after {st.get('lm_iterations', math.nan):.0f} iterations at error "
                    f"{st.get('lm_final_error', math.nan):.6g}, from "
                    f"{_batch_init(bad[0])}); its solution is not used as a reference"))
            else:
                out[key] = Reference(None, f"no reference: the `{REFERENCE_METHOD}` run "
                                           f"{rs[0].status}")
        else:
            out[key] = Reference(None, f"no reference: no `{REFERENCE_METHOD}` run on this "
                                       f"dataset")
    return out


def add_reference_metrics(records: Sequence[RunRecord], reference: RunRecord | None = None
                          ) -> dict[tuple[str, int], Reference]:
    """``ref_*`` metrics of every run whose dataset has a converged reference, in place.

    Against the converged reference of :func:`choose_references` (data without ground
    truth, and simulated data with a converged batch run on the same dataset): landmark
    errors on common ids (anchors excluded) after an SE(2) alignment of the run's
    trajectory onto the reference trajectory (the same rotation and translation applied to
    the landmarks), the aligned ATE and heading RMSE (``ref_ate_rmse_se2``,
    ``ref_heading_rmse_se2``). Runs whose dataset has no usable reference get no ``ref_*``
    metrics. Returns the references.

    ``reference`` (a converged reference run, e.g. on the same data with other anchors)
    is used for every run instead of choosing one per dataset.
    """
    if reference is None:
        refs = choose_references(records)
    else:
        why = choose_references([reference]).get(
            (dataset_group(reference), reference.spec.dataset.seed),
            Reference(reference, f"`{reference.spec.display}`"))
        if why.record is None:
            raise ValueError(f"the given reference is not usable: {why.reason}")
        refs = {(dataset_group(r), r.spec.dataset.seed): why for r in records}
    for r in records:
        for k in [k for k in r.metrics if k.startswith("ref_")]:
            del r.metrics[k]
        key = (dataset_group(r), r.spec.dataset.seed)
        ref = refs.get(key)
        if ref is None or ref.record is None or not r.ok or r.trajectory is None:
            continue
        rr = ref.record
        if rr.trajectory is None:
            raise ValueError(f"the reference run `{rr.spec.display}` has no trajectory")
        est, rt = r.trajectory.final, rr.trajectory.final
        if est.shape != rt.shape:
            continue
        te = M.trajectory_error(est, rt, align="se2")
        theta, t = te["align_theta"], np.array([te["align_tx"], te["align_ty"]])
        r.metrics.update(ref_ate_rmse_se2=te["ate_rmse"], ref_heading_rmse_se2=te["heading_rmse"])
        ref_map = solution_map(rr)
        if r.final is not None and len(r.final) and ref_map is not None and len(ref_map):
            mean = M.apply_se2(theta, t, r.final.mean)
            acc = M.landmark_accuracy(LandmarkEstimates(ids=r.final.ids, mean=mean),
                                      ref_map.ids, ref_map.mean)
            acc.pop("per_landmark")
            r.metrics.update({f"ref_{k}": v for k, v in acc.items()})
    return refs


# ============================================================================ aggregates
def _ok(records: Sequence[RunRecord]) -> list[RunRecord]:
    return [r for r in records if r.ok]


def consistency(runs: Sequence[RunRecord], alpha: float = 0.05) -> dict[str, float]:
    """NEES over the Monte Carlo runs (seeds) of one method on one dataset recipe.

    Pose: the NEES at each checkpoint averaged over the runs is tested against the
    two-sided ``1 - alpha`` chi-square bounds for 3 dof (fraction of checkpoints
    inside); landmarks: the average final NEES over all landmarks and runs against the
    bounds for 2 dof with that many samples.
    """
    out: dict[str, float] = {}
    ok = _ok(runs)
    pn = [a for r in ok if (a := pose_nees(r)) is not None]
    if pn and len({len(a) for a in pn}) == 1 and len(pn[0]) > 1:
        t = M.anees_test(np.stack(pn)[:, 1:], 3, alpha)  # checkpoint 0 is the prior
        out.update(pose_anees=t["anees"], pose_anees_lo=t["lo"], pose_anees_hi=t["hi"],
                   pose_frac_inside=t["frac_inside"], n_runs=t["n_runs"])
    good = [r for r in ok if np.isfinite(r.metrics.get("lm_nees_mean", math.nan))]
    n = sum(int(r.metrics.get("lm_nees_n", 0) or 0) for r in good)
    if n:
        tot = sum(r.metrics["lm_nees_mean"] * r.metrics["lm_nees_n"] for r in good)
        lo, hi = M.nees_bounds(2, n, alpha)
        out.update(lm_anees=tot / n, lm_anees_lo=lo, lm_anees_hi=hi, lm_nees_samples=n)
    return out


def _mean_std(vals: Sequence[float | None]) -> tuple[float, float, int]:
    a = np.array([v for v in vals if v is not None], dtype=float)
    a = a[np.isfinite(a)]
    if not len(a):
        return math.nan, math.nan, 0
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0, int(len(a))


def by_dataset_method(records: Sequence[RunRecord]) -> dict[str, dict[str, list[RunRecord]]]:
    """Non-scaling runs grouped by dataset recipe and method display name."""
    out: dict[str, dict[str, list[RunRecord]]] = {}
    for r in records:
        if r.spec.dataset.size is not None:
            continue
        out.setdefault(dataset_group(r), {}).setdefault(r.spec.display, []).append(r)
    return out


def summary_table(records: Sequence[RunRecord]) -> list[dict[str, Any]]:
    """Mean and standard deviation over seeds of every metric, per dataset and method
    (``has_truth``; ``joint_anchors``: the anchors are estimated jointly, :func:`joint_anchors`)."""
    rows = []
    for dkey, by_m in by_dataset_method(records).items():
        for meth, rs in by_m.items():
            ok = _ok(rs)
            row: dict[str, Any] = {"dataset_key": dkey, "dataset": rs[0].spec.dataset.label(),
                                   "method": meth, "runs": len(rs), "ok": len(ok),
                                   "failed": sum(r.status == STATUS_FAILED for r in rs),
                                   "timeout": sum(r.status == STATUS_TIMEOUT for r in rs),
                                   "seeds": sorted({r.spec.seed for r in rs})}
            keys = {k for r in ok for k, v in r.metrics.items()
                    if isinstance(v, int | float) and not isinstance(v, bool)}
            for k in sorted(keys):
                m, s, _ = _mean_std([r.metrics.get(k) for r in ok])
                row[k] = m
                row[f"{k}_std"] = s
            row["has_truth"] = any(r.dataset is not None and r.dataset.has_truth for r in ok)
            row["joint_anchors"] = any(joint_anchors(r.dataset) for r in rs)
            row.update(consistency(rs))
            rows.append(row)
    return rows


#: A log-log slope is fitted only when the abscissa spans at least this factor (a family
#: of constant density keeps the landmarks seen per step nearly constant: no slope then).
MIN_SPREAD = 2.0


def _slope_if_spread(x: NDArray[np.float64], y: NDArray[np.float64]) -> float:
    ok = np.isfinite(x) & (x > 0)
    if not ok.any() or x[ok].max() < MIN_SPREAD * x[ok].min():
        return math.nan
    return M.fit_loglog(x, y)[0]


#: Per-step time metrics that exist on both clocks (:func:`time_key`).
CLOCKED = frozenset({"step_median_us", "step_p95_us", "step_mean_us", "step_max_us",
                     "step_total_s", "step_median_full_us"})


def _metric(r: RunRecord, key: str, clock: str) -> float:
    """``r.metrics[key]``, read on ``clock`` where ``key`` is a per-step time."""
    return r.metrics.get(time_key(key, clock) if key in CLOCKED else key, math.nan)


def scaling_fits(records: Sequence[RunRecord], clock: str = "cpu"
                 ) -> dict[str, dict[str, dict[str, Any]]]:
    """Log-log least-squares slopes per scaling family and method.

    Slopes are fitted against the size parameter M and against the landmarks actually in
    the map at the end (``n_in_map_final``) and seen per step (``n_seen_mean``); per-step
    time is the median over the steps once the map is full, on ``clock`` (``"cpu"``, the
    default, or ``"wall"``). Slopes against an abscissa that spans less than
    :data:`MIN_SPREAD` are NaN.

    Returns
    -------
    dict
        ``{family: {method: {"sizes", "n_seeds", "clock", "skipped_sizes", "failed_sizes",
        "timeout_sizes", "slope_<metric>" (against M), "slope_<metric>_vs_map",
        "slope_<metric>_vs_seen", "intercept_step_median_full_us",
        "r2_step_median_full_us"}}}``.
    """
    out: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    groups: dict[tuple[str, str], list[RunRecord]] = defaultdict(list)
    for r in records:
        if r.spec.dataset.size is not None:
            groups[(r.spec.dataset.family or "?", r.spec.display)].append(r)
    for (fam, meth), rs in sorted(groups.items()):
        ok = _ok(rs)
        x = np.array([r.spec.dataset.size for r in ok], dtype=float)
        xm = np.array([r.metrics.get("n_in_map_final", math.nan) for r in ok], dtype=float)
        xs = np.array([r.metrics.get("n_seen_mean", math.nan) for r in ok], dtype=float)
        entry: dict[str, Any] = {
            "sizes": sorted({int(v) for v in x}),
            "skipped_sizes": sorted({r.spec.dataset.size for r in rs
                                     if r.status == STATUS_SKIPPED}),
            "failed_sizes": sorted({r.spec.dataset.size for r in rs
                                    if r.status == STATUS_FAILED}),
            "timeout_sizes": sorted({r.spec.dataset.size for r in rs
                                     if r.status == STATUS_TIMEOUT}),
            "n_seeds": len({r.spec.seed for r in ok}),
        }
        entry["clock"] = clock
        for key in ("step_median_full_us", "step_median_us", "lm_rmse", "mapper_rss_mb",
                    "wall_s"):
            y = np.array([_metric(r, key, clock) for r in ok], dtype=float)
            slope, b, r2 = M.fit_loglog(x, y)
            entry[f"slope_{key}"] = slope
            entry[f"slope_{key}_vs_map"] = _slope_if_spread(xm, y)
            entry[f"slope_{key}_vs_seen"] = _slope_if_spread(xs, y)
            if key == "step_median_full_us":
                entry["intercept_step_median_full_us"] = b
                entry["r2_step_median_full_us"] = r2
        out[fam][meth] = entry
    return dict(out)


def per_size_table(records: Sequence[RunRecord], family: str, clock: str = "cpu"
                   ) -> list[dict[str, Any]]:
    """Mean and std over seeds per (method, size) of one scaling family (per-step times on
    ``clock``); ``joint_anchors``: some run's dataset estimates its anchors jointly."""
    groups: dict[tuple[str, int], list[RunRecord]] = defaultdict(list)
    for r in records:
        if r.spec.dataset.family == family and r.spec.dataset.size is not None:
            groups[(r.spec.display, int(r.spec.dataset.size))].append(r)
    rows = []
    for (m, size), rs in sorted(groups.items()):
        ok = _ok(rs)
        row: dict[str, Any] = {"method": m, "size": size, "runs": len(rs), "ok": len(ok),
                               "statuses": sorted({r.status for r in rs})}
        row["joint_anchors"] = any(joint_anchors(r.dataset) for r in rs)
        for k in ("step_median_full_us", "step_median_us", "lm_rmse", "p_true_cell_mean",
                  "ate_rmse", "peak_rss_mb", "mapper_rss_mb", "wall_s", "harness_frac",
                  "n_in_map_final",
                  "n_seen_mean", "method_s", "lm_rmse_aligned", "lm_within_aligned_frac"):
            row[k], row[f"{k}_std"], _ = _mean_std([_metric(r, k, clock) for r in ok])
        rows.append(row)
    return rows
