"""The Markdown report of a results folder, its figures and trajectory files (rendering
only: every number comes from :mod:`compare.core.evaluate`; the aggregate files
``runs.csv`` and ``results.json`` are :mod:`compare.run.results`').

Layout of a results folder::

    report.md              tables + embedded figures, readable on its own
    results.json           configuration, versions, machine, seeds, every metric of every run
    runs.csv               one row per method x dataset x seed x size (same numbers as JSON)
    runs/<run_id>.npz      one typed, lossless run record per run (compare.core.record)
    trajectories/*.tum     each run's trajectory (and the ground truth) in TUM format
    figures/*.png, *.svg   map, error against time, convergence, step times, scaling

Numbers in ``runs.csv`` are written with ``repr`` (shortest round-trip form), so
they equal the JSON values exactly; NaN / non-finite values are empty cells in
the CSV and ``null`` in JSON.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from compare.core import evaluate as E
from compare.core import notes as N
from compare.core import verdict as V
from compare.core.record import (
    STATUS_FAILED,
    STATUS_OK,
    STATUS_SKIPPED,
    STATUS_TIMEOUT,
    STATUSES,
    RunRecord,
)
from compare.data.io import atomic_write_text, to_tum
from compare.report import plots
from compare.report.notes import (
    IDENTICAL_DATA_NOTE,
    construction_lines,
    floor_lines,
    warning_lines,
)
from compare.report.plots import method_colours
from compare.report.tables import fmt_value as _fmt
from compare.report.tables import md_table
from compare.report.verdict import verdict_lines
from compare.run.machine import environment
from compare.run.results import load_summary, report_clock, write_aggregates

__all__ = ["write_report", "budget_stops", "ALIGNED_TABLE", "truth_table", "FREE_FRAME_NOTE",
           "FIGURE_KINDS"]

#: Time columns of the head-to-head tables; ``{clock}`` keys and headers are set by
#: :func:`time_columns` (the report's clock first, the other clock's median beside it).
TIME_COLUMNS = [
    ("{clock}step_median_us", "step median, whole run, {Clock} (us)", ".4g"),
    ("{other}step_median_us", "step median, whole run, {Other} (us)", ".4g"),
    ("{clock}step_p95_us", "step p95, whole run, {Clock} (us)", ".4g"),
    ("{clock}step_total_s", "steps total, whole run, {Clock} (s)", ".3g"),
    ("finish_s", "finish (s)", ".3g"), ("final_query_s", "final answer (s)", ".3g"),
    ("harness_frac", "harness / method time", ".2f"),
]
_CLOCK_NAMES = {"cpu": "CPU", "wall": "wall"}


def time_columns(table: Sequence[tuple[str, str, str]], clock: str
                 ) -> list[tuple[str, str, str]]:
    """``table`` with its time columns on ``clock`` (``"cpu"`` or ``"wall"``)."""
    other = "wall" if clock == "cpu" else "cpu"
    sub = {"clock": "cpu_" if clock == "cpu" else "", "other": "cpu_" if other == "cpu" else "",
           "Clock": _CLOCK_NAMES[clock], "Other": _CLOCK_NAMES[other]}
    return [(k.format(**sub), h.format(**sub), f) for k, h, f in table]


#: (metric key, column header with unit, format) of the head-to-head table
TABLE = [
    ("lm_rmse", "lm RMSE (m)", ".3g"), ("lm_median", "lm median (m)", ".3g"),
    ("lm_max", "lm max (m)", ".3g"), ("lm_coverage", "mapped (fraction)", ".2f"),
    ("lm_argmax_rmse", "argmax RMSE (m)", ".3g"), ("p_true_cell_mean", "P(true cell)", ".2f"),
    ("anchor_rmse", "anchor RMSE (m)", ".3g"),
    ("ate_rmse", "ATE RMSE (m)", ".3g"), ("ate_rmse_se2", "ATE SE(2)-aligned (m)", ".3g"),
    ("ref_ate_rmse_se2", "ATE vs batch reference, SE(2) (m)", ".3g"),
    ("heading_rmse", "heading RMSE (rad)", ".3g"),
    ("conv_step_median", "conv. step (median)", "conv"), ("conv_frac", "converged (fraction)",
                                                          ".2f"),
    ("conv_p_step_median", "P-conv. step (median)", "conv_p"),
    ("gate_rejected_frac", "gate rejected (fraction)", ".2f"),
    ("a1_violated_frac", "A1 violated (fraction of observations)", ".2f"),
    *TIME_COLUMNS,
    ("peak_rss_mb", "peak RSS (MB)", ".4g"),
]
REF_TABLE = [
    ("ref_lm_rmse", "lm RMSE vs reference (m)", ".3g"),
    ("ref_lm_median", "lm median vs reference (m)", ".3g"),
    ("ref_lm_coverage", "mapped (fraction)", ".2f"),
    ("ref_ate_rmse_se2", "ATE vs reference, SE(2) (m)", ".3g"),
    ("ref_heading_rmse_se2", "heading vs reference (rad)", ".3g"),
    ("gate_rejected_frac", "gate rejected (fraction)", ".2f"),
    ("a1_violated_frac", "A1 violated (fraction of observations)", ".2f"),
    ("observability_inconsistent_updates", "inconsistent anchor updates", ".0f"),
    *TIME_COLUMNS,
    ("peak_rss_mb", "peak RSS (MB)", ".4g"),
]
_REF_KEYS = {k for k, _, _ in REF_TABLE if k.startswith("ref_")}
#: The map and pose errors after one SE(2) alignment: on a dataset whose anchors are
#: estimated jointly (no anchor fixes the frame) these lead its table; elsewhere they are
#: not shown (the absolute errors are the measure there).
ALIGNED_TABLE = [
    ("lm_rmse_aligned", "lm RMSE, aligned map (m)", ".3g"),
    ("lm_median_aligned", "lm median, aligned (m)", ".3g"),
    ("lm_max_aligned", "lm max, aligned (m)", ".3g"),
    ("lm_within_aligned_frac", "within half a cell, aligned (fraction)", ".2f"),
    ("anchor_rmse_aligned", "anchor RMSE, aligned (m)", ".3g"),
    ("ate_rmse_se2", "ATE SE(2)-aligned (m)", ".3g"),
    ("ref_ate_rmse_se2", "ATE vs batch reference, SE(2) (m)", ".3g"),
]
_ALIGNED_KEYS = {k for k, _, _ in ALIGNED_TABLE}
#: Why a dataset's table leads with the aligned figures.
FREE_FRAME_NOTE = ("Anchors estimated jointly: no anchor fixes the frame, so every method's "
                   "map and trajectory may drift rigidly; maps are compared after one SE(2) "
                   "alignment (the aligned columns first, the absolute errors after them).")


def truth_table(joint_anchors: bool) -> list[tuple[str, str, str]]:
    """The head-to-head columns on data with ground truth: :data:`TABLE`, led by
    :data:`ALIGNED_TABLE` where the anchors are estimated jointly."""
    if not joint_anchors:
        return list(TABLE)
    return ALIGNED_TABLE + [c for c in TABLE if c[0] not in _ALIGNED_KEYS]


def _load_lines(results: Sequence[RunRecord], clock: str) -> list[str]:
    """The report's first warning when the load exceeded the cores during the runs."""
    ld = load_summary(results)
    if not ld["overloaded_runs"]:
        return []
    n, tot = len(ld["overloaded_runs"]), sum(r.timings is not None for r in results)
    tail = ("the tables and slopes use CPU time, which the other processes change far less "
            "than wall time (a few tens of percent per run, through shared caches and "
            "cores); compare wall times only between runs of one sweep" if clock == "cpu" else
            "the tables and slopes use wall time (`--clock wall`), which then also measures "
            "the other processes: use the default CPU clock to compare methods")
    return [f"**Machine load.** The 1-minute load average exceeded the {ld['cpu_count']} "
            f"cores during {n} of {tot} runs (at most {ld['max_load_1min']:.3g}): {tail}.", ""]


