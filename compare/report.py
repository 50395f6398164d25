"""Aggregate files and the Markdown report of a results folder.

Layout of a results folder::

    report.md              tables + embedded figures, readable on its own
    results.json           configuration, versions, machine, seeds, every metric of every run
    runs.csv               one row per method x dataset x seed x size (same numbers as JSON)
    runs/<run_id>.json     one file per run, with the per-step arrays (written by the harness)
    trajectories/*.tum     each run's trajectory (and the ground truth) in TUM format
    figures/*.png, *.svg   map, error against time, convergence, step times, scaling

Numbers in ``runs.csv`` are written with ``repr`` (shortest round-trip form), so
they equal the JSON values exactly; NaN / non-finite values are empty cells in
the CSV and ``null`` in JSON.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from compare import metrics as M
from compare.harness import (
    REFERENCE_METHOD,
    STATUS_FAILED,
    STATUS_OK,
    STATUS_SKIPPED,
    RunResult,
    _atomic_write,
    _jsonable,
    environment,
    to_tum,
)

__all__ = ["flat_row", "add_reference_metrics", "scaling_fits", "summary_table",
           "consistency", "write_aggregates", "write_report", "LEAD_COLUMNS"]

SCHEMA_VERSION = 1
LEAD_COLUMNS = ["run_id", "method", "dataset", "dataset_key", "family", "size", "seed",
                "status", "error", "reason"]

#: (metric key, column header, format) of the head-to-head table
TABLE = [
    ("lm_rmse", "lm RMSE", ".3g"), ("lm_median", "lm median", ".3g"),
    ("lm_max", "lm max", ".3g"), ("lm_coverage", "mapped", ".2f"),
    ("lm_argmax_rmse", "argmax RMSE", ".3g"), ("p_true_cell_mean", "P(true cell)", ".2f"),
    ("anchor_rmse", "anchor RMSE", ".3g"),
    ("ate_rmse", "ATE RMSE", ".3g"), ("ate_rmse_se2", "ATE (SE(2)-aligned)", ".3g"),
    ("heading_rmse", "heading RMSE (rad)", ".3g"),
    ("conv_step_median", "conv. step (median)", ".0f"), ("conv_frac", "converged", ".2f"),
    ("conv_p_step_median", "P-conv. step", ".0f"),
    ("step_median_us", "step median (us)", ".4g"), ("step_p95_us", "step p95 (us)", ".4g"),
    ("step_total_s", "total (s)", ".3g"), ("finish_s", "finish (s)", ".3g"),
    ("peak_rss_mb", "peak RSS (MB)", ".4g"),
]
REF_TABLE = [
    ("ref_lm_rmse", "lm RMSE vs batch", ".3g"), ("ref_lm_median", "lm median vs batch", ".3g"),
    ("ref_lm_coverage", "mapped", ".2f"), ("ref_ate_rmse_se2", "ATE vs batch (SE(2))", ".3g"),
    ("ref_heading_rmse_se2", "heading vs batch", ".3g"),
    ("step_median_us", "step median (us)", ".4g"), ("step_p95_us", "step p95 (us)", ".4g"),
    ("step_total_s", "total (s)", ".3g"), ("finish_s", "finish (s)", ".3g"),
    ("peak_rss_mb", "peak RSS (MB)", ".4g"),
]


# ============================================================================ rows
def _dataset_group(res: RunResult) -> str:
    return res.spec.dataset.key(with_seed=False)


def flat_row(res: RunResult) -> dict[str, Any]:
    """One CSV row: identification columns, every scalar metric, ``stat_*`` counters."""
    ds = res.spec.dataset
    row: dict[str, Any] = {
        "run_id": res.run_id, "method": res.spec.display, "dataset": ds.label(),
        "dataset_key": _dataset_group(res), "family": ds.family, "size": ds.size,
        "seed": res.spec.seed, "status": res.status,
        "error": (res.error or "").splitlines()[0] if res.error else None,
        "reason": res.reason,
    }
    for k, v in res.metrics.items():
        if isinstance(v, bool | int | float | np.number | str) or v is None:
            row[k] = v
    for k, v in res.stats.items():
        if isinstance(v, bool | int | float | np.number | str) or v is None:
            row[f"stat_{k}"] = v
    return row


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    if isinstance(v, float | np.floating):
        return repr(float(v)) if math.isfinite(v) else ""
    if isinstance(v, np.integer):
        return str(int(v))
    return str(v)


def _csv_text(rows: Sequence[Mapping[str, Any]]) -> str:
    keys = list(LEAD_COLUMNS)
    rest = sorted({k for r in rows for k in r} - set(keys))
    keys += [k for k in rest if not k.startswith("stat_")] + [k for k in rest
                                                              if k.startswith("stat_")]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in rows:
        w.writerow([_csv_value(r.get(k)) for k in keys])
    return buf.getvalue()


# ============================================================================ analysis
def add_reference_metrics(results: Sequence[RunResult]) -> None:
    """``ref_*`` metrics against the ``batch`` run, for datasets without ground truth.

    For each run on a dataset without ground truth that has an ``ok`` batch run
    with the same dataset seed: landmark errors against the batch landmarks
    (common ids, anchors excluded) after an SE(2) alignment of the run's
    trajectory onto the batch trajectory (:func:`compare.metrics.align_se2`, the
    same rotation and translation applied to the landmarks), the aligned ATE and
    heading RMSE. The metrics are added in place (``ref_method`` says which).
    """
    refs: dict[tuple[str, int], RunResult] = {}
    for r in results:
        if (r.status == STATUS_OK and r.spec.method == REFERENCE_METHOD and not r.spec.config
                and "trajectory" in r.arrays):
            refs[(_dataset_group(r), r.spec.dataset.seed)] = r
    for r in results:
        if (r.status != STATUS_OK or r.metrics.get("has_truth", True)
                or "trajectory" not in r.arrays):
            continue
        ref = refs.get((_dataset_group(r), r.spec.dataset.seed))
        if ref is None:
            continue
        est = np.asarray(r.arrays["trajectory"], dtype=float)
        rt = np.asarray(ref.arrays["trajectory"], dtype=float)
        if est.shape != rt.shape:
            continue
        te = M.trajectory_error(est, rt, align="se2")
        theta, t = te["align_theta"], np.array([te["align_tx"], te["align_ty"]])
        r.metrics.update(ref_method=REFERENCE_METHOD, ref_ate_rmse_se2=te["ate_rmse"],
                         ref_heading_rmse_se2=te["heading_rmse"])
        ids = np.asarray(r.arrays.get("lm_ids", []), dtype=np.int64)
        if len(ids) and len(ref.arrays.get("lm_ids", [])):
            from hybrid.contract import LandmarkEstimates

            mean = M.apply_se2(theta, t, np.asarray(r.arrays["lm_mean"], dtype=float))
            anchors = np.asarray(r.arrays.get("anchor_ids", []), dtype=np.int64)
            acc = M.landmark_accuracy(LandmarkEstimates(ids=ids, mean=mean),
                                      np.asarray(ref.arrays["lm_ids"], dtype=np.int64),
                                      np.asarray(ref.arrays["lm_mean"], dtype=float),
                                      exclude_ids=anchors)
            acc.pop("per_landmark")
            r.metrics.update({f"ref_{k}": v for k, v in acc.items()})


def _ok(results: Sequence[RunResult]) -> list[RunResult]:
    return [r for r in results if r.status == STATUS_OK]


def scaling_fits(results: Sequence[RunResult]) -> dict[str, dict[str, dict[str, Any]]]:
    """Log-log least-squares slopes per scaling family and method.

    Returns
    -------
    dict
        ``{family: {method: {"sizes": [...], "slope_step_median_us", "slope_step_mean_us",
        "slope_lm_rmse", "slope_mapper_rss_mb", "intercept_step_median_us", "r2_step_median_us",
        "skipped_sizes": [...], "failed_sizes": [...]}}}``; slopes use every seed's point.
    """
    out: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    groups: dict[tuple[str, str], list[RunResult]] = defaultdict(list)
    for r in results:
        if r.spec.dataset.size is not None:
            groups[(r.spec.dataset.family or "?", r.spec.display)].append(r)
    for (fam, meth), rs in sorted(groups.items()):
        ok = _ok(rs)
        x = np.array([r.spec.dataset.size for r in ok], dtype=float)
        entry: dict[str, Any] = {
            "sizes": sorted({int(v) for v in x}),
            "skipped_sizes": sorted({r.spec.dataset.size for r in rs
                                     if r.status == STATUS_SKIPPED}),
            "failed_sizes": sorted({r.spec.dataset.size for r in rs
                                    if r.status == STATUS_FAILED}),
            "n_seeds": len({r.spec.seed for r in ok}),
        }
        for key in ("step_median_us", "step_mean_us", "lm_rmse", "mapper_rss_mb", "wall_s"):
            y = np.array([r.metrics.get(key, np.nan) for r in ok], dtype=float)
            slope, b, r2 = M.fit_loglog(x, y)
            entry[f"slope_{key}"] = slope
            if key == "step_median_us":
                entry["intercept_step_median_us"] = b
                entry["r2_step_median_us"] = r2
        out[fam][meth] = entry
    return dict(out)


def _mean_std(vals: Sequence[float]) -> tuple[float, float, int]:
    a = np.array([v for v in vals if v is not None], dtype=float)
    a = a[np.isfinite(a)]
    if not len(a):
        return float("nan"), float("nan"), 0
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0, int(len(a))


def _by_dataset_method(results: Sequence[RunResult]) -> dict[str, dict[str, list[RunResult]]]:
    out: dict[str, dict[str, list[RunResult]]] = {}
    for r in results:
        if r.spec.dataset.size is not None:
            continue
        out.setdefault(_dataset_group(r), {}).setdefault(r.spec.display, []).append(r)
    return out


def consistency(runs: Sequence[RunResult], alpha: float = 0.05) -> dict[str, float]:
    """NEES over the Monte Carlo runs (seeds) of one method on one dataset recipe.

    Pose: the per-step NEES averaged over the runs is tested against the
    two-sided ``1 - alpha`` chi-square bounds for 3 dof (fraction of steps
    inside); landmarks: the average final NEES over all landmarks and runs
    against the bounds for 2 dof with that many samples.
    """
    out: dict[str, float] = {}
    ok = _ok(runs)
    pn = [np.asarray(r.arrays["pose_nees"], dtype=float) for r in ok if "pose_nees" in r.arrays]
    if pn and len({len(a) for a in pn}) == 1:
        t = M.anees_test(np.stack(pn)[:, 1:], 3, alpha)  # pose 0 is the prior
        out.update(pose_anees=t["anees"], pose_anees_lo=t["lo"], pose_anees_hi=t["hi"],
                   pose_frac_inside=t["frac_inside"], n_runs=t["n_runs"])
    n = sum(int(r.metrics.get("lm_nees_n", 0) or 0) for r in ok
            if np.isfinite(r.metrics.get("lm_nees_mean", np.nan)))
    if n:
        tot = sum(r.metrics["lm_nees_mean"] * r.metrics["lm_nees_n"] for r in ok
                  if np.isfinite(r.metrics.get("lm_nees_mean", np.nan)))
        lo, hi = M.nees_bounds(2, n, alpha)
        out.update(lm_anees=tot / n, lm_anees_lo=lo, lm_anees_hi=hi, lm_nees_samples=n)
    return out


def summary_table(results: Sequence[RunResult]) -> list[dict[str, Any]]:
    """Mean and standard deviation over seeds of every table metric, per dataset and method."""
    rows = []
    for dkey, by_m in _by_dataset_method(results).items():
        for meth, rs in by_m.items():
            ok = _ok(rs)
            row: dict[str, Any] = {"dataset_key": dkey, "dataset": rs[0].spec.dataset.label(),
                                   "method": meth, "runs": len(rs), "ok": len(ok),
                                   "failed": sum(r.status == STATUS_FAILED for r in rs),
                                   "seeds": sorted({r.spec.seed for r in rs})}
            keys = {k for r in ok for k, v in r.metrics.items()
                    if isinstance(v, int | float) and not isinstance(v, bool)}
            for k in sorted(keys):
                m, s, n = _mean_std([r.metrics.get(k) for r in ok])
                row[k] = m
                row[f"{k}_std"] = s
            row["has_truth"] = any(bool(r.metrics.get("has_truth")) for r in ok)
            row.update(consistency(rs))
            rows.append(row)
    return rows


# ============================================================================ files
def _results_json(results: Sequence[RunResult], config: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "schema_version": SCHEMA_VERSION,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "config": dict(config),
        "environment": environment(),
        "seeds": sorted({r.spec.seed for r in results}),
        "dataset_seeds": sorted({r.spec.dataset.seed for r in results}),
        "methods": list(dict.fromkeys(r.spec.display for r in results)),
        "datasets": list(dict.fromkeys(r.spec.dataset.label() for r in results)),
        "counts": {s: sum(r.status == s for r in results)
                   for s in (STATUS_OK, STATUS_FAILED, STATUS_SKIPPED)},
        "runs": [{**{k: flat_row(r)[k] for k in LEAD_COLUMNS}, "spec": r.spec.to_dict(),
                  "metrics": r.metrics, "stats": r.stats, "info": r.info,
                  "traceback": r.traceback} for r in results],
        "summary": summary_table(results),
        "scaling": scaling_fits(results),
    }


def write_aggregates(out_dir: str | Path, results: Sequence[RunResult],
                     config: Mapping[str, Any] | None = None) -> None:
    """Write ``runs.csv`` and ``results.json`` atomically (reference metrics added first)."""
    out = Path(out_dir)
    add_reference_metrics(results)
    _atomic_write(out / "runs.csv", _csv_text([flat_row(r) for r in results]))
    _atomic_write(out / "results.json",
                  json.dumps(_jsonable(_results_json(results, config or {})), indent=1,
                             allow_nan=False))


def _tum_files(out: Path, results: Sequence[RunResult]) -> dict[str, str]:
    paths: dict[str, str] = {}
    done_truth: set[str] = set()
    for r in _ok(results):
        times = r.arrays.get("times")
        if "trajectory" in r.arrays:
            p = out / "trajectories" / f"{r.run_id}.tum"
            _atomic_write(p, to_tum(np.asarray(r.arrays["trajectory"]), times))
            paths[r.run_id] = str(p.relative_to(out))
        key = r.spec.dataset.key()
        if "true_poses" in r.arrays and key not in done_truth:
            done_truth.add(key)
            _atomic_write(out / "trajectories" / f"truth__{key}.tum",
                          to_tum(np.asarray(r.arrays["true_poses"]), times))
    return paths


def _fmt(v: Any, fmt: str, std: Any = None) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    s = format(v, fmt)
    if std is not None and isinstance(std, float) and math.isfinite(std) and std > 0:
        s += f" ± {format(std, fmt)}"
    return s


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _first_seed(rs: Sequence[RunResult]) -> RunResult | None:
    ok = sorted(_ok(rs), key=lambda r: r.spec.seed)
    return ok[0] if ok else None


FIGURE_KINDS = ("map", "cells", "error_vs_time", "convergence", "step_times")


def _dataset_figures(out: Path, dkey: str, by_m: Mapping[str, list[RunResult]],
                     colours, kinds: Sequence[str] = FIGURE_KINDS) -> list[tuple[str, str]]:
    from compare import plots
    from hybrid.data import Grid

    figs: list[tuple[str, str]] = []
    firsts = {m: r for m, rs in by_m.items() if (r := _first_seed(rs)) is not None}
    if not firsts:
        return figs
    any_r = next(iter(firsts.values()))
    grid = Grid.from_array(any_r.info["grid"]) if any_r.info.get("grid") else None
    truth_xy = any_r.arrays.get("truth_xy")
    anchor_xy = None
    if truth_xy is not None and "anchor_ids" in any_r.arrays:
        sel = np.isin(any_r.arrays["truth_ids"], any_r.arrays["anchor_ids"])
        anchor_xy = np.asarray(truth_xy)[sel]
    true_path = any_r.arrays.get("true_poses")

    # map: one panel per method
    if "map" in kinds:
        n = len(firsts)
        ncols = min(3, n)
        nrows = math.ceil(n / ncols)
        fig, axes = plots.new_figure(nrows, ncols, width=4.5, height=4.2)
        for ax in axes.ravel()[n:]:
            ax.set_visible(False)
        for ax, (m, r) in zip(axes.ravel(), firsts.items(), strict=False):
            plots.plot_map(ax, truth=truth_xy, true_path=true_path,
                           path=r.arrays.get("trajectory"), estimate=r.arrays.get("lm_mean"),
                           cov=r.arrays.get("lm_cov"), argmax=r.arrays.get("lm_argmax"),
                           anchors=anchor_xy, grid=grid, colour=colours[m], label=m)
            ax.set_title(f"{m} (seed {r.spec.seed})")
        axes.ravel()[0].legend(fontsize="x-small", loc="upper right")
        fig.suptitle("Map: truth and final estimates, 2-sigma ellipses "
                     f"({any_r.spec.dataset.label()})")
        plots.save_figure(fig, out / "figures" / f"map__{dkey}")
        figs.append(("Map (truth, trajectories, final estimates with 2-sigma ellipses)",
                     f"figures/map__{dkey}.png"))

    # per-landmark cell distributions of discrete methods
    disc = {m: r for m, r in firsts.items() if "cells_offsets" in r.arrays}
    if disc and "cells" in kinds:
        fig, axes = plots.new_figure(1, len(disc), width=4.8, height=4.2)
        for ax, (m, r) in zip(axes.ravel(), disc.items(), strict=True):
            g = Grid.from_array(r.arrays["cells_grid"])
            plots.plot_cell_distribution(ax, g, r.arrays["cells_offsets"], r.arrays["cells_cells"],
                                         r.arrays["cells_probs"], truth=truth_xy)
            ax.set_title(f"{m}: P(cell) per landmark")
        plots.save_figure(fig, out / "figures" / f"cells__{dkey}")
        figs.append(("Per-landmark distributions over map cells (discrete methods)",
                     f"figures/cells__{dkey}.png"))

    # error against time: pose error per step (mean over seeds, min-max band), landmark RMSE
    pose_series, pose_band, lm_series = {}, {}, {}
    for m, rs in by_m.items():
        pe = [np.asarray(r.arrays["pose_error"], dtype=float) for r in _ok(rs)
              if "pose_error" in r.arrays]
        if pe and len({len(a) for a in pe}) == 1:
            a = np.stack(pe)
            x = np.arange(a.shape[1])
            pose_series[m] = (x, a.mean(0))
            pose_band[m] = (a.min(0), a.max(0))
        ck = [r for r in _ok(rs) if "checkpoints" in r.arrays]
        if ck and len({len(r.arrays["checkpoints"]) for r in ck}) == 1:
            lm_series[m] = (ck[0].arrays["checkpoints"],
                            np.nanmean(np.stack([np.asarray(r.arrays["ckpt_lm_rmse"],
                                                            dtype=float) for r in ck]), 0)
                            if any(np.isfinite(np.asarray(r.arrays["ckpt_lm_rmse"],
                                                          dtype=float)).any() for r in ck)
                            else np.full(len(ck[0].arrays["checkpoints"]), np.nan))
    if (pose_series or lm_series) and "error_vs_time" in kinds:
        fig, axes = plots.new_figure(1, 2, width=6.0, height=4.2)
        plots.plot_series(axes[0, 0], pose_series, band=pose_band, ylabel="position error",
                          logy=True, colours=colours)
        axes[0, 0].set_title("Pose position error (mean over seeds, min-max band)")
        plots.plot_series(axes[0, 1], lm_series, ylabel="landmark RMSE (seen landmarks)",
                          logy=True, colours=colours)
        axes[0, 1].set_title("Landmark RMSE at checkpoints (mean over seeds)")
        plots.save_figure(fig, out / "figures" / f"error_vs_time__{dkey}")
        figs.append(("Error against time", f"figures/error_vs_time__{dkey}.png"))

    # convergence curves: each landmark's error (and P(true cell)) at checkpoints
    panels = []
    for m, r in firsts.items():
        if "ckpt_lm_error" in r.arrays and np.size(r.arrays["ckpt_lm_error"]):
            panels.append((m, r, "ckpt_lm_error"))
            if "ckpt_p_true" in r.arrays:
                panels.append((m, r, "ckpt_p_true"))
    if panels and "convergence" in kinds:
        ncols = min(3, len(panels))
        nrows = math.ceil(len(panels) / ncols)
        fig, axes = plots.new_figure(nrows, ncols, width=4.6, height=3.6)
        for ax in axes.ravel()[len(panels):]:
            ax.set_visible(False)
        for ax, (m, r, key) in zip(axes.ravel(), panels, strict=False):
            v = np.asarray(r.arrays[key], dtype=float)
            if key == "ckpt_lm_error":
                plots.plot_convergence(ax, r.arrays["checkpoints"], v,
                                       threshold=r.metrics.get("error_threshold"),
                                       ids=r.arrays.get("curve_ids"), logy=True)
                ax.set_title(f"{m}: landmark error")
            else:
                plots.plot_convergence(ax, r.arrays["checkpoints"], v,
                                       threshold=r.metrics.get("p_threshold"),
                                       ids=r.arrays.get("curve_ids"), ylabel="P(true cell)")
                ax.set_title(f"{m}: P(true cell)")
        plots.save_figure(fig, out / "figures" / f"convergence__{dkey}")
        figs.append(("Convergence of each landmark's estimate (one line per landmark; the "
                     "last checkpoint is after finish())", f"figures/convergence__{dkey}.png"))

    # per-step time distributions (all seeds)
    times = {m: np.concatenate([np.asarray(r.arrays["step_ns"], dtype=float) / 1e3
                                for r in _ok(rs) if "step_ns" in r.arrays] or [np.zeros(0)])
             for m, rs in by_m.items()}
    if any(len(t) for t in times.values()) and "step_times" in kinds:
        fig, axes = plots.new_figure(1, 1, width=max(5.0, 1.2 * len(times)), height=4.0)
        plots.plot_step_times(axes[0, 0], times, colours=colours)
        axes[0, 0].set_title("Wall time per step call (5-95 % whiskers, all seeds)")
        plots.save_figure(fig, out / "figures" / f"step_times__{dkey}")
        figs.append(("Per-step time distributions", f"figures/step_times__{dkey}.png"))
    return figs


def _scaling_figures(out: Path, results: Sequence[RunResult], colours) -> list[tuple[str, str]]:
    from compare import plots

    figs = []
    fams = sorted({r.spec.dataset.family for r in results if r.spec.dataset.size is not None})
    for fam in fams:
        rs = [r for r in _ok(results) if r.spec.dataset.family == fam]
        if not rs:
            continue
        meths = list(dict.fromkeys(r.spec.display for r in rs))
        fig, axes = plots.new_figure(1, 3, width=5.2, height=4.2)
        for ax, key, lab in ((axes[0, 0], "step_median_us", "median time per step (us)"),
                             (axes[0, 1], "lm_rmse", "landmark RMSE"),
                             (axes[0, 2], "mapper_rss_mb", "mapper peak RSS above baseline (MB)")):
            data = {m: ([r.spec.dataset.size for r in rs if r.spec.display == m],
                        [r.metrics.get(key, np.nan) for r in rs if r.spec.display == m])
                    for m in meths}
            plots.plot_scaling(ax, data, ylabel=lab, colours=colours)
        axes[0, 0].set_title(f"Per-step time, family '{fam}'")
        axes[0, 1].set_title("Accuracy")
        axes[0, 2].set_title("Memory")
        plots.save_figure(fig, out / "figures" / f"scaling__{fam}")
        figs.append((f"Scaling, family '{fam}' (log-log, fitted slopes, min-max over seeds)",
                     f"figures/scaling__{fam}.png"))
    return figs


def write_report(out_dir: str | Path, results: Sequence[RunResult],
                 config: Mapping[str, Any] | None = None, *, title: str | None = None,
                 figures: bool = True, preamble: Sequence[str] | None = None,
                 figure_kinds: Sequence[str] = FIGURE_KINDS) -> Path:
    """Write every output of a results folder; returns the path of ``report.md``.

    ``preamble`` lines (Markdown) are placed after the header, before the tables;
    ``figure_kinds`` selects the per-dataset figures (a subset of :data:`FIGURE_KINDS`).
    """
    out = Path(out_dir)
    config = dict(config or {})
    write_aggregates(out, results, config)
    tum = _tum_files(out, results)
    from compare.plots import method_colours

    colours = method_colours([r.spec.display for r in results])
    env = environment()
    v = env["versions"]
    lines = [f"# {title or 'splam comparison report'}", ""]
    lines.append(f"Generated {datetime.now(UTC).isoformat(timespec='seconds')}"
                 + (f" by `{config['command']}`" if config.get("command") else "") + ".")
    lines.append(f"Python {v['python']}, numpy {v['numpy']}, scipy {v['scipy']}, "
                 f"gtsam {v['gtsam']}; {env['machine']['platform']}, "
                 f"{env['machine']['cpu_count']} CPUs. Every number is in `results.json` and "
                 f"`runs.csv`; per-run arrays in `runs/`.")
    counts = {s: sum(r.status == s for r in results) for s in (STATUS_OK, STATUS_FAILED,
                                                                STATUS_SKIPPED)}
    lines.append(f"Runs: {counts[STATUS_OK]} ok, {counts[STATUS_FAILED]} failed, "
                 f"{counts[STATUS_SKIPPED]} skipped.")
    lines.append("")
    lines += list(preamble or [])
    summary = summary_table(results)
    by_dm = _by_dataset_method(results)
    for dkey, by_m in by_dm.items():
        rows = [s for s in summary if s["dataset_key"] == dkey]
        label = rows[0]["dataset"] if rows else dkey
        seeds = sorted({sd for s in rows for sd in s["seeds"]})
        lines += [f"## {label}", "", f"Seeds: {', '.join(map(str, seeds))} (mean ± standard "
                  f"deviation over seeds where more than one)."]
        has_truth = any(s.get("has_truth", 0) for s in rows)
        table = TABLE if has_truth else REF_TABLE
        if not has_truth:
            lines.append(f"No ground truth: compared with the `{REFERENCE_METHOD}` solution of "
                         f"the same data after an SE(2) alignment of each trajectory onto it.")
        lines.append("")
        cols = [c for c in table if any(math.isfinite(s.get(c[0], float("nan")))
                                        for s in rows)]
        header = ["method", "ok/runs"] + [h for _, h, _ in cols]
        body = [[s["method"], f"{s['ok']}/{s['runs']}"]
                + [_fmt(s.get(k), f, s.get(f"{k}_std")) for k, _, f in cols] for s in rows]
        lines.append(_md_table(header, body))
        cons = [s for s in rows if "pose_anees" in s or "lm_anees" in s]
        if cons:
            lines += ["Consistency (NEES over the seeds as Monte Carlo runs; two-sided 95 % "
                      "chi-square bounds):", ""]
            body = []
            for s in cons:
                pa = (f"{_fmt(s.get('pose_anees'), '.3g')} [{_fmt(s.get('pose_anees_lo'), '.3g')}"
                      f", {_fmt(s.get('pose_anees_hi'), '.3g')}]") if "pose_anees" in s else "-"
                la = (f"{_fmt(s.get('lm_anees'), '.3g')} [{_fmt(s.get('lm_anees_lo'), '.3g')}, "
                      f"{_fmt(s.get('lm_anees_hi'), '.3g')}]") if "lm_anees" in s else "-"
                body.append([s["method"], pa, _fmt(s.get("pose_frac_inside"), ".2f"), la])
            lines.append(_md_table(["method", "pose ANEES (3 dof) [bounds]",
                                    "steps inside bounds", "landmark ANEES (2 dof) [bounds]"],
                                   body))
        diag = {m: sorted({d for r in _ok(rs) for d in r.info.get("diagnostics") or []})
                for m, rs in by_m.items()}
        if any(diag.values()):
            lines += ["Diagnostics the methods reported (warnings raised during the runs):", ""]
            for m, ds_ in diag.items():
                lines += [f"- {m}: {d}" for d in ds_]
            lines.append("")
        if figures:
            for cap, path in _dataset_figures(out, dkey, by_m, colours, figure_kinds):
                lines += [f"**{cap}**", "", f"![{cap}]({path})", ""]
    fits = scaling_fits(results)
    for fam, by_m in fits.items():
        lines += [f"## Scaling: family `{fam}`", "",
                  "Least-squares slopes in log-log against the number of landmarks M, over every "
                  "seed's run (per-step time is the median of the run's step calls).", ""]
        body = [[m, ", ".join(map(str, e["sizes"])) or "-", str(e["n_seeds"]),
                 _fmt(e["slope_step_median_us"], ".2f"), _fmt(e["r2_step_median_us"], ".3f"),
                 _fmt(e["slope_wall_s"], ".2f"), _fmt(e["slope_lm_rmse"], ".2f"),
                 _fmt(e["slope_mapper_rss_mb"], ".2f"),
                 ", ".join(map(str, e["skipped_sizes"])) or "-",
                 ", ".join(map(str, e["failed_sizes"])) or "-"] for m, e in by_m.items()]
        lines.append(_md_table(["method", "sizes run", "seeds", "slope: time/step", "R^2",
                                "slope: run wall", "slope: lm RMSE", "slope: memory",
                                "skipped sizes", "failed sizes"], body))
        lines += ["(`run wall` includes construction, `finish()` and the harness's checkpoint "
                  "queries; for the batch smoother the optimisation happens in `finish()`.)",
                  ""]
        per_size = defaultdict(list)
        for r in _ok(results):
            if r.spec.dataset.family == fam:
                per_size[(r.spec.display, r.spec.dataset.size)].append(r)
        body = []
        for (m, size), rs in sorted(per_size.items()):
            st, sd, _ = _mean_std([r.metrics.get("step_median_us") for r in rs])
            lm, lsd, _ = _mean_std([r.metrics.get("lm_rmse") for r in rs])
            body.append([m, str(size), str(len(rs)), _fmt(st, ".4g", sd), _fmt(lm, ".3g", lsd),
                         _fmt(_mean_std([r.metrics.get("peak_rss_mb") for r in rs])[0], ".4g"),
                         _fmt(_mean_std([r.metrics.get("wall_s") for r in rs])[0], ".3g")])
        lines.append(_md_table(["method", "M", "seeds", "step median (us)", "lm RMSE",
                                "peak RSS (MB)", "run wall (s)"], body))
    if figures:
        for cap, path in _scaling_figures(out, results, colours):
            lines += [f"**{cap}**", "", f"![{cap}]({path})", ""]
    bad = [r for r in results if r.status != STATUS_OK]
    if bad:
        lines += ["## Failed and skipped runs", ""]
        lines.append(_md_table(
            ["method", "dataset", "seed", "status", "why"],
            [[r.spec.display, r.spec.dataset.label(), str(r.spec.seed), r.status,
              ((r.error or r.reason or "").splitlines() or [""])[0].replace("|", "/")]
             for r in bad]))
        lines.append("Tracebacks are in `runs/<run_id>.json` and `results.json`.")
        lines.append("")
    if tum:
        lines += ["## Trajectories", "",
                  f"{len(tum)} trajectories in TUM format (`timestamp x y z qx qy qz qw`, "
                  f"z = 0, rotation about z) under `trajectories/`, ground truth as "
                  f"`truth__<dataset>.tum`; e.g. `evo_ape tum trajectories/truth__... "
                  f"trajectories/<run>.tum`.", ""]
    mem = next((r.info.get("memory_method") for r in _ok(results)
                if r.info.get("memory_method")), None)
    lines += ["## Definitions", "",
              "- Landmark error: Euclidean distance of each mapped landmark's point estimate "
              "(posterior mean; probability-weighted mean of cell centres for discrete methods) "
              "to its true position; anchors excluded; `mapped` is the fraction of true "
              "landmarks with an estimate. `argmax RMSE` uses the most probable cell's centre.",
              "- ATE: RMSE of the position error over the final trajectory (smoothed for "
              "smoothers, else the pose after each step), no alignment in simulation; heading "
              "RMSE of the wrapped heading error.",
              "- Convergence step: first step after which the landmark's error stays below the "
              "threshold (half the smaller side of a domain-grid cell) at every checkpoint; "
              "`converged` is the fraction of seen landmarks that did; for discrete methods "
              "`P-conv. step` is the first step after which P(true cell) stays above 0.5.",
              "- Time: `time.perf_counter_ns` around each `step` call only, in a fresh worker "
              "process per run.",
              f"- Memory: {mem or 'peak resident set size of the worker process'}."]
    text = "\n".join(lines) + "\n"
    path = out / "report.md"
    _atomic_write(path, text)
    return path


# ============================================================================ paper
#: Display names of the two hybrid runs of ``splam paper`` (the paper's Figs. 1 and 2).
PAPER_LABELS = {False: "hybrid, no gate (Fig. 1)", True: "hybrid, gate (Fig. 2)"}


def _conv_text(steps: np.ndarray, seen: np.ndarray) -> str:
    done = steps[(steps >= 0) & seen]
    n_seen = int(seen.sum())
    if not len(done):
        return f"none of {n_seen} seen landmarks converged"
    return (f"{len(done)} of {n_seen} seen landmarks converged (median step "
            f"{int(np.median(done))}, last {int(done.max())})")


def paper_sections(out_dir: str | Path, results: Sequence[RunResult]) -> list[str]:
    """The paper's section 3 figures and caption-level summaries (``splam paper``).

    For every dataset recipe (K = 1 and K = 3 anchors) and both hybrid runs
    (reliable-sensor gate off: Fig. 1; on: Fig. 2): (a) the map with the true and
    estimated trajectories, the landmarks and their estimates, (b) each landmark's
    error over time, (c) its probability on the true cell over time; a summary of
    which landmarks converged and when; the gate's acceptance counts; and the
    observability diagnostic (pose uncertainty growth, warnings).
    """
    from compare import plots
    from hybrid.data import Grid

    out = Path(out_dir)
    lines = ["## The paper's section 3 (Figs. 1 and 2)", ""]
    groups: dict[str, dict[bool, RunResult]] = {}
    labels = {v: k for k, v in PAPER_LABELS.items()}
    for r in sorted(_ok(results), key=lambda r: r.spec.seed, reverse=True):
        if r.spec.display in labels:
            groups.setdefault(_dataset_group(r), {})[labels[r.spec.display]] = r
    if not groups:
        return lines + ["No successful hybrid run: see the failures below.", ""]
    obs_series: dict[str, tuple] = {}
    for dkey, by_gate in groups.items():
        any_r = next(iter(by_gate.values()))
        label = any_r.spec.dataset.label()
        K = len(any_r.arrays.get("anchor_ids", []))
        lines += [f"### {label}: K = {K} anchor(s), seed {any_r.spec.seed}", ""]
        grid = Grid.from_array(any_r.info["grid"]) if any_r.info.get("grid") else None
        truth_xy = any_r.arrays.get("truth_xy")
        anchors = None
        if truth_xy is not None:
            anchors = np.asarray(truth_xy)[np.isin(any_r.arrays["truth_ids"],
                                                   any_r.arrays["anchor_ids"])]
        rows: dict[int, list[str]] = {}
        for gate in (False, True):
            r = by_gate.get(gate)
            if r is None:
                continue
            fig_no = 2 if gate else 1
            a = r.arrays
            fig, axes = plots.new_figure(1, 3, width=4.8, height=4.4)
            plots.plot_map(axes[0, 0], truth=truth_xy, true_path=a.get("true_poses"),
                           path=a.get("trajectory"), estimate=a.get("lm_mean"),
                           argmax=a.get("lm_argmax"), anchors=anchors, grid=grid,
                           colour="C0", label="hybrid")
            axes[0, 0].legend(fontsize="x-small", loc="upper right")
            axes[0, 0].set_title("(a) map, trajectory, landmarks")
            if "ckpt_lm_error" in a:
                plots.plot_convergence(axes[0, 1], a["checkpoints"], a["ckpt_lm_error"],
                                       threshold=r.metrics.get("error_threshold"),
                                       ids=a.get("curve_ids"), logy=True)
            axes[0, 1].set_title("(b) landmark error over time")
            if "ckpt_p_true" in a:
                plots.plot_convergence(axes[0, 2], a["checkpoints"], a["ckpt_p_true"],
                                       threshold=r.metrics.get("p_threshold"),
                                       ids=a.get("curve_ids"), ylabel="P(true cell)")
            axes[0, 2].set_title("(c) probability of the true cell")
            fig.suptitle(f"Fig. {fig_no}: {'with' if gate else 'without'} the reliable-sensor "
                         f"gate, K = {K}")
            stem = f"paper_fig{fig_no}__{dkey}"
            plots.save_figure(fig, out / "figures" / stem)
            ids = np.asarray(a.get("curve_ids", []), dtype=np.int64)
            seen = np.isin(ids, a.get("lm_ids", []))
            conv = np.asarray(a.get("conv_step", np.full(len(ids), -1)), dtype=np.int64)
            convp = np.asarray(a.get("conv_p_step", np.full(len(ids), -1)), dtype=np.int64)
            st = r.stats
            acc, rej = st.get("updates_accepted", float("nan")), \
                st.get("updates_rejected_gate", float("nan"))
            m = r.metrics
            lines += [f"**Fig. {fig_no} ({'with' if gate else 'without'} the gate), K = {K}.** "
                      f"Error below {m.get('error_threshold', float('nan')):.3g} for good: "
                      f"{_conv_text(conv, seen)}. P(true cell) above "
                      f"{m.get('p_threshold', 0.5):g} for good: {_conv_text(convp, seen)}. "
                      f"Final landmark RMSE {_fmt(m.get('lm_rmse'), '.3g')}, argmax RMSE "
                      f"{_fmt(m.get('lm_argmax_rmse'), '.3g')}, mean P(true cell) "
                      f"{_fmt(m.get('p_true_cell_mean'), '.2f')}; pose ATE "
                      f"{_fmt(m.get('ate_rmse'), '.3g')}. Updates accepted "
                      f"{_fmt(acc, '.0f')}, rejected by the gate {_fmt(rej, '.0f')}.", "",
                      f"![Fig. {fig_no}, K = {K}](figures/{stem}.png)", ""]
            fin = dict(zip(np.asarray(a.get("final_error_ids", []), dtype=np.int64).tolist(),
                           np.asarray(a.get("final_error", []), dtype=float).tolist(),
                           strict=True))
            finp = dict(zip(np.asarray(a.get("final_error_ids", []), dtype=np.int64).tolist(),
                            np.asarray(a.get("final_p_true_cell", []), dtype=float).tolist(),
                            strict=False))
            for i, lid in enumerate(ids.tolist()):
                row = rows.setdefault(lid, [str(lid)] + ["-"] * 8)
                o = 0 if not gate else 4
                row[1 + o] = ("not seen" if not seen[i] else
                              str(int(conv[i])) if conv[i] >= 0 else "never")
                row[2 + o] = ("-" if not seen[i] else
                              str(int(convp[i])) if convp[i] >= 0 else "never")
                row[3 + o] = _fmt(fin.get(lid), ".3g")
                row[4 + o] = _fmt(finp.get(lid), ".2f")
            if "pose_std_xy" in a and gate:
                obs_series[f"K = {K}"] = (np.arange(len(a["pose_std_xy"])), a["pose_std_xy"])
        if rows:
            lines.append(_md_table(
                ["landmark", "no gate: conv. step", "no gate: P-conv. step", "no gate: error",
                 "no gate: P(true)", "gate: conv. step", "gate: P-conv. step", "gate: error",
                 "gate: P(true)"], [rows[k] for k in sorted(rows)]))
        r = by_gate.get(True) or by_gate.get(False)
        obs = {k[len("observability_"):]: v for k, v in r.stats.items()
               if k.startswith("observability_")}
        diag = r.info.get("diagnostics") or []
        lines += [f"Observability (design 2.10), K = {K}: "
                  + (", ".join(f"{k} = {_fmt(v, '.3g')}" for k, v in obs.items()) or
                     "no diagnostic reported") + "."
                  + (" Warnings: " + "; ".join(diag) if diag else " No warning."), ""]
    if obs_series:
        fig, axes = plots.new_figure(1, 1, width=6.0, height=4.0)
        plots.plot_series(axes[0, 0], obs_series, ylabel="sqrt(trace of position covariance)",
                          logy=True)
        axes[0, 0].set_title("Pose uncertainty of the anchor EKF (observability)")
        plots.save_figure(fig, out / "figures" / "paper_observability")
        lines += ["**Observability: position uncertainty of the anchor EKF over time for each "
                  "K** (design 2.10: with one range-bearing anchor, rotation of the trajectory "
                  "about it is unobservable).", "",
                  "![observability](figures/paper_observability.png)", ""]
    return lines