def _tum_files(out: Path, results: Sequence[RunRecord]) -> dict[str, str]:
    paths: dict[str, str] = {}
    done_truth: set[str] = set()
    for r in _ok(results):
        if r.trajectory is None or r.dataset is None:
            continue
        times = r.dataset.times
        p = out / "trajectories" / f"{r.run_id}.tum"
        atomic_write_text(p, to_tum(r.trajectory.final, times))
        paths[r.run_id] = str(p.relative_to(out))
        key = r.spec.dataset.key()
        if r.dataset.true_poses is not None and key not in done_truth:
            done_truth.add(key)
            atomic_write_text(out / "trajectories" / f"truth__{key}.tum",
                              to_tum(r.dataset.true_poses, times))
    return paths


# ============================================================================ rendering
def _ok(results: Sequence[RunRecord]) -> list[RunRecord]:
    return [r for r in results if r.ok]




def _cell(row: Mapping[str, Any], key: str, fmt: str) -> str:
    """A table cell; convergence steps at checkpoint resolution show as ``<= N``."""
    if fmt in ("conv", "conv_p"):
        v = row.get(key)
        if v is None or not math.isfinite(v):
            return "-"
        res = row.get(f"{fmt}_resolution", 1.0)
        return f"{v:.0f}" if not (res and res > 1) else f"<= {v:.0f}"
    return _fmt(row.get(key), fmt, row.get(f"{key}_std"))


def _first_seed(rs: Sequence[RunRecord]) -> RunRecord | None:
    ok = sorted(_ok(rs), key=lambda r: r.spec.seed)
    return ok[0] if ok else None


FIGURE_KINDS = ("map", "cells", "error_vs_time", "convergence", "step_times")


def _dataset_figures(out: Path, dkey: str, by_m: Mapping[str, list[RunRecord]], colours,
                     kinds: Sequence[str], ref: E.Reference | None, clock: str = "cpu"
                     ) -> list[tuple[str, str]]:
    figs: list[tuple[str, str]] = []
    firsts = {m: r for m, rs in by_m.items() if (r := _first_seed(rs)) is not None}
    if not firsts:
        return figs
    any_r = next(iter(firsts.values()))
    ds = any_r.dataset
    has_truth = ds is not None and ds.has_truth
    ref_word = "truth" if has_truth else "reference"
    if ds is not None and ds.has_truth:
        ref_xy, ref_ids, ref_path = ds.truth_xy, ds.truth_ids, ds.true_poses
    elif ref is not None and ref.record is not None and ref.record.final is not None and \
            (ref_map := E.solution_map(ref.record)) is not None:  # its map and its anchors
        ref_xy, ref_ids = ref_map.mean, ref_map.ids
        ref_path = ref.record.trajectory.final if ref.record.trajectory is not None else None
    else:
        ref_xy = ref_ids = ref_path = None
    anchor_xy = None
    if ref_xy is not None and ref_ids is not None and ds is not None:
        anchor_xy = np.asarray(ref_xy)[np.isin(ref_ids, ds.anchor_ids)]
    if ref_xy is not None and len(ref_xy) > E.CURVE_CAP * 25:
        ref_xy = None  # too many points to draw usefully
    if "map" in kinds:
        n = len(firsts)
        ncols = min(3, n)
        nrows = math.ceil(n / ncols)
        fig, axes = plots.new_figure(nrows, ncols, width=4.5, height=4.2)
        for ax in axes.ravel()[n:]:
            ax.set_visible(False)
        for ax, (m, r) in zip(axes.ravel(), firsts.items(), strict=False):
            f = r.final
            plots.plot_map(ax, truth=ref_xy, true_path=ref_path,
                           path=r.trajectory.final if r.trajectory is not None else None,
                           estimate=None if f is None else f.mean,
                           cov=None if f is None else f.cov,
                           argmax=None if f is None else f.argmax, anchors=anchor_xy,
                           colour=colours[m], label=m, reference_label=ref_word)
            plots.set_title(ax, f"{m} (seed {r.spec.seed})")
        axes.ravel()[0].legend(fontsize="x-small", loc="upper right")
        fig.suptitle(plots.wrap_title(f"Map: {ref_word} and final estimates, 2-sigma ellipses "
                                      f"({any_r.spec.dataset.label()})"))
        plots.save_figure(fig, out / "figures" / f"map__{dkey}")
        figs.append((f"Map ({ref_word}, trajectories, final estimates with 2-sigma ellipses)",
                     f"figures/map__{dkey}.png"))
    disc = {m: r.final.cells for m, r in firsts.items() if r.final is not None
            and r.final.cells is not None and len(r.final) <= E.CURVE_CAP}
    if disc and "cells" in kinds:
        fig, axes = plots.new_figure(1, len(disc), width=4.8, height=4.2)
        for ax, (m, cd) in zip(axes.ravel(), disc.items(), strict=True):
            plots.plot_cell_distribution(ax, cd.grid, cd.offsets, cd.cells, cd.probs,
                                         truth=ds.truth_xy if ds is not None and ds.has_truth
                                         else None)
            plots.set_title(ax, f"{m}: P(cell) per landmark")
        plots.save_figure(fig, out / "figures" / f"cells__{dkey}")
        figs.append(("Per-landmark distributions over map cells (discrete methods)",
                     f"figures/cells__{dkey}.png"))
    pose_series, pose_band, lm_series = {}, {}, {}
    for m, rs in by_m.items():
        pe = [e[0] for r in _ok(rs) if (e := E.pose_errors(r)) is not None]
        if pe and len({len(a) for a in pe}) == 1:
            a = np.stack(pe)
            pose_series[m] = (np.arange(a.shape[1]), a.mean(0))
            pose_band[m] = (a.min(0), a.max(0))
        ck = [r.checkpoints for r in _ok(rs) if r.checkpoints is not None]
        if ck and len({len(c.steps) for c in ck}) == 1 and len(ck[0].steps):
            rm = np.stack([c.rmse for c in ck])
            n = np.isfinite(rm).sum(0)
            lm_series[m] = (ck[0].steps, np.where(n > 0, np.nansum(rm, 0) / np.maximum(n, 1),
                                                  np.nan))
    if (pose_series or lm_series) and "error_vs_time" in kinds:
        fig, axes = plots.new_figure(1, 2, width=6.0, height=4.2)
        plots.plot_series(axes[0, 0], pose_series, band=pose_band, ylabel="position error (m)",
                          xlabel="step", logy=True, colours=colours)
        plots.set_title(axes[0, 0], "Pose position error (mean over seeds, min-max band; "
                                    "smoothed trajectory for smoothers)")
        plots.plot_series(axes[0, 1], lm_series, ylabel="landmark RMSE, seen landmarks (m)",
                          xlabel="step", logy=True, colours=colours)
        plots.set_title(axes[0, 1], "Landmark RMSE at checkpoints (mean over seeds)")
        plots.save_figure(fig, out / "figures" / f"error_vs_time__{dkey}")
        figs.append(("Error against time", f"figures/error_vs_time__{dkey}.png"))
    panels = []
    for m, r in firsts.items():
        c = r.checkpoints
        if c is not None and c.error is not None and c.error.size:
            panels.append((m, c, "error", c.error))
            if c.p_true is not None:
                panels.append((m, c, "p_true", c.p_true))
    if panels and "convergence" in kinds:
        ncols = min(3, len(panels))
        nrows = math.ceil(len(panels) / ncols)
        fig, axes = plots.new_figure(nrows, ncols, width=4.6, height=3.6)
        for ax in axes.ravel()[len(panels):]:
            ax.set_visible(False)
        for ax, (m, c, key, curve) in zip(axes.ravel(), panels, strict=False):
            if key == "error":
                plots.plot_convergence(ax, c.steps, curve, threshold=c.error_threshold,
                                       ids=c.ids, logy=True, ylabel="landmark error (m)")
                plots.set_title(ax, f"{m}: landmark error")
            else:
                plots.plot_convergence(ax, c.steps, curve, threshold=c.p_threshold,
                                       ids=c.ids, ylabel="P(true cell)")
                plots.set_title(ax, f"{m}: P(true cell)")
        plots.save_figure(fig, out / "figures" / f"convergence__{dkey}")
        figs.append(("Convergence of each landmark's estimate (one line per landmark; the "
                     "last checkpoint is after finish())", f"figures/convergence__{dkey}.png"))
    times = {m: np.concatenate([r.timings.step_times_ns(clock).astype(float) / 1e3
                                for r in _ok(rs) if r.timings is not None] or [np.zeros(0)])
             for m, rs in by_m.items()}
    if any(len(t) for t in times.values()) and "step_times" in kinds:
        fig, axes = plots.new_figure(1, 1, width=max(5.0, 1.2 * len(times)), height=4.0)
        plots.plot_step_times(axes[0, 0], times, colours=colours)
        plots.set_title(axes[0, 0], f"{_CLOCK_NAMES[clock]} time per step call, whole run "
                        f"(5-95 % whiskers, all seeds)")
        plots.save_figure(fig, out / "figures" / f"step_times__{dkey}")
        figs.append(("Per-step time distributions", f"figures/step_times__{dkey}.png"))
    return figs


def budget_stops(results: Sequence[RunRecord], family: str) -> dict[str, dict[str, Any]]:
    """Where the sweep's time budget stopped each method on one scaling family.

    Returns
    -------
    dict
        ``{method: {"size": smallest size timed out or skipped, "timeout": sorted sizes
        timed out, "skipped": sorted sizes skipped}}``, only methods the budget stopped.
    """
    out: dict[str, dict[str, Any]] = {}
    for r in results:
        if r.spec.dataset.family != family or r.spec.dataset.size is None or \
                r.status not in (STATUS_TIMEOUT, STATUS_SKIPPED):
            continue
        e = out.setdefault(r.spec.display, {"timeout": set(), "skipped": set()})
        e["timeout" if r.status == STATUS_TIMEOUT else "skipped"].add(int(r.spec.dataset.size))
    return {m: {"size": min(e["timeout"] | e["skipped"]), "timeout": sorted(e["timeout"]),
                "skipped": sorted(e["skipped"])} for m, e in out.items()}


def _full_windows(results: Sequence[RunRecord], family: str) -> dict[tuple[str, int], str]:
    """The "map full" window of each (method, size) of a scaling family, as the steps the
    per-step time is taken over: ``"first-last of T"`` (the median over seeds)."""
    groups: dict[tuple[str, int], list[RunRecord]] = {}
    for r in _ok(results):
        if r.spec.dataset.family == family and r.spec.dataset.size is not None:
            groups.setdefault((r.spec.display, int(r.spec.dataset.size)), []).append(r)
    out = {}
    for key, rs in groups.items():
        start = np.median([r.metrics.get("full_from_step", np.nan) for r in rs])
        T = np.median([r.metrics.get("n_steps", np.nan) for r in rs])
        if np.isfinite(start) and np.isfinite(T) and T > 0:
            out[key] = f"{start + 1:.0f}-{T:.0f} of {T:.0f} ({1 - start / T:.0%})"
    return out


def _first_line(text: str | None) -> str:
    return ((text or "").splitlines() or [""])[0].replace("|", "/")


#: How the scaling table names the statuses the time budget gives.
_BUDGET_NOTE = {STATUS_TIMEOUT: "timeout (stopped by the budget)",
                STATUS_SKIPPED: "skipped (budget)"}


def _budget_section(results: Sequence[RunRecord]) -> list[str]:
    """Runs the per-run time budget stopped (``timeout``) or kept from starting
    (``skipped``): the budget doing its job, reported apart from failures."""
    stopped = sorted((r for r in results if r.status in (STATUS_TIMEOUT, STATUS_SKIPPED)),
                     key=lambda r: (r.spec.display, r.spec.dataset.family or "",
                                    r.spec.dataset.size or 0, r.spec.seed))
    if not stopped:
        return []
    lines = ["## Stopped by the time budget", "",
             "Not failures: a run past the sweep's per-run budget of the method's CPU time "
             "(construction and steps) stops after its "
             "current step (`timeout`, its partial timings kept), and a scaling sweep then "
             "skips the method's larger sizes, as it does a size whose method time projected "
             "from two smaller sizes exceeds the budget (`skipped`).", ""]
    for fam in sorted({r.spec.dataset.family for r in stopped
                       if r.spec.dataset.size is not None and r.spec.dataset.family is not None}):
        for m, e in budget_stops(results, fam).items():
            parts = [f"timed out at M = {', '.join(map(str, e['timeout']))}"
                     if e["timeout"] else "",
                     f"skipped at M = {', '.join(map(str, e['skipped']))}"
                     if e["skipped"] else ""]
            lines.append(f"- {m} on family `{fam}`: stopped by the budget from M = "
                         f"{e['size']} ({'; '.join(p for p in parts if p)}).")
    lines.append("")
    lines.append(md_table(
        ["method", "dataset", "seed", "status", "steps done",
         "step median, steps done, CPU (us)", "step median, map full, CPU (us)",
         "landmark error (m)", "why"],
        [[r.spec.display, r.spec.dataset.label(), str(r.spec.seed), r.status,
          (f"{r.diagnostics.steps_done}/{r.dataset.n_steps}"
           if r.status == STATUS_TIMEOUT and r.dataset is not None else "-"),
          _partial(r, "cpu_step_median_us", ".4g"),
          _partial(r, "cpu_step_median_full_us", ".4g", "- (stopped before the map was full)"),
          _partial(r, _accuracy_key(r), ".3g"),
          _first_line(r.reason or r.error)] for r in stopped]))
    lines += ["Every number of a timed-out run covers only the steps it did (`(partial)`; "
              "`partial` = true in `runs.csv` and `results.json`): its map and trajectory are "
              "those of the moment it stopped.", ""]
    return lines


def _accuracy_key(r: RunRecord) -> str:
    """The landmark-error metric of ``r``'s dataset (as the verdict's)."""
    return E.accuracy_key(*E.truth_and_frame([r]))


def _partial(r: RunRecord, key: str, fmt: str, missing: str = "-") -> str:
    """A timed-out run's metric, marked ``(partial)``; ``missing`` without one."""
    if r.status != STATUS_TIMEOUT:
        return "-"
    v = r.metrics.get(key)
    if v is None or not math.isfinite(v):
        return missing
    return f"{_fmt(v, fmt)} (partial)"


def _size(r: RunRecord) -> int:
    """A scaling run's size (every scaling recipe has one)."""
    size = r.spec.dataset.size
    assert size is not None, f"{r.run_id}: a scaling run without a size"
    return size


def _scaling_figures(out: Path, results: Sequence[RunRecord], colours, clock: str = "cpu"
                     ) -> list[tuple[str, str]]:
    figs = []
    fams = sorted({r.spec.dataset.family for r in results if r.spec.dataset.size is not None
                   and r.spec.dataset.family is not None})
    for fam in fams:
        rs = [r for r in _ok(results) if r.spec.dataset.family == fam]
        stopped = budget_stops(results, fam)
        if not rs and not stopped:
            continue
        meths = list(dict.fromkeys(r.spec.display for r in rs))
        # no anchor fixes the frame: every map drifts rigidly, compare after one alignment
        joint = any(E.joint_anchors(r.dataset) for r in rs)
        acc_key, acc_lab = (("lm_rmse_aligned", "landmark RMSE, SE(2)-aligned map (m)")
                            if joint else ("lm_rmse", "landmark RMSE (m)"))
        fig, axes = plots.new_figure(1, 3, width=5.2, height=4.2)
        step_key = E.time_key("step_median_full_us", clock)
        for ax, key, lab in ((axes[0, 0], step_key,
                              f"median {_CLOCK_NAMES[clock]} time per step, map full (us)"),
                             (axes[0, 1], acc_key, acc_lab),
                             (axes[0, 2], "mapper_rss_mb", "mapper peak RSS above baseline (MB)")):
            data = {m: ([r.metrics.get("n_in_map_final", _size(r)) for r in rs
                         if r.spec.display == m],
                        [r.metrics.get(key, np.nan) for r in rs if r.spec.display == m])
                    for m in meths}
            plots.plot_scaling(ax, data, ylabel=lab, xlabel="landmarks in the map",
                               colours=colours,
                               stopped={m: v["size"] for m, v in stopped.items()})
        plots.set_title(axes[0, 0], f"Per-step time, family '{fam}'")
        plots.set_title(axes[0, 1], "Accuracy")
        plots.set_title(axes[0, 2], "Memory")
        plots.save_figure(fig, out / "figures" / f"scaling__{fam}")
        figs.append((f"Scaling, family '{fam}' (log-log against the landmarks in the map at "
                     f"the end, fitted slopes, min-max over seeds; a dashed vertical line marks "
                     f"the size at which a method was stopped by the per-run time budget)",
                     f"figures/scaling__{fam}.png"))
        if not rs:
            continue
        fig, axes = plots.new_figure(1, 1, width=6.5, height=4.8)
        cost_data = {m: (np.array([r.metrics.get(step_key, np.nan) for r in rs
                                   if r.spec.display == m]),
                         np.array([r.metrics.get(acc_key, np.nan) for r in rs
                                   if r.spec.display == m]),
                         np.array([r.spec.dataset.size for r in rs if r.spec.display == m]))
                     for m in meths}
        plots.plot_accuracy_vs_cost(axes[0, 0], cost_data, colours=colours, ylabel=acc_lab,
                                    xlabel=f"median {_CLOCK_NAMES[clock]} time per step, map "
                                           f"full (us)")
        plots.set_title(axes[0, 0], f"Accuracy against cost, family '{fam}'")
        plots.save_figure(fig, out / "figures" / f"accuracy_vs_cost__{fam}")
        figs.append((f"Accuracy against cost, family '{fam}': landmark RMSE"
                     f"{' of the SE(2)-aligned map' if joint else ''} against the median "
                     f"per-step {_CLOCK_NAMES[clock]} time once the map is full, one point per "
                     f"method and size M "
                     f"(down and to the left is better; sizes a method was stopped at by the "
                     f"time budget have no point, see 'Stopped by the time budget')",
                     f"figures/accuracy_vs_cost__{fam}.png"))
    return figs


def _reference_lines(refs: Mapping[tuple[str, int], E.Reference]) -> list[str]:
    refs = {k: v for k, v in refs.items() if not v.with_truth}  # simulation: in its section
    if not refs:
        return []
    lines = ["**Reference on data without ground truth.**", ""]
    shared: dict[str, list[tuple[str, int]]] = {}
    for key, ref in sorted(refs.items()):
        if ref.record is not None:
            shared.setdefault(ref.record.run_id, []).append(key)
    done: set[str] = set()
    for (dkey, seed), ref in sorted(refs.items()):
        why = ref.reason[:1].upper() + ref.reason[1:]
        rid = ref.record.run_id if ref.record is not None else None
        if rid is not None and len(shared[rid]) > 1:
            if rid in done:
                continue
            done.add(rid)
            lines.append(f"- every dataset here ({len(shared[rid])} recipes): Reference: "
                         f"{ref.reason}.")
            continue
        lines.append(f"- {dkey} (dataset seed {seed}): "
                     + (f"Reference: {ref.reason}." if ref.usable else f"{why}; the "
                        f"'vs reference' columns are left empty."))
    lines.append("")
    return lines


def _main_cell(row: Mapping[str, Any], key: str, fmt: str) -> str:
    """A main-table cell: 3 significant digits, the spread to 2; ``"ms"``: microseconds
    shown in milliseconds."""
    v, sd = row.get(key), row.get(f"{key}_std")
    if fmt == "ms":
        v = v / 1e3 if isinstance(v, float) else v
        sd = sd / 1e3 if isinstance(sd, float) else sd
        fmt = ".3g"
    return _fmt(v, fmt, sd, std_fmt=".2g")


#: At most this many columns in a dataset's main table (method and ok/runs included).
MAIN_TABLE_MAX = 8


def main_columns(has_truth: bool, joint: bool, clock: str) -> list[tuple[str, str, str]]:
    """The main table's columns of a dataset: the verdict's criteria (landmark error,
    aligned where the anchors are joint or against the reference without truth; pose
    error; per-step time once the map is full; memory) and, with ground truth, the share
    of the map it stands for; 3 significant digits, units in the headers."""
    Clock = _CLOCK_NAMES[clock]
    step = (E.time_key("step_median_full_us", clock), f"per-step time, map full, {Clock} (ms)",
            "ms")
    mem = ("peak_rss_mb", "peak RSS (MB)", ".3g")
    if joint:
        cols = [("lm_rmse_aligned", "lm RMSE, aligned map (m)", ".3g"),
                ("lm_within_aligned_frac", "within half a cell, aligned (fraction)", ".3g"),
                ("ate_rmse_se2", "ATE SE(2)-aligned (m)", ".3g"),
                ("p_true_cell_mean", "P(true cell)", ".3g"), step, mem]
    elif has_truth:
        cols = [("lm_rmse", "lm RMSE (m)", ".3g"), ("lm_coverage", "mapped (fraction)", ".3g"),
                ("ate_rmse", "ATE RMSE (m)", ".3g"), ("p_true_cell_mean", "P(true cell)", ".3g"),
                step, mem]
    else:
        cols = [("ref_lm_rmse", "lm RMSE vs reference (m)", ".3g"),
                ("ref_lm_coverage", "mapped (fraction)", ".3g"),
                ("ref_ate_rmse_se2", "ATE vs reference, SE(2) (m)", ".3g"),
                ("gate_rejected_frac", "gate rejected (fraction)", ".3g"), step, mem]
    assert len(cols) + 2 <= MAIN_TABLE_MAX
    return cols


def write_report(out_dir: str | Path, results: Sequence[RunRecord],
                 config: Mapping[str, Any] | None = None, *, title: str | None = None,
                 figures: bool = True, preamble: Sequence[str] | Callable[[], Sequence[str]]
                 | None = None, figure_kinds: Sequence[str] = FIGURE_KINDS,
                 reference: RunRecord | None = None) -> Path:
    """Write every output of a results folder; returns the path of ``report.md``.

    ``preamble`` lines (Markdown, or a function giving them, called after the reference
    metrics are computed) are placed after the header, before the tables;
    ``figure_kinds`` selects the per-dataset figures (a subset of :data:`FIGURE_KINDS`);
    ``reference`` is one reference run for every run (the anchor sweep).
    """
    out = Path(out_dir)
    config = dict(config or {})
    clock = report_clock(config)
    refs = write_aggregates(out, results, config, reference=reference)
    if callable(preamble):
        preamble = preamble()
    tum = _tum_files(out, results)
    colours = method_colours([r.spec.display for r in results])
    env = environment()
    v = env["versions"]
    lines = [f"# {title or 'splam comparison report'}", ""]
    lines += _reference_lines(refs)
    lines += _load_lines(results, clock)
    lines.append(f"Generated {datetime.now(UTC).isoformat(timespec='seconds')}"
                 + (f" by `{config['command']}`" if config.get("command") else "") + ".")
    pkg = env.get("package") or {}
    lines.append(f"{pkg.get('name', 'hybrid-splam')} {pkg.get('version') or '(not installed)'}"
                 + (f" (commit {pkg['commit']})" if pkg.get("commit") else " (no git commit)")
                 + f"; Python {v['python']}, numpy {v['numpy']}, scipy {v['scipy']}, "
                 f"gtsam {v['gtsam']}, numba {v.get('numba')}; {env['machine']['platform']}, "
                 f"{env['machine']['cpu_count']} CPUs"
                 + (f", threads {env['threads']}" if env.get("threads") else "")
                 + ". Every number is in `results.json` and `runs.csv`; per-run records in "
                 "`runs/`.")
    counts = {s: sum(r.status == s for r in results) for s in STATUSES}
    lines.append(f"Runs: {counts[STATUS_OK]} ok, {counts[STATUS_FAILED]} failed, "
                 f"{counts[STATUS_TIMEOUT]} timed out, {counts[STATUS_SKIPPED]} skipped.")
    lines.append("")
    lines += list(preamble or [])
    lines += verdict_lines(V.dataset_verdicts(results, clock), V.scaling_verdicts(results, clock))
    lines += warning_lines(N.run_warnings(results))
    floors = N.cell_floors(results)
    built = N.by_construction(results, refs)
    summary = E.summary_table(results)
    by_dm = E.by_dataset_method(results)
    appendix: list[tuple[str, str]] = []  # (dataset label, its table of every column)
    for dkey, by_m in by_dm.items():
        rows = [s for s in summary if s["dataset_key"] == dkey]
        label = rows[0]["dataset"] if rows else dkey
        seeds = sorted({sd for s in rows for sd in s["seeds"]})
        same = any(V.identical_data(rs) for rs in by_m.values())
        lines += [f"## {label}", "", f"Seeds: {', '.join(map(str, seeds))} (mean ± standard "
                  f"deviation over seeds where more than one)."
                  + (f" {IDENTICAL_DATA_NOTE}" if same else "")]
        has_truth = any(s.get("has_truth", 0) for s in rows)
        joint = has_truth and any(s.get("joint_anchors", False) for s in rows)
        table = time_columns(truth_table(joint) if has_truth else REF_TABLE, clock)
        dref = [ref for (k, _), ref in refs.items() if k == dkey]
        if joint:
            lines.append(FREE_FRAME_NOTE)
        if has_truth and dref and all(ref.usable for ref in dref):
            lines.append(f"Poses are also compared with the converged batch reference "
                         f"({dref[0].reason}) after an SE(2) alignment of each trajectory onto "
                         f"it (`ATE vs batch reference`).")
        if not has_truth:
            if dref and all(ref.usable for ref in dref):
                lines.append("No ground truth: compared with the reference "
                             f"({dref[0].reason}) after an SE(2) alignment of each trajectory "
                             "onto it.")
            else:
                why = dref[0].reason if dref else "no reference run"
                lines.append(f"No ground truth and {why}: the 'vs reference' columns are "
                             f"empty.")
        lines.append("")
        lines += construction_lines([b for b in built if b.dataset_key == dkey])
        cols = [c for c in table if (c[0] in _REF_KEYS and not has_truth) or
                any(math.isfinite(s.get(c[0], float("nan"))) for s in rows)]
        main = [c for c in main_columns(has_truth, joint, clock)
                if (c[0] in _REF_KEYS and not has_truth)
                or any(math.isfinite(s.get(c[0], float("nan"))) for s in rows)]
        header = ["method", "ok/runs"] + [h for _, h, _ in main]
        body = [[s["method"], f"{s['ok']}/{s['runs']}"]
                + [_main_cell(s, k, f) for k, _, f in main]
                for s in rows]
        lines.append(md_table(header, body))
        n_app = len(appendix) + 1
        lines += [f"The columns the verdict uses; every column is in appendix table A{n_app} "
                  "(end of the report) and in `runs.csv`.", ""]
        appendix.append((label, md_table(
            ["method", "ok/runs"] + [h for _, h, _ in cols],
            [[s["method"], f"{s['ok']}/{s['runs']}"] + [_cell(s, k, f) for k, _, f in cols]
             for s in rows])))
        lines += floor_lines(floors.get(dkey, []))
        res_ = {v for s in rows if (v := s.get("conv_resolution"))}
        if res_ and max(res_) > 1:
            lines += [f"Convergence steps marked `<= N` are known to checkpoint resolution "
                      f"({max(res_):.0f} steps): the landmark converged after step "
                      f"N - {max(res_):.0f} and by step N.", ""]
        if any(s["method"] == E.REFERENCE_METHOD or s["method"].startswith("batch")
               for s in rows):
            lines += ["The batch smoother's trajectory and NEES are those of its optimum "
                      "(per-step online estimates and their consistency do not apply to it).",
                      ""]
        cons = [s for s in rows if "pose_anees" in s or "lm_anees" in s]
        if cons:
            lines += ["Consistency (NEES over the seeds as Monte Carlo runs; two-sided 95 % "
                      "chi-square bounds; pose NEES at the checkpoints):", ""]
            body = []
            for s in cons:
                pa = (f"{_fmt(s.get('pose_anees'), '.3g')} [{_fmt(s.get('pose_anees_lo'), '.3g')}"
                      f", {_fmt(s.get('pose_anees_hi'), '.3g')}]") if "pose_anees" in s else "-"
                la = (f"{_fmt(s.get('lm_anees'), '.3g')} [{_fmt(s.get('lm_anees_lo'), '.3g')}, "
                      f"{_fmt(s.get('lm_anees_hi'), '.3g')}]") if "lm_anees" in s else "-"
                body.append([s["method"], pa, _fmt(s.get("pose_frac_inside"), ".2f"), la])
            lines.append(md_table(["method", "pose ANEES (3 dof) [bounds]",
                                    "checkpoints inside bounds",
                                    "landmark ANEES (2 dof) [bounds]"], body))
        if figures:
            ref = dref[0] if dref else None
            for cap, path in _dataset_figures(out, dkey, by_m, colours, figure_kinds, ref,
                                              clock):
                lines += [f"**{cap}**", "", f"![{cap}]({path})", ""]
    fits = E.scaling_fits(results, clock)
    for fam, fit_by_m in fits.items():
        lines += [f"## Scaling: family `{fam}`", "",
                  f"Least-squares slopes in log-log over every seed's run: per-step time "
                  f"({_CLOCK_NAMES[clock]} time) is the "
                  "median over the steps after the last landmark entered the map (or the last "
                  f"{E.TAIL_FRACTION:.0%} of the steps when that window is shorter than 5 % of "
                  "the run), against the size parameter M, the landmarks actually in the map at "
                  "the end, and the landmarks seen per step. The per-size table gives that "
                  "window (steps counted from 1): on `coverage` it is the last fifth of the "
                  "run, the second pass over the first lanes, with every one of the M "
                  "landmarks in the map.", ""]
        body = [[m, ", ".join(map(str, e["sizes"])) or "-", str(e["n_seeds"]),
                 _fmt(e["slope_step_median_full_us"], ".2f"),
                 _fmt(e["slope_step_median_full_us_vs_map"], ".2f"),
                 _fmt(e["slope_step_median_full_us_vs_seen"], ".2f"),
                 _fmt(e["r2_step_median_full_us"], ".3f") if len(e["sizes"]) >= 3 else "-",
                 _fmt(e["slope_wall_s"], ".2f"), _fmt(e["slope_lm_rmse"], ".2f"),
                 _fmt(e["slope_mapper_rss_mb"], ".2f"),
                 ", ".join(map(str, e["timeout_sizes"])) or "-",
                 ", ".join(map(str, e["skipped_sizes"])) or "-",
                 ", ".join(map(str, e["failed_sizes"])) or "-"] for m, e in fit_by_m.items()]
        lines.append(md_table(["method", "sizes run", "seeds",
                                "slope: time/step (map full) vs M", "vs map size",
                                "vs seen per step", "R^2", "slope: run wall",
                                "slope: lm RMSE", "slope: memory", "budget: timed out at",
                                "budget: skipped at", "failed sizes"], body))
        rows = E.per_size_table(results, fam, clock)
        window = _full_windows(results, fam)
        sfloors = N.size_floors(results, fam)
        joint = any(r["joint_anchors"] for r in rows)
        if joint:
            lines += [FREE_FRAME_NOTE, ""]
        body = [[r["method"], str(r["size"]), f"{r['ok']}/{r['runs']}",
                 _fmt(r["n_in_map_final"], ".0f"), _fmt(r["n_seen_mean"], ".3g"),
                 window.get((r["method"], r["size"]), "-"),
                 _fmt(r["step_median_full_us"], ".4g", r["step_median_full_us_std"]),
                 *([_fmt(r["lm_rmse_aligned"], ".3g", r["lm_rmse_aligned_std"]),
                    _fmt(r["lm_within_aligned_frac"], ".2f")] if joint else []),
                 _fmt(r["lm_rmse"], ".3g", r["lm_rmse_std"]),
                 *([_fmt(sfloors[(r["method"], r["size"])][0], ".3g")
                    if (r["method"], r["size"]) in sfloors else "-"] if sfloors else []),
                 _fmt(r["p_true_cell_mean"], ".2f"), _fmt(r["ate_rmse"], ".3g"),
                 _fmt(r["peak_rss_mb"], ".4g"), _fmt(r["mapper_rss_mb"], ".3g"),
                 _fmt(r["wall_s"], ".3g"), _fmt(r["harness_frac"], ".2f"),
                 ", ".join(_BUDGET_NOTE.get(s, s) for s in r["statuses"] if s != STATUS_OK)
                 or "-"] for r in rows]
        lines.append(md_table(["method", "M", "ok/runs", "in map (end)", "seen per step",
                                "map-full window (steps)",
                                f"step median, map full, {_CLOCK_NAMES[clock]} (us)",
                                *(["lm RMSE, aligned map (m)",
                                   "within half a cell, aligned (fraction)"] if joint else []),
                                "lm RMSE (m)",
                                *(["discretisation floor (m)"] if sfloors else []),
                                "P(true cell)", "ATE (m)", "peak RSS (MB)",
                                "mapper peak RSS above baseline (MB)", "run wall (s)",
                                "harness / method time", "other statuses"], body))
        if sfloors:
            srcs = sorted({src for _, src in sfloors.values()})
            lines += ["`discretisation floor`: for a method whose point estimate is a "
                      "probability-weighted mean of cell centres, the RMS distance of a "
                      "landmark uniformly placed in a map cell to the cell's centre, where a "
                      "converged estimate sits (c/sqrt(6) = 0.408 c for square cells of side "
                      f"c; cells from {' or '.join(srcs)}): its landmark RMSE does not go "
                      "much below it.", ""]
        lines += ["(`run wall` includes building the dataset, the warm-up, construction, "
                  "`finish()`, the method's answers to the harness's queries and the "
                  "evaluation; for the batch smoother the optimisation happens in `finish()`. "
                  "`harness / method time` is the wall time of the harness's own bookkeeping "
                  "and evaluation relative to the method's own work (construction, steps, "
                  "`finish()`).)", ""]
    if figures:
        for cap, path in _scaling_figures(out, results, colours, clock):
            lines += [f"**{cap}**", "", f"![{cap}]({path})", ""]
    lines += _budget_section(results)
    failed = [r for r in results if r.status == STATUS_FAILED]
    if failed:
        lines += ["## Failed runs", ""]
        lines.append(md_table(
            ["method", "dataset", "seed", "status", "why"],
            [[r.spec.display, r.spec.dataset.label(), str(r.spec.seed), r.status,
              _first_line(r.error or r.reason)] for r in failed]))
        lines.append("Tracebacks are in `results.json` and the run records under `runs/`.")
        lines.append("")
    if tum:
        truth_note = ("ground truth as `truth__<dataset>.tum`; e.g. `evo_ape tum "
                      "trajectories/truth__... trajectories/<run>.tum`"
                      if any(r.dataset is not None and r.dataset.has_truth for r in _ok(results))
                      else "no ground truth (compare with the reference run's file)")
        lines += ["## Trajectories", "",
                  f"{len(tum)} trajectories in TUM format (`timestamp x y z qx qy qz qw`, "
                  f"z = 0, rotation about z) under `trajectories/`; {truth_note}.", ""]
    mem = next((r.memory.method for r in _ok(results) if r.memory.method), None)
    any_truth = any(r.dataset is not None and r.dataset.has_truth for r in _ok(results))
    any_ref = any(r.dataset is not None and not r.dataset.has_truth for r in _ok(results))
    any_joint = any_truth and any(E.joint_anchors(r.dataset) for r in _ok(results)
                                  if r.dataset is not None and r.dataset.has_truth)
    any_sim_ref = any(ref.usable and ref.with_truth for ref in refs.values())
    against = " or ".join(w for w, on in (("its simulated position", any_truth),
                                          ("the reference's estimate", any_ref)) if on) \
        or "its reference position"
    if appendix:
        lines += ["## Appendix: every column", ""]
        for i, (label, table_md) in enumerate(appendix, 1):
            lines += [f"**A{i}. {label}**", "", table_md]
    lines += ["## Definitions", "",
              "- Landmark error (m): Euclidean distance of each mapped landmark's point "
              "estimate (posterior mean; probability-weighted mean of cell centres for "
              f"discrete methods) to {against}; anchors excluded; "
              "`mapped` is the fraction of landmarks with an estimate. `argmax RMSE` uses the "
              "most probable cell's centre.",
              "- ATE (m): RMSE of the position error over the final trajectory (smoothed for "
              "smoothers, else the pose after each step), no alignment in simulation, an SE(2) "
              "alignment onto the reference trajectory on data without ground truth; heading "
              "RMSE (rad) of the wrapped heading error.",
              *(["- Aligned map (simulation, shown where the anchors are estimated "
                 "jointly): the run's whole map, its landmarks and its estimated anchors, is "
                 "aligned onto their simulated positions by one least-squares rigid SE(2) "
                 "transform over every mapped point; `lm RMSE, aligned map` (median, max) is "
                 "then the landmark error of the non-anchor landmarks, `anchor RMSE, aligned` "
                 "that of the anchors, and `within half a cell, aligned` the fraction of the "
                 "simulated non-anchor landmarks whose aligned estimate lies within half the "
                 "smaller side of a domain-grid cell of its simulated position (a landmark "
                 "without an estimate is not within)."] if any_joint else []),
              *(["- ATE vs batch reference (simulation, where a converged batch run exists "
                 "on the same dataset): the ATE after an SE(2) alignment of the trajectory "
                 "onto the batch solution's."] if any_sim_ref else []),
              *(["- Convergence step (simulation): first checkpoint after which the "
                 "landmark's error stays below the threshold (half the smaller side of a "
                 "domain-grid cell); `converged` is the fraction of seen landmarks that did; for "
                 "discrete methods `P-conv. step` is the first checkpoint after which P(true "
                 "cell) stays above 0.5."] if any_truth else []),
              f"- Time (us, s): around each `step` call only, in a worker process per run, "
              f"on three clocks: wall time (`time.perf_counter_ns`), the thread's CPU time "
              f"and the process's CPU time (used instead where the method ran threads of "
              f"its own). Tables, slopes and the accuracy-against-cost figure use "
              f"{_CLOCK_NAMES[clock]} time"
              + (" (the default; `--clock wall` selects wall time)" if clock == "cpu" else
                 " (`--clock wall`)") + ". The input checks run once when the dataset is "
              "built, the compiled kernels are loaded before the first step (`warmup_s`); "
              "the method's answers to the harness's queries (pose mean after each step, "
              "pose covariance and landmark means at checkpoints), its final answer "
              "(landmarks with covariances: `final answer`), the evaluation and the worker's "
              "start-up are timed apart. Each run records the load average at its start and "
              "end.",
              f"- Memory (MB): {mem or 'peak resident set size of the worker process'}."]
    text = "\n".join(lines) + "\n"
    report_path = out / "report.md"
    atomic_write_text(report_path, text)
    return report_path
